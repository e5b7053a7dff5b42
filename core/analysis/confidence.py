"""How much to trust a registered pose: one :class:`InstantConfidence` per instant and bone.

A registration ends at the best similarity it found; how sharply that score
falls off around the pose says how well the images fix each degree of
freedom, and a second pose elsewhere with (almost) the same score says the
images cannot tell the two apart. Per instant and bone:

* **score**: the final similarity (as the tracking run reports it).
* **Uncertainty along each view's ray and about each rotation axis**: the
  similarity sampled at ``-2, -1, 0, +1, +2`` steps (the other DOF fixed, at
  the level and DRR method of the run's last stage) along the viewing ray of
  each view through the bone's centre (translation), and about the camera
  axes x, y, z of the instant's first view and the bone's long axis (first
  principal axis of its attenuation) through the centre (rotation), at the
  level of the run's last stage, splatted. A
  parabola ``S(o) ~ S_peak - k (o - o_peak)^2 / 2`` fitted to the five
  samples gives the curvature ``k``; the uncertainty is the half-width where
  the score has dropped by the margin ``delta`` (:attr:`ConfidenceConfig.margin`,
  default 0.005 GC), plus the distance to the fitted peak:

      sigma = |o_peak| + sqrt(2 delta / k)

  (``inf`` where the profile has no maximum: ``k <= 0``). The noise model: two
  poses whose scores differ by less than ``delta`` are equally good, so the
  images fix the pose only to within the interval where the score stays within
  ``delta`` of its peak. ``sigma_ray_mm`` is the largest over the views.
* **Ambiguity**: the similarity sampled every ``scan_step_mm`` within
  +/- ``scan_mm`` along each view's ray (coarse level ``scan_scale``); its
  best local maximum at least ``min_separation_mm`` from the pose (per view,
  if its raw score is within ``candidate_margin`` of the pose's) is registered
  from there with the instant's own stages (as tracking would have) and scored
  as the pose itself was. (A few Gauss-Newton steps were not enough: on the
  wrist's ulna they left the other optimum 0.014 GC below the pose, a full
  registration from it 0.065 above.) An alternative pose whose score is within ``margin`` of
  the pose's (or above it) and whose centre stays ``min_separation_mm`` away
  makes the instant **ambiguous**; ``alt_offset_mm`` is that pose's distance,
  ``alt_gap`` = score - its score (< 0: the alternative is better).
* **Restart agreement** (``restarts`` > 0; off by default: each restart is a
  full per-instant registration): the RMS distance of the bone's points
  (mesh-free: its attenuation-weighted voxel centres) and the RMS rotation
  angle of the poses registered from ``restarts`` starts perturbed by
  ``restart_mm`` / ``restart_deg`` (seeded) from the pose.

:func:`flag_reasons` turns the figures into reasons to review an instant
(:mod:`core.analysis.review` feeds them into the suspect list); columns of
``timeline.csv``: :data:`COLUMNS`.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Iterator, Sequence

import numpy as np

from core.errors import InputError
from core.geometry import transforms as tf
from core.registration.settings import LevelConfig
from core.registration.stages import principal_axes_model

__all__ = ["ConfidenceConfig", "InstantConfidence", "COLUMNS", "instant_confidence", "run_confidence",
           "flag_reasons", "profile_sigma", "confidence_arrays"]

#: Per-bone columns appended to ``timeline.csv`` (each as ``<name>_<bone>``), in this order.
COLUMNS = ("views", "sigma_ray_mm", "sigma_rx_deg", "sigma_ry_deg", "sigma_rz_deg", "sigma_long_deg",
           "alt_offset_mm", "alt_gap", "ambiguous", "restart_mm", "restart_deg", "flagged")


@dataclass(frozen=True)
class ConfidenceConfig:
    """Settings of :func:`instant_confidence` (the tracking config's ``confidence_*`` keys fill some).

    Attributes
    ----------
    margin : score drop (similarity units, GC) that defines the half-widths and ambiguity.
    ray_step_mm, rot_step_deg : sampling steps of the curvature profiles (offsets -2..2 steps).
    scale : level of the profiles (None: the run's last stage's).
    drr_method : DRR method of the profiles ('splat': 4-5x faster than ray marching at full
        resolution; None: the run's last stage's).
    scan_mm, scan_step_mm, scan_scale : the ambiguity scan along each view's ray (0 = off).
    min_separation_mm : an alternative optimum must lie at least this far from the pose.
    candidate_margin : a scan's local maximum is refined only when its raw score (other DOF
        fixed) is at most this far below the raw score at the pose (GC); the best one per view.
    restarts, restart_mm, restart_deg, seed : restart agreement (0 restarts = off).
    """

    margin: float = 0.005
    ray_step_mm: float = 1.0
    rot_step_deg: float = 1.0
    scale: float | None = None
    drr_method: str | None = "splat"
    scan_mm: float = 20.0
    scan_step_mm: float = 2.0
    scan_scale: float = 0.5
    min_separation_mm: float = 6.0
    candidate_margin: float = 0.1
    restarts: int = 0
    restart_mm: float = 2.0
    restart_deg: float = 2.0
    seed: int = 0

    @classmethod
    def from_tracking(cls, tracking) -> "ConfidenceConfig":
        """The config of a tracking run's ``confidence_*`` settings (a
        :class:`core.registration.settings.TrackingConfig`)."""
        return cls(margin=float(tracking.confidence_margin), scan_mm=float(tracking.confidence_scan_mm),
                   restarts=int(tracking.confidence_restarts), seed=int(tracking.seed))


@dataclass
class InstantConfidence:
    """Confidence figures of one bone at one instant (module docstring; NaN = not computed).

    Attributes
    ----------
    score : final similarity at the pose (the run's last stage's level and DRR method, the bone's
        projected box: as the tracking run reports it).
    sigma_ray_mm : uncertainty along the worst-fixed viewing ray, mm (max over the views).
    sigma_rot_deg : (3,) uncertainty about the first view's camera axes x, y, z, deg.
    sigma_long_deg : uncertainty about the bone's long axis, deg.
    sigma_ray_by_view_mm : view -> uncertainty along that view's ray, mm.
    alt_offset_mm : distance of the best alternative optimum (NaN: none found).
    alt_gap : score - the alternative's score (< 0: the alternative scores higher).
    alt_view : the view along whose ray the alternative lies ('' if none).
    alt_pose : (4, 4) T_world_from_model of the alternative (None if none).
    ambiguous : an alternative within ``margin`` of the score.
    restart_mm, restart_deg : RMS spread of restarts (NaN when off).
    seconds : wall time spent on these figures, s.
    """

    score: float = math.nan
    sigma_ray_mm: float = math.nan
    sigma_rot_deg: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    sigma_long_deg: float = math.nan
    sigma_ray_by_view_mm: dict = field(default_factory=dict)
    alt_offset_mm: float = math.nan
    alt_gap: float = math.nan
    alt_view: str = ""
    alt_pose: np.ndarray | None = None
    ambiguous: bool = False
    restart_mm: float = math.nan
    restart_deg: float = math.nan
    seconds: float = 0.0

    def values(self, *, flagged: bool | None = None) -> dict:
        """Column name (:data:`COLUMNS`) -> value of this instant (``flagged`` given by the caller)."""
        rx, ry, rz = (float(x) for x in self.sigma_rot_deg)
        return {"views": float(len(self.sigma_ray_by_view_mm)) if self.sigma_ray_by_view_mm else math.nan,
                "sigma_ray_mm": self.sigma_ray_mm, "sigma_rx_deg": rx, "sigma_ry_deg": ry, "sigma_rz_deg": rz,
                "sigma_long_deg": self.sigma_long_deg, "alt_offset_mm": self.alt_offset_mm,
                "alt_gap": self.alt_gap, "ambiguous": float(self.ambiguous), "restart_mm": self.restart_mm,
                "restart_deg": self.restart_deg,
                "flagged": math.nan if flagged is None else float(bool(flagged))}


def profile_sigma(offsets: np.ndarray, scores: np.ndarray, margin: float) -> float:
    """Uncertainty (unit of ``offsets``) from a sampled similarity profile: ``|o_peak| + sqrt(2 margin / k)``.

    ``offsets`` (n,) and ``scores`` (n,) (n >= 3, offset 0 = the pose);
    a least-squares parabola gives the curvature ``k = -S''`` and the peak
    ``o_peak``; ``inf`` where ``k <= 0`` (no maximum) or a score is not finite.
    """
    o = np.asarray(offsets, float)
    s = np.asarray(scores, float)
    if len(o) < 3 or not np.all(np.isfinite(s)):
        return math.inf
    a, b, _ = np.polyfit(o, s, 2)
    k = -2.0 * a
    if k <= 1e-12:
        return math.inf
    peak = -b / (2.0 * a)
    return float(abs(peak) + math.sqrt(2.0 * float(margin) / k))


def _ray_axes(tracker, bone: str, index: int, inc) -> dict[str, np.ndarray]:
    """View -> (3,) unit direction, in the increment's axes, of that view's ray through the bone's centre."""
    out = {}
    for view in tracker.views_at(index):
        src = tracker.trial.camera(view).source_world_mm
        d_world = np.asarray(inc.centre_world_mm, float) - src
        out[view] = inc.R_world_from_axes.T @ (d_world / np.linalg.norm(d_world))
    return out


