"""Single-body 2D/3D tracking: DRR + gradient correlation + optimiser, per instant.

Each bone is registered on its own (the papers' SbMBT, step 1 of MbMBT): its
DRR is compared with the radiograph(s) of the instant inside the bone's
projected bounding box; with several synchronous views the similarity is the
mean over the views. The pose is searched as a 6-vector increment
``[t_mm(3), rotvec_deg(3)]`` applied about the bone's attenuation centroid in
the axes of the instant's first camera (:func:`core.geometry.transforms.perturb_about`),
so that rotations and translations do not couple and x, y are in-plane and z
is along the optical axis. Search is coarse-to-fine over image-pyramid levels
(global optimiser, CMA-ES by default or the papers' GA), then a local
refinement (Powell) at the finest level; with one view, full-resolution
profiles along the viewing ray alternate with Gauss-Newton refinements.

Long runs are generators (:meth:`Tracker.track`) yielding one
:class:`InstantResult` per instant; closing the generator stops cleanly.
"""
from __future__ import annotations

import os
import time
from pathlib import Path
from dataclasses import dataclass, field
from typing import Iterator, Sequence

import numpy as np

from core.geometry import transforms as tf
from core.render.drr import DrrBone, projected_bbox, render_drr
from core.errors import InputError
from core.registration.optimize import least_squares_fd, minimize
from core.registration.settings import LevelConfig, TrackingConfig
from core.registration.similarity import (FixedImage, gc_fixed_unit_vector, gc_unit_vectors, gradient_correlation, ncc,
                             prepare_fixed)

from core.registration.settings import REFERENCE_SIZE_PX  # noqa: E402  (re-exported)

__all__ = ["InstantResult", "Tracker", "predict_initial_pose", "profile_peak",
           "tracking_order", "gauss_newton_steps"]


@dataclass
class InstantResult:
    """Result of one timeline instant.

    Attributes
    ----------
    index : timeline instant.
    poses : bone -> (4, 4) T_world_from_model.
    scores : bone -> similarity (GC, mean over views; 1 = perfect).
    seconds : bone -> wall time spent (s).
    """

    index: int
    poses: dict[str, np.ndarray]
    scores: dict[str, float]
    seconds: dict[str, float] = field(default_factory=dict)


def predict_initial_pose(poses: np.ndarray, index: int, step: int, *, mode: str = "velocity",
                         hold_axis_world: np.ndarray | None = None, centre_model_mm=None) -> np.ndarray | None:
    """Initial guess at ``index`` from already tracked neighbours.

    Parameters
    ----------
    poses : (N, 4, 4) poses so far (NaN = none).
    index : instant to predict.
    step : +1 when tracking forward, -1 backward (neighbours at index - step, index - 2*step).
    mode : 'velocity' extrapolates the relative motion of the last two instants
        (constant velocity); 'previous' copies the last pose.
    hold_axis_world : optional (3,) unit direction (a single view's optical
        axis) along which the bone centre is *not* extrapolated: single-plane
        images fix it poorly, and extrapolating its noise makes it run away.
    centre_model_mm : (3,) the bone centre used with ``hold_axis_world``.
    """
    prev = index - step
    if not (0 <= prev < len(poses)) or not np.all(np.isfinite(poses[prev])):
        return None
    T1 = poses[prev]
    prev2 = prev - step
    if mode == "velocity" and 0 <= prev2 < len(poses) and np.all(np.isfinite(poses[prev2])):
        T0 = poses[prev2]
        D = T1 @ tf.invert(T0)  # world-frame increment from prev2 to prev
        T2 = tf.orthonormalize(D @ T1)
        if hold_axis_world is not None:
            a = np.asarray(hold_axis_world, float)
            c = np.zeros(3) if centre_model_mm is None else np.asarray(centre_model_mm, float)
            shift = (tf.apply(T2, c) - tf.apply(T1, c)) @ a
            T2[:3, 3] -= shift * a
        return T2
    return T1.copy()


