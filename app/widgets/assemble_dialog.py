"""File ▸ Assemble trial from files: calibrations, radiograph folders or videos,
CT volumes and meshes -> a ``trial.toml`` (core.io.trial.write_trial_toml),
which is then validated by loading it (core.io.trial.load_trial)."""
from __future__ import annotations

from pathlib import Path

from qtpy.QtWidgets import (QComboBox, QDialog, QDialogButtonBox, QDoubleSpinBox, QFileDialog, QFormLayout,
                            QGridLayout, QGroupBox, QHBoxLayout, QLabel, QLineEdit, QPushButton, QVBoxLayout,
                            QWidget)

from core.errors import InputError

__all__ = ["AssembleTrialDialog"]


class _PathEdit(QWidget):
    def __init__(self, kind: str, filt: str = "", parent=None):
        super().__init__(parent)
        self.kind, self.filt = kind, filt
        lay = QHBoxLayout(self)
        lay.setContentsMargins(0, 0, 0, 0)
        self.edit = QLineEdit()
        b = QPushButton("…")
        b.setFixedWidth(28)
        b.clicked.connect(self._browse)
        lay.addWidget(self.edit, 1)
        lay.addWidget(b)

    def _browse(self):
        if self.kind == "dir":
            p = QFileDialog.getExistingDirectory(self, "Choose a folder")
        elif self.kind == "save":
            p, _ = QFileDialog.getSaveFileName(self, "trial.toml", "trial.toml", "trial.toml (*.toml)")
        elif self.kind == "frames":
            p = QFileDialog.getExistingDirectory(self, "Radiograph folder (Cancel to pick a video file)")
            if not p:
                p, _ = QFileDialog.getOpenFileName(self, "Radiograph video", "", "Video (*.avi *.mp4 *.mov *.cine)")
        else:
            p, _ = QFileDialog.getOpenFileName(self, "Choose a file", "", self.filt)
        if p:
            self.edit.setText(p)

    def text(self) -> str:
        return self.edit.text().strip()

    def setText(self, s) -> None:
        self.edit.setText(str(s))


class AssembleTrialDialog(QDialog):
    """Up to two cameras and two bones (femur, tibia by default)."""

    def __init__(self, parent=None, n_cameras: int = 2, n_bones: int = 2):
        super().__init__(parent)
        self.setWindowTitle("Assemble a trial from files")
        lay = QVBoxLayout(self)
        top = QFormLayout()
        self.out = _PathEdit("save")
        self.name = QLineEdit("trial")
        self.side = QComboBox()
        self.side.addItems(["right", "left"])
        top.addRow("trial.toml to write", self.out)
        top.addRow("Name", self.name)
        top.addRow("Imaged knee", self.side)
        lay.addLayout(top)
        self.cameras = []
        g = QGroupBox("Cameras (leave the second empty for single-plane)")
        gl = QGridLayout(g)
        for k, h in enumerate(["name", "calibration (MayaCam .txt/.csv)", "frames (folder or video)", "rate (Hz)",
                               "first frame (s)"]):
            gl.addWidget(QLabel(h), 0, k)
        for i in range(n_cameras):
            row = dict(name=QLineEdit(f"cam{i + 1}"), calibration=_PathEdit("file", "MayaCam (*.txt *.csv)"),
                       frames=_PathEdit("frames"), rate=QDoubleSpinBox(), t0=QDoubleSpinBox())
            row["rate"].setRange(0.1, 100000.0)
            row["rate"].setValue(30.0)
            row["t0"].setDecimals(6)
            row["t0"].setRange(-1e6, 1e6)
            for k, key in enumerate(["name", "calibration", "frames", "rate", "t0"]):
                gl.addWidget(row[key], i + 1, k)
            self.cameras.append(row)
        lay.addWidget(g)
        self.bones = []
        g2 = QGroupBox("Bones (CT volume in HU and a mesh in the same frame, mm)")
        gl2 = QGridLayout(g2)
        for k, h in enumerate(["name", "volume (.nii.gz/.nrrd/.mha/DICOM)", "mesh (.stl/.ply/.obj)"]):
            gl2.addWidget(QLabel(h), 0, k)
        for i in range(n_bones):
            row = dict(name=QLineEdit(["femur", "tibia"][i] if i < 2 else f"bone{i + 1}"),
                       volume=_PathEdit("file", "Volumes (*.nii *.nii.gz *.nrrd *.mha *.mhd *.tif *.tiff *.dcm)"),
                       mesh=_PathEdit("file", "Meshes (*.stl *.ply *.obj)"))
            for k, key in enumerate(["name", "volume", "mesh"]):
                gl2.addWidget(row[key], i + 1, k)
            self.bones.append(row)
        lay.addWidget(g2)
        self.message = QLabel()
        self.message.setStyleSheet("color: #b00;")
        self.message.setWordWrap(True)
        lay.addWidget(self.message)
        bb = QDialogButtonBox(QDialogButtonBox.Ok | QDialogButtonBox.Cancel)
        bb.accepted.connect(self._accept)
        bb.rejected.connect(self.reject)
        lay.addWidget(bb)
        self.written: Path | None = None
        self.overwrite = False

    def spec(self) -> dict:
        """The write_trial_toml arguments from the fields (InputError when incomplete)."""
        out = self.out.text()
        if not out:
            raise InputError("choose where to write trial.toml")
        cams = []
        for r in self.cameras:
            cal, fr = r["calibration"].text(), r["frames"].text()
            if not cal and not fr:
                continue
            if not cal or not fr:
                raise InputError(f"camera {r['name'].text()}: give both a calibration and the frames")
            cams.append({"name": r["name"].text().strip(), "calibration": cal, "frames": fr,
                         "frame_rate_hz": float(r["rate"].value()), "first_frame_time_s": float(r["t0"].value())})
        if not cams:
            raise InputError("give at least one camera (calibration and frames)")
        bones = []
        for r in self.bones:
            vol, mesh = r["volume"].text(), r["mesh"].text()
            if not vol and not mesh:
                continue
            if not vol or not mesh:
                raise InputError(f"bone {r['name'].text()}: give both a volume and a mesh")
            bones.append({"name": r["name"].text().strip(), "volume": vol, "mesh": mesh})
        return {"path": out, "name": self.name.text().strip() or "trial", "side": self.side.currentText(),
                "cameras": cams, "bones": bones}

    def write(self) -> Path:
        """Write and validate the trial; returns the trial.toml path."""
        from core.io.trial import load_trial, write_trial_toml
        d = self.spec()
        try:
            p = write_trial_toml(d["path"], d["name"], d["side"], d["cameras"], d["bones"], overwrite=self.overwrite)
        except InputError:
            raise
        except ValueError as exc:
            raise InputError(str(exc)) from None
        try:
            load_trial(p)  # InputError naming the bad file
        except InputError:
            if not self.overwrite:
                Path(p).unlink(missing_ok=True)  # leave no invalid trial behind
            raise
        self.written = Path(p)
        return self.written

    def _accept(self):
        try:
            out = Path(self.out.text()) if self.out.text() else None
            if out is not None:
                target = out / "trial.toml" if out.is_dir() else out
                if target.exists() and not self.overwrite:
                    from qtpy.QtWidgets import QMessageBox
                    if QMessageBox.question(self, "Overwrite?", f"{target} exists. Replace it?") != QMessageBox.Yes:
                        return
                    self.overwrite = True
            self.write()
        except InputError as exc:
            self.message.setText(str(exc).splitlines()[0])
            return
        self.accept()
