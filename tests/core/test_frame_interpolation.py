"""AIMT stage 2: motion-compensated frame interpolation (core/registration/frame_interpolation.py).

Planted truths: a textured image translated by a known amount per frame; the
synthesised middle (or extrapolated) frame must match the true one far better
than either neighbour does.
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.errors import InputError
from core.registration.frame_interpolation import (bracketing_frames, dense_flow, extrapolate_frame, fb_error,
                                                   interpolate_frame, synthesise_at)

H = W = 96


@pytest.fixture(scope="module")
def texture():
    rng = np.random.default_rng(0)
    return cv2.GaussianBlur(rng.random((2 * H, 2 * W)).astype(np.float32), (0, 0), 3.0)


def _shifted(base, d):
    """The texture translated by d (du, dv) px, the central H x W window."""
    M = np.float32([[1, 0, d[0]], [0, 1, d[1]]])
    img = cv2.warpAffine(base, M, (2 * W, 2 * H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)
    return img[H // 2:H // 2 + H, W // 2:W // 2 + W]


def _rms(a, b, m=8):
    return float(np.sqrt(np.mean((a[m:-m, m:-m] - b[m:-m, m:-m]) ** 2)))


@pytest.mark.parametrize("method", ["dis", "farneback"])
def test_interpolated_middle_of_a_planted_translation(texture, method):
    d = np.array([2.6, -1.8])                                  # px per instant; the neighbours are 2 instants apart
    i0, mid, i1 = _shifted(texture, -d), _shifted(texture, 0 * d), _shifted(texture, d)
    s = interpolate_frame(i0, i1, 0.5, method=method)
    err = _rms(s.image, mid)
    neighbours = min(_rms(i0, mid), _rms(i1, mid))
    # stated margin: at least 10x closer to the true middle frame than either neighbour (and than their average)
    assert err < 0.1 * neighbours, (err, neighbours)
    assert err < 0.1 * _rms(0.5 * (i0 + i1), mid)
    assert s.mode == "interpolated" and s.reliability[8:-8, 8:-8].mean() > 0.9


def test_interpolation_at_another_fraction_and_extrapolation(texture):
    d = np.array([1.5, 2.0])
    frames = [_shifted(texture, k * d) for k in range(4)]
    s = interpolate_frame(frames[0], frames[3], 1.0 / 3.0)     # jittered times: a third of the way
    assert _rms(s.image, frames[1]) < 0.15 * _rms(frames[0], frames[1])
    e = extrapolate_frame(frames[2], frames[1], 1.0)           # one gap beyond frame 2, away from frame 1
    assert _rms(e.image, frames[3]) < 0.15 * _rms(frames[2], frames[3])
    assert e.mode == "extrapolated"


def test_forward_backward_error_flags_two_overlapping_motions(texture):
    # two layers that add up (as bones do in a radiograph), moving in opposite directions in the centre
    a0, a1 = _shifted(texture, (0, 0)), _shifted(texture, (3, 0))
    b = np.zeros((H, W), np.float32)
    b[30:66, 30:66] = 1.0
    b = cv2.GaussianBlur(b, (0, 0), 2.0)
    m1 = np.roll(b, -3, axis=1)
    i0, i1 = a0 + 0.6 * b, a1 + 0.6 * m1
    f01, f10 = dense_flow(i0, i1), dense_flow(i1, i0)
    e = fb_error(f01, f10)
    s = interpolate_frame(i0, i1, 0.5)
    outer = e[4:24, 4:92]
    assert float(np.median(outer)) < 0.3                   # one motion: consistent flow
    # the synthesised view is trusted less where the layers overlap and move differently
    assert s.reliability[40:56, 40:56].mean() < s.reliability[4:24, 4:92].mean()


def test_bracketing_frames_and_bad_times():
    t = np.array([0.0, 1 / 30, 2 / 30, 3 / 30])
    assert bracketing_frames(t, 1 / 60)[:3] == ("interpolated", 0, 1)
    assert bracketing_frames(t, 1 / 60)[3] == pytest.approx(0.5)
    assert bracketing_frames(t, 2 / 30)[:2] == ("frame", 2)
    kind, k0, k1, beta = bracketing_frames(t, 3 / 30 + 1 / 60)
    assert (kind, k0, k1) == ("extrapolated", 3, 2) and beta == pytest.approx(0.5)
    assert bracketing_frames(t, -1 / 60)[:3] == ("extrapolated", 0, 1)
    assert bracketing_frames(t[:1], 0.5)[0] == "none"
    with pytest.raises(InputError, match="increase"):
        bracketing_frames(np.array([0.0, 0.1, 0.1]), 0.05)
    frames = [np.zeros((8, 8), np.float32)] * 4
    assert synthesise_at(frames, t, 3 / 30 + 1 / 60, extrapolate=False) is None
