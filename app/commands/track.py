"""``kneetrack track TRIAL --method METHOD --init INIT_DIR --out OUT_DIR``."""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from app.commands.trial_arg import add_cfg_options, load_trial_arg
from core.errors import InputError
from core.runs.config import PRESETS
from core.runs.pipeline import METHODS


def add_parser(sub) -> None:
    p = sub.add_parser("track", help="track bones through a trial (2D/3D registration)",
                       description="Track the bones of a trial by 2D/3D registration and write "
                                   "<bone>.tra, timeline.csv (and kinematics.csv / ligaments.csv when "
                                   "femur and tibia are both tracked) into OUT_DIR.")
    p.add_argument("trial", help="trial.toml (or its folder), or an Autoscoper .cfg (its .tra files then in "
                                 "Autoscoper's volume frame, initial guesses too)")
    p.add_argument("--method", default="single", choices=list(METHODS),
                   help="single: each bone on its own (single plane, or summed over synchronous views); "
                        "mbmbt: multibody with the knee model (single plane)")
    p.add_argument("--init", required=True, metavar="INIT_DIR", help="folder with <bone>.tra initial guesses (keyframe lines)")
    p.add_argument("--out", required=True, metavar="OUT_DIR", help="output folder")
    p.add_argument("--bones", default=None, help="comma-separated bone names (default: all of the trial's)")
    p.add_argument("--optimizer", default=None, choices=["cmaes", "ga"], help="global optimiser (default: the config's, cmaes)")
    p.add_argument("--instants", default=None, metavar="A:B", help="track only instants A..B-1 (Python slice)")
    p.add_argument("--preset", default=None, choices=list(PRESETS),
                   help="a packaged preset applied over the defaults (as the GUI's Budget; resources/presets/)")
    p.add_argument("--config", default=None, help="TOML file of parameters over the defaults and the preset "
                                                  "(see resources/kneetrack.toml; unknown keys are an error)")
    p.add_argument("--force", action="store_true", help="replace existing outputs in OUT_DIR")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    add_cfg_options(p)
    p.set_defaults(func=run)


def parse_instants(text: str | None, n: int) -> list[int]:
    """'A:B' (Python slice semantics, either side optional) -> instant indices."""
    if not text:
        return list(range(n))
    try:
        parts = text.split(":")
        if len(parts) == 1:
            a = int(parts[0])
            if not 0 <= a < n:
                raise InputError(f"--instants {text}: outside the {n}-instant timeline (0..{n - 1})")
            return [a]
        a = int(parts[0]) if parts[0] else None
        b = int(parts[1]) if parts[1] else None
        s = int(parts[2]) if len(parts) > 2 and parts[2] else None
    except ValueError:
        raise InputError(f"--instants: expected A:B, got {text!r}") from None
    idx = list(range(n))[slice(a, b, s)]
    if not idx:
        raise InputError(f"--instants {text}: selects no instant of the {n}-instant timeline")
    return idx


class Progress:
    """Minimal progress bar on stderr when it is a terminal."""

    def __init__(self, total: int, label: str, enabled: bool = True):
        self.total, self.label, self.done = total, label, 0
        self.enabled = enabled and sys.stderr.isatty()
        self.t0 = time.perf_counter()

    def update(self, text: str = "") -> None:
        self.done += 1
        if not self.enabled:
            return
        frac = self.done / max(self.total, 1)
        bar = "#" * int(30 * frac)
        el = time.perf_counter() - self.t0
        eta = el / self.done * (self.total - self.done)
        sys.stderr.write(f"\r{self.label} [{bar:<30}] {self.done}/{self.total} {text} eta {eta:5.1f}s ")
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def run(args: argparse.Namespace) -> int:
    from core.runs.config import load_run_config
    from core.runs.pipeline import track_trial

    config = load_run_config(args.config, preset=args.preset, optimizer=args.optimizer)   # errors before any work
    out_dir = Path(args.out)
    # cfg options from the command line: written into OUT_DIR as NAME.kneetrack.toml, which the
    # helper process reloads (and which records how the cfg was read)
    trial = load_trial_arg(args.trial, args, persist_dir=out_dir, force=args.force)
    bones = [b.strip() for b in args.bones.split(",")] if args.bones else None
    instants = parse_instants(args.instants, trial.timeline().n_instants)
    summary = track_trial(trial, Path(args.init), out_dir, config, method=args.method, bones=bones,
                          instants=instants, force=args.force, progress=None if args.quiet else Progress)
    for line in summary.lines():
        print(line)
    return 0

