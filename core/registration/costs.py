"""Cost and residual functions of one bone's pose increment at one instant and pyramid level.

Both are built around a :class:`core.registration.increment.PoseIncrement` at
the starting pose and score the bone's DRR against the instant's radiographs
inside the bone's projected box at that pose (fixed while the optimiser runs):

* the *cost* ``f(delta (6,)) -> float`` is minus the similarity (gradient
  correlation or NCC), mean over the views (derivative-free optimisers);
* the *residual* ``r(delta (6,)) -> (M,)`` has ``||r||^2 = 4 V (1 - mean GC)``
  over the V views (Gauss-Newton, :func:`core.registration.optimize.least_squares_fd`).
"""
from __future__ import annotations

from typing import Callable, Mapping, NamedTuple

import numpy as np

from core.errors import InputError
from core.geometry.camera import Camera
from core.registration.images import ImagePyramid
from core.registration.increment import PoseIncrement
from core.registration.similarity import (FixedImage, gc_fixed_unit_vector, gc_unit_vectors, gradient_correlation,
                                          ncc)
from core.render.drr import DrrBone, projected_bbox, render_drr

__all__ = ["LevelView", "CostFactory", "gauss_newton_steps", "SIMILARITIES"]

#: Similarity functions by the tracking config's ``similarity`` name.
SIMILARITIES = {"gc": gradient_correlation, "ncc": ncc}


class LevelView(NamedTuple):
    """One view of an instant at a pyramid level: level camera, prepared radiograph, roi (u0, v0, u1, v1) level px."""

    camera: Camera
    fixed: FixedImage
    box: tuple[int, int, int, int]


def gauss_newton_steps(camera: Camera, centre_world_mm: np.ndarray, box, *, single_view: bool) -> np.ndarray:
    """Finite-difference steps (6,) (mm, mm, mm, deg, deg, deg) worth ~half a pixel of ``camera``'s level.

    In-plane translations: half a pixel at the bone's depth; rotations: half a
    pixel at the edge of the bone's ``box`` (u0, v0, u1, v1) px; out-of-plane
    translation: half a pixel of magnification at that edge with one view (else as in-plane).
    """
    z_mm = float(camera.to_cam(np.asarray(centre_world_mm, float)[None])[0, 2])
    half_extent_px = max(0.25 * ((box[2] - box[0]) + (box[3] - box[1])), 4.0)
    h_t = 0.5 * z_mm / float(np.mean(camera.focal_length_px))
    h_z = 0.5 * z_mm / half_extent_px if single_view else h_t
    h_r = float(np.degrees(0.5 / half_extent_px))
    return np.array([h_t, h_t, h_z, h_r, h_r, h_r])


class CostFactory:
    """Builds the cost and residual functions of the bones' pose increments.

    Parameters
    ----------
    images : the trial's :class:`ImagePyramid`.
    drr_bones : bone -> :class:`DrrBone`.
    similarity : 'gc' | 'ncc' (the cost's score; residuals are always GC).
    roi_margin_px : margin (full-resolution px) around the projected box.
    """

    def __init__(self, images: ImagePyramid, drr_bones: Mapping[str, DrrBone], *, similarity: str = "gc",
                 roi_margin_px: int = 12):
        self.images = images
        self.drr_bones = drr_bones
        self.score_fn = SIMILARITIES[similarity]
        self.roi_margin_px = int(roi_margin_px)

    def increment(self, bone: str, T_world_from_model_init: np.ndarray, index: int) -> PoseIncrement:
        """Increments of ``bone`` about its centre in the axes of instant ``index``'s first camera."""
        views = self.images.views_at(index)
        if not views:
            raise InputError(f"instant {index}: no camera imaged it")
        return PoseIncrement.about_centre_of(T_world_from_model_init, self.drr_bones[bone].centre_model_mm,
                                             self.images.trial.camera(views[0]), views[0])

    def views(self, bone: str, T_world_from_model_init: np.ndarray, index: int, scale: float,
              roi_pad_px: int) -> list[LevelView]:
        """The instant's views at configured level ``scale`` that the bone's projected box meets.

        The box is the bone's projection at ``T_world_from_model_init`` grown by
        the margin and ``roi_pad_px`` (full-resolution px).
        """
        db = self.drr_bones[bone]
        out = []
        for view in self.images.views_at(index):
            s = self.images.level_scale(view, scale)
            cam = self.images.camera(view, s)
            box = projected_bbox(db, T_world_from_model_init, cam,
                                 margin_px=int(round((self.roi_margin_px + roi_pad_px) * s)) + 2)
            if box is not None:
                out.append(LevelView(cam, self.images.fixed_image(view, index, s), box))
        if not out:
            raise InputError(f"instant {index}: bone {bone} projects outside every image")
        return out

    def cost(self, bone: str, T_world_from_model_init: np.ndarray, index: int, scale: float, method: str, *,
             roi_pad_px: int, max_block_px: float = 0.75) -> tuple[Callable[[np.ndarray], float], PoseIncrement]:
        """(cost, increment): ``cost(delta (6,))`` = minus the mean similarity over the views.

        ``method`` is the DRR method ('splat' | 'raymarch'); ``scale`` a configured level.
        """
        db = self.drr_bones[bone]
        inc = self.increment(bone, T_world_from_model_init, index)
        views = self.views(bone, T_world_from_model_init, index, scale, roi_pad_px)
        score_fn = self.score_fn

        def cost(delta: np.ndarray) -> float:
            T_world_from_model = inc.pose(delta)
            s = 0.0
            for cam, fixed, box in views:
                drr = render_drr([db], [T_world_from_model], cam, method=method, roi=box, max_block_px=max_block_px)
                s += score_fn(fixed, drr, roi=box)
            return -s / len(views)

        return cost, inc

    def residual(self, bone: str, T_world_from_model_init: np.ndarray, index: int, scale: float, method: str, *,
                 roi_pad_px: int, max_block_px: float = 0.75
                 ) -> tuple[Callable[[np.ndarray], np.ndarray], PoseIncrement, np.ndarray]:
        """(residual, increment, steps): ``||residual(delta (6,))||^2 = 4 V (1 - mean GC)`` over the V views.

        ``steps`` (6,) are finite-difference steps worth about half a pixel of
        this level (:func:`gauss_newton_steps` of the first view).
        """
        db = self.drr_bones[bone]
        inc = self.increment(bone, T_world_from_model_init, index)
        views = self.views(bone, T_world_from_model_init, index, scale, roi_pad_px)
        fixed_vecs = [gc_fixed_unit_vector(fixed, roi=box) for _, fixed, box in views]
        steps = gauss_newton_steps(views[0].camera, inc.centre_world_mm, views[0].box, single_view=len(views) == 1)

        def residual(delta: np.ndarray) -> np.ndarray:
            T_world_from_model = inc.pose(delta)
            parts = []
            for (cam, fixed, box), fvec in zip(views, fixed_vecs):
                drr = render_drr([db], [T_world_from_model], cam, method=method, roi=box, max_block_px=max_block_px)
                dvec, _ = gc_unit_vectors(fixed, drr, roi=box, fixed_part=False)
                parts.append(dvec - fvec)
            return np.concatenate(parts)

        return residual, inc, steps

    def similarity(self, bone: str, T_world_from_model: np.ndarray, index: int, *, scale: float = 1.0,
                   method: str = "raymarch") -> float:
        """Similarity (mean over the instant's views) of one bone at a pose; ``scale`` a configured level."""
        cost, _ = self.cost(bone, T_world_from_model, index, scale, method, roi_pad_px=0)
        return -cost(np.zeros(6))
