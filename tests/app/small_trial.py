"""A small phantom trial for the GUI tests and the benchmark.

Uses ``core.phantom.write_phantom`` when it exists; until then it assembles
the same kind of trial from the phantom building blocks already in core
(knee shapes, camera setup, motion, X-ray simulation) and the trial writers.
Layout: OUT/trial/trial.toml, OUT/truth/<bone>.tra, OUT/init/<bone>.tra
(instant 0 only), like ``kneetrack demo``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np


def make_small_trial(out_dir, *, n_frames: int = 4, image_size_px: int = 256, views: str = "ml",
                     voxel_size_mm: float = 1.2, seed: int = 0) -> Path:
    """Write the trial; returns OUT (the folder holding trial/, truth/, init/)."""
    out = Path(out_dir)
    try:
        from core.phantom import write_phantom  # type: ignore[attr-defined]
    except ImportError:
        write_phantom = None
    if write_phantom is not None:
        write_phantom(out, views=views, n_frames=n_frames, image_size_px=image_size_px,
                      voxel_size_mm=voxel_size_mm, seed=seed, overwrite=True)
        return out
    from core.io.calibration import write_mayacam2
    from core.io.meshes import write_mesh
    from core.io.radiographs import write_frames_png
    from core.io.tra import write_tra
    from core.io.trial import write_trial_toml
    from core.io.volumes import write_volume_nifti
    from core.phantom.motion import make_motion
    from core.phantom.setups import make_setup
    from core.phantom.shapes import make_knee, neutral_proximal_mm
    from core.phantom.xray import simulate_radiograph

    knee = make_knee(voxel_size_mm=voxel_size_mm, seed=seed)
    setup = make_setup(views, image_size_px=image_size_px)
    cam = setup.cameras[0]
    times = setup.frame_times_s(0, n_frames)
    motion = make_motion(times, neutral_proximal_mm=neutral_proximal_mm(knee.shape), seed=seed)
    rng = np.random.default_rng(seed)
    tdir = out / "trial"
    frames = []
    for i in range(n_frames):
        poses = {b: motion.poses[b][i] for b in ("femur", "tibia")}
        frames.append(simulate_radiograph(knee, poses, cam, rng, supersample=1))
    write_frames_png(tdir / "radiographs" / cam.name, [np.asarray(f, np.uint8) for f in frames], overwrite=True)
    write_mayacam2(tdir / "calibration" / f"{cam.name}.txt", cam, overwrite=True)
    bones = []
    for b in ("femur", "tibia"):
        write_volume_nifti(tdir / "volumes" / f"{b}.nii.gz", knee.volumes[b], overwrite=True)
        write_mesh(tdir / "models" / f"{b}.stl", knee.meshes[b], overwrite=True)
        bones.append({"name": b, "volume": f"volumes/{b}.nii.gz", "mesh": f"models/{b}.stl"})
        P = motion.poses[b]
        write_tra(out / "truth" / f"{b}.tra", P, overwrite=True)
        init = np.full_like(P, np.nan)
        init[0] = P[0]
        write_tra(out / "init" / f"{b}.tra", init, overwrite=True)
    write_trial_toml(tdir / "trial.toml", "small_phantom", "right",
                     [{"name": cam.name, "calibration": f"calibration/{cam.name}.txt",
                       "frames": f"radiographs/{cam.name}", "frame_rate_hz": setup.frame_rate_hz[0],
                       "first_frame_time_s": setup.first_frame_time_s[0]}],
                     bones, overwrite=True)
    return out


if __name__ == "__main__":
    import sys
    import time
    t = time.perf_counter()
    print(make_small_trial(sys.argv[1], n_frames=int(sys.argv[2]) if len(sys.argv) > 2 else 4,
                           image_size_px=int(sys.argv[3]) if len(sys.argv) > 3 else 256),
          f"{time.perf_counter() - t:.1f} s")
