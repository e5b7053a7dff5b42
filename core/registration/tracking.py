"""Single-body 2D/3D tracking: DRR + gradient correlation + optimiser, per instant.

Each bone is registered on its own (the papers' SbMBT, step 1 of MbMBT): its
DRR is compared with the radiograph(s) of the instant inside the bone's
projected bounding box; with several synchronous views the similarity is the
mean over the views. The pose is searched as an increment about the bone's
centre in the first camera's axes (:mod:`core.registration.increment`).
Search is coarse-to-fine over image-pyramid levels (global optimiser, CMA-ES
by default or the papers' GA), then a local refinement at the finest level;
with one view, full-resolution profiles along the viewing ray alternate with
Gauss-Newton refinements (the stages: :mod:`core.registration.stages`).

The pieces: :mod:`~core.registration.images` (prepared radiographs and level
cameras), :mod:`~core.registration.costs` (cost and residual functions of an
increment), :mod:`~core.registration.stages` (one function per optimiser);
this module holds :class:`Tracker`, which composes them, and the tracking
loop. Long runs are generators (:meth:`Tracker.track`, :func:`track_bones`)
yielding one :class:`InstantResult` per instant; closing the generator or
setting its :class:`core.cancel.CancelToken` stops cleanly.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from core.cancel import CancelToken
from core.errors import InputError
from core.geometry import transforms as tf
from core.io.trial import load_trial
from core.registration.costs import CostFactory, gauss_newton_steps
from core.registration.helper_process import HelperProcess, numba_threads
from core.registration.images import ImagePyramid
from core.registration.settings import REFERENCE_SIZE_PX, LevelConfig, TrackingConfig
from core.registration.similarity import FixedImage
from core.registration.stages import STAGES, StageContext, profile_peak
from core.render.drr import DrrBone

__all__ = ["InstantResult", "Tracker", "predict_initial_pose", "profile_peak", "tracking_order",
           "gauss_newton_steps", "common_keyframes", "track_bones", "REFERENCE_SIZE_PX", "LevelConfig",
           "TrackingConfig"]


@dataclass
class InstantResult:
    """Result of one timeline instant.

    Attributes
    ----------
    index : timeline instant.
    poses : bone -> (4, 4) T_world_from_model (all NaN for a lost bone).
    scores : bone -> similarity (GC, mean over views; 1 = perfect; NaN for a lost bone).
    seconds : bone -> wall time spent (s).
    lost : bone -> why it was lost at this instant (only the lost bones): the
        registration could not run (e.g. the bone projects outside every image)
        and re-acquisition (from the bone's last pose, from the other bones'
        motion, with a wider search) failed too. A tracking outcome, not an input error.
    """

    index: int
    poses: dict[str, np.ndarray]
    scores: dict[str, float]
    seconds: dict[str, float] = field(default_factory=dict)
    lost: dict[str, str] = field(default_factory=dict)


def predict_initial_pose(poses: np.ndarray, index: int, step: int, *, mode: str = "velocity",
                         hold_axis_world: np.ndarray | None = None, centre_model_mm=None) -> np.ndarray | None:
    """Initial guess (4, 4) T_world_from_model at ``index`` from already tracked neighbours.

    Parameters
    ----------
    poses : (N, 4, 4) T_world_from_model so far (NaN = none).
    index : instant to predict.
    step : +1 when tracking forward, -1 backward (neighbours at index - step, index - 2*step).
    mode : 'velocity' extrapolates the relative motion of the last two instants
        (constant velocity); 'previous' copies the last pose.
    hold_axis_world : optional (3,) unit direction (a single view's optical
        axis) along which the bone centre is *not* extrapolated: single-plane
        images fix it poorly, and extrapolating its noise makes it run away.
    centre_model_mm : (3,) the bone centre used with ``hold_axis_world``.

    Returns
    -------
    The guess, or None when the neighbour at ``index - step`` has no pose.
    """
    prev = index - step
    if not (0 <= prev < len(poses)) or not np.all(np.isfinite(poses[prev])):
        return None
    T_world_from_model_prev = poses[prev]
    prev2 = prev - step
    if mode == "velocity" and 0 <= prev2 < len(poses) and np.all(np.isfinite(poses[prev2])):
        T_world_from_model_prev2 = poses[prev2]
        # the bone's motion from prev2 to prev, in the world frame
        T_prev_from_prev2 = T_world_from_model_prev @ tf.invert(T_world_from_model_prev2)
        T_world_from_model_pred = tf.orthonormalize(T_prev_from_prev2 @ T_world_from_model_prev)
        if hold_axis_world is not None:
            axis_world = np.asarray(hold_axis_world, float)
            c_model_mm = np.zeros(3) if centre_model_mm is None else np.asarray(centre_model_mm, float)
            shift_mm = (tf.apply(T_world_from_model_pred, c_model_mm)
                        - tf.apply(T_world_from_model_prev, c_model_mm)) @ axis_world
            T_world_from_model_pred[:3, 3] -= shift_mm * axis_world
        return T_world_from_model_pred
    return T_world_from_model_prev.copy()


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


def common_keyframes(init_poses: dict[str, np.ndarray], n_instants: int) -> list[int]:
    """Instants where every bone of ``init_poses`` (bone -> (N, 4, 4), NaN = none) has a pose."""
    sets = []
    for P in init_poses.values():
        P = np.asarray(P, float).reshape(-1, 4, 4)[:n_instants]
        sets.append(set(np.flatnonzero(np.all(np.isfinite(P.reshape(len(P), 16)), axis=1)).tolist()))
    return sorted(set.intersection(*sets)) if sets else []


def plan_run(tracked_bones: Sequence[str], init_poses: dict[str, np.ndarray], n_instants: int, *,
             instants: Sequence[int] | None, bones: Sequence[str] | None, keyframes: Sequence[int] | None,
             direction: str) -> tuple[list[int], list[str], dict[str, np.ndarray], list[int], list[tuple[int, int]]]:
    """Check a run's arguments and plan it: (instants, bones, given poses, keyframes, order).

    ``given``: bone -> (N, 4, 4) initial poses padded with NaN to ``n_instants``; ``order``: (index, step)
    pairs in tracking order (:func:`tracking_order` for 'auto'). Raises InputError for an instant outside
    the timeline, a bone not in ``tracked_bones`` or one without an initial guess.
    """
    n = n_instants
    instants = list(range(n)) if instants is None else [int(i) for i in instants]
    for i in instants:
        if not 0 <= i < n:
            raise InputError(f"instant {i} outside the timeline (0..{n - 1})")
    names = list(tracked_bones) if bones is None else [str(b) for b in bones]
    for b in names:
        if b not in tracked_bones:
            raise InputError(f"bone {b!r} is not tracked here (tracker bones: {', '.join(tracked_bones)})")
    given = {}
    for b in names:
        if b not in init_poses:
            raise InputError(f"no initial guess for bone {b}")
        P = np.array(init_poses[b], dtype=float).reshape(-1, 4, 4)
        if len(P) < n:
            P = np.concatenate([P, np.full((n - len(P), 4, 4), np.nan)])
        given[b] = P
    keyframes = common_keyframes(given, n) if keyframes is None else sorted(set(int(k) for k in keyframes))
    if direction == "auto":
        order = tracking_order(n, keyframes, instants)
    elif direction == "forward":
        order = [(i, +1) for i in sorted(instants)]
    elif direction == "backward":
        order = [(i, -1) for i in sorted(instants, reverse=True)]
    else:
        raise ValueError(f"direction must be auto, forward or backward, not {direction!r}")
    return instants, names, given, keyframes, order


def _cancelled(cancel: CancelToken | None) -> bool:
    return cancel is not None and cancel.is_set()


class Tracker:
    """Single-body tracking of a trial's bones.

    Parameters
    ----------
    trial : a :class:`core.io.trial.Trial`.
    bones : names of the bones to track (default: all of the trial's).
    config : :class:`TrackingConfig`.

    Attributes
    ----------
    images : :class:`ImagePyramid` of the trial (prepared radiographs, level cameras).
    costs : :class:`CostFactory` (cost and residual functions of a pose increment).
    stages : :class:`StageContext` the stage functions (:data:`core.registration.stages.STAGES`) run with.
    """

    def __init__(self, trial, bones: Sequence[str] | None = None, config: TrackingConfig | None = None):
        self.trial = trial
        self.config = config or TrackingConfig()
        names = [b.name for b in trial.bones]
        self.bones = list(bones) if bones else names
        for b in self.bones:
            if b not in names:
                raise InputError(f"{trial.path}: no bone named {b!r} (trial has {', '.join(names)})")
        self.images = ImagePyramid(trial, polarity=self.config.polarity)
        self.timeline = self.images.timeline
        self.drr_bones: dict[str, DrrBone] = {
            b: DrrBone.from_volume(trial.load_volume(b), **self.config.drr_bone_options()) for b in self.bones}
        uses_lm = any(lv.optimizer in ("lm", "scan", "roll") for lv in self.config.all_levels())
        if uses_lm and self.config.similarity != "gc":
            raise InputError("tracking: the 'lm', 'scan' and 'roll' stages work on gradient correlation only "
                             "(similarity = 'gc')")
        self.costs = CostFactory(self.images, self.drr_bones, similarity=self.config.similarity,
                                 roi_margin_px=self.config.roi_margin_px)
        self.stages = StageContext(self.costs, self.config)

    # --- images and scores (see ImagePyramid, CostFactory) ----------------------
    def views_at(self, index: int) -> list[str]:
        """Cameras that imaged timeline instant ``index``."""
        return self.images.views_at(index)

    def fixed_image(self, cam_name: str, index: int, scale: float) -> FixedImage:
        """Prepared radiograph of camera ``cam_name`` at instant ``index`` and effective pyramid ``scale``."""
        return self.images.fixed_image(cam_name, index, scale)

    def level_scale(self, cam_name: str, scale: float) -> float:
        """Effective pyramid factor of a configured level for this camera's image size."""
        return self.images.level_scale(cam_name, scale)

    def pixel_mm(self, view: str, point_world_mm: np.ndarray, scale: float) -> float:
        """Size (mm) of one pixel of ``view`` at configured level ``scale``, at the depth of a world point (3,)."""
        return self.images.pixel_mm(view, point_world_mm, scale)

    def similarity(self, bone: str, T_world_from_model: np.ndarray, index: int, *, scale: float = 1.0,
                   method: str = "raymarch") -> float:
        """Similarity (mean over the instant's views) of one bone at a pose."""
        return self.costs.similarity(bone, T_world_from_model, index, scale=scale, method=method)

    # --- registration -----------------------------------------------------------
    def register_bone(self, bone: str, index: int, T_init: np.ndarray, *, wide: bool = True) -> tuple[np.ndarray, float]:
        """Register one bone at one instant from ``T_init``; returns (T_world_from_model, score).

        ``wide``: also run the ``keyframe_levels`` global search first and, at an
        instant seen by several views, the ``keyframe_final_levels`` last (for a
        keyframe or a user's pose; tracking from a prediction runs the instant's
        stages only). Single-view instants skip the final stages: their depth is
        set by the instant's 'ray' stages, which a final local search would undo
        (the phantom's single-plane tibia: mmTRE 3.25 -> 3.79 mm with them).
        """
        return self._register(bone, index, T_init, wide=wide, cancel=None)

    def _register(self, bone: str, index: int, T_init: np.ndarray, *, wide: bool,
                  cancel: CancelToken | None, keyframe_levels: tuple | None = None,
                  final_levels: tuple | None = None) -> tuple[np.ndarray, float] | None:
        """:meth:`register_bone`, or None when ``cancel`` is set before one of its stages.

        ``keyframe_levels``, ``final_levels``: the wide stages to run first / last when ``wide``
        (default: the config's ``keyframe_levels`` / ``keyframe_final_levels``).
        """
        cfg = self.config
        T_world_from_model = np.asarray(T_init, dtype=float)
        if not tf.is_rigid(T_world_from_model, tol=1e-4):
            raise InputError(f"initial pose of {bone} at instant {index} is not a rigid transform")
        per_instant = cfg.stages_for(len(self.views_at(index)))
        rays = [lv for lv in per_instant if lv.optimizer == "ray"]
        if rays:
            inc = self.costs.increment(bone, T_world_from_model, index)
            if all(self.stages.ray_pixel_mm(inc, lv) > lv.max_pixel_mm for lv in rays):
                per_instant = tuple(cfg.levels)  # pixels too coarse for the ray profiles: the plain schedule
        kf_levels = tuple(cfg.keyframe_levels) if keyframe_levels is None else tuple(keyframe_levels)
        last_levels = tuple(cfg.keyframe_final_levels) if final_levels is None else tuple(final_levels)
        if not wide or len(self.views_at(index)) < 2:
            last_levels = ()
        schedule = (kf_levels if wide else ()) + per_instant + last_levels
        self.stages.cancel = cancel          # checked at every cost evaluation: a stage stops within one
        for k, lv in enumerate(schedule):
            if _cancelled(cancel):
                return None
            job = self.stages.job(bone, index, lv, k)
            T_world_from_model = STAGES[lv.optimizer](self.stages, job, T_world_from_model)
        if _cancelled(cancel):
            return None
        T_world_from_model = tf.orthonormalize(T_world_from_model)
        last = per_instant[-1]
        final = self.similarity(bone, T_world_from_model, index, scale=last.scale, method=last.drr_method)
        return T_world_from_model, float(final)

    def _score_dropped(self, score: float, previous: float | None) -> bool:
        """The capture-range test: ``score`` below ``(1 - reacquire_drop)`` times the previous instant's."""
        drop = self.config.reacquire_drop
        return bool(drop > 0 and previous is not None and np.isfinite(previous) and previous > 0
                    and score < (1.0 - drop) * previous)

    def _reacquire(self, bone: str, index: int, got: tuple[np.ndarray, float], starts: Sequence,
                   cancel: CancelToken | None) -> tuple[np.ndarray, float] | None:
        """Search ``bone`` at ``index`` again, wider, from each start (4, 4) (None entries skipped).

        The ``keyframe_levels`` with their box ``reacquire_box_factor`` times
        as wide, then the instant's stages (not the ``keyframe_final_levels``:
        a rescue, not a keyframe); the best final score among these and ``got``
        (the normal result, (T_world_from_model, score)) wins. None when
        ``cancel`` is set.
        """
        f = float(self.config.reacquire_box_factor)
        wide_levels = tuple(replace(lv, box_frac=lv.box_frac * f) for lv in self.config.keyframe_levels)
        best = got
        for T0 in starts:
            if T0 is None:
                continue
            cand = self._register(bone, index, T0, wide=True, cancel=cancel, keyframe_levels=wide_levels,
                                  final_levels=())
            if cand is None:
                return None
            if cand[1] > best[1]:
                best = cand
        return best

    def register_instant(self, index: int, T_init: dict[str, np.ndarray]) -> dict[str, tuple[np.ndarray, float]]:
        """Register each bone at ``index`` from the given poses (the user's or a prediction)."""
        return {b: self.register_bone(b, index, T_init[b]) for b in self.bones if b in T_init}

    # --- tracking loop ----------------------------------------------------------
    def _hold_axis(self, index: int) -> np.ndarray | None:
        """Optical axis of a single-view instant (not extrapolated), None with several views."""
        views = self.views_at(index)
        return self.trial.camera(views[0]).optical_axis_world if len(views) == 1 else None

    def _better_guess(self, bone: str, index: int, T_guess: np.ndarray, est: np.ndarray, step: int) -> np.ndarray:
        """The constant-velocity ``T_guess`` or the previous instant's pose, whichever scores higher.

        Where the motion turns (the end of a flexion), constant velocity
        overshoots by two frames' motion; at fast motion or low frame rates
        that is beyond the per-instant search box and the bone is lost. One
        coarse-level similarity per candidate (the first stage's level) decides.
        ``est``: (N, 4, 4) T_world_from_model tracked so far (NaN = none).
        """
        T_prev = predict_initial_pose(est, index, step, mode="previous")
        if self.config.prediction != "velocity" or T_prev is None or np.allclose(T_prev, T_guess, atol=1e-9):
            return T_guess
        lv = self.config.stages_for(len(self.views_at(index)))[0]
        s_guess = self.similarity(bone, T_guess, index, scale=lv.scale, method=lv.drr_method)
        s_prev = self.similarity(bone, T_prev, index, scale=lv.scale, method=lv.drr_method)
        return T_prev if s_prev > s_guess else T_guess

    def _initial_guess(self, bone: str, index: int, step: int, given: np.ndarray, est: np.ndarray) -> np.ndarray:
        """T_world_from_model to start ``bone`` at ``index`` from between keyframes.

        ``given``, ``est``: (N, 4, 4) the caller's poses and the poses tracked so far (NaN = none).
        """
        T_guess = predict_initial_pose(est, index, step, mode=self.config.prediction,
                                       hold_axis_world=self._hold_axis(index),
                                       centre_model_mm=self.drr_bones[bone].centre_model_mm)
        if T_guess is None:  # first instant of a run: use a keyframe neighbour or the given pose
            T_guess = given[index] if np.all(np.isfinite(given[index])) else \
                predict_initial_pose(given, index, step, mode="previous")
        if T_guess is None:
            raise InputError(f"no initial pose for {bone} at instant {index}: add a keyframe")
        return self._better_guess(bone, index, T_guess, est, step)

    def track(self, init_poses: dict[str, np.ndarray], instants: Sequence[int] | None = None, *,
              direction: str = "auto", bones: Sequence[str] | None = None,
              keyframes: Sequence[int] | None = None, cancel: CancelToken | None = None,
              resume_from: dict | None = None) -> Iterator[InstantResult]:
        """Track the bones over ``instants`` (default: the whole timeline).

        Parameters
        ----------
        init_poses : bone -> (N, 4, 4) initial guesses / keyframes T_world_from_model (NaN lines = none).
        instants : timeline indices to track.
        direction : 'auto' (forward from the first keyframe, then backward before
            it), 'forward' or 'backward' (from the first / last instant given,
            predicting from the previous instant).
        bones : the bones to track (default: the tracker's); each bone's chain
            is independent of the others', so bones can be tracked apart.
        keyframes : the keyframe instants (default: where every bone tracked
            has an initial pose); give them to track bones apart with the
            keyframes of tracking them together.
        cancel : optional :class:`core.cancel.CancelToken`, checked between
            instants and between the stages of an instant: once set, the
            generator ends without yielding the instant it was working on.
        resume_from : an interrupted run of the same instants to continue:
            ``{"done": instants finished, "poses": bone -> (N, 4, 4), "scores": bone -> (N,)}``.
            The finished instants are not tracked again (nor yielded); the
            chain goes on from their poses exactly as the uninterrupted run would.

        Yields
        ------
        InstantResult per instant, in the order tracked.
        """
        n = self.timeline.n_instants
        instants, names, given, keyframes, order = plan_run(self.bones, init_poses, n, instants=instants,
                                                            bones=bones, keyframes=keyframes,
                                                            direction=direction)
        keyset = set(keyframes)
        est = {b: np.full((n, 4, 4), np.nan) for b in names}
        last_score: dict[str, float] = {}
        done = set(int(i) for i in (resume_from or {}).get("done", []))
        for k, (index, step) in enumerate(order):
            if _cancelled(cancel):
                return
            first = k == 0 or order[k - 1][1] != step
            if index in done:              # finished before an interruption: its pose continues the chain
                for b in names:
                    T = np.asarray(resume_from["poses"][b][index], float)
                    if np.all(np.isfinite(T)):
                        est[b][index] = T
                        last_score[b] = float(resume_from["scores"][b][index])
                continue
            poses, scores, secs, lost = {}, {}, {}, {}
            for b in names:
                t0_s = time.perf_counter()
                if index in keyset:
                    T_guess = given[b][index]
                    if not np.all(np.isfinite(T_guess)):
                        raise InputError(f"keyframe {index}: no initial pose for {b}")
                    # a keyframe that cannot be registered is bad input (the user's pose): raised
                    got = self._register(b, index, T_guess, wide=True, cancel=cancel)
                else:
                    got = self._track_one(b, index, step, given[b], est, first, last_score, cancel, lost)
                if got is None:
                    return
                secs[b] = time.perf_counter() - t0_s
                if b in lost:
                    poses[b], scores[b] = np.full((4, 4), np.nan), float("nan")
                    continue
                last_score[b] = got[1]
                est[b][index] = got[0]
                poses[b], scores[b] = got
            yield InstantResult(index, poses, scores, secs, lost)

    def _track_one(self, b: str, index: int, step: int, given: np.ndarray, est: dict, first: bool,
                   last_score: dict, cancel, lost: dict):
        """One bone at a non-keyframe instant: (T, score), None when cancelled, or (None, nan) with
        ``lost[b]`` set when the bone is lost (see :class:`InstantResult`)."""
        try:
            T_guess = self._initial_guess(b, index, step, given, est[b])
        except InputError:
            if not np.any(np.isfinite(est[b])):
                raise                       # nothing tracked yet: no keyframe to start from (bad input)
            T_guess = None
        if T_guess is not None:
            wide = first
            try:
                got = self._register(b, index, T_guess, wide=wide, cancel=cancel)
            except InputError as exc:       # e.g. the prediction projects outside every image
                got, why = (None, float("nan")), str(exc)
            else:
                if got is None:
                    return None
                if not wide and self._score_dropped(got[1], last_score.get(b)):
                    got = self._reacquire_safe(b, index, got, [T_guess, predict_initial_pose(
                        est[b], index, step, mode="previous")], cancel)
                    if got is None:
                        return None
                if got[0] is not None and np.all(np.isfinite(got[0])) and np.isfinite(got[1]):
                    return got
                why = "registration gave no finite pose"
        else:
            why = "no pose to start from"
        # lost: re-acquire from the last pose this bone had, and from it moved as the other bones moved
        got = self._reacquire_safe(b, index, (None, -np.inf), self._recovery_starts(b, index, step, est), cancel)
        if got is None:
            return None
        if got[0] is not None and np.all(np.isfinite(got[0])) and np.isfinite(got[1]):
            return got
        lost[b] = why
        return (None, float("nan"))

    def _reacquire_safe(self, b, index, got, starts, cancel):
        """:meth:`_reacquire`, each start on its own: a start the registration cannot use is skipped."""
        best = got
        for T0 in starts:
            if T0 is None:
                continue
            try:
                cand = self._reacquire(b, index, (None, -np.inf), [T0], cancel)
            except InputError:
                continue
            if cand is None:
                return None
            if cand[0] is not None and np.all(np.isfinite(cand[0])) and cand[1] > best[1]:
                best = cand
        return best

    def _recovery_starts(self, b: str, index: int, step: int, est: dict) -> list:
        """Starts for a lost bone at ``index``: its last tracked pose (behind, in tracking order), and that
        pose moved as each other tracked bone moved since then (``T_o_now @ inv(T_o_then) @ T_b_then``)."""
        n = len(est[b])
        j = index - step
        while 0 <= j < n and not np.all(np.isfinite(est[b][j])):
            j -= step
        if not 0 <= j < n:
            return []
        T_then = est[b][j]
        starts = [T_then.copy()]
        for o, P in est.items():
            if o == b:
                continue
            for i_now in (index, index - step):      # the other bone at this instant (if done) or the last
                if 0 <= i_now < n and np.all(np.isfinite(P[i_now])) and np.all(np.isfinite(P[j])):
                    starts.append(tf.orthonormalize(P[i_now] @ tf.invert(P[j]) @ T_then))
                    break
        return starts


# --- two processes ----------------------------------------------------------------
def helper_setup(state: dict, emit, *, trial_path, cfg, bones) -> None:
    """Helper-process task (:mod:`core.registration.helper_process`): this trial's Tracker of ``bones``."""
    state["tracker"] = Tracker(load_trial(trial_path), bones, cfg)


def helper_track(state: dict, emit, *, init, instants, bones, keyframes, direction="auto",
                 resume_from=None) -> None:
    """Helper-process task: track ``bones``, emitting each :class:`InstantResult`."""
    gen = state["tracker"].track(init, instants, bones=bones, keyframes=keyframes, direction=direction,
                                 resume_from=resume_from)
    try:
        for r in gen:
            emit(r)
    finally:
        gen.close()


def track_bones(tracker: Tracker, init_poses: dict[str, np.ndarray], instants: Sequence[int], *,
                direction: str = "auto", cancel: CancelToken | None = None,
                resume_from: dict | None = None) -> Iterator[InstantResult]:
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
    the generator or setting ``cancel`` (a :class:`core.cancel.CancelToken`,
    checked between instants and stages) stops the helper and yields no
    unfinished instant. ``resume_from``: :meth:`Tracker.track` (instants it lists as done are not yielded).
    """
    bones = list(tracker.bones)
    instants = [int(i) for i in instants]
    path = getattr(tracker.trial, "path", None)
    if (tracker.config.processes < 2 or len(bones) < 2 or len(instants) < 4 or (os.cpu_count() or 1) < 2
            or path is None or not os.path.isfile(path)):
        yield from tracker.track(init_poses, instants, direction=direction, cancel=cancel, resume_from=resume_from)
        return
    n = tracker.timeline.n_instants
    keyframes = common_keyframes({b: init_poses[b] for b in bones}, n)
    mine, theirs = bones[:(len(bones) + 1) // 2], bones[(len(bones) + 1) // 2:]
    got: dict[int, InstantResult] = {}

    def merge(r: InstantResult) -> None:
        g = got.setdefault(r.index, InstantResult(r.index, {}, {}, {}))
        g.poses.update(r.poses)
        g.scores.update(r.scores)
        g.seconds.update(r.seconds)
        g.lost.update(r.lost)

    try:
        h = HelperProcess()
    except OSError:              # no second interpreter to start here: one process
        yield from tracker.track(init_poses, instants, direction=direction, cancel=cancel, resume_from=resume_from)
        return
    setup = ("core.registration.tracking:helper_setup",
             {"trial_path": str(Path(tracker.trial.path).resolve()), "cfg": tracker.config, "bones": theirs})
    task = ("core.registration.tracking:helper_track",
            {"init": {b: init_poses[b] for b in theirs}, "instants": instants, "bones": theirs,
             "keyframes": keyframes, "direction": direction, "resume_from": resume_from})
    local = tracker.track(init_poses, instants, bones=mine, keyframes=keyframes, direction=direction,
                          cancel=cancel, resume_from=resume_from)
    yield from split_with_helper(h, setup, task, local, got, merge, bones, cancel)


def split_with_helper(h: HelperProcess, setup: tuple[str, dict], task: tuple[str, dict], local: Iterator,
                      got: dict, merge: Callable, bones: Sequence[str], cancel: CancelToken | None) -> Iterator:
    """This process's bones (``local``) and the helper's (``task``) at once; yield each instant once it has every bone.

    Used by :func:`track_bones` and :func:`core.registration.aimt.track_aimt_bones`.

    Parameters
    ----------
    h : a started :class:`HelperProcess` (closed here; killed unless the run finished).
    setup, task : ``(function path, keyword arguments)`` submitted to the helper: its set-up,
        then its tracking, which emits per-instant results of its bones.
    local : generator of this process's per-instant results (attribute ``index``, ``poses``).
    got : instant -> merged result so far, filled by ``merge(result)`` (both processes' results).
    bones : every bone an instant must have to be yielded.
    cancel : once set, no further instant is yielded and the helper is killed.

    Yields
    ------
    The merged results in this process's tracking order, then the helper's remaining ones.
    """
    def complete(i: int) -> bool:
        return i in got and all(b in got[i].poses for b in bones)

    order: list[int] = []
    finished = False
    try:
        with numba_threads(1):
            h.submit(setup[0], **setup[1])
            helper_task = h.submit(task[0], **task[1])
            try:
                for r in local:
                    merge(r)
                    order.append(r.index)
                    h.pump(merge)
                    while order and complete(order[0]):
                        yield got.pop(order.pop(0))
            finally:
                local.close()
            if _cancelled(cancel):               # this process stopped: so does the helper (below)
                return
            while not h.done(helper_task):       # the helper's bones: yield each instant as it completes,
                if _cancelled(cancel):           # so that a consumer can cancel between them
                    return
                h.pump(merge, timeout_s=0.2)
                while order and complete(order[0]):
                    yield got.pop(order.pop(0))
            h.wait(helper_task)
            for i in order:
                yield got.pop(i)
        finished = True
    finally:
        h.close(kill=not finished)
