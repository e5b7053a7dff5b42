"""Contact geometry: planted torus and tube, contact spheres, S and S_V on known poses, phantom model."""
from __future__ import annotations

import functools

import numpy as np
import pytest

import core.phantom.shapes as phantom
from core.geometry.transforms import make_pose
from core.knee.contact import (
    Torus,
    Tube,
    contact_sphere_centres,
    fit_torus,
    fit_tube,
    torus_distance_mm,
    tube_offsets,
)
from core.knee.kinematics import JointCoordinates, relative_pose_from_joint
from core.knee.model import build_knee_model, contact_shifts
from core.phantom.motion import relative_pose


def _torus_patch(c, a, R, r, rng, n=1500, noise=0.05):
    """Points on the outer-lower part of a torus (like a posterior condyle)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    u = np.cross(a, [1.0, 0, 0]) if abs(a[0]) < 0.9 else np.cross(a, [0, 1.0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(a, u)
    th = rng.uniform(np.pi, 1.7 * np.pi, n)          # around the axis
    ph = rng.uniform(-1.0, 1.0, n)                   # around the tube, outer side
    radial = np.cos(th)[:, None] * u + np.sin(th)[:, None] * v
    p = c + (R + r * np.cos(ph))[:, None] * radial + (r * np.sin(ph))[:, None] * a
    return p + rng.normal(0, noise, p.shape)


def test_fit_torus_planted():
    rng = np.random.default_rng(0)
    c = np.array([1.0, -2.0, -21.0])
    a = np.array([0.05, 0.02, 1.0]); a /= np.linalg.norm(a)
    P = _torus_patch(c, a, 9.0, 12.0, rng)
    t = fit_torus(P, axis0=[0, 0, 1], centre0=[0, 0, -18])
    assert np.degrees(np.arccos(abs(t.axis @ a))) < 1.0
    assert t.major_radius_mm == pytest.approx(9.0, abs=0.3)
    assert t.minor_radius_mm == pytest.approx(12.0, abs=0.3)
    assert np.linalg.norm(t.centre_mm - c) < 0.4
    assert np.sqrt(np.mean(torus_distance_mm(t, P) ** 2)) < 0.1


def test_fit_tube_planted():
    rng = np.random.default_rng(1)
    axis = np.array([1.0, 0.05, 0.1]); axis /= np.linalg.norm(axis)
    p = np.array([0.0, 30.0, -20.0])
    u = np.cross(axis, [0, 0, 1.0]); u /= np.linalg.norm(u)
    th = rng.uniform(-0.6, 0.6, 1000) + np.pi / 2 * np.sign(-(np.cross(axis, u) @ [0, 1, 0]) or 1)
    # a trough: the lower part of a horizontal cylinder of radius 32
    down = np.array([0, -1.0, 0]) - (np.array([0, -1.0, 0]) @ axis) * axis
    down /= np.linalg.norm(down)
    side = np.cross(axis, down)
    ang = rng.uniform(-0.6, 0.6, 1000)
    h = rng.uniform(-15, 15, 1000)
    P = p + 32.0 * (np.cos(ang)[:, None] * down + np.sin(ang)[:, None] * side) + h[:, None] * axis
    P += rng.normal(0, 0.05, P.shape)
    tube = fit_tube(P, axis0=[1, 0, 0], point0=p + [0, 5, 0], radius0=25.0)
    assert np.degrees(np.arccos(abs(tube.axis @ axis))) < 1.0
    assert tube.radius_mm == pytest.approx(32.0, abs=0.5)
    d = tube.point_mm - p
    assert np.linalg.norm(d - (d @ axis) * axis) < 0.5
    assert th.shape == (1000,)


def test_contact_sphere_and_shifts_known_pose():
    # torus about the femoral z axis; tibia below it; tibial up = +y
    tor = Torus(np.array([0.0, 0.0, -20.0]), np.array([0.0, 0.0, 1.0]), 10.0, 12.0)
    up = np.array([0.0, 1.0, 0.0])
    T_femur_from_tibia_ct = make_pose(np.eye(3), [0.0, -30.0, 0.0])   # tibia 30 mm below the femur
    c_f = contact_sphere_centres(tor, T_femur_from_tibia_ct, up)
    assert c_f == pytest.approx([0.0, -10.0, -20.0])  # lowest core-circle point
    c_t = c_f - T_femur_from_tibia_ct[:3, 3]
    tube = Tube(c_t, np.array([1.0, 0, 0]), 30.0)
    S, SV = tube_offsets(tube, c_t, up)
    assert S == pytest.approx(0.0) and SV == pytest.approx(0.0)
    # at 90 deg flexion the tibial axis points anteriorly in the femur: contact on the posterior condyle
    jc = JointCoordinates(90.0, 0, 0, 0, -30.0, 0)
    T90 = relative_pose_from_joint(jc, np.eye(4), np.eye(4), "right")
    c90 = contact_sphere_centres(tor, T90, up)
    assert c90 == pytest.approx([-10.0, 0.0, -20.0], abs=1e-9)
    # move the tibia 2 mm proximally (compression) and 1.5 mm to the right (+z): the sphere
    # centre ends 2 mm below the tube axis (S_V = -2), S = sqrt(2^2 + 1.5^2)
    T_shift = make_pose(np.eye(3), [0.0, -28.0, 1.5])
    c_t2 = contact_sphere_centres(tor, T_shift, up) - T_shift[:3, 3]
    S2, SV2 = tube_offsets(tube, c_t2, up)
    assert SV2 == pytest.approx(-2.0) and S2 == pytest.approx(np.hypot(2.0, 1.5))
    # vectorised
    Ts = np.stack([T_femur_from_tibia_ct, T_shift, T90])
    S3, SV3 = tube_offsets(tube, contact_sphere_centres(tor, Ts, up) - Ts[:, :3, 3] @ np.eye(3), up)
    assert S3.shape == (3,)



@functools.lru_cache(maxsize=None)
def _model():
    shape = phantom.KneeShape()
    knee = phantom.make_knee(shape, voxel_size_mm=1.5)
    T_femur_from_tibia_ct = relative_pose(0, 0, 0, 0, phantom.neutral_proximal_mm(shape), 0)
    tpl_lig = {("MCL" if k == "MCLd" else k): v for k, v in knee.ligaments.items()}
    return knee, build_knee_model(knee.meshes["femur"], knee.meshes["tibia"], "right", T_femur_from_tibia_ct,
                                  ligaments=tpl_lig), T_femur_from_tibia_ct


def test_phantom_model_contact():
    knee, model, T_femur_from_tibia_ct = _model()
    g = knee.geometry
    for comp in ("medial", "lateral"):
        tor = model.tori[comp]
        # the phantom's condyle: sagittal circle of known radius about the z axis at z = -/+ sep/2
        assert np.degrees(np.arccos(abs(tor.axis[2]))) < 2.0
        assert np.linalg.norm(tor.centre_mm - g[f"{comp}_condyle_centre_mm"]) < 1.0
        assert tor.major_radius_mm + tor.minor_radius_mm == pytest.approx(g[f"{comp}_condyle_radius_mm"], abs=1.0)
    sh = contact_shifts(model, T_femur_from_tibia_ct)
    for comp in ("medial", "lateral"):
        assert sh[comp][0] == pytest.approx(0.0, abs=1e-9) and sh[comp][1] == pytest.approx(0.0, abs=1e-9)
    # a 2 mm distraction (tibia 2 mm distal along its axis): the spheres sit 2 mm
    # proximal to the tube axes, S_V = +2 in both compartments
    T_femur_from_tibia_distracted = T_femur_from_tibia_ct @ make_pose(np.eye(3), [0, -2.0, 0])
    sh = contact_shifts(model, T_femur_from_tibia_distracted)
    for comp in ("medial", "lateral"):
        assert sh[comp][1] == pytest.approx(2.0, abs=0.05)
        assert sh[comp][0] == pytest.approx(2.0, abs=0.1)


def test_left_knee_compartments_mirror():
    """A left knee (mirror image in z): the medial condyle is at +z, S = 0 at the CT pose."""
    knee, model_r, _ = _model()
    M = np.diag([1.0, 1.0, -1.0, 1.0])
    f, t = knee.meshes["femur"].copy(), knee.meshes["tibia"].copy()
    f.apply_transform(M)
    t.apply_transform(M)
    T_femur_from_tibia_ct = relative_pose(0, 0, 0, 0, phantom.neutral_proximal_mm(knee.shape), 0, side="left")
    lig = {n: (pf * [1, 1, -1], pt * [1, 1, -1]) for n, (pf, pt) in model_r.ligaments.items()}
    model_l = build_knee_model(f, t, "left", T_femur_from_tibia_ct, ligaments=lig)
    assert model_l.tori["medial"].centre_mm[2] > 15 and model_l.tori["lateral"].centre_mm[2] < -15
    for comp in ("medial", "lateral"):
        assert model_l.tori[comp].centre_mm[2] == pytest.approx(-model_r.tori[comp].centre_mm[2], abs=0.5)
        assert contact_shifts(model_l, T_femur_from_tibia_ct)[comp][0] == pytest.approx(0.0, abs=1e-9)
    for n in model_r.names:
        assert model_l.ref_lengths_mm[n] == pytest.approx(model_r.ref_lengths_mm[n], abs=0.5)
