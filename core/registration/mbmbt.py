"""Multibody model-based tracking (MbMBT) for single-plane fluoroscopy.

Method of ../shared/papers/000 §2.3 (Eq. 1-3), three steps:

1. **Single-body tracking** of femur and tibia (:class:`core.registration.tracking.Tracker`).
   The ligament-ratio model predicts ``phi = L3D / L2D`` per ligament from the
   step-1 joint coordinates (deviations from the CT pose) and gives the target
   lengths ``L3D = phi * L2D`` (``L2D`` measured on the step-1 poses: the
   projection on the mid-sagittal plane is what a mediolateral view fixes well).
2. **Two-level multibody registration** per instant: the femur and tibia DRRs
   are summed into one image scored against the radiograph (GC). Outer
   optimiser: 11 parameters (6 DOF of the femur, the tibia's DOF except its
   translation along the camera's optical axis). For each outer candidate an
   inner Brent search over that tibial translation minimises Eq. (1)
   ``sum_l (L*_l - L_l)^2 + sum_c S_c^2``.
3. After step 2 over the trial, cubic polynomials ``F_l(theta_F)`` of each
   ligament length and ``F_c(theta_F)`` of each compartment's vertical shift
   ``S_V`` against flexion; then per instant a 12-DOF optimisation of the
   hybrid objective Eq. (2)-(3)::

       (2 - GC) + E / (E + (|l| + |c|) * delta^2),
       E = sum_l (L*_l - F_l(theta_F))^2 + sum_c (S*_V,c - F_c(theta_F))^2

   where GC is the *sum* of the horizontal and vertical gradient NCCs (range
   [-2, 2], as in the papers' Eq. 1; :func:`core.registration.similarity.gradient_correlation`
   returns their mean, so GC = 2 * mean).

Poses are searched as increments about each bone's attenuation centroid in the
camera axes (x, y in-plane, z along the optical axis): one
:class:`core.registration.increment.PoseIncrement` per bone, as in single-body tracking. Femur and tibia volumes are assumed to come from one CT
scan (shared scanner frame) unless ``T_femur_from_tibia_ct`` is given.
"""
from __future__ import annotations

import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from core.errors import InputError
from core.geometry import transforms as tf
from core.io.trial import load_trial
from core.knee.kinematics import joint_from_relative_pose, relative_acs_pose
from core.knee.model import (
    contact_shifts,
    default_ratio_model,
    fit_flexion_polynomial,
    knee_model_for_trial,
    ligament_lengths_2d_mm,
    ligament_lengths_mm,
    predict_ligament_lengths_mm,
)
from core.registration.costs import gauss_newton_steps
from core.registration.helper_process import HelperProcess, numba_threads
from core.registration.increment import PoseIncrement, viewing_ray_cam
from core.registration.optimize import brent_scalar, least_squares_fd, minimize
from core.registration.settings import MbmbtConfig
from core.registration.similarity import (
    gc_fixed_unit_vector,
    gc_unit_vectors,
    gradient_correlation,
)
from core.registration.stages import profile_peak
from core.registration.tracking import Tracker, common_keyframes
from core.render.drr import combined_bbox, render_drr

__all__ = ["hybrid_objective", "eq1_mm2", "KneeTerms", "MultibodyRegistrar", "run_mbmbt", "MbmbtProgress", "MbmbtResult",
           "step1_tracking_config"]


def hybrid_objective(gc_sum: float, E: float, n_terms: int, delta_mm: float) -> float:
    """Eq. (2): ``(2 - GC) + E / (E + n_terms * delta^2)``.

    Parameters
    ----------
    gc_sum : gradient correlation as the sum of the two gradient NCCs ([-2, 2]).
    E : Eq. (3) model deviation, mm^2.
    n_terms : number of ligaments + compartments (|l| + |c|).
    delta_mm : weight parameter delta (mm).
    """
    return (2.0 - gc_sum) + E / (E + n_terms * delta_mm ** 2)


