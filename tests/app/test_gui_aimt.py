"""AIMT (interleaved biplane tracking) in the GUI: method, interpolated views, stage progress, cancel.

Planted truth: a small interleaved phantom (96 px, 4 frames per camera = 8 instants, a quarter
of the flexion profile; each instant imaged by one camera, 1/60 s apart) whose bone poses are
known. The GUI runs AIMT through the one run path (:func:`core.runs.pipeline.run_trial`, as
``kneetrack track --method aimt``) and must recover them; a view whose camera did not image the
instant shows that camera's interpolated image (the one AIMT registers on), labelled.
"""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from app.overlay import grey_rgb
from app.state import InstantStatus, RunStatus
from core.io.tra import read_tra
from core.phantom import write_phantom
from core.registration.aimt import STAGES, synthesise_view


@pytest.fixture(scope="module")
def inter(tmp_path_factory):
    d = tmp_path_factory.mktemp("gui_aimt") / "ph"
    write_phantom(d, views="interleaved", n_frames=4, seed=2, image_size_px=96, motion_fraction=0.25,
                  voxel_size_mm=1.2)
    return d


def _aimt(w, *, processes: int = 1):
    """Method aimt, Budget quick, one process (these tests check the GUI wiring; accuracy: tests/core)."""
    rp = w.reg_panel
    k = rp.method.findData("aimt")
    assert k >= 0 and rp.method.model().item(k).isEnabled(), rp.aimt_reason
    rp.method.setCurrentIndex(k)
    rp.speed.setCurrentText("quick")
    base = w.run_config

    def cfg():
        c = base()
        return replace(c, aimt=replace(c.aimt, processes=processes))
    w.run_config = cfg


def _centre_err_mm(T, P, c):
    return float(np.linalg.norm((T[:3, :3] @ c + T[:3, 3]) - (P[:3, :3] @ c + P[:3, 3])))


@pytest.mark.slow
def test_aimt_is_selectable_runs_and_recovers_the_planted_motion(make_window, inter, qtbot):
    w = make_window(inter)
    st = w.state
    assert not st.view.interpolated_views
    _aimt(w)
    assert st.view.interpolated_views            # method aimt turns the interpolated views on
    bar = []
    w.runner.stage.connect(lambda m: bar.append(w.statusBar().currentMessage()))
    with qtbot.waitSignal(w.runner.finished, timeout=180000) as blocker:
        w.track("forward")
        assert st.run_status == RunStatus.RUNNING
    cancelled, error = blocker.args
    assert not cancelled and error == "", error
    # progress named every stage, in the status bar and the panel
    for stage in STAGES:
        assert any(f": {stage}" in m for m in w.runner.stages), (stage, w.runner.stages[:6])
        assert any(f": {stage}" in m for m in bar)
    assert "real, other view" in w.reg_panel.message.text() or w.reg_panel.message.text().startswith("idle")
    truth = {b: read_tra(inter / "truth" / f"{b}.tra") for b in st.bone_names}
    trial = st.trial
    for b in ("femur", "tibia"):
        c = trial.load_volume(b).centre_model_mm()
        # instant 0 is the keyframe (the init folder's pose, 3 mm / 3 deg off the truth): hand-set, kept, scored
        assert st.status[b][0] == InstantStatus.EDITED and np.isfinite(st.scores[b][0])
        errs = []
        for i in range(1, st.n_instants):
            assert st.status[b][i] == InstantStatus.AUTOMATIC and np.isfinite(st.scores[b][i])
            errs.append(_centre_err_mm(st.poses[b][i], truth[b][i], c))
        # stated tolerance: every tracked bone centre within 2 mm of the truth (a pixel is ~2.6 mm at the knee
        # at 96 px; the chain starts from the keyframe's 3 mm error), 1.2 mm on average
        assert max(errs) < 2.0 and np.mean(errs) < 1.2, (b, np.round(errs, 2))


