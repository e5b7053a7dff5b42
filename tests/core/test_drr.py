"""DRR renderer: analytic line integrals, splat vs ray marching, sums, determinism, geometry."""
from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.geometry import transforms as tf
from core.geometry.camera import Camera
from core.render.drr import DrrBone, combined_bbox, projected_bbox, render_drr
from core.geometry.volume import MU_WATER_PER_MM, Volume

MU_BONE = 2.0 * MU_WATER_PER_MM          # HU = +1000
METHODS = ("raymarch", "splat")


def _partial_volume(inside_fn, n, spacing_mm, ss=4):
    """Fraction of each voxel inside a shape (ss^3 sub-samples), grid centred on 0."""
    c = (n - 1) / 2
    g = ((np.arange(n * ss) + 0.5) / ss - 0.5 - c) * spacing_mm
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    return inside_fn(X, Y, Z).reshape(n, ss, n, ss, n, ss).mean(axis=(1, 3, 5))


def _vol_from_fraction(frac, spacing_mm):
    n = frac.shape[0]
    hu = (-1000.0 + 2000.0 * frac).astype(np.float32)      # mu = MU_BONE * frac
    return Volume.from_spacing(hu, [spacing_mm] * 3, origin_mm=[-(n - 1) / 2 * spacing_mm] * 3)


@pytest.fixture(scope="module")
def ball():
    r_mm, sp = 10.0, 0.5
    frac = _partial_volume(lambda X, Y, Z: X ** 2 + Y ** 2 + Z ** 2 <= r_mm ** 2, 44, sp)
    return DrrBone.from_volume(_vol_from_fraction(frac, sp), threshold_hu=-999.9), r_mm


@pytest.fixture(scope="module")
def bone():
    """Small bone-like body: hollow shaft + ellipsoidal end, 1 mm voxels."""
    sp = 1.0
    n = np.array([50, 40, 90])
    ax = [(np.arange(k) - (k - 1) / 2) * sp for k in n]
    X, Y, Z = np.meshgrid(*ax, indexing="ij")
    hu = np.full(n, -100.0, np.float32)
    e = (X / 22) ** 2 + (Y / 17) ** 2 + ((Z + 25) / 15) ** 2
    hu[e <= 1] = 1200.0
    hu[(X / 19) ** 2 + (Y / 14) ** 2 + ((Z + 25) / 12) ** 2 <= 1] = 400.0
    r = np.hypot(X, Y)
    shaft = (Z > -25) & (Z < 42)
    hu[shaft & (r <= 9)] = 1300.0
    hu[shaft & (r <= 6) & (e > 1)] = 0.0
    vol = Volume.from_spacing(hu, [sp] * 3, origin_mm=[-(k - 1) / 2 * sp for k in n])
    return DrrBone.from_volume(vol)


def _camera(W=128, f_px=2000.0):
    K = np.array([[f_px, 0, (W - 1) / 2], [0, f_px, (W - 1) / 2], [0, 0, 1.0]])
    return Camera(K, np.eye(3), [0, 0, 0], W, W)


def _chord_ball(cam, uv, centre_cam_mm, r_mm):
    d = cam.pixel_rays_world(np.asarray(uv, float))
    p = np.asarray(centre_cam_mm, float)
    dist = np.linalg.norm(p[None] - (d @ p)[:, None] * d, axis=1)
    return 2.0 * np.sqrt(np.clip(r_mm ** 2 - dist ** 2, 0, None))


