"""TOML files: reading with one-line errors, and writing values (the one helper of every TOML reader/writer).

:func:`read_toml` is what ``trial.toml``, run configs, ``study.toml`` and
Autoscoper cfg sidecars are read with: every problem is one
:class:`core.errors.InputError` line naming the file (a folder, a broken
link, a link loop or a missing file said as such; not UTF-8; invalid TOML with
tomllib's line and column). A UTF-8 byte-order mark is accepted, as the other
readers accept it. :func:`toml_value` writes one value.
"""
from __future__ import annotations

import json
import math
import os
import re
import tomllib
from pathlib import Path

import numpy as np

from core.errors import InputError

__all__ = ["read_toml", "toml_value", "missing_file_message"]


def missing_file_message(p: Path, what: str) -> str:
    """Why ``p`` is not a readable ``what`` file: a folder, a broken link, a link loop, or absent."""
    p = Path(p)
    try:
        if p.is_dir():
            return f"{p}: is a folder, not a {what}"
    except OSError:
        pass
    if p.is_symlink():
        try:
            p.resolve(strict=True)
        except RuntimeError:
            return f"{p}: symbolic link loop"
        except OSError as exc:
            if getattr(exc, "errno", None) == 40:      # ELOOP
                return f"{p}: symbolic link loop"
            return f"{p}: broken symbolic link"
    return f"{p}: {what} not found"


def read_toml(path, what: str = "TOML file") -> dict:
    """The document of the TOML file ``path`` (a UTF-8 BOM is accepted).

    ``what`` names the file in messages ("config file", "trial file", ...).
    Raises InputError (one line naming the file and the problem).
    """
    p = Path(path)
    try:
        data = p.read_bytes()
    except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
        raise InputError(missing_file_message(p, what)) from None
    except OSError as exc:
        if getattr(exc, "errno", None) == 40:          # ELOOP
            raise InputError(f"{p}: symbolic link loop") from None
        raise InputError(f"{p}: cannot read the {what} ({exc.strerror or exc})") from None
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        line = data[:exc.start].count(b"\n") + 1
        raise InputError(f"{p}: not a text (TOML) file: not UTF-8 (byte 0x{data[exc.start]:02x} on line "
                         f"{line})") from None
    if "\x00" in text:
        raise InputError(f"{p}: not a text file (NUL bytes); a {what} is TOML text")
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = re.sub(r"\s*\((at line \d+, column \d+)\)$", r" \1", str(exc))
        raise InputError(f"{p}: not valid TOML (invalid TOML syntax: {msg})") from None


def toml_value(v) -> str:
    """One value as TOML text: bool, int, finite float, str / path, or a list of these.

    Raises ValueError for a non-finite float or another type (a bug of the caller: every
    value written was validated).
    """
    if isinstance(v, (bool, np.bool_)):
        return "true" if v else "false"
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        f = float(v)
        if not math.isfinite(f):
            raise ValueError(f"non-finite number {f} cannot be written")
        return repr(f)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, os.PathLike):
        return json.dumps(Path(v).as_posix())
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    raise ValueError(f"cannot write {type(v).__name__} to TOML")
