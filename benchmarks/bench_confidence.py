"""Does the per-instant confidence separate badly registered instants from the rest?

For each case (the built-in phantom, single-plane and biplane; real-knee
phantoms of the staple_knees set, single-plane, soft-tissue CT) the trial is
tracked through the one run path (``core.runs.pipeline.run_trial``) with
``tracking.confidence = true``; each (instant, bone) is *bad* when its mTRE
(2000 surface points) exceeds 1.5 mm. Printed per case and pooled:

* the confidence flag alone (the ``flagged`` column of ``timeline.csv``):
  the share of bad instants it flags (sensitivity) and of good ones (false
  flags);
* the whole suspect list (``core.analysis.review.suspect_instants``: the flag,
  score drops and pose jumps), as the GUI shows it;
* the ROC AUC of ``sigma_ray_mm`` (the uncertainty along the viewing ray) and
  of the largest rotation uncertainty as continuous scores of badness (0.5 =
  no separation, 1 = perfect).

    python benchmarks/bench_confidence.py [--frames 20] [--size 256] [--knees LIST] [--motions flexion]
        [--ct soft] [--no-builtin] [--data DIR] [--keep DIR]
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

from sklearn.metrics import roc_auc_score  # noqa: E402

from core.analysis.evaluation import mtre_mm, surface_points_model_mm  # noqa: E402
from core.analysis.review import suspect_instants  # noqa: E402
from core.io.tra import read_tra  # noqa: E402
from core.io.trial import load_trial  # noqa: E402
from core.phantom import write_phantom  # noqa: E402
from core.runs.config import load_run_config  # noqa: E402
from core.runs.pipeline import RunResult, read_init_poses, run_trial  # noqa: E402

import realknees as rk  # noqa: E402

BONES = ("femur", "tibia")
BAD_MM = 1.5


def evaluate(d: Path, cfg) -> dict:
    """Track the phantom folder ``d``; per (instant, bone) arrays: bad, flagged, suspect, sigma_ray, sigma_rot."""
    trial = load_trial(d / "trial")
    n = trial.timeline().n_instants
    truth = {b: read_tra(d / "truth" / f"{b}.tra") for b in BONES}
    init = read_init_poses(d / "init", BONES, n)
    t0 = time.perf_counter()
    *_, res = run_trial(trial, init, cfg, bones=BONES)
    assert isinstance(res, RunResult)
    wall = time.perf_counter() - t0
    cols = res.confidence_columns()
    sus = {(s.index, s.bone) for s in suspect_instants(res.scores, res.poses, confidence=cols)}
    out = {k: [] for k in ("bad", "flagged", "suspect", "sigma_ray", "sigma_rot", "mtre")}
    for b in BONES:
        m = mtre_mm(res.poses[b], truth[b], surface_points_model_mm(trial.load_mesh(b), 2000))
        c = cols[b]
        rot = np.nanmax(np.stack([c[k] for k in ("sigma_rx_deg", "sigma_ry_deg", "sigma_rz_deg")]), axis=0)
        for i in res.tracked():
            out["mtre"].append(m[i])
            out["bad"].append(m[i] > BAD_MM)
            out["flagged"].append(bool(c["flagged"][i] == 1))
            out["suspect"].append((i, b) in sus)
            out["sigma_ray"].append(c["sigma_ray_mm"][i])
            out["sigma_rot"].append(rot[i])
    out = {k: np.asarray(v) for k, v in out.items()}
    out["wall_s"] = wall
    out["conf_s"] = res.confidence_wall_s
    out["n"] = n
    return out


def _auc(bad: np.ndarray, score: np.ndarray) -> float:
    s = np.where(np.isfinite(score), score, 1e9)          # inf = no peak at all: the worst
    if bad.all() or not bad.any():
        return float("nan")
    return float(roc_auc_score(bad, s))


def row(label: str, r: dict) -> list[str]:
    bad, good = r["bad"], ~r["bad"]

    def rate(sel, of):
        k = int(np.sum(sel & of))
        return f"{k}/{int(of.sum())}" + (f" ({100 * k / of.sum():.0f} %)" if of.sum() else "")

    return [label, str(len(bad)), str(int(bad.sum())), rate(r["flagged"], bad), rate(r["flagged"], good),
            rate(r["suspect"], bad), rate(r["suspect"], good), rk.fmt_num(_auc(bad, r["sigma_ray"])),
            rk.fmt_num(_auc(bad, r["sigma_rot"]))]


HEAD = ["case", "bone-instants", "bad (mTRE>1.5)", "flag: bad flagged", "flag: good flagged",
        "suspect: bad", "suspect: good", "AUC sigma_ray", "AUC sigma_rot"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--no-builtin", action="store_true", help="skip the built-in procedural phantom")
    ap.add_argument("--knees", default="TLEM2_CT_r,MC22_l", help="staple knees ('' = none; see realknees.py)")
    ap.add_argument("--motions", default="flexion")
    ap.add_argument("--ct", default="soft", help="CT mode of the real-knee phantoms (same|air|soft)")
    ap.add_argument("--data", default=str(rk.STAPLE_DIR))
    ap.add_argument("--keep", help="phantom cache folder")
    a = ap.parse_args(argv)
    cfg = load_run_config(None)
    root = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="kt_bench_conf_"))
    root.mkdir(parents=True, exist_ok=True)
    print(f"bench_confidence: {a.frames} frames at {a.size}^2; bad = mTRE > {BAD_MM} mm; confidence "
          f"margin {cfg.tracking.confidence_margin} GC, scan +/-{cfg.tracking.confidence_scan_mm} mm; "
          f"load {os.getloadavg()[0]:.2f}; {os.cpu_count()} cores", flush=True)
    results = {}
    if not a.no_builtin:
        for views in ("ml", "biplane"):
            d = root / f"builtin_{views}_{a.frames}_{a.size}"
            if not (d / "trial" / "trial.toml").exists():
                write_phantom(d, views=views, n_frames=a.frames, seed=0, image_size_px=a.size, overwrite=True)
            results[f"built-in {views}"] = evaluate(d, cfg)
            print(f"  built-in {views}: done", flush=True)
    knees = rk.available_knees(rk.parse_knees(a.knees), Path(a.data)) if a.knees else []
    for k in knees:
        for motion in rk.parse_list(a.motions, "motions", ("flexion", "lunge")):
            spec = rk.PhantomSpec(k, "ml", motion, 1.0, a.frames, a.size, 0, ct=a.ct)
            d, _ = rk.ensure_phantom(root, spec, Path(a.data))
            results[f"{k} ml {motion} ct-{a.ct}"] = evaluate(d, cfg)
            print(f"  {k} {motion}: done", flush=True)
    rows = [HEAD] + [row(lab, r) for lab, r in results.items()]
    if len(results) > 1:
        pooled = {key: np.concatenate([r[key] for r in results.values()])
                  for key in ("bad", "flagged", "suspect", "sigma_ray", "sigma_rot")}
        rows.append(row("pooled", pooled))
    print(rk.text_table(rows, "\nconfidence against truth (per bone-instant)"))
    for lab, r in results.items():
        print(f"  {lab}: tracking {r['wall_s'] / r['n']:.2f} s per instant, confidence "
              f"{r['conf_s'] / r['n']:.2f} s per instant (wall); mTRE median {np.median(r['mtre']):.2f} mm")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
