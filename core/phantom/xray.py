"""Simulated fluoroscopy frames of the phantom knee.

Deliberately *not* the registration's DRR (no inverse crime):

* every pixel is the mean *intensity* of ``supersample`` x ``supersample`` rays
  (default 2 x 2), each ray marched through the HU volumes with a 0.4 mm step
  (default) and a random start offset (stratified jitter), trilinear
  sampling of the bone's excess attenuation ``max(mu(HU) - mu_soft, 0)``;
* a soft-tissue envelope (water-like, ``mu_soft = 0.95 mu_water``): the exact
  path length through the union of a knee sphere, a thigh cylinder (around the
  femoral axis) and a shank cylinder (around the tibial axis), moving with the
  bones (:func:`_soft_geometry`);
* ``I = I0 * heel(v) * exp(-sum mu L)``, plus a low-frequency scatter term,
  Gaussian blur (``blur_px``, 0.7 px), Poisson quantum noise (``photons`` per
  pixel in air) and a little Gaussian read noise;
* display: log-domain window (air white, the leg grey, bone dark), gamma, an
  optional circular image-intensifier field (black outside), 8-bit.

Image-formation knobs (:func:`simulate_radiograph`; defaults = realism 1):
focal-spot blur (``focal_spot_mm``, FWHM of the source, magnified by
``(SID - SOD) / SOD``), detector blur (``blur_px`` sigma in image pixels, or
``blur_mm`` sigma in mm in the plane of the knee), display curve
(``display`` 'log' | 'linear', ``window_percentiles``, ``gamma``),
``scatter_fraction``, noise (``photons``, ``read_noise_gray``), the
intensifier field (``fov_diameter``, fraction of the image width), the
soft-tissue envelope (``soft_tissue_density``, ``soft_tissue_scale``) and the
heel effect. :func:`realism_options` maps a realism level 0..3 to them
(:data:`REALISM_PRESETS`; levels in between are interpolated linearly):
0 = bones only, sharp, noise-free, no field circle; 1 = the defaults; 2, 3 =
more blur, scatter, noise, a thicker leg and a smaller field.

Frames: poses are ``T_world_from_model`` (4, 4) per bone, the camera maps world
to pixels (:class:`core.geometry.camera.Camera`); images are (H, W), row 0 at the top.
"""
from __future__ import annotations

import cv2
import numpy as np
from numba import njit, prange
from scipy.ndimage import gaussian_filter

from core.geometry.camera import Camera
from core.geometry.volume import MU_WATER_PER_MM, hu_to_mu_per_mm

__all__ = ["simulate_radiograph", "line_integrals", "MU_SOFT_PER_MM", "REALISM_PRESETS", "realism_options"]

MU_SOFT_PER_MM = 0.95 * MU_WATER_PER_MM


@njit(cache=True, fastmath=True, inline="always")
def _trilinear(vol, x, y, z):
    ni, nj, nk = vol.shape
    i0 = int(np.floor(x))
    j0 = int(np.floor(y))
    k0 = int(np.floor(z))
    if i0 < 0:
        i0 = 0
    if j0 < 0:
        j0 = 0
    if k0 < 0:
        k0 = 0
    if i0 > ni - 2:
        i0 = ni - 2
    if j0 > nj - 2:
        j0 = nj - 2
    if k0 > nk - 2:
        k0 = nk - 2
    fx = x - i0
    fy = y - j0
    fz = z - k0
    c00 = vol[i0, j0, k0] * (1 - fx) + vol[i0 + 1, j0, k0] * fx
    c10 = vol[i0, j0 + 1, k0] * (1 - fx) + vol[i0 + 1, j0 + 1, k0] * fx
    c01 = vol[i0, j0, k0 + 1] * (1 - fx) + vol[i0 + 1, j0, k0 + 1] * fx
    c11 = vol[i0, j0 + 1, k0 + 1] * (1 - fx) + vol[i0 + 1, j0 + 1, k0 + 1] * fx
    c0 = c00 * (1 - fy) + c10 * fy
    c1 = c01 * (1 - fy) + c11 * fy
    return c0 * (1 - fz) + c1 * fz


