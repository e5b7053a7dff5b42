"""``kneetrack kinematics TRIAL --poses DIR --out FILE``: Grood–Suntay kinematics of tracked poses."""
from __future__ import annotations

from pathlib import Path

from app.commands.trial_arg import add_cfg_options, load_trial_arg
from core.errors import InputError, OutputExistsError
from core.io.kinematics_csv import read_kinematics_csv, write_mot
from core.io.trial import read_trial_tra
from core.knee.anatomy import load_landmark_frames
from core.knee.export import export_kinematics_for_trial
from core.knee.ligaments import load_ligament_endpoints


def add_parser(sub) -> None:
    p = sub.add_parser("kinematics", help="tibiofemoral Grood-Suntay kinematics from femur/tibia poses",
                       description="Compute tibiofemoral Grood-Suntay kinematics from DIR/femur.tra and "
                                   "DIR/tibia.tra, with anatomical frames computed from the trial's "
                                   "meshes, and write kinematics.csv (optionally ligaments.csv and an "
                                   "OpenSim .mot). Signs: see the README (positive = flexion, "
                                   "adduction, internal rotation, anterior/proximal/medial tibia).")
    p.add_argument("trial", help="trial.toml (or its folder), or an Autoscoper .cfg (with --femur / --tibia or "
                                 "its sidecar naming them)")
    p.add_argument("--poses", required=True, metavar="DIR", help="folder with femur.tra and tibia.tra")
    p.add_argument("--out", required=True, metavar="FILE", help="kinematics CSV to write")
    p.add_argument("--ligaments", default=None, metavar="FILE",
                   help="also write ligament lengths and strains (ligaments.csv format)")
    p.add_argument("--mot", default=None, metavar="FILE", help="also write an OpenSim .mot")
    p.add_argument("--landmarks", default=None, metavar="FILE",
                   help="TOML/CSV landmarks overriding the automatic anatomical frames")
    p.add_argument("--endpoints", default=None, metavar="FILE",
                   help="ligament endpoints CSV (ligament,bone,x_mm,y_mm,z_mm) instead of the template transfer")
    p.add_argument("--force", action="store_true", help="replace existing output files")
    add_cfg_options(p)
    p.set_defaults(func=run)


def run(args) -> int:
    out = Path(args.out)
    outs = [out] + [Path(p) for p in (args.ligaments, args.mot) if p]
    if not args.force:
        for p in outs:
            if p.exists():
                raise OutputExistsError(f"{p}: already exists (use --force to replace it)")
    trial = load_trial_arg(args.trial, args)
    for b in ("femur", "tibia"):
        if b not in trial.bone_names:
            hint = " (name it with --femur / --tibia VOLUME)" if trial.autoscoper is not None else ""
            raise InputError(f"{trial.path}: the trial has no {b!r} bone{hint}")
        if not (Path(args.poses) / f"{b}.tra").is_file():
            raise InputError(f"{Path(args.poses) / (b + '.tra')}: pose file not found")
    from core.io.trial import check_for_run
    from core.runs.outputs import verify_folder
    verify_folder(Path(args.poses))              # a run folder whose files are not the set its run wrote
    check_for_run(trial, ["femur", "tibia"])     # meshes inside their volumes: else the kinematics mean nothing
    n = trial.timeline().n_instants
    poses = {b: read_trial_tra(trial, b, Path(args.poses) / f"{b}.tra", n_instants=n, exact=True)
             for b in ("femur", "tibia")}
    acs = None
    if args.landmarks:
        acs = load_landmark_frames(args.landmarks, side=trial.side)
    endpoints = None
    if args.endpoints:
        endpoints = load_ligament_endpoints(args.endpoints)
    lig = Path(args.ligaments) if args.ligaments else None
    # absolute names: written where asked (Path(out_dir) / absolute = absolute)
    export_kinematics_for_trial(trial, poses, out.parent, force=args.force, ligaments=lig is not None,
                                acs=acs, endpoints=endpoints, kinematics_name=str(out.resolve()),
                                ligaments_name=str(lig.resolve()) if lig else "ligaments.csv")
    if args.mot:
        kin = read_kinematics_csv(out)
        write_mot(args.mot, kin.times_s, kin.values, side=trial.side, overwrite=args.force)
    print(f"wrote {', '.join(str(p) for p in outs)}")
    return 0
