"""AIMT stage 1: 2D/2D template registration with a particle filter, and its 3D pose increment.

Lin et al. (2020) predict a bone's pose at the current instant from its pose
at the preceding one by registering, in each view, the bone's image patch of
the preceding frame to the current frame (a 2D similarity: in-plane shift,
rotation and optionally scale, found by a particle filter, Arulampalam et al.
2002), then combining the two views' 2D increments into one 3D increment.

* :func:`register_template`: a sequential importance-resampling particle
  filter over the 2D similarity ``x = (du_px, dv_px, rotation_deg,
  log_scale)`` about a centre (the bone's projected centre). The template is
  the patch of the preceding image inside the bone's projected box
  (optionally weighted by its footprint mask), resampled so that its longer
  side has at most ``max_patch_px``; each particle warps the template's pixel
  grid into the current image (one ``cv2.remap`` for all particles) and is
  weighted by ``exp(NCC / temperature)``. Per iteration the particles diffuse
  (Gaussian, the spread shrinking by ``shrink``), are weighted and resampled
  (systematic resampling, :func:`systematic_resample`); seeded. The estimate
  is the best-scoring particle seen (the MAP of the annealed filter).
* :func:`pose_from_view_increments`: back-projection. Points of the bone
  (its box corners and centre, model mm) are projected through each
  calibrated camera at the preceding pose; each view's 2D similarity moves
  them to where they should be now; the rigid 3D increment (rotation about the
  bone's centre and translation, world axes) that best reproduces these
  targets in all views is solved by least squares
  (``scipy.optimize.least_squares``), weakly held (``prior_weight``) to a
  prior pose (constant velocity) for what the views do not see: similarities
  say nothing about the rotation about the axis normal to both optical axes.

Images are (H, W) float, pixel (u right, v down); boxes ``(u0, v0, u1, v1)``
with exclusive ends, full-resolution px.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.optimize import least_squares

from core.geometry import transforms as tf

__all__ = ["Similarity2D", "TemplateMatch", "systematic_resample", "register_template", "fit_similarity_2d",
           "pose_from_view_increments", "rigid_increment"]


@dataclass(frozen=True)
class Similarity2D:
    """A 2D similarity about a centre: ``p' = c + s R(rotation) (p - c) + (du, dv)``.

    Attributes
    ----------
    du_px, dv_px : shift, px (u right, v down).
    rotation_deg : in-plane rotation, deg (positive turns +u towards +v: clockwise on screen).
    log_scale : natural log of the scale factor.
    centre_px : (u, v) centre, px.
    """

    du_px: float = 0.0
    dv_px: float = 0.0
    rotation_deg: float = 0.0
    log_scale: float = 0.0
    centre_px: tuple[float, float] = (0.0, 0.0)

    @property
    def vector(self) -> np.ndarray:
        """(4,) (du_px, dv_px, rotation_deg, log_scale)."""
        return np.array([self.du_px, self.dv_px, self.rotation_deg, self.log_scale])

    def apply(self, pts_px: np.ndarray) -> np.ndarray:
        """Points (N, 2) (u, v) px -> (N, 2)."""
        return _apply(self.vector[None], np.asarray(pts_px, float), np.asarray(self.centre_px, float))[0].T


def _affine(x: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Similarities x (P, 4) about c (2,) as (P, 2, 3) affine matrices acting on (u, v, 1)."""
    th = np.deg2rad(x[:, 2])
    s = np.exp(x[:, 3])
    cs, sn = s * np.cos(th), s * np.sin(th)
    A = np.empty((len(x), 2, 3))
    A[:, 0, 0], A[:, 0, 1] = cs, -sn
    A[:, 1, 0], A[:, 1, 1] = sn, cs
    A[:, 0, 2] = c[0] - cs * c[0] + sn * c[1] + x[:, 0]
    A[:, 1, 2] = c[1] - sn * c[0] - cs * c[1] + x[:, 1]
    return A


