"""``kneetrack phantom OUT_DIR``: write the built-in phantom trial, its truth and initial guesses."""
from __future__ import annotations

import argparse
import sys

from core.phantom import MOTIONS, VIEWS, write_phantom


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "phantom", help="generate the built-in knee phantom (trial folder + truth + init)",
        description="Generate a procedural right knee (femur, tibia + fibula), its motion and simulated "
                    "fluoroscopy, and write OUT_DIR/trial (a kneetrack trial folder), OUT_DIR/truth "
                    "(true poses, kinematics, ligament points, shape) and OUT_DIR/init (initial guesses "
                    "at instant 0).")
    p.add_argument("out_dir", metavar="OUT_DIR", help="output folder (must be empty unless --force)")
    p.add_argument("--views", choices=VIEWS, default="ml",
                   help="camera set-up: single-plane mediolateral, synchronous or interleaved biplane (default ml)")
    p.add_argument("--frames", type=int, default=30, metavar="N", help="frames per camera (default 30)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--size", type=int, default=512, metavar="PX", help="image width = height in pixels (default 512)")
    p.add_argument("--motion", choices=MOTIONS, default="flexion", help="motion profile (default flexion)")
    p.add_argument("--contact", choices=("prescribed", "seated"), default="prescribed",
                   help="prescribed: all six joint components as the profile says (a condyle may float); "
                        "seated: proximal translation and adduction keep both condyles on their plateaus")
    p.add_argument("--side", choices=("right", "left"), default="right", help="which knee (default right)")
    p.add_argument("--voxel", type=float, default=0.8, metavar="MM", help="CT voxel size in mm (default 0.8)")
    p.add_argument("--force", action="store_true", help="write into a non-empty OUT_DIR, replacing files")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)


def _progress(quiet: bool):
    if quiet or not sys.stderr.isatty():
        return None
    return lambda msg: print(f"\r  {msg:<40s}", end="", file=sys.stderr, flush=True)


def run(args: argparse.Namespace) -> int:
    prog = _progress(args.quiet)
    res = write_phantom(args.out_dir, views=args.views, n_frames=args.frames, seed=args.seed,
                        image_size_px=args.size, motion=args.motion, contact=args.contact, side=args.side,
                        voxel_size_mm=args.voxel, overwrite=args.force, progress=prog)
    if prog:
        print("\r" + " " * 44 + "\r", end="", file=sys.stderr)
    print(res.summary())
    return 0
