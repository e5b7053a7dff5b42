"""Ligaments: lengths on known poses, L2D plane, endpoint files, CPD, template transfer between phantom shapes."""
from __future__ import annotations

import csv
import functools

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

import core.phantom.shapes as phantom
from core.errors import InputError
from core.geometry.transforms import make_pose
from core.knee.anatomy import femur_acs, tibia_acs
from core.knee.kinematics import JointCoordinates, relative_pose_from_joint
from core.knee.ligaments import (
    cpd_deformable,
    lengths_3d_mm,
    load_ligament_endpoints,
    save_ligament_endpoints,
    transfer_endpoints,
)
from core.knee.model import (
    KneeModel,
    build_knee_model,
    ligament_lengths_2d_mm,
    ligament_lengths_mm,
    ligament_ratios,
    load_template,
)
from core.knee.template import KneeTemplate
from resources import resource_path
from core.phantom.motion import relative_pose
from tests.conftest import shared_data_dir

REAL_KNEE_DIR = resource_path("real_knee")

LIG = {"ACL": (np.array([-10.0, 2.0, 11.0]), np.array([8.0, 0.0, -2.0])),
       "PCL": (np.array([1.0, -3.0, -11.0]), np.array([-18.0, -11.0, 0.0])),
       "MCL": (np.array([2.0, 7.0, -38.0]), np.array([0.0, -10.0, -38.0]))}


def _model(T_ct=None):
    T_ct = make_pose(np.eye(3), [0, -24.0, 0]) if T_ct is None else T_ct
    return KneeModel("right", np.eye(4), np.eye(4), T_ct, LIG, {}, {})


def test_lengths_on_known_poses():
    m = _model()
    L = ligament_lengths_mm(m, m.T_femur_from_tibia_ct)
    # MCL: straight vertical, femur (2, 7, -38), tibia point at (0, -34, -38) in the femur
    assert L["MCL"] == pytest.approx(np.linalg.norm([2.0, 41.0, 0.0]))
    assert m.ref_lengths_mm["MCL"] == pytest.approx(L["MCL"])
    # ACL by hand
    assert L["ACL"] == pytest.approx(np.linalg.norm(np.array([8.0, -24.0, -2.0]) - [-10.0, 2.0, 11.0]))
    # L2D drops the femoral ML component (femoral ACS = model frame here)
    L2 = ligament_lengths_2d_mm(m, m.T_femur_from_tibia_ct)
    assert L2["ACL"] == pytest.approx(np.hypot(18.0, 26.0))
    assert m.phi_ct["ACL"] == pytest.approx(L["ACL"] / L2["ACL"])
    assert ligament_ratios(m, m.T_femur_from_tibia_ct)["PCL"] == pytest.approx(m.phi_ct["PCL"])


def test_lengths_vectorised_and_rigid_invariance():
    rng = np.random.default_rng(0)
    m = _model()
    arr = np.column_stack([rng.uniform(0, 100, 50), rng.uniform(-5, 5, 50), rng.uniform(-20, 20, 50),
                           rng.uniform(-5, 8, 50), rng.uniform(-30, -20, 50), rng.uniform(-3, 3, 50)])
    T = relative_pose_from_joint(JointCoordinates.from_array(arr), np.eye(4), np.eye(4), "right")
    L = ligament_lengths_mm(m, T)
    assert L["ACL"].shape == (50,)
    for i in (0, 17, 49):
        one = ligament_lengths_mm(m, T[i])
        for n in LIG:
            assert one[n] == pytest.approx(L[n][i])
            pf, pt = LIG[n]
            assert one[n] == pytest.approx(np.linalg.norm(T[i][:3, :3] @ pt + T[i][:3, 3] - pf))
    # L2D equals L3D when the ligament lies in the sagittal plane, and phi >= 1 always
    assert np.all(lengths_3d_mm(np.array([[0, 0, 5.0]]), np.array([[0, -30, 5.0]]), np.eye(4)) == 30.0)
    phi = ligament_ratios(m, T)
    assert all(np.all(v >= 1.0 - 1e-12) for v in phi.values())


