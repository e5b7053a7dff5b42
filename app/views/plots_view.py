"""Kinematics and ligament plots (matplotlib Qt backend).

Left: the six Grood–Suntay coordinates of the tibia relative to the femur over
time (angles in degrees, translations in mm), the current instant marked.
Right: ACL/PCL/MCL/LCL lengths over time when the knee model is available.
Curves are recomputed (debounced) when poses change and drawn by matplotlib
(Agg) in a worker thread; the instant marker is a line painted over the image,
so scrubbing never redraws the figure.
"""
from __future__ import annotations

import textwrap

import numpy as np
from matplotlib.figure import Figure
from qtpy.QtCore import QPointF, QTimer
from qtpy.QtGui import QColor, QImage, QPainter, QPen
from qtpy.QtWidgets import QLabel, QSizePolicy, QVBoxLayout, QWidget

from app.loading import Resources, knee_model_reason
from app.state import SessionState
from core.geometry.transforms import invert
from core.knee.kinematics import grood_suntay
from core.knee.model import ligament_lengths_mm

__all__ = ["PlotsView", "compute_kinematics", "compute_ligaments", "draw_plots"]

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


def draw_plots(times_s: np.ndarray, kinematics: np.ndarray | None, ligaments: dict | None, reasons: dict,
               width_px: int, height_px: int, dpi: float = 90.0) -> tuple[np.ndarray, list]:
    """Draw the three plots into an image (no Qt; runs in a worker thread).

    Parameters
    ----------
    times_s : (N,) instant times.
    kinematics : (N, 6) joint coordinates (:data:`JC_LABELS` order) or None.
    ligaments : name -> (N,) lengths, mm, or None.
    reasons : 'kinematics' / 'ligaments' -> the text shown instead of a plot.
    width_px, height_px : image size.

    Returns
    -------
    (H, W, 4) uint8 RGBA image, and per axes ``(x0_px, x1_px, y0_px, y1_px, t_min_s, t_max_s)``
    (pixels from the image's top-left) to draw the current-instant cursor on it.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    W, H = max(int(width_px), 200), max(int(height_px), 80)
    fig = Figure(figsize=(W / dpi, H / dpi), dpi=dpi)
    fig.patch.set_facecolor("#f4f4f4")
    canvas = FigureCanvasAgg(fig)
    axes = [fig.add_subplot(1, 3, k + 1) for k in range(3)]
    t = np.asarray(times_s, float)
    for ax, title in zip(axes, ("joint angles (deg)", "joint translations (mm)", "ligament lengths (mm)")):
        ax.tick_params(labelsize=7)
        ax.grid(alpha=0.3)
        ax.set_title(title, fontsize=8)
        ax.set_xlabel("time (s)", fontsize=7)
    if kinematics is None:
        for ax in axes[:2]:
            ax.text(0.5, 0.5, textwrap.fill(reasons.get("kinematics", ""), 40), ha="center", va="center",
                    transform=ax.transAxes, fontsize=8)
    else:
        for k, (_, lab) in enumerate(JC_LABELS):
            (axes[0] if k < 3 else axes[1]).plot(t, kinematics[:, k], ".-", lw=1, ms=3, label=lab)
        axes[0].legend(fontsize=6, loc="best")
        axes[1].legend(fontsize=6, loc="best")
    if ligaments is None:
        axes[2].text(0.5, 0.5, textwrap.fill(reasons.get("ligaments", ""), 40), ha="center", va="center",
                     transform=axes[2].transAxes, fontsize=8)
    else:
        for k, v in ligaments.items():
            axes[2].plot(t, v, ".-", lw=1, ms=3, label=k)
        axes[2].legend(fontsize=6, loc="best")
    lo, hi = (float(t[0]), float(t[-1])) if len(t) else (0.0, 1.0)
    pad = 0.02 * (hi - lo) if hi > lo else 0.5
    for ax in axes:
        ax.set_xlim(lo - pad, hi + pad)
    try:
        fig.tight_layout(pad=0.4)
    except Exception:  # noqa: BLE001 - a cramped layout is still a layout
        pass
    canvas.draw()
    img = np.asarray(canvas.buffer_rgba()).copy()
    boxes = []
    for ax in axes:
        bb = ax.get_window_extent()           # display pixels, origin bottom-left
        x0, x1 = ax.get_xlim()
        boxes.append((float(bb.x0), float(bb.x1), float(H - bb.y1), float(H - bb.y0), float(x0), float(x1)))
    return img, boxes


class _PlotImage(QWidget):
    """The plots' image (drawn in a worker) with the current-instant cursor painted over it."""

    def __init__(self, parent=None):
        super().__init__(parent)
        self.qimage: QImage | None = None
        self.boxes: list = []
        self.cursor_s: float | None = None
        self.setMinimumHeight(110)
        self.setSizePolicy(QSizePolicy.Expanding, QSizePolicy.Expanding)

    def paintEvent(self, ev):
        p = QPainter(self)
        p.fillRect(self.rect(), QColor(244, 244, 244))
        if self.qimage is None:
            return
        # drawn 1:1 (the worker draws at this widget's size; after a resize, until it has redrawn, the
        # image is clipped or padded rather than rescaled: a scaled draw costs tens of ms per cursor move)
        r = ev.rect()
        p.drawImage(r, self.qimage, r)
        if self.cursor_s is None:
            return
        pen = QPen(QColor(0, 0, 0, 160))
        pen.setWidth(1)
        p.setPen(pen)
        for x in self.cursor_xs():
            for x0, x1, y0, y1, t0, t1 in self.boxes:
                if x0 - 1 <= x <= x1 + 1:
                    p.drawLine(QPointF(x, y0), QPointF(x, y1))

    def cursor_xs(self) -> list[float]:
        """Image x (px) of the cursor in each plot."""
        if self.cursor_s is None:
            return []
        return [x0 + (self.cursor_s - t0) / (t1 - t0) * (x1 - x0) for x0, x1, y0, y1, t0, t1 in self.boxes if t1 > t0]

    def set_cursor(self, t_s: float) -> None:
        """Move the cursor: repaint the strips under the old and the new lines only."""
        old = self.cursor_xs()
        self.cursor_s = float(t_s)
        for x in old + self.cursor_xs():
            self.update(int(x) - 2, 0, 5, self.height())


