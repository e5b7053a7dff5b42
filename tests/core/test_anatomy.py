"""Anatomical frames: phantom (frames known), real meshes (dm_knee, STAPLE), landmark files."""
from __future__ import annotations

import functools

import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import connected_components
from scipy.spatial.transform import Rotation

import core.phantom.shapes as phantom
from core.errors import InputError
from core.geometry.transforms import invert, make_pose
from core.knee.anatomy import (
    _component_labels,
    femur_acs,
    fit_cylinder,
    frames_from_landmarks,
    load_landmark_frames,
    tibia_acs,
)
from tests.conftest import shared_data_dir


@functools.lru_cache(maxsize=None)
def _knee(seed: int):
    return phantom.make_knee(phantom.KneeShape.random(seed), voxel_size_mm=1.5)


def _meshes(seed: int, side: str):
    """The phantom's right bones, or their mirror image in z (a left knee)."""
    knee = _knee(seed)
    out = {}
    for b in ("femur", "tibia"):
        m = knee.meshes[b].copy()
        if side == "left":
            m.apply_transform(np.diag([1.0, 1.0, -1.0, 1.0]))   # trimesh re-orients the faces
        out[b] = m
    return out


def _angle_deg(u, v):
    return float(np.degrees(np.arccos(np.clip(np.dot(u, v) / np.linalg.norm(u) / np.linalg.norm(v), -1, 1))))


@pytest.mark.parametrize("side", ["right", "left"])
def test_phantom_frames_known(side):
    meshes = _meshes(1, side)
    # the phantom's bones are built in their ACS: truth = identity; move them to a random
    # model frame to check that nothing depends on the mesh's own axes
    T = make_pose(Rotation.from_euler("xyz", [30, -50, 110], degrees=True).as_matrix(), [40, -300, 12])
    f = meshes["femur"].apply_transform(T)
    t = meshes["tibia"].apply_transform(T)
    Tf = invert(T) @ femur_acs(f, side)
    Tt = invert(T) @ tibia_acs(t, side)
    for k in range(3):
        assert _angle_deg(Tf[:3, k], np.eye(3)[k]) < 2.0
    assert np.linalg.norm(Tf[:3, 3]) < 2.0
    assert _angle_deg(Tt[:3, 1], [0, 1, 0]) < 1.0          # tibial long axis
    assert _angle_deg(Tt[:3, 0], [1, 0, 0]) < 5.0          # plateau-based AP axis
    assert np.linalg.norm(Tt[:3, 3]) < 3.0
    # reproducible
    np.testing.assert_allclose(femur_acs(f, side), femur_acs(f, side))


def test_cylinder_fit_planted():
    rng = np.random.default_rng(0)
    axis = np.array([0.2, 0.1, 1.0]) / np.linalg.norm([0.2, 0.1, 1.0])
    p = np.array([3.0, -2.0, 5.0])
    u = np.cross(axis, [1, 0, 0]); u /= np.linalg.norm(u)
    v = np.cross(axis, u)
    th = rng.uniform(np.pi, 1.6 * np.pi, 800)                     # a partial arc only
    h = rng.uniform(-20, 20, 800)
    pts = p + 21.0 * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * v) + h[:, None] * axis
    pts += rng.normal(0, 0.1, pts.shape)
    p_fit, a_fit, r_fit, rms = fit_cylinder(pts, axis + [0.05, -0.05, 0], p + 2 * u, 15.0)
    assert _angle_deg(a_fit, axis) < 0.5
    assert r_fit == pytest.approx(21.0, abs=0.2)
    d = p_fit - p
    assert np.linalg.norm(d - (d @ axis) * axis) < 0.2
    assert rms < 0.2