@njit(cache=True, fastmath=True, inline="always")
def _ray_dir(Kinv, Rt, u, v):
    dx = Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]
    dy = Kinv[1, 0] * u + Kinv[1, 1] * v + Kinv[1, 2]
    dz = Kinv[2, 0] * u + Kinv[2, 1] * v + Kinv[2, 2]
    wx = Rt[0, 0] * dx + Rt[0, 1] * dy + Rt[0, 2] * dz
    wy = Rt[1, 0] * dx + Rt[1, 1] * dy + Rt[1, 2] * dz
    wz = Rt[2, 0] * dx + Rt[2, 1] * dy + Rt[2, 2] * dz
    n = np.sqrt(wx * wx + wy * wy + wz * wz)
    return wx / n, wy / n, wz / n


@njit(parallel=True, cache=True, fastmath=True)
def _march_bone(vol, dist_mm, skip_margin_mm, Tvw, S, Kinv, Rt, ss, step_mm, jitter, out):
    """Add the line integral (sum mu * step) of ``vol`` along every sub-pixel ray to ``out``.

    ``dist_mm``: distance-to-bone grid (same shape, mm; an SDF) for empty-space
    skipping, or a (1, 1, 1) array to disable it. Skipped samples are whole
    steps, so the sample positions are those of the plain march.
    """
    Hs, Ws = out.shape
    ni, nj, nk = vol.shape
    skip_ok = dist_mm.shape[0] == ni and dist_mm.shape[1] == nj and dist_mm.shape[2] == nk
    hi = np.array([ni - 1.0, nj - 1.0, nk - 1.0])
    ov = np.empty(3)
    for k in range(3):
        ov[k] = Tvw[k, 0] * S[0] + Tvw[k, 1] * S[1] + Tvw[k, 2] * S[2] + Tvw[k, 3]
    for r in prange(Hs):
        v = (r + 0.5) / ss - 0.5
        for c in range(Ws):
            u = (c + 0.5) / ss - 0.5
            wx, wy, wz = _ray_dir(Kinv, Rt, u, v)
            t0 = -1e30
            t1 = 1e30
            miss = False
            for k in range(3):
                dv = Tvw[k, 0] * wx + Tvw[k, 1] * wy + Tvw[k, 2] * wz
                if abs(dv) < 1e-12:
                    if ov[k] < 0.0 or ov[k] > hi[k]:
                        miss = True
                else:
                    a = (0.0 - ov[k]) / dv
                    b = (hi[k] - ov[k]) / dv
                    if a > b:
                        a, b = b, a
                    if a > t0:
                        t0 = a
                    if b < t1:
                        t1 = b
            if miss or t1 <= t0:
                continue
            dvx = Tvw[0, 0] * wx + Tvw[0, 1] * wy + Tvw[0, 2] * wz
            dvy = Tvw[1, 0] * wx + Tvw[1, 1] * wy + Tvw[1, 2] * wz
            dvz = Tvw[2, 0] * wx + Tvw[2, 1] * wy + Tvw[2, 2] * wz
            t = t0 + jitter[r, c] * step_mm
            acc = 0.0
            while t < t1:
                x = ov[0] + t * dvx
                y = ov[1] + t * dvy
                z = ov[2] + t * dvz
                if skip_ok:
                    # empty-space skipping: whole steps while the bone is > skip_margin_mm away
                    ii = min(max(int(x + 0.5), 0), ni - 1)
                    jj = min(max(int(y + 0.5), 0), nj - 1)
                    kk = min(max(int(z + 0.5), 0), nk - 1)
                    dist = dist_mm[ii, jj, kk] - skip_margin_mm
                    if dist > step_mm:
                        t += step_mm * np.floor(dist / step_mm)
                        continue
                acc += _trilinear(vol, x, y, z)
                t += step_mm
            out[r, c] += acc * step_mm


