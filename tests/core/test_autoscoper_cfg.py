"""Autoscoper .cfg import (versions, path rules, flips, meshes, sidecar), cfg trials end to end
(load_trial, .tra in Autoscoper's frame, kneetrack info) and the export of a cfg + .tra set."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import tifffile
import trimesh

from app.cli import main
from core.errors import InputError, OutputExistsError
from core.geometry.volume import Volume
from core.io.autoscoper_cfg import (
    cfg_to_trial_dict, export_autoscoper, read_autoscoper_cfg, read_cfg_options, sidecar_path_for,
    write_cfg_options)
from core.io.calibration import write_mayacam1, write_mayacam2
from core.io.meshes import write_mesh
from core.io.radiographs import write_frames_png
from core.io.tra import autoscoper_T_volume_from_voxel, read_tra
from core.io.trial import load_trial, problems, read_trial_tra, write_trial_toml
from core.io.volumes import write_volume_nifti
from core.runs.pipeline import RunResult, read_init_poses, write_run_outputs
from tests.conftest import shared_data_dir
from tests.core.test_trial_io import H, W, _camera

VOXEL_MM = (0.5, 0.5, 0.75)
SHAPE = (12, 10, 8)                     # (W, H, D) of the volume: columns, rows, pages
BLOCK = (slice(4, 8), slice(3, 7), slice(2, 6))  # the bone: columns 4-7, rows 3-6, pages 2-5
FRAME_NUMBERS = (2, 5, 9)


def _raw_volume() -> np.ndarray:
    """(W, H, D) uint16 as stored: 0 outside, 1024 + 1300 HU in the block (HU = value - 1024)."""
    raw = np.zeros(SHAPE, np.uint16)
    raw[BLOCK] = 1024 + 1300
    return raw


def _block_bounds_autoscoper_mm() -> np.ndarray:
    """(2, 3) min / max corners of the block's voxel *centres* in Autoscoper's volume frame, by hand:
    x = sx (i + 1/2), y = sy (H - 1/2 - j), z = -sz (k + 1/2)."""
    sx, sy, sz = VOXEL_MM
    Hh = SHAPE[1]
    x = sx * (np.array([4, 7]) + 0.5)
    y = sy * (Hh - 0.5 - np.array([6, 3]))
    z = -sz * (np.array([5, 2]) + 0.5)
    return np.array([[x[0], y[0], z[0]], [x[1], y[1], z[1]]])


def _autoscoper_folder(root: Path, *, mesh: bool = True) -> None:
    """Calibrations (one MayaCam 1.0, one 2.0), numbered TIFF radiographs, a uint16 TIFF volume and
    (optionally) a mesh of the block in Autoscoper's volume frame (voxel-centre box)."""
    write_mayacam1(root / "Calibration" / "hop-cam01.csv", _camera("x", 1400.0))
    write_mayacam2(root / "Calibration" / "hop-cam02.txt", _camera("y", 1450.0))
    for c in ("cam01", "cam02"):
        d = root / "RadiographImages" / f"hop-{c}"
        d.mkdir(parents=True)
        for n in FRAME_NUMBERS:
            tifffile.imwrite(str(d / f"hop-{c}.{n:04d}.tif"), np.full((H, W), 1000 * n, np.uint16))
    (root / "Volumes").mkdir()
    tifffile.imwrite(str(root / "Volumes" / "femur.tif"), np.transpose(_raw_volume(), (2, 1, 0)),
                     photometric="minisblack")
    if mesh:
        lo, hi = _block_bounds_autoscoper_mm()
        box = trimesh.creation.box(extents=hi - lo)
        box.apply_translation((lo + hi) / 2)
        write_mesh(root / "Models" / "femur.stl", box)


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


def _block_model_bounds(trial, bone: str) -> np.ndarray:
    """(2, 3) min / max model-frame corners of the block's voxel centres, from the loaded volume."""
    vol = trial.load_volume(bone)
    ijk = np.argwhere(vol.voxels_hu > 1000)
    pts = vol.voxel_to_model(ijk)
    return np.array([pts.min(axis=0), pts.max(axis=0)])


