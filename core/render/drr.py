"""Digitally reconstructed radiographs (DRRs) of bones through a calibrated camera.

A DRR pixel is the line integral of linear attenuation mu (1/mm) along the ray
from the X-ray source through the pixel centre: dimensionless, ``-ln(I / I0)``,
bone bright on a dark (0) background. Several bones are summed into one image
(the combined DRR of the multibody method).

Two renderers with one signature (:func:`render_drr`):

* ``'raymarch'`` (accurate): trilinear interpolation of mu, rays clipped to the
  bone's box, midpoint rule with a step of about half the smallest voxel size;
  empty-space skipping (a per-cell safe-distance field) jumps over whole steps
  that cannot meet bone, so it changes speed only, not the samples. For coarse
  pyramid levels, 2x2x2 / 4x4x4 block-mean volumes (``max_block_px``).
* ``'splat'`` (fast, for coarse levels): every bone voxel centre is projected and
  its ``mu * voxel_volume`` deposited bilinearly, divided by the pixel footprint
  area at its depth, so the image approximates the same line integral. A coarser
  copy of the point list (2x, 4x blocks) is used when its blocks still project
  to <= 0.75 px; blocks are then lengthened along the grid axis nearest to the
  rays (runs of 2-16 voxels, which barely change line integrals) while a run's
  end voxels project < 0.75 px apart; where voxels project larger than 1 px the
  image is filtered with a binomial kernel ([1 2 1] / 4 per axis up to 2 px,
  [1 4 6 4 1] / 16 above), which removes the voxel grid's moire as 2x2-4x4
  sub-points per voxel did, at a third of the cost.

Frames: the bone's volume is in its model frame (``Volume.T_model_from_voxel``);
a pose is ``T_world_from_model``; the camera maps world to pixels
(:class:`core.geometry.camera.Camera`). Only pixels inside the bone's projected bounding
box (:func:`projected_bbox`) are computed, others are 0. Outputs are
deterministic: each pixel (ray marching) or each fixed chunk of voxels
(splatting, summed in a fixed order) is computed by one thread.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import cv2
import numpy as np
from numba import njit, prange

from core.geometry.camera import Camera
from core.geometry.volume import MU_WATER_PER_MM, Volume, hu_to_mu_per_mm

__all__ = [
    "DrrBone", "projected_bbox", "combined_bbox", "render_drr",
    "DEFAULT_THRESHOLD_HU", "DRR_METHODS", "estimate_background_hu", "auto_bone_model",
]

#: Voxels below this HU (soft tissue, fat, air) contribute 0 to a bone DRR.
DEFAULT_THRESHOLD_HU = 150.0
#: ``threshold_hu="auto"``: voxels more than this above the volume's background contribute.
AUTO_MARGIN_HU = 50.0
#: A background at or below this HU is air (a segmented or masked volume): mu itself is rendered.
AIR_BACKGROUND_HU = -900.0
#: ``threshold_hu="auto"``: unsharp-mask gain (sigma one voxel) applied first (``sharpen``).
AUTO_SHARPEN = 1.0


def estimate_background_hu(vol: Volume) -> float:
    """The HU of what surrounds the bone in its sub-volume: the median of the volume's six faces.

    About -1000 for a segmented or masked volume (air), 0-60 HU for an unmasked CT crop
    (soft tissue). Voxels outside the volume's ``mask`` are not counted (they are air to the DRR).
    """
    v = np.asarray(vol.voxels_hu)
    m = None if vol.mask is None else np.asarray(vol.mask, bool)
    vals = []
    for ax in range(3):
        for idx in (0, -1):
            f = np.take(v, idx, axis=ax).ravel()
            if m is not None:
                f = np.where(np.take(m, idx, axis=ax).ravel(), f, -1000.0)
            vals.append(f)
    return float(np.median(np.concatenate(vals)))


def auto_bone_model(vol: Volume) -> tuple[float, float | None, float]:
    """``(threshold_hu, subtract_hu, sharpen)`` of the bone model for this volume
    (:meth:`DrrBone.from_volume` ``threshold_hu="auto"``), from its background ``b``
    (:func:`estimate_background_hu`):

    * soft tissue (an unmasked CT crop, ``b`` > :data:`AIR_BACKGROUND_HU`): each voxel's excess
      attenuation over ``b`` (``threshold = b + AUTO_MARGIN_HU``, ``subtract = b``), so a surface
      voxel counts with its bone fraction, after an unsharp mask of gain :data:`AUTO_SHARPEN`;
    * air (a segmented or masked volume): the threshold model, ``DEFAULT_THRESHOLD_HU``, mu
      itself, no sharpening. (Rendering mu itself down to -950 HU halves the depth bias on
      realistic masked volumes, benchmarks/bench_depth_bias.py, but loses instants on the
      procedural test phantoms; it is ``drr_bone_model = "threshold"``, ``drr_threshold_hu = -950``.)
    """
    b = estimate_background_hu(vol)
    if b <= AIR_BACKGROUND_HU:
        return DEFAULT_THRESHOLD_HU, None, 0.0
    return b + AUTO_MARGIN_HU, b, AUTO_SHARPEN


DRR_METHODS = ("raymarch", "splat")
#: Fixed number of voxel chunks (per-chunk image buffers) used by splatting.
_N_SPLAT_CHUNKS = 4
#: Splatting treats voxels that project to more than this many pixels specially: with
#: _SPLAT_FOOTPRINT_FILTER each is splatted once and the image filtered with a binomial kernel
#: (3x faster at full resolution, as close to ray marching); without, supersampled.
_SPLAT_MAX_FOOTPRINT_PX = 1.0
_SPLAT_FOOTPRINT_FILTER = True
_BINOMIAL_3 = np.array([0.25, 0.5, 0.25], np.float32)
_BINOMIAL_5 = np.array([1, 4, 6, 4, 1], np.float32) / np.float32(16)
#: Splatting merges voxels along the grid axis nearest to the rays into runs of up to this many
#: voxels, while a run's end voxels project at most _SPLAT_MAX_RUN_SPREAD_PX apart.
_SPLAT_MAX_RUN = 16
_SPLAT_MAX_RUN_SPREAD_PX = 0.75
#: Splatting (and ray marching) pick the coarsest block level whose blocks project to <= this many pixels.
_SPLAT_MAX_BLOCK_PX = 0.75
#: Unit (mm) of the ray marcher's empty-space skip distances (uint16).
_SKIP_UNIT_MM = 1.0 / 64.0


@dataclass
class _SplatLevel:
    pts_model_mm: np.ndarray      # (N, 3) float32
    weight_mm2: np.ndarray        # (N,) float32, mu * voxel volume (1/mm * mm^3 = mm^2)
    A_model_from_voxel: np.ndarray  # (3, 3) voxel axes of this level, mm per (level) voxel
    voxel_size_mm: float          # largest edge of a voxel of this level


@dataclass
class _RayLevel:
    mu_per_mm: np.ndarray          # (I, J, K) float32, zero-padded
    T_model_from_voxel: np.ndarray  # (4, 4)
    T_voxel_from_model: np.ndarray  # (4, 4)
    step_mm: float                 # half the smallest voxel edge
    voxel_size_mm: float           # largest voxel edge
    skip: np.ndarray               # (I-1, J-1, K-1) uint16, safe jump per cell in _SKIP_UNIT_MM


@dataclass
class DrrBone:
    """A bone prepared once for rendering.

    Attributes
    ----------
    mu_per_mm : (I, J, K) float32, attenuation cropped to the bone's tight box
        plus one layer of zeros on every side (so trilinear interpolation falls
        to 0 at the box faces).
    T_model_from_voxel : (4, 4) affine of ``mu_per_mm``'s grid (voxel -> model mm).
    T_voxel_from_model : (4, 4) its inverse.
    spacing_mm : (3,) voxel size along i, j, k.
    centre_model_mm : (3,) centroid of the bone's attenuation, model mm (the
        optimiser rotates about it).
    bbox_model_mm : (8, 3) corners of the padded grid, model mm: the support of
        the rendered bone.
    step_mm : ray-marching step (half the smallest voxel size).
    n_voxels : number of non-zero (bone) voxels.
    splat_levels : splat point lists of 1x1x1, 2x2x2, 4x4x4 voxel blocks
        (positions = attenuation-weighted centroids in model mm, weights =
        mu * volume in mm^2).
    block_cache : point lists of longer blocks (runs along the grid axis
        nearest to the rays), built on first use by :meth:`block_points`.
    ray_levels : ray-marching volumes: ``mu_per_mm`` itself, then 2x2x2 and
        4x4x4 block means (for coarse pyramid levels), each with its
        empty-space skip field.
    name : optional label.
    """

    mu_per_mm: np.ndarray
    T_model_from_voxel: np.ndarray
    T_voxel_from_model: np.ndarray
    spacing_mm: np.ndarray
    centre_model_mm: np.ndarray
    bbox_model_mm: np.ndarray
    step_mm: float
    n_voxels: int
    splat_levels: list = field(default_factory=list, repr=False)
    block_cache: dict = field(default_factory=dict, repr=False, compare=False)
    ray_levels: list = field(default_factory=list, repr=False)
    _offset_cache: dict = field(default_factory=dict, repr=False, compare=False)
    name: str = ""

    @classmethod
    def from_volume(cls, vol: Volume, *, threshold_hu: float | str | None = None,
                    mu_water_per_mm: float = MU_WATER_PER_MM, subtract_hu: float | None = None,
                    n_splat_levels: int = 3, name: str = "", sharpen: float | None = None) -> "DrrBone":
        """Prepare a bone from its CT sub-volume.

        Parameters
        ----------
        vol : the bone's volume in HU (its ``mask``, if any, is applied).
        threshold_hu : voxels below it contribute 0 (default
            :data:`DEFAULT_THRESHOLD_HU`; pass e.g. -1000 to keep everything), or
            ``"auto"``: :func:`auto_bone_model` (threshold, ``subtract_hu`` and ``sharpen`` from
            the volume's background; the given ``subtract_hu`` is then ignored).
        mu_water_per_mm : attenuation of water (1/mm) for the HU -> mu conversion.
        subtract_hu : optional: render ``max(mu - mu(subtract_hu), 0)``, the bone's
            contrast against the soft tissue it displaces (e.g. 40 HU); default
            None renders mu itself.
        n_splat_levels : number of splat point lists (full, 2x, 4x, ... blocks).
        name : label (e.g. 'femur').
        sharpen : unsharp-mask gain ``k`` applied to the volume first: ``hu + k (hu - G hu)``
            with ``G`` a Gaussian of sigma one voxel (0 = off; default: :func:`auto_bone_model`'s
            with ``threshold_hu="auto"``, else 0). To first order it undoes a Gaussian blur of
            sigma ``sqrt(k)`` voxels: the CT's own point spread and partial volume, which make
            the DRR's edges wider than the radiograph's and bias single-plane depth
            (``benchmarks/bench_depth_bias.py``).
        """
        if isinstance(threshold_hu, str):
            if threshold_hu != "auto":
                raise ValueError(f"threshold_hu must be a number or 'auto', got {threshold_hu!r}")
            threshold_hu, subtract_hu, auto_sharpen = auto_bone_model(vol)
            sharpen = auto_sharpen if sharpen is None else sharpen
        if sharpen:
            from scipy.ndimage import gaussian_filter
            h = np.asarray(vol.voxels_hu, np.float32)
            vol = Volume(h + np.float32(sharpen) * (h - gaussian_filter(h, 1.0, mode="nearest")),
                         vol.T_model_from_voxel, mask=vol.mask, source=vol.source)
        thr = DEFAULT_THRESHOLD_HU if threshold_hu is None else float(threshold_hu)
        mu = vol.mu_per_mm(mu_water_per_mm)
        if subtract_hu is not None:
            mu = np.maximum(mu - hu_to_mu_per_mm(np.float32(subtract_hu), mu_water_per_mm), 0.0)
        mu = np.where(vol.voxels_hu >= thr, mu, 0.0).astype(np.float32)
        nz = np.nonzero(mu > 0)
        if len(nz[0]) == 0:
            raise ValueError(f"{vol.source or 'volume'}: no voxel >= {thr} HU (inside the mask): nothing to render")
        lo = np.array([a.min() for a in nz])
        hi = np.array([a.max() for a in nz])
        crop = mu[lo[0]:hi[0] + 1, lo[1]:hi[1] + 1, lo[2]:hi[2] + 1]
        mu_pad = np.zeros(tuple(np.array(crop.shape) + 2), np.float32)
        mu_pad[1:-1, 1:-1, 1:-1] = crop
        A = np.array(vol.T_model_from_voxel, dtype=float)
        T = A.copy()
        T[:3, 3] = A[:3, :3] @ (lo - 1) + A[:3, 3]   # padded index 0 == original lo - 1
        spacing = np.linalg.norm(T[:3, :3], axis=0)

        n = np.array(mu_pad.shape) - 1
        corners_ijk = np.array([[i, j, k] for i in (0, n[0]) for j in (0, n[1]) for k in (0, n[2])], float)
        bbox = corners_ijk @ T[:3, :3].T + T[:3, 3]

        levels = _build_splat_levels(mu_pad, T, n_splat_levels)
        w0 = levels[0].weight_mm2.astype(np.float64)
        centre = (levels[0].pts_model_mm.astype(np.float64) * w0[:, None]).sum(0) / w0.sum()
        return cls(mu_per_mm=mu_pad, T_model_from_voxel=T, T_voxel_from_model=np.linalg.inv(T),
                   spacing_mm=spacing, centre_model_mm=centre, bbox_model_mm=bbox,
                   step_mm=0.5 * float(spacing.min()), n_voxels=int(len(nz[0])),
                   splat_levels=levels,
                   ray_levels=_build_ray_levels(mu_pad, T, n_splat_levels), name=name)

    def block_points(self, f: tuple[int, int, int]) -> "_SplatLevel":
        """Splat points of ``f[0] x f[1] x f[2]`` voxel blocks (cached; cubic ones are ``splat_levels``)."""
        f = tuple(int(x) for x in f)
        if f[0] == f[1] == f[2]:
            k = int(round(math.log2(f[0])))
            if 2 ** k == f[0] and k < len(self.splat_levels):
                return self.splat_levels[k]
        lev = self.block_cache.get(f)
        if lev is None:
            lev = _block_points(self.mu_per_mm, self.T_model_from_voxel, f)
            self.block_cache[f] = lev
        return lev


def _skip_field(mu_pad: np.ndarray, A_model_from_voxel: np.ndarray) -> np.ndarray:
    """Per trilinear cell, how far (``_SKIP_UNIT_MM`` units) any point in it may move safely.

    A cell is occupied if any of its 8 corner voxels is non-zero (only there is
    the trilinear value non-zero). From any point of an empty cell, no occupied
    cell is nearer than (centre distance to the nearest occupied cell) - (cell
    diagonal). Zero everywhere when the voxel axes are not orthogonal (the
    distance transform assumes they are).
    """
    from scipy.ndimage import distance_transform_edt

    cells = np.array(mu_pad.shape) - 1
    A = np.asarray(A_model_from_voxel, float)[:3, :3]
    sp = np.linalg.norm(A, axis=0)
    G = (A / sp).T @ (A / sp)
    if np.abs(G - np.eye(3)).max() > 1e-4:
        return np.zeros(tuple(cells), np.uint16)
    nzv = mu_pad > 0
    occ = np.zeros(tuple(cells), bool)
    for di in (0, 1):
        for dj in (0, 1):
            for dk in (0, 1):
                occ |= nzv[di:di + cells[0], dj:dj + cells[1], dk:dk + cells[2]]
    if occ.all():
        return np.zeros(tuple(cells), np.uint16)
    d_mm = distance_transform_edt(~occ, sampling=sp) - float(np.linalg.norm(sp))
    q = np.floor(np.clip(d_mm, 0.0, 60000 * _SKIP_UNIT_MM) / _SKIP_UNIT_MM)
    return np.ascontiguousarray(q.astype(np.uint16))


def _ray_level(mu_pad: np.ndarray, T: np.ndarray) -> "_RayLevel":
    sp = np.linalg.norm(T[:3, :3], axis=0)
    return _RayLevel(mu_per_mm=mu_pad, T_model_from_voxel=T, T_voxel_from_model=np.linalg.inv(T),
                     step_mm=0.5 * float(sp.min()), voxel_size_mm=float(sp.max()),
                     skip=_skip_field(mu_pad, T))


def _build_ray_levels(mu_pad: np.ndarray, T: np.ndarray, n_levels: int) -> list:
    """Ray-marching volumes: the padded volume, then 2^l block means (re-padded with zeros)."""
    out = [_ray_level(mu_pad, T)]
    inner = mu_pad[1:-1, 1:-1, 1:-1]
    T_inner = T.copy()
    T_inner[:3, 3] = T[:3, :3] @ np.ones(3) + T[:3, 3]   # inner index 0 == padded index 1
    for lev in range(1, max(1, n_levels)):
        f = 2 ** lev
        if min(inner.shape) < 2 * f:
            break
        shp = [int(np.ceil(n / f)) * f for n in inner.shape]
        m = np.zeros(shp, np.float32)
        m[:inner.shape[0], :inner.shape[1], :inner.shape[2]] = inner
        b = m.reshape(shp[0] // f, f, shp[1] // f, f, shp[2] // f, f).mean(axis=(1, 3, 5), dtype=np.float64)
        pad = np.zeros(tuple(np.array(b.shape) + 2), np.float32)
        pad[1:-1, 1:-1, 1:-1] = b
        # block index I covers inner voxels f*I .. f*I+f-1: centre at inner index f*I + (f-1)/2
        S = np.diag([f, f, f, 1.0]).astype(float)
        S[:3, 3] = (f - 1) / 2.0 - f      # padded block index 0 == block -1
        out.append(_ray_level(pad, T_inner @ S))
    return out


def _block_points(mu_pad: np.ndarray, T_model_from_voxel: np.ndarray, f: tuple[int, int, int]) -> "_SplatLevel":
    """Splat points of ``f[0] x f[1] x f[2]`` voxel blocks: weighted centroids, summed weights."""
    A = T_model_from_voxel[:3, :3]
    voxel_volume_mm3 = abs(np.linalg.det(A))
    shp = [int(np.ceil(s / fa)) * fa for s, fa in zip(mu_pad.shape, f)]
    m = np.zeros(shp, np.float64)
    m[:mu_pad.shape[0], :mu_pad.shape[1], :mu_pad.shape[2]] = mu_pad
    blk = (shp[0] // f[0], f[0], shp[1] // f[1], f[1], shp[2] // f[2], f[2])
    mb = m.reshape(blk)
    wsum = mb.sum(axis=(1, 3, 5))
    keep = wsum > 0
    w = wsum[keep]
    idx = np.empty((len(w), 3))
    for a in range(3):
        shape = [1, 1, 1, 1, 1, 1]
        shape[2 * a] = blk[2 * a]
        shape[2 * a + 1] = f[a]
        ia = (np.arange(blk[2 * a])[:, None] * f[a] + np.arange(f[a])[None, :]).reshape(shape)
        idx[:, a] = (mb * ia).sum(axis=(1, 3, 5))[keep] / w
    pts = idx @ A.T + T_model_from_voxel[:3, 3]
    Af = A * np.asarray(f, float)[None, :]
    return _SplatLevel(pts_model_mm=np.ascontiguousarray(pts, np.float32),
                       weight_mm2=np.ascontiguousarray(w * voxel_volume_mm3, np.float32),
                       A_model_from_voxel=Af,
                       voxel_size_mm=float(np.linalg.norm(Af, axis=0).max()))


def _build_splat_levels(mu_pad: np.ndarray, T_model_from_voxel: np.ndarray, n_levels: int):
    """Cubic block levels (factors 1, 2, 4, ...)."""
    levels = [_block_points(mu_pad, T_model_from_voxel, (1, 1, 1))]
    for lev in range(1, max(1, n_levels)):
        f = 2 ** lev
        if min(mu_pad.shape) < 2 * f:
            break
        levels.append(_block_points(mu_pad, T_model_from_voxel, (f, f, f)))
    return levels


# --------------------------------------------------------------------------- boxes
def projected_bbox(bone: DrrBone, T_world_from_model: np.ndarray, camera: Camera, *,
                   margin_px: int = 2) -> tuple[int, int, int, int] | None:
    """Pixel box ``(u0, v0, u1, v1)`` (u1, v1 exclusive) holding the bone's projection.

    The 8 corners of ``bone.bbox_model_mm`` are projected; the box is grown by
    ``margin_px`` and clipped to the image. None if the box is off-image or any
    corner is at or behind the source plane.
    """
    T = np.asarray(T_world_from_model, dtype=float)
    A = camera.R @ T[:3, :3]                      # camera <- model
    b = camera.R @ T[:3, 3] + camera.t_mm
    pc = bone.bbox_model_mm @ A.T + b
    if pc[:, 2].min() <= 1e-6:
        return None
    uvw = pc @ camera.K.T
    u = uvw[:, 0] / uvw[:, 2]
    v = uvw[:, 1] / uvw[:, 2]
    umin, umax, vmin, vmax = u.min(), u.max(), v.min(), v.max()
    if not (math.isfinite(umin) and math.isfinite(umax) and math.isfinite(vmin) and math.isfinite(vmax)):
        return None
    W, H = camera.width_px, camera.height_px
    u0 = int(max(0, min(W, math.floor(umin) - margin_px)))
    v0 = int(max(0, min(H, math.floor(vmin) - margin_px)))
    u1 = int(max(0, min(W, math.ceil(umax) + 1 + margin_px)))
    v1 = int(max(0, min(H, math.ceil(vmax) + 1 + margin_px)))
    if u1 <= u0 or v1 <= v0:
        return None
    return u0, v0, u1, v1


def combined_bbox(bones: Sequence[DrrBone], poses: Sequence[np.ndarray], camera: Camera, *,
                  margin_px: int = 2) -> tuple[int, int, int, int] | None:
    """Union of the bones' :func:`projected_bbox` (None if all are None)."""
    boxes = [b for b in (projected_bbox(bn, T, camera, margin_px=margin_px) for bn, T in zip(bones, poses))
             if b is not None]
    if not boxes:
        return None
    a = np.array(boxes)
    return int(a[:, 0].min()), int(a[:, 1].min()), int(a[:, 2].max()), int(a[:, 3].max())


def _intersect(a, b):
    if a is None or b is None:
        return None
    u0, v0 = max(a[0], b[0]), max(a[1], b[1])
    u1, v1 = min(a[2], b[2]), min(a[3], b[3])
    if u1 <= u0 or v1 <= v0:
        return None
    return u0, v0, u1, v1


# --------------------------------------------------------------------------- kernels
@njit(parallel=True, fastmath=True, cache=True, nogil=True)
def _raymarch_kernel(mu, skip, s_vox, A, Kinv, u0, v0, u1, v1, step_mm, skip_unit_mm, out):
    """Add the line integrals of ``mu`` for pixels [v0:v1, u0:u1] to ``out``.

    Ray of pixel (u, v): ``p_vox(t) = s_vox + t * A @ [u, v, 1]``; its length in
    mm per unit t is ``|Kinv @ [u, v, 1]|``. ``skip`` (uint16, units of
    ``skip_unit_mm``, one entry per trilinear cell: the shape of ``mu`` minus
    1) holds how far a sample in that cell may jump without reaching any
    non-zero trilinear support; jumps are whole steps, so the samples taken
    are exactly those of the plain march. The skip field is read once per
    run of up to 16 samples; the run itself is a plain loop.
    """
    ni, nj, nk = mu.shape
    bx = ni - 1.0
    by = nj - 1.0
    bz = nk - 1.0
    for v in prange(v0, v1):
        for u in range(u0, u1):
            fu = float(u)
            fv = float(v)
            dx = A[0, 0] * fu + A[0, 1] * fv + A[0, 2]
            dy = A[1, 0] * fu + A[1, 1] * fv + A[1, 2]
            dz = A[2, 0] * fu + A[2, 1] * fv + A[2, 2]
            cx = Kinv[0, 0] * fu + Kinv[0, 1] * fv + Kinv[0, 2]
            cy = Kinv[1, 0] * fu + Kinv[1, 1] * fv + Kinv[1, 2]
            cz = Kinv[2, 0] * fu + Kinv[2, 1] * fv + Kinv[2, 2]
            L = np.sqrt(cx * cx + cy * cy + cz * cz)
            tmin = 0.0
            tmax = 1e30
            ok = True
            # slab clipping in voxel coordinates, box [0, n-1] per axis
            for a in range(3):
                if a == 0:
                    s, d, b = s_vox[0], dx, bx
                elif a == 1:
                    s, d, b = s_vox[1], dy, by
                else:
                    s, d, b = s_vox[2], dz, bz
                if abs(d) < 1e-12:
                    if s < 0.0 or s > b:
                        ok = False
                else:
                    ta = (0.0 - s) / d
                    tb = (b - s) / d
                    if ta > tb:
                        ta, tb = tb, ta
                    if ta > tmin:
                        tmin = ta
                    if tb < tmax:
                        tmax = tb
            if not ok or tmax <= tmin:
                continue
            seg_mm = (tmax - tmin) * L
            n = int(seg_mm / step_mm) + 1
            dt = (tmax - tmin) / n
            skip_steps = skip_unit_mm / (dt * L)   # steps per skip unit along this ray
            acc = 0.0
            k = 0
            while k < n:
                # one skip lookup, then a plain run of up to 16 samples
                t = tmin + (k + 0.5) * dt
                i0 = min(max(int(s_vox[0] + t * dx), 0), ni - 2)
                j0 = min(max(int(s_vox[1] + t * dy), 0), nj - 2)
                k0 = min(max(int(s_vox[2] + t * dz), 0), nk - 2)
                jump = int(skip[i0, j0, k0] * skip_steps)
                if jump > 0:
                    k += jump
                    continue
                kend = min(k + 16, n)
                for kk in range(k, kend):
                    t = tmin + (kk + 0.5) * dt
                    x = s_vox[0] + t * dx
                    y = s_vox[1] + t * dy
                    z = s_vox[2] + t * dz
                    i0 = int(x)
                    j0 = int(y)
                    k0 = int(z)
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
                    wx = x - i0
                    wy = y - j0
                    wz = z - k0
                    c00 = mu[i0, j0, k0] * (1.0 - wz) + mu[i0, j0, k0 + 1] * wz
                    c01 = mu[i0, j0 + 1, k0] * (1.0 - wz) + mu[i0, j0 + 1, k0 + 1] * wz
                    c10 = mu[i0 + 1, j0, k0] * (1.0 - wz) + mu[i0 + 1, j0, k0 + 1] * wz
                    c11 = mu[i0 + 1, j0 + 1, k0] * (1.0 - wz) + mu[i0 + 1, j0 + 1, k0 + 1] * wz
                    c0 = c00 * (1.0 - wy) + c01 * wy
                    c1 = c10 * (1.0 - wy) + c11 * wy
                    acc += c0 * (1.0 - wx) + c1 * wx
                k = kend
            out[v, u] += acc * dt * L


@njit(parallel=True, fastmath=True, cache=True, nogil=True)
def _splat_kernel(pts, w, P, K, offsets, u0, v0, u1, v1, bufs):
    """Deposit points into per-chunk buffers ``bufs[c]`` covering [v0:v1, u0:u1].

    ``P`` (3, 4) maps model mm -> camera mm; ``offsets`` (S, 3) sub-voxel
    offsets in model mm (S = 1 and zeros: no supersampling). Each point's
    weight ``w`` (mu * volume, mm^2) becomes ``w * fx * fy / z^2`` per unit
    pixel area, shared bilinearly by the 4 nearest pixel centres; the ray's
    obliquity ``|p_cam| / z`` depends on the pixel only and is applied by
    :func:`_sum_chunks`. Two passes per block of points, in float32: the
    projection (vectorised), then the scatter.
    """
    nch = bufs.shape[0]
    n = pts.shape[0]
    ns = offsets.shape[0]
    M = K @ P
    # offsets in the (u*z, v*z, z) frame
    offm = np.empty((ns, 3), np.float32)
    for s in range(ns):
        for r in range(3):
            offm[s, r] = M[r, 0] * offsets[s, 0] + M[r, 1] * offsets[s, 1] + M[r, 2] * offsets[s, 2]
    m00, m01, m02, m03 = np.float32(M[0, 0]), np.float32(M[0, 1]), np.float32(M[0, 2]), np.float32(M[0, 3])
    m10, m11, m12, m13 = np.float32(M[1, 0]), np.float32(M[1, 1]), np.float32(M[1, 2]), np.float32(M[1, 3])
    m20, m21, m22, m23 = np.float32(M[2, 0]), np.float32(M[2, 1]), np.float32(M[2, 2]), np.float32(M[2, 3])
    fxfy = np.float32(K[0, 0] * K[1, 1] / ns)
    umax = np.float32(u1 - u0 - 1)
    vmax = np.float32(v1 - v0 - 1)
    fu0 = np.float32(u0)
    fv0 = np.float32(v0)
    width = bufs.shape[2]
    nb = 1024
    for c in prange(nch):
        start = (n * c) // nch
        stop = (n * (c + 1)) // nch
        buf = bufs[c].reshape(-1)
        U = np.empty(nb, np.float32)
        V = np.empty(nb, np.float32)
        Wt = np.empty(nb, np.float32)
        for b0 in range(start, stop, nb):
            b1 = min(b0 + nb, stop)
            for s in range(ns):
                o0 = offm[s, 0]
                o1 = offm[s, 1]
                o2 = offm[s, 2]
                for i in range(b0, b1):
                    px = pts[i, 0]
                    py = pts[i, 1]
                    pz = pts[i, 2]
                    z = m20 * px + m21 * py + m22 * pz + m23 + o2
                    zc = max(z, np.float32(1e-6))          # at or behind the source: weight 0, no inf
                    iz = np.float32(1.0) / zc
                    U[i - b0] = (m00 * px + m01 * py + m02 * pz + m03 + o0) * iz - fu0
                    V[i - b0] = (m10 * px + m11 * py + m12 * pz + m13 + o1) * iz - fv0
                    Wt[i - b0] = w[i] * fxfy * iz * iz if z > 1e-6 else np.float32(0.0)
                for j in range(b1 - b0):
                    u = U[j]
                    v = V[j]
                    wt = Wt[j]
                    if u >= 0.0 and v >= 0.0 and u < umax and v < vmax:
                        iu = int(u)
                        iv = int(v)
                        au = u - iu
                        av = v - iv
                        bw = wt * av
                        aw = wt - bw
                        q = iv * width + iu
                        buf[q] += aw * (1.0 - au)
                        buf[q + 1] += aw * au
                        buf[q + width] += bw * (1.0 - au)
                        buf[q + width + 1] += bw * au
                    elif u > -1.0 and v > -1.0 and u < umax + 1.0 and v < vmax + 1.0:
                        iu = int(np.floor(u))
                        iv = int(np.floor(v))
                        au = u - iu
                        av = v - iv
                        if iv >= 0:
                            if iu >= 0:
                                buf[iv * width + iu] += wt * (1.0 - au) * (1.0 - av)
                            if iu + 1 <= umax:
                                buf[iv * width + iu + 1] += wt * au * (1.0 - av)
                        if iv + 1 <= vmax:
                            if iu >= 0:
                                buf[(iv + 1) * width + iu] += wt * (1.0 - au) * av
                            if iu + 1 <= umax:
                                buf[(iv + 1) * width + iu + 1] += wt * au * av


@njit(parallel=True, fastmath=True, cache=True, nogil=True)
def _sum_chunks(bufs, out, u0, v0, Kinv):
    """``out[v0+r, u0+c] += |Kinv @ (u, v, 1)| * sum_k bufs[k, r, c]`` in fixed chunk order.

    The factor is the ray's obliquity ``|p_cam| / z`` at the pixel centre (the
    line-integral length per unit depth).
    """
    nch, h, w = bufs.shape
    for r in prange(h):
        vv = v0 + r
        for c in range(w):
            uu = u0 + c
            x = Kinv[0, 0] * uu + Kinv[0, 1] * vv + Kinv[0, 2]
            y = Kinv[1, 0] * uu + Kinv[1, 1] * vv + Kinv[1, 2]
            zz = Kinv[2, 0] * uu + Kinv[2, 1] * vv + Kinv[2, 2]
            acc = 0.0
            for k in range(nch):
                acc += bufs[k, r, c]
            out[vv, uu] += acc * np.sqrt(x * x + y * y + zz * zz) / zz


# --------------------------------------------------------------------------- rendering
def _T_cam_from_model(T_world_from_model, camera: Camera) -> np.ndarray:
    return camera.T_cam_from_world @ np.asarray(T_world_from_model, dtype=float)


def _choose_ray_level(bone: DrrBone, T_cm: np.ndarray, camera: Camera, max_block_px: float):
    """Coarsest ray-marching volume whose voxels project to <= ``max_block_px`` pixels."""
    levels = bone.ray_levels
    if not levels:
        raise ValueError("DrrBone has no ray-marching volumes (build it with DrrBone.from_volume)")
    if len(levels) == 1:
        return levels[0]
    c_cam = T_cm[:3, :3] @ bone.centre_model_mm + T_cm[:3, 3]
    px_per_mm = max(camera.K[0, 0], camera.K[1, 1]) / max(float(c_cam[2]), 1e-6)
    lev = levels[0]
    for cand in levels[1:]:
        if cand.voxel_size_mm * px_per_mm <= max_block_px:
            lev = cand
    return lev


def _render_raymarch(bone: DrrBone, T_world_from_model, camera: Camera, box, out, step_mm,
                     max_block_px: float = _SPLAT_MAX_BLOCK_PX):
    T_cm = _T_cam_from_model(T_world_from_model, camera)
    lev = _choose_ray_level(bone, T_cm, camera, max_block_px)
    T_vox_from_cam = lev.T_voxel_from_model @ np.linalg.inv(T_cm)
    s_vox = T_vox_from_cam[:3, 3].copy()                  # source = camera origin
    Kinv = np.linalg.inv(camera.K)
    A = T_vox_from_cam[:3, :3] @ Kinv
    u0, v0, u1, v1 = box
    step = lev.step_mm if step_mm is None else float(step_mm)
    _raymarch_kernel(lev.mu_per_mm, lev.skip, s_vox, np.ascontiguousarray(A), np.ascontiguousarray(Kinv),
                     u0, v0, u1, v1, step, _SKIP_UNIT_MM, out)


def _choose_splat(bone: DrrBone, T_cm: np.ndarray, camera: Camera, supersample,
                  max_block_px: float = _SPLAT_MAX_BLOCK_PX):
    """Pick the splat point list and the sub-voxel offsets for this view.

    * The coarsest cubic block size ``c`` (1, 2, 4 voxels) whose blocks project
      to <= ``max_block_px`` (default 0.75 px: coarser blocks bias the tracking
      at coarse pyramid levels, measured on the phantom).
    * The blocks are lengthened along the grid axis closest to the viewing
      direction to runs of ``g`` voxels (2, 4, 8, 16 >= c) while the run's end
      voxels project less than ``_SPLAT_MAX_RUN_SPREAD_PX`` (0.75 px: images within 0.7 %) apart
      anywhere in the bone's box (the run's tilt against the rays plus the
      rays' divergence): merging along the rays barely changes line integrals.
    * Voxels projecting larger than ``_SPLAT_MAX_FOOTPRINT_PX`` (1 px) would be
      supersampled by ``ns x ns`` sub-points over the two grid axes most
      perpendicular to the view; with ``_SPLAT_FOOTPRINT_FILTER`` (default)
      they are splatted once and the image is filtered instead.

    Returns (level, offsets (S, 3) model mm, filter taps (T,) or None).
    """
    R = T_cm[:3, :3]
    c_cam = R @ bone.centre_model_mm + T_cm[:3, 3]
    z_mm = max(float(c_cam[2]), 1e-6)
    px_per_mm = max(camera.K[0, 0], camera.K[1, 1]) / z_mm
    view_model = (c_cam @ R) / float(np.sqrt(c_cam @ c_cam))
    sp = bone.spacing_mm
    cos = np.abs(view_model @ (bone.T_model_from_voxel[:3, :3] / sp))
    a = int(np.argmax(cos))
    sin = float(np.sqrt(max(0.0, 1.0 - float(cos[a]) ** 2)))

    levels = bone.splat_levels
    k = 0
    for i in range(1, len(levels)):
        if levels[i].voxel_size_mm * px_per_mm <= max_block_px:
            k = i
    c = 2 ** k
    corners = bone.bbox_model_mm @ R.T + T_cm[:3, 3]
    zc = np.maximum(corners[:, 2], 1e-6)
    rho = float(np.sqrt(corners[:, 0] ** 2 + corners[:, 1] ** 2).max() / zc.min())
    spread_px_per_voxel = float(sp[a]) * px_per_mm * (sin + rho)
    g = c
    while 2 * g <= _SPLAT_MAX_RUN and (2 * g - 1) * spread_px_per_voxel <= _SPLAT_MAX_RUN_SPREAD_PX:
        g *= 2
    if g == c:
        lev = levels[k]
    else:
        f = [c, c, c]
        f[a] = g
        lev = bone.block_points(tuple(f))
    inplane = (0, 1, 2)[:a] + (0, 1, 2)[a + 1:]
    filter_taps = None
    if supersample is not None:
        ns = int(max(1, supersample))
    elif k == 0:
        fp_px = float(max(sp[inplane[0]], sp[inplane[1]])) * px_per_mm
        ns = int(min(max(int(np.ceil(fp_px / _SPLAT_MAX_FOOTPRINT_PX - 1e-9)), 1), 4))
        if ns > 1 and _SPLAT_FOOTPRINT_FILTER:
            # one splat per voxel, then a binomial filter ([1 2 1] / 4 per image axis for voxels
            # of 1-2 px, [1 4 6 4 1] / 16 above): 3x faster than ns x ns sub-points and as close
            # to ray marching (its zero at the Nyquist frequency removes the voxel grid's moire)
            filter_taps = _BINOMIAL_3 if ns == 2 else _BINOMIAL_5
            ns = 1
    else:
        ns = 1
    key = (id(lev), ns, inplane)
    offs = bone._offset_cache.get(key)
    if offs is None:
        offs = _sub_offsets(lev.A_model_from_voxel, ns, inplane)
        bone._offset_cache[key] = offs
    return lev, offs, filter_taps


def _sub_offsets(A_model_from_voxel: np.ndarray, ns: int, axes) -> np.ndarray:
    """(ns^2, 3) offsets (model mm) of sub-voxel centres over two voxel ``axes``."""
    if ns <= 1:
        return np.zeros((1, 3))
    g = (np.arange(ns) + 0.5) / ns - 0.5
    a, b = axes
    ga, gb = np.meshgrid(g, g, indexing="ij")
    return ga.reshape(-1, 1) * A_model_from_voxel[:, a] + gb.reshape(-1, 1) * A_model_from_voxel[:, b]


def _render_splat(bone: DrrBone, T_world_from_model, camera: Camera, box, out, supersample,
                  max_block_px: float = _SPLAT_MAX_BLOCK_PX):
    T_cm = _T_cam_from_model(T_world_from_model, camera)
    lev, offs, filter_taps = _choose_splat(bone, T_cm, camera, supersample, max_block_px)
    u0, v0, u1, v1 = box
    if filter_taps is None:
        bufs = np.zeros((_N_SPLAT_CHUNKS, v1 - v0, u1 - u0), np.float32)
        _splat_kernel(lev.pts_model_mm, lev.weight_mm2, np.ascontiguousarray(T_cm[:3]), camera.K,
                      offs, u0, v0, u1, v1, bufs)
        _sum_chunks(bufs, out, u0, v0, camera.K_inv)
        return
    m = len(filter_taps) // 2                                # splat a margin the filter reaches into
    U0, V0 = max(u0 - m, 0), max(v0 - m, 0)
    U1, V1 = min(u1 + m, camera.width_px), min(v1 + m, camera.height_px)
    bufs = np.zeros((_N_SPLAT_CHUNKS, V1 - V0, U1 - U0), np.float32)
    _splat_kernel(lev.pts_model_mm, lev.weight_mm2, np.ascontiguousarray(T_cm[:3]), camera.K,
                  offs, U0, V0, U1, V1, bufs)
    img = cv2.sepFilter2D(bufs.sum(axis=0), -1, filter_taps, filter_taps, borderType=cv2.BORDER_CONSTANT)
    inner = img[v0 - V0:v1 - V0, u0 - U0:u1 - U0]
    _sum_chunks(np.ascontiguousarray(inner)[None], out, u0, v0, camera.K_inv)


def render_drr(bones: Sequence[DrrBone], poses: Sequence[np.ndarray], camera: Camera, *,
               method: str = "raymarch", roi: tuple[int, int, int, int] | None = None,
               out: np.ndarray | None = None, step_mm: float | None = None,
               supersample: int | None = None, max_block_px: float = _SPLAT_MAX_BLOCK_PX) -> np.ndarray:
    """Render the combined DRR of several bones.

    Parameters
    ----------
    bones : prepared bones.
    poses : one (4, 4) ``T_world_from_model`` per bone.
    camera : the view at the wanted pyramid level (e.g. ``camera.scaled(0.5)``).
    method : 'raymarch' (trilinear, accurate) or 'splat' (fast).
    roi : optional pixel box ``(u0, v0, u1, v1)`` (exclusive ends); pixels outside
        it stay 0.
    out : optional (H, W) float32 C-contiguous buffer to fill (it is zeroed first).
    step_mm : ray-marching step (default: half the voxel size of the volume used).
    max_block_px : both methods use pooled voxel blocks (splatting: block
        centroids; ray marching: 2x2x2 / 4x4x4 block-mean volumes) while a
        block projects to at most this many pixels (default 0.75, i.e. full
        resolution at 512 px; larger is faster and smoother, for coarse
        pyramid levels).
    supersample : splatting sub-points per in-plane voxel axis (default:
        automatic: one, and a binomial image filter where voxels project
        larger than 1 px).

    Returns
    -------
    (H, W) float32 line integrals of mu (dimensionless, ``-ln(I/I0)``), summed
    over the bones; 0 outside the bones' projected boxes and outside ``roi``.
    """
    if method not in DRR_METHODS:
        raise ValueError(f"unknown DRR method {method!r}; expected one of {DRR_METHODS}")
    if len(bones) != len(poses):
        raise ValueError(f"{len(bones)} bones but {len(poses)} poses")
    H, W = camera.height_px, camera.width_px
    if out is None:
        out = np.zeros((H, W), np.float32)
    else:
        if out.shape != (H, W) or out.dtype != np.float32 or not out.flags.c_contiguous:
            raise ValueError(f"out must be a C-contiguous float32 array of shape {(H, W)}")
        out[...] = 0.0
    full = (0, 0, W, H)
    lim = full if roi is None else _intersect(full, tuple(int(x) for x in roi))
    if lim is None:
        return out
    for bone, T in zip(bones, poses):
        box = _intersect(projected_bbox(bone, T, camera, margin_px=2), lim)
        if box is None:
            continue
        if method == "raymarch":
            _render_raymarch(bone, T, camera, box, out, step_mm, max_block_px)
        else:
            _render_splat(bone, T, camera, box, out, supersample, max_block_px)
    return out
