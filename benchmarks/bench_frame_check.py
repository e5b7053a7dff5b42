"""Time of the before-work check of every radiograph (issue 19): ``FrameSequence.check_frames``.

A frame of the phantom (single plane, ``--sizes`` px, 16-bit PNG as the phantom writes them) with
1 % Gaussian detector noise added (so the PNG compresses like a real radiograph, not like a smooth
rendering) is written ``--frames`` times with different noise; the check (decode every frame's raw
pixels; size, finite, not blank) is timed ``--repeat`` times and the median printed, per frame and
for the whole folder. The CPU is shared: the load average is printed before and after.

    python benchmarks/bench_frame_check.py [--frames 1000] [--sizes 128,512,1024] [--repeat 3]
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--sizes", default="128,512,1024")
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args(argv)
    import cv2

    from core.io.radiographs import open_frames
    from core.phantom import write_phantom
    print(f"machine: {platform.processor() or platform.machine()}, {os.cpu_count()} cores; "
          f"load average before {os.getloadavg()}")
    rng = np.random.default_rng(0)
    for size in [int(s) for s in a.sizes.split(",")]:
        with tempfile.TemporaryDirectory() as tmp:
            ph = Path(tmp) / "ph"
            write_phantom(ph, views="ml", n_frames=2, seed=1, image_size_px=size)
            src = sorted((ph / "trial/radiographs/cam1").iterdir())[0]
            base = cv2.imread(str(src), cv2.IMREAD_UNCHANGED).astype(np.float64)
            folder = Path(tmp) / "frames"
            folder.mkdir()
            nbytes = 0
            for i in range(a.frames):
                img = np.clip(base + rng.normal(0, 0.01 * 65535, base.shape), 0, 65535).astype(np.uint16)
                p = folder / f"frame_{i:05d}.png"
                cv2.imwrite(str(p), img)
                nbytes += p.stat().st_size
            seq = open_frames(folder)
            times = []
            for _ in range(a.repeat):
                t0 = time.perf_counter()
                n = seq.check_frames()
                times.append(time.perf_counter() - t0)
            med = float(np.median(times))
            print(f"{size}x{size} px 16-bit PNG, {n} frames ({nbytes / n / 1024:.0f} KiB each): check {med:.2f} s "
                  f"(median of {a.repeat}), {1000 * med / n:.2f} ms per frame")
    print(f"load average after {os.getloadavg()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