# --- parsing -------------------------------------------------------------------------

def test_read_cfg_v12_relative_to_cfg_folder(tmp_path, monkeypatch):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "hop.cfg").write_text(CFG_12.replace("\n", "\r\n"))  # Windows line endings too
    monkeypatch.chdir(tmp_path)  # must not matter from 1.1 on
    cfg = read_autoscoper_cfg(root / "hop.cfg", check_files=True)
    assert cfg.version == (1, 2) and cfg.has_version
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
    assert cfg.version == (1, 0) and not cfg.has_version
    assert cfg.cameras[0].calibration_path == tmp_path / "cal" / "c1.csv"   # Autoscoper: the working directory
    assert cfg.volumes[0].path == Path("/abs/vol.tif") and cfg.volumes[0].flip == (0, 0, 0)
    assert cfg.render_resolution == (512, 512) and cfg.optimization_offsets == (0.1,) * 6
    assert cfg.mesh_files == [] and cfg.unknown_keys == ["SomethingNew"]
    p.write_text("Version 1.1\n" + p.read_text())
    with pytest.warns(UserWarning):
        cfg = read_autoscoper_cfg(p)
    assert cfg.cameras[0].calibration_path == tmp_path / "cfgs" / "cal" / "c1.csv"


def test_cfg_without_version_falls_back_to_its_folder_with_one_warning(tmp_path, monkeypatch):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "old.cfg").write_text(CFG_12.replace("Version 1.2\n", "").replace("MeshFile Models/femur.stl\n", ""))
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    with pytest.warns(UserWarning) as rec:
        cfg = read_autoscoper_cfg(root / "old.cfg", check_files=True)
    msgs = [str(w.message) for w in rec]
    assert len(msgs) == 1 and "no Version line" in msgs[0] and "5 of them" in msgs[0] and "\n" not in msgs[0]
    assert cfg.volumes[0].path == root / "Volumes" / "femur.tif"
    # ... but a file found nowhere is an error naming the cfg, its line and the file
    (root / "Volumes" / "femur.tif").rename(root / "Volumes" / "gone.tif")
    with pytest.raises(InputError) as ei:
        read_autoscoper_cfg(root / "old.cfg", check_files=True)
    msg = str(ei.value)
    assert f"{root / 'old.cfg'}:" in msg and "VolumeFile Volumes/femur.tif" in msg and "not found" in msg
    assert "\n" not in msg
    # where the working directory has the files, Autoscoper's rule wins: no warning
    monkeypatch.chdir(root)
    (root / "Volumes" / "gone.tif").rename(root / "Volumes" / "femur.tif")
    import warnings
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert read_autoscoper_cfg(root / "old.cfg", check_files=True).volumes[0].path == \
            root / "Volumes" / "femur.tif"


@pytest.mark.parametrize("text, words", [
    ("VolumeFile v.tif\nVoxelSize 1 1 1\n", "no camera"),
    ("mayaCam_csv a.csv\nmayaCam_csv b.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1 1\n", "must match"),
    ("mayaCam_csv a.csv\nCameraRootDir x\n", "no VolumeFile"),
    ("mayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\n", "VoxelSize"),
    ("mayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 one 1\n", ":4: VoxelSize: not a number"),
    ("mayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1\n", "expected 3 numbers"),
    ("mayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 -1 1\n", "positive"),
    ("mayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1 1\nVolumeFlip 0 2 0\n", "0 or 1"),
    ("mayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1 1\nVolumeFlip 0 0\n", ":5: VolumeFlip"),
    ("mayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1 1\nRenderResolution 512\n",
     "RenderResolution: expected 2 numbers"),
    ("mayaCam_csv a.csv\nCameraRootDir\nVolumeFile v.tif\nVoxelSize 1 1 1\n", ":2: CameraRootDir: empty path"),
    ("Version 2.0\nmayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1 1\n", "version 2.0"),
    ("Version 1.3\nmayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1 1\n", "version 1.3"),
    ("Version one\nmayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1 1\n", ":1: Version"),
    ("Version 1.2\nmayaCam_csv a.csv\nCameraRootDir x\nVolumeFile v.tif\nVoxelSize 1 1 1\n"
     "MeshFile a.stl\nMeshFile b.stl\n", "MeshFile"),
])
def test_bad_cfg_names_file(tmp_path, text, words):
    p = tmp_path / "bad.cfg"
    p.write_text(text)
    with pytest.raises(InputError) as ei:
        read_autoscoper_cfg(p)
    assert str(p) in str(ei.value) and words in str(ei.value) and "\n" not in str(ei.value)


