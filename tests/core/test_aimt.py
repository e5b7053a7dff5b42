"""AIMT, interleaved biplane tracking (core/registration/aimt.py) through ``kneetrack track --method aimt``.

Planted truth: a small interleaved phantom (128 px, 6 frames per camera = 12
instants, a quarter of the flexion profile) whose bone poses are known; AIMT
must recover them. Bad input: trials AIMT cannot track get a one-line error
before any work.
"""
from __future__ import annotations

import re
import shutil

import numpy as np
import pytest

from app.cli import main
from core.errors import InputError
from core.io.timeline import read_timeline_csv
from core.io.tra import read_tra
from core.io.trial import load_trial
from core.phantom import write_phantom
from core.registration.aimt import PseudoSyncImages, check_interleaved
from core.registration.frame_interpolation import Synthesised
from core.runs.pipeline import METHODS, check_run


@pytest.fixture(scope="module")
def inter(tmp_path_factory):
    d = tmp_path_factory.mktemp("aimt") / "ph"
    write_phantom(d, views="interleaved", n_frames=6, seed=2, image_size_px=128, motion_fraction=0.25)
    return d


def _centre_err_mm(P, T, c):
    return np.linalg.norm((P[:, :3, :3] @ c + P[:, :3, 3]) - (T[:, :3, :3] @ c + T[:, :3, 3]), axis=1)


@pytest.mark.slow
def test_aimt_recovers_a_planted_interleaved_motion(inter, tmp_path, capsys):
    out, interp = tmp_path / "out", tmp_path / "interp"
    cfg = tmp_path / "one.toml"
    # one process; the keyframe's final full-resolution stages off (they are not AIMT's and cost most of the test)
    cfg.write_text("[tracking]\nkeyframe_final_levels = []\n[aimt]\nprocesses = 1\n")
    rc = main(["track", str(inter / "trial" / "trial.toml"), "--method", "aimt", "--init", str(inter / "init"),
               "--out", str(out), "--save-interpolated", str(interp), "--config", str(cfg), "--quiet"])
    assert rc == 0, capsys.readouterr().err
    trial = load_trial(inter / "trial")
    n = trial.timeline().n_instants
    assert n == 12 and trial.timeline().is_interleaved
    for b in ("femur", "tibia"):
        P, T = read_tra(out / f"{b}.tra"), read_tra(inter / "truth" / f"{b}.tra")
        c = trial.load_volume(b).centre_model_mm()
        err = _centre_err_mm(P, T, c)
        # stated tolerance: the bone centre within 1.0 mm at every instant (a pixel is 1.9 mm at the knee
        # here; the start was 3 mm / 3 deg off), 0.5 mm on average
        assert err.max() < 1.0 and err.mean() < 0.5, (b, err)
    times, cols = read_timeline_csv(out / "timeline.csv")
    head = (out / "timeline.csv").read_text().splitlines()[0].split(",")
    assert head[:2] == ["index", "time_s"]
    # which camera was real (alternating) and how the other view was made: 1 interpolated, 2 extrapolated
    # at the ends (cam2 has no frame before instant 0, cam1 none after instant 11)
    assert cols["real_camera"].tolist() == [0, 1] * 6
    assert cols["interp_mode"][0] == 2 and cols["interp_mode"][-1] == 2 and np.all(cols["interp_mode"][1:-1] == 1)
    for b in ("femur", "tibia"):
        r = cols[f"interp_reliability_{b}"]
        assert np.all((r >= 0) & (r <= 1))
    pngs = sorted(p.name for p in interp.glob("*.png"))
    assert len(pngs) == 2 * n and "cam2_0000.png" in pngs and "cam1_0001_reliability.png" in pngs


def test_aimt_is_a_method_and_needs_an_interleaved_trial(inter, tmp_path):
    assert "aimt" in METHODS
    trial = load_trial(inter / "trial" / "trial.toml")
    bones, instants = check_run(trial, "aimt", None, None)
    assert bones == ["femur", "tibia"] and len(instants) == 12
    # a synchronous trial: both cameras at the same times
    sync = tmp_path / "sync"
    shutil.copytree(inter / "trial", sync)
    toml = (sync / "trial.toml").read_text()
    (sync / "trial.toml").write_text(re.sub(r"first_frame_time_s = [0-9.e-]+", "first_frame_time_s = 0.0", toml))
    with pytest.raises(InputError, match=r"instant 0 is imaged by both cameras.*interleaved"):
        check_run(load_trial(sync / "trial.toml"), "aimt", None, None)


def _copy_with(inter, dst, *, drop: list[str], numbers: bool = True):
    shutil.copytree(inter / "trial", dst)
    for name in drop:
        (dst / "radiographs" / "cam2" / name).unlink()
    if numbers:   # frames timed by the numbers in their names, so missing frames leave a gap
        toml = (dst / "trial.toml").read_text()
        (dst / "trial.toml").write_text(toml.replace('frames = "radiographs/cam2"',
                                                     'frames = "radiographs/cam2"\nframe_numbers = "names"'))
    return dst / "trial.toml"


def test_bad_interleaved_trials_get_one_line_errors(inter, tmp_path, capsys):
    # one camera missing frames: cam2's frames 2 and 3 gone (a gap of 3 frame periods)
    gap = _copy_with(inter, tmp_path / "gap", drop=["frame_0002.png", "frame_0003.png"])
    with pytest.raises(InputError, match=r"camera cam2 has no frame between .* missing frames"):
        check_interleaved(load_trial(gap))
    rc = main(["track", str(gap), "--method", "aimt", "--init", str(inter / "init"), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "cam2" in err[0] and "trial.toml" in err[0]
    assert not (tmp_path / "o").exists() or not any((tmp_path / "o").iterdir())
    # one camera with a single frame
    one = _copy_with(inter, tmp_path / "one", drop=[f"frame_{k:04d}.png" for k in range(1, 6)], numbers=False)
    with pytest.raises(InputError, match="camera cam2 has 1 frame"):
        check_interleaved(load_trial(one))
    # a single-plane trial
    single = tmp_path / "single"
    shutil.copytree(inter / "trial", single)
    toml = (single / "trial.toml").read_text()
    (single / "trial.toml").write_text(toml[:toml.index("[[cameras]]", toml.index("[[cameras]]") + 1)]
                                       + toml[toml.index("[[bones]]"):])
    with pytest.raises(InputError, match="needs an interleaved biplane trial"):
        check_run(load_trial(single / "trial.toml"), "aimt", None, None)
    # --save-interpolated without aimt
    rc = main(["track", str(inter / "trial"), "--method", "single", "--init", str(inter / "init"),
               "--out", str(tmp_path / "o2"), "--save-interpolated", str(tmp_path / "i")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--method aimt" in err[0]


def test_pseudo_synchronous_images_mask_the_unreliable(inter):
    trial = load_trial(inter / "trial")
    imgs = PseudoSyncImages(trial, reliability_min=0.5)
    assert imgs.views_at(1) == ["cam2"]
    img = np.asarray(trial.frames("cam1")[0], np.float32)
    rel = np.ones(img.shape, np.float32)
    rel[:, :40] = 0.2                                  # left part unreliable
    imgs.set_synthetic("cam1", 1, Synthesised(img, rel, "interpolated", 0.5, (0, 1)))
    assert imgs.views_at(1) == ["cam1", "cam2"]
    f = imgs.fixed_image("cam1", 1, 1.0)
    assert not f.fov_mask[:, :40].any() and f.fov_mask[20:100, 60:100].all()
    imgs.drop_synthetic_except({5})
    assert imgs.views_at(1) == ["cam2"]
