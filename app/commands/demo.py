"""``kneetrack demo``: generate the built-in phantom trial (the registration issue adds tracking)."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from core.phantom import PhantomResult, write_phantom

DEFAULT_OUT = "kneetrack_demo"


def generate_demo(out_dir=DEFAULT_OUT, force: bool = False, progress=None) -> PhantomResult:
    """Write the default demo phantom (ml view, 512 px, 30 frames, seed 0) into ``out_dir``."""
    return write_phantom(Path(out_dir), views="ml", n_frames=30, seed=0, image_size_px=512,
                         motion="flexion", overwrite=force, progress=progress)


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="run the demo on the built-in phantom",
        description="Generate the built-in knee phantom (single-plane mediolateral view, 30 frames) "
                    "into DIR and print what was written.")
    p.add_argument("--out", default=DEFAULT_OUT, metavar="DIR", help=f"output folder (default ./{DEFAULT_OUT})")
    p.add_argument("--force", action="store_true", help="write into a non-empty DIR, replacing files")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    prog = None
    if sys.stderr.isatty():
        prog = lambda msg: print(f"\r  {msg:<40s}", end="", file=sys.stderr, flush=True)  # noqa: E731
    res = generate_demo(args.out, args.force, progress=prog)
    if prog:
        print("\r" + " " * 44 + "\r", end="", file=sys.stderr)
    print(res.summary())
    return 0
