"""``kneetrack evaluate OUT_DIR --truth TRUTH_DIR --trial TRIAL``: accuracy against a truth.

Prints mTRE (mmTRE, peak, success rate), per-DOF pose errors in the first
camera's axes (MAD, bias, precision) per bone and, when both folders hold
``kinematics.csv``, the agreement of the six tibiofemoral components (MAD,
bias, precision, R²). ``--json FILE`` also writes the full result.
"""
from __future__ import annotations

import argparse

from app.commands.trial_arg import add_cfg_options, load_trial_arg
from core.analysis.evaluation import dumps_json, evaluate_output, format_evaluation
from core.io.atomic import atomic_write_text


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="compare tracked poses and kinematics with a truth (mTRE, per-DOF errors, MAD/bias/precision/R²)",
        description="Compare OUT_DIR/<bone>.tra (and kinematics.csv) with the same files in TRUTH_DIR, "
                    "using the trial's bone meshes for mTRE and its first camera's axes for per-DOF errors.")
    p.add_argument("out_dir", metavar="OUT_DIR", help="tracking output folder")
    p.add_argument("--truth", required=True, metavar="TRUTH_DIR", help="folder with the true <bone>.tra files")
    p.add_argument("--trial", required=True, metavar="TRIAL", help="trial.toml or the folder holding it, or an "
                                                                   "Autoscoper .cfg")
    p.add_argument("--json", metavar="FILE", help="also write the full result as JSON")
    p.add_argument("--force", action="store_true", help="replace an existing --json file")
    p.add_argument("--camera", metavar="NAME", help="camera whose axes express per-DOF errors (default: the first)")
    p.add_argument("--points", type=int, default=2000, metavar="N", help="surface points for mTRE (default 2000)")
    p.add_argument("--success-mm", type=float, default=1.5, metavar="MM",
                   help="mTRE below which an instant counts as a success (default 1.5)")
    add_cfg_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import math
    from pathlib import Path

    from core.errors import InputError, OutputExistsError

    if not 10 <= args.points <= 1_000_000:
        raise InputError(f"--points {args.points}: must be 10..1000000 surface points")
    if not (math.isfinite(args.success_mm) and args.success_mm > 0):
        raise InputError(f"--success-mm {args.success_mm}: must be a positive number of mm")
    if args.json and Path(args.json).exists() and not args.force:
        raise OutputExistsError(f"{args.json}: already exists (use --force to replace it)")
    from core.runs.outputs import verify_folder
    verify_folder(Path(args.out_dir))            # a run folder whose files are not the set its run wrote
    trial = load_trial_arg(args.trial, args)
    result = evaluate_output(args.out_dir, args.truth, trial, n_points=args.points,
                             success_mm=args.success_mm, camera=args.camera)
    print(format_evaluation(result))
    if args.json:
        atomic_write_text(args.json, dumps_json(result) + "\n", overwrite=args.force)
        print(f"\nwrote {args.json}")
    return 0
