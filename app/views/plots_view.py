"""Kinematics and ligament plots (matplotlib Qt backend).

Left: the six Grood–Suntay coordinates of the tibia relative to the femur over
time (angles in degrees, translations in mm), the current instant marked.
Right: ACL/PCL/MCL/LCL lengths over time when the knee model is available.
Curves are recomputed (debounced) when poses change; the instant marker moves
on scrubbing without recomputation.
"""
from __future__ import annotations

import textwrap

import numpy as np
from matplotlib.backends.backend_qtagg import FigureCanvasQTAgg
from matplotlib.figure import Figure
from qtpy.QtCore import QTimer
from qtpy.QtWidgets import QLabel, QVBoxLayout, QWidget

from app.loading import Resources, knee_model_reason
from app.state import SessionState
from core.geometry.transforms import invert
from core.knee.kinematics import grood_suntay
from core.knee.model import ligament_lengths_mm

__all__ = ["PlotsView", "compute_kinematics", "compute_ligaments"]

JC_LABELS = [("flexion_deg", "flexion"), ("adduction_deg", "adduction"), ("internal_rotation_deg", "int. rotation"),
             ("anterior_mm", "anterior"), ("proximal_mm", "proximal"), ("medial_mm", "medial")]


def kinematics_reason(state: SessionState, res: Resources) -> str | None:
    if not {"femur", "tibia"} <= set(state.bone_names):
        return "the trial needs a femur and a tibia"
    if not {"femur", "tibia"} <= set(res.acs):
        return "the anatomical frames could not be computed"
    return None


def compute_kinematics(state: SessionState, res: Resources) -> np.ndarray | None:
    """(N, 6) joint coordinates (JC order, NaN where a pose is missing) or None."""
    if kinematics_reason(state, res):
        return None
    jc = grood_suntay(state.poses["femur"], state.poses["tibia"], res.acs["femur"], res.acs["tibia"], state.side)
    return np.atleast_2d(jc.as_array())


def ligaments_reason(state, res) -> str | None:
    r = knee_model_reason(state, res)
    if r:
        return r
    if res.knee_model is None:
        return res.shared.get("knee_model_status", "the knee model is being built…")
    return None


def compute_ligaments(state, res) -> dict | None:
    """name -> (N,) lengths in mm, or None."""
    if ligaments_reason(state, res):
        return None
    out = {n: np.full(state.n_instants, np.nan) for n in res.knee_model.names}
    for i in range(state.n_instants):
        if not (state.has_pose("femur", i) and state.has_pose("tibia", i)):
            continue
        T = invert(state.poses["femur"][i]) @ state.poses["tibia"][i]
        for k, v in ligament_lengths_mm(res.knee_model, T).items():
            out[k][i] = float(v)
    return out


