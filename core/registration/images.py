"""The radiographs of a trial prepared for scoring, per camera, instant and pyramid level.

A configured level's ``scale`` holds for a 512-px image
(:data:`core.registration.settings.REFERENCE_SIZE_PX`); :meth:`ImagePyramid.level_scale`
turns it into the effective factor for a camera's image size, and every other
method takes that effective factor. A level camera is the full-resolution
camera resampled by it (:meth:`core.geometry.camera.Camera.scaled`).

Each camera's radiograph polarity is decided once, for its whole sequence and
every level (:meth:`ImagePyramid.polarity`): the configured one, or with
'auto' the majority of up to 15 frames' decisions at 256 px
(:func:`core.registration.similarity.decide_sequence_polarity`).
"""
from __future__ import annotations

import numpy as np

from core.errors import InputError
from core.geometry.camera import Camera
from core.registration.settings import REFERENCE_SIZE_PX
from core.registration.similarity import (POLARITIES, FixedImage, PolarityDecision, decide_sequence_polarity,
                                          prepare_fixed)

__all__ = ["ImagePyramid"]


class ImagePyramid:
    """Prepared radiographs (:class:`FixedImage`) of a trial, cached, and its level cameras.

    Parameters
    ----------
    trial : a :class:`core.io.trial.Trial`.
    polarity : radiograph polarity, 'auto' | 'dark_bone' | 'bright_bone' (every camera).
    max_cached : the cache is emptied when it holds more prepared images than this.
    """

    def __init__(self, trial, *, polarity: str = "auto", max_cached: int = 48):
        if polarity not in POLARITIES:
            raise InputError(f"polarity: unknown value {polarity!r} (choose {', '.join(POLARITIES)})")
        self.trial = trial
        self.polarity_setting = polarity
        self.timeline = trial.timeline()
        self._max_cached = int(max_cached)
        self._cache: dict[tuple[str, int, float], FixedImage] = {}
        self._polarity: dict[str, PolarityDecision] = {}

    def polarity(self, view: str) -> PolarityDecision:
        """Camera ``view``'s polarity, decided once for its sequence and every pyramid level (cached)."""
        got = self._polarity.get(view)
        if got is None:
            if self.polarity_setting == "auto":
                got = decide_sequence_polarity(self.trial.frames(view))
            else:
                got = PolarityDecision(self.polarity_setting, "configured")
            self._polarity[view] = got
        return got

    def polarities(self) -> dict[str, PolarityDecision]:
        """Camera name -> :class:`PolarityDecision`, every camera of the trial."""
        return {c: self.polarity(c) for c in self.timeline.camera_names}

    def views_at(self, index: int) -> list[str]:
        """Cameras that imaged timeline instant ``index``."""
        return self.timeline.cameras_at(index)

    def fixed_image(self, view: str, index: int, scale: float) -> FixedImage:
        """Prepared radiograph of camera ``view`` at instant ``index`` and effective pyramid ``scale``."""
        key = (view, index, scale)
        fixed = self._cache.get(key)
        if fixed is None:
            frame = int(self.timeline.camera_frames[view][index])
            if frame < 0:
                raise InputError(f"camera {view} did not image instant {index}")
            img = self.trial.frames(view)[frame]
            fixed = prepare_fixed(img, polarity=self.polarity(view).polarity, level_factor=scale)
            if len(self._cache) > self._max_cached:
                self._cache.clear()
            self._cache[key] = fixed
        return fixed

    def level_scale(self, view: str, scale: float) -> float:
        """Effective pyramid factor of a configured level ``scale`` for this camera's image size."""
        cam = self.trial.camera(view)
        return float(min(1.0, scale * REFERENCE_SIZE_PX / max(cam.width_px, cam.height_px)))

    def camera(self, view: str, scale: float) -> Camera:
        """Camera ``view`` resampled by the effective pyramid factor ``scale`` (1.0: itself)."""
        cam = self.trial.camera(view)
        return cam if scale == 1.0 else cam.scaled(scale)

    def pixel_mm(self, view: str, point_world_mm: np.ndarray, scale: float) -> float:
        """Size (mm) of one pixel of ``view`` at configured level ``scale``, at the depth of a world point (3,)."""
        cam = self.trial.camera(view)
        z_mm = float(cam.to_cam(np.asarray(point_world_mm, float)[None])[0, 2])
        return z_mm / (float(np.mean(cam.focal_length_px)) * self.level_scale(view, scale))