@njit(cache=True, fastmath=True, inline="always")
def _ycyl_interval(o, d, cx, cz, R, y0, up):
    """Ray interval inside {(x-cx)^2+(z-cz)^2 <= R^2, y >= y0 (up) or y <= y0}; (t0, t1), t0 >= t1 if none."""
    ox = o[0] - cx
    oz = o[2] - cz
    a = d[0] * d[0] + d[2] * d[2]
    if a < 1e-12:
        return 1.0, 0.0
    b = 2.0 * (ox * d[0] + oz * d[2])
    c = ox * ox + oz * oz - R * R
    disc = b * b - 4 * a * c
    if disc <= 0:
        return 1.0, 0.0
    sq = np.sqrt(disc)
    t0 = (-b - sq) / (2 * a)
    t1 = (-b + sq) / (2 * a)
    if abs(d[1]) > 1e-12:
        th = (y0 - o[1]) / d[1]
        inside_after = (d[1] > 0) == up       # y >= y0 for t > th when d_y > 0
        if inside_after:
            t0 = max(t0, th)
        else:
            t1 = min(t1, th)
    else:
        if (o[1] >= y0) != up:
            return 1.0, 0.0
    return t0, t1


@njit(parallel=True, cache=True, fastmath=True)
def _soft_tissue(S, Kinv, Rt, ss, Tf, Tt, thigh, shank, knee_c, knee_r, out):
    """Path length (mm) through the soft-tissue envelope for every sub-pixel ray, into ``out``.

    ``Tf``/``Tt``: (4, 4) model_from_world of femur / tibia. ``thigh``/``shank``:
    (cx, cz, R, y0) in the femur / tibia frame (thigh: y >= y0, shank: y <= y0).
    """
    Hs, Ws = out.shape
    for r in prange(Hs):
        v = (r + 0.5) / ss - 0.5
        of = np.empty(3)
        df = np.empty(3)
        ot = np.empty(3)
        dt = np.empty(3)
        ts = np.empty(3)
        te = np.empty(3)
        for c in range(Ws):
            u = (c + 0.5) / ss - 0.5
            wx, wy, wz = _ray_dir(Kinv, Rt, u, v)
            for k in range(3):
                of[k] = Tf[k, 0] * S[0] + Tf[k, 1] * S[1] + Tf[k, 2] * S[2] + Tf[k, 3]
                df[k] = Tf[k, 0] * wx + Tf[k, 1] * wy + Tf[k, 2] * wz
                ot[k] = Tt[k, 0] * S[0] + Tt[k, 1] * S[1] + Tt[k, 2] * S[2] + Tt[k, 3]
                dt[k] = Tt[k, 0] * wx + Tt[k, 1] * wy + Tt[k, 2] * wz
            ts[0], te[0] = _ycyl_interval(of, df, thigh[0], thigh[1], thigh[2], thigh[3], True)
            ts[1], te[1] = _ycyl_interval(ot, dt, shank[0], shank[1], shank[2], shank[3], False)
            # knee sphere (world)
            ox = S[0] - knee_c[0]
            oy = S[1] - knee_c[1]
            oz = S[2] - knee_c[2]
            b = ox * wx + oy * wy + oz * wz
            cc = ox * ox + oy * oy + oz * oz - knee_r * knee_r
            disc = b * b - cc
            if disc > 0:
                sq = np.sqrt(disc)
                ts[2] = -b - sq
                te[2] = -b + sq
            else:
                ts[2] = 1.0
                te[2] = 0.0
            # union length of up to three intervals
            for i in range(3):
                for j in range(2 - i):
                    if ts[j] > ts[j + 1]:
                        ts[j], ts[j + 1] = ts[j + 1], ts[j]
                        te[j], te[j + 1] = te[j + 1], te[j]
            total = 0.0
            cur_s = 0.0
            cur_e = -1e30
            have = False
            for i in range(3):
                if te[i] <= ts[i]:
                    continue
                if not have:
                    cur_s, cur_e, have = ts[i], te[i], True
                elif ts[i] <= cur_e:
                    if te[i] > cur_e:
                        cur_e = te[i]
                else:
                    total += cur_e - cur_s
                    cur_s, cur_e = ts[i], te[i]
            if have:
                total += cur_e - cur_s
            out[r, c] = total


