"""Camera set-ups of the phantom: single-plane mediolateral, synchronous and interleaved biplane.

World frame = lab frame, mm: +y up, the knee near the origin, the femur's ML
axis roughly along world +z (to the subject's right). Each camera is a pinhole
looking from its source at the origin (the knee), image v down = world down.

* ``'ml'``: one mediolateral view, source ``source_distance_mm`` (1100) from the
  knee on the +z side, detector 300 mm beyond the knee; focal length such that
  the image spans ``fov_at_knee_mm`` (240 mm) at the knee.
* ``'biplane'``: cam1 a near-lateral oblique view (azimuth 15 deg towards anterior,
  elevation 3 deg), cam2 a near-anterior view (azimuth 90 deg, elevation 10 deg),
  ~75 deg apart; synchronous (same ``first_frame_time_s``).
* ``'interleaved'``: the same two views, cam2's first frame half a frame
  period after cam1's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.geometry.camera import Camera

__all__ = ["look_at_camera", "CameraSetup", "make_setup", "VIEWS"]

VIEWS = ("ml", "biplane", "interleaved")


def look_at_camera(source_world_mm, target_world_mm, *, image_size_px: int = 512,
                   fov_at_target_mm: float = 240.0, up_world=(0.0, 1.0, 0.0), name: str = "") -> Camera:
    """Pinhole camera at a source looking at a target, v down along world ``-up``.

    Parameters
    ----------
    source_world_mm, target_world_mm : (3,) positions, world mm.
    image_size_px : square image W = H.
    fov_at_target_mm : width of the field of view in the plane through the target.
    """
    S = np.asarray(source_world_mm, float)
    C = np.asarray(target_world_mm, float)
    z = C - S
    dist = float(np.linalg.norm(z))
    z /= dist
    up = np.asarray(up_world, float)
    y = -(up - (up @ z) * z)
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    R = np.vstack([x, y, z])
    t = -R @ S
    W = int(image_size_px)
    f = W * dist / float(fov_at_target_mm)
    c = (W - 1) / 2.0
    K = np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])
    return Camera(K, R, t, W, W, name)


@dataclass
class CameraSetup:
    """Cameras with their clocks.

    Attributes
    ----------
    cameras : list of :class:`core.geometry.camera.Camera` (names cam1, cam2, ...).
    frame_rate_hz : list, per camera.
    first_frame_time_s : list, per camera.
    views : 'ml' | 'biplane' | 'interleaved'.
    detector_distance_mm : source to detector distance (SID), for the record.
    """

    cameras: list
    frame_rate_hz: list
    first_frame_time_s: list
    views: str
    detector_distance_mm: float

    def frame_times_s(self, i: int, n_frames: int) -> np.ndarray:
        """(n_frames,) capture times of camera ``i``."""
        return self.first_frame_time_s[i] + np.arange(n_frames) / self.frame_rate_hz[i]


def _source(azimuth_deg: float, elevation_deg: float, dist_mm: float) -> np.ndarray:
    """Source position: azimuth from +z towards +x (anterior), elevation towards +y."""
    a, e = np.deg2rad(azimuth_deg), np.deg2rad(elevation_deg)
    return dist_mm * np.array([np.cos(e) * np.sin(a), np.sin(e), np.cos(e) * np.cos(a)])


def make_setup(views: str = "ml", *, image_size_px: int = 512, frame_rate_hz: float = 30.0,
               source_distance_mm: float = 1100.0, detector_beyond_mm: float = 300.0,
               fov_at_knee_mm: float = 240.0, target_world_mm=(0.0, -5.0, 0.0)) -> CameraSetup:
    """Cameras for one of :data:`VIEWS` (module docstring)."""
    target = np.asarray(target_world_mm, float)
    if views == "ml":
        dirs = [(0.0, 0.0)]
    elif views in ("biplane", "interleaved"):
        dirs = [(15.0, 3.0), (90.0, 10.0)]
    else:
        raise ValueError(f"views must be one of {VIEWS}, got {views!r}")
    cams = [look_at_camera(target + _source(a, e, source_distance_mm), target, image_size_px=image_size_px,
                           fov_at_target_mm=fov_at_knee_mm, name=f"cam{i + 1}")
            for i, (a, e) in enumerate(dirs)]
    rates = [float(frame_rate_hz)] * len(cams)
    t0 = [0.0] * len(cams)
    if views == "interleaved":
        t0[1] = 0.5 / float(frame_rate_hz)
    return CameraSetup(cams, rates, t0, views, source_distance_mm + detector_beyond_mm)