def test_meshfile_ignored_before_version_12_as_autoscoper_does(tmp_path):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "v11.cfg").write_text(CFG_12.replace("Version 1.2", "Version 1.1"))
    with pytest.warns(UserWarning, match="MeshFile lines ignored"):
        cfg = read_autoscoper_cfg(root / "v11.cfg", check_files=True)
    assert cfg.mesh_files == []


# --- the sidecar and the trial a cfg gives ------------------------------------------------

def _sidecar(root: Path, **extra) -> Path:
    opts = dict(side="left", frame_rate_hz=125.0, first_frame_time_s=[0.0, 0.004], rescale_intercept=-1024.0)
    opts.update(extra)
    return write_cfg_options(sidecar_path_for(root / "hop.cfg"), opts)


def test_cfg_loads_as_trial_with_sidecar_frame_numbers_and_mesh_frame(tmp_path, monkeypatch):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "hop.cfg").write_text(CFG_12)
    _sidecar(root)
    monkeypatch.chdir(tmp_path)
    t = load_trial(root / "hop.cfg")
    assert t.path == root / "hop.cfg" and t.side == "left" and t.autoscoper.render_resolution == (800, 600)
    assert t.camera_names == ["cam1", "cam2"] and t.bone_names == ["femur"]
    pts = np.random.default_rng(3).uniform(-20, 20, (10, 3))
    np.testing.assert_allclose(t.camera("cam1").project(pts), _camera("x", 1400.0).project(pts), atol=1e-6)
    # frame numbers 2, 5, 9 of the file names are the timeline, at 125 Hz; cam2 0.004 s later: interleaved
    tl = t.timeline()
    np.testing.assert_allclose(tl.times_s, sorted([n / 125.0 for n in FRAME_NUMBERS]
                                                  + [0.004 + n / 125.0 for n in FRAME_NUMBERS]))
    assert tl.is_interleaved and list(tl.camera_frame_numbers["cam1"][tl.camera_frames["cam1"] >= 0]) == [2, 5, 9]
    vol = t.load_volume("femur")
    assert float(vol.voxels_hu.max()) == 1300.0 and float(vol.voxels_hu.min()) == -1024.0   # rescaled to HU
    np.testing.assert_allclose(vol.spacing_mm, VOXEL_MM)
    # the MeshFile box (Autoscoper's frame) lands on the block in kneetrack's model frame
    mesh = t.load_mesh("femur")
    np.testing.assert_allclose(mesh.bounds, _block_model_bounds(t, "femur"), atol=1e-9)
    assert problems(t) == []


def test_cfg_without_mesh_gets_one_from_the_volume(tmp_path):
    root = tmp_path / "study"
    _autoscoper_folder(root, mesh=False)
    (root / "hop.cfg").write_text(CFG_12.replace("Version 1.2", "Version 1.1").replace(
        "MeshFile Models/femur.stl\n", ""))
    _sidecar(root)
    t = load_trial(root / "hop.cfg")
    assert t.bones[0].mesh_path is None
    mesh = t.load_mesh("femur")   # marching cubes at 150 HU: the block's surface, half a voxel outside the centres
    assert mesh.is_watertight and mesh.volume > 0
    lo, hi = _block_model_bounds(t, "femur")
    half = np.array(VOXEL_MM) / 2
    np.testing.assert_allclose(mesh.bounds, [lo - half, hi + half], atol=0.02)
    assert t.load_mesh("femur") is mesh   # made once, kept in memory
    assert problems(t) == []


