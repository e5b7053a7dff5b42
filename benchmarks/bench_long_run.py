"""A long trial (default 1000 instants, the phantom at small size) tracked end to end by ``kneetrack track``:
peak memory and time per instant over the run, in blocks, to show both stay flat (issue 19).

The phantom: single plane, ``--size`` px, ``--voxel`` mm CT, a 0-70-0 deg flexion spread over all the
frames. The run: the real CLI in a subprocess, femur and tibia, one Gauss-Newton stage per instant
(a light schedule: the point is the run's memory and per-instant cost over a long timeline, not the
accuracy), one process, no confidence pass. Memory is the subprocess's resident set, sampled every
0.5 s from /proc (and its high-water mark VmHWM); the time per instant comes from timeline.csv's
``seconds_<bone>`` columns (wall, per instant), as block medians. The CPU is shared with other jobs:
the load average is printed before and after.

    python benchmarks/bench_long_run.py [--frames 1000] [--size 64] [--voxel 1.2] [--block 100] [--workdir DIR]
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from core.io.timeline import read_timeline_csv  # noqa: E402

SCHEDULE = """
[tracking]
processes = 1
confidence = false
single_view_levels = []
multi_view_levels = []
keyframe_final_levels = []

[[tracking.keyframe_levels]]
scale = 0.5
optimizer = "lm"
max_evals = 6
box_frac = 0.5
drr_method = "splat"

[[tracking.levels]]
scale = 0.5
optimizer = "lm"
max_evals = 3
box_frac = 0.2
drr_method = "splat"
"""


def _status_kb(pid: int, key: str) -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except (OSError, ValueError):
        return None
    return None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--voxel", type=float, default=1.2)
    ap.add_argument("--block", type=int, default=100)
    ap.add_argument("--workdir", default=None)
    a = ap.parse_args()
    work = Path(a.workdir or tempfile.mkdtemp(prefix="bench_long_"))
    work.mkdir(parents=True, exist_ok=True)
    d = work / "ph"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    load0 = os.getloadavg()
    t0 = time.perf_counter()
    if not (d / "trial" / "trial.toml").is_file():
        subprocess.run([sys.executable, "-m", "app.cli", "phantom", str(d), "--views", "ml", "--frames",
                        str(a.frames), "--size", str(a.size), "--voxel", str(a.voxel), "--seed", "2", "--quiet",
                        "--force"], check=True, env=env, cwd=ROOT)
    t_phantom = time.perf_counter() - t0
    cfg = work / "light.toml"
    cfg.write_text(SCHEDULE)
    out = work / "out"
    cmd = [sys.executable, "-m", "app.cli", "track", str(d / "trial"), "--init", str(d / "init"), "--out",
           str(out), "--quiet", "--force", "--config", str(cfg)]
    t1 = time.perf_counter()
    proc = subprocess.Popen(cmd, env=env, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    samples, hwm = [], 0
    while proc.poll() is None:
        rss = _status_kb(proc.pid, "VmRSS")
        h = _status_kb(proc.pid, "VmHWM")
        if rss is not None:
            samples.append((time.perf_counter() - t1, rss / 1024.0))
        if h is not None:
            hwm = max(hwm, h)
        time.sleep(0.5)
    stdout, stderr = proc.communicate()
    wall = time.perf_counter() - t1
    print(f"{a.frames}-instant single-plane phantom, {a.size} px, CT {a.voxel} mm (made in {t_phantom:.0f} s); "
          f"kneetrack track rc {proc.returncode}, {wall:.0f} s wall")
    print("  " + "\n  ".join(stdout.strip().splitlines()[:4]))
    if proc.returncode not in (0, 4):
        print(stderr)
        return 1
    _, cols = read_timeline_csv(out / "timeline.csv")
    per = cols["seconds_femur"] + cols["seconds_tibia"]
    n = len(per)
    print(f"\ntime per instant (wall, femur + tibia, s; block medians over {a.block} instants):")
    med = []
    for s in range(0, n, a.block):
        blk = per[s:s + a.block]
        blk = blk[np.isfinite(blk)]
        m = float(np.median(blk)) if len(blk) else float("nan")
        med.append(m)
        print(f"  instants {s:4d}-{min(s + a.block, n) - 1:4d}: median {m:.3f}  p90 {np.percentile(blk, 90):.3f}")
    # the first block holds the keyframe's wide search and numba's compilation: compare the others
    rest = [m for m in med[1:] if np.isfinite(m)]
    if len(rest) >= 2:
        k = np.polyfit(np.arange(len(rest)), rest, 1)[0]
        print(f"  trend over blocks 2..{len(med)}: {k:+.4f} s per block ({100 * k / np.median(rest):+.1f} % of the "
              f"median per block)")
    print("\nresident memory of the track process (MB) at tenths of the run:")
    if samples:
        ts, mb = np.array(samples).T
        for q in range(1, 11):
            j = min(int(np.searchsorted(ts, q * wall / 10.0)), len(ts) - 1)
            print(f"  {q * 10:3d} % ({ts[j]:6.0f} s): {mb[j]:7.1f}")
        second_half = mb[ts > wall / 2]
        first_half = mb[(ts > wall / 10) & (ts <= wall / 2)]
        if len(first_half) and len(second_half):
            print(f"  median RSS 10-50 % of the run {np.median(first_half):.1f} MB, 50-100 % "
                  f"{np.median(second_half):.1f} MB")
    print(f"  peak (VmHWM): {hwm / 1024.0:.1f} MB")
    lost = int(np.nansum(cols["lost_femur"]) + np.nansum(cols["lost_tibia"]))
    print(f"\nbone-instants lost: {lost}; machine: {os.cpu_count()} cores shared, load before {load0}, "
          f"after {os.getloadavg()}; work folder {work}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
