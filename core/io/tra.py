"""Autoscoper ``.tra`` pose files: one line per timeline instant, 16 numbers.

Row-major (default) line: ``r11,r12,r13,tx,r21,...,0,0,0,1`` of
``T_world_from_model``; a line of 16 NaN = no pose. Column-major files (as some
Autoscoper versions save) are readable with ``column_major=True``.

**Autoscoper's volume frame.** Autoscoper poses a TIFF volume in its own frame,
not in kneetrack's (``core.io.volumes``: ``x = sx i, y = sy j, z = sz k`` for
column i, row j, page k). Read from Autoscoper's source
(``libautoscoper/src/gpu/VolumeDescription.cpp``: ``invScale``/``invTrans``;
``gpu/opencl/RayCaster.cpp`` ``setInvModelView`` and
``gpu/opencl/kernel/RayCaster.cl`` / ``gpu/cuda/RayCaster_kernels.cu``: the
sample at normalised texture coordinate ``(p.x, 1 - p.y, -p.z)`` of the box
``[0,1] x [0,1] x [-1,0]``, texel centres at ``(n + 1/2) / dim``), a voxel's
centre is at

    x = sx (i + 1/2),  y = sy (H - 1/2 - j),  z = -sz (k + 1/2)

in mm, where (i, j, k) index the array *after* ``VolumeFlip``
(``VolumeDescription.cpp`` ``flipVolume``: a flipped axis reads
``i -> W - 1 - i``). The crop to the non-zero bounding box Autoscoper makes
cancels out of this, and the pivot (``transCenter``) only moves the
manipulator; the pose curves it saves are ``T_world_from_volume`` in that frame
(``Tracker.cpp`` ``trackFrame``: modelview = camera⁻¹ · pose), written
row-major by ``AutoscoperMainWindow::save_tracking_results``. kneetrack reads a
flipped TIFF mirrored the same way, so between the two frames lies the proper
rigid transform ``diag(1, -1, -1)`` plus a translation
(:func:`T_model_from_autoscoper`), whatever the flips.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from core.errors import InputError
from core.io.atomic import atomic_write_text
from core.io.volumes import tiff_T_model_from_voxel

__all__ = ["MAX_TRANSLATION_MM", "read_tra", "write_tra", "keyframe_indices", "autoscoper_T_volume_from_voxel",
           "T_model_from_autoscoper", "autoscoper_from_kneetrack", "kneetrack_from_autoscoper", "apply_frame"]


#: A pose whose translation exceeds this (mm) is not a pose of a bone in a lab (10 m).
MAX_TRANSLATION_MM = 1.0e4


def read_tra(path, *, column_major: bool = False, n_instants: int | None = None, exact: bool = False) -> np.ndarray:
    """Read a .tra file -> (N, 4, 4) float64 poses, NaN where an instant has none.

    Every filled line must be a proper rigid transform: finite, rotation
    orthonormal with determinant +1 (a mirror is not a pose), last row
    ``0,0,0,1``, translation within :data:`MAX_TRANSLATION_MM`.

    ``n_instants``: the timeline's length; a longer file is an error. A shorter
    one is padded with NaN lines (an initial-guess file may stop after its
    last keyframe), unless ``exact`` (tracked or exported poses: one line per
    instant, so a file cut short is an error).
    """
    p = Path(path)
    if not p.is_file():                   # a folder, a link loop, a broken link or nothing: said as such
        from core.io.toml_file import missing_file_message
        raise InputError(missing_file_message(p, "pose file"))
    rows = []
    try:
        text_lines = p.read_text(encoding="utf-8-sig").splitlines()
    except UnicodeDecodeError:
        raise InputError(f"{p}: not a text pose file (not UTF-8)") from None
    except OSError as exc:
        raise InputError(f"{p}: cannot read the pose file ({exc.strerror or exc})") from None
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
            raise InputError(f"{p}:{lineno}: partly missing pose (some values NaN or infinite)")
        R = M[:3, :3]
        if not np.allclose(M[3], [0, 0, 0, 1], atol=1e-6) or not np.allclose(R.T @ R, np.eye(3), atol=1e-3):
            hint = "" if column_major else " (column-major file? use the column-major option)"
            raise InputError(f"{p}:{lineno}: not a rigid transform{hint}")
        if np.linalg.det(R) < 0:
            raise InputError(f"{p}:{lineno}: rotation has determinant -1 (a mirror, not a rigid pose)")
        if np.linalg.norm(M[:3, 3]) > MAX_TRANSLATION_MM:
            raise InputError(f"{p}:{lineno}: translation {np.linalg.norm(M[:3, 3]):.3g} mm is not a plausible "
                             f"pose (more than {MAX_TRANSLATION_MM:g} mm from the origin)")
        rows.append(M)
    if not rows:
        raise InputError(f"{p}: empty pose file (no line)")
    out = np.array(rows).reshape(-1, 4, 4)
    if n_instants is not None:
        if len(out) > n_instants:
            raise InputError(f"{p}: {len(out)} lines but the timeline has {n_instants} instants")
        if len(out) < n_instants:
            if exact:
                raise InputError(f"{p}: {len(out)} lines but the timeline has {n_instants} instants "
                                 f"(one line per instant; 16 NaN for an instant without a pose)")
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


# --- Autoscoper's volume frame (module docstring) ----------------------------------

def autoscoper_T_volume_from_voxel(shape_ijk, voxel_size_mm, flip=(0, 0, 0)) -> np.ndarray:
    """Autoscoper's volume frame of a TIFF stack, in the *stored* voxel indices.

    Parameters
    ----------
    shape_ijk : (W, H, D): columns, rows, pages as stored.
    voxel_size_mm : (sx, sy, sz), Autoscoper's ``VoxelSize``.
    flip : (fx, fy, fz) 0/1, Autoscoper's ``VolumeFlip``.

    Returns
    -------
    (4, 4) affine, stored (col i, row j, page k) -> Autoscoper volume mm:
    ``(sx (i' + 1/2), sy (H - 1/2 - j'), -sz (k' + 1/2))`` with ``i' = W - 1 - i``
    when x is flipped (else ``i' = i``), likewise j', k'. Its determinant is
    negative for an odd number of flips (the mirror Autoscoper applies).
    """
    W, H, D = (float(x) for x in np.asarray(shape_ijk).reshape(3))
    sx, sy, sz = (float(x) for x in np.asarray(voxel_size_mm, dtype=float).reshape(3))
    fx, fy, fz = (int(x) for x in np.asarray(flip).reshape(3))
    T = np.eye(4)
    # x = sx (i' + 1/2), i' = i or W - 1 - i
    T[0, 0], T[0, 3] = (-sx, sx * (W - 0.5)) if fx else (sx, 0.5 * sx)
    # y = sy (H - 1/2 - j'), j' = j or H - 1 - j
    T[1, 1], T[1, 3] = (sy, 0.5 * sy) if fy else (-sy, sy * (H - 0.5))
    # z = -sz (k' + 1/2), k' = k or D - 1 - k
    T[2, 2], T[2, 3] = (sz, -sz * (D - 0.5)) if fz else (-sz, -0.5 * sz)
    return T


def T_model_from_autoscoper(shape_ijk, voxel_size_mm, flip=(0, 0, 0), offset_mm=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Rigid ``T_model_from_volume``: Autoscoper's volume frame -> kneetrack's model frame.

    For a TIFF stack read by kneetrack with the same ``flip`` (and ``offset_mm``)
    as Autoscoper's ``VolumeFlip``: ``tiff_T_model_from_voxel @ inv(autoscoper_T_volume_from_voxel)``,
    which is ``diag(1, -1, -1)`` with translation ``(-sx/2, sy (H - 1/2), -sz/2) + offset``
    for every flip (the flips cancel). Shape (W, H, D) as stored.
    """
    A = tiff_T_model_from_voxel(shape_ijk, voxel_size_mm, flip, offset_mm)
    B = autoscoper_T_volume_from_voxel(shape_ijk, voxel_size_mm, flip)
    return A @ np.linalg.inv(B)


def apply_frame(poses: np.ndarray, T_from_to: np.ndarray) -> np.ndarray:
    """``poses @ T_from_to`` for (4, 4) or (N, 4, 4) poses, NaN poses kept NaN."""
    P = np.asarray(poses, dtype=float)
    out = P @ np.asarray(T_from_to, dtype=float)
    return out


def autoscoper_from_kneetrack(T_world_from_model, shape_ijk, voxel_size_mm, *, flip=(0, 0, 0),
                              offset_mm=(0.0, 0.0, 0.0)) -> np.ndarray:
    """kneetrack pose(s) -> Autoscoper's: ``T_world_from_volume = T_world_from_model @ T_model_from_volume``.

    ``T_world_from_model`` (4, 4) or (N, 4, 4) (NaN = no pose) of a TIFF volume
    of stored shape (W, H, D), ``voxel_size_mm``, ``flip`` and ``offset_mm`` as
    kneetrack reads it; returns the same shape, the poses Autoscoper's ``.tra`` holds.
    """
    return apply_frame(T_world_from_model, T_model_from_autoscoper(shape_ijk, voxel_size_mm, flip, offset_mm))


def kneetrack_from_autoscoper(T_world_from_volume, shape_ijk, voxel_size_mm, *, flip=(0, 0, 0),
                              offset_mm=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Autoscoper pose(s) (its ``.tra``) -> kneetrack's ``T_world_from_model``; inverse of
    :func:`autoscoper_from_kneetrack`."""
    T = T_model_from_autoscoper(shape_ijk, voxel_size_mm, flip, offset_mm)
    return apply_frame(T_world_from_volume, np.linalg.inv(T))
