"""Like-with-like accuracy report: the kinematics' tracking error is computed in one pair of
anatomical frames for estimate and truth; the difference between those frames and the truth's
own is reported apart (planted on the shipped real knee's meshes, no ../shared needed)."""
from __future__ import annotations

import shutil

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.cli import main
from core.analysis.evaluation import acs_difference, evaluate_output, format_evaluation
from core.geometry.camera import Camera
from core.geometry.transforms import make_pose
from core.io.calibration import write_mayacam2
from core.io.kinematics_csv import write_kinematics_csv
from core.io.radiographs import write_frames_png
from core.io.tra import write_tra
from core.io.trial import load_trial, write_trial_toml
from core.knee.anatomy import femur_acs, tibia_acs
from core.knee.kinematics import (
    JC_NAMES,
    JointCoordinates,
    grood_suntay,
    relative_pose_from_joint,
)
from resources import resource_path

N = 6
SIDE = "right"
#: The truth's own frames differ from the automatic ones by these (deg about y, mm).
TRUTH_TILT_DEG = {"femur": 2.5, "tibia": -3.0}
TRUTH_SHIFT_MM = {"femur": [1.0, 0.0, 0.5], "tibia": [0.0, -0.8, 1.0]}


def _rot_pose(axis: str, deg: float, t=(0.0, 0.0, 0.0)) -> np.ndarray:
    return make_pose(Rotation.from_euler(axis, deg, degrees=True).as_matrix(), t)


@pytest.fixture(scope="module")
def planted(tmp_path_factory):
    """A trial of the real knee's meshes, true poses built in the truth's own frames."""
    d = tmp_path_factory.mktemp("frames")
    root = d / "trial"
    cam = Camera(np.array([[1000.0, 0, 31.5], [0, 1000.0, 31.5], [0, 0, 1]]), np.eye(3),
                 np.array([0.0, 0.0, 1000.0]), 64, 64, "cam1")
    write_mayacam2(root / "calibration" / "cam1.txt", cam)
    write_frames_png(root / "radiographs" / "cam1", [np.full((64, 64), 100, np.uint8)] * N)
    (root / "models").mkdir(parents=True)
    (root / "volumes").mkdir()
    bones = []
    for b in ("femur", "tibia"):
        shutil.copyfile(resource_path("real_knee") / f"{b}.stl", root / "models" / f"{b}.stl")
        (root / "volumes" / f"{b}.nii.gz").write_bytes(b"")  # not read by evaluate
        bones.append({"name": b, "volume": f"volumes/{b}.nii.gz", "mesh": f"models/{b}.stl"})
    write_trial_toml(root, "frames", SIDE, [{"name": "cam1", "calibration": "calibration/cam1.txt",
                                            "frames": "radiographs/cam1", "frame_rate_hz": 30.0}], bones)
    trial = load_trial(root)
    auto = {"femur": femur_acs(trial.load_mesh("femur"), SIDE), "tibia": tibia_acs(trial.load_mesh("tibia"), SIDE)}
    own = {b: auto[b] @ _rot_pose("y", TRUTH_TILT_DEG[b], TRUTH_SHIFT_MM[b]) for b in auto}
    truth = d / "truth"
    truth.mkdir()
    rows = ["[anatomical_frames]"] + [f"{b} = [{', '.join(repr(float(x)) for x in own[b].reshape(-1))}]"
                                      for b in ("femur", "tibia")]
    (truth / "shape.toml").write_text("\n".join(rows) + "\n")
    flex = np.linspace(0.0, 60.0, N)
    jc = JointCoordinates(flex, 1.0 + 0.02 * flex, 0.15 * flex, 0.05 * flex, np.full(N, -27.0), np.full(N, 0.3))
    T_f_from_t = relative_pose_from_joint(jc, own["femur"], own["tibia"], SIDE)
    T_wf = np.array([_rot_pose("z", 10.0 + 0.3 * f, (5.0, -2.0, 3.0 + 0.1 * f)) for f in flex])
    poses = {"femur": T_wf, "tibia": T_wf @ T_f_from_t}
    for b, P in poses.items():
        write_tra(truth / f"{b}.tra", P)
    times = np.arange(N) / 30.0
    write_kinematics_csv(truth / "kinematics.csv", times, jc)
    return d, trial, auto, own, poses, jc