def test_l2d_uses_femoral_acs_plane():
    # rotate the femoral ACS: the plane follows it
    R = Rotation.from_euler("y", 90, degrees=True).as_matrix()
    Tfa = make_pose(R, [0, 0, 0])
    m = KneeModel("right", Tfa, np.eye(4), np.eye(4), {"X": (np.zeros(3), np.array([3.0, 4.0, 12.0]))}, {}, {})
    # femoral ACS z = model -x after the rotation: the 2-D length drops the model-x component
    assert ligament_lengths_2d_mm(m, np.eye(4))["X"] == pytest.approx(np.hypot(4.0, 12.0))


def test_endpoint_files_round_trip(tmp_path):
    p = tmp_path / "subject" / "ligament_endpoints.csv"
    save_ligament_endpoints(p, LIG)
    back = load_ligament_endpoints(p)
    assert list(back) == list(LIG)
    for n in LIG:
        np.testing.assert_allclose(back[n][0], LIG[n][0], atol=1e-6)
        np.testing.assert_allclose(back[n][1], LIG[n][1], atol=1e-6)
    with pytest.raises(InputError, match="exists"):
        save_ligament_endpoints(p, LIG)
    save_ligament_endpoints(p, LIG, overwrite=True)
    bad = tmp_path / "bad.csv"
    bad.write_text("ligament,bone,x_mm,y_mm,z_mm\nACL,femur,1,2,3\n")
    with pytest.raises(InputError, match="tibia"):
        load_ligament_endpoints(bad)
    alias = tmp_path / "alias.csv"
    alias.write_text("ligament,bone,x_mm,y_mm,z_mm\nMCLd,femur,1,2,3\nMCLd,tibia,4,5,6\n")
    assert list(load_ligament_endpoints(alias)) == ["MCL"]


def test_cpd_recovers_smooth_deformation():
    rng = np.random.default_rng(3)
    Y = rng.normal(0, 15, (300, 3))
    X = Y * 1.05 + 0.5 * np.sin(Y / 20.0)           # 5 % scale + a smooth warp
    disp, TY = cpd_deformable(X, Y, beta_mm=20.0, lam=1.0, sigma2_mm2=10.0)
    assert np.sqrt(np.mean(np.sum((TY - X) ** 2, 1))) < 0.5
    q = Y[np.linalg.norm(Y, axis=1) < 20.0][:5] + 0.1   # inside the cloud (no extrapolation)
    assert np.linalg.norm(q + disp(q) - (q * 1.05 + 0.5 * np.sin(q / 20.0)), axis=1).max() < 1.0



@functools.lru_cache(maxsize=None)
def _knee(seed):
    return phantom.make_knee(phantom.KneeShape.random(seed), voxel_size_mm=1.5)


def _phantom_template(seed=None):
    """A knee template made of a procedural phantom knee (its endpoints are the analytic truth)."""
    knee = phantom.make_knee(phantom.KneeShape() if seed is None else phantom.KneeShape.random(seed),
                             voxel_size_mm=1.5)
    lig = {("MCL" if k == "MCLd" else k): v for k, v in knee.ligaments.items()}
    return KneeTemplate(knee.meshes["femur"], knee.meshes["tibia"], "right", lig,
                        femur_acs(knee.meshes["femur"], "right"), tibia_acs(knee.meshes["tibia"], "right"))


def test_template_transfer_to_another_phantom_shape():
    """Phantom template -> another phantom shape: within 3 mm of its own (analytic) endpoints."""
    tpl = _phantom_template()
    dst = _knee(2)
    T_femur_from_tibia_ct = relative_pose(0, 0, 0, 0, phantom.neutral_proximal_mm(dst.shape), 0)
    model = build_knee_model(dst.meshes["femur"], dst.meshes["tibia"], "right", T_femur_from_tibia_ct, template=tpl)
    for n, phantom_name in (("ACL", "ACL"), ("PCL", "PCL"), ("MCL", "MCLd")):
        for k, bone in ((0, "femur"), (1, "tibia")):
            assert np.linalg.norm(model.ligaments[n][k] - dst.ligaments[phantom_name][k]) < 3.0
            _, d, _ = trimesh.proximity.closest_point(dst.meshes[bone], model.ligaments[n][k][None])
            assert d[0] < 1e-6          # on the subject's surface
    # editing endpoints recomputes the reference lengths
    moved = dict(model.ligaments)
    moved["ACL"] = (moved["ACL"][0] + [0, 1.0, 0], moved["ACL"][1])
    m2 = model.with_ligaments(moved)
    assert m2.ref_lengths_mm["ACL"] != pytest.approx(model.ref_lengths_mm["ACL"])


