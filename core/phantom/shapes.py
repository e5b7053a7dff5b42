"""Procedural knee bones: signed distance functions, meshes and CT volumes.

Frames
------
Each bone is built directly in its **anatomical** frame (OpenSim style), which is
also its model frame (the volume's physical frame and the mesh frame), in mm:
+x anterior, +y superior (proximal), +z to the subject's right (lateral for a
right knee). A left knee is the mirror image in z of the right one.

* Femur origin: midpoint of the two condyle centres. Each condyle's posterior
  surface, in its mid-sagittal plane ``z = -/+ condyle_separation/2`` (medial /
  lateral for a right knee), is a circle of radius ``medial/lateral_condyle_radius``
  centred on the z axis (the "posterior cylinder" of each condyle).
* Tibia origin: midpoint between the two plateau compartment centres (which lie
  under the condyle centres, ``z = -/+ condyle_separation/2``) at plateau surface
  level (y = 0 is the mean height of the two compartment rims).

Geometry is a signed distance function (SDF, mm, negative inside) made of
rounded primitives joined by smooth unions; the mesh is the marching-cubes
zero level set of the SDF on the CT grid, the CT is a partial-volume rendering
of the same SDF, so mesh and volume agree to a fraction of a voxel.

CT intensities: -1000 HU outside the bone (no soft tissue in the sub-volume),
cortical shell ``cortical_hu`` (default 1300) of ``cortical_thickness_mm``
(thicker in the diaphysis), textured cancellous bone (~300 HU +- noise) in the
epiphyses, marrow (~40 HU) in the diaphysis. The surface threshold
(``SURFACE_HU``) is the HU midway between air and cortical bone: the mesh lies
where the volume crosses it.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import trimesh
from scipy.ndimage import gaussian_filter

from core.geometry.volume import Volume

__all__ = ["KneeShape", "Knee", "make_knee", "femur_sdf", "tibia_sdf", "BONES",
           "AIR_HU", "CORTICAL_HU", "SURFACE_HU", "project_to_surface"]

BONES = ("femur", "tibia")
AIR_HU = -1000.0
CORTICAL_HU = 1300.0
#: HU where the volume crosses the bone surface (midway air / cortical).
SURFACE_HU = 0.5 * (AIR_HU + CORTICAL_HU)


# --------------------------------------------------------------------------------------
# shape parameters
# --------------------------------------------------------------------------------------
@dataclass(frozen=True)
class KneeShape:
    """Shape parameters of the phantom knee (lengths in mm before ``scale``).

    All lengths are multiplied by ``scale`` when the bones are built (use
    :meth:`mm` to read a scaled value).

    Attributes
    ----------
    femur_shaft_length_mm : femoral shaft included above the metaphysis.
    femur_shaft_radius_mm : outer radius of the femoral shaft.
    medial_condyle_radius_mm, lateral_condyle_radius_mm : radius of each
        condyle's posterior circle (sagittal plane).
    condyle_separation_mm : ML distance between the two condyle centres.
    condyle_width_mm : ML width of each condyle.
    trochlea_groove_depth_mm : depth of the patellar groove.
    medial_plateau_width_mm, lateral_plateau_width_mm : ML distance from the
        tibial origin to the medial / lateral plateau rim.
    plateau_depth_mm : AP depth of the tibial plateau.
    medial_plateau_concavity_mm, lateral_plateau_concavity_mm : depth of each
        compartment's dish (medial concave, lateral flatter).
    tibia_shaft_length_mm, tibia_shaft_radius_mm : tibial shaft included below
        the metaphysis, and its radius.
    fibula_offset_mm : lateral distance of the fibular head centre from the tibial origin.
    fibula_radius_mm : fibular shaft radius (head is 1.6x).
    cortical_thickness_mm : cortical shell in the epiphyses (diaphysis: 2.5x).
    joint_space_mm : bone-to-bone gap at the compartment centres at extension
        (the cartilage, invisible on CT).
    scale : global size factor.
    """

    femur_shaft_length_mm: float = 70.0
    femur_shaft_radius_mm: float = 13.0
    medial_condyle_radius_mm: float = 21.5
    lateral_condyle_radius_mm: float = 19.5
    condyle_separation_mm: float = 44.0
    condyle_width_mm: float = 22.0
    trochlea_groove_depth_mm: float = 5.0
    medial_plateau_width_mm: float = 38.0
    lateral_plateau_width_mm: float = 36.0
    plateau_depth_mm: float = 48.0
    medial_plateau_concavity_mm: float = 3.0
    lateral_plateau_concavity_mm: float = 1.0
    tibia_shaft_length_mm: float = 65.0
    tibia_shaft_radius_mm: float = 12.0
    fibula_offset_mm: float = 31.0
    fibula_radius_mm: float = 6.5
    cortical_thickness_mm: float = 1.5
    joint_space_mm: float = 4.0
    scale: float = 1.0

    def mm(self, name: str) -> float:
        """Scaled value of a length parameter (mm)."""
        return float(getattr(self, name)) * float(self.scale)

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def random(cls, seed: int) -> "KneeShape":
        """A plausible random knee (population member), reproducible from ``seed``.

        Each length varies by ~6 % (1 sd, clipped at 2 sd) around the default,
        ``scale`` by ~6 %; the medial condyle stays larger than the lateral one
        and the medial plateau more concave than the lateral one.
        """
        rng = np.random.default_rng(seed)
        base = cls()
        vals = {}
        for f in dataclasses.fields(cls):
            v = getattr(base, f.name)
            if f.name in ("scale",):
                vals[f.name] = float(1.0 + 0.06 * np.clip(rng.standard_normal(), -2, 2))
            elif f.name in ("cortical_thickness_mm", "joint_space_mm"):
                vals[f.name] = float(v * (1.0 + 0.1 * np.clip(rng.standard_normal(), -2, 2)))
            elif f.name.endswith("concavity_mm") or f.name == "trochlea_groove_depth_mm":
                vals[f.name] = float(v * (1.0 + 0.15 * np.clip(rng.standard_normal(), -2, 2)))
            else:
                vals[f.name] = float(v * (1.0 + 0.06 * np.clip(rng.standard_normal(), -2, 2)))
        if vals["medial_condyle_radius_mm"] <= vals["lateral_condyle_radius_mm"] + 0.5:
            vals["medial_condyle_radius_mm"] = vals["lateral_condyle_radius_mm"] + 1.0
        if vals["medial_plateau_concavity_mm"] <= vals["lateral_plateau_concavity_mm"] + 0.5:
            vals["medial_plateau_concavity_mm"] = vals["lateral_plateau_concavity_mm"] + 1.0
        return cls(**vals)


# --------------------------------------------------------------------------------------
# SDF primitives (numpy, vectorised over (..., 3) points)
# --------------------------------------------------------------------------------------
def _smin(a, b, k):
    """Polynomial smooth union (k = blend radius, mm)."""
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _smax(a, b, k):
    """Smooth intersection (use ``_smax(a, -b, k)`` to subtract b)."""
    return -_smin(-a, -b, k)


def _extrude_rounded(d2, z, zc, half_w, rr):
    """Extrude a 2-D SDF ``d2`` along z about ``zc`` with half width, rounded edges ``rr``."""
    wx = d2 + rr
    wy = np.abs(z - zc) - half_w + rr
    return np.minimum(np.maximum(wx, wy), 0.0) + np.hypot(np.maximum(wx, 0.0), np.maximum(wy, 0.0)) - rr


def _capsule2(x, y, ax, ay, bx, by, r):
    """2-D capsule SDF between (ax, ay) and (bx, by), radius r."""
    px, py = x - ax, y - ay
    dx, dy = bx - ax, by - ay
    h = np.clip((px * dx + py * dy) / (dx * dx + dy * dy), 0.0, 1.0)
    return np.hypot(px - dx * h, py - dy * h) - r


def _capsule3(p, a, b, r):
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    pa = p - a
    ba = b - a
    h = np.clip((pa @ ba) / (ba @ ba), 0.0, 1.0)
    return _norm3(pa - h[..., None] * ba) - r


def _norm3(q):
    return np.sqrt(q[..., 0] * q[..., 0] + q[..., 1] * q[..., 1] + q[..., 2] * q[..., 2])


def _sphere(p, c, r):
    c = np.asarray(c, float)
    return np.sqrt((p[..., 0] - c[0]) ** 2 + (p[..., 1] - c[1]) ** 2 + (p[..., 2] - c[2]) ** 2) - r


def _rounded_box(p, lo, hi, rr):
    lo = np.asarray(lo, float)
    hi = np.asarray(hi, float)
    c = 0.5 * (lo + hi)
    b = 0.5 * (hi - lo) - rr
    q = np.abs(p - c) - b
    return _norm3(np.maximum(q, 0.0)) + np.minimum(q.max(axis=-1), 0.0) - rr


def _ycyl(p, cx, cz, r, y0, y1, rr=1.0):
    """Capped cylinder along y (axis at x=cx, z=cz), from y0 to y1, rounded edges."""
    d2 = np.hypot(p[..., 0] - cx, p[..., 2] - cz) - r
    yc = 0.5 * (y0 + y1)
    return _extrude_rounded(d2, p[..., 1], yc, 0.5 * (y1 - y0), rr)


def _ellipse_cyl(p, cx, cz, a, c, y0, y1, rr):
    """Elliptic cylinder along y (semi-axes a along x, c along z), approximate SDF."""
    qx = (p[..., 0] - cx)
    qz = (p[..., 2] - cz)
    k0 = np.hypot(qx / a, qz / c)
    k1 = np.hypot(qx / a ** 2, qz / c ** 2)
    d2 = k0 * (k0 - 1.0) / np.maximum(k1, 1e-9)
    return _extrude_rounded(d2, p[..., 1], 0.5 * (y0 + y1), 0.5 * (y1 - y0), rr)


def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


# --------------------------------------------------------------------------------------
# bones (right knee, anatomical frame)
# --------------------------------------------------------------------------------------
def _femur_dims(s: KneeShape) -> dict:
    rm, rl = s.mm("medial_condyle_radius_mm"), s.mm("lateral_condyle_radius_mm")
    r = 0.5 * (rm + rl)
    sep, w = s.mm("condyle_separation_mm"), s.mm("condyle_width_mm")
    d = dict(rm=rm, rl=rl, r=r, sep=sep, w=w,
             xt=0.75 * r, yt=0.55 * r, rt=0.9 * r,     # trochlea cylinder centre / radius
             xs=0.3 * r, rs=s.mm("femur_shaft_radius_mm"),
             y_meta=1.5 * r, groove=s.mm("trochlea_groove_depth_mm"), scale=s.scale)
    d["y_top"] = d["y_meta"] + s.mm("femur_shaft_length_mm")
    d["z_med"] = -0.5 * sep - 0.5 * w      # medial side wall
    d["z_lat"] = 0.5 * sep + 0.5 * w
    return d


def femur_sdf(p: np.ndarray, shape: KneeShape) -> np.ndarray:
    """Signed distance (mm, < 0 inside) of the right femur, points (..., 3) in the femur frame."""
    d = _femur_dims(shape)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    sc = d["scale"]
    rr = 0.4 * d["w"]
    out = None
    for zc, rc in ((-0.5 * d["sep"], d["rm"]), (0.5 * d["sep"], d["rl"])):
        # sagittal profile: posterior circle of radius rc about (0, 0), capsule towards the trochlea
        d2 = _capsule2(x, y, 0.0, 0.0, d["xt"], d["yt"], rc)
        cond = _extrude_rounded(d2, z, zc, 0.5 * d["w"], rr)
        out = cond if out is None else np.minimum(out, cond)
    # trochlea: cylinder along z spanning both condyles, with a groove (torus) carved anteriorly
    d2t = np.hypot(x - d["xt"], y - d["yt"]) - d["rt"]
    troch = _extrude_rounded(d2t, z, 0.5 * (d["z_med"] + d["z_lat"]) + 1.0 * sc,
                             0.5 * (d["z_lat"] - d["z_med"]) - 3.0 * sc, 6.0 * sc)
    out = _smin(out, troch, 3.0 * sc)
    g_r = 9.0 * sc
    z_g = 2.0 * sc
    R_major = d["rt"] + g_r - d["groove"]
    q = np.hypot(np.hypot(x - d["xt"], y - d["yt"]) - R_major, z - z_g)
    tor = np.maximum(q - g_r, d["xt"] - x)          # anterior half only
    out = _smax(out, -tor, 2.0 * sc)
    # metaphysis block above the condyles (roof of the intercondylar notch)
    block = _rounded_box(p, (-0.55 * d["r"], 0.3 * d["r"], d["z_med"] + 3.0 * sc),
                         (d["xt"] + 0.5 * d["rt"], d["y_meta"] + 10.0 * sc, d["z_lat"] - 3.0 * sc), 7.0 * sc)
    out = _smin(out, block, 4.0 * sc)
    # shaft with a flare into the metaphysis
    shaft = _ycyl(p, d["xs"], 0.0, d["rs"], d["y_meta"] - 15.0 * sc, d["y_top"], 1.5 * sc)
    out = _smin(out, shaft, 12.0 * sc)
    # epicondyles
    out = _smin(out, _sphere(p, (0.1 * d["r"], 0.35 * d["r"], d["z_med"] + 3.0 * sc), 8.0 * sc), 3.0 * sc)
    out = _smin(out, _sphere(p, (0.0, 0.3 * d["r"], d["z_lat"] + 1.0 * sc), 7.0 * sc), 3.0 * sc)
    # cut the shaft flat at the top (keeps the bone closed and the end flat)
    out = np.maximum(out, y - d["y_top"])
    return out


def _tibia_dims(s: KneeShape) -> dict:
    rm, rl = s.mm("medial_condyle_radius_mm"), s.mm("lateral_condyle_radius_mm")
    dm, dl = s.mm("medial_plateau_concavity_mm"), s.mm("lateral_plateau_concavity_mm")
    wm, wl = s.mm("medial_plateau_width_mm"), s.mm("lateral_plateau_width_mm")
    a = 0.5 * s.mm("plateau_depth_mm")
    # compartment rim heights chosen so that both condyles sit on their dish
    # bottoms at the same tibial height (module docstring of core.phantom.motion)
    h_m = -0.5 * (rm - rl) + 0.5 * (dm - dl)
    h_l = +0.5 * (rm - rl) - 0.5 * (dm - dl)
    zc = 0.5 * s.mm("condyle_separation_mm")
    d = dict(rm=rm, rl=rl, dm=dm, dl=dl, wm=wm, wl=wl, a=a, h_m=h_m, h_l=h_l, zc=zc,
             c=0.5 * (wm + wl), ze=0.5 * (wl - wm), rs=s.mm("tibia_shaft_radius_mm"),
             fo=s.mm("fibula_offset_mm"), rf=s.mm("fibula_radius_mm"), scale=s.scale,
             y_meta=-1.5 * a)
    d["y_bot"] = d["y_meta"] - s.mm("tibia_shaft_length_mm")
    # dish spheres: footprint radius rho around the compartment centre
    rho_m = max(0.75 * (wm - zc), 8.0 * s.scale)
    rho_l = max(0.75 * (wl - zc), 8.0 * s.scale)
    d["R_dm"] = (rho_m ** 2 + dm ** 2) / (2 * dm)
    d["R_dl"] = (rho_l ** 2 + dl ** 2) / (2 * dl)
    d["x_dish"] = -0.05 * a
    d["fib_head"] = (-0.55 * a, -0.45 * a, d["fo"])
    d["fib_bot"] = (-0.55 * a + 3.0 * s.scale, d["y_bot"], d["fo"] + 3.0 * s.scale)
    return d


def tibia_sdf(p: np.ndarray, shape: KneeShape) -> np.ndarray:
    """Signed distance (mm, < 0 inside) of the right tibia + fibula, points (..., 3) in the tibia frame."""
    d = _tibia_dims(shape)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    sc = d["scale"]
    # plateau block: elliptic cylinder, top height blends medial -> lateral rim height
    y_top = d["h_m"] + (d["h_l"] - d["h_m"]) * _smoothstep(-6.0 * sc, 6.0 * sc, z)
    pt = np.stack([x, y - y_top, z], axis=-1)
    plate = _ellipse_cyl(pt, 0.0, d["ze"], d["a"], d["c"], -0.9 * d["a"], 0.0, 3.0 * sc)
    # dishes (spheres carved from the top)
    sm = _sphere(p, (d["x_dish"], d["h_m"] + d["R_dm"] - d["dm"], -d["zc"]), d["R_dm"])
    sl = _sphere(p, (d["x_dish"], d["h_l"] + d["R_dl"] - d["dl"], +d["zc"]), d["R_dl"])
    out = _smax(plate, -sm, 1.5 * sc)
    out = _smax(out, -sl, 1.5 * sc)
    # tibial spines (eminence)
    for zs in (-4.5 * sc, 4.5 * sc):
        out = _smin(out, _sphere(p, (0.05 * d["a"], -2.5 * sc, zs), 4.5 * sc), 2.0 * sc)
    # posterior intercondylar fossa (PCL insertion)
    fossa = _ycyl(p, -d["a"] - 1.0 * sc, 0.0, 8.0 * sc, -0.5 * d["a"], 10.0 * sc, 2.0 * sc)
    out = _smax(out, -fossa, 2.0 * sc)
    # metaphysis tapering into the shaft
    meta = _ellipse_cyl(p, 0.05 * d["a"], 0.6 * d["ze"], 0.75 * d["a"], 0.68 * d["c"],
                        -1.45 * d["a"], -0.6 * d["a"], 4.0 * sc)
    out = _smin(out, meta, 8.0 * sc)
    shaft = _ycyl(p, 0.1 * d["a"], 0.0, d["rs"], d["y_bot"], -0.5 * d["a"], 1.5 * sc)
    out = _smin(out, shaft, 12.0 * sc)
    # tibial tuberosity
    out = _smin(out, _sphere(p, (0.75 * d["a"], -1.1 * d["a"], 2.0 * sc), 7.0 * sc), 6.0 * sc)
    # fibula: head fused to the posterolateral tibia, shaft down to the cut
    fib = _sphere(p, d["fib_head"], 1.6 * d["rf"])
    fib = _smin(fib, _capsule3(p, d["fib_head"], d["fib_bot"], d["rf"]), 6.0 * sc)
    out = _smin(out, fib, 3.0 * sc)
    out = np.maximum(out, d["y_bot"] - y)
    return out


_SDF = {"femur": femur_sdf, "tibia": tibia_sdf}


def _bbox_right(bone: str, s: KneeShape) -> tuple[np.ndarray, np.ndarray]:
    """Generous (lo, hi) box (mm) containing the right bone."""
    m = 14.0 * s.scale
    if bone == "femur":
        d = _femur_dims(s)
        lo = (-max(d["rm"], d["rl"]) - m, -max(d["rm"], d["rl"]) - m, d["z_med"] - 6.0 * s.scale - m)
        hi = (d["xt"] + d["rt"] + m, d["y_top"] + m, d["z_lat"] + m)
    else:
        d = _tibia_dims(s)
        lo = (-d["a"] - m, d["y_bot"] - m, d["ze"] - d["c"] - m)
        hi = (d["a"] + m, 6.0 * s.scale + m, max(d["ze"] + d["c"], d["fo"] + 1.6 * d["rf"]) + m)
    return np.array(lo, float), np.array(hi, float)


def _mirror_z(p):
    q = np.array(p, dtype=float, copy=True)
    q[..., 2] *= -1.0
    return q


def bone_sdf(bone: str, pts_mm: np.ndarray, shape: KneeShape, side: str = "right") -> np.ndarray:
    """SDF (mm) of ``bone`` ('femur'|'tibia') for points (..., 3) in that bone's frame."""
    p = np.asarray(pts_mm)
    if p.dtype != np.float32:
        p = p.astype(np.float64)
    if side == "left":
        p = p.copy()
        p[..., 2] *= -1.0
    return _SDF[bone](p, shape)


