"""3D scene (pyvistaqt ``QtInteractor`` inside our own widget): the bones at
the current instant, each camera's X-ray source, the source-to-image frustum
edges and an image plane textured with the current radiograph; ligaments as
lines coloured by strain when the knee model is available.

The plotter is closed by :meth:`SceneView.close_plotter` (the main window
calls it on close; tests check no plotter leaks).
"""
from __future__ import annotations

import numpy as np
import pyvista as pv
from pyvistaqt import QtInteractor
from qtpy.QtCore import QTimer
from qtpy.QtWidgets import QLabel, QVBoxLayout, QWidget

from app.loading import Resources, knee_model_reason
from app.state import SessionState
from core.knee.model import ligament_lengths_mm

__all__ = ["SceneView"]


def _mesh_polydata(mesh, max_faces: int = 20000) -> pv.PolyData:
    v = np.asarray(mesh.vertices, float)
    f = np.asarray(mesh.faces, np.int64)
    pd = pv.PolyData(v, np.column_stack([np.full(len(f), 3), f]).ravel())
    if len(f) > max_faces:
        try:
            pd = pd.decimate(1.0 - max_faces / len(f))
        except Exception:  # noqa: BLE001 - decimation is only a speed-up
            pass
    return pd.compute_normals(auto_orient_normals=False) if pd.n_points else pd


class SceneView(QWidget):
    """Bones, sources and image planes in the world frame."""

    def __init__(self, state: SessionState, resources: Resources, parent=None):
        super().__init__(parent)
        self.state = state
        self.res = resources
        lay = QVBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        self.plotter = QtInteractor(self, auto_update=False)
        self.plotter.set_background("#202428")
        lay.addWidget(self.plotter.interactor, 1)
        self.note = QLabel()
        self.note.setWordWrap(True)
        lay.addWidget(self.note)
        self.setMinimumWidth(320)
        self._bone_actors = {}
        self._plane_actors = {}
        self._textures = {}
        self._plane_depth_mm = {}
        self._lig_actors = {}
        self._tex_frame = {c: int(state.camera_frames[c][state.current_index]) for c in state.camera_names}
        self._build()
        self._pending = False
        for sig in (state.poses_changed, state.current_changed):
            sig.connect(self._on_state)
        self._connected = True

    def _build(self):
        st = self.state
        pl = self.plotter
        for b in st.bone_names:
            if b not in self.res.meshes:
                continue
            pd = _mesh_polydata(self.res.meshes[b])
            col = tuple(c / 255.0 for c in st.colours_rgb[b])
            a = pl.add_mesh(pd, color=col, smooth_shading=True, name=f"bone_{b}", opacity=0.8)
            a.user_matrix = st.display_pose(b)
            self._bone_actors[b] = a
        centre = np.mean([st.centre_world_mm(b) for b in st.bone_names], axis=0) if st.bone_names else np.zeros(3)
        for cam_name in st.camera_names:
            cam = st.cameras[cam_name]
            s = cam.source_world_mm
            pl.add_mesh(pv.Sphere(radius=12.0, center=s), color="yellow", name=f"src_{cam_name}")
            pl.add_point_labels([s], [cam_name], font_size=10, text_color="white", shape_opacity=0.3,
                                name=f"lbl_{cam_name}")
            z_obj = float(cam.to_cam(centre[None])[0, 2])
            depth = 1.35 * z_obj if z_obj > 0 else 1000.0
            self._plane_depth_mm[cam_name] = depth
            corners = self._plane_corners(cam, depth)
            for k, c in enumerate(corners):
                pl.add_mesh(pv.Line(s, c), color="#8899aa", line_width=1, name=f"ray_{cam_name}_{k}")
            plane = pv.Quadrilateral(corners)
            plane.active_texture_coordinates = np.array([[0, 1], [1, 1], [1, 0], [0, 0]], float)
            tex = self._texture(cam_name)
            a = pl.add_mesh(plane, texture=tex, name=f"img_{cam_name}", opacity=0.9) if tex is not None else \
                pl.add_mesh(plane, color="gray", opacity=0.4, name=f"img_{cam_name}")
            self._plane_actors[cam_name] = a
        pl.add_axes()
        self.note.setText(self._note_text())
        pl.reset_camera()
        pl.camera.focal_point = tuple(centre)
        pl.camera.zoom(1.6)

    def _note_text(self) -> str:
        r = knee_model_reason(self.state, self.res)
        parts = ["bones at the current instant; yellow spheres: X-ray sources; textured quads: image planes"]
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
        m = self.res.knee_model
        if m is None or self.plotter is None:
            return
        Tf, Tt = self.state.display_pose("femur"), self.state.display_pose("tibia")
        strains = self.ligament_strains()
        for n, (pf, pt) in m.ligaments.items():
            a = Tf[:3, :3] @ pf + Tf[:3, 3]
            b = Tt[:3, :3] @ pt + Tt[:3, 3]
            col = self.strain_colour(strains.get(n, (0, 0))[1])
            self._lig_actors[n] = self.plotter.add_mesh(pv.Tube(pointa=a, pointb=b, radius=1.5), color=col,
                                                       name=f"lig_{n}")

    def set_knee_model_ready(self):
        self.note.setText(self._note_text())
        self._update_ligaments()
        if self.plotter is not None:
            self.plotter.render()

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
        if max(img.shape) > 512:
            step = int(np.ceil(max(img.shape) / 512))
            img = img[::step, ::step]
        u8 = np.clip(img * 255, 0, 255).astype(np.uint8)
        return pv.Texture(np.ascontiguousarray(np.flipud(np.repeat(u8[:, :, None], 3, axis=2))))

    # ---------------------------------------------------------------- updates
    def _on_state(self, *a):
        if not self._pending:
            self._pending = True
            QTimer.singleShot(0, self.update_scene)

    def update_scene(self):
        self._pending = False
        if self.plotter is None:
            return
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
        self.plotter.render()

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
