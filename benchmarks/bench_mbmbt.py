"""SbMBT vs MbMBT on single-plane phantoms: the papers' Tables 1-3 layout.

For each knee shape (default shape + ``KneeShape.random(seed)``) and motion
('flexion' = isolated flexion, 'lunge' = more rotation and translation), a
mediolateral single-plane phantom is generated and tracked with SbMBT (the
tracking default, ``tracking.single_view_levels``) and with MbMBT, whose
step 1 is a lighter single-body tracking (``mbmbt.step1_levels``; its table is
printed too). Tibiofemoral Grood–Suntay kinematics of both methods are compared
with the planted truth, using the phantom's true anatomical frames so that
only tracking error is measured. Printed per motion: mean ± SD over trials of
MAD, bias, precision (SD of differences) and R² for the six components, the
Wilcoxon signed-rank p-value of SbMBT vs MbMBT precision across all trials,
the medial/lateral precision improvement, and seconds per instant (median).
The ratio model is the shipped one, trained on phantom subjects of other
shapes (seeds 1101-1106), so every benchmark subject is left out.

    python benchmarks/bench_mbmbt.py [--shapes 3] [--frames 30] [--size 512] [--keep DIR]
        [--contact seated|prescribed] [--config FILE] [--reuse-sbmbt]

Phantom contact: 'prescribed' (default) plants all six components of the
profile independently (the lunge then lifts the lateral condyle by up to
1.5 mm); 'seated' solves each instant's proximal translation and adduction so
that both condyles keep their extension gap, as in a loaded knee. Measured:
the lunge's MbMBT medial precision is about the same with both (0.82 / 0.89 mm,
measured with tracking.single_view_levels as step 1):
its error comes from the knee model's shift S, which grows to 2-3 mm at the
true poses of either lunge (internal rotation swings the condyles off the
plateau tubes' axes) while Eq. 1 drives it to 0.

After each motion's tables, the precision an estimate would have if it were
the planted curve's best cubic in flexion: the floor of what the knee-model
terms can represent (see :func:`flexion_floor`). The profiles plant a
medial/lateral translation of 0.5 mm (flexion) / 1.0 mm (lunge) x sin(2 pi s),
different going down and coming up, so that floor is about 0.35 / 0.7 mm.

Targets (issue 5): MbMBT precision <= 0.5 mm / 0.5 deg in all six components;
medial/lateral MAD <= 1.0 mm and precision >= 65 % better than SbMBT;
<= 0.5 s per instant for the whole three-step method.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.threads import limit_blas_threads  # noqa: E402

limit_blas_threads()

from core.runs.config import load_run_config  # noqa: E402
from core.analysis.evaluation import agreement_table, aggregate_tables, compare_methods, format_table  # noqa: E402
from core.io.tra import read_tra  # noqa: E402
from core.io.trial import load_trial  # noqa: E402
from core.knee.kinematics import JC_NAMES, grood_suntay  # noqa: E402
from core.phantom import write_phantom  # noqa: E402
from core.phantom.shapes import KneeShape  # noqa: E402
from core.runs.pipeline import RunResult, read_init_poses, run_trial  # noqa: E402


def joint(Tf, Tt, A, side):
    J = grood_suntay(Tf, Tt, A["femur"], A["tibia"], side)
    return {n: np.asarray(getattr(J, n), float) for n in JC_NAMES}


def run_one(method: str, trial, init, cfg) -> RunResult:
    """A run of ``method`` over the whole trial through the one run path (core.runs.pipeline.run_trial)."""
    *_, res = run_trial(trial, init, cfg, method=method, bones=["femur", "tibia"])
    return res


def bench_case(root: Path, k: int, motion: str, frames: int, size: int, cfg,
               contact: str = "prescribed", reuse_sbmbt: bool = False) -> dict:
    shape = KneeShape() if k == 0 else KneeShape.random(k)
    d = root / (f"shape{k}_{motion}_{frames}_{size}" + ("" if contact == "prescribed" else f"_{contact}"))
    if not (d / "trial" / "trial.toml").exists():
        write_phantom(d, views="ml", n_frames=frames, seed=k, image_size_px=size, shape=shape,
                      motion=motion, contact=contact, overwrite=True)
    trial = load_trial(d / "trial")
    n = trial.timeline().n_instants
    init = read_init_poses(d / "init", ["femur", "tibia"], n)
    t0 = time.perf_counter()
    res = run_one("mbmbt", trial, init, cfg)
    poses, secs, steps = res.poses, res.seconds, res.steps
    wall = time.perf_counter() - t0
    np.savez(d / "mbmbt_last.npz", **{f"{k}_{b}": P[b] for k, P in (("final", poses), ("step1", steps["step1"]),
                                                                   ("step2", steps["step2"])) for b in P})
    Tsb = sbmbt_poses(d, trial, init, cfg, reuse_sbmbt)
    sh = tomllib.loads((d / "truth" / "shape.toml").read_text())
    A = {b: np.array(sh["anatomical_frames"][b], float).reshape(4, 4) for b in ("femur", "tibia")}
    Ttrue = {b: read_tra(d / "truth" / f"{b}.tra") for b in ("femur", "tibia")}
    ref = joint(Ttrue["femur"], Ttrue["tibia"], A, trial.side)
    sb = joint(Tsb["femur"], Tsb["tibia"], A, trial.side)
    s1 = joint(steps["step1"]["femur"], steps["step1"]["tibia"], A, trial.side)
    mb = joint(poses["femur"], poses["tibia"], A, trial.side)
    per_instant = secs["femur"] + secs["tibia"]
    cam = trial.camera(trial.cameras[0].name)
    depth = {name: {b: depth_error_mm(P[b], Ttrue[b], A[b], cam) for b in ("femur", "tibia")}
             for name, P in (("SbMBT", Tsb), ("step 1", steps["step1"]), ("MbMBT", poses))}
    return {"sb": agreement_table(sb, ref), "step1": agreement_table(s1, ref), "mb": agreement_table(mb, ref),
            "floor": flexion_floor(ref), "depth": depth,
            "s_per_instant": float(np.median(per_instant)), "wall_per_instant": wall / n}


def sbmbt_poses(d: Path, trial, init, cfg, reuse: bool) -> dict:
    """SbMBT: single-body tracking with the tracking config (``tracking.single_view_levels``).

    Saved in ``d`` per tracking config (``sbmbt_<hash>.npz``); with ``reuse``
    a saved run is read back, so MbMBT variants are compared with one SbMBT
    run (valid only while the tracking code is unchanged).
    """
    import hashlib
    key = hashlib.sha1(repr(cfg.tracking).encode()).hexdigest()[:12]
    cache = d / f"sbmbt_{key}.npz"
    if reuse and cache.exists():
        z = np.load(cache)
        return {b: z[b] for b in ("femur", "tibia")}
    out = run_one("single", trial, init, cfg).poses
    np.savez(cache, **out)
    return out


def depth_error_mm(T_est: np.ndarray, T_true: np.ndarray, A: np.ndarray, cam) -> float:
    """Median |error| (mm) along the camera's optical axis of the bone's ACS origin (at the knee)."""
    o = A[:3, 3]
    e = np.array([cam.R @ (Te[:3, :3] @ o + Te[:3, 3] - Tt[:3, :3] @ o - Tt[:3, 3]) for Te, Tt in zip(T_est, T_true)])
    return float(np.median(np.abs(e[:, 2])))


def flexion_floor(ref: dict) -> dict:
    """Per component: SD of the planted curve about its best cubic in flexion.

    Step 3's knee-model term pulls each ligament length and S_V towards a cubic
    in flexion (Eq. 3), and step 2's Eq. 1 fixes the tibia's depth from the
    model alone. What the planted motion does beyond a function of flexion
    (the same flexion going down and coming up with a different
    medial/lateral translation) only the single-plane image can recover, and it
    resolves depth poorly: an estimate equal to that best cubic would have this
    precision.
    """
    th = ref["flexion_deg"]
    out = {}
    for c in JC_NAMES:
        if c == "flexion_deg":
            continue
        y = ref[c]
        out[c] = float(np.std(y - np.polyval(np.polyfit(th, y, 3), th), ddof=1))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", type=int, default=3)
    ap.add_argument("--motions", default="flexion,lunge")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--config", default=None, help="TOML over the defaults (as kneetrack track --config)")
    ap.add_argument("--preset", default=None, help="packaged preset (quick | normal | thorough)")
    ap.add_argument("--keep", default=None, help="folder to cache generated phantoms")
    ap.add_argument("--contact", choices=("prescribed", "seated"), default="prescribed",
                    help="phantom joint contact: prescribed (all six components as the profile says, "
                         "default; the lunge lifts a condyle) or seated (both condyles keep their gap)")
    ap.add_argument("--reuse-sbmbt", action="store_true",
                    help="read SbMBT poses saved by an earlier run in --keep (same tracking config and code)")
    a = ap.parse_args(argv)
    cfg = load_run_config(a.config, preset=a.preset)
    root = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="kt_mbmbt_"))
    root.mkdir(parents=True, exist_ok=True)
    print(f"phantoms ({a.contact} contact) in {root}; load average {os.getloadavg()[0]:.2f} (2 cores)")
    all_sb, all_mb, secs = [], [], []
    for motion in a.motions.split(","):
        sb, s1, mb, floors, depths = [], [], [], [], []
        for k in range(a.shapes):
            r = bench_case(root, k, motion, a.frames, a.size, cfg, contact=a.contact,
                          reuse_sbmbt=a.reuse_sbmbt)
            sb.append(r["sb"])
            s1.append(r["step1"])
            mb.append(r["mb"])
            floors.append(r["floor"])
            depths.append(r["depth"])
            secs.append(r["wall_per_instant"])
            print(f"  {motion} shape {k}: {r['wall_per_instant']:.2f} s per instant (3 steps, wall); "
                  f"medial precision SbMBT {r['sb']['medial_mm']['precision']:.2f} -> "
                  f"MbMBT {r['mb']['medial_mm']['precision']:.2f} mm; MbMBT precision "
                  + " ".join(f"{r['mb'][c]['precision']:.2f}" for c in JC_NAMES), flush=True)
        all_sb += sb
        all_mb += mb
        for name, tabs in (("SbMBT", sb), ("MbMBT step 1", s1), ("MbMBT", mb)):
            print()
            print(format_table(aggregate_tables(tabs), title=f"{motion}: {name} (mean ± SD over {len(tabs)} trials)"))
        print(f"{motion}: absolute depth error (median |error| along the optical axis at the knee, mm; "
              "mean over trials; the kinematics above depend on the relative pose only):")
        print("  " + "; ".join(f"{name} femur {np.mean([x[name]['femur'] for x in depths]):.2f} tibia "
                               f"{np.mean([x[name]['tibia'] for x in depths]):.2f}" for name in depths[0]))
        print(f"{motion}: precision of the best cubic in flexion of the planted curve (mean over trials):")
        print("  " + ", ".join(f"{c} {np.mean([f[c] for f in floors]):.2f}" for c in floors[0]))
    print()
    cmp_ = compare_methods(all_sb, all_mb, metric="precision")
    print(f"Wilcoxon signed-rank, precision SbMBT vs MbMBT over {len(all_sb)} trials:")
    for c in JC_NAMES:
        p = cmp_[c]["p_value"] if isinstance(cmp_[c], dict) else cmp_[c]
        print(f"  {c:24s} p = {p:.4f}")
    ps = np.array([t["medial_mm"]["precision"] for t in all_sb])
    pm = np.array([t["medial_mm"]["precision"] for t in all_mb])
    print(f"medial/lateral precision: SbMBT {ps.mean():.2f} mm -> MbMBT {pm.mean():.2f} mm "
          f"({100 * (1 - pm.mean() / ps.mean()):.0f} % better); MAD MbMBT "
          f"{np.mean([t['medial_mm']['MAD'] for t in all_mb]):.2f} mm")
    print(f"seconds per instant, three steps (wall, with the knee model and helper start): median "
          f"{np.median(secs):.2f} (over trials)")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
