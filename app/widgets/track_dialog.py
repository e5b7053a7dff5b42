"""The tracking dialog (Register > Track…): method, instant range, direction, repeat passes, suspects only.

Its :meth:`TrackDialog.options` go to :meth:`app.workers.RegistrationRunner.track_range`.
"""
from __future__ import annotations

from qtpy.QtWidgets import (QCheckBox, QComboBox, QDialog, QDialogButtonBox, QFormLayout, QLabel, QSpinBox,
                            QVBoxLayout)

from app.state import SessionState

__all__ = ["TrackDialog"]


class TrackDialog(QDialog):
    """Ask how to track; pre-filled: from the current instant to the last, forward, one pass.

    ``method``: the Registration panel's method ('single' | 'aimt'; 'mbmbt', a whole-trial run, becomes
    'single' here); ``aimt_reason``: why AIMT cannot run on this trial (its entry is then disabled).
    """

    def __init__(self, state: SessionState, parent=None, *, method: str = "single", aimt_reason: str | None = None):
        super().__init__(parent)
        self.setWindowTitle("Track")
        n = max(state.n_instants - 1, 0)
        lay = QVBoxLayout(self)
        form = QFormLayout()
        self.method = QComboBox()
        self.method.addItem("single (each bone on its own)", "single")
        self.method.addItem("aimt (interleaved biplane)", "aimt")
        if aimt_reason:
            item = self.method.model().item(1)
            item.setEnabled(False)
            item.setToolTip(aimt_reason)
        elif method == "aimt":
            self.method.setCurrentIndex(1)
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
        form.addRow("Method", self.method)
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
        """``method``, ``start``, ``stop``, ``direction``, ``passes``, ``suspects_only``, ``follow``."""
        d = self.direction.currentData()
        a, b = sorted((self.first.value(), self.last.value()))
        start, stop = (a, b) if d == "forward" else (b, a)
        return {"method": self.method.currentData(), "start": start, "stop": stop, "direction": d, "passes": int(self.passes.value()),
                "suspects_only": bool(self.suspects.isChecked()), "follow": bool(self.follow.isChecked())}
