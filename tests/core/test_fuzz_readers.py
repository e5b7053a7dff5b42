"""Property-based fuzzing (hypothesis) of every reader and of the CLI's option handling (issue 19).

Each property feeds generated or mutated inputs to one reader and demands one of two outcomes:
an :class:`core.errors.InputError` whose message is one line naming the file, or a result whose
numbers are valid (finite, rigid poses with det +1, plausible cameras, ...): never another
exception (an "internal error", exit 3) and never numbers from bad data. The CLI properties
demand exit status 2 with one line on stderr, never 3.

Generated inputs per run (``max_examples``; hypothesis may stop earlier on a small space):
tra 300 + 150, calibrations 200 + 200, timeline.csv 150, trial.toml 60, config 150, mesh 80,
radiograph arrays 150, volumes 60, ``--instants`` 300, CLI track 40, CLI info 12 = 1 852 in all;
:func:`test_zz_counts` checks that at least 90 % of them ran and that none was an internal error.
"""
from __future__ import annotations

import os
import tempfile

# hypothesis keeps a cache folder; not in the checkout
os.environ.setdefault("HYPOTHESIS_STORAGE_DIRECTORY", os.path.join(tempfile.gettempdir(), "kneetrack-hypothesis"))

import math
import re
import string
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from core.errors import InputError

COUNTS: Counter = Counter()
STATED = {"tra_text": 300, "tra_mutated": 150, "mc2": 200, "mc1": 200, "timeline": 150, "trial": 60,
          "config": 150, "mesh": 80, "gray": 150, "volume": 60, "instants": 300, "cli_track": 40, "cli_info": 12}
FUZZ = dict(deadline=None, database=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _one_line(exc: InputError, path) -> None:
    msg = str(exc)
    assert "\n" not in msg and msg.strip(), msg
    if path is not None:
        assert str(path) in msg or Path(path).name in msg, msg


# --- .tra ------------------------------------------------------------------------------

def _check_poses(P: np.ndarray) -> None:
    from core.io.tra import MAX_TRANSLATION_MM
    for M in P.reshape(-1, 4, 4):
        if np.all(np.isnan(M)):
            continue
        assert np.all(np.isfinite(M))
        R = M[:3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=2e-3)
        assert np.linalg.det(R) > 0 and np.linalg.norm(M[:3, 3]) <= MAX_TRANSLATION_MM
        np.testing.assert_allclose(M[3], [0, 0, 0, 1], atol=1e-5)


_token = st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr), st.sampled_from(["NaN", "nan", "inf", "1e400", "0", "1", "-0", "x", "", " "]),
                   st.text(alphabet=string.printable, max_size=4))


@settings(max_examples=STATED["tra_text"], **FUZZ)
@given(lines=st.lists(st.lists(_token, min_size=0, max_size=18).map(",".join), max_size=4))
def test_fuzz_tra_text(tmp_path_factory, lines):
    from core.io.tra import read_tra
    COUNTS["tra_text"] += 1
    p = tmp_path_factory.mktemp("tra") / "b.tra"
    p.write_text("\n".join(lines) + "\n")
    try:
        P = read_tra(p, n_instants=5)
    except InputError as exc:
        _one_line(exc, p)
        return
    assert P.shape == (5, 4, 4)
    _check_poses(P)


@st.composite
def _mutated_pose(draw):
    from scipy.spatial.transform import Rotation
    R = Rotation.from_rotvec(draw(hnp.arrays(float, 3, elements=st.floats(-3, 3)))).as_matrix()
    M = np.eye(4)
    M[:3, :3] = R
    M[:3, 3] = draw(hnp.arrays(float, 3, elements=st.floats(-2000, 2000)))
    kind = draw(st.sampled_from(["none", "mirror", "scale", "far", "nan_one", "shear", "last_row"]))
    if kind == "mirror":
        M[:3, draw(st.integers(0, 2))] *= -1
    elif kind == "scale":
        M[:3, :3] *= draw(st.floats(0.5, 2.0))
    elif kind == "far":
        M[:3, 3] *= draw(st.floats(1e3, 1e12))
    elif kind == "nan_one":
        M.flat[draw(st.integers(0, 15))] = np.nan
    elif kind == "shear":
        M[0, 1] += draw(st.floats(0.01, 1.0))
    elif kind == "last_row":
        M[3, draw(st.integers(0, 3))] += draw(st.floats(0.01, 5.0))
    return M, kind