def project_to_surface(bone: str, pts_mm: np.ndarray, shape: KneeShape, side: str = "right",
                       n_iter: int = 30) -> np.ndarray:
    """Move points (N, 3) onto the SDF zero level by Newton steps along the gradient."""
    p = np.atleast_2d(np.asarray(pts_mm, float)).copy()
    h = 1e-3
    for _ in range(n_iter):
        f = bone_sdf(bone, p, shape, side)
        g = np.stack([(bone_sdf(bone, p + h * e, shape, side) - bone_sdf(bone, p - h * e, shape, side)) / (2 * h)
                      for e in np.eye(3)], axis=-1)
        g2 = np.maximum((g * g).sum(-1), 1e-12)
        p -= (f / g2)[:, None] * g
    return p


# --------------------------------------------------------------------------------------
# knee assembly: volumes, meshes, ligaments
# --------------------------------------------------------------------------------------
@dataclass
class Knee:
    """A built phantom knee.

    Attributes
    ----------
    shape : the parameters it was built from.
    side : 'right' | 'left'.
    volumes : bone -> :class:`core.geometry.volume.Volume` (HU, model frame = anatomical frame).
    meshes : bone -> closed ``trimesh.Trimesh`` (mm, model frame).
    ligaments : name -> (pt_femur_mm (3,), pt_tibia_mm (3,)), each in its bone's model frame.
    geometry : truths for tests (condyle centres / radii in the femur frame, ...).
    sdf_grids : bone -> (I, J, K) float32 signed distance (mm) on the volume's grid
        (used by the X-ray simulator to skip empty space).
    """

    shape: KneeShape
    side: str
    volumes: dict
    meshes: dict
    ligaments: dict
    geometry: dict = field(default_factory=dict)
    sdf_grids: dict = field(default_factory=dict, repr=False)

    def anatomical_frames(self) -> dict:
        """bone -> (4, 4) ``T_model_from_anatomical`` (identity: bones are built in their ACS)."""
        return {b: np.eye(4) for b in BONES}

    def sdf(self, bone: str, pts_mm: np.ndarray) -> np.ndarray:
        """Signed distance (mm) of points (..., 3) in ``bone``'s model frame."""
        return bone_sdf(bone, pts_mm, self.shape, self.side)


