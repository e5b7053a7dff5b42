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
        [--contact seated|prescribed] [--config FILE] [--preset NAME] [--reuse-sbmbt]
        [--knees LIST|all] [--motions flexion,lunge] [--realism 0,1,2] [--data DIR] [--seed 0]

Real knees (``--knees``, the staple_knees set; see benchmarks/realknees.py):
one mediolateral phantom per knee x motion x realism level, built from the
knee's meshes; kinematics in the automatic anatomical frames that
truth/shape.toml records (applied to the truth and to the estimates alike).
Printed per knee: SbMBT and MbMBT MAD / bias / precision / R² side by side
per Grood–Suntay component; then per knee the medial/lateral (L/M) precision
improvement, the bones' absolute depth bias (mean signed error along the
optical axis at each bone's anatomical origin, SbMBT / step 1 / MbMBT) and s
per instant; then mean ± SD and worst over knees, and the issue-14 targets on
the worst knee. The header says what the ratio model and the knee template
were trained on and whether that is leave-one-subject-out for the tested
subjects (today: procedural phantoms, so every tested subject is left out).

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
from core.knee.model import default_ratio_model, knee_model_for_trial  # noqa: E402
from core.registration.mbmbt import KneeTerms, eq1_mm2, predict_target_lengths  # noqa: E402
from core.phantom import write_phantom  # noqa: E402
from core.phantom.shapes import KneeShape  # noqa: E402
from core.runs.pipeline import RunResult, read_init_poses, run_trial  # noqa: E402

import realknees as rk  # noqa: E402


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
    return evaluate_case(d, cfg, reuse_sbmbt)


def evaluate_case(d: Path, cfg, reuse_sbmbt: bool = False) -> dict:
    """SbMBT and MbMBT on the phantom folder ``d``, kinematics in its truth/shape.toml anatomical frames.

    Returns agreement tables ('sb', 'step1', 'mb'), the flexion floor, depth
    errors per method and bone ('depth': median |error|, 'depth_bias': mean
    signed error, + = away from the source; at the bone's anatomical origin)
    and seconds per instant ('s_per_instant': median of the three steps' time,
    'wall_per_instant').
    """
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
    methods = (("SbMBT", Tsb), ("step 1", steps["step1"]), ("MbMBT", poses))
    depth = {name: {b: depth_error_mm(P[b], Ttrue[b], A[b], cam) for b in ("femur", "tibia")} for name, P in methods}
    bias = {name: {b: depth_bias_mm(P[b], Ttrue[b], A[b], cam) for b in ("femur", "tibia")} for name, P in methods}
    return {"sb": agreement_table(sb, ref), "step1": agreement_table(s1, ref), "mb": agreement_table(mb, ref),
            "floor": flexion_floor(ref), "depth": depth, "depth_bias": bias,
            "model_floor": knee_model_floor_mm(trial, Ttrue, cam, cfg.mbmbt.contact_weight),
            "s_per_instant": float(np.nanmedian(per_instant)), "wall_per_instant": wall / n}


def sbmbt_poses(d: Path, trial, init, cfg, reuse: bool) -> dict:
    """SbMBT: single-body tracking with the tracking config (``tracking.single_view_levels``).

    Saved in ``d`` per tracking config (:func:`realknees.sbmbt_cache_path`; bench_tracking.py
    writes it too for single-plane real knees); with ``reuse`` a saved run is read back, so
    MbMBT variants are compared with one SbMBT run (valid only while the tracking code is unchanged).
    """
    cache = rk.sbmbt_cache_path(d, cfg)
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


def depth_bias_mm(T_est: np.ndarray, T_true: np.ndarray, A: np.ndarray, cam) -> float:
    """Mean signed error (mm) along the camera's optical axis of the bone's ACS origin (+ = away from the source)."""
    return float(np.nanmean(rk.knee_point_errors_camera(T_est, T_true, A, cam)["z_mm"]))


