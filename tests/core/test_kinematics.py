"""Grood–Suntay forward/inverse: known answers, signs for right and left, round trips."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.knee.kinematics import (JointCoordinates, grood_suntay, joint_from_relative_pose,
                             relative_pose_from_joint)
from core.geometry.transforms import invert, make_pose


def _rand_pose(rng, t_scale=50.0):
    return make_pose(Rotation.random(random_state=rng).as_matrix(), rng.normal(0, t_scale, 3))


def _rot(axis, deg):
    return make_pose(Rotation.from_rotvec(np.deg2rad(deg) * np.asarray(axis, float)).as_matrix(), np.zeros(3))


@pytest.mark.parametrize("side", ["right", "left"])
def test_pure_flexion_30(side):
    # tibia rotated about the femoral ML axis so that its distal end moves posteriorly
    # (tibial +y tilts anteriorly): rotation by -30 deg about +z (z to the right).
    T = _rot([0, 0, 1], -30.0)
    jc = joint_from_relative_pose(T, side)
    assert jc.flexion_deg == pytest.approx(30.0, abs=1e-9)
    for name in ("adduction_deg", "internal_rotation_deg", "anterior_mm", "proximal_mm", "medial_mm"):
        assert getattr(jc, name) == pytest.approx(0.0, abs=1e-9)


def test_signs_right_and_left():
    # Adduction (varus): distal tibia moves medially. Right knee: medial = -z, so the tibial
    # +y axis tips towards +z: rotation +5 deg about +x.
    assert joint_from_relative_pose(_rot([1, 0, 0], 5.0), "right").adduction_deg == pytest.approx(5.0)
    assert joint_from_relative_pose(_rot([1, 0, 0], 5.0), "left").adduction_deg == pytest.approx(-5.0)
    # Internal rotation: tibial anterior (+x) turns medially. Right: towards -z = +rotation about +y.
    assert joint_from_relative_pose(_rot([0, 1, 0], 7.0), "right").internal_rotation_deg == pytest.approx(7.0)
    assert joint_from_relative_pose(_rot([0, 1, 0], 7.0), "left").internal_rotation_deg == pytest.approx(-7.0)
    # Translations of the tibial origin: +x anterior, +y proximal, +z right.
    T = make_pose(np.eye(3), [2.0, -30.0, 4.0])
    r = joint_from_relative_pose(T, "right")
    l = joint_from_relative_pose(T, "left")
    assert (r.anterior_mm, r.proximal_mm, r.medial_mm) == pytest.approx((2.0, -30.0, -4.0))
    assert (l.anterior_mm, l.proximal_mm, l.medial_mm) == pytest.approx((2.0, -30.0, 4.0))


def test_translation_along_floating_axes():
    # after 90 deg flexion the tibial long axis is anterior: a 10 mm move along it is proximal_mm
    jc = JointCoordinates(90.0, 0, 0, 0.0, 10.0, 0.0)
    T = relative_pose_from_joint(jc, np.eye(4), np.eye(4), "right")
    assert T[:3, 3] == pytest.approx([10.0, 0, 0], abs=1e-9)


@pytest.mark.parametrize("side", ["right", "left"])
def test_round_trip_random(side):
    rng = np.random.default_rng(1)
    Tfa, Tta = _rand_pose(rng), _rand_pose(rng)
    n = 200
    arr = np.column_stack([rng.uniform(-20, 140, n), rng.uniform(-20, 20, n), rng.uniform(-40, 40, n),
                           rng.uniform(-15, 15, n), rng.uniform(-50, 0, n), rng.uniform(-10, 10, n)])
    jc = JointCoordinates.from_array(arr)
    T_femur_from_tibia = relative_pose_from_joint(jc, Tfa, Tta, side)
    assert T_femur_from_tibia.shape == (n, 4, 4)
    Twf = np.stack([_rand_pose(rng) for _ in range(n)])
    Twt = Twf @ T_femur_from_tibia
    back = grood_suntay(Twf, Twt, Tfa, Tta, side)
    np.testing.assert_allclose(back.as_array(), arr, atol=1e-8)
    # single-pose call agrees with the stacked one and returns floats
    one = grood_suntay(Twf[3], Twt[3], Tfa, Tta, side)
    assert isinstance(one.flexion_deg, float)
    np.testing.assert_allclose(one.as_array(), arr[3], atol=1e-8)


def test_forward_inverse_random_poses():
    rng = np.random.default_rng(2)
    for _ in range(50):
        T = _rand_pose(rng)
        if abs(T[2, 1]) > 0.99:  # gimbal lock of the z-x-y sequence
            continue
        jc = joint_from_relative_pose(T, "right")
        T2 = relative_pose_from_joint(jc, np.eye(4), np.eye(4), "right")
        np.testing.assert_allclose(T2, T, atol=1e-9)


def test_nan_pose_gives_nan_row():
    rng = np.random.default_rng(3)
    Twf = np.stack([_rand_pose(rng), np.full((4, 4), np.nan)])
    Twt = np.stack([_rand_pose(rng), _rand_pose(rng)])
    jc = grood_suntay(Twf, Twt, np.eye(4), np.eye(4), "right")
    a = jc.as_array()
    assert np.all(np.isfinite(a[0])) and np.all(np.isnan(a[1]))


def test_acs_offsets_are_used():
    # both bones' ACS shifted: coordinates depend only on the ACS relative pose
    Tfa = make_pose(np.eye(3), [0, -400, 0])
    Tta = make_pose(np.eye(3), [0, 0, 0])
    T_world_from_femur = np.eye(4)
    T_world_from_tibia = make_pose(np.eye(3), [1.0, -430.0, 0.0])
    jc = grood_suntay(T_world_from_femur, T_world_from_tibia, Tfa, Tta, "right")
    assert (jc.anterior_mm, jc.proximal_mm) == pytest.approx((1.0, -30.0))
    assert invert(Tfa)[1, 3] == 400
