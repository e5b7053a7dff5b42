"""trial.toml read/validate/write, Autoscoper .cfg import, and ``kneetrack info``."""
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
from core.io.autoscoper_cfg import cfg_to_trial_dict, read_autoscoper_cfg
from core.io.calibration import write_mayacam1, write_mayacam2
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


# --- Autoscoper .cfg ----------------------------------------------------------

def _autoscoper_folder(root: Path) -> None:
    """Calibrations (one MayaCam 1.0, one 2.0), radiographs, a TIFF volume and a mesh."""
    write_mayacam1(root / "Calibration" / "hop-cam01.csv", _camera("x", 1400.0))
    write_mayacam2(root / "Calibration" / "hop-cam02.txt", _camera("y", 1450.0))
    for c in ("cam01", "cam02"):
        write_frames_png(root / "RadiographImages" / f"hop-{c}", [np.zeros((H, W), np.uint8)] * 3)
    hu = np.full((12, 10, 8), 100, np.uint16)
    hu[4:8, 3:7, 2:6] = 1500
    (root / "Volumes").mkdir()
    tifffile.imwrite(str(root / "Volumes" / "femur.tif"), np.transpose(hu, (2, 1, 0)), photometric="minisblack")
    write_mesh(root / "Models" / "femur.stl", trimesh.creation.box(extents=(1.0, 1.0, 1.0)).apply_translation(
        [2.0, 2.0, 1.5]))


CFG_12 = """# This is a comment
Version 1.2

mayaCam_csv Calibration/hop-cam01.csv
mayaCam_csv Calibration\\hop-cam02.txt

CameraRootDir RadiographImages/hop-cam01/
CameraRootDir ./RadiographImages/hop-cam02/

VolumeFile Volumes/femur.tif
VolumeFlip 0 0 0
VoxelSize 0.5 0.5 0.75
MeshFile Models/femur.stl

RenderResolution 256 256
RenderResolution 800 600

OptimizationOffsets 0.1 0.2 0.3 0.4 0.5 0.6
"""


def test_read_cfg_v12_relative_to_cfg_folder(tmp_path, monkeypatch):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "hop.cfg").write_text(CFG_12.replace("\n", "\r\n"))  # Windows line endings too
    monkeypatch.chdir(tmp_path)  # must not matter from 1.1 on
    cfg = read_autoscoper_cfg(root / "hop.cfg")
    assert cfg.version == (1, 2)
    assert cfg.cameras[0].calibration_path == root / "Calibration" / "hop-cam01.csv"
    assert cfg.cameras[1].calibration_path == root / "Calibration" / "hop-cam02.txt"  # backslash
    assert cfg.cameras[1].frames_path == root / "RadiographImages" / "hop-cam02"
    v = cfg.volumes[0]
    assert v.path == root / "Volumes" / "femur.tif" and v.flip == (0, 0, 0) and v.voxel_size_mm == (0.5, 0.5, 0.75)
    assert cfg.mesh_files == [root / "Models" / "femur.stl"]
    assert cfg.render_resolution == (800, 600)  # the last one counts, as in Autoscoper
    assert cfg.optimization_offsets == (0.1, 0.2, 0.3, 0.4, 0.5, 0.6)


def test_cfg_v10_paths_relative_to_cwd_and_defaults(tmp_path, monkeypatch):
    (tmp_path / "cfgs").mkdir()
    p = tmp_path / "cfgs" / "old.cfg"
    p.write_text("mayaCam_csv cal/c1.csv\nCameraRootDir img/c1\nVolumeFile /abs/vol.tif\nVoxelSize 1 1 2\n"
                 "SomethingNew 3\n")
    monkeypatch.chdir(tmp_path)
    with pytest.warns(UserWarning, match="SomethingNew"):
        cfg = read_autoscoper_cfg(p)
    assert cfg.version == (1, 0)
    assert cfg.cameras[0].calibration_path == tmp_path / "cal" / "c1.csv"
    assert cfg.volumes[0].path == Path("/abs/vol.tif") and cfg.volumes[0].flip == (0, 0, 0)
    assert cfg.render_resolution == (512, 512) and cfg.optimization_offsets == (0.1,) * 6
    assert cfg.mesh_files == [] and cfg.unknown_keys == ["SomethingNew"]
    p.write_text("Version 1.1\n" + p.read_text())
    with pytest.warns(UserWarning):
        cfg = read_autoscoper_cfg(p)
    assert cfg.cameras[0].calibration_path == tmp_path / "cfgs" / "cal" / "c1.csv"


