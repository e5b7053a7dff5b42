"""Per-instant confidence: planted profiles, a planted second optimum, the timeline.csv columns and suspects."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from core.analysis.confidence import (COLUMNS, ConfidenceConfig, InstantConfidence, confidence_arrays,
                                      flag_reasons, instant_confidence, profile_sigma)
from core.analysis.review import ReviewConfig, suspect_instants
from core.errors import InputError
from core.io.radiographs import write_frames_png
from core.io.timeline import format_timeline_csv, read_timeline_csv
from core.io.tra import read_tra
from core.io.trial import load_trial
from core.phantom import write_phantom
from core.registration.increment import PoseIncrement
from core.registration.settings import LevelConfig, TrackingConfig
from core.registration.tracking import Tracker
from core.render.drr import DrrBone, render_drr
from core.runs.config import RunConfig
from core.runs.pipeline import ConfidenceProgress, RunResult, read_init_poses, run_trial, write_run_outputs


# --------------------------------------------------------------------------- the profile -> uncertainty rule

def test_profile_sigma_recovers_a_planted_parabola():
    o = np.arange(-2, 3) * 1.0
    k, peak, margin = 0.01, 0.3, 0.005        # S = 0.5 - k (o - peak)^2 / 2: half-width sqrt(2 margin / k) = 1
    s = 0.5 - 0.5 * k * (o - peak) ** 2
    assert profile_sigma(o, s, margin) == pytest.approx(peak + 1.0, abs=1e-9)
    assert profile_sigma(o, 0.5 - 0.5 * 4 * k * o ** 2, margin) == pytest.approx(0.5, abs=1e-9)   # 4x sharper
    assert profile_sigma(o, np.full(5, 0.5), margin) == math.inf          # flat: no information
    assert profile_sigma(o, 0.5 + 0.5 * k * o ** 2, margin) == math.inf   # a minimum, not a peak
    assert profile_sigma(o, np.r_[s[:4], np.nan], margin) == math.inf


def test_flag_reasons_and_suspects_from_columns():
    c = InstantConfidence(score=0.5, sigma_ray_mm=0.4, sigma_rot_deg=np.array([0.2, 0.3, 0.1]), sigma_long_deg=0.5)
    assert flag_reasons(c, max_sigma_ray_mm=3.0, max_sigma_rot_deg=2.0) == []
    amb = InstantConfidence(score=0.5, sigma_ray_mm=0.4, sigma_rot_deg=np.zeros(3), sigma_long_deg=0.5,
                            alt_offset_mm=17.6, alt_gap=0.001, alt_view="cam2", ambiguous=True)
    r = flag_reasons(amb, max_sigma_ray_mm=3.0, max_sigma_rot_deg=2.0)
    assert len(r) == 1 and r[0].startswith("ambiguous: a pose 18 mm away along cam2's ray")
    deep = InstantConfidence(score=0.5, sigma_ray_mm=5.0, sigma_rot_deg=np.array([0.2, 3.5, 0.1]), sigma_long_deg=1.0)
    r = flag_reasons(deep.values(), max_sigma_ray_mm=3.0, max_sigma_rot_deg=2.0)
    assert r == ["depth uncertain (+/-5.0 mm along a ray)", "rotation uncertain (+/-3.5 deg about camera y)"]
    # one view: its depth has its own, larger bound
    one = InstantConfidence(score=0.5, sigma_ray_mm=5.0, sigma_rot_deg=np.zeros(3), sigma_long_deg=0.5,
                            sigma_ray_by_view_mm={"cam1": 5.0})
    assert one.values()["views"] == 1.0
    assert flag_reasons(one, max_sigma_ray_mm=3.0, max_sigma_rot_deg=2.0, max_sigma_depth_single_mm=10.0) == []
    assert flag_reasons(one, max_sigma_ray_mm=3.0, max_sigma_rot_deg=2.0, max_sigma_depth_single_mm=4.0) == \
        ["depth uncertain (+/-5.0 mm along the ray)"]
    # fed into the suspect list, instant by instant
    cols = confidence_arrays({1: {"femur": amb}, 2: {"femur": deep}, 3: {"femur": c}}, ["femur"], 5)
    assert set(cols["femur"]) == set(COLUMNS) and np.isnan(cols["femur"]["sigma_ray_mm"][0])
    scores = {"femur": np.full(5, 0.5)}
    sus = suspect_instants(scores, {}, confidence=cols)
    assert [(s.index, s.bone) for s in sus] == [(1, "femur"), (2, "femur")]
    assert "ambiguous" in sus[0].reason and "depth uncertain" in sus[1].reason
    assert suspect_instants(scores, {}, config=ReviewConfig(max_sigma_ray_mm=10, max_sigma_rot_deg=10),
                            confidence=cols)[-1].index == 1      # only the ambiguity is left


def test_timeline_csv_round_trip_and_bad_header(tmp_path):
    t = np.array([0.0, 0.5, 1.0])
    cols = {"score_femur": np.array([0.5, np.nan, 0.25]), "seconds_femur": np.array([1.0, 2.0, 3.0]),
            "sigma_ray_mm_femur": np.array([0.3, np.inf, np.nan]), "ambiguous_femur": np.array([0.0, 1.0, np.nan])}
    p = tmp_path / "timeline.csv"
    p.write_text(format_timeline_csv(t, cols, digits={"ambiguous_femur": 0}))
    assert p.read_text().splitlines()[0] == "index,time_s,score_femur,seconds_femur,sigma_ray_mm_femur,ambiguous_femur"
    assert p.read_text().splitlines()[2] == "1,0.500000,NaN,2.0000,inf,1"
    times, got = read_timeline_csv(p)
    np.testing.assert_array_equal(times, t)
    for k, v in cols.items():
        np.testing.assert_array_equal(got[k], v)
    (tmp_path / "bad.csv").write_text("time_s,index\n0,0\n")
    with pytest.raises(InputError, match="bad.csv: timeline.csv must start with the columns index,time_s"):
        read_timeline_csv(tmp_path / "bad.csv")


# --------------------------------------------------------------------------- a planted second optimum

def _bright_u16(img: np.ndarray) -> np.ndarray:
    return np.round(65535 * img / max(float(img.max()), 1e-9)).astype(np.uint16)


@pytest.fixture(scope="module")
def twins(tmp_path_factory):
    """Biplane phantom whose images show the tibia twice: at its pose and 16 mm along cam1's ray.

    In cam1 the copies nearly coincide (one is 16 mm further along the same
    ray), in cam2 they lie side by side: the two poses score alike, as the
    wrist's ulna does. A second trial has the images of the pose alone (one optimum).
    """
    root = tmp_path_factory.mktemp("twins")
    write_phantom(root / "p", views="biplane", n_frames=2, seed=3, image_size_px=192)
    trial = load_trial(root / "p" / "trial")
    T = read_tra(root / "p" / "truth" / "tibia.tra")[0]
    db = DrrBone.from_volume(trial.load_volume("tibia"), threshold_hu=150.0)
    inc = PoseIncrement.about_centre_of(T, db.centre_model_mm, trial.camera("cam1"), "cam1")
    T_twin = inc.pose(inc.along_ray(16.0))
    for name, twin in (("twin", True), ("single", False)):
        for cam in ("cam1", "cam2"):
            c = trial.camera(cam)
            img = render_drr([db], [T], c, method="raymarch")
            if twin:
                img = img + render_drr([db], [T_twin], c, method="raymarch")
            write_frames_png(root / "p" / "trial" / "radiographs" / f"{cam}_{name}", [_bright_u16(img)] * 2)
    out = {}
    for name in ("twin", "single"):
        toml = (root / "p" / "trial" / "trial.toml").read_text()
        toml = toml.replace('frames = "radiographs/cam1"', f'frames = "radiographs/cam1_{name}"')
        toml = toml.replace('frames = "radiographs/cam2"', f'frames = "radiographs/cam2_{name}"')
        (root / "p" / "trial" / f"{name}.toml").write_text(toml)
        cfg = TrackingConfig(processes=1, polarity="bright_bone", drr_bone_model="threshold")
        out[name] = Tracker(load_trial(root / "p" / "trial" / f"{name}.toml"), ["tibia"], cfg)
    return out, T, T_twin, db


@pytest.mark.slow
def test_planted_second_optimum_is_flagged_and_a_clean_one_is_not(twins):
    trackers, T, T_twin, db = twins
    # the copy scores a little lower than the pose (in cam1 it is smaller and partly hidden): the
    # planted gap, from the planted poses themselves; a margin of 0.03 GC calls it ambiguous
    tw = trackers["twin"]
    planted_gap = (tw.similarity("tibia", T, 0, scale=1.0, method="raymarch")
                   - tw.similarity("tibia", T_twin, 0, scale=1.0, method="raymarch"))
    assert 0.0 <= planted_gap < 0.03
    cfg = ConfidenceConfig(scale=1.0, drr_method="raymarch", margin=0.03)
    amb = instant_confidence(tw, "tibia", 0, T, cfg)
    assert amb.ambiguous and amb.alt_view == "cam1"
    assert amb.alt_offset_mm == pytest.approx(16.0, abs=2.0)      # the planted copy, found within 2 mm
    assert amb.alt_gap == pytest.approx(planted_gap, abs=0.005)   # and its score gap within 0.005 GC
    # tracking.confidence_scan_mm = 0 turns the scan off: the copy is not found
    off = ConfidenceConfig.from_tracking(replace(TrackingConfig(), confidence_scan_mm=0.0, confidence_margin=0.03))
    assert off.scan_mm == 0.0 and off.margin == 0.03
    none = instant_confidence(tw, "tibia", 0, T, replace(off, scale=1.0, drr_method="raymarch"))
    assert np.isnan(none.alt_offset_mm) and not none.ambiguous
    clean = instant_confidence(trackers["single"], "tibia", 0, T, ConfidenceConfig(scale=1.0, drr_method="raymarch"))
    assert not clean.ambiguous and not (clean.alt_gap <= 0.03)    # nothing near the 0.03 margin either
    # exact images: a sharp peak in every DOF (biplane fixes the depth too)
    assert clean.score > 0.95
    assert clean.sigma_ray_mm < 1.0 and np.all(clean.sigma_rot_deg < 1.0) and clean.sigma_long_deg < 1.0
    assert set(clean.sigma_ray_by_view_mm) == {"cam1", "cam2"}
    with pytest.raises(InputError, match="not a rigid transform"):
        instant_confidence(trackers["single"], "tibia", 0, 2 * T, cfg)


@pytest.mark.slow
def test_restart_agreement_is_small_at_an_exact_optimum(twins):
    trackers, T, _, _ = twins
    c = instant_confidence(trackers["single"], "tibia", 0, T,
                           ConfidenceConfig(scan_mm=0.0, restarts=3, restart_mm=1.5, restart_deg=1.5))
    assert np.isnan(c.alt_offset_mm) and not c.ambiguous          # scan off
    # 3 registrations from 1.5 mm / 1.5 deg return near the exact optimum (measured 0.55 mm / 1.35 deg
    # RMS at 192 px: the per-instant schedule's own repeatability), far inside the starts' spread
    assert 0.0 < c.restart_mm < 1.0 and 0.0 < c.restart_deg < 2.0


# --------------------------------------------------------------------------- through the run path

@pytest.mark.slow
def test_run_writes_confidence_columns_after_the_spec_columns(tmp_path):
    ph = tmp_path / "ph"
    write_phantom(ph, views="ml", n_frames=3, seed=2, image_size_px=160)
    trial = load_trial(ph / "trial")
    init = read_init_poses(ph / "init", ["femur"], 3)
    quick = TrackingConfig(processes=1, keyframe_levels=(), single_view_levels=(),
                           levels=(LevelConfig(0.5, "lm", 12, 0.25, "splat"),))
    items = list(run_trial(trial, init, RunConfig(tracking=quick), bones=["femur"]))
    res = items[-1]
    assert isinstance(res, RunResult) and sorted(res.confidence) == [0, 1, 2]
    assert [type(x) for x in items[3:6]] == [ConfidenceProgress] * 3
    files = write_run_outputs(trial, res, tmp_path / "out")
    head = (tmp_path / "out" / "timeline.csv").read_text().splitlines()[0].split(",")
    assert head[:4] == ["index", "time_s", "score_femur", "seconds_femur"]
    assert head[4] == "lost_femur"                       # the lost-bone status (issue 19), then the confidence
    assert head[5:] == [f"{c}_femur" for c in COLUMNS]
    _, cols = read_timeline_csv(tmp_path / "out" / "timeline.csv")
    assert np.all(np.isfinite(cols["sigma_rx_deg_femur"])) and set(cols["flagged_femur"]) <= {0.0, 1.0}
    assert np.all(np.isnan(cols["restart_mm_femur"]))            # restarts are off by default
    assert tmp_path / "out" / "timeline.csv" in files
    # confidence off: the spec's columns and kneetrack's first ones only
    *_, res_off = run_trial(trial, init, RunConfig(tracking=replace(quick, confidence=False)),
                            bones=["femur"])
    assert res_off.confidence == {}
    write_run_outputs(trial, res_off, tmp_path / "off")
    assert (tmp_path / "off" / "timeline.csv").read_text().splitlines()[0] == "index,time_s,score_femur,seconds_femur,lost_femur"
