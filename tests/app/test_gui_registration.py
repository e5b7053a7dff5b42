"""Background registration: optimise one instant, track, cancel mid-run."""
from __future__ import annotations

import numpy as np
import pytest

from app.state import InstantStatus, RunStatus
from core.runs.config import PRESETS, load_run_config


def _quick(w):
    """The GUI's Budget = quick (resources/presets/quick.toml): these tests check the GUI wiring, not accuracy."""
    w.reg_panel.speed.setCurrentText("quick")
    assert w.run_config() == load_run_config(preset="quick")
    assert all(lv.optimizer == "lm" for lv in w.run_config().tracking.stages_for(1))


def test_optimise_this_instant_in_background(make_window, small_trial, qtbot):
    from core.io.tra import read_tra
    w = make_window(small_trial)
    _quick(w)
    st = w.state
    truth = {b: read_tra(small_trial / "truth" / f"{b}.tra") for b in st.bone_names}
    # start from a pose nudged 2 mm off the truth at instant 1
    st.set_current(1)
    for b in st.bone_names:
        st.set_pose(b, 1, truth[b][1], status=InstantStatus.EDITED)
    st.set_active_bone("femur")
    st.nudge(0, +1, coarse=False)
    st.nudge(1, +1, coarse=True)
    T_start = st.display_poses(1)
    with qtbot.waitSignal(w.runner.finished, timeout=120000) as blocker:
        w.optimise_instant()
        assert st.run_status == RunStatus.RUNNING
        assert not w.reg_panel.optimise_btn.isEnabled() and w.reg_panel.cancel_btn.isEnabled()
    cancelled, error = blocker.args
    assert not cancelled and error == ""
    assert st.run_status == RunStatus.IDLE
    for b in st.bone_names:
        assert st.status[b][1] == InstantStatus.AUTOMATIC and np.isfinite(st.scores[b][1])
        assert not np.allclose(st.poses[b][1], T_start[b])  # the optimiser moved it
    # the registration is one undoable step
    assert st.undo_label() == "registration"
    st.undo()
    assert st.status["femur"][1] == InstantStatus.EDITED


def test_cancel_mid_run_leaves_consistent_state(make_window, small_trial, qtbot):
    w = make_window(small_trial)
    _quick(w)
    st = w.state
    seen = []
    w.runner.progress.connect(lambda d, t, m: seen.append(d))
    w.runner.progress.connect(lambda d, t, m: d >= 2 and w.cancel_run())
    from qtpy.QtCore import QTimer
    ticks = []
    timer = QTimer()
    timer.timeout.connect(lambda: ticks.append(1))
    timer.start(20)
    with qtbot.waitSignal(w.runner.finished, timeout=120000) as blocker:
        w.track("forward")
    timer.stop()
    assert len(ticks) >= 5  # the GUI thread kept running its event loop during the run
    cancelled, error = blocker.args
    assert cancelled and error == ""
    assert st.run_status == RunStatus.IDLE
    done = [i for i in range(st.n_instants) if st.status["femur"][i] == InstantStatus.AUTOMATIC]
    assert 1 <= len(done) < st.n_instants
    for i in range(st.n_instants):  # every instant fully updated (all bones) or untouched
        assert st.status["femur"][i] == st.status["tibia"][i]
        assert st.has_pose("femur", i) == st.has_pose("tibia", i)
    # the keyframe pose at instant 0 was kept (hand-set), and got a score
    assert st.status["femur"][0] == InstantStatus.EDITED and np.isfinite(st.scores["femur"][0])
    # the window is usable again
    assert w.reg_panel.fwd_btn.isEnabled() and not w.reg_panel.cancel_btn.isEnabled()


def test_budget_preset_and_optimiser_reach_the_runner(make_window, small_trial, monkeypatch):
    """Each Budget entry is a preset file; the runner gets exactly that RunConfig when a run starts."""
    w = make_window(small_trial)
    assert [w.reg_panel.speed.itemText(k) for k in range(w.reg_panel.speed.count())] == list(PRESETS)
    assert w.reg_panel.speed.currentText() == "normal"
    started = []
    monkeypatch.setattr(w.runner, "optimise_instant", lambda: started.append(w.runner.config))
    got = {}
    for preset in PRESETS:
        for opt in ("cmaes", "ga"):
            w.reg_panel.speed.setCurrentText(preset)
            w.reg_panel.optimizer.setCurrentText(opt)
            w.optimise_instant()
            assert started[-1] == load_run_config(preset=preset, optimizer=opt)
            got[preset, opt] = started[-1]
    for opt in ("cmaes", "ga"):  # every preset changes what runs, not only the file names it came from
        runs = [(got[p, opt].tracking, got[p, opt].mbmbt) for p in PRESETS]
        assert len(set(map(repr, runs))) == len(PRESETS)
    assert got["normal", "cmaes"].tracking != got["normal", "ga"].tracking


def test_mbmbt_runs_in_background(make_window, small_trial, qtbot):
    w = make_window(small_trial)
    assert w.logic.mbmbt_reason() is None  # single-plane, femur and tibia
    assert w.reg_panel.method.model().item(1).isEnabled()
    _quick(w)
    w.reg_panel.method.setCurrentIndex(1)
    with qtbot.waitSignal(w.runner.finished, timeout=180000) as blocker:
        w.track("forward")
    cancelled, error = blocker.args
    assert error == ""
    st = w.state
    assert all(st.status["femur"][i] != InstantStatus.UNTRACKED for i in range(st.n_instants))
