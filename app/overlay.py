"""Qt-free overlay compositing: radiograph + per-bone DRR (or a labelled mesh
fallback) -> an (H, W, 3) uint8 RGB image at the view's resolution.

The DRR is rendered by ``core.render.drr.render_drr`` for each bone separately (so
each bone gets its colour), restricted to the bone's projected box. While the
user nudges, the fast ``'splat'`` renderer is used; the view re-renders with
``'raymarch'`` once the pose has been still for a moment.
"""
from __future__ import annotations

from collections import OrderedDict

import cv2
import numpy as np

from app.loading import Resources
from app.state import SessionState
from core.registration.similarity import prepare_fixed
from core.render.drr import render_drr

__all__ = ["OverlayRenderer", "composite", "grey_rgb", "auto_window"]


def grey_rgb(base01: np.ndarray, *, contrast: float = 1.0, brightness: float = 0.0, display=None) -> np.ndarray:
    """(H, W) float [0, 1] -> (H, W, 3) uint8 grey with the display mapping.

    ``display`` (:class:`app.state.CameraDisplay`, optional): CLAHE (OpenCV, on the 8-bit image), then the
    window/level ``(x - (level - window / 2)) / window`` and the gamma ``y ** gamma``; then
    ``(y - 0.5) * contrast + 0.5 + brightness``. Display only: the scored image never sees it.
    """
    g = base01.astype(np.float32, copy=False)
    if display is not None:
        if display.clahe:
            u8 = np.clip(g * 255.0 + 0.5, 0, 255).astype(np.uint8)
            clahe = cv2.createCLAHE(clipLimit=float(max(display.clahe_clip, 0.1)), tileGridSize=(8, 8))
            g = clahe.apply(u8).astype(np.float32) * np.float32(1.0 / 255.0)
        win = max(float(display.window), 1e-3)
        lo = float(display.level) - 0.5 * win
        if win != 1.0 or lo != 0.0:
            g = (g - np.float32(lo)) * np.float32(1.0 / win)
        if float(display.gamma) != 1.0:
            # a lookup table: 8-bit display anyway, and ~10x faster than a float power on 1760^2
            lut = (np.linspace(0.0, 1.0, 256, dtype=np.float32) ** np.float32(display.gamma))
            idx = np.clip(g * 255.0 + 0.5, 0, 255).astype(np.uint8)
            g = lut[idx]
    if contrast != 1.0 or brightness != 0.0:
        g = (g - 0.5) * np.float32(contrast) + np.float32(0.5 + brightness)
    g8 = np.clip(g * 255.0, 0, 255).astype(np.uint8)
    return np.ascontiguousarray(cv2.cvtColor(g8, cv2.COLOR_GRAY2RGB))


