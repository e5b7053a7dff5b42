"""The dialog that asks what an Autoscoper ``.cfg`` lacks: side, frame rate, frame numbering,
which volume is the femur and which the tibia, and the rescale to HU.

Pre-filled from the cfg's own sidecar (``NAME.kneetrack.toml``) when there is one; its
:meth:`CfgOptionsDialog.answers` are sidecar keys, given to the same core function the CLI's
``--side/--frame-rate/--femur/--tibia/--rescale`` go to (:func:`core.io.autoscoper_cfg.effective_cfg_options`).
"""
from __future__ import annotations

from qtpy.QtWidgets import (QCheckBox, QComboBox, QDialog, QDialogButtonBox, QDoubleSpinBox, QFormLayout,
                            QHBoxLayout, QLabel, QVBoxLayout, QWidget)

__all__ = ["CfgOptionsDialog"]

_NONE = "(none)"


class CfgOptionsDialog(QDialog):
    """Ask the options of one cfg. ``questions``: :meth:`app.logic.Workspace.cfg_questions`."""

    def __init__(self, questions: dict, parent=None):
        super().__init__(parent)
        self.setWindowTitle(f"Open {questions['cfg'].name}: what the cfg does not say")
        opts = questions.get("options") or {}
        vols = list(questions.get("volumes") or [])
        lay = QVBoxLayout(self)
        note = QLabel("An Autoscoper .cfg gives cameras and volumes only. Say which knee it is, the frame "
                      "rate, and which volume is the femur and which the tibia (the knee model needs "
                      "both); the answers are kept as a sidecar, as `kneetrack gui --side ...` keeps them.")
        note.setWordWrap(True)
        lay.addWidget(note)
        form = QFormLayout()
        self.side = QComboBox()
        self.side.addItems(["right", "left"])
        self.side.setCurrentText(opts.get("side", "right"))
        self.frame_rate = QDoubleSpinBox()
        self.frame_rate.setRange(0.1, 100000.0)
        self.frame_rate.setDecimals(3)
        self.frame_rate.setSuffix(" Hz")
        self.frame_rate.setValue(float(opts.get("frame_rate_hz", 30.0)))
        self.frame_numbers = QComboBox()
        self.frame_numbers.addItem("from the file names (NAME.0138.tif: frame 138)", "names")
        self.frame_numbers.addItem("in name order (0, 1, 2, ...)", "order")
        fn = opts.get("frame_numbers", "names")
        self.frame_numbers.setCurrentIndex(0 if (fn if isinstance(fn, str) else fn[0]) == "names" else 1)
        self.femur, self.tibia = QComboBox(), QComboBox()
        for box, role in ((self.femur, "femur"), (self.tibia, "tibia")):
            box.addItem(_NONE, None)
            for k, v in enumerate(vols):
                box.addItem(f"{k + 1}: {v}", k + 1)
            cur = opts.get(role)
            if isinstance(cur, int) and 1 <= cur <= len(vols):
                box.setCurrentIndex(cur)
            elif isinstance(cur, str):
                for k, v in enumerate(vols):
                    if cur in (v, v.rsplit(".", 1)[0]) or (cur.isdigit() and int(cur) == k + 1):
                        box.setCurrentIndex(k + 1)
        self.rescale = QCheckBox("rescale stored values to HU")
        self.slope, self.intercept = QDoubleSpinBox(), QDoubleSpinBox()
        for sp, lo, hi, v in ((self.slope, -1000.0, 1000.0, opts.get("rescale_slope", 1.0)),
                              (self.intercept, -100000.0, 100000.0, opts.get("rescale_intercept", -1024.0))):
            sp.setRange(lo, hi)
            sp.setDecimals(4)
            sp.setValue(float(v))
        self.rescale.setChecked("rescale_slope" in opts or "rescale_intercept" in opts)
        row = QWidget()
        rl = QHBoxLayout(row)
        rl.setContentsMargins(0, 0, 0, 0)
        rl.addWidget(QLabel("HU ="))
        rl.addWidget(self.slope)
        rl.addWidget(QLabel("× value +"))
        rl.addWidget(self.intercept)
        form.addRow("Knee (side)", self.side)
        form.addRow("Frame rate", self.frame_rate)
        form.addRow("Frame times", self.frame_numbers)
        form.addRow("Femur volume", self.femur)
        form.addRow("Tibia volume", self.tibia)
        form.addRow(self.rescale)
        form.addRow("Rescale", row)
        lay.addLayout(form)
        self.buttons = QDialogButtonBox(QDialogButtonBox.Ok | QDialogButtonBox.Cancel)
        self.buttons.accepted.connect(self.accept)
        self.buttons.rejected.connect(self.reject)
        lay.addWidget(self.buttons)

    def answers(self) -> dict:
        """Sidecar keys of the answers (``side``, ``frame_rate_hz``, ``frame_numbers``, ``femur``, ``tibia``,
        ``rescale_slope``, ``rescale_intercept``)."""
        out = {"side": self.side.currentText(), "frame_rate_hz": float(self.frame_rate.value()),
               "frame_numbers": self.frame_numbers.currentData()}
        for role, box in (("femur", self.femur), ("tibia", self.tibia)):
            if box.currentData() is not None:
                out[role] = int(box.currentData())
        if self.rescale.isChecked():
            out["rescale_slope"] = float(self.slope.value())
            out["rescale_intercept"] = float(self.intercept.value())
        return out
