"""AIMT's rules between the stages (issue 16): re-acquisition against the best recent score, and
stage 1's prediction with ``aimt.pf_rotation = false``.

Re-acquisition (``aimt.reacquire_window``; the hop): a drifting bone's score sinks a little at every instant: each step is less than the
``tracking.reacquire_drop`` (25 %) that the tracking's rule (the preceding instant's score)
needs, so that rule never fires. Planted: a registration whose final scores sink so (the
registration itself replaced by the planted scores, so the test checks the rule, fast); the
re-acquisition must run exactly at the instants where the score is below 75 % of the best of
the last ``reacquire_window`` instants since the last re-acquisition, and never with a window of 1.
"""
from __future__ import annotations

import numpy as np
import pytest

from core.io.trial import load_trial
from core.phantom import write_phantom
from core.geometry import transforms as tf
from core.io.tra import read_tra
from core.registration.aimt import AimtTracker, reference_score, track_aimt, with_rotation_of
from core.registration.settings import AimtConfig, TrackingConfig
from core.runs.pipeline import read_init_poses

#: planted final scores per instant (instant 0 = the keyframe); every step is a drop of less than 25 %
PLANTED = [0.60, 0.57, 0.54, 0.50, 0.44, 0.42, 0.40, 0.37, 0.31, 0.30, 0.29, 0.28]


@pytest.fixture(scope="module")
def inter(tmp_path_factory):
    d = tmp_path_factory.mktemp("aimt_re") / "ph"
    write_phantom(d, views="interleaved", n_frames=6, seed=2, image_size_px=64, motion_fraction=0.25, voxel_size_mm=2.0)
    return d


def test_reference_score_is_the_best_of_the_window():
    assert reference_score([], 4) is None
    assert reference_score([0.5, 0.9, 0.4, 0.3, 0.2], 4) == pytest.approx(0.9)
    assert reference_score([0.5, 0.9, 0.4, 0.3, 0.2], 3) == pytest.approx(0.4)
    assert reference_score([0.5, 0.2], 1) == pytest.approx(0.2)
    assert reference_score([0.7, float("nan")], 2) == pytest.approx(0.7)


def _run(inter, window: int, monkeypatch) -> tuple[list[int], list[float]]:
    trial = load_trial(inter / "trial")
    n = trial.timeline().n_instants
    assert n == len(PLANTED)
    init = read_init_poses(inter / "init", ["femur"], n, trial=trial)
    tr = AimtTracker(trial, ["femur"], TrackingConfig(reacquire_drop=0.25),
                     AimtConfig(reacquire_window=window, processes=1))
    calls = []

    def register(b, index, T, wide=False, cancel=None, **kw):
        return T.copy(), PLANTED[index]

    def reacquire(b, index, got, starts, cancel):
        calls.append(index)
        return got                                     # nothing better found: the score stays

    monkeypatch.setattr(tr, "_register", register)
    monkeypatch.setattr(tr, "_reacquire", reacquire)
    monkeypatch.setattr(tr, "predict", lambda b, index, prev, T_prev, T_vel, seed=0: (T_prev.copy(), {}))
    monkeypatch.setattr(tr, "synthesise", lambda index: "interpolated")
    scores = [r.scores["femur"] for r in track_aimt(tr, init, range(n))]
    return calls, scores


def test_a_slowly_sinking_score_triggers_reacquisition(inter, monkeypatch):
    calls, scores = _run(inter, 4, monkeypatch)
    assert scores == pytest.approx(PLANTED)
    # 0.44 < 0.75 x 0.60 (best of instants 0-3); then the reference restarts at 0.44: 0.31 < 0.75 x 0.44
    assert calls == [4, 8]


def test_a_window_of_one_is_the_tracking_rule(inter, monkeypatch):
    calls, _ = _run(inter, 1, monkeypatch)
    assert calls == []                                 # no single step drops by 25 %


def test_with_rotation_of_keeps_the_centre_and_takes_the_rotation():
    rng = np.random.default_rng(3)
    from scipy.spatial.transform import Rotation
    A = tf.make_pose(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3) * 50)
    B = tf.make_pose(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3) * 50)
    c = np.array([10.0, -20.0, 5.0])
    T = with_rotation_of(A, B, c)
    np.testing.assert_allclose(T[:3, :3], B[:3, :3], atol=1e-12)
    np.testing.assert_allclose(tf.apply(T, c[None]), tf.apply(A, c[None]), atol=1e-9)


def test_prediction_without_pf_rotation_takes_constant_velocitys_rotation(inter):
    """Planted: the constant-velocity pose is the truth turned by 2 deg about the bone centre; with
    ``pf_rotation = false`` stage 1 must return exactly that rotation, at the particle filter's centre
    (the same filter, same seed, as with ``pf_rotation = true``)."""
    from scipy.spatial.transform import Rotation
    trial = load_trial(inter / "trial")
    truth = read_tra(inter / "truth" / "femur.tra")
    got = {}
    for rot in (True, False):
        tr = AimtTracker(trial, ["femur"], TrackingConfig(), AimtConfig(pf_rotation=rot, processes=1))
        tr.synthesise(2)
        tr.synthesise(3)
        c = tr.drr_bones["femur"].centre_model_mm
        R = Rotation.from_rotvec(np.radians([2.0, 0.0, 0.0])).as_matrix()
        T_vel = truth[3] @ tf.make_pose(R, c - R @ c)
        got[rot] = tr.predict("femur", 3, 2, truth[2], T_vel, seed=5)[0]
    np.testing.assert_allclose(got[False][:3, :3], T_vel[:3, :3], atol=1e-9)
    np.testing.assert_allclose(tf.apply(got[False], c[None]), tf.apply(got[True], c[None]), atol=1e-6)
    assert tf.rotation_angle_deg(got[True] @ tf.invert(T_vel)) > 1e-3    # the filter's own rotation differs
