"""MayaCam 2.0 / 1.0 calibrations: round trips, real XMALab files, malformed input."""
from __future__ import annotations

import warnings

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.geometry.camera import Camera
from core.errors import InputError
from core.io.calibration import (read_calibration, read_mayacam1, read_mayacam2, write_mayacam1,
                                 write_mayacam2)
from tests.conftest import shared_data_dir

REAL = ("xr_calib_left_knee_cam01.txt", "xr_calib_left_knee_cam02.txt")


def _camera(seed=0, fx=8700.0, fy=None, W=1760, H=1600) -> Camera:
    """A planted biplane-like camera: source ~1.4 m from the origin, looking at it."""
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    src = -R.T @ np.array([0.0, 0.0, 1400.0]) + rng.normal(scale=20, size=3)
    t = -R @ src
    fy = fx if fy is None else fy
    K = np.array([[fx, 0.0, 790.3], [0.0, fy, 871.9], [0.0, 0.0, 1.0]])
    return Camera(K, R, t, W, H, "cam")


def _points(n=50, seed=1) -> np.ndarray:
    return np.random.default_rng(seed).uniform(-150, 150, size=(n, 3))


def test_mayacam2_round_trip_exact(tmp_path):
    cam = _camera()
    write_mayacam2(tmp_path / "c.txt", cam)
    back = read_calibration(tmp_path / "c.txt")
    assert (back.width_px, back.height_px) == (1760, 1600)
    np.testing.assert_allclose(back.K, cam.K, atol=1e-9)
    np.testing.assert_allclose(back.R, cam.R, atol=1e-12)
    np.testing.assert_allclose(back.t_mm, cam.t_mm, atol=1e-9)
    text = (tmp_path / "c.txt").read_text().splitlines()
    # XMALab layout: headers, W,H, blank separators.
    assert text[0] == "image size" and text[1] == "1760,1600" and text[2] == ""
    assert text[3] == "camera matrix" and text[7] == "" and text[8] == "rotation"
    assert text[12] == "" and text[13] == "translation" and len(text) >= 17


def test_mayacam_2_to_1_to_2_preserves_projection(tmp_path):
    cam = _camera(seed=3)
    pts = _points()
    write_mayacam2(tmp_path / "a.txt", cam)
    c2 = read_mayacam2(tmp_path / "a.txt")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # square pixels: no warning
        write_mayacam1(tmp_path / "b.csv", c2)
    c1 = read_mayacam1(tmp_path / "b.csv")
    write_mayacam2(tmp_path / "c.txt", c1)
    c3 = read_calibration(tmp_path / "c.txt")
    err = np.abs(c3.project(pts) - cam.project(pts)).max()
    assert err < 1e-6, err
    np.testing.assert_allclose(c3.source_world_mm, cam.source_world_mm, atol=1e-6)
    assert (c3.width_px, c3.height_px) == (cam.width_px, cam.height_px)


def test_mayacam1_layout_and_principal_point_convention(tmp_path):
    cam = _camera(seed=4, W=1024, H=800)
    write_mayacam1(tmp_path / "b.csv", cam)
    rows = [list(map(float, ln.split(","))) for ln in (tmp_path / "b.csv").read_text().splitlines() if ln]
    assert len(rows) == 5 and all(len(r) == 3 for r in rows)
    np.testing.assert_allclose(rows[0], cam.source_world_mm, atol=1e-9)
    cx, cy = cam.principal_point_px
    # 1-based principal point, v measured from the bottom; Z = -(fx+fy)/2.
    np.testing.assert_allclose(rows[3], [cx + 1, (800 - 1 - cy) + 1, -cam.K[0, 0]], atol=1e-9)
    assert rows[4][1:] == [1024, 800]


def test_mayacam1_with_unequal_focal_lengths_warns(tmp_path):
    cam = _camera(seed=5, fx=8700.0, fy=8720.0)
    with pytest.warns(UserWarning, match="fx"):
        write_mayacam1(tmp_path / "b.csv", cam)
    back = read_mayacam1(tmp_path / "b.csv")
    assert back.K[0, 0] == pytest.approx(8710.0) and back.K[1, 1] == pytest.approx(8710.0)


