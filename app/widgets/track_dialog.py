"""The tracking dialog (Register > Track…): instant range, direction, repeat passes, suspects only.

Its :meth:`TrackDialog.options` go to :meth:`app.workers.RegistrationRunner.track_range`.
"""
from __future__ import annotations

from qtpy.QtWidgets import (QCheckBox, QComboBox, QDialog, QDialogButtonBox, QFormLayout, QLabel, QSpinBox,
                            QVBoxLayout)

from app.state import SessionState

__all__ = ["TrackDialog"]


class TrackDialog(QDialog):
    """Ask how to track; pre-filled: from the current instant to the last, forward, one pass."""

    def __init__(self, state: SessionState, parent=None):
        super().__init__(parent)
        self.setWindowTitle("Track")
        n = max(state.n_instants - 1, 0)
        lay = QVBoxLayout(self)
        form = QFormLayout()
        self.first, self.last = QSpinBox(), QSpinBox()
        for sp, v in ((self.first, state.current_index), (self.last, n)):
            sp.setRange(0, n)
            sp.setValue(int(v))
        self.direction = QComboBox()
        self.direction.addItem("forward (first -> last)", "forward")
        self.direction.addItem("backward (last -> first)", "backward")
        self.passes = QSpinBox()
        self.passes.setRange(1, 10)
        self.passes.setValue(1)
        self.passes.setToolTip("Each pass after the first re-registers every instant of the range from its "
                               "pose of the pass before")
        self.suspects = QCheckBox("re-track suspect instants only")
        n_sus = len(state.suspect_indices())
        self.suspects.setToolTip(f"{n_sus} suspect instant(s) now; each is registered again from its pose")
        self.follow = QCheckBox("show each instant as it is tracked")
        self.follow.setChecked(bool(state.view.follow_tracker))
        form.addRow("First instant", self.first)
        form.addRow("Last instant", self.last)
        form.addRow("Direction", self.direction)
        form.addRow("Passes", self.passes)
        form.addRow(self.suspects)
        form.addRow(self.follow)
        lay.addLayout(form)
        note = QLabel("Keyframes (M) keep their hand-set poses; what you edit while it runs is kept.")
        note.setWordWrap(True)
        lay.addWidget(note)
        self.buttons = QDialogButtonBox(QDialogButtonBox.Ok | QDialogButtonBox.Cancel)
        self.buttons.accepted.connect(self.accept)
        self.buttons.rejected.connect(self.reject)
        lay.addWidget(self.buttons)

    def options(self) -> dict:
        """``start``, ``stop``, ``direction``, ``passes``, ``suspects_only``, ``follow``."""
        d = self.direction.currentData()
        a, b = sorted((self.first.value(), self.last.value()))
        start, stop = (a, b) if d == "forward" else (b, a)
        return {"start": start, "stop": stop, "direction": d, "passes": int(self.passes.value()),
                "suspects_only": bool(self.suspects.isChecked()), "follow": bool(self.follow.isChecked())}
