"""The run configuration: one validated RunConfig; every setting a user can change changes what runs.

The second half runs small trials through the one run path with a cheap probe
configuration, once per setting with only that setting changed, and asserts
that the result differs from the probe's (poses or scores), or, for the
settings that by design give the same poses (``processes``), that what runs
differs (a helper process is or is not started). A setting added to
:mod:`core.registration.settings` without a variant here fails
``test_every_setting_has_a_variant``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import replace

import numpy as np
import pytest

import core.registration.helper_process as helper_process
import core.registration.mbmbt as mbmbt_module
import core.registration.tracking as tracking_module
from core.errors import InputError
from core.io.trial import load_trial
from core.knee.model import knee_model_for_trial
from core.phantom import write_phantom
from core.registration.mbmbt import MbmbtResult, run_mbmbt
from core.registration.settings import LevelConfig, MbmbtConfig, TrackingConfig
from core.runs.config import PRESETS, RunConfig, load_run_config, preset_path
from core.runs.pipeline import RunResult, read_init_poses, run_trial


# --------------------------------------------------------------------------- loading and validation

def test_dataclass_defaults_equal_the_packaged_file():
    cfg = load_run_config()
    assert cfg.tracking == TrackingConfig() and cfg.mbmbt == MbmbtConfig()
    assert cfg.sources[0].endswith("kneetrack.toml")


def test_presets_are_files_and_change_the_schedules():
    normal, quick, thorough = (load_run_config(preset=p) for p in ("normal", "quick", "thorough"))
    assert PRESETS == ("quick", "normal", "thorough") and all(preset_path(p).is_file() for p in PRESETS)
    assert (normal.tracking, normal.mbmbt) == (TrackingConfig(), MbmbtConfig())
    # quick: only local Gauss-Newton stages at every instant, fewer MbMBT iterations
    assert all(lv.optimizer == "lm" for n in (1, 2) for lv in quick.tracking.stages_for(n))
    assert quick.mbmbt.step2_max_evals < normal.mbmbt.step2_max_evals
    # thorough: more evaluations in every CMA-ES stage, wider search
    for a, b in zip(thorough.tracking.stages_for(1), normal.tracking.stages_for(1)):
        assert a.optimizer == b.optimizer and (a.max_evals or 0) >= (b.max_evals or 0)
    assert thorough.tracking.search_translation_mm > normal.tracking.search_translation_mm
    assert thorough.sources[-1].endswith("thorough.toml")
    with pytest.raises(InputError, match="preset 'fast'"):
        load_run_config(preset="fast")


def test_user_file_overrides_preset_and_defaults(tmp_path):
    p = tmp_path / "mine.toml"
    p.write_text("[tracking]\nseed = 7\n[mbmbt]\ndelta_mm = 2.5\nstep2_max_evals = 30\n")
    cfg = load_run_config(p, preset="quick")
    assert (cfg.tracking.seed, cfg.mbmbt.delta_mm, cfg.mbmbt.step2_max_evals) == (7, 2.5, 30)
    assert cfg.tracking.levels == load_run_config(preset="quick").tracking.levels   # preset kept
    assert cfg.mbmbt.step3_max_evals == load_run_config(preset="quick").mbmbt.step3_max_evals
    assert cfg.sources[-1] == str(p)


@pytest.mark.parametrize("text, message", [
    ("[tracking]\nsead = 1\n", "unknown key 'tracking.sead'"),
    ("[trackin]\nseed = 1\n", r"unknown section \[trackin\]"),
    ("[tracking]\nseed = 1.5\n", "tracking.seed must be an integer"),
    ("[tracking]\nseed = true\n", "tracking.seed must be an integer"),
    ("[tracking]\nsearch_rotation_deg = \"6\"\n", "tracking.search_rotation_deg must be a number"),
    ("[tracking]\nsearch_rotation_deg = 0\n", "tracking.search_rotation_deg must be > 0"),
    ("[tracking]\npolarity = \"dark\"\n", "tracking.polarity must be one of auto, dark_bone, bright_bone"),
    ("[tracking]\nprocesses = 3\n", "tracking.processes must be <= 2"),
    ("[tracking]\nlevels = 3\n", "tracking.levels must be an array of tables"),
    ("[[tracking.levels]]\noptimizer = \"lm\"\n", r"tracking.levels\[0\].scale is missing"),
    ("[[tracking.levels]]\nscale = 2.0\n", r"tracking.levels\[0\].scale must be <= 1.0"),
    ("[[tracking.levels]]\nscale = 0.5\nmax_evls = 3\n", r"unknown key 'tracking.levels\[0\].max_evls'"),
    ("[tracking]\nsimilarity = \"ncc\"\n", "optimizer 'lm' needs similarity = 'gc'"),
    ("[mbmbt]\ndelta_mm = -1.0\n", "mbmbt.delta_mm must be > 0"),
    ("[mbmbt]\nstep2_optimizer = \"bfgs\"\n", "mbmbt.step2_optimizer must be one of"),
    ("tracking = 3\n", "tracking must be a table"),
    ("[tracking\n", "invalid TOML"),
])
def test_bad_user_file_is_one_line_naming_file_and_key(tmp_path, text, message):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(InputError, match=message) as exc:
        load_run_config(p)
    assert str(exc.value).startswith(str(p)) and "\n" not in str(exc.value)


def test_missing_config_file(tmp_path):
    with pytest.raises(InputError, match="config file not found"):
        load_run_config(tmp_path / "nope.toml")


def test_ga_in_a_file_means_the_papers_schedule(tmp_path):
    p = tmp_path / "ga.toml"
    p.write_text('[tracking]\noptimizer = "ga"\n')
    assert load_run_config(p) == replace(load_run_config(optimizer="ga"), sources=load_run_config(p).sources)
    ga = load_run_config(p).tracking
    assert ga.stages_for(1) == ga.levels and all(lv.optimizer in ("ga", "powell") for lv in ga.levels)


# --------------------------------------------------------------------------- every setting changes what runs

def _stage(scale, optimizer, max_evals=None, box_frac=0.25, **kw):
    return LevelConfig(scale, optimizer, max_evals, box_frac, "splat", **kw)


#: A cheap configuration in which every stage kind runs (2 DRR pyramid levels, small budgets);
#: the confidence figures (a pass after the tracking, no effect on poses) are off, and tested apart.
PROBE_TRACKING = replace(
    TrackingConfig(), processes=1, confidence=False,
    keyframe_levels=(_stage(0.25, "cmaes", 24, 1.0),),
    keyframe_final_levels=(_stage(0.5, "roll", 8, 0.1, scan_deg=3.0, scan_step_deg=1.0),),
    levels=(_stage(0.25, "cmaes", 16, 0.6), _stage(0.5, "powell", 12, 0.1)),
    single_view_levels=(_stage(0.25, "cmaes", 16, 0.6, max_block_px=1.0),
                        _stage(0.5, "tilt", box_frac=0.25, scan_deg=2.0, scan_step_deg=1.0),
                        _stage(1.0, "ray", box_frac=0.1, scan_mm=2.0, scan_step_mm=1.0, max_pixel_mm=5.0),
                        _stage(1.0, "lm", 8, 0.1)),
    multi_view_levels=(_stage(0.25, "cmaes", 16, 0.6), _stage(0.5, "lm", 8, 0.1)),
)
PROBE_MBMBT = replace(
    MbmbtConfig(), processes=1, step2_max_evals=24, step3_max_evals=26, depth_max_pixel_mm=5.0,   # 2 iterations
    step1_levels=(_stage(0.25, "cmaes", 16, 0.6), _stage(0.5, "lm", 8, 0.25)),
)


def _sv(**kw):
    """Single-view schedule of the probe with keyword changes to its stages: {index: {field: value}}."""
    levels = list(PROBE_TRACKING.single_view_levels)
    for k, ch in kw.items():
        i = int(k[1:])
        levels[i] = replace(levels[i], **ch)
    return tuple(levels)


#: tracking setting -> (probe change, variant change): the variant differs from its probe in that setting only.
TRACKING_VARIANTS = {
    "optimizer": ({}, {"optimizer": "ga"}),
    "search_translation_mm": ({}, {"search_translation_mm": 2.0}),
    "search_rotation_deg": ({}, {"search_rotation_deg": 2.0}),
    "out_of_plane_factor": ({}, {"out_of_plane_factor": 0.5}),
    "keyframe_levels": ({}, {"keyframe_levels": (_stage(0.5, "powell", 24, 0.5),)}),   # a local search: it moves
    "keyframe_final_levels": ({}, {"keyframe_final_levels": ()}),     # biplane only (single view skips them)
    "levels": ({"single_view_levels": ()}, {"single_view_levels": (), "levels": (_stage(0.25, "cmaes", 16, 0.6),)}),
    "single_view_levels": ({}, {"single_view_levels": PROBE_TRACKING.single_view_levels[:2]}),
    "multi_view_levels": ({}, {"multi_view_levels": PROBE_TRACKING.multi_view_levels[:1]}),
    "similarity": ({"single_view_levels": _sv(s3={"optimizer": "powell"}), "multi_view_levels": (),   # 'lm', 'roll'
                    "keyframe_final_levels": ()},                                                    # need gc
                   {"single_view_levels": _sv(s3={"optimizer": "powell"}), "multi_view_levels": (),
                    "keyframe_final_levels": (), "similarity": "ncc"}),
    "polarity": ({"polarity": "dark_bone"}, {"polarity": "bright_bone"}),
    "prediction": ({}, {"prediction": "previous"}),
    "roi_margin_px": ({}, {"roi_margin_px": 40}),
    "seed": ({}, {"seed": 5}),
    "processes": None,   # same poses by design: tested by test_processes_starts_a_helper
    # on the probe's masked (air-background) volumes 'auto' is the 150 HU threshold model
    "drr_bone_model": ({"drr_bone_model": "threshold", "drr_threshold_hu": -400.0},
                       {"drr_bone_model": "auto", "drr_threshold_hu": -400.0}),
    "drr_threshold_hu": ({"drr_bone_model": "threshold"}, {"drr_bone_model": "threshold", "drr_threshold_hu": -400.0}),
    "drr_subtract_hu": ({"drr_bone_model": "threshold"}, {"drr_bone_model": "threshold", "drr_subtract_hu": 50.0}),
    # the capture range, on the tibia (it moves 26-71 mm a frame on the 12-frame probe: at instant 2 the
    # score drops and the wide search runs); 0 = off
    "reacquire_drop": ({"reacquire_drop": 0.0}, {"reacquire_drop": 0.25}),
    "reacquire_box_factor": ({}, {"reacquire_box_factor": 1.5}),
    # the confidence pass changes the figures, not the poses: tested by test_confidence_settings_change_the_figures
    "confidence": None,
    "confidence_margin": None,
    "confidence_scan_mm": None,   # the probes have no second optimum: tests/core/test_confidence.py plants one
    "confidence_restarts": None,
}
#: confidence setting -> (probe change, variant change) of test_confidence_settings_change_the_figures.
CONFIDENCE_VARIANTS = {
    "confidence": ({"confidence": False}, {}),
    "confidence_margin": ({}, {"confidence_margin": 0.05}),
    "confidence_restarts": ({}, {"confidence_restarts": 1}),
}
#: LevelConfig field -> single-view schedule of the variant (probe: PROBE_TRACKING.single_view_levels).
LEVEL_VARIANTS = {
    "scale": _sv(s0={"scale": 0.5}),
    "optimizer": _sv(s0={"optimizer": "nelder-mead"}),
    "max_evals": _sv(s0={"max_evals": 6}),
    "box_frac": _sv(s0={"box_frac": 0.2}),
    "drr_method": _sv(s3={"drr_method": "raymarch"}),
    "max_block_px": _sv(s0={"max_block_px": 3.0}),
    "scan_mm": _sv(s2={"scan_mm": 4.0}),
    "scan_step_mm": _sv(s2={"scan_step_mm": 0.5}),
    "scan_deg": _sv(s1={"scan_deg": 4.0}),
    "scan_step_deg": _sv(s1={"scan_step_deg": 0.5}),
    "max_pixel_mm": _sv(s2={"max_pixel_mm": 0.01}),   # the ray stage is skipped: the instant runs `levels`
    "depth_frac": _sv(s0={"depth_frac": 0.1}),
    "starts": _sv(s0={"starts": 2}),
}
MBMBT_VARIANTS = {
    "delta_mm": {"delta_mm": 0.05},
    "step2_optimizer": {"step2_optimizer": "powell", "step2_max_evals": 30},
    "step2_max_evals": {"step2_max_evals": 36},
    "step3_optimizer": {"step3_optimizer": "powell", "step3_max_evals": 30},
    "step3_max_evals": {"step3_max_evals": 39},
    "lm_solver": {"lm_solver": "normal"},
    "search_translation_mm": {"search_translation_mm": 1.0},
    "search_rotation_deg": {"search_rotation_deg": 1.0},
    "contact_weight": {"contact_weight": 1.0},
    "brent_range_mm": {"brent_range_mm": 1.0},
    "brent_xtol_mm": {"brent_xtol_mm": 1.0},
    "scale": {"scale": 0.25},
    "depth_scan_mm": {"depth_scan_mm": 2.0},
    "depth_scan_step_mm": {"depth_scan_step_mm": 0.5},
    "depth_max_pixel_mm": {"depth_max_pixel_mm": 0.01},   # the depth profile is skipped
    "processes": None,   # same poses by design: tested by test_processes_starts_a_helper
    "step1_levels": {"step1_levels": (_stage(0.25, "cmaes", 16, 0.6),)},
}


def test_every_setting_has_a_variant():
    assert set(TRACKING_VARIANTS) == {f.name for f in dataclasses.fields(TrackingConfig)}
    confidence_keys = {k for k in TRACKING_VARIANTS if k.startswith("confidence")}
    assert set(CONFIDENCE_VARIANTS) | {"confidence_scan_mm"} == confidence_keys
    assert set(LEVEL_VARIANTS) == {f.name for f in dataclasses.fields(LevelConfig)}
    assert set(MBMBT_VARIANTS) == {f.name for f in dataclasses.fields(MbmbtConfig)}
    for name, v in LEVEL_VARIANTS.items():    # each variant changes exactly that field of one stage
        changed = [(a, b) for a, b in zip(PROBE_TRACKING.single_view_levels, v) if a != b]
        assert len(changed) == 1 and [f.name for f in dataclasses.fields(LevelConfig)
                                      if getattr(changed[0][0], f.name) != getattr(changed[0][1], f.name)] == [name]


@pytest.fixture(scope="module")
def trials(tmp_path_factory):
    root = tmp_path_factory.mktemp("cfg")
    out = {}
    for views, size, frames in (("ml", 256, 12), ("biplane", 160, 2)):   # 12 frames: steps velocity predicts well
        write_phantom(root / views, views=views, n_frames=frames, seed=4, image_size_px=size)
        trial = load_trial(root / views / "trial")
        init = read_init_poses(root / views / "init", ["femur", "tibia"], trial.timeline().n_instants)
        out[views] = (trial, init)
    return out


def _track(trials, views, tracking, *, bones=("femur",), instants=(0, 1, 2)) -> RunResult:
    """Run ``tracking`` over ``instants`` of the ``views`` phantom through the one run path."""
    trial, init = trials[views]
    *_, res = run_trial(trial, init, RunConfig(tracking=tracking), bones=list(bones), instants=list(instants))
    return res


def _differ(a: RunResult, b: RunResult) -> bool:
    return any(not np.array_equal(a.poses[k], b.poses[k], equal_nan=True)
               or not np.array_equal(a.scores[k], b.scores[k], equal_nan=True) for k in a.bones)


_PROBE_RUNS: dict = {}


def _probe_run(trials, views, probe_change: dict, instants) -> RunResult:
    """The probe's run (cached: several variants share it)."""
    key = (views, repr(sorted(probe_change.items())), tuple(instants))
    if key not in _PROBE_RUNS:
        _PROBE_RUNS[key] = _track(trials, views, replace(PROBE_TRACKING, **probe_change), instants=instants)
    return _PROBE_RUNS[key]


