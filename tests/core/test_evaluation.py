"""Evaluation metrics: planted pose offsets give known mTRE, per-DOF and agreement values."""
from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from app.cli import main
from core.analysis.evaluation import (
    aggregate_tables,
    agreement,
    agreement_table,
    compare_methods,
    evaluate_output,
    evaluate_poses,
    format_evaluation,
    format_table,
    mtre_mm,
    pose_errors_camera,
    summary_tre,
    surface_points_model_mm,
    wilcoxon_compare,
)
from core.geometry.camera import Camera
from core.geometry.transforms import make_pose, perturb_about, translation_pose
from core.io.calibration import write_mayacam2
from core.io.kinematics_csv import JC_COLUMNS
from core.io.meshes import write_mesh
from core.io.radiographs import write_frames_png
from core.io.tra import write_tra
from core.io.trial import write_trial_toml


def _camera() -> Camera:
    # Camera axes tilted w.r.t. world, source 1000 mm away.
    R = Rotation.from_euler("xyz", [20, -35, 50], degrees=True).as_matrix()
    K = np.array([[1200.0, 0, 3.5], [0, 1200.0, 2.5], [0, 0, 1]])
    return Camera(K, R, np.array([5.0, -3.0, 1000.0]), 8, 6, "cam1")


def _true_poses(n=5) -> np.ndarray:
    return np.array([make_pose(Rotation.from_rotvec([0.1 * i, 0.2, -0.05 * i]).as_matrix(), [10 * i, -5, 30])
                     for i in range(n)])


@pytest.fixture(scope="module")
def sphere():
    return trimesh.creation.icosphere(subdivisions=3, radius=20.0)


def test_surface_points_on_surface_and_seeded(sphere):
    p = surface_points_model_mm(sphere, 500, seed=1)
    assert p.shape == (500, 3)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), 20.0, atol=0.2)
    np.testing.assert_array_equal(p, surface_points_model_mm(sphere, 500, seed=1))
    v = surface_points_model_mm(np.arange(30.0).reshape(10, 3), 4, seed=0)
    assert v.shape == (4, 3)


def test_mtre_pure_translation_is_exact(sphere):
    pts = surface_points_model_mm(sphere, 1000)
    T_true = _true_poses()
    d_mm = 1.7
    shift = translation_pose(d_mm * np.array([2.0, -1.0, 2.0]) / 3.0)  # |t| = d
    T_est = np.array([shift @ T for T in T_true])
    np.testing.assert_allclose(mtre_mm(T_est, T_true, pts), d_mm, atol=1e-9)


def test_mtre_rotation_about_centroid_analytic(sphere):
    pts = surface_points_model_mm(sphere, 4000, seed=2)
    T_true = _true_poses(3)
    theta_deg, axis = 4.0, np.array([0.0, 0.6, 0.8])
    T_est = np.array([perturb_about(T, np.r_[0, 0, 0, theta_deg * axis], T[:3, 3]) for T in T_true])
    m = mtre_mm(T_est, T_true, pts)
    # exact for these points: each moves by 2 rho sin(theta/2), rho = distance to the
    # axis (world axis seen in the model frame: R_true.T @ axis)
    for k, T in enumerate(T_true):
        rho = np.linalg.norm(np.cross(pts, T[:3, :3].T @ axis), axis=1)
        assert m[k] == pytest.approx(np.mean(2 * rho * np.sin(np.deg2rad(theta_deg) / 2)), rel=1e-9)
    # and the sphere's analytic mean: 2 r sin(theta/2) * pi/4
    assert m[0] == pytest.approx(2 * 20.0 * np.sin(np.deg2rad(theta_deg) / 2) * np.pi / 4, rel=0.02)


def test_mtre_nan_and_summary(sphere):
    pts = surface_points_model_mm(sphere, 200)
    T_true = _true_poses(4)
    T_est = T_true.copy()
    T_est[0] = translation_pose([0.5, 0, 0]) @ T_true[0]
    T_est[1] = translation_pose([0, 2.0, 0]) @ T_true[1]
    T_est[2] = np.nan
    m = mtre_mm(T_est, T_true, pts)
    assert np.isnan(m[2]) and m[3] == pytest.approx(0.0, abs=1e-12)
    s = summary_tre(m)
    assert s["n"] == 3
    assert s["mmTRE"] == pytest.approx((0.5 + 2.0 + 0.0) / 3)
    assert s["peak"] == pytest.approx(2.0)
    assert s["success_rate"] == pytest.approx(2 / 3)


