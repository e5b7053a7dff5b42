"""Per-camera radiograph view with the DRR overlay (QGraphicsView).

Scene coordinates are image pixels (u right, v down, pixel centres at
integer + 0.5 in scene units since the pixmap's top-left is at 0, 0).
Wheel: zoom about the cursor; middle/right drag: pan; double-click: fit.
Left drag: move the active bone in the image plane (one undo step);
Ctrl + left drag: rotate it in the image plane about its projected centre.

Redraws are coalesced: a state change schedules one render on the next event
loop turn with the fast DRR ('splat') and paints it at once; after
``refine_delay_ms`` of stillness the accurate DRR ('raymarch') is rendered in a
worker thread (app.workers) and shown when it is done, if nothing moved
meanwhile, so the GUI thread never waits for it. A pose change at another
instant than the one shown (a run tracking elsewhere) redraws nothing.

Click-to-place: while :attr:`RadiographView.on_place` is set, a left click calls
``on_place(camera, u_px, v_px)`` instead of starting a drag.

Interleaved biplane (AIMT): with ``view.interpolated_views`` on (the Registration
panel's method ``aimt``), an instant this camera did not image shows the camera's
image interpolated at that instant from its neighbouring frames
(:func:`core.registration.aimt.synthesise_view`, the image AIMT registers on),
computed in a worker and cached, labelled "INTERPOLATED" (or "EXTRAPOLATED" at the
ends of the camera's sequence) in the header and a badge, with the overlay drawn on it.
"""
from __future__ import annotations

import math
import time
from collections import OrderedDict

import numpy as np
from qtpy.QtCore import QPointF, QRectF, Qt, QTimer, Signal
from qtpy.QtGui import QColor, QFont, QImage, QPainter, QPixmap
from qtpy.QtWidgets import QGraphicsPixmapItem, QGraphicsScene, QGraphicsView

from app.overlay import OverlayRenderer, composite, grey_rgb
from app.state import InstantStatus, SessionState
from app.workers import GeneratorWorker
from core.geometry.transforms import perturb_about

__all__ = ["RadiographView", "ShownInterpolation"]


class ShownInterpolation:
    """What a view keeps of a synthesised image (:class:`core.registration.frame_interpolation.Synthesised`):
    the (H, W) float32 image, its mode ('interpolated' | 'extrapolated'), the frames used and the mean
    reliability (the reliability map itself is not kept: memory, at 1760² ~12 MB per instant)."""

    __slots__ = ("image", "mode", "frames", "reliability_mean")

    def __init__(self, synth):
        self.image = np.asarray(synth.image, np.float32)
        self.mode = str(synth.mode)
        self.frames = tuple(int(k) for k in synth.frames)
        self.reliability_mean = float(np.mean(synth.reliability))


