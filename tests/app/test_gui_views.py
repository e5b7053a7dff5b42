"""3D view (VTK under Xvfb), plots, the screenshot command, state model basics."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from app.state import InstantStatus, SessionState

def _has_display() -> bool:
    return bool(os.environ.get("DISPLAY")) and os.environ.get("QT_QPA_PLATFORM", "xcb") == "xcb"


needs_display = pytest.mark.skipif("not os.environ.get('DISPLAY')", reason="VTK in Qt needs Xvfb (pytest-xvfb) / a display")


@needs_display
def test_3d_view_follows_pose_and_closes_its_plotter(make_window, small_trial, qtbot):
    w = make_window(small_trial, enable_3d=True)
    sv = w.scene_view
    assert sv is not None and set(sv._bone_actors) == {"femur", "tibia"}
    sv.render_now()
    img0 = w.scene_view.grab().toImage()
    assert img0.width() > 100
    w.state.nudge(0, +1, coarse=True)
    sv.render_now()
    np.testing.assert_allclose(np.array(sv._bone_actors["femur"].user_matrix), w.state.pose("femur"), atol=1e-9)
    w.shutdown()  # closes the plotter; the leak fixture checks it
    assert w.scene_view is None


def test_state_model_events_and_journal_records():
    st = SessionState(["femur"], ["cam1"], np.arange(3) * 0.1)
    seen, recs = [], []
    st.poses_changed.connect(lambda b, i: seen.append((b, i)))
    st.recorded.connect(recs.append)
    st.set_pose("femur", 1, np.eye(4))
    assert seen == [("femur", 1)] and recs[-1]["op"] == "pose" and recs[-1]["status"] == InstantStatus.EDITED
    assert st.instant_status(1) == InstantStatus.EDITED and st.instant_status(0) == InstantStatus.UNTRACKED
    st.set_flag(2, True)
    assert st.instant_statuses().tolist() == [0, 2, 3]
    st.undo()
    st.undo()
    assert not st.has_pose("femur", 1) and not st.flagged.any()
    d = st.to_dict()
    st2 = SessionState(["femur"], ["cam1"], np.arange(3) * 0.1)
    st2.load_dict(d)
    assert st2.to_dict() == d


def test_plots_show_kinematics_with_marker(make_window, small_trial, qtbot):
    w = make_window(small_trial)
    p = w.plots
    assert p.kinematics is not None, p.note.text()
    assert p.kinematics.shape == (4, 6)
    assert np.all(np.isfinite(p.kinematics[0])) and np.all(np.isnan(p.kinematics[1]))
    qtbot.waitUntil(lambda: p.draw_count >= 1, timeout=20000)   # drawn in a worker thread
    n = p.draw_count
    w.state.set_current(2)
    assert p.cursor_time_s == pytest.approx(w.state.times_s[2])
    assert p.draw_count == n                          # the cursor moved without a matplotlib redraw
    img = p.canvas.grab().toImage()
    assert img.width() > 100 and p.canvas.qimage is not None


def test_screenshot_command(small_trial, tmp_path):
    shot = tmp_path / "shot.png"
    env = dict(os.environ)
    if not _has_display():
        env["QT_QPA_PLATFORM"] = "offscreen"
    env["XDG_STATE_HOME"] = str(tmp_path / "state")
    env["XDG_CONFIG_HOME"] = str(tmp_path / "config")
    r = subprocess.run([sys.executable, "-m", "app.cli", "gui", str(small_trial / "trial" / "trial.toml"),
                        "--init", str(small_trial / "init"), "--screenshot", str(shot)],
                       capture_output=True, text=True, env=env, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    import cv2
    img = cv2.imread(str(shot))
    assert img is not None and img.shape[0] > 400 and img.shape[1] > 800
    assert img.std() > 10  # not a blank window


def test_gui_command_bad_trial_is_one_line(tmp_path):
    env = dict(os.environ, QT_QPA_PLATFORM="offscreen", XDG_CONFIG_HOME=str(tmp_path))
    r = subprocess.run([sys.executable, "-m", "app.cli", "gui", str(tmp_path / "nope" / "trial.toml"),
                        "--screenshot", str(tmp_path / "x.png")], capture_output=True, text=True, env=env,
                       timeout=120)
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("kneetrack")]
    assert len(lines) == 1 and "Traceback" not in r.stderr


def test_knee_model_in_background_feeds_ligament_plot_and_3d(make_window, small_trial, qtbot, monkeypatch):
    """The knee model is built in a worker; then lengths are plotted and the 3D
    ligaments coloured. (The phantom's own ligament endpoints are used instead
    of the template transfer, which takes ~10 s.)"""
    from app import loading
    import core.knee.model as km

    def quick_build(trial, res, poses=None):
        lig = km.load_ligament_endpoints(small_trial / "truth" / "ligaments.csv")
        return km.build_knee_model(res.meshes["femur"], res.meshes["tibia"], trial.side, np.eye(4),
                                   T_femur_from_facs=res.acs["femur"], T_tibia_from_tacs=res.acs["tibia"],
                                   ligaments=lig)

    monkeypatch.setattr(loading, "build_knee_model_for", quick_build)
    w = make_window(small_trial, enable_3d=True, build_knee_model=True)
    w.resources.shared.pop("knee_model", None)  # resources are cached per trial across tests
    if w.knee_worker is None:
        w._start_knee_model()
    assert w.plots.ligaments is None
    qtbot.waitUntil(lambda: w.resources.knee_model is not None, timeout=60000)
    lig = w.plots.ligaments
    assert set(lig) == {"ACL", "PCL", "MCL"}
    assert np.isfinite(lig["ACL"][0]) and np.isnan(lig["ACL"][1])
    assert "ACL" in w.plots.current.text()
    if w.scene_view is not None:
        assert set(w.scene_view._lig_actors) == {"ACL", "PCL", "MCL"}
        assert w.scene_view.strain_colour(0.2) == (1.0, 0.0, 0.0)
    w.resources.shared.pop("knee_model", None)
