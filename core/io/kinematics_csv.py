"""Kinematics file formats: ``kinematics.csv`` (read/write), ``ligaments.csv``, OpenSim ``.mot``.

All writers are atomic and refuse to replace an existing file unless
``overwrite=True`` (``--force``).

* ``kinematics.csv``: columns :data:`KINEMATICS_COLUMNS` = ``index,time_s`` then
  the Grood–Suntay coordinates :data:`JC_COLUMNS` of the tibia relative to the
  femur (degrees, mm; signs: :mod:`core.knee.kinematics`, whose ``JC_NAMES`` are
  these names in this order); empty fields (NaN) where a bone has no pose.
* ``ligaments.csv``: ``index,time_s`` then ``<name>_length_mm,<name>_strain`` per
  ligament; strain = (L − L_ref) / L_ref with L_ref the length at the reference
  (CT) pose (dimensionless; 0.05 = 5 % elongation).
* ``.mot`` (OpenSim motion, inDegrees=yes): columns ``time`` then
  ``knee_flexion_<s>, knee_adduction_<s>, knee_rotation_<s>`` (deg) and
  ``knee_tx_<s>, knee_ty_<s>, knee_tz_<s>`` (m: anterior, proximal, medial
  translation, OpenSim lengths are metres), ``<s>`` = r | l.

Joint coordinates are passed as an (N, 6) array in :data:`JC_COLUMNS` order or as
any object with ``as_array()`` giving one (``core.knee.kinematics.JointCoordinates``).
"""
from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.errors import InputError
from core.io.atomic import atomic_write_text

__all__ = ["JC_COLUMNS", "KINEMATICS_COLUMNS", "KinematicsTable", "read_kinematics_csv",
           "write_kinematics_csv", "write_ligaments_csv", "write_mot"]

#: Joint-coordinate columns of kinematics.csv, in order (= ``core.knee.kinematics.JC_NAMES``).
JC_COLUMNS = ("flexion_deg", "adduction_deg", "internal_rotation_deg", "anterior_mm", "proximal_mm", "medial_mm")
#: The full kinematics.csv header.
KINEMATICS_COLUMNS = ("index", "time_s") + JC_COLUMNS


@dataclass(frozen=True)
class KinematicsTable:
    """Contents of a ``kinematics.csv``.

    Attributes
    ----------
    index : (N,) int64 instant indices.
    times_s : (N,) instant times, s.
    values : (N, 6) joint coordinates in :data:`JC_COLUMNS` order (deg, mm); NaN = no pose.
    """

    index: np.ndarray
    times_s: np.ndarray
    values: np.ndarray

    def __len__(self) -> int:
        return len(self.index)

    def as_dict(self) -> dict:
        """``{column: (N,)}`` for the six :data:`JC_COLUMNS`."""
        return {c: self.values[:, k] for k, c in enumerate(JC_COLUMNS)}


def _fmt(v: float, nd: int = 6) -> str:
    return "" if not math.isfinite(v) else f"{v:.{nd}f}"


def _jc_array(jc, n: int) -> np.ndarray:
    a = jc.as_array() if hasattr(jc, "as_array") else np.asarray(jc, float)
    a = np.atleast_2d(np.asarray(a, float))
    if a.shape != (n, 6):
        raise ValueError(f"joint coordinates: expected ({n}, 6), got {a.shape}")
    return a


def write_kinematics_csv(path, times_s, jc, *, overwrite: bool = False) -> None:
    """Write ``kinematics.csv`` (columns :data:`KINEMATICS_COLUMNS`; NaN -> empty field).

    Parameters
    ----------
    times_s : (N,) instant times, s.
    jc : (N, 6) joint coordinates (:data:`JC_COLUMNS` order) or an object with ``as_array()``.
    """
    t = np.asarray(times_s, float).reshape(-1)
    a = _jc_array(jc, len(t))
    lines = [",".join(KINEMATICS_COLUMNS)]
    for i, (ti, row) in enumerate(zip(t, a)):
        lines.append(",".join([str(i), _fmt(ti, 6)] + [_fmt(v) for v in row]))
    atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)