def _grid(bone, shape, side, voxel_size_mm, margin_vox=3):
    """SDF on a voxel grid cropped tightly (``margin_vox`` voxels) around the bone.

    Returns (f (I, J, K) float32 mm, origin (3,) mm of voxel (0, 0, 0), P (I, J, K, 3) voxel centres).
    """
    lo, hi = _bbox_right(bone, shape)
    if side == "left":
        lo, hi = lo.copy(), hi.copy()
        lo[2], hi[2] = -hi[2], -lo[2]
    # coarse pass (2 mm) to find the bone's extent
    h = 2.0
    axes = [np.arange(lo[i], hi[i] + h, h) for i in range(3)]
    Pc = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    fc = bone_sdf(bone, Pc, shape, side)
    near = np.argwhere(fc < h)
    if np.any(near.min(0) == 0) or np.any(near.max(0) == np.array(fc.shape) - 1):
        raise RuntimeError(f"phantom {bone}: bone touches its bounding box; enlarge _bbox_right")
    v = float(voxel_size_mm)
    lo2 = np.array([axes[i][near[:, i].min()] for i in range(3)]) - h - margin_vox * v
    hi2 = np.array([axes[i][near[:, i].max()] for i in range(3)]) + h + margin_vox * v
    lo2 = lo2 - 0.3137 * v          # keep grid points off the primitives' exact planes
    n = np.ceil((hi2 - lo2) / v).astype(int) + 1
    axes = [lo2[i] + v * np.arange(n[i]) for i in range(3)]
    P = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).astype(np.float32)
    f = bone_sdf(bone, P, shape, side).astype(np.float32)
    inside = np.argwhere(f < v)
    i0 = np.maximum(inside.min(0) - margin_vox, 0)
    i1 = np.minimum(inside.max(0) + margin_vox + 1, n)
    sl = tuple(slice(i0[k], i1[k]) for k in range(3))
    return f[sl], lo2 + v * i0, P[sl]


