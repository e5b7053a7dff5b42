"""The GUI's Qt-free logic (app.logic) without a display: set the model, run a command, check the result."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from app.logic import Workspace, command_reasons
from app.state import InstantStatus, RunStatus
from core.errors import InputError, OutputExistsError
from core.knee.kinematics import grood_suntay
from core.runs.config import PRESETS, load_run_config


def _cams_only(small_trial, tmp_path):
    from core.io.trial import write_trial_toml
    t = small_trial / "trial"
    cams = [dict(name="cam1", calibration=t / "calibration" / "cam1.txt", frames=t / "radiographs" / "cam1",
                 frame_rate_hz=30.0)]
    return write_trial_toml(tmp_path / "cams_only", "cams_only", "right", cams, [])


@pytest.fixture
def ws(tmp_path):
    """A workspace answering every question with ``answers[-1]`` (yes unless a test says no)."""
    answers, said = [True], []
    w = Workspace(journal_dir=tmp_path / "journals", ask=lambda title, text: answers[-1])
    w.message.connect(said.append)
    w.answers, w.said = answers, said
    yield w
    w.close()


def _open(ws, small_trial):
    assert ws.open_trial(small_trial / "trial" / "trial.toml", init_dir=small_trial / "init")
    return ws.state


def test_commands_enable_with_the_session(ws, small_trial):
    r = ws.reasons()
    assert r["open_trial"] is None and r["open_demo"] is None and r["import_cfg"] is None
    assert r["save_session"] == r["export_tra"] == r["optimise_instant"] == "open a trial first"
    st = _open(ws, small_trial)
    r = ws.reasons()
    assert {k for k, v in r.items() if v} == {"undo", "redo", "cancel"}
    ws.nudge_key("tx", +1)
    assert ws.reasons()["undo"] is None
    st.set_run_status(RunStatus.RUNNING, "tracking")
    r = ws.reasons()
    assert r["cancel"] is None and "running" in r["optimise_instant"] and "running" in r["undo"]
    T = st.pose("femur")
    ws.nudge_key("tx", +1)  # edits go on during a run (the runner keeps them); undo waits for it
    assert not np.allclose(st.pose("femur"), T)
    ws.undo()
    assert "registration running" in ws.said[-1] and not np.allclose(st.pose("femur"), T)
    st.set_run_status(RunStatus.IDLE)


def test_preconditions_of_a_trial_without_bones(ws, small_trial, tmp_path):
    ws.open_trial(_cams_only(small_trial, tmp_path))
    r = command_reasons(ws.state, ws.resources)
    assert r["optimise_instant"] == r["track_backward"] == "the trial has no bones to register"
    assert "femur and a tibia" in r["export_kinematics"] and "femur and a tibia" in r["export_ligaments"]
    assert r["export_tra"] is None and r["save_session"] is None
    assert "single-plane trial with a femur and a tibia" in ws.mbmbt_reason()
    assert "femur and a tibia" in ws.joint_reason()
    with pytest.raises(InputError, match="no bones"):
        ws.check_run("single")
    with pytest.raises(InputError, match="cannot export kinematics"):
        ws.export("kinematics", tmp_path / "out")
    assert ws.knee_model_job() is None  # no femur and tibia meshes: nothing to build


def test_each_budget_preset_and_optimiser_is_the_run_config(ws, small_trial):
    _open(ws, small_trial)
    ws.check_run("single")
    ws.check_run("mbmbt")  # single-plane femur + tibia
    cfgs = {}
    for p in PRESETS:
        for opt in ("cmaes", "ga"):
            cfgs[p, opt] = ws.run_config(p, opt)
            assert cfgs[p, opt] == load_run_config(preset=p, optimizer=opt)
    assert len({repr((cfgs[p, "cmaes"].tracking, cfgs[p, "cmaes"].mbmbt)) for p in PRESETS}) == len(PRESETS)
    assert cfgs["normal", "ga"].tracking != cfgs["normal", "cmaes"].tracking
    ws.config_override = override = load_run_config(preset="quick")
    assert ws.run_config("thorough", "ga") is override


def test_open_message_suspects_and_journal_recovery(ws, small_trial, tmp_path):
    st = _open(ws, small_trial)
    assert ws.said[-1].startswith(f"opened {st.trial_path}: 1 camera(s), 2 bone(s), 4 instants")
    assert ws.window_title().startswith("kneetrack — ")
    ws.nudge_key("tx", +1)
    st.set_flag(2, True)
    expected = st.poses_array("femur")
    ws.journal.detach()  # a crash: the journal stays on disk
    ws.journal = None
    again, msgs = Workspace(journal_dir=tmp_path / "journals", ask=lambda *a: True), []
    again.message.connect(msgs.append)
    again.open_trial(small_trial / "trial" / "trial.toml", init_dir=small_trial / "init")
    np.testing.assert_allclose(np.nan_to_num(again.state.poses_array("femur")), np.nan_to_num(expected))
    assert again.state.flagged[2] and again.state.dirty and "recovered 2 change(s)" in msgs[-1]
    again.close()  # unsaved: the journal is kept
    declined = Workspace(journal_dir=tmp_path / "journals", ask=lambda *a: False)
    declined.open_trial(small_trial / "trial" / "trial.toml", init_dir=small_trial / "init")
    assert not declined.state.flagged.any() and not declined.state.dirty
    declined.close()


def test_save_session_never_replaces_another_file_silently(ws, small_trial, tmp_path):
    _open(ws, small_trial)
    with pytest.raises(InputError, match="no session file"):
        ws.save_session()
    other = tmp_path / "other.json"
    other.write_text("{}")
    ws.answers.append(False)
    assert ws.save_session(other) is None and other.read_text() == "{}"
    p = ws.save_session(tmp_path / "s.json")
    assert p.is_file() and ws.session_path == p and not ws.state.dirty
    ws.nudge_key("ty", -1)
    assert ws.save_session() == p  # the current session file: replaced without asking
    assert "session saved" in ws.said[-1] and ws.window_title().endswith("s.json")


def test_export_asks_before_replacing(ws, small_trial, tmp_path):
    _open(ws, small_trial)
    out = tmp_path / "out"
    assert ws.export_force("tra", out) is False  # nothing there yet
    files = ws.export("tra", out)
    assert sorted(f.name for f in files) == ["femur.tra", "tibia.tra", "timeline.csv"]
    ws.answers.append(False)
    with pytest.raises(OutputExistsError, match="femur.tra"):
        ws.export_force("tra", out)
    ws.answers.append(True)
    assert ws.export_force("tra", out) is True
    assert ws.export_force("tra", out, force=False) is False
    assert list(next(ws.export_job("tra", out, force=True))) == files


def test_joint_mode_nudges_flexion(ws, small_trial):
    st = _open(ws, small_trial)
    acs = ws.resources.acs
    jc0 = grood_suntay(st.pose("femur"), st.pose("tibia"), acs["femur"], acs["tibia"], st.side).as_array()
    ws.state_action("joint_mode")()
    assert st.joint_mode and st.active_bone == "tibia"
    ws.nudge_key("rx", +1, coarse=True)
    jc1 = grood_suntay(st.pose("femur"), st.pose("tibia"), acs["femur"], acs["tibia"], st.side).as_array()
    np.testing.assert_allclose(jc1 - jc0, [st.steps.rotation_deg * st.steps.coarse_factor, 0, 0, 0, 0, 0],
                               atol=1e-6)
    assert st.status["tibia"][0] == InstantStatus.EDITED
    ws.undo()
    np.testing.assert_allclose(st.pose("tibia"), st.display_pose("tibia"))
    ws.state_action("overlay_mode")()
    assert st.view.overlay_mode == "edges"
    ws.go_to_suspect(+1)
    assert "no suspect" in ws.said[-1]


def test_knee_model_readiness(ws, small_trial):
    _open(ws, small_trial)
    job = ws.knee_model_job()
    assert callable(job) and "building" in ws.resources.shared["knee_model_status"]
    ws.knee_model_failed("boom")
    assert "could not be built: boom" in ws.resources.shared["knee_model_status"]
    model = object()
    assert ws.set_knee_model(model) and ws.resources.knee_model is model
    assert ws.knee_model_job() is None and "knee model ready" in ws.said[-1]
    ws.resources.shared.pop("knee_model")  # resources are cached per trial across tests


def test_open_demo_uses_the_cached_phantom(ws, small_trial, tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    demo = tmp_path / "cache" / "kneetrack" / "demo"
    for sub in ("trial", "init"):
        shutil.copytree(small_trial / sub, demo / sub)
    assert ws.open_demo()
    assert ws.state.trial_path == str((demo / "trial" / "trial.toml").resolve())
    assert 0 in ws.state.keyframes  # the demo's initial guess
