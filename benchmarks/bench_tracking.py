"""Single-body tracking on the built-in phantom or on real knees: seconds per instant and accuracy.

Built-in (procedural) phantom, the default: for a single-plane (ml) and a
synchronous biplane phantom: median seconds per instant (both bones), mmTRE,
peak mTRE and success rate (mTRE < 1.5 mm) per bone, and per-DOF MAD in the
first camera's axes (x, y in-plane, z out-of-plane, rotations) of the mesh
centroid.

Real knees (``--knees``, the staple_knees set; see benchmarks/realknees.py): a
phantom per knee x motion x realism level x views, and per knee and as mean
and worst over knees: per-bone mmTRE, peak mTRE, success, optical-axis (depth)
bias and MAD and in-plane error of the bone's anatomical origin (at the knee;
first camera's axes, + = away from the source), rotation-error MAD about the
camera axes, median s per instant (both bones) and wall per instant.

    python benchmarks/bench_tracking.py [--frames 30] [--size 512] [--views ml,biplane]
        [--optimizer cmaes|ga] [--preset NAME] [--config FILE] [--keep DIR]
        [--knees LIST|all] [--motions flexion,lunge] [--realism 0,1,2] [--data DIR] [--seed 0]

Targets (issue 3, built-in phantom, 2-core machine): single-plane both bones <= 0.3 s per
instant; biplane mmTRE <= 0.3 mm, 100 % success; single plane in-plane
translation <= 0.3 mm, rotations <= 0.5 deg, success >= 95 %.
Targets (issue 14, real knees): single plane |depth bias| <= 2 mm per bone,
success >= 80 %, in-plane <= 0.3 mm, rotations <= 0.5 deg, <= 0.3 s per
instant; synchronous biplane mmTRE <= 0.3 mm per bone, 100 % success, <= 0.5 s
per instant. Nothing in single-body tracking is trained.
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

import realknees as rk  # noqa: E402

BONES = ("femur", "tibia")


def track(trial, init, cfg):
    """Single-body run of both bones through the one run path, after an untimed warm-up; (RunResult, wall s)."""
    trackers = TrackerCache()
    # warm-up (numba compilation / caches) on instant 0, not timed
    trackers.get(trial, BONES, cfg.tracking).register_instant(0, {b: init[b][0] for b in BONES})
    t0 = time.perf_counter()
    *_, res = run_trial(trial, init, cfg, bones=BONES, trackers=trackers)   # as `kneetrack track`
    assert isinstance(res, RunResult)
    return res, time.perf_counter() - t0


def run_case(root: Path, views: str, frames: int, size: int, seed: int, cfg) -> dict:
    out = root / f"{views}_{frames}_{size}_{seed}"
    if not (out / "trial" / "trial.toml").exists():
        write_phantom(out, views=views, n_frames=frames, seed=seed, image_size_px=size, overwrite=True)
    trial = load_trial(out / "trial")
    n = trial.timeline().n_instants
    truth = {b: read_tra(out / "truth" / f"{b}.tra") for b in BONES}
    init = read_init_poses(out / "init", BONES, n)
    res, wall = track(trial, init, cfg)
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


COLUMNS = ("mmTRE_mm", "peak_mm", "success_%", "depth_bias_mm", "depth_MAD_mm", "inplane_mm",
           "rx_deg", "ry_deg", "rz_deg")
WORST = {"success_%": "min", "depth_bias_mm": "abs"}
TIME_COLUMNS = ("per_instant_s", "wall_per_instant_s")


def run_real_case(d: Path, cfg) -> dict:
    """Track a real-knee phantom folder; per-bone rows of :data:`COLUMNS` and the timings."""
    trial = load_trial(d / "trial")
    n = trial.timeline().n_instants
    truth = {b: read_tra(d / "truth" / f"{b}.tra") for b in BONES}
    init = read_init_poses(d / "init", BONES, n)
    A = rk.anatomical_frames(d)
    res, wall = track(trial, init, cfg)
    if len(trial.cameras) == 1:        # the SbMBT of bench_mbmbt.py --reuse-sbmbt
        np.savez(rk.sbmbt_cache_path(d, cfg), **{b: res.poses[b] for b in BONES})
    cam = trial.camera(trial.cameras[0].name)
    secs = (res.seconds["femur"] + res.seconds["tibia"])[res.tracked()]
    out = {"n": n, "per_instant_s": float(np.median(secs)) if len(secs) else np.nan,
           "wall_per_instant_s": wall / n}
    for b in BONES:
        s = summary_tre(mtre_mm(res.poses[b], truth[b], surface_points_model_mm(trial.load_mesh(b), 2000)))
        e = rk.knee_point_errors_camera(res.poses[b], truth[b], A[b], cam)
        mad = {k: float(np.nanmean(np.abs(e[k]))) for k in ("rx_deg", "ry_deg", "rz_deg", "in_plane_mm")}
        out[b] = {"mmTRE_mm": s["mmTRE"], "peak_mm": s["peak"], "success_%": 100 * s["success_rate"],
                  "depth_bias_mm": float(np.nanmean(e["z_mm"])), "depth_MAD_mm": float(np.nanmean(np.abs(e["z_mm"]))),
                  "inplane_mm": mad["in_plane_mm"], "rx_deg": mad["rx_deg"], "ry_deg": mad["ry_deg"],
                  "rz_deg": mad["rz_deg"]}
    return out


def real_table(results: dict, title: str) -> tuple[str, dict]:
    """Per-knee rows (knee x bone), then mean and worst over knees; (text, {bone: mean row} + timings)."""
    heads = ["knee", "bone", *COLUMNS, *TIME_COLUMNS]
    rows = [heads]
    for k, r in results.items():
        for j, b in enumerate(BONES):
            t = [rk.fmt_num(r[c], 3) if j == 0 else "" for c in TIME_COLUMNS]
            rows.append([k if j == 0 else "", b, *[rk.fmt_num(r[b][c], 1 if c == "success_%" else 2)
                                                   for c in COLUMNS], *t])
    agg = {}
    for name in ("mean", "worst"):
        for j, b in enumerate(BONES):
            m, w = rk.mean_worst([r[b] for r in results.values()], WORST)
            mt, wt = rk.mean_worst([{c: r[c] for c in TIME_COLUMNS} for r in results.values()], {})
            row, trow = (m, mt) if name == "mean" else (w, wt)
            agg[(name, b)] = {**row, **trow}
            t = [rk.fmt_num(trow[c], 3) if j == 0 else "" for c in TIME_COLUMNS]
            rows.append([f"{name}" if j == 0 else "", b, *[rk.fmt_num(row[c], 1 if c == "success_%" else 2)
                                                           for c in COLUMNS], *t])
    return rk.text_table(rows, title), agg


def target_line(views: str, agg: dict) -> str:
    """Issue-14 targets against the mean and the worst row."""
    def check(row_name):
        bad = []
        for b in BONES:
            r = agg[(row_name, b)]
            if views == "ml":
                tests = [("|depth bias|<=2", abs(r["depth_bias_mm"]) <= 2.0), ("success>=80%", r["success_%"] >= 80),
                         ("in-plane<=0.3", r["inplane_mm"] <= 0.3),
                         ("rot<=0.5", max(r["rx_deg"], r["ry_deg"], r["rz_deg"]) <= 0.5)]
            else:
                tests = [("mmTRE<=0.3", r["mmTRE_mm"] <= 0.3), ("success=100%", r["success_%"] >= 100.0)]
            bad += [f"{b} {name}" for name, ok in tests if not ok]
        lim = 0.3 if views == "ml" else 0.5
        if not agg[(row_name, "femur")]["per_instant_s"] <= lim:
            bad.append(f"s per instant<={lim}")
        return "met" if not bad else "missed: " + ", ".join(bad)
    return f"targets (issue 14, {views}): mean {check('mean')}; worst {check('worst')}"


def real_main(a, cfg) -> int:
    """The real-knee benchmark (``--knees``)."""
    data = Path(a.data)
    knees = rk.available_knees(rk.parse_knees(a.knees), data)
    if not knees:
        print("no real knee to bench")
        return 0
    views = rk.parse_list(a.views, "views", ("ml", "biplane"))
    motions = rk.parse_list(a.motions or "flexion,lunge", "motions", ("flexion", "lunge"))
    levels = rk.parse_realism(a.realism)
    root = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="kt_bench_real_"))
    root.mkdir(parents=True, exist_ok=True)
    extra = rk.image_lines(views, a.size, a.frames, levels) + [
        f"run: single-body tracking (core.runs.pipeline.run_trial, method 'single'), optimiser "
        f"{cfg.tracking.optimizer}, config {' + '.join(Path(x).name for x in cfg.sources)}; initial guess at instant 0 "
        "only (3 mm / 3 deg off the truth); nothing trained",
        "errors: mTRE over 2000 surface points; depth = optical axis of cam1 (+ = away from the source), in-plane and "
        "rotations (MAD about cam1's axes) at each bone's anatomical origin; success = mTRE < 1.5 mm; "
        "per_instant_s = median over instants of the sum of both bones' times (they run in parallel, so it can "
        "exceed the wall), wall_per_instant_s = run wall / instants",
        f"phantoms cached in {root}"]
    print(rk.header("bench_tracking: single-body tracking on real knees", data, knees, extra), flush=True)
    summary = {}
    for v in views:
        for motion in motions:
            for level, ct, lab in rk.realism_ct_cases(levels, a.ct):
                results = {}
                for k in knees:
                    spec = rk.PhantomSpec(k, v, motion, level, a.frames, a.size, a.seed, ct=ct)
                    d, gen_s = rk.ensure_phantom(root, spec, data)
                    t0 = time.perf_counter()
                    results[k] = run_real_case(d, cfg)
                    r = results[k]
                    print(f"  {k} {v} {motion} {lab}: "
                          + (f"phantom {gen_s:.0f} s, " if gen_s else "phantom cached, ")
                          + f"max flexion step {rk.max_flexion_step_deg(d):.1f} deg per instant, "
                          + f"tracked in {time.perf_counter() - t0:.0f} s; mmTRE femur {r['femur']['mmTRE_mm']:.2f} "
                          f"tibia {r['tibia']['mmTRE_mm']:.2f} mm; depth bias femur {r['femur']['depth_bias_mm']:+.2f} "
                          f"tibia {r['tibia']['depth_bias_mm']:+.2f} mm", flush=True)
                text, agg = real_table(results, f"\n== {v}, {motion}, {lab}: {a.frames} frames at "
                                                f"{a.size}^2, {len(knees)} knee(s)")
                print(text)
                print(target_line(v, agg), flush=True)
                summary[(v, motion, lab)] = agg
    if len(summary) > 1:
        rows = [["views", "motion", "realism", "bone", *COLUMNS, "per_instant_s"]]
        for (v, motion, lab), agg in summary.items():
            for b in BONES:
                m = agg[("mean", b)]
                rows.append([v, motion, lab.replace("realism ", ""), b, *[rk.fmt_num(m[c], 1 if c == "success_%" else 2)
                                                          for c in COLUMNS], rk.fmt_num(m["per_instant_s"], 3)])
        print()
        print(rk.text_table(rows, "sweep summary: mean over knees"))
    print(f"\nload average after: {os.getloadavg()[0]:.2f}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--views", default="ml,biplane")
    ap.add_argument("--seed", type=int, default=0, help="phantom seed (texture, noise, initial-guess offsets)")
    ap.add_argument("--optimizer", default=None, choices=["cmaes", "ga"])
    ap.add_argument("--config", default=None, help="TOML over the defaults (as kneetrack track --config)")
    ap.add_argument("--preset", default=None, help="packaged preset (quick | normal | thorough)")
    ap.add_argument("--keep", default=None, help="folder to cache generated phantoms (real knees: keyed by every parameter)")
    ap.add_argument("--motions", default=None, help="real knees: phantom motions (default flexion,lunge)")
    rk.add_real_knee_options(ap)
    a = ap.parse_args(argv)
    cfg = load_run_config(a.config, preset=a.preset, optimizer=a.optimizer)
    rk.refuse_real_only(a, ("motions", "realism", "ct"))
    if a.knees:
        return real_main(a, cfg)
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
