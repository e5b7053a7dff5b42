"""Poses: compose/invert/apply, 6-vector round trip, rotation about a centre."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.geometry import transforms as tf


def random_pose(rng):
    R = Rotation.random(random_state=rng).as_matrix()
    return tf.make_pose(R, rng.normal(0, 100, 3))


def test_invert_and_compose():
    rng = np.random.default_rng(0)
    A, B = random_pose(rng), random_pose(rng)
    assert np.allclose(tf.compose(A, tf.invert(A)), np.eye(4), atol=1e-12)
    p = rng.normal(0, 50, (10, 3))
    assert np.allclose(tf.apply(tf.compose(A, B), p), tf.apply(A, tf.apply(B, p)), atol=1e-9)
    assert tf.is_rigid(A) and not tf.is_rigid(np.diag([2, 1, 1, 1.0]))


def test_params_round_trip():
    rng = np.random.default_rng(1)
    for _ in range(20):
        T = random_pose(rng)
        T2 = tf.pose_from_params(tf.params_from_pose(T))
        assert np.allclose(T, T2, atol=1e-9)
    # planted: 90 deg about z
    T = tf.pose_from_params([1, 2, 3, 0, 0, 90])
    assert np.allclose(tf.apply(T, [1, 0, 0]), [1, 3, 3], atol=1e-12)
    assert tf.rotation_angle_deg(T) == pytest.approx(90.0)


def test_perturb_about_centre_keeps_centre_fixed():
    rng = np.random.default_rng(2)
    T = random_pose(rng)
    c_model = np.array([10.0, -5.0, 30.0])
    c_world = tf.apply(T, c_model)
    A = Rotation.random(random_state=rng).as_matrix()
    T2 = tf.perturb_about(T, [0, 0, 0, 5, -3, 7], c_world, A)
    assert np.allclose(tf.apply(T2, c_model), c_world, atol=1e-9)  # pure rotation about the centre
    assert tf.rotation_angle_deg(tf.invert(T) @ T2) == pytest.approx(np.linalg.norm([5, -3, 7]), abs=1e-9)
    # a translation along the axes' z moves the centre by that amount along A[:, 2]
    T3 = tf.perturb_about(T, [0, 0, 4.0, 0, 0, 0], c_world, A)
    assert np.allclose(tf.apply(T3, c_model) - c_world, 4.0 * A[:, 2], atol=1e-9)


def test_orthonormalize_stops_drift():
    rng = np.random.default_rng(3)
    T = random_pose(rng)
    T[:3, :3] += rng.normal(0, 1e-5, (3, 3))  # a slightly non-rigid pose
    assert not tf.is_rigid(T, tol=1e-7)
    T2 = tf.orthonormalize(T)
    assert tf.is_rigid(T2, tol=1e-12)
    assert np.allclose(T2, T, atol=1e-4) and np.allclose(T2[:3, 3], T[:3, 3])