def test_cli_options_over_sidecar_roles_and_errors(tmp_path):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "Other").mkdir()
    for q in ("Volumes/bone_b.tif", "Other/bone_b.tif"):
        (root / q).write_bytes((root / "Volumes" / "femur.tif").read_bytes())
    vols = "".join(f"VolumeFile {q}\nVoxelSize 0.5 0.5 0.75\n" for q in ("Volumes/bone_b.tif", "Other/bone_b.tif"))
    cfg3 = CFG_12.replace("MeshFile Models/femur.stl\n", "").replace(
        "VoxelSize 0.5 0.5 0.75\n", "VoxelSize 0.5 0.5 0.75\n" + vols)
    (root / "hop.cfg").write_text(cfg3)
    _sidecar(root, femur="femur.tif")
    t = load_trial(root / "hop.cfg", cfg_options={"tibia": 2, "side": "right", "frame_rate_hz": 250.0})
    assert t.bone_names == ["femur", "tibia", "bone_b"] and t.side == "right"
    assert t.cameras[0].frame_rate_hz == 250.0
    with pytest.raises(InputError, match=r"no volume 'radius' \(volumes: 1 femur, 2 bone_b, 3 bone_b\)"):
        load_trial(root / "hop.cfg", cfg_options={"tibia": "radius"})
    with pytest.raises(InputError, match="names 2 volumes"):
        load_trial(root / "hop.cfg", cfg_options={"tibia": "bone_b"})
    t = load_trial(root / "hop.cfg", cfg_options={"femur": 2})   # CLI over sidecar; the others named by stem
    assert t.bone_names == ["femur_2", "femur", "bone_b"]
    with pytest.raises(InputError, match="two roles"):
        load_trial(root / "hop.cfg", cfg_options={"tibia": 1})
    with pytest.raises(InputError, match="unknown key 'sidee'"):
        load_trial(root / "hop.cfg", cfg_options={"sidee": "left"})
    (sidecar_path_for(root / "hop.cfg")).write_text("frame_rate_hz = -3\n")
    with pytest.raises(InputError, match=r"hop.kneetrack.toml: frame_rate_hz must be"):
        load_trial(root / "hop.cfg")


def test_sidecar_anywhere_names_its_cfg(tmp_path):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "hop.cfg").write_text(CFG_12)
    side = tmp_path / "mine" / "study.kneetrack.toml"
    side.parent.mkdir()
    side.write_text('cfg = "../study/hop.cfg"\nframe_rate_hz = 100.0\n[volumes.femur]\nname = "radius"\n'
                    'rescale_intercept = -1024.0\noffset_mm = [1.0, 2.0, 3.0]\n')
    t = load_trial(side)
    assert t.path == side and t.bone_names == ["radius"] and t.cameras[0].frame_rate_hz == 100.0
    assert read_cfg_options(side)["cfg"] == str(root / "hop.cfg")
    np.testing.assert_allclose(t.load_volume("radius").T_model_from_voxel[:3, 3], [1.0, 2.0, 3.0])


