"""Opening an Autoscoper .cfg in the GUI asks what the cfg lacks (side, frame rate, bone roles, rescale)
and builds the same trial as the CLI with the same answers."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
WRIST = DATA / "autoscoper_wrist" / "wrist.cfg"
SAMPLE = DATA / "autoscoper_sample"

needs_wrist = pytest.mark.skipif(not WRIST.is_file(), reason=f"{WRIST} absent (shared real data)")
needs_sample = pytest.mark.skipif(not (SAMPLE / "calibration").is_dir() or not WRIST.is_file(),
                                  reason=f"{SAMPLE} or {WRIST} absent (shared real data)")


def _describe(trial):
    """What makes a trial the same trial: side, cameras, frames and times, bones and how they are read."""
    tl = trial.timeline()
    return {"side": trial.side, "cameras": [(c.name, str(c.calibration_path), str(c.frames_path), c.frame_rate_hz,
                                             c.first_frame_time_s, c.frame_numbers) for c in trial.cameras],
            "times": np.round(tl.times_s, 9).tolist(),
            "bones": [(b.name, str(b.volume_path), b.rescale_slope, b.rescale_intercept,
                       tuple(getattr(b, "offset_mm", ()) or ()), getattr(b, "autoscoper_frame", False))
                      for b in trial.bones]}


@needs_wrist
@pytest.mark.slow          # ~20 s: four CT stacks loaded for the GUI and again for the CLI
def test_wrist_cfg_through_the_dialog_is_the_cli_trial(make_window, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    w = make_window()
    seen = {}

    def answer(dlg):
        seen["volumes"] = [dlg.femur.itemText(k) for k in range(dlg.femur.count())]
        seen["side"] = dlg.side.currentText()
        dlg.side.setCurrentText("left")
        dlg.frame_rate.setValue(250.0)
        dlg.femur.setCurrentIndex(1)            # 1: rad_dcm_cropped.tif
        dlg.tibia.setCurrentIndex(4)            # 4: uln_dcm_cropped.tif
        dlg.rescale.setChecked(True)
        dlg.slope.setValue(1.0)
        dlg.intercept.setValue(-1024.0)
        return True
    w.cfg_dialog_hook = answer
    assert w.open_path(WRIST)
    assert seen["side"] == "right" and seen["volumes"][0] == "(none)" and "rad_dcm_cropped.tif" in seen["volumes"][1]
    gui = w.state.trial
    assert gui.side == "left" and set(w.state.bone_names) >= {"femur", "tibia"}
    # the CLI with the same answers
    from app.commands.trial_arg import load_trial_arg
    args = argparse.Namespace(side="left", frame_rate=250.0, femur="1", tibia="4", rescale=[1.0, -1024.0])
    cli = load_trial_arg(WRIST, args)
    assert _describe(gui) == _describe(cli)
    # the header shows the frame number the file name carries
    v = w.views[0]
    nums = gui.frame_numbers(v.camera_name)
    f = int(w.state.camera_frames[v.camera_name][w.state.current_index])
    v.render_now("splat")
    assert nums is not None and f"frame {int(nums[f])}" in v._label_lines[0]


@needs_sample
def test_cfg_left_knee_with_non_consecutive_frame_numbers(make_window, tmp_path, monkeypatch):
    """The real sample's frames 0138, 0180, 0260 (cam01) / 0272 (cam02): times from the numbers, left side."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    cfg = tmp_path / "knee.cfg"
    vol = WRIST.parent / "Models" / "rad_dcm_cropped.tif"
    cfg.write_text("Version 1.1\n"
                   f"mayaCam_csv {SAMPLE / 'calibration' / 'xr_calib_left_knee_cam01.txt'}\n"
                   f"mayaCam_csv {SAMPLE / 'calibration' / 'xr_calib_left_knee_cam02.txt'}\n"
                   f"CameraRootDir {SAMPLE / 'radiographs' / 'cam01'}\n"
                   f"CameraRootDir {SAMPLE / 'radiographs' / 'cam02'}\n"
                   f"VolumeFile {vol}\nVolumeFlip 0 0 0\nVoxelSize 0.39625 0.39625 0.625\n")
    w = make_window()
    w.cfg_dialog_hook = lambda dlg: (dlg.side.setCurrentText("left"), dlg.frame_rate.setValue(100.0),
                                     dlg.frame_numbers.setCurrentIndex(0), True)[-1]
    assert w.open_path(cfg)
    st = w.state
    assert st.side == "left" and st.trial.side == "left"
    np.testing.assert_allclose(st.times_s, [1.38, 1.80, 2.60, 2.72], atol=1e-9)
    # cam02 has no frame at 2.60 s, cam01 none at 2.72 s
    assert len(st.cameras_at(2)) == 1 and len(st.cameras_at(3)) == 1 and len(st.cameras_at(0)) == 2
    st.set_current(2)
    v = next(v for v in w.views if st.camera_frames[v.camera_name][2] >= 0)
    v.render_now("splat")
    assert "frame 260" in v._label_lines[0]
    # a cancelled dialog opens nothing
    w2 = make_window()
    w2.cfg_dialog_hook = lambda dlg: False
    assert w2.open_path(cfg) is False and w2.state is None