def knee_model_floor_mm(trial, Ttrue: dict, cam, contact_weight: float, half_range_mm: float = 10.0,
                        step_mm: float = 0.1) -> dict:
    """Where the knee model alone puts the tibia's depth, given perfect images: MbMBT's floor.

    At every true pose, the tibia is moved relative to the femur along the camera's
    optical axis (the one translation step 2 leaves to the model) to the minimum of
    Eq. 1 (squared ligament-length errors against MbMBT's own targets, from perfect
    step-1 poses, plus the contact shifts S times a weight), within +/-
    ``half_range_mm``: 'paper' with weight 1, 'configured' with ``contact_weight``
    (``mbmbt.contact_weight``). Returns per variant the mean signed and the median /
    max absolute shift (mm): what step 2 adds to the L/M error even when step 1 and
    the images are exact.
    """
    terms = KneeTerms(knee_model_for_trial(trial))
    Tf, Tt = Ttrue["femur"], Ttrue["tibia"]
    T_ft = np.array([np.linalg.inv(f) @ t for f, t in zip(Tf, Tt)])
    L_target = predict_target_lengths(terms, default_ratio_model(), T_ft)
    axis_world = cam.optical_axis_world
    z_mm = np.arange(-half_range_mm, half_range_mm + 0.5 * step_mm, step_mm)
    out = {}
    for name, w in (("paper", 1.0), ("configured", float(contact_weight))):
        shifts = []
        for f, T, L_t in zip(Tf, T_ft, L_target):
            axis_femur = f[:3, :3].T @ axis_world
            cost = []
            for z in z_mm:
                Tz = T.copy()
                Tz[:3, 3] += z * axis_femur
                cost.append(eq1_mm2(terms, Tz, L_t, w))
            shifts.append(z_mm[int(np.argmin(cost))])
        shifts = np.array(shifts)
        out[name] = {"mean": float(np.mean(shifts)), "median_abs": float(np.median(np.abs(shifts))),
                     "max_abs": float(np.max(np.abs(shifts)))}
    return out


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


METRICS = ("MAD", "bias", "precision", "R2")


def side_by_side(tables: dict, title: str) -> str:
    """One row per Grood-Suntay component, MAD / bias / precision / R2 of each method side by side.

    ``tables``: method -> {component: {metric: value or (mean, sd)}}.
    """
    heads = ["component"] + [f"{m} {x.replace('R2', 'R²')}" for m in tables for x in METRICS]
    rows = [heads]
    for c in JC_NAMES:
        rows.append([c] + [rk.fmt_num(t[c][x], 3 if x == "R2" else 2) for t in tables.values() for x in METRICS])
    return rk.text_table(rows, title)


def worst_table(tabs: list) -> dict:
    """Per component the worst over trials: max MAD, signed bias of largest magnitude, max precision, min R2."""
    how = {"MAD": "max", "bias": "abs", "precision": "max", "R2": "min"}
    return {c: rk.mean_worst([{x: t[c][x] for x in METRICS} for t in tabs], how)[1] for c in JC_NAMES}


def lm_improvement_pct(sb: dict, mb: dict) -> float:
    """Medial/lateral precision improvement of MbMBT over SbMBT, %."""
    return 100.0 * (1.0 - mb["medial_mm"]["precision"] / sb["medial_mm"]["precision"])


