"""Single-plane depth bias of the similarity itself: where its peak along the viewing ray sits at the true pose.

    python benchmarks/bench_depth_bias.py [--knees TLEM2_CT_r,MC22_l,JIA_MRI_r,ICL_MRI_r] [--ct same,air,soft]
        [--realism 0,1,2] [--models thr150,auto+sharpen0,auto,auto+sharpen2] [--size 384] [--keep DIR]

For each real knee (``../shared/data/staple_knees``, CC BY-NC: benchmarks only) x CT mode x
realism level, a 4-instant mediolateral flexion phantom is made (``benchmarks/realknees.py``;
``--ct``: 'same' = the radiographs are rendered from the CT itself, 'air' / 'soft' = from a
0.4 mm anatomy while the CT is 0.8 mm with a 0.6-voxel PSF, its background air (segmented /
masked) or 40 HU (an unmasked crop)). At instants 0 and 1, each bone is moved along the
camera's optical axis by -8..+8 mm (1 mm steps) from its true pose and scored with the
tracking similarity (gradient correlation, full resolution, ray-marched DRR); the vertex of a
parabola through the best five scores is the similarity's depth peak. Its offset from the truth
(+ = away from the source) is the depth bias single-plane tracking cannot avoid, whatever the
optimiser: no tracking is run.

DRR bone models (``core.render.drr.DrrBone.from_volume``): ``thr150`` (HU >= 150, mu itself: the
old default), ``auto`` (the default: excess over the volume's background, after an unsharp mask
of gain ``AUTO_SHARPEN`` = 1, sigma 1 voxel), ``auto+sharpenK`` (the same with gain K; 0 = none).
Printed: per case and model the femur / tibia peaks (mean of the two instants), then per model the
mean, mean |.| and worst |.| over cases, per bone.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.threads import limit_blas_threads  # noqa: E402

limit_blas_threads()

import realknees as rk  # noqa: E402

BONES = ("femur", "tibia")
OFFSETS_MM = np.arange(-8.0, 8.01, 1.0)


def model_options(name: str) -> dict:
    """DrrBone.from_volume keyword arguments of a model name."""
    if name == "thr150":
        return dict(threshold_hu=150.0)
    if name == "auto":
        return dict(threshold_hu="auto")          # sharpen = AUTO_SHARPEN
    if name.startswith("auto+sharpen"):
        return dict(threshold_hu="auto", sharpen=float(name[len("auto+sharpen"):]))
    raise SystemExit(f"--models: unknown model {name!r} (thr150, auto, auto+sharpenK)")


def depth_peak_mm(tracker, bone: str, T_true: np.ndarray, index: int, axis: np.ndarray) -> float:
    """Offset (mm, along ``axis``) of the similarity's parabolic peak from ``T_true``."""
    sc = []
    for o in OFFSETS_MM:
        T = T_true.copy()
        T[:3, 3] += o * axis
        sc.append(tracker.similarity(bone, T, index, scale=1.0, method="raymarch"))
    sc = np.array(sc)
    k = int(np.argmax(sc))
    lo, hi = max(k - 2, 0), min(k + 3, len(sc))
    a, b, _ = np.polyfit(OFFSETS_MM[lo:hi], sc[lo:hi], 2)
    return float(-b / (2 * a)) if a < 0 and lo < k < hi - 1 else float(OFFSETS_MM[k])


def case_peaks(d: Path, models: list[str], cfg) -> dict:
    """``{model: {bone: mean peak (mm)}}`` for one phantom folder."""
    from core.io.tra import read_tra
    from core.io.trial import load_trial
    from core.render.drr import DrrBone
    from core.registration.tracking import Tracker
    trial = load_trial(d / "trial")
    axis = np.asarray(trial.camera(trial.cameras[0].name).optical_axis_world, float)
    out = {m: {} for m in models}
    for bone in BONES:
        T = read_tra(d / "truth" / f"{bone}.tra")
        tr = Tracker(trial, [bone], cfg)
        vol = trial.load_volume(bone)
        for m in models:
            tr.drr_bones[bone] = DrrBone.from_volume(vol, **model_options(m))
            out[m][bone] = float(np.mean([depth_peak_mm(tr, bone, T[i], i, axis) for i in (0, 1)]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--knees", default="TLEM2_CT_r,MC22_l,JIA_MRI_r,ICL_MRI_r")
    ap.add_argument("--ct", default="same,air,soft")
    ap.add_argument("--realism", default="1")
    ap.add_argument("--models", default="thr150,auto+sharpen0,auto,auto+sharpen2")
    ap.add_argument("--size", type=int, default=384)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", default=str(rk.STAPLE_DIR))
    ap.add_argument("--keep", default=None, help="phantom cache folder")
    a = ap.parse_args(argv)
    from core.runs.config import load_run_config
    cfg = load_run_config().tracking
    data = Path(a.data)
    knees = rk.available_knees(rk.parse_knees(a.knees), data)
    if not knees:
        return 0
    models = rk.parse_list(a.models, "models")
    for m in models:
        model_options(m)
    cases = rk.realism_ct_cases(rk.parse_realism(a.realism), a.ct)
    root = Path(a.keep) if a.keep else Path("/tmp/kt_depth_bias")
    root.mkdir(parents=True, exist_ok=True)
    print(rk.header("bench_depth_bias: the similarity's depth peak at the true pose (single plane)", data, knees,
                    rk.image_lines(["ml"], a.size, 4, sorted({c[0] for c in cases})) +
                    [f"models: {', '.join(models)}; offsets {OFFSETS_MM[0]:g}..{OFFSETS_MM[-1]:g} mm; instants 0, 1; "
                     "+ = away from the source", f"phantoms cached in {root}"]), flush=True)
    rows = [["knee", "case"] + [f"{m} F/T" for m in models]]
    per_model = {m: {b: [] for b in BONES} for m in models}
    for k in knees:
        for level, ct, lab in cases:
            spec = rk.PhantomSpec(k, "ml", "flexion", level, 4, a.size, a.seed, ct=ct)
            d, gen_s = rk.ensure_phantom(root, spec, data)
            t0 = time.perf_counter()
            res = case_peaks(d, models, cfg)
            for m in models:
                for b in BONES:
                    per_model[m][b].append(res[m][b])
            rows.append([k, lab] + [f"{res[m]['femur']:+.2f} / {res[m]['tibia']:+.2f}" for m in models])
            print(f"  {k} {lab}: " + ("phantom cached, " if not gen_s else f"phantom {gen_s:.0f} s, ")
                  + f"profiles {time.perf_counter() - t0:.0f} s: " + "; ".join(
                      f"{m} {res[m]['femur']:+.2f}/{res[m]['tibia']:+.2f}" for m in models), flush=True)
    print()
    print(rk.text_table(rows, "depth peak (mm, + = away from the source), femur / tibia, mean of 2 instants"))
    rows = [["model", "bone", "mean", "mean |.|", "worst |.|"]]
    for m in models:
        for b in BONES:
            v = np.array(per_model[m][b])
            rows.append([m, b, f"{v.mean():+.2f}", f"{np.abs(v).mean():.2f}", f"{np.abs(v).max():.2f}"])
    print()
    print(rk.text_table(rows, f"over {len(per_model[models[0]]['femur'])} cases"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
