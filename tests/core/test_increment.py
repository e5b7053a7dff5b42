"""The pose increment: delta = 0 is the start, rotations turn about the centre, the ray moves only the depth."""
from __future__ import annotations

import numpy as np

from core.geometry import transforms as tf
from core.phantom import look_at_camera
from core.registration.increment import PoseIncrement, viewing_ray_cam


def _setup():
    cam = look_at_camera([900.0, 40.0, -30.0], [0.0, 0.0, 0.0], image_size_px=256, name="cam1")
    T_world_from_model = tf.pose_from_params([5.0, -3.0, 2.0, 10.0, -20.0, 5.0])
    centre_model_mm = np.array([1.0, 2.0, 30.0])
    return cam, T_world_from_model, centre_model_mm


def test_zero_increment_is_the_start_and_rotations_keep_the_centre():
    cam, T_world_from_model, c_model_mm = _setup()
    inc = PoseIncrement.about_centre_of(T_world_from_model, c_model_mm, cam, "cam1")
    np.testing.assert_allclose(inc.pose(np.zeros(6)), T_world_from_model, atol=1e-12)
    np.testing.assert_allclose(inc.centre_world_mm, tf.apply(T_world_from_model, c_model_mm))
    turned = inc.pose([0.0, 0.0, 0.0, 3.0, -2.0, 1.0])
    np.testing.assert_allclose(tf.apply(turned, c_model_mm), inc.centre_world_mm, atol=1e-9)
    # translations are in the camera's axes: +z is along the optical axis
    moved = inc.pose([0.0, 0.0, 5.0, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(tf.apply(moved, c_model_mm) - inc.centre_world_mm, 5.0 * cam.optical_axis_world,
                               atol=1e-9)


def test_moving_along_the_viewing_ray_keeps_the_centre_on_its_pixel():
    cam, T_world_from_model, c_model_mm = _setup()
    inc = PoseIncrement.about_centre_of(T_world_from_model, c_model_mm, cam, "cam1")
    assert abs(np.linalg.norm(inc.ray_cam) - 1.0) < 1e-12
    np.testing.assert_array_equal(inc.ray_cam, viewing_ray_cam(cam, inc.centre_world_mm))
    moved = inc.pose(inc.along_ray(6.0))
    c_moved_mm = tf.apply(moved, c_model_mm)
    np.testing.assert_allclose(cam.project(c_moved_mm[None]), cam.project(inc.centre_world_mm[None]), atol=1e-9)
    depth = lambda p: float(cam.to_cam(p[None])[0, 2])  # noqa: E731
    assert depth(c_moved_mm) > depth(inc.centre_world_mm)      # away from the source
    np.testing.assert_allclose(np.linalg.norm(c_moved_mm - inc.centre_world_mm), 6.0, atol=1e-9)
