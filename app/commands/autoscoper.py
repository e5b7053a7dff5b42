"""``kneetrack autoscoper TRIAL --out DIR [--poses DIR]``: export an Autoscoper cfg + ``.tra`` set."""
from __future__ import annotations

import argparse
from pathlib import Path

from app.commands.trial_arg import add_cfg_options, load_trial_arg
from core.errors import InputError
from core.io.autoscoper_cfg import export_autoscoper
from core.io.trial import read_trial_tra


def add_parser(sub) -> None:
    p = sub.add_parser("autoscoper", help="export a trial (and its poses) as an Autoscoper cfg + .tra set",
                       description="Write DIR/NAME.cfg (Autoscoper 1.2: calibrations, radiograph folders, "
                                   "TIFF volumes, meshes), DIR/NAME.kneetrack.toml (what kneetrack needs to "
                                   "reopen it as the same trial) and, with --poses, DIR/<bone>.tra in "
                                   "Autoscoper's volume frame (load them in Autoscoper as matrix, rows, commas). "
                                   "Volumes Autoscoper cannot read and non-TIFF radiographs are written as TIFF "
                                   "copies. The cameras must be synchronous.")
    p.add_argument("trial", metavar="TRIAL", help="trial.toml (or its folder), or an Autoscoper .cfg")
    p.add_argument("--out", required=True, metavar="DIR", help="output folder")
    p.add_argument("--poses", default=None, metavar="DIR",
                   help="folder of <bone>.tra (in the trial's pose-file frame: kneetrack track's output)")
    p.add_argument("--force", action="store_true", help="replace existing files in DIR")
    add_cfg_options(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    trial = load_trial_arg(args.trial, args)
    poses = None
    if args.poses:
        d = Path(args.poses)
        if not d.is_dir():
            raise InputError(f"{d}: poses folder not found")
        n = trial.timeline().n_instants
        poses = {b: read_trial_tra(trial, b, d / f"{b}.tra", n_instants=n) for b in trial.bone_names
                 if (d / f"{b}.tra").is_file()}
        if not poses:
            raise InputError(f"{d}: no <bone>.tra for any of the bones {', '.join(trial.bone_names)}")
    files = export_autoscoper(trial, args.out, poses, overwrite=args.force)
    print(f"wrote {files[0]} and {len(files) - 1} more files in {Path(args.out)}")
    return 0
