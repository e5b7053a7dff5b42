"""Timeline: sorted union of the cameras' frame times, merged within 1e-6 s."""
from __future__ import annotations

import numpy as np
import pytest

from core.io.timeline import Timeline, build_timeline


def test_single_plane():
    tl = build_timeline([("cam1", 5, 25.0, 0.1)])
    np.testing.assert_allclose(tl.times_s, 0.1 + np.arange(5) / 25.0, atol=1e-15)
    np.testing.assert_array_equal(tl.camera_frames["cam1"], np.arange(5))
    assert tl.n_instants == 5 and tl.is_synchronous and not tl.is_interleaved
    assert tl.kind == "single-plane" and tl.cameras_at(3) == ["cam1"]


def test_synchronous_biplane_merges_within_tolerance():
    # cam2's clock is 4e-7 s late: still the same instants.
    tl = build_timeline([("cam1", 4, 30.0, 0.0), ("cam2", 4, 30.0, 4e-7)])
    assert tl.n_instants == 4 and tl.is_synchronous and not tl.is_interleaved
    np.testing.assert_array_equal(tl.camera_frames["cam1"], [0, 1, 2, 3])
    np.testing.assert_array_equal(tl.camera_frames["cam2"], [0, 1, 2, 3])
    assert tl.cameras_at(2) == ["cam1", "cam2"]
    np.testing.assert_allclose(tl.times_s, np.arange(4) / 30.0, atol=1e-12)


def test_just_beyond_tolerance_is_two_instants():
    tl = build_timeline([("a", 1, 30.0, 0.0), ("b", 1, 30.0, 2e-6)])
    assert tl.n_instants == 2 and not tl.is_synchronous and tl.is_interleaved


def test_interleaved_biplane_alternates():
    tl = build_timeline([("cam1", 3, 30.0, 0.0), ("cam2", 3, 30.0, 1 / 60)])
    assert tl.n_instants == 6 and tl.is_interleaved and not tl.is_synchronous
    np.testing.assert_array_equal(tl.camera_frames["cam1"], [0, -1, 1, -1, 2, -1])
    np.testing.assert_array_equal(tl.camera_frames["cam2"], [-1, 0, -1, 1, -1, 2])
    np.testing.assert_allclose(tl.times_s, np.arange(6) / 60.0, atol=1e-12)
    assert [tl.cameras_at(i) for i in range(2)] == [["cam1"], ["cam2"]]
    assert tl.instant_of("cam2", 2) == 5 and tl.frame_of("cam1", 4) == 2
    assert np.all(np.diff(tl.times_s) > 0)


def test_different_rates_and_counts_give_mixed_timeline():
    # 60 Hz and 30 Hz from t=0: every other 60 Hz frame coincides with a 30 Hz one.
    tl = build_timeline([("fast", 6, 60.0, 0.0), ("slow", 3, 30.0, 0.0)])
    assert tl.n_instants == 6 and tl.kind == "mixed"
    np.testing.assert_array_equal(tl.camera_frames["slow"], [0, -1, 1, -1, 2, -1])
    np.testing.assert_array_equal(tl.n_cameras_per_instant, [2, 1, 2, 1, 2, 1])


def test_long_trial_times_are_exact_multiples():
    # 1000 frames: n / rate, not accumulated increments, so frame 999 merges with its partner.
    tl = build_timeline([("a", 1000, 120.0, 0.0), ("b", 1000, 120.0, 0.0)])
    assert tl.n_instants == 1000 and tl.is_synchronous
    assert tl.times_s[-1] == pytest.approx(999 / 120.0, abs=1e-12)


@pytest.mark.parametrize("cams, words", [
    ([("a", 3, 0.0, 0.0)], "frame rate"),
    ([("a", 3, -30.0, 0.0)], "frame rate"),
    ([("a", 3, float("nan"), 0.0)], "frame rate"),
    ([("a", 3, float("inf"), 0.0)], "frame rate"),
    ([("a", 3, 30.0, float("nan"))], "first frame time"),
    ([("a", 3, 30.0, 0.0), ("a", 3, 30.0, 0.0)], "duplicate"),
    ([("a", 3, 1e7, 0.0)], "closer than"),
])
def test_bad_cameras_raise(cams, words):
    with pytest.raises(ValueError, match=words):
        build_timeline(cams)


def test_empty_and_zero_frames():
    assert build_timeline([]).n_instants == 0
    tl = build_timeline([("a", 0, 30.0, 0.0), ("b", 2, 30.0, 0.0)])
    assert tl.n_instants == 2 and not tl.is_synchronous
    np.testing.assert_array_equal(tl.camera_frames["a"], [-1, -1])


def test_timeline_validates_lengths():
    with pytest.raises(ValueError, match="entries"):
        Timeline(np.zeros(3), {"a": np.zeros(2, int)})


def test_frame_numbers_give_the_times_and_keep_gaps():
    tl = build_timeline([("cam1", 3, 250.0, 0.0, [2, 99, 158]), ("cam2", 3, 250.0, 0.0, [2, 99, 158])])
    np.testing.assert_allclose(tl.times_s, [2 / 250, 99 / 250, 158 / 250])
    assert tl.is_synchronous
    np.testing.assert_array_equal(tl.camera_frames["cam1"], [0, 1, 2])           # positions in the sequence
    np.testing.assert_array_equal(tl.camera_frame_numbers["cam2"], [2, 99, 158])
    # a camera missing a frame: its other frames keep their times, the instant stays
    tl = build_timeline([("cam1", 3, 100.0, 0.0, [1, 2, 3]), ("cam2", 2, 100.0, 0.0, [1, 3])])
    np.testing.assert_allclose(tl.times_s, [0.01, 0.02, 0.03])
    np.testing.assert_array_equal(tl.camera_frames["cam2"], [0, -1, 1])
    np.testing.assert_array_equal(tl.camera_frame_numbers["cam2"], [1, -1, 3])
    assert tl.kind == "mixed"
    # without numbers: as before, numbers = indices
    tl = build_timeline([("cam1", 3, 10.0, 0.5)])
    np.testing.assert_array_equal(tl.camera_frame_numbers["cam1"], [0, 1, 2])


@pytest.mark.parametrize("nums, words", [([1, 2], "2 frame numbers for 3 frames"), ([3, 2, 5], "must increase")])
def test_bad_frame_numbers(nums, words):
    with pytest.raises(ValueError, match=words):
        build_timeline([("cam1", 3, 10.0, 0.0, nums)])
