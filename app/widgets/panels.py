"""Side panels: pose (active bone, nudge frame, steps, readout), display
(overlay mode, opacity, contrast, brightness, image filter) and registration
(method, run, progress, Cancel). They read and write the state only."""
from __future__ import annotations

import numpy as np
from qtpy.QtCore import Qt
from qtpy.QtWidgets import (QCheckBox, QComboBox, QDoubleSpinBox, QFormLayout, QGridLayout,
                            QHBoxLayout, QLabel, QProgressBar, QPushButton, QSlider, QVBoxLayout, QWidget)

from app.state import InstantStatus, RunStatus, SessionState
from core.geometry.transforms import params_from_pose
from core.runs.config import PRESETS

__all__ = ["PosePanel", "DisplayPanel", "RegistrationPanel"]


def _disable(w, reason: str | None) -> None:
    """Disable ``w`` with ``reason`` (a precondition this trial does not meet) as its tooltip."""
    if reason:
        w.setEnabled(False)
        w.setToolTip(reason)


class PosePanel(QWidget):
    """Active bone, nudge camera, joint mode, step sizes, pose readout."""

    def __init__(self, state: SessionState, parent=None, *, joint_reason: str | None = None):
        super().__init__(parent)
        self.state = state
        lay = QVBoxLayout(self)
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
        self.readout = QLabel()
        self.readout.setTextInteractionFlags(Qt.TextSelectableByMouse)
        self.readout.setStyleSheet("font-family: monospace;")
        lay.addWidget(self.readout)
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


class DisplayPanel(QWidget):
    """Overlay and image display settings."""

    def __init__(self, state: SessionState, parent=None):
        super().__init__(parent)
        self.state = state
        form = QFormLayout(self)
        self.mode = QComboBox()
        self.mode.addItems(["blend", "edges", "off"])
        self.mode.setToolTip("Overlay: DRR blended in the bone colour, DRR edges only, or off (V cycles)")
        self.mode.currentTextChanged.connect(lambda m: state.update_view(overlay_mode=m))
        self.opacity = self._slider(0, 100, lambda v: state.update_view(overlay_opacity=v / 100.0))
        self.contrast = self._slider(20, 400, lambda v: state.update_view(contrast=v / 100.0))
        self.brightness = self._slider(-50, 50, lambda v: state.update_view(brightness=v / 100.0))
        self.filter = QComboBox()
        self.filter.addItems(["raw", "similarity"])
        self.filter.setToolTip("'similarity' shows the image exactly as the similarity metric scores it")
        self.filter.currentTextChanged.connect(lambda f: state.update_view(image_filter=f))
        form.addRow("Overlay", self.mode)
        form.addRow("Opacity", self.opacity)
        form.addRow("Contrast", self.contrast)
        form.addRow("Brightness", self.brightness)
        form.addRow("Image filter", self.filter)
        state.settings_changed.connect(self.sync)
        self.sync()

    def detach(self):
        self.state.settings_changed.disconnect(self.sync)

    def _slider(self, lo, hi, cb):
        s = QSlider(Qt.Horizontal)
        s.setRange(lo, hi)
        s.valueChanged.connect(cb)
        return s

    def sync(self, *a):
        v = self.state.view
        for w, val in ((self.opacity, int(round(v.overlay_opacity * 100))), (self.contrast, int(round(v.contrast * 100))),
                       (self.brightness, int(round(v.brightness * 100)))):
            if w.value() != val:
                w.blockSignals(True)
                w.setValue(val)
                w.blockSignals(False)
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
        self.cancel_btn.setToolTip("Stop after the instant being registered (Esc)")
        self.cancel_btn.setEnabled(False)
        grid.addWidget(self.optimise_btn, 0, 0, 1, 2)
        grid.addWidget(self.back_btn, 1, 0)
        grid.addWidget(self.fwd_btn, 1, 1)
        grid.addWidget(self.cancel_btn, 2, 0, 1, 2)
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
        for b in (self.optimise_btn, self.back_btn, self.fwd_btn):
            _disable(b, run_reason)
        state.run_status_changed.connect(self.sync)

    def detach(self):
        self.state.run_status_changed.disconnect(self.sync)

    def sync(self, status: RunStatus, message: str = ""):
        running = status != RunStatus.IDLE
        for b in (self.optimise_btn, self.back_btn, self.fwd_btn):
            b.setEnabled(not running and not self._run_reason)
        self.cancel_btn.setEnabled(status == RunStatus.RUNNING)
        self.message.setText(f"{status.value}: {message}" if message else status.value)

    def set_progress(self, done: int, total: int, message: str):
        self.progress.setRange(0, max(total, 1))
        self.progress.setValue(done)
        if message:
            self.message.setText(message)
