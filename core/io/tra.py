"""Autoscoper ``.tra`` pose files: one line per timeline instant, 16 numbers.

Row-major (default) line: ``r11,r12,r13,tx,r21,...,0,0,0,1`` of
``T_world_from_model``; a line of 16 NaN = no pose. Column-major files (as some
Autoscoper versions save) are readable with ``column_major=True``.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from core.errors import InputError
from core.io.atomic import atomic_write_text

__all__ = ["read_tra", "write_tra", "keyframe_indices"]


def read_tra(path, *, column_major: bool = False, n_instants: int | None = None) -> np.ndarray:
    """Read a .tra file -> (N, 4, 4) float64 poses, NaN where an instant has none.

    ``n_instants``: pad with NaN to this many lines (an initial-guess file may
    be shorter than the timeline); longer files are an error.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: pose file not found")
    rows = []
    text_lines = p.read_text(encoding="utf-8-sig").splitlines()
    while text_lines and not text_lines[-1].strip():
        text_lines.pop()  # trailing blank lines are harmless
    for lineno, line in enumerate(text_lines, 1):
        s = line.strip()
        if not s:
            raise InputError(f"{p}:{lineno}: blank line inside the file (use a line of 16 NaN for a missing pose)")
        parts = [x for x in s.replace("\t", ",").replace(" ", ",").split(",") if x != ""]
        if len(parts) != 16:
            raise InputError(f"{p}:{lineno}: expected 16 numbers, got {len(parts)}")
        try:
            v = np.array([float(x) for x in parts])
        except ValueError:
            raise InputError(f"{p}:{lineno}: not a number in {s[:60]!r}") from None
        M = v.reshape(4, 4)
        if column_major:
            M = M.T
        if np.all(np.isnan(M)):
            rows.append(np.full((4, 4), np.nan))
            continue
        if not np.all(np.isfinite(M)):
            raise InputError(f"{p}:{lineno}: partly missing pose (some but not all values NaN)")
        R = M[:3, :3]
        if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-6) or not np.allclose(R.T @ R, np.eye(3), atol=1e-3):
            hint = "" if column_major else " (column-major file? use the column-major option)"
            raise InputError(f"{p}:{lineno}: not a rigid transform{hint}")
        rows.append(M)
    out = np.array(rows).reshape(-1, 4, 4)
    if n_instants is not None:
        if len(out) > n_instants:
            raise InputError(f"{p}: {len(out)} lines but the timeline has {n_instants} instants")
        if len(out) < n_instants:
            out = np.concatenate([out, np.full((n_instants - len(out), 4, 4), np.nan)])
    return out


def write_tra(path, poses: np.ndarray, *, overwrite: bool = False) -> None:
    """Write (N, 4, 4) poses row-major, NaN lines for missing instants (atomic)."""
    P = np.asarray(poses, dtype=float).reshape(-1, 4, 4)
    lines = []
    for M in P:
        if not np.all(np.isfinite(M)):
            lines.append(",".join(["NaN"] * 16))
        else:
            lines.append(",".join(repr(float(x)) for x in M.reshape(16)))
    atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)


def keyframe_indices(poses: np.ndarray) -> np.ndarray:
    """Indices of instants that carry a pose."""
    P = np.asarray(poses).reshape(-1, 16)
    return np.flatnonzero(np.all(np.isfinite(P), axis=1))