@pytest.mark.parametrize("text, words", [
    ("VolumeFile v.tif\nVoxelSize 1 1 1\n", "no camera"),
    ("mayaCam_csv a.csv\nmayaCam_csv b.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1 1\n", "must match"),
    ("mayaCam_csv a.csv\nCameraRootDir x\n", "no VolumeFile"),
    ("mayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\n", "VoxelSize"),
    ("mayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 one 1\n", "not a number"),
    ("mayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1\n", "expected 3 numbers"),
    ("mayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 -1 1\n", "positive"),
    ("mayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1 1\nVolumeFlip 0 2 0\n", "0 or 1"),
    ("Version 2.0\nmayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1 1\n", "version 2.0"),
    ("Version 1.2\nmayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1 1\n"
     "MeshFile a.stl\nMeshFile b.stl\n", "MeshFile"),
])
def test_bad_cfg_names_file(tmp_path, text, words):
    p = tmp_path / "bad.cfg"
    p.write_text(text)
    with pytest.raises(InputError) as ei:
        read_autoscoper_cfg(p)
    assert str(p) in str(ei.value) and words in str(ei.value)


def test_cfg_to_trial_loads(tmp_path):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "hop.cfg").write_text(CFG_12)
    cfg = read_autoscoper_cfg(root / "hop.cfg")
    tdir = tmp_path / "kt"
    tdir.mkdir()
    d = cfg_to_trial_dict(cfg, tdir, side="left", frame_rate_hz=125.0, first_frame_times_s=[0.0, 0.004])
    assert d["name"] == "hop" and [b["name"] for b in d["bones"]] == ["femur"]
    assert d["bones"][0]["voxel_size_mm"] == [0.5, 0.5, 0.75]
    assert d["cameras"][0]["calibration"] == "../study/Calibration/hop-cam01.csv"
    toml = write_trial_toml(tdir, **d)
    t = load_trial(toml)
    assert t.camera_names == ["cam1", "cam2"] and t.side == "left"
    pts = np.random.default_rng(3).uniform(-20, 20, (10, 3))
    np.testing.assert_allclose(t.camera("cam1").project(pts), _camera("x", 1400.0).project(pts), atol=1e-6)
    assert t.timeline().n_instants == 6 and t.timeline().is_interleaved
    np.testing.assert_allclose(t.load_volume("femur").spacing_mm, [0.5, 0.5, 0.75])
    assert problems(t) == []
    # A flipped volume cannot be expressed in kneetrack-trial/1.
    (root / "flip.cfg").write_text(CFG_12.replace("VolumeFlip 0 0 0", "VolumeFlip 1 0 0"))
    with pytest.raises(InputError, match="VolumeFlip"):
        cfg_to_trial_dict(read_autoscoper_cfg(root / "flip.cfg"), tdir, frame_rate_hz=125.0)


def test_cfg_without_mesh_needs_mesh_paths(tmp_path):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "v11.cfg").write_text(CFG_12.replace("Version 1.2", "Version 1.1").replace(
        "MeshFile Models/femur.stl\n", ""))
    cfg = read_autoscoper_cfg(root / "v11.cfg")
    with pytest.raises(InputError, match="no MeshFile"):
        cfg_to_trial_dict(cfg, root, frame_rate_hz=100.0)
    d = cfg_to_trial_dict(cfg, root, frame_rate_hz=100.0, mesh_paths=[root / "Models" / "femur.stl"])
    assert d["bones"][0]["mesh"] == "Models/femur.stl"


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


def test_cfg_to_trial_defaults_absolute_paths_written_relative(tmp_path):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "hop.cfg").write_text(CFG_12)
    with pytest.warns(UserWarning, match="30.0 Hz"):
        d = cfg_to_trial_dict(read_autoscoper_cfg(root / "hop.cfg"))  # as the GUI's import calls it
    assert Path(d["cameras"][0]["calibration"]).is_absolute()
    toml = write_trial_toml(tmp_path / "elsewhere" / "trial.toml", d["name"], d["side"], d["cameras"], d["bones"])
    assert 'calibration = "../study/Calibration/hop-cam01.csv"' in toml.read_text()
    t = load_trial(toml)
    assert t.cameras[0].frame_rate_hz == 30.0 and t.timeline().is_synchronous
