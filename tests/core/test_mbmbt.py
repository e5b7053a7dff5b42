"""MbMBT: hybrid objective by hand, the inner Brent step, and the multibody gain on a phantom."""
from __future__ import annotations

import tomllib

import numpy as np
import pytest

from core.geometry import transforms as tf
from core.runs.config import load_run_config
from core.io.tra import read_tra
from core.io.trial import load_trial
from core.knee.kinematics import grood_suntay
from core.registration.mbmbt import KneeTerms, MbmbtConfig, MultibodyRegistrar, hybrid_objective, run_mbmbt
from core.phantom import write_phantom
from core.runs.pipeline import read_init_poses
from core.registration.tracking import Tracker


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    d = tmp_path_factory.mktemp("mbmbt") / "ph"
    write_phantom(d, views="ml", n_frames=8, seed=7, image_size_px=192)
    return d


@pytest.fixture(scope="module")
def terms(phantom):
    from core.knee.model import knee_model_for_trial
    return KneeTerms(knee_model_for_trial(load_trial(phantom / "trial")))


def test_hybrid_objective_by_hand():
    # (2 - GC) + E / (E + (|l| + |c|) delta^2) with GC = 1.5, E = 2 mm^2, 3 ligaments + 2 compartments
    assert hybrid_objective(1.5, 2.0, 5, 1.0) == pytest.approx(0.5 + 2.0 / 7.0, abs=1e-12)
    assert hybrid_objective(2.0, 0.0, 5, 1.0) == 0.0  # perfect image match, model satisfied
    assert hybrid_objective(1.0, 5.0, 5, 2.0) == pytest.approx(1.0 + 5.0 / 25.0, abs=1e-12)


def test_model_deviation_by_hand(phantom, terms):
    trial = load_trial(phantom / "trial")
    reg = MultibodyRegistrar.__new__(MultibodyRegistrar)
    reg.terms = terms
    T = terms.model.T_femur_from_tibia_ct
    L, _, SV = terms.terms(T)
    const = lambda v: (lambda th: v)  # noqa: E731
    # polynomials equal to the pose's own values: E = 0; shifted by 1 mm each: E = |l| + |c|
    assert reg.model_deviation(T, [const(x) for x in L], [const(x) for x in SV]) == pytest.approx(0.0, abs=1e-12)
    E = reg.model_deviation(T, [const(x + 1.0) for x in L], [const(x - 1.0) for x in SV])
    assert E == pytest.approx(len(L) + len(SV), abs=1e-9)
    assert trial.side == "right"


def test_inner_brent_recovers_planted_offset(phantom, terms):
    """At the CT pose S = 0 and L = L_ref; a planted shift along the optical axis is undone."""
    trial = load_trial(phantom / "trial")
    tracker = Tracker(trial, ["femur", "tibia"], load_run_config().tracking)
    reg = MultibodyRegistrar(tracker, terms, MbmbtConfig())
    cam = trial.camera("cam1")
    axis = cam.optical_axis_world
    Tf = read_tra(phantom / "truth" / "femur.tra")[0]
    Tt_ct = Tf @ terms.model.T_femur_from_tibia_ct  # tibia at the CT (extended) pose
    L_ref = terms.lengths(terms.model.T_femur_from_tibia_ct)
    for planted in (-4.0, 2.5):
        Tt = Tt_ct.copy()
        Tt[:3, 3] += planted * axis
        z, cost = reg.inner_tibial_z(Tf, Tt, axis, L_ref)
        assert z == pytest.approx(-planted, abs=0.1)
        assert cost < 0.05


def _run(phantom, config_path=None):
    """MbMBT over the whole phantom -> (poses, scores, seconds, steps, interrupted)."""
    trial = load_trial(phantom / "trial")
    n = trial.timeline().n_instants
    init = read_init_poses(phantom / "init", ["femur", "tibia"], n)
    cfg = load_run_config(config_path)
    *progress, res = run_mbmbt(trial, init, range(n), cfg.tracking, cfg.mbmbt)
    assert [p.done for p in progress] == list(range(1, 4 * n + 1)) and progress[-1].total == 4 * n
    return res.poses, res.scores, res.seconds, res.steps, res.interrupted


@pytest.fixture(scope="module")
def phantom384(tmp_path_factory):
    # 0.6 mm pixels at the knee: the default schedule runs (on 192 px, 1.25 mm pixels, step 1
    # falls back to tracking.levels)
    d = tmp_path_factory.mktemp("mbmbt384") / "ph"
    write_phantom(d, views="ml", n_frames=16, seed=7, image_size_px=384)
    return d


@pytest.fixture(scope="module")
def mbmbt_run(phantom384):
    return _run(phantom384)   # default: with the helper process


