"""Issue 19: bad input gives a one-line InputError naming the file before any work, never silent numbers.

Each test plants one defect of the issue's list into an otherwise valid input and checks
the reader (or the CLI, exit status 2, one line on stderr) names the file and the problem.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from core.errors import InputError
from core.io.calibration import read_calibration, write_mayacam1, write_mayacam2
from core.io.tra import read_tra, write_tra
from core.geometry.camera import Camera

# --- .tra (item 3) -------------------------------------------------------------------


def _pose(t=(10.0, 20.0, 800.0), deg=20.0) -> np.ndarray:
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    T[:3, 3] = t
    return T


def _tra_line(T) -> str:
    return ",".join(repr(float(x)) for x in np.asarray(T).reshape(16))


def test_tra_mirror_pose_is_refused(tmp_path):
    M = _pose()
    M[:3, 0] *= -1.0                       # det R = -1: a mirror
    p = tmp_path / "femur.tra"
    p.write_text(_tra_line(_pose()) + "\n" + _tra_line(M) + "\n")
    with pytest.raises(InputError, match=r"femur.tra:2: .*determinant -1"):
        read_tra(p)


def test_tra_huge_translation_is_refused(tmp_path):
    p = tmp_path / "femur.tra"
    p.write_text(_tra_line(_pose(t=(0.0, 0.0, 1e12))) + "\n")
    with pytest.raises(InputError, match=r"femur.tra:1: translation .* not a plausible pose"):
        read_tra(p)


def test_tra_cut_short_is_an_error_where_one_line_per_instant_is_due(tmp_path):
    p = tmp_path / "femur.tra"
    write_tra(p, np.stack([_pose(), _pose()]))
    assert read_tra(p, n_instants=4).shape == (4, 4, 4)          # initial guesses may stop early
    with pytest.raises(InputError, match=r"2 lines but the timeline has 4 instants"):
        read_tra(p, n_instants=4, exact=True)


@pytest.mark.parametrize("content,problem", [
    (b"\xff\xfe\x00garbage\n", "not UTF-8"),
    (b"", "empty pose file"),
    (b"1,2,3\n", "expected 16 numbers"),
])
def test_tra_corrupt_files(tmp_path, content, problem):
    p = tmp_path / "x.tra"
    p.write_bytes(content)
    with pytest.raises(InputError, match=problem):
        read_tra(p)


def test_tra_folder_and_symlink_loop_named_as_such(tmp_path):
    (tmp_path / "d.tra").mkdir()
    with pytest.raises(InputError, match="is a folder"):
        read_tra(tmp_path / "d.tra")
    loop = tmp_path / "loop.tra"
    loop.symlink_to(loop)
    with pytest.raises(InputError, match="symbolic link loop"):
        read_tra(loop)


def test_kinematics_command_refuses_a_tra_cut_short(phantom, tmp_path, capsys):
    poses = tmp_path / "poses"
    poses.mkdir()
    for b in ("femur", "tibia"):
        P = read_tra(phantom / "truth" / f"{b}.tra")
        write_tra(poses / f"{b}.tra", P if b == "tibia" else P[:2])
    rc = main(["kinematics", str(phantom / "trial"), "--poses", str(poses), "--out", str(tmp_path / "k.csv")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "femur.tra" in err[0] and "2 lines" in err[0]
    assert not (tmp_path / "k.csv").exists()


# --- calibrations (item 4) -----------------------------------------------------------

def _camera(W=256, H=256) -> Camera:
    K = np.array([[1200.0, 0.0, W / 2 - 0.5], [0.0, 1200.0, H / 2 - 0.5], [0.0, 0.0, 1.0]])
    R = np.eye(3)
    return Camera(K, R, np.array([0.0, 0.0, 900.0]), W, H, "cam1")


@pytest.fixture
def mc2(tmp_path):
    p = tmp_path / "cam1.txt"
    write_mayacam2(p, _camera())
    return p


@pytest.fixture
def mc1(tmp_path):
    p = tmp_path / "cam1.csv"
    write_mayacam1(p, _camera())
    return p


def _replace_line(p, k, new):
    lines = p.read_text().splitlines()
    lines[k] = new
    p.write_text("\n".join(lines) + "\n")


def test_valid_calibrations_read_back(mc1, mc2):
    for p in (mc1, mc2):
        cam = read_calibration(p)
        assert (cam.width_px, cam.height_px) == (256, 256)
        np.testing.assert_allclose(cam.t_mm, [0, 0, 900], atol=1e-6)


@pytest.mark.parametrize("edit,problem", [
    (lambda L: L[:7] + ["0,0,1"] + L[7:], "section 'camera matrix' has 4 lines"),          # extra line
    (lambda L: L[:4] + [L[4] + ",7"] + L[5:], "expected 3 numbers"),                      # 4th value on a row
    (lambda L: L[:12] + ["0,0,1"] + L[12:], "section 'rotation' has 4 lines"),            # 4th rotation row
    (lambda L: L + ["", "garbage here"], "unexpected line"),                              # trailing garbage
    (lambda L: [L[0], "256.9,256"] + L[2:], "bad image size"),                            # not whole
    (lambda L: L[:4] + ["1200,0,1000000"] + L[5:], "principal point"),                   # 1e6 px off
    (lambda L: L[:4] + ["1200,0,nan"] + L[5:], "non-finite"),
])
def test_mayacam2_defects(mc2, edit, problem):
    lines = mc2.read_text().splitlines()
    mc2.write_text("\n".join(edit(lines)) + "\n")
    with pytest.raises(InputError, match=problem) as e:
        read_calibration(mc2)
    assert str(mc2) in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("k,new,problem", [
    (1, "0,0,abc", "not a number"),                 # text on a MayaCam 1.0 line
    (4, "1.5,256.9,256", "whole positive numbers"),  # image size 256.9 was truncated
    (0, "0,0,1e12", "implausible"),
    (3, "129,129,-1200,5", "expected 3 numbers"),
])
def test_mayacam1_defects(mc1, k, new, problem):
    _replace_line(mc1, k, new)
    with pytest.raises(InputError, match=problem):
        read_calibration(mc1)


def test_mayacam1_extra_line(mc1):
    mc1.write_text(mc1.read_text() + "1,2,3\n")
    with pytest.raises(InputError, match="expected 5 lines"):
        read_calibration(mc1)


# --- volumes, meshes, radiographs (item 4, 5) -------------------------------------------

def test_volume_of_one_voxel_and_bad_spacing(tmp_path):
    import nibabel as nib
    from core.io.volumes import read_volume
    p = tmp_path / "v.nii.gz"
    nib.save(nib.Nifti1Image(np.full((1, 1, 1), 1000.0, np.float32), np.eye(4)), str(p))
    with pytest.raises(InputError, match="1x1x1 voxels is too small"):
        read_volume(p)
    q = tmp_path / "m.nii.gz"
    nib.save(nib.Nifti1Image(np.random.default_rng(0).normal(0, 500, (8, 8, 8)).astype(np.float32),
                             np.diag([0.0008, 0.0008, 0.0008, 1.0])), str(q))     # spacing in metres
    with pytest.raises(InputError, match="voxel size .* not a CT's"):
        read_volume(q)


def _ascii_stl(tris) -> str:
    out = ["solid t"]
    for tri in tris:
        out += ["facet normal 0 0 0", "outer loop"] + [f"vertex {x} {y} {z}" for x, y, z in tri] + \
               ["endloop", "endfacet"]
    return "\n".join(out + ["endsolid t"]) + "\n"


def _tetra(scale=10.0, nan=False):
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], float) * scale
    if nan:
        v[3, 2] = np.nan
    return [v[[0, 2, 1]], v[[0, 1, 3]], v[[0, 3, 2]], v[[1, 2, 3]]]


def test_mesh_nan_vertices_and_degenerate(tmp_path):
    from core.io.meshes import read_mesh
    ok = tmp_path / "ok.stl"
    ok.write_text(_ascii_stl(_tetra()))
    assert len(read_mesh(ok).faces) == 4
    bad = tmp_path / "nan.stl"
    bad.write_text(_ascii_stl(_tetra(nan=True)))
    with pytest.raises(InputError, match="non-finite coordinates"):
        read_mesh(bad)
    one = tmp_path / "one.stl"
    one.write_text(_ascii_stl(_tetra()[:1]))
    with pytest.raises(InputError, match="degenerate mesh"):
        read_mesh(one)


def test_float_frames_scaled_not_clipped_and_nan_refused(tmp_path):
    import tifffile
    from core.io.radiographs import open_frames
    d = tmp_path / "f"
    d.mkdir()
    a = np.linspace(0.0, 4000.0, 64 * 64, dtype=np.float32).reshape(64, 64)
    tifffile.imwrite(d / "0.tif", a)
    img = open_frames(d)[0]
    # planted: a linear ramp 0..4000 -> 0..1, so the middle keeps its place (clipping made it all 1)
    assert img.min() == 0.0 and img.max() == 1.0
    np.testing.assert_allclose(img, a / 4000.0, atol=1e-6)
    b = a.copy()
    b[3, 3] = np.nan
    tifffile.imwrite(d / "1.tif", b)
    with pytest.raises(InputError, match=r"1.tif: image has 1 NaN"):
        open_frames(d)[1]


# --- CLI options (items 4, 5) ------------------------------------------------------------

@pytest.mark.parametrize("text,problem", [
    ("99", "outside the"), ("0:1:1:7", "expected A"), ("0:2:0", "step must not be 0"), ("a:b", "integers"),
    ("", "expected A"), ("3:1", "selects no instant"),
])
def test_parse_instants_refuses(text, problem):
    from app.commands.track import parse_instants
    with pytest.raises(InputError, match=problem):
        parse_instants(text, 4)


def test_parse_instants_accepts_slices():
    from app.commands.track import parse_instants
    assert parse_instants("1:3", 4) == [1, 2] and parse_instants("::2", 4) == [0, 2]
    assert parse_instants("3", 4) == [3] and parse_instants("-2:", 4) == [2, 3]


@pytest.mark.parametrize("args,problem", [
    (["--points", "0"], "--points"), (["--success-mm", "nan"], "--success-mm"),
    (["--success-mm", "-1"], "--success-mm"),
])
def test_evaluate_options(tmp_path, capsys, args, problem):
    rc = main(["evaluate", str(tmp_path), "--truth", str(tmp_path), "--trial", str(tmp_path)] + args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and problem in err[0]


@pytest.mark.parametrize("text,key", [
    ('[[tracking.levels]]\nscale = 0.5\noptimizer = "lm"\nmax_evals = "many"\n', "max_evals"),
    ("[tracking]\nsearch_translation_mm = -6.0\n", "search_translation_mm"),
    ('[tracking]\nseed = "abc"\n', "seed"),
    ("[tracking]\nsearch_rotation_deg = inf\n", "search_rotation_deg"),
])
def test_bad_config_values_fail_before_work(tmp_path, capsys, text, key):
    cfg = tmp_path / "mine.toml"
    cfg.write_text(text)
    rc = main(["track", str(tmp_path / "no_trial"), "--init", str(tmp_path), "--out", str(tmp_path / "o"),
               "--config", str(cfg)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "mine.toml" in err[0] and key in err[0]
    assert not (tmp_path / "o").exists()


def test_non_utf8_config(tmp_path, capsys):
    cfg = tmp_path / "mine.toml"
    cfg.write_bytes(b"\xff\xfe[tracking]\n")
    rc = main(["track", str(tmp_path), "--init", str(tmp_path), "--out", str(tmp_path / "o"), "--config", str(cfg)])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "not UTF-8" in err[0]


# --- trials (the phantom) -------------------------------------------------------------------

@pytest.fixture(scope="module")
def phantom(tmp_path_factory):
    from core.phantom import write_phantom
    d = tmp_path_factory.mktemp("rel") / "ph"
    write_phantom(d, views="ml", n_frames=3, seed=4, image_size_px=64)
    return d


def _copy_trial(phantom, tmp_path):
    import shutil
    t = tmp_path / "trial"
    shutil.copytree(phantom / "trial", t)
    return t


def _track(trial, init, out, *extra):
    return main(["track", str(trial), "--init", str(init), "--out", str(out), "--quiet", *extra])


def test_trial_with_utf8_bom_reads(phantom, tmp_path):
    from core.io.trial import load_trial
    t = _copy_trial(phantom, tmp_path)
    toml = t / "trial.toml"
    toml.write_bytes(b"\xef\xbb\xbf" + toml.read_bytes())
    assert load_trial(t).bone_names == ["femur", "tibia"]


def test_trial_toml_folder_named_as_such(phantom, tmp_path):
    from core.io.trial import load_trial
    t = tmp_path / "t"
    (t / "trial.toml").mkdir(parents=True)
    with pytest.raises(InputError, match="is a folder"):
        load_trial(t / "trial.toml")


@pytest.mark.parametrize("defect,problem", [
    ("mesh_far", "outside its volume"),
    ("mesh_swapped", "outside its volume"),
    ("no_bone_hu", "no bone-like values"),
    ("blank_frame", "blank radiograph"),
])
def test_track_refuses_before_work(phantom, tmp_path, capsys, defect, problem):
    import nibabel as nib
    import trimesh
    t = _copy_trial(phantom, tmp_path)
    text = (t / "trial.toml").read_text()
    if defect == "mesh_far":
        m = trimesh.load(str(t / "models" / "femur.stl"))
        m.apply_translation([1000.0, 0.0, 0.0])
        m.export(str(t / "models" / "femur.stl"))
    elif defect == "mesh_swapped":
        text = text.replace('mesh = "models/femur.stl"', 'mesh = "models/tibia.stl"')
        (t / "trial.toml").write_text(text)
    elif defect == "no_bone_hu":
        f = next((t / "volumes").glob("tibia*"))
        img = nib.load(str(f))
        nib.save(nib.Nifti1Image(np.clip(np.asarray(img.dataobj, np.float32), -1000, 100), img.affine), str(f))
    elif defect == "blank_frame":
        import cv2
        f = sorted((t / "radiographs" / "cam1").iterdir())[0]
        a = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(f), np.zeros_like(a))
    rc = _track(t, phantom / "init", tmp_path / "out")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and problem in err[0], err
    assert not (tmp_path / "out").exists()                       # refused before any work or writing


def test_unwritable_or_invalid_output_folder_before_work(phantom, tmp_path, capsys):
    f = tmp_path / "file"
    f.write_text("x")
    rc = _track(phantom / "trial", phantom / "init", f / "out")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "is a file" in err[0]
    rc = _track(phantom / "trial", phantom / "init", tmp_path / ("x" * 300))
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "300 characters" in err[0]


def test_read_only_output_folder_before_work(phantom, tmp_path, capsys):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        import os
        if os.access(ro, os.W_OK):
            pytest.skip("running as a user who can write anywhere (root)")
        rc = _track(phantom / "trial", phantom / "init", ro / "out")
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and "cannot write" in err[0]
    finally:
        ro.chmod(0o700)


def test_bones_named_twice_or_empty(phantom, tmp_path, capsys):
    for b in ("femur,femur", "femur,,tibia"):
        rc = _track(phantom / "trial", phantom / "init", tmp_path / "o", "--bones", b)
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2 and len(err) == 1 and "--bones" in err[0]
    assert not (tmp_path / "o").exists()


def test_init_with_mirror_pose(phantom, tmp_path, capsys):
    init = tmp_path / "init"
    init.mkdir()
    for b in ("femur", "tibia"):
        P = read_tra(phantom / "init" / f"{b}.tra")
        if b == "tibia":
            P[0][:3, 0] *= -1.0
        lines = [_tra_line(M) if np.all(np.isfinite(M)) else ",".join(["NaN"] * 16) for M in P]
        (init / f"{b}.tra").write_text("\n".join(lines) + "\n")
    rc = _track(phantom / "trial", init, tmp_path / "o")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "tibia.tra:1" in err[0] and "determinant" in err[0]


def test_camera_one_frame_short_names_the_counts(phantom, tmp_path, capsys):
    import re
    import shutil
    t = _copy_trial(phantom, tmp_path)
    shutil.copytree(t / "radiographs" / "cam1", t / "radiographs" / "cam2")
    sorted((t / "radiographs" / "cam2").iterdir())[-1].unlink()          # one frame short
    text = (t / "trial.toml").read_text()
    cam = re.search(r"\[\[cameras\]\].*?(?=\n\[\[|\Z)", text, re.S).group(0)
    text = text.replace(cam, cam + "\n\n" + cam.replace('"cam1"', '"cam2"').replace("cam1\"", "cam2\"")
                        .replace("radiographs/cam1", "radiographs/cam2"), 1)
    (t / "trial.toml").write_text(text)
    rc = _track(t, phantom / "init", tmp_path / "o")
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "frame counts differ: cam1 3, cam2 2" in err[0], err


def test_manifest_detects_a_mixed_folder(tmp_path):
    from core.runs.outputs import OutputFolder, verify_folder
    of = OutputFolder(tmp_path / "out")
    (of.tmp / "femur.tra").write_text("a\n")
    (of.tmp / "tibia.tra").write_text("b\n")
    of.commit(["femur.tra", "tibia.tra"], {"status": "complete"})
    doc = verify_folder(tmp_path / "out")
    assert doc["status"] == "complete" and sorted(doc["files"]) == ["femur.tra", "tibia.tra"]
    (tmp_path / "out" / "femur.tra").write_text("another run's\n")
    with pytest.raises(InputError, match="femur.tra: differs"):
        verify_folder(tmp_path / "out")
    assert json.loads((tmp_path / "out" / "run.json").read_text())["format"] == "kneetrack-run/1"


def test_commit_swaps_in_one_step_and_recover_undoes_a_killed_fallback(tmp_path, monkeypatch):
    import core.runs.outputs as outputs
    from core.runs.outputs import OutputFolder, recover
    out = tmp_path / "out"
    for content in ("old", "new"):
        of = OutputFolder(out)
        (of.tmp / "femur.tra").write_text(content)
        of.commit(["femur.tra"], {"status": "complete"}, drop_old={"femur.tra"})
    assert (out / "femur.tra").read_text() == "new" and [p.name for p in tmp_path.iterdir()] == ["out"]
    # where renameat2 is missing: two renames; a kill between them leaves .out.old-<pid> and no out
    monkeypatch.setattr(outputs, "_renameat2_exchange", lambda a, b: False)
    of = OutputFolder(out)
    (of.tmp / "femur.tra").write_text("newer")
    real_rename = outputs.os.rename
    calls = []

    def killed_after_first(a, b):
        calls.append((a, b))
        if len(calls) == 2:
            raise KeyboardInterrupt            # the kill, between the two renames
        real_rename(a, b)

    monkeypatch.setattr(outputs.os, "rename", killed_after_first)
    with pytest.raises(KeyboardInterrupt):
        of.commit(["femur.tra"], {"status": "complete"})
    monkeypatch.setattr(outputs.os, "rename", real_rename)
    assert not out.exists()
    old = next(tmp_path.glob(".out.old-*"))
    old.rename(old.with_name(".out.old-999999999"))        # as left by a process that is gone
    recover(out)
    assert (out / "femur.tra").read_text() == "new"         # the complete old run is back
    of.discard()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]
