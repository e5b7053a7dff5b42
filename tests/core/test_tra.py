""".tra pose files: round trip, NaN lines, column-major option, malformed input; Autoscoper's volume
frame (hand-computed voxel positions, and its ray caster's texture addressing re-expressed)."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.errors import InputError, OutputExistsError
from core.io.tra import (
    T_model_from_autoscoper, autoscoper_from_kneetrack, autoscoper_T_volume_from_voxel, keyframe_indices,
    kneetrack_from_autoscoper, read_tra, write_tra)
from core.io.volumes import tiff_T_model_from_voxel


def _poses(n=7, seed=0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    P = np.tile(np.eye(4), (n, 1, 1))
    P[:, :3, :3] = Rotation.from_rotvec(rng.normal(size=(n, 3))).as_matrix()
    P[:, :3, 3] = rng.uniform(-200, 200, size=(n, 3))
    return P


def test_round_trip_with_nan_lines(tmp_path):
    P = _poses()
    P[[1, 4]] = np.nan
    write_tra(tmp_path / "femur.tra", P)
    back = read_tra(tmp_path / "femur.tra")
    assert back.shape == (7, 4, 4)
    ok = keyframe_indices(back)
    np.testing.assert_array_equal(ok, [0, 2, 3, 5, 6])
    np.testing.assert_array_equal(back[ok], P[ok])  # repr() floats: exact
    assert np.all(np.isnan(back[[1, 4]]))
    lines = (tmp_path / "femur.tra").read_text().splitlines()
    assert lines[1] == ",".join(["NaN"] * 16)
    # Row-major: line = r11,r12,r13,tx,...
    v = [float(x) for x in lines[0].split(",")]
    assert v[3] == P[0, 0, 3] and v[1] == P[0, 0, 1] and v[12:] == [0, 0, 0, 1]


def test_column_major_option(tmp_path):
    P = _poses(3, seed=1)
    (tmp_path / "c.tra").write_text("\n".join(",".join(repr(float(x)) for x in M.T.reshape(16)) for M in P) + "\n")
    np.testing.assert_array_equal(read_tra(tmp_path / "c.tra", column_major=True), P)
    with pytest.raises(InputError, match="column-major"):
        read_tra(tmp_path / "c.tra")  # read row-major, the bottom row is not 0,0,0,1


def test_padding_to_timeline_and_too_long(tmp_path):
    P = _poses(2)
    write_tra(tmp_path / "init.tra", P)
    back = read_tra(tmp_path / "init.tra", n_instants=5)
    assert back.shape == (5, 4, 4) and np.all(np.isnan(back[2:]))
    np.testing.assert_array_equal(back[:2], P)
    with pytest.raises(InputError, match="timeline has 1"):
        read_tra(tmp_path / "init.tra", n_instants=1)


def test_space_and_tab_separated_lines_read(tmp_path):
    P = _poses(2, seed=2)
    (tmp_path / "s.tra").write_text(" ".join(repr(float(x)) for x in P[0].reshape(16)) + "\n"
                                    + "\t".join(repr(float(x)) for x in P[1].reshape(16)) + "\n")
    np.testing.assert_array_equal(read_tra(tmp_path / "s.tra"), P)


@pytest.mark.parametrize("line, words", [
    (",".join(["1"] * 15), "expected 16 numbers"),
    ("1,0,0,0,0,1,0,0,0,0,1,x,0,0,0,1", "not a number"),
    ("1,0,0,0,0,1,0,0,0,0,1,NaN,0,0,0,1", "partly missing"),
    ("2,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1", "not a rigid transform"),
])
def test_malformed_lines_name_file_and_line(tmp_path, line, words):
    p = tmp_path / "bad.tra"
    p.write_text("1,0,0,0,0,1,0,0,0,0,1,0,0,0,0,1\n" + line + "\n")
    with pytest.raises(InputError) as ei:
        read_tra(p)
    assert f"{p}:2" in str(ei.value) and words in str(ei.value)


def test_missing_file_and_no_silent_overwrite(tmp_path):
    with pytest.raises(InputError, match="not found"):
        read_tra(tmp_path / "none.tra")
    write_tra(tmp_path / "a.tra", _poses(1))
    with pytest.raises(OutputExistsError):
        write_tra(tmp_path / "a.tra", _poses(1, seed=5))
    write_tra(tmp_path / "a.tra", _poses(1, seed=5), overwrite=True)
    np.testing.assert_array_equal(read_tra(tmp_path / "a.tra"), _poses(1, seed=5))


# --- Autoscoper's volume frame --------------------------------------------------------

SHAPE = (4, 3, 2)            # W columns, H rows, D pages
VS = (0.5, 0.6, 0.7)         # mm
CORNERS = np.array([[0, 0, 0, 1], [3, 2, 1, 1]], float)   # voxels (0,0,0) and (W-1, H-1, D-1)


@pytest.mark.parametrize("flip, auto_mm, model_mm", [
    # Autoscoper: (sx (i + 1/2), sy (H - 1/2 - j), -sz (k + 1/2)) on the flipped indices; kneetrack (sx i, sy j, sz k)
    ((0, 0, 0), [[0.25, 1.5, -0.35], [1.75, 0.3, -1.05]], [[0.0, 0.0, 0.0], [1.5, 1.2, 0.7]]),
    ((1, 0, 1), [[1.75, 1.5, -1.05], [0.25, 0.3, -0.35]], [[1.5, 0.0, 0.7], [0.0, 1.2, 0.0]]),
    ((0, 1, 0), [[0.25, 0.3, -0.35], [1.75, 1.5, -1.05]], [[0.0, 1.2, 0.0], [1.5, 0.0, 0.7]]),
])
def test_frames_at_corner_voxels_by_hand(flip, auto_mm, model_mm):
    A = autoscoper_T_volume_from_voxel(SHAPE, VS, flip)
    K = tiff_T_model_from_voxel(SHAPE, VS, flip)
    np.testing.assert_allclose((CORNERS @ A.T)[:, :3], auto_mm, atol=1e-12)
    np.testing.assert_allclose((CORNERS @ K.T)[:, :3], model_mm, atol=1e-12)
    T = T_model_from_autoscoper(SHAPE, VS, flip)
    np.testing.assert_allclose(T[:3, :3], np.diag([1.0, -1.0, -1.0]), atol=1e-12)   # rigid, whatever the flips
    np.testing.assert_allclose(T[:3, 3], [-0.25, 0.6 * 2.5, -0.35], atol=1e-12)


def test_pose_round_trip_puts_voxels_in_the_same_place():
    """A pose written by either tool puts the corner voxels at the same world points."""
    flip, off = (1, 1, 0), (10.0, -4.0, 2.5)
    P = _poses(5, seed=3)
    P[2] = np.nan
    P_auto = autoscoper_from_kneetrack(P, SHAPE, VS, flip=flip, offset_mm=off)
    assert np.all(np.isnan(P_auto[2]))
    A = autoscoper_T_volume_from_voxel(SHAPE, VS, flip)
    K = tiff_T_model_from_voxel(SHAPE, VS, flip, off)
    for i in (0, 1, 3, 4):
        np.testing.assert_allclose(CORNERS @ (P_auto[i] @ A).T, CORNERS @ (P[i] @ K).T, atol=1e-9)
        R = P_auto[i, :3, :3]
        np.testing.assert_allclose(R.T @ R, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) > 0
    back = kneetrack_from_autoscoper(P_auto, SHAPE, VS, flip=flip, offset_mm=off)
    np.testing.assert_allclose(back[[0, 1, 3, 4]], P[[0, 1, 3, 4]], atol=1e-9)


def _autoscoper_sampled_voxel(p_vol_mm, shape, vs, flip, crop_lo, crop_hi):
    """Which stored voxel Autoscoper's ray caster samples at volume point ``p_vol_mm``, re-expressed
    from its formulas: VolumeDescription (crop to [crop_lo, crop_hi] of the flipped array,
    invScale = 1 / (s dim), invTrans = (-lo0 / dim0, -(H - hi1 - 1) / dim1, lo2 / dim2)),
    RayCaster::setInvModelView (box = invScale * p + invTrans) and the kernel's normalised
    texture coordinate (box.x, 1 - box.y, -box.z), texel centres at (n + 1/2) / dim."""
    W, H, D = shape
    lo, hi = np.asarray(crop_lo), np.asarray(crop_hi)
    dim = hi - lo + 1
    inv_scale = 1.0 / (np.asarray(vs) * dim)
    inv_trans = np.array([-lo[0] / dim[0], -(H - hi[1] - 1) / dim[1], lo[2] / dim[2]])
    box = inv_scale * np.asarray(p_vol_mm) + inv_trans
    tex = np.array([box[0], 1.0 - box[1], -box[2]])
    flipped = tex * dim - 0.5 + lo
    stored = [(n - 1 - f) if fl else f for f, n, fl in zip(flipped, shape, flip)]
    return np.asarray(stored)


@pytest.mark.parametrize("flip", [(0, 0, 0), (1, 0, 0), (0, 1, 1), (1, 1, 1)])
def test_frame_agrees_with_autoscopers_ray_caster_addressing(flip):
    shape, vs = (9, 7, 5), (0.4, 0.45, 0.6)
    A = autoscoper_T_volume_from_voxel(shape, vs, flip)
    rng = np.random.default_rng(7)
    for _ in range(20):
        lo = rng.integers(0, 3, size=3)
        hi = np.array(shape) - 1 - rng.integers(0, 3, size=3)
        ijk = rng.integers(0, shape)
        p = (A @ np.append(ijk, 1.0))[:3]
        np.testing.assert_allclose(_autoscoper_sampled_voxel(p, shape, vs, flip, lo, hi), ijk, atol=1e-9)
