"""Side panels: pose (active bone, nudge frame, steps, readout), display
(overlay mode, opacity, contrast, brightness, image filter) and registration
(method, run, progress, Cancel). They read and write the state only."""
from __future__ import annotations

import numpy as np
from qtpy.QtCore import Qt
from qtpy.QtWidgets import (QCheckBox, QComboBox, QDoubleSpinBox, QFormLayout, QGridLayout, QGroupBox,
                            QHBoxLayout, QLabel, QListWidget, QListWidgetItem, QProgressBar, QPushButton, QSlider,
                            QVBoxLayout, QWidget)

from app.state import InstantStatus, RunStatus, SessionState
from core.geometry.transforms import params_from_pose
from core.runs.config import PRESETS

__all__ = ["PosePanel", "DisplayPanel", "RegistrationPanel", "aimt_reason"]


def aimt_reason(state: SessionState | None) -> str | None:
    """Why AIMT (interleaved biplane tracking) cannot run on this trial (None: it can): the one-line
    reason of :func:`core.registration.aimt.check_interleaved`, which the run itself checks."""
    from core.errors import InputError
    from core.registration.aimt import check_interleaved
    trial = getattr(state, "trial", None)
    if trial is None:
        return "AIMT needs an interleaved biplane trial (no trial files)"
    try:
        check_interleaved(trial)
    except InputError as exc:
        return str(exc).splitlines()[0]
    except Exception as exc:  # noqa: BLE001 - a panel never fails on a trial it cannot judge
        return f"AIMT needs an interleaved biplane trial ({type(exc).__name__})"
    return None


def _disable(w, reason: str | None) -> None:
    """Disable ``w`` with ``reason`` (a precondition this trial does not meet) as its tooltip."""
    if reason:
        w.setEnabled(False)
        w.setToolTip(reason)