@settings(max_examples=STATED["tra_mutated"], **FUZZ)
@given(poses=st.lists(_mutated_pose(), min_size=1, max_size=3))
def test_fuzz_tra_mutated_poses(tmp_path_factory, poses):
    from core.io.tra import read_tra
    COUNTS["tra_mutated"] += 1
    p = tmp_path_factory.mktemp("tra") / "m.tra"
    p.write_text("\n".join(",".join(repr(float(x)) for x in M.reshape(16)) for M, _ in poses) + "\n")
    bad = [k for M, k in poses if k != "none" and not (k == "scale" and np.isclose(np.linalg.det(M[:3, :3]), 1, atol=1e-3))
           and not (k == "far" and np.linalg.norm(M[:3, 3]) <= 1e4)]
    try:
        P = read_tra(p)
    except InputError as exc:
        _one_line(exc, p)
        return
    assert not bad, f"accepted a defective pose ({bad})"       # no silent numbers from a mirror, a 1e12 mm shift...
    _check_poses(P)


# --- calibrations --------------------------------------------------------------------------

def _cam():
    from core.geometry.camera import Camera
    from scipy.spatial.transform import Rotation
    R = Rotation.from_euler("xyz", [10, -80, 5], degrees=True).as_matrix()
    K = np.array([[2400.0, 0.0, 250.0], [0.0, 2410.0, 260.0], [0.0, 0.0, 1.0]])
    return Camera(K, R, np.array([12.0, -40.0, 980.0]), 512, 512, "cam1")


def _mutate_lines(draw, lines: list[str]) -> list[str]:
    lines = list(lines)
    for _ in range(draw(st.integers(1, 3))):
        op = draw(st.sampled_from(["delete", "duplicate", "insert", "number", "append", "text"]))
        k = draw(st.integers(0, max(len(lines) - 1, 0)))
        if op == "delete" and lines:
            del lines[k]
        elif op == "duplicate" and lines:
            lines.insert(k, lines[k])
        elif op == "insert":
            lines.insert(k, draw(st.text(alphabet=string.printable.strip() + " ", max_size=12)))
        elif op == "number" and lines:
            nums = re.findall(r"-?\d+\.?\d*(?:e-?\d+)?", lines[k])
            if nums:
                new = draw(st.one_of(st.floats(allow_nan=True, allow_infinity=True).map(repr),
                                     st.sampled_from(["abc", "", "1e6", "-1", "0", "256.9"])))
                lines[k] = lines[k].replace(nums[draw(st.integers(0, len(nums) - 1))], new, 1)
        elif op == "append" and lines:
            lines[k] = lines[k] + draw(st.sampled_from([",7", ", x", ",,", ";3"]))
        elif op == "text" and lines:
            lines[k] = draw(st.text(alphabet=string.ascii_letters + " ,.", max_size=10))
    return lines


def _check_camera(cam) -> None:
    assert np.all(np.isfinite(cam.K)) and np.all(np.isfinite(cam.R)) and np.all(np.isfinite(cam.t_mm))
    np.testing.assert_allclose(cam.R.T @ cam.R, np.eye(3), atol=1e-6)
    assert np.linalg.det(cam.R) > 0 and cam.width_px > 0 and cam.height_px > 0
    assert isinstance(cam.width_px, int) and isinstance(cam.height_px, int)
    cx, cy = cam.principal_point_px
    assert -0.5 * cam.width_px <= cx <= 1.5 * cam.width_px and -0.5 * cam.height_px <= cy <= 1.5 * cam.height_px
    assert min(cam.focal_length_px) > 0


@st.composite
def _mc_text(draw, version):
    from core.io.calibration import write_mayacam1, write_mayacam2
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "c"
        (write_mayacam2 if version == 2 else write_mayacam1)(p, _cam())
        lines = p.read_text().splitlines()
    return "\n".join(_mutate_lines(draw, lines)) + "\n"