def test_camera_errors_out_of_plane_translation():
    cam = _camera()
    T_true = _true_poses()
    centre = np.array([1.0, 2.0, -3.0])
    T_est = np.array([translation_pose(3.0 * cam.optical_axis_world) @ T for T in T_true])
    e = pose_errors_camera(T_est, T_true, cam, centre)
    np.testing.assert_allclose(e["z_mm"], 3.0, atol=1e-9)
    for k in ("x_mm", "y_mm", "rx_deg", "ry_deg", "rz_deg", "in_plane_mm"):
        np.testing.assert_allclose(e[k], 0.0, atol=1e-9)


def test_camera_errors_rotation_about_centre_in_camera_axes():
    cam = _camera()
    T_true = _true_poses()
    centre = np.array([1.0, 2.0, -3.0])
    # 2 deg about camera y, 1 deg about camera z, about the bone centre
    T_est = np.array([perturb_about(T, [0, 0, 0, 0, 2.0, 1.0], T[:3, :3] @ centre + T[:3, 3], cam.R.T)
                      for T in T_true])
    e = pose_errors_camera(T_est, T_true, cam, centre)
    np.testing.assert_allclose(e["rx_deg"], 0.0, atol=1e-9)
    np.testing.assert_allclose(e["ry_deg"], 2.0, atol=1e-9)
    np.testing.assert_allclose(e["rz_deg"], 1.0, atol=1e-9)
    np.testing.assert_allclose(e["translation_mm"], 0.0, atol=1e-9)


def test_agreement_planted_bias_and_sd():
    rng = np.random.default_rng(0)
    ref = 40 * np.sin(np.linspace(0, 3, 4000))
    est = ref + 0.8 + rng.normal(0, 0.3, ref.shape)
    est[5] = np.nan
    a = agreement(est, ref)
    assert a["n"] == 3999
    assert a["bias"] == pytest.approx(0.8, abs=0.02)
    assert a["precision"] == pytest.approx(0.3, abs=0.02)
    assert a["MAD"] == pytest.approx(0.8, abs=0.03)
    assert 0.99 < a["R2"] <= 1.0
    same = agreement(ref, ref)
    assert same["R2"] == pytest.approx(1.0) and same["R2_identity"] == pytest.approx(1.0)
    assert same["MAD"] == 0 and same["bias"] == 0 and same["precision"] == 0
    # squared Pearson ignores bias; the identity-line R² does not
    shifted = agreement(ref + 30.0, ref)
    assert shifted["R2"] == pytest.approx(1.0) and shifted["R2_identity"] < 0


def test_tables_and_format():
    ref = {k: np.linspace(0, 10, 20) + i for i, k in enumerate(JC_COLUMNS)}
    est = {k: v + 0.5 for k, v in ref.items()}
    t = agreement_table(est, ref)
    assert list(t) == list(JC_COLUMNS)
    assert t["medial_mm"]["bias"] == pytest.approx(0.5)
    text = format_table(t, title="Table")
    assert "flexion_deg" in text and "R²" in text and "0.50" in text
    agg = aggregate_tables([t, t])
    assert agg["flexion_deg"]["bias"] == (pytest.approx(0.5), pytest.approx(0.0))
    assert "±" in format_table(agg)


def test_wilcoxon():
    rng = np.random.default_rng(1)
    a = rng.normal(2.0, 0.2, 12)
    b = a - 1.0 + rng.normal(0, 0.05, 12)
    r = wilcoxon_compare(a, b)
    assert r["n"] == 12 and r["p_value"] < 0.01
    assert wilcoxon_compare(a, a)["p_value"] == 1.0


def test_compare_methods_across_trials():
    rng = np.random.default_rng(2)
    ref = np.linspace(0, 50, 100)
    ta, tb = [], []
    for _ in range(10):  # method A noisier than B on every trial
        ta.append(agreement_table({"medial_mm": ref + rng.normal(0, 3.0, 100)}, {"medial_mm": ref}))
        tb.append(agreement_table({"medial_mm": ref + rng.normal(0, 1.0, 100)}, {"medial_mm": ref}))
    r = compare_methods(ta, tb, "precision")["medial_mm"]
    assert r["mean_a"] > r["mean_b"] and r["p_value"] < 0.01 and r["n"] == 10