def test_real_xmalab_calibrations():
    d = shared_data_dir("autoscoper_sample/calibration")
    cams = [read_calibration(d / f) for f in REAL]
    for cam in cams:
        assert (cam.width_px, cam.height_px) == (1760, 1760)
        dist = np.linalg.norm(cam.source_world_mm)
        assert 1360.0 < dist < 1490.0, dist  # "about 1.37-1.48 m"
        # The world origin (the calibration object) is in front of the camera and in the image.
        assert cam.to_cam(np.zeros((1, 3)))[0, 2] > 0
        u, v = cam.project(np.zeros((1, 3)))[0]
        assert 0 <= u < 1760 and 0 <= v < 1760
        fx, fy = cam.focal_length_px
        assert 8000 < fx < 9500 and abs(fx - fy) / fx < 0.01
    # Measured: the optical axes are 51.9 deg apart in this sample (the issue text says
    # "near-orthogonal"; it is not). The central rays must nearly meet (a biplane set-up).
    ang = np.degrees(np.arccos(cams[0].optical_axis_world @ cams[1].optical_axis_world))
    assert 45.0 < ang < 60.0, ang
    uv = np.array([[879.5, 879.5]])
    s1, s2 = cams[0].source_world_mm, cams[1].source_world_mm
    d1, d2 = cams[0].pixel_rays_world(uv)[0], cams[1].pixel_rays_world(uv)[0]
    n = np.cross(d1, d2)
    gap_mm = abs((s1 - s2) @ n) / np.linalg.norm(n)
    assert gap_mm < 30.0, gap_mm


def test_real_calibration_survives_1_0_round_trip(tmp_path):
    d = shared_data_dir("autoscoper_sample/calibration")
    cam = read_calibration(d / REAL[0])
    K = cam.K.copy()
    K[1, 1] = K[0, 0]  # square pixels: MayaCam 1.0 holds one focal length
    sq = Camera(K, cam.R, cam.t_mm, cam.width_px, cam.height_px)
    write_mayacam1(tmp_path / "c.csv", sq)
    back = read_calibration(tmp_path / "c.csv")
    pts = _points()
    assert np.abs(back.project(pts) - sq.project(pts)).max() < 1e-6


GOOD = "image size\n100,80\n\ncamera matrix\n1000,0,50\n0,1000,40\n0,0,1\n\nrotation\n1,0,0\n0,1,0\n0,0,1\n\ntranslation\n0\n0\n1000\n"


@pytest.mark.parametrize("text, words", [
    ("", "empty"),
    (GOOD.split("translation")[0], "translation"),                 # truncated
    (GOOD.replace("1000,0,50", "1000,0"), "expected 3 numbers"),   # wrong number of values
    (GOOD.replace("1000,0,50", "1000,x,50"), "not a number"),
    (GOOD.replace("1000,0,50", "nan,0,50"), "non-finite"),
    (GOOD.replace("rotation\n1,0,0", "rotation\n1,0.3,0"), "rotation"),  # non-orthonormal R
    (GOOD.replace("100,80", "100,0"), "image size"),
    (GOOD.replace("1000,0,50", "-1000,0,50"), "focal"),
])
def test_malformed_mayacam2_names_file(tmp_path, text, words):
    p = tmp_path / "bad_cam.txt"
    p.write_text(text)
    with pytest.raises(InputError) as ei:
        read_calibration(p)
    msg = str(ei.value)
    assert str(p) in msg and words in msg and "\n" not in msg


def test_good_minimal_mayacam2_reads(tmp_path):
    p = tmp_path / "ok.txt"
    p.write_text(GOOD)
    cam = read_calibration(p)
    np.testing.assert_allclose(cam.project(np.array([[0.0, 0.0, 0.0]])), [[50.0, 40.0]])


@pytest.mark.parametrize("text, words", [
    ("1,2,3\n0,0,0\n", "expected 5 lines"),
    ("1,2,3\n0,0,0\n0,0,0\n10,10,-1000\n1,100\n", "expected 3 numbers"),
    ("1,2,3\n0,0,0\n0,0,0\n10,10,1000\n1,100,80\n", "negative"),
    ("1,2,3\n0,nan,0\n0,0,0\n10,10,-1000\n1,100,80\n", "non-finite"),
])
def test_malformed_mayacam1_names_file(tmp_path, text, words):
    p = tmp_path / "bad_cam.csv"
    p.write_text(text)
    with pytest.raises(InputError) as ei:
        read_calibration(p)
    assert str(p) in str(ei.value) and words in str(ei.value)


def test_missing_calibration(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_calibration(tmp_path / "nope.txt")
