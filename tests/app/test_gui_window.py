"""Main window: open, scrub, nudge with keys, drag, undo/redo, keyframes, flags."""
from __future__ import annotations

import numpy as np
import pytest
from qtpy.QtCore import Qt

from app.state import InstantStatus


def test_open_trial_shows_views(make_window, small_trial):
    w = make_window(small_trial)
    st = w.state
    assert st.n_instants == 4 and st.bone_names == ["femur", "tibia"]
    assert len(w.views) == len(st.camera_names) == 1
    v = w.views[0]
    v.render_now("splat")
    assert v.last_image is not None and v.last_image.shape == (256, 256, 3)
    # init file: instant 0 is a hand-set keyframe, the rest untracked
    assert 0 in st.keyframes
    assert [int(s) for s in st.instant_statuses()] == [InstantStatus.EDITED] + [InstantStatus.UNTRACKED] * 3
    # the overlay is really drawn: coloured pixels where the bones are
    img = v.last_image.astype(int)
    assert (np.abs(img[:, :, 0] - img[:, :, 2]) > 40).sum() > 200
    assert v.renderer.fallback_label == ""  # core.render.drr renders the DRR


def test_scrub_with_keys_and_timeline(make_window, small_trial, qtbot):
    w = make_window(small_trial)
    v = w.views[0]
    qtbot.keyClick(v, Qt.Key_Right)
    assert w.state.current_index == 1
    qtbot.keyClick(v, Qt.Key_End)
    assert w.state.current_index == 3
    bar = w.timeline.bar
    qtbot.mouseClick(bar, Qt.LeftButton, pos=bar.rect().center() - bar.rect().center() * 0.9)
    assert w.state.current_index == 0
    # held pose shown at an untracked instant
    w.state.set_current(2)
    assert not w.state.has_pose("femur", 2)
    np.testing.assert_allclose(w.state.display_pose("femur"), w.state.poses["femur"][0])


