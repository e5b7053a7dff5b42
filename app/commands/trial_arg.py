"""The TRIAL argument every command shares: a ``trial.toml`` (or its folder), an
Autoscoper ``.cfg`` (with its ``NAME.kneetrack.toml`` sidecar when present) or
such a sidecar, plus the options for what a cfg lacks.

Options given on the command line go over the sidecar's. ``track`` and
``gui`` reload the trial in helper processes and background workers by its
path, so there the effective options are written as a sidecar first
(:func:`load_trial_arg` ``persist_dir``): ``track`` into OUT_DIR, ``gui`` into
``$XDG_CACHE_HOME/kneetrack/cfg/`` (named after the cfg and a hash of the options).
"""
from __future__ import annotations

import argparse
import hashlib
import os
from pathlib import Path

from core.errors import InputError
from core.io.autoscoper_cfg import SIDECAR_SUFFIX, effective_cfg_options, write_cfg_options
from core.io.trial import is_cfg_path, load_trial

__all__ = ["add_cfg_options", "cfg_options", "load_trial_arg", "persist_cfg_options", "cfg_cache_dir"]


def add_cfg_options(parser: argparse.ArgumentParser) -> None:
    """The options for an Autoscoper .cfg TRIAL (an error with a trial.toml)."""
    g = parser.add_argument_group(
        "Autoscoper .cfg trials",
        "TRIAL may be an Autoscoper .cfg (versions 1.0-1.2) or its NAME.kneetrack.toml sidecar; these options give "
        "what a cfg lacks, over the sidecar's values (see README, 'Autoscoper cfg trials')")
    g.add_argument("--side", choices=["right", "left"], default=None, help="imaged side (default right)")
    g.add_argument("--frame-rate", type=float, default=None, metavar="HZ",
                   help="frame rate of every camera (default 30 Hz, with a warning)")
    g.add_argument("--femur", default=None, metavar="VOLUME",
                   help="the cfg volume (file name, stem or 1-based index) whose bone is the femur")
    g.add_argument("--tibia", default=None, metavar="VOLUME",
                   help="the cfg volume whose bone is the tibia")
    g.add_argument("--rescale", nargs=2, type=float, default=None, metavar=("SLOPE", "INTERCEPT"),
                   help="HU = SLOPE * value + INTERCEPT for every volume (an unsigned 12-bit CT stack: 1 -1024)")


def cfg_options(args: argparse.Namespace) -> dict:
    """The cfg options given on the command line (sidecar keys), {} if none."""
    o: dict = {}
    if getattr(args, "side", None):
        o["side"] = args.side
    if getattr(args, "frame_rate", None) is not None:
        o["frame_rate_hz"] = float(args.frame_rate)
    for role in ("femur", "tibia"):
        v = getattr(args, role, None)
        if v:
            o[role] = v
    if getattr(args, "rescale", None):
        o["rescale_slope"], o["rescale_intercept"] = (float(x) for x in args.rescale)
    return o


def cfg_cache_dir() -> Path:
    """``$XDG_CACHE_HOME/kneetrack/cfg`` (sidecars of cfg options given to ``kneetrack gui``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "kneetrack" / "cfg"


def persist_cfg_options(path, options: dict, out_dir, *, hashed: bool = False, force: bool = False) -> Path:
    """Write the effective options of cfg ``path`` (its sidecar's, then ``options``) as a sidecar in
    ``out_dir``: ``NAME.kneetrack.toml`` (``hashed``: ``NAME-<hash>.kneetrack.toml``). Returns it."""
    cfg_path, opts = effective_cfg_options(path, options)
    opts = dict(opts, cfg=str(cfg_path))
    stem = cfg_path.stem
    if hashed:
        key = repr(sorted((k, repr(v)) for k, v in opts.items())).encode()
        stem = f"{stem}-{hashlib.sha1(key).hexdigest()[:10]}"
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    return write_cfg_options(out / f"{stem}{SIDECAR_SUFFIX}", opts, overwrite=force)


def load_trial_arg(path, args: argparse.Namespace, *, persist_dir=None, hashed: bool = False, force: bool = False):
    """Load TRIAL with the command line's cfg options.

    With options and ``persist_dir``, the effective options are written there as a sidecar
    and the trial is loaded from it (so processes that reload ``trial.path`` see the same trial).
    """
    opts = cfg_options(args)
    if opts and not is_cfg_path(path):
        given = ", ".join("--" + k for k in ("side", "frame-rate", "femur", "tibia", "rescale")
                          if getattr(args, k.replace("-", "_"), None) not in (None, False))
        raise InputError(f"{path}: {given} apply to an Autoscoper .cfg TRIAL only (a trial.toml states them itself)")
    if opts and persist_dir is not None:
        return load_trial(persist_cfg_options(path, opts, persist_dir, hashed=hashed, force=force))
    return load_trial(path, cfg_options=opts or None)
