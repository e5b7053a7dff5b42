"""AIMT: alternating interpolation-based model tracking of interleaved biplane trials (Lin et al. 2020).

An interleaved biplane system fires its two X-ray units alternately, so each
timeline instant is imaged by one camera only (1/60 s apart at 30 Hz per
camera). Registering each instant on its one image inherits single-plane depth
errors; pairing it with the other camera's nearest frame ignores the motion in
between. AIMT makes every instant a biplane problem, in three stages per
instant and bone (the order of :func:`core.registration.tracking.tracking_order`:
forward from the first keyframe, then backward):

1. **prediction** (:mod:`core.registration.template_motion`): in each view the
   bone's patch of the preceding instant's image (real or synthesised) is
   registered into the current one by a particle filter (2D shift, rotation,
   scale), the two 2D increments back-projected into one 3D increment of the
   preceding pose (with ``aimt.pf_rotation = false``, the default, only the bone
   centre's position is taken from it, the rotation from constant velocity: the
   filter's in-plane rotations lag the bone's, and over an instant-by-instant
   chain that lag became a steady flexion bias);
2. **pseudo-synchronous pair** (:mod:`core.registration.frame_interpolation`):
   the other camera's image at this instant, interpolated from its preceding
   and following frames (dense flow both ways, warped, blended by visibility),
   with a reliability map; at the ends of a camera's sequence extrapolated
   from its two nearest frames (``aimt.ends = 'extrapolate'``) or left out
   (``'single'``: the instant is registered on the real view alone);
3. **biplane 3D/2D registration** on the pair: the multi-view schedule of
   :class:`core.registration.tracking.Tracker` (summed gradient correlation
   over both views) with ``aimt.levels`` between keyframes, the synthesised
   view masked where its reliability is below ``aimt.reliability_min``
   (forward-backward inconsistent flow: where femur and tibia overlap and
   move differently, at occlusions, at the image border). A bone whose score
   falls below ``(1 - tracking.reacquire_drop)`` times its best of the last
   ``aimt.reacquire_window`` instants is searched again (the tracking's
   re-acquisition): a score that sinks a little at every instant is caught too.

:class:`PseudoSyncImages` is an :class:`core.registration.images.ImagePyramid`
whose instants show both cameras once a synthesised image is set for the
missing one; :class:`AimtTracker` is a :class:`Tracker` on it. The run is a
generator (:func:`track_aimt`, :func:`track_aimt_bones` with a helper process
for half of the bones) yielding one :class:`AimtInstantResult` per instant and
stopping cleanly on a :class:`core.cancel.CancelToken`; a token with an ``on_stage``
attribute (a callable taking an :class:`AimtStage`) is also told each stage as it
starts (the GUI's progress, through the one run path :func:`core.runs.pipeline.run_trial`).
:func:`synthesise_view` is stage 2 for one camera and instant, as the tracker runs it
(the GUI shows the same image in the view of the camera that did not image the instant).
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np

from core.cancel import CancelToken
from core.errors import InputError
from core.geometry import transforms as tf
from core.io.atomic import atomic_path
from core.io.trial import load_trial
from core.registration.frame_interpolation import Synthesised, synthesise_at
from core.registration.helper_process import HelperProcess
from core.registration.images import ImagePyramid
from core.registration.settings import AimtConfig, TrackingConfig
from core.registration.similarity import FixedImage, detect_fov_mask, footprint_mask, prepare_fixed
from core.registration.template_motion import fit_similarity_2d, pose_from_view_increments, register_template
from core.registration.tracking import (InstantResult, Tracker, _cancelled, common_keyframes, plan_run,
                                        predict_initial_pose, split_with_helper)
from core.render.drr import projected_bbox, render_drr

__all__ = ["INTERP_MODES", "STAGES", "AimtStage", "AimtInstantResult", "PseudoSyncImages", "AimtTracker", "check_interleaved",
           "camera_times_s", "reference_score", "synthesise_view", "track_aimt", "track_aimt_bones"]

#: ``interp_mode`` codes of ``timeline.csv``: how the other camera's view of an instant was made.
INTERP_MODES = {"single": 0, "interpolated": 1, "extrapolated": 2, "frame": 3}

#: The stages of an AIMT instant, in the order they run (:class:`AimtStage` ``stage``).
STAGES = ("interpolation", "template motion", "registration")


@dataclass(frozen=True)
class AimtStage:
    """A stage of an AIMT instant starting (reported to ``cancel.on_stage`` when the token has one).

    ``index``: the instant; ``stage``: one of :data:`STAGES`; ``bone``: the bone ('' for the
    interpolation, which serves every bone); ``done`` / ``total``: instants finished so far / asked for
    (in this process).
    """

    index: int
    stage: str
    bone: str = ""
    done: int = 0
    total: int = 0

    def message(self) -> str:
        who = f" ({self.bone})" if self.bone else ""
        return f"AIMT instant {self.index}: {self.stage}{who}"


def _report(cancel, index: int, stage: str, bone: str = "", done: int = 0, total: int = 0) -> None:
    fn = getattr(cancel, "on_stage", None)
    if fn is not None:
        fn(AimtStage(int(index), stage, bone, int(done), int(total)))


@dataclass
class AimtInstantResult(InstantResult):
    """One instant of an AIMT run (an :class:`InstantResult` with the stages' figures).

    Attributes
    ----------
    real_camera : name of the camera that imaged the instant.
    interp_mode : 'interpolated' | 'extrapolated' | 'single' (no second view) | 'frame' (both real).
    reliability : bone -> mean reliability (0..1) of the synthesised view inside the bone's box (NaN: none).
    predictions : bone -> {'aimt': stage-1 pose, 'velocity': constant-velocity pose} (4, 4) (None at keyframes).
    pf_scores : bone -> camera -> template NCC of stage 1.
    stage_seconds : {'interpolation', 'prediction', 'registration'} -> s (this instant, all bones).
    """

    real_camera: str = ""
    interp_mode: str = "single"
    reliability: dict = field(default_factory=dict)
    predictions: dict = field(default_factory=dict)
    pf_scores: dict = field(default_factory=dict)
    stage_seconds: dict = field(default_factory=dict)


def camera_times_s(timeline, camera: str) -> np.ndarray:
    """(n_frames,) the times of ``camera``'s frames on the timeline, in frame order."""
    fr = timeline.camera_frames[camera]
    sel = np.flatnonzero(fr >= 0)
    return timeline.times_s[sel][np.argsort(fr[sel])]


def check_interleaved(trial, *, max_gap_frames: float = 2.5) -> None:
    """An InputError naming the trial unless it is an interleaved biplane trial AIMT can track.

    Two cameras, each with at least two frames; no instant imaged by both; no stretch where one
    camera has no frame for more than ``max_gap_frames`` of its own frame periods (missing frames).
    Different frame counts and small timing jitter are fine.
    """
    path = trial.path
    if len(trial.cameras) != 2:
        raise InputError(f"{path}: method aimt needs an interleaved biplane trial (2 cameras, this has "
                         f"{len(trial.cameras)})")
    tl = trial.timeline()                  # non-increasing frame times are an InputError here
    for c in tl.camera_names:
        n = int(np.sum(tl.camera_frames[c] >= 0))
        if n < 2:
            raise InputError(f"{path}: camera {c} has {n} frame(s); method aimt needs at least 2 per camera")
    both = np.flatnonzero(tl.n_cameras_per_instant > 1)
    if len(both):
        raise InputError(f"{path}: instant {int(both[0])} is imaged by both cameras: not an interleaved trial "
                         f"(use --method single for synchronous biplane)")
    for spec in trial.cameras:
        t = camera_times_s(tl, spec.name)
        gap = np.diff(t)
        period = 1.0 / float(spec.frame_rate_hz)
        bad = np.flatnonzero(gap > max_gap_frames * period)
        if len(bad):
            k = int(bad[0])
            raise InputError(f"{path}: camera {spec.name} has no frame between {t[k]:.4f} s and {t[k + 1]:.4f} s "
                             f"({gap[k] / period:.1f} frame periods: missing frames); method aimt interpolates "
                             f"between neighbouring frames")


def synthesise_view(trial, camera: str, index: int, aimt: AimtConfig | None = None, *, timeline=None,
                    frame_times_s: np.ndarray | None = None) -> Synthesised | None:
    """Stage 2 for one view: ``camera``'s image at timeline instant ``index`` of ``trial``, as AIMT makes it.

    Interpolated between the camera's frames before and after the instant (dense flow both ways),
    extrapolated at the ends when ``aimt.ends == 'extrapolate'`` (None with 'single'); the camera's
    own frame (mode 'frame', reliability 1) when it imaged the instant.

    Parameters
    ----------
    trial : :class:`core.io.trial.Trial` (interleaved biplane; not checked here).
    camera : camera name.
    index : 0-based timeline instant.
    aimt : :class:`AimtConfig` (flow method, DIS preset, forward-backward sigma, ends); default the defaults.
    timeline, frame_times_s : the trial's timeline and ``camera``'s frame times (s), when known (speed).

    Returns
    -------
    :class:`core.registration.frame_interpolation.Synthesised` ((H, W) float32 image in the frames' range,
    (H, W) reliability in [0, 1], mode, frames used) or None.
    """
    a = aimt or AimtConfig()
    tl = timeline if timeline is not None else trial.timeline()
    t = camera_times_s(tl, camera) if frame_times_s is None else frame_times_s
    return synthesise_at(trial.frames(camera), t, float(tl.times_s[int(index)]), method=a.flow_method,
                         preset=a.dis_preset, sigma_px=a.fb_sigma_px, extrapolate=a.ends == "extrapolate")


def with_rotation_of(T_world_from_model: np.ndarray, T_rotation: np.ndarray, centre_model_mm) -> np.ndarray:
    """(4, 4) the pose with ``T_rotation``'s rotation and ``T_world_from_model``'s position of the model point
    ``centre_model_mm`` (3,) (stage 1 with ``aimt.pf_rotation = false``: the particle filter's centre,
    constant velocity's rotation)."""
    c = np.asarray(centre_model_mm, float).reshape(3)
    R = np.asarray(T_rotation, float)[:3, :3]
    c_w = tf.apply(np.asarray(T_world_from_model, float), c[None])[0]
    return tf.make_pose(R, c_w - R @ c)


class PseudoSyncImages(ImagePyramid):
    """An :class:`ImagePyramid` where an instant also shows the cameras given a synthesised image.

    ``set_synthetic(view, index, synth)`` adds camera ``view`` to instant ``index`` with the
    :class:`core.registration.frame_interpolation.Synthesised` image; its prepared images are
    masked (field of view) where the reliability is below ``reliability_min``.
    """

    def __init__(self, trial, *, polarity: str = "auto", reliability_min: float = 0.5, max_cached: int = 48):
        super().__init__(trial, polarity=polarity, max_cached=max_cached)
        self.reliability_min = float(reliability_min)
        self.synthetic: dict[tuple[str, int], Synthesised] = {}
        self._synth_cache: dict[tuple[str, int, float], FixedImage] = {}

    def set_synthetic(self, view: str, index: int, synth: Synthesised | None) -> None:
        """Set (or with None remove) the synthesised image of ``view`` at ``index``."""
        self._synth_cache = {k: v for k, v in self._synth_cache.items() if (k[0], k[1]) != (view, index)}
        if synth is None:
            self.synthetic.pop((view, index), None)
        else:
            self.synthetic[(view, index)] = synth

    def drop_synthetic_except(self, keep: set[int]) -> None:
        """Forget synthesised images of instants not in ``keep`` (memory)."""
        self.synthetic = {k: v for k, v in self.synthetic.items() if k[1] in keep}
        self._synth_cache = {k: v for k, v in self._synth_cache.items() if k[1] in keep}

    def views_at(self, index: int) -> list[str]:
        return [c for c in self.timeline.camera_names
                if self.timeline.camera_frames[c][index] >= 0 or (c, index) in self.synthetic]

    def is_real(self, view: str, index: int) -> bool:
        return bool(self.timeline.camera_frames[view][index] >= 0)

    def image(self, view: str, index: int) -> np.ndarray | None:
        """(H, W) float32 raw image of ``view`` at ``index``: the frame, or the synthesised one, or None."""
        if self.is_real(view, index):
            return np.asarray(self.trial.frames(view)[int(self.timeline.camera_frames[view][index])], np.float32)
        s = self.synthetic.get((view, index))
        return None if s is None else s.image

    def fixed_image(self, view: str, index: int, scale: float) -> FixedImage:
        synth = self.synthetic.get((view, index))
        if synth is None or self.is_real(view, index):
            return super().fixed_image(view, index, scale)
        key = (view, index, scale)
        fixed = self._synth_cache.get(key)
        if fixed is None:
            fov = detect_fov_mask(synth.image) & synth.reliable_mask(self.reliability_min)
            fixed = prepare_fixed(synth.image, polarity=self.polarity(view).polarity, fov_mask=fov,
                                  level_factor=scale)
            if len(self._synth_cache) > self._max_cached:
                self._synth_cache.clear()
            self._synth_cache[key] = fixed
        return fixed


class AimtTracker(Tracker):
    """A :class:`Tracker` whose images are :class:`PseudoSyncImages` (stage 3 of AIMT).

    Parameters
    ----------
    trial : an interleaved biplane :class:`core.io.trial.Trial`.
    bones : bones to track.
    config : :class:`TrackingConfig` (its multi-view schedule is replaced by ``aimt.levels`` when given).
    aimt : :class:`AimtConfig`.
    """

    def __init__(self, trial, bones: Sequence[str] | None = None, config: TrackingConfig | None = None,
                 aimt: AimtConfig | None = None):
        self.aimt = aimt or AimtConfig()
        config = config or TrackingConfig()
        if self.aimt.levels:
            config = replace(config, multi_view_levels=tuple(self.aimt.levels))
        super().__init__(trial, bones, config)
        self.images = PseudoSyncImages(trial, polarity=self.config.polarity,
                                       reliability_min=self.aimt.reliability_min)
        self.timeline = self.images.timeline
        self.costs.images = self.images
        self._times = {c: camera_times_s(self.timeline, c) for c in self.timeline.camera_names}
        self._pts_model = {b: np.vstack([db.bbox_model_mm, db.centre_model_mm[None]]) for b, db in self.drr_bones.items()}

    # --- stage 2 -------------------------------------------------------------
    def synthesise(self, index: int) -> str:
        """Set the missing camera's synthesised image at ``index``; returns the mode ('single' if none)."""
        mode = "frame"
        for c in self.timeline.camera_names:
            if self.images.is_real(c, index):
                continue
            if (c, index) in self.images.synthetic:
                mode = self.images.synthetic[(c, index)].mode
                continue
            s = synthesise_view(self.trial, c, index, self.aimt, timeline=self.timeline,
                                frame_times_s=self._times[c])
            self.images.set_synthetic(c, index, s)
            mode = "single" if s is None else s.mode
        return mode

    def reliability(self, bone: str, index: int, T_world_from_model: np.ndarray) -> float:
        """Mean reliability of the synthesised view inside ``bone``'s projected box (NaN: none)."""
        vals = []
        for (c, i), s in self.images.synthetic.items():
            if i != index:
                continue
            box = projected_bbox(self.drr_bones[bone], T_world_from_model, self.trial.camera(c), margin_px=2)
            if box is not None:
                u0, v0, u1, v1 = box
                vals.append(float(np.mean(s.reliability[v0:v1, u0:u1])))
        return float(np.mean(vals)) if vals else float("nan")

    # --- stage 1 -------------------------------------------------------------
    def predict(self, bone: str, index: int, prev: int, T_prev: np.ndarray, T_velocity: np.ndarray | None,
                *, seed: int = 0) -> tuple[np.ndarray, dict]:
        """Stage 1: the pose (4, 4) at ``index`` from ``T_prev`` at ``prev``, and each view's template NCC."""
        a = self.aimt
        db = self.drr_bones[bone]
        T_prior = T_prev if T_velocity is None else T_velocity
        cams, sims, wts, scores = [], [], [], {}
        for c in self.timeline.camera_names:
            img0, img1 = self.images.image(c, prev), self.images.image(c, index)
            if img0 is None or img1 is None:
                continue
            cam = self.trial.camera(c)
            box = projected_bbox(db, T_prev, cam, margin_px=4)
            if box is None or box[2] - box[0] < 8 or box[3] - box[1] < 8:
                continue
            drr = render_drr([db], [T_prev], cam, method="splat", roi=box, max_block_px=1.0)
            mask = footprint_mask(drr, dilate_px=3)
            pts_w = tf.apply(T_prev, self._pts_model[bone])
            centre_px = cam.project(tf.apply(T_prev, db.centre_model_mm[None]))[0]
            init = fit_similarity_2d(cam.project(pts_w), cam.project(tf.apply(T_prior @ tf.invert(T_prev), pts_w)),
                                     centre_px).vector
            m = register_template(img0, img1, box, centre_px=centre_px, mask=mask, init=init,
                                  n_particles=a.particles, iterations=a.pf_iterations, sigma_px=a.pf_sigma_px,
                                  sigma_deg=a.pf_sigma_deg, sigma_log_scale=a.pf_sigma_log_scale,
                                  estimate_scale=a.pf_scale, max_patch_px=a.pf_patch_px, seed=seed)
            scores[c] = m.score
            if m.score >= a.pf_min_score:
                cams.append(cam)
                sims.append(m.similarity)
                wts.append(1.0)
        if not cams:
            return T_prior.copy(), scores
        T = pose_from_view_increments(T_prev, self._pts_model[bone], db.centre_model_mm, cams, sims, weights=wts,
                                      T_world_from_model_prior=T_prior, prior_weight=a.prior_weight)
        if not a.pf_rotation:
            T = with_rotation_of(T, T_prior, db.centre_model_mm)
        return T, scores

    def save_synthetic(self, index: int, folder: Path) -> list[Path]:
        """Write the synthesised images of ``index`` as 16-bit PNGs (``<camera>_<index>.png``) and reliabilities."""
        out = []
        for (c, i), s in sorted(self.images.synthetic.items()):
            if i != index:
                continue
            for suffix, img in (("", s.image), ("_reliability", s.reliability)):
                p = Path(folder) / f"{c}_{index:04d}{suffix}.png"
                data = np.clip(np.rint(np.asarray(img, float) * 65535.0), 0, 65535).astype(np.uint16)
                with atomic_path(p, suffix=".png", overwrite=True) as tmp:
                    if not cv2.imwrite(str(tmp), data):
                        raise OSError(f"{p}: could not write PNG")
                out.append(p)
        return out


def reference_score(recent: Sequence[float], window: int) -> float | None:
    """The score re-acquisition compares an instant's with: the best of the last ``window`` of ``recent``.

    ``recent``: the bone's final scores in tracking order since its last keyframe or re-acquisition
    (a re-acquired instant starts the list again). None when empty.
    """
    vals = [float(v) for v in list(recent)[-max(int(window), 1):] if np.isfinite(v)]
    return max(vals) if vals else None


def track_aimt(tracker: AimtTracker, init_poses: dict[str, np.ndarray], instants: Sequence[int] | None = None, *,
               direction: str = "auto", bones: Sequence[str] | None = None, keyframes: Sequence[int] | None = None,
               cancel: CancelToken | None = None) -> Iterator[AimtInstantResult]:
    """Track the bones with AIMT (module docstring); one :class:`AimtInstantResult` per instant, in tracking order.

    Arguments as :meth:`core.registration.tracking.Tracker.track`. Setting ``cancel`` stops before the
    next instant or stage; the instant being worked on is not yielded.
    """
    n = tracker.timeline.n_instants
    instants, names, given, keyframes, order = plan_run(tracker.bones, init_poses, n, instants=instants, bones=bones,
                                                        keyframes=keyframes, direction=direction)
    keyset = set(keyframes)
    est = {b: np.full((n, 4, 4), np.nan) for b in names}
    recent_scores: dict[str, list[float]] = {}    # bone -> scores since its last keyframe / re-acquisition
    save_dir = Path(tracker.aimt.save_interpolated_dir) if tracker.aimt.save_interpolated_dir else None
    seed0 = int(tracker.config.seed)
    for k, (index, step) in enumerate(order):
        if _cancelled(cancel):
            return
        first = k == 0 or order[k - 1][1] != step
        t0 = time.perf_counter()
        _report(cancel, index, "interpolation", "", k, len(order))
        mode = tracker.synthesise(index)
        prev = index - step
        if 0 <= prev < n:
            tracker.synthesise(prev)           # the preceding instant's pair (stage 1's templates)
        tracker.images.drop_synthetic_except({index, prev})
        if save_dir is not None:
            tracker.save_synthetic(index, save_dir)
        t_interp = time.perf_counter() - t0
        real = [c for c in tracker.timeline.camera_names if tracker.images.is_real(c, index)]
        poses, scores, secs, rel, preds, pfs = {}, {}, {}, {}, {}, {}
        t_pred = t_reg = 0.0
        for b in names:
            t_b = time.perf_counter()
            if index in keyset:
                T_guess = given[b][index]
                if not np.all(np.isfinite(T_guess)):
                    raise InputError(f"keyframe {index}: no initial pose for {b}")
                preds[b] = None
            else:
                T_prev = est[b][prev] if 0 <= prev < n and np.all(np.isfinite(est[b][prev])) else None
                if T_prev is None:             # first instant of a run: a keyframe neighbour or the given pose
                    T_guess = given[b][index] if np.all(np.isfinite(given[b][index])) else \
                        predict_initial_pose(given[b], index, step, mode="previous")
                    if T_guess is None:
                        raise InputError(f"no initial pose for {b} at instant {index}: add a keyframe")
                    preds[b] = None
                else:
                    _report(cancel, index, "template motion", b, k, len(order))
                    T_vel = predict_initial_pose(est[b], index, step, mode="velocity")
                    T_guess, pfs[b] = tracker.predict(b, index, prev, T_prev, T_vel,
                                                      seed=seed0 + 7919 * index + 31 * names.index(b))
                    preds[b] = {"aimt": T_guess.copy(), "velocity": None if T_vel is None else T_vel.copy()}
            t_r = time.perf_counter()
            t_pred += t_r - t_b
            wide = index in keyset or first
            _report(cancel, index, "registration", b, k, len(order))
            if _cancelled(cancel):
                return
            got = tracker._register(b, index, T_guess, wide=wide, cancel=cancel)
            if got is None:
                return
            recent = recent_scores.setdefault(b, [])
            if wide:
                recent.clear()
            elif tracker._score_dropped(got[1], reference_score(recent, tracker.aimt.reacquire_window)):
                got = tracker._reacquire(b, index, got, [T_guess, predict_initial_pose(est[b], index, step,
                                                                                       mode="previous")], cancel)
                if got is None:
                    return
                recent.clear()                 # the re-acquired score is the new reference
            t_reg += time.perf_counter() - t_r
            recent.append(float(got[1]))
            est[b][index] = got[0]
            poses[b], scores[b] = got
            rel[b] = tracker.reliability(b, index, got[0])
            secs[b] = time.perf_counter() - t_b + t_interp / len(names)
        yield AimtInstantResult(index, poses, scores, secs, real_camera=real[0] if real else "",
                                interp_mode=mode, reliability=rel, predictions=preds, pf_scores=pfs,
                                stage_seconds={"interpolation": t_interp, "prediction": t_pred,
                                               "registration": t_reg})


# --- two processes ----------------------------------------------------------------
def helper_setup(state: dict, emit, *, trial_path, cfg, aimt, bones) -> None:
    """Helper-process task (:mod:`core.registration.helper_process`): this trial's AimtTracker of ``bones``."""
    state["aimt_tracker"] = AimtTracker(load_trial(trial_path), bones, cfg, aimt)


def helper_track(state: dict, emit, *, init, instants, bones, keyframes, direction="auto") -> None:
    """Helper-process task: AIMT-track ``bones``, emitting each :class:`AimtInstantResult`."""
    gen = track_aimt(state["aimt_tracker"], init, instants, bones=bones, keyframes=keyframes, direction=direction)
    try:
        for r in gen:
            emit(r)
    finally:
        gen.close()


def _merge_into(got: dict, r: AimtInstantResult) -> None:
    g = got.get(r.index)
    if g is None:
        got[r.index] = r
        return
    for name in ("poses", "scores", "seconds", "reliability", "predictions", "pf_scores"):
        getattr(g, name).update(getattr(r, name))
    for k, v in r.stage_seconds.items():
        g.stage_seconds[k] = g.stage_seconds.get(k, 0.0) + v


def track_aimt_bones(tracker: AimtTracker, init_poses: dict[str, np.ndarray], instants: Sequence[int], *,
                     direction: str = "auto", cancel: CancelToken | None = None) -> Iterator[AimtInstantResult]:
    """:func:`track_aimt` of all the tracker's bones, half of them in a helper process where that pays.

    As :func:`core.registration.tracking.track_bones` (``aimt.processes``): each bone's chain is
    independent, so the poses are those of one process. Yields one result per instant with every bone.
    """
    bones = list(tracker.bones)
    instants = [int(i) for i in instants]
    path = getattr(tracker.trial, "path", None)
    if (tracker.aimt.processes < 2 or len(bones) < 2 or len(instants) < 4 or (os.cpu_count() or 1) < 2
            or path is None or not os.path.isfile(path)):
        yield from track_aimt(tracker, init_poses, instants, direction=direction, cancel=cancel)
        return
    n = tracker.timeline.n_instants
    keyframes = common_keyframes({b: init_poses[b] for b in bones}, n)
    mine, theirs = bones[:(len(bones) + 1) // 2], bones[(len(bones) + 1) // 2:]
    got: dict[int, AimtInstantResult] = {}

    def merge(r):
        _merge_into(got, r)

    try:
        h = HelperProcess()
    except OSError:
        yield from track_aimt(tracker, init_poses, instants, direction=direction, cancel=cancel)
        return
    helper_aimt = replace(tracker.aimt, save_interpolated_dir="")      # this process writes them
    setup = ("core.registration.aimt:helper_setup",
             {"trial_path": str(Path(tracker.trial.path).resolve()), "cfg": tracker.config, "aimt": helper_aimt,
              "bones": theirs})
    task = ("core.registration.aimt:helper_track",
            {"init": {b: init_poses[b] for b in theirs}, "instants": instants, "bones": theirs,
             "keyframes": keyframes, "direction": direction})
    local = track_aimt(tracker, init_poses, instants, bones=mine, keyframes=keyframes, direction=direction,
                       cancel=cancel)
    yield from split_with_helper(h, setup, task, local, got, merge, bones, cancel)
