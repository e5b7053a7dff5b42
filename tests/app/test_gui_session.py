"""Session save/open, autosave journal kill-and-recover, exports."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from qtpy.QtCore import Qt

from app.session import journal_path_for, read_journal
from core.errors import OutputExistsError


def _edit(w, qtbot):
    v = w.views[0]
    qtbot.keyClick(v, Qt.Key_D)
    qtbot.keyClick(v, Qt.Key_Right)
    qtbot.keyClick(v, Qt.Key_Tab)
    qtbot.keyClick(v, Qt.Key_W, Qt.ShiftModifier)
    qtbot.keyClick(v, Qt.Key_F)
    qtbot.keyClick(v, Qt.Key_M)
    w.state.update_view(overlay_mode="edges", contrast=1.5)


def _same(a, b):
    for bone in a.bone_names:
        np.testing.assert_array_equal(np.isnan(a.poses[bone]), np.isnan(b.poses[bone]))
        np.testing.assert_allclose(np.nan_to_num(a.poses[bone]), np.nan_to_num(b.poses[bone]), atol=1e-12)
        np.testing.assert_array_equal(a.status[bone], b.status[bone])
    np.testing.assert_array_equal(a.flagged, b.flagged)
    assert a.keyframes == b.keyframes


def test_save_and_reopen_session(make_window, small_trial, qtbot, tmp_path):
    w = make_window(small_trial)
    _edit(w, qtbot)
    assert w.state.dirty
    p = w.save_session(tmp_path / "s.kneetrack-session.json")
    assert not w.state.dirty
    doc = json.loads(p.read_text())
    assert doc["format"] == "kneetrack-session/1" and doc["trial"].endswith("trial.toml")
    assert doc["state"]["flagged"] == [1] and 1 in doc["state"]["keyframes"]
    # refuses to replace another existing file when the user says no
    other = tmp_path / "other.json"
    other.write_text("{}")
    w.auto_answer = False
    assert w.save_session(other) is None and other.read_text() == "{}"
    w2 = make_window()
    w2.open_session(p)
    _same(w.state, w2.state)
    assert w2.state.view.overlay_mode == "edges" and w2.state.current_index == 1
    assert w2.state.active_bone == "tibia"
    assert not w2.state.dirty
    # a bad session file: one-line message, no traceback
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    w2._guard(w2.open_session, bad)
    assert "not a kneetrack session" in w2.messages[-1]


def test_kill_and_recover_from_journal(make_window, small_trial, qtbot, tmp_path):
    w = make_window(small_trial)
    _edit(w, qtbot)
    jp = journal_path_for(w.state.trial_path, tmp_path / "journals")
    header, recs = read_journal(jp)
    assert header["op"] == "open" and len(recs) >= 4
    # simulate a kill: keep a copy of the journal as it is on disk now, plus a torn line
    crash = tmp_path / "crash.jsonl"
    shutil.copy(jp, crash)
    with open(crash, "a") as fh:
        fh.write('{"op":"pose","bone":"femur","ind')
    expected = w.state
    w.logic.journal.detach()
    w.logic.journal = None
    shutil.copy(crash, jp)
    w2 = make_window()
    w2.auto_answer = True
    w2.open_trial(small_trial / "trial" / "trial.toml", init_dir=small_trial / "init")
    _same(expected, w2.state)
    assert w2.state.dirty and any("recovered" in m for m in w2.messages)
    # a clean save restarts the journal: nothing to recover afterwards
    w2.save_session(tmp_path / "after.json")
    assert read_journal(jp)[1] == []
    # declining recovery discards the journal
    w3 = make_window()
    shutil.copy(crash, jp)
    w3.auto_answer = False
    w3.open_trial(small_trial / "trial" / "trial.toml", init_dir=small_trial / "init")
    assert not w3.state.flagged.any()
    assert read_journal(jp)[1] == []


def test_export_tra_roundtrip_and_no_silent_overwrite(make_window, small_trial, qtbot, tmp_path):
    from core.io.tra import read_tra
    w = make_window(small_trial)
    _edit(w, qtbot)
    files = w.export("tra", tmp_path / "out", force=False)
    assert sorted(f.name for f in files) == ["femur.tra", "tibia.tra", "timeline.csv"]
    for b in w.state.bone_names:
        P = read_tra(tmp_path / "out" / f"{b}.tra")
        np.testing.assert_allclose(np.nan_to_num(P), np.nan_to_num(w.state.poses[b]), atol=1e-12)
    with pytest.raises(OutputExistsError):
        w.export("tra", tmp_path / "out", force=False)


def test_export_overlay_png_and_mp4(make_window, small_trial, tmp_path):
    import cv2
    from app.exports import export_overlay_mp4, export_overlay_png
    w = make_window(small_trial)
    png = export_overlay_png(w.renderer, tmp_path / "o.png")
    img = cv2.imread(str(png))
    assert img.shape == (256, 256, 3)
    mp4 = export_overlay_mp4(w.renderer, tmp_path / "o.mp4")
    cap = cv2.VideoCapture(str(mp4))
    n = 0
    while cap.read()[0]:
        n += 1
    assert n == w.state.n_instants
    with pytest.raises(OutputExistsError):
        export_overlay_png(w.renderer, tmp_path / "o.png")


def test_export_kinematics_csv_matches_cli(make_window, small_trial, tmp_path, qtbot):
    """The GUI's kinematics.csv equals `kneetrack kinematics` on the same poses."""
    from core.io.tra import read_tra
    w = make_window(small_trial)
    st = w.state
    for b in st.bone_names:  # the true poses at every instant, as if tracked
        P = read_tra(small_trial / "truth" / f"{b}.tra")
        for i in range(st.n_instants):
            st.set_pose(b, i, P[i], status=1)
    gui_dir = tmp_path / "gui"
    with qtbot.waitSignal(w.export_finished, timeout=60000) as blocker:
        assert w.export("kinematics", gui_dir, background=True) is None  # the window stays responsive
    files, err = blocker.args
    assert err == "" and {Path(f).name for f in files} == {"kinematics.csv", "kinematics.mot"}
    cli = tmp_path / "cli" / "kinematics.csv"
    # `kneetrack kinematics` in this process (its exit code and messages as a subprocess would give them;
    # the real-subprocess runs of the CLI are in tests/app/test_gui_views.py and tests/core)
    from app.cli import main
    assert main(["kinematics", str(small_trial / "trial" / "trial.toml"),
                 "--poses", str(small_trial / "truth"), "--out", str(cli)]) == 0
    assert (gui_dir / "kinematics.csv").read_text() == cli.read_text()
    assert "knee_flexion_r" in (gui_dir / "kinematics.mot").read_text()
    # asking before replacing: "no" keeps the files
    w.auto_answer = False
    with pytest.raises(OutputExistsError):
        w.export("kinematics", gui_dir)


def test_import_autoscoper_cfg_opens_the_trial(make_window, small_trial, tmp_path):
    t = small_trial / "trial"
    cfg = tmp_path / "study.cfg"
    cfg.write_text(f"""Version 1.2
mayaCam_csv {t}/calibration/cam1.txt
CameraRootDir {t}/radiographs/cam1/
VolumeFile {t}/volumes/femur.nii.gz
VolumeFlip 0 0 0
VoxelSize 1 1 1
MeshFile {t}/models/femur.stl
""")
    w = make_window()
    out = tmp_path / "kt" / "trial.toml"
    out.parent.mkdir()
    w.logic.import_cfg(cfg, out)
    assert out.is_file() and w.state is not None and w.state.n_instants == 4
    assert len(w.state.bone_names) == 1 and len(w.views) == 1
    assert any("frame rate" in m for m in w.messages)  # the cfg has none: the user is told
    with pytest.raises(OutputExistsError):  # never silently replaced
        w.logic.import_cfg(cfg, out)