def _inv(T):
    T = np.asarray(T, float)
    out = np.eye(4)
    out[:3, :3] = T[:3, :3].T
    out[:3, 3] = -T[:3, :3].T @ T[:3, 3]
    return out


def _knee_scale(knee) -> float:
    """Size factor of the soft-tissue envelope: the procedural shape's scale, or a mesh knee's estimate."""
    s = getattr(knee, "soft_tissue_scale", None)
    return float(s) if s is not None else knee.shape.scale


def _soft_geometry(knee, T_world_from_femur, T_world_from_tibia, size: float = 1.0):
    """Soft-tissue envelope (mm, scaled with the knee) for one pair of poses.

    A knee sphere of radius ``R_thigh`` centred on the femur-frame point
    ``(-4, 0, 0)`` (near the condyle axis); the thigh cylinder (radius R_thigh,
    axis along femoral y through the sphere centre) for femoral y >= 0, the shank
    cylinder (radius R_shank < R_thigh, axis along tibial y through the sphere
    centre) below it. Both cylinders end in the sphere's equatorial planes, so
    the envelope has no step edges. ``size`` scales both radii (a thicker leg).
    """
    s = _knee_scale(knee)
    r_thigh, r_shank = 60.0 * s, 52.0 * s
    if size != 1.0:
        r_thigh, r_shank = r_thigh * size, r_shank * size
    c_f = np.array([-4.0 * s, 0.0, 0.0])
    c_w = T_world_from_femur[:3, :3] @ c_f + T_world_from_femur[:3, 3]
    Tt_inv = _inv(T_world_from_tibia)
    c_t = Tt_inv[:3, :3] @ c_w + Tt_inv[:3, 3]
    thigh = np.array([c_f[0], c_f[2], r_thigh, c_f[1]])     # cx, cz, R, y0 (y >= y0)
    shank = np.array([c_t[0], c_t[2], r_shank, c_t[1]])     # cx, cz, R, y0 (y <= y0)
    return thigh, shank, c_w, r_thigh


def _bone_excess_mu(knee, bone: str, vol, from_anatomy: bool) -> np.ndarray:
    """(I, J, K) float32 attenuation (1/mm) the bone adds to the soft tissue it displaces.

    A mesh knee's volumes hold bone in air with partial volume at the surface
    (``hu = -1000 + occ (tissue + 1000)``, ``mu = occ mu_tissue``). In the body each voxel is
    ``occ`` bone and ``1 - occ`` soft tissue, so the bone adds ``occ (mu_tissue - mu_soft)
    = mu - occ mu_soft``, with ``occ`` from the knee's occupancy grids. The procedural knees
    (no occupancy grids; the tests' analytic phantoms) keep ``max(mu - mu_soft, 0)``, which
    drops the surface voxels whose bone fraction is below ~mu_soft / mu_tissue.
    """
    mu = hu_to_mu_per_mm(vol.voxels_hu)
    grids = getattr(knee, "anatomy_occupancy" if from_anatomy else "occupancy", None) or {}
    occ = grids.get(bone)
    if occ is None or np.shape(occ) != mu.shape:
        return np.maximum(mu - np.float32(MU_SOFT_PER_MM), 0.0).astype(np.float32)
    return np.maximum(mu - np.float32(MU_SOFT_PER_MM) * np.asarray(occ, np.float32), 0.0).astype(np.float32)