def _write_estimate(out, trial, auto, poses):
    """<bone>.tra and kinematics.csv in the automatic ACS, as ``kneetrack track`` writes them."""
    for b, P in poses.items():
        write_tra(out / f"{b}.tra", P, overwrite=True)
    jc = grood_suntay(poses["femur"], poses["tibia"], auto["femur"], auto["tibia"], SIDE)
    write_kinematics_csv(out / "kinematics.csv", np.arange(N) / 30.0, jc, overwrite=True)


def test_truth_as_estimate_gives_zero_kinematics_error_where_the_frames_differ(planted, tmp_path):
    d, trial, auto, own, poses, _jc = planted
    _write_estimate(tmp_path, trial, auto, poses)
    res = evaluate_output(tmp_path, d / "truth", trial, n_points=300)
    assert res["acs_source"] == "automatic"
    for k, m in res["kinematics_same_frames"].items():
        assert abs(m["MAD"]) < 1e-9 and abs(m["bias"]) < 1e-9, k
    # the frame difference is reported apart, as planted
    diff = res["acs_difference"]
    for b in ("femur", "tibia"):
        assert diff[b]["angle_deg"] == pytest.approx(abs(TRUTH_TILT_DEG[b]), abs=1e-6)
        assert diff[b]["y_axis_deg"] == pytest.approx(0.0, abs=1e-6)
        assert diff[b]["origin_mm"] == pytest.approx(np.linalg.norm(TRUTH_SHIFT_MM[b]), abs=1e-6)
    np.testing.assert_allclose(diff["femur"]["rotvec_ref_deg"],
                               acs_difference(auto["femur"], own["femur"])["rotvec_ref_deg"], atol=1e-9)
    np.testing.assert_allclose(diff["femur"]["rotvec_ref_deg"], [0.0, -TRUTH_TILT_DEG["femur"], 0.0], atol=1e-6)
    # ... and what it does to the kinematics of the true poses: the tilts about the long axes
    # turn up as internal rotation (automatic - own = 2.5 + 3 = 5.5 deg at extension, a little less
    # in flexion, where the femur's tilt no longer lies along the tibial axis), not as tracking error
    eff = res["kinematics_acs_effect"]
    assert eff["internal_rotation_deg"]["bias"] == pytest.approx(5.5, abs=0.8)
    # the kinematics.csv files as written mix the two: their error is that effect
    assert res["kinematics"]["internal_rotation_deg"]["bias"] == pytest.approx(
        eff["internal_rotation_deg"]["bias"], abs=1e-4)
    text = format_evaluation(res)
    assert "tracking error" in text and "not a tracking error" in text


def test_planted_internal_rotation_is_reported_exactly(planted, tmp_path, capsys):
    d, trial, auto, _own, poses, _jc = planted
    T_ta = auto["tibia"]
    # +2 deg about the tibial ACS long axis (through its origin): +2 deg internal rotation (right knee)
    est = {"femur": poses["femur"], "tibia": poses["tibia"] @ T_ta @ _rot_pose("y", 2.0) @ np.linalg.inv(T_ta)}
    _write_estimate(tmp_path, trial, auto, est)
    res = evaluate_output(tmp_path, d / "truth", trial, n_points=300)
    same = res["kinematics_same_frames"]
    assert same["internal_rotation_deg"]["bias"] == pytest.approx(2.0, abs=1e-9)
    assert same["internal_rotation_deg"]["MAD"] == pytest.approx(2.0, abs=1e-9)
    for k in JC_NAMES:
        if k != "internal_rotation_deg":
            assert abs(same[k]["MAD"]) < 1e-9, k
    # the CLI prints the same table
    rc = main(["evaluate", str(tmp_path), "--truth", str(d / "truth"), "--trial", str(trial.root),
               "--points", "300"])
    out = capsys.readouterr().out
    assert rc == 0
    line = next(ln for ln in out.splitlines() if ln.startswith("internal_rotation_deg"))
    assert line.split()[1:3] == ["2.00", "2.00"]
