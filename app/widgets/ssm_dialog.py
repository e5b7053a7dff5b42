"""Reconstruct a bone from static biplane pairs with a shape model (``kneetrack ssm reconstruct`` in a dialog).

Pick the static-pairs trial, the model, the bone, the number of pairs, the initial-guess
folder and the output folder; Run starts :func:`core.ssm.reconstruct.reconstruct` in the
background (:class:`app.workers.GeneratorWorker`, cancel through a
:class:`core.cancel.CancelToken`), the progress bar follows its evaluations, and the result's
DRR (its voxelised pseudo-CT rendered by the project's DRR) is overlaid in colour on every
image of every pair. Save writes the outputs (:func:`core.ssm.static_trial.write_reconstruction`);
"Add to trial…" appends the ``[[bones]]`` entry to a trial.toml, so that trial tracks with the
reconstructed bone.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from qtpy.QtCore import QTimer
from qtpy.QtGui import QImage, QPixmap
from qtpy.QtWidgets import (QComboBox, QDialog, QFileDialog, QFormLayout, QGridLayout, QHBoxLayout, QLabel,
                            QLineEdit, QMessageBox, QProgressBar, QPushButton, QSpinBox, QVBoxLayout, QWidget)

from app.workers import GeneratorWorker
from core.cancel import CancelToken
from core.errors import InputError
from core.io.atomic import atomic_write_text

__all__ = ["SsmDialog", "overlay_rgb", "append_bone_to_trial"]


def overlay_rgb(image: np.ndarray, drr: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8: the radiograph in grey with the DRR's bone tinted orange."""
    im = np.asarray(image, np.float32)
    lo, hi = np.percentile(im, [1, 99])
    g = np.clip((im - lo) / max(hi - lo, 1e-6), 0, 1)
    a = np.clip(np.asarray(drr, np.float32) / max(float(drr.max()), 1e-6), 0, 1) * 0.6
    rgb = np.stack([g * (1 - a) + a, g * (1 - a) + 0.55 * a, g * (1 - a)], axis=2)
    return np.ascontiguousarray((rgb * 255).astype(np.uint8))


def append_bone_to_trial(trial_toml, bone: str, volume, mesh) -> None:
    """Append a ``[[bones]]`` entry (absolute paths) to a trial.toml, atomically; InputError if the bone exists."""
    import tomllib

    p = Path(trial_toml)
    if not p.is_file():
        raise InputError(f"{p}: trial.toml not found")
    text = p.read_text(encoding="utf-8")
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"{p}: invalid TOML ({exc})") from None
    if any(b.get("name") == bone for b in doc.get("bones", [])):
        raise InputError(f"{p}: the trial already has a {bone!r} bone")
    entry = (f'\n[[bones]]\nname = "{bone}"\nvolume = "{Path(volume).resolve().as_posix()}"\n'
             f'mesh = "{Path(mesh).resolve().as_posix()}"\n')
    atomic_write_text(p, text.rstrip("\n") + "\n" + entry, overwrite=True)


