"""Issue 19: ``--resume`` of an interrupted MbMBT run gives the uninterrupted run's poses; aimt refuses it.

A 4-frame 96 px single-plane phantom tracked by MbMBT with a minimal schedule (step 1: one
Gauss-Newton stage of 3 evaluations; steps 2 and 3: 2 evaluations each; no depth scan; one
process). The run is interrupted (a Ctrl-C raised by the progress bar) in step 1, resumed and interrupted
in step 2, resumed and interrupted in step 3, then resumed to the end; each time ``OUT.partial``
keeps what was finished, and the end result's every pose (steps 1, 2 and 3) must equal the
uninterrupted run's to 1e-9 (poses are written with full precision; the truth does not matter here).
"""
from __future__ import annotations

import numpy as np
import pytest

from app.cli import main
from core.io.tra import read_tra
from core.runs.outputs import partial_dir, read_manifest, verify_folder
from tiny_schedules import TINY_MBMBT


N_FRAMES = 4


@pytest.fixture(scope="module")
def ph(tmp_path_factory):
    from core.phantom import write_phantom
    d = tmp_path_factory.mktemp("relres") / "ph"
    write_phantom(d, views="ml", n_frames=N_FRAMES, seed=11, image_size_px=96)
    (d / "tiny.toml").write_text(TINY_MBMBT)
    return d


def _track(ph, out, *extra):
    return main(["track", str(ph / "trial"), "--init", str(ph / "init"), "--out", str(out), "--quiet",
                 "--method", "mbmbt", "--config", str(ph / "tiny.toml"), *extra])


def _poses(folder) -> dict:
    return {f"{s}{b}": read_tra(folder / f"{s}{b}.tra") for s in ("", "step1/", "step2/") for b in ("femur", "tibia")}


@pytest.fixture(scope="module", autouse=True)
def _models_built_once():
    """The packaged ratio model (trained on first use, ~7 s) and the knee model, built once per module.

    Both are deterministic functions of the packaged data and the trial: caching them changes no pose.
    """
    import core.registration.mbmbt as mbmbt
    ratio = mbmbt.default_ratio_model()
    models = {}

    def knee_model(trial, **kw):
        key = str(trial.path)
        if kw or key not in models:
            return models.setdefault(key, build(trial, **kw)) if not kw else build(trial, **kw)
        return models[key]

    build = mbmbt.knee_model_for_trial
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(mbmbt, "default_ratio_model", lambda: ratio)
        mp.setattr(mbmbt, "knee_model_for_trial", knee_model)
        yield


@pytest.fixture(scope="module")
def complete(ph, tmp_path_factory):
    out = tmp_path_factory.mktemp("mbref") / "out"
    assert _track(ph, out) == 0
    return out


class _InterruptAt:
    """A progress bar whose ``n``-th update is a Ctrl-C (a KeyboardInterrupt at that moment)."""

    n = 1

    def __init__(self, total, label, enabled=True):
        self.k = 0

    def update(self, text=""):
        self.k += 1
        if self.k == type(self).n:
            raise KeyboardInterrupt

    def close(self):
        pass


def _finite(P) -> int:
    return int(np.sum(np.all(np.isfinite(P.reshape(len(P), 16)), axis=1)))


@pytest.mark.slow
def test_mbmbt_interrupted_in_each_step_then_resumed_gives_the_uninterrupted_poses(ph, complete, tmp_path,
                                                                                   monkeypatch, capsys):
    """Ctrl-C in step 1, then (resumed) in step 2, then (resumed again) in step 3, then a resume to the end.

    Progress pieces of a 4-instant run: 8 of step 1 (femur and tibia per instant), 4 of step 2,
    4 of step 3; the n-th update of each run's progress bar is the Ctrl-C (the piece it shows is kept).
    """
    import app.commands.track as track_cmd
    out = tmp_path / "out"
    part = partial_dir(out)
    ref = _poses(complete)
    # (Ctrl-C at this run's n-th update, finished (step 1, step 2, step 3) instants kept in OUT.partial)
    for n, kept_counts in ((3, (2, 0, 0)), (6, (4, 2, 0)), (4, (4, 4, 2))):
        _InterruptAt.n = n
        monkeypatch.setattr(track_cmd, "Progress", _InterruptAt)
        args = ["track", str(ph / "trial"), "--init", str(ph / "init"), "--out", str(out), "--method", "mbmbt",
                "--config", str(ph / "tiny.toml")] + (["--resume"] if part.exists() else [])
        rc = main(args)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 130 and "--resume" in err[-1], err
        assert not out.exists()                              # nothing complete yet: OUT is not made
        doc = verify_folder(part)
        assert doc["status"] == "partial" and doc["method"] == "mbmbt"
        kept = _poses(part)
        assert (_finite(kept["step1/tibia"]), _finite(kept["step2/femur"]), _finite(kept["femur"])) == kept_counts
        for k, P in kept.items():                            # what is kept is what the uninterrupted run computed
            ok = np.all(np.isfinite(P.reshape(N_FRAMES, 16)), axis=1)
            np.testing.assert_allclose(P[ok], ref[k][ok], atol=1e-9, err_msg=k)
        monkeypatch.undo()
    assert _track(ph, out, "--resume") == 0
    got = _poses(out)
    for k in ref:
        np.testing.assert_allclose(got[k], ref[k], atol=1e-9, err_msg=k)
    assert not part.exists()
    doc = read_manifest(out)
    assert doc["status"] == "complete" and doc["done"] == list(range(N_FRAMES))


def test_aimt_resume_is_refused_in_one_line(tmp_path, capsys):
    from core.phantom import write_phantom
    d = tmp_path / "il"
    write_phantom(d, views="interleaved", n_frames=2, seed=3, image_size_px=64)
    rc = main(["track", str(d / "trial"), "--init", str(d / "init"), "--out", str(tmp_path / "o"),
               "--method", "aimt", "--resume"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "aimt does not resume" in err[0], err
    assert not (tmp_path / "o").exists()