def _last_level(tracker, index: int) -> LevelConfig:
    return tracker.config.stages_for(len(tracker.views_at(index)))[-1]


def _spread(tracker, bone: str, T_ref: np.ndarray, poses: Sequence[np.ndarray]) -> tuple[float, float]:
    """RMS distance (mm, over the bone's attenuation-weighted voxel centres) and RMS angle (deg) of poses from T_ref."""
    lev = tracker.drr_bones[bone].splat_levels[min(2, len(tracker.drr_bones[bone].splat_levels) - 1)]
    pts = lev.pts_model_mm.astype(np.float64)
    d2, a2 = [], []
    for T in poses:
        D = tf.apply(T, pts) - tf.apply(T_ref, pts)
        d2.append(float(np.mean(np.sum(D * D, axis=1))))
        a2.append(tf.rotation_angle_deg(T[:3, :3] @ T_ref[:3, :3].T) ** 2)
    return float(np.sqrt(np.mean(d2))), float(np.sqrt(np.mean(a2)))


def instant_confidence(tracker, bone: str, index: int, T_world_from_model: np.ndarray,
                       config: ConfidenceConfig | None = None) -> InstantConfidence:
    """Confidence figures (:class:`InstantConfidence`) of ``bone`` registered at ``T_world_from_model`` (4, 4).

    Parameters
    ----------
    tracker : the :class:`core.registration.tracking.Tracker` that registered it (images, DRRs, schedule).
    bone, index : the bone and timeline instant.
    T_world_from_model : (4, 4) the registered pose.
    config : :class:`ConfidenceConfig`.
    """
    cfg = config or ConfidenceConfig()
    T = np.asarray(T_world_from_model, float)
    if not tf.is_rigid(T, tol=1e-4):
        raise InputError(f"confidence: the pose of {bone} at instant {index} is not a rigid transform")
    t0 = time.perf_counter()
    last = _last_level(tracker, index)
    scale = last.scale if cfg.scale is None else float(cfg.scale)
    method = last.drr_method if cfg.drr_method is None else cfg.drr_method
    cost, inc = tracker.costs.cost(bone, T, index, scale, method, roi_pad_px=int(8 + 4 * cfg.ray_step_mm),
                                   max_block_px=last.max_block_px)
    out = InstantConfidence()
    s0 = -cost(np.zeros(6))              # the profiles' ROI is padded for their offsets: their own zero
    out.score = float(tracker.similarity(bone, T, index, scale=last.scale, method=last.drr_method))   # as the run does
    steps = np.arange(-2, 3, dtype=float)
    rays = _ray_axes(tracker, bone, index, inc)

    def profile(direction6: np.ndarray, step: float) -> float:
        sc = np.array([s0 if o == 0 else -cost(o * step * direction6) for o in steps])
        return profile_sigma(steps * step, sc, cfg.margin)

    for view, d in rays.items():
        out.sigma_ray_by_view_mm[view] = profile(np.r_[d, 0.0, 0.0, 0.0], cfg.ray_step_mm)
    out.sigma_ray_mm = max(out.sigma_ray_by_view_mm.values())
    out.sigma_rot_deg = np.array([profile(np.eye(6)[3 + a], cfg.rot_step_deg) for a in range(3)])
    axes_model, _ = principal_axes_model(tracker.drr_bones[bone])
    long_axes = inc.R_world_from_axes.T @ (T[:3, :3] @ axes_model[:, 0])
    out.sigma_long_deg = profile(np.r_[0.0, 0.0, 0.0, long_axes], cfg.rot_step_deg)
    if cfg.scan_mm > 0:
        _ambiguity(tracker, bone, index, T, inc, rays, out.score, scale, method, last, cfg, out)
    if cfg.restarts > 0:
        rng = np.random.default_rng(cfg.seed + 7919 * index)
        got = []
        for _ in range(int(cfg.restarts)):
            u, w = rng.normal(size=3), rng.normal(size=3)
            delta = np.r_[cfg.restart_mm * u / np.linalg.norm(u), cfg.restart_deg * w / np.linalg.norm(w)]
            got.append(tracker.register_bone(bone, index, inc.pose(delta), wide=False)[0])
        out.restart_mm, out.restart_deg = _spread(tracker, bone, T, got)
    out.seconds = time.perf_counter() - t0
    return out


