"""trial.toml read/validate/write (with the format extensions) and ``kneetrack info``."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tifffile
import trimesh
from scipy.spatial.transform import Rotation

from app.cli import main
from core.geometry.camera import Camera
from core.errors import InputError, OutputExistsError
from core.io.calibration import write_mayacam2
from core.io.meshes import write_mesh
from core.io.radiographs import write_frames_png
from core.io.trial import load_trial, problems, write_trial_toml
from core.io.volumes import write_volume_nifti
from core.geometry.volume import Volume

W, H = 40, 30
N_FRAMES = 4


def _camera(axis: str, dist_mm: float) -> Camera:
    """Camera on the +axis looking at the origin, image W x H, square pixels."""
    if axis == "x":
        R = Rotation.from_euler("y", -90, degrees=True).as_matrix()  # +z_cam = -x_world
    else:
        R = Rotation.from_euler("x", 90, degrees=True).as_matrix()   # +z_cam = -y_world
    src = -R[2] * dist_mm
    K = np.array([[400.0, 0, (W - 1) / 2], [0, 400.0, (H - 1) / 2], [0, 0, 1]])
    return Camera(K, R, -R @ src, W, H)


def _build_trial(root: Path, *, n2: int = N_FRAMES, mesh_shift_mm: float = 0.0) -> Path:
    """A tiny interleaved biplane trial with one bone; returns trial.toml."""
    write_mayacam2(root / "calibration" / "cam1.txt", _camera("x", 1400.0))
    write_mayacam2(root / "calibration" / "cam2.txt", _camera("y", 1450.0))
    rng = np.random.default_rng(0)
    write_frames_png(root / "radiographs" / "cam1", [rng.integers(0, 255, (H, W), dtype=np.uint8)
                                                     for _ in range(N_FRAMES)])
    write_frames_png(root / "radiographs" / "cam2", [rng.integers(0, 255, (H, W), dtype=np.uint8)
                                                     for _ in range(n2)])
    hu = np.full((10, 11, 12), -1000.0, np.float32)
    hu[3:7, 3:8, 3:9] = 1300.0
    write_volume_nifti(root / "volumes" / "femur.nii.gz", Volume.from_spacing(hu, (2.0, 2.0, 2.0),
                                                                              (-10.0, -10.0, -11.0)))
    box = trimesh.creation.box(extents=(6.0, 8.0, 10.0))
    box.apply_translation([mesh_shift_mm, 0, 0])
    write_mesh(root / "models" / "femur.stl", box)
    return write_trial_toml(
        root, "tiny_01", "right",
        cameras=[dict(name="cam1", calibration="calibration/cam1.txt", frames="radiographs/cam1",
                      frame_rate_hz=30, first_frame_time_s=0.0),
                 dict(name="cam2", calibration=root / "calibration" / "cam2.txt",
                      frames=root / "radiographs" / "cam2", frame_rate_hz=30.0, first_frame_time_s=1 / 60)],
        bones=[dict(name="femur", volume="volumes/femur.nii.gz", mesh="models/femur.stl")])


@pytest.fixture
def trial_toml(tmp_path) -> Path:
    return _build_trial(tmp_path / "trial")


def test_write_and_load_round_trip(trial_toml):
    text = trial_toml.read_text()
    assert text.startswith('format = "kneetrack-trial/1"\nname = "tiny_01"\nside = "right"\n')
    assert 'calibration = "calibration/cam2.txt"' in text  # absolute path written relative
    t = load_trial(trial_toml.parent)  # the folder works too
    assert t.path == trial_toml.resolve() and t.root == trial_toml.parent.resolve()
    assert (t.name, t.side) == ("tiny_01", "right")
    assert t.camera_names == ["cam1", "cam2"] and t.bone_names == ["femur"]
    c2 = t.cameras[1]
    assert c2.frame_rate_hz == 30.0 and c2.first_frame_time_s == pytest.approx(1 / 60, abs=1e-15)
    planted = _camera("y", 1450.0)
    pts = np.random.default_rng(1).uniform(-20, 20, (10, 3))
    np.testing.assert_allclose(t.camera("cam2").project(pts), planted.project(pts), atol=1e-9)
    assert t.camera("cam2").name == "cam2"
    tl = t.timeline()
    assert tl is t.timeline() and tl.n_instants == 2 * N_FRAMES and tl.is_interleaved
    seq = t.frames("cam1")
    assert len(seq) == N_FRAMES and seq.shape_hw == (H, W) and seq is t.frames("cam1")
    vol = t.load_volume("femur")
    assert vol is t.load_volume("femur") and vol.shape == (10, 11, 12)
    np.testing.assert_allclose(vol.spacing_mm, 2.0)
    mesh = t.load_mesh("femur")
    assert mesh is t.load_mesh("femur") and len(mesh.faces) == 12
    assert t.bone("femur").mask_path is None and t.bone("femur").voxel_size_mm is None
    with pytest.raises(KeyError, match="cam3"):
        t.camera("cam3")
    assert problems(t) == []


def test_write_refuses_overwrite_and_bad_keys(trial_toml):
    with pytest.raises(OutputExistsError):
        write_trial_toml(trial_toml, "x", "left", [], [])
    with pytest.raises(ValueError, match="fps"):
        write_trial_toml(trial_toml, "x", "left", [dict(name="c", calibration="a", frames="b", fps=3)], [],
                         overwrite=True)
    with pytest.raises(ValueError, match="side"):
        write_trial_toml(trial_toml, "x", "middle", [], [], overwrite=True)


def test_optional_bone_keys_round_trip(tmp_path):
    root = tmp_path / "t"
    toml = _build_trial(root)
    data = np.random.default_rng(2).integers(0, 2000, (6, 5, 4)).astype(np.uint16)
    tifffile.imwrite(str(root / "volumes" / "tibia.tif"), np.transpose(data, (2, 1, 0)), photometric="minisblack")
    write_mesh(root / "models" / "tibia.ply", trimesh.creation.box(extents=(2.0, 2.0, 2.0)))
    write_volume_nifti(root / "volumes" / "femur_mask.nii.gz",
                       Volume.from_spacing(np.ones((10, 11, 12), np.float32), (2, 2, 2), (-10, -10, -11)))
    t0 = load_trial(toml)
    cams = [dict(name=c.name, calibration=c.calibration_path, frames=c.frames_path,
                 frame_rate_hz=c.frame_rate_hz, first_frame_time_s=c.first_frame_time_s) for c in t0.cameras]
    bones = [dict(name="femur", volume="volumes/femur.nii.gz", mesh="models/femur.stl",
                  mask="volumes/femur_mask.nii.gz"),
             dict(name="tibia", volume="volumes/tibia.tif", mesh="models/tibia.ply", voxel_size_mm=(0.5, 0.5, 1))]
    write_trial_toml(toml, "tiny_02", "left", cams, bones, overwrite=True)
    t = load_trial(toml)
    assert t.side == "left" and t.bone("tibia").voxel_size_mm == (0.5, 0.5, 1.0)
    v = t.load_volume("tibia")
    np.testing.assert_array_equal(v.voxels_hu, data.astype(np.float32))
    np.testing.assert_allclose(v.spacing_mm, [0.5, 0.5, 1.0])
    assert t.load_volume("femur").mask.all()
    assert t.cameras[1].first_frame_time_s == t0.cameras[1].first_frame_time_s


# --- format extensions (README: trial format extensions) ----------------------------

def test_extension_keys_round_trip_and_mesh_made_from_volume(tmp_path, capsys):
    root = tmp_path / "t"
    toml = _build_trial(root)
    raw = np.zeros((6, 5, 4), np.uint16)
    raw[1:5, 1:4, 1:3] = 2400                  # stored values; HU = value - 1024
    tifffile.imwrite(str(root / "volumes" / "tibia.tif"), np.transpose(raw, (2, 1, 0)), photometric="minisblack")
    t0 = load_trial(toml)
    cams = [dict(name=c.name, calibration=c.calibration_path, frames=c.frames_path, frame_rate_hz=c.frame_rate_hz,
                 first_frame_time_s=c.first_frame_time_s, frame_numbers="names") for c in t0.cameras]
    bones = [dict(name="femur", volume="volumes/femur.nii.gz", mesh="models/femur.stl"),
             dict(name="tibia", volume="volumes/tibia.tif", voxel_size_mm=(0.5, 0.5, 1), rescale_slope=1.0,
                  rescale_intercept=-1024.0, offset_mm=[1.0, 2.0, 3.0], flip=[0, 1, 0], autoscoper_frame=True,
                  mesh_threshold_hu=200.0)]
    write_trial_toml(toml, "tiny_03", "left", cams, bones, overwrite=True)
    text = toml.read_text()
    assert 'frame_numbers = "names"' in text and "flip = [0, 1, 0]" in text and "autoscoper_frame = true" in text
    t = load_trial(toml)
    b = t.bone("tibia")
    assert b.mesh_path is None and b.flip == (0, 1, 0) and b.offset_mm == (1.0, 2.0, 3.0)
    v = t.load_volume("tibia")
    assert float(v.voxels_hu.max()) == 2400 - 1024 and float(v.voxels_hu.min()) == -1024.0
    np.testing.assert_allclose(v.T_model_from_voxel[:3, 3], [1.0, 2.0, 3.0])
    mesh = t.load_mesh("tibia")            # no mesh key: made from the volume at 200 HU, in the model frame
    assert mesh.is_watertight
    ijk = np.argwhere(v.voxels_hu > 200)
    lo, hi = v.voxel_to_model(ijk).min(axis=0), v.voxel_to_model(ijk).max(axis=0)
    assert np.all(mesh.bounds[0] < lo) and np.all(mesh.bounds[1] > hi)
    assert np.all(mesh.bounds[0] > lo - np.array([0.5, 0.5, 1.0])) and np.all(mesh.bounds[1] < hi + [0.5, 0.5, 1])
    # frame_numbers = "names": frame_000000.png, ... are numbered from 0, the same times as before
    np.testing.assert_allclose(t.timeline().times_s, t0.timeline().times_s)
    assert main(["info", str(toml)]) == 0
    out = capsys.readouterr().out
    assert "mesh" in out and "made from the volume at 200" in out and "values -1024 .. 1376" in out
    assert "offset 1 2 3 mm" in out and "flip 0 1 0" in out


def test_frame_numbers_from_names_keep_missing_frames(tmp_path):
    root = tmp_path / "t"
    toml = _build_trial(root)
    d = root / "radiographs" / "cam1"
    for i, n in enumerate((0, 1, 2, 3)):   # frame_000000.png ... -> XMALab-style names with a gap
        (d / f"frame_{i:06d}.png").rename(d / f"cam1.{(0, 2, 3, 7)[i]:04d}.png")
    t = load_trial(toml)
    np.testing.assert_allclose(t.timeline().times_s[::2], np.arange(4) / 30)   # default "order": as the spec says
    text = toml.read_text().replace('frames = "radiographs/cam1"\n',
                                    'frames = "radiographs/cam1"\nframe_numbers = "names"\n')
    toml.write_text(text)
    t = load_trial(toml)
    tl = t.timeline()
    cam1_times = tl.times_s[tl.camera_frames["cam1"] >= 0]
    np.testing.assert_allclose(cam1_times, np.array([0, 2, 3, 7]) / 30)
    np.testing.assert_array_equal(tl.camera_frame_numbers["cam1"][tl.camera_frames["cam1"] >= 0], [0, 2, 3, 7])
    (d / "cam1.0007.png").rename(d / "last.png")        # a frame without a number: the order, and a problem
    t = load_trial(toml)
    assert t.frame_numbers("cam1") is None
    assert any("carry no frame number" in f for f in problems(t))


@pytest.mark.parametrize("line, words", [
    ("flip = [1, 0, 0]", "flip is for TIFF volumes only"),
    ("offset_mm = [1.0, 0.0]", "offset_mm must be 3 finite numbers"),
    ("rescale_slope = 0", "rescale_slope must be a finite number other than 0"),
    ("autoscoper_frame = 1", "autoscoper_frame must be true or false"),
])
def test_bad_extension_keys(trial_toml, line, words):
    _edit(trial_toml, 'mesh = "models/femur.stl"', f'mesh = "models/femur.stl"\n{line}')
    with pytest.raises(InputError) as ei:
        load_trial(trial_toml)
    assert str(trial_toml.resolve()) in str(ei.value) and words in str(ei.value)


def test_volume_values_not_hu_reported(tmp_path):
    root = tmp_path / "t"
    toml = _build_trial(root)
    raw = np.zeros((6, 5, 4), np.uint16)
    raw[1:5, 1:4, 1:3] = 4095
    tifffile.imwrite(str(root / "volumes" / "tibia.tif"), np.transpose(raw, (2, 1, 0)), photometric="minisblack")
    toml.write_text(toml.read_text() + '\n[[bones]]\nname = "tibia"\nvolume = "volumes/tibia.tif"\n'
                                       'voxel_size_mm = [0.5, 0.5, 1.0]\n')
    found = problems(load_trial(toml))
    assert any("tibia" in f and "values 0..4095 do not look like HU" in f for f in found), found


# --- validation: each bad input names the file and the problem -----------------

def _edit(toml: Path, old: str, new: str) -> None:
    text = toml.read_text()
    assert old in text, old
    toml.write_text(text.replace(old, new, 1))


@pytest.mark.parametrize("old, new, words", [
    ('format = "kneetrack-trial/1"', 'format = "kneetrack-trial/2"', "format must be"),
    ('side = "right"', 'side = "middle"', "side must be"),
    ('side = "right"', 'side = "right"\nsubject = "s1"', "unknown key 'subject'"),
    ('frame_rate_hz = 30.0', 'frame_rate_hz = 30.0\nexposure_ms = 2', "unknown key 'exposure_ms'"),
    ('mesh = "models/femur.stl"', 'mesh = "models/femur.stl"\ncolour = "red"', "unknown key 'colour'"),
    ('frame_rate_hz = 30.0', 'frame_rate_hz = 0.0', "frame_rate_hz"),
    ('frame_rate_hz = 30.0', 'frame_rate_hz = -30.0', "frame_rate_hz"),
    ('frame_rate_hz = 30.0', 'frame_rate_hz = nan', "frame_rate_hz"),
    ('frame_rate_hz = 30.0', 'frame_rate_hz = inf', "frame_rate_hz"),
    ('frame_rate_hz = 30.0', 'frame_rate_hz = "30"', "frame_rate_hz"),
    ('first_frame_time_s = 0.0', 'first_frame_time_s = nan', "first_frame_time_s"),
    ('name = "cam2"', 'name = "cam1"', "duplicate camera name 'cam1'"),
    ('name = "cam2"', 'name = "cam 2"', "name"),
    ('frames = "radiographs/cam1"\n', '', "missing key 'frames'"),
    ('name = "tiny_01"', 'name = "tiny_01"\n[[', "not valid TOML"),
])
def test_bad_toml_content(trial_toml, old, new, words):
    _edit(trial_toml, old, new)
    with pytest.raises(InputError) as ei:
        load_trial(trial_toml)
    msg = str(ei.value)
    assert "trial.toml" in msg and words in msg and "\n" not in msg


def test_duplicate_bone_names(trial_toml):
    trial_toml.write_text(trial_toml.read_text()
                          + '\n[[bones]]\nname = "femur"\nvolume = "volumes/femur.nii.gz"\nmesh = "models/femur.stl"\n')
    with pytest.raises(InputError, match="duplicate bone name 'femur'"):
        load_trial(trial_toml)


@pytest.mark.parametrize("victim, words", [
    ("calibration/cam1.txt", "calibration file not found"),
    ("volumes/femur.nii.gz", "volume file not found"),
    ("models/femur.stl", "mesh file not found"),
])
def test_missing_files_named(trial_toml, victim, words):
    (trial_toml.parent / victim).unlink()
    with pytest.raises(InputError) as ei:
        load_trial(trial_toml)
    assert victim.split("/")[-1] in str(ei.value) and words in str(ei.value)


def test_missing_radiographs_and_trial(trial_toml, tmp_path):
    with pytest.raises(InputError, match="trial file not found"):
        load_trial(tmp_path / "nowhere")
    for f in (trial_toml.parent / "radiographs" / "cam2").iterdir():
        f.unlink()
    with pytest.raises(InputError, match="cam2: no .tif"):
        load_trial(trial_toml)


def test_radiograph_size_differs_from_calibration(trial_toml):
    cam = _camera("x", 1400.0)
    write_mayacam2(trial_toml.parent / "calibration" / "cam1.txt",
                   Camera(cam.K, cam.R, cam.t_mm, W + 2, H, ""), overwrite=True)
    with pytest.raises(InputError) as ei:
        load_trial(trial_toml)
    msg = str(ei.value)
    assert "frame_000000.png" in msg and f"{W}x{H}" in msg and f"{W + 2}x{H}" in msg and "cam1.txt" in msg


def test_mixed_frame_sizes_named(trial_toml):
    write_frames_png(trial_toml.parent / "radiographs" / "cam1", [np.zeros((H + 1, W), np.uint8)],
                     prefix="zz_", overwrite=True)
    with pytest.raises(InputError, match="zz_000000.png"):
        load_trial(trial_toml)


def test_tiff_volume_without_voxel_size(trial_toml):
    d = trial_toml.parent
    tifffile.imwrite(str(d / "volumes" / "t.tif"), np.zeros((3, 4, 5), np.uint16), photometric="minisblack")
    _edit(trial_toml, 'volume = "volumes/femur.nii.gz"', 'volume = "volumes/t.tif"')
    with pytest.raises(InputError, match="voxel_size_mm"):
        load_trial(trial_toml)


def test_problems_found(tmp_path):
    t = load_trial(_build_trial(tmp_path / "p", n2=N_FRAMES - 1, mesh_shift_mm=25.0))
    found = problems(t)
    assert any("different frame counts" in f and "cam2 3" in f for f in found), found
    assert any("outside the volume" in f for f in found), found
    assert len(found) == 2  # nothing else is wrong


def test_problems_no_bone_hu_and_mixed_timeline(trial_toml):
    d = trial_toml.parent
    write_volume_nifti(d / "volumes" / "femur.nii.gz",
                       Volume.from_spacing(np.zeros((10, 11, 12), np.float32), (2, 2, 2), (-10, -10, -11)),
                       overwrite=True)
    _edit(trial_toml, "first_frame_time_s = 0.016666666666666666", "first_frame_time_s = 0.0333333333")
    found = problems(load_trial(trial_toml))
    assert any("no bone-like HU" in f for f in found), found
    assert any("neither synchronous nor interleaved" in f for f in found), found


# Autoscoper .cfg import: tests/core/test_autoscoper_cfg.py


# --- kneetrack info ------------------------------------------------------------

def test_info_prints_summary(trial_toml, capsys):
    rc = main(["info", str(trial_toml)])
    out, err = capsys.readouterr()
    assert rc == 0 and err == ""
    assert "trial: tiny_01" in out and "side: right" in out
    assert f"cam1: {W}x{H} px, {N_FRAMES} frames at 30 Hz" in out
    assert "source 1400.0 mm from origin" in out and "source 1450.0 mm from origin" in out
    assert f"timeline: {2 * N_FRAMES} instants" in out and "interleaved" in out
    assert "femur: volume 10x11x12 voxels, spacing 2x2x2 mm" in out and "mesh 12 triangles" in out
    assert "problems: none" in out


def test_info_lists_problems_and_strict(tmp_path, capsys):
    toml = _build_trial(tmp_path / "p", n2=2)
    assert main(["info", str(toml)]) == 0
    out = capsys.readouterr().out
    assert "problems: 1" in out and "different frame counts" in out
    assert "timeline: 6 instants" in out
    assert main(["info", "--strict", str(toml)]) == 1


def test_info_broken_trial_one_line_exit_2(trial_toml, capsys):
    (trial_toml.parent / "calibration" / "cam1.txt").unlink()
    rc = main(["info", str(trial_toml)])
    out, err = capsys.readouterr()
    assert rc == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "cam1.txt" in lines[0] and "not found" in lines[0]
    assert "Traceback" not in err


def test_info_help(capsys):
    with pytest.raises(SystemExit) as ei:
        main(["info", "--help"])
    assert ei.value.code == 0 and "TRIAL" in capsys.readouterr().out


def test_real_autoscoper_sample_as_camera_only_trial(tmp_path, capsys):
    from tests.conftest import shared_data_dir
    d = shared_data_dir("autoscoper_sample")
    cams = [dict(name=f"cam0{i}", calibration=d / "calibration" / f"xr_calib_left_knee_cam0{i}.txt",
                 frames=d / "radiographs" / f"cam0{i}", frame_rate_hz=250.0) for i in (1, 2)]
    toml = write_trial_toml(tmp_path, "left_hop", "left", cams, [])
    t = load_trial(toml)  # radiograph size 1760x1760 must match both calibrations
    assert [len(t.frames(c)) for c in t.camera_names] == [3, 3]
    assert t.timeline().is_synchronous and t.timeline().n_instants == 3
    assert main(["info", str(toml)]) == 0
    out = capsys.readouterr().out
    assert "cam01: 1760x1760 px, 3 frames at 250 Hz" in out and "source 1376.0 mm" in out
    assert "source 1482.0 mm" in out and "bones: 0" in out and "problems: none" in out
    assert "camera-only trial" in out and "nothing can track" in out
