"""Single-body tracking: planted poses recovered from phantom radiographs.

Small fast cases (160 px images, 0.8 mm CT). The phantom's radiographs are
simulated independently of the DRR used for registration (finer ray sampling,
soft tissue, noise, blur), so these are not inverse crimes.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from core.errors import InputError
from core.geometry import transforms as tf
from core.runs.config import load_run_config
from core.analysis.evaluation import mtre_mm, pose_errors_camera, surface_points_model_mm
from core.io.tra import read_tra
from core.io.trial import load_trial
from core.phantom import write_phantom
from core.cancel import CancelToken
from core.registration import stages
from core.registration.settings import LEVEL_OPTIMIZERS
from core.registration.tracking import LevelConfig, Tracker, predict_initial_pose, tracking_order
from core.runs.pipeline import RunResult, read_init_poses, run_trial


def test_stages_by_number_of_views(tmp_path):
    """Biplane instants run multi_view_levels, one view single_view_levels; [] or the GA give levels."""
    cfg = load_run_config().tracking
    assert cfg.stages_for(2) == cfg.multi_view_levels != cfg.levels
    assert [lv.optimizer for lv in cfg.multi_view_levels][-2:] == ["lm", "lm"]
    assert cfg.stages_for(1) == cfg.single_view_levels
    ga = cfg.with_optimizer("ga")
    assert ga.stages_for(2) == ga.stages_for(1) == ga.levels
    p = tmp_path / "c.toml"
    p.write_text("[tracking]\nmulti_view_levels = []\n")
    assert load_run_config(p).tracking.stages_for(2) == cfg.levels
    p.write_text('[[tracking.multi_view_levels]]\nscale = 1.0\noptimizer = "lm"\ndrr_method = "voxels"\n')
    with pytest.raises(InputError, match="drr_method"):
        load_run_config(p).tracking


@pytest.fixture(scope="module")
def phantoms(tmp_path_factory):
    root = tmp_path_factory.mktemp("track_phantoms")
    out = {}
    for views in ("ml", "biplane"):
        d = root / views
        write_phantom(d, views=views, n_frames=3, seed=3, image_size_px=160)
        out[views] = d
    return out


def _offset(T, centre_model, d6, cam):
    return tf.perturb_about(T, d6, tf.apply(T, centre_model), cam.R.T)


@pytest.mark.parametrize("views", ["ml", "biplane"])
def test_planted_pose_recovered(phantoms, views):
    d = phantoms[views]
    trial = load_trial(d / "trial")
    tracker = Tracker(trial, ["tibia"], load_run_config().tracking)
    truth = read_tra(d / "truth" / "tibia.tra")[1]
    cam = trial.camera("cam1")
    db = tracker.drr_bones["tibia"]
    start = _offset(truth, db.centre_model_mm, [2.0, -1.5, 3.0, 2.0, -2.0, 1.5], cam)
    T, score = tracker.register_bone("tibia", 1, start)
    pts = surface_points_model_mm(trial.load_mesh("tibia"), 1000)
    e = pose_errors_camera(T, truth, cam, db.centre_model_mm)
    m0 = float(mtre_mm(start, truth, pts)[0])
    m = float(mtre_mm(T, truth, pts)[0])
    assert score > 0.3
    # in-plane translation and the in-plane rotation are what a single view fixes well
    assert abs(e["x_mm"][0]) < 0.5 and abs(e["y_mm"][0]) < 0.5
    assert abs(e["rz_deg"][0]) < 0.5
    if views == "biplane":
        assert m < 0.8, (m0, m)  # both views fix all six DOF (160 px: ~1.4 mm pixels)
        assert e["rotation_deg"][0] < 1.2  # 160 px images: ~1.4 mm pixels at the knee
    else:
        # out-of-plane translation is poorly fixed by one view (what MbMBT corrects);
        # it must stay inside the search box, the out-of-plane rotations near the truth
        assert abs(e["z_mm"][0]) < 12.0
        assert abs(e["rx_deg"][0]) < 2.5 and abs(e["ry_deg"][0]) < 2.5, e  # 160 px image


@pytest.mark.slow
def test_track_generator_stops_cleanly(phantoms):
    d = phantoms["ml"]
    trial = load_trial(d / "trial")
    tracker = Tracker(trial, ["femur"], load_run_config().tracking)
    init = {"femur": read_tra(d / "init" / "femur.tra", n_instants=3)}
    gen = tracker.track(init)
    first = next(gen)
    assert first.index == 0 and np.all(np.isfinite(first.poses["femur"]))
    gen.close()  # no exception, no further work
    with pytest.raises(StopIteration):
        next(gen)


def test_stage_registry_covers_every_configurable_optimizer():
    """Each optimiser a stage may name has a stage function, and no other."""
    assert set(stages.STAGES) == set(LEVEL_OPTIMIZERS)
    assert len(LEVEL_OPTIMIZERS) == len(set(LEVEL_OPTIMIZERS))


def test_profile_peak_is_unit_neutral():
    """A parabola's vertex between samples, in the samples' unit; kept within one step of the best sample."""
    offsets = np.arange(-4.0, 4.5, 1.0)
    scores = -(offsets - 0.3) ** 2
    assert stages.profile_peak(offsets, scores, 1.0) == pytest.approx(0.3, abs=1e-9)
    assert stages.profile_peak(offsets * 2.0, -(offsets * 2.0 - 0.6) ** 2, 2.0) == pytest.approx(0.6, abs=1e-9)
    # a vertex beyond the samples: one step past the best sample at most
    assert stages.profile_peak(offsets, -(offsets - 10.0) ** 2, 1.0) == pytest.approx(5.0)


class _CountingToken(CancelToken):
    """A token that counts its checks and sets itself at check number ``at`` (None: never)."""

    def __init__(self, at: int | None = None):
        super().__init__()
        self.at, self.checks = at, 0

    def is_set(self) -> bool:
        self.checks += 1
        if self.at is not None and self.checks >= self.at:
            self.cancel()
        return super().is_set()


@pytest.mark.slow
def test_cancel_returns_exactly_the_finished_instants(phantoms):
    """A cancel planted inside the second instant: only the first comes back, with the poses of a full run."""
    d = phantoms["ml"]
    trial = load_trial(d / "trial")
    cfg = load_run_config(preset="quick").tracking
    assert len(cfg.stages_for(1)) >= 2
    tracker = Tracker(trial, ["femur", "tibia"], cfg)
    init = {b: read_tra(d / "init" / f"{b}.tra", n_instants=3) for b in ("femur", "tibia")}
    full = {r.index: r for r in tracker.track(init)}
    assert sorted(full) == [0, 1, 2]
    counter = _CountingToken()                  # the checks made up to the first instant's result
    next(tracker.track(init, cancel=counter))
    # checked before each instant and each stage: set before the second stage of the next instant
    token = _CountingToken(at=counter.checks + 3)
    got = list(tracker.track(init, cancel=token))
    assert token.is_set()
    assert [r.index for r in got] == [full[0].index]
    for b in ("femur", "tibia"):
        np.testing.assert_array_equal(got[0].poses[b], full[0].poses[b])
    # set between instants by the consumer: the generator ends before the next instant
    token = CancelToken()
    gen = tracker.track(init, cancel=token)
    first = next(gen)
    token.cancel()
    assert list(gen) == []
    np.testing.assert_array_equal(first.poses["femur"], full[0].poses["femur"])


def test_run_trial_passes_its_cancel_to_tracking(phantoms):
    """run_trial: a cancel set inside an instant stops the tracking there; the result says interrupted."""
    d = phantoms["ml"]
    trial = load_trial(d / "trial")
    config = load_run_config(preset="quick")
    init = read_init_poses(d / "init", ["femur", "tibia"], 3)
    counter = _CountingToken()
    gen = run_trial(trial, init, config, cancel=counter)
    first = next(gen)
    gen.close()
    token = _CountingToken(at=counter.checks + 3)           # inside the second instant
    items = list(run_trial(trial, init, config, cancel=token))
    result = items[-1]
    assert isinstance(result, RunResult) and result.interrupted
    assert [r.index for r in items[:-1]] == [first.index]
    tracked = np.flatnonzero(np.all(np.isfinite(result.poses["tibia"].reshape(3, 16)), axis=1))
    assert tracked.tolist() == [first.index]
    np.testing.assert_array_equal(result.poses["femur"][first.index], first.poses["femur"])


def test_constant_velocity_prediction():
    T0 = np.eye(4)
    T1 = tf.pose_from_params([1.0, 0, 0, 0, 0, 2.0])
    P = np.full((4, 4, 4), np.nan)
    P[0], P[1] = T0, T1
    T2 = predict_initial_pose(P, 2, +1, mode="velocity")
    assert np.allclose(T2, T1 @ T1, atol=1e-12)  # same increment again
    assert np.allclose(predict_initial_pose(P, 2, +1, mode="previous"), T1)
    assert predict_initial_pose(P, 3, +1) is None  # no neighbour tracked
    # single view: the motion along the optical axis is held, the rest extrapolated
    T1b = tf.pose_from_params([1.0, 0, 0.5, 0, 0, 0])
    P[1] = T1b
    T2 = predict_initial_pose(P, 2, +1, hold_axis_world=np.array([0, 0, 1.0]), centre_model_mm=np.zeros(3))
    assert np.allclose(T2[:3, 3], [2.0, 0.0, 0.5], atol=1e-12)


def test_tracking_order_forward_then_backward():
    order = tracking_order(6, [2], range(6))
    assert order == [(2, 1), (3, 1), (4, 1), (5, 1), (1, -1), (0, -1)]


def test_fast_preset_gauss_newton_recovers_planted_pose(phantoms):
    """The fast preset's single-view schedule ('lm' stages) from a 1.5 mm / 1.5 deg prediction error."""
    d = phantoms["ml"]
    trial = load_trial(d / "trial")
    cfg = load_run_config(preset="quick").tracking
    assert all(lv.optimizer == "lm" for lv in cfg.stages_for(1))
    tracker = Tracker(trial, ["tibia"], cfg)
    truth = read_tra(d / "truth" / "tibia.tra")[1]
    cam = trial.camera("cam1")
    db = tracker.drr_bones["tibia"]
    start = _offset(truth, db.centre_model_mm, [1.5, -1.0, 1.0, 1.5, -1.0, 1.5], cam)
    T, score = tracker.register_bone("tibia", 1, start, wide=False)
    e = pose_errors_camera(T, truth, cam, db.centre_model_mm)
    e0 = pose_errors_camera(start, truth, cam, db.centre_model_mm)
    assert score > 0.3
    # 160 px image: ~1.4 mm pixels at the knee; the local schedule ends within ~0.5 px
    assert abs(e["x_mm"][0]) < 0.8 and abs(e["y_mm"][0]) < 0.8, e
    assert abs(e["rz_deg"][0]) < 1.0, e                  # from 1.5 deg
    assert abs(e["rx_deg"][0]) < 1.5 and abs(e["ry_deg"][0]) < 1.5, e
    assert e["in_plane_mm"][0] < 0.5 * e0["in_plane_mm"][0]
    assert e["rotation_deg"][0] < 0.6 * e0["rotation_deg"][0]