class PlotsView(QWidget):
    """Kinematics and ligament plots. The curves are computed in the GUI thread (milliseconds) and drawn
    by matplotlib in a worker thread into an image (app.workers); moving the current instant only
    repaints the cursor line over that image, so neither scrubbing nor a run's stream of poses waits
    for matplotlib."""

    def __init__(self, state: SessionState, res: Resources, parent=None):
        super().__init__(parent)
        self.state = state
        self.res = res
        lay = QVBoxLayout(self)
        lay.setContentsMargins(2, 2, 2, 2)
        lay.setSpacing(1)
        self.canvas = _PlotImage()
        lay.addWidget(self.canvas, 1)
        self.current = QLabel()
        self.current.setStyleSheet("font-family: monospace; font-size: 8pt;")
        lay.addWidget(self.current)
        self.note = QLabel()
        self.note.setWordWrap(True)
        lay.addWidget(self.note)
        self.kinematics = None
        self.ligaments = None
        self.draw_count = 0
        self._reasons: dict = {}
        self._worker = None
        self._again = False
        self._detached = False
        self._timer = QTimer(self)
        self._timer.setSingleShot(True)
        self._timer.setInterval(300)
        self._timer.timeout.connect(self.recompute)
        self._resize_timer = QTimer(self)
        self._resize_timer.setSingleShot(True)
        self._resize_timer.setInterval(150)
        self._resize_timer.timeout.connect(self.redraw)
        state.poses_changed.connect(self._poses_changed)
        state.current_changed.connect(self._move_marker)
        self.recompute()

    @property
    def cursor_time_s(self) -> float | None:
        """Time of the cursor line drawn over the plots (the current instant's)."""
        return self.canvas.cursor_s

    def detach(self):
        self._detached = True
        self._timer.stop()
        self._resize_timer.stop()
        self.state.poses_changed.disconnect(self._poses_changed)
        self.state.current_changed.disconnect(self._move_marker)
        if self._worker is not None:
            self._worker.wait(30000)
            self._worker = None

    def _poses_changed(self, *a):
        self._timer.start()

    def recompute(self):
        """Recompute the curves (GUI thread, cheap) and redraw them in the background."""
        st = self.state
        notes = []
        self._reasons = {}
        r = kinematics_reason(st, self.res)
        if r:
            notes.append(f"no kinematics: {r}")
            self._reasons["kinematics"] = r
            self.kinematics = None
        else:
            try:
                self.kinematics = compute_kinematics(st, self.res)
            except Exception as exc:  # noqa: BLE001 - a plot never takes the window down
                self.kinematics = None
                notes.append(f"kinematics: {type(exc).__name__}: {exc}")
                self._reasons["kinematics"] = str(exc)
        rl = ligaments_reason(st, self.res)
        if rl:
            notes.append(f"no ligament lengths: {rl}")
            self._reasons["ligaments"] = rl
            self.ligaments = None
        else:
            try:
                self.ligaments = compute_ligaments(st, self.res)
            except Exception as exc:  # noqa: BLE001
                self.ligaments = None
                notes.append(f"ligaments: {type(exc).__name__}: {exc}")
                self._reasons["ligaments"] = str(exc)
        self.note.setText("\n".join(notes))
        self.note.setVisible(bool(notes))
        self._move_marker(st.current_index)
        self.redraw()

    def redraw(self):
        """Draw the current curves in a worker thread (one at a time; the latest request wins)."""
        if self._detached:
            return
        if self._worker is not None and self._worker.running:
            self._again = True
            return
        from app.workers import GeneratorWorker
        args = (self.state.times_s.copy(), None if self.kinematics is None else self.kinematics.copy(),
                None if self.ligaments is None else {k: v.copy() for k, v in self.ligaments.items()},
                dict(self._reasons), max(self.canvas.width(), 400), max(self.canvas.height(), 120))

        def job():
            yield draw_plots(*args)
        got = {}
        w = GeneratorWorker(job, self)
        w.yielded.connect(lambda res: got.setdefault("img", res))
        w.failed.connect(lambda msg: self.note.setText(f"plots: {msg}"))
        w.finished.connect(lambda _c: self._drawn(got))
        w.finished.connect(w.deleteLater)
        self._worker = w
        w.start()

    def _drawn(self, got: dict):
        self._worker = None
        if "img" in got and not self._detached:
            img, boxes = got["img"]
            H, W = img.shape[:2]
            self._img_buf = np.ascontiguousarray(img)
            self.canvas.qimage = QImage(self._img_buf.data, W, H, 4 * W, QImage.Format_RGBA8888)
            self.canvas.boxes = boxes
            self.canvas.update()
            self.draw_count += 1
        if self._again and not self._detached:
            self._again = False
            self.redraw()

    def resizeEvent(self, ev):
        super().resizeEvent(ev)
        self._resize_timer.start()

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
        """Move the cursor: a repaint of the image's cursor line, no matplotlib draw."""
        if self.state.n_instants:
            self.canvas.set_cursor(float(self.state.times_s[i]))
        self._current_values(i)
