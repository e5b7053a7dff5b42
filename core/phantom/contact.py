"""Seat the phantom's femoral condyles on the tibial plateaus (weight-bearing contact).

The planted motion profiles (:mod:`core.phantom.motion`) prescribe all six
Grood–Suntay components independently, so at deep flexion one condyle can
float millimetres above its plateau, which a loaded knee does not do.
:func:`seat_condyles` keeps flexion, internal rotation, anterior and medial
translation and solves, per instant, the proximal translation and the
adduction for which each compartment's bone-to-bone gap equals its gap at
the first instant (the cartilage keeps its thickness).

The gap of a compartment is the smallest signed distance of the tibia's SDF
(:meth:`core.phantom.shapes.Knee.sdf`, or :meth:`core.phantom.mesh_knee.MeshKnee.sdf`
for a knee of real meshes: the phantom's own geometry, not the
fitted knee model of :mod:`core.knee.model`) over femoral surface points on
that condyle's load-bearing (distal and posterior) part.
"""
from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from core.phantom.motion import Motion, relative_pose

__all__ = ["condyle_points_mm", "compartment_gaps_mm", "seat_condyles"]


def condyle_points_mm(knee) -> dict[str, np.ndarray]:
    """'medial' / 'lateral' -> (n, 3) femoral mesh vertices (femur frame, mm) of that condyle.

    Vertices below the condyle centres (y < 0) within 0.35 condyle widths of
    the condyle's mid-sagittal plane ``z = -/+ separation / 2`` (a left knee is
    mirrored in z).
    """
    v = np.asarray(knee.meshes["femur"].vertices, float)
    if knee.shape is None:          # a knee of real meshes (core.phantom.mesh_knee): its femoral ACS
        return _mesh_condyle_points_mm(v, knee.side)
    sep, w = knee.shape.mm("condyle_separation_mm"), knee.shape.mm("condyle_width_mm")
    sgn = 1.0 if knee.side == "right" else -1.0
    out = {}
    for name, zc in (("medial", -0.5 * sep * sgn), ("lateral", 0.5 * sep * sgn)):
        keep = (v[:, 1] < 0.0) & (np.abs(v[:, 2] - zc) < 0.35 * w)
        out[name] = v[keep]
    return out


def _mesh_condyle_points_mm(v: np.ndarray, side: str) -> dict[str, np.ndarray]:
    """Condyle points of a real femur in its ACS (+x anterior, +y proximal, +z right, origin at the knee).

    The distal and posterior condylar surfaces (below the origin, or behind it up
    to 15 mm above), 5-45 mm from the mid-sagittal plane (the notch excluded),
    within 60 mm of the origin; medial is -z for a right knee, +z for a left one.
    """
    near = np.linalg.norm(v, axis=1) < 60.0
    load = (v[:, 1] < 0.0) | ((v[:, 0] < -10.0) & (v[:, 1] < 15.0))
    z = v[:, 2] * (1.0 if side == "right" else -1.0)
    out = {}
    for name, sgn in (("medial", -1.0), ("lateral", 1.0)):
        keep = near & load & (sgn * z > 5.0) & (sgn * z < 45.0)
        out[name] = v[keep]
    return out


def compartment_gaps_mm(knee, T_femur_from_tibia: np.ndarray, points: dict | None = None) -> np.ndarray:
    """(2,) medial and lateral bone-to-bone gaps (mm; negative = overlap) for one relative pose."""
    pts = points or condyle_points_mm(knee)
    T_tf = np.linalg.inv(np.asarray(T_femur_from_tibia, float))
    gaps = []
    for name in ("medial", "lateral"):
        p = pts[name] @ T_tf[:3, :3].T + T_tf[:3, 3]
        gaps.append(float(np.min(knee.sdf("tibia", p))))
    return np.array(gaps)


def seat_condyles(motion: Motion, knee) -> Motion:
    """The same motion with proximal translation and adduction solved for constant compartment gaps.

    Parameters
    ----------
    motion : planted motion (its femur poses are kept).
    knee : the phantom knee (:class:`core.phantom.shapes.Knee`).

    Returns
    -------
    Motion with columns 1 (adduction) and 4 (proximal) of ``joint`` replaced
    and the tibia poses rebuilt; the gaps of instant 0 are kept at every instant.
    """
    pts = condyle_points_mm(knee)
    side = motion.side
    joint = np.array(motion.joint, float)

    def gaps(row):
        return compartment_gaps_mm(knee, relative_pose(*row, side=side), pts)

    target = gaps(joint[0])
    x = joint[0, [1, 4]].copy()
    for i in range(len(joint)):
        row = joint[i].copy()

        def resid(ap, row=row):
            row[1], row[4] = ap
            return gaps(row) - target

        x = least_squares(resid, x, diff_step=1e-3, xtol=1e-6).x
        joint[i, 1], joint[i, 4] = x
    Tf = np.asarray(motion.T_world_from_femur, float)
    Tt = np.array([Tf[i] @ relative_pose(*joint[i], side=side) for i in range(len(joint))])
    return Motion(motion.times_s, joint, Tf, Tt, side, motion.profile)