@pytest.mark.shared_data
def test_dm_knee_opensim_frames():
    d = shared_data_dir("dm_knee")
    f = trimesh.load(d / "femur.stl")
    t = trimesh.load(d / "tibia.stl")
    f.apply_scale(1000.0)
    t.apply_scale(1000.0)   # metres -> mm; frames femur_r / tibia_r (x ant, y sup, z right)
    Tf = femur_acs(f, "right")
    for k in range(3):
        assert _angle_deg(Tf[:3, k], np.eye(3)[k]) < 6.0
    # knee joint centre of the OpenSim model: (-6.33, -426.67, -1.34) mm in femur_r
    assert np.linalg.norm(Tf[:3, 3] - [-6.33, -426.67, -1.34]) < 15.0
    # resected tibia (no plateau): the end detection needs the hint; compare the long axis
    Tt = tibia_acs(t, "right", proximal_hint=[0, 1, 0])
    assert _angle_deg(Tt[:3, 1], [0, 1, 0]) < 5.0


@pytest.mark.shared_data
def test_staple_knees_femur_and_tibia_agree():
    d = shared_data_dir("staple_knees")
    for name, side in (("TLEM2_CT", "l"), ("MC22", "r")):
        f = trimesh.load(d / f"{name}_femur_{side}.stl")
        t = trimesh.load(d / f"{name}_tibia_{side}.stl")
        sd = "right" if side == "r" else "left"
        Tf, Tt = femur_acs(f, sd), tibia_acs(t, sd)
        # the pair is in its natural near-extended pose in the scanner frame:
        # long axes within 10 deg, tibial origin below the femoral one
        assert _angle_deg(Tf[:3, 1], Tt[:3, 1]) < 10.0
        assert _angle_deg(Tf[:3, 2], Tt[:3, 2]) < 15.0
        rel = invert(Tf) @ Tt
        assert -40.0 < rel[1, 3] < -10.0


def test_landmark_frames_toml_and_csv(tmp_path):
    lm_f = {"medial_condyle": [0, 0, -20], "lateral_condyle": [0, 0, 20], "proximal": [5, 300, 0]}
    lm_t = {"medial_plateau": [0, -30, -20], "lateral_plateau": [0, -30, 20], "distal": [0, -400, 0]}
    p = tmp_path / "lm.toml"
    p.write_text('side = "right"\n[femur]\n' + "".join(f"{k} = {v}\n" for k, v in lm_f.items())
                 + "[tibia]\n" + "".join(f"{k} = {v}\n" for k, v in lm_t.items()))
    fr = load_landmark_frames(p)
    assert np.allclose(fr["femur"][:3, 2], [0, 0, 1])
    assert np.allclose(fr["femur"][:3, 3], 0)
    assert _angle_deg(fr["femur"][:3, 1], [5, 300, 0]) < 1e-6
    assert np.allclose(fr["tibia"][:3, :3], np.eye(3)) and np.allclose(fr["tibia"][:3, 3], [0, -30, 0])
    # left knee: z still points right, i.e. from lateral to medial
    fl = frames_from_landmarks("femur", {"medial_condyle": [0, 0, 20], "lateral_condyle": [0, 0, -20],
                                         "proximal": [0, 300, 0]}, "left")
    assert np.allclose(fl[:3, :3], np.eye(3))
    c = tmp_path / "lm.csv"
    c.write_text("bone,landmark,x_mm,y_mm,z_mm\n" + "".join(
        f"femur,{k},{v[0]},{v[1]},{v[2]}\n" for k, v in lm_f.items()))
    assert np.allclose(load_landmark_frames(c, side="right")["femur"], fr["femur"])
    bad = tmp_path / "bad.csv"
    bad.write_text("bone,landmark,x_mm,y_mm,z_mm\nfemur,proximal,1,2,3\n")
    with pytest.raises(InputError, match="missing"):
        load_landmark_frames(bad, side="right")


def test_component_labels_match_scipy():
    # union-find components of a random edge list equal scipy's connected components
    rng = np.random.default_rng(3)
    n = 400
    pairs = rng.integers(0, n, size=(300, 2))
    lab = _component_labels(n, pairs)
    k, ref = connected_components(sp.coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)),
                                  directed=False)
    assert len(np.unique(lab)) == k
    # same partition: a bijection between the two labelings
    assert len(set(zip(lab.tolist(), ref.tolist()))) == k
