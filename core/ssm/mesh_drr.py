"""DRR of a homogeneous closed surface: attenuation x path length through it, per pixel.

For a solid of constant attenuation ``mu`` (the homogeneous pseudo-CT of
:mod:`core.ssm.pseudo_ct`: 700 HU inside, -1000 HU = 0 outside) the line integral
along a ray is ``mu x`` the length of the ray inside the surface. For a closed,
outward-oriented triangle mesh that length is the sum over the triangles the ray
crosses of ``+distance`` where it leaves (the triangle faces away from the
source) and ``-distance`` where it enters. This module computes that sum
exactly for every pixel centre (``supersample`` x ``supersample`` rays per
pixel, averaged), so it is the limit of the voxelised pseudo-CT's DRR as the
voxel goes to 0, without building a volume: about 1 ms per 128 px image for a
2,000-vertex bone instead of ~0.3 s to voxelise, prepare and ray-march the
volume. :mod:`core.ssm.reconstruct` scores shapes with it; ``tests/core/test_ssm_render.py``
checks it against :func:`core.render.drr.render_drr` of the voxelised
pseudo-CT. Frames: vertices in the model frame (mm), pose ``T_world_from_model``,
camera as in :class:`core.geometry.camera.Camera`.
"""
from __future__ import annotations

import cv2
import numpy as np
from numba import njit

from core.geometry.camera import Camera
from core.geometry.volume import hu_to_mu_per_mm

__all__ = ["render_mesh_drr", "BONE_HU"]

#: Homogeneous bone value of the pseudo-CT (the paper's 700 HU).
BONE_HU = 700.0


@njit(cache=True)
def _thickness_kernel_k(P, faces, K6, Kinv, out, ss):
    """Accumulate signed ray distances (mm) of every triangle into ``out`` (H*ss, W*ss).

    P : (V, 3) vertices in the camera frame (z > 0 in front of the source);
    K6 : fx, skew, cx, fy, cy; Kinv : (3, 3) inverse intrinsics.
    """
    Hs, Ws = out.shape
    inv = 1.0 / ss
    fx, sk, cx, fy, cy = K6[0], K6[1], K6[2], K6[3], K6[4]
    V = P.shape[0]
    uvs = np.empty((V, 2))
    for i in range(V):
        z = P[i, 2]
        if z <= 1e-6:
            uvs[i, 0] = np.nan
            uvs[i, 1] = np.nan
        else:
            uvs[i, 0] = ((fx * P[i, 0] + sk * P[i, 1]) / z + cx + 0.5) * ss - 0.5
            uvs[i, 1] = (fy * P[i, 1] / z + cy + 0.5) * ss - 0.5
    for f in range(faces.shape[0]):
        a = faces[f, 0]
        b = faces[f, 1]
        c = faces[f, 2]
        ua, va = uvs[a, 0], uvs[a, 1]
        ub, vb = uvs[b, 0], uvs[b, 1]
        uc, vc = uvs[c, 0], uvs[c, 1]
        if np.isnan(ua) or np.isnan(ub) or np.isnan(uc):
            continue
        area = (ub - ua) * (vc - va) - (uc - ua) * (vb - va)
        if area == 0.0:
            continue
        u0 = max(int(np.ceil(min(ua, min(ub, uc)))), 0)
        u1 = min(int(np.floor(max(ua, max(ub, uc)))), Ws - 1)
        v0 = max(int(np.ceil(min(va, min(vb, vc)))), 0)
        v1 = min(int(np.floor(max(va, max(vb, vc)))), Hs - 1)
        if u0 > u1 or v0 > v1:
            continue
        # plane of the triangle in the camera frame: n . X = d
        e1x, e1y, e1z = P[b, 0] - P[a, 0], P[b, 1] - P[a, 1], P[b, 2] - P[a, 2]
        e2x, e2y, e2z = P[c, 0] - P[a, 0], P[c, 1] - P[a, 1], P[c, 2] - P[a, 2]
        nx = e1y * e2z - e1z * e2y
        ny = e1z * e2x - e1x * e2z
        nz = e1x * e2y - e1y * e2x
        d = nx * P[a, 0] + ny * P[a, 1] + nz * P[a, 2]
        sgn = 1.0 if area > 0 else -1.0
        for v in range(v0, v1 + 1):
            for u in range(u0, u1 + 1):
                w0 = sgn * ((ub - u) * (vc - v) - (uc - u) * (vb - v))
                w1 = sgn * ((uc - u) * (va - v) - (ua - u) * (vc - v))
                w2 = sgn * ((ua - u) * (vb - v) - (ub - u) * (va - v))
                if w0 < 0 or w1 < 0 or w2 < 0:
                    continue
                # ties (a sample exactly on a shared edge): count it for one of the two triangles only
                if (w0 == 0 and not _owns(ub, vb, uc, vc, sgn)) or \
                        (w1 == 0 and not _owns(uc, vc, ua, va, sgn)) or \
                        (w2 == 0 and not _owns(ua, va, ub, vb, sgn)):
                    continue
                pu = (u + 0.5) * inv - 0.5
                pv = (v + 0.5) * inv - 0.5
                dx = Kinv[0, 0] * pu + Kinv[0, 1] * pv + Kinv[0, 2]
                dy = Kinv[1, 1] * pv + Kinv[1, 2]
                nd = nx * dx + ny * dy + nz
                if nd == 0.0:
                    continue
                length = (d / nd) * np.sqrt(dx * dx + dy * dy + 1.0)
                # outward normal along the ray (nd > 0): the ray leaves the solid here
                if nd > 0:
                    out[v, u] += length
                else:
                    out[v, u] -= length


