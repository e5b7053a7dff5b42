"""Cost and residual factories: one score, two forms; the image pyramid behind them."""
from __future__ import annotations

import numpy as np
import pytest

from core.io.tra import read_tra
from core.io.trial import load_trial
from core.phantom import write_phantom
from core.registration.costs import CostFactory
from core.registration.images import ImagePyramid
from core.registration.similarity import gradient_correlation
from core.render.drr import DrrBone, render_drr


@pytest.fixture(scope="module")
def biplane(tmp_path_factory):
    d = tmp_path_factory.mktemp("costs") / "bi"
    write_phantom(d, views="biplane", n_frames=2, seed=4, image_size_px=128)
    trial = load_trial(d / "trial")
    images = ImagePyramid(trial)
    bones = {"tibia": DrrBone.from_volume(trial.load_volume("tibia"))}
    return trial, images, bones, read_tra(d / "truth" / "tibia.tra")[1]


def test_level_scale_and_cameras(biplane):
    trial, images, _, _ = biplane
    view = images.views_at(1)[0]
    assert images.level_scale(view, 0.5) == pytest.approx(min(1.0, 0.5 * 512 / 128))
    assert images.level_scale(view, 0.125) == pytest.approx(0.5)
    assert images.camera(view, 1.0) is trial.camera(view)
    assert images.camera(view, 0.5).width_px == 64
    assert images.fixed_image(view, 1, 0.5) is images.fixed_image(view, 1, 0.5)   # cached


def test_cost_residual_and_similarity_agree(biplane):
    trial, images, bones, T_world_from_tibia = biplane
    costs = CostFactory(images, bones, similarity="gc", roi_margin_px=12)
    cost, inc = costs.cost("tibia", T_world_from_tibia, 1, 1.0, "splat", roi_pad_px=0)
    residual, inc_r, steps = costs.residual("tibia", T_world_from_tibia, 1, 1.0, "splat", roi_pad_px=0)
    views = costs.views("tibia", T_world_from_tibia, 1, 1.0, 0)
    assert len(views) == 2 and steps.shape == (6,) and np.all(steps > 0)
    # the cost is minus the mean GC over the views, the residual's squared norm 4 V (1 - mean GC)
    gc = [gradient_correlation(v.fixed, render_drr([bones["tibia"]], [inc.pose(np.zeros(6))], v.camera,
                                                   method="splat", roi=v.box), roi=v.box) for v in views]
    assert cost(np.zeros(6)) == pytest.approx(-np.mean(gc), abs=1e-9)
    r = residual(np.zeros(6))
    assert float(r @ r) == pytest.approx(4 * len(views) * (1 - np.mean(gc)), rel=1e-4)
    assert costs.similarity("tibia", T_world_from_tibia, 1, scale=1.0, method="splat") == pytest.approx(np.mean(gc))
    np.testing.assert_array_equal(inc.pose(steps), inc_r.pose(steps))
    # off the truth, the score drops
    assert cost(np.array([3.0, 0, 0, 0, 0, 0])) > cost(np.zeros(6))
