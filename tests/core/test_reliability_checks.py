"""Issue 19: checks before any work of every radiograph and of the initial poses' view.

Planted defects in a 5-frame 64 px single-plane phantom: a blank (all-black, or constant) frame in
the middle of the trial, a float TIFF frame with a NaN pixel among good ones, a keyframe pose
moved 2 m sideways (its bone projects outside the image) or behind the X-ray source. Each must be
a one-line error (exit 2) naming the file (and the line / bone / instant / camera for the pose)
before any work: no output folder is made. A good trial passes the same checks.
"""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from app.cli import main
from core.errors import InputError
from core.io.radiographs import open_frames
from core.io.tra import read_tra, write_tra
from core.io.trial import check_for_run, check_init_in_view, load_trial


@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    from core.phantom import write_phantom
    d = tmp_path_factory.mktemp("relchk") / "ph"
    write_phantom(d, views="ml", n_frames=5, seed=4, image_size_px=64)
    return d


@pytest.fixture
def ph(phantom, tmp_path):
    d = tmp_path / "ph"
    shutil.copytree(phantom, d)
    return d


def _track(ph, capsys):
    out = ph / "out"
    rc = main(["track", str(ph / "trial"), "--init", str(ph / "init"), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert not out.exists()                                  # refused before any work
    return rc, err


@pytest.mark.parametrize("value", [0, 37])
def test_blank_frame_in_mid_trial_is_refused(ph, capsys, value):
    import cv2
    frame = ph / "trial" / "radiographs" / "cam1" / "frame_0002.png"
    cv2.imwrite(str(frame), np.full((64, 64), value, np.uint16))
    rc, err = _track(ph, capsys)
    assert rc == 2 and len(err) == 1, err
    assert str(frame) in err[0] and "blank radiograph" in err[0] and f"every pixel {value}" in err[0]


def test_good_trial_passes_every_check(phantom):
    trial = load_trial(phantom / "trial")
    from core.runs.pipeline import read_init_poses
    init = read_init_poses(phantom / "init", ["femur", "tibia"], trial.timeline().n_instants, trial=trial)
    check_for_run(trial, frames="all", init=init, init_dir=phantom / "init")      # no error
    assert trial.frames("cam1").check_frames() == 5


def test_float_tiff_frames_nan_and_size(tmp_path):
    import tifffile
    d = tmp_path / "frames"
    d.mkdir()
    rng = np.random.default_rng(0)
    for i in range(4):
        tifffile.imwrite(d / f"f{i}.tif", rng.random((16, 20)).astype(np.float32) * 4000)
    assert open_frames(d).check_frames() == 4
    bad = rng.random((16, 20)).astype(np.float32)
    bad[3, 4] = np.nan
    tifffile.imwrite(d / "f2.tif", bad)
    with pytest.raises(InputError, match=r"f2\.tif: image has 1 NaN"):
        open_frames(d).check_frames()
    tifffile.imwrite(d / "f2.tif", rng.random((16, 21)).astype(np.float32))
    with pytest.raises(InputError, match=r"f2\.tif: frame size 21x16 differs"):
        open_frames(d).check_frames()
    (d / "f2.tif").write_bytes(b"II*\x00garbage")
    with pytest.raises(InputError, match=r"f2\.tif: unreadable image"):
        open_frames(d).check_frames()


def test_blank_video_frame(tmp_path):
    import cv2
    p = tmp_path / "v.avi"
    w = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 10, (32, 32), False)
    if not w.isOpened():
        pytest.skip("no MJPG writer in this OpenCV")
    rng = np.random.default_rng(1)
    for i in range(4):
        w.write(np.zeros((32, 32), np.uint8) if i == 2 else (rng.random((32, 32)) * 255).astype(np.uint8))
    w.release()
    with pytest.raises(InputError, match=r"v\.avi: frame 2 is a blank radiograph"):
        open_frames(p).check_frames()


def _moved_init(ph, shift_world_mm=None, behind=False):
    trial = load_trial(ph / "trial")
    P = read_tra(ph / "init" / "femur.tra")
    k = int(np.flatnonzero(np.all(np.isfinite(P.reshape(len(P), 16)), axis=1))[0])
    cam = trial.camera("cam1")
    if behind:       # mirrored through the source along the optical axis: behind the X-ray source
        src = cam.source_world_mm
        P[k][:3, 3] = src - (P[k][:3, 3] - src)
    else:
        P[k][:3, 3] += shift_world_mm
    write_tra(ph / "init" / "femur.tra", P, overwrite=True)
    return k


def test_init_pose_outside_the_image_is_refused(ph, capsys):
    trial = load_trial(ph / "trial")
    cam = trial.camera("cam1")
    sideways = cam.R[0] * 2000.0                     # 2 m along the image's u axis
    k = _moved_init(ph, sideways)
    rc, err = _track(ph, capsys)
    assert rc == 2 and len(err) == 1, err
    msg = err[0]
    assert str(ph / "init" / "femur.tra") in msg and f"line {k + 1} (instant {k})" in msg
    assert "bone femur projects outside camera cam1's 64x64 px image" in msg


def test_init_pose_behind_the_source_is_refused(ph, capsys):
    k = _moved_init(ph, behind=True)
    rc, err = _track(ph, capsys)
    assert rc == 2 and len(err) == 1, err
    assert f"femur.tra: line {k + 1} (instant {k}): bone femur is behind camera cam1's X-ray source" in err[0]


def test_init_pose_slightly_off_still_passes(phantom):
    """A pose 20 mm off (the bone still overlaps the image) is for the tracker, not an error."""
    trial = load_trial(phantom / "trial")
    P = read_tra(phantom / "init" / "femur.tra")
    P[np.all(np.isfinite(P.reshape(len(P), 16)), axis=1), 0, 3] += 20.0
    check_init_in_view(trial, {"femur": P}, phantom / "init")