@pytest.mark.slow
def test_mbmbt_reduces_out_of_plane_error(phantom384, mbmbt_run):
    phantom = phantom384
    poses, scores, secs, steps, interrupted = mbmbt_run
    assert not interrupted
    sh = tomllib.loads((phantom / "truth" / "shape.toml").read_text())
    A = {b: np.array(sh["anatomical_frames"][b], float).reshape(4, 4) for b in ("femur", "tibia")}

    def medial(Tf, Tt):
        return np.asarray(grood_suntay(Tf, Tt, A["femur"], A["tibia"], "right").medial_mm)

    ref = medial(read_tra(phantom / "truth" / "femur.tra"), read_tra(phantom / "truth" / "tibia.tra"))
    e_sb = np.mean(np.abs(medial(steps["step1"]["femur"], steps["step1"]["tibia"]) - ref))
    e_mb = np.mean(np.abs(medial(poses["femur"], poses["tibia"]) - ref))
    # the medial/lateral (out-of-plane in a mediolateral view) error drops by at least 40 %
    print(f"medial mean |error|: step 1 {e_sb:.2f} mm, MbMBT {e_mb:.2f} mm")
    assert e_mb < 0.6 * e_sb, (e_sb, e_mb)
    assert e_mb < 1.0  # 384 px images, 16 frames of a 0-70-0 deg flexion
    assert all(np.all(np.isfinite(poses[b])) for b in poses)
    assert np.all(np.isfinite(scores["tibia"]))


@pytest.mark.slow
def test_one_process_gives_the_same_poses(phantom384, mbmbt_run, tmp_path):
    cfg = tmp_path / "p1.toml"
    cfg.write_text("[mbmbt]\nprocesses = 1\n")
    poses, scores, _secs, steps, _ = _run(phantom384, cfg)
    for b in ("femur", "tibia"):
        np.testing.assert_array_equal(poses[b], mbmbt_run[0][b])
        np.testing.assert_array_equal(steps["step1"][b], mbmbt_run[3]["step1"][b])
        np.testing.assert_array_equal(steps["step2"][b], mbmbt_run[3]["step2"][b])
        np.testing.assert_array_equal(scores[b], mbmbt_run[1][b])


def test_gauss_newton_steps_2_and_3_recover_planted_pose(phantom, terms):
    """Steps 2 and 3 with optimiser 'lm' from a perturbed truth: the objective falls, the tibia returns."""
    from dataclasses import replace

    trial = load_trial(phantom / "trial")
    tracker = Tracker(trial, ["femur", "tibia"], load_run_config().tracking)
    # the paper's Eq. 1 (contact_weight = 1): this phantom's condyles are exact tori on its plateau
    # tubes, so the contact term and the ligaments together fix the tibia's depth (the default 0 is
    # for real knees, whose condyles are not tori)
    params = replace(MbmbtConfig(), step2_optimizer="lm", step2_max_evals=60,
                     step3_optimizer="lm", step3_max_evals=60, contact_weight=1.0)
    reg = MultibodyRegistrar(tracker, terms, params)
    cam = trial.camera("cam1")
    i = 3
    Tf = read_tra(phantom / "truth" / "femur.tra")[i]
    Tt = read_tra(phantom / "truth" / "tibia.tra")[i]
    ct = tf.apply(Tt, tracker.drr_bones["tibia"].centre_model_mm)
    Tt_off = tf.perturb_about(Tt, [1.0, -0.8, 2.0, 1.0, -1.0, 0.8], ct, cam.R.T)

    c_tib = tracker.drr_bones["tibia"].centre_model_mm
    rel_true = tf.apply(tf.invert(Tf) @ Tt, c_tib)

    def err_mm(Tf_est, Tt_est):
        """Tibial centre in the femur's frame (the joint's pose) against the truth, mm."""
        return float(np.linalg.norm(tf.apply(tf.invert(Tf_est) @ Tt_est, c_tib) - rel_true))

    # step 2: the knee model fixes the tibia's out-of-plane translation, GC the rest
    L_true = terms.lengths(tf.invert(Tf) @ Tt)
    Tf2, Tt2, gc2 = reg.step2_instant(i, Tf, Tt_off, L_true)
    assert gc2 > reg._gc_sum(*reg._setup(i, Tf, Tt_off)[:3], Tf, Tt_off)
    assert err_mm(Tf2, Tt2) < 0.6 * err_mm(Tf, Tt_off)
    # step 3: flexion polynomials equal to the truth's values (E = 0 there)
    L, _, SV = terms.terms(tf.invert(Tf) @ Tt)
    const = lambda v: (lambda th: v)  # noqa: E731
    F_lig, F_sv = [const(x) for x in L], [const(x) for x in SV]
    cam_l, fixed, roi = reg._setup(i, Tf, Tt_off)[:3]
    n_terms = len(L) + len(SV)
    start = hybrid_objective(reg._gc_sum(cam_l, fixed, roi, Tf, Tt_off),
                             reg.model_deviation(tf.invert(Tf) @ Tt_off, F_lig, F_sv), n_terms, 1.0)
    Tf3, Tt3, obj3 = reg.step3_instant(i, Tf, Tt_off, F_lig, F_sv)
    assert obj3 < start
    assert err_mm(Tf3, Tt3) < 0.6 * err_mm(Tf, Tt_off)


