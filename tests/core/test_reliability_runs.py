"""Issue 19: outputs committed as a set, interruption keeps a partial folder, --resume, lost bones.

A 3-frame 64 px single-plane phantom tracked with a minimal schedule (one Gauss-Newton stage of
3 evaluations per instant, one process, no confidence pass): the tests are about what is written
and when, not about accuracy, except where a planted truth is recovered (stated tolerance).
"""
from __future__ import annotations

import numpy as np
import pytest

from app.cli import main
from core.errors import InputError, RunInterrupted
from core.io.timeline import read_timeline_csv
from core.io.tra import read_tra
from core.runs.outputs import partial_dir, read_manifest, verify_folder
from tiny_schedules import TINY


@pytest.fixture(scope="module")
def ph(tmp_path_factory):
    from core.phantom import write_phantom
    d = tmp_path_factory.mktemp("relrun") / "ph"
    write_phantom(d, views="ml", n_frames=3, seed=7, image_size_px=64)
    (d / "tiny.toml").write_text(TINY)
    return d


@pytest.fixture(scope="module")
def complete(ph, tmp_path_factory):
    """A complete run of both bones (the reference every test compares with)."""
    out = tmp_path_factory.mktemp("ref") / "out"
    assert _track(ph, out) == 0
    return out


def _track(ph, out, *extra):
    return main(["track", str(ph / "trial"), "--init", str(ph / "init"), "--out", str(out), "--quiet",
                 "--config", str(ph / "tiny.toml"), *extra])


def _snapshot(folder) -> dict:
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()}


def test_complete_run_has_a_manifest_listing_every_file(complete):
    doc = verify_folder(complete)
    assert doc["status"] == "complete" and doc["done"] == [0, 1, 2]
    assert sorted(doc["files"]) == ["femur.tra", "kinematics.csv", "ligaments.csv", "tibia.tra", "timeline.csv"]
    _, cols = read_timeline_csv(complete / "timeline.csv")
    assert np.all(cols["lost_femur"] == 0) and np.all(cols["lost_tibia"] == 0)
    assert not list(complete.parent.glob(".out.tmp-*"))          # no temporary folder left


class _InterruptAfter:
    """A progress bar whose n-th update is a Ctrl-C (a KeyboardInterrupt at that moment)."""

    n = 1

    def __init__(self, total, label, enabled=True):
        self.k = 0

    def update(self, text=""):
        self.k += 1
        if self.k == type(self).n:
            raise KeyboardInterrupt

    def close(self):
        pass


