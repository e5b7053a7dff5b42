"""Ligament-ratio model benchmark: RMS error of L3D predicted by the random forest vs constant phi_CT.

    python benchmarks/bench_ratio_model.py [--subjects 6] [--frames 60] [--seed 0]

Population: ``--subjects`` phantom knees of different shapes
(``core.phantom.KneeShape.random(seed + i)``, 1.5 mm meshes, right knees), each
with a personalised knee model (automatic ACS, ligament endpoints transferred
from the template by CPD). Motions: the phantom's 'flexion' and 'lunge'
profiles, varied per subject and trial (amplitudes of flexion, coupled internal
rotation, anterior translation, adduction and proximal translation scaled by
random factors, plus smooth noise), so that no two subjects move alike.

For every instant the truth is L3D at the planted pose; L2D is its projection on
the femoral mid-sagittal plane; phi = L3D / L2D. One random forest per ligament
is trained leave-one-subject-out on the features [phi_CT, dFE, dAA, dIER, dAP,
dPD] (Grood–Suntay deviations from the CT pose); predicted L3D = phi_pred * L2D,
against the constant-ratio prediction phi_CT * L2D. Printed: mean ± sd over
subjects of the per-subject RMS error (mm) per ligament, the Wilcoxon
signed-rank p-value of forest vs constant, and timings. The paper reports
0.55 / 0.21 / 0.14 mm (ACL / PCL / MCL) in vivo.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.threads import limit_blas_threads  # noqa: E402

limit_blas_threads()

from core.knee.ratio_model import train_leave_one_subject_out  # noqa: E402
from core.phantom.ratio_population import phantom_population  # noqa: E402


def evaluate(subjects, **forest_kw):
    """Per-subject RMS errors (mm) of L3D: ``{ligament: (rf (S,), const (S,))}``."""
    names = subjects[0]["model"].names
    out = {}
    for n in names:
        X, y, sid, L2, L3, phict = [], [], [], [], [], []
        for s in subjects:
            for tr in s["trials"]:
                X.append(tr["feats"][n])
                y.append(tr["L3"][n] / tr["L2"][n])
                L2.append(tr["L2"][n])
                L3.append(tr["L3"][n])
                sid.append(np.full(len(tr["L2"][n]), s["subject"]))
                phict.append(np.full(len(tr["L2"][n]), s["model"].phi_ct[n]))
        X, y, sid = np.vstack(X), np.concatenate(y), np.concatenate(sid)
        L2, L3, phict = np.concatenate(L2), np.concatenate(L3), np.concatenate(phict)
        pred, _ = train_leave_one_subject_out(X, y, sid, **forest_kw)
        e_rf = pred * L2 - L3
        e_ct = phict * L2 - L3
        subj = np.unique(sid)
        out[n] = (np.array([np.sqrt(np.mean(e_rf[sid == k] ** 2)) for k in subj]),
                  np.array([np.sqrt(np.mean(e_ct[sid == k] ** 2)) for k in subj]))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--subjects", type=int, default=6)
    ap.add_argument("--frames", type=int, default=60, help="instants per motion")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trees", type=int, default=200)
    ap.add_argument("--absolute", action="store_true",
                    help="forest learns phi itself instead of phi - phi_CT (RatioModel.residual=False)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    print(f"building {args.subjects} phantom subjects x 2 motions x {args.frames} instants ...")
    subjects = phantom_population(args.subjects, args.frames, args.seed, progress=print)
    t1 = time.perf_counter()
    res = evaluate(subjects, n_estimators=args.trees, residual=not args.absolute)
    t2 = time.perf_counter()
    from scipy.stats import wilcoxon
    print()
    print("RMS error of L3D (mm), mean ± sd over subjects (leave-one-subject-out; forest target: "
          f"{'phi' if args.absolute else 'phi - phi_CT'})")
    print(f"{'ligament':<9} {'forest':>14} {'const phi_CT':>14} {'Wilcoxon p':>11}   paper (forest)")
    paper = {"ACL": 0.55, "PCL": 0.21, "MCL": 0.14}
    for n, (rf, ct) in res.items():
        try:
            p = wilcoxon(rf, ct).pvalue
        except ValueError:
            p = float("nan")
        print(f"{n:<9} {rf.mean():7.3f} ± {rf.std():5.3f} {ct.mean():7.3f} ± {ct.std():5.3f} {p:11.3g}   "
              f"{paper.get(n, float('nan')):.2f}")
    L = {n: np.concatenate([tr["L3"][n] for s in subjects for tr in s["trials"]]) for n in res}
    print("length range over all instants (mm): " + ", ".join(f"{n} {v.min():.1f}-{v.max():.1f}" for n, v in L.items()))
    print(f"population built in {t1 - t0:.1f} s; forests (LOSO, {args.trees} trees) in {t2 - t1:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