def test_evaluate_poses_combines(sphere):
    T_true = _true_poses()
    T_est = np.array([translation_pose(2.0 * _camera().optical_axis_world) @ T for T in T_true])
    r = evaluate_poses({"femur": T_est}, {"femur": T_true}, {"femur": sphere}, _camera(), n_points=300)
    assert r["femur"]["tre"]["mmTRE"] == pytest.approx(2.0)
    assert r["femur"]["dof"]["z_mm"]["bias"] == pytest.approx(2.0)
    assert r["femur"]["dof"]["x_mm"]["MAD"] == pytest.approx(0.0, abs=1e-9)


# --- CLI on a tiny trial ------------------------------------------------------------

def _write_kin(path, n, offset=0.0):
    cols = ["index", "time_s", *JC_COLUMNS]
    rows = [",".join(cols)]
    for i in range(n):
        vals = [i, i / 30.0] + [10.0 * i + j + offset for j in range(6)]
        rows.append(",".join(str(v) for v in vals))
    path.write_text("\n".join(rows) + "\n")


@pytest.fixture()
def tiny(tmp_path):
    n = 5
    root = tmp_path / "trial"
    cam = _camera()
    write_mayacam2(root / "calibration" / "cam1.txt", cam)
    write_frames_png(root / "radiographs" / "cam1", [np.full((6, 8), 100, np.uint8)] * n)
    bones = []
    for b, r in (("femur", 20.0), ("tibia", 15.0)):
        write_mesh(root / "models" / f"{b}.stl", trimesh.creation.icosphere(2, radius=r))
        (root / "volumes").mkdir(exist_ok=True)
        (root / "volumes" / f"{b}.nii.gz").write_bytes(b"")  # not read by evaluate
        bones.append({"name": b, "volume": f"volumes/{b}.nii.gz", "mesh": f"models/{b}.stl"})
    write_trial_toml(root, "tiny", "right",
                               [{"name": "cam1", "calibration": "calibration/cam1.txt",
                                 "frames": "radiographs/cam1", "frame_rate_hz": 30.0}], bones)
    truth, out = tmp_path / "truth", tmp_path / "out"
    T_true = _true_poses(n)
    write_tra(truth / "femur.tra", T_true)
    write_tra(truth / "tibia.tra", T_true)
    T_f = np.array([translation_pose([1.0, 0, 0]) @ T for T in T_true])
    T_t = np.array([translation_pose(3.0 * cam.optical_axis_world) @ T for T in T_true])
    T_t[4] = np.nan
    write_tra(out / "femur.tra", T_f)
    write_tra(out / "tibia.tra", T_t)
    _write_kin(truth / "kinematics.csv", n)
    _write_kin(out / "kinematics.csv", n, offset=0.25)
    return root, truth, out


def test_evaluate_output_and_cli(tiny, capsys, tmp_path):
    root, truth, out = tiny
    res = evaluate_output(out, truth, root / "trial.toml", n_points=500)
    assert res["camera"] == "cam1" and res["n_instants"] == 5
    assert res["bones"]["femur"]["tre"]["mmTRE"] == pytest.approx(1.0)
    tib = res["bones"]["tibia"]
    assert tib["tre"]["mmTRE"] == pytest.approx(3.0) and tib["tre"]["success_rate"] == 0.0
    assert tib["tre"]["n"] == 4 and tib["tre"]["n_missing"] == 1
    assert tib["dof"]["z_mm"]["bias"] == pytest.approx(3.0)
    assert tib["dof"]["x_mm"]["MAD"] == pytest.approx(0.0, abs=1e-9)
    assert res["kinematics"]["medial_mm"]["bias"] == pytest.approx(0.25)
    assert res["kinematics"]["flexion_deg"]["R2"] == pytest.approx(1.0)
    assert "mmTRE" in format_evaluation(res)

    js = tmp_path / "eval.json"
    rc = main(["evaluate", str(out), "--truth", str(truth), "--trial", str(root), "--json", str(js)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err
    assert "femur" in captured.out and "medial_mm" in captured.out
    data = json.loads(js.read_text())
    assert data["bones"]["femur"]["tre"]["mmTRE"] == pytest.approx(1.0)


def test_cli_mismatched_lengths(tiny, capsys):
    root, truth, out = tiny
    write_tra(out / "femur.tra", _true_poses(4), overwrite=True)
    rc = main(["evaluate", str(out), "--truth", str(truth), "--trial", str(root)])
    err = capsys.readouterr().err
    assert rc == 2 and "femur.tra" in err and len(err.strip().splitlines()) == 1


def test_cli_missing_folder(tiny, capsys):
    root, truth, _ = tiny
    rc = main(["evaluate", str(root / "nope"), "--truth", str(truth), "--trial", str(root)])
    assert rc == 2 and "not found" in capsys.readouterr().err