def line_integrals(knee, poses: dict, camera: Camera, rng: np.random.Generator, *,
                   supersample: int = 2, step_mm: float = 0.4, soft_tissue: bool = True,
                   soft_tissue_density: float = 1.0, soft_tissue_scale: float = 1.0) -> np.ndarray:
    """Total attenuation ``sum mu L`` (dimensionless) per sub-pixel ray.

    ``poses`` may hold any bones of ``knee.volumes`` (e.g. a mesh knee's patella);
    the soft tissue (attenuation x ``soft_tissue_density``, radii x
    ``soft_tissue_scale``) needs the femur and the tibia.

    Returns
    -------
    (H * supersample, W * supersample) float64.
    """
    ss = int(supersample)
    Hs, Ws = camera.height_px * ss, camera.width_px * ss
    out = np.zeros((Hs, Ws))
    S = camera.source_world_mm.astype(np.float64)
    Kinv = np.linalg.inv(camera.K)
    Rt = np.ascontiguousarray(camera.R.T)
    jitter = rng.random((Hs, Ws))
    anatomy = getattr(knee, "anatomy_volumes", None) or {}
    for bone, T in poses.items():
        # a mesh knee's finer "anatomy" when it has one (the CT volumes are then only the DRR's input)
        vol = anatomy.get(bone, knee.volumes[bone])
        mu = _bone_excess_mu(knee, bone, vol, bone in anatomy)
        Tvw = vol.T_voxel_from_model @ _inv(T)
        grids = (getattr(knee, "anatomy_sdf_grids", None) or {}) if bone in anatomy else \
            (getattr(knee, "sdf_grids", None) or {})
        dist = grids.get(bone)
        if dist is None or dist.shape != mu.shape:
            dist = np.zeros((1, 1, 1), np.float32)
        # margin: partial-volume shell (1 voxel) + nearest-voxel lookup (0.9 voxel) + smooth-SDF slack
        margin = 2.0 * float(np.max(vol.spacing_mm)) + 1.0
        _march_bone(np.ascontiguousarray(mu), np.ascontiguousarray(dist, dtype=np.float32), margin, Tvw, S,
                    Kinv, Rt, ss, float(step_mm), jitter, out)
    if soft_tissue and soft_tissue_density > 0 and "femur" in poses and "tibia" in poses:
        L = np.zeros((Hs, Ws))
        Tf, Tt = poses["femur"], poses["tibia"]
        thigh, shank, p_knee, kr = _soft_geometry(knee, Tf, Tt, float(soft_tissue_scale))
        _soft_tissue(S, Kinv, Rt, ss, _inv(Tf), _inv(Tt), thigh, shank, p_knee, kr, L)
        mu_soft = MU_SOFT_PER_MM if soft_tissue_density == 1.0 else MU_SOFT_PER_MM * float(soft_tissue_density)
        out += mu_soft * L
    return out


#: Image-formation presets per realism level (keyword arguments of :func:`simulate_radiograph`,
#: with ``noise_level`` n standing for ``photons = 4000 / n**2``, ``read_noise_gray = n``).
REALISM_PRESETS = {
    0: dict(soft_tissue_density=0.0, soft_tissue_scale=1.0, blur_px=0.0, focal_spot_mm=0.0,
            scatter_fraction=0.0, heel=0.0, noise_level=0.0, fov_diameter=1.5),
    1: dict(soft_tissue_density=1.0, soft_tissue_scale=1.0, blur_px=0.7, focal_spot_mm=0.0,
            scatter_fraction=0.06, heel=0.08, noise_level=1.0, fov_diameter=0.96),
    2: dict(soft_tissue_density=1.0, soft_tissue_scale=1.1, blur_px=1.0, focal_spot_mm=0.8,
            scatter_fraction=0.12, heel=0.10, noise_level=1.4, fov_diameter=0.90),
    3: dict(soft_tissue_density=1.05, soft_tissue_scale=1.2, blur_px=1.3, focal_spot_mm=1.2,
            scatter_fraction=0.2, heel=0.12, noise_level=2.0, fov_diameter=0.84),
}


