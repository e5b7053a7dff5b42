"""``kneetrack demo``: generate the built-in phantom (the shipped real knee), track it and report
accuracy against the truth (tracking errors in the same anatomical frames, and the frames' difference)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.demo_data import DEMO_VOXEL_MM, generate_demo, is_stale_demo

DEFAULT_OUT = "kneetrack_demo"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="run the demo on the built-in phantom",
        description="Generate the built-in knee phantom (a real knee shipped in resources/real_knee: CT "
                    "sub-volumes and a simulated single-plane mediolateral fluoroscopy of a 0-70-0 deg "
                    "flexion) into DIR, track femur and tibia (DIR/out_<method>), and print the accuracy "
                    "against the planted truth.")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"output folder (default ./{DEFAULT_OUT})")
    p.add_argument("--method", default="single", choices=["single", "mbmbt", "none"],
                   help="tracking method (default single; none = only generate the phantom)")
    p.add_argument("--frames", type=int, default=30, metavar="N", help="frames (default 30; the flexion 0-70-0 deg takes all of them, so "
                        "fewer frames mean faster motion between frames and tracking may lose the bones "
                        "below about 20)")
    p.add_argument("--size", type=int, default=512, metavar="PX", help="image size (default 512)")
    p.add_argument("--voxel", type=float, default=DEMO_VOXEL_MM, metavar="MM",
                   help=f"CT voxel size of the phantom volumes (default {DEMO_VOXEL_MM:g})")
    p.add_argument("--force", action="store_true", help="write into a non-empty DIR, replacing files")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from app.commands.track import Progress
    from core.analysis.evaluation import evaluate_output, format_evaluation
    from core.io.trial import load_trial
    from core.runs.config import load_run_config
    from core.runs.pipeline import track_trial

    tty = sys.stderr.isatty()
    prog = (lambda msg: print(f"\r  {msg:<40s}", end="", file=sys.stderr, flush=True)) if tty else None  # noqa: E731
    out = Path(args.out)
    trial_toml = out / "trial" / "trial.toml"
    older = is_stale_demo(out)
    if trial_toml.exists() and not args.force and not older:
        print(f"using the phantom already in {out} (--force regenerates it)")
    else:
        force = args.force
        if trial_toml.exists() and not force:
            print(f"{out} holds a phantom of an earlier demo version: regenerating it")
            force = True
        res = generate_demo(out, force, progress=prog, n_frames=args.frames, image_size_px=args.size,
                            voxel_size_mm=args.voxel)
        if prog:
            print("\r" + " " * 44 + "\r", end="", file=sys.stderr)
        print(res.summary())
    if args.method == "none":
        return 0
    trial = load_trial(trial_toml)
    run_dir = out / f"out_{args.method}"
    summary = track_trial(trial, out / "init", run_dir, load_run_config(), method=args.method, force=True,
                          progress=Progress if tty else None)
    print()
    for line in summary.lines():
        print(line)
    print()
    print(format_evaluation(evaluate_output(run_dir, out / "truth", trial)))
    return 0