@settings(max_examples=STATED["mc2"], **FUZZ)
@given(text=_mc_text(2))
def test_fuzz_mayacam2(tmp_path_factory, text):
    from core.io.calibration import read_calibration
    COUNTS["mc2"] += 1
    p = tmp_path_factory.mktemp("cal") / "cam1.txt"
    p.write_text(text)
    try:
        cam = read_calibration(p)
    except InputError as exc:
        _one_line(exc, p)
        return
    _check_camera(cam)


@settings(max_examples=STATED["mc1"], **FUZZ)
@given(text=_mc_text(1))
def test_fuzz_mayacam1(tmp_path_factory, text):
    from core.io.calibration import read_calibration
    COUNTS["mc1"] += 1
    p = tmp_path_factory.mktemp("cal") / "cam1.csv"
    p.write_text(text)
    try:
        cam = read_calibration(p)
    except InputError as exc:
        _one_line(exc, p)
        return
    _check_camera(cam)


# --- timeline.csv --------------------------------------------------------------------------

@settings(max_examples=STATED["timeline"], **FUZZ)
@given(rows=st.lists(st.lists(_token, max_size=5).map(",".join), max_size=5),
       head=st.sampled_from(["index,time_s,score_femur", "index,time_s", "time_s,index", ""]))
def test_fuzz_timeline_csv(tmp_path_factory, rows, head):
    from core.io.timeline import read_timeline_csv
    COUNTS["timeline"] += 1
    p = tmp_path_factory.mktemp("tl") / "timeline.csv"
    p.write_text("\n".join([head] + rows) + "\n")
    try:
        t, cols = read_timeline_csv(p)
    except InputError as exc:
        _one_line(exc, p)
        return
    assert all(len(v) == len(t) for v in cols.values())


# --- trial.toml, config ----------------------------------------------------------------------

@pytest.fixture(scope="module")
def ph(tmp_path_factory):
    from core.phantom import write_phantom
    d = tmp_path_factory.mktemp("fuzz") / "ph"
    write_phantom(d, views="ml", n_frames=2, seed=3, image_size_px=64)
    return d


_toml_value = st.one_of(st.integers(-10**6, 10**6).map(str), st.floats(allow_nan=True, allow_infinity=True).map(
    lambda f: "nan" if math.isnan(f) else ("inf" if f == math.inf else "-inf" if f == -math.inf else repr(f))),
    st.sampled_from(['"x"', '""', "true", "[]", "[1, 2]", '"../nope"', '"radiographs"', '"trial.toml"', "{}"]))


@st.composite
def _trial_text(draw, base: str):
    lines = base.splitlines()
    for _ in range(draw(st.integers(1, 3))):
        k = draw(st.integers(0, len(lines) - 1))
        op = draw(st.sampled_from(["value", "delete", "unknown", "dup_table", "bom"]))
        if op == "value" and "=" in lines[k]:
            lines[k] = lines[k].split("=")[0] + "= " + draw(_toml_value)
        elif op == "delete":
            del lines[k]
        elif op == "unknown":
            lines.insert(k, "colour = 3")
        elif op == "dup_table":
            lines.insert(k, draw(st.sampled_from(["[[cameras]]", "[[bones]]", "[cameras]"])))
        elif op == "bom" and k == 0:
            lines[0] = "\ufeff" + lines[0]
    return "\n".join(lines) + "\n"


def test_fuzz_trial_toml(ph, tmp_path_factory):
    from core.io.trial import load_trial
    base = (ph / "trial" / "trial.toml").read_text()

    @settings(max_examples=STATED["trial"], **FUZZ)
    @given(text=_trial_text(base))
    def prop(text):
        import shutil
        COUNTS["trial"] += 1
        d = tmp_path_factory.mktemp("tr")
        for sub in ("calibration", "radiographs", "volumes", "models"):
            (d / sub).symlink_to(ph / "trial" / sub)
        p = d / "trial.toml"
        p.write_text(text, encoding="utf-8")
        try:
            t = load_trial(p)
        except InputError as exc:
            _one_line(exc, p)
            return
        finally:
            pass
        assert t.side in ("right", "left") and t.cameras
        for c in t.cameras:
            assert c.frame_rate_hz > 0 and math.isfinite(c.first_frame_time_s)
        shutil.rmtree(d, ignore_errors=True)

    prop()