def test_step1_levels_from_config(tmp_path):
    from core.errors import InputError

    default = load_run_config().mbmbt
    assert default == MbmbtConfig() and any(lv.optimizer == "ray" for lv in default.step1_levels)
    p = tmp_path / "c.toml"
    p.write_text("[mbmbt]\nstep1_levels = []\n")          # the papers' SbMBT: tracking.levels
    assert load_run_config(p).mbmbt.step1_levels == ()
    p.write_text('[[mbmbt.step1_levels]]\nscale = 0.5\noptimizer = "simplex"\n')
    with pytest.raises(InputError, match="step1_levels"):
        load_run_config(p)
    p.write_text('[mbmbt]\nlm_solver = "normal"\n')
    assert load_run_config(p).mbmbt.lm_solver == "normal"
    p.write_text('[mbmbt]\nlm_solver = "svd"\n')
    with pytest.raises(InputError, match="lm_solver"):
        load_run_config(p)


def test_step1_follows_the_papers_ga():
    from core.registration.mbmbt import step1_tracking_config

    cfg = load_run_config().tracking
    params = MbmbtConfig()
    assert step1_tracking_config(cfg, params).stages_for(1) == params.step1_levels
    ga = step1_tracking_config(cfg.with_optimizer("ga"), params)
    assert ga.stages_for(1) == ga.levels and all(lv.optimizer in ("ga", "powell") for lv in ga.levels)


def test_combined_drr_cache_equals_rendering_both_bones(phantom, terms):
    """Steps 2-3 reuse one bone's DRR while the other moves: same image as rendering both."""
    from core.render.drr import combined_bbox, render_drr
    trial = load_trial(phantom / "trial")
    tracker = Tracker(trial, ["femur", "tibia"], load_run_config().tracking)
    reg = MultibodyRegistrar(tracker, terms, MbmbtConfig())
    cam = trial.camera("cam1").scaled(0.5)
    Tf = read_tra(phantom / "truth" / "femur.tra")[3]
    Tt = read_tra(phantom / "truth" / "tibia.tra")[3]
    roi = combined_bbox(reg.bones, [Tf, Tt], cam, margin_px=4)
    drr = reg._combined_drr(cam, roi)
    moved = tf.perturb_about(Tt, [0.5, -0.3, 1.0, 1.0, 0.0, -0.5], tf.apply(Tt, reg.bones[1].centre_model_mm))
    for a, b in ((Tf, Tt), (Tf, moved), (Tf, Tt)):   # the last one is served from the cache
        ref = render_drr(reg.bones, [a, b], cam, method="splat", roi=roi)
        got = drr(a, b)
        assert got.max() > 0.1
        np.testing.assert_allclose(got, ref, rtol=0, atol=1e-5 * ref.max())
    assert not np.allclose(drr(Tf, moved), drr(Tf, Tt))


def test_depth_profile_recovers_a_planted_shift_of_the_pair(tmp_path_factory):
    """Both bones shifted along the ray by a planted amount come back within 0.8 mm; kinematics untouched."""
    from dataclasses import replace
    d = tmp_path_factory.mktemp("depth") / "ph"
    write_phantom(d, views="ml", n_frames=2, seed=3, image_size_px=384)   # 0.6 mm pixels at the knee
    trial = load_trial(d / "trial")
    reg = MultibodyRegistrar(Tracker(trial, ["femur", "tibia"], load_run_config().tracking), None, MbmbtConfig())
    cam = trial.camera("cam1")
    Tf, Tt = read_tra(d / "truth" / "femur.tra")[1], read_tra(d / "truth" / "tibia.tra")[1]
    c = 0.5 * (tf.apply(Tf, reg.bones[0].centre_model_mm) + tf.apply(Tt, reg.bones[1].centre_model_mm))
    ray = (c - cam.source_world_mm) / np.linalg.norm(c - cam.source_world_mm)
    for planted in (-3.0, 2.5):
        D = tf.translation_pose(planted * ray)
        f2, t2 = reg.depth_profile(1, D @ Tf, D @ Tt)
        assert abs(float(ray @ (f2[:3, 3] - Tf[:3, 3]))) < 0.8, planted
        np.testing.assert_allclose(tf.invert(f2) @ t2, tf.invert(Tf) @ Tt, atol=1e-9)
    off = MultibodyRegistrar(reg.tracker, None, replace(MbmbtConfig(), depth_scan_mm=0.0))
    D = tf.translation_pose(2.5 * ray)
    np.testing.assert_array_equal(off.depth_profile(1, D @ Tf, D @ Tt)[0], D @ Tf)