def profile_peak(offsets_mm: np.ndarray, scores: np.ndarray, step_mm: float) -> float:
    """Peak (mm) of a sampled similarity profile: the best sample, moved to the vertex of a
    quadratic through it and up to two neighbours each side (at most one step away)."""
    k = int(np.argmax(scores))
    lo, hi = max(k - 2, 0), min(k + 3, len(offsets_mm))
    best = float(offsets_mm[k])
    if hi - lo >= 3:
        a, b, _ = np.polyfit(offsets_mm[lo:hi] - best, scores[lo:hi], 2)
        if a < 0:
            best += float(np.clip(-b / (2 * a), -step_mm, step_mm))
    return best


def gauss_newton_steps(camera, centre_world_mm: np.ndarray, box, *, single_view: bool) -> np.ndarray:
    """Finite-difference steps (mm, mm, mm, deg, deg, deg) worth ~half a pixel of ``camera``'s level.

    In-plane translations: half a pixel at the bone's depth; rotations: half a
    pixel at the edge of the bone's ``box``; out-of-plane translation: half a
    pixel of magnification at that edge with one view (else as in-plane).
    """
    z_mm = float(camera.to_cam(np.asarray(centre_world_mm, float)[None])[0, 2])
    half_extent_px = max(0.25 * ((box[2] - box[0]) + (box[3] - box[1])), 4.0)
    h_t = 0.5 * z_mm / float(np.mean(camera.focal_length_px))
    h_z = 0.5 * z_mm / half_extent_px if single_view else h_t
    h_r = float(np.degrees(0.5 / half_extent_px))
    return np.array([h_t, h_t, h_z, h_r, h_r, h_r])


def tracking_order(n_instants: int, keyframes: Sequence[int], instants: Sequence[int]) -> list[tuple[int, int]]:
    """Order in which to visit instants: forward from the first keyframe, then backward.

    Returns a list of (index, step) pairs, step = +1 forward / -1 backward.
    Instants that are keyframes are visited too (their keyframe is the guess).
    """
    inst = sorted(set(int(i) for i in instants))
    if not inst:
        return []
    kf = sorted(k for k in keyframes if inst[0] <= k <= inst[-1])
    if not kf:
        before = [k for k in keyframes if k < inst[0]]
        after = [k for k in keyframes if k > inst[-1]]
        if before:
            return [(i, +1) for i in inst]
        if after:
            return [(i, -1) for i in reversed(inst)]
        raise InputError("no keyframe (initial pose) in or next to the requested instants")
    start = kf[0]
    fwd = [(i, +1) for i in inst if i >= start]
    bwd = [(i, -1) for i in reversed(inst) if i < start]
    return fwd + bwd


