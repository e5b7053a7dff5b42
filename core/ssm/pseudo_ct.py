"""Voxelise a closed surface into a homogeneous pseudo-CT (the paper's 0.5 mm, 700 / -1000 HU).

Voxel centres inside the surface get ``inside_hu`` (700, cortical-like bone), the rest
``outside_hu`` (-1000, air). Inside is decided exactly per voxel column (the
column's ray along k is intersected with every triangle and the crossings toggle
inside/outside: the parity rule of slice-by-slice voxelisation), so it is exact for
a closed mesh at the voxel centres. The volume's model frame is the mesh's frame:
``Volume.T_model_from_voxel`` maps voxel indices to mesh coordinates (mm).
"""
from __future__ import annotations

import numpy as np
from numba import njit

from core.errors import InputError
from core.geometry.volume import Volume

__all__ = ["pseudo_ct_from_mesh", "inside_grid", "PSEUDO_CT_VOXEL_MM", "INSIDE_HU", "OUTSIDE_HU"]

PSEUDO_CT_VOXEL_MM = 0.5
INSIDE_HU = 700.0
OUTSIDE_HU = -1000.0


@njit(cache=True)
def _toggle_kernel(tri, shape, out):
    """For every triangle (in voxel index coordinates) toggle the first voxel of each column above it."""
    ni, nj, nk = shape[0], shape[1], shape[2]
    for f in range(tri.shape[0]):
        ax, ay, az = tri[f, 0, 0], tri[f, 0, 1], tri[f, 0, 2]
        bx, by, bz = tri[f, 1, 0], tri[f, 1, 1], tri[f, 1, 2]
        cx, cy, cz = tri[f, 2, 0], tri[f, 2, 1], tri[f, 2, 2]
        area = (bx - ax) * (cy - ay) - (cx - ax) * (by - ay)
        if area == 0.0:
            continue
        sgn = 1.0 if area > 0 else -1.0
        i0 = max(int(np.ceil(min(ax, min(bx, cx)))), 0)
        i1 = min(int(np.floor(max(ax, max(bx, cx)))), ni - 1)
        j0 = max(int(np.ceil(min(ay, min(by, cy)))), 0)
        j1 = min(int(np.floor(max(ay, max(by, cy)))), nj - 1)
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                w0 = sgn * ((bx - i) * (cy - j) - (cx - i) * (by - j))
                w1 = sgn * ((cx - i) * (ay - j) - (ax - i) * (cy - j))
                w2 = sgn * ((ax - i) * (by - j) - (bx - i) * (ay - j))
                if w0 < 0 or w1 < 0 or w2 < 0:
                    continue
                if (w0 == 0 and not _owns(bx, by, cx, cy, sgn)) or \
                        (w1 == 0 and not _owns(cx, cy, ax, ay, sgn)) or \
                        (w2 == 0 and not _owns(ax, ay, bx, by, sgn)):
                    continue
                s = w0 + w1 + w2
                z = (w0 * az + w1 * bz + w2 * cz) / s
                k = int(np.ceil(z))
                if k < 0:
                    k = 0
                if k < nk:
                    out[i, j, k] ^= 1


@njit(cache=True, inline="always")
def _owns(u0, v0, u1, v1, sgn):
    du = (u1 - u0) * sgn
    dv = (v1 - v0) * sgn
    return dv < 0 or (dv == 0 and du > 0)


def inside_grid(vertices_mm: np.ndarray, faces: np.ndarray, voxel_size_mm: float = PSEUDO_CT_VOXEL_MM, *,
                margin_vox: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Boolean inside-grid of a closed surface.

    Parameters
    ----------
    vertices_mm : (V, 3) vertices (mesh frame, mm); faces : (F, 3) triangles.
    voxel_size_mm : isotropic voxel.
    margin_vox : empty voxels on every side.

    Returns
    -------
    inside : (I, J, K) bool, voxel (i, j, k) centre at ``origin + voxel_size_mm * (i, j, k)``.
    T_model_from_voxel : (4, 4) affine voxel index -> mesh frame mm.
    """
    v = np.asarray(vertices_mm, float)
    f = np.asarray(faces, np.int64)
    if len(v) < 4 or len(f) < 4:
        raise InputError("pseudo-CT: the mesh has fewer than 4 vertices / faces")
    h = float(voxel_size_mm)
    origin = v.min(0) - margin_vox * h
    shape = np.ceil((v.max(0) - origin) / h).astype(int) + margin_vox + 1
    if np.prod(shape.astype(float)) > 4e8:
        raise InputError(f"pseudo-CT: the grid would have {np.prod(shape.astype(float)):.3g} voxels "
                         f"(bone of {np.ptp(v, 0).round()} mm at {h} mm)")
    tri = np.ascontiguousarray(((v - origin) / h)[f])
    tog = np.zeros(tuple(int(s) for s in shape), np.uint8)
    _toggle_kernel(tri, np.array(shape, np.int64), tog)
    inside = (np.bitwise_xor.accumulate(tog, axis=2) & 1).astype(bool)
    T = np.eye(4)
    T[:3, :3] *= h
    T[:3, 3] = origin
    return inside, T


def pseudo_ct_from_mesh(vertices_mm: np.ndarray, faces: np.ndarray, *,
                        voxel_size_mm: float = PSEUDO_CT_VOXEL_MM, inside_hu: float = INSIDE_HU,
                        outside_hu: float = OUTSIDE_HU, source: str = "pseudo-CT") -> Volume:
    """Homogeneous pseudo-CT (HU) of a closed surface, in the surface's frame (module docstring)."""
    inside, T = inside_grid(vertices_mm, faces, voxel_size_mm)
    hu = np.where(inside, np.float32(inside_hu), np.float32(outside_hu)).astype(np.float32)
    return Volume(hu, T, source=source)
