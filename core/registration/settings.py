"""Typed settings of registration: one stage, single-body tracking, MbMBT.

These dataclasses are the *types* of the run configuration's sections; the
values a run uses come from the packaged ``resources/kneetrack.toml`` merged
with a preset and the user's file (:func:`core.runs.config.load_run_config`).
The dataclass defaults equal the packaged file (checked by
``tests/core/test_config.py``). Field metadata names the allowed values
(``choices``) and bounds (``min``, ``max``, ``gt``), which the loader checks
with a one-line error naming the file and the key.
"""
from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Sequence

import numpy as np

from core.errors import InputError

__all__ = ["REFERENCE_SIZE_PX", "LEVEL_OPTIMIZERS", "LevelConfig", "TrackingConfig", "MbmbtConfig", "AimtConfig"]

#: Image size (px) for which the configured pyramid scales hold.
REFERENCE_SIZE_PX = 512

#: Optimisers a stage can run (registry: :data:`core.registration.stages.STAGES`).
LEVEL_OPTIMIZERS = ("cmaes", "ga", "powell", "nelder-mead", "bobyqa", "lm", "scan", "ray", "tilt", "roll",
                    "ray_starts")


def _f(default, **meta):
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class LevelConfig:
    """One coarse-to-fine stage.

    Attributes
    ----------
    scale : image scale factor of this pyramid level for a 512-px image (1.0 =
        full resolution); other image sizes use ``scale * 512 / max(W, H)``
        clipped to 1, so a level always has about the same pixel count.
    optimizer : 'cmaes' | 'ga' | 'powell' | 'nelder-mead' | 'lm' (trust-region
        Gauss-Newton on the gradient-correlation residual, forward-difference
        Jacobian with steps of about half a pixel of this level: few
        evaluations, local; GC only) | 'scan' | 'ray' (see ``scan_mm``) |
        'tilt' (see ``scan_deg``) | 'roll' (see ``scan_deg``) | 'ray_starts' (see ``scan_mm``).
    max_evals : evaluation budget of this stage (None = optimiser default).
    box_frac : search half-width as a fraction of the configured search box.
    drr_method : 'splat' | 'raymarch'.
    max_block_px : pooled-voxel-block limit of both DRR methods (see
        :func:`core.render.drr.render_drr`); larger is faster and coarser (coarse levels only).
    scan_mm, scan_step_mm : optimizers 'scan' and 'ray': poses every
        ``scan_step_mm`` within +/- ``scan_mm`` along the viewing ray through
        the bone's centre (the direction one view fixes worst). 'scan' refines
        each candidate by 'lm' (``max_evals`` per candidate) and keeps the best
        similarity; 'ray' scores them as they are (other DOF fixed, no budget)
        and moves the bone to the vertex of a parabola through the best
        samples; 'ray_starts' runs CMA-ES (``max_evals`` per start, this
        ``box_frac``) from each and keeps the best similarity.
    scan_deg, scan_step_deg : optimizer 'tilt': rotations every
        ``scan_step_deg`` within +/- ``scan_deg`` about the camera's vertical,
        then horizontal image axis through the bone's centre (the two
        out-of-plane rotations, which one view fixes poorly and a local search
        leaves 2-3 deg off where the similarity has a clear peak); the bone
        turns to the vertex of a parabola through the best samples, per axis.
        Optimizer 'roll': rotations every ``scan_step_deg`` within +/-
        ``scan_deg`` about the bone's long axis (first principal axis of its
        attenuation) through its centre; the best peak and the next-best one
        are each refined by 'lm' (``max_evals``), the best refinement wins
        (:func:`core.registration.stages.roll_stage`).
    max_pixel_mm : optimizer 'ray' only: the stage is skipped when a pixel of
        its level spans more than this at the bone's depth (coarse images: the
        profile is too flat to place the depth, and it wanders); when every
        'ray' stage of a schedule would be skipped, the instant runs ``levels``.
    depth_frac : at instants seen by one view, the search half-width along
        its optical axis as a fraction of this stage's box there (1 = the
        full box; several views fix the depth and keep the box). Below 1 a
        stage searches in-plane and the rotations at about the predicted
        depth and leaves the depth to the full-resolution 'ray' stages: one
        view's coarse levels read depth from a magnification of a fraction of
        a pixel, so a wide depth box there lets the depth wander instant by
        instant.
    starts : the stochastic optimisers 'cmaes' and 'ga' (deterministic ones would repeat one search):
        independent searches from the same pose with different seeds (``max_evals``
        each); the best similarity is kept. A keyframe's coarse search from a 3 mm /
        3 deg guess of a real knee can land in a wrong basin (the femur of a real-knee
        phantom: 7 mm in-plane and 6 deg off at GC 0.38 against the truth's 0.57), and
        other seeds find the right one.
    """

    scale: float = field(metadata=dict(gt=0.0, max=1.0))
    optimizer: str = _f("cmaes", choices=LEVEL_OPTIMIZERS)
    max_evals: int | None = _f(200, min=1)
    box_frac: float = _f(1.0, gt=0.0)
    drr_method: str = _f("splat", choices=("splat", "raymarch"))
    max_block_px: float = _f(0.75, gt=0.0)
    scan_mm: float = _f(8.0, min=0.0)
    scan_step_mm: float = _f(2.0, gt=0.0)
    scan_deg: float = _f(4.0, min=0.0)
    scan_step_deg: float = _f(1.0, gt=0.0)
    max_pixel_mm: float = _f(0.8, gt=0.0)
    depth_frac: float = _f(1.0, gt=0.0, max=1.0)
    starts: int = _f(1, min=1)


