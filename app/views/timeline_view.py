"""Timeline: frame scrubber with per-instant status, score and keyframes; playback.

Status colours: untracked = grey, automatic = green, edited by hand = blue,
flagged as suspect = red. Keyframes are marked by a yellow triangle, automatic
suspects (:mod:`core.analysis.review`: score drops, pose jumps, low confidence) by an
orange bar above the strip, instants whose confidence figures flag them
(:mod:`core.analysis.confidence`: an ambiguous optimum, or an uncertainty above the
review thresholds) by a violet bar across the bottom of their cell; the score
(mean over bones, 0..1) is drawn as a white line above the status strip.
Click or drag to scrub. The info label's tooltip gives the current instant's
confidence figures and each camera's radiograph polarity as tracking decides it.
"""
from __future__ import annotations

import numpy as np
from qtpy.QtCore import QEvent, QPointF, QRectF, Qt, QTimer
from qtpy.QtGui import QColor, QPainter, QPen, QPolygonF
from qtpy.QtWidgets import QHBoxLayout, QLabel, QPushButton, QSizePolicy, QSpinBox, QWidget

from app.state import InstantStatus, SessionState

__all__ = ["TimelineBar", "TimelineWidget", "STATUS_COLOURS", "LOW_CONFIDENCE_COLOUR"]

#: Colour of the bar marking instants whose confidence figures flag them.
LOW_CONFIDENCE_COLOUR = QColor(170, 90, 255)

STATUS_COLOURS = {
    InstantStatus.UNTRACKED: QColor(90, 90, 90),
    InstantStatus.AUTOMATIC: QColor(60, 170, 80),
    InstantStatus.EDITED: QColor(60, 120, 230),
    InstantStatus.FLAGGED: QColor(220, 50, 50),
    InstantStatus.INTERPOLATED: QColor(120, 110, 150),
}


class TimelineBar(QWidget):
    """The painted strip (one cell per instant)."""

    def __init__(self, state: SessionState, parent=None):
        super().__init__(parent)
        self.state = state
        self.setMinimumHeight(46)
        self.setSizePolicy(QSizePolicy.Expanding, QSizePolicy.Fixed)
        self.setToolTip("Timeline: grey untracked, grey-violet interpolated, green automatic, blue edited by hand, "
                        "red flagged; "
                        "yellow = keyframe; orange = automatic suspect (N / Shift+N jump to it); violet = low "
                        "confidence (ambiguous optimum or large uncertainty); lines = each bone's score, in its "
                        "colour. "
                        "Click or drag to scrub.")
        for sig in self._signals():
            sig.connect(self._changed)

    def _signals(self):
        st = self.state
        return (st.current_changed, st.status_changed, st.keyframes_changed, st.poses_changed,
                st.suspects_changed, st.confidence_changed)

    def detach(self):
        for sig in self._signals():
            sig.disconnect(self._changed)

    def _changed(self, *a):
        self.update()

    def _x(self, i: float) -> float:
        n = max(self.state.n_instants, 1)
        return 4 + (self.width() - 8) * (i + 0.5) / n

    def index_at(self, x: float) -> int:
        n = max(self.state.n_instants, 1)
        return int(np.clip(np.floor((x - 4) / max(self.width() - 8, 1) * n), 0, n - 1))

    def paintEvent(self, ev):
        st = self.state
        n = st.n_instants
        p = QPainter(self)
        p.fillRect(self.rect(), QColor(35, 35, 35))
        if n == 0:
            return
        W = self.width() - 8
        cw = W / n
        status = st.instant_statuses()
        y0, hs = 26, 14
        for i in range(n):
            x = 4 + i * cw
            p.fillRect(QRectF(x, y0, max(cw - (1 if cw > 4 else 0), 1), hs), STATUS_COLOURS[InstantStatus(int(status[i]))])
        # one score strip per bone (0..1 over 2..22 px), in the bone's colour
        for b in st.bone_names:
            sc = st.scores[b]
            pen = QPen(QColor(*st.colours_rgb[b]))
            pen.setWidthF(1.5)
            p.setPen(pen)
            prev = None
            for i in range(n):
                if np.isfinite(sc[i]):
                    pt = QPointF(self._x(i), 22 - 20 * float(np.clip(sc[i], 0, 1)))
                    if prev is not None:
                        p.drawLine(prev, pt)
                    else:
                        p.drawPoint(pt)
                    prev = pt
                else:
                    prev = None
        # low confidence: violet bars across the bottom of the status cells
        p.setPen(Qt.NoPen)
        for k in np.flatnonzero(st.confidence_flags()):
            p.fillRect(QRectF(4 + k * cw, y0 + hs - 4, max(cw - (1 if cw > 4 else 0), 2), 4), LOW_CONFIDENCE_COLOUR)
        # automatic suspects: orange bars just above the status strip
        p.setPen(Qt.NoPen)
        for k in st.suspect_indices():
            p.fillRect(QRectF(4 + k * cw, y0 - 4, max(cw - (1 if cw > 4 else 0), 2), 3), QColor(255, 150, 30))
        # keyframes
        p.setPen(Qt.NoPen)
        p.setBrush(QColor(250, 210, 40))
        for k in st.keyframes:
            x = self._x(k)
            p.drawPolygon(QPolygonF([QPointF(x - 4, y0 + hs + 6), QPointF(x + 4, y0 + hs + 6), QPointF(x, y0 + hs)]))
        # cursor
        x = self._x(st.current_index)
        pen = QPen(QColor(255, 255, 255))
        pen.setWidth(2)
        p.setPen(pen)
        p.drawLine(QPointF(x, 0), QPointF(x, self.height()))

    def mousePressEvent(self, ev):
        self.state.set_current(self.index_at(ev.position().x() if hasattr(ev, "position") else ev.x()))

    def mouseMoveEvent(self, ev):
        if ev.buttons() & Qt.LeftButton:
            self.state.set_current(self.index_at(ev.position().x() if hasattr(ev, "position") else ev.x()))