def test_flipped_volume_read_as_autoscoper_reads_it(tmp_path):
    """VolumeFlip 1 0 1: the voxel stored at (col 11, row 3, page 7) is where Autoscoper puts it."""
    root = tmp_path / "study"
    _autoscoper_folder(root, mesh=False)
    raw = np.zeros(SHAPE, np.uint16)
    raw[11, 3, 7] = 3000
    tifffile.imwrite(str(root / "Volumes" / "femur.tif"), np.transpose(raw, (2, 1, 0)), photometric="minisblack")
    (root / "hop.cfg").write_text(CFG_12.replace("VolumeFlip 0 0 0", "VolumeFlip 1 0 1").replace(
        "MeshFile Models/femur.stl\n", ""))
    t = load_trial(root / "hop.cfg", cfg_options={"frame_rate_hz": 100.0})
    b = t.bone("femur")
    assert b.flip == (1, 0, 1) and b.autoscoper_frame
    vol = t.load_volume("femur")
    ijk = np.argwhere(vol.voxels_hu == 3000)
    np.testing.assert_array_equal(ijk, [[0, 3, 0]])               # mirrored in x and z on load
    p_model = vol.voxel_to_model(ijk)[0]
    p_auto = (autoscoper_T_volume_from_voxel(SHAPE, VOXEL_MM, (1, 0, 1)) @ [11, 3, 7, 1])[:3]
    np.testing.assert_allclose(p_auto, [0.5 * 0.5, 0.5 * (10 - 0.5 - 3), -0.75 * (8 - 0.5 - 7)])  # by hand
    # one world pose in each tool's frame puts that voxel in the same place
    T_world_from_auto = np.eye(4)
    T_world_from_auto[:3, 3] = [10.0, -20.0, 30.0]
    T_world_from_model = t.poses_from_tra("femur", T_world_from_auto[None])[0]
    np.testing.assert_allclose(T_world_from_model @ np.append(p_model, 1), T_world_from_auto @ np.append(p_auto, 1),
                               atol=1e-12)


# --- pose files of a cfg trial: Autoscoper's frame in, Autoscoper's frame out -----------------

def test_track_outputs_and_init_files_in_autoscoper_frame(tmp_path):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "hop.cfg").write_text(CFG_12)
    _sidecar(root)
    t = load_trial(root / "hop.cfg")
    n = t.timeline().n_instants
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation
    P = np.full((n, 4, 4), np.nan)
    for i in (0, 3):
        P[i] = np.eye(4)
        P[i, :3, :3] = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
        P[i, :3, 3] = rng.normal(size=3) * 50
    res = RunResult("single", ["femur"], list(range(n)), {"femur": P}, {"femur": np.zeros(n)},
                    {"femur": np.zeros(n)})
    out = tmp_path / "out"
    write_run_outputs(t, res, out)
    A = read_tra(out / "femur.tra")                         # what Autoscoper reads
    vol = t.load_volume("femur")
    lo_auto = _block_bounds_autoscoper_mm()[0]
    corner_ijk = np.argwhere(vol.voxels_hu > 1000).min(axis=0)  # the block's corner voxel in the model frame
    p_model = vol.voxel_to_model(corner_ijk[None])[0]
    # Autoscoper places the corner voxel (its frame, by hand) where kneetrack placed it (model frame)
    lo_auto_corner = np.array([lo_auto[0], _block_bounds_autoscoper_mm()[1][1], _block_bounds_autoscoper_mm()[1][2]])
    for i in (0, 3):
        np.testing.assert_allclose(A[i] @ np.append(lo_auto_corner, 1), P[i] @ np.append(p_model, 1), atol=1e-9)
    assert np.all(np.isnan(A[1]))
    # an initial-guess folder in Autoscoper's frame comes back as the model-frame poses
    back = read_init_poses(out, ["femur"], n, trial=t)["femur"]
    np.testing.assert_allclose(back[[0, 3]], P[[0, 3]], atol=1e-9)
    np.testing.assert_allclose(read_trial_tra(t, "femur", out / "femur.tra")[[0, 3]], P[[0, 3]], atol=1e-9)


# --- kneetrack info / bad input on the command line --------------------------------------