class PlotsView(QWidget):
    def __init__(self, state: SessionState, res: Resources, parent=None):
        super().__init__(parent)
        self.state = state
        self.res = res
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        self.fig = Figure(figsize=(8, 2.4), dpi=90, tight_layout=True)
        self.fig.patch.set_facecolor("#f4f4f4")
        self.canvas = FigureCanvasQTAgg(self.fig)
        self.canvas.setMinimumHeight(180)
        lay.addWidget(self.canvas)
        self.current = QLabel()
        self.current.setStyleSheet("font-family: monospace;")
        lay.addWidget(self.current)
        self.note = QLabel()
        self.note.setWordWrap(True)
        lay.addWidget(self.note)
        self.ax_ang = self.fig.add_subplot(1, 3, 1)
        self.ax_tr = self.fig.add_subplot(1, 3, 2)
        self.ax_lig = self.fig.add_subplot(1, 3, 3)
        self._markers = []
        self.kinematics = None
        self.ligaments = None
        self._timer = QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.setInterval(300)
        self._timer.timeout.connect(self.recompute)
        state.poses_changed.connect(self._poses_changed)
        state.current_changed.connect(self._move_marker)
        self.recompute()

    def detach(self):
        self._timer.stop()
        self.state.poses_changed.disconnect(self._poses_changed)
        self.state.current_changed.disconnect(self._move_marker)

    def _poses_changed(self, *a):
        self._timer.start()

    def recompute(self):
        st = self.state
        t = st.times_s
        notes = []
        for ax in (self.ax_ang, self.ax_tr, self.ax_lig):
            ax.clear()
            ax.tick_params(labelsize=7)
            ax.grid(alpha=0.3)
        self.ax_ang.set_title("joint angles (deg)", fontsize=8)
        self.ax_tr.set_title("joint translations (mm)", fontsize=8)
        self.ax_lig.set_title("ligament lengths (mm)", fontsize=8)
        r = kinematics_reason(st, self.res)
        if r:
            notes.append(f"no kinematics: {r}")
            self.kinematics = None
            for ax in (self.ax_ang, self.ax_tr):
                ax.text(0.5, 0.5, textwrap.fill(r, 40), ha="center", va="center", transform=ax.transAxes,
                        fontsize=8)
        else:
            try:
                self.kinematics = jc = compute_kinematics(st, self.res)
                for k, (_, lab) in enumerate(JC_LABELS):
                    ax = self.ax_ang if k < 3 else self.ax_tr
                    ax.plot(t, jc[:, k], ".-", lw=1, ms=3, label=lab)
                self.ax_ang.legend(fontsize=6, loc="best")
                self.ax_tr.legend(fontsize=6, loc="best")
            except Exception as exc:  # noqa: BLE001 - a plot never takes the window down
                notes.append(f"kinematics: {type(exc).__name__}: {exc}")
        rl = ligaments_reason(st, self.res)
        if rl:
            notes.append(f"no ligament lengths: {rl}")
            self.ligaments = None
            self.ax_lig.text(0.5, 0.5, textwrap.fill(rl, 40), ha="center", va="center",
                             transform=self.ax_lig.transAxes, fontsize=8)
        else:
            try:
                self.ligaments = lig = compute_ligaments(st, self.res)
                for k, v in lig.items():
                    self.ax_lig.plot(t, v, ".-", lw=1, ms=3, label=k)
                self.ax_lig.legend(fontsize=6, loc="best")
            except Exception as exc:  # noqa: BLE001
                notes.append(f"ligaments: {type(exc).__name__}: {exc}")
        for ax in (self.ax_ang, self.ax_tr, self.ax_lig):
            ax.set_xlabel("time (s)", fontsize=7)
            if st.n_instants > 1:
                pad = 0.02 * float(t[-1] - t[0])
                ax.set_xlim(float(t[0]) - pad, float(t[-1]) + pad)
        self._markers = [ax.axvline(t[st.current_index] if st.n_instants else 0, color="k", lw=1, alpha=0.6)
                         for ax in (self.ax_ang, self.ax_tr, self.ax_lig)]
        self.note.setText("\n".join(notes))
        self.note.setVisible(bool(notes))
        self._current_values(st.current_index)
        self.canvas.draw_idle()

    def _current_values(self, i):
        parts = []
        if self.kinematics is not None and np.all(np.isfinite(self.kinematics[i])):
            parts.append("  ".join(f"{lab} {self.kinematics[i, k]:+.1f}{'°' if k < 3 else ' mm'}"
                                   for k, (_, lab) in enumerate(JC_LABELS)))
        if self.ligaments:
            ref = getattr(self.res.knee_model, "ref_lengths_mm", {}) or {}
            vals = []
            for n, v in self.ligaments.items():
                if np.isfinite(v[i]):
                    strain = f" ({(v[i] / ref[n] - 1) * 100:+.0f}%)" if ref.get(n) else ""
                    vals.append(f"{n} {v[i]:.1f} mm{strain}")
            if vals:
                parts.append("  ".join(vals))
        self.current.setText(f"instant {i}: " + (" | ".join(parts) if parts else "no femur+tibia pose here"))

    def set_knee_model_ready(self):
        self.recompute()

    def _move_marker(self, i):
        x = self.state.times_s[i]
        for m in self._markers:
            m.set_xdata([x, x])
        self._current_values(i)
        self.canvas.draw_idle()
