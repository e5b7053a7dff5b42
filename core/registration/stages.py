"""The stages of one bone's registration at one instant, keyed by ``LevelConfig.optimizer``.

Every stage has one signature, ``stage(context, job, T_world_from_model) ->
T_world_from_model``: it searches the pose increment
(:mod:`core.registration.increment`) of ``job.bone`` at ``job.index`` on the
level ``job.level`` from the given pose and returns the pose it settles on.
:data:`STAGES` maps each optimiser name of
:data:`core.registration.settings.LEVEL_OPTIMIZERS` to its stage (tested).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from core.registration.costs import CostFactory
from core.registration.increment import PoseIncrement
from core.registration.optimize import least_squares_fd, minimize
from core.registration.settings import LevelConfig, TrackingConfig

__all__ = ["StageJob", "StageContext", "StageFn", "STAGES", "profile_peak", "principal_axes_model",
           "long_axis_increment"]


@dataclass(frozen=True)
class StageJob:
    """One stage of one bone at one instant.

    Attributes
    ----------
    bone : bone name.
    index : timeline instant.
    level : the stage's :class:`LevelConfig`.
    seed : random seed of the stochastic optimisers.
    lower, upper : (6,) search box of the increment (mm, mm, mm, deg, deg, deg).
    roi_pad_px : growth (full-resolution px) of the roi for the search range.
    """

    bone: str
    index: int
    level: LevelConfig
    seed: int
    lower: np.ndarray
    upper: np.ndarray
    roi_pad_px: int


class StageCancelled(Exception):
    """Raised inside a stage's cost when :attr:`StageContext.cancel` is set (caught by :data:`STAGES`' wrapper)."""


class StageContext:
    """What the stages share: the cost factory and the tracking config.

    ``cancel``: optional :class:`core.cancel.CancelToken` (set by the tracker for a run); every cost or
    residual evaluation checks it, so a cancelled stage stops within one evaluation (milliseconds) and
    returns its start pose; the tracker then stops before the next stage.
    """

    def __init__(self, costs: CostFactory, config: TrackingConfig):
        self.costs = costs
        self.config = config
        self.cancel = None

    def check_cancel(self) -> None:
        """Raise :class:`StageCancelled` when the run was cancelled."""
        if self.cancel is not None and self.cancel.is_set():
            raise StageCancelled

    def job(self, bone: str, index: int, level: LevelConfig, k: int = 0, *,
            roi_pad_px: int | None = None) -> StageJob:
        """The job of stage number ``k`` of a schedule (its seed); roi pad from the level's search box by default."""
        lower, upper = self.config.box(level.box_frac)
        if level.depth_frac != 1.0 and len(self.costs.images.views_at(index)) == 1:
            lower, upper = lower.copy(), upper.copy()
            lower[2] *= level.depth_frac
            upper[2] *= level.depth_frac
        pad = int(np.ceil(self.search_pad_px(level.box_frac))) if roi_pad_px is None else int(roi_pad_px)
        return StageJob(bone, index, level, self.config.seed + 7919 * index + k, lower, upper, pad)

    def search_pad_px(self, box_frac: float) -> float:
        """Rough roi growth (full-resolution px) for the in-plane search range of ``box_frac``."""
        cam = self.costs.images.trial.cameras[0].camera
        f = 0.5 * sum(cam.focal_length_px)
        d = np.linalg.norm(cam.source_world_mm) or 1000.0
        return self.config.search_translation_mm * box_frac * f / d * 1.5

    def ray_pixel_mm(self, inc: PoseIncrement, level: LevelConfig) -> float:
        """One pixel (mm) of the level's image of the increment's camera, at the bone's centre."""
        return self.costs.images.pixel_mm(inc.view, inc.centre_world_mm, level.scale)

    def cost(self, job: StageJob, T_world_from_model: np.ndarray):
        """(cost, increment) of the job's level from a pose (:meth:`CostFactory.cost`)."""
        lv = job.level
        cost, inc = self.costs.cost(job.bone, T_world_from_model, job.index, lv.scale, lv.drr_method,
                                    roi_pad_px=job.roi_pad_px, max_block_px=lv.max_block_px)
        if self.cancel is None:
            return cost, inc

        def checked(*a, **kw):
            self.check_cancel()
            return cost(*a, **kw)
        return checked, inc


