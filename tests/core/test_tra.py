""".tra pose files: round trip, NaN lines, column-major option, malformed input."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.errors import InputError, OutputExistsError
from core.io.tra import keyframe_indices, read_tra, write_tra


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