def _hu_from_sdf(bone, f, P, shape, voxel_size_mm, rng):
    """Partial-volume HU from the SDF grid (see module docstring)."""
    v = float(voxel_size_mm)
    sc = shape.scale
    t_c = shape.mm("cortical_thickness_mm")
    y = P[..., 1]
    if bone == "femur":
        d = _femur_dims(shape)
        w_dia = _smoothstep(d["y_meta"] + 5 * sc, d["y_meta"] + 30 * sc, y)
    else:
        d = _tibia_dims(shape)
        w_dia = _smoothstep(d["y_meta"] - 5 * sc, d["y_meta"] - 30 * sc, y)
    t = t_c + 1.5 * t_c * w_dia
    depth = -f                                      # mm inside the surface
    tex = gaussian_filter(rng.standard_normal(f.shape).astype(np.float32), 1.0)
    tex /= max(float(tex.std()), 1e-6)
    tex2 = gaussian_filter(rng.standard_normal(f.shape).astype(np.float32), 3.0)
    tex2 /= max(float(tex2.std()), 1e-6)
    canc = 300.0 + 70.0 * tex + 40.0 * tex2
    marrow = 40.0 + 15.0 * tex
    interior = canc + (marrow - canc) * w_dia
    # cortical -> interior transition over ~ half a voxel
    c = np.clip((depth - t) / (0.5 * v) + 0.5, 0.0, 1.0)
    tissue = CORTICAL_HU + (interior - CORTICAL_HU) * c
    occ = np.clip(0.5 - f / v, 0.0, 1.0)            # partial volume at the surface
    return (AIR_HU + occ * (tissue - AIR_HU)).astype(np.float32)