#: A stage: (context, job, T_world_from_model (4, 4)) -> T_world_from_model (4, 4).
StageFn = Callable[[StageContext, StageJob, np.ndarray], np.ndarray]


def profile_peak(offsets: np.ndarray, scores: np.ndarray, step: float) -> float:
    """Peak of a sampled similarity profile, in the unit of ``offsets`` (mm or deg).

    The best sample, moved to the vertex of a quadratic through it and up to
    two neighbours each side, at most one ``step`` (same unit) away.
    """
    k = int(np.argmax(scores))
    lo, hi = max(k - 2, 0), min(k + 3, len(offsets))
    best = float(offsets[k])
    if hi - lo >= 3:
        a, b, _ = np.polyfit(offsets[lo:hi] - best, scores[lo:hi], 2)
        if a < 0:
            best += float(np.clip(-b / (2 * a), -step, step))
    return best


def principal_axes_model(bone) -> tuple[np.ndarray, np.ndarray]:
    """Principal axes of a bone's attenuation (PCA of its voxels, weighted by attenuation).

    Parameters
    ----------
    bone : :class:`core.render.drr.DrrBone`.

    Returns
    -------
    axes_model : (3, 3) float64, columns = unit axes in the model frame, by
        decreasing spread (column 0 = the long axis of a long bone).
    sd_mm : (3,) the attenuation-weighted standard deviation along each axis, mm.
    """
    lev = bone.splat_levels[0]
    w = lev.weight_mm2.astype(np.float64)
    x = lev.pts_model_mm.astype(np.float64) - np.asarray(bone.centre_model_mm, float)
    cov = (x * w[:, None]).T @ x / max(float(w.sum()), 1e-300)
    ev, vec = np.linalg.eigh(cov)
    order = np.argsort(ev)[::-1]
    return vec[:, order], np.sqrt(np.maximum(ev[order], 0.0))


def long_axis_increment(ctx: "StageContext", inc: PoseIncrement, bone: str) -> np.ndarray:
    """(3,) unit rotation axis, in the increment's (camera) axes, of the bone's long (first principal) axis.

    ``inc`` is the increment at the bone's current pose; a rotation ``o`` deg
    about the long axis through the centre is the increment ``[0, 0, 0, o * axis]``.
    """
    axes_model, _ = principal_axes_model(ctx.costs.drr_bones[bone])
    R_world_from_model = inc.T_world_from_model_init[:3, :3]
    return inc.R_world_from_axes.T @ (R_world_from_model @ axes_model[:, 0])


def _ray_offsets_mm(level: LevelConfig) -> tuple[np.ndarray, float]:
    """(offsets_mm every ``scan_step_mm`` within +/- ``scan_mm``, step_mm) of a 'scan' / 'ray' stage."""
    step_mm = max(float(level.scan_step_mm), 1e-3)
    return np.arange(-float(level.scan_mm), float(level.scan_mm) + 0.5 * step_mm, step_mm), step_mm


def optimiser_stage(ctx: StageContext, job: StageJob, T_world_from_model: np.ndarray) -> np.ndarray:
    """A derivative-free search of the increment ('cmaes', 'ga', 'powell', 'nelder-mead', 'bobyqa').

    :func:`core.registration.optimize.minimize` in the job's box, ``level.starts``
    times with different seeds; the best result is kept only if it scores at
    least as well as the start.
    """
    lv = job.level
    cost, inc = ctx.cost(job, T_world_from_model)
    best = None
    for s in range(lv.starts):           # independent seeds from the same pose: the best is kept
        res = minimize(cost, np.zeros(6), job.lower, job.upper, method=lv.optimizer, seed=job.seed + 104729 * s,
                       max_evals=lv.max_evals)
        if best is None or res.fun < best.fun:
            best = res
    return inc.pose(best.x) if best.fun <= cost(np.zeros(6)) else T_world_from_model


def lm_stage(ctx: StageContext, job: StageJob, T_world_from_model: np.ndarray) -> np.ndarray:
    """An 'lm' stage: trust-region Gauss-Newton on the GC residual; the best pose seen (never worse than the start)."""
    lv = job.level
    resid0, inc, steps = ctx.costs.residual(job.bone, T_world_from_model, job.index, lv.scale, lv.drr_method,
                                            roi_pad_px=job.roi_pad_px, max_block_px=lv.max_block_px)

    def resid(delta):
        ctx.check_cancel()
        return resid0(delta)
    res = least_squares_fd(resid, np.zeros(6), job.lower, job.upper, steps, max_evals=lv.max_evals)
    return inc.pose(res.x) if np.any(res.x != 0.0) else T_world_from_model