def test_nudge_keys_change_state_and_overlay_then_undo(make_window, small_trial, qtbot):
    w = make_window(small_trial)
    st, v = w.state, w.views[0]
    v.render_now("splat")
    img0 = v.last_image.copy()
    T0 = st.pose("femur").copy()
    cam = st.cameras[st.nudge_camera]
    qtbot.keyClick(v, Qt.Key_D)  # +x in camera axes, 0.5 mm
    T1 = st.pose("femur")
    d_cam = cam.R @ (T1[:3, 3] - T0[:3, 3])
    np.testing.assert_allclose(d_cam, [0.5, 0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(T1[:3, :3], T0[:3, :3], atol=1e-12)
    qtbot.keyClick(v, Qt.Key_D, Qt.ShiftModifier)  # coarse: 2.5 mm more
    T2 = st.pose("femur")
    np.testing.assert_allclose(cam.R @ (T2[:3, 3] - T0[:3, 3]), [3.0, 0, 0], atol=1e-9)
    qtbot.waitUntil(lambda: v.render_count >= 2, timeout=3000)
    v.render_now("splat")
    assert np.abs(v.last_image.astype(int) - img0.astype(int)).sum() > 1000  # overlay moved
    # rotation about the bone centre keeps the centre fixed
    c0 = st.centre_world_mm("femur")
    qtbot.keyClick(v, Qt.Key_O)
    np.testing.assert_allclose(st.centre_world_mm("femur"), c0, atol=1e-9)
    # undo x3, redo x1
    for _ in range(3):
        qtbot.keyClick(v, Qt.Key_Z, Qt.ControlModifier)
    np.testing.assert_allclose(st.pose("femur"), T0, atol=1e-12)
    assert not st.can_undo or st.undo_label() != "nudge"
    qtbot.keyClick(v, Qt.Key_Z, Qt.ControlModifier | Qt.ShiftModifier)
    np.testing.assert_allclose(st.pose("femur"), T1, atol=1e-12)
    # Tab switches the active bone; nudges then move the tibia only
    qtbot.keyClick(v, Qt.Key_Tab)
    assert st.active_bone == "tibia"
    Tf = st.pose("femur").copy()
    qtbot.keyClick(v, Qt.Key_W)
    np.testing.assert_allclose(st.pose("femur"), Tf)


def test_nudge_untracked_instant_marks_edited(make_window, small_trial, qtbot):
    w = make_window(small_trial)
    st = w.state
    st.set_current(2)
    qtbot.keyClick(w.views[0], Qt.Key_S)
    assert st.has_pose("femur", 2) and st.status["femur"][2] == InstantStatus.EDITED
    assert st.instant_status(2) == InstantStatus.EDITED
    qtbot.keyClick(w.views[0], Qt.Key_F)
    assert st.instant_status(2) == InstantStatus.FLAGGED
    qtbot.keyClick(w.views[0], Qt.Key_M)
    assert 2 in st.keyframes and st.has_pose("tibia", 2)
    st.undo()  # keyframe (with the tibia pose it fixed) undone in one step
    assert 2 not in st.keyframes and not st.has_pose("tibia", 2)


def test_mouse_drag_translates_in_plane_one_undo_step(make_window, small_trial):
    w = make_window(small_trial)
    st, v = w.state, w.views[0]
    v.render_now("splat")
    T0 = st.pose("femur").copy()
    cam = v._image_camera()
    uv0 = cam.project(st.centre_world_mm("femur")[None])[0]
    v.begin_drag(uv0[0], uv0[1])
    v.drag_to(uv0[0] + 5, uv0[1])
    v.drag_to(uv0[0] + 10, uv0[1] - 4)
    v.end_drag()
    uv1 = cam.project(st.centre_world_mm("femur")[None])[0]
    np.testing.assert_allclose(uv1 - uv0, [10, -4], atol=1e-6)  # the bone follows the cursor
    assert st.undo_label() == "drag"
    st.undo()
    np.testing.assert_allclose(st.pose("femur"), T0, atol=1e-12)
    # Ctrl-drag: in-plane rotation, centre projection stays put
    v.begin_drag(uv0[0] + 20, uv0[1], rotate=True)
    v.drag_to(uv0[0], uv0[1] + 20)
    v.end_drag()
    Tr = st.pose("femur")
    ang = np.degrees(np.arccos(np.clip((np.trace(Tr[:3, :3].T @ T0[:3, :3]) - 1) / 2, -1, 1)))
    assert ang == pytest.approx(90.0, abs=1e-6)
    np.testing.assert_allclose(cam.project(st.centre_world_mm("femur")[None])[0], uv0, atol=1e-6)


def test_overlay_modes_and_display_settings(make_window, small_trial):
    w = make_window(small_trial)
    st, v = w.state, w.views[0]
    imgs = {}
    for mode in ("blend", "edges", "off"):
        st.update_view(overlay_mode=mode)
        v.render_now("raymarch")
        imgs[mode] = v.last_image.copy()
    grey = imgs["off"]
    assert np.all(grey[:, :, 0] == grey[:, :, 1])
    assert (imgs["edges"] != grey).any(axis=2).sum() < (imgs["blend"] != grey).any(axis=2).sum()
    st.update_view(overlay_mode="off", contrast=2.0)
    v.render_now()
    assert v.last_image.std() > grey.std()
    w.display_panel.mode.setCurrentText("edges")
    assert st.view.overlay_mode == "edges"


def test_joint_mode_nudges_tibia_in_grood_suntay(make_window, small_trial, qtbot):
    w = make_window(small_trial)
    assert w.logic.joint_reason() is None and w.pose_panel.joint.isEnabled()
    from core.knee.kinematics import grood_suntay
    st = w.state
    acs_f, acs_t = w.resources.acs["femur"], w.resources.acs["tibia"]
    jc0 = grood_suntay(st.pose("femur"), st.pose("tibia"), acs_f, acs_t, st.side).as_array()
    Tf0 = st.pose("femur").copy()
    qtbot.keyClick(w.views[0], Qt.Key_G)
    assert st.joint_mode and st.active_bone == "tibia"
    qtbot.keyClick(w.views[0], Qt.Key_K)  # flexion +0.5 deg
    jc1 = grood_suntay(st.pose("femur"), st.pose("tibia"), acs_f, acs_t, st.side).as_array()
    np.testing.assert_allclose(jc1 - jc0, [0.5, 0, 0, 0, 0, 0], atol=1e-6)
    np.testing.assert_allclose(st.pose("femur"), Tf0)


def test_bad_input_is_one_line_message(make_window, tmp_path):
    w = make_window()
    w._guard(w.open_trial, tmp_path / "missing" / "trial.toml")
    assert w.state is None
    assert len(w.messages) == 1 and "\n" not in w.messages[0] and "Traceback" not in w.messages[0]


def test_help_keys_table_lists_every_binding():
    from app.logic import keybindings_markdown, load_keybindings
    kb = load_keybindings()
    md = keybindings_markdown(kb)
    for k in list(kb["nudge"].values()) + list(kb["actions"].values()):
        assert k in md
    assert md.startswith("| Keys (− / +) |") and "| Key | Action |" in md


def camera_only_trial(small_trial, tmp_path):
    """The small trial's camera and radiographs without bones (as a study before segmentation)."""
    from core.io.trial import write_trial_toml
    t = small_trial / "trial"
    cams = [dict(name="cam1", calibration=t / "calibration" / "cam1.txt", frames=t / "radiographs" / "cam1",
                 frame_rate_hz=30.0)]
    return write_trial_toml(tmp_path / "cams_only", "cams_only", "right", cams, [])


def test_every_command_exists_and_only_preconditions_disable(make_window, small_trial, tmp_path):
    """No command is greyed out for want of code; a disabled one names the trial's missing precondition."""
    w = make_window()
    for name in ("open_trial", "import_cfg", "assemble", "open_demo", "open_session", "show_keys"):
        assert w.commands[name].isEnabled(), name
    assert not w.commands["export_tra"].isEnabled() and w.commands["export_tra"].toolTip() == "open a trial first"
    w.open_trial(small_trial / "trial" / "trial.toml", init_dir=small_trial / "init")
    disabled = {n for n, a in w.commands.items() if not a.isEnabled()}
    assert disabled == {"undo", "redo", "cancel"}  # nothing edited, nothing running
    for a in w.commands.values():
        assert "not available" not in (a.text() + a.toolTip()).lower()
    assert w.pose_panel.joint.isEnabled() and w.display_panel.filter.isEnabled()
    assert w.reg_panel.method.model().item(1).isEnabled() and w.reg_panel.optimise_btn.isEnabled()
    # a trial without bones: registration, kinematics and MbMBT say why they cannot run
    w.open_trial(camera_only_trial(small_trial, tmp_path))
    tips = {n: w.commands[n].toolTip() for n, a in w.commands.items() if not a.isEnabled()}
    assert tips["optimise_instant"] == tips["track_forward"] == "the trial has no bones to register"
    assert "femur and a tibia" in tips["export_kinematics"] and "femur and a tibia" in tips["export_ligaments"]
    assert "export_tra" not in tips and "open_demo" not in tips
    assert not w.reg_panel.optimise_btn.isEnabled() and "no bones" in w.reg_panel.optimise_btn.toolTip()
    item = w.reg_panel.method.model().item(1)
    assert not item.isEnabled() and "single-plane trial with a femur and a tibia" in item.toolTip()
    assert not w.pose_panel.joint.isEnabled() and "femur and a tibia" in w.pose_panel.joint.toolTip()
    assert "no bones" in w.views[0].renderer.fallback_label


def test_assemble_trial_dialog_writes_a_loadable_trial(qtbot, small_trial, tmp_path):
    from app.widgets.assemble_dialog import AssembleTrialDialog
    from core.errors import InputError
    from core.io.trial import load_trial
    src = small_trial / "trial"
    dlg = AssembleTrialDialog()
    qtbot.addWidget(dlg)
    with pytest.raises(InputError):
        dlg.spec()  # nothing filled in
    dlg.out.setText(tmp_path / "new" / "trial.toml")
    (tmp_path / "new").mkdir()
    c = dlg.cameras[0]
    c["calibration"].setText(src / "calibration" / "cam1.txt")
    c["frames"].setText(src / "radiographs" / "cam1")
    for row, b in zip(dlg.bones, ("femur", "tibia")):
        row["volume"].setText(src / "volumes" / f"{b}.nii.gz")
        row["mesh"].setText(src / "models" / f"{b}.stl")
    p = dlg.write()
    t = load_trial(p)
    assert t.camera_names == ["cam1"] and t.bone_names == ["femur", "tibia"]
    # a bad file is reported in one line and leaves no trial.toml behind
    dlg2 = AssembleTrialDialog()
    qtbot.addWidget(dlg2)
    dlg2.out.setText(tmp_path / "new" / "bad.toml")
    dlg2.cameras[0]["calibration"].setText(tmp_path / "missing.txt")
    dlg2.cameras[0]["frames"].setText(src / "radiographs" / "cam1")
    with pytest.raises(InputError):
        dlg2.write()
    assert not (tmp_path / "new" / "bad.toml").exists()


def test_similarity_filter_shows_the_scored_image(make_window, small_trial):
    w = make_window(small_trial)
    st, v = w.state, w.views[0]
    assert w.display_panel.filter.isEnabled()
    st.update_view(overlay_mode="off")
    v.render_now()
    raw = v.last_image[:, :, 0].astype(float)
    st.update_view(image_filter="similarity")
    v.render_now()
    filt = v.last_image[:, :, 0].astype(float)
    # the similarity's fixed image is bone-bright: the radiograph (bone dark) is inverted
    c = np.corrcoef(raw.ravel(), filt.ravel())[0, 1]
    assert c < 0


def test_playback_zoom_pan_and_recent_files(make_window, small_trial, qtbot):
    from qtpy.QtCore import QPoint, QPointF
    from qtpy.QtGui import QWheelEvent
    w = make_window(small_trial)
    st, v = w.state, w.views[0]
    qtbot.keyClick(v, Qt.Key_Space)  # play
    qtbot.waitUntil(lambda: st.current_index >= 2, timeout=5000)
    qtbot.keyClick(v, Qt.Key_Space)  # pause
    i = st.current_index
    qtbot.wait(300)
    assert st.current_index == i
    s0 = v.transform().m11()
    pos = QPointF(v.viewport().rect().center())
    ev = QWheelEvent(pos, v.viewport().mapToGlobal(pos), QPoint(0, 0), QPoint(0, 240), Qt.NoButton,
                     Qt.NoModifier, Qt.NoScrollPhase, False)
    v.wheelEvent(ev)
    assert v.transform().m11() == pytest.approx(s0 * 1.15 ** 2)
    v.fit()
    assert v.transform().m11() == pytest.approx(s0, rel=1e-3)
    recent = [a.text() for a in w.recent.menu.actions()]
    assert st.trial_path in recent


@pytest.fixture(scope="module")
def longer_trial(tmp_path_factory):
    from small_trial import make_small_trial
    return make_small_trial(tmp_path_factory.mktemp("review_phantom"), n_frames=12, image_size_px=128)


def test_automatic_suspects_are_marked_and_reached_with_n(make_window, longer_trial, qtbot):
    """Planted faults (a femur jump, a tibia score drop) become suspects; N / Shift+N visit them."""
    from core.geometry import transforms as tf
    from core.io.tra import read_tra
    w = make_window(longer_trial)
    st = w.state
    rng = np.random.default_rng(0)
    for b in st.bone_names:
        T = read_tra(longer_trial / "truth" / f"{b}.tra")
        for i in range(st.n_instants):
            st.set_pose(b, i, T[i], status=InstantStatus.AUTOMATIC, score=0.8 + rng.normal(0, 0.003),
                        undoable=False)
    st.set_pose("femur", 4, tf.translation_pose([0.0, 3.0, 0.0]) @ st.poses["femur"][4],
                status=InstantStatus.AUTOMATIC, score=st.scores["femur"][4], undoable=False)
    st.set_pose("tibia", 8, st.poses["tibia"][8], status=InstantStatus.AUTOMATIC, score=0.6, undoable=False)
    qtbot.waitUntil(lambda: st.suspect_indices() == [4, 8], timeout=3000)   # recomputed after edits
    v = w.views[0]
    st.set_current(0)
    qtbot.keyClick(v, Qt.Key_N)
    assert st.current_index == 4
    assert "femur" in w.pose_panel.readout.text() and "suspect" in w.pose_panel.readout.text()
    qtbot.keyClick(v, Qt.Key_N)
    assert st.current_index == 8 and "score" in w.messages[-1]
    qtbot.keyClick(v, Qt.Key_N)                       # wraps around
    assert st.current_index == 4
    qtbot.keyClick(v, Qt.Key_N, Qt.ShiftModifier)
    assert st.current_index == 8
    # the timeline draws the orange marks
    img = w.timeline.bar.grab().toImage()
    orange = sum(1 for x in range(img.width()) for y in range(img.height())
                 if (lambda c: c.red() > 230 and 120 < c.green() < 180 and c.blue() < 60)(img.pixelColor(x, y)))
    assert orange > 4