@pytest.mark.slow
def test_probe_runs_are_deterministic(trials):
    """So that a difference below is the setting's, not noise."""
    a = _probe_run(trials, "ml", {}, (0, 1, 2))
    assert all(np.isfinite(a.scores["femur"][i]) for i in (0, 1, 2))
    assert not _differ(a, _track(trials, "ml", PROBE_TRACKING))


@pytest.mark.slow
@pytest.mark.parametrize("name", [k for k, v in TRACKING_VARIANTS.items() if v is not None])
def test_tracking_setting_changes_the_run(trials, name):
    probe_change, variant_change = TRACKING_VARIANTS[name]
    views = "biplane" if name in ("multi_view_levels", "keyframe_final_levels") else "ml"
    instants = {"optimizer": (0,), "prediction": (0, 1, 2, 3)}.get(name, (0, 1))   # velocity: from instant 2 on
    if name.startswith("reacquire"):   # instant 2's score falls to 40 % of instant 1's on the probe: it fires
        a = _track(trials, views, replace(PROBE_TRACKING, **probe_change), bones=("tibia",), instants=(0, 1, 2))
        b = _track(trials, views, replace(PROBE_TRACKING, **variant_change), bones=("tibia",), instants=(0, 1, 2))
        assert _differ(a, b), f"tracking.{name} did not change the run"
        return
    a = _probe_run(trials, views, probe_change, instants)
    variant = replace(PROBE_TRACKING, **variant_change)
    if name == "optimizer":   # the papers' GA (as `optimizer = "ga"` in a file), 120 evaluations a stage here
        ga = variant.with_optimizer("ga")
        variant = replace(ga, levels=tuple(replace(lv, max_evals=120) if lv.optimizer == "ga" else lv
                                           for lv in ga.levels), keyframe_levels=())
        assert variant.stages_for(1) == variant.levels
    b = _track(trials, views, variant, instants=instants)
    assert all(np.isfinite(a.scores["femur"][i]) for i in instants)
    assert _differ(a, b), f"tracking.{name} did not change the run"