def scan_stage(ctx: StageContext, job: StageJob, T_world_from_model: np.ndarray) -> np.ndarray:
    """A 'scan' stage: candidates along the viewing ray, each refined by 'lm'; the best similarity wins.

    Moving a bone along the ray through its centre leaves its projection
    almost unchanged, so one view's similarity is flat and bumpy there: a
    local optimiser stays in the nearest bump, a scan finds the best one.
    """
    lv = job.level
    inc = ctx.costs.increment(job.bone, T_world_from_model, job.index)
    offsets_mm, _ = _ray_offsets_mm(lv)
    T_best, best_score = T_world_from_model, -np.inf
    for offset_mm in offsets_mm:
        T_candidate = lm_stage(ctx, job, inc.pose(inc.along_ray(offset_mm)))
        score = ctx.costs.similarity(job.bone, T_candidate, job.index, scale=lv.scale, method=lv.drr_method)
        if score > best_score:
            T_best, best_score = T_candidate, score
    return T_best


def ray_starts_stage(ctx: StageContext, job: StageJob, T_world_from_model: np.ndarray) -> np.ndarray:
    """A 'ray_starts' stage: CMA-ES (``max_evals``, ``box_frac``) from starts along the viewing ray; the best wins.

    Starts every ``scan_step_mm`` within +/- ``scan_mm`` along the first
    view's ray through the bone's centre. One view's similarity has separate
    basins along that ray, each with the out-of-plane rotations that fit it
    (real knees, 384 px: a tibia 6 mm from its true depth at a basin 0.01 GC
    below the one 1.6 mm from it); a local search, or a 'scan' refined by
    Gauss-Newton, stays in the basin it starts in. The start itself is kept
    if nothing scores higher.
    """
    lv = job.level
    inc0 = ctx.costs.increment(job.bone, T_world_from_model, job.index)
    offsets_mm, _ = _ray_offsets_mm(lv)

    def score(T):
        return ctx.costs.similarity(job.bone, T, job.index, scale=lv.scale, method=lv.drr_method)
    T_best, best = T_world_from_model, score(T_world_from_model)
    for offset_mm in offsets_mm:
        T_start = inc0.pose(inc0.along_ray(float(offset_mm)))
        cost, inc = ctx.cost(job, T_start)
        res = minimize(cost, np.zeros(6), job.lower, job.upper, method="cmaes", seed=job.seed,
                       max_evals=lv.max_evals)
        T_cand = inc.pose(res.x)
        s = score(T_cand)
        if s > best:
            T_best, best = T_cand, s
    return T_best


def ray_stage(ctx: StageContext, job: StageJob, T_world_from_model: np.ndarray) -> np.ndarray:
    """A 'ray' stage: similarity sampled along the viewing ray, the bone moved to the parabola's vertex.

    Samples every ``scan_step_mm`` within +/- ``scan_mm`` along the ray from
    the first view's source through the bone's centre (other DOF fixed); a
    quadratic fitted to the best sample and its neighbours gives the vertex,
    kept within one step of the best sample (:func:`profile_peak`). At full
    resolution this profile is smooth and peaks near the true depth (within
    ~1 mm on the phantom), where coarse levels are biased (sub-pixel edge
    shifts from the radiograph's blur and display curve read as
    magnification) and a local 6-DOF search barely moves along the ray.
    Skipped (the pose returned unchanged) where a pixel of the level spans
    more than ``max_pixel_mm`` at the bone's centre.
    """
    lv = job.level
    if ctx.ray_pixel_mm(ctx.costs.increment(job.bone, T_world_from_model, job.index), lv) > lv.max_pixel_mm:
        return T_world_from_model
    offsets_mm, step_mm = _ray_offsets_mm(lv)
    cost, inc = ctx.cost(job, T_world_from_model)
    scores = np.array([-cost(inc.along_ray(o)) for o in offsets_mm])
    return inc.pose(inc.along_ray(profile_peak(offsets_mm, scores, step_mm)))