class RadiographView(QGraphicsView):
    """One camera's radiograph + overlay."""

    rendered = Signal(str, float)   # (method, milliseconds)
    activated = Signal(str)         # camera name, when the user interacts with this view

    def __init__(self, state: SessionState, renderer: OverlayRenderer, camera_name: str, parent=None):
        super().__init__(parent)
        self.state = state
        self.renderer = renderer
        self.camera_name = camera_name
        self.refine_delay_ms = 250
        self.render_count = 0
        self.last_method = ""
        self.last_image: np.ndarray | None = None
        self.setScene(QGraphicsScene(self))
        self.setBackgroundBrush(QColor(20, 20, 20))
        self.setTransformationAnchor(QGraphicsView.AnchorUnderMouse)
        self.setResizeAnchor(QGraphicsView.AnchorViewCenter)
        self.setDragMode(QGraphicsView.NoDrag)
        self.setHorizontalScrollBarPolicy(Qt.ScrollBarAlwaysOff)
        self.setVerticalScrollBarPolicy(Qt.ScrollBarAlwaysOff)
        self.setFocusPolicy(Qt.StrongFocus)
        self._pix = QGraphicsPixmapItem()
        self._pix.setTransformationMode(Qt.SmoothTransformation)
        self.scene().addItem(self._pix)
        self._label_lines: list[str] = []
        self._label_warn = False
        self._qimage = None
        self._fitted = False
        self._pending = False
        self._drag = None
        self._pan = None
        self._refine = QTimer(self)
        self._refine.setSingleShot(True)
        self._refine.timeout.connect(self.refine_async)
        self._refine_worker: GeneratorWorker | None = None
        self._refine_again = False
        self.refine_count = 0
        self.last_render_t = 0.0
        self.last_paint_t = 0.0
        self.paint_count = 0
        self.on_place = None            # click-to-place: callable(camera, u_px, v_px) while placing
        self._inset: tuple | None = None   # (frame, QImage) of the scored image shown in the corner
        self._inset_worker: GeneratorWorker | None = None
        #: AIMT configuration of the interpolated images (None: the defaults; the window sets the run's)
        self.aimt_config = None
        self._interp: OrderedDict = OrderedDict()      # (instant, config) -> ShownInterpolation | None (none made)
        self._interp_worker: GeneratorWorker | None = None
        self._interp_trial = None                      # the worker's own Trial (frame caches are per thread)
        self._interp_shown = None                      # the Synthesised shown now (None: a real frame or none)
        self.interp_count = 0                          # interpolated images computed (tests)
        for sig in self._signals():
            sig.connect(self._on_state)
        state.poses_changed.connect(self._on_pose)
        self._connected = True

    def _signals(self):
        st = self.state
        return (st.current_changed, st.settings_changed, st.active_changed, st.status_changed)

    # ---------------------------------------------------------------- state
    def detach(self) -> None:
        """Disconnect from the state (window close)."""
        if self._connected:
            for sig in self._signals():
                sig.disconnect(self._on_state)
            self.state.poses_changed.disconnect(self._on_pose)
            self._connected = False
        self._refine.stop()
        if self._refine_worker is not None:
            self._refine_worker.wait(30000)
            self._refine_worker = None
        if self._inset_worker is not None:
            self._inset_worker.wait(30000)
            self._inset_worker = None
        if self._interp_worker is not None:
            self._interp_worker.wait(30000)
            self._interp_worker = None

    def _on_state(self, *args) -> None:
        self.schedule()

    def _on_pose(self, bone: str, i: int) -> None:
        """Redraw only if the pose shown here may have changed (the instant shown, or one it holds from)."""
        st = self.state
        if i < 0 or i == st.current_index or bone not in st.poses or not st.has_pose(bone, st.current_index):
            self.schedule()

    def schedule(self) -> None:
        """Coalesce redraws: one fast render on the next event loop turn."""
        if not self._pending:
            self._pending = True
            QTimer.singleShot(0, self._deferred)

    def _deferred(self) -> None:
        if not self._pending:
            return
        self._pending = False
        self.render_now("splat" if self.renderer.has_drr else "mesh")
        self.viewport().repaint()          # on screen now, before anything else queued (the 3D view)
        if self.renderer.has_drr:
            self._refine.start(self.refine_delay_ms)

    def display_scale(self) -> float:
        """Resolution (fraction of the radiograph's) the overlay is rendered at: the screen's when the view
        is zoomed out (rounded up to a tenth, so small zoom changes re-render nothing), at most the file's."""
        if not self._fitted and not self.scene().sceneRect().width():
            return 1.0
        s = abs(self.transform().m11()) * self.devicePixelRatioF()
        if s <= 0 or not np.isfinite(s):
            return 1.0
        return float(min(1.0, math.ceil(s * 10.0) / 10.0))

    def edge_px(self) -> int:
        """Pixels (of the image rendered) of an 'edges' line ``view.edge_width_px`` screen pixels wide."""
        screen_per_px = abs(self.transform().m11()) * self.devicePixelRatioF() / self.display_scale() or 1.0
        return int(max(1, round(float(self.state.view.edge_width_px) / screen_per_px)))

    def _refine_key(self):
        st = self.state
        i = st.current_index
        return (i, tuple(np.round(st.display_pose(b, i), 12).tobytes() for b in st.bone_names),
                st.view.overlay_mode, self.display_scale())

    def refine_async(self) -> None:
        """Render the accurate DRR of the pose shown in a worker thread; shown when done if still current."""
        if not self.renderer.has_drr or self.state.view.overlay_mode == "off" or self.last_image is None:
            return
        if self._refine_worker is not None and self._refine_worker.running:
            self._refine_again = True
            return
        st = self.state
        i = st.current_index
        base = self.renderer.display_base(self.camera_name, i, self.display_scale())
        if base is None:
            synth = self._cached_interp(i)
            base = None if synth is None else self._interp_base(synth, self.display_scale())
        if base is None:
            return
        key = self._refine_key()
        poses = st.display_poses(i)
        job = self.renderer.weights_job(self.camera_name, poses, base.shape, "raymarch")
        got = {}
        w = GeneratorWorker(job, self)
        w.yielded.connect(lambda res: got.setdefault("w", res))
        w.failed.connect(lambda msg: got.setdefault("error", msg))
        w.finished.connect(lambda _c: self._refined(key, base.shape, got))
        w.finished.connect(w.deleteLater)
        self._refine_worker = w
        w.start()

    def _refined(self, key, shape, got: dict) -> None:
        self._refine_worker = None
        if "w" in got:
            self.renderer.store_weights(self.camera_name, "raymarch", shape, got["w"])
            if key == self._refine_key() and self._connected:
                self.render_now("raymarch")
                self.viewport().update()
                self.refine_count += 1
        if self._refine_again and self._connected:
            self._refine_again = False
            self._refine.start(0)

    def render_now(self, method: str = "splat") -> float:
        """Render synchronously; returns the milliseconds it took."""
        t0 = time.perf_counter()
        st = self.state
        scale = self.display_scale()
        img = self.renderer.render(self.camera_name, st.current_index,
                                   method="raymarch" if method == "raymarch" else "splat", edge_px=self.edge_px(),
                                   scale=scale)
        self._interp_shown = None
        native = None
        if img is None and self.interpolation_wanted(st.current_index):
            synth = self._cached_interp(st.current_index)
            if synth is None and self._interp_key(st.current_index) not in self._interp:
                self._want_interp(st.current_index)
            elif synth is not None:
                img = self._render_interp(synth, method, scale)
                self._interp_shown = synth
                native = synth.image.shape[:2]
        if img is None:
            cam = st.cameras.get(self.camera_name)
            H, W = (cam.height_px, cam.width_px) if cam is not None else (256, 256)
            img = np.full((H, W, 3), 30, np.uint8)
            not_imaged = True
        else:
            not_imaged = False
        self.last_image = img
        H, W = img.shape[:2]
        base = self.renderer.base_image(self.camera_name, st.current_index)
        Hn, Wn = base.shape[:2] if base is not None else (native or (H, W))   # scene units: the radiograph's pixels
        self._native_shape = (Hn, Wn)
        self._shown_scale = W / float(Wn)
        self._qimage = QImage(img.data, W, H, 3 * W, QImage.Format_RGB888)
        self._pix.setPixmap(QPixmap.fromImage(self._qimage))
        self._pix.setScale(1.0 / self._shown_scale)
        self.scene().setSceneRect(QRectF(0, 0, Wn, Hn))
        if not self._fitted:
            self.fit()
        self._update_label(not_imaged)
        self._want_inset()
        self.viewport().update()
        self.last_render_t = time.perf_counter()
        ms = (self.last_render_t - t0) * 1000.0
        self.render_count += 1
        self.last_method = method
        self.rendered.emit(method, ms)
        return ms

    def _update_label(self, not_imaged: bool) -> None:
        st = self.state
        i = st.current_index
        f = int(st.camera_frames[self.camera_name][i])
        status = InstantStatus(st.instant_status(i)).name.lower()
        num = self.frame_number(f)
        frame = "-" if f < 0 else (f"{num} (#{f})" if num is not None and num != f else f"{f}")
        lines = [f"{self.camera_name}  frame {frame}", f"instant {i}  t={st.times_s[i]:.3f} s  [{status}]"]
        if st.nudge_camera == self.camera_name:
            lines[0] += "  (nudge axes)"
        if self.on_place is not None:
            lines.append("click the centre of the active bone (Esc: stop placing)")
        synth = self._interp_shown
        if synth is not None:
            a, b = synth.frames
            src = (f"frames {a}-{b}" if synth.mode == "interpolated" else f"frames {a}, {b}")
            lines[0] = lines[0].replace("frame -", f"{synth.mode.upper()} ({src})", 1)
            lines.append(f"not a radiograph; reliability {synth.reliability_mean:.2f}")
        elif not_imaged and self._interp_pending():
            lines.append("this camera did not image this instant: interpolating…")
        elif not_imaged:
            lines.append("this camera did not image this instant")
        if self.renderer.fallback_label:
            lines.append(self.renderer.fallback_label)
        self._label_lines = lines
        self._label_warn = bool(self.renderer.fallback_label) or not_imaged or synth is not None

    # ---------------------------------------------------------------- interleaved: interpolated images
    @property
    def badge(self) -> str:
        """The badge drawn on the view: 'INTERPOLATED' / 'EXTRAPOLATED' while a synthesised image is shown, else ''."""
        return "" if self._interp_shown is None else self._interp_shown.mode.upper()

    def interpolation_wanted(self, i: int) -> bool:
        """Show an interpolated image at instant ``i``: the AIMT view is on, this camera did not image ``i``,
        and the trial is biplane (the other camera did)."""
        st = self.state
        return (bool(getattr(st.view, "interpolated_views", False)) and st.trial is not None
                and len(st.camera_names) == 2 and int(st.camera_frames[self.camera_name][i]) < 0)

    def _interp_key(self, i: int):
        return (int(i), repr(self.aimt_config))

    def _cached_interp(self, i: int):
        key = self._interp_key(i)
        synth = self._interp.get(key)
        if synth is not None:
            self._interp.move_to_end(key)
        return synth

    def _interp_pending(self) -> bool:
        return self._interp_worker is not None and self._interp_worker.running

    def _interp_base(self, synth, scale: float) -> np.ndarray:
        """(H, W) float32 [0, 1] of a synthesised image at ``scale`` of its resolution."""
        import cv2
        base = np.clip(np.asarray(synth.image, np.float32), 0.0, 1.0)
        if scale < 1.0:
            H, W = base.shape
            base = cv2.resize(base, (max(1, int(round(W * scale))), max(1, int(round(H * scale)))),
                              interpolation=cv2.INTER_AREA)
        return base

    def _render_interp(self, synth, method: str, scale: float) -> np.ndarray:
        """(H, W, 3) uint8: the synthesised image with the bones' overlay, as :meth:`OverlayRenderer.render`."""
        st = self.state
        v = st.view
        base = self._interp_base(synth, scale)
        layers = []
        if v.overlay_mode != "off":
            poses = st.display_poses(st.current_index)
            m = "raymarch" if method == "raymarch" else "splat"
            layers = [(self.renderer.bone_weight(self.camera_name, b, poses[b], base.shape, method=m),
                       st.colours_rgb[b]) for b in st.bone_names]
        disp = st.camera_display(self.camera_name) if hasattr(st, "camera_display") else None
        rgb = grey_rgb(base, contrast=v.contrast, brightness=v.brightness, display=disp)
        return composite(base, layers, mode=v.overlay_mode, opacity=v.overlay_opacity, contrast=v.contrast,
                         brightness=v.brightness, base_rgb=rgb, edge_px=self.edge_px())

    def _want_interp(self, i: int) -> None:
        """Compute the interpolated image of instant ``i`` in a worker (one at a time; the view redraws when done)."""
        if self._interp_pending():
            return
        st = self.state
        key = self._interp_key(i)
        cam, cfg, path = self.camera_name, self.aimt_config, st.trial_path

        def job():
            from core.io.trial import load_trial
            from core.registration.aimt import synthesise_view
            if self._interp_trial is None:
                self._interp_trial = load_trial(path) if path else st.trial
            synth = synthesise_view(self._interp_trial, cam, i, cfg)
            yield None if synth is None or synth.mode == "frame" else ShownInterpolation(synth)

        got = {}
        w = GeneratorWorker(job, self)
        w.yielded.connect(lambda res: got.setdefault("synth", res))
        w.failed.connect(lambda msg: got.setdefault("error", msg))
        w.finished.connect(lambda _c: self._interp_done(key, got))
        w.finished.connect(w.deleteLater)
        self._interp_worker = w
        w.start()

    def _interp_done(self, key, got: dict) -> None:
        self._interp_worker = None
        if not self._connected:
            return
        if "error" in got:
            self._label_lines.append(f"no interpolated image: {got['error']}")
            self.viewport().update()
            return
        synth = got.get("synth")
        self._interp[key] = synth        # None: no image can be made there (aimt.ends = 'single'): not asked again
        self.interp_count += synth is not None
        while len(self._interp) > 6:
            self._interp.popitem(last=False)
        self.schedule()                  # show it (or the instant shown now)

    def _want_inset(self) -> None:
        """Start computing the scored image of the frame shown (a worker) when the inset is on and stale."""
        st = self.state
        f = int(st.camera_frames[self.camera_name][st.current_index])
        if not st.view.scored_inset or f < 0 or (self._inset is not None and self._inset[0] == f):
            return
        if self._inset_worker is not None and self._inset_worker.running:
            return
        got = {}
        w = GeneratorWorker(self.renderer.scored_job(self.camera_name, st.current_index), self)
        w.yielded.connect(lambda res: got.setdefault("img", res))
        w.finished.connect(lambda _c: self._inset_done(got))
        w.finished.connect(w.deleteLater)
        self._inset_worker = w
        w.start()

    def _inset_done(self, got: dict) -> None:
        self._inset_worker = None
        res = got.get("img")
        if res is not None and self._connected:
            f, u8 = res
            self._inset_buf = u8
            H, W = u8.shape
            self._inset = (f, QImage(u8.data, W, H, W, QImage.Format_Grayscale8))
            self.viewport().update()
            self._want_inset()          # the frame may have changed meanwhile

    def frame_number(self, f: int):
        """The number frame ``f`` (sequence index) carries in its file name (``frame_numbers = "names"``), else None."""
        trial = self.state.trial
        if f < 0 or trial is None or not hasattr(trial, "frame_numbers"):
            return None
        try:
            nums = trial.frame_numbers(self.camera_name)
        except Exception:  # noqa: BLE001 - a header never fails the view
            return None
        return None if nums is None or f >= len(nums) else int(nums[f])

    # ---------------------------------------------------------------- zoom / pan
    def fit(self) -> None:
        r = self.scene().sceneRect()
        if r.width() > 0 and self.viewport().width() > 10:
            self.fitInView(r, Qt.KeepAspectRatio)
            self._fitted = True
            self._rescaled()

    def _rescaled(self) -> None:
        """The zoom changed: render again if the resolution to render at or the edge width changed."""
        if self.last_image is not None and (abs(self.display_scale() - getattr(self, "_shown_scale", 1.0)) > 0.051
                                            or self.state.view.overlay_mode == "edges"):
            self.schedule()

    def resizeEvent(self, ev):
        super().resizeEvent(ev)
        if self._fitted or self.scene().sceneRect().width() > 0:
            self.fit()

    def wheelEvent(self, ev):
        f = 1.15 ** (ev.angleDelta().y() / 120.0)
        self.scale(f, f)
        self._fitted = False
        self._rescaled()               # the resolution shown, and the edge lines' width on screen

    def mouseDoubleClickEvent(self, ev):
        self.fit()

    def mousePressEvent(self, ev):
        self.activated.emit(self.camera_name)
        self.setFocus()
        if ev.button() in (Qt.MiddleButton, Qt.RightButton):
            self._pan = ev.position() if hasattr(ev, "position") else QPointF(ev.pos())
            return
        if ev.button() == Qt.LeftButton and self.on_place is not None:
            p = self.mapToScene(ev.pos())
            self.on_place(self.camera_name, p.x() - 0.5, p.y() - 0.5)   # scene -> pixel-centre coordinates
            return
        if ev.button() == Qt.LeftButton and self.state.bone_names:
            p = self.mapToScene(ev.pos())
            self.begin_drag(p.x(), p.y(), rotate=bool(ev.modifiers() & Qt.ControlModifier))
            return
        super().mousePressEvent(ev)

    def mouseMoveEvent(self, ev):
        if self._pan is not None:
            pos = ev.position() if hasattr(ev, "position") else QPointF(ev.pos())
            d = pos - self._pan
            self._pan = pos
            self.horizontalScrollBar().setValue(self.horizontalScrollBar().value() - int(d.x()))
            self.verticalScrollBar().setValue(self.verticalScrollBar().value() - int(d.y()))
            self._fitted = False
            return
        if self._drag is not None:
            p = self.mapToScene(ev.pos())
            self.drag_to(p.x(), p.y())
            return
        super().mouseMoveEvent(ev)

    def mouseReleaseEvent(self, ev):
        if self._pan is not None:
            self._pan = None
            return
        if self._drag is not None:
            self.end_drag()
            return
        super().mouseReleaseEvent(ev)

    # ---------------------------------------------------------------- drag (also used by tests)
    def _image_camera(self):
        """The camera of the scene's pixel grid (the radiograph's, whatever resolution is shown)."""
        shape = getattr(self, "_native_shape", None)
        cam = self.state.cameras[self.camera_name]
        return self.renderer.camera_for(self.camera_name, shape) if shape else cam

    def begin_drag(self, u_px: float, v_px: float, *, rotate: bool = False) -> None:
        st = self.state
        bone = st.active_bone
        cam = self._image_camera()
        T0 = st.display_pose(bone)
        c = st.centre_world_mm(bone)
        uv_c = cam.project(c[None])[0]
        depth_mm = float(cam.to_cam(c[None])[0, 2])
        st.begin_group("drag rotate" if rotate else "drag")
        self._drag = dict(bone=bone, T0=T0, c=c, uv0=(u_px, v_px), uv_c=uv_c, depth=depth_mm,
                          cam=cam, rotate=rotate, moved=False)

    def drag_to(self, u_px: float, v_px: float) -> None:
        d = self._drag
        if d is None:
            return
        cam = d["cam"]
        fx, fy = cam.focal_length_px
        du, dv = u_px - d["uv0"][0], v_px - d["uv0"][1]
        delta = np.zeros(6)
        if d["rotate"]:
            a0 = math.atan2(d["uv0"][1] - d["uv_c"][1], d["uv0"][0] - d["uv_c"][0])
            a1 = math.atan2(v_px - d["uv_c"][1], u_px - d["uv_c"][0])
            ang = math.degrees(math.atan2(math.sin(a1 - a0), math.cos(a1 - a0)))
            delta[5] = ang  # +z_cam points into the screen: positive = clockwise on screen
        else:
            delta[0] = du * d["depth"] / fx
            delta[1] = dv * d["depth"] / fy
        T = perturb_about(d["T0"], delta, d["c"], cam.R.T)
        self.state.set_pose(d["bone"], self.state.current_index, T, status=InstantStatus.EDITED,
                            label="drag")
        d["moved"] = True

    def end_drag(self) -> None:
        if self._drag is not None:
            self._drag = None
            self.state.end_group()

    def keyPressEvent(self, ev):
        ev.ignore()  # key bindings are handled by the main window

    def drawForeground(self, painter: QPainter, rect) -> None:
        self.paint_count += 1
        self.last_paint_t = time.perf_counter()
        if not self._label_lines:
            return
        painter.save()
        painter.resetTransform()
        f = QFont()
        f.setPointSize(9)
        f.setBold(True)
        painter.setFont(f)
        fm = painter.fontMetrics()
        h = fm.height()
        wmax = max(fm.horizontalAdvance(t) for t in self._label_lines)
        painter.fillRect(4, 4, wmax + 8, h * len(self._label_lines) + 6, QColor(0, 0, 0, 150))
        for k, t in enumerate(self._label_lines):
            warn = self._label_warn and k > 0
            painter.setPen(QColor(255, 110, 110) if warn else QColor(255, 255, 150))
            painter.drawText(8, 6 + fm.ascent() + k * h, t)
        # interleaved: a badge saying the image is synthesised (top right; below the legend when the view
        # is too narrow for it beside the header)
        if self.badge:
            fb = QFont(f)
            fb.setPointSize(12)
            painter.setFont(fb)
            fmb = painter.fontMetrics()
            text = self.badge
            bw, bh = fmb.horizontalAdvance(text) + 16, fmb.height() + 8
            x0, y0 = self.viewport().width() - bw - 6, 6
            if x0 < wmax + 20:
                x0, y0 = 4, 14 + h * (len(self._label_lines) + 1)
            painter.fillRect(x0, y0, bw, bh, QColor(200, 40, 160, 230))
            painter.setPen(QColor(255, 255, 255))
            painter.drawText(x0 + 8, y0 + 4 + fmb.ascent(), text)
            painter.setFont(f)
        # the scored image, beside the radiograph (bottom right), when asked for
        st = self.state
        f_now = int(st.camera_frames[self.camera_name][st.current_index])
        if st.view.scored_inset and self._inset is not None and self._inset[0] == f_now:
            q = self._inset[1]
            vw, vh = self.viewport().width(), self.viewport().height()
            side = int(min(vw, vh) * 0.3)
            k = side / max(q.width(), q.height(), 1)
            w_, h_ = int(q.width() * k), int(q.height() * k)
            x0, y0 = vw - w_ - 6, vh - h_ - 6
            painter.drawImage(QRectF(x0, y0, w_, h_), q)
            painter.setPen(QColor(255, 255, 150))
            painter.drawRect(x0, y0, w_, h_)
            painter.drawText(x0 + 4, y0 + fm.ascent() + 2, "scored")
        # bone colour legend
        x = 8
        y = 10 + h * (len(self._label_lines) + 1)
        for b in self.state.bone_names:
            col = QColor(*self.state.colours_rgb[b])
            painter.fillRect(x, y - fm.ascent() + 2, 10, 10, col)
            painter.setPen(col)
            name = b + (" *" if b == self.state.active_bone else "")
            painter.drawText(x + 14, y + 2, name)
            x += 24 + fm.horizontalAdvance(name)
        painter.restore()


