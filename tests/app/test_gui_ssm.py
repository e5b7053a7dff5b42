"""The SSM dialog: run a reconstruction in the background, see its DRR overlaid, save, add it to a trial."""
from __future__ import annotations

import importlib.util
import tomllib
from pathlib import Path

import numpy as np
import pytest

from app.widgets.ssm_dialog import SsmDialog, append_bone_to_trial, overlay_rgb
from core.errors import InputError

_spec = importlib.util.spec_from_file_location("_ssm_cli_helpers",
                                               Path(__file__).resolve().parents[1] / "core" / "test_ssm_cli.py")
_helpers = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_helpers)


def test_overlay_rgb_tints_the_bone():
    img = np.full((8, 8), 0.5, np.float32)
    drr = np.zeros((8, 8), np.float32)
    drr[2:4, 2:4] = 1.0
    rgb = overlay_rgb(img, drr)
    assert rgb.shape == (8, 8, 3) and rgb[3, 3, 0] > rgb[3, 3, 2] and rgb[0, 0, 0] == rgb[0, 0, 2]


@pytest.mark.slow
def test_ssm_dialog_runs_overlays_saves_and_adds(qtbot, tmp_path):
    model, mp = _helpers._model(tmp_path)
    root, init, _ = _helpers._static_trial(tmp_path, model, size=160)
    dlg = SsmDialog(trial_path=str(root))
    qtbot.addWidget(dlg)
    dlg.model_edit.setText(str(mp))
    dlg.init_edit.setText(str(init))
    dlg.out_edit.setText(str(tmp_path / "out"))
    dlg.evals_spin.setValue(100)
    assert not dlg.save_btn.isEnabled()
    dlg.run_btn.click()
    assert dlg.cancel_btn.isEnabled(), dlg.status.text()
    qtbot.waitUntil(lambda: dlg.result is not None and not dlg._worker.running, timeout=240000)
    assert dlg.status.text().startswith("done")
    # one overlay per image of each pair, the bone tinted where its DRR is
    assert dlg.grid.count() == 4 and len(dlg.overlays) == 4
    assert dlg.save_btn.isEnabled()
    dlg.save_btn.click()
    assert (tmp_path / "out" / "femur.nii.gz").is_file()
    dlg.add_to_trial(str(root / "trial.toml"))
    doc = tomllib.loads((root / "trial.toml").read_text())
    assert [b["name"] for b in doc["bones"]] == ["femur"]
    with pytest.raises(InputError, match="already has a 'femur' bone"):
        append_bone_to_trial(root / "trial.toml", "femur", tmp_path / "out" / "femur.nii.gz",
                             tmp_path / "out" / "femur.stl")


def test_ssm_dialog_bad_input_is_one_line(qtbot, tmp_path):
    dlg = SsmDialog()
    qtbot.addWidget(dlg)
    dlg.model_edit.setText(str(tmp_path / "missing.npz"))
    dlg.run_btn.click()
    assert dlg.status.text() == f"error: {tmp_path / 'missing.npz'}: shape model file not found"
    assert dlg.run_btn.isEnabled() and not dlg.cancel_btn.isEnabled()
