"""Tibiofemoral contact geometry: condyle tori, plateau tubes, contact spheres, S and S_V.

Following Fig. 1C / 2B of the MbMBT paper:

* Each femoral condyle's posterior surface is a **torus** (femur model frame):
  centre ``c``, unit axis ``a`` (≈ the ML axis), major radius ``R`` (radius of the
  core circle around ``a``), minor radius ``r`` (tube radius). Distance of a point
  ``p`` to its surface: ``sqrt((rho - R)^2 + h^2) - r`` with ``h = (p - c)·a``,
  ``rho = |p - c - h a|``.
* The **contact sphere** of a compartment, at a relative pose, is the sphere of
  radius ``r`` centred on the core circle at the point closest to the tibial
  plateau, i.e. the core-circle point lowest along the tibial long axis
  (tibial ACS +y, expressed in the femur frame ``d``):
  ``centre = c - R * unit(d - (d·a) a)``.
* Each tibial plateau compartment is the inner surface of a **tube** (cylinder,
  tibia model frame): unit axis direction ``b`` (≈ anterior–posterior) and
  radius ``rho_t`` from a least-squares fit to the compartment's upward-facing
  faces; its axis is then placed through the contact sphere's centre at the CT
  (reference) pose, as the paper sets the tube's centroid on the sphere's.
* **Shift** ``S_mm``: distance of the contact-sphere centre from the tube axis
  (0 at the CT pose; congruent contact keeps it small). **Vertical shift**
  ``S_V_mm``: the component of that offset along the tibial long axis (tibial
  ACS +y; positive = sphere centre proximal to the tube axis).

All functions are plain numpy on a few points (no mesh queries) and are
vectorised over (N, 4, 4) stacks of relative poses ``T_femur_from_tibia``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from core.knee.anatomy import _perp_basis, _unit, fit_cylinder
from core.errors import InputError

__all__ = ["Torus", "Tube", "fit_torus", "fit_tube", "torus_distance_mm", "condyle_points",
           "plateau_points", "contact_sphere_centres", "tube_offsets", "COMPARTMENTS",
           "compartment_sign"]

COMPARTMENTS = ("medial", "lateral")


@dataclass
class Torus:
    """Torus in a bone frame (mm): centre (3,), unit axis (3,), major/minor radii, fit rms."""

    centre_mm: np.ndarray
    axis: np.ndarray
    major_radius_mm: float
    minor_radius_mm: float
    rms_mm: float = float("nan")


@dataclass
class Tube:
    """Cylinder surface in a bone frame (mm): a point on the axis (3,), unit axis (3,), radius, fit rms."""

    point_mm: np.ndarray
    axis: np.ndarray
    radius_mm: float
    rms_mm: float = float("nan")


def compartment_sign(compartment: str, side: str) -> float:
    """Sign of the ACS z coordinate of a compartment: lateral = +z on a right knee."""
    if compartment not in COMPARTMENTS:
        raise InputError(f"compartment must be 'medial' or 'lateral', got {compartment!r}")
    s = 1.0 if str(side).lower().startswith("r") else -1.0
    return s if compartment == "lateral" else -s


def torus_distance_mm(torus: Torus, pts_mm) -> np.ndarray:
    """Signed distance (mm, < 0 inside the tube) of (N, 3) points to the torus surface."""
    d = np.asarray(pts_mm, float) - torus.centre_mm
    h = d @ torus.axis
    rho = np.linalg.norm(d - h[:, None] * torus.axis, axis=1)
    return np.hypot(rho - torus.major_radius_mm, h) - torus.minor_radius_mm


def fit_torus(pts_mm, *, axis0, centre0, major0: float | None = None, minor0: float | None = None,
              max_tilt_deg: float = 30.0) -> Torus:
    """Least-squares torus through (N, 3) points (robust soft-L1 loss, one trim pass).

    Parameters
    ----------
    pts_mm : (N, 3) surface points (mm), e.g. a posterior condyle.
    axis0 : (3,) initial axis direction (kept in sense). centre0 : (3,) initial centre.
    major0, minor0 : initial radii (mm); default from the points' spread.
    max_tilt_deg : if the free fit tilts the axis more than this from ``axis0`` or
        gives a major radius over 2.5x the initial outer radius (noisy or
        fragmentary surfaces), the fit is redone with the axis fixed to ``axis0``.
    """
    t = _fit_torus(pts_mm, axis0, centre0, major0, minor0, free_axis=True)
    a0 = _unit(axis0)
    r_out0 = t._outer0
    if abs(t.axis @ a0) < np.cos(np.radians(max_tilt_deg)) or t.major_radius_mm > 2.5 * r_out0:
        t = _fit_torus(pts_mm, axis0, centre0, major0, minor0, free_axis=False)
    del t._outer0
    return t


def _fit_torus(pts_mm, axis0, centre0, major0, minor0, *, free_axis: bool) -> Torus:
    P = np.asarray(pts_mm, float)
    a0 = _unit(axis0)
    c0 = np.asarray(centre0, float)
    u, v = _perp_basis(a0)
    d = P - c0
    h = d @ a0
    rho = np.linalg.norm(d - h[:, None] * a0, axis=1)
    if minor0 is None:
        minor0 = max(0.5 * (np.percentile(h, 95) - np.percentile(h, 5)), 2.0)
    if major0 is None:
        major0 = max(np.median(rho) - minor0, 1.0)

    def unpack(x):
        a = _unit(a0 + x[0] * u + x[1] * v) if free_axis else a0
        return a, c0 + x[2] * u + x[3] * v + x[4] * a0, x[5], x[6]

    def res(x, Q):
        a, c, R, r = unpack(x)
        dd = Q - c
        hh = dd @ a
        rr = np.linalg.norm(dd - hh[:, None] * a, axis=1)
        return np.hypot(rr - R, hh) - r

    out0 = float(major0 + minor0)
    # bounded: axis tilt, centre shift (<= one outer radius), 0 <= R <= 3 outer, 0.5 <= r <= 2 outer
    lo = np.array([-1.0, -1.0, -out0, -out0, -out0, 0.0, 0.5])
    hi = np.array([1.0, 1.0, out0, out0, out0, 3.0 * out0, 2.0 * out0])
    x0 = np.clip(np.array([0, 0, 0, 0, 0, major0, minor0], float), lo + 1e-9, hi - 1e-9)
    sol = least_squares(res, x0, args=(P,), loss="soft_l1", f_scale=0.5, x_scale="jac", bounds=(lo, hi))
    r0 = np.abs(res(sol.x, P))
    keep = r0 < max(3.0 * 1.4826 * np.median(r0), 0.3)
    if 20 < keep.sum() < len(P):
        sol = least_squares(res, sol.x, args=(P[keep],), loss="soft_l1", f_scale=0.5, x_scale="jac",
                            bounds=(lo, hi))
        P = P[keep]
    a, c, R, r = unpack(sol.x)
    rms = float(np.sqrt(np.mean(res(sol.x, P) ** 2)))
    t = Torus(c, a, float(R), float(abs(r)), rms)
    t._outer0 = out0
    return t


def fit_tube(pts_mm, *, axis0, point0, radius0: float) -> Tube:
    """Least-squares cylinder through (N, 3) points (see :func:`core.knee.anatomy.fit_cylinder`)."""
    p, a, r, rms = fit_cylinder(pts_mm, axis0, point0, radius0)
    if a @ _unit(axis0) < 0:
        a = -a
    return Tube(p, a, r, rms)


# ----------------------------------------------------------------------------- surface selection

def _acs_faces(mesh, T_model_from_acs):
    Ti = np.linalg.inv(np.asarray(T_model_from_acs, float))
    c = np.asarray(mesh.triangles_center, float) @ Ti[:3, :3].T + Ti[:3, 3]
    n = np.asarray(mesh.face_normals, float) @ Ti[:3, :3].T
    return c, n


def condyle_points(femur_mesh, T_femur_from_facs, side: str, compartment: str) -> np.ndarray:
    """Face centres (femur model frame, (N, 3) mm) of one condyle's posterior–distal surface.

    Selected in the femoral ACS: on the compartment's side (|z| > 4 mm), in the
    sagittal sector from posterior (180°) to distal (270°) about the ACS origin
    (x–y plane; ±25° margin), on the outer surface (normal pointing away from the
    ML axis), excluding the side walls (|n_z| >= 0.85).
    """
    c, n = _acs_faces(femur_mesh, T_femur_from_facs)
    sgn = compartment_sign(compartment, side)
    theta = np.degrees(np.arctan2(c[:, 1], c[:, 0])) % 360.0
    rho = np.hypot(c[:, 0], c[:, 1])
    radial = (n[:, 0] * c[:, 0] + n[:, 1] * c[:, 1]) / np.maximum(rho, 1e-9)
    rmed = np.median(rho[(sgn * c[:, 2] > 4) & (theta > 180) & (theta < 270)]) if np.any(theta > 180) else 20.0
    sel = ((sgn * c[:, 2] > 4.0) & (theta > 155) & (theta < 295) & (radial > 0.3)
           & (np.abs(n[:, 2]) < 0.85) & (rho > 0.5 * rmed) & (rho < 1.6 * rmed))
    if sel.sum() < 30:
        raise InputError(f"condyle_points: too few {compartment} condyle faces")
    T = np.asarray(T_femur_from_facs, float)
    return c[sel] @ T[:3, :3].T + T[:3, 3]


def plateau_points(tibia_mesh, T_tibia_from_tacs, side: str, compartment: str) -> np.ndarray:
    """Face centres (tibia model frame, (N, 3) mm) of one plateau compartment.

    Selected in the tibial ACS: upward-facing (n_y > 0.6), within 10 mm below and
    6 mm above the ACS origin height, on the compartment's side (|z| > 6 mm, away
    from the spines), and within 20 mm anterior–posterior of the compartment's
    median x.
    """
    c, n = _acs_faces(tibia_mesh, T_tibia_from_tacs)
    sgn = compartment_sign(compartment, side)
    sel = (n[:, 1] > 0.6) & (c[:, 1] > -10.0) & (c[:, 1] < 6.0) & (sgn * c[:, 2] > 6.0)
    if sel.sum() < 30:
        raise InputError(f"plateau_points: too few {compartment} plateau faces")
    xm = np.median(c[sel, 0])
    sel &= np.abs(c[:, 0] - xm) < 20.0
    T = np.asarray(T_tibia_from_tacs, float)
    return c[sel] @ T[:3, :3].T + T[:3, 3]


# ----------------------------------------------------------------------------- contact

def contact_sphere_centres(torus: Torus, T_femur_from_tibia, up_tibia) -> np.ndarray:
    """Contact-sphere centres in the femur frame.

    Parameters
    ----------
    torus : condyle torus (femur model frame).
    T_femur_from_tibia : (4, 4) or (N, 4, 4) relative poses.
    up_tibia : (3,) tibial proximal direction in the tibia model frame (ACS +y).

    Returns
    -------
    (3,) or (N, 3) centres (mm, femur frame): the core-circle point lowest along
    the tibial long axis.
    """
    T = np.asarray(T_femur_from_tibia, float)
    d = T[..., :3, :3] @ np.asarray(up_tibia, float)
    a = torus.axis
    dp = d - (d @ a)[..., None] * a
    dp /= np.linalg.norm(dp, axis=-1, keepdims=True)
    return torus.centre_mm - torus.major_radius_mm * dp


def tube_offsets(tube: Tube, pts_tibia_mm, up_tibia):
    """Offset of points from a tube axis (tibia frame).

    Returns ``(S_mm, S_V_mm)``: the distance from the axis and its component along
    ``up_tibia`` (positive = proximal), shapes (N,) or scalars.
    """
    w = np.asarray(pts_tibia_mm, float) - tube.point_mm
    perp = w - (w @ tube.axis)[..., None] * tube.axis
    return np.linalg.norm(perp, axis=-1), perp @ np.asarray(up_tibia, float)