def realism_options(level: float) -> dict:
    """Keyword arguments of :func:`simulate_radiograph` for a realism level in [0, 3].

    Integer levels are :data:`REALISM_PRESETS`; levels in between interpolate
    every knob linearly. Level 1 gives exactly the defaults.
    """
    x = float(level)
    if not 0.0 <= x <= 3.0:
        raise ValueError(f"realism must be in 0..3, got {level}")
    k = min(int(np.floor(x)), 2)
    t = x - k
    a, b = REALISM_PRESETS[k], REALISM_PRESETS[k + 1]
    p = {key: (a[key] if t == 0.0 else b[key] if t == 1.0 else a[key] + (b[key] - a[key]) * t) for key in a}
    n = p.pop("noise_level")
    out = dict(p)
    out["noise"] = n > 0
    if n > 0:
        out["photons"] = 4000.0 if n == 1.0 else 4000.0 / (n * n)
        out["read_noise_gray"] = 1.0 * n
    out["soft_tissue"] = p["soft_tissue_density"] > 0
    out["fov_circle"] = p["fov_diameter"] < np.sqrt(2.0)
    return out


def _depth_mm(camera: Camera, poses: dict) -> float:
    """Source-to-object distance (mm) along the optical axis: the femur's (or first bone's) origin."""
    T = poses.get("femur", next(iter(poses.values())))
    return float(camera.to_cam(np.asarray(T, float)[:3, 3][None])[0, 2])