@pytest.mark.parametrize("method", METHODS)
def test_ball_equals_analytic_chord(ball, method):
    b, r = ball
    cam = _camera(128)
    c = np.array([3.0, -2.0, 1000.0])
    img = render_drr([b], [tf.translation_pose(c)], cam, method=method)
    cu, cv = cam.project(c[None])[0]
    uv = np.array([[cu, cv], [cu + 8, cv], [cu, cv - 12], [cu + 10, cv + 10], [cu - 15, cv + 3]])
    uv = np.round(uv)
    expect = MU_BONE * _chord_ball(cam, uv, c, r)
    got = img[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    np.testing.assert_allclose(got, expect, rtol=0.02)


@pytest.mark.parametrize("method", METHODS)
def test_box_equals_analytic_chord(method):
    sp, half_mm = 0.5, 8.0
    frac = _partial_volume(lambda X, Y, Z: (np.abs(X) <= half_mm) & (np.abs(Y) <= half_mm) & (np.abs(Z) <= half_mm),
                           40, sp)
    b = DrrBone.from_volume(_vol_from_fraction(frac, sp), threshold_hu=-999.9)
    cam = _camera(128)
    T = tf.perturb_about(tf.translation_pose([-2, 4, 1000.0]), [0, 0, 0, 20, -15, 30], [-2, 4, 1000.0])
    img = render_drr([b], [T], cam, method=method)
    c_uv = cam.project(T[:3, 3][None])[0]
    uv = np.round(c_uv + np.array([[0, 0], [4, 0], [0, -5], [-4, 3], [3, 4]]))
    rays = cam.pixel_rays_world(uv)
    # slab intersection of each ray with the box in the model frame
    Ti = tf.invert(T)
    s_m = tf.apply(Ti, cam.source_world_mm)
    d_m = tf.apply_vectors(Ti, rays)
    t0 = (-half_mm - s_m) / d_m
    t1 = (half_mm - s_m) / d_m
    chord = np.maximum(t0, t1).min(1) - np.minimum(t0, t1).max(1)      # mm, the ray's length inside the box
    assert np.all(chord > 10)
    got = img[uv[:, 1].astype(int), uv[:, 0].astype(int)]
    np.testing.assert_allclose(got, MU_BONE * chord, rtol=0.02)


@pytest.mark.parametrize("W,f_px", [(128, 853.0), (256, 1707.0)])
def test_splat_agrees_with_raymarch(bone, W, f_px):
    # bone ~60 % of the image height; 1 mm voxels project to 0.85 / 1.7 px (supersampled)
    cam = _camera(W, f_px)
    T = tf.perturb_about(tf.translation_pose([3, -4, 1000.0]), [0, 0, 0, 80, 10, 20], [3, -4, 1000.0])
    a = render_drr([bone], [T], cam, method="raymarch")
    s = render_drr([bone], [T], cam, method="splat")
    m = a > 0.1 * a.max()
    rel = np.mean(np.abs(s[m] - a[m]) / a[m])
    assert rel < 0.05, rel
    assert abs(s.sum() / a.sum() - 1) < 0.02


def test_coarse_splat_level_agrees_with_full_resolution(bone, monkeypatch):
    import core.render.drr as drr_mod
    cam = _camera(64, 300.0)                               # 1 mm voxels project to 0.3 px
    T = tf.perturb_about(tf.translation_pose([3, -4, 1000.0]), [0, 0, 0, 80, 10, 20], [3, -4, 1000.0])
    lev, _, _ = drr_mod._choose_splat(bone, drr_mod._T_cam_from_model(T, cam), cam, None)
    # 2x2x2 blocks, lengthened along the view axis (runs)
    assert len(lev.weight_mm2) <= len(bone.splat_levels[1].weight_mm2) < bone.n_voxels / 5
    coarse = render_drr([bone], [T], cam, method="splat")
    monkeypatch.setattr(drr_mod, "_SPLAT_MAX_BLOCK_PX", 0.01)
    fine = render_drr([bone], [T], cam, method="splat", supersample=1)
    ray = render_drr([bone], [T], cam, method="raymarch")
    m = ray > 0.1 * ray.max()
    assert np.mean(np.abs(coarse[m] - fine[m]) / fine[m]) < 0.03
    assert np.mean(np.abs(coarse[m] - ray[m]) / ray[m]) < 0.08     # 30-px bone: edge pixels dominate
    assert abs(coarse.sum() / ray.sum() - 1) < 0.02


@pytest.mark.parametrize("method", METHODS)
def test_two_bones_sum_and_determinism(bone, ball, method):
    cam = _camera(128, 1200.0)
    T1 = tf.perturb_about(tf.translation_pose([5, 0, 1000.0]), [0, 0, 0, 70, 0, 10], [5, 0, 1000.0])
    T2 = tf.translation_pose([-20, 15, 980.0])
    both = render_drr([bone, ball[0]], [T1, T2], cam, method=method)
    one = render_drr([bone], [T1], cam, method=method)
    two = render_drr([ball[0]], [T2], cam, method=method)
    np.testing.assert_allclose(both, one + two, rtol=1e-5, atol=1e-6)
    again = render_drr([bone, ball[0]], [T1, T2], cam, method=method)
    assert np.array_equal(both, again)
    out = np.full(cam.shape, 7.0, np.float32)
    res = render_drr([bone, ball[0]], [T1, T2], cam, method=method, out=out)
    assert res is out and np.array_equal(out, both)


@pytest.mark.parametrize("method", METHODS)
def test_pose_change_moves_projection_as_camera_predicts(ball, method):
    b, _ = ball
    cam = _camera(128, 1500.0)

    def centroid(img):
        v, u = np.mgrid[0:img.shape[0], 0:img.shape[1]]
        return np.array([(u * img).sum(), (v * img).sum()]) / img.sum()

    for c in ([0.0, 0.0, 1000.0], [12.0, -8.0, 950.0], [-15.0, 10.0, 1050.0]):
        T = tf.perturb_about(tf.translation_pose(c), [0, 0, 0, 30, 40, 0], c)
        img = render_drr([b], [T], cam, method=method)
        pred = cam.project(tf.apply(T, b.centre_model_mm)[None])[0]
        np.testing.assert_allclose(centroid(img), pred, atol=0.15)


@pytest.mark.parametrize("method", METHODS)
def test_bbox_and_roi_restriction(bone, method):
    cam = _camera(128, 1200.0)
    T = tf.perturb_about(tf.translation_pose([0, 0, 1000.0]), [0, 0, 0, 90, 0, 0], [0, 0, 1000.0])
    box = projected_bbox(bone, T, cam)
    u0, v0, u1, v1 = box
    assert 0 <= u0 < u1 <= 128 and 0 <= v0 < v1 <= 128
    full = render_drr([bone], [T], cam, method=method)
    outside = full.copy()
    outside[v0:v1, u0:u1] = 0
    assert not outside.any()
    # the bone's silhouette is inside the box, with some margin
    nz_v, nz_u = np.nonzero(full)
    assert nz_u.min() >= u0 and nz_u.max() < u1 and nz_v.min() >= v0 and nz_v.max() < v1
    roi = (u0 + 10, v0 + 15, u1 - 12, v1 - 20)
    part = render_drr([bone], [T], cam, method=method, roi=roi)
    assert not np.any(part[:roi[1]]) and not np.any(part[roi[3]:])
    assert not np.any(part[:, :roi[0]]) and not np.any(part[:, roi[2]:])
    inner = (slice(roi[1], roi[3]), slice(roi[0], roi[2]))
    np.testing.assert_allclose(part[inner], full[inner], rtol=1e-5, atol=1e-6)
    assert combined_bbox([bone, bone], [T, T], cam) == box


def test_projected_bbox_none_off_image_or_behind(bone):
    cam = _camera(128, 1200.0)
    assert projected_bbox(bone, tf.translation_pose([0, 0, -500.0]), cam) is None
    assert projected_bbox(bone, tf.translation_pose([900, 0, 1000.0]), cam) is None
    img = render_drr([bone], [tf.translation_pose([900, 0, 1000.0])], cam)
    assert not img.any()


def test_pyramid_level_matches_downsampled_full_resolution(bone):
    cam = _camera(256, 0.6 * 256 * 1000 / 90)
    T = tf.perturb_about(tf.translation_pose([0, 0, 1000.0]), [0, 0, 0, 90, 20, 0], [0, 0, 1000.0])
    full = render_drr([bone], [T], cam, method="raymarch")
    half = render_drr([bone], [T], cam.scaled(0.5), method="raymarch")
    down = cv2.resize(full, (128, 128), interpolation=cv2.INTER_AREA)
    m = down > 0.2 * down.max()
    assert np.mean(np.abs(half[m] - down[m]) / down[m]) < 0.05


def test_from_volume_threshold_mask_and_centre():
    sp = 1.0
    hu = np.full((30, 30, 30), 50.0, np.float32)         # soft tissue everywhere
    hu[5:15, 5:15, 5:15] = 1000.0                         # bone cube A
    hu[18:26, 18:26, 18:26] = 1000.0                      # bone cube B
    vol = Volume.from_spacing(hu, [sp] * 3)
    b = DrrBone.from_volume(vol)                          # default threshold drops the soft tissue
    assert b.n_voxels == 1000 + 512
    mask = np.zeros(hu.shape, bool)
    mask[:16, :16, :16] = True
    bm = DrrBone.from_volume(Volume.from_spacing(hu, [sp] * 3, mask=mask))
    assert bm.n_voxels == 1000
    np.testing.assert_allclose(bm.centre_model_mm, [9.5, 9.5, 9.5], atol=1e-6)
    assert bm.bbox_model_mm.shape == (8, 3)
    np.testing.assert_allclose(bm.bbox_model_mm.min(0), [4, 4, 4])
    np.testing.assert_allclose(bm.bbox_model_mm.max(0), [15, 15, 15])
    np.testing.assert_allclose(bm.mu_per_mm.max(), MU_BONE, rtol=1e-6)
    bs = DrrBone.from_volume(Volume.from_spacing(hu, [sp] * 3, mask=mask), subtract_hu=50.0)
    np.testing.assert_allclose(bs.mu_per_mm.max(), MU_BONE - 1.05 * MU_WATER_PER_MM, rtol=1e-5)
    with pytest.raises(ValueError):
        DrrBone.from_volume(Volume.from_spacing(np.zeros((4, 4, 4), np.float32), [1, 1, 1]))


@pytest.mark.parametrize("method", METHODS)
def test_same_output_with_any_thread_count(bone, method):
    import numba
    cam = _camera(128, 1200.0)
    T = tf.perturb_about(tf.translation_pose([0, 0, 1000.0]), [0, 0, 0, 60, 30, 0], [0, 0, 1000.0])
    n0 = numba.get_num_threads()
    try:
        ref = render_drr([bone], [T], cam, method=method)
        numba.set_num_threads(1)
        one = render_drr([bone], [T], cam, method=method)
    finally:
        numba.set_num_threads(n0)
    assert np.array_equal(ref, one)


@pytest.mark.parametrize("method", METHODS)
def test_oblique_anisotropic_affine_ball(method):
    """A flipped, rotated, anisotropic voxel grid renders the same physical ball."""
    r_mm = 8.0
    sp = np.array([0.45, 0.6, 0.5])
    Q = tf.pose_from_params([0, 0, 0, 20, -35, 50])[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    n = np.array([44, 34, 40])
    A = np.eye(4)
    A[:3, :3] = Q @ np.diag(sp)
    A[:3, 3] = -A[:3, :3] @ ((n - 1) / 2) + [1.0, -0.5, 2.0]          # ball centre at (1, -0.5, 2) model mm
    ss = 3
    g = [((np.arange(k * ss) + 0.5) / ss - 0.5) for k in n]
    I, J, K = np.meshgrid(*g, indexing="ij")
    P = np.stack([I, J, K], -1) @ A[:3, :3].T + A[:3, 3] - [1.0, -0.5, 2.0]
    frac = ((P ** 2).sum(-1) <= r_mm ** 2).reshape(n[0], ss, n[1], ss, n[2], ss).mean(axis=(1, 3, 5))
    vol = Volume((-1000.0 + 2000.0 * frac).astype(np.float32), A)
    b = DrrBone.from_volume(vol, threshold_hu=-999.9)
    np.testing.assert_allclose(b.centre_model_mm, [1.0, -0.5, 2.0], atol=0.02)
    cam = _camera(128, 2500.0)
    T = tf.translation_pose([0.0, 0.0, 1000.0])
    img = render_drr([b], [T], cam, method=method)
    c_cam = tf.apply(T, b.centre_model_mm)
    cu, cv = cam.project(c_cam[None])[0]
    uv = np.round(np.array([[cu, cv], [cu + 6, cv], [cu, cv - 9], [cu - 7, cv + 7]]))
    expect = MU_BONE * _chord_ball(cam, uv, c_cam, r_mm)
    np.testing.assert_allclose(img[uv[:, 1].astype(int), uv[:, 0].astype(int)], expect, rtol=0.02)


def test_empty_space_skipping_changes_nothing(bone):
    """Skipping jumps whole steps where no bone can be: same samples, same image."""
    cam = _camera(128, 853.0)
    T = tf.perturb_about(tf.translation_pose([3, -4, 1000.0]), [0, 0, 0, 80, 10, 20], [3, -4, 1000.0])
    lev = bone.ray_levels[0]
    assert (lev.skip > 0).mean() > 0.2          # the field does skip (hollow shaft, empty corners)
    with_skip = render_drr([bone], [T], cam, method="raymarch")
    saved = lev.skip.copy()
    try:
        lev.skip[:] = 0
        plain = render_drr([bone], [T], cam, method="raymarch")
    finally:
        lev.skip[:] = saved
    np.testing.assert_allclose(with_skip, plain, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("block_px,level", [(1.5, 1), (3.0, 2)])
def test_block_mean_ray_levels_agree_with_full_resolution(bone, block_px, level):
    import core.render.drr as drr_mod
    cam = _camera(64, 450.0)                               # 1 mm voxels project to 0.45 px
    T = tf.perturb_about(tf.translation_pose([3, -4, 1000.0]), [0, 0, 0, 80, 10, 20], [3, -4, 1000.0])
    lev = drr_mod._choose_ray_level(bone, drr_mod._T_cam_from_model(T, cam), cam, block_px)
    assert lev is bone.ray_levels[level]
    coarse = render_drr([bone], [T], cam, method="raymarch", max_block_px=block_px)
    full = render_drr([bone], [T], cam, method="raymarch")
    # the block means are a low-pass copy: same total attenuation, close inside the bone
    assert abs(coarse.sum() / full.sum() - 1) < 0.02
    m = full > 0.3 * full.max()
    tol = 0.05 if level == 1 else 0.12
    assert np.mean(np.abs(coarse[m] - full[m]) / full[m]) < tol


@pytest.mark.parametrize("W,f_px", [(128, 853.0), (256, 1707.0)])
def test_runs_along_the_rays_keep_the_image(bone, W, f_px, monkeypatch):
    # voxels merged along the grid axis nearest the rays: same line integrals within 1 %
    import core.render.drr as drr_mod
    cam = _camera(W, f_px)
    T = tf.perturb_about(tf.translation_pose([3, -4, 1000.0]), [0, 0, 0, 2, 3, 20], [3, -4, 1000.0])
    lev, _, _ = drr_mod._choose_splat(bone, drr_mod._T_cam_from_model(T, cam), cam, None)
    assert any(lev is v for v in bone.block_cache.values())        # a run list is used here
    runs = render_drr([bone], [T], cam, method="splat")
    monkeypatch.setattr(drr_mod, "_SPLAT_MAX_RUN", 1)
    lev1, _, _ = drr_mod._choose_splat(bone, drr_mod._T_cam_from_model(T, cam), cam, None)
    assert len(lev1.weight_mm2) > len(lev.weight_mm2)
    plain = render_drr([bone], [T], cam, method="splat")
    m = plain > 0.1 * plain.max()
    assert np.mean(np.abs(runs[m] - plain[m]) / plain[m]) < 0.01
    assert abs(runs.sum() / plain.sum() - 1) < 1e-3


@pytest.mark.parametrize("background_hu", [-1000.0, 40.0])
def test_auto_bone_model_counts_the_surface_by_its_bone_fraction(background_hu):
    """A partial-volume ball (r 10 mm, 0.5 mm voxels) in 40 HU soft tissue: 'auto' finds the
    background and renders the excess attenuation (sharpen 0), so the DRR's chords match the
    analytic ball (contrast mu(1000 HU) - mu(40 HU)) within 2 % and its integral within 1 %.
    In air (a masked volume) 'auto' is the threshold model (150 HU, mu itself, unsharpened)."""
    from core.render.drr import AUTO_SHARPEN, DEFAULT_THRESHOLD_HU, auto_bone_model, estimate_background_hu
    r_mm, sp, n = 10.0, 0.5, 44
    frac = _partial_volume(lambda X, Y, Z: X ** 2 + Y ** 2 + Z ** 2 <= r_mm ** 2, n, sp)
    hu = (background_hu + (1000.0 - background_hu) * frac).astype(np.float32)
    vol = Volume.from_spacing(hu, [sp] * 3, origin_mm=[-(n - 1) / 2 * sp] * 3)
    assert estimate_background_hu(vol) == pytest.approx(background_hu, abs=1e-3)
    if background_hu < -900:
        assert auto_bone_model(vol) == (DEFAULT_THRESHOLD_HU, None, 0.0)
        np.testing.assert_array_equal(DrrBone.from_volume(vol, threshold_hu="auto").mu_per_mm,
                                      DrrBone.from_volume(vol, threshold_hu=DEFAULT_THRESHOLD_HU).mu_per_mm)
        return
    assert auto_bone_model(vol) == (pytest.approx(background_hu + 50.0), pytest.approx(background_hu), AUTO_SHARPEN)
    auto = DrrBone.from_volume(vol, threshold_hu="auto", sharpen=0.0)
    cam = _camera()
    T = tf.make_pose(np.eye(3), [0.0, 0.0, 400.0])
    img = render_drr([auto], [T], cam, method="raymarch")
    contrast = MU_WATER_PER_MM * (1000.0 - background_hu) / 1000.0
    uv = np.array([[64, 64], [84, 64], [64, 30], [50, 80]])
    chord = _chord_ball(cam, uv, [0, 0, 400.0], r_mm) * contrast
    np.testing.assert_allclose(img[uv[:, 1], uv[:, 0]], chord, rtol=0.02)
    total = float(auto.mu_per_mm.sum() * sp ** 3)
    assert total == pytest.approx(contrast * 4 / 3 * np.pi * r_mm ** 3, rel=0.01)
    # the default sharpens first; the mask's undershoot just outside the surface falls below the
    # threshold, so the integral grows by a few % (measured 3.8 %)
    sharp = DrrBone.from_volume(vol, threshold_hu="auto")
    np.testing.assert_array_equal(sharp.mu_per_mm,
                                  DrrBone.from_volume(vol, threshold_hu="auto", sharpen=AUTO_SHARPEN).mu_per_mm)
    assert 1.0 < float(sharp.mu_per_mm.sum() * sp ** 3) / total < 1.06
    assert sharp.mu_per_mm.max() > auto.mu_per_mm.max()
    with pytest.raises(ValueError, match="auto"):
        DrrBone.from_volume(vol, threshold_hu="fancy")
