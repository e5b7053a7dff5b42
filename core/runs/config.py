"""Parameter files (TOML) with packaged defaults in ``resources/kneetrack.toml``.

A user file overrides any subset of the defaults; unknown keys are an error
naming the file and the key.
"""
from __future__ import annotations

import tomllib
from pathlib import Path

from core.errors import InputError

__all__ = ["default_config_path", "load_config", "load_tracking_config", "tracking_config_from", "levels_from",
           "check_levels"]

_LEVEL_OPTIMIZERS = ("cmaes", "ga", "powell", "nelder-mead", "bobyqa", "lm", "scan", "ray", "tilt")


def default_config_path() -> Path:
    """Path of the packaged defaults."""
    from resources import resource_path
    return resource_path("kneetrack.toml")


def _read(path: Path) -> dict:
    try:
        with open(path, "rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise InputError(f"{path}: config file not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{path}: invalid TOML: {exc}") from None


def _merge(base: dict, over: dict, path: Path, where: str = "") -> dict:
    out = dict(base)
    for k, v in over.items():
        if k not in base:
            raise InputError(f"{path}: unknown key '{where}{k}'")
        if isinstance(base[k], dict) and isinstance(v, dict):
            out[k] = _merge(base[k], v, path, f"{where}{k}.")
        else:
            out[k] = v
    return out


def load_config(path=None) -> dict:
    """Defaults merged with the user's file (if any)."""
    cfg = _read(default_config_path())
    if path:
        p = Path(path)
        cfg = _merge(cfg, _read(p), p)
    return cfg


def tracking_config_from(section: dict, source: str = "config"):
    """Build a :class:`core.registration.tracking.TrackingConfig` from a ``[tracking]`` table."""
    from core.registration.tracking import LevelConfig, TrackingConfig
    s = dict(section)
    levels = s.pop("levels", None)
    kf_levels = s.pop("keyframe_levels", None)
    sv_levels = s.pop("single_view_levels", None)
    mv_levels = s.pop("multi_view_levels", None)
    try:
        lv = tuple(LevelConfig(**d) for d in levels) if levels else TrackingConfig().levels
        kf = tuple(LevelConfig(**d) for d in kf_levels) if kf_levels is not None else TrackingConfig().keyframe_levels
        sv = tuple(LevelConfig(**d) for d in sv_levels) if sv_levels is not None \
            else TrackingConfig().single_view_levels
        mv = tuple(LevelConfig(**d) for d in mv_levels) if mv_levels is not None \
            else TrackingConfig().multi_view_levels
        cfg = TrackingConfig(levels=lv, keyframe_levels=kf, single_view_levels=sv, multi_view_levels=mv, **s)
    except TypeError as exc:
        raise InputError(f"{source}: bad [tracking] table: {exc}") from None
    if cfg.optimizer not in ("cmaes", "ga"):
        raise InputError(f"{source}: tracking.optimizer must be cmaes or ga, not {cfg.optimizer!r}")
    if cfg.similarity not in ("gc", "ncc"):
        raise InputError(f"{source}: tracking.similarity must be gc or ncc, not {cfg.similarity!r}")
    check_levels(lv + kf + sv + mv, source, cfg.similarity)
    return cfg


def levels_from(tables, source: str, similarity: str = "gc") -> tuple:
    """Validated :class:`core.registration.tracking.LevelConfig` stages from a list of TOML tables."""
    from core.registration.tracking import LevelConfig
    try:
        levels = tuple(LevelConfig(**d) for d in tables)
    except TypeError as exc:
        raise InputError(f"{source}: bad stage table: {exc}") from None
    check_levels(levels, source, similarity)
    return levels


def check_levels(levels, source: str, similarity: str = "gc") -> None:
    """One-line InputError naming ``source`` for the first invalid stage."""
    for v in levels:
        if not 0 < v.scale <= 1.0:
            raise InputError(f"{source}: a stage's scale must be in (0, 1], got {v.scale}")
        if v.drr_method not in ("splat", "raymarch"):
            raise InputError(f"{source}: a stage's drr_method must be splat or raymarch, not {v.drr_method!r}")
        if v.optimizer not in _LEVEL_OPTIMIZERS:
            raise InputError(f"{source}: a stage's optimizer must be one of "
                             f"{', '.join(_LEVEL_OPTIMIZERS)}, not {v.optimizer!r}")
        if v.optimizer in ("lm", "scan") and similarity != "gc":
            raise InputError(f"{source}: optimizer {v.optimizer!r} needs similarity = 'gc'")
        if v.optimizer in ("scan", "ray") and not (v.scan_mm >= 0 and v.scan_step_mm > 0):
            raise InputError(f"{source}: a {v.optimizer!r} stage needs scan_mm >= 0 and scan_step_mm > 0")
        if v.optimizer == "tilt" and not (v.scan_deg >= 0 and v.scan_step_deg > 0):
            raise InputError(f"{source}: a 'tilt' stage needs scan_deg >= 0 and scan_step_deg > 0")
        if v.optimizer == "ray" and not v.max_pixel_mm > 0:
            raise InputError(f"{source}: a 'ray' stage needs max_pixel_mm > 0")


def load_tracking_config(path=None):
    """TrackingConfig from defaults + an optional user file."""
    return tracking_config_from(load_config(path)["tracking"], str(path or default_config_path()))
