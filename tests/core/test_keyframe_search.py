"""Keyframe search about a long bone's axis ('roll' stage) and the capture range (re-acquisition).

Planted truths: an elongated volume with known principal axes; a biplane
phantom's tibia turned about its long axis, moved beyond the per-instant
search box, each recovered within a stated tolerance.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.geometry import transforms as tf
from core.geometry.volume import Volume
from core.io.tra import read_tra
from core.io.trial import load_trial
from core.phantom import write_phantom
from core.registration import stages
from core.registration.settings import LevelConfig, TrackingConfig
from core.registration.tracking import Tracker
from core.render.drr import DrrBone


def test_principal_axes_of_a_planted_ellipsoid():
    n = 48
    i, j, k = np.mgrid[0:n, 0:n, 0:n].astype(float)
    c = (n - 1) / 2
    axis = np.array([1.0, 2.0, 0.5])
    axis /= np.linalg.norm(axis)                            # the long axis, in voxel (= model, 1 mm) axes
    x = np.stack([i - c, j - c, k - c], -1)
    along = x @ axis
    across = np.linalg.norm(x - along[..., None] * axis, axis=-1)
    hu = np.where((along / 20.0) ** 2 + (across / 5.0) ** 2 <= 1.0, 1000.0, -1000.0).astype(np.float32)
    db = DrrBone.from_volume(Volume(hu, np.eye(4)), threshold_hu=0.0)
    axes, sd = stages.principal_axes_model(db)
    assert abs(axes[:, 0] @ axis) > 0.999                   # within 2.6 deg of the planted axis
    assert sd[0] == pytest.approx(20.0 / np.sqrt(5.0), rel=0.05)   # SD of a solid ellipsoid: a / sqrt(5)
    assert sd[1] == pytest.approx(5.0 / np.sqrt(5.0), rel=0.1) and sd[0] > 3 * sd[1]
    np.testing.assert_allclose(axes.T @ axes, np.eye(3), atol=1e-9)


@pytest.fixture(scope="module")
def biplane(tmp_path_factory):
    d = tmp_path_factory.mktemp("kf") / "bi"
    write_phantom(d, views="biplane", n_frames=3, seed=5, image_size_px=192)
    trial = load_trial(d / "trial")
    tracker = Tracker(trial, ["tibia"], TrackingConfig(processes=1, confidence=False))
    return tracker, read_tra(d / "truth" / "tibia.tra")


def _about_long_axis(tracker, T, deg):
    db = tracker.drr_bones["tibia"]
    axis_w = T[:3, :3] @ stages.principal_axes_model(db)[0][:, 0]
    return tf.perturb_about(T, np.r_[0.0, 0.0, 0.0, deg * axis_w], tf.apply(T, db.centre_model_mm))


def _angle_about_long_axis(tracker, T_est, T_true) -> float:
    from scipy.spatial.transform import Rotation
    axis_w = T_true[:3, :3] @ stages.principal_axes_model(tracker.drr_bones["tibia"])[0][:, 0]
    return float(np.degrees(Rotation.from_matrix(T_est[:3, :3] @ T_true[:3, :3].T).as_rotvec() @ axis_w))


@pytest.mark.slow
def test_roll_stage_settles_a_planted_turn_about_the_long_axis(biplane):
    tracker, truth = biplane
    T_true = truth[1]
    lv = LevelConfig(1.0, "roll", 22, 0.1, "splat", scan_deg=8.0, scan_step_deg=1.0)
    for planted in (-6.0, 5.0):
        start = _about_long_axis(tracker, T_true, planted)
        assert _angle_about_long_axis(tracker, start, T_true) == pytest.approx(planted, abs=1e-6)
        T = stages.STAGES["roll"](tracker.stages, tracker.stages.job("tibia", 1, lv), start)
        assert abs(_angle_about_long_axis(tracker, T, T_true)) < 1.0, planted     # from 5-6 deg to < 1 deg
        assert tracker.similarity("tibia", T, 1, scale=1.0, method="splat") > \
            tracker.similarity("tibia", start, 1, scale=1.0, method="splat")
    # a start at the optimum stays there
    T = stages.STAGES["roll"](tracker.stages, tracker.stages.job("tibia", 1, lv), T_true)
    assert abs(_angle_about_long_axis(tracker, T, T_true)) < 0.5


@pytest.mark.slow
def test_reacquisition_recovers_a_jump_beyond_the_search_box(biplane):
    tracker, truth = biplane
    T_true = truth[1]
    centre = tf.apply(T_true, tracker.drr_bones["tibia"].centre_model_mm)
    cam = tracker.trial.camera(tracker.trial.camera_names[0])
    jump = tf.perturb_about(T_true, np.r_[11.0, -7.0, 0.0, 0.0, 0.0, 8.0], centre, cam.R.T)   # 13 mm, 8 deg
    got = tracker._register("tibia", 1, jump, wide=False, cancel=None)
    c_model = tracker.drr_bones["tibia"].centre_model_mm
    err = lambda T: float(np.linalg.norm(tf.apply(T, c_model) - centre))  # noqa: E731
    assert err(got[0]) > 3.0                          # the per-instant box (+/- 3.6 mm) cannot reach it
    # the previous instant scored far better: the drop triggers a re-acquisition
    assert tracker._score_dropped(got[1], 1.5 * got[1]) and not tracker._score_dropped(got[1], got[1])
    best = tracker._reacquire("tibia", 1, got, [jump, None], None)
    assert err(best[0]) < 1.0 and best[1] > got[1]    # found again, within 1 mm of the planted pose
    off = Tracker(tracker.trial, ["tibia"], replace(tracker.config, reacquire_drop=0.0))
    assert not off._score_dropped(0.1, 0.9)            # 0 turns it off


def test_ray_starts_recovers_a_bone_moved_along_the_viewing_ray(tmp_path):
    """Planted: the single-plane phantom's tibia moved 8 mm along cam1's ray; 'ray_starts' (starts at -8, 0, +8 mm,
    CMA-ES from each) brings its centre back within 2 mm of the truth along that ray."""
    d = tmp_path / "ml"
    write_phantom(d, views="ml", n_frames=1, seed=2, image_size_px=160)
    trial = load_trial(d / "trial")
    T_true = read_tra(d / "truth" / "tibia.tra")[0]
    level = LevelConfig(scale=1.0, optimizer="ray_starts", max_evals=120, box_frac=0.2, drr_method="splat",
                        scan_mm=8.0, scan_step_mm=8.0)
    tracker = Tracker(trial, ["tibia"], TrackingConfig(processes=1, confidence=False))
    inc = tracker.costs.increment("tibia", T_true, 0)
    T_start = inc.pose(inc.along_ray(8.0))
    job = tracker.stages.job("tibia", 0, level, 0)
    T_est = stages.STAGES["ray_starts"](tracker.stages, job, T_start)
    c = tracker.drr_bones["tibia"].centre_model_mm
    ray = inc.R_world_from_axes @ inc.ray_cam
    err_mm = lambda T: abs(float((tf.apply(T, c) - tf.apply(T_true, c)) @ ray))  # noqa: E731
    assert err_mm(T_start) == pytest.approx(8.0, abs=0.01)
    assert err_mm(T_est) < 2.0


def test_depth_frac_narrows_the_depth_box_at_single_view_instants_only(biplane, tmp_path):
    """A stage's depth_frac scales its box along the optical axis where one view sees the instant."""
    level = LevelConfig(0.25, "cmaes", 10, 0.6, "splat", depth_frac=0.25)
    d = tmp_path / "ml"
    write_phantom(d, views="ml", n_frames=1, seed=5, image_size_px=64)
    single = Tracker(load_trial(d / "trial"), ["tibia"], TrackingConfig(processes=1, confidence=False))
    lo_full, hi_full = single.config.box(0.6)
    job = single.stages.job("tibia", 0, level)
    np.testing.assert_allclose(job.upper, hi_full * np.r_[1, 1, 0.25, 1, 1, 1])
    np.testing.assert_allclose(job.lower, lo_full * np.r_[1, 1, 0.25, 1, 1, 1])
    tracker, _ = biplane                                    # two views fix the depth: the whole box
    job2 = tracker.stages.job("tibia", 0, level)
    np.testing.assert_allclose(job2.upper, tracker.config.box(0.6)[1])