def _ambiguity(tracker, bone, index, T, inc, rays, s0, scale, method, last, cfg, out) -> None:
    """Fill ``out.alt_*`` / ``out.ambiguous``: the ray scans of the module docstring."""
    scan = np.arange(-cfg.scan_mm, cfg.scan_mm + 0.5 * cfg.scan_step_mm, cfg.scan_step_mm)
    pad = int(np.ceil(cfg.scan_mm * tracker.trial.camera(inc.view).focal_length_px[0]
                      / max(np.linalg.norm(inc.centre_world_mm - inc.camera.source_world_mm), 1.0))) + 8
    cost_c, inc_c = tracker.costs.cost(bone, T, index, cfg.scan_scale, "splat", roi_pad_px=pad, max_block_px=1.0)
    c_model = tracker.drr_bones[bone].centre_model_mm
    c_world = tf.apply(T, c_model)
    best = None                                   # (gap, distance, view, pose)
    raw0 = -cost_c(np.zeros(6))
    for view, d in rays.items():
        prof = np.array([raw0 if o == 0 else -cost_c(np.r_[o * d, 0.0, 0.0, 0.0]) for o in scan])
        far = np.abs(scan) >= cfg.min_separation_mm
        peaks = [k for k in range(len(scan)) if far[k] and prof[k] >= raw0 - cfg.candidate_margin
                 and all(prof[k] >= prof[j] for j in (k - 1, k + 1) if 0 <= j < len(scan))]
        peaks = sorted(peaks, key=lambda k: -prof[k])[:1]
        for k in peaks:
            # the instant's own schedule from there (as tracking would have registered it)
            T_k, s_k = tracker.register_bone(bone, index, inc_c.pose(np.r_[scan[k] * d, 0.0, 0.0, 0.0]), wide=False)
            dist = float(np.linalg.norm(tf.apply(T_k, c_model) - c_world))
            if dist < cfg.min_separation_mm:
                continue
            gap = float(s0 - s_k)
            if best is None or gap < best[0]:
                best = (gap, dist, view, T_k)
    if best is not None:
        out.alt_gap, out.alt_offset_mm, out.alt_view, out.alt_pose = best
        out.ambiguous = bool(best[0] <= cfg.margin)