class Tracker:
    """Single-body tracking of a trial's bones.

    Parameters
    ----------
    trial : a :class:`core.io.trial.Trial`.
    bones : names of the bones to track (default: all of the trial's).
    config : :class:`TrackingConfig`.
    """

    def __init__(self, trial, bones: Sequence[str] | None = None, config: TrackingConfig | None = None):
        self.trial = trial
        self.config = config or TrackingConfig()
        names = [b.name for b in trial.bones]
        self.bones = list(bones) if bones else names
        for b in self.bones:
            if b not in names:
                raise InputError(f"{trial.path}: no bone named {b!r} (trial has {', '.join(names)})")
        self.timeline = trial.timeline()
        self.drr_bones: dict[str, DrrBone] = {b: DrrBone.from_volume(trial.load_volume(b)) for b in self.bones}
        self._fixed_cache: dict[tuple[str, int, float], FixedImage] = {}
        self._score_fn = {"gc": gradient_correlation, "ncc": ncc}[self.config.similarity]
        uses_lm = any(lv.optimizer in ("lm", "scan") for lv in self.config.levels + self.config.keyframe_levels
                      + self.config.single_view_levels + self.config.multi_view_levels)
        if uses_lm and self.config.similarity != "gc":
            raise InputError("tracking: the 'lm' and 'scan' stages work on gradient correlation only (similarity = 'gc')")

    # --- images ---------------------------------------------------------------
    def views_at(self, index: int) -> list[str]:
        """Cameras that imaged timeline instant ``index``."""
        return self.timeline.cameras_at(index)

    def fixed_image(self, cam_name: str, index: int, scale: float) -> FixedImage:
        """Prepared radiograph of camera ``cam_name`` at instant ``index`` and pyramid ``scale``."""
        key = (cam_name, index, scale)
        fx = self._fixed_cache.get(key)
        if fx is None:
            frame = int(self.timeline.camera_frames[cam_name][index])
            if frame < 0:
                raise InputError(f"camera {cam_name} did not image instant {index}")
            img = self.trial.frames(cam_name)[frame]
            fx = prepare_fixed(img, polarity=self.config.polarity, level_factor=scale)
            if len(self._fixed_cache) > 48:
                self._fixed_cache.clear()
            self._fixed_cache[key] = fx
        return fx

    def level_scale(self, cam_name: str, scale: float) -> float:
        """Effective pyramid factor of a configured level for this camera's image size."""
        cam = self.trial.camera(cam_name)
        return float(min(1.0, scale * REFERENCE_SIZE_PX / max(cam.width_px, cam.height_px)))

    def _camera(self, cam_name: str, scale: float):
        cam = self.trial.camera(cam_name)
        return cam if scale == 1.0 else cam.scaled(scale)

    # --- cost -----------------------------------------------------------------
    def similarity(self, bone: str, T_world_from_model: np.ndarray, index: int, *, scale: float = 1.0,
                   method: str = "raymarch") -> float:
        """Similarity (mean over the instant's views) of one bone at a pose."""
        score, _ = self._make_cost(bone, T_world_from_model, index, scale, method, roi_pad_px=0)
        return -score(np.zeros(6))

    def _views(self, bone: str, T0: np.ndarray, index: int, scale: float, roi_pad_px: int):
        """(centre_world, R_axes, [(camera, fixed image, roi box)]) of the instant's views at a level.

        The roi is the bone's projected box at T0 grown by the margin and
        ``roi_pad_px`` (full-resolution px); views it misses are left out.
        """
        db = self.drr_bones[bone]
        views = self.views_at(index)
        if not views:
            raise InputError(f"instant {index}: no camera imaged it")
        centre_world = tf.apply(T0, db.centre_model_mm)
        R_axes = self.trial.camera(views[0]).R.T  # world <- camera axes
        per_view = []
        for v in views:
            s = self.level_scale(v, scale)
            cam = self._camera(v, s)
            box = projected_bbox(db, T0, cam, margin_px=int(round((self.config.roi_margin_px + roi_pad_px) * s)) + 2)
            if box is not None:
                per_view.append((cam, self.fixed_image(v, index, s), box))
        if not per_view:
            raise InputError(f"instant {index}: bone {bone} projects outside every image")
        return centre_world, R_axes, per_view

    def _make_cost(self, bone: str, T0: np.ndarray, index: int, scale: float, method: str, *, roi_pad_px: int,
                   max_block_px: float = 0.75):
        """Cost f(delta6) = -mean GC for one bone; ROI fixed from the pose T0."""
        db = self.drr_bones[bone]
        centre_world, R_axes, per_view = self._views(bone, T0, index, scale, roi_pad_px)
        score_fn = self._score_fn

        def cost(delta: np.ndarray) -> float:
            T = tf.perturb_about(T0, delta, centre_world, R_axes)
            s = 0.0
            for cam, fixed, box in per_view:
                drr = render_drr([db], [T], cam, method=method, roi=box, max_block_px=max_block_px)
                s += score_fn(fixed, drr, roi=box)
            return -s / len(per_view)

        def pose(delta: np.ndarray) -> np.ndarray:
            return tf.perturb_about(T0, delta, centre_world, R_axes)

        return cost, pose

    def _make_residual(self, bone: str, T0: np.ndarray, index: int, scale: float, method: str, *,
                       roi_pad_px: int, max_block_px: float = 0.75):
        """Residual r(delta6) with ``||r||^2 = 4 V (1 - mean GC)`` over the V views; ROI fixed from T0.

        Returns (residual, pose, steps): ``steps`` (6,) are finite-difference
        steps worth about half a pixel of this level (mm, mm, mm, deg, deg, deg).
        """
        db = self.drr_bones[bone]
        centre_world, R_axes, views = self._views(bone, T0, index, scale, roi_pad_px)
        per_view = [(cam, fixed, box, gc_fixed_unit_vector(fixed, roi=box)) for cam, fixed, box in views]
        cam, _, box = views[0]
        steps = gauss_newton_steps(cam, centre_world, box, single_view=len(views) == 1)

        def residual(delta: np.ndarray) -> np.ndarray:
            T = tf.perturb_about(T0, delta, centre_world, R_axes)
            parts = []
            for cam, fixed, box, fvec in per_view:
                drr = render_drr([db], [T], cam, method=method, roi=box, max_block_px=max_block_px)
                dvec, _ = gc_unit_vectors(fixed, drr, roi=box, fixed_part=False)
                parts.append(dvec - fvec)
            return np.concatenate(parts)

        def pose(delta: np.ndarray) -> np.ndarray:
            return tf.perturb_about(T0, delta, centre_world, R_axes)

        return residual, pose, steps

    # --- registration ---------------------------------------------------------
    def register_bone(self, bone: str, index: int, T_init: np.ndarray, *, wide: bool = True) -> tuple[np.ndarray, float]:
        """Register one bone at one instant from ``T_init``; returns (T_world_from_model, score).

        ``wide``: also run the ``keyframe_levels`` global search first (for a
        keyframe or a user's pose; tracking from a prediction uses ``levels`` only).
        """
        cfg = self.config
        T = np.asarray(T_init, dtype=float)
        if not tf.is_rigid(T, tol=1e-4):
            raise InputError(f"initial pose of {bone} at instant {index} is not a rigid transform")
        per_instant = cfg.stages_for(len(self.views_at(index)))
        rays = [lv for lv in per_instant if lv.optimizer == "ray"]
        if rays and all(self._viewing_ray(bone, T, index, lv)[4] > lv.max_pixel_mm for lv in rays):
            per_instant = tuple(cfg.levels)  # pixels too coarse for the ray profiles: the plain schedule
        stages = (tuple(cfg.keyframe_levels) if wide else ()) + per_instant
        for k, lv in enumerate(stages):
            lower, upper = cfg.box(lv.box_frac)
            pad = int(np.ceil(self._pad_px(lv.box_frac)))
            if lv.optimizer == "lm":
                T = self._lm(bone, T, index, lv, lower, upper, pad)
                continue
            if lv.optimizer == "scan":
                T = self._ray_scan(bone, T, index, lv, lower, upper, pad)
                continue
            if lv.optimizer == "ray":
                T = self._ray_profile(bone, T, index, lv, pad)
                continue
            if lv.optimizer == "tilt":
                T = self._tilt_profile(bone, T, index, lv, pad)
                continue
            cost, pose = self._make_cost(bone, T, index, lv.scale, lv.drr_method, roi_pad_px=pad,
                                         max_block_px=lv.max_block_px)
            res = minimize(cost, np.zeros(6), lower, upper, method=lv.optimizer,
                           seed=cfg.seed + 7919 * index + k, max_evals=lv.max_evals)
            if res.fun <= cost(np.zeros(6)):
                T = pose(res.x)
        T = tf.orthonormalize(T)
        last = per_instant[-1]
        final = self.similarity(bone, T, index, scale=last.scale, method=last.drr_method)
        return T, float(final)

    def _lm(self, bone: str, T: np.ndarray, index: int, lv: LevelConfig, lower, upper, pad: int) -> np.ndarray:
        """One 'lm' stage from T: the best pose seen (never worse than T)."""
        resid, pose, steps = self._make_residual(bone, T, index, lv.scale, lv.drr_method,
                                                 roi_pad_px=pad, max_block_px=lv.max_block_px)
        res = least_squares_fd(resid, np.zeros(6), lower, upper, steps, max_evals=lv.max_evals)
        return pose(res.x) if np.any(res.x != 0.0) else T

    def _ray_scan(self, bone: str, T: np.ndarray, index: int, lv: LevelConfig, lower, upper, pad: int) -> np.ndarray:
        """A 'scan' stage: candidates along the viewing ray, each refined by 'lm'; the best GC wins.

        Moving a bone along the ray through its centre leaves its projection
        almost unchanged, so one view's similarity is flat and bumpy there: a
        local optimiser stays in the nearest bump, a scan finds the best one.
        """
        cam, c_world, ray_cam, offsets, _ = self._viewing_ray(bone, T, index, lv)
        best_T, best_s = T, -np.inf
        for off in offsets:
            Ts = tf.perturb_about(T, np.r_[off * ray_cam, 0.0, 0.0, 0.0], c_world, cam.R.T)
            Tc = self._lm(bone, Ts, index, lv, lower, upper, pad)
            sc = self.similarity(bone, Tc, index, scale=lv.scale, method=lv.drr_method)
            if sc > best_s:
                best_T, best_s = Tc, sc
        return best_T

    def _ray_profile(self, bone: str, T: np.ndarray, index: int, lv: LevelConfig, pad: int) -> np.ndarray:
        """A 'ray' stage: similarity sampled along the viewing ray, the bone moved to the parabola's vertex.

        Samples every ``scan_step_mm`` within +/- ``scan_mm`` along the ray
        through the bone's centre (other DOF fixed); a quadratic fitted to the
        best sample and its neighbours gives the vertex, kept within one step
        of the best sample. At full resolution this profile is smooth and
        peaks near the true depth (within ~1 mm on the phantom), where coarse
        levels are biased (sub-pixel edge shifts from the radiograph's blur
        and display curve read as magnification) and a local 6-DOF search
        barely moves along the ray.
        """
        cam, c_world, ray_cam, offsets, pixel_mm = self._viewing_ray(bone, T, index, lv)
        if pixel_mm > lv.max_pixel_mm:
            return T
        step = max(float(lv.scan_step_mm), 1e-3)
        cost, _ = self._make_cost(bone, T, index, lv.scale, lv.drr_method, roi_pad_px=pad,
                                  max_block_px=lv.max_block_px)
        scores = np.array([-cost(np.r_[o * ray_cam, 0.0, 0.0, 0.0]) for o in offsets])
        best = profile_peak(offsets, scores, step)
        return tf.perturb_about(T, np.r_[best * ray_cam, 0.0, 0.0, 0.0], c_world, cam.R.T)

    def _tilt_profile(self, bone: str, T: np.ndarray, index: int, lv: LevelConfig, pad: int) -> np.ndarray:
        """A 'tilt' stage: similarity profiles of the rotation about the camera's y, then x axis.

        Rotations about the image axes (through the bone's centre) turn the
        bone out of the image plane: its silhouette changes little, and a
        local search stops short of the similarity's peak. Each profile moves
        the bone to its peak (:func:`profile_peak`); the result is kept only
        if it scores at least as well as ``T``.
        """
        cost, pose = self._make_cost(bone, T, index, lv.scale, lv.drr_method, roi_pad_px=pad,
                                     max_block_px=lv.max_block_px)
        step = max(float(lv.scan_step_deg), 1e-3)
        offsets = np.arange(-float(lv.scan_deg), float(lv.scan_deg) + 0.5 * step, step)
        x = np.zeros(6)
        for axis in (4, 3):
            e = np.zeros(6)
            e[axis] = 1.0
            scores = np.array([-cost(x + o * e) for o in offsets])
            x[axis] += profile_peak(offsets, scores, step)
        return pose(x) if cost(x) <= cost(np.zeros(6)) else T

    def _viewing_ray(self, bone: str, T: np.ndarray, index: int, lv: LevelConfig):
        """(camera, centre_world, ray_cam (3,), offsets_mm, pixel_mm) of a 'scan' / 'ray' stage.

        The ray runs from the first view's source through the bone's centre
        (unit vector, camera axes); offsets every ``scan_step_mm`` within +/-
        ``scan_mm``; ``pixel_mm`` is one pixel of the stage's level at the centre's depth.
        """
        view = self.views_at(index)[0]
        cam = self.trial.camera(view)
        c_world = tf.apply(T, self.drr_bones[bone].centre_model_mm)
        c_cam = cam.to_cam(c_world[None])[0]
        step = max(float(lv.scan_step_mm), 1e-3)
        offsets = np.arange(-float(lv.scan_mm), float(lv.scan_mm) + 0.5 * step, step)
        return cam, c_world, c_cam / np.linalg.norm(c_cam), offsets, self.pixel_mm(view, c_world, lv.scale)

    def pixel_mm(self, view: str, point_world_mm: np.ndarray, scale: float) -> float:
        """Size (mm) of one pixel of ``view`` at pyramid ``scale``, at the depth of a world point."""
        cam = self.trial.camera(view)
        z_mm = float(cam.to_cam(np.asarray(point_world_mm, float)[None])[0, 2])
        return z_mm / (float(np.mean(cam.focal_length_px)) * self.level_scale(view, scale))

    def _hold_axis(self, index: int) -> np.ndarray | None:
        """Optical axis of a single-view instant (not extrapolated), None with several views."""
        views = self.views_at(index)
        return self.trial.camera(views[0]).optical_axis_world if len(views) == 1 else None

    def _pad_px(self, box_frac: float) -> float:
        """Rough ROI growth (full-res px) for the in-plane search range."""
        cam = self.trial.cameras[0].camera
        f = 0.5 * sum(cam.focal_length_px)
        d = np.linalg.norm(cam.source_world_mm) or 1000.0
        return self.config.search_translation_mm * box_frac * f / d * 1.5

    def _better_guess(self, bone: str, index: int, guess: np.ndarray, est: np.ndarray, step: int) -> np.ndarray:
        """The constant-velocity ``guess`` or the previous instant's pose, whichever scores higher.

        Where the motion turns (the end of a flexion), constant velocity
        overshoots by two frames' motion; at fast motion or low frame rates
        that is beyond the per-instant search box and the bone is lost. One
        coarse-level similarity per candidate (the first stage's level) decides.
        """
        prev = predict_initial_pose(est, index, step, mode="previous")
        if self.config.prediction != "velocity" or prev is None or np.allclose(prev, guess, atol=1e-9):
            return guess
        lv = self.config.stages_for(len(self.views_at(index)))[0]
        s_guess = self.similarity(bone, guess, index, scale=lv.scale, method=lv.drr_method)
        s_prev = self.similarity(bone, prev, index, scale=lv.scale, method=lv.drr_method)
        return prev if s_prev > s_guess else guess

    def register_instant(self, index: int, T_init: dict[str, np.ndarray]) -> dict[str, tuple[np.ndarray, float]]:
        """Register each bone at ``index`` from the given poses (the user's or a prediction)."""
        return {b: self.register_bone(b, index, T_init[b]) for b in self.bones if b in T_init}

    def track(self, init_poses: dict[str, np.ndarray], instants: Sequence[int] | None = None, *,
              direction: str = "auto", bones: Sequence[str] | None = None,
              keyframes: Sequence[int] | None = None) -> Iterator[InstantResult]:
        """Track the bones over ``instants`` (default: the whole timeline).

        Parameters
        ----------
        init_poses : bone -> (N, 4, 4) initial guesses / keyframes (NaN lines = none).
        instants : timeline indices to track.
        direction : 'auto' (forward from the first keyframe, then backward before
            it), 'forward' or 'backward' (from the first / last instant given,
            predicting from the previous instant).
        bones : the bones to track (default: the tracker's); each bone's chain
            is independent of the others', so bones can be tracked apart.
        keyframes : the keyframe instants (default: where every bone tracked
            has an initial pose); give them to track bones apart with the
            keyframes of tracking them together.

        Yields
        ------
        InstantResult per instant, in the order tracked.
        """
        n = self.timeline.n_instants
        instants = list(range(n)) if instants is None else [int(i) for i in instants]
        for i in instants:
            if not 0 <= i < n:
                raise InputError(f"instant {i} outside the timeline (0..{n - 1})")
        work = {}
        names = self.bones if bones is None else [str(b) for b in bones]
        for b in names:
            if b not in self.bones:
                raise InputError(f"bone {b!r} is not tracked here (tracker bones: {', '.join(self.bones)})")
        for b in names:
            if b not in init_poses:
                raise InputError(f"no initial guess for bone {b}")
            P = np.array(init_poses[b], dtype=float).reshape(-1, 4, 4)
            if len(P) < n:
                P = np.concatenate([P, np.full((n - len(P), 4, 4), np.nan)])
            work[b] = P
        if keyframes is None:
            keyframes = common_keyframes(work, n)
        else:
            keyframes = sorted(set(int(k) for k in keyframes))
        if direction == "auto":
            order = tracking_order(n, keyframes, instants)
        elif direction == "forward":
            order = [(i, +1) for i in sorted(instants)]
        elif direction == "backward":
            order = [(i, -1) for i in sorted(instants, reverse=True)]
        else:
            raise ValueError(f"direction must be auto, forward or backward, not {direction!r}")
        keyset = set(keyframes)
        est = {b: np.full((n, 4, 4), np.nan) for b in names}
        for k, (index, step) in enumerate(order):
            first = k == 0 or order[k - 1][1] != step
            poses, scores, secs = {}, {}, {}
            for b in names:
                if index in keyset:
                    guess = work[b][index]
                    if not np.all(np.isfinite(guess)):
                        raise InputError(f"keyframe {index}: no initial pose for {b}")
                else:
                    guess = predict_initial_pose(est[b], index, step, mode=self.config.prediction,
                                                 hold_axis_world=self._hold_axis(index),
                                                 centre_model_mm=self.drr_bones[b].centre_model_mm)
                    if guess is None:  # first instant of a run: use a keyframe neighbour or the given pose
                        guess = work[b][index] if np.all(np.isfinite(work[b][index])) else \
                            predict_initial_pose(work[b], index, step, mode="previous")
                    if guess is None:
                        raise InputError(f"no initial pose for {b} at instant {index}: add a keyframe")
                    guess = self._better_guess(b, index, guess, est[b], step)
                t0 = time.perf_counter()
                T, s = self.register_bone(b, index, guess, wide=index in keyset or first)
                secs[b] = time.perf_counter() - t0
                est[b][index] = T
                poses[b], scores[b] = T, s
            yield InstantResult(index, poses, scores, secs)


