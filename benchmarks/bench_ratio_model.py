"""Ligament-ratio model benchmark: RMS error of L3D predicted by the random forest vs constant phi_CT.

    python benchmarks/bench_ratio_model.py --population staple [--data ../shared/data/staple_knees]
    python benchmarks/bench_ratio_model.py --population real-variants | phantom [--subjects 6]

Populations (each knee: a personalised knee model, automatic ACS):

* ``staple`` (default): the nine real knees of ``../shared/data/staple_knees`` (4 persons: left and
  right knees of one person and the CT/MRI segmentations of one cadaver are one subject), ligament
  endpoints transferred from the packaged real template by CPD. Printed: the forest trained
  leave-one-subject-out **within** these knees, and the **shipped** forest
  (``default_ratio_model``, trained on real-knee variants only, none of these subjects), both
  against the constant ratio phi_CT;
* ``real-variants``: the shipped training population itself (``--subjects`` variants of the shipped
  real knee, :func:`core.phantom.ratio_population.real_knee_variants`, seed ``--seed``), LOSO;
* ``phantom``: procedural phantom knees (``core.phantom.KneeShape.random``), LOSO.

Motions: the phantom's 'flexion' and 'lunge' profiles about each knee's CT pose, varied per subject
and trial (amplitudes of flexion, coupled internal rotation, anterior translation, adduction and
proximal translation scaled by random factors, plus smooth noise), so that no two subjects move alike.

For every instant the truth is L3D at the planted pose; L2D is its projection on the femoral
mid-sagittal plane; phi = L3D / L2D. One random forest per ligament on the features [phi_CT, dFE,
dAA, dIER, dAP, dPD] (Grood–Suntay deviations from the CT pose); predicted L3D = phi_pred * L2D,
against the constant-ratio prediction phi_CT * L2D. Printed: mean ± sd over subjects of the
per-subject RMS error (mm) per ligament, the Wilcoxon signed-rank p-value of forest vs constant
(over subjects; with 4 subjects it cannot fall below 0.125), and timings. The paper reports
0.55 / 0.21 / 0.14 mm (ACL / PCL / MCL) in vivo (forest) and 0.26 mm for the MCL with phi_CT.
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

from core.knee.ratio_model import default_ratio_model, train_leave_one_subject_out  # noqa: E402
from core.phantom.ratio_population import (  # noqa: E402
    mesh_population,
    phantom_population,
    real_knee_variants,
)

import realknees as rk  # noqa: E402


def evaluate(subjects, shipped=None, **forest_kw):
    """Per-subject RMS errors (mm) of L3D: ``{ligament: (rf (S,), const (S,)[, shipped (S,)])}``.

    ``rf``: forest trained leave-one-subject-out on ``subjects``; ``shipped``: the given
    ``{ligament: RatioModel}`` (trained elsewhere) applied to every subject.
    """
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
        errs = [e_rf, e_ct] + ([shipped[n].predict(X) * L2 - L3] if shipped is not None else [])
        out[n] = tuple(np.array([np.sqrt(np.mean(e[sid == k] ** 2)) for k in subj]) for e in errs)
    return out


def staple_knees(data_dir: Path) -> list:
    """The staple knees as :func:`mesh_population` dicts (subject = person)."""
    from core.phantom.mesh_knee import find_bone_files, load_bone_meshes

    out = []
    for k in rk.available_knees(list(rk.KNEES), data_dir):
        prefix, side = rk.KNEES[k]
        files = find_bone_files(data_dir / prefix, side)
        meshes, _, _ = load_bone_meshes({b: files[b] for b in ("femur", "tibia")}, units="mm")
        out.append(dict(subject=rk.SUBJECT[k], name=k, femur=meshes["femur"], tibia=meshes["tibia"], side=side,
                        T_femur_from_tibia_ct=np.eye(4)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--population", choices=("staple", "real-variants", "phantom"), default="staple")
    ap.add_argument("--data", default=str(rk.STAPLE_DIR), help="the staple_knees folder (--population staple)")
    ap.add_argument("--subjects", type=int, default=6, help="subjects (real-variants, phantom)")
    ap.add_argument("--frames", type=int, default=60, help="instants per motion")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--trees", type=int, default=200)
    ap.add_argument("--absolute", action="store_true",
                    help="forest learns phi itself instead of phi - phi_CT (RatioModel.residual=False)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    shipped = None
    if args.population == "phantom":
        print(f"building {args.subjects} phantom subjects x 2 motions x {args.frames} instants ...")
        subjects = phantom_population(args.subjects, args.frames, args.seed, progress=print)
    else:
        if args.population == "staple":
            knees = staple_knees(Path(args.data))
            if not knees:
                return 1
            shipped = default_ratio_model()
        else:
            from core.knee.template import load_template
            tpl = load_template("right")
            knees = real_knee_variants(tpl.femur_mesh, tpl.tibia_mesh, tpl.ligaments, args.subjects, seed=args.seed)
        print(f"building {len(knees)} knees ({args.population}) x 2 motions x {args.frames} instants ...")
        subjects = mesh_population(knees, args.frames, args.seed, progress=print)
    t1 = time.perf_counter()
    res = evaluate(subjects, shipped, n_estimators=args.trees, residual=not args.absolute)
    t2 = time.perf_counter()
    from scipy.stats import wilcoxon
    n_subj = len({s["subject"] for s in subjects})
    print()
    print(f"RMS error of L3D (mm), mean ± sd over {n_subj} subjects ({args.population}); forest target: "
          f"{'phi' if args.absolute else 'phi - phi_CT'}; LOSO = trained leave-one-subject-out on this population"
          + ("; shipped = default_ratio_model (real-knee variants, none of these subjects)" if shipped else ""))
    cols = ["forest LOSO", "const phi_CT"] + (["shipped forest"] if shipped else [])
    print(f"{'ligament':<9} " + " ".join(f"{c:>15}" for c in cols) + f" {'p LOSO':>8}"
          + (f" {'p shipped':>9}" if shipped else "") + "   paper (forest)")
    paper = {"ACL": 0.55, "PCL": 0.21, "MCL": 0.14}

    def p_of(a, b):
        try:
            return wilcoxon(a, b).pvalue
        except ValueError:
            return float("nan")

    for n, errs in res.items():
        line = f"{n:<9} " + " ".join(f"{e.mean():7.3f} ± {e.std():5.3f}" for e in errs)
        line += f" {p_of(errs[0], errs[1]):8.3g}" + (f" {p_of(errs[2], errs[1]):9.3g}" if shipped else "")
        print(line + f"   {paper.get(n, float('nan')):.2f}")
    L = {n: np.concatenate([tr["L3"][n] for s in subjects for tr in s["trials"]]) for n in res}
    print("length range over all instants (mm): " + ", ".join(f"{n} {v.min():.1f}-{v.max():.1f}" for n, v in L.items()))
    print(f"population built in {t1 - t0:.1f} s; forests (LOSO, {args.trees} trees) in {t2 - t1:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