class TimelineWidget(QWidget):
    """Scrubber + play/pause + instant spin box + info label."""

    def __init__(self, state: SessionState, parent=None):
        super().__init__(parent)
        self.state = state
        lay = QHBoxLayout(self)
        lay.setContentsMargins(4, 2, 4, 2)
        self.play_button = QPushButton("▶")
        self.play_button.setToolTip("Play / pause (Space)")
        self.play_button.setCheckable(True)
        self.play_button.setFixedWidth(36)
        self.play_button.toggled.connect(self._toggle_play)
        self.spin = QSpinBox()
        self.spin.setRange(0, max(state.n_instants - 1, 0))
        self.spin.setToolTip("Current instant")
        self.spin.valueChanged.connect(state.set_current)
        self.bar = TimelineBar(state)
        self.info = QLabel()
        self.info.setMinimumWidth(230)
        lay.addWidget(self.play_button)
        lay.addWidget(self.spin)
        lay.addWidget(self.bar, 1)
        lay.addWidget(self.info)
        self.timer = QTimer(self)
        rate = 1.0 / np.median(np.diff(state.times_s)) if state.n_instants > 1 else 10.0
        self.timer.setInterval(int(np.clip(1000.0 / rate, 40, 500)))
        self.timer.timeout.connect(self._tick)
        state.current_changed.connect(self._sync)
        state.status_changed.connect(self._sync)
        state.confidence_changed.connect(self._sync)
        self._polarity_text: str | None = None
        self.info.installEventFilter(self)
        self._sync()

    def detach(self):
        self.timer.stop()
        self.bar.detach()
        self.state.current_changed.disconnect(self._sync)
        self.state.status_changed.disconnect(self._sync)
        self.state.confidence_changed.disconnect(self._sync)

    def polarity_text(self) -> str:
        """Each camera's radiograph polarity as tracking decides it with ``polarity = "auto"`` (computed once)."""
        if self._polarity_text is None:
            trial = self.state.trial
            lines = []
            if trial is not None and hasattr(trial, "frames"):
                from core.registration.similarity import decide_sequence_polarity
                for cam in self.state.camera_names:
                    try:
                        lines.append(f"{cam}: {decide_sequence_polarity(trial.frames(cam)).text()}")
                    except Exception as exc:  # noqa: BLE001 - a tooltip never stops the GUI
                        lines.append(f"{cam}: polarity not decided ({str(exc).splitlines()[0]})")
            head = "radiograph polarity (tracking.polarity = auto):\n"
            self._polarity_text = (head + "\n".join(lines)) if lines else ""
        return self._polarity_text

    def _sync(self, *a):
        st = self.state
        i = st.current_index
        if self.spin.value() != i:
            self.spin.blockSignals(True)
            self.spin.setValue(i)
            self.spin.blockSignals(False)
        sc = st.instant_scores()[i] if st.n_instants else np.nan
        status = InstantStatus(st.instant_status(i)).name.lower() if st.n_instants else "-"
        key = "  keyframe" if i in st.keyframes else ""
        low = "  low confidence" if st.n_instants and st.confidence_flags()[i] else ""
        self.info.setText(f"{i + 1}/{st.n_instants}  t={st.times_s[i]:.3f} s  {status}"
                          f"  score {'-' if not np.isfinite(sc) else f'{sc:.3f}'}{key}{low}")
        self.info.setToolTip(self.info_tooltip(with_polarity=self._polarity_text is not None))

    def info_tooltip(self, *, with_polarity: bool = True) -> str:
        """The info label's tooltip: the current instant's confidence figures and the cameras' polarity."""
        st = self.state
        i = st.current_index
        conf = st.confidence_text(i) if st.n_instants else ""
        tip = [f"confidence of instant {i}:\n{conf}" if conf else f"instant {i}: no confidence figures (track it)"]
        pol = self.polarity_text() if with_polarity else ""
        if pol:
            tip.append(pol)
        return "\n\n".join(tip)

    def eventFilter(self, obj, ev):
        if obj is self.info and ev.type() == QEvent.ToolTip:     # the polarity is read on first hover only
            self.info.setToolTip(self.info_tooltip())
        return super().eventFilter(obj, ev)

    def toggle_play(self):
        self.play_button.toggle()

    def _toggle_play(self, on: bool):
        self.play_button.setText("⏸" if on else "▶")
        if on:
            self.timer.start()
        else:
            self.timer.stop()

    def _tick(self):
        st = self.state
        st.set_current((st.current_index + 1) % max(st.n_instants, 1))
