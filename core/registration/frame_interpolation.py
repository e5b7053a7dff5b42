"""AIMT stage 2: motion-compensated frame interpolation (Lin et al. 2020; Zhai et al. 2005).

An interleaved biplane system images each instant with one camera only. To
register on a *pseudo-synchronous* pair, the other camera's image at the same
time is synthesised from its preceding and following frames:

1. dense optical flow both ways between the two frames (OpenCV's DIS flow,
   :func:`dense_flow`; or Farnebäck), ``F01`` from frame 0 to frame 1 and ``F10``
   back: ``I0(x) ~ I1(x + F01(x))``;
2. the forward-backward consistency error of each frame's flow,
   ``e0(x) = |F01(x) + F10(x + F01(x))|`` px (:func:`fb_error`), small where the
   flow is right, large at occlusions and where two motions overlap (in a
   radiograph the bones add up: where femur and tibia overlap and move
   differently there is no single flow);
3. both frames warped to the fraction ``alpha`` of the way from frame 0 to
   frame 1 (backward warping with the linear flow approximations of Jiang et
   al. 2018: ``F_t0 = -(1 - a) a F01 + a^2 F10``, ``F_t1 = (1 - a)^2 F01 - a (1 - a) F10``),
   half-way for a regular interleaved trial;
4. an occlusion-aware blend: each warp weighted by its temporal closeness
   (``1 - alpha``, ``alpha``) times its visibility ``exp(-(e / sigma)^2)``
   (the consistency error carried along the same warp), so a pixel the flow
   got wrong in one frame comes from the other;
5. a reliability map in [0, 1]: the larger visibility times the photometric
   agreement of the two warps (:class:`Synthesised` ``reliability``); AIMT's
   stage 3 scores the synthesised view only where it is at least
   ``aimt.reliability_min``.

At the ends of a sequence (a time before the camera's first frame or after its
last) there is no frame on one side: :func:`extrapolate_frame` warps the
nearest frame along its flow to the next-nearest one, continued linearly in
time (mode 'extrapolated', usually less reliable).

Images are (H, W) float (any range; :func:`dense_flow` rescales them to 8 bit
for the flow only), pixel (u right, v down). Flow arrays are (H, W, 2) float32,
channel 0 = du, channel 1 = dv, px.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from core.errors import InputError

__all__ = ["FLOW_METHODS", "Synthesised", "dense_flow", "fb_error", "warp", "interpolate_frame",
           "extrapolate_frame", "synthesise_at", "bracketing_frames"]

#: Optical-flow methods (OpenCV).
FLOW_METHODS = ("dis", "farneback")

_DIS_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
                "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


@dataclass
class Synthesised:
    """A camera's image synthesised at a time it did not image.

    Attributes
    ----------
    image : (H, W) float32, same range as the source frames.
    reliability : (H, W) float32 in [0, 1]; 1 = both warps consistent and in agreement.
    mode : 'interpolated' (frames on both sides) | 'extrapolated' (one side).
    alpha : interpolated: fraction of the way from the earlier frame (0) to the later (1);
        extrapolated: the time beyond the nearest frame in units of the gap between the two frames used.
    frames : (earlier, later) frame indices used (interpolated), or (nearest, other) (extrapolated).
    """

    image: np.ndarray
    reliability: np.ndarray
    mode: str
    alpha: float
    frames: tuple[int, int]

    def reliable_mask(self, threshold: float) -> np.ndarray:
        """(H, W) bool: ``reliability >= threshold``."""
        return self.reliability >= float(threshold)


def _to_u8(img: np.ndarray, lo: float, hi: float) -> np.ndarray:
    a = (np.asarray(img, np.float32) - lo) * (255.0 / max(hi - lo, 1e-12))
    return np.clip(a + 0.5, 0, 255).astype(np.uint8)


def _check_pair(a: np.ndarray, b: np.ndarray) -> None:
    if a.ndim != 2 or a.shape != b.shape:
        raise ValueError(f"frame interpolation: expected two (H, W) images of one shape, got {a.shape} and {b.shape}")


def dense_flow(a: np.ndarray, b: np.ndarray, *, method: str = "dis", preset: str = "medium",
               value_range: tuple[float, float] | None = None) -> np.ndarray:
    """Dense optical flow (H, W, 2) float32 from image ``a`` to image ``b``: ``a(x) ~ b(x + F(x))``.

    Parameters
    ----------
    a, b : (H, W) images of one shape.
    method : 'dis' (cv2.DISOpticalFlow, ``preset`` 'ultrafast' | 'fast' | 'medium') or
        'farneback' (cv2.calcOpticalFlowFarneback, 4 levels, window 15).
    value_range : (lo, hi) mapped to 0..255 for the flow (default: the pair's joint 0.5-99.5 % range).
    """
    a = np.asarray(a, np.float32)
    b = np.asarray(b, np.float32)
    _check_pair(a, b)
    if method not in FLOW_METHODS:
        raise ValueError(f"flow method must be one of {FLOW_METHODS}, got {method!r}")
    if value_range is None:
        lo, hi = np.percentile(np.concatenate([a[::4, ::4].ravel(), b[::4, ::4].ravel()]), [0.5, 99.5])
    else:
        lo, hi = value_range
    a8, b8 = _to_u8(a, float(lo), float(hi)), _to_u8(b, float(lo), float(hi))
    if method == "dis":
        if preset not in _DIS_PRESETS:
            raise ValueError(f"DIS preset must be one of {tuple(_DIS_PRESETS)}, got {preset!r}")
        dis = cv2.DISOpticalFlow_create(_DIS_PRESETS[preset])
        flow = dis.calc(a8, b8, None)
    else:
        flow = cv2.calcOpticalFlowFarneback(a8, b8, None, 0.5, 4, 15, 5, 5, 1.1, 0)
    return np.ascontiguousarray(flow, np.float32)


def _grid(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    H, W = shape
    uu, vv = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    return uu, vv


def warp(img: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """``img`` sampled at ``x + flow(x)`` (bilinear, border replicated): (H, W) float32."""
    uu, vv = _grid(flow.shape[:2])
    return cv2.remap(np.asarray(img, np.float32), uu + flow[..., 0], vv + flow[..., 1], cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REPLICATE)


def fb_error(f_ab: np.ndarray, f_ba: np.ndarray) -> np.ndarray:
    """Forward-backward inconsistency (H, W) float32 px in frame a: ``|F_ab(x) + F_ba(x + F_ab(x))|``."""
    back = np.dstack([warp(f_ba[..., 0], f_ab), warp(f_ba[..., 1], f_ab)])
    d = f_ab + back
    return np.sqrt(d[..., 0] ** 2 + d[..., 1] ** 2).astype(np.float32)


def _contrast(img: np.ndarray) -> float:
    lo, hi = np.percentile(np.asarray(img, np.float32)[::4, ::4], [1, 99])
    return float(max(hi - lo, 1e-12))


def interpolate_frame(img0: np.ndarray, img1: np.ndarray, alpha: float = 0.5, *, method: str = "dis",
                      preset: str = "medium", sigma_px: float = 1.0, photometric_frac: float = 0.1,
                      frames: tuple[int, int] = (0, 1)) -> Synthesised:
    """The image at fraction ``alpha`` of the way from ``img0`` to ``img1`` (module docstring).

    Parameters
    ----------
    img0, img1 : (H, W) the earlier and the later frame of one camera.
    alpha : in [0, 1]: (t - t0) / (t1 - t0).
    method, preset : :func:`dense_flow`.
    sigma_px : forward-backward error (px) at which a warp's visibility falls to 1/e.
    photometric_frac : difference of the two warps, as a fraction of the pair's 1-99 % intensity range,
        at which the photometric agreement falls to 1/e.
    frames : frame indices recorded in the result.
    """
    a = float(alpha)
    if not 0.0 <= a <= 1.0:
        raise ValueError(f"interpolate_frame: alpha must be in [0, 1], got {alpha}")
    img0 = np.asarray(img0, np.float32)
    img1 = np.asarray(img1, np.float32)
    _check_pair(img0, img1)
    f01 = dense_flow(img0, img1, method=method, preset=preset)
    f10 = dense_flow(img1, img0, method=method, preset=preset)
    e0, e1 = fb_error(f01, f10), fb_error(f10, f01)
    ft0 = -(1.0 - a) * a * f01 + a * a * f10
    ft1 = (1.0 - a) ** 2 * f01 - a * (1.0 - a) * f10
    w0_img, w1_img = warp(img0, ft0), warp(img1, ft1)
    vis0 = np.exp(-(warp(e0, ft0) / sigma_px) ** 2)
    vis1 = np.exp(-(warp(e1, ft1) / sigma_px) ** 2)
    c0, c1 = (1.0 - a) * vis0, a * vis1
    den = c0 + c1
    plain = (1.0 - a) * w0_img + a * w1_img
    blend = np.where(den > 1e-6, (c0 * w0_img + c1 * w1_img) / np.maximum(den, 1e-6), plain)
    tau = photometric_frac * _contrast(np.concatenate([img0, img1]))
    agree = np.exp(-((w0_img - w1_img) / tau) ** 2)
    rel = np.maximum(vis0, vis1) * agree
    return Synthesised(blend.astype(np.float32), rel.astype(np.float32), "interpolated", a,
                       (int(frames[0]), int(frames[1])))


def extrapolate_frame(nearest: np.ndarray, other: np.ndarray, beta: float, *, method: str = "dis",
                      preset: str = "medium", sigma_px: float = 1.0,
                      frames: tuple[int, int] = (0, 1)) -> Synthesised:
    """The image ``beta`` gap-lengths beyond ``nearest``, away from ``other`` (constant flow in time).

    ``beta = (t - t_nearest) / (t_nearest - t_other) >= 0``. The point at ``x`` at that time was at
    ``x + beta F(x)`` in ``nearest``, with ``F`` the flow from ``nearest`` to ``other`` (its motion
    reversed); reliability is the warp's visibility (no second warp to agree with).
    """
    b = float(beta)
    if b < 0:
        raise ValueError(f"extrapolate_frame: beta must be >= 0, got {beta}")
    nearest = np.asarray(nearest, np.float32)
    other = np.asarray(other, np.float32)
    _check_pair(nearest, other)
    f_no = dense_flow(nearest, other, method=method, preset=preset)
    f_on = dense_flow(other, nearest, method=method, preset=preset)
    e = fb_error(f_no, f_on)
    ft = b * f_no
    img = warp(nearest, ft)
    rel = np.exp(-(warp(e, ft) / sigma_px) ** 2) * float(np.exp(-max(b - 0.5, 0.0)))
    return Synthesised(img, rel.astype(np.float32), "extrapolated", b, (int(frames[0]), int(frames[1])))


def bracketing_frames(frame_times_s: np.ndarray, t_s: float, *, tol_s: float = 1e-6):
    """How to synthesise a camera's image at ``t_s`` from its frames at ``frame_times_s`` (increasing).

    Returns
    -------
    ('frame', k, None, 0.0): frame k is at ``t_s``;
    ('interpolated', k0, k1, alpha): frames k0 < k1 bracket ``t_s``;
    ('extrapolated', k_nearest, k_other, beta): ``t_s`` is outside the frames (two or more);
    ('none', -1, -1, nan): fewer than two frames and none at ``t_s``.
    """
    t = np.asarray(frame_times_s, float).reshape(-1)
    if len(t) > 1 and not np.all(np.diff(t) > 0):
        raise InputError("frame times must increase")
    hit = np.flatnonzero(np.abs(t - t_s) <= tol_s)
    if len(hit):
        return "frame", int(hit[0]), None, 0.0
    if len(t) < 2:
        return "none", -1, -1, float("nan")
    k1 = int(np.searchsorted(t, t_s))
    if 0 < k1 < len(t):
        k0 = k1 - 1
        return "interpolated", k0, k1, float((t_s - t[k0]) / (t[k1] - t[k0]))
    if k1 == 0:
        return "extrapolated", 0, 1, float((t[0] - t_s) / (t[1] - t[0]))
    n = len(t) - 1
    return "extrapolated", n, n - 1, float((t_s - t[n]) / (t[n] - t[n - 1]))


def synthesise_at(frames, frame_times_s: np.ndarray, t_s: float, *, method: str = "dis", preset: str = "medium",
                  sigma_px: float = 1.0, extrapolate: bool = True) -> Synthesised | None:
    """A camera's image at ``t_s`` from its frames (a sequence of (H, W)) at ``frame_times_s``.

    Interpolated between the bracketing frames, else (ends) extrapolated from the two nearest
    when ``extrapolate``; None when that is off or impossible (fewer than two frames). A frame at
    ``t_s`` itself is returned as it is (reliability 1, mode 'frame').
    """
    kind, k0, k1, x = bracketing_frames(frame_times_s, t_s)
    if kind == "frame":
        img = np.asarray(frames[k0], np.float32)
        return Synthesised(img, np.ones(img.shape, np.float32), "frame", 0.0, (k0, k0))
    if kind == "interpolated":
        return interpolate_frame(frames[k0], frames[k1], x, method=method, preset=preset, sigma_px=sigma_px,
                                 frames=(k0, k1))
    if kind == "extrapolated" and extrapolate:
        return extrapolate_frame(frames[k0], frames[k1], x, method=method, preset=preset, sigma_px=sigma_px,
                                 frames=(k0, k1))
    return None