def _apply(x: np.ndarray, pts: np.ndarray, c: np.ndarray, dtype=np.float64) -> np.ndarray:
    """Similarities x (P, 4) applied to points (N, 2) about c (2,) -> (P, 2, N) (u row, v row)."""
    h = np.vstack([np.asarray(pts, float).T, np.ones(len(pts))]).astype(dtype)
    return _affine(np.asarray(x, float), np.asarray(c, float)).astype(dtype) @ h


@dataclass
class TemplateMatch:
    """Result of :func:`register_template`.

    Attributes
    ----------
    similarity : the estimate (best particle).
    score : its NCC of template and current image (-1..1).
    mean : (4,) weighted mean of the last particle set (du_px, dv_px, rotation_deg, log_scale).
    spread : (4,) weighted standard deviation of that set.
    """

    similarity: Similarity2D
    score: float
    mean: np.ndarray
    spread: np.ndarray


def systematic_resample(weights: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Indices (P,) drawn by systematic resampling of normalised ``weights`` (P,): one uniform offset."""
    w = np.asarray(weights, float)
    P = len(w)
    cdf = np.cumsum(w / w.sum())
    cdf[-1] = 1.0
    pos = (rng.random() + np.arange(P)) / P
    return np.searchsorted(cdf, pos, side="left").clip(0, P - 1)


def _masked_ncc(samples: np.ndarray, tmpl_unit: np.ndarray, w: np.ndarray) -> np.ndarray:
    """NCC (P,) of samples (P, N) with the template over weights w (N,).

    ``tmpl_unit`` = the weighted zero-mean template times sqrt(w), unit norm (so that
    ``sum(sqrt(w) tmpl_unit) = 0`` and the samples' mean drops out of the numerator).
    """
    dt = samples.dtype
    w = w.astype(dt)
    num = samples @ (np.sqrt(w) * tmpl_unit.astype(dt))
    s1 = samples @ w
    s2 = (samples * samples) @ w
    var = np.maximum(s2.astype(np.float64) - s1.astype(np.float64) ** 2 / float(w.sum()), 0.0)
    norm = np.sqrt(var)
    return np.where(norm > 1e-9, num / np.maximum(norm, 1e-12), 0.0)


def register_template(prev_img: np.ndarray, cur_img: np.ndarray, box, *, centre_px=None, mask=None,
                      init: np.ndarray | None = None, n_particles: int = 200, iterations: int = 6,
                      sigma_px: float = 3.0, sigma_deg: float = 3.0, sigma_log_scale: float = 0.02,
                      estimate_scale: bool = True, shrink: float = 0.6, temperature: float = 0.02,
                      max_patch_px: int = 48, seed: int = 0) -> TemplateMatch:
    """Register the patch ``box`` of ``prev_img`` into ``cur_img`` by a particle filter (module docstring).

    Parameters
    ----------
    prev_img, cur_img : (H, W) images of one camera at the preceding and current instant.
    box : (u0, v0, u1, v1) the template's box in ``prev_img``, px.
    centre_px : (u, v) rotation/scale centre (default: the box centre).
    mask : optional (H, W) weights (bool or float >= 0) of the template's pixels (the bone's footprint).
    init : optional (4,) start (du_px, dv_px, rotation_deg, log_scale), e.g. a constant-velocity prediction.
    n_particles : particles P.
    iterations : diffusion / weighting / resampling rounds.
    sigma_px, sigma_deg, sigma_log_scale : initial diffusion spreads (shrinking by ``shrink`` per round).
    estimate_scale : False holds the scale at ``init``'s.
    temperature : weights ``exp((NCC - max NCC) / temperature)``.
    max_patch_px : the template is resampled to at most this many px along its longer side.
    seed : seeds the filter's random numbers.
    """
    prev = np.asarray(prev_img, np.float32)
    cur = np.asarray(cur_img, np.float32)
    H, W = prev.shape
    u0, v0, u1, v1 = (int(round(x)) for x in box)
    u0, v0, u1, v1 = max(0, u0), max(0, v0), min(W, u1), min(H, v1)
    if u1 - u0 < 4 or v1 - v0 < 4:
        raise ValueError(f"register_template: box {box} is too small or outside the {W}x{H} image")
    c = np.array([(u0 + u1 - 1) / 2.0, (v0 + v1 - 1) / 2.0] if centre_px is None else centre_px, float)
    f = min(1.0, float(max_patch_px) / max(u1 - u0, v1 - v0))
    # the template on a coarse grid of full-resolution coordinates; both images smoothed to that grid
    nu, nv = max(4, int(round((u1 - u0) * f))), max(4, int(round((v1 - v0) * f)))
    gu = u0 - 0.5 + (np.arange(nu) + 0.5) * (u1 - u0) / nu
    gv = v0 - 0.5 + (np.arange(nv) + 0.5) * (v1 - v0) / nv
    GU, GV = np.meshgrid(gu, gv)
    pts = np.column_stack([GU.ravel(), GV.ravel()])
    sig = 0.5 * max(1.0 / f - 1.0, 0.0)
    smooth = (lambda a: cv2.GaussianBlur(a, (0, 0), sig)) if sig > 0.3 else (lambda a: a)
    prev_s, cur_s = smooth(prev), smooth(cur)
    tmpl = cv2.remap(prev_s, GU.astype(np.float32), GV.astype(np.float32), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE).ravel().astype(np.float64)
    if mask is None:
        w = np.ones(len(pts))
    else:
        m = np.asarray(mask, np.float32)
        w = cv2.remap(smooth(m), GU.astype(np.float32), GV.astype(np.float32), cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_CONSTANT, borderValue=0).ravel().astype(np.float64)
        if w.sum() < 8:
            w = np.ones(len(pts))
    tw = (tmpl - (tmpl * w).sum() / w.sum()) * np.sqrt(w)
    tn = np.sqrt(tw @ tw)
    tmpl_unit = tw / tn if tn > 1e-12 else tw
    rng = np.random.default_rng(seed)
    P = int(n_particles)
    x0 = np.zeros(4) if init is None else np.asarray(init, float).reshape(4)
    sd = np.array([sigma_px, sigma_px, sigma_deg, sigma_log_scale if estimate_scale else 0.0])
    parts = np.repeat(x0[None], P, axis=0)
    parts[1:] += rng.normal(size=(P - 1, 4)) * sd
    best_x, best_s = x0.copy(), -np.inf
    cur32 = np.ascontiguousarray(cur_s)
    weights = np.full(P, 1.0 / P)
    for it in range(int(iterations)):
        if it > 0:
            parts = parts + rng.normal(size=(P, 4)) * sd
        uv = _apply(parts, pts, c, np.float32)                   # (P, 2, n)
        samples = cv2.remap(cur32, np.ascontiguousarray(uv[:, 0]), np.ascontiguousarray(uv[:, 1]),
                            cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        score = _masked_ncc(samples, tmpl_unit, w)
        k = int(np.argmax(score))
        if score[k] > best_s:
            best_s, best_x = float(score[k]), parts[k].copy()
        weights = np.exp((score - score.max()) / float(temperature))
        weights /= weights.sum()
        if it < int(iterations) - 1:
            parts = parts[systematic_resample(weights, rng)]
            sd = sd * float(shrink)
    mean = weights @ parts
    spread = np.sqrt(np.maximum(weights @ (parts - mean) ** 2, 0.0))
    sim = Similarity2D(float(best_x[0]), float(best_x[1]), float(best_x[2]), float(best_x[3]), (float(c[0]), float(c[1])))
    return TemplateMatch(sim, best_s, mean, spread)


def fit_similarity_2d(src_px: np.ndarray, dst_px: np.ndarray, centre_px) -> Similarity2D:
    """Least-squares 2D similarity about ``centre_px`` moving points ``src_px`` (N, 2) onto ``dst_px`` (N, 2)."""
    c = np.asarray(centre_px, float)
    a = np.asarray(src_px, float) - c
    b = np.asarray(dst_px, float) - c
    za, zb = a[:, 0] + 1j * a[:, 1], b[:, 0] + 1j * b[:, 1]
    ma, mb = za.mean(), zb.mean()
    k = np.vdot(za - ma, zb - mb) / max(np.vdot(za - ma, za - ma).real, 1e-12)   # s e^{i theta}
    t = mb - k * ma
    return Similarity2D(float(t.real), float(t.imag), float(np.degrees(np.angle(k))), float(np.log(abs(k))),
                        (float(c[0]), float(c[1])))


def rigid_increment(T_world_from_model: np.ndarray, delta: np.ndarray, centre_world_mm: np.ndarray) -> np.ndarray:
    """``T_world_from_model`` moved by ``delta`` (6,) = (t_mm (3), rotvec_deg (3)) about a centre, world axes."""
    return tf.perturb_about(T_world_from_model, delta, centre_world_mm)


def pose_from_view_increments(T_world_from_model_prev: np.ndarray, pts_model_mm: np.ndarray, centre_model_mm,
                              cameras, similarities, *, weights=None, T_world_from_model_prior=None,
                              prior_weight: float = 0.05, normal_weight: float = 10.0) -> np.ndarray:
    """The pose (4, 4) T_world_from_model whose projections follow each view's 2D increment.

    Parameters
    ----------
    T_world_from_model_prev : (4, 4) the bone's pose at the preceding instant.
    pts_model_mm : (K, 3) points of the bone, model mm (e.g. its box corners and centre).
    centre_model_mm : (3,) the rotation centre, model mm.
    cameras : the views' :class:`core.geometry.camera.Camera` (full resolution).
    similarities : per view, the :class:`Similarity2D` from the preceding to the current image.
    weights : per view, a weight of its residuals (default 1).
    T_world_from_model_prior : (4, 4) the pose to fall back on where the views say nothing
        (default: the preceding pose).
    prior_weight : px of residual per mm / deg of departure from the prior.
    normal_weight : px per deg of departure from the prior of the rotation about the axis normal to
        the first two views' optical axes (which their similarities do not see).
    """
    T0 = np.asarray(T_world_from_model_prev, float)
    pts_w = tf.apply(T0, np.asarray(pts_model_mm, float))
    c_w = tf.apply(T0, np.asarray(centre_model_mm, float)[None])[0]
    targets = [sim.apply(cam.project(pts_w)) for cam, sim in zip(cameras, similarities)]
    wts = [1.0] * len(cameras) if weights is None else [float(x) for x in weights]
    if T_world_from_model_prior is None:
        d_prior = np.zeros(6)
    else:
        D = np.asarray(T_world_from_model_prior, float) @ tf.invert(T0)   # world motion prev -> prior
        rv = tf.params_from_pose(D)[3:]
        R = D[:3, :3]
        d_prior = np.concatenate([D[:3, 3] + R @ c_w - c_w, rv])

    # the rotation about the axis normal to two optical axes changes neither view's similarity (to first
    # order): it is held to the prior firmly (``normal_weight``), not left to perspective's faint traces
    n_axis = None
    if len(cameras) >= 2:
        n_axis = np.cross(cameras[0].optical_axis_world, cameras[1].optical_axis_world)
        n_axis = n_axis / np.linalg.norm(n_axis) if np.linalg.norm(n_axis) > 1e-6 else None

    def resid(d):
        T = rigid_increment(T0, d, c_w)
        p = tf.apply(T @ tf.invert(T0), pts_w)
        parts = [w * (cam.project(p) - tgt).ravel() for cam, tgt, w in zip(cameras, targets, wts)]
        parts.append(prior_weight * (d - d_prior))
        if n_axis is not None:
            parts.append([normal_weight * float((d[3:] - d_prior[3:]) @ n_axis)])
        return np.concatenate(parts)

    sol = least_squares(resid, d_prior.copy(), method="lm", x_scale=1.0)
    return tf.orthonormalize(rigid_increment(T0, sol.x, c_w))