def _mesh_from_sdf(f, origin, voxel_size_mm):
    from skimage.measure import marching_cubes
    v = float(voxel_size_mm)
    verts, faces, _, _ = marching_cubes(f, level=0.0, spacing=(v, v, v), gradient_direction="ascent")
    mesh = trimesh.Trimesh(verts + origin, faces, process=True)
    mesh.update_faces(mesh.nondegenerate_faces())
    mesh.remove_unreferenced_vertices()
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _ligament_guesses(shape: KneeShape) -> dict:
    """Initial (right-knee) guesses of the attachment points, projected onto the surfaces later."""
    fd, td = _femur_dims(shape), _tibia_dims(shape)
    sc = shape.scale
    z_in_lat = 0.5 * fd["sep"] - 0.5 * fd["w"]      # notch wall of the lateral condyle (faces medially)
    z_in_med = -0.5 * fd["sep"] + 0.5 * fd["w"]     # notch wall of the medial condyle (faces laterally)
    return {
        # femoral ACL: posterior-proximal on the medial wall of the lateral condyle
        "ACL": ((-0.45 * fd["r"], 0.1 * fd["r"], z_in_lat + 1.0 * sc),
                # tibial ACL: anterior intercondylar area, just medial of midline, anterior to the spines
                (0.35 * td["a"], 0.5 * sc, -2.0 * sc)),
        # femoral PCL: anterior on the lateral wall of the medial condyle, towards the notch roof
        "PCL": ((0.05 * fd["r"], -0.15 * fd["r"], z_in_med - 1.0 * sc),
                # tibial PCL: posterior intercondylar fossa, ~1 cm below the plateau
                (-td["a"] + 5.0 * sc, -10.0 * sc, 0.0)),
        # deep MCL: medial epicondyle / ~1 cm below the medial plateau rim
        "MCLd": ((0.1 * fd["r"], 0.35 * fd["r"], fd["z_med"] - 3.0 * sc),
                 (0.0, td["h_m"] - 10.0 * sc, -td["wm"] - 1.0 * sc)),
    }


