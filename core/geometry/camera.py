"""Calibrated pinhole (perspective) X-ray camera, MayaCam 2.0 convention.

Frames: ``x_cam = R @ X_world + t`` (mm); ``[u, v, 1] ~ K @ x_cam``. Pixels are
0-based, u to the right, v down, origin at the top-left pixel centre of the
image as stored. The camera looks along +z_cam; the X-ray source (focal point)
is at ``-R.T @ t`` in world coordinates. Images are (H, W) arrays.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Camera"]


@dataclass(frozen=True)
class Camera:
    """A calibrated view.

    Attributes
    ----------
    K : (3, 3) intrinsics in pixels.
    R : (3, 3) rotation camera <- world.
    t_mm : (3,) translation camera <- world, mm.
    width_px, height_px : image size W, H.
    name : optional label.
    K_inv : (3, 3) inverse of K (derived).
    """

    K: np.ndarray
    R: np.ndarray
    t_mm: np.ndarray
    width_px: int
    height_px: int
    name: str = field(default="", compare=False)
    K_inv: np.ndarray = field(init=False, repr=False, compare=False)  # (3, 3) inverse of K

    def __post_init__(self):
        object.__setattr__(self, "K", np.asarray(self.K, dtype=float).reshape(3, 3))
        object.__setattr__(self, "R", np.asarray(self.R, dtype=float).reshape(3, 3))
        object.__setattr__(self, "t_mm", np.asarray(self.t_mm, dtype=float).reshape(3))
        object.__setattr__(self, "width_px", int(self.width_px))
        object.__setattr__(self, "height_px", int(self.height_px))
        object.__setattr__(self, "K_inv", np.linalg.inv(self.K))

    # --- geometry -----------------------------------------------------------
    @property
    def T_cam_from_world(self) -> np.ndarray:
        """(4, 4) rigid transform world -> camera."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.t_mm
        return T

    @property
    def T_world_from_cam(self) -> np.ndarray:
        """(4, 4) rigid transform camera -> world."""
        T = np.eye(4)
        T[:3, :3] = self.R.T
        T[:3, 3] = -self.R.T @ self.t_mm
        return T

    @property
    def source_world_mm(self) -> np.ndarray:
        """(3,) X-ray source (focal point) in world coordinates."""
        return -self.R.T @ self.t_mm

    @property
    def optical_axis_world(self) -> np.ndarray:
        """(3,) unit viewing direction (+z_cam) in world coordinates."""
        return self.R[2].copy()

    @property
    def focal_length_px(self) -> tuple[float, float]:
        """(fx, fy) in pixels."""
        return float(self.K[0, 0]), float(self.K[1, 1])

    @property
    def principal_point_px(self) -> tuple[float, float]:
        """(cx, cy) in pixels (0-based, v down)."""
        return float(self.K[0, 2]), float(self.K[1, 2])

    @property
    def shape(self) -> tuple[int, int]:
        """Image shape (H, W)."""
        return self.height_px, self.width_px

    def to_cam(self, pts_world_mm: np.ndarray) -> np.ndarray:
        """World points (N, 3) -> camera-frame points (N, 3), mm."""
        return np.asarray(pts_world_mm, dtype=float) @ self.R.T + self.t_mm

    def project(self, pts_world_mm: np.ndarray) -> np.ndarray:
        """Project world points (N, 3) mm -> pixels (N, 2) as (u, v)."""
        pc = self.to_cam(np.atleast_2d(pts_world_mm))
        uvw = pc @ self.K.T
        return uvw[:, :2] / uvw[:, 2:3]

    def pixel_rays_world(self, uv_px: np.ndarray) -> np.ndarray:
        """Unit ray directions (N, 3) in world from the source through pixels (N, 2)."""
        uv = np.atleast_2d(np.asarray(uv_px, dtype=float))
        h = np.column_stack([uv, np.ones(len(uv))])
        d_cam = h @ np.linalg.inv(self.K).T
        d_world = d_cam @ self.R  # R.T @ d for each row
        return d_world / np.linalg.norm(d_world, axis=1, keepdims=True)

    def all_pixel_rays_world(self) -> np.ndarray:
        """Unit ray directions (H, W, 3) for every pixel centre."""
        v, u = np.mgrid[0:self.height_px, 0:self.width_px]
        uv = np.column_stack([u.ravel(), v.ravel()]).astype(float)
        return self.pixel_rays_world(uv).reshape(self.height_px, self.width_px, 3)

    def scaled(self, factor: float) -> "Camera":
        """Camera for an image resampled by ``factor`` (0.5 = half resolution).

        Pixel centres map as ``u' = (u + 0.5) * factor - 0.5``.
        """
        s = float(factor)
        K = self.K.copy()
        K[0, 0] *= s
        K[1, 1] *= s
        K[0, 1] *= s
        K[0, 2] = (K[0, 2] + 0.5) * s - 0.5
        K[1, 2] = (K[1, 2] + 0.5) * s - 0.5
        W = max(1, int(round(self.width_px * s)))
        H = max(1, int(round(self.height_px * s)))
        return Camera(K, self.R, self.t_mm, W, H, self.name)

    def with_size(self, width_px: int, height_px: int) -> "Camera":
        """Same camera rescaled to a given image size (isotropic if aspect agrees)."""
        return self.scaled(width_px / self.width_px) if height_px * self.width_px == width_px * self.height_px \
            else _rescale_xy(self, width_px, height_px)


def _rescale_xy(cam: Camera, W: int, H: int) -> Camera:
    sx, sy = W / cam.width_px, H / cam.height_px
    K = cam.K.copy()
    K[0, 0] *= sx
    K[0, 1] *= sx
    K[1, 1] *= sy
    K[0, 2] = (K[0, 2] + 0.5) * sx - 0.5
    K[1, 2] = (K[1, 2] + 0.5) * sy - 0.5
    return Camera(K, cam.R, cam.t_mm, W, H, cam.name)