def test_info_on_cfg_from_another_folder(tmp_path, monkeypatch, capsys):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "hop.cfg").write_text(CFG_12)
    monkeypatch.chdir(tmp_path)
    rc = main(["info", str(root / "hop.cfg"), "--frame-rate", "100", "--side", "left"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "autoscoper cfg version 1.2: render resolution 800x600" in out
    assert "3 frames (numbers 2, 5, 9 from the file names) at 100 Hz" in out
    assert "instant 0: 0.02 s: cam1 frame 2, cam2 frame 2" in out and "instant 2: 0.09 s" in out
    assert "values 0 .. 2324" in out and "do not look like HU" in out            # raw 12-bit-like values
    assert err == ""
    rc = main(["info", str(root / "hop.cfg"), "--rescale", "1", "-1024"])
    out, err = capsys.readouterr()
    assert rc == 0 and "values -1024 .. 1300 (HU = 1 x stored -1024)" in out and "problems: none" in out
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "warning" in lines[0] and "30 Hz" in lines[0]       # one line, no traceback


@pytest.mark.parametrize("edit, words", [
    (lambda s: s.replace("Volumes/femur.tif", "Volumes/missing.tif"), "VolumeFile Volumes/missing.tif: not found"),
    (lambda s: s.replace("Version 1.2", "Version 7.1"), "version 7.1 is not supported"),
    (lambda s: s.replace("VoxelSize 0.5 0.5 0.75", "VoxelSize 0.5 x 0.75"), "VoxelSize: not a number"),
])
def test_bad_cfg_on_command_line_one_line_exit_2(tmp_path, capsys, edit, words):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "hop.cfg").write_text(edit(CFG_12))
    rc = main(["info", str(root / "hop.cfg"), "--frame-rate", "100"])
    out, err = capsys.readouterr()
    lines = err.strip().splitlines()
    assert rc == 2 and len(lines) == 1 and str(root / "hop.cfg") in lines[0] and words in lines[0]


def test_cfg_options_refused_for_trial_toml(tmp_path, capsys):
    from tests.core.test_trial_io import _build_trial
    toml = _build_trial(tmp_path / "t")
    assert main(["info", str(toml), "--femur", "1"]) == 2
    assert "apply to an Autoscoper .cfg TRIAL only" in capsys.readouterr().err


# --- import into a trial.toml (the GUI's File > Import) ----------------------------------

def test_cfg_to_trial_toml_keeps_autoscoper_frame_and_flip(tmp_path):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "hop.cfg").write_text(CFG_12.replace("VolumeFlip 0 0 0", "VolumeFlip 0 1 0"))
    _sidecar(root)
    cfg = read_autoscoper_cfg(root / "hop.cfg", check_files=True)
    d = cfg_to_trial_dict(cfg, tmp_path / "kt", options=read_cfg_options(sidecar_path_for(root / "hop.cfg")))
    b = d["bones"][0]
    assert b["flip"] == [0, 1, 0] and b["autoscoper_frame"] is True and b["rescale_intercept"] == -1024.0
    assert d["cameras"][0]["frame_numbers"] == "names" and d["cameras"][0]["calibration"] == \
        "../study/Calibration/hop-cam01.csv"
    toml = write_trial_toml(tmp_path / "kt", **d)
    a, c = load_trial(toml), load_trial(root / "hop.cfg")
    np.testing.assert_array_equal(a.load_volume("femur").voxels_hu, c.load_volume("femur").voxels_hu)
    np.testing.assert_allclose(a.bone("femur").T_model_from_tra, c.bone("femur").T_model_from_tra)
    np.testing.assert_allclose(a.timeline().times_s, c.timeline().times_s)
    np.testing.assert_allclose(a.load_mesh("femur").bounds, c.load_mesh("femur").bounds)


def test_cfg_to_trial_defaults_absolute_paths_written_relative(tmp_path):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "hop.cfg").write_text(CFG_12)
    with pytest.warns(UserWarning, match="30 Hz"):
        d = cfg_to_trial_dict(read_autoscoper_cfg(root / "hop.cfg"))
    assert Path(d["cameras"][0]["calibration"]).is_absolute()
    toml = write_trial_toml(tmp_path / "elsewhere" / "trial.toml", d["name"], d["side"], d["cameras"], d["bones"])
    assert 'calibration = "../study/Calibration/hop-cam01.csv"' in toml.read_text()
    t = load_trial(toml)
    assert t.cameras[0].frame_rate_hz == 30.0 and t.timeline().is_synchronous


# --- export ----------------------------------------------------------------------------