class KneeTerms:
    """Fast evaluation of the knee-model quantities for one relative pose.

    Wraps :mod:`core.knee.model` so the optimisers call one method:
    :meth:`terms` -> (L3D per ligament (n_l,), S per compartment (n_c,),
    S_V per compartment (n_c,)) for ``T_femur_from_tibia`` in model frames.
    """

    def __init__(self, model):
        self.model = model
        self.ligaments = list(model.ligaments)
        self.compartments = ["medial", "lateral"]

    def lengths(self, T_femur_from_tibia: np.ndarray) -> np.ndarray:
        """(n_l,) 3D ligament lengths, mm."""
        L = ligament_lengths_mm(self.model, T_femur_from_tibia)
        return np.array([float(np.asarray(L[n]).reshape(-1)[0]) for n in self.ligaments])

    def lengths_2d(self, T_femur_from_tibia: np.ndarray) -> np.ndarray:
        """(n_l,) ligament lengths projected on the mid-sagittal plane, mm."""
        L = ligament_lengths_2d_mm(self.model, T_femur_from_tibia)
        return np.array([float(np.asarray(L[n]).reshape(-1)[0]) for n in self.ligaments])

    def terms(self, T_femur_from_tibia: np.ndarray):
        """(L3D (n_l,), S (n_c,), S_V (n_c,)), mm: ligament lengths, contact shifts, vertical contact shifts."""
        L = self.lengths(T_femur_from_tibia)
        cs = contact_shifts(self.model, T_femur_from_tibia)
        S = np.array([float(np.asarray(cs[c][0]).reshape(-1)[0]) for c in self.compartments])
        SV = np.array([float(np.asarray(cs[c][1]).reshape(-1)[0]) for c in self.compartments])
        return L, S, SV

    def flexion_deg(self, T_femur_from_tibia: np.ndarray) -> float:
        """Grood-Suntay flexion (deg) of a relative pose."""
        T_facs_from_tacs = relative_acs_pose(T_femur_from_tibia, self.model.T_femur_from_acs,
                                             self.model.T_tibia_from_acs)
        J = joint_from_relative_pose(T_facs_from_tacs, self.model.side)
        return float(np.asarray(J.flexion_deg).reshape(-1)[0])


def eq1_mm2(terms: KneeTerms, T_femur_from_tibia: np.ndarray, L_target: np.ndarray, contact_weight: float) -> float:
    """Eq. (1), mm^2: ``sum_l (L*_l - L_l)^2 + contact_weight * sum_c S_c^2`` at a (4, 4) relative pose."""
    L, S, _ = terms.terms(T_femur_from_tibia)
    return float(np.sum((L - L_target) ** 2) + contact_weight * np.sum(S ** 2))


