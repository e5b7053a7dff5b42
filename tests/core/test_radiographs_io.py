"""Radiograph sequences: folders of 8/16-bit PNG/TIFF, video files, laziness, errors."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import tifffile

from core.errors import InputError, OutputExistsError
from core.io.radiographs import FrameSequence, open_frames, write_frames_png
from tests.conftest import shared_data_dir


def _frames_u8(n=5, h=12, w=17, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, size=(h, w), dtype=np.uint8) for _ in range(n)]


def test_png_folder_round_trip_8bit(tmp_path):
    frames = _frames_u8()
    paths = write_frames_png(tmp_path / "cam1", frames)
    assert [p.name for p in paths] == [f"frame_{i:06d}.png" for i in range(5)]
    seq = open_frames(tmp_path / "cam1")
    assert len(seq) == 5 and seq.shape_hw == (12, 17) and seq.names[0] == "frame_000000.png"
    for i in (0, 3, -1):
        img = seq[i]
        assert img.dtype == np.float32 and img.shape == (12, 17)
        np.testing.assert_array_equal(img, frames[i].astype(np.float32) / np.float32(255))
    assert seq[4] is seq[-1]  # cached
    with pytest.raises(IndexError):
        seq[5]
    with pytest.raises(OutputExistsError):
        write_frames_png(tmp_path / "cam1", frames)
    write_frames_png(tmp_path / "cam1", frames[:2], overwrite=True)  # shorter: stale frames go
    assert len(open_frames(tmp_path / "cam1")) == 2
    with pytest.raises(InputError, match="single image"):
        open_frames(tmp_path / "cam1" / "frame_000000.png")


def test_png_16bit_and_row_zero_is_top(tmp_path):
    a = np.zeros((8, 6), np.uint16)
    a[0, :] = 65535  # top row white
    a[7, 5] = 32768
    write_frames_png(tmp_path / "f", [a])
    img = open_frames(tmp_path / "f")[0]
    assert np.all(img[0] == 1.0) and img[7, 5] == pytest.approx(32768 / 65535) and img[1:7].max() == 0


def test_tiff_folder_sorted_by_name_8_and_16_bit(tmp_path):
    d = tmp_path / "cam2"
    d.mkdir()
    a16 = np.full((9, 10), 65535 // 4, np.uint16)
    a8 = np.full((9, 10), 51, np.uint8)
    tifffile.imwrite(str(d / "b_0002.tiff"), a16)
    tifffile.imwrite(str(d / "a_0001.tif"), a8)
    (d / "notes.txt").write_text("ignored")
    seq = open_frames(d)
    assert seq.names == ["a_0001.tif", "b_0002.tiff"]
    assert seq[0][0, 0] == pytest.approx(0.2) and seq[1][0, 0] == pytest.approx((65535 // 4) / 65535)


def test_rgb_frame_becomes_gray(tmp_path):
    d = tmp_path / "rgb"
    d.mkdir()
    bgr = np.zeros((4, 5, 3), np.uint8)
    bgr[..., 2] = 255  # pure red in OpenCV's BGR order
    cv2.imwrite(str(d / "0.png"), bgr)
    img = open_frames(d)[0]
    assert img.shape == (4, 5) and img[0, 0] == pytest.approx(0.299, abs=1e-3)


def test_lru_cache_is_small(tmp_path):
    write_frames_png(tmp_path / "many", _frames_u8(n=30, h=4, w=4))
    seq = FrameSequence(tmp_path / "many", cache_frames=3)
    for i in range(30):
        seq[i]
    assert len(seq._cache) == 3 and set(seq._cache) == {27, 28, 29}


def test_video_file_seek_and_sequential(tmp_path):
    p = tmp_path / "cam.avi"
    h, w, n = 32, 48, 8
    vw = cv2.VideoWriter(str(p), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, (w, h), isColor=False)
    if not vw.isOpened():
        pytest.skip("this OpenCV build cannot write MJPG video")
    levels = [20 + 30 * i for i in range(n)]  # planted: frame i is uniformly grey level i
    for g in levels:
        vw.write(np.full((h, w), g, np.uint8))
    vw.release()
    seq = open_frames(p)
    assert seq.is_video and len(seq) == n and seq.shape_hw == (h, w)
    for i in (5, 2, 3, 4, 7, 0):  # random access then sequential reads
        assert abs(float(seq[i].mean()) - levels[i] / 255) < 3 / 255, i
    seq.close()


def test_errors_name_file(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no .tif"):
        open_frames(tmp_path / "empty")
    with pytest.raises(InputError, match="not found"):
        open_frames(tmp_path / "missing")
    d = tmp_path / "mixed"
    write_frames_png(d, [np.zeros((4, 4), np.uint8)])
    cv2.imwrite(str(d / "frame_000001.png"), np.zeros((5, 4), np.uint8))
    seq = open_frames(d)
    with pytest.raises(InputError) as ei:
        seq.check_sizes()
    assert "frame_000001.png" in str(ei.value) and "differs" in str(ei.value)
    with pytest.raises(InputError, match="frame_000001.png"):
        seq[1]
    bad = tmp_path / "bad"
    write_frames_png(bad, [np.zeros((4, 4), np.uint8)] * 2)
    (bad / "frame_000001.png").write_bytes(b"\x89PNG\r\n\x1a\n" + b"\0" * 30)
    with pytest.raises(InputError, match="frame_000001.png"):
        open_frames(bad)[1]
    (tmp_path / "x.avi").write_bytes(b"not a video")
    with pytest.raises(InputError, match="x.avi"):
        open_frames(tmp_path / "x.avi")


def test_real_autoscoper_radiographs():
    d = shared_data_dir("autoscoper_sample/radiographs/cam01")
    seq = open_frames(d)
    assert len(seq) == 3 and seq.shape_hw == (1760, 1760)
    seq.check_sizes()
    img = seq[1]
    assert img.dtype == np.float32 and 0.0 <= img.min() and img.max() <= 1.0
    # Black circle outside the image intensifier: corners dark, centre brighter.
    assert img[:40, :40].mean() < 0.1 and img[700:1060, 700:1060].mean() > img[:40, :40].mean() + 0.1


@pytest.mark.parametrize("name, n", [("xr_rad_uln_cam01_UND.0138.tif", 138), ("cam1_0138.tif", 138),
                                     ("cam0138.TIFF", 138), ("frame_000000.png", 0), ("noframe.tif", None),
                                     ("trial3.0002.png", 2)])
def test_frame_number_from_name(name, n):
    from core.io.radiographs import frame_number_from_name
    assert frame_number_from_name(name) == n


def test_frame_numbers_of_a_folder(tmp_path):
    d = tmp_path / "cam"
    d.mkdir()
    for n in (2, 99, 158):
        tifffile.imwrite(str(d / f"x_UND.{n:04d}.tif"), np.zeros((4, 5), np.uint16))
    seq = open_frames(d)
    np.testing.assert_array_equal(seq.frame_numbers, [2, 99, 158]) and seq.frame_numbers_problem is None
    for n in (5, 10):   # not zero-padded: name order 10, 158?, ... is not number order
        tifffile.imwrite(str(d / f"y{n}.tif"), np.zeros((4, 5), np.uint16))
    seq = open_frames(d)
    assert seq.frame_numbers is None and "do not increase" in seq.frame_numbers_problem
    tifffile.imwrite(str(d / "z.tif"), np.zeros((4, 5), np.uint16))
    assert "carry no frame number" in open_frames(d).frame_numbers_problem
