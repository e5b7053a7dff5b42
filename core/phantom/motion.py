"""Phantom knee motion: planted Grood-Suntay kinematics and bone poses in the world.

Construction of the relative pose (right knee; both bones' model frames are
their anatomical frames, +x anterior, +y proximal, +z to the subject's right)::

    R_femur_from_tibia = Rz(-flexion) @ Rx(+adduction) @ Ry(+internal_rotation)
    t_femur_from_tibia = -medial * e1 + anterior * e2 + proximal * e3
    e1 = (0, 0, 1)                      femoral ML axis (fixed in the femur)
    e3 = R_femur_from_tibia[:, 1]       tibial long axis
    e2 = Rz(-flexion)[:, 0]             floating axis (= e3 x e1 normalised)

``Rz``, ``Rx``, ``Ry`` are the elementary right-handed rotations about the
femur-frame axes composed intrinsically (z, then the rotated x, then the
rotated y): the Grood-Suntay Cardan z-x-y sequence. ``t`` is the tibial origin
(plateau centre) in the femur frame; ``proximal`` is therefore negative (about
-(condyle radius + joint space)). Positive values mean knee flexion, tibial
adduction (varus), tibial internal rotation and anterior / proximal / medial
displacement of the tibia, identical to :mod:`core.knee.kinematics`.

A left knee is the mirror image ``M = diag(1, 1, -1)``:
``T_left = M @ T_right @ M``, i.e. ``Rz(-flexion) Rx(-adduction) Ry(-internal)``
and ``t = +medial * e1 + ...``, so the anatomical values keep their meaning.

Profiles (``s`` = normalised time 0..1, ``w = (1 - cos 2 pi s) / 2``):

* ``'flexion'``: flexion 0 -> 70 -> 0 deg (``70 w``); internal rotation from the
  Walker coupling table (0, 6.3, 10.5, 13.2, 14.6, 15.0 deg at 0, 20, 40, 60,
  80, 100 deg flexion, linear interpolation); anterior = 4 mm x flexion/70;
  adduction = 1.5 deg x sin(pi s) x ... (small); proximal = neutral - 0.6 mm x
  flexion/70; medial = 0.5 mm x sin(2 pi s).
* ``'lunge'``: flexion 0 -> 95 -> 0 deg, 1.3 x the Walker rotation, anterior up to
  7 mm, larger adduction.
* ``'hop'``: two hops, flexion 0 -> 80 -> 0 deg twice (``80 (1 - cos 4 pi s) / 2``):
  peak angular speed 2.3 x the flexion profile's (160 pi vs 70 pi deg per trial
  duration), 1.1 x the Walker rotation, anterior up to 5 mm (interleaved
  phantoms: fast enough that the 1/60 s between the two cameras matters).

``joint_offset`` adds a constant to every component (a knee built from real
meshes starts from the meshes' own relative pose, not from zero).

The femur moves in the world too (the whole leg moves): it rotates about its
ML axis by 30 % of the flexion (the thigh tilts while the shank swings), a few
degrees out of plane, and translates a few mm.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from core.geometry.transforms import make_pose

__all__ = ["WALKER_FLEXION_DEG", "WALKER_ROTATION_DEG", "walker_internal_rotation_deg",
           "Motion", "make_motion", "relative_pose", "rotx", "roty", "rotz", "MOTIONS"]

WALKER_FLEXION_DEG = np.array([0.0, 20.0, 40.0, 60.0, 80.0, 100.0])
WALKER_ROTATION_DEG = np.array([0.0, 6.3, 10.5, 13.2, 14.6, 15.0])
MOTIONS = ("flexion", "lunge", "hop")
_M = np.diag([1.0, 1.0, -1.0])


def walker_internal_rotation_deg(flexion_deg) -> np.ndarray:
    """Coupled internal tibial rotation (deg) at a flexion (deg), linear in the Walker table."""
    return np.interp(np.asarray(flexion_deg, float), WALKER_FLEXION_DEG, WALKER_ROTATION_DEG)


def rotx(a_deg):
    a = np.deg2rad(a_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def roty(a_deg):
    a = np.deg2rad(a_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rotz(a_deg):
    a = np.deg2rad(a_deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def relative_pose(flexion_deg, adduction_deg, internal_rotation_deg, anterior_mm, proximal_mm,
                  medial_mm, side: str = "right") -> np.ndarray:
    """``T_femur_from_tibia`` (4, 4) from Grood-Suntay values (construction: module docstring)."""
    Rf = rotz(-flexion_deg)
    R = Rf @ rotx(adduction_deg) @ roty(internal_rotation_deg)
    e1 = np.array([0.0, 0.0, 1.0])
    e2 = Rf[:, 0]
    e3 = R[:, 1]
    t = -medial_mm * e1 + anterior_mm * e2 + proximal_mm * e3
    T = make_pose(R, t)
    if side == "left":
        Mh = np.eye(4)
        Mh[:3, :3] = _M
        T = Mh @ T @ Mh
    elif side != "right":
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    return T


@dataclass
class Motion:
    """Planted kinematics at N instants.

    Attributes
    ----------
    times_s : (N,) instant times, s.
    joint : (N, 6) Grood-Suntay values, columns ``JOINT_COLUMNS``
        (flexion_deg, adduction_deg, internal_rotation_deg, anterior_mm, proximal_mm, medial_mm).
    T_world_from_femur, T_world_from_tibia : (N, 4, 4) bone poses.
    side : 'right' | 'left'.
    profile : 'flexion' | 'lunge'.
    """

    times_s: np.ndarray
    joint: np.ndarray
    T_world_from_femur: np.ndarray
    T_world_from_tibia: np.ndarray
    side: str
    profile: str

    JOINT_COLUMNS = ("flexion_deg", "adduction_deg", "internal_rotation_deg",
                     "anterior_mm", "proximal_mm", "medial_mm")

    def __len__(self) -> int:
        return len(self.times_s)

    @property
    def poses(self) -> dict:
        """bone -> (N, 4, 4) ``T_world_from_model``."""
        return {"femur": self.T_world_from_femur, "tibia": self.T_world_from_tibia}

    def column(self, name: str) -> np.ndarray:
        return self.joint[:, self.JOINT_COLUMNS.index(name)]

    def T_femur_from_tibia(self) -> np.ndarray:
        """(N, 4, 4) relative poses."""
        Tf = self.T_world_from_femur
        Rt = np.transpose(Tf[:, :3, :3], (0, 2, 1))
        inv = np.zeros_like(Tf)
        inv[:, :3, :3] = Rt
        inv[:, :3, 3] = -np.einsum("nij,nj->ni", Rt, Tf[:, :3, 3])
        inv[:, 3, 3] = 1.0
        return inv @ self.T_world_from_tibia


def _profile(profile: str, s: np.ndarray, neutral_proximal_mm: float) -> np.ndarray:
    w = 0.5 * (1.0 - np.cos(2.0 * np.pi * s))
    if profile == "flexion":
        flex = 70.0 * w
        rot = walker_internal_rotation_deg(flex)
        ant = 4.0 * flex / 70.0
        add = 1.5 * np.sin(np.pi * s) * w
        prox = neutral_proximal_mm - 0.6 * flex / 70.0
        med = 0.5 * np.sin(2.0 * np.pi * s)
    elif profile == "lunge":
        flex = 95.0 * w
        rot = 1.3 * walker_internal_rotation_deg(flex)
        ant = 7.0 * flex / 95.0
        add = 3.0 * np.sin(np.pi * s) * w
        prox = neutral_proximal_mm - 1.0 * flex / 95.0
        med = 1.0 * np.sin(2.0 * np.pi * s)
    elif profile == "hop":
        # two hops: 0 -> 80 -> 0 deg twice, ~2.3x the flexion profile's peak angular speed
        w2 = 0.5 * (1.0 - np.cos(4.0 * np.pi * s))
        flex = 80.0 * w2
        rot = 1.1 * walker_internal_rotation_deg(flex)
        ant = 5.0 * flex / 80.0
        add = 2.0 * np.sin(2.0 * np.pi * s) * w2
        prox = neutral_proximal_mm - 0.8 * flex / 80.0
        med = 0.8 * np.sin(4.0 * np.pi * s)
    else:
        raise ValueError(f"motion must be one of {MOTIONS}, got {profile!r}")
    return np.column_stack([flex, add, rot, ant, prox, med])


def make_motion(times_s, *, profile: str = "flexion", side: str = "right",
                neutral_proximal_mm: float = -24.5, seed: int = 0, joint_offset=None,
                fraction: float = 1.0) -> Motion:
    """Planted motion at the given instants.

    Parameters
    ----------
    times_s : (N,) instant times (s); the profile spans ``[min, max]``.
    profile : 'flexion' | 'lunge' (module docstring).
    side : 'right' | 'left'.
    neutral_proximal_mm : ``proximal_mm`` at extension (see
        :func:`core.phantom.shapes.neutral_proximal_mm`).
    seed : seeds the small random part of the femur's world motion.
    joint_offset : optional (6,) Grood-Suntay values (``Motion.JOINT_COLUMNS``)
        added to every instant: a start pose other than the neutral one, e.g. a
        real knee's relative pose in its CT (its proximal value is usually 0,
        ``neutral_proximal_mm`` carrying that one).
    fraction : the instants span this fraction of the profile from its start (1 = all of it;
        0.25 = a quarter: slower motion per instant, e.g. for small tests with few frames).

    Returns
    -------
    Motion
    """
    t = np.asarray(times_s, float).reshape(-1)
    span = float(t.max() - t.min()) if len(t) > 1 else 1.0
    s = (t - t.min()) / span if span > 0 else np.zeros_like(t)
    s = s * float(fraction)
    joint = _profile(profile, s, neutral_proximal_mm)
    if joint_offset is not None:
        joint = joint + np.asarray(joint_offset, float).reshape(1, 6)
    rng = np.random.default_rng(seed + 7919)
    # femur in the world: ML axis ~ world z (the mediolateral camera looks along it),
    # a fixed small mis-alignment plus a slow drift.
    base_rv = np.deg2rad(rng.uniform(-3.0, 3.0, 3))
    drift_deg = rng.uniform(-2.0, 2.0, 2)
    drift_mm = rng.uniform(-4.0, 4.0, 3)
    w = 0.5 * (1.0 - np.cos(2.0 * np.pi * s))
    sgn = 1.0 if side == "right" else -1.0
    n = len(t)
    Tf = np.zeros((n, 4, 4))
    Tt = np.zeros((n, 4, 4))
    for i in range(n):
        thigh_deg = 0.3 * joint[i, 0]
        # rotating the femur about +z by +a tilts its shaft posteriorly for a right knee
        R = (Rotation.from_rotvec(base_rv).as_matrix()
             @ rotz(sgn * thigh_deg) @ rotx(drift_deg[0] * w[i]) @ roty(drift_deg[1] * w[i]))
        c = np.array([0.0, 8.0, 0.0]) + drift_mm * w[i]
        Tf[i] = make_pose(R, c)
        Tt[i] = Tf[i] @ relative_pose(*joint[i], side=side)
    return Motion(t, joint, Tf, Tt, side, profile)
