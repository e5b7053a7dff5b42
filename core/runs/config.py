"""The run configuration: one typed, validated :class:`RunConfig` per run.

Every entry point (CLI, GUI, Python API, benchmarks) builds it once with
:func:`load_run_config` and passes the object on; nothing below reads TOML.
Layers, each overriding a subset of the one before:

1. the packaged defaults ``resources/kneetrack.toml`` (every key, documented);
2. optionally a preset ``resources/presets/<name>.toml`` (the GUI's Budget:
   ``quick`` | ``normal`` | ``thorough``; ``kneetrack track --preset``);
3. optionally the user's file (``--config FILE``).

An unknown key, a value of the wrong type, a value outside its choices or
bounds (dataclass field metadata in :mod:`core.registration.settings`) is an
:class:`core.errors.InputError` naming the file and the key, raised before any
work starts. Arrays of stage tables (``[[tracking.levels]]``) replace the
whole schedule; inside a stage, omitted keys take the stage defaults.
"""
from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, replace
from pathlib import Path

from core.errors import InputError
from core.io.toml_file import read_toml
from core.registration.settings import AimtConfig, LevelConfig, MbmbtConfig, TrackingConfig
from resources import resource_path

__all__ = ["RunConfig", "load_run_config", "default_config_path", "preset_path", "PRESETS", "config_from_dict"]

#: Presets shipped in ``resources/presets`` (the GUI's Budget menu, in this order).
PRESETS = ("quick", "normal", "thorough")


@dataclass(frozen=True)
class RunConfig:
    """Everything a run's computation reads.

    Attributes
    ----------
    tracking : single-body tracking (``[tracking]``; also MbMBT's step 1).
    mbmbt : multibody tracking (``[mbmbt]``).
    aimt : interleaved biplane tracking (``[aimt]``).
    sources : the files merged, in order (for messages and provenance).
    """

    tracking: TrackingConfig = TrackingConfig()
    mbmbt: MbmbtConfig = MbmbtConfig()
    aimt: AimtConfig = AimtConfig()
    sources: tuple[str, ...] = ()

    def with_optimizer(self, name: str | None) -> "RunConfig":
        """The papers' GA (``'ga'``) or CMA-ES for the coarse stages (``--optimizer``); None = unchanged."""
        if name is None:
            return self
        return replace(self, tracking=self.tracking.with_optimizer(name))


_SECTIONS = {"tracking": TrackingConfig, "mbmbt": MbmbtConfig, "aimt": AimtConfig}


def default_config_path() -> Path:
    """Path of the packaged defaults."""
    return resource_path("kneetrack.toml")


def preset_path(name: str) -> Path:
    """Path of the packaged preset ``name`` (one of :data:`PRESETS`)."""
    if name not in PRESETS:
        raise InputError(f"preset {name!r}: unknown (choose {', '.join(PRESETS)})")
    return resource_path(f"presets/{name}.toml")


def _read(path: Path) -> dict:
    return read_toml(path, "config file")          # one-line errors naming the file


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(base[k], v) if isinstance(base.get(k), dict) and isinstance(v, dict) else v
    return out


def _type_name(tp) -> str:
    return getattr(tp, "__name__", str(tp))


def _check_scalar(value, tp, where: str, src: str):
    """``value`` converted to ``tp`` (float accepts int; bool is not a number) or an InputError."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if type(None) in args and value in (None, "none"):
            return None
        tp = next(a for a in args if a is not type(None))
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{src}: {where} must be a number, not {value!r}")
        if not math.isfinite(value):
            raise InputError(f"{src}: {where} must be a finite number, not {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{src}: {where} must be an integer, not {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise InputError(f"{src}: {where} must be a string, not {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise InputError(f"{src}: {where} must be true or false, not {value!r}")
        return value
    raise TypeError(f"unsupported setting type {tp!r} for {where}")  # a programming error, not input


def _check_bounds(value, meta: dict, where: str, src: str) -> None:
    if value is None:
        return
    if "choices" in meta and value not in meta["choices"]:
        raise InputError(f"{src}: {where} must be one of {', '.join(map(str, meta['choices']))}, not {value!r}")
    if "min" in meta and value < meta["min"]:
        raise InputError(f"{src}: {where} must be >= {meta['min']}, got {value}")
    if "gt" in meta and not value > meta["gt"]:
        raise InputError(f"{src}: {where} must be > {meta['gt']}, got {value}")
    if "max" in meta and value > meta["max"]:
        raise InputError(f"{src}: {where} must be <= {meta['max']}, got {value}")


def _build(cls, table, where: str, src: str):
    """An instance of dataclass ``cls`` from a TOML table, every key checked."""
    if not isinstance(table, dict):
        raise InputError(f"{src}: {where.rstrip('.')} must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k in table:
        if k not in fields:
            raise InputError(f"{src}: unknown key '{where}{k}'")
    kw = {}
    for name, f in fields.items():
        if name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise InputError(f"{src}: {where}{name} is missing")
            continue
        tp, v = hints[name], table[name]
        if typing.get_origin(tp) is tuple:          # a schedule: array of stage tables
            if not isinstance(v, list):
                raise InputError(f"{src}: {where}{name} must be an array of tables ([[{where}{name}]])")
            kw[name] = tuple(_build(LevelConfig, d, f"{where}{name}[{k}].", src) for k, d in enumerate(v))
        else:
            kw[name] = _check_scalar(v, tp, f"{where}{name}", src)
            _check_bounds(kw[name], f.metadata, f"{where}{name}", src)
    obj = cls(**kw)
    for problem in (obj.problems() if hasattr(obj, "problems") else []):
        raise InputError(f"{src}: [{where.rstrip('.')}] {problem}")
    return obj


def config_from_dict(doc: dict, src: str = "config") -> RunConfig:
    """A validated :class:`RunConfig` from a complete merged document (every section present)."""
    for k in doc:
        if k not in _SECTIONS:
            raise InputError(f"{src}: unknown section [{k}] (known: {', '.join(_SECTIONS)})")
    parts = {name: _build(cls, doc.get(name, {}), f"{name}.", src) for name, cls in _SECTIONS.items()}
    return RunConfig(**parts, sources=(src,))


def load_run_config(path=None, *, preset: str | None = None, optimizer: str | None = None) -> RunConfig:
    """The run configuration: packaged defaults, then ``preset``, then the user's file ``path``.

    Parameters
    ----------
    path : the user's TOML file (None = none).
    preset : one of :data:`PRESETS` (None = none; ``normal`` equals the defaults).
    optimizer : ``--optimizer`` (``'cmaes'`` | ``'ga'``) applied last (None = the files').

    Raises
    ------
    InputError naming the file and the key for anything invalid.
    """
    base_path = default_config_path()
    doc = _read(base_path)
    cfg = config_from_dict(doc, str(base_path))
    sources = [str(base_path)]
    layers = ([preset_path(preset)] if preset is not None else []) + ([Path(path)] if path else [])
    for p in layers:          # each layer checked on its own: an error names that file
        doc = _merge(doc, _read(p))
        cfg = config_from_dict(doc, str(p))
        sources.append(str(p))
    cfg = replace(cfg, sources=tuple(sources))
    if cfg.tracking.optimizer == "ga":      # `optimizer = "ga"` in a file means what --optimizer ga means
        cfg = cfg.with_optimizer("ga")
    if optimizer is not None:
        if optimizer not in ("cmaes", "ga"):
            raise InputError(f"--optimizer: unknown optimiser {optimizer!r} (choose cmaes or ga)")
        cfg = cfg.with_optimizer(optimizer)
    return cfg
