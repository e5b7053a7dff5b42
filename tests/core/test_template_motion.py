"""AIMT stage 1: particle-filter template registration and back-projection (core/registration/template_motion.py).

Planted truths: an image patch moved by a known 2D similarity (the filter must
recover it), and a known 3D increment of a bone seen by two calibrated cameras
(its two views' 2D increments must back-project to it).
"""
from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from core.geometry import transforms as tf
from core.phantom.setups import make_setup
from core.registration.template_motion import (Similarity2D, fit_similarity_2d, pose_from_view_increments,
                                               register_template, systematic_resample)

H = W = 128


@pytest.fixture(scope="module")
def texture():
    rng = np.random.default_rng(4)
    return cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 2.5)


def _moved(img, du, dv, rot_deg, scale, centre):
    """``img`` moved by the similarity (a point p goes to c + s R (p - c) + d; +rot turns +u towards +v)."""
    M = cv2.getRotationMatrix2D(centre, -rot_deg, scale)    # OpenCV's angle is counter-clockwise on screen
    M[:, 2] += [du, dv]
    return cv2.warpAffine(img, M, (W, H), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


@pytest.mark.parametrize("planted", [(3.4, -2.2, 5.0, 1.02), (-4.5, 1.5, -3.0, 0.98)])
def test_particle_filter_recovers_a_planted_shift_and_rotation(texture, planted):
    du, dv, rot, sc = planted
    cur = _moved(texture, du, dv, rot, sc, (64.0, 64.0))
    m = register_template(texture, cur, (34, 34, 94, 94), centre_px=(64.0, 64.0), n_particles=200,
                          iterations=6, sigma_px=3.0, sigma_deg=3.0, seed=1)
    est = m.similarity
    # stated tolerance: 0.3 px, 0.3 deg, 1 % of scale (from a start 3-5 px / 3-5 deg away)
    assert abs(est.du_px - du) < 0.3 and abs(est.dv_px - dv) < 0.3
    assert abs(est.rotation_deg - rot) < 0.3
    assert abs(np.exp(est.log_scale) - sc) < 0.01
    assert m.score > 0.98


def test_particle_filter_is_seeded_and_can_fix_the_scale(texture):
    cur = _moved(texture, 2.0, 1.0, 0.0, 1.0, (64.0, 64.0))
    a = register_template(texture, cur, (30, 30, 98, 98), seed=3, estimate_scale=False)
    b = register_template(texture, cur, (30, 30, 98, 98), seed=3, estimate_scale=False)
    assert np.array_equal(a.similarity.vector, b.similarity.vector)
    assert a.similarity.log_scale == 0.0
    assert abs(a.similarity.du_px - 2.0) < 0.3 and abs(a.similarity.dv_px - 1.0) < 0.3


def test_systematic_resampling_keeps_proportions():
    rng = np.random.default_rng(0)
    idx = systematic_resample(np.array([0.5, 0.25, 0.25, 0.0]), rng)
    assert np.bincount(idx, minlength=4).tolist() == [2, 1, 1, 0]


def test_similarity_fit_is_exact_on_similar_points():
    s = Similarity2D(1.5, -2.0, 7.0, 0.05, (10.0, 20.0))
    p = np.random.default_rng(1).random((6, 2)) * 50
    f = fit_similarity_2d(p, s.apply(p), (10.0, 20.0))
    assert np.allclose(f.vector, s.vector, atol=1e-9)


def test_two_views_increments_back_project_to_the_planted_3d_increment():
    cams = make_setup("interleaved", image_size_px=512).cameras
    centre_model = np.array([0.0, -40.0, 0.0])
    pts_model = np.array([[x, y, z] for x in (-25, 25) for y in (-90, 10) for z in (-35, 35)], float)
    pts_model = np.vstack([pts_model, centre_model])
    T_prev = tf.make_pose(np.eye(3), np.array([2.0, 5.0, -3.0]))
    c_w = tf.apply(T_prev, centre_model[None])[0]
    truth = np.array([1.2, -0.8, 0.9, 2.0, -1.5, 3.0])       # mm, deg about the bone's centre (world axes)
    T_true = tf.perturb_about(T_prev, truth, c_w)
    sims = []
    for cam in cams:                                       # each view's 2D increment: the similarity that
        src = cam.project(tf.apply(T_prev, pts_model))     # moves the projected points best
        dst = cam.project(tf.apply(T_true, pts_model))
        sims.append(fit_similarity_2d(src, dst, cam.project(c_w[None])[0]))
    # the prior (constant velocity) is 1 mm / 1 deg off in every component
    off = np.array([1.0, -1.0, 1.0, 1.0, -1.0, 1.0])
    T_prior = tf.perturb_about(T_prev, truth + off, c_w)
    T = pose_from_view_increments(T_prev, pts_model, centre_model, cams, sims, T_world_from_model_prior=T_prior)
    # similarities see in-plane rotation in each view but not the rotation about the axis normal to both
    # optical axes (here ~ the bone's long axis): that one follows the prior; everything else the views
    n = np.cross(cams[0].optical_axis_world, cams[1].optical_axis_world)
    n /= np.linalg.norm(n)
    rv_err_deg = np.degrees(Rotation.from_matrix(T[:3, :3] @ T_true[:3, :3].T).as_rotvec())
    along_n = float(rv_err_deg @ n)
    across_n = np.linalg.norm(rv_err_deg - along_n * n)
    prior_rv = off[3:] - float(off[3:] @ n) * n
    centre_err_mm = np.linalg.norm(tf.apply(T, centre_model[None])[0] - tf.apply(T_true, centre_model[None])[0])
    prior_centre_mm = np.linalg.norm(tf.apply(T_prior, centre_model[None])[0] - tf.apply(T_true, centre_model[None])[0])
    # stated tolerance: centre within 0.2 mm (the prior: 1.7 mm), rotation off the normal axis within 0.5 deg
    # and under 40 % of the prior's (1.4 deg; a 2D similarity is not exactly the perspective image of a
    # rigid motion); about the normal axis the estimate keeps the prior's offset (+/- 0.6 deg: the similarities' fit residuals pull on it a little)
    assert centre_err_mm < 0.2 < prior_centre_mm, centre_err_mm
    assert across_n < 0.5 and across_n < 0.4 * np.linalg.norm(prior_rv), rv_err_deg
    prior_err_deg = np.degrees(Rotation.from_matrix(T_prior[:3, :3] @ T_true[:3, :3].T).as_rotvec())
    assert abs(along_n - float(prior_err_deg @ n)) < 0.6