def test_packaged_template_is_the_real_knee():
    """The packaged template is the shipped real knee (same bones, same endpoints), mirrored for a left knee."""
    tpl = load_template("right")
    assert set(tpl.ligaments) == {"ACL", "PCL", "MCL"}
    real_femur = trimesh.load(REAL_KNEE_DIR / "femur.stl")
    _, d, _ = trimesh.proximity.closest_point(real_femur, tpl.femur_mesh.vertices[::50])
    assert d.max() < 1e-3
    shipped = load_ligament_endpoints(REAL_KNEE_DIR / "ligament_endpoints.csv")
    for n in tpl.ligaments:
        np.testing.assert_allclose(tpl.ligaments[n][0], shipped[n][0], atol=1e-5)
        np.testing.assert_allclose(tpl.ligaments[n][1], shipped[n][1], atol=1e-5)
    left = load_template("left")
    assert left.ligaments["ACL"][0][2] == pytest.approx(-tpl.ligaments["ACL"][0][2])
    # real ligament geometry: femoral ACL lateral of the notch centre, PCL medial, MCL on the medial side
    z_lat = tpl.T_femur_from_facs[:3, 2]
    rel = {n: (p[0] - tpl.T_femur_from_facs[:3, 3]) @ z_lat for n, p in tpl.ligaments.items()}
    assert rel["ACL"] > 3.0 and rel["PCL"] < -3.0 and rel["MCL"] < -35.0


def test_real_template_transfer_to_a_scaled_real_knee():
    """Real template -> the same knee scaled 1.08 x 0.95 x 1.05: CPD finds the scaled endpoints within 3 mm (as between phantom shapes)."""
    tpl = load_template("right")
    S = np.array([1.08, 0.95, 1.05])
    f = tpl.femur_mesh.copy()
    f.apply_transform(np.diag([*S, 1.0]))
    t = tpl.tibia_mesh.copy()
    t.apply_transform(np.diag([*S, 1.0]))
    model = build_knee_model(f, t, "right", np.eye(4), template=tpl)
    for n, (pf, pt) in tpl.ligaments.items():
        assert np.linalg.norm(model.ligaments[n][0] - pf * S) < 3.0, n
        assert np.linalg.norm(model.ligaments[n][1] - pt * S) < 3.0, n


@pytest.mark.shared_data
def test_template_transfer_to_real_femur_dm_knee():
    """Phantom template -> the real DM femur: PCL and deep-MCL femoral attachments land
    within 8 mm of the OpenSim model's fibre-attachment centroids (ligaments.csv)."""
    d = shared_data_dir("dm_knee")
    f = trimesh.load(d / "femur.stl")
    f.apply_scale(1000.0)
    tpl = _phantom_template()
    names = ["PCL", "MCL"]
    out = transfer_endpoints(tpl.femur_mesh, np.array([tpl.ligaments[n][0] for n in names]),
                             tpl.T_femur_from_facs, f, femur_acs(f, "right"))
    rows = list(csv.DictReader(open(d / "ligaments.csv")))
    for k, prefix in enumerate(("PCL", "MCLd")):
        Q = np.array([[float(r[c]) * 1000.0 for c in ("x_m", "y_m", "z_m")] for r in rows
                      if r["ligament"].startswith(prefix) and "femur" in r["frame"]])
        assert np.linalg.norm(out[k] - Q.mean(0)) < 8.0
