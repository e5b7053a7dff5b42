"""The real knee shipped in resources/real_knee (the demo's knee): files, frame, pose, and a
small demo phantom of it tracked through ``kneetrack track`` (no ../shared needed)."""
from __future__ import annotations

import csv

import numpy as np
import pytest
import trimesh

from app.cli import main
from app.demo_data import REAL_KNEE_DIR, generate_demo
from core.analysis.evaluation import evaluate_output
from core.io.meshes import read_mesh
from core.io.trial import load_trial
from core.knee.anatomy import femur_acs, tibia_acs
from core.knee.kinematics import grood_suntay
from core.knee.ligaments import load_ligament_endpoints
from core.knee.model import knee_model_for_trial
from tests.conftest import write_offset_init

SIDE = "right"
#: Tracking tolerances of the small single-plane demo phantom (160 px, every instant a keyframe
#: 2 mm / 2 deg off). mTRE is dominated by the out-of-plane (depth) error of single-plane tracking
#: on real bones (2-3 mm here; issue 14 item 4), so it gets a loose bound and the in-plane
#: position, the rotations and the relative kinematics get tight ones.
MTRE_TOL_MM = 6.0
IN_PLANE_TOL_MM = 0.5
ROTATION_TOL_DEG = 1.5
FLEXION_TOL_DEG = 1.0


@pytest.fixture(scope="module")
def knee():
    m = {b: read_mesh(REAL_KNEE_DIR / f"{b}.stl") for b in ("femur", "tibia", "patella")}
    acs = {"femur": femur_acs(m["femur"], SIDE), "tibia": tibia_acs(m["tibia"], SIDE)}
    return m, acs


def test_files_shipped_with_licence_and_attribution():
    for name in ("femur.stl", "tibia.stl", "patella.stl", "ligament_endpoints.csv", "LICENSE", "README.md"):
        assert (REAL_KNEE_DIR / name).is_file(), name
    for b in ("femur", "tibia", "patella"):
        assert (REAL_KNEE_DIR / f"{b}.stl").stat().st_size <= 1_000_000, b
    assert "Apache License" in (REAL_KNEE_DIR / "LICENSE").read_text()
    readme = (REAL_KNEE_DIR / "README.md").read_text()
    assert "jam-resources" in readme and "Lenhart" in readme and "DM" in readme


def test_meshes_closed_in_mm_and_sized_as_a_knee(knee):
    m, _ = knee
    assert m["femur"].is_watertight and m["patella"].is_watertight
    parts = m["tibia"].split(only_watertight=False)
    assert len(parts) == 2 and all(p.is_watertight for p in parts)    # tibia and fibula
    ext = {b: np.asarray(m[b].extents) for b in m}
    assert 150.0 < ext["femur"][1] < 200.0                 # distal femur, cut ~165 mm above the joint
    assert 75.0 < ext["femur"][2] < 100.0                  # epicondylar width, mm
    assert 70.0 < ext["tibia"][2] < 100.0 and 80.0 < ext["tibia"][1] < 130.0


def test_one_plausible_frame_extended_with_a_cartilage_gap(knee):
    m, acs = knee
    jc = grood_suntay(np.eye(4), np.eye(4), acs["femur"], acs["tibia"], SIDE)
    assert abs(jc.flexion_deg) < 2.0
    assert abs(jc.adduction_deg) < 4.0 and abs(jc.internal_rotation_deg) < 3.0
    assert abs(jc.anterior_mm) < 2.0 and abs(jc.medial_mm) < 2.0
    assert -35.0 < jc.proximal_mm < -15.0
    # closest femur distance of each compartment's plateau (top 12 mm of the tibia, upward faces)
    tib = max(m["tibia"].split(only_watertight=False), key=lambda p: p.area)
    T = acs["tibia"]
    q = (np.asarray(tib.vertices) - T[:3, 3]) @ T[:3, :3]
    up = np.asarray(tib.vertex_normals) @ T[:3, 1]
    sel = (q[:, 1] > q[:, 1].max() - 12.0) & (up > 0.5)
    for comp, on_side in (("lateral", q[:, 2] > 0), ("medial", q[:, 2] < 0)):
        d = trimesh.proximity.closest_point(m["femur"], tib.vertices[sel & on_side])[1]
        assert 2.0 < d.min() < 6.0, comp
    # no interpenetration: no tibia vertex near the femur lies inside it
    d, _ = trimesh.proximity.closest_point(m["femur"], m["tibia"].vertices)[1], None
    near = d < 8.0
    assert d.min() > 2.0 and not np.any(m["femur"].contains(m["tibia"].vertices[near]))
    # the patella sits in front of the femur, not in it
    dp = trimesh.proximity.closest_point(m["femur"], m["patella"].vertices)[1]
    assert 2.0 < dp.min() < 8.0
    assert ((m["patella"].centroid - acs["femur"][:3, 3]) @ acs["femur"][:3, 0]) > 20.0