def simulate_radiograph(knee, poses: dict, camera: Camera, rng: np.random.Generator, *,
                        supersample: int = 2, step_mm: float = 0.4, soft_tissue: bool = True,
                        photons: float = 4000.0, scatter_fraction: float = 0.06, heel: float = 0.08,
                        blur_px: float = 0.7, read_noise_gray: float = 1.0, noise: bool = True,
                        fov_circle: bool = True, gamma: float = 0.7, focal_spot_mm: float = 0.0,
                        detector_distance_mm: float | None = None, blur_mm: float | None = None,
                        display: str = "log", window_percentiles=(1.0, 99.9), fov_diameter: float = 0.96,
                        soft_tissue_density: float = 1.0, soft_tissue_scale: float = 1.0) -> np.ndarray:
    """Simulated 8-bit fluoroscopy frame, bone dark on a bright background.

    Parameters
    ----------
    knee : :class:`core.phantom.shapes.Knee` (or :class:`core.phantom.mesh_knee.MeshKnee`).
    poses : bone -> (4, 4) ``T_world_from_model``.
    camera : the view.
    rng : random generator (jitter and noise).
    supersample : rays per pixel along each axis.
    step_mm : ray-marching step.
    soft_tissue : add the soft-tissue envelope; ``soft_tissue_density`` multiplies
        its attenuation (0 = none), ``soft_tissue_scale`` its radii.
    photons : quanta per pixel in air (Poisson noise); ``noise=False`` disables noise.
    read_noise_gray : Gaussian read noise, sd in gray levels (of 255).
    scatter_fraction, heel : scatter (low-pass, sigma W/10) fraction of the primary;
        heel-effect intensity gradient along v.
    blur_px : detector blur, Gaussian sigma in image pixels.
    blur_mm : if given, the detector blur sigma in mm in the plane of the knee
        (``blur_px = blur_mm * f_px / SOD``), overriding ``blur_px``.
    focal_spot_mm : focal-spot size (FWHM, mm); its penumbra at the detector is
        ``focal_spot_mm * (SID - SOD) / SOD``, a Gaussian of sigma FWHM / 2.355 in
        detector mm, converted to pixels by ``f_px / SID`` and added in quadrature to
        the detector blur. SOD = source-to-femur distance along the optical axis.
    detector_distance_mm : SID (default SOD + 300 mm), used by the focal-spot blur only.
    display : 'log' (window on -log I, the default) or 'linear' (window on I).
    window_percentiles : (lo, hi) percentiles inside the field mapped to white / black
        (hi x 1.05 for 'log').
    gamma : display gamma of the window.
    fov_circle : black outside a centred circle of diameter ``fov_diameter`` x W
        (image-intensifier field).

    Returns
    -------
    (H, W) uint8.
    """
    H, W = camera.height_px, camera.width_px
    ss = int(supersample)
    if display not in ("log", "linear"):
        raise ValueError(f"display must be 'log' or 'linear', got {display!r}")
    p = line_integrals(knee, poses, camera, rng, supersample=ss, step_mm=step_mm, soft_tissue=soft_tissue,
                       soft_tissue_density=soft_tissue_density, soft_tissue_scale=soft_tissue_scale)
    I = np.exp(-p)
    I = I.reshape(H, ss, W, ss).mean(axis=(1, 3))
    v = (np.arange(H) + 0.5) / H - 0.5
    I *= (1.0 - heel * v)[:, None]
    if scatter_fraction > 0:
        # low-frequency scatter: Gaussian of sigma W/10, computed at 1/8 resolution
        f = 8
        small = cv2.resize(I, (max(W // f, 1), max(H // f, 1)), interpolation=cv2.INTER_AREA)
        small = gaussian_filter(small, sigma=W / 10.0 / f, mode="nearest")
        I = I + scatter_fraction * cv2.resize(small, (W, H), interpolation=cv2.INTER_LINEAR)
    sigma_px = float(blur_px)
    if blur_mm is not None or focal_spot_mm > 0:
        sod = _depth_mm(camera, poses)
        f_px = float(camera.K[0, 0])
        if blur_mm is not None:
            sigma_px = float(blur_mm) * f_px / sod
        if focal_spot_mm > 0:
            sid = float(detector_distance_mm) if detector_distance_mm is not None else sod + 300.0
            s_focal = float(focal_spot_mm) / 2.355 * (sid - sod) / sod * f_px / sid
            sigma_px = float(np.hypot(sigma_px, s_focal))
    if sigma_px > 0:
        I = cv2.GaussianBlur(I, (0, 0), sigmaX=sigma_px, borderType=cv2.BORDER_REPLICATE)
    if noise and photons > 0:
        I = rng.poisson(np.maximum(I, 0) * photons) / float(photons)
    yy, xx = np.mgrid[0:H, 0:W]
    r = np.hypot(xx - (W - 1) / 2.0, yy - (H - 1) / 2.0)
    r_fov = 0.48 * W if fov_diameter == 0.96 else 0.5 * float(fov_diameter) * W
    inside = r <= r_fov if fov_circle else np.ones((H, W), bool)
    p_lo, p_hi = (float(q) for q in window_percentiles)
    if display == "log":
        pm = -np.log(np.maximum(I, 0.5 / max(photons, 1.0)))
        ref = pm[inside]
        lo = float(np.percentile(ref, p_lo))
        hi = float(np.percentile(ref, p_hi)) * 1.05
        x = np.clip((pm - lo) / max(hi - lo, 1e-6), 0.0, 1.0)
    else:
        ref = I[inside]
        bright = float(np.percentile(ref, 100.0 - p_lo))
        dark = float(np.percentile(ref, 100.0 - p_hi))
        x = np.clip((bright - I) / max(bright - dark, 1e-6), 0.0, 1.0)
    g = 255.0 * (1.0 - x) ** gamma
    if noise and read_noise_gray > 0:
        g += rng.normal(0.0, read_noise_gray, g.shape)
    if fov_circle:
        edge = np.clip((r_fov - r) / 1.5 + 0.5, 0.0, 1.0)
        g *= edge
    return np.clip(np.rint(g), 0, 255).astype(np.uint8)