def _nifti_trial(root: Path) -> Path:
    """A synchronous biplane trial with a NIfTI bone (axis-aligned, x axis reversed, offset) and PNG frames."""
    write_mayacam2(root / "calibration" / "cam1.txt", _camera("x", 1400.0))
    write_mayacam2(root / "calibration" / "cam2.txt", _camera("y", 1450.0))
    rng = np.random.default_rng(0)
    for c in ("cam1", "cam2"):
        write_frames_png(root / "radiographs" / c, [rng.integers(0, 255, (H, W), dtype=np.uint8) for _ in range(3)])
    hu = np.full((10, 11, 12), -1000.0, np.float32)
    hu[3:7, 3:8, 3:9] = 1300.0
    A = np.diag([-2.0, 2.0, 1.5, 1.0])
    A[:3, 3] = [9.0, -10.0, -11.0]
    write_volume_nifti(root / "volumes" / "femur.nii.gz", Volume(hu, A))
    box = trimesh.creation.box(extents=(6.0, 8.0, 7.5))
    box.apply_translation(Volume(hu, A).voxel_to_model([[5.0, 5.5, 6.0]])[0])
    write_mesh(root / "models" / "femur.stl", box)
    cams = [dict(name=c, calibration=f"calibration/{c}.txt", frames=f"radiographs/{c}", frame_rate_hz=50.0)
            for c in ("cam1", "cam2")]
    return write_trial_toml(root, "exp", "left", cams,
                            [dict(name="femur", volume="volumes/femur.nii.gz", mesh="models/femur.stl")])


def test_export_autoscoper_round_trip(tmp_path):
    t = load_trial(_nifti_trial(tmp_path / "t"))
    n = t.timeline().n_instants
    P = np.full((n, 4, 4), np.nan)
    P[1] = np.eye(4)
    P[1, :3, 3] = [5.0, 6.0, 7.0]
    out = tmp_path / "auto"
    files = export_autoscoper(t, out, {"femur": P})
    cfg_text = (out / "exp.cfg").read_text()
    assert cfg_text.startswith("Version 1.2\n") and "VolumeFile Models/femur.tif" in cfg_text
    assert "VolumeFlip 1 0 0" in cfg_text and "VoxelSize 2 2 1.5" in cfg_text and "MeshFile Models/femur.stl" in cfg_text
    assert "mayaCam_csv ../t/calibration/cam1.txt" in cfg_text and "CameraRootDir Radiographs/cam1" in cfg_text
    assert sorted(p.name for p in (out / "Radiographs" / "cam1").iterdir()) == [
        "cam1.0000.tif", "cam1.0001.tif", "cam1.0002.tif"]
    with pytest.raises(OutputExistsError):
        export_autoscoper(t, out, {"femur": P})
    assert out / "femur.tra" in files
    # Autoscoper reads the stack as stored; its frame with the .tra puts each voxel where kneetrack does
    stack = np.transpose(tifffile.imread(str(out / "Models" / "femur.tif")), (2, 1, 0))
    assert stack.dtype == np.uint16 and stack.max() == 1300 + 1024
    A_tra = read_tra(out / "femur.tra")
    vol = t.load_volume("femur")
    B = autoscoper_T_volume_from_voxel(stack.shape, (2.0, 2.0, 1.5), (1, 0, 0))
    for ijk in ([0, 0, 0], [9, 10, 11], [3, 4, 5]):
        np.testing.assert_allclose(A_tra[1] @ B @ np.append(ijk, 1),
                                   P[1] @ vol.T_model_from_voxel @ np.append(ijk, 1), atol=1e-9)
    # kneetrack reopens the export as the same trial (sidecar), in the same model frame
    back = load_trial(out / "exp.cfg")
    assert back.side == "left" and back.bone_names == ["femur"] and back.cameras[0].frame_rate_hz == 50.0
    bv = back.load_volume("femur")   # mirrored array (VolumeFlip 1 0 0), the same voxels in the same model frame
    np.testing.assert_allclose(bv.voxel_to_model([[0, 0, 0], [9, 10, 11]]), vol.voxel_to_model([[9, 0, 0], [0, 10, 11]]))
    np.testing.assert_array_equal(bv.voxels_hu, vol.voxels_hu[::-1])
    np.testing.assert_allclose(read_trial_tra(back, "femur", out / "femur.tra")[1], P[1], atol=1e-9)
    np.testing.assert_allclose(back.load_mesh("femur").bounds, t.load_mesh("femur").bounds, atol=1e-5)
    np.testing.assert_allclose(back.timeline().times_s, t.timeline().times_s)


