"""Suspect instants: planted score drops and pose jumps are found, a smooth trial gives none."""
from __future__ import annotations

import numpy as np

from core.geometry import transforms as tf
from core.phantom.motion import make_motion
from core.analysis.review import ReviewConfig, suspect_instants


def _trial(n=40, seed=0):
    m = make_motion(np.arange(n) / 30.0, profile="lunge", seed=seed)
    rng = np.random.default_rng(seed)
    poses = {"femur": m.T_world_from_femur.copy(), "tibia": m.T_world_from_tibia.copy()}
    scores = {b: 0.8 + 0.05 * np.sin(np.arange(n) / 6.0) + rng.normal(0, 0.004, n) for b in poses}
    return poses, scores


def test_smooth_lunge_has_no_suspects():
    poses, scores = _trial()
    assert suspect_instants(scores, poses) == []


def test_planted_faults_are_found_and_nothing_else():
    poses, scores = _trial()
    scores["femur"][7] -= 0.10                                   # registration slipped: score drop
    poses["tibia"][12] = tf.translation_pose([2.0, -1.5, 1.5]) @ poses["tibia"][12]   # 2.9 mm jump
    c = poses["tibia"][20][:3, 3]
    R = tf.rotation_from_rotvec_rad(np.deg2rad([0.0, 4.0, 0.0]))
    poses["tibia"][20] = tf.make_pose(R, c - R @ c) @ poses["tibia"][20]               # 4 deg turn in place
    found = {(s.index, s.bone): s.reason for s in suspect_instants(scores, poses)}
    assert set(found) == {(7, "femur"), (12, "tibia"), (20, "tibia")}, found
    assert "score" in found[(7, "femur")]
    assert "mm" in found[(12, "tibia")] and "2.9" in found[(12, "tibia")]
    assert "deg" in found[(20, "tibia")]


def test_gaps_and_thresholds():
    poses, scores = _trial(n=20)
    poses["femur"][5] = np.nan                                  # untracked instant: neighbours not tested
    scores["femur"][5] = np.nan
    poses["femur"][10] = tf.translation_pose([0.6, 0.0, 0.0]) @ poses["femur"][10]
    assert suspect_instants(scores, poses) == []               # 0.6 mm < min_jump_mm (1 mm)
    loose = ReviewConfig(min_jump_mm=0.3)
    assert [(s.index, s.bone) for s in suspect_instants(scores, poses, config=loose)] == [(10, "femur")]
