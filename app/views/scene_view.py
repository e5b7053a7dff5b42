"""3D scene (an off-screen pyvista plotter painted by our own widget): the bones at
the current instant, each camera's X-ray source, the source-to-image frustum
edges and an image plane textured with the current radiograph; ligaments as
lines coloured by strain when the knee model is available.

The plotter is closed by :meth:`SceneView.close_plotter` (the main window
calls it on close; tests check no plotter leaks).
"""
from __future__ import annotations

import os
import time

import numpy as np
import pyvista as pv
from qtpy.QtCore import QPointF, Qt, QTimer
from qtpy.QtGui import QColor, QImage, QPainter
from qtpy.QtWidgets import QLabel, QSizePolicy, QVBoxLayout, QWidget

from app.loading import Resources, knee_model_reason
from app.state import SessionState
from core.knee.model import ligament_lengths_mm

__all__ = ["SceneView"]


def _mesh_polydata(mesh, max_faces: int = 6000) -> pv.PolyData:
    v = np.asarray(mesh.vertices, float)
    f = np.asarray(mesh.faces, np.int64)
    pd = pv.PolyData(v, np.column_stack([np.full(len(f), 3), f]).ravel())
    if len(f) > max_faces:
        try:
            pd = pd.decimate(1.0 - max_faces / len(f))
        except Exception:  # noqa: BLE001 - decimation is only a speed-up
            pass
    return pd.compute_normals(auto_orient_normals=False) if pd.n_points else pd


def _offscreen_plotter(width_px: int, height_px: int) -> pv.Plotter:
    """An off-screen pyvista plotter, EGL when available (no X round trip, ~2x faster on a software
    GL), else VTK's default off-screen window."""
    prev = os.environ.get("VTK_DEFAULT_OPENGL_WINDOW")
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")
    try:
        pl = pv.Plotter(off_screen=True, window_size=(max(width_px, 64), max(height_px, 64)))
    except Exception:  # noqa: BLE001 - no EGL here: the default window
        os.environ.pop("VTK_DEFAULT_OPENGL_WINDOW", None)
        pl = pv.Plotter(off_screen=True, window_size=(max(width_px, 64), max(height_px, 64)))
    finally:
        if prev is None:
            os.environ.pop("VTK_DEFAULT_OPENGL_WINDOW", None)
        else:
            os.environ["VTK_DEFAULT_OPENGL_WINDOW"] = prev
    try:
        pl.ren_win.SetMultiSamples(0)     # pyvista's default is 8x MSAA: 8 fragments per pixel
    except Exception:  # noqa: BLE001
        pass
    return pl


class _SceneCanvas(QWidget):
    """Shows the last off-screen render; mouse: left drag rotates, right/middle drag pans, wheel zooms,
    double-click frames the bones."""

    def __init__(self, view: "SceneView"):
        super().__init__(view)
        self.view = view
        self.qimage: QImage | None = None
        self._drag = None
        self.setMinimumSize(120, 120)
        self.setSizePolicy(QSizePolicy.Expanding, QSizePolicy.Expanding)
        self.setMouseTracking(False)

    def paintEvent(self, ev):
        p = QPainter(self)
        p.fillRect(self.rect(), QColor(32, 36, 40))
        if self.qimage is not None:
            p.drawImage(0, 0, self.qimage)

    def resizeEvent(self, ev):
        super().resizeEvent(ev)
        self.view.request_render()

    def mousePressEvent(self, ev):
        self._drag = (ev.button(), ev.position() if hasattr(ev, "position") else QPointF(ev.pos()))

    def mouseMoveEvent(self, ev):
        if self._drag is None:
            return
        pos = ev.position() if hasattr(ev, "position") else QPointF(ev.pos())
        button, last = self._drag
        self._drag = (button, pos)
        dx, dy = pos.x() - last.x(), pos.y() - last.y()
        if button == Qt.LeftButton:
            self.view.rotate_camera(dx, dy)
        else:
            self.view.pan_camera(dx, dy)

    def mouseReleaseEvent(self, ev):
        self._drag = None

    def wheelEvent(self, ev):
        self.view.zoom_camera(1.15 ** (ev.angleDelta().y() / 120.0))

    def mouseDoubleClickEvent(self, ev):
        self.view.frame_bones()
        self.view.request_render()