def flag_reasons(values, *, max_sigma_ray_mm: float, max_sigma_rot_deg: float,
                 max_sigma_depth_single_mm: float = math.inf) -> list[str]:
    """Short reasons to review an instant from its confidence figures (empty: confident).

    Parameters
    ----------
    values : an :class:`InstantConfidence`, or a mapping column name (:data:`COLUMNS`) -> value
        (a ``timeline.csv`` row's); NaN figures (not computed) never flag.
    max_sigma_ray_mm : the largest acceptable uncertainty along a viewing ray where several views
        see the bone.
    max_sigma_rot_deg : the largest acceptable uncertainty about any rotation axis.
    max_sigma_depth_single_mm : the same along the ray where one view sees the bone: its depth is
        always fixed far worse (single-plane phantom: +/- 4-6 mm at every instant, tracked within
        1-2 mm), so a larger bound (:class:`core.analysis.review.ReviewConfig`).
    """
    v = values.values() if isinstance(values, InstantConfidence) else values
    alt_view = values.alt_view if isinstance(values, InstantConfidence) and values.alt_view else "a view"
    get = lambda k: float(v.get(k, math.nan))   # noqa: E731
    out = []
    if get("ambiguous") == 1.0:
        gap = get("alt_gap")
        how = f"within {gap:.3f} of it" if gap >= 0 else f"{-gap:.3f} higher"
        out.append(f"ambiguous: a pose {get('alt_offset_mm'):.0f} mm away along {alt_view}'s ray scores {how}")
    ray = get("sigma_ray_mm")
    single = get("views") == 1.0
    limit = max_sigma_depth_single_mm if single else max_sigma_ray_mm
    if not math.isnan(ray) and ray > limit:
        out.append(f"depth uncertain (+/-{ray:.1f} mm along {'the' if single else 'a'} ray)")
    names = ("sigma_rx_deg", "sigma_ry_deg", "sigma_rz_deg", "sigma_long_deg")
    rot = np.array([get(k) for k in names])
    if np.any(~np.isnan(rot)) and float(np.nanmax(rot)) > max_sigma_rot_deg:
        k = int(np.nanargmax(rot))
        axis = ("camera x", "camera y", "camera z", "the long axis")[k]
        out.append(f"rotation uncertain (+/-{rot[k]:.1f} deg about {axis})")
    return out


