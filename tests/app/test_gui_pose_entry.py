"""Typed pose values, copy/paste, keyframe interpolation, click-to-place, the starting pose."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.state import InstantStatus


def _pose(rotvec_deg, t_mm):
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(np.radians(rotvec_deg)).as_matrix()
    T[:3, 3] = t_mm
    return T


def test_typed_camera_values_round_trip_exactly(make_window, small_trial):
    w = make_window(small_trial)
    st, lg = w.state, w.logic
    cam = st.camera_names[0]
    T0 = st.display_pose("femur")
    vals = lg.typed_values("femur", cam)
    # the panel shows them, and Apply with the shown values changes nothing (beyond rounding to 1e-3)
    pp = w.pose_panel
    pp.sync()
    np.testing.assert_allclose(pp.typed(), vals, atol=5e-4)
    # typed values -> pose -> values: exact
    planted = np.array([12.25, -7.5, 850.125, 10.0, -20.0, 35.5])
    T = lg.set_typed_values("femur", cam, planted)
    np.testing.assert_allclose(lg.typed_values("femur", cam), planted, atol=1e-9)
    np.testing.assert_allclose(st.pose("femur"), T, atol=0)
    # the centre is where the camera values say: x, y, z in the camera frame
    c = st.centre_world_mm("femur")
    np.testing.assert_allclose(st.cameras[cam].to_cam(c[None])[0], planted[:3], atol=1e-9)
    assert st.undo_label() == "typed pose"
    st.undo()
    np.testing.assert_allclose(st.display_pose("femur"), T0, atol=1e-12)
    # through the panel's fields and Apply
    pp.frame.setCurrentIndex(0)
    pp.set_typed(planted)
    pp.apply_typed()
    np.testing.assert_allclose(lg.typed_values("femur", cam), planted, atol=1e-9)


def test_typed_joint_values_round_trip_and_keep_the_femur(make_window, small_trial):
    w = make_window(small_trial)
    st, lg = w.state, w.logic
    Tf = st.display_pose("femur").copy()
    planted = np.array([35.0, 2.5, -4.0, 3.0, -20.0, 1.5])   # flexion, add, int rot (deg), ant, prox, med (mm)
    lg.set_typed_values("tibia", "joint", planted)
    np.testing.assert_allclose(lg.typed_values("tibia", "joint"), planted, atol=1e-8)
    np.testing.assert_array_equal(st.display_pose("femur"), Tf)
    assert st.status["tibia"][st.current_index] == InstantStatus.EDITED


def test_copy_paste_between_instants(make_window, small_trial):
    w = make_window(small_trial)
    st = w.state
    st.set_current(0)
    P0 = st.display_poses(0)
    w.run_action("copy_pose")
    st.set_current(3)
    assert not st.has_pose("femur", 3)
    w.run_action("paste_pose")
    for b in st.bone_names:
        np.testing.assert_array_equal(st.pose(b, 3), P0[b])
        assert st.status[b][3] == InstantStatus.EDITED
    assert st.undo_label() == "paste pose"
    st.undo()                                    # one undo step for all bones
    assert not st.has_pose("femur", 3) and not st.has_pose("tibia", 3)


def test_keyframe_interpolation_reproduces_a_planted_linear_motion(make_window, small_trial):
    """Bone centre moving at constant velocity, rotating at constant angular velocity about a fixed axis:
    keyframes at 0 and 3, instants 1 and 2 interpolated exactly (SLERP + linear centre)."""
    w = make_window(small_trial, init=False)
    st = w.state
    t = st.times_s
    axis = np.array([0.3, -0.5, 0.81])
    axis /= np.linalg.norm(axis)
    R0 = Rotation.from_rotvec([0.1, 0.2, -0.3]).as_matrix()
    c_model = st.centres_model_mm["femur"]
    truth = []
    for i in range(st.n_instants):
        u = (t[i] - t[0]) / (t[3] - t[0])
        R = Rotation.from_rotvec(axis * np.radians(24.0) * u).as_matrix() @ R0
        c = np.array([10.0, -5.0, 900.0]) + u * np.array([6.0, -3.0, 12.0])
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = c - R @ c_model
        truth.append(T)
    for k in (0, 3):
        st.set_pose("femur", k, truth[k])
        st.set_keyframe(k, True)
    n = w.logic.interpolate()
    assert n == 2
    for i in (1, 2):
        np.testing.assert_allclose(st.pose("femur", i), truth[i], atol=1e-9)
        assert st.status["femur"][i] == InstantStatus.INTERPOLATED
    assert st.instant_status(1) == InstantStatus.INTERPOLATED
    w.timeline.bar.repaint()                      # the timeline paints the interpolated status
    st.undo()
    assert not st.has_pose("femur", 1)


def test_click_to_place_puts_the_centre_under_the_clicks(make_window, small_trial, tmp_path):
    """Single view: the centre goes on the clicked ray at its depth; its projection is the click."""
    w = make_window(small_trial)
    st = w.state
    v = w.views[0]
    v.render_now("splat")
    w.start_place(optimise=False)
    assert v.on_place is not None
    target = (101.3, 140.7)
    v.on_place(v.camera_name, *target)
    assert v.on_place is None
    cam = v._image_camera()
    uv = cam.project(st.centre_world_mm(st.active_bone)[None])[0]
    assert np.hypot(*(uv - target)) < 2.0
    assert st.undo_label() == "place bone"


def test_click_to_place_two_views_triangulates(tmp_path):
    """Two views: the centre at the point nearest both clicked rays; it projects within 2 px of each click."""
    from app.logic.pose_entry import place_centre_from_clicks
    from core.geometry.camera import Camera
    K = np.array([[1500.0, 0, 256], [0, 1500.0, 256], [0, 0, 1]])
    R1 = np.eye(3)
    R2 = Rotation.from_euler("y", 90, degrees=True).as_matrix()
    P = np.array([5.0, -8.0, 0.0])
    cams = [Camera(K=K, R=R, t_mm=np.array([0.0, 0.0, 1000.0]), width_px=512, height_px=512) for R in (R1, R2)]
    clicks = [(c, tuple(c.project((P + np.array([0.3, -0.2, 0.4]))[None])[0] + [0.8, -0.6]))  # sloppy clicks
              for c in cams]
    T = place_centre_from_clicks(_pose([10, 0, 0], [40.0, 30.0, -20.0]), np.array([1.0, 2.0, 3.0]), clicks)
    c_world = T[:3, :3] @ np.array([1.0, 2.0, 3.0]) + T[:3, 3]
    for c, uv in clicks:
        assert np.hypot(*(c.project(c_world[None])[0] - np.array(uv))) < 2.0
    np.testing.assert_allclose(T[:3, :3], _pose([10, 0, 0], [0, 0, 0])[:3, :3])     # orientation kept


def test_untracked_trial_starts_with_the_bones_articulated(make_window, small_trial):
    """No pose anywhere: both bones moved by one transform (their CT relative pose), centred between the
    cameras' axes, the femur's proximal axis up in the image."""
    w = make_window(small_trial, init=False)
    st = w.state
    Tf, Tt = st.display_pose("femur"), st.display_pose("tibia")
    np.testing.assert_allclose(Tf, Tt, atol=1e-12)                 # relative pose = the CT's (identity)
    assert np.linalg.norm(st.centre_world_mm("femur") - st.centre_world_mm("tibia")) > 20.0   # not on top
    cam = st.cameras[st.camera_names[0]]
    acs = w.resources.acs["femur"]
    up_world = Tf[:3, :3] @ acs[:3, 1]
    assert float(up_world @ -cam.R[1]) == pytest.approx(1.0, abs=1e-9)
    mid = 0.5 * (st.centre_world_mm("femur") + st.centre_world_mm("tibia"))
    uv = cam.project(mid[None])[0]
    assert abs(uv[0] - cam.width_px / 2) < cam.width_px / 4 and abs(uv[1] - cam.height_px / 2) < cam.height_px / 4
