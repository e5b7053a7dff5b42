"""Dense correspondence of a training bone to the template: rigid ICP, then non-rigid CPD.

Steps (:func:`correspond`):

1. **initial pose** from the anatomical frames (``core.knee.anatomy``) of the
   template and of the training bone (the caller passes them), so no manual
   landmarks are needed;
2. **rigid ICP** (``trimesh.registration.icp``: template vertices to the training
   surface, point-to-point, no scale);
3. the training bone is **cut** at the template's extent along the template's long
   (ACS y) axis and capped (``trimesh.Trimesh.slice_plane``), so both surfaces cover
   the same part of the bone (the template's cut end is a flat cap as well);
4. **non-rigid coherent point drift** (Myronenko & Song 2010), the template vertices
   (isotropically remeshed, so of even density) being the moving GMM centroids, 3,000
   points sampled evenly on the cut training surface the data, in coordinates normalised
   by the template's RMS radius (CPD's ``beta``, ``alpha`` are for unit-scale data). The
   GMM width starts at 1.5 x the rigid ICP residual (at least 2 mm), not at CPD's default
   (the shape's size), and is floored at 2 mm: from the default width the narrow-kernel field
   first collapses and then unfolds with vertices slid along the surface (two
   segmentations of one femur, TLEM2 CT and MRI: corresponded vertices 12.5 mm RMS apart
   before, 0.9 mm after; leave-one-subject-out error of the femur model 11.0 -> 1.4 mm);
5. every deformed template vertex is **snapped** to the closest point of the training
   surface (CPD leaves it within a fraction of a mm of it).

The result is the template's vertex list moved onto the training bone (same
order, same faces): vertex ``i`` of every training shape is the same anatomical
point.

Why CPD is hand-written here: ``pycpd`` 2.0 (the maintained pure-numpy CPD) solves an
M x M system every iteration and builds its kernel by tiling (measured ~4 s per iteration
for a 2,000-vertex template on this 2-core machine, i.e. minutes per bone); ``probreg``
needs Open3D. :func:`cpd_nonrigid` follows Myronenko & Song (2010) with the displacement
field spanned by 400 control-point kernels (a K x K M-step), ~0.2 s per iteration; ``tests/core/test_ssm_model.py`` checks it
against ``pycpd`` on a small problem. Rigid ICP is a point-to-point ICP on a k-d tree
(scipy) of points sampled on the surface (trimesh's ICP queries the exact surface, ~10x
slower for the same result at this density).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

__all__ = ["CorrespondenceResult", "rigid_icp", "cpd_nonrigid", "cut_to_template", "correspond"]


@dataclass
class CorrespondenceResult:
    """Template vertices moved onto a training bone.

    Attributes
    ----------
    vertices_mm : (V, 3) template vertices on the training surface (training frame, mm).
    T_target_from_template : (4, 4) rigid ICP pose of the template in the training frame.
    cut_target : the training surface cut to the template's extent (training frame).
    rms_cpd_mm : RMS distance of the CPD-deformed vertices to the surface before snapping.
    rms_rigid_mm : RMS template-to-surface distance after rigid ICP.
    """

    vertices_mm: np.ndarray
    T_target_from_template: np.ndarray
    cut_target: trimesh.Trimesh
    rms_cpd_mm: float
    rms_rigid_mm: float


def _kabsch(A: np.ndarray, B: np.ndarray, w: np.ndarray | None = None) -> np.ndarray:
    """(4, 4) rigid T minimising sum w ||T(A) - B||^2 (A, B (N, 3) in correspondence)."""
    w = np.ones(len(A)) if w is None else np.asarray(w, float)
    ws = w / w.sum()
    ca, cb = ws @ A, ws @ B
    H = ((A - ca) * ws[:, None]).T @ (B - cb)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = cb - R @ ca
    return T


def rigid_icp(pts_source_mm: np.ndarray, target: trimesh.Trimesh, T_init: np.ndarray, *,
              max_iterations: int = 40, n_target: int = 30000, trim_mm: float | None = None,
              seed: int = 0) -> tuple[np.ndarray, float]:
    """Rigid point-to-point ICP (Besl & McKay 1992) of points to a surface.

    The surface is represented by ``n_target`` points sampled evenly on it (k-d tree,
    scipy); pairs farther than ``trim_mm`` (default: 3 x the median distance, at least 5 mm)
    are ignored. Returns ``(T_target_from_source (4, 4), rms_mm)`` (RMS over all source points).
    """
    from scipy.spatial import cKDTree

    src = np.asarray(pts_source_mm, float)
    tgt, _ = trimesh.sample.sample_surface_even(target, n_target, seed=seed)
    tgt = np.vstack([tgt, target.vertices])
    tree = cKDTree(tgt)
    T = np.asarray(T_init, float).copy()
    prev = np.inf
    for _ in range(max_iterations):
        P = src @ T[:3, :3].T + T[:3, 3]
        d, idx = tree.query(P)
        lim = trim_mm if trim_mm is not None else max(5.0, 3.0 * float(np.median(d)))
        ok = d < lim
        if ok.sum() < 10:
            break
        T = _kabsch(src[ok], tgt[idx[ok]])
        rms = float(np.sqrt(np.mean(d ** 2)))
        if abs(prev - rms) < 1e-4:
            break
        prev = rms
    P = src @ T[:3, :3].T + T[:3, 3]
    d, _ = tree.query(P)
    return T, float(np.sqrt(np.mean(d ** 2)))


def _gaussian_kernel(Y: np.ndarray, beta: float) -> np.ndarray:
    sq = (Y * Y).sum(1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2.0 * Y @ Y.T, 0.0)
    return np.exp(-d2 / (2.0 * beta * beta))


def cpd_nonrigid(moving_mm: np.ndarray, fixed_mm: np.ndarray, *, beta_frac: float = 0.2, alpha: float = 2.0,
                 w: float = 0.02, max_iterations: int = 50, tolerance: float = 1e-6,
                 n_control: int | None = 400, seed: int = 0, sigma_init_mm: float | None = None,
                 sigma_min_mm: float = 0.0) -> np.ndarray:
    """Non-rigid coherent point drift (Myronenko & Song 2010) -> moved ``moving_mm`` (M, 3), mm.

    EM on a Gaussian mixture whose centroids are the moving points ``Y + G W``;
    ``G`` the Gaussian kernel of width ``beta_frac`` x the moving set's RMS radius,
    ``alpha`` the smoothness weight (lambda), ``w`` the uniform (outlier) weight.
    ``n_control``: the displacement field is spanned by kernels at that many control
    points (a random subset of the moving points), ``v(y) = G(y, C) W``, regularised by
    ``tr(W' G(C, C) W)``: the M-step is an ``n_control`` square system instead of M x M
    (for a smooth field, ``beta`` of ~10 mm, 400 kernels on a bone span the same space);
    None = every moving point is a control point (the paper's exact CPD, as ``pycpd``).
    ``sigma_min_mm``: floor of the width (0: none).
    ``sigma_init_mm``: initial GMM width; None = CPD's default (the mean squared distance of
    all pairs, i.e. the size of the shape). After a rigid ICP to a few mm, start at a few mm:
    from CPD's default width every centroid first sees the whole target, the narrow-kernel
    field collapses towards its centroid and unfolds again with vertices slid tens of mm along
    the surface (measured: 17 mm RMS on the template matched to itself).
    """
    moving = np.asarray(moving_mm, float)
    fixed = np.asarray(fixed_mm, float)
    c = moving.mean(0)
    s = float(np.sqrt(((moving - c) ** 2).sum(1).mean()))
    Y = (moving - c) / s
    X = (fixed - c) / s
    M, D = Y.shape
    N = len(X)
    if n_control is None or n_control >= M:
        Cidx = np.arange(M)
    else:
        Cidx = np.sort(np.random.default_rng(seed).choice(M, int(n_control), replace=False))
    Cp = Y[Cidx]
    d2yc = np.maximum((Y * Y).sum(1)[:, None] + (Cp * Cp).sum(1)[None, :] - 2.0 * Y @ Cp.T, 0.0)
    Gyc = np.exp(-d2yc / (2.0 * beta_frac ** 2))            # (M, K)
    Gcc = Gyc[Cidx]                                          # (K, K)
    K = len(Cidx)
    TY = Y.copy()
    xx = (X * X).sum(1)
    if sigma_init_mm is None:
        sigma2 = float((M * xx.sum() + N * (Y * Y).sum() - 2.0 * X.sum(0) @ Y.sum(0)) / (M * N * D))
    else:
        sigma2 = float((sigma_init_mm / s) ** 2)
    for _ in range(max_iterations):
        d2 = np.maximum((TY * TY).sum(1)[:, None] + xx[None, :] - 2.0 * TY @ X.T, 0.0)
        P = np.exp(-d2 / (2.0 * sigma2))
        cst = (2.0 * np.pi * sigma2) ** (D / 2.0) * w / (1.0 - w) * M / N
        P /= (P.sum(0) + cst)[None, :]
        P1 = P.sum(1)
        Pt1 = P.sum(0)
        Np = P1.sum()
        PX = P @ X
        # M-step: (Gyc' dP Gyc + lambda sigma2 Gcc) W = Gyc' (PX - dP Y)
        A = Gyc.T @ (P1[:, None] * Gyc) + alpha * sigma2 * Gcc + 1e-8 * np.eye(K)
        W = np.linalg.solve(A, Gyc.T @ (PX - P1[:, None] * Y))
        TY = Y + Gyc @ W
        prev = sigma2
        sigma2 = float((Pt1 @ xx - 2.0 * (PX * TY).sum() + P1 @ (TY * TY).sum(1)) / (Np * D))
        if sigma2 <= 0:
            sigma2 = tolerance / 10.0
        if sigma_min_mm > 0 and sigma2 < (sigma_min_mm / s) ** 2:
            sigma2 = (sigma_min_mm / s) ** 2     # floor: no fitting of the samples' random spacing
        if abs(sigma2 - prev) < tolerance:
            break
    return TY * s + c


def cut_to_template(target: trimesh.Trimesh, T_target_from_template: np.ndarray, template: trimesh.Trimesh,
                    axis_template: np.ndarray, *, margin_mm: float = 0.0) -> trimesh.Trimesh:
    """The target cut (and capped) where the template ends along ``axis_template``.

    ``axis_template`` (template frame) points from the articular end to the template's cut
    shaft end (femur: proximal, tibia: distal); the target is cut by the plane through the
    template's farthest vertex along it and the articular part kept (largest piece).
    """
    a = np.asarray(axis_template, float)
    a = a / np.linalg.norm(a)
    hi = float((template.vertices @ a).max())
    R, t = T_target_from_template[:3, :3], T_target_from_template[:3, 3]
    cut = target.slice_plane(R @ (a * (hi + margin_mm)) + t, -(R @ a), cap=True)
    parts = cut.split(only_watertight=False)
    if len(parts) > 1:
        cut = max(parts, key=lambda p: p.area)
    return cut


def correspond(template: trimesh.Trimesh, target: trimesh.Trimesh, T_init_target_from_template: np.ndarray,
               axis_template: np.ndarray, *, n_fixed: int = 3000, seed: int = 0, beta_frac: float = 0.2,
               alpha: float = 30.0, max_iterations: int = 50, snap: bool = True,
               sigma_init_mm: float | None = None, sigma_min_mm: float = 2.0) -> CorrespondenceResult:
    """Move the template's vertices onto ``target`` (module docstring).

    Parameters
    ----------
    template : closed template bone (template frame, mm).
    target : closed training bone (its own frame, mm; a left bone already mirrored).
    T_init_target_from_template : (4, 4) initial pose, e.g. from both bones' ACS.
    axis_template : (3,) template frame: from the articular end towards the cut shaft end.
    n_fixed : points sampled on the cut target for CPD.
    sigma_init_mm : CPD's initial width; None = max(2 mm, 1.5 x the rigid ICP's RMS).
    alpha : CPD smoothness (30: measured on TLEM2's CT and MRI segmentations of one femur, the
        corresponded vertices agree to 1.9 mm RMS at 30-50, 2.1 mm at 10; 12.5 mm with CPD's
        default initial width).
    sigma_min_mm : floor of CPD's width (2 mm: the same two femurs then agree to 0.88 mm RMS,
        residual 0.31 mm; without a floor the centroids chase the random spacing of the samples).
    """
    T, rms_rigid = rigid_icp(template.vertices, target, T_init_target_from_template)
    cut = cut_to_template(target, T, template, axis_template)
    T, rms_rigid = rigid_icp(template.vertices, cut, T, max_iterations=20)
    moved0 = template.vertices @ T[:3, :3].T + T[:3, 3]
    rng = np.random.default_rng(seed)
    pts, _ = trimesh.sample.sample_surface_even(cut, n_fixed, seed=int(rng.integers(2**31)))
    # isotropic size difference first (about the centroid), so CPD only bends
    c0, c1 = moved0.mean(0), pts.mean(0)
    scale = np.sqrt(((pts - c1) ** 2).sum(1).mean() / ((moved0 - c0) ** 2).sum(1).mean())
    moved0 = c1 + scale * (moved0 - c0)
    sig0 = float(sigma_init_mm) if sigma_init_mm is not None else max(2.0, 1.5 * rms_rigid)
    moved = cpd_nonrigid(moved0, pts, beta_frac=beta_frac, alpha=alpha, max_iterations=max_iterations,
                         sigma_init_mm=sig0, sigma_min_mm=sigma_min_mm)
    closest, dist, _ = trimesh.proximity.closest_point(cut, moved)
    rms_cpd = float(np.sqrt(np.mean(dist ** 2)))
    return CorrespondenceResult(np.asarray(closest if snap else moved, float), T, cut, rms_cpd, rms_rigid)