class SceneView(QWidget):
    """Bones, sources and image planes in the world frame.

    Rendered off screen (pyvista, EGL when available) into an image this widget paints: no OpenGL
    widget in the main window, whose every repaint would otherwise be composited by OpenGL (tens of
    ms on a software GL). A state change moves actors (transforms, ligament points, textures) in
    place and renders once, on the next event-loop turn, after the radiograph views have painted.
    """

    def __init__(self, state: SessionState, resources: Resources, parent=None):
        super().__init__(parent)
        self.state = state
        self.res = resources
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        self.canvas = _SceneCanvas(self)
        lay.addWidget(self.canvas, 1)
        self.plotter = _offscreen_plotter(320, 320)
        self.plotter.set_background("#202428")
        self.note = QLabel()
        self.note.setWordWrap(True)
        self.note.setStyleSheet("font-size: 8pt;")
        lay.addWidget(self.note)
        self.setMinimumWidth(200)
        self._bone_actors = {}
        self._plane_actors = {}
        self._textures = {}
        self._plane_depth_mm = {}
        self._lig_actors = {}
        self._lig_lines = {}
        self.render_count = 0
        self.last_render_t = 0.0
        self._tex_frame = {c: int(state.camera_frames[c][state.current_index]) for c in state.camera_names}
        self._build()
        self._pending = False
        self._render_pending = False
        for sig in (state.poses_changed, state.current_changed):
            sig.connect(self._on_state)
        self._connected = True

    # ---------------------------------------------------------------- camera (mouse)
    def rotate_camera(self, dx_px: float, dy_px: float) -> None:
        if self.plotter is None:
            return
        cam = self.plotter.renderer.GetActiveCamera()
        cam.Azimuth(-0.4 * dx_px)
        cam.Elevation(0.4 * dy_px)
        cam.OrthogonalizeViewUp()
        self.plotter.renderer.ResetCameraClippingRange()
        self.request_render()

    def pan_camera(self, dx_px: float, dy_px: float) -> None:
        if self.plotter is None:
            return
        cam = self.plotter.renderer.GetActiveCamera()
        fp, pos, up = (np.array(cam.GetFocalPoint()), np.array(cam.GetPosition()), np.array(cam.GetViewUp()))
        d = np.linalg.norm(pos - fp)
        h = max(self.canvas.height(), 1)
        mm_per_px = 2.0 * d * np.tan(np.radians(cam.GetViewAngle() / 2.0)) / h
        right = np.cross(fp - pos, up)
        right /= np.linalg.norm(right) or 1.0
        shift = (-dx_px * right + dy_px * up) * mm_per_px
        cam.SetFocalPoint(*(fp + shift))
        cam.SetPosition(*(pos + shift))
        self.request_render()

    def zoom_camera(self, factor: float) -> None:
        if self.plotter is None:
            return
        self.plotter.renderer.GetActiveCamera().Dolly(float(factor))
        self.plotter.renderer.ResetCameraClippingRange()
        self.request_render()

    def request_render(self) -> None:
        """One render on the next event-loop turn (coalesced)."""
        if not self._render_pending:
            self._render_pending = True
            QTimer.singleShot(0, self._render_queued)

    def _render_queued(self) -> None:
        self._render_pending = False
        self._render()

    def _render(self) -> None:
        pl = self.plotter
        if pl is None:
            return
        dpr = self.canvas.devicePixelRatioF()
        W, H = max(int(self.canvas.width() * dpr), 64), max(int(self.canvas.height() * dpr), 64)
        if tuple(pl.window_size) != (W, H):
            pl.window_size = (W, H)
        pl.render()
        img = np.ascontiguousarray(pl.screenshot(return_img=True)[:, :, :3])
        h, w = img.shape[:2]
        self._img = img
        q = QImage(img.data, w, h, 3 * w, QImage.Format_RGB888)
        q.setDevicePixelRatio(dpr)
        self.canvas.qimage = q
        self.canvas.update()
        self.render_count += 1
        self.last_render_t = time.perf_counter()

    def _build(self):
        st = self.state
        pl = self.plotter
        for b in st.bone_names:
            if b not in self.res.meshes:
                continue
            pd = _mesh_polydata(self.res.meshes[b])
            col = tuple(c / 255.0 for c in st.colours_rgb[b])
            a = pl.add_mesh(pd, color=col, smooth_shading=True, name=f"bone_{b}", render=False)
            a.user_matrix = st.display_pose(b)
            self._bone_actors[b] = a
        centre = np.mean([st.centre_world_mm(b) for b in st.bone_names], axis=0) if st.bone_names else np.zeros(3)
        for cam_name in st.camera_names:
            cam = st.cameras[cam_name]
            s = cam.source_world_mm
            pl.add_mesh(pv.Sphere(radius=12.0, center=s), color="yellow", name=f"src_{cam_name}")
            z_obj = float(cam.to_cam(centre[None])[0, 2])
            depth = 1.35 * z_obj if z_obj > 0 else 1000.0
            self._plane_depth_mm[cam_name] = depth
            corners = self._plane_corners(cam, depth)
            for k, c in enumerate(corners):
                pl.add_mesh(pv.Line(s, c), color="#8899aa", line_width=1, name=f"ray_{cam_name}_{k}")
            plane = pv.Quadrilateral(corners)
            plane.active_texture_coordinates = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float)
            tex = self._texture(cam_name)
            a = pl.add_mesh(plane, texture=tex, name=f"img_{cam_name}", render=False) if tex is not None else \
                pl.add_mesh(plane, color="gray", name=f"img_{cam_name}", render=False)
            self._plane_actors[cam_name] = a
        self.note.setText(self._note_text())
        self.frame_bones()

    def bones_bounds_world_mm(self) -> tuple | None:
        """(xmin, xmax, ymin, ymax, zmin, zmax) of the bones at their displayed poses, world mm (None if no mesh)."""
        pts = []
        for b, a in self._bone_actors.items():
            T = self.state.display_pose(b)
            lo, hi = np.asarray(self.res.meshes[b].bounds, float)
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])
            pts.append(corners @ T[:3, :3].T + T[:3, 3])
        if not pts:
            return None
        P = np.concatenate(pts)
        lo, hi = P.min(axis=0), P.max(axis=0)
        return (lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])

    def frame_bones(self) -> None:
        """Point the 3D camera at the bones (they fill the view), looking from the first X-ray source's side."""
        pl = self.plotter
        if pl is None:
            return
        bounds = self.bones_bounds_world_mm()
        if bounds is None:
            pl.reset_camera()
            return
        lo, hi = np.array(bounds[0::2]), np.array(bounds[1::2])
        c = 0.5 * (lo + hi)
        r = 0.5 * float(np.linalg.norm(hi - lo)) or 100.0
        if self.state.camera_names:
            cam = self.state.cameras[self.state.camera_names[0]]
            d = cam.source_world_mm - c
            up = -cam.R[1]                    # image "up" (v down) in the world
        else:
            d, up = np.array([0.0, -1.0, 0.3]), np.array([0.0, 0.0, 1.0])
        d = d / (np.linalg.norm(d) or 1.0)
        # a quarter turn about "up" from the source direction shows the joint space between the bones
        side = np.cross(up, d)
        d2 = 0.6 * d + 0.8 * (side / (np.linalg.norm(side) or 1.0))
        pl.camera.focal_point = tuple(c)
        pl.camera.position = tuple(c + d2 * r * 3.8)
        pl.camera.up = tuple(up)
        pl.reset_camera_clipping_range()

    def _note_text(self) -> str:
        r = knee_model_reason(self.state, self.res)
        parts = ["bones at the current instant; yellow spheres: X-ray sources ("
                 + ", ".join(self.state.camera_names) + "); textured quads: image planes; drag: rotate, "
                 "right drag: pan, wheel: zoom, double-click: frame the bones"]
        if r:
            parts.append(f"no ligament strain colours: {r}")
        elif self.res.knee_model is None:
            parts.append("ligaments: " + self.res.shared.get("knee_model_status", "building the knee model…"))
        else:
            parts.append("ligaments coloured by strain vs the CT pose: blue slack (≤ −10 %), green 0, red ≥ +10 %")
        return "\n".join(parts)

    @staticmethod
    def strain_colour(strain: float) -> tuple[float, float, float]:
        """Blue (<= -10 %) -> green (0) -> red (>= +10 %)."""
        x = float(np.clip(strain / 0.10, -1.0, 1.0))
        return (max(x, 0.0), 1.0 - abs(x), max(-x, 0.0))

    def ligament_strains(self) -> dict:
        """name -> (length_mm, strain) at the current (displayed) poses."""
        m = self.res.knee_model
        if m is None:
            return {}
        T = np.linalg.inv(self.state.display_pose("femur")) @ self.state.display_pose("tibia")
        out = {}
        for n, L in ligament_lengths_mm(m, T).items():
            ref = (m.ref_lengths_mm or {}).get(n)
            out[n] = (float(L), float(L / ref - 1.0) if ref else 0.0)
        return out

    def _update_ligaments(self):
        """Move the ligament lines to the current poses and colour them by strain: the actors are
        made once and their points changed in place (no mesh is added per update)."""
        m = self.res.knee_model
        if m is None or self.plotter is None:
            return
        Tf, Tt = self.state.display_pose("femur"), self.state.display_pose("tibia")
        strains = self.ligament_strains()
        for n, (pf, pt) in m.ligaments.items():
            a = Tf[:3, :3] @ np.asarray(pf, float) + Tf[:3, 3]
            b = Tt[:3, :3] @ np.asarray(pt, float) + Tt[:3, 3]
            col = self.strain_colour(strains.get(n, (0, 0))[1])
            if n not in self._lig_actors:
                line = pv.Line(a, b)
                actor = self.plotter.add_mesh(line, color=col, line_width=6, render_lines_as_tubes=True,
                                              name=f"lig_{n}", render=False)
                self._lig_actors[n] = actor
                self._lig_lines[n] = line
            else:
                line = self._lig_lines[n]
                line.points[:] = np.array([a, b])
                line.Modified()
                self._lig_actors[n].prop.color = col

    def set_knee_model_ready(self):
        self.note.setText(self._note_text())
        self._update_ligaments()
        self.request_render()

    @staticmethod
    def _plane_corners(cam, depth_mm: float) -> np.ndarray:
        W, H = cam.width_px, cam.height_px
        uv = np.array([[-0.5, -0.5], [W - 0.5, -0.5], [W - 0.5, H - 0.5], [-0.5, H - 0.5]])
        h = np.column_stack([uv, np.ones(4)])
        d_cam = h @ np.linalg.inv(cam.K).T
        d_cam = d_cam / d_cam[:, 2:3] * depth_mm
        return (d_cam - cam.t_mm) @ cam.R  # R.T @ (x - t)

    def _texture(self, cam_name: str):
        st = self.state
        f = int(st.camera_frames[cam_name][st.current_index])
        if f < 0 or st.trial is None:
            return None
        img = np.asarray(st.trial.frames(cam_name)[f], np.float32)
        if max(img.shape) > 256:
            step = int(np.ceil(max(img.shape) / 256))
            img = img[::step, ::step]
        u8 = np.clip(img * 255, 0, 255).astype(np.uint8)
        return pv.Texture(np.ascontiguousarray(np.flipud(np.repeat(u8[:, :, None], 3, axis=2))))

    # ---------------------------------------------------------------- updates
    def _on_state(self, *a):
        if len(a) == 2 and isinstance(a[0], str):       # poses_changed(bone, i): only the instant shown matters
            bone, i = a
            st = self.state
            if i >= 0 and i != st.current_index and bone in st.poses and st.has_pose(bone, st.current_index):
                return
        if not self._pending:
            self._pending = True
            QTimer.singleShot(0, self.update_scene)

    def update_scene(self):
        """Actor transforms, ligament points and image textures updated in place, then one render."""
        self._pending = False
        if self.plotter is None:
            return
        if not self.isVisible():
            self._stale = True
            return
        self._stale = False
        st = self.state
        for b, a in self._bone_actors.items():
            a.user_matrix = st.display_pose(b)
        self._update_ligaments()
        for cam_name, a in self._plane_actors.items():
            f = int(st.camera_frames[cam_name][st.current_index])
            if self._tex_frame.get(cam_name) != f:
                self._tex_frame[cam_name] = f
                tex = self._texture(cam_name)
                if tex is not None:
                    a.texture = tex
        self._render()

    def showEvent(self, ev):
        super().showEvent(ev)
        if getattr(self, "_stale", False):
            self._on_state()

    def render_now(self):
        self.update_scene()

    def detach(self):
        if self._connected:
            for sig in (self.state.poses_changed, self.state.current_changed):
                sig.disconnect(self._on_state)
            self._connected = False

    def close_plotter(self):
        self.detach()
        if self.plotter is not None:
            self.plotter.close()
            self.plotter = None
