"""Grood–Suntay joint coordinate system (JCS) of the tibiofemoral joint.

Frames
------
Both anatomical coordinate systems (ACS, see :mod:`core.knee.anatomy`) are
right-handed with **x anterior, y proximal (superior), z to the subject's
right**. So z is *lateral* for a right knee and *medial* for a left knee.

JCS (Grood & Suntay 1983)
-------------------------
* e1, femoral fixed axis: femoral ACS z (medial–lateral).
* e3, tibial fixed axis: tibial ACS y (long axis).
* e2, floating axis: ``e3 x e1`` normalised (≈ anterior).

The rotation of the tibial ACS in the femoral ACS is the z-x-y Cardan
sequence ``R_facs_from_tacs = Rz(a) @ Rx(b) @ Ry(c)`` (a about e1, b about e2,
c about e3). The translation is the vector ``H`` from the femoral ACS origin to
the tibial ACS origin, decomposed on the (non-orthogonal) JCS axes:
``H = q1 e1 + q2 e2 + q3 e3``.

Sign convention (identical anatomical meaning for right and left knees)
-----------------------------------------------------------------------
=================================  ==========  =========
output (positive meaning)          right knee  left knee
=================================  ==========  =========
``flexion_deg`` (flexion)          -a          -a
``adduction_deg`` (varus)          +b          -b
``internal_rotation_deg``          +c          -c
``anterior_mm`` (tibia anterior)   +q2         +q2
``proximal_mm`` (tibia proximal)   +q3         +q3
``medial_mm`` (tibia medial)       -q1         +q1
=================================  ==========  =========

i.e. positive values are knee flexion, tibial adduction (varus), tibial
internal rotation, and anterior, proximal and medial translation of the tibial
origin relative to the femoral origin. At the reference pose where both ACS
coincide every coordinate is 0. ``proximal_mm`` is usually negative (the
tibial plateau centre lies below the femoral condyle axis).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

__all__ = ["JointCoordinates", "grood_suntay", "relative_pose_from_joint",
           "joint_from_relative_pose", "JC_NAMES"]

#: Field names in order (also the kinematics.csv column order).
JC_NAMES = ("flexion_deg", "adduction_deg", "internal_rotation_deg",
            "anterior_mm", "proximal_mm", "medial_mm")


@dataclass
class JointCoordinates:
    """Grood–Suntay coordinates of the tibia relative to the femur.

    Each field is a float or an (N,) array (degrees / mm, signs in the module
    docstring). NaN where a pose is missing.
    """

    flexion_deg: float | np.ndarray = 0.0
    adduction_deg: float | np.ndarray = 0.0
    internal_rotation_deg: float | np.ndarray = 0.0
    anterior_mm: float | np.ndarray = 0.0
    proximal_mm: float | np.ndarray = 0.0
    medial_mm: float | np.ndarray = 0.0

    def as_array(self) -> np.ndarray:
        """(6,) or (N, 6) array in :data:`JC_NAMES` order."""
        return np.stack([np.asarray(getattr(self, f.name), float) for f in fields(self)], axis=-1)

    @classmethod
    def from_array(cls, a) -> "JointCoordinates":
        """Inverse of :meth:`as_array`; (6,) gives floats, (N, 6) gives arrays."""
        a = np.asarray(a, float)
        if a.ndim == 1:
            return cls(*[float(x) for x in a])
        return cls(*[a[:, i].copy() for i in range(6)])

    def __len__(self) -> int:
        return int(np.size(self.flexion_deg))

    def __getitem__(self, idx) -> "JointCoordinates":
        return JointCoordinates.from_array(np.atleast_2d(self.as_array())[idx])


def _side_sign(side: str) -> float:
    s = str(side).lower()
    if s in ("right", "r"):
        return 1.0
    if s in ("left", "l"):
        return -1.0
    raise ValueError(f"side must be 'right' or 'left', got {side!r}")


def _rot_zxy(a, b, c) -> np.ndarray:
    """(N, 3, 3) ``Rz(a) @ Rx(b) @ Ry(c)`` for (N,) angles in radians."""
    ca, sa, cb, sb, cc, sc = np.cos(a), np.sin(a), np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    R = np.empty(np.shape(a) + (3, 3))
    R[..., 0, 0] = ca * cc - sa * sb * sc
    R[..., 0, 1] = -sa * cb
    R[..., 0, 2] = ca * sc + sa * sb * cc
    R[..., 1, 0] = sa * cc + ca * sb * sc
    R[..., 1, 1] = ca * cb
    R[..., 1, 2] = sa * sc - ca * sb * cc
    R[..., 2, 0] = -cb * sc
    R[..., 2, 1] = sb
    R[..., 2, 2] = cb * cc
    return R


def joint_from_relative_pose(T_facs_from_tacs, side: str) -> JointCoordinates:
    """Grood–Suntay coordinates from the tibial ACS pose in the femoral ACS.

    Parameters
    ----------
    T_facs_from_tacs : (4, 4) or (N, 4, 4) pose of the tibial ACS in the femoral ACS (mm).
    side : 'right' or 'left'.

    Returns
    -------
    JointCoordinates with floats for one pose, (N,) arrays for N poses.
    """
    T = np.asarray(T_facs_from_tacs, float)
    single = T.ndim == 2
    T = T.reshape(-1, 4, 4)
    sgn = _side_sign(side)
    R = T[:, :3, :3]
    with np.errstate(invalid="ignore"):
        b = np.arcsin(np.clip(R[:, 2, 1], -1.0, 1.0))
        a = np.arctan2(-R[:, 0, 1], R[:, 1, 1])
        c = np.arctan2(-R[:, 2, 0], R[:, 2, 2])
        e1 = np.broadcast_to(np.array([0.0, 0.0, 1.0]), R[:, :, 1].shape)
        e3 = R[:, :, 1]
        e2 = np.cross(e3, e1)
        e2 /= np.linalg.norm(e2, axis=1, keepdims=True)
        E = np.stack([e1, e2, e3], axis=2)          # columns e1, e2, e3
        H = T[:, :3, 3]
        q = np.full_like(H, np.nan)
        ok = np.all(np.isfinite(E.reshape(len(E), -1)), axis=1) & np.all(np.isfinite(H), axis=1)
        if np.any(ok):
            q[ok] = np.linalg.solve(E[ok], H[ok][..., None])[..., 0]
    out = JointCoordinates(
        flexion_deg=-np.rad2deg(a),
        adduction_deg=sgn * np.rad2deg(b),
        internal_rotation_deg=sgn * np.rad2deg(c),
        anterior_mm=q[:, 1],
        proximal_mm=q[:, 2],
        medial_mm=-sgn * q[:, 0],
    )
    if single:
        out = JointCoordinates.from_array(out.as_array()[0])
    return out


def grood_suntay(T_world_from_femur, T_world_from_tibia, T_femur_from_facs,
                 T_tibia_from_tacs, side: str) -> JointCoordinates:
    """Tibiofemoral Grood–Suntay coordinates from the two bone poses.

    Parameters
    ----------
    T_world_from_femur, T_world_from_tibia : (4, 4) or (N, 4, 4) bone (model
        frame) poses in any common frame (mm); NaN poses give NaN coordinates.
    T_femur_from_facs, T_tibia_from_tacs : (4, 4) ACS of each bone in its model
        frame (from :mod:`core.knee.anatomy`).
    side : 'right' or 'left' (signs: module docstring).

    Returns
    -------
    JointCoordinates (floats for single poses, (N,) arrays for stacks).
    """
    Tf = np.asarray(T_world_from_femur, float)
    Tt = np.asarray(T_world_from_tibia, float)
    single = Tf.ndim == 2 and Tt.ndim == 2
    Tf = Tf.reshape(-1, 4, 4)
    Tt = Tt.reshape(-1, 4, 4)
    T_femur_from_tibia = _inv_stack(Tf) @ Tt
    T = relative_acs_pose(T_femur_from_tibia, T_femur_from_facs, T_tibia_from_tacs)
    jc = joint_from_relative_pose(T, side)
    if single:
        jc = JointCoordinates.from_array(jc.as_array()[0])
    return jc


def relative_acs_pose(T_femur_from_tibia, T_femur_from_facs, T_tibia_from_tacs) -> np.ndarray:
    """``T_facs_from_tacs = inv(T_femur_from_facs) @ T_femur_from_tibia @ T_tibia_from_tacs``.

    Accepts (4, 4) or (N, 4, 4) ``T_femur_from_tibia``; returns the same shape.
    """
    Tft = np.asarray(T_femur_from_tibia, float)
    Tfa = np.asarray(T_femur_from_facs, float)
    return _inv_stack(Tfa[None])[0] @ Tft @ np.asarray(T_tibia_from_tacs, float)


def relative_pose_from_joint(jc: JointCoordinates, T_femur_from_facs, T_tibia_from_tacs,
                             side: str) -> np.ndarray:
    """Inverse Grood–Suntay: joint coordinates -> ``T_femur_from_tibia``.

    Parameters
    ----------
    jc : JointCoordinates (floats or (N,) arrays; degrees, mm).
    T_femur_from_facs, T_tibia_from_tacs : (4, 4) ACS poses in the model frames.
    side : 'right' or 'left'.

    Returns
    -------
    (4, 4) or (N, 4, 4) pose of the tibia model frame in the femur model frame.
    """
    arr = np.asarray(jc.as_array(), float)
    single = arr.ndim == 1
    arr = arr.reshape(-1, 6)
    sgn = _side_sign(side)
    a = -np.deg2rad(arr[:, 0])
    b = sgn * np.deg2rad(arr[:, 1])
    c = sgn * np.deg2rad(arr[:, 2])
    R = _rot_zxy(a, b, c)
    e1 = np.array([0.0, 0.0, 1.0])
    e3 = R[:, :, 1]
    e2 = np.cross(e3, e1)
    e2 /= np.linalg.norm(e2, axis=1, keepdims=True)
    q1 = -sgn * arr[:, 5]
    q2 = arr[:, 3]
    q3 = arr[:, 4]
    H = q1[:, None] * e1 + q2[:, None] * e2 + q3[:, None] * e3
    T = np.tile(np.eye(4), (len(arr), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = H
    out = np.asarray(T_femur_from_facs, float) @ T @ _inv_stack(np.asarray(T_tibia_from_tacs, float)[None])[0]
    return out[0] if single else out


def _inv_stack(T: np.ndarray) -> np.ndarray:
    """Inverse of (N, 4, 4) rigid poses."""
    R = T[:, :3, :3]
    Rt = np.transpose(R, (0, 2, 1))
    out = np.tile(np.eye(4), (len(T), 1, 1))
    out[:, :3, :3] = Rt
    out[:, :3, 3] = -(Rt @ T[:, :3, 3][..., None])[..., 0]
    return out