@njit(cache=True, inline="always")
def _owns(u0, v0, u1, v1, sgn):
    """Top-left rule for the edge (u0, v0) -> (u1, v1) of a triangle of orientation ``sgn``."""
    du = (u1 - u0) * sgn
    dv = (v1 - v0) * sgn
    return dv < 0 or (dv == 0 and du > 0)


def _K6(K: np.ndarray) -> np.ndarray:
    """(6,) K entries used for projection: fx, skew, cx, fy, cy (camera x/z, y/z -> pixels)."""
    return np.array([K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2], 0.0])


def render_mesh_drr(vertices_model_mm: np.ndarray, faces: np.ndarray, T_world_from_model: np.ndarray,
                    camera: Camera, *, bone_hu: float = BONE_HU, supersample: int = 2) -> np.ndarray:
    """DRR of a homogeneous closed surface (module docstring).

    Parameters
    ----------
    vertices_model_mm : (V, 3) vertices, model frame, mm (outward-oriented, closed surface).
    faces : (F, 3) int triangle indices.
    T_world_from_model : (4, 4) pose.
    camera : the view (its size is the output's).
    bone_hu : attenuation inside, HU (outside is air, 0).
    supersample : rays per pixel along each axis, averaged.

    Returns
    -------
    (H, W) float32 line integrals of mu (dimensionless), bone bright on 0.
    """
    T = np.asarray(camera.T_cam_from_world, float) @ np.asarray(T_world_from_model, float)
    V = np.asarray(vertices_model_mm, float)
    P = np.ascontiguousarray(V @ T[:3, :3].T + T[:3, 3])
    ss = max(1, int(supersample))
    H, W = camera.height_px, camera.width_px
    buf = np.zeros((H * ss, W * ss), np.float64)
    _thickness_kernel_k(P, np.ascontiguousarray(faces, np.int64), _K6(camera.K),
                        np.ascontiguousarray(camera.K_inv, float), buf, ss)
    if ss > 1:
        buf = cv2.resize(buf, (W, H), interpolation=cv2.INTER_AREA)
    mu = float(hu_to_mu_per_mm(np.float32(bone_hu)))
    return np.ascontiguousarray(np.maximum(buf, 0.0) * mu, np.float32)