def auto_window(base01: np.ndarray, *, lo_pct: float = 1.0, hi_pct: float = 99.0) -> tuple[float, float]:
    """(window, level) spanning the ``lo_pct``-``hi_pct`` percentiles of the pixels of the image's central
    half (where the knee is) that are neither saturated (>= 0.995) nor black (<= 0.005): the bones, not
    the bright background or the dark field-of-view circle of an image intensifier."""
    x = np.asarray(base01, np.float32)
    H, W = x.shape
    x = x[H // 4: H - H // 4: 2, W // 4: W - W // 4: 2]
    v = x[(x > 0.005) & (x < 0.995)]
    if v.size < 16:
        return 1.0, 0.5
    lo, hi = np.percentile(v, [lo_pct, hi_pct])
    win = float(max(hi - lo, 0.02))
    return win, float(0.5 * (lo + hi))


def composite(base01: np.ndarray, layers: list[tuple[np.ndarray, tuple[int, int, int]]], *,
              mode: str = "blend", opacity: float = 0.5, contrast: float = 1.0,
              brightness: float = 0.0, base_rgb: np.ndarray | None = None, edge_px: int = 1) -> np.ndarray:
    """Blend weight layers over a grey image.

    Parameters
    ----------
    base01 : (H, W) float32 radiograph in [0, 1].
    layers : list of ((H, W) float32 weight in [0, 1], RGB colour 0-255).
    mode : 'blend' | 'edges' | 'off'.
    opacity : 0..1 overlay strength.
    contrast, brightness : display mapping ``(x - 0.5) * contrast + 0.5 + brightness``.
    base_rgb : optional precomputed :func:`grey_rgb` of ``base01`` (copied, not modified).
    edge_px : width of the 'edges' lines in image pixels (the view passes its screen width / zoom).

    Returns
    -------
    (H, W, 3) uint8 RGB, C-contiguous.
    """
    rgb = grey_rgb(base01, contrast=contrast, brightness=brightness) if base_rgb is None else base_rgb.copy()
    if mode == "off" or not layers:
        return rgb
    a = float(np.clip(opacity, 0.0, 1.0))
    for w, colour in layers:
        box = _support(w)
        if box is None:
            continue
        y0, y1, x0, x1 = box
        ww = w[y0:y1, x0:x1]
        sub = rgb[y0:y1, x0:x1]
        col = np.array(colour, np.float32)
        if mode == "edges":
            m = _edges(ww, edge_px)
            if m.any():
                ae = max(a, 0.6)
                sub[m] = (sub[m] * (1.0 - ae) + col * ae).astype(np.uint8)
        else:
            wa = (ww * np.float32(a))[:, :, None]
            sub[...] = (sub * (1.0 - wa) + col[None, None, :] * wa).astype(np.uint8)
    return rgb


def _support(w: np.ndarray):
    """(y0, y1, x0, x1) of the pixels with weight > 0.01 (plus a 2 px margin), or None."""
    rows = np.flatnonzero((w > 0.01).any(axis=1))
    if len(rows) == 0:
        return None
    cols = np.flatnonzero((w[rows[0]:rows[-1] + 1] > 0.01).any(axis=0))
    H, W = w.shape
    return (max(rows[0] - 2, 0), min(rows[-1] + 3, H), max(cols[0] - 2, 0), min(cols[-1] + 3, W))


def _edges(w: np.ndarray, width_px: int = 1) -> np.ndarray:
    """Bool edge map of a bone weight image: its silhouette outline plus the
    strong internal (cortical) edges; trabecular texture is smoothed away;
    lines ``width_px`` image pixels wide."""
    mask = (w > 0.06).astype(np.uint8)
    k = np.ones((3, 3), np.uint8)
    outline = (mask - cv2.erode(mask, k)) > 0
    w8 = np.clip(w * 255.0, 0, 255).astype(np.uint8)
    w8 = cv2.GaussianBlur(w8, (0, 0), 1.6 * max(1.0, width_px / 2.0))
    inner = cv2.Canny(w8, 50, 120) > 0
    m = outline | inner
    if width_px > 1:
        m = cv2.dilate(m.astype(np.uint8), np.ones((int(width_px), int(width_px)), np.uint8)) > 0
    return m


class OverlayRenderer:
    """Renders the overlay image of one camera at one instant.

    Attributes
    ----------
    fallback_label : '' when DRRs are rendered by core.render.drr; otherwise the text
        the view shows to say what is drawn instead.
    """

    def __init__(self, state: SessionState, resources: Resources):
        self.state = state
        self.res = resources
        self._frames_cache: OrderedDict = OrderedDict()
        self._norm: dict[tuple[str, str], float] = {}
        self.has_drr = bool(resources.drr_bones)
        #: resolution factor of the fast ('splat') preview DRR, upsampled to the view
        self.preview_scale = 0.5
        self._weights: dict = {}
        self._rgb_cache: dict = {}       # camera -> (key, grey RGB of its shown frame)
        self._small_cache: OrderedDict = OrderedDict()
        if self.has_drr:
            self.fallback_label = ""
        elif resources.meshes:
            self.fallback_label = "FALLBACK: projected mesh vertices (no CT volume to render a DRR)"
        elif not state.bone_names:
            self.fallback_label = "no overlay: the trial has no bones"
        else:
            self.fallback_label = "no overlay: the bones have neither a CT volume nor a mesh"

    # ---------------------------------------------------------------- images
    def frame_index(self, cam: str, i: int) -> int:
        return int(self.state.camera_frames[cam][i])

    def base_image(self, cam: str, i: int) -> np.ndarray | None:
        """(H, W) float32 [0, 1] radiograph of ``cam`` at instant ``i`` (None if not imaged),
        filtered as the similarity sees it when ``view.image_filter == 'similarity'``."""
        f = self.frame_index(cam, i)
        if f < 0 or self.state.trial is None:
            return None
        filt = self.state.view.image_filter
        key = (cam, f, filt)
        img = self._frames_cache.get(key)
        if img is None:
            img = np.asarray(self.state.trial.frames(cam)[f], np.float32)
            if filt == "similarity":
                fx = prepare_fixed(img)
                im = np.asarray(fx.image, np.float32)
                lo, hi = np.percentile(im, [0.5, 99.5])
                img = np.clip((im - lo) / max(hi - lo, 1e-6), 0, 1).astype(np.float32)
            self._frames_cache[key] = img
            while len(self._frames_cache) > 16:
                self._frames_cache.popitem(last=False)
        else:
            self._frames_cache.move_to_end(key)
        return img

    def scored_job(self, cam: str, i: int, max_px: int = 384):
        """A generator factory for a worker: yields the image the similarity scores (``prepare_fixed``) of
        ``cam`` at instant ``i``, normalised to [0, 1] and shrunk to ``max_px`` (the view's inset), or None."""
        f = self.frame_index(cam, i)
        trial = self.state.trial

        def job():
            if f < 0 or trial is None:
                yield None
                return
            im = np.asarray(prepare_fixed(np.asarray(trial.frames(cam)[f], np.float32)).image, np.float32)
            lo, hi = np.percentile(im, [0.5, 99.5])
            im = np.clip((im - lo) / max(hi - lo, 1e-6), 0, 1).astype(np.float32)
            k = max(im.shape) / float(max_px)
            if k > 1:
                im = cv2.resize(im, (int(round(im.shape[1] / k)), int(round(im.shape[0] / k))),
                                interpolation=cv2.INTER_AREA)
            yield (f, np.ascontiguousarray(np.clip(im * 255.0, 0, 255).astype(np.uint8)))
        return job

    def camera_for(self, cam: str, shape_hw: tuple[int, int]):
        """The calibrated camera, resized to the image actually shown."""
        c = self.state.cameras[cam]
        H, W = shape_hw
        if (c.height_px, c.width_px) != (H, W):
            c = c.with_size(W, H)
        return c

    def bone_weight(self, cam: str, bone: str, T: np.ndarray, shape_hw, *, method: str = "splat") -> np.ndarray:
        """(H, W) float32 in [0, 1]: the bone's DRR normalised for display (or the fallback).

        The last image per (camera, bone, method) is kept: a nudge of one bone
        re-renders that bone only."""
        T = np.asarray(T, float)
        key = (cam, bone, method, tuple(shape_hw), self.preview_scale)
        hit = self._weights.get(key)
        if hit is not None and np.array_equal(hit[0], T):
            return hit[1]
        w = self._bone_weight(cam, bone, T, shape_hw, method=method)
        self._weights[key] = (T.copy(), w)
        return w

    def weights_job(self, cam: str, poses: dict, shape_hw, method: str = "raymarch"):
        """A generator factory for a worker: yields {bone: (T, weight)} of ``cam`` at ``poses`` once.
        It reads the render resources only (no cache of this renderer is written): :meth:`store_weights`
        puts the result in, in the GUI thread."""
        poses = {b: np.asarray(T, float).copy() for b, T in poses.items()}
        shape = tuple(shape_hw)

        def job():
            yield {b: (poses[b], self._bone_weight(cam, b, poses[b], shape, method=method))
                   for b in self.state.bone_names if b in poses}
        return job

    def store_weights(self, cam: str, method: str, shape_hw, weights: dict) -> None:
        """Cache weights rendered elsewhere (:meth:`weights_job`)."""
        for b, (T, w) in weights.items():
            self._weights[(cam, b, method, tuple(shape_hw), self.preview_scale)] = (np.asarray(T, float).copy(), w)

    def _bone_weight(self, cam: str, bone: str, T: np.ndarray, shape_hw, *, method: str = "splat") -> np.ndarray:
        camera = self.camera_for(cam, shape_hw)
        if self.has_drr and bone in self.res.drr_bones:
            H, W = shape_hw
            if method == "splat" and self.preview_scale < 1.0 and max(H, W) * self.preview_scale >= 128:
                # interactive preview: splat at reduced resolution (no holes, ~4x
                # fewer pixels), bilinear-upsampled to the view's resolution; the
                # view re-renders with 'raymarch' at full resolution once still
                small = camera.scaled(self.preview_scale)
                d = render_drr([self.res.drr_bones[bone]], [T], small, method="splat")
                d = cv2.resize(d, (W, H), interpolation=cv2.INTER_LINEAR)
            else:
                d = render_drr([self.res.drr_bones[bone]], [T], camera, method=method)
            key = (cam, bone)
            n = self._norm.get(key)
            if n is None:
                nz = d[d > 0]
                n = float(np.percentile(nz, 99.0)) if nz.size else 1.0
                self._norm[key] = n = max(n, 1e-6)
            return np.clip(d * np.float32(1.0 / n), 0.0, 1.0)
        if bone in self.res.meshes:
            return self._mesh_weight(camera, bone, T)
        return np.zeros(shape_hw, np.float32)

    def _mesh_weight(self, camera, bone: str, T: np.ndarray) -> np.ndarray:
        m = self.res.meshes[bone]
        v = np.asarray(m.vertices, float)
        if len(v) > 30000:
            v = v[:: len(v) // 30000 + 1]
        pts = v @ T[:3, :3].T + T[:3, 3]
        uv = np.round(camera.project(pts)).astype(int)
        H, W = camera.height_px, camera.width_px
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        w = np.zeros((H, W), np.float32)
        w[uv[ok, 1], uv[ok, 0]] = 0.8
        return w

    def display_base(self, cam: str, i: int, scale: float) -> np.ndarray | None:
        """:meth:`base_image` resampled by ``scale`` <= 1 (OpenCV area averaging; cached): a view zoomed out
        on a large radiograph draws it at the screen's resolution, not the file's."""
        base = self.base_image(cam, i)
        if base is None or scale >= 1.0:
            return base
        H, W = base.shape
        size = (max(1, int(round(W * scale))), max(1, int(round(H * scale))))
        key = (cam, self.frame_index(cam, i), self.state.view.image_filter, size)
        hit = self._small_cache.get(key)
        if hit is None:
            hit = cv2.resize(base, size, interpolation=cv2.INTER_AREA)
            self._small_cache[key] = hit
            while len(self._small_cache) > 16:
                self._small_cache.popitem(last=False)
        return hit

    def render(self, cam: str, i: int | None = None, *, method: str = "splat",
               poses: dict | None = None, edge_px: int = 1, scale: float = 1.0) -> np.ndarray | None:
        """(H, W, 3) uint8 overlay of ``cam`` at instant ``i`` (None if not imaged); ``scale`` < 1: at that
        fraction of the radiograph's resolution (the DRRs rendered there too)."""
        st = self.state
        i = st.current_index if i is None else i
        base = self.display_base(cam, i, scale)
        if base is None:
            return None
        v = st.view
        layers = []
        if v.overlay_mode != "off":
            poses = poses or st.display_poses(i)
            for b in st.bone_names:
                layers.append((self.bone_weight(cam, b, poses[b], base.shape, method=method),
                               st.colours_rgb[b]))
        disp = st.camera_display(cam) if hasattr(st, "camera_display") else None
        key = (cam, self.frame_index(cam, i), v.image_filter, v.contrast, v.brightness, base.shape,
               None if disp is None else tuple(vars(disp).values()))
        rgb = self._rgb_cache.get(cam)
        if rgb is None or rgb[0] != key:
            rgb = (key, grey_rgb(base, contrast=v.contrast, brightness=v.brightness, display=disp))
            self._rgb_cache[cam] = rgb
        return composite(base, layers, mode=v.overlay_mode, opacity=v.overlay_opacity,
                         contrast=v.contrast, brightness=v.brightness, base_rgb=rgb[1], edge_px=edge_px)
