"""One knee-model service: the GUI display, the ligament export and MbMBT build the same model.

A subject's own ``ligament_endpoints.csv`` beside trial.toml must be used by all
three (the GUI used to ignore it, so its strain colours disagreed with ligaments.csv).
"""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import core.knee.export as knee_export
import core.knee.model as km
from app import loading
from core.io.tra import read_tra
from core.io.trial import load_trial
from core.knee.ligaments import load_ligament_endpoints, save_ligament_endpoints
from core.phantom import write_phantom
import core.registration.mbmbt as mbmbt_module
from core.registration.mbmbt import run_mbmbt
from core.runs.config import load_run_config
from core.runs.pipeline import read_init_poses


class _ModelBuilt(Exception):
    """Stops MbMBT once its knee model is built (the rest of the run is not needed)."""


@pytest.fixture(scope="module")
def subject(tmp_path_factory):
    """A phantom trial with its own endpoint file: the phantom's endpoints, moved by 1.5 mm."""
    d = tmp_path_factory.mktemp("service") / "ph"
    r = write_phantom(d, views="ml", n_frames=3, seed=3, image_size_px=64, voxel_size_mm=1.5)
    own = {n: (pf + [0.0, 1.5, 0.0], pt - [0.0, 1.5, 0.0])
           for n, (pf, pt) in load_ligament_endpoints(d / "truth" / "ligaments.csv").items()}
    save_ligament_endpoints(r.trial_toml.parent / km.ENDPOINTS_FILE, own)
    return d, r.trial_toml, own


def _spy(monkeypatch, module, stop: bool = False) -> list:
    """Record the models ``module.knee_model_for_trial`` returns (raise _ModelBuilt after it if ``stop``)."""
    built = []
    real = km.knee_model_for_trial

    def spy(*args, **kw):
        built.append(real(*args, **kw))
        if stop:
            raise _ModelBuilt
        return built[-1]

    monkeypatch.setattr(module, "knee_model_for_trial", spy)
    return built


def _assert_same_endpoints(a, b):
    assert list(a.ligaments) == list(b.ligaments) == ["ACL", "PCL", "MCL"]
    for n in a.ligaments:
        for k in (0, 1):
            np.testing.assert_array_equal(a.ligaments[n][k], b.ligaments[n][k])


@pytest.mark.slow
def test_gui_export_and_mbmbt_use_the_subjects_endpoints(subject, monkeypatch, tmp_path):
    d, trial_toml, own = subject
    truth = {b: read_tra(d / "truth" / f"{b}.tra") for b in ("femur", "tibia")}

    # GUI display (app.loading builds the model the 3D view and the plots colour by strain)
    state, res = loading.open_trial(trial_toml)
    gui = loading.build_knee_model_for(state.trial, res, truth)

    # ligaments.csv export
    exported = _spy(monkeypatch, knee_export)
    knee_export.export_kinematics_for_trial(load_trial(trial_toml), truth, tmp_path / "out")
    assert len(exported) == 1

    # MbMBT (stopped as soon as its model is built; one process, one instant)
    mbmbt_built = _spy(monkeypatch, mbmbt_module, stop=True)   # the name MbMBT calls
    trial = load_trial(trial_toml)
    cfg = load_run_config()
    init = read_init_poses(d / "init", ["femur", "tibia"], trial.timeline().n_instants)
    with pytest.raises(_ModelBuilt):
        for _ in run_mbmbt(trial, init, [0], cfg.tracking, dataclasses.replace(cfg.mbmbt, processes=1)):
            pass
    assert len(mbmbt_built) == 1

    for model in (gui, exported[0], mbmbt_built[0]):
        for n, (pf, pt) in own.items():          # the subject's own file, not the template transfer
            np.testing.assert_allclose(model.ligaments[n][0], pf, atol=1e-6)
            np.testing.assert_allclose(model.ligaments[n][1], pt, atol=1e-6)
    _assert_same_endpoints(gui, exported[0])
    _assert_same_endpoints(gui, mbmbt_built[0])
    # the same reference pose too, so the GUI's strains are ligaments.csv's
    np.testing.assert_array_equal(gui.T_femur_from_tibia_ct, exported[0].T_femur_from_tibia_ct)
    assert gui.ref_lengths_mm == exported[0].ref_lengths_mm
    lig = (tmp_path / "out" / "ligaments.csv").read_text().splitlines()
    L_acl = float(lig[1].split(",")[2])
    strain_acl = float(lig[1].split(",")[3])
    assert strain_acl == pytest.approx(L_acl / gui.ref_lengths_mm["ACL"] - 1.0, abs=1e-5)
