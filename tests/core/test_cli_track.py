"""`kneetrack track` / `kneetrack demo` command-line contract on a small phantom."""
from __future__ import annotations

import numpy as np
import pytest

from app.cli import main
from core.io.tra import read_tra
from core.phantom import write_phantom


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli") / "ph"
    write_phantom(d, views="ml", n_frames=3, seed=5, image_size_px=128)
    return d


def test_track_writes_outputs_and_refuses_overwrite(small, tmp_path, capsys):
    out = tmp_path / "out"
    rc = main(["track", str(small / "trial" / "trial.toml"), "--method", "single", "--init", str(small / "init"),
               "--out", str(out), "--bones", "tibia", "--instants", "0:2", "--quiet"])
    assert rc == 0
    P = read_tra(out / "tibia.tra")
    assert P.shape == (3, 4, 4)
    assert np.all(np.isfinite(P[:2])) and np.all(np.isnan(P[2]))  # only instants 0, 1 tracked
    truth = read_tra(small / "truth" / "tibia.tra")
    assert np.linalg.norm(P[0][:3, 3] - truth[0][:3, 3]) < 8.0  # started 3 mm / 3 deg off
    head = (out / "timeline.csv").read_text().splitlines()
    assert head[0].startswith("index,time_s,score_tibia,seconds_tibia,") and len(head) == 4
    assert head[0].endswith(",flagged_tibia")          # then the confidence figures (core.analysis.confidence)
    before = (out / "tibia.tra").read_bytes()
    rc = main(["track", str(small / "trial"), "--init", str(small / "init"), "--out", str(out), "--bones", "tibia",
               "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--force" in err[0]
    assert (out / "tibia.tra").read_bytes() == before  # nothing lost


def test_track_bad_input_one_line(small, tmp_path, capsys):
    rc = main(["track", str(small / "trial"), "--init", str(tmp_path / "nope"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "nope" in err[0] and "Traceback" not in err[0]
    bad = tmp_path / "init"
    bad.mkdir()
    (bad / "femur.tra").write_text(",".join(["NaN"] * 16) + "\n")
    (bad / "tibia.tra").write_text("1,2,3\n")
    rc = main(["track", str(small / "trial"), "--init", str(bad), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "femur.tra" in err[0]


def test_demo_tracks_and_reports(tmp_path, capsys):
    rc = main(["demo", "--out", str(tmp_path / "demo"), "--frames", "2", "--size", "128"])
    out = capsys.readouterr().out
    assert rc == 0
    assert "mmTRE" in out and "femur" in out and "tibia" in out
    assert (tmp_path / "demo" / "out_single" / "femur.tra").is_file()


@pytest.mark.slow
def test_two_processes_track_the_same_poses(tmp_path):
    # femur in this process, tibia in the helper process: identical to one process
    from core.io.trial import load_trial
    from core.runs.config import load_run_config
    from core.runs.pipeline import track_trial
    d = tmp_path / "ph"
    write_phantom(d, views="ml", n_frames=5, seed=2, image_size_px=128)
    trial = load_trial(d / "trial")
    one = tmp_path / "one.toml"
    one.write_text("[tracking]\nprocesses = 1\n")
    r2 = track_trial(trial, d / "init", tmp_path / "o2", load_run_config(), bones=["femur", "tibia"])
    r1 = track_trial(trial, d / "init", tmp_path / "o1", load_run_config(one), bones=["femur", "tibia"])
    assert len(r1.result.tracked()) == len(r2.result.tracked()) == 5
    for b in ("femur", "tibia"):
        P1, P2 = read_tra(tmp_path / "o1" / f"{b}.tra"), read_tra(tmp_path / "o2" / f"{b}.tra")
        assert np.all(np.isfinite(P2))
        np.testing.assert_array_equal(P1, P2)