def run_confidence(tracker, poses: dict, instants: Sequence[int], config: ConfidenceConfig | None = None,
                   *, cancel=None) -> Iterator[tuple[int, dict]]:
    """Confidence of every bone of ``poses`` (bone -> (N, 4, 4), NaN = none) at ``instants``, a generator.

    Yields ``(index, {bone: InstantConfidence})`` per instant (bones without a
    pose there are left out); stops when ``cancel`` (a :class:`core.cancel.CancelToken`) is set.
    """
    for i in instants:
        if cancel is not None and cancel.is_set():
            return
        got = {}
        for b, P in poses.items():
            if b in tracker.bones and np.all(np.isfinite(P[i])):
                got[b] = instant_confidence(tracker, b, int(i), P[i], config)
        yield int(i), got


def confidence_arrays(per_instant: dict, bones: Sequence[str], n_instants: int, *,
                      flags: dict | None = None) -> dict[str, dict[str, np.ndarray]]:
    """bone -> column (:data:`COLUMNS`) -> (N,) float64 (NaN = not computed), from ``{index: {bone: conf}}``.

    ``flags``: optional ``{(index, bone): bool}`` for the ``flagged`` column.
    """
    out = {b: {c: np.full(n_instants, np.nan) for c in COLUMNS} for b in bones}
    for i, by_bone in per_instant.items():
        for b, conf in by_bone.items():
            if b not in out:
                continue
            f = None if flags is None else flags.get((int(i), b))
            for c, v in conf.values(flagged=f).items():
                out[b][c][int(i)] = v
    return out