class MultibodyRegistrar:
    """Steps 2 and 3 of MbMBT for one single-plane trial.

    Poses are searched as increments (:class:`core.registration.increment.PoseIncrement`)
    of each bone about its centre in the camera's axes: femur ``x[:6]``, tibia
    the next 5 (step 2: all but its translation along the optical axis) or 6 (step 3).

    Parameters
    ----------
    tracker : a :class:`core.registration.tracking.Tracker` of femur and tibia (its DRR
        bones, prepared radiographs and camera are reused).
    terms : :class:`KneeTerms` of the subject's knee model.
    params : :class:`MbmbtConfig`.
    """

    def __init__(self, tracker, terms: KneeTerms, params: MbmbtConfig):
        self.tracker = tracker
        self.images = tracker.images
        self.terms = terms
        self.params = params
        self.bones = [tracker.drr_bones["femur"], tracker.drr_bones["tibia"]]

    # --- shared pieces ---------------------------------------------------------
    def _setup(self, index: int, T_world_from_femur_init: np.ndarray, T_world_from_tibia_init: np.ndarray):
        """(level camera, fixed image, roi, femur increment, tibia increment) at the steps' ``scale``.

        The roi is the union of the bones' projected boxes at the initial poses,
        grown by the margin and the search range.
        """
        images = self.images
        views = images.views_at(index)
        if len(views) != 1:
            raise InputError(f"instant {index}: MbMBT needs exactly one view, got {len(views)}")
        view = views[0]
        cam_full = images.trial.camera(view)
        s = self.params.scale
        cam = images.camera(view, s)
        fixed = images.fixed_image(view, index, s)
        pad = int(round((self.tracker.config.roi_margin_px + 2 * self.params.search_translation_mm
                         * cam_full.focal_length_px[0] / max(np.linalg.norm(cam_full.source_world_mm), 1.0)) * s)) + 2
        roi = combined_bbox(self.bones, [T_world_from_femur_init, T_world_from_tibia_init], cam, margin_px=pad)
        if roi is None:
            raise InputError(f"instant {index}: femur and tibia project outside the image")
        inc_femur = PoseIncrement.about_centre_of(T_world_from_femur_init, self.bones[0].centre_model_mm,
                                                  cam_full, view)
        inc_tibia = PoseIncrement.about_centre_of(T_world_from_tibia_init, self.bones[1].centre_model_mm,
                                                  cam_full, view)
        return cam, fixed, roi, inc_femur, inc_tibia

    def _combined_drr(self, cam, roi):
        """``drr(T_world_from_femur, T_world_from_tibia)``: the combined splatted DRR, each bone's image cached.

        Finite-difference Jacobian columns move one bone at a time, so the
        other bone's DRR is reused (the sum is the same as rendering both).
        """
        caches = ({}, {})

        def one(k, T_world_from_model):
            key = T_world_from_model.tobytes()
            img = caches[k].get(key)
            if img is None:
                if len(caches[k]) >= 16:
                    caches[k].clear()
                img = render_drr([self.bones[k]], [T_world_from_model], cam, method="splat", roi=roi)
                caches[k][key] = img
            return img

        def drr(T_world_from_femur, T_world_from_tibia):
            return (one(0, np.ascontiguousarray(T_world_from_femur, dtype=float))
                    + one(1, np.ascontiguousarray(T_world_from_tibia, dtype=float)))
        return drr

    def _gc_residual(self, cam, fixed, roi):
        """``r(T_world_from_femur, T_world_from_tibia)``, ``||r||^2 = 4 - 4 GC`` of the combined DRR (GC: mean NCC)."""
        fvec = gc_fixed_unit_vector(fixed, roi=roi)
        drr = self._combined_drr(cam, roi)

        def r(T_world_from_femur, T_world_from_tibia):
            moving = drr(T_world_from_femur, T_world_from_tibia)
            return gc_unit_vectors(fixed, moving, roi=roi, fixed_part=False)[0] - fvec
        return r

    def _gc_sum(self, cam, fixed, roi, T_world_from_femur, T_world_from_tibia) -> float:
        """GC as the sum of the two gradient NCCs ([-2, 2]) of the combined splatted DRR."""
        drr = render_drr(self.bones, [T_world_from_femur, T_world_from_tibia], cam, method="splat", roi=roi)
        return 2.0 * gradient_correlation(fixed, drr, roi=roi)

    # --- step 2 ------------------------------------------------------------------
    def inner_tibial_z(self, T_world_from_femur: np.ndarray, T_world_from_tibia_z0: np.ndarray, axis_world: np.ndarray,
                       L_target: np.ndarray) -> tuple[float, float]:
        """Eq. (1): Brent search of the tibial translation along ``axis_world`` (contact term times ``contact_weight``).

        ``T_world_from_tibia(z) = translate(z * axis_world) @ T_world_from_tibia_z0``.
        Returns (z_mm, cost_mm2).
        """
        T_femur_from_world = tf.invert(T_world_from_femur)
        T_femur_from_tibia_z0 = T_femur_from_world @ T_world_from_tibia_z0
        axis_femur = T_femur_from_world[:3, :3] @ axis_world
        T_femur_from_tibia = T_femur_from_tibia_z0.copy()
        terms = self.terms
        w_contact = float(self.params.contact_weight)

        def eq1(z_mm: float) -> float:
            T_femur_from_tibia[:3, 3] = T_femur_from_tibia_z0[:3, 3] + z_mm * axis_femur
            return eq1_mm2(terms, T_femur_from_tibia, L_target, w_contact)

        r = self.params.brent_range_mm
        z, f, _ = brent_scalar(eq1, -r, r, xtol=self.params.brent_xtol_mm)
        return float(z), float(f)

    def step2_instant(self, index: int, T_world_from_femur_step1: np.ndarray, T_world_from_tibia_step1: np.ndarray,
                      L_target: np.ndarray):
        """Two-level registration of one instant from the step-1 poses.

        Returns (T_world_from_femur, T_world_from_tibia, gc_sum).
        """
        p = self.params
        cam, fixed, roi, inc_femur, inc_tibia = self._setup(index, T_world_from_femur_step1, T_world_from_tibia_step1)
        axis_world = inc_femur.R_world_from_axes[:, 2]
        lower, upper = p.box([range(6), [0, 1, 3, 4, 5]])

        def poses(x):
            T_world_from_femur = inc_femur.pose(x[:6])
            delta_tibia = np.array([x[6], x[7], 0.0, x[8], x[9], x[10]])
            T_world_from_tibia_z0 = inc_tibia.pose(delta_tibia)
            z_mm, _ = self.inner_tibial_z(T_world_from_femur, T_world_from_tibia_z0, axis_world, L_target)
            T_world_from_tibia = T_world_from_tibia_z0.copy()
            T_world_from_tibia[:3, 3] += z_mm * axis_world
            return T_world_from_femur, T_world_from_tibia

        if p.step2_optimizer == "lm":
            r = self._gc_residual(cam, fixed, roi)
            h6 = gauss_newton_steps(cam, inc_femur.centre_world_mm, roi, single_view=True)
            h = np.concatenate([h6, h6[[0, 1, 3, 4, 5]]])
            res = least_squares_fd(lambda x: r(*poses(x)), np.zeros(11), lower, upper, h,
                                   max_evals=p.step2_max_evals, solver=p.lm_solver)
            T_world_from_femur, T_world_from_tibia = poses(res.x)
            return (T_world_from_femur, T_world_from_tibia,
                    self._gc_sum(cam, fixed, roi, T_world_from_femur, T_world_from_tibia))

        def cost(x):
            return -self._gc_sum(cam, fixed, roi, *poses(x))

        res = minimize(cost, np.zeros(11), lower, upper, method=p.step2_optimizer,
                       seed=self.tracker.config.seed + 104729 + index, max_evals=p.step2_max_evals)
        T_world_from_femur, T_world_from_tibia = poses(res.x)
        return T_world_from_femur, T_world_from_tibia, -float(res.fun)

    # --- full-resolution depth of the pair --------------------------------------
    def depth_profile(self, index: int, T_world_from_femur: np.ndarray,
                      T_world_from_tibia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Both bones moved by one translation along the viewing ray through the knee.

        The combined splatted DRR is scored at full resolution every
        ``depth_scan_step_mm`` within +/- ``depth_scan_mm``; the pair goes to
        the profile's peak (:func:`core.registration.stages.profile_peak`). The relative
        pose, hence the kinematics, is unchanged. Returns (T_world_from_femur, T_world_from_tibia).
        """
        p = self.params
        images = self.images
        view = images.views_at(index)[0]
        cam = images.trial.camera(view)
        knee_world_mm = 0.5 * (tf.apply(T_world_from_femur, self.bones[0].centre_model_mm)
                               + tf.apply(T_world_from_tibia, self.bones[1].centre_model_mm))
        if p.depth_scan_mm <= 0 or images.pixel_mm(view, knee_world_mm, 1.0) > p.depth_max_pixel_mm:
            return T_world_from_femur, T_world_from_tibia
        ray_world = cam.R.T @ viewing_ray_cam(cam, knee_world_mm)
        step_mm = max(float(p.depth_scan_step_mm), 1e-3)
        offsets_mm = np.arange(-float(p.depth_scan_mm), float(p.depth_scan_mm) + 0.5 * step_mm, step_mm)
        fixed = images.fixed_image(view, index, 1.0)
        roi = combined_bbox(self.bones, [T_world_from_femur, T_world_from_tibia], cam,
                            margin_px=self.tracker.config.roi_margin_px)
        if roi is None:
            return T_world_from_femur, T_world_from_tibia
        # T_shift: (4, 4) a translation of both bones in the world frame (applied on the left)
        scores = np.array([self._gc_sum(cam, fixed, roi, T_shift @ T_world_from_femur, T_shift @ T_world_from_tibia)
                           for T_shift in (tf.translation_pose(o * ray_world) for o in offsets_mm)])
        T_shift = tf.translation_pose(profile_peak(offsets_mm, scores, step_mm) * ray_world)
        return T_shift @ T_world_from_femur, T_shift @ T_world_from_tibia

    # --- step 3 ------------------------------------------------------------------
    def model_residuals(self, T_femur_from_tibia: np.ndarray, F_lig: Sequence[Callable],
                        F_sv: Sequence[Callable]) -> np.ndarray:
        """(|l| + |c|,) mm: L*3D - F^l(theta_F) per ligament, then S*V - F^c(theta_F) per compartment."""
        L, _, SV = self.terms.terms(T_femur_from_tibia)
        th = self.terms.flexion_deg(T_femur_from_tibia)
        Fl = np.array([f(th) for f in F_lig])
        Fc = np.array([f(th) for f in F_sv])
        return np.concatenate([L - Fl, SV - Fc])

    def model_deviation(self, T_femur_from_tibia: np.ndarray, F_lig: Sequence[Callable],
                        F_sv: Sequence[Callable]) -> float:
        """Eq. (3): E (mm^2) for a relative pose given the flexion polynomials."""
        e = self.model_residuals(T_femur_from_tibia, F_lig, F_sv)
        return float(e @ e)

    def step3_instant(self, index: int, T_world_from_femur_step2: np.ndarray, T_world_from_tibia_step2: np.ndarray,
                      F_lig, F_sv):
        """12-DOF hybrid-objective registration of one instant from the step-2 poses.

        Returns (T_world_from_femur, T_world_from_tibia, objective).
        """
        p = self.params
        cam, fixed, roi, inc_femur, inc_tibia = self._setup(index, T_world_from_femur_step2, T_world_from_tibia_step2)
        n_terms = len(F_lig) + len(F_sv)
        lower, upper = p.box([range(6), range(6)])
        scale = np.array([1, 1, 1, 1, 1, 1.0] * 2) * 0.5  # step 3 refines around step 2
        lower, upper = lower * scale, upper * scale

        def poses(x):
            return inc_femur.pose(x[:6]), inc_tibia.pose(x[6:])

        def objective(T_world_from_femur, T_world_from_tibia):
            E = self.model_deviation(tf.invert(T_world_from_femur) @ T_world_from_tibia, F_lig, F_sv)
            return hybrid_objective(self._gc_sum(cam, fixed, roi, T_world_from_femur, T_world_from_tibia), E,
                                    n_terms, p.delta_mm)

        if p.step3_optimizer == "lm":
            # Eq. (2) as a sum of squares: (2 - 2 GC) = ||r||^2 / 2, and E / (E + K delta^2) is
            # carried by sqrt(rho(E)) times the unit vector of the model deviations (Eq. 3)
            r = self._gc_residual(cam, fixed, roi)
            K = n_terms * p.delta_mm ** 2

            def resid(x):
                T_world_from_femur, T_world_from_tibia = poses(x)
                e = self.model_residuals(tf.invert(T_world_from_femur) @ T_world_from_tibia, F_lig, F_sv)
                E = float(e @ e)
                n = np.sqrt(E)
                model = e * (np.sqrt(E / (E + K)) / n) if n > 0 else e
                return np.concatenate([r(T_world_from_femur, T_world_from_tibia) / np.sqrt(2.0), model])

            h6 = gauss_newton_steps(cam, inc_femur.centre_world_mm, roi, single_view=True)
            res = least_squares_fd(resid, np.zeros(12), lower, upper, np.concatenate([h6, h6]),
                                   max_evals=p.step3_max_evals, solver=p.lm_solver)
            T_world_from_femur, T_world_from_tibia = poses(res.x)
            return T_world_from_femur, T_world_from_tibia, objective(T_world_from_femur, T_world_from_tibia)

        res = minimize(lambda x: objective(*poses(x)), np.zeros(12), lower, upper, method=p.step3_optimizer,
                       seed=self.tracker.config.seed + 1299709 + index, max_evals=p.step3_max_evals)
        T_world_from_femur, T_world_from_tibia = poses(res.x)
        return T_world_from_femur, T_world_from_tibia, float(res.fun)


def predict_target_lengths(terms: KneeTerms, ratio_model, T_femur_from_tibia_step1: np.ndarray) -> np.ndarray:
    """Step 1 -> L3D targets (N, n_l): :func:`core.knee.model.predict_ligament_lengths_mm` as an array.

    ``ratio_model``: ``{ligament: RatioModel}``, or None for a constant phi_CT.
    """
    L = predict_ligament_lengths_mm(terms.model, ratio_model, T_femur_from_tibia_step1)
    return np.column_stack([np.asarray(L[n], float).reshape(-1) for n in terms.ligaments])


def step1_tracking_config(cfg, params: MbmbtConfig):
    """The tracking config of step 1: ``params.step1_levels`` at single-view instants.

    With the papers' GA (``cfg.optimizer == 'ga'``, ``--optimizer ga``) or empty
    ``step1_levels``, step 1 runs ``cfg.levels`` (the GA / CMA-ES schedule of
    the papers' single-body registration).
    """
    from dataclasses import replace
    step1 = () if cfg.optimizer == "ga" else tuple(params.step1_levels)
    return replace(cfg, single_view_levels=step1)


# --- per-step work, run in this process or the helper process -------------------------
def _track(tracker, *, bones, init, instants, keyframes, resume_from=None):
    """Step 1 of ``bones``: yields ('step 1', index, {bone: T}, {bone: seconds}, {bone: score}) per instant.

    ``resume_from``: :meth:`core.registration.tracking.Tracker.track` (finished instants are not yielded).
    """
    gen = tracker.track({b: init[b] for b in bones}, instants, bones=bones, keyframes=keyframes,
                        resume_from=resume_from)
    try:
        for r in gen:
            yield ("step 1", r.index, r.poses, r.seconds, r.scores)
    finally:
        gen.close()


def _step2(reg: "MultibodyRegistrar", *, items):
    """Step 2 of ``items`` [(index, Tf1, Tt1, L_target)]: yields ('step 2', index, (Tf, Tt), seconds)."""
    for i, Tf1, Tt1, L in items:
        t0 = time.perf_counter()
        Tf, Tt, _ = reg.step2_instant(i, Tf1, Tt1, L)
        yield ("step 2", i, (Tf, Tt), time.perf_counter() - t0)


def _step3(reg: "MultibodyRegistrar", *, items, F_lig, F_sv):
    """Step 3 and the depth profile of ``items`` [(index, Tf2, Tt2)]: yields ('step 3', index, (Tf, Tt, GC femur,
    GC tibia), seconds)."""
    tr, s = reg.tracker, reg.params.scale
    for i, Tf2, Tt2 in items:
        t0 = time.perf_counter()
        Tf, Tt, _ = reg.step3_instant(i, Tf2, Tt2, F_lig, F_sv)
        Tf, Tt = reg.depth_profile(i, Tf, Tt)
        sf = tr.similarity("femur", Tf, i, scale=s, method="splat")
        st = tr.similarity("tibia", Tt, i, scale=s, method="splat")
        yield ("step 3", i, (Tf, Tt, sf, st), time.perf_counter() - t0)


def helper_setup(state: dict, emit, *, trial_path, cfg, params) -> None:
    """Helper-process task: load the trial and build its step-1 Tracker (see :mod:`core.registration.helper_process`)."""
    state["tracker"] = Tracker(load_trial(trial_path), ["femur", "tibia"], cfg)
    state["params"] = params


def helper_model(state: dict, emit, *, model) -> None:
    """Helper-process task: the subject's knee model for steps 2-3."""
    state["reg"] = MultibodyRegistrar(state["tracker"], KneeTerms(model), state["params"])


def helper_track(state: dict, emit, **kw) -> None:
    for item in _track(state["tracker"], **kw):
        emit(item)


def helper_step2(state: dict, emit, **kw) -> None:
    for item in _step2(state["reg"], **kw):
        emit(item)


def helper_step3(state: dict, emit, **kw) -> None:
    for item in _step3(state["reg"], **kw):
        emit(item)


def _start_helper(trial, cfg, params: "MbmbtConfig", n_instants: int):
    """A :class:`core.registration.helper_process.HelperProcess` set up for this trial, or None (one process)."""
    if params.processes < 2 or n_instants < 4 or (os.cpu_count() or 1) < 2:
        return None
    try:
        h = HelperProcess()
    except OSError:              # no second interpreter to start here: one process
        return None
    h.submit("core.registration.mbmbt:helper_setup", trial_path=str(Path(trial.path).resolve()), cfg=cfg, params=params)
    return h


@dataclass
class MbmbtProgress:
    """One finished piece of an MbMBT run: ``step`` of ``bone`` ('both' after step 1) at ``index``.

    ``done`` of ``total`` pieces: step 1 counts per bone and instant, steps 2 and 3 per instant.
    """

    step: str
    index: int
    bone: str
    done: int = 0
    total: int = 0


@dataclass
class MbmbtResult:
    """Result of :func:`run_mbmbt` over a timeline of N instants.

    Attributes
    ----------
    poses : bone -> (N, 4, 4) T_world_from_model after step 3 (NaN = not reached).
    scores : bone -> (N,) GC (mean of the two gradient NCCs) at the steps' scale.
    seconds : bone -> (N,) wall time, s (steps 2-3's time split evenly between the bones).
    steps : {'step1': {bone: (N, 4, 4)}, 'step2': {bone: (N, 4, 4)}}.
    interrupted : the run was cancelled (or Ctrl-C): only finished instants hold poses.
    step1_scores : bone -> (N,) the step-1 (single-body) similarity (NaN = not reached); with the
        steps' poses, what a resumed run needs (:func:`run_mbmbt` ``resume_from``).
    """

    poses: dict
    scores: dict
    seconds: dict
    steps: dict
    interrupted: bool = False
    step1_scores: dict = None


def run_mbmbt(trial, init: dict, instants: Sequence[int], tracking, params: MbmbtConfig, *,
              cancel=None, model=None, ratio_model="default", resume_from: dict | None = None):
    """Run the three MbMBT steps over ``instants`` of a single-plane trial (a generator).

    Parameters
    ----------
    trial : core.io.trial.Trial with bones femur and tibia and one camera.
    init : bone -> (N, 4, 4) initial guesses / keyframes (NaN lines = none).
    tracking : :class:`core.registration.settings.TrackingConfig`; step 1 runs it
        with ``single_view_levels`` replaced by ``params.step1_levels``
        (:func:`step1_tracking_config`).
    params : :class:`core.registration.settings.MbmbtConfig`.
    cancel : optional :class:`core.cancel.CancelToken`, checked after every
        finished piece: the run stops and its result holds what was finished.
    model, ratio_model : knee model (default: :func:`core.knee.model.knee_model_for_trial`)
        and ligament-ratio model (default: the packaged one; None = constant phi).
    resume_from : an interrupted run of the same instants to continue (:class:`MbmbtResult` fields as
        a dict: ``steps``, ``poses``, ``scores``, ``seconds``, ``step1_scores``, each bone -> (N, ...)).
        What it finished is kept and not run again: step 1 goes on from its chain (an instant is
        finished when both bones have a step-1 pose and score), steps 2 and 3 run only where both
        bones lack that step's pose; the step-3 polynomials are fitted over every instant's step-2
        poses, so the result is the uninterrupted run's.

    Yields
    ------
    :class:`MbmbtProgress` per finished piece, then one :class:`MbmbtResult`
    (the last item). With ``params.processes = 2`` a helper process
    (:mod:`core.registration.helper_process`) takes half of the work: the
    tibia's step 1 while this process tracks the femur, then every other
    instant of steps 2 and 3, each process on one numba thread; the results
    are the same as in one process (``processes = 1``). Closing the generator
    early stops the helper.
    """

    if len(trial.cameras) != 1:
        raise InputError(f"{trial.path}: method mbmbt needs a single-plane trial ({len(trial.cameras)} cameras)")
    for b in ("femur", "tibia"):
        if b not in [x.name for x in trial.bones]:
            raise InputError(f"{trial.path}: method mbmbt needs bones femur and tibia")
    n = trial.timeline().n_instants
    inst = sorted(set(int(i) for i in instants))
    cfg = step1_tracking_config(tracking, params)
    init = {b: np.array(init[b], dtype=float).reshape(-1, 4, 4) for b in ("femur", "tibia")}
    init = {b: np.concatenate([P, np.full((max(0, n - len(P)), 4, 4), np.nan)])[:n] for b, P in init.items()}
    keyframes = common_keyframes(init, n)

    poses = {b: np.full((n, 4, 4), np.nan) for b in ("femur", "tibia")}
    step1 = {b: np.full((n, 4, 4), np.nan) for b in ("femur", "tibia")}
    step2 = {b: np.full((n, 4, 4), np.nan) for b in ("femur", "tibia")}
    scores = {b: np.full(n, np.nan) for b in ("femur", "tibia")}
    secs = {b: np.full(n, 0.0) for b in ("femur", "tibia")}
    score1 = {b: np.full(n, np.nan) for b in ("femur", "tibia")}
    resume1 = None
    if resume_from is not None:
        _resume_arrays(resume_from, n, poses, step1, step2, scores, secs, score1)
        both = lambda P, i: all(np.all(np.isfinite(P[b][i])) for b in ("femur", "tibia"))  # noqa: E731
        resume1 = {"done": [i for i in inst if both(step1, i) and all(np.isfinite(score1[b][i]) for b in score1)],
                   "poses": step1, "scores": score1}
    total = 4 * len(inst)
    pending: list[MbmbtProgress] = []
    count = [0]
    if resume1 is not None:                           # pieces finished before the interruption
        count[0] = (2 * len(resume1["done"]) + sum(all(np.all(np.isfinite(step2[b][i])) for b in step2) for i in inst)
                    + sum(all(np.all(np.isfinite(poses[b][i])) for b in poses) for i in inst))

    def record(item) -> None:
        step, i, res, dt = item[:4]
        if step == "step 1":
            for b in res:
                step1[b][i] = res[b]
                secs[b][i] += dt[b]
                if len(item) > 4:
                    score1[b][i] = item[4][b]
                pending.append(MbmbtProgress(step, i, b))
            return
        if step == "step 2":
            step2["femur"][i], step2["tibia"][i] = res
        else:
            poses["femur"][i], poses["tibia"][i], scores["femur"][i], scores["tibia"][i] = res
        for b in ("femur", "tibia"):
            secs[b][i] += dt / 2
        pending.append(MbmbtProgress(step, i, "both"))

    class _Stop(Exception):
        pass

    def drain():
        while pending:
            ev = pending.pop(0)
            count[0] += 1
            ev.done, ev.total = count[0], total
            yield ev
        if cancel is not None and cancel.is_set():
            raise _Stop

    helper = _start_helper(trial, cfg, params, len(inst))   # starts while this process prepares its bones

    def run_local(items, task=None):
        """Record this process's items (pumping the helper's meanwhile), then wait for the helper's ``task``."""
        for item in items:
            record(item)
            if helper:
                helper.pump(record)
            yield from drain()
        if helper and task is not None:
            while not helper.done(task):
                helper.pump(record, timeout_s=0.2)
                yield from drain()
            helper.wait(task, on_item=record)
            yield from drain()

    finished = interrupted = False
    try:
        tracker = Tracker(trial, ["femur", "tibia"], cfg)
        with numba_threads(1 if helper else None):
            task = None
            if helper:
                task = helper.submit("core.registration.mbmbt:helper_track", bones=["tibia"],
                                     init={"tibia": init["tibia"]}, instants=inst, keyframes=keyframes,
                                     resume_from=resume1)
            yield from run_local(_track(tracker, bones=["femur"] if helper else ["femur", "tibia"], init=init,
                                        instants=inst, keyframes=keyframes, resume_from=resume1))
            if model is None:  # built while the helper (started later) finishes the tibia
                model = knee_model_for_trial(trial)
            if helper:
                yield from run_local((), task)
                helper.wait(helper.submit("core.registration.mbmbt:helper_model", model=model), on_item=record)
            terms = KneeTerms(model)
            if ratio_model == "default":
                ratio_model = default_ratio_model()
            reg = MultibodyRegistrar(tracker, terms, params)

            Tf1, Tt1 = step1["femur"][inst], step1["tibia"][inst]
            T_femur_from_tibia_1 = np.array([tf.invert(a) @ b for a, b in zip(Tf1, Tt1)])
            L_target = predict_target_lengths(terms, ratio_model, T_femur_from_tibia_1)
            items = [(i, Tf1[k], Tt1[k], L_target[k]) for k, i in enumerate(inst)
                     if not (np.all(np.isfinite(step2["femur"][i])) and np.all(np.isfinite(step2["tibia"][i])))]
            task = helper.submit("core.registration.mbmbt:helper_step2", items=items[1::2]) if helper else None
            yield from run_local(_step2(reg, items=items[0::2] if helper else items), task)

            flex2, L2s, SV2 = [], [], []
            for i in inst:
                T_femur_from_tibia = tf.invert(step2["femur"][i]) @ step2["tibia"][i]
                L, _, SV = terms.terms(T_femur_from_tibia)
                flex2.append(terms.flexion_deg(T_femur_from_tibia))
                L2s.append(L)
                SV2.append(SV)
            flex2, L2s, SV2 = np.array(flex2), np.array(L2s), np.array(SV2)
            order = 3 if len(inst) >= 6 else max(0, len(inst) - 2)
            F_lig = [fit_flexion_polynomial(flex2, L2s[:, j], order=order) for j in range(L2s.shape[1])]
            F_sv = [fit_flexion_polynomial(flex2, SV2[:, j], order=order) for j in range(SV2.shape[1])]
            items = [(i, step2["femur"][i], step2["tibia"][i]) for i in inst
                     if not (np.all(np.isfinite(poses["femur"][i])) and np.all(np.isfinite(poses["tibia"][i]))
                             and np.isfinite(scores["femur"][i]) and np.isfinite(scores["tibia"][i]))]
            task = (helper.submit("core.registration.mbmbt:helper_step3", items=items[1::2], F_lig=F_lig, F_sv=F_sv)
                    if helper else None)
            yield from run_local(_step3(reg, items=items[0::2] if helper else items, F_lig=F_lig, F_sv=F_sv), task)
        finished = True
    except (_Stop, KeyboardInterrupt):
        interrupted = True
    finally:
        if helper:
            helper.close(kill=not finished)
    yield MbmbtResult(poses, scores, secs, {"step1": step1, "step2": step2}, interrupted, step1_scores=score1)


def _resume_arrays(resume_from: dict, n: int, poses, step1, step2, scores, secs, score1) -> None:
    """Copy an interrupted run's arrays (:func:`run_mbmbt` ``resume_from``) into this run's, in place."""
    steps = resume_from.get("steps") or {}
    for dst, src, shape in ((poses, resume_from.get("poses"), (n, 4, 4)), (step1, steps.get("step1"), (n, 4, 4)),
                            (step2, steps.get("step2"), (n, 4, 4)), (scores, resume_from.get("scores"), (n,)),
                            (score1, resume_from.get("step1_scores"), (n,))):
        for b in dst:
            if src is not None and b in src:
                a = np.asarray(src[b], float)
                if a.shape != shape:
                    raise InputError(f"resumed run: {b} has {len(a)} instants, the trial {n}")
                dst[b][...] = a
    sec = resume_from.get("seconds") or {}
    for b in secs:
        if b in sec:
            secs[b][...] = np.nan_to_num(np.asarray(sec[b], float), nan=0.0)