def read_kinematics_csv(path) -> KinematicsTable:
    """Read a ``kinematics.csv`` -> :class:`KinematicsTable`.

    Needs the columns :data:`KINEMATICS_COLUMNS` (in any order; others are
    ignored); empty cells and ``nan`` read as NaN; ``index`` must hold integers.
    Raises InputError naming the file (and line) for a missing file or column, a
    line with a wrong number of fields, or a non-number.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: kinematics file not found")
    with p.open(newline="", encoding="utf-8-sig") as fh:
        rows = [r for r in csv.reader(fh) if any(c.strip() for c in r)]
    if not rows:
        raise InputError(f"{p}: empty file")
    head = [h.strip() for h in rows[0]]
    missing = [c for c in KINEMATICS_COLUMNS if c not in head]
    if missing:
        raise InputError(f"{p}: missing column(s) {', '.join(missing)}")
    cols = [head.index(c) for c in KINEMATICS_COLUMNS]
    data = np.full((len(rows) - 1, len(KINEMATICS_COLUMNS)), np.nan)
    for k, row in enumerate(rows[1:]):
        lineno = k + 2
        if len(row) != len(head):
            raise InputError(f"{p}:{lineno}: expected {len(head)} fields, got {len(row)}")
        for j, c in enumerate(cols):
            s = row[c].strip()
            if s:
                try:
                    data[k, j] = float(s)
                except ValueError:
                    raise InputError(f"{p}:{lineno}: column {head[c]}: not a number {s[:30]!r}") from None
    index = data[:, 0]
    if not np.all(np.isfinite(index)) or not np.all(index == np.round(index)):
        raise InputError(f"{p}: column index must hold integers on every line")
    return KinematicsTable(index.astype(np.int64), data[:, 1].copy(), data[:, 2:].copy())


def write_ligaments_csv(path, times_s, lengths_mm: dict, ref_lengths_mm: dict, *, overwrite: bool = False) -> None:
    """Write ``ligaments.csv``: length (mm) and strain per ligament per instant.

    Parameters
    ----------
    times_s : (N,) s.
    lengths_mm : ``{name: (N,) L3D mm}`` (NaN where unknown).
    ref_lengths_mm : ``{name: L_ref mm}`` (length at the CT pose); strain = (L - L_ref) / L_ref.
    """
    t = np.asarray(times_s, float).reshape(-1)
    names = list(lengths_mm)
    head = ["index", "time_s"]
    for n in names:
        head += [f"{n}_length_mm", f"{n}_strain"]
    L = {n: np.asarray(lengths_mm[n], float).reshape(-1) for n in names}
    for n in names:
        if len(L[n]) != len(t):
            raise ValueError(f"ligament {n}: {len(L[n])} lengths for {len(t)} instants")
    lines = [",".join(head)]
    for i, ti in enumerate(t):
        row = [str(i), _fmt(ti)]
        for n in names:
            ref = float(ref_lengths_mm[n])
            row += [_fmt(L[n][i], 4), _fmt((L[n][i] - ref) / ref, 6)]
        lines.append(",".join(row))
    atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)


def write_mot(path, times_s, jc, *, side: str = "right", name: str = "kneetrack",
              overwrite: bool = False) -> None:
    """Write an OpenSim ``.mot`` of the six knee coordinates (module docstring).

    Parameters
    ----------
    times_s : (N,) s.
    jc : (N, 6) joint coordinates (:data:`JC_COLUMNS` order, deg and mm) or an object
        with ``as_array()``; rows with NaN are kept with ``nan`` values (OpenSim reads them).
    side : 'right' | 'left' (column suffix r | l).
    name : first header line.
    """
    t = np.asarray(times_s, float).reshape(-1)
    a = _jc_array(jc, len(t))
    s = "r" if str(side).lower().startswith("r") else "l"
    cols = ["time", f"knee_flexion_{s}", f"knee_adduction_{s}", f"knee_rotation_{s}",
            f"knee_tx_{s}", f"knee_ty_{s}", f"knee_tz_{s}"]
    lines = [name, "version=1", f"nRows={len(t)}", f"nColumns={len(cols)}", "inDegrees=yes",
             "endheader", "\t".join(cols)]
    for ti, row in zip(t, a):
        vals = list(row[:3]) + list(row[3:] / 1000.0)
        lines.append("\t".join([f"{ti:.6f}"] + [("nan" if not math.isfinite(v) else f"{v:.8f}") for v in vals]))
    atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)