@pytest.mark.slow
def test_ctrl_c_keeps_old_results_and_a_partial_folder_then_resume(ph, complete, tmp_path, monkeypatch, capsys):
    import shutil
    out = tmp_path / "out"
    shutil.copytree(complete, out)
    before = _snapshot(out)
    (out / "notes.txt").write_text("mine\n")
    import app.commands.track as track_cmd
    _InterruptAfter.n = 1
    monkeypatch.setattr(track_cmd, "Progress", _InterruptAfter)
    rc = main(["track", str(ph / "trial"), "--init", str(ph / "init"), "--out", str(out), "--force",
               "--config", str(ph / "tiny.toml")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 130 and "interrupted" in err[-1] and "--resume" in err[-1]
    after = _snapshot(out)
    assert after.pop("notes.txt") == b"mine\n" and after == before     # complete old results untouched
    part = partial_dir(out)
    doc = verify_folder(part)
    assert doc["status"] == "partial" and doc["done"] == [0]
    P = read_tra(part / "femur.tra")
    assert np.all(np.isfinite(P[0])) and np.all(np.isnan(P[1:]))
    # resume: only instants 1, 2 are tracked, from the kept chain: the same poses as the uninterrupted run
    monkeypatch.undo()
    assert _track(ph, out, "--resume", "--force") == 0
    for b in ("femur", "tibia"):
        np.testing.assert_array_equal(read_tra(out / f"{b}.tra"), read_tra(complete / f"{b}.tra"))
    assert not part.exists() and (out / "notes.txt").read_text() == "mine\n"
    assert read_manifest(out)["status"] == "complete"


def test_cancel_without_force_and_no_old_results(ph, tmp_path):
    from core.cancel import CancelToken
    from core.io.trial import load_trial
    from core.runs.config import load_run_config
    from core.runs.pipeline import track_trial
    tok = CancelToken()

    class CancelAfterFirst(_InterruptAfter):
        def update(self, text=""):
            tok.cancel()

    out = tmp_path / "o"
    with pytest.raises(RunInterrupted) as e:
        track_trial(load_trial(ph / "trial"), ph / "init", out, load_run_config(ph / "tiny.toml"),
                    progress=CancelAfterFirst, cancel=tok)
    assert not out.exists() and e.value.partial == partial_dir(out)
    assert read_manifest(partial_dir(out))["done"] == [0]
    with pytest.raises(InputError, match="no interrupted run"):
        track_trial(load_trial(ph / "trial"), ph / "init", tmp_path / "other", load_run_config(ph / "tiny.toml"),
                    resume=True)


def test_force_with_fewer_bones_replaces_the_whole_old_run(ph, complete, tmp_path):
    import shutil
    out = tmp_path / "out"
    shutil.copytree(complete, out)
    assert _track(ph, out, "--bones", "femur", "--force") == 0
    names = sorted(p.name for p in out.iterdir())
    assert names == ["femur.tra", "run.json", "timeline.csv"]       # no stale tibia.tra / kinematics.csv
    verify_folder(out)


def test_force_on_some_instants_keeps_the_others(ph, complete, tmp_path):
    import shutil
    out = tmp_path / "out"
    shutil.copytree(complete, out)
    old = {b: read_tra(out / f"{b}.tra") for b in ("femur", "tibia")}
    _, old_cols = read_timeline_csv(out / "timeline.csv")
    assert _track(ph, out, "--instants", "0:1", "--force") == 0
    _, cols = read_timeline_csv(out / "timeline.csv")
    for b in ("femur", "tibia"):
        P = read_tra(out / f"{b}.tra")
        np.testing.assert_array_equal(P[1:], old[b][1:])           # instants 1, 2 of the earlier run kept
        assert np.all(np.isfinite(P[0]))
        np.testing.assert_array_equal(cols[f"score_{b}"][1:], old_cols[f"score_{b}"][1:])
    assert read_manifest(out)["done"] == [0, 1, 2]


def test_lost_bone_is_marked_the_other_goes_on_exit_4(ph, complete, tmp_path, monkeypatch, capsys):
    """Planted loss: the tibia cannot be registered at instant 1 (as if it projected outside every image)."""
    from core.registration.costs import CostFactory
    orig = CostFactory.views

    def views(self, bone, T, index, scale, roi_pad_px):
        if bone == "tibia" and index == 1:
            raise InputError(f"instant {index}: bone {bone} projects outside every image")
        return orig(self, bone, T, index, scale, roi_pad_px)

    monkeypatch.setattr(CostFactory, "views", views)
    out = tmp_path / "out"
    rc = _track(ph, out)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 4 and "1 of 3 instant(s) lost" in err[-1]
    tib, fem = read_tra(out / "tibia.tra"), read_tra(out / "femur.tra")
    assert np.all(np.isnan(tib[1])) and np.all(np.isfinite(tib[[0, 2]])) and np.all(np.isfinite(fem))
    _, cols = read_timeline_csv(out / "timeline.csv")
    np.testing.assert_array_equal(cols["lost_tibia"], [0, 1, 0])
    np.testing.assert_array_equal(cols["lost_femur"], [0, 0, 0])
    assert read_manifest(out)["lost"] == {"femur": [], "tibia": [1]}
    # re-acquired at instant 2 from its last pose (instant 0, two frames of motion away): as close to the
    # planted truth as the run without the loss gets there, within 2 mm (the minimal schedule on 64 px
    # images is itself several mm off), and the femur's poses are those of the run without the loss
    truth = read_tra(ph / "truth" / "tibia.tra")
    ref = read_tra(complete / "tibia.tra")
    err, ref_err = (np.linalg.norm(P[2][:3, 3] - truth[2][:3, 3]) for P in (tib, ref))
    assert err < ref_err + 2.0, (err, ref_err)
    np.testing.assert_array_equal(fem, read_tra(complete / "femur.tra"))