@dataclass(frozen=True)
class TrackingConfig:
    """Parameters of single-body tracking.

    Attributes
    ----------
    optimizer : global optimiser of the coarse stages, 'cmaes' (default) or 'ga'
        (population 50, 60 generations, as the papers).
    search_translation_mm : half-width of the translation search box.
    search_rotation_deg : half-width of the rotation search box.
    out_of_plane_factor : search half-width along the optical axis relative to
        ``search_translation_mm`` (out-of-plane is poorly determined).
    keyframe_levels : global stages run first when the initial guess is a
        keyframe or the user's pose (wider search), before the instant's stages.
    keyframe_final_levels : stages run last at such instants when several views
        see them (single-view instants keep the depth their 'ray' stages set),
        after the instant's stages. Default: a 'roll' profile (+/- 8 deg, 1 deg steps,
        full resolution) about the bone's long axis with 'lm' refinements of its
        two best peaks, then CMA-ES at full resolution (300 evaluations,
        +/- 0.9 mm / 0.9 deg) and a ray-marched 'lm': the coarse levels are flat about a
        long bone's own axis and the instant's stages may move only +/- 1.5, 0.6,
        0.18 deg there (the wrist sample's radius spread 3.4 deg RMS about it from
        10 starts within 3 mm / 3 deg; benchmarks/bench_wrist.py).
    levels : coarse-to-fine stages (see :class:`LevelConfig`): CMA-ES (or the
        papers' GA) at 1/4 and 1/2 resolution, Powell at full resolution; run
        where ``multi_view_levels`` / ``single_view_levels`` are empty, at
        single-view instants whose pixels are too coarse for a 'ray' stage,
        and by the papers' GA schedule (``with_optimizer('ga')``).
    multi_view_levels : stages run at instants seen by several views
        (synchronous biplane; empty = ``levels``). Default: the CMA-ES stages
        of ``levels``, then Gauss-Newton ('lm') at full resolution, splatting
        then ray marching (two views condition every DOF, and Powell's 40
        evaluations left about 0.5 deg of rotation error).
    single_view_levels : stages run at instants seen by one view (empty =
        ``levels``). Default: the coarse CMA-ES stages of ``levels``, then at
        full resolution twice a 'ray' profile along the viewing ray (the
        direction one view fixes worst; coarse levels are biased along it)
        followed by an 'lm' refinement.
    similarity : 'gc' (gradient correlation) or 'ncc'.
    polarity : radiograph polarity, 'auto' | 'dark_bone' | 'bright_bone'.
    prediction : initial guess between keyframes: 'velocity' (constant-velocity
        extrapolation) or 'previous'.
    roi_margin_px : margin (full-resolution px) added around the projected box.
    seed : random seed of the stochastic optimisers.
    processes : 2 (default): :func:`track_bones` (the CLI's ``track``) tracks
        half of the bones in a helper process; 1: all in this process.
    drr_bone_model : 'auto' (default; :func:`core.render.drr.auto_bone_model`): from the
        volume's background (the median of its faces). Soft tissue (an unmasked CT crop): each
        voxel's excess attenuation over it, so the bone's partial-volume surface counts with its
        bone fraction, after a one-voxel unsharp mask; air (a segmented or masked volume): the
        threshold model at 150 HU. ``drr_threshold_hu`` and ``drr_subtract_hu`` are then not
        used. 'threshold': those two.
    drr_threshold_hu : the DRR's bone model: CT voxels below this HU contribute
        nothing (:func:`core.render.drr.DrrBone.from_volume` ``threshold_hu``).
        A high threshold cuts the partial-volume rim of a real CT's bone surface,
        so the DRR is smaller than the bone; -1000 keeps every voxel.
    drr_subtract_hu : the DRR renders ``max(mu - mu(drr_subtract_hu), 0)``: the
        bone's contrast against the tissue it displaces (e.g. 40 HU for soft
        tissue); -1000 (default) renders mu itself.
    reacquire_drop : capture range between keyframes: when an instant's final
        similarity falls more than this fraction below the bone's previous
        instant's (0.25: below 75 % of it), the bone is searched again from the
        prediction and from the previous pose with the ``keyframe_levels`` in a
        box ``reacquire_box_factor`` times as wide; the best-scoring result is
        kept (:meth:`core.registration.tracking.Tracker.track`). 0 = off.
    reacquire_box_factor : width of that search box relative to the configured one.
    confidence : after tracking, compute each instant's confidence figures
        (:mod:`core.analysis.confidence`: uncertainty along the rays and about
        the rotation axes, ambiguous optima; ``timeline.csv`` columns, suspects).
    confidence_margin : score drop (GC) defining the uncertainty half-widths and
        an ambiguous optimum (an alternative pose within this of the score).
    confidence_scan_mm : half-range of the ambiguity scan along each view's ray (0 = no scan).
    confidence_restarts : registrations from perturbed starts (+/- 2 mm, 2 deg)
        whose spread is reported (0 = off: each is a full per-instant registration).
    """


    optimizer: str = _f("cmaes", choices=("cmaes", "ga"))
    search_translation_mm: float = _f(6.0, gt=0.0)
    search_rotation_deg: float = _f(6.0, gt=0.0)
    out_of_plane_factor: float = _f(2.0, gt=0.0)
    keyframe_levels: tuple[LevelConfig, ...] = (LevelConfig(0.25, "cmaes", 300, 1.0, "splat", depth_frac=0.25,
                                                              starts=3),)
    keyframe_final_levels: tuple[LevelConfig, ...] = (
        LevelConfig(1.0, "roll", 22, 0.1, "splat", scan_deg=8.0, scan_step_deg=1.0),
        LevelConfig(1.0, "cmaes", 300, 0.15, "splat"),
        LevelConfig(1.0, "lm", 8, 0.03, "raymarch"),
    )
    levels: tuple[LevelConfig, ...] = (
        LevelConfig(0.25, "cmaes", 150, 0.6, "splat"),
        LevelConfig(0.5, "cmaes", 150, 0.25, "splat"),
        LevelConfig(1.0, "powell", 40, 0.06, "raymarch"),
    )
    multi_view_levels: tuple[LevelConfig, ...] = (
        LevelConfig(0.25, "cmaes", 150, 0.6, "splat"),
        LevelConfig(0.5, "cmaes", 150, 0.25, "splat"),
        LevelConfig(1.0, "lm", 22, 0.1, "splat"),
        LevelConfig(1.0, "lm", 8, 0.03, "raymarch"),
    )
    single_view_levels: tuple[LevelConfig, ...] = (
        LevelConfig(0.25, "cmaes", 150, 0.6, "splat", max_block_px=1.0, depth_frac=0.2),
        LevelConfig(0.5, "cmaes", 150, 0.25, "splat", depth_frac=0.2),
        LevelConfig(1.0, "ray", box_frac=0.1, drr_method="splat", scan_mm=4.0, scan_step_mm=1.0),
        LevelConfig(1.0, "lm", 22, 0.1, "splat"),
        LevelConfig(1.0, "ray", box_frac=0.1, drr_method="splat", scan_mm=2.0, scan_step_mm=1.0),
        LevelConfig(1.0, "lm", 8, 0.03, "raymarch"),
    )
    similarity: str = _f("gc", choices=("gc", "ncc"))
    polarity: str = _f("auto", choices=("auto", "dark_bone", "bright_bone"))
    prediction: str = _f("velocity", choices=("velocity", "previous"))
    roi_margin_px: int = _f(12, min=0)
    seed: int = _f(0, min=0)
    processes: int = _f(2, min=1, max=2)
    drr_bone_model: str = _f("auto", choices=("auto", "threshold"))
    drr_threshold_hu: float = _f(150.0, min=-1000.0, max=3000.0)
    drr_subtract_hu: float = _f(-1000.0, min=-1000.0, max=1000.0)
    reacquire_drop: float = _f(0.25, min=0.0, max=1.0)
    reacquire_box_factor: float = _f(3.0, min=1.0)
    confidence: bool = _f(True)
    confidence_margin: float = _f(0.005, gt=0.0)
    confidence_scan_mm: float = _f(20.0, min=0.0)
    confidence_restarts: int = _f(0, min=0)

    def drr_bone_options(self) -> dict:
        """Keyword arguments of :meth:`core.render.drr.DrrBone.from_volume` for this bone model."""
        if self.drr_bone_model == "auto":
            return dict(threshold_hu="auto")
        return dict(threshold_hu=float(self.drr_threshold_hu),
                    subtract_hu=None if self.drr_subtract_hu <= -1000.0 else float(self.drr_subtract_hu))

    def all_levels(self) -> tuple[LevelConfig, ...]:
        """Every stage of every schedule."""
        return (self.keyframe_levels + self.levels + self.multi_view_levels + self.single_view_levels
                + self.keyframe_final_levels)

    def problems(self) -> list[str]:
        """Cross-field problems (empty = valid): e.g. 'lm' stages need gradient correlation."""
        out = []
        for lv in self.all_levels():
            if lv.optimizer in ("lm", "scan", "roll") and self.similarity != "gc":
                out.append(f"optimizer {lv.optimizer!r} needs similarity = 'gc'")
        return out

    def with_optimizer(self, name: str) -> "TrackingConfig":
        """Same config with the global optimiser of the coarse stages replaced.

        'ga' (the papers' schedule) also drops ``single_view_levels`` and
        ``multi_view_levels``, so that every instant runs the GA stages of
        ``levels``. ``keyframe_final_levels`` (local, full resolution) are kept as they are.
        """
        if name not in ("cmaes", "ga"):
            raise InputError(f"optimizer: unknown optimiser {name!r} (choose cmaes or ga)")
        def swap(levels):
            return tuple(replace(lv, optimizer=name, max_evals=None if name == "ga" else lv.max_evals)
                         if lv.optimizer in ("cmaes", "ga") else lv for lv in levels)
        single = () if name == "ga" else swap(self.single_view_levels)
        multi = () if name == "ga" else swap(self.multi_view_levels)
        return replace(self, optimizer=name, levels=swap(self.levels), keyframe_levels=swap(self.keyframe_levels),
                       single_view_levels=single, multi_view_levels=multi)

    def stages_for(self, n_views: int) -> tuple[LevelConfig, ...]:
        """Per-instant stages for an instant seen by ``n_views`` views."""
        if n_views == 1 and self.single_view_levels:
            return tuple(self.single_view_levels)
        if n_views > 1 and self.multi_view_levels:
            return tuple(self.multi_view_levels)
        return tuple(self.levels)

    def box(self, frac: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        """Search box (lower, upper) of the 6-vector increment, camera axes."""
        t, r = self.search_translation_mm * frac, self.search_rotation_deg * frac
        half = np.array([t, t, t * self.out_of_plane_factor, r, r, r])
        return -half, half






@dataclass(frozen=True)
class MbmbtConfig:
    """Parameters of MbMBT: the ``[mbmbt]`` table of the run configuration.

    ``depth_scan_mm`` / ``depth_scan_step_mm``: after step 3 both bones are
    moved together along the viewing ray to the peak of the full-resolution
    similarity of their combined DRR (their relative pose is unchanged):
    steps 2-3 run at ``scale``, whose depth is biased (1-2.5 mm on the
    phantom); 0 turns it off, as do pixels larger than ``depth_max_pixel_mm``
    at the knee.

    ``step1_levels``: stages of step 1 (single-body tracking) at every
    instant: a lighter version of the tracking default's single-view
    schedule (steps 2-3 refine the poses, so step 1 needs less): CMA-ES at
    1/4 resolution, Gauss-Newton at 1/2, profiles of the two out-of-plane
    rotations ('tilt'; steps 2-3 are local and cannot undo 2-3 deg there)
    and a full-resolution ray profile for the depth; where pixels are too coarse
    for it, when empty, or with the papers' GA (tracking optimizer 'ga'),
    the tracking config's ``levels`` (the papers' single-body registration).

    ``contact_weight``: weight of the contact shifts S in step 2's inner search (Eq. 1:
    ``sum_l (L*_l - L_l)^2 + contact_weight * sum_c S_c^2``; 1 = the paper). Default 0: on
    real knees the torus-on-tube contact is 3-5 mm off at the true pose in flexion (condyles
    are not tori), and Eq. 1 then trades tibial depth for it: at the true poses of 8 real-knee
    phantoms its minimum sits the tibia +0.6...+3.0 mm (mean; max 6.1) off along the optical
    axis with the contact term, -1.1...+1.8 mm (max 4.1) without (``bench_mbmbt.py``'s model
    floor). Step 3 still uses the vertical shifts S_V.

    ``processes``: 2 (default) lets a helper process take half of the work
    (:func:`run_mbmbt`); 1 runs everything in this process.
    """


    delta_mm: float = _f(1.0, gt=0.0)
    step2_optimizer: str = _f("lm", choices=("lm", "cmaes", "ga", "powell", "nelder-mead"))
    step2_max_evals: int = _f(48, min=1)
    step3_optimizer: str = _f("lm", choices=("lm", "cmaes", "ga", "powell", "nelder-mead"))
    step3_max_evals: int = _f(39, min=1)
    lm_solver: str = _f("trf", choices=("trf", "normal"))
    search_translation_mm: float = _f(3.0, gt=0.0)
    search_rotation_deg: float = _f(3.0, gt=0.0)
    contact_weight: float = _f(0.0, min=0.0)
    brent_range_mm: float = _f(15.0, gt=0.0)
    brent_xtol_mm: float = _f(0.05, gt=0.0)
    scale: float = _f(0.5, gt=0.0, max=1.0)
    depth_scan_mm: float = _f(4.0, min=0.0)
    depth_scan_step_mm: float = _f(1.0, gt=0.0)
    depth_max_pixel_mm: float = _f(0.8, gt=0.0)
    processes: int = _f(2, min=1, max=2)
    step1_levels: tuple[LevelConfig, ...] = (
        LevelConfig(0.25, "cmaes", 150, 0.6, "splat", max_block_px=1.0, depth_frac=0.2),
        LevelConfig(0.5, "lm", 22, 0.25, "splat", depth_frac=0.2),
        LevelConfig(0.5, "tilt", box_frac=0.25, drr_method="splat", scan_deg=4.0, scan_step_deg=1.0),
        LevelConfig(1.0, "ray", box_frac=0.1, drr_method="splat", scan_mm=4.0, scan_step_mm=1.0),
    )

    def problems(self) -> list[str]:
        """Cross-field problems (empty = valid)."""
        return []

    def box(self, n_bones_dofs: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        t, r = self.search_translation_mm, self.search_rotation_deg
        half6 = np.array([t, t, t, r, r, r])
        half = np.concatenate([half6[list(d)] for d in n_bones_dofs])
        return -half, half


@dataclass(frozen=True)
class AimtConfig:
    """Parameters of AIMT, interleaved biplane tracking: the ``[aimt]`` table (:mod:`core.registration.aimt`).

    Stage 1 (:mod:`core.registration.template_motion`): ``particles``, ``pf_iterations``,
    ``pf_sigma_px`` / ``pf_sigma_deg`` / ``pf_sigma_log_scale`` (initial spreads about the
    constant-velocity 2D motion), ``pf_scale`` (estimate the 2D scale), ``pf_patch_px`` (template
    resampled to at most this many px), ``pf_min_score`` (a view whose template NCC is below this is
    left out of the back-projection), ``prior_weight`` (px of residual per mm / deg of departure
    from the constant-velocity pose, for what the two views' similarities do not fix), ``pf_rotation``
    (the prediction takes its rotation from the views' increments; false: only the bone centre's
    position, the rotation is constant velocity's).

    Stage 2 (:mod:`core.registration.frame_interpolation`): ``flow_method`` ('dis' | 'farneback'),
    ``dis_preset``, ``fb_sigma_px`` (forward-backward error at which a warp's visibility is 1/e),
    ``reliability_min`` (the interpolated view is scored only where its reliability is at least this),
    ``ends`` ('extrapolate': before a camera's first / after its last frame its image is extrapolated
    from its two nearest frames; 'single': such instants are registered on the real view alone).

    Stage 3: ``levels``, the stages of the biplane registration on the pseudo-synchronous pair at
    every instant between keyframes (empty = ``tracking.multi_view_levels``). Default: CMA-ES at 1/4
    resolution (100 evaluations, box 0.5: on real-knee phantoms the local stages alone did not come back
    from a 3 mm / 1.5 deg offset, scoring far below the truth, and the chain drifted), local
    Gauss-Newton at 1/2 resolution, a 'roll' profile about the bone's long axis (+/- 4 deg, its two
    best peaks refined by Gauss-Newton; without it the tibia drifted about its axis by up to 1 deg
    over 10 instants on the phantom), then ray-marched Gauss-Newton at full resolution.

    ``reacquire_window``: between keyframes a bone is searched again (the tracking's re-acquisition,
    ``tracking.reacquire_drop`` / ``reacquire_box_factor``) when its score falls below ``(1 -
    reacquire_drop)`` times the best score of its last ``reacquire_window`` instants since its last
    re-acquisition, so a score that sinks a little at every instant (a drift) is caught too; 1 = the
    preceding instant's score only (the tracking's rule).

    ``processes``: 2 tracks half of the bones in a helper process (same poses as 1).
    ``save_interpolated_dir``: a folder to write each synthesised image into (PNG, ``--save-interpolated``;
    "" = none).
    """

    particles: int = _f(150, min=8)
    pf_iterations: int = _f(5, min=1)
    pf_sigma_px: float = _f(2.0, gt=0.0)
    pf_sigma_deg: float = _f(2.0, min=0.0)
    pf_sigma_log_scale: float = _f(0.01, min=0.0)
    pf_scale: bool = _f(True)
    pf_patch_px: int = _f(40, min=8)
    pf_min_score: float = _f(0.5, min=-1.0, max=1.0)
    pf_rotation: bool = _f(False)
    prior_weight: float = _f(0.05, gt=0.0)
    flow_method: str = _f("dis", choices=("dis", "farneback"))
    dis_preset: str = _f("medium", choices=("ultrafast", "fast", "medium"))
    fb_sigma_px: float = _f(1.0, gt=0.0)
    reliability_min: float = _f(0.5, min=0.0, max=1.0)
    ends: str = _f("extrapolate", choices=("extrapolate", "single"))
    levels: tuple[LevelConfig, ...] = (
        LevelConfig(0.25, "cmaes", 100, 0.5, "splat"),
        LevelConfig(0.5, "lm", 22, 0.25, "splat"),
        LevelConfig(1.0, "roll", 16, 0.1, "splat", scan_deg=4.0, scan_step_deg=1.0),
        LevelConfig(1.0, "lm", 8, 0.03, "raymarch"),
    )
    reacquire_window: int = _f(4, min=1)
    processes: int = _f(2, min=1, max=2)
    save_interpolated_dir: str = _f("")

    def problems(self) -> list[str]:
        """Cross-field problems (empty = valid)."""
        return []