def make_knee(shape: KneeShape | None = None, voxel_size_mm: float = 0.8, *, side: str = "right",
              seed: int = 0) -> Knee:
    """Build the phantom knee: CT volumes, meshes, ligament attachments, geometry truths.

    Parameters
    ----------
    shape : shape parameters (default :class:`KneeShape`).
    voxel_size_mm : isotropic CT voxel size.
    side : 'right' | 'left' (left = mirror in z).
    seed : seed of the cancellous-bone texture.

    Returns
    -------
    Knee
    """
    shape = shape or KneeShape()
    if side not in ("right", "left"):
        raise ValueError(f"side must be 'right' or 'left', got {side!r}")
    rng = np.random.default_rng(seed)
    volumes, meshes, grids = {}, {}, {}
    v = float(voxel_size_mm)
    for bone in BONES:
        f, origin, P = _grid(bone, shape, side, v)
        hu = _hu_from_sdf(bone, f, P, shape, v, rng)
        A = np.eye(4)
        A[:3, :3] = np.diag([v, v, v])
        A[:3, 3] = origin
        volumes[bone] = Volume(hu, A, mask=f < 0.5 * v, source=f"phantom {bone}")
        grids[bone] = f
        meshes[bone] = _mesh_from_sdf(f, origin, v)
    ligaments = {}
    for name, (pf, pt) in _ligament_guesses(shape).items():
        pf, pt = np.array(pf, float), np.array(pt, float)
        if side == "left":
            pf, pt = _mirror_z(pf), _mirror_z(pt)
        ligaments[name] = (project_to_surface("femur", pf, shape, side)[0],
                           project_to_surface("tibia", pt, shape, side)[0])
    fd, td = _femur_dims(shape), _tibia_dims(shape)
    zs = -1.0 if side == "right" else 1.0            # medial side sign in z
    geometry = {
        "medial_condyle_centre_mm": [0.0, 0.0, zs * 0.5 * fd["sep"]],
        "lateral_condyle_centre_mm": [0.0, 0.0, -zs * 0.5 * fd["sep"]],
        "medial_condyle_radius_mm": fd["rm"],
        "lateral_condyle_radius_mm": fd["rl"],
        "condyle_axis_femur": [0.0, 0.0, 1.0],
        "trochlea_centre_mm": [fd["xt"], fd["yt"], 0.0],
        "trochlea_radius_mm": fd["rt"],
        "medial_dish_centre_tibia_mm": [td["x_dish"], td["h_m"] + td["R_dm"] - td["dm"], zs * td["zc"]],
        "medial_dish_radius_mm": td["R_dm"],
        "lateral_dish_centre_tibia_mm": [td["x_dish"], td["h_l"] + td["R_dl"] - td["dl"], -zs * td["zc"]],
        "lateral_dish_radius_mm": td["R_dl"],
        "medial_dish_bottom_y_mm": td["h_m"] - td["dm"],
        "lateral_dish_bottom_y_mm": td["h_l"] - td["dl"],
        "neutral_proximal_mm": neutral_proximal_mm(shape),
    }
    return Knee(shape, side, volumes, meshes, ligaments, geometry, grids)


def neutral_proximal_mm(shape: KneeShape) -> float:
    """Grood-Suntay ``proximal_mm`` at which both condyles are ``joint_space_mm`` above their dish bottoms.

    Both condyle circles are centred on the femoral z axis; the lowest point of
    condyle k is at y = -r_k (femur frame), the dish bottom at
    y = h_k - d_k (tibia frame), so the tibial origin sits at
    ``-(r_m + r_l)/2 + (d_m + d_l)/2 - joint_space`` along the tibial axis.
    """
    rm, rl = shape.mm("medial_condyle_radius_mm"), shape.mm("lateral_condyle_radius_mm")
    dm, dl = shape.mm("medial_plateau_concavity_mm"), shape.mm("lateral_plateau_concavity_mm")
    return -0.5 * (rm + rl) + 0.5 * (dm + dl) - shape.mm("joint_space_mm")
