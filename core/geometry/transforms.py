"""Rigid poses as 4x4 homogeneous matrices.

Conventions (used everywhere in kneetrack):

* A pose ``T_a_from_b`` is a float64 (4, 4) rigid transform, column vectors:
  ``p_a = T_a_from_b @ p_b``. Chains must match inner frames:
  ``T_femur_from_tibia = invert(T_world_from_femur) @ T_world_from_tibia``.
* Lengths in mm, angles in degrees unless the name says ``_rad``.
* A 6-vector ``[tx_mm, ty_mm, tz_mm, rx_deg, ry_deg, rz_deg]`` exists only at the
  optimiser boundary: translation followed by a rotation vector (axis * angle,
  degrees). :func:`pose_from_params` / :func:`params_from_pose` convert.
* :func:`perturb_about` applies such a 6-vector *about a centre and in a given
  axis frame* (e.g. the bone centre, camera axes), so that rotation and
  translation parameters do not couple.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

__all__ = [
    "identity", "make_pose", "invert", "compose", "apply", "apply_vectors",
    "pose_from_params", "params_from_pose", "perturb_about",
    "rotation_angle_deg", "is_rigid", "translation_pose", "orthonormalize",
]


def identity() -> np.ndarray:
    """(4, 4) identity pose."""
    return np.eye(4)


def make_pose(R: np.ndarray, t_mm: np.ndarray) -> np.ndarray:
    """Pose from a (3, 3) rotation and a (3,) translation in mm."""
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(t_mm, dtype=float).reshape(3)
    return T


def translation_pose(t_mm) -> np.ndarray:
    """Pure translation pose."""
    return make_pose(np.eye(3), t_mm)


def invert(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid (4, 4) pose (exact, uses R.T)."""
    T = np.asarray(T, dtype=float)
    R = T[:3, :3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ T[:3, 3]
    return out


def compose(*Ts: np.ndarray) -> np.ndarray:
    """Product ``Ts[0] @ Ts[1] @ ...`` (left to right, as written)."""
    out = np.eye(4)
    for T in Ts:
        out = out @ np.asarray(T, dtype=float)
    return out


def apply(T: np.ndarray, pts_mm: np.ndarray) -> np.ndarray:
    """Apply a pose to points: (N, 3) or (3,) in frame b -> frame a."""
    T = np.asarray(T, dtype=float)
    p = np.asarray(pts_mm, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def apply_vectors(T: np.ndarray, vecs: np.ndarray) -> np.ndarray:
    """Rotate direction vectors (N, 3) or (3,) (no translation)."""
    return np.asarray(vecs, dtype=float) @ np.asarray(T, dtype=float)[:3, :3].T


def rotation_from_rotvec_rad(rv) -> np.ndarray:
    """(3,) rotation vector (rad) -> (3, 3) rotation matrix (Rodrigues; cheap for one vector)."""
    x, y, z = (float(a) for a in np.asarray(rv, dtype=float).reshape(3))
    th2 = x * x + y * y + z * z
    if th2 < 1e-12:  # second-order series
        s, c = 1.0 - th2 / 6.0, 0.5 - th2 / 24.0
    else:
        th = np.sqrt(th2)
        s, c = np.sin(th) / th, (1.0 - np.cos(th)) / th2
    return np.array([[1.0 - c * (y * y + z * z), c * x * y - s * z, c * x * z + s * y],
                     [c * x * y + s * z, 1.0 - c * (x * x + z * z), c * y * z - s * x],
                     [c * x * z - s * y, c * y * z + s * x, 1.0 - c * (x * x + y * y)]])


def pose_from_params(params) -> np.ndarray:
    """6-vector [t_mm(3), rotvec_deg(3)] -> (4, 4) pose."""
    p = np.asarray(params, dtype=float).reshape(6)
    R = Rotation.from_rotvec(np.deg2rad(p[3:])).as_matrix()
    return make_pose(R, p[:3])


def params_from_pose(T: np.ndarray) -> np.ndarray:
    """(4, 4) pose -> 6-vector [t_mm(3), rotvec_deg(3)]."""
    T = np.asarray(T, dtype=float)
    rv = np.rad2deg(Rotation.from_matrix(T[:3, :3]).as_rotvec())
    return np.concatenate([T[:3, 3], rv])


def perturb_about(T_world_from_model: np.ndarray, delta_params, center_world_mm,
                  R_world_from_axes: np.ndarray | None = None) -> np.ndarray:
    """Apply a 6-vector increment about a centre, expressed in given axes.

    The increment rotates the body about ``center_world_mm`` (rotation vector
    given in the ``axes`` frame, e.g. camera axes) and then translates it by
    ``t`` (also in the ``axes`` frame). Result is ``T_world_from_model``.

    Parameters
    ----------
    T_world_from_model : (4, 4) starting pose.
    delta_params : (6,) [t_mm(3), rotvec_deg(3)] in the axes frame.
    center_world_mm : (3,) rotation centre in world coordinates.
    R_world_from_axes : (3, 3) orientation of the axes frame; identity = world.
    """
    d = np.asarray(delta_params, dtype=float).reshape(6)
    A = np.eye(3) if R_world_from_axes is None else np.asarray(R_world_from_axes, float)
    R_axes = rotation_from_rotvec_rad(np.deg2rad(d[3:]))
    R_world = A @ R_axes @ A.T
    c = np.asarray(center_world_mm, dtype=float).reshape(3)
    t_world = A @ d[:3]
    D = make_pose(R_world, c + t_world - R_world @ c)
    return D @ np.asarray(T_world_from_model, dtype=float)


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Nearest rigid pose (SVD of the rotation part): stops rounding drift of long pose chains."""
    T = np.array(T, dtype=float)
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    T[:3, :3] = R
    T[3] = [0.0, 0.0, 0.0, 1.0]
    return T


def rotation_angle_deg(T: np.ndarray) -> float:
    """Angle (deg) of the rotation part of a pose."""
    R = np.asarray(T, dtype=float)[:3, :3]
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.rad2deg(np.arccos(c)))


def is_rigid(T: np.ndarray, tol: float = 1e-6) -> bool:
    """True if T is a proper rigid transform (orthonormal, det +1, last row 0001)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        return False
    R = T[:3, :3]
    return (np.allclose(R.T @ R, np.eye(3), atol=tol)
            and abs(np.linalg.det(R) - 1.0) < tol
            and np.allclose(T[3], [0, 0, 0, 1], atol=tol))
