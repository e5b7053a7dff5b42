"""The pose increment searched by the optimisers: the one place a pose is a 6-vector.

An increment ``delta = [t_mm(3), rotvec_deg(3)]`` is expressed in the axes of
a camera (the instant's first view: x right and y down in the image, z along
the optical axis), about a centre fixed in the world at the starting pose (the
bone's attenuation centroid): the bone turns about the centre by the rotation
vector, then moves by ``t`` (:func:`core.geometry.transforms.perturb_about`).
So rotations and translations do not couple, x, y are in-plane and z is the
depth one view fixes poorly; ``delta = 0`` is the starting pose.
"""
from __future__ import annotations

import numpy as np

from core.geometry import transforms as tf
from core.geometry.camera import Camera

__all__ = ["PoseIncrement", "viewing_ray_cam"]


def viewing_ray_cam(camera: Camera, point_world_mm: np.ndarray) -> np.ndarray:
    """(3,) unit direction, camera axes, of the ray from ``camera``'s source through a world point (3,) mm."""
    p_cam_mm = camera.to_cam(np.asarray(point_world_mm, float)[None])[0]
    return p_cam_mm / np.linalg.norm(p_cam_mm)


class PoseIncrement:
    """Increments of one bone's pose about its centre, in one camera's axes.

    Parameters
    ----------
    T_world_from_model_init : (4, 4) starting pose (``delta = 0``).
    centre_world_mm : (3,) rotation centre, world frame.
    camera : full-resolution camera whose axes the increment uses.
    view : that camera's name.

    Attributes
    ----------
    R_world_from_axes : (3, 3) orientation of the increment's axes (``camera.R.T``).
    """

    def __init__(self, T_world_from_model_init: np.ndarray, centre_world_mm: np.ndarray, camera: Camera,
                 view: str = ""):
        self.T_world_from_model_init = T_world_from_model_init
        self.centre_world_mm = centre_world_mm
        self.camera = camera
        self.view = view
        self.R_world_from_axes = camera.R.T
        self._ray_cam: np.ndarray | None = None

    @classmethod
    def about_centre_of(cls, T_world_from_model_init: np.ndarray, centre_model_mm: np.ndarray, camera: Camera,
                        view: str = "") -> "PoseIncrement":
        """Increments about a bone's centre given in its model frame (3,) mm."""
        return cls(T_world_from_model_init, tf.apply(T_world_from_model_init, centre_model_mm), camera, view)

    def pose(self, delta: np.ndarray) -> np.ndarray:
        """(4, 4) T_world_from_model of the increment ``delta`` (6,) ``[t_mm(3), rotvec_deg(3)]``."""
        return tf.perturb_about(self.T_world_from_model_init, delta, self.centre_world_mm, self.R_world_from_axes)

    @property
    def ray_cam(self) -> np.ndarray:
        """(3,) unit direction, camera axes, of the viewing ray through the centre (source to centre)."""
        if self._ray_cam is None:
            self._ray_cam = viewing_ray_cam(self.camera, self.centre_world_mm)
        return self._ray_cam

    def along_ray(self, offset_mm: float) -> np.ndarray:
        """(6,) increment moving the bone ``offset_mm`` along the viewing ray (away from the source: > 0)."""
        return np.r_[offset_mm * self.ray_cam, 0.0, 0.0, 0.0]