def test_export_of_cfg_trial_references_its_files(tmp_path):
    root = tmp_path / "study"
    _autoscoper_folder(root)
    (root / "hop.cfg").write_text(CFG_12.replace("VolumeFlip 0 0 0", "VolumeFlip 0 0 1"))
    _sidecar(root, first_frame_time_s=0.0, femur=1)
    t = load_trial(root / "hop.cfg")
    P = np.full((t.timeline().n_instants, 4, 4), np.nan)
    P[0] = np.eye(4)
    out = tmp_path / "again"
    export_autoscoper(t, out, {"femur": P})
    text = (out / "hop.cfg").read_text()
    assert "VolumeFile ../study/Volumes/femur.tif" in text and "VolumeFlip 0 0 1" in text
    assert "CameraRootDir ../study/RadiographImages/hop-cam01" in text and "RenderResolution 800 600" in text
    assert "OptimizationOffsets 0.1 0.2 0.3 0.4 0.5 0.6" in text
    # the .tra holds the pose in Autoscoper's frame, as the cfg trial writes it itself
    np.testing.assert_allclose(read_tra(out / "femur.tra")[0], t.bone("femur").T_model_from_tra, atol=1e-12)
    back = load_trial(out / "hop.cfg")
    assert back.side == "left" and back.bone_names == ["femur"]
    np.testing.assert_allclose(back.timeline().times_s, t.timeline().times_s)
    np.testing.assert_array_equal(back.load_volume("femur").voxels_hu, t.load_volume("femur").voxels_hu)


def test_export_refuses_interleaved_trial(tmp_path):
    from tests.core.test_trial_io import _build_trial
    t = load_trial(_build_trial(tmp_path / "t"))
    with pytest.raises(InputError, match="interleaved"):
        export_autoscoper(t, tmp_path / "out")


def test_export_command(tmp_path, capsys):
    toml = _nifti_trial(tmp_path / "t")
    assert main(["autoscoper", str(toml), "--out", str(tmp_path / "a")]) == 0
    assert "exp.cfg" in capsys.readouterr().out and (tmp_path / "a" / "exp.kneetrack.toml").is_file()
    assert main(["autoscoper", str(toml), "--out", str(tmp_path / "a")]) == 2   # never replaced without --force


# --- the real Autoscoper wrist sample ---------------------------------------------------

@pytest.mark.shared_data
def test_real_wrist_cfg_info_from_another_folder(tmp_path, monkeypatch, capsys):
    d = shared_data_dir("autoscoper_wrist")
    monkeypatch.chdir(tmp_path)
    rc = main(["info", str(d / "wrist.cfg"), "--femur", "rad_dcm_cropped", "--frame-rate", "250",
               "--rescale", "1", "-1024"])
    out, err = capsys.readouterr()
    assert rc == 0, err
    assert "autoscoper cfg version 1.1" in out
    assert "3 frames (numbers 2, 99, 158 from the file names) at 250 Hz" in out
    for i, n in enumerate((2, 99, 158)):
        assert f"instant {i}: {n / 250:g} s: cam1 frame {n}, cam2 frame {n}" in out
    assert "femur: volume 68x86x128 voxels" in out and "values -1024 .. 3071" in out
    assert "uln_dcm_cropped: volume" in out and "problems: none" in out
    t = load_trial(d / "wrist.cfg", cfg_options={"femur": 1, "frame_rate_hz": 250.0})
    assert t.bone_names[0] == "femur" and all(b.autoscoper_frame for b in t.bones)
