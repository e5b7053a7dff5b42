"""Single-body tracking on the built-in phantom: seconds per instant and accuracy.

Prints, for a single-plane (ml) and a synchronous biplane phantom: median
seconds per instant (both bones), mmTRE, peak mTRE and success rate (mTRE <
1.5 mm) per bone, and per-DOF MAD in the first camera's axes (x, y in-plane, z
out-of-plane, rotations).

    python benchmarks/bench_tracking.py [--frames 30] [--size 512] [--views ml,biplane]
        [--optimizer cmaes|ga] [--preset NAME] [--config FILE] [--keep DIR]

Targets (issue 3, 2-core machine): single-plane both bones <= 0.3 s per
instant; biplane mmTRE <= 0.3 mm, 100 % success; single plane in-plane
translation <= 0.3 mm, rotations <= 0.5 deg, success >= 95 %.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.threads import limit_blas_threads  # noqa: E402

limit_blas_threads()

from core.runs.config import load_run_config  # noqa: E402
from core.analysis.evaluation import mtre_mm, pose_errors_camera, summary_tre, surface_points_model_mm  # noqa: E402
from core.io.tra import read_tra  # noqa: E402
from core.io.trial import load_trial  # noqa: E402
from core.phantom import write_phantom  # noqa: E402
from core.runs.pipeline import RunResult, TrackerCache, read_init_poses, run_trial  # noqa: E402

BONES = ("femur", "tibia")


def run_case(root: Path, views: str, frames: int, size: int, seed: int, cfg) -> dict:
    out = root / f"{views}_{frames}_{size}_{seed}"
    if not (out / "trial" / "trial.toml").exists():
        write_phantom(out, views=views, n_frames=frames, seed=seed, image_size_px=size, overwrite=True)
    trial = load_trial(out / "trial")
    n = trial.timeline().n_instants
    truth = {b: read_tra(out / "truth" / f"{b}.tra") for b in BONES}
    init = read_init_poses(out / "init", BONES, n)
    trackers = TrackerCache()
    # warm-up (numba compilation / caches) on instant 0, not timed
    trackers.get(trial, BONES, cfg.tracking).register_instant(0, {b: init[b][0] for b in BONES})
    t0 = time.perf_counter()
    *_, res = run_trial(trial, init, cfg, bones=BONES, trackers=trackers)   # as `kneetrack track`
    assert isinstance(res, RunResult)
    wall = time.perf_counter() - t0
    est = res.poses
    secs = (res.seconds["femur"] + res.seconds["tibia"])[res.tracked()]
    cam = trial.camera(trial.cameras[0].name)
    res = {"views": views, "n": n, "s_per_instant_median": float(np.median(secs)),
           "s_per_instant_max": float(np.max(secs)), "wall_per_instant": wall / n}
    for b in BONES:
        mesh = trial.load_mesh(b)
        pts = surface_points_model_mm(mesh, 2000)
        m = mtre_mm(est[b], truth[b], pts)
        s = summary_tre(m)
        e = pose_errors_camera(est[b], truth[b], cam, np.asarray(mesh.centroid))
        res[b] = {"mmTRE": s["mmTRE"], "peak": s["peak"], "success": s["success_rate"],
                  **{k: float(np.nanmean(np.abs(e[k]))) for k in
                     ("x_mm", "y_mm", "z_mm", "rx_deg", "ry_deg", "rz_deg", "in_plane_mm")}}
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--views", default="ml,biplane")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--optimizer", default=None, choices=["cmaes", "ga"])
    ap.add_argument("--config", default=None, help="TOML over the defaults (as kneetrack track --config)")
    ap.add_argument("--preset", default=None, help="packaged preset (quick | normal | thorough)")
    ap.add_argument("--keep", default=None, help="folder to cache generated phantoms")
    a = ap.parse_args(argv)
    cfg = load_run_config(a.config, preset=a.preset, optimizer=a.optimizer)
    root = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="kt_bench_"))
    root.mkdir(parents=True, exist_ok=True)
    print(f"phantoms in {root}; load average {os.getloadavg()[0]:.2f} (2 cores)")
    for views in a.views.split(","):
        t0 = time.perf_counter()
        r = run_case(root, views, a.frames, a.size, a.seed, cfg)
        print(f"\n== {views}: {r['n']} instants at {a.size}^2, optimiser {cfg.tracking.optimizer}; "
              f"{r['wall_per_instant']:.3f} s per instant (wall, two processes); per-instant time of both bones "
              f"{r['s_per_instant_median']:.3f} (median; max {r['s_per_instant_max']:.3f}); "
              f"run {time.perf_counter() - t0:.1f} s")
        print(f"{'bone':6s} {'mmTRE':>7s} {'peak':>7s} {'succ%':>6s} {'x_mm':>6s} {'y_mm':>6s} {'z_mm':>6s} "
              f"{'rx_deg':>6s} {'ry_deg':>6s} {'rz_deg':>6s} {'inpl_mm':>8s}   (MAD, camera axes)")
        for b in BONES:
            d = r[b]
            print(f"{b:6s} {d['mmTRE']:7.3f} {d['peak']:7.3f} {100 * d['success']:6.1f} {d['x_mm']:6.3f} "
                  f"{d['y_mm']:6.3f} {d['z_mm']:6.3f} {d['rx_deg']:6.3f} {d['ry_deg']:6.3f} {d['rz_deg']:6.3f} "
                  f"{d['in_plane_mm']:8.3f}")
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
