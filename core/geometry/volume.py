"""CT volume: voxels in HU on a grid with a voxel -> model affine.

Frames: voxel indices (i, j, k) index ``voxels_hu[i, j, k]`` (NIfTI order, not
numpy's z-first image order). ``T_model_from_voxel`` maps ``[i, j, k, 1]`` to
model-frame mm exactly as ``nibabel.load(p).affine`` does. Spacing (mm) is the
column norms of its 3x3 part.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["Volume", "MU_WATER_PER_MM", "hu_to_mu_per_mm"]

#: Linear attenuation of water at a typical fluoroscopy effective energy (~60 keV), 1/mm.
MU_WATER_PER_MM = 0.0206


def hu_to_mu_per_mm(hu: np.ndarray, mu_water_per_mm: float = MU_WATER_PER_MM) -> np.ndarray:
    """Hounsfield units -> linear attenuation (1/mm), clipped at 0 (air = 0)."""
    mu = mu_water_per_mm * (1.0 + np.asarray(hu, dtype=np.float32) / 1000.0)
    return np.clip(mu, 0.0, None).astype(np.float32)


@dataclass
class Volume:
    """A CT (sub-)volume.

    Attributes
    ----------
    voxels_hu : (I, J, K) float32, Hounsfield units.
    T_model_from_voxel : (4, 4) affine, voxel index -> model mm.
    mask : optional (I, J, K) bool, True inside the bone.
    source : file it came from (for messages).
    """

    voxels_hu: np.ndarray
    T_model_from_voxel: np.ndarray
    mask: np.ndarray | None = None
    source: str = field(default="", compare=False)

    def __post_init__(self):
        self.voxels_hu = np.asarray(self.voxels_hu, dtype=np.float32)
        self.T_model_from_voxel = np.asarray(self.T_model_from_voxel, dtype=float).reshape(4, 4)
        if self.voxels_hu.ndim != 3:
            raise ValueError(f"{self.source or 'volume'}: expected a 3-D volume, got shape {self.voxels_hu.shape}")
        if self.mask is not None:
            self.mask = np.asarray(self.mask, dtype=bool)
            if self.mask.shape != self.voxels_hu.shape:
                raise ValueError(f"{self.source or 'volume'}: mask shape {self.mask.shape} != volume shape {self.voxels_hu.shape}")

    @classmethod
    def from_spacing(cls, voxels_hu, spacing_mm, origin_mm=(0.0, 0.0, 0.0), **kw) -> "Volume":
        """Axis-aligned volume: model = origin + index * spacing."""
        A = np.eye(4)
        A[:3, :3] = np.diag(np.asarray(spacing_mm, dtype=float))
        A[:3, 3] = np.asarray(origin_mm, dtype=float)
        return cls(voxels_hu, A, **kw)

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(self.voxels_hu.shape)

    @property
    def spacing_mm(self) -> np.ndarray:
        """(3,) voxel size along i, j, k in mm."""
        return np.linalg.norm(self.T_model_from_voxel[:3, :3], axis=0)

    @property
    def T_voxel_from_model(self) -> np.ndarray:
        return np.linalg.inv(self.T_model_from_voxel)

    def voxel_to_model(self, ijk: np.ndarray) -> np.ndarray:
        """Voxel indices (N, 3) -> model mm (N, 3)."""
        A = self.T_model_from_voxel
        return np.asarray(ijk, dtype=float) @ A[:3, :3].T + A[:3, 3]

    def model_to_voxel(self, pts_model_mm: np.ndarray) -> np.ndarray:
        """Model mm (N, 3) -> fractional voxel indices (N, 3)."""
        A = self.T_voxel_from_model
        return np.asarray(pts_model_mm, dtype=float) @ A[:3, :3].T + A[:3, 3]

    def bounds_model_mm(self) -> np.ndarray:
        """(8, 3) corners of the voxel grid (voxel-centre extent) in model mm."""
        I, J, K = (np.array(self.shape) - 1)
        c = np.array([[i, j, k] for i in (0, I) for j in (0, J) for k in (0, K)], dtype=float)
        return self.voxel_to_model(c)

    def centre_model_mm(self) -> np.ndarray:
        """(3,) centre of the grid in model mm."""
        return self.voxel_to_model(((np.array(self.shape, dtype=float) - 1) / 2.0)[None])[0]

    def mu_per_mm(self, mu_water_per_mm: float = MU_WATER_PER_MM) -> np.ndarray:
        """Linear attenuation (1/mm), outside-mask voxels zeroed when a mask exists."""
        mu = hu_to_mu_per_mm(self.voxels_hu, mu_water_per_mm)
        if self.mask is not None:
            mu = np.where(self.mask, mu, 0.0).astype(np.float32)
        return mu
