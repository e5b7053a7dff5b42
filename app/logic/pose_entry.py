"""Typed 6-DOF pose values and click-to-place (Qt-free).

Two frames of typed values, as Autoscoper and JointTrack users type them:

* **camera frame** of a camera ``C``: ``[x_mm, y_mm, z_mm, rx_deg, ry_deg, rz_deg]`` where
  ``(x, y, z)`` is the bone's rotation centre (the nudge centre, :attr:`SessionState.centres_model_mm`)
  in the camera frame (x image right, y image down, z away from the source, mm) and
  ``(rx, ry, rz)`` are the extrinsic x-y-z Euler angles (degrees, scipy ``"xyz"``) of
  ``R_cam_from_model``: ``R = Rz(rz) @ Ry(ry) @ Rx(rx)``.
* **joint coordinates** (tibia relative to femur, Grood–Suntay, the README's signs):
  ``[flexion_deg, adduction_deg, internal_rotation_deg, anterior_mm, proximal_mm, medial_mm]``;
  the femur stays where it is.

Click-to-place: the user clicks where a bone's centre is in one or more views; the centre is put at the
point nearest to all the clicked rays (least squares; one view: on the ray at the bone's current depth),
orientation unchanged.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from core.errors import InputError
from core.knee.kinematics import JointCoordinates, grood_suntay, relative_pose_from_joint

__all__ = ["CAMERA_FIELDS", "JOINT_FIELDS", "camera_values", "pose_from_camera_values", "joint_values",
           "tibia_pose_from_joint_values", "place_centre_from_clicks", "closest_point_to_rays"]

CAMERA_FIELDS = ("x_mm", "y_mm", "z_mm", "rx_deg", "ry_deg", "rz_deg")
JOINT_FIELDS = ("flexion_deg", "adduction_deg", "internal_rotation_deg", "anterior_mm", "proximal_mm", "medial_mm")


def camera_values(T_world_from_model: np.ndarray, centre_model_mm: np.ndarray, camera) -> np.ndarray:
    """(6,) camera-frame values of a pose (see the module docstring)."""
    T = np.asarray(T_world_from_model, float)
    c_world = T[:3, :3] @ np.asarray(centre_model_mm, float) + T[:3, 3]
    c_cam = camera.R @ c_world + camera.t_mm
    R_cam_from_model = camera.R @ T[:3, :3]
    return np.r_[c_cam, Rotation.from_matrix(R_cam_from_model).as_euler("xyz", degrees=True)]


def pose_from_camera_values(values, centre_model_mm: np.ndarray, camera) -> np.ndarray:
    """T_world_from_model (4, 4) of camera-frame ``values`` (6,): the inverse of :func:`camera_values`."""
    v = np.asarray(values, float).reshape(6)
    if not np.all(np.isfinite(v)):
        raise InputError("pose values must be finite numbers")
    R_cam_from_model = Rotation.from_euler("xyz", v[3:], degrees=True).as_matrix()
    R_world_from_model = camera.R.T @ R_cam_from_model
    c_world = camera.R.T @ (v[:3] - camera.t_mm)
    T = np.eye(4)
    T[:3, :3] = R_world_from_model
    T[:3, 3] = c_world - R_world_from_model @ np.asarray(centre_model_mm, float)
    return T


def joint_values(T_world_from_femur, T_world_from_tibia, acs_femur, acs_tibia, side: str) -> np.ndarray:
    """(6,) Grood–Suntay coordinates of the tibia relative to the femur (:data:`JOINT_FIELDS`)."""
    return np.asarray(grood_suntay(T_world_from_femur, T_world_from_tibia, acs_femur, acs_tibia, side).as_array(),
                      float).reshape(6)


def tibia_pose_from_joint_values(values, T_world_from_femur, acs_femur, acs_tibia, side: str) -> np.ndarray:
    """T_world_from_tibia (4, 4) that has the joint coordinates ``values`` (6,) with the femur fixed."""
    v = np.asarray(values, float).reshape(6)
    if not np.all(np.isfinite(v)):
        raise InputError("joint coordinates must be finite numbers")
    T_femur_from_tibia = relative_pose_from_joint(JointCoordinates.from_array(v), acs_femur, acs_tibia, side)
    return np.asarray(T_world_from_femur, float) @ T_femur_from_tibia


def closest_point_to_rays(origins_mm: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    """(3,) the point with the least summed squared distance to the lines ``origin + s dir`` (>= 2 lines,
    not all parallel)."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for o, d in zip(np.asarray(origins_mm, float), np.asarray(dirs, float)):
        d = d / np.linalg.norm(d)
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ o
    return np.linalg.lstsq(A, b, rcond=None)[0]


def place_centre_from_clicks(T_world_from_model: np.ndarray, centre_model_mm: np.ndarray,
                             clicks: dict) -> np.ndarray:
    """The pose moved (translation only) so that the bone centre lies on the clicked rays.

    Parameters
    ----------
    T_world_from_model : (4, 4) current pose.
    centre_model_mm : (3,) bone centre, model frame.
    clicks : sequence of (camera, (u_px, v_px)), each camera a ``core.geometry.camera.Camera`` of the
        image the click was made on (its pixel grid).

    Returns
    -------
    (4, 4) T_world_from_model.
    """
    if not clicks:
        raise InputError("click-to-place needs at least one click")
    T = np.asarray(T_world_from_model, float).copy()
    c_world = T[:3, :3] @ np.asarray(centre_model_mm, float) + T[:3, 3]
    clicks = list(clicks.items()) if isinstance(clicks, dict) else list(clicks)
    origins, dirs = [], []
    for cam, (u, v) in clicks:
        d_cam = np.linalg.inv(cam.K) @ np.array([float(u), float(v), 1.0])
        origins.append(cam.source_world_mm)
        dirs.append(cam.R.T @ d_cam)
    if len(clicks) == 1:
        o, d = origins[0], dirs[0] / np.linalg.norm(dirs[0])
        cam = clicks[0][0]
        depth = float((cam.R @ c_world + cam.t_mm)[2])
        d_cam = cam.R @ d
        target = o + d * (depth / d_cam[2])          # on the ray, at the bone's current depth
    else:
        target = closest_point_to_rays(np.array(origins), np.array(dirs))
    T[:3, 3] += target - c_world
    return T