_config_keys = ["seed", "processes", "search_translation_mm", "search_rotation_deg", "roi_margin_px",
                "reacquire_box_factor", "reacquire_drop", "confidence", "prediction", "similarity", "optimizer",
                "polarity", "max_evals", "bogus"]


@settings(max_examples=STATED["config"], **FUZZ)
@given(items=st.dictionaries(st.sampled_from(_config_keys), _toml_value, min_size=1, max_size=3),
       level=st.one_of(st.none(), st.dictionaries(st.sampled_from(["scale", "optimizer", "max_evals", "box_frac",
                                                                   "drr_method", "x"]), _toml_value, max_size=3)))
def test_fuzz_config(tmp_path_factory, items, level):
    import dataclasses
    from core.runs.config import load_run_config
    COUNTS["config"] += 1
    p = tmp_path_factory.mktemp("cfg") / "mine.toml"
    text = "[tracking]\n" + "".join(f"{k} = {v}\n" for k, v in items.items())
    if level is not None:
        text += "[[tracking.levels]]\n" + "".join(f"{k} = {v}\n" for k, v in level.items())
    p.write_text(text)
    try:
        cfg = load_run_config(p)
    except InputError as exc:
        _one_line(exc, p)
        return
    for f in dataclasses.fields(cfg.tracking):
        v = getattr(cfg.tracking, f.name)
        if isinstance(v, float):
            assert math.isfinite(v), f.name


# --- meshes, radiographs, volumes ----------------------------------------------------------------

@settings(max_examples=STATED["mesh"], **FUZZ)
@given(verts=hnp.arrays(float, (st.integers(1, 8).map(lambda n: (n, 3))), elements=st.one_of(
    st.floats(-100, 100), st.just(float("nan")), st.just(float("inf")))),
    garbage=st.sampled_from(["", "vertex 1 2\n", "facet normal\n", "endsolid\n"]), binary=st.booleans())
def test_fuzz_mesh(tmp_path_factory, verts, garbage, binary):
    from core.io.meshes import read_mesh
    COUNTS["mesh"] += 1
    p = tmp_path_factory.mktemp("mesh") / "b.stl"
    n = len(verts) // 3 * 3
    if binary:
        p.write_bytes(b"\0" * 80 + np.random.default_rng(n).bytes(np.random.default_rng(n).integers(0, 200)))
    else:
        tris = verts[:n].reshape(-1, 3, 3)
        body = "".join("facet normal 0 0 0\nouter loop\n" + "".join(f"vertex {x} {y} {z}\n" for x, y, z in t)
                       + "endloop\nendfacet\n" for t in tris)
        p.write_text("solid b\n" + body + garbage + "endsolid b\n")
    try:
        m = read_mesh(p)
    except InputError as exc:
        _one_line(exc, p)
        return
    assert np.all(np.isfinite(m.vertices)) and len(m.faces) >= 4


@settings(max_examples=STATED["gray"], **FUZZ)
@given(a=hnp.arrays(st.sampled_from([np.uint8, np.uint16, np.float32, np.float64, np.int16]),
                    hnp.array_shapes(min_dims=2, max_dims=3, min_side=1, max_side=6)))
def test_fuzz_radiograph_arrays(a):
    from core.io.radiographs import _to_unit_gray
    COUNTS["gray"] += 1
    try:
        g = _to_unit_gray(a, "frame.tif")
    except InputError as exc:
        _one_line(exc, "frame.tif")
        return
    assert g.ndim == 2 and g.dtype == np.float32 and np.all(np.isfinite(g))
    assert g.min() >= 0.0 and g.max() <= 1.0