def test_shipped_ligament_endpoints_on_the_bones(knee):
    m, _ = knee
    lig = load_ligament_endpoints(REAL_KNEE_DIR / "ligament_endpoints.csv")
    assert set(lig) == {"ACL", "PCL", "MCL"}
    for name, (pf, pt) in lig.items():
        assert trimesh.proximity.closest_point(m["femur"], pf[None])[1][0] < 3.0, name
        assert trimesh.proximity.closest_point(m["tibia"], pt[None])[1][0] < 3.0, name


def test_cli_phantom_bones_builtin(tmp_path, capsys):
    d = tmp_path / "ph"
    assert main(["phantom", str(d), "--bones", "builtin", "--frames", "1", "--size", "64", "--voxel", "1.5",
                 "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "ligament endpoints" in out
    trial = load_trial(d / "trial")
    assert trial.side == "right" and (d / "trial" / "ligament_endpoints.csv").is_file()
    assert len(trial.load_mesh("femur").faces) == len(read_mesh(REAL_KNEE_DIR / "femur.stl").faces)


def _keyframe_init(ph, out_dir, offset_mm=2.0, offset_deg=2.0, seed=5):
    """Every instant a keyframe 2 mm / 2 deg off the truth (:func:`tests.conftest.write_offset_init`)."""
    write_offset_init(ph, out_dir, seed=seed, offset_mm=offset_mm, offset_deg=offset_deg)


@pytest.mark.slow
def test_small_demo_phantom_tracks_and_exports_ligaments(tmp_path):
    ph = tmp_path / "demo"
    res = generate_demo(ph, n_frames=4, image_size_px=160, voxel_size_mm=1.0)
    trial_dir = ph / "trial"
    assert (trial_dir / "ligament_endpoints.csv").is_file()
    assert (ph / "truth" / "patella.tra").is_file()       # the patella is rendered (a distractor)
    assert any("automatic ACS" in n for n in res.notes)
    init = tmp_path / "init"
    _keyframe_init(ph, init)
    out = tmp_path / "out"
    assert main(["track", str(trial_dir / "trial.toml"), "--init", str(init), "--out", str(out), "--quiet"]) == 0
    ev = evaluate_output(out, ph / "truth", trial_dir, n_points=500)
    for b in ("femur", "tibia"):
        r = ev["bones"][b]
        assert r["tre"]["n"] == 4 and r["tre"]["mmTRE"] < MTRE_TOL_MM, (b, r["tre"])
        assert r["dof"]["in_plane_mm"]["MAD"] < IN_PLANE_TOL_MM, (b, r["dof"]["in_plane_mm"])
        assert r["dof"]["rotation_deg"]["MAD"] < ROTATION_TOL_DEG, (b, r["dof"]["rotation_deg"])
    assert ev["kinematics_same_frames"]["flexion_deg"]["MAD"] < FLEXION_TOL_DEG
    # the truth's frames are the automatic ACS of the same meshes: the frames agree
    for b in ("femur", "tibia"):
        assert ev["acs_difference"][b]["angle_deg"] < 0.05 and ev["acs_difference"][b]["origin_mm"] < 0.05
    with open(out / "ligaments.csv", newline="") as fh:
        cols = next(csv.reader(fh))
    assert any(c.startswith("MCL") for c in cols) and any(c.startswith("ACL") for c in cols)
    # without the shipped endpoints the knee model transfers the template's to the real knee
    (trial_dir / "ligament_endpoints.csv").unlink()
    model = knee_model_for_trial(load_trial(trial_dir))
    shipped = load_ligament_endpoints(REAL_KNEE_DIR / "ligament_endpoints.csv")
    for name in ("ACL", "PCL", "MCL"):
        for k in (0, 1):
            np.testing.assert_allclose(model.ligaments[name][k], shipped[name][k], atol=1.0)