def tilt_stage(ctx: StageContext, job: StageJob, T_world_from_model: np.ndarray) -> np.ndarray:
    """A 'tilt' stage: similarity profiles of the rotation about the camera's y, then x axis.

    Rotations about the image axes (through the bone's centre) turn the
    bone out of the image plane: its silhouette changes little, and a
    local search stops short of the similarity's peak. Each profile (every
    ``scan_step_deg`` within +/- ``scan_deg``) moves the bone to its peak
    (:func:`profile_peak`); the result is kept only if it scores at least as
    well as the start.
    """
    lv = job.level
    cost, inc = ctx.cost(job, T_world_from_model)
    step_deg = max(float(lv.scan_step_deg), 1e-3)
    offsets_deg = np.arange(-float(lv.scan_deg), float(lv.scan_deg) + 0.5 * step_deg, step_deg)
    delta = np.zeros(6)
    for axis in (4, 3):
        e = np.zeros(6)
        e[axis] = 1.0
        scores = np.array([-cost(delta + o * e) for o in offsets_deg])
        delta[axis] += profile_peak(offsets_deg, scores, step_deg)
    return inc.pose(delta) if cost(delta) <= cost(np.zeros(6)) else T_world_from_model


def roll_stage(ctx: StageContext, job: StageJob, T_world_from_model: np.ndarray) -> np.ndarray:
    """A 'roll' stage: a profile of the rotation about the bone's long axis, its best peaks refined by 'lm'.

    A long bone (a radius, a femoral shaft) looks almost the same turned about
    its own axis: coarse levels are flat there and a local search stays where
    it starts (the wrist sample's radius: 3.4 deg RMS from starts within 3 deg).
    Rotations every ``scan_step_deg`` within +/- ``scan_deg`` about the first
    principal axis of the bone's attenuation (:func:`principal_axes_model`)
    through its centre are scored (other DOF fixed); the best sample and the
    best other local maximum at least 2 steps from it (at most 2 candidates in
    all) are each refined by Gauss-Newton ('lm', ``max_evals``, the job's
    box); the refinement that scores highest at this level wins, and is kept
    only if it scores at least as well as the start.
    """
    lv = job.level
    cost, inc = ctx.cost(job, T_world_from_model)
    axis = long_axis_increment(ctx, inc, job.bone)
    step_deg = max(float(lv.scan_step_deg), 1e-3)
    offsets_deg = np.arange(-float(lv.scan_deg), float(lv.scan_deg) + 0.5 * step_deg, step_deg)
    scores = np.array([-cost(np.r_[0.0, 0.0, 0.0, o * axis]) for o in offsets_deg])
    order = np.argsort(scores)[::-1]
    picks = [int(order[0])]
    for k in order[1:]:
        k = int(k)
        is_peak = all(scores[k] >= scores[j] for j in (k - 1, k + 1) if 0 <= j < len(scores))
        if is_peak and abs(k - picks[0]) >= 2:
            picks.append(k)
            break
    start_score = -cost(np.zeros(6))
    T_best, best = T_world_from_model, start_score
    for k in picks:
        T_k = inc.pose(np.r_[0.0, 0.0, 0.0, offsets_deg[k] * axis])
        T_k = lm_stage(ctx, job, T_k)
        s_k = ctx.costs.similarity(job.bone, T_k, job.index, scale=lv.scale, method=lv.drr_method)
        if s_k > best:
            T_best, best = T_k, s_k
    return T_best


def _cancellable(fn: StageFn) -> StageFn:
    """``fn``, returning its start pose when the context's cancel token is set during it."""
    def stage(ctx: StageContext, job: StageJob, T_world_from_model: np.ndarray) -> np.ndarray:
        try:
            return fn(ctx, job, T_world_from_model)
        except StageCancelled:
            return T_world_from_model
    stage.__name__, stage.__doc__, stage.__wrapped__ = fn.__name__, fn.__doc__, fn
    return stage


#: Stage function per ``LevelConfig.optimizer`` (keys equal :data:`core.registration.settings.LEVEL_OPTIMIZERS`).
STAGES: dict[str, StageFn] = {k: _cancellable(f) for k, f in {
    "cmaes": optimiser_stage,
    "ga": optimiser_stage,
    "powell": optimiser_stage,
    "nelder-mead": optimiser_stage,
    "bobyqa": optimiser_stage,
    "lm": lm_stage,
    "scan": scan_stage,
    "ray_starts": ray_starts_stage,
    "ray": ray_stage,
    "tilt": tilt_stage,
    "roll": roll_stage,
}.items()}