class PosePanel(QWidget):
    """Active bone, nudge camera, joint mode, step sizes, pose readout."""

    def __init__(self, state: SessionState, parent=None, *, joint_reason: str | None = None,
                 typed_values=None, set_typed_values=None, on_error=None):
        super().__init__(parent)
        self.state = state
        self._typed_values, self._set_typed_values = typed_values, set_typed_values
        self._on_error = on_error or (lambda msg: None)
        self._joint_reason = joint_reason
        lay = QVBoxLayout(self)
        lay.setContentsMargins(4, 4, 4, 4)
        form = QFormLayout()
        self.bone = QComboBox()
        self.bone.addItems(state.bone_names)
        self.bone.setToolTip("Bone moved by nudges and drags (Tab cycles)")
        self.bone.currentTextChanged.connect(lambda b: b and state.set_active_bone(b))
        self.camera = QComboBox()
        self.camera.addItems(state.camera_names)
        self.camera.setToolTip("Camera whose axes the keyboard nudges use (C cycles)")
        self.camera.currentTextChanged.connect(lambda c: c and state.set_nudge_camera(c))
        self.joint = QCheckBox("tibia in joint (Grood–Suntay) coordinates")
        self.joint.setToolTip("G: nudge the tibia in flexion/adduction/rotation and anterior/proximal/medial")
        self.joint.toggled.connect(state.set_joint_mode)
        if "tibia" not in state.bone_names or "femur" not in state.bone_names:
            joint_reason = joint_reason or "the trial needs a femur and a tibia"
        _disable(self.joint, joint_reason)
        self.t_step = QDoubleSpinBox()
        self.t_step.setRange(0.01, 20.0)
        self.t_step.setSingleStep(0.1)
        self.t_step.setSuffix(" mm")
        self.t_step.valueChanged.connect(lambda v: state.update_steps(translation_mm=v))
        self.r_step = QDoubleSpinBox()
        self.r_step.setRange(0.01, 20.0)
        self.r_step.setSingleStep(0.1)
        self.r_step.setSuffix(" °")
        self.r_step.valueChanged.connect(lambda v: state.update_steps(rotation_deg=v))
        form.addRow("Active bone", self.bone)
        form.addRow("Nudge axes", self.camera)
        form.addRow(self.joint)
        form.addRow("Translation step", self.t_step)
        form.addRow("Rotation step", self.r_step)
        lay.addLayout(form)
        btns = QHBoxLayout()
        self.key_btn = QPushButton("Keyframe (M)")
        self.key_btn.setCheckable(True)
        self.key_btn.clicked.connect(lambda: state.toggle_keyframe())
        self.flag_btn = QPushButton("Flag (F)")
        self.flag_btn.setCheckable(True)
        self.flag_btn.clicked.connect(lambda: state.toggle_flag())
        btns.addWidget(self.key_btn)
        btns.addWidget(self.flag_btn)
        lay.addLayout(btns)
        self.copy_btn = QPushButton("Copy pose")
        self.copy_btn.setToolTip("Copy every bone's pose at this instant (Ctrl+C)")
        self.copy_btn.clicked.connect(lambda: state.copy_poses())
        self.paste_btn = QPushButton("Paste pose")
        self.paste_btn.setToolTip("Set the copied poses at this instant (Ctrl+V; one undo step)")
        self.paste_btn.clicked.connect(lambda: state.paste_poses())
        btns2 = QHBoxLayout()
        btns2.addWidget(self.copy_btn)
        btns2.addWidget(self.paste_btn)
        lay.addLayout(btns2)
        # typed 6-DOF values (app.logic.pose_entry)
        box = QGroupBox("Type a pose")
        grid = QGridLayout(box)
        grid.setContentsMargins(4, 4, 4, 4)
        self.frame = QComboBox()
        for c in state.camera_names:
            self.frame.addItem(f"{c} frame (active bone)", c)
        self.frame.addItem("joint coordinates (tibia)", "joint")
        if joint_reason or not {"femur", "tibia"} <= set(state.bone_names):
            item = self.frame.model().item(self.frame.count() - 1)
            item.setEnabled(False)
            item.setToolTip(joint_reason or "the trial needs a femur and a tibia")
        self.frame.setToolTip("Camera frame: the bone centre in the camera's axes (x right, y down, z away "
                              "from the source, mm) and x-y-z Euler angles of its rotation (deg). Joint: "
                              "Grood–Suntay flexion, adduction, internal rotation (deg), anterior, proximal, "
                              "medial (mm) of the tibia; the femur stays")
        self.frame.currentIndexChanged.connect(lambda *_: self._fill_fields(force=True))
        grid.addWidget(self.frame, 0, 0, 1, 4)
        self.fields: list[QDoubleSpinBox] = []
        self.field_labels: list[QLabel] = []
        for k in range(6):
            lab = QLabel()
            sp = QDoubleSpinBox()
            sp.setRange(-1e6, 1e6)
            sp.setDecimals(3)
            sp.setKeyboardTracking(False)
            sp.setButtonSymbols(QDoubleSpinBox.NoButtons)
            self.fields.append(sp)
            self.field_labels.append(lab)
            grid.addWidget(lab, 1 + k % 3, 2 * (k // 3))
            grid.addWidget(sp, 1 + k % 3, 2 * (k // 3) + 1)
        self.apply_btn = QPushButton("Apply")
        self.apply_btn.setToolTip("Set the typed values at this instant (one undo step)")
        self.apply_btn.clicked.connect(self.apply_typed)
        grid.addWidget(self.apply_btn, 4, 0, 1, 4)
        lay.addWidget(box)
        self.readout = QLabel()
        self.readout.setTextInteractionFlags(Qt.TextSelectableByMouse)
        self.readout.setStyleSheet("font-family: monospace; font-size: 8pt;")
        self.readout.setWordWrap(True)
        lay.addWidget(self.readout)
        lay.addWidget(QLabel("Suspect instants (click to go there; N / Shift+N):"))
        self.suspects = QListWidget()
        self.suspects.setMaximumHeight(110)
        self.suspects.itemClicked.connect(lambda it: state.set_current(int(it.data(Qt.UserRole))))
        lay.addWidget(self.suspects)
        state.suspects_changed.connect(self._fill_suspects)
        self._fill_suspects()
        lay.addStretch(1)
        for sig in (state.poses_changed, state.current_changed, state.active_changed, state.settings_changed,
                    state.keyframes_changed, state.status_changed, state.suspects_changed):
            sig.connect(self.sync)
        self.sync()

    def detach(self):
        for sig in (self.state.poses_changed, self.state.current_changed, self.state.active_changed,
                    self.state.settings_changed, self.state.keyframes_changed, self.state.status_changed,
                    self.state.suspects_changed):
            sig.disconnect(self.sync)
        self.state.suspects_changed.disconnect(self._fill_suspects)

    def _fill_suspects(self, *a):
        """One line per suspect (instant, bone, reason), in instant order."""
        self.suspects.clear()
        for sus in self.state.suspects:
            it = QListWidgetItem(f"{sus.index}: {sus.bone}: {sus.reason}")
            it.setData(Qt.UserRole, int(sus.index))
            self.suspects.addItem(it)

    def sync(self, *a):
        st = self.state
        for w, v in ((self.bone, st.active_bone), (self.camera, st.nudge_camera)):
            if w.currentText() != v:
                w.blockSignals(True)
                w.setCurrentText(v)
                w.blockSignals(False)
        for w, v in ((self.t_step, st.steps.translation_mm), (self.r_step, st.steps.rotation_deg)):
            if abs(w.value() - v) > 1e-9:
                w.blockSignals(True)
                w.setValue(v)
                w.blockSignals(False)
        self.joint.blockSignals(True)
        self.joint.setChecked(st.joint_mode)
        self.joint.blockSignals(False)
        i = st.current_index
        self.key_btn.setChecked(i in st.keyframes)
        self.flag_btn.setChecked(bool(st.flagged[i]) if st.n_instants else False)
        rows = []
        for b in st.bone_names:
            p = params_from_pose(st.display_pose(b))
            stored = "" if st.has_pose(b, i) else " (held)"
            status = InstantStatus(int(st.status[b][i])).name.lower()
            sc = st.scores[b][i]
            rows.append(f"{b}{stored}: {status}, score {'-' if not np.isfinite(sc) else f'{sc:.3f}'}\n"
                        f"  t_mm  {p[0]:8.2f} {p[1]:8.2f} {p[2]:8.2f}\n"
                        f"  rv_deg{p[3]:8.2f} {p[4]:8.2f} {p[5]:8.2f}")
        rows += [f"suspect - {r}" for r in st.suspect_reasons(i)]
        self.readout.setText("\n".join(rows))
        self._fill_fields()

    def typed_frame(self) -> str:
        return self.frame.currentData() or ""

    def _fill_fields(self, force: bool = False):
        """Show the current pose in the typed fields (not while the user is typing in one)."""
        from app.logic.pose_entry import CAMERA_FIELDS, JOINT_FIELDS
        frame = self.typed_frame()
        names = JOINT_FIELDS if frame == "joint" else CAMERA_FIELDS
        for lab, n in zip(self.field_labels, names):
            lab.setText(n.replace("_deg", " °").replace("_mm", " mm").replace("internal_rotation", "int. rot."))
        if self._typed_values is None or not frame:
            return
        if not force and any(f.hasFocus() for f in self.fields):
            return
        try:
            vals = self._typed_values(self.state.active_bone, frame)
        except Exception:  # noqa: BLE001 - e.g. no anatomical frames: the fields stay as they are
            return
        for f, v in zip(self.fields, vals):
            f.blockSignals(True)
            f.setValue(float(v))
            f.blockSignals(False)

    def typed(self) -> list[float]:
        return [float(f.value()) for f in self.fields]

    def set_typed(self, values) -> None:
        for f, v in zip(self.fields, values):
            f.setValue(float(v))

    def apply_typed(self):
        """Set the pose from the typed fields (Apply)."""
        if self._set_typed_values is None:
            return
        try:
            self._set_typed_values(self.state.active_bone, self.typed_frame(), self.typed())
        except Exception as exc:  # noqa: BLE001 - one line in the status bar
            self._on_error(str(exc).splitlines()[0] if str(exc) else type(exc).__name__)


class DisplayPanel(QWidget):
    """Overlay settings and each view's display mapping (window/level, gamma, CLAHE).

    The mapping is per camera (the view last clicked is the one edited), stored in the session and
    display only: tracking scores the radiographs as stored unless the image filter shows the scored one.
    """

    def __init__(self, state: SessionState, parent=None, *, base_image=None):
        super().__init__(parent)
        self.state = state
        self._base_image = base_image      # callable(camera) -> (H, W) [0, 1] image shown, for "Auto"
        form = QFormLayout(self)
        form.setContentsMargins(4, 4, 4, 4)
        self.mode = QComboBox()
        self.mode.addItems(["blend", "edges", "off"])
        self.mode.setToolTip("Overlay: DRR blended in the bone colour, DRR edges only, or off (V cycles)")
        self.mode.currentTextChanged.connect(lambda m: state.update_view(overlay_mode=m))
        self.opacity = self._slider(0, 100, lambda v: state.update_view(overlay_opacity=v / 100.0))
        self.edge_width = QDoubleSpinBox()
        self.edge_width.setRange(0.5, 10.0)
        self.edge_width.setSingleStep(0.5)
        self.edge_width.setSuffix(" px")
        self.edge_width.setToolTip("Width of the edge overlay on screen, whatever the zoom")
        self.edge_width.valueChanged.connect(lambda v: state.update_view(edge_width_px=float(v)))
        self.filter = QComboBox()
        self.filter.addItems(["raw", "similarity"])
        self.filter.setToolTip("'similarity' shows the image exactly as the similarity metric scores it")
        self.filter.currentTextChanged.connect(lambda f: state.update_view(image_filter=f))
        self.inset = QCheckBox("scored image beside (inset)")
        self.inset.setToolTip("Each view also shows, in its corner, the image the similarity scores")
        self.inset.toggled.connect(lambda on: state.update_view(scored_inset=bool(on)))
        self.camera = QComboBox()
        self.camera.addItems(state.camera_names)
        self.camera.setToolTip("The view whose display mapping the controls below change (click a view)")
        self.camera.currentTextChanged.connect(lambda c: self.sync())
        self.window = self._slider(2, 100, lambda v: self._set(window=v / 100.0))
        self.window.setToolTip("Window: the range of stored values spread over black..white (%)")
        self.level = self._slider(0, 100, lambda v: self._set(level=v / 100.0))
        self.level.setToolTip("Level: the stored value shown mid-grey (%)")
        self.gamma = self._slider(20, 300, lambda v: self._set(gamma=v / 100.0))
        self.gamma.setToolTip("Gamma: < 1 brightens the dark bones, > 1 darkens")
        self.clahe = QCheckBox("CLAHE (local contrast)")
        self.clahe.setToolTip("OpenCV contrast-limited adaptive histogram equalisation, display only")
        self.clahe.toggled.connect(lambda on: self._set(clahe=on))
        btns = QHBoxLayout()
        self.auto_btn = QPushButton("Auto")
        self.auto_btn.setToolTip("Window/level over the knee: 1-99 % of the pixels that are neither saturated "
                                 "nor black")
        self.auto_btn.clicked.connect(self.auto)
        self.reset_btn = QPushButton("Reset")
        self.reset_btn.clicked.connect(lambda: self._set(window=1.0, level=0.5, gamma=1.0, clahe=False))
        btns.addWidget(self.auto_btn)
        btns.addWidget(self.reset_btn)
        form.addRow("Overlay", self.mode)
        form.addRow("Opacity", self.opacity)
        form.addRow("Edge width", self.edge_width)
        form.addRow("Image filter", self.filter)
        form.addRow(self.inset)
        form.addRow("View", self.camera)
        form.addRow("Window", self.window)
        form.addRow("Level", self.level)
        form.addRow("Gamma", self.gamma)
        form.addRow(self.clahe)
        form.addRow(btns)
        state.settings_changed.connect(self.sync)
        state.active_changed.connect(self._follow_camera)
        self.sync()

    def detach(self):
        self.state.settings_changed.disconnect(self.sync)
        self.state.active_changed.disconnect(self._follow_camera)

    def _follow_camera(self, *a):
        c = self.state.nudge_camera
        if c and c != self.camera.currentText():
            self.camera.setCurrentText(c)

    def _slider(self, lo, hi, cb):
        s = QSlider(Qt.Horizontal)
        s.setRange(lo, hi)
        s.valueChanged.connect(cb)
        return s

    def _set(self, **kw):
        cam = self.camera.currentText()
        if cam:
            self.state.update_camera_display(cam, **kw)

    def auto(self):
        """Window/level from the current image of the selected view (:func:`app.overlay.auto_window`)."""
        from app.overlay import auto_window
        cam = self.camera.currentText()
        img = self._base_image(cam) if (cam and self._base_image) else None
        if img is not None:
            win, lev = auto_window(img)
            self._set(window=win, level=lev)

    def sync(self, *a):
        v = self.state.view
        cam = self.camera.currentText()
        d = self.state.camera_display(cam) if cam else None
        vals = [(self.opacity, int(round(v.overlay_opacity * 100)))]
        if d is not None:
            vals += [(self.window, int(round(d.window * 100))), (self.level, int(round(d.level * 100))),
                     (self.gamma, int(round(d.gamma * 100)))]
        for w, val in vals:
            if w.value() != val:
                w.blockSignals(True)
                w.setValue(val)
                w.blockSignals(False)
        if abs(self.edge_width.value() - float(v.edge_width_px)) > 1e-9:
            self.edge_width.blockSignals(True)
            self.edge_width.setValue(float(v.edge_width_px))
            self.edge_width.blockSignals(False)
        if self.inset.isChecked() != bool(v.scored_inset):
            self.inset.blockSignals(True)
            self.inset.setChecked(bool(v.scored_inset))
            self.inset.blockSignals(False)
        if d is not None and self.clahe.isChecked() != bool(d.clahe):
            self.clahe.blockSignals(True)
            self.clahe.setChecked(bool(d.clahe))
            self.clahe.blockSignals(False)
        for w, val in ((self.mode, v.overlay_mode), (self.filter, v.image_filter)):
            if w.currentText() != val:
                w.blockSignals(True)
                w.setCurrentText(val)
                w.blockSignals(False)


class RegistrationPanel(QWidget):
    """Method choice, run buttons, progress bar and Cancel."""

    def __init__(self, state: SessionState, parent=None, *, run_reason: str | None = None,
                 mbmbt_reason: str | None = None):
        super().__init__(parent)
        self.state = state
        lay = QVBoxLayout(self)
        form = QFormLayout()
        self.method = QComboBox()
        self.method.addItem("single (each bone on its own)", "single")
        self.method.addItem("mbmbt (multibody + knee model)", "mbmbt")
        if mbmbt_reason or run_reason:
            item = self.method.model().item(1)
            item.setEnabled(False)
            item.setToolTip(mbmbt_reason or run_reason)
        self.method.addItem("aimt (interleaved biplane: interpolated second view)", "aimt")
        self.aimt_reason = run_reason or aimt_reason(state)
        item = self.method.model().item(2)
        if self.aimt_reason:
            item.setEnabled(False)
            item.setToolTip(self.aimt_reason)
        else:
            item.setToolTip("Alternating interpolation-based model tracking (Lin et al. 2020): each instant is "
                            "registered on its radiograph and the other camera's image interpolated at that "
                            "instant, which the other view shows (labelled INTERPOLATED)")
            if state.view.interpolated_views:
                self.method.setCurrentIndex(2)
        self.method.currentIndexChanged.connect(self._method_changed)
        self.optimizer = QComboBox()
        self.optimizer.addItems(["cmaes", "ga"])
        self.optimizer.setToolTip("Global optimiser of the coarse levels")
        self.speed = QComboBox()
        self.speed.addItems(list(PRESETS))
        self.speed.setCurrentText("normal")
        self.speed.setToolTip("The run's preset (resources/presets/<name>.toml over the defaults): quick = "
                              "local Gauss-Newton stages only (a fast check), normal = the defaults, "
                              "thorough = wider search and twice the evaluations")
        form.addRow("Method", self.method)
        form.addRow("Optimiser", self.optimizer)
        form.addRow("Budget", self.speed)
        lay.addLayout(form)
        grid = QGridLayout()
        self.optimise_btn = QPushButton("Optimise this instant")
        self.optimise_btn.setToolTip("Register every bone at the current instant from the pose shown (Ctrl+R)")
        self.back_btn = QPushButton("◀ Track backward")
        self.back_btn.setToolTip("Track from this instant back to the first (Ctrl+[)")
        self.fwd_btn = QPushButton("Track forward ▶")
        self.fwd_btn.setToolTip("Track from this instant to the last (Ctrl+])")
        self.cancel_btn = QPushButton("Cancel")
        self.cancel_btn.setToolTip("Stop the run within a fraction of a second (Esc); finished instants stay")
        self.cancel_btn.setEnabled(False)
        self.dialog_btn = QPushButton("Track…")
        self.dialog_btn.setToolTip("Range, direction, passes, suspects only (Ctrl+T)")
        self.follow = QCheckBox("Follow the tracker")
        self.follow.setToolTip("Show each instant as it is tracked (off: keep reviewing where you are)")
        self.follow.setChecked(bool(state.view.follow_tracker))
        self.follow.toggled.connect(lambda on: state.update_view(follow_tracker=bool(on)))
        grid.addWidget(self.optimise_btn, 0, 0, 1, 2)
        grid.addWidget(self.back_btn, 1, 0)
        grid.addWidget(self.fwd_btn, 1, 1)
        grid.addWidget(self.dialog_btn, 2, 0)
        grid.addWidget(self.cancel_btn, 2, 1)
        grid.addWidget(self.follow, 3, 0, 1, 2)
        lay.addLayout(grid)
        self.progress = QProgressBar()
        self.progress.setRange(0, 1)
        self.progress.setValue(0)
        self.message = QLabel("idle")
        self.message.setWordWrap(True)
        lay.addWidget(self.progress)
        lay.addWidget(self.message)
        lay.addStretch(1)
        self._run_reason = run_reason
        for b in (self.optimise_btn, self.back_btn, self.fwd_btn, self.dialog_btn):
            _disable(b, run_reason)
        state.run_status_changed.connect(self.sync)

    def detach(self):
        self.state.run_status_changed.disconnect(self.sync)

    def _method_changed(self, *_):
        """Method 'aimt' turns on the views' interpolated images (off for the other methods)."""
        on = self.method.currentData() == "aimt"
        if bool(self.state.view.interpolated_views) != on:
            self.state.update_view(interpolated_views=on)

    def sync(self, status: RunStatus, message: str = ""):
        running = status != RunStatus.IDLE
        for b in (self.optimise_btn, self.back_btn, self.fwd_btn, self.dialog_btn):
            b.setEnabled(not running and not self._run_reason)
        self.cancel_btn.setEnabled(status == RunStatus.RUNNING)
        self.message.setText(f"{status.value}: {message}" if message else status.value)

    def set_progress(self, done: int, total: int, message: str):
        self.progress.setRange(0, max(total, 1))
        self.progress.setValue(done)
        if message:
            self.message.setText(message)
