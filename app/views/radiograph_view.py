"""Per-camera radiograph view with the DRR overlay (QGraphicsView).

Scene coordinates are image pixels (u right, v down, pixel centres at
integer + 0.5 in scene units since the pixmap's top-left is at 0, 0).
Wheel: zoom about the cursor; middle/right drag: pan; double-click: fit.
Left drag: move the active bone in the image plane (one undo step);
Ctrl + left drag: rotate it in the image plane about its projected centre.

Redraws are coalesced: a state change schedules one render on the next event
loop turn with the fast DRR ('splat'); after ``refine_delay_ms`` of stillness
the view re-renders with the accurate one ('raymarch').
"""
from __future__ import annotations

import math
import time

import numpy as np
from qtpy.QtCore import QPointF, QRectF, Qt, QTimer, Signal
from qtpy.QtGui import QColor, QFont, QImage, QPainter, QPixmap
from qtpy.QtWidgets import QGraphicsPixmapItem, QGraphicsScene, QGraphicsView

from app.overlay import OverlayRenderer
from app.state import InstantStatus, SessionState
from core.geometry.transforms import perturb_about

__all__ = ["RadiographView"]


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
        self._refine.timeout.connect(lambda: self.render_now("raymarch"))
        for sig in (state.poses_changed, state.current_changed, state.settings_changed,
                    state.active_changed, state.status_changed):
            sig.connect(self._on_state)
        self._connected = True

    # ---------------------------------------------------------------- state
    def detach(self) -> None:
        """Disconnect from the state (window close)."""
        if self._connected:
            for sig in (self.state.poses_changed, self.state.current_changed, self.state.settings_changed,
                        self.state.active_changed, self.state.status_changed):
                sig.disconnect(self._on_state)
            self._connected = False
        self._refine.stop()

    def _on_state(self, *args) -> None:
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
        if self.renderer.has_drr:
            self._refine.start(self.refine_delay_ms)

    def render_now(self, method: str = "splat") -> float:
        """Render synchronously; returns the milliseconds it took."""
        t0 = time.perf_counter()
        st = self.state
        img = self.renderer.render(self.camera_name, st.current_index,
                                   method="raymarch" if method == "raymarch" else "splat")
        if img is None:
            cam = st.cameras.get(self.camera_name)
            H, W = (cam.height_px, cam.width_px) if cam is not None else (256, 256)
            img = np.full((H, W, 3), 30, np.uint8)
            not_imaged = True
        else:
            not_imaged = False
        self.last_image = img
        H, W = img.shape[:2]
        self._qimage = QImage(img.data, W, H, 3 * W, QImage.Format_RGB888)
        self._pix.setPixmap(QPixmap.fromImage(self._qimage))
        self.scene().setSceneRect(QRectF(0, 0, W, H))
        if not self._fitted:
            self.fit()
        self._update_label(not_imaged)
        self.viewport().update()
        ms = (time.perf_counter() - t0) * 1000.0
        self.render_count += 1
        self.last_method = method
        self.rendered.emit(method, ms)
        return ms

    def _update_label(self, not_imaged: bool) -> None:
        st = self.state
        i = st.current_index
        f = int(st.camera_frames[self.camera_name][i])
        status = InstantStatus(st.instant_status(i)).name.lower()
        lines = [f"{self.camera_name}  frame {f if f >= 0 else '-'}  instant {i}  t={st.times_s[i]:.3f} s  [{status}]"]
        if st.nudge_camera == self.camera_name:
            lines[0] += "  (nudge axes)"
        if not_imaged:
            lines.append("this camera did not image this instant")
        if self.renderer.fallback_label:
            lines.append(self.renderer.fallback_label)
        self._label_lines = lines
        self._label_warn = bool(self.renderer.fallback_label) or not_imaged

    # ---------------------------------------------------------------- zoom / pan
    def fit(self) -> None:
        r = self.scene().sceneRect()
        if r.width() > 0 and self.viewport().width() > 10:
            self.fitInView(r, Qt.KeepAspectRatio)
            self._fitted = True

    def resizeEvent(self, ev):
        super().resizeEvent(ev)
        if self._fitted or self.scene().sceneRect().width() > 0:
            self.fit()

    def wheelEvent(self, ev):
        f = 1.15 ** (ev.angleDelta().y() / 120.0)
        self.scale(f, f)
        self._fitted = False

    def mouseDoubleClickEvent(self, ev):
        self.fit()

    def mousePressEvent(self, ev):
        self.activated.emit(self.camera_name)
        self.setFocus()
        if ev.button() in (Qt.MiddleButton, Qt.RightButton):
            self._pan = ev.position() if hasattr(ev, "position") else QPointF(ev.pos())
            return
        if ev.button() == Qt.LeftButton and self.state.bone_names and self.state.run_status.value == "idle":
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
        img = self.last_image
        shape = img.shape[:2] if img is not None else None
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


