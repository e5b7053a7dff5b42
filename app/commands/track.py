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
                        "mbmbt: multibody with the knee model (single plane); "
                        "aimt: interleaved biplane (each instant on a pseudo-synchronous pair: the real image "
                        "and the other camera's interpolated one)")
    p.add_argument("--init", required=True, metavar="INIT_DIR", help="folder with <bone>.tra initial guesses (keyframe lines)")
    p.add_argument("--out", required=True, metavar="OUT_DIR", help="output folder")
    p.add_argument("--bones", default=None, help="comma-separated bone names (default: all of the trial's)")
    p.add_argument("--optimizer", default=None, choices=["cmaes", "ga"], help="global optimiser (default: the config's, cmaes)")
    p.add_argument("--instants", default=None, metavar="A:B", help="track only instants A..B-1 (Python slice)")
    p.add_argument("--preset", default=None, choices=list(PRESETS),
                   help="a packaged preset applied over the defaults (as the GUI's Budget; resources/presets/)")
    p.add_argument("--config", default=None, help="TOML file of parameters over the defaults and the preset "
                                                  "(see resources/kneetrack.toml; unknown keys are an error)")
    p.add_argument("--save-interpolated", default=None, metavar="DIR",
                   help="aimt: write each instant's interpolated image of the other camera into DIR "
                        "(CAMERA_INDEX.png, 16-bit, and CAMERA_INDEX_reliability.png)")
    p.add_argument("--force", action="store_true", help="replace existing outputs in OUT_DIR")
    p.add_argument("--resume", action="store_true",
                   help="continue the interrupted run kept in OUT_DIR.partial (same trial, method and bones)")
    p.add_argument("--quiet", action="store_true", help="no progress display")
    add_cfg_options(p)
    p.set_defaults(func=run)


def parse_instants(text: str | None, n: int) -> list[int]:
    """'A', 'A:B' or 'A:B:S' (Python slice semantics, either side optional) -> instant indices.

    An index outside the timeline, a step of 0, more than three parts, a
    non-integer, or a slice that selects no instant is an InputError (one line).
    """
    if text is None:
        return list(range(n))
    t = text.strip()
    parts = t.split(":")
    if not t or len(parts) > 3:
        raise InputError(f"--instants {text!r}: expected A, A:B or A:B:STEP")
    try:
        vals = [int(x) if x.strip() else None for x in parts]
    except ValueError:
        raise InputError(f"--instants {text!r}: expected integers A, A:B or A:B:STEP") from None
    if len(vals) == 1:
        a = vals[0]
        if a is None or not 0 <= a < n:
            raise InputError(f"--instants {text}: outside the {n}-instant timeline (0..{n - 1})")
        return [a]
    a, b = vals[0], vals[1]
    s = vals[2] if len(vals) == 3 else None
    if s == 0:
        raise InputError(f"--instants {text}: the step must not be 0")
    for v in (a, b):
        if v is not None and not -n <= v <= n:
            raise InputError(f"--instants {text}: {v} is outside the {n}-instant timeline (0..{n - 1})")
    idx = list(range(n))[slice(a, b, s)]
    if not idx:
        raise InputError(f"--instants {text}: selects no instant of the {n}-instant timeline")
    return idx


def parse_bones(text: str | None) -> list[str] | None:
    """'femur,tibia' -> names; an empty name or a name given twice is an InputError."""
    if text is None:
        return None
    names = [b.strip() for b in text.split(",")]
    if not names or any(not b for b in names):
        raise InputError(f"--bones {text!r}: an empty bone name (expected NAME[,NAME...])")
    if len(set(names)) != len(names):
        raise InputError(f"--bones {text}: a bone is named twice")
    return names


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


def _with_save_interpolated(config, folder: Path, args):
    """``config`` with ``aimt.save_interpolated_dir`` set; the folder checked before any work."""
    from dataclasses import replace

    from core.errors import OutputExistsError
    if args.method != "aimt":
        raise InputError(f"--save-interpolated {folder}: only with --method aimt")
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{folder}: exists and is not a folder")
    if folder.is_dir() and any(folder.glob("*.png")) and not args.force:
        raise OutputExistsError(f"{folder}: already holds PNG files (use --force)")
    folder.mkdir(parents=True, exist_ok=True)
    return replace(config, aimt=replace(config.aimt, save_interpolated_dir=str(folder.resolve())))


def run(args: argparse.Namespace) -> int:
    from core.runs.config import load_run_config
    from core.runs.pipeline import track_trial

    config = load_run_config(args.config, preset=args.preset, optimizer=args.optimizer)   # errors before any work
    if getattr(args, "save_interpolated", None):
        config = _with_save_interpolated(config, Path(args.save_interpolated), args)
    out_dir = Path(args.out)
    # cfg options from the command line: written into OUT_DIR as NAME.kneetrack.toml, which the
    # helper process reloads (and which records how the cfg was read)
    trial = load_trial_arg(args.trial, args, persist_dir=out_dir, force=args.force)
    bones = parse_bones(args.bones)
    instants = parse_instants(args.instants, trial.timeline().n_instants)
    summary = track_trial(trial, Path(args.init), out_dir, config, method=args.method, bones=bones,
                          instants=instants, force=args.force, progress=None if args.quiet else Progress,
                          resume=args.resume)
    for line in summary.lines():
        print(line)
    lost = summary.result.lost_instants()
    if lost:
        from app.cli import EXIT_LOST
        print(f"kneetrack track: {len(lost)} of {len(summary.result.instants)} instant(s) lost "
              f"(NaN poses; lost_<bone> in timeline.csv); everything else written to {summary.out_dir}",
              file=sys.stderr)
        return EXIT_LOST
    return 0

