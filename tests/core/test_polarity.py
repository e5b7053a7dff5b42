"""Radiograph polarity: decided once per camera over its sequence, the same at every pyramid level.

The planted truth: synthetic radiographs whose bone is dark (the physics) with
the vignetting of a real image intensifier (darker towards the rim of the
field, where the old edge-ring rule read them as bone-bright), an arm
entering from the border, and their inversions and DRR-like images (bone bright).
"""
from __future__ import annotations

import numpy as np
import pytest

from core.io.timeline import build_timeline
from core.registration.images import ImagePyramid
from core.registration.similarity import (_edge_ring_rule, _decision_image, decide_polarity,
                                          decide_sequence_polarity, flat_contrast, prepare_fixed)


def vignetted_radiograph(size_px: int = 512, *, seed: int = 0, shift_px: float = 0.0) -> np.ndarray:
    """(size, size) float32 in [0, 1]: bone dark, soft tissue grey, direct beam bright but vignetted.

    Black outside a circular field (radius 0.47 size); inside, the beam falls
    from 1 at the centre to 0.45 at the rim; a forearm (soft tissue, x0.75)
    enters from the bottom border with two bone shafts (x0.45, trabecular
    texture) shifted ``shift_px`` sideways.
    """
    rng = np.random.default_rng(seed)
    n = size_px
    v, u = (np.mgrid[0:n, 0:n] + 0.5) / n
    r = np.hypot(u - 0.5, v - 0.5)
    beam = 1.0 - 0.55 * (r / 0.47) ** 2
    s = shift_px / n
    arm = (np.abs(u - 0.45 - s - 0.25 * (1 - v)) < 0.17) & (v > 0.25)
    shafts = [(np.abs(u - c - s - 0.25 * (1 - v)) < 0.045) & (v > 0.35) for c in (0.38, 0.52)]
    att = np.ones((n, n))
    att[arm] *= 0.75
    tex = 1.0 + 0.15 * np.sin(u * n / 3.0) * np.sin(v * n / 4.0)
    for m in shafts:
        att[m] *= 0.45 * tex[m]
    img = beam * att + 0.01 * rng.standard_normal((n, n))
    img[r > 0.47] = 0.0
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def drr_like(size_px: int = 256) -> np.ndarray:
    """(size, size) float32: two bright bone shafts with texture on an empty (0) background."""
    n = size_px
    v, u = (np.mgrid[0:n, 0:n] + 0.5) / n
    img = np.zeros((n, n))
    for c in (0.38, 0.52):
        m = (np.abs(u - c - 0.25 * (1 - v)) < 0.045) & (v > 0.35)
        img[m] = 1.0 + 0.15 * np.sin(u[m] * n / 3.0) * np.sin(v[m] * n / 4.0)
    return img.astype(np.float32)


def test_vignetted_radiograph_is_bone_dark_at_every_level():
    radio = vignetted_radiograph(512)
    img, fov = _decision_image(radio)
    assert _edge_ring_rule(img, fov) == "bright_bone"          # the old rule: fooled by the vignetting
    assert flat_contrast(img, fov) > 0.2
    for level_px in (128, 256, 512):
        f = prepare_fixed(radio, level_factor=level_px / 512)
        assert f.shape == (level_px, level_px)
        assert f.polarity == "dark_bone" and f.polarity_sign == -1, level_px
    # the contrast has the same sign at each decision resolution
    for size in (128, 256, 512):
        small = prepare_fixed(radio, polarity="bright_bone", level_factor=size / 512)
        assert flat_contrast(small.image, small.fov_mask) > 0.2, size


def test_inverted_and_drr_like_images_are_bone_bright():
    radio = vignetted_radiograph(256)
    fov = radio > 0
    inverted = np.where(fov, 1.0 - radio, 0.0).astype(np.float32)   # bone bright, background dark
    pol, c = decide_polarity(inverted, fov_mask=fov)
    assert pol == "bright_bone" and c < -0.2
    pol_r, c_r = decide_polarity(radio, fov_mask=fov)
    assert pol_r == "dark_bone" and c_r == pytest.approx(-c, abs=0.02)   # antisymmetric under inversion
    pol_d, c_d = decide_polarity(drr_like(256), fov_mask=None)
    assert pol_d == "bright_bone" and c_d < -0.05


def test_sequence_decision_is_the_majority_and_reports_it():
    frames = [vignetted_radiograph(256, seed=k, shift_px=6 * k) for k in range(4)] + [drr_like(256)]
    d = decide_sequence_polarity(frames)
    assert d.polarity == "dark_bone" and d.source == "auto" and d.sign == -1
    assert d.frames == (0, 1, 2, 3, 4) and d.votes.count("dark_bone") == 4 and d.votes[4] == "bright_bone"
    assert d.text().startswith("dark_bone (auto: 4 of 5 frames agree")
    with pytest.raises(ValueError):
        decide_sequence_polarity([])


class _FakeTrial:
    """Just what ImagePyramid reads: one camera, its frames and timeline (no calibration needed here)."""

    def __init__(self, frames):
        self._frames = frames

    def timeline(self):
        return build_timeline([("cam1", len(self._frames), 30.0, 0.0)])

    def frames(self, view):
        return self._frames


def test_image_pyramid_uses_one_polarity_for_every_frame_and_level():
    # frame 2 alone would be decided bone-bright (a DRR-like frame): the camera's decision holds for it too
    frames = [vignetted_radiograph(256, seed=k) for k in range(4)]
    frames[2] = drr_like(256)
    images = ImagePyramid(_FakeTrial(frames))
    assert prepare_fixed(frames[2]).polarity == "bright_bone"
    dec = images.polarities()["cam1"]
    assert dec.polarity == "dark_bone" and dec.votes.count("dark_bone") == 3
    for i in range(4):
        for scale in (0.25, 0.5, 1.0):
            f = images.fixed_image("cam1", i, scale)
            assert f.polarity == "dark_bone" and f.polarity_sign == -1
    fixed = ImagePyramid(_FakeTrial(frames), polarity="bright_bone")
    assert fixed.polarity("cam1").text() == "bright_bone (configured)"
    assert fixed.fixed_image("cam1", 0, 1.0).polarity == "bright_bone"


@pytest.mark.shared_data
def test_real_wrist_radiographs_are_bone_dark_in_both_cameras(capsys):
    """The wrist sample's six radiographs (bone dark, vignetted): dark_bone at 128/256/512 px and in `info`."""
    from app.cli import main
    from core.io.trial import load_trial
    from tests.conftest import shared_data_dir

    d = shared_data_dir("autoscoper_wrist")
    trial = load_trial(d / "wrist.cfg", cfg_options={"femur": "rad_dcm_cropped", "frame_rate_hz": 250.0})
    images = ImagePyramid(trial)
    for cam in trial.camera_names:
        dec = images.polarity(cam)
        assert dec.polarity == "dark_bone" and dec.votes == ("dark_bone",) * 3 and min(dec.contrasts) > 0.3
        for k in range(3):
            raw = trial.frames(cam)[k]
            for px in (128, 256, 512):     # each level's own image decides the same
                small = prepare_fixed(raw, polarity="bright_bone", level_factor=px / 1760)
                assert flat_contrast(small.image, small.fov_mask) > 0.3, (cam, k, px)
    assert main(["info", str(d / "wrist.cfg"), "--femur", "rad_dcm_cropped", "--frame-rate", "250"]) == 0
    out = capsys.readouterr().out
    assert out.count('radiograph polarity (tracking.polarity = "auto"): dark_bone (auto: 3 of 3 frames agree') == 2
