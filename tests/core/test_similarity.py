"""Gradient correlation and NCC: identities, invariances, polarity, masks, FOV detection."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.registration.similarity import (SIMILARITY, FixedImage, detect_fov_mask, footprint_mask,
                             gradient_correlation, ncc, prepare_fixed)

MEASURES = list(SIMILARITY.items())


def _drr_like(H=96, W=112, seed=0):
    """Bone-bright on a dark background: two blobs and a little noise."""
    rng = np.random.default_rng(seed)
    v, u = np.mgrid[0:H, 0:W]
    img = (np.exp(-((u - 60) ** 2 + (v - 50) ** 2) / 200.0)
           + 0.6 * np.exp(-((u - 30) ** 2 / 60.0 + (v - 30) ** 2 / 150.0))
           + 0.02 * rng.standard_normal((H, W)))
    return np.clip(img, 0, None).astype(np.float32)


def _radiograph_like(H=96, W=112):
    """Bright background with a dark bone blob (fluoroscopy polarity)."""
    return (1.0 - 0.8 * _drr_like(H, W)).astype(np.float32)


@pytest.mark.parametrize("name,fn", MEASURES)
def test_self_is_one_and_affine_invariant(name, fn):
    img = _drr_like()
    fx = prepare_fixed(img, polarity="bright_bone", fov_mask=None)
    assert fn(fx, img) == pytest.approx(1.0, abs=1e-6)
    assert fn(fx, 3.5 * img + 10.0) == pytest.approx(1.0, abs=1e-6)
    assert fn(fx, 0.01 * img - 2.0) == pytest.approx(1.0, abs=1e-6)
    fx2 = prepare_fixed(4.0 * img + 100.0, polarity="bright_bone", fov_mask=None)
    assert fn(fx2, img) == pytest.approx(1.0, abs=1e-6)
    assert fn(fx, img, roi=(10, 5, 90, 80)) == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("name,fn", MEASURES)
def test_inverted_image_polarity(name, fn):
    drr = _drr_like()
    radio = _radiograph_like()            # = 1 - 0.8 * drr: bone dark
    fb = prepare_fixed(radio, polarity="bright_bone", fov_mask=None)
    assert fb.polarity_sign == 1
    assert fn(fb, drr) == pytest.approx(-1.0, abs=1e-6)
    fa = prepare_fixed(radio, polarity="auto", fov_mask=None)
    assert fa.polarity == "dark_bone" and fa.polarity_sign == -1
    assert fn(fa, drr) == pytest.approx(1.0, abs=1e-6)
    fd = prepare_fixed(radio, polarity="dark_bone", fov_mask=None)
    assert fn(fd, drr) == pytest.approx(1.0, abs=1e-6)
    # a DRR-like (dark background) image is kept as it is
    fk = prepare_fixed(drr, polarity="auto", fov_mask=None)
    assert fk.polarity == "bright_bone"
    assert fn(fk, drr) == pytest.approx(1.0, abs=1e-6)


def test_uint8_input_and_polarity_auto():
    radio = np.round(255 * _radiograph_like()).astype(np.uint8)
    f = prepare_fixed(radio)
    assert f.image.dtype == np.float32 and f.polarity == "dark_bone"
    assert gradient_correlation(f, _drr_like()) > 0.98


@pytest.mark.parametrize("name,fn", MEASURES)
def test_masks_and_roi_respected(name, fn):
    rng = np.random.default_rng(1)
    img = _drr_like()
    fx = prepare_fixed(img, polarity="bright_bone", fov_mask=None)
    drr = img + 0.3 * rng.random(img.shape).astype(np.float32)
    roi = (20, 15, 90, 80)
    mask = np.zeros(img.shape, bool)
    mask[25:70, 30:85] = True
    s_roi, s_mask = fn(fx, drr, roi=roi), fn(fx, drr, roi=roi, mask=mask)
    assert s_roi != s_mask
    changed = drr.copy()
    changed[:14, :] = rng.random((14, img.shape[1]))          # outside the roi and its 1-px border
    changed[:, 91:] = 5.0
    assert fn(fx, changed, roi=roi) == pytest.approx(s_roi, abs=1e-9)
    changed2 = drr.copy()
    outside = ~cv2.dilate(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    changed2[outside] = rng.random(outside.sum())
    assert fn(fx, changed2, roi=roi, mask=mask) == pytest.approx(s_mask, abs=1e-9)
    # the FOV mask of the fixed image works like a mask
    fm = prepare_fixed(img, polarity="bright_bone", fov_mask=mask)
    assert fn(fm, drr, roi=roi) == pytest.approx(s_mask, abs=1e-9)
    # an empty roi scores 0
    assert fn(fx, drr, roi=(50, 50, 50, 60)) == 0.0


def test_gc_matches_reference_numpy_formula():
    rng = np.random.default_rng(2)
    img = _drr_like()
    drr = np.roll(img, 3, axis=1) + 0.1 * rng.random(img.shape).astype(np.float32)
    fx = prepare_fixed(img, polarity="bright_bone", fov_mask=None)
    roi = (5, 0, 100, 96)
    gx = cv2.Sobel(drr, cv2.CV_64F, 1, 0, ksize=3)[:, 5:100].ravel()
    gy = cv2.Sobel(drr, cv2.CV_64F, 0, 1, ksize=3)[:, 5:100].ravel()
    fgx = cv2.Sobel(img, cv2.CV_64F, 1, 0, ksize=3)[:, 5:100].ravel()
    fgy = cv2.Sobel(img, cv2.CV_64F, 0, 1, ksize=3)[:, 5:100].ravel()
    ref = 0.5 * (np.corrcoef(fgx, gx)[0, 1] + np.corrcoef(fgy, gy)[0, 1])
    assert gradient_correlation(fx, drr, roi=roi) == pytest.approx(ref, abs=1e-6)
    assert ncc(fx, drr, roi=roi) == pytest.approx(np.corrcoef(img[:, 5:100].ravel(), drr[:, 5:100].ravel())[0, 1],
                                                  abs=1e-6)


def test_gc_peaks_at_alignment():
    img = _drr_like()
    fx = prepare_fixed(img, polarity="bright_bone", fov_mask=None)
    scores = [gradient_correlation(fx, np.roll(img, s, axis=1)) for s in range(-4, 5)]
    assert int(np.argmax(scores)) == 4
    assert scores[4] > scores[3] > scores[2] and scores[4] > scores[5] > scores[6]


def test_fov_auto_detection_of_black_circle_complement():
    H, W = 120, 140
    v, u = np.mgrid[0:H, 0:W]
    cu, cv, r = 72.0, 58.0, 52.0
    radio = _radiograph_like(H, W)
    radio[np.hypot(u - cu, v - cv) > r] = 0.0
    f = prepare_fixed(radio)
    assert not f.fov_all and f.polarity == "dark_bone"
    d = np.hypot(u - cu, v - cv)
    assert f.fov_mask[d < r - 4].all()
    assert not f.fov_mask[d > r].any()
    # the dark bone inside the field is not mistaken for the outside
    assert detect_fov_mask(radio)[50, 60]
    # no black border: all pixels inside
    assert prepare_fixed(_radiograph_like(H, W)).fov_all
    # the rim's gradient does not enter the score
    drr = _drr_like(H, W)
    assert gradient_correlation(f, drr) > 0.95


def test_level_factor_consistent_with_camera_scaled():
    img = _drr_like(96, 112)
    f = prepare_fixed(img, polarity="bright_bone", fov_mask=None, level_factor=0.5)
    assert f.shape == (48, 56) and f.level_factor == 0.5
    np.testing.assert_allclose(f.image, cv2.resize(img, (56, 48), interpolation=cv2.INTER_AREA), atol=1e-6)
    mask = np.zeros((96, 112), bool)
    mask[10:80, 20:100] = True
    fm = prepare_fixed(img, fov_mask=mask, level_factor=0.5)
    assert fm.fov_mask.shape == (48, 56) and fm.fov_mask[20, 30] and not fm.fov_mask[2, 2]
    with pytest.raises(ValueError):
        gradient_correlation(f, img)          # wrong level


def test_footprint_mask():
    drr = np.zeros((40, 50), np.float32)
    drr[20, 25] = 1.0
    m0 = footprint_mask(drr, dilate_px=0)
    assert m0.sum() == 1 and m0[20, 25]
    m = footprint_mask(drr, dilate_px=3)
    assert m[20, 28] and m[17, 25] and not m[20, 29] and not m[23, 28]
    assert m.dtype == bool and m.shape == drr.shape


def test_similarity_registry_and_fixed_type():
    assert set(SIMILARITY) == {"gc", "ncc"}
    f = prepare_fixed(_drr_like(), polarity="bright_bone")
    assert isinstance(f, FixedImage)
    assert f.gx.shape == f.image.shape and f.gy.dtype == np.float32
    with pytest.raises(ValueError):
        prepare_fixed(_drr_like(), polarity="sideways")


def test_polarity_auto_when_soft_tissue_fills_most_of_the_field():
    H, W = 100, 120
    v, u = np.mgrid[0:H, 0:W]
    radio = np.ones((H, W), np.float32)                      # air: bright
    radio[:, 18:102] = 0.6                                   # the leg fills most of the field
    radio[(np.abs(u - 60) < 9) & (v > 8)] = 0.3              # the bone shaft: dark
    f = prepare_fixed(radio, fov_mask=None)
    assert f.polarity == "dark_bone"
    drr = np.zeros((H, W), np.float32)
    drr[(np.abs(u - 60) < 9) & (v > 8)] = 1.0                # a DRR of the bone alone
    assert prepare_fixed(drr, fov_mask=None).polarity == "bright_bone"
    assert gradient_correlation(f, drr, roi=(40, 0, 80, 100)) > 0.99   # the leg edges lie outside


def test_gc_unit_vectors_give_gc_and_residual():
    from core.registration.similarity import gc_unit_vectors

    rng = np.random.default_rng(5)
    img = _drr_like()
    drr = np.roll(img, 2, axis=0) + 0.1 * rng.random(img.shape).astype(np.float32)
    fx = prepare_fixed(img, polarity="bright_bone", fov_mask=None)
    roi = (5, 3, 100, 90)
    mask = np.zeros(img.shape, bool)
    mask[10:80, 20:90] = True
    for m in (None, mask):
        d, f = gc_unit_vectors(fx, drr, roi=roi, mask=m)
        gc = gradient_correlation(fx, drr, roi=roi, mask=m)
        assert d @ f / 2 == pytest.approx(gc, abs=1e-6)
        assert float((d - f) @ (d - f)) == pytest.approx(4 - 4 * gc, abs=1e-5)
        d2, none = gc_unit_vectors(fx, drr, roi=roi, mask=m, fixed_part=False)
        assert none is None and np.array_equal(d, d2)
    d0, _ = gc_unit_vectors(fx, np.zeros_like(drr), roi=roi)
    assert not d0.any()                                   # a constant DRR scores 0