class SsmDialog(QDialog):
    """The SSM reconstruction dialog (module docstring). ``result`` holds the last ReconResult."""

    def __init__(self, parent: QWidget | None = None, *, trial_path: str = "", target_trial: str = ""):
        super().__init__(parent)
        self.setWindowTitle("Reconstruct bone from X-ray pairs (SSM)")
        self.result = None
        self.pairs = None
        self.model = None
        self.trial = None
        self.beads = None
        self.target_trial = target_trial
        self._worker = None
        self._token = None
        self._latest = None
        self._budget = 1
        lay = QVBoxLayout(self)
        form = QFormLayout()
        self.trial_edit = self._path_row(form, "Static pairs trial", trial_path, folder=False, filt="trial.toml (*.toml)")
        self.model_edit = self._path_row(form, "Shape model", "", folder=False, filt="Shape model (*.npz)")
        self.bone_combo = QComboBox()
        self.bone_combo.addItems(["femur", "tibia"])
        form.addRow("Bone", self.bone_combo)
        self.pairs_spin = QSpinBox()
        self.pairs_spin.setRange(1, 3)
        self.pairs_spin.setValue(2)
        form.addRow("Pairs", self.pairs_spin)
        self.init_edit = self._path_row(form, "Initial guess folder", "", folder=True)
        self.out_edit = self._path_row(form, "Output folder", "", folder=True)
        self.optimizer_combo = QComboBox()
        self.optimizer_combo.addItems(["cmaes", "ga"])
        form.addRow("Optimiser", self.optimizer_combo)
        self.evals_spin = QSpinBox()
        self.evals_spin.setRange(50, 20000)
        self.evals_spin.setValue(2400)
        form.addRow("Phase-1 evaluations", self.evals_spin)
        lay.addLayout(form)
        self.progress = QProgressBar()
        self.status = QLabel("")
        lay.addWidget(self.progress)
        lay.addWidget(self.status)
        self.grid = QGridLayout()
        lay.addLayout(self.grid)
        row = QHBoxLayout()
        self.run_btn = QPushButton("Run")
        self.cancel_btn = QPushButton("Cancel")
        self.save_btn = QPushButton("Save")
        self.add_btn = QPushButton("Add to trial…")
        close = QPushButton("Close")
        for b in (self.run_btn, self.cancel_btn, self.save_btn, self.add_btn, close):
            row.addWidget(b)
        lay.addLayout(row)
        self.run_btn.clicked.connect(self.run)
        self.cancel_btn.clicked.connect(self.cancel)
        self.save_btn.clicked.connect(self.save)
        self.add_btn.clicked.connect(self.add_to_trial)
        close.clicked.connect(self.reject)
        self.saved_paths = None
        self._timer = QTimer(self)
        self._timer.setInterval(200)
        self._timer.timeout.connect(self._poll)
        self._update_buttons()

    # ------------------------------------------------------------------ widgets
    def _path_row(self, form, label, value, *, folder: bool, filt: str = "") -> QLineEdit:
        edit = QLineEdit(value)
        btn = QPushButton("…")
        w = QWidget()
        h = QHBoxLayout(w)
        h.setContentsMargins(0, 0, 0, 0)
        h.addWidget(edit)
        h.addWidget(btn)

        def browse():
            p = QFileDialog.getExistingDirectory(self, label) if folder else \
                QFileDialog.getOpenFileName(self, label, "", filt)[0]
            if p:
                edit.setText(p)
        btn.clicked.connect(browse)
        form.addRow(label, w)
        return edit

    def _update_buttons(self):
        running = self._worker is not None and self._worker.running
        self.run_btn.setEnabled(not running)
        self.cancel_btn.setEnabled(running)
        self.save_btn.setEnabled(self.result is not None and not running)
        self.add_btn.setEnabled(self.saved_paths is not None and not running)

    def _error(self, msg: str):
        self.status.setText(f"error: {msg}")

    # ------------------------------------------------------------------ run
    def prepare(self):
        """Read the inputs (all checks before the long work); InputError with one line on bad input."""
        from core.io.trial import load_trial
        from core.ssm.model import load_model
        from core.ssm.static_trial import load_static_pairs, read_init_pose

        self.model = load_model(self.model_edit.text())
        bone = self.bone_combo.currentText()
        if self.model.bone != bone:
            raise InputError(f"{self.model_edit.text()}: a {self.model.bone} model, but the bone is {bone}")
        self.trial = load_trial(self.trial_edit.text())
        T0 = read_init_pose(self.init_edit.text(), bone)
        self.pairs, self.beads = load_static_pairs(self.trial, self.pairs_spin.value())
        return T0

    def run(self):
        from core.ssm.reconstruct import ReconOptions, reconstruct

        try:
            T0 = self.prepare()
        except InputError as exc:
            self._error(str(exc))
            return
        opts = ReconOptions(optimizer=self.optimizer_combo.currentText(), phase1_evals=self.evals_spin.value())
        self._budget = opts.phase1_evals + (opts.phase2_evals if self.model.n_modes > opts.phase1_modes else 0)
        self.progress.setRange(0, self._budget)
        self.progress.setValue(0)
        self._token = CancelToken()
        model, pairs, side, token = self.model, self.pairs, self.trial.side, self._token

        def gen():
            def progress(p):
                self._latest = p          # read by the GUI thread's timer (a reference swap)
            yield reconstruct(model, pairs, T0, options=opts, side=side, progress=progress, cancel=token)

        self.result = None
        self._worker = GeneratorWorker(gen, self, token=self._token)
        self._worker.yielded.connect(self._on_result)
        self._worker.failed.connect(self._error)
        self._worker.finished.connect(self._on_finished)
        self.status.setText("reconstructing…")
        self._worker.start()
        self._timer.start()
        self._update_buttons()

    def cancel(self):
        if self._worker is not None:
            self._worker.cancel()
            self.status.setText("cancelling…")

    def _poll(self):
        p = self._latest
        if p is not None:
            self.progress.setValue(min(int(p.n_evals), self._budget))
            self.status.setText(f"phase {p.phase}: {p.n_evals} evaluations, cost {p.best_cost:.4f}")

    def _on_result(self, res):
        self.result = res
        self.show_overlays()

    def _on_finished(self, cancelled: bool):
        self._timer.stop()
        self._poll()
        if self.result is not None:
            r = self.result
            self.status.setText(("cancelled: best so far, " if r.cancelled else "done: ")
                                + f"cost {r.cost:.4f}, {r.n_evals} evaluations, {r.time_s:.1f} s")
        self._update_buttons()

    def wait(self, ms: int = 600000) -> bool:
        return self._worker.wait(ms) if self._worker is not None else True

    def show_overlays(self):
        """The reconstructed bone's DRR (pseudo-CT, ray-marched) over every image of every pair."""
        from core.render.drr import DrrBone, render_drr
        from core.ssm.pseudo_ct import pseudo_ct_from_mesh

        while self.grid.count():
            w = self.grid.takeAt(0).widget()
            if w is not None:
                w.deleteLater()
        r = self.result
        bone = DrrBone.from_volume(pseudo_ct_from_mesh(r.vertices_model_mm, r.faces))
        self.overlays = []
        for k, pr in enumerate(self.pairs):
            for j, (cam, img) in enumerate(zip(pr.cameras, pr.images)):
                f = min(1.0, 256 / cam.width_px)
                camf = cam.scaled(f)
                import cv2
                small = cv2.resize(np.asarray(img, np.float32), (camf.width_px, camf.height_px),
                                   interpolation=cv2.INTER_AREA)
                drr = render_drr([bone], [pr.T_pair_from_ref @ r.T_world_from_model], camf)
                rgb = overlay_rgb(small, drr)
                self.overlays.append(rgb)
                qimg = QImage(rgb.data, rgb.shape[1], rgb.shape[0], 3 * rgb.shape[1], QImage.Format_RGB888).copy()
                lab = QLabel()
                lab.setPixmap(QPixmap.fromImage(qimg))
                lab.setToolTip(f"pair {k}, {cam.name}: GC {r.per_image_gc[k * len(pr.cameras) + j]:.3f}")
                self.grid.addWidget(lab, k, j)

    # ------------------------------------------------------------------ outputs
    def save(self):
        from core.ssm.static_trial import write_reconstruction

        try:
            out = self.out_edit.text().strip()
            if not out:
                raise InputError("choose an output folder")
            self.saved_paths = write_reconstruction(out, self.bone_combo.currentText(), self.model, self.result,
                                                    self.pairs, n_instants=self.trial.timeline().n_instants,
                                                    bead_report=self.beads)
            self.status.setText(f"wrote {out}")
        except InputError as exc:
            self._error(str(exc))
        self._update_buttons()

    def add_to_trial(self, trial_toml: str | None = None):
        p = trial_toml or self.target_trial or QFileDialog.getOpenFileName(self, "Add the bone to trial", "",
                                                                         "trial.toml (*.toml)")[0]
        if not p:
            return
        try:
            append_bone_to_trial(p, self.bone_combo.currentText(), self.saved_paths["volume"],
                                 self.saved_paths["mesh"])
            self.status.setText(f"added {self.bone_combo.currentText()} to {p}")
        except InputError as exc:
            self._error(str(exc))

    def closeEvent(self, ev):
        if self._worker is not None and self._worker.running:
            self._worker.cancel()
            self._worker.wait(60000)
        super().closeEvent(ev)

    def reject(self):
        if self._worker is not None and self._worker.running:
            self._worker.cancel()
            self._worker.wait(60000)
        super().reject()