def test_interleaved_instant_shows_the_interpolated_image_labelled(make_window, inter, qtbot):
    w = make_window(inter)
    st = w.state
    v1 = next(v for v in w.views if v.camera_name == "cam1")
    st.set_current(1)                            # imaged by cam2 only
    assert st.cameras_at(1) == ["cam2"]
    qtbot.wait(50)
    # without AIMT nothing changes: cam1's view says it did not image the instant, no badge, nothing computed
    assert v1.badge == "" and v1.interp_count == 0
    assert any("did not image" in t for t in v1._label_lines)
    _aimt(w)
    qtbot.waitUntil(lambda: v1.badge == "INTERPOLATED", timeout=30000)
    assert v1.interp_count == 1
    assert "INTERPOLATED (frames 0-1)" in v1._label_lines[0]
    assert any("not a radiograph" in t for t in v1._label_lines)
    # what is shown is the image AIMT registers on (cam1 interpolated between its frames 0 and 1) ...
    synth = synthesise_view(st.trial, "cam1", 1)
    assert synth.mode == "interpolated" and synth.frames == (0, 1)
    n_render = v1.render_count
    st.update_view(overlay_mode="off")
    qtbot.waitUntil(lambda: v1.render_count > n_render and v1.badge == "INTERPOLATED", timeout=5000)
    grey = grey_rgb(np.clip(synth.image, 0, 1))
    assert v1.last_image.shape == grey.shape
    assert np.abs(v1.last_image.astype(int) - grey.astype(int)).max() <= 1
    # ... which is neither neighbouring frame (the bones moved between them)
    f0, f1 = (np.asarray(st.trial.frames("cam1")[k], np.float32) for k in (0, 1))
    for f in (f0, f1):
        assert np.abs(synth.image - f).mean() > 0.2 * np.abs(f1 - f0).mean()
    # with the overlay on, the bones are drawn on it (tinted pixels: the channels differ)
    st.update_view(overlay_mode="blend")
    qtbot.waitUntil(lambda: np.ptp(v1.last_image.astype(int), axis=2).max() > 20, timeout=5000)
    assert v1.badge == "INTERPOLATED"
    # a real frame: no badge; cam2 at instant 1 is real
    v2 = next(v for v in w.views if v.camera_name == "cam2")
    assert v2.badge == "" and not any("INTERPOLATED" in t for t in v2._label_lines)
    # the first instant is before cam2's first frame: extrapolated, said so
    st.set_current(0)
    qtbot.waitUntil(lambda: v2.badge == "EXTRAPOLATED", timeout=30000)
    assert v1.badge == ""
    # back to instant 1: cached, not computed again
    n = v1.interp_count
    st.set_current(1)
    qtbot.waitUntil(lambda: v1.badge == "INTERPOLATED", timeout=5000)
    assert v1.interp_count == n
    # method single again: nothing interpolated
    w.reg_panel.method.setCurrentIndex(w.reg_panel.method.findData("single"))
    qtbot.waitUntil(lambda: v1.badge == "", timeout=5000)
    assert any("did not image" in t for t in v1._label_lines)


@pytest.mark.parametrize("processes", [1, 2])
def test_cancel_stops_an_aimt_run_within_it(make_window, inter, qtbot, processes):
    """Cancel during an instant's registration stage; with two processes (the default: the tibia's chain in
    a helper process) the helper is stopped too and only instants both bones finished are applied."""
    w = make_window(inter)
    st = w.state
    _aimt(w, processes=processes)
    assert w.run_config().aimt.processes == processes
    cancelled_at = []

    def on_stage(msg):
        if "instant 2: registration" in msg and not cancelled_at:
            cancelled_at.append(msg)
            w.cancel_run()
    w.runner.stage.connect(on_stage)
    with qtbot.waitSignal(w.runner.finished, timeout=180000) as blocker:
        w.track("forward")
    cancelled, error = blocker.args
    assert cancelled and error == "" and cancelled_at
    assert st.run_status == RunStatus.IDLE
    done = [i for i in range(st.n_instants) if st.status["femur"][i] == InstantStatus.AUTOMATIC]
    assert len(done) < st.n_instants - 1 and (not done or max(done) <= 2)
    if processes == 1:
        assert 1 in done                     # instant 1 finished before the cancel (instant 2 was being registered)
    for i in range(st.n_instants):           # every instant fully updated (all bones) or untouched
        assert st.has_pose("femur", i) == st.has_pose("tibia", i)
        assert (st.status["femur"][i] == InstantStatus.UNTRACKED) == (st.status["tibia"][i] == InstantStatus.UNTRACKED)
    assert w.reg_panel.fwd_btn.isEnabled() and not w.reg_panel.cancel_btn.isEnabled()


def test_track_dialog_offers_aimt_and_runs_it(make_window, inter, qtbot):
    w = make_window(inter)
    _aimt(w)
    seen = {}

    def hook(dlg):
        seen["method"] = dlg.method.currentData()
        dlg.first.setValue(0)
        dlg.last.setValue(2)
        return True
    w.track_dialog_hook = hook
    with qtbot.waitSignal(w.runner.finished, timeout=180000) as blocker:
        w.track_dialog()
    assert seen["method"] == "aimt"              # pre-filled from the panel
    assert blocker.args == [False, ""]
    st = w.state
    assert all(np.isfinite(st.scores["tibia"][i]) for i in range(3))
    assert not np.isfinite(st.scores["tibia"][3])
    assert any(": template motion" in m for m in w.runner.stages)
    # Optimise this instant with method aimt: the instant alone, on its real + interpolated pair
    st.set_current(3)
    with qtbot.waitSignal(w.runner.finished, timeout=180000) as blocker:
        w.optimise_instant()
    assert blocker.args == [False, ""]
    assert any("instant 3: registration" in m for m in w.runner.stages)
    assert all(np.isfinite(st.scores[b][3]) for b in st.bone_names) and not np.isfinite(st.scores["tibia"][4])


def test_aimt_is_disabled_with_its_reason_on_a_single_plane_trial(make_window, small_trial):
    w = make_window(small_trial)
    rp = w.reg_panel
    item = rp.method.model().item(rp.method.findData("aimt"))
    assert not item.isEnabled() and "interleaved" in rp.aimt_reason and "1)" in rp.aimt_reason