def test_lm_needs_gradient_correlation(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[tracking]\nsimilarity = "ncc"\n[[tracking.single_view_levels]]\nscale = 0.5\noptimizer = "lm"\n')
    with pytest.raises(InputError, match="lm"):
        load_run_config(p).tracking
    p.write_text('[tracking]\n[[tracking.levels]]\nscale = 0.5\noptimizer = "simplex"\n')
    with pytest.raises(InputError, match="optimizer"):
        load_run_config(p).tracking
    p.write_text('[tracking]\n[[tracking.levels]]\nscale = 0.5\noptimizer = "tilt"\nscan_step_deg = 0\n')
    with pytest.raises(InputError, match="scan_step_deg must be > 0"):
        load_run_config(p).tracking


@pytest.fixture(scope="module")
def ml512(tmp_path_factory):
    d = tmp_path_factory.mktemp("track_ml512") / "ml"
    write_phantom(d, views="ml", n_frames=3, seed=3, image_size_px=512)
    return d


@pytest.mark.parametrize("bone", ["femur", "tibia"])
def test_ray_scan_recovers_out_of_plane_offset(ml512, bone):
    """6 mm off along the viewing ray: a local search stays far, the scan comes back."""
    trial = load_trial(ml512 / "trial")
    cam = trial.camera("cam1")
    truth = read_tra(ml512 / "truth" / f"{bone}.tra")[1]
    final = LevelConfig(1.0, "lm", 15, 0.03, "raymarch")
    schedules = {"local": (LevelConfig(0.5, "lm", 36, 0.25, "splat"), final),
                 "scan": (LevelConfig(0.5, "scan", 15, 0.1, "splat", scan_mm=8.0, scan_step_mm=2.0), final)}
    z = {}
    for name, schedule in schedules.items():
        tracker = Tracker(trial, [bone], replace(load_run_config().tracking, single_view_levels=schedule))
        db = tracker.drr_bones[bone]
        c = tf.apply(truth, db.centre_model_mm)
        ray = cam.to_cam(c[None])[0]
        ray /= np.linalg.norm(ray)
        start = tf.perturb_about(truth, np.r_[-6.0 * ray + [0.3, -0.2, 0.0], 0.5, -0.5, 0.3], c, cam.R.T)
        T, _ = tracker.register_bone(bone, 1, start, wide=False)
        e = pose_errors_camera(T, truth, cam, db.centre_model_mm)
        z[name] = abs(float(e["z_mm"][0]))
        if name == "scan":
            assert e["in_plane_mm"][0] < 0.3 and e["rotation_deg"][0] < 0.6, e
    assert z["scan"] < 2.0, z
    assert z["local"] > 4.0, z        # what the scan is for: the local search stays in the nearest bump



@pytest.mark.slow
def test_default_single_view_schedule_recovers_out_of_plane_offsets(ml512):
    """Planted +/-3 mm offsets along the viewing ray: the default schedule's ray profiles bring them back.

    The same schedule without its 'ray' stages (coarse CMA-ES, full-resolution
    Gauss-Newton) keeps most of the offset: one view fixes the depth poorly.
    """
    trial = load_trial(ml512 / "trial")
    cam = trial.camera("cam1")
    cfg = load_run_config().tracking
    default = cfg.stages_for(1)
    assert any(lv.optimizer == "ray" for lv in default)
    schedules = {"default": default, "without ray": tuple(lv for lv in default if lv.optimizer != "ray")}
    z = {name: [] for name in schedules}
    for bone in ("femur", "tibia"):
        truth = read_tra(ml512 / "truth" / f"{bone}.tra")[1]
        for name, st in schedules.items():
            tracker = Tracker(trial, [bone], replace(cfg, single_view_levels=st))
            db = tracker.drr_bones[bone]
            c = tf.apply(truth, db.centre_model_mm)
            ray = cam.to_cam(c[None])[0]
            ray /= np.linalg.norm(ray)
            for off_mm in (3.0, -3.0):
                start = tf.perturb_about(truth, np.r_[off_mm * ray + [0.2, -0.2, 0.0], 0.2, -0.2, 0.2], c, cam.R.T)
                T, _ = tracker.register_bone(bone, 1, start, wide=False)
                e = pose_errors_camera(T, truth, cam, db.centre_model_mm)
                z[name].append(abs(float(e["z_mm"][0])))
                if name == "default":
                    assert e["in_plane_mm"][0] < 0.3 and e["rotation_deg"][0] < 1.0, e
    mean = {k: float(np.mean(v)) for k, v in z.items()}
    # measured: default 1.10 mm (0.13, 0.25, 0.33 mm and one 3.7 mm miss), without ray 3.43 mm;
    # bench_tracking's out-of-plane MAD on 30-frame phantoms is 0.5-0.9 (femur) / 1.2-1.5 mm (tibia)
    assert mean["default"] < 1.5 and mean["default"] < 0.5 * mean["without ray"], z


def test_ray_profile_skipped_on_coarse_pixels(phantoms, ml512):
    """The 'ray' stage moves a bone only where a pixel spans <= max_pixel_mm at its depth."""
    lv = LevelConfig(1.0, "ray", box_frac=0.1, drr_method="splat", scan_mm=2.0, scan_step_mm=1.0)
    for d, moved in ((ml512, True), (phantoms["ml"], False)):   # 0.47 mm and ~1.5 mm pixels at the knee
        trial = load_trial(d / "trial")
        tracker = Tracker(trial, ["tibia"], replace(load_run_config().tracking, single_view_levels=(lv,)))
        truth = read_tra(d / "truth" / "tibia.tra")[1]
        cam = trial.camera("cam1")
        start = _offset(truth, tracker.drr_bones["tibia"].centre_model_mm, [0.0, 0.0, 2.0, 0.0, 0.0, 0.0], cam)
        T = stages.STAGES["ray"](tracker.stages, tracker.stages.job("tibia", 1, lv, roi_pad_px=4), start)
        assert (not np.allclose(T, start)) == moved


@pytest.mark.parametrize("bone", ["femur", "tibia"])
def test_tilt_profile_recovers_planted_out_of_plane_rotations(ml512, bone):
    """2.5 deg about the image's vertical axis and -2 deg about its horizontal axis: back within 0.8 deg."""
    trial = load_trial(ml512 / "trial")
    cam = trial.camera("cam1")
    truth = read_tra(ml512 / "truth" / f"{bone}.tra")[1]
    tracker = Tracker(trial, [bone], load_run_config().tracking)
    db = tracker.drr_bones[bone]
    c = tf.apply(truth, db.centre_model_mm)
    start = tf.perturb_about(truth, [0, 0, 0, -2.0, 2.5, 0], c, cam.R.T)
    lv = LevelConfig(0.5, "tilt", box_frac=0.25, drr_method="splat", scan_deg=4.0, scan_step_deg=1.0)
    T = stages.STAGES["tilt"](tracker.stages, tracker.stages.job(bone, 1, lv, roi_pad_px=4), start)
    e0 = pose_errors_camera(start, truth, cam, db.centre_model_mm)["rotation_deg"][0]
    e = pose_errors_camera(T, truth, cam, db.centre_model_mm)
    assert e0 > 3.0 and e["rotation_deg"][0] < 0.8, (e0, e)     # measured 0.67 (femur), 1/2 resolution
    assert e["in_plane_mm"][0] < 0.1                     # turned about the bone's centre only


def test_a_turning_motion_starts_from_the_previous_pose(ml512):
    """Constant velocity overshooting where the motion turns: the previous pose is taken if it scores higher."""
    trial = load_trial(ml512 / "trial")
    truth = read_tra(ml512 / "truth" / "femur.tra")
    tracker = Tracker(trial, ["femur"], load_run_config().tracking)
    c = tracker.drr_bones["femur"].centre_model_mm
    est = np.full((3, 4, 4), np.nan)
    est[1] = truth[1]
    est[0] = tf.perturb_about(truth[1], [0, 0, 0, 0, 0, -8.0], tf.apply(truth[1], c), np.eye(3))  # came from 8 deg away
    guess = predict_initial_pose(est, 2, +1, mode="velocity")   # 8 deg further: overshoots the truth
    assert np.allclose(tracker._better_guess("femur", 2, guess, est, +1), est[1])
    # a guess that scores higher than the previous pose is kept
    assert np.allclose(tracker._better_guess("femur", 2, truth[2], est, +1), truth[2])