@pytest.mark.slow
@pytest.mark.parametrize("name", list(LEVEL_VARIANTS))
def test_stage_setting_changes_the_run(trials, name):
    a = _probe_run(trials, "ml", {}, (0, 1))
    b = _track(trials, "ml", replace(PROBE_TRACKING, single_view_levels=LEVEL_VARIANTS[name]), instants=(0, 1))
    assert _differ(a, b), f"stage setting {name} did not change the run"


@pytest.fixture(scope="module")
def mbmbt_probe(trials):
    trial, init = trials["ml"]
    model = knee_model_for_trial(trial)
    return trial, init, model, _mbmbt(trial, init, model, PROBE_MBMBT)


def _mbmbt(trial, init, model, params) -> MbmbtResult:
    """MbMBT over the probe's first 6 instants (a cubic in flexion needs at least 6)."""
    *_, res = run_mbmbt(trial, init, range(6), PROBE_TRACKING, params, model=model)
    return res


@pytest.mark.slow
@pytest.mark.parametrize("name", [k for k, v in MBMBT_VARIANTS.items() if v is not None])
def test_mbmbt_setting_changes_the_run(mbmbt_probe, name):
    trial, init, model, probe = mbmbt_probe
    res = _mbmbt(trial, init, model, replace(PROBE_MBMBT, **MBMBT_VARIANTS[name]))
    assert np.all(np.isfinite(probe.scores["femur"][:6]))
    for b in ("femur", "tibia"):   # steps 2 and 3 of the probe do move the bones
        assert not np.array_equal(probe.steps["step1"][b][:6], probe.steps["step2"][b][:6])
        assert not np.array_equal(probe.steps["step2"][b][:6], probe.poses[b][:6])
    assert any(not np.array_equal(res.poses[b], probe.poses[b]) for b in ("femur", "tibia")), \
        f"mbmbt.{name} did not change the run"


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CONFIDENCE_VARIANTS))
def test_confidence_settings_change_the_figures(trials, name):
    """Each confidence setting changes the figures of the same poses (or whether there are any)."""
    probe_change, variant_change = CONFIDENCE_VARIANTS[name]
    on = replace(PROBE_TRACKING, confidence=True)
    a = _track(trials, "ml", replace(on, **probe_change), instants=(0,))
    b = _track(trials, "ml", replace(on, **variant_change), instants=(0,))
    assert not _differ(a, b)                                   # the same poses and scores
    ca, cb = a.confidence_columns(), b.confidence_columns()
    if not a.confidence or not b.confidence:
        assert bool(a.confidence) != bool(b.confidence), f"tracking.{name} did not change the figures"
        return
    assert any(not np.array_equal(ca["femur"][c], cb["femur"][c], equal_nan=True) for c in ca["femur"]), \
        f"tracking.{name} did not change the figures"


def test_processes_starts_a_helper(trials, monkeypatch):
    """processes = 2 starts a helper process (poses identical by design: tests/core/test_helper_process.py)."""
    started = []

    class NoHelper:
        def __init__(self, *a, **kw):
            started.append(1)
            raise OSError("no helper in this test")     # the runs fall back to one process

    for module in (helper_process, tracking_module, mbmbt_module):   # wherever the name was imported
        monkeypatch.setattr(module, "HelperProcess", NoHelper, raising=False)
    trial, init = trials["ml"]
    quick = replace(PROBE_TRACKING, single_view_levels=PROBE_TRACKING.single_view_levels[:1], keyframe_levels=())
    for processes, expected in ((1, 0), (2, 1)):
        started.clear()
        _track(trials, "ml", replace(quick, processes=processes), bones=("femur", "tibia"), instants=range(4))
        assert len(started) == expected, f"tracking.processes = {processes}"
    model = knee_model_for_trial(trial)
    for processes, expected in ((1, 0), (2, 1)):
        started.clear()
        _mbmbt(trial, init, model, replace(PROBE_MBMBT, processes=processes,
                                           step1_levels=PROBE_TRACKING.single_view_levels[:1]))
        assert len(started) == expected, f"mbmbt.processes = {processes}"