# --- two processes ----------------------------------------------------------------
def helper_setup(state: dict, emit, *, trial_path, cfg, bones) -> None:
    """Helper-process task (:mod:`core.registration.helper_process`): this trial's Tracker of ``bones``."""
    from core.io.trial import load_trial
    state["tracker"] = Tracker(load_trial(trial_path), bones, cfg)


def helper_track(state: dict, emit, *, init, instants, bones, keyframes, direction="auto") -> None:
    """Helper-process task: track ``bones``, emitting each :class:`InstantResult`."""
    gen = state["tracker"].track(init, instants, bones=bones, keyframes=keyframes, direction=direction)
    try:
        for r in gen:
            emit(r)
    finally:
        gen.close()


def common_keyframes(init_poses: dict[str, np.ndarray], n_instants: int) -> list[int]:
    """Instants where every bone of ``init_poses`` (bone -> (N, 4, 4), NaN = none) has a pose."""
    sets = []
    for P in init_poses.values():
        P = np.asarray(P, float).reshape(-1, 4, 4)[:n_instants]
        sets.append(set(np.flatnonzero(np.all(np.isfinite(P.reshape(len(P), 16)), axis=1)).tolist()))
    return sorted(set.intersection(*sets)) if sets else []


def track_bones(tracker: Tracker, init_poses: dict[str, np.ndarray], instants: Sequence[int], *,
                direction: str = "auto") -> Iterator[InstantResult]:
    """:meth:`Tracker.track` of all the tracker's bones, in two processes where that pays.

    With ``config.processes >= 2``, two or more bones and at least 4
    instants, a helper process (:mod:`core.registration.helper_process`, one numba thread)
    tracks the second half of the bones while this process (one thread)
    tracks the first half: each bone's chain is independent, and two
    processes use the two cores better than two numba threads on one bone.
    The poses are identical to one process (``direction`` as in
    :meth:`Tracker.track`; a trial without a file on disk stays in this
    process: the helper loads it itself). Yields one :class:`InstantResult`
    per instant, with every bone, in this process's tracking order; closing
    the generator (a cancel) stops the helper.
    """
    bones = list(tracker.bones)
    instants = [int(i) for i in instants]
    path = getattr(tracker.trial, "path", None)
    if (tracker.config.processes < 2 or len(bones) < 2 or len(instants) < 4 or (os.cpu_count() or 1) < 2
            or path is None or not os.path.isfile(path)):
        yield from tracker.track(init_poses, instants, direction=direction)
        return
    from core.registration.helper_process import HelperProcess, numba_threads
    n = tracker.timeline.n_instants
    keyframes = common_keyframes({b: init_poses[b] for b in bones}, n)
    mine, theirs = bones[:(len(bones) + 1) // 2], bones[(len(bones) + 1) // 2:]
    got: dict[int, InstantResult] = {}

    def merge(r: InstantResult) -> None:
        g = got.setdefault(r.index, InstantResult(r.index, {}, {}, {}))
        g.poses.update(r.poses)
        g.scores.update(r.scores)
        g.seconds.update(r.seconds)

    def complete(i: int) -> bool:
        return i in got and all(b in got[i].poses for b in bones)

    order: list[int] = []
    finished = False
    try:
        h = HelperProcess()
    except OSError:              # no second interpreter to start here: one process
        yield from tracker.track(init_poses, instants, direction=direction)
        return
    try:
        with numba_threads(1):
            h.submit("core.registration.tracking:helper_setup", trial_path=str(Path(tracker.trial.path).resolve()),
                     cfg=tracker.config, bones=theirs)
            task = h.submit("core.registration.tracking:helper_track", init={b: init_poses[b] for b in theirs},
                            instants=instants, bones=theirs, keyframes=keyframes, direction=direction)
            gen = tracker.track(init_poses, instants, bones=mine, keyframes=keyframes, direction=direction)
            try:
                for r in gen:
                    merge(r)
                    order.append(r.index)
                    h.pump(merge)
                    while order and complete(order[0]):
                        yield got.pop(order.pop(0))
            finally:
                gen.close()
            while not h.done(task):              # the helper's bones: yield each instant as it completes,
                h.pump(merge, timeout_s=0.2)     # so that a consumer can cancel between them
                while order and complete(order[0]):
                    yield got.pop(order.pop(0))
            h.wait(task)
            for i in order:
                yield got.pop(i)
        finished = True
    finally:
        h.close(kill=not finished)