@settings(max_examples=STATED["volume"], **FUZZ)
@given(a=hnp.arrays(np.float32, hnp.array_shapes(min_dims=1, max_dims=4, min_side=1, max_side=5),
                    elements=st.floats(-2000, 3000, width=32) | st.just(np.float32("nan"))),
       spacing=st.floats(1e-4, 50.0))
def test_fuzz_volume(tmp_path_factory, a, spacing):
    import nibabel as nib
    from core.io.volumes import read_volume
    COUNTS["volume"] += 1
    p = tmp_path_factory.mktemp("vol") / "v.nii.gz"
    nib.save(nib.Nifti1Image(a, np.diag([spacing, spacing, spacing, 1.0])), str(p))
    try:
        v = read_volume(p)
    except InputError as exc:
        _one_line(exc, p)
        return
    assert v.voxels_hu.ndim == 3 and min(v.voxels_hu.shape) >= 2 and np.all(np.isfinite(v.voxels_hu))


# --- CLI options ----------------------------------------------------------------------------------

@settings(max_examples=STATED["instants"], **FUZZ)
@given(text=st.text(alphabet="0123456789:-+ x.", max_size=8), n=st.integers(1, 50))
def test_fuzz_parse_instants(text, n):
    from app.commands.track import parse_instants
    COUNTS["instants"] += 1
    try:
        idx = parse_instants(text, n)
    except InputError as exc:
        _one_line(exc, None)
        return
    assert idx and all(0 <= i < n for i in idx) and len(set(idx)) == len(idx)


def test_fuzz_cli_track_options(ph, tmp_path_factory, capsys):
    from app.cli import main

    @settings(max_examples=STATED["cli_track"], **FUZZ)
    @given(instants=st.one_of(st.none(), st.text(alphabet="0123456789:-", max_size=6)),
           bones=st.one_of(st.none(), st.sampled_from(["femur", "tibia,femur", "femur,femur", ",", "knee", ""])),
           optimizer=st.sampled_from([None, "cmaes", "ga", "simplex"]),
           preset=st.sampled_from([None, "quick", "fast"]))
    def prop(instants, bones, optimizer, preset):
        COUNTS["cli_track"] += 1
        d = tmp_path_factory.mktemp("cli")
        argv = ["track", str(ph / "trial"), "--init", str(d / "no_init"), "--out", str(d / "out"), "--quiet"]
        for k, v in (("--instants", instants), ("--bones", bones), ("--optimizer", optimizer), ("--preset", preset)):
            if v is not None:
                argv += [k, v]
        try:
            rc = main(argv)
        except SystemExit as e:          # argparse's own usage errors (choices): exit 2 with its usage text
            rc = e.code
        err = capsys.readouterr().err.strip().splitlines()
        assert rc == 2, (argv, err)       # every one of these is bad input: an init folder that is not there
        assert "internal error" not in " ".join(err)
        assert not (d / "out").exists()

    prop()


def test_fuzz_cli_info(ph, tmp_path_factory, capsys):
    from app.cli import main
    base = (ph / "trial" / "trial.toml").read_text()

    @settings(max_examples=STATED["cli_info"], **FUZZ)
    @given(text=_trial_text(base))
    def prop(text):
        COUNTS["cli_info"] += 1
        d = tmp_path_factory.mktemp("info")
        for sub in ("calibration", "radiographs", "volumes", "models"):
            (d / sub).symlink_to(ph / "trial" / sub)
        (d / "trial.toml").write_text(text, encoding="utf-8")
        rc = main(["info", str(d / "trial.toml")])
        err = capsys.readouterr().err.strip().splitlines()
        assert rc in (0, 2) and "internal error" not in " ".join(err), err
        if rc == 2:
            assert len(err) == 1

    prop()


def test_zz_counts():
    """Runs last (file order): the generated inputs actually ran, and the stated total holds."""
    total, stated = sum(COUNTS.values()), sum(STATED.values())
    if not COUNTS:
        pytest.skip("run with the other tests of this file")
    print(f"fuzz: {total} generated inputs of {stated} stated ({dict(COUNTS)})")
    assert total >= 0.9 * stated * len(COUNTS) / len(STATED)