def real_main(a, cfg) -> int:
    """The real-knee benchmark (``--knees``): SbMBT vs MbMBT per knee, mean and worst over knees."""
    data = Path(a.data)
    knees = rk.available_knees(rk.parse_knees(a.knees), data)
    if not knees:
        print("no real knee to bench")
        return 0
    motions = rk.parse_list(a.motions, "motions", ("flexion", "lunge"))
    levels = rk.parse_realism(a.realism)
    root = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="kt_mbmbt_real_"))
    root.mkdir(parents=True, exist_ok=True)
    train, loso = rk.training_lines(knees)
    extra = rk.image_lines(["ml"], a.size, a.frames, levels) + [
        f"run: core.runs.pipeline.run_trial, method 'single' (SbMBT, tracking config) and 'mbmbt' (three steps); "
        f"config {' + '.join(Path(x).name for x in cfg.sources)}; initial guess at instant 0 only (3 mm / 3 deg)",
        "kinematics: Grood-Suntay in the automatic anatomical frames of each knee (truth/shape.toml), for truth and "
        "estimates; precision = SD of differences; depth = mean signed error along the optical axis at each bone's "
        "anatomical origin (+ = away from the source); s per instant = median over instants (three steps), "
        "wall = run wall / instants",
        "model floor: at the true poses, the tibia's shift along the optical axis relative to the femur that "
        "minimises Eq. 1 (knee_model_floor_mm) with MbMBT's own targets from perfect step-1 poses: with the "
        "contact shifts (paper) and with mbmbt.contact_weight (configured); mean signed / max |z|, mm",
        *train, f"phantoms cached in {root}"]
    print(rk.header("bench_mbmbt: SbMBT vs MbMBT on real knees (single plane)", data, knees, extra), flush=True)
    all_sb, all_mb, walls, per_inst = [], [], [], []
    for motion in motions:
        for level, ct, lab in rk.realism_ct_cases(levels, a.ct):
            res = {}
            for k in knees:
                spec = rk.PhantomSpec(k, "ml", motion, level, a.frames, a.size, a.seed, ct=ct, contact=a.contact)
                d, gen_s = rk.ensure_phantom(root, spec, data)
                t0 = time.perf_counter()
                r = res[k] = evaluate_case(d, cfg, a.reuse_sbmbt)
                print(f"  {k} {motion} {lab}: " + (f"phantom {gen_s:.0f} s, " if gen_s else
                                                               "phantom cached, ")
                      + f"max flexion step {rk.max_flexion_step_deg(d):.1f} deg per instant, "
                      + f"SbMBT + MbMBT in {time.perf_counter() - t0:.0f} s; L/M precision SbMBT "
                      f"{r['sb']['medial_mm']['precision']:.2f} -> MbMBT {r['mb']['medial_mm']['precision']:.2f} mm",
                      flush=True)
            group = f"{motion}, {lab}, {a.frames} frames at {a.size}^2"
            for k, r in res.items():
                print()
                print(side_by_side({"SbMBT": r["sb"], "MbMBT": r["mb"]}, f"{k} ({group})"))
            rows = [["knee", "L/M prec SbMBT", "L/M prec MbMBT", "L/M improv %", "L/M MAD MbMBT",
                     "model floor mean/max |z| (paper Eq. 1; configured)",
                     "depth bias femur Sb/step1/Mb", "depth bias tibia Sb/step1/Mb", "per_instant_s",
                     "wall_per_instant_s"]]
            for k, r in res.items():
                db = r["depth_bias"]
                rows.append([k, rk.fmt_num(r["sb"]["medial_mm"]["precision"]),
                             rk.fmt_num(r["mb"]["medial_mm"]["precision"]),
                             rk.fmt_num(lm_improvement_pct(r["sb"], r["mb"]), 0),
                             rk.fmt_num(r["mb"]["medial_mm"]["MAD"]),
                             "; ".join(f"{rk.fmt_num(r['model_floor'][v]['mean'])}/{rk.fmt_num(r['model_floor'][v]['max_abs'])}"
                                       for v in ("paper", "configured")),
                             *["/".join(rk.fmt_num(db[m][b]) for m in ("SbMBT", "step 1", "MbMBT"))
                               for b in ("femur", "tibia")],
                             rk.fmt_num(r["s_per_instant"], 3), rk.fmt_num(r["wall_per_instant"], 3)])
            sb = [r["sb"] for r in res.values()]
            mb = [r["mb"] for r in res.values()]
            ps = np.mean([t["medial_mm"]["precision"] for t in sb])
            pm = np.mean([t["medial_mm"]["precision"] for t in mb])
            imp = [lm_improvement_pct(x, y) for x, y in zip(sb, mb)]
            db_mean = {m: {b: np.mean([r["depth_bias"][m][b] for r in res.values()]) for b in ("femur", "tibia")}
                       for m in ("SbMBT", "step 1", "MbMBT")}
            db_worst = {m: {b: rk.mean_worst([{"x": r["depth_bias"][m][b]} for r in res.values()], {"x": "abs"})[1]["x"]
                            for b in ("femur", "tibia")} for m in ("SbMBT", "step 1", "MbMBT")}
            si = [r["s_per_instant"] for r in res.values()]
            wi = [r["wall_per_instant"] for r in res.values()]
            rows.append(["mean (median for s)", rk.fmt_num(ps), rk.fmt_num(pm), rk.fmt_num(100 * (1 - pm / ps), 0),
                         rk.fmt_num(np.mean([t["medial_mm"]["MAD"] for t in mb])),
                         "; ".join(f"{rk.fmt_num(np.mean([r['model_floor'][v]['mean'] for r in res.values()]))}/"
                                   f"{rk.fmt_num(max(r['model_floor'][v]['max_abs'] for r in res.values()))}"
                                   for v in ("paper", "configured")),
                         *["/".join(rk.fmt_num(db_mean[m][b]) for m in db_mean) for b in ("femur", "tibia")],
                         rk.fmt_num(np.median(si), 3), rk.fmt_num(np.median(wi), 3)])
            rows.append(["worst", rk.fmt_num(max(t["medial_mm"]["precision"] for t in sb)),
                         rk.fmt_num(max(t["medial_mm"]["precision"] for t in mb)), rk.fmt_num(min(imp), 0),
                         rk.fmt_num(max(t["medial_mm"]["MAD"] for t in mb)), "",
                         *["/".join(rk.fmt_num(db_worst[m][b]) for m in db_worst) for b in ("femur", "tibia")],
                         rk.fmt_num(max(si), 3), rk.fmt_num(max(wi), 3)])
            print()
            print(rk.text_table(rows, f"{group}: per knee (L/M = medial_mm; improvement of the precision, %)"))
            print()
            print(side_by_side({"SbMBT": aggregate_tables(sb), "MbMBT": aggregate_tables(mb)},
                               f"{group}: mean ± SD over {len(sb)} knee(s)"))
            print()
            print(side_by_side({"SbMBT": worst_table(sb), "MbMBT": worst_table(mb)},
                               f"{group}: worst over {len(sb)} knee(s) (max MAD, largest |bias|, max precision, "
                               "min R²)"))
            floors = [r["floor"] for r in res.values()]
            print(f"{group}: precision of the planted curve's best cubic in flexion (mean over knees): "
                  + ", ".join(f"{c} {np.mean([f[c] for f in floors]):.2f}" for c in floors[0]))
            prec = max(t[c]["precision"] for t in mb for c in JC_NAMES)
            lm_mad = max(t["medial_mm"]["MAD"] for t in mb)
            dmax = max(abs(db_worst["MbMBT"][b]) for b in ("femur", "tibia"))
            print(f"targets (issue 14, worst knee): precision <= 0.5 in all six: {prec:.2f}; L/M MAD <= 1.0 mm: "
                  f"{lm_mad:.2f}; L/M precision >= 65 % better: {min(imp):.0f} %; |depth bias| <= 1.5 mm: "
                  f"{dmax:.2f}; <= 0.5 s per instant: {max(si):.2f}", flush=True)
            all_sb += sb
            all_mb += mb
            walls += wi
            per_inst += si
    print()
    if len(all_sb) >= 2:
        cmp_ = compare_methods(all_sb, all_mb, metric="precision")
        print(f"Wilcoxon signed-rank, precision SbMBT vs MbMBT over {len(all_sb)} trials (knee x motion x realism):")
        for c in JC_NAMES:
            print(f"  {c:24s} p = {cmp_[c]['p_value']:.4f}  (mean {cmp_[c]['mean_a']:.2f} -> "
                  f"{cmp_[c]['mean_b']:.2f})")
    else:
        print("Wilcoxon signed-rank test skipped: one trial")
    ps = np.mean([t["medial_mm"]["precision"] for t in all_sb])
    pm = np.mean([t["medial_mm"]["precision"] for t in all_mb])
    print(f"medial/lateral precision over all trials: SbMBT {ps:.2f} mm -> MbMBT {pm:.2f} mm "
          f"({100 * (1 - pm / ps):.0f} % better)")
    print(f"seconds per instant, three steps: median {np.median(per_inst):.2f} (wall {np.median(walls):.2f}) "
          "over trials")
    if not loso:
        print("WARNING: the ratio model was trained on tested subjects (see the header): not leave-one-subject-out")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shapes", type=int, default=3)
    ap.add_argument("--motions", default="flexion,lunge")
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--size", type=int, default=512)
    ap.add_argument("--config", default=None, help="TOML over the defaults (as kneetrack track --config)")
    ap.add_argument("--preset", default=None, help="packaged preset (quick | normal | thorough)")
    ap.add_argument("--keep", default=None, help="folder to cache generated phantoms (real knees: keyed by every parameter)")
    ap.add_argument("--contact", choices=("prescribed", "seated"), default="prescribed",
                    help="phantom joint contact: prescribed (all six components as the profile says, "
                         "default; the lunge lifts a condyle) or seated (both condyles keep their gap)")
    ap.add_argument("--reuse-sbmbt", action="store_true",
                    help="read SbMBT poses saved by an earlier run in --keep (same tracking config and code)")
    ap.add_argument("--seed", type=int, default=0, help="real knees: phantom seed (texture, noise, initial guesses)")
    rk.add_real_knee_options(ap)
    a = ap.parse_args(argv)
    cfg = load_run_config(a.config, preset=a.preset)
    rk.refuse_real_only(a, ("realism", "ct"))
    if a.knees:
        return real_main(a, cfg)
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
