"""Exports: kinematics.csv round trip with NaN, ligaments.csv strains, OpenSim .mot, trial export + CLI."""
from __future__ import annotations

import shutil

import numpy as np
import pytest

from app.cli import main
from core.errors import InputError, OutputExistsError
from core.io.kinematics_csv import (
    JC_COLUMNS,
    KINEMATICS_COLUMNS,
    read_kinematics_csv,
    write_kinematics_csv,
    write_ligaments_csv,
    write_mot,
)
from core.io.tra import read_tra
from core.io.trial import load_trial
from core.knee.export import export_kinematics_for_trial
from core.knee.kinematics import JC_NAMES, JointCoordinates
from core.knee.ligaments import load_ligament_endpoints
from core.knee.model import knee_model_for_trial
from core.phantom import writer


def _jc(n=5):
    a = np.column_stack([np.linspace(0, 60, n), np.linspace(0, 2, n), np.linspace(0, 10, n),
                         np.linspace(0, 3, n), np.full(n, -24.0), np.linspace(-1, 1, n)])
    a[2] = np.nan
    return JointCoordinates.from_array(a)


def test_kinematics_csv_round_trip(tmp_path):
    p = tmp_path / "kinematics.csv"
    t = np.arange(5) / 30.0
    jc = _jc()
    write_kinematics_csv(p, t, jc)
    head = p.read_text().splitlines()[0].split(",")
    assert tuple(head) == KINEMATICS_COLUMNS
    assert p.read_text().splitlines()[3].endswith(",,,,,")     # NaN row -> empty fields
    kin = read_kinematics_csv(p)
    np.testing.assert_array_equal(kin.index, np.arange(5))
    np.testing.assert_allclose(kin.times_s, t, atol=1e-6)
    np.testing.assert_allclose(kin.values, jc.as_array(), atol=1e-6)
    np.testing.assert_array_equal(kin.as_dict()["flexion_deg"], kin.values[:, 0])
    with pytest.raises(OutputExistsError):
        write_kinematics_csv(p, t, jc)
    write_kinematics_csv(p, t, jc, overwrite=True)
    (tmp_path / "bad.csv").write_text("index,time_s,flexion_deg\n0,0,1\n")
    with pytest.raises(InputError, match="missing"):
        read_kinematics_csv(tmp_path / "bad.csv")


def test_kinematics_columns_are_the_joint_coordinates():
    """core.io may not import core.knee: its column names are checked against JC_NAMES here."""
    assert JC_COLUMNS == JC_NAMES
    assert KINEMATICS_COLUMNS == ("index", "time_s") + JC_NAMES
    assert tuple(f for f in JointCoordinates.__dataclass_fields__) == JC_COLUMNS


@pytest.mark.parametrize("body, match", [
    ("0,0.0,1,2,3,4,5\n", r"bad.csv:2: expected 8 fields, got 7"),
    ("0,0.0,1,2,x,4,5,6\n", r"bad.csv:2: column internal_rotation_deg: not a number 'x'"),
    ("0.5,0.0,1,2,3,4,5,6\n", "index must hold integers"),
    ("", None),
])
def test_kinematics_csv_errors_name_file_and_line(tmp_path, body, match):
    p = tmp_path / "bad.csv"
    p.write_text(",".join(KINEMATICS_COLUMNS) + "\n" + body)
    if match is None:                                    # header only: no instants
        assert len(read_kinematics_csv(p)) == 0
        return
    with pytest.raises(InputError, match=match):
        read_kinematics_csv(p)
    with pytest.raises(InputError, match="not found"):
        read_kinematics_csv(tmp_path / "nowhere.csv")


def test_ligaments_csv_strain(tmp_path):
    p = tmp_path / "ligaments.csv"
    L = {"ACL": np.array([30.0, 31.5, np.nan]), "MCL": np.array([40.0, 38.0, 40.0])}
    write_ligaments_csv(p, np.arange(3) / 30.0, L, {"ACL": 30.0, "MCL": 40.0})
    rows = [r.split(",") for r in p.read_text().splitlines()]
    assert rows[0] == ["index", "time_s", "ACL_length_mm", "ACL_strain", "MCL_length_mm", "MCL_strain"]
    assert float(rows[2][3]) == pytest.approx(0.05) and float(rows[2][5]) == pytest.approx(-0.05)
    assert rows[3][2] == "" and rows[3][3] == ""


def test_mot_header_and_units(tmp_path):
    p = tmp_path / "knee.mot"
    jc = _jc()
    write_mot(p, np.arange(5) / 30.0, jc, side="left")
    lines = p.read_text().splitlines()
    assert lines[1:6] == ["version=1", "nRows=5", "nColumns=7", "inDegrees=yes", "endheader"]
    assert lines[6].split("\t") == ["time", "knee_flexion_l", "knee_adduction_l", "knee_rotation_l",
                                    "knee_tx_l", "knee_ty_l", "knee_tz_l"]
    last = [float(x) for x in lines[-1].split("\t")]
    assert last[1] == pytest.approx(60.0) and last[5] == pytest.approx(-0.024)   # mm -> m


def test_trial_export_and_cli(tmp_path):
    r = writer.write_phantom(tmp_path / "ph", n_frames=3, image_size_px=64, voxel_size_mm=1.5)
    out = tmp_path / "out"
    rc = main(["kinematics", str(r.trial_toml), "--poses", str(tmp_path / "ph" / "truth"),
               "--out", str(out / "kin.csv"), "--ligaments", str(out / "lig.csv"), "--mot", str(out / "k.mot"),
               "--endpoints", str(tmp_path / "ph" / "truth" / "ligaments.csv")])
    assert rc == 0
    jc = read_kinematics_csv(out / "kin.csv").as_dict()
    truth = read_kinematics_csv(tmp_path / "ph" / "truth" / "kinematics.csv").as_dict()
    # automatic frames vs the phantom's anatomical frames: flexion and translations close
    for c in ("flexion_deg", "anterior_mm", "proximal_mm"):
        np.testing.assert_allclose(jc[c], truth[c], atol=2.0)
    mot = (out / "k.mot").read_text().splitlines()
    assert len(mot) == 7 + 3 and mot[6].startswith("time\tknee_flexion_r")
    lig = (out / "lig.csv").read_text().splitlines()
    assert lig[0].startswith("index,time_s,ACL_length_mm,ACL_strain")
    # the trial's meshes share the CT frame: strain 0 at the CT pose = first (extended) instant
    assert abs(float(lig[1].split(",")[3])) < 0.01
    assert main(["kinematics", str(r.trial_toml), "--poses", str(tmp_path / "ph" / "truth"),
                 "--out", str(out / "kin.csv")]) == 2          # exists, no --force
    # the knee model of the trial uses a per-subject endpoint file beside trial.toml
    shutil.copy(tmp_path / "ph" / "truth" / "ligaments.csv", r.trial_toml.parent / "ligament_endpoints.csv")
    model = knee_model_for_trial(load_trial(r.trial_toml))
    truth_lig = load_ligament_endpoints(tmp_path / "ph" / "truth" / "ligaments.csv")
    np.testing.assert_allclose(model.ligaments["ACL"][0], truth_lig["ACL"][0])
    assert model.T_femur_from_acs.shape == (4, 4)
    assert main(["kinematics", str(r.trial_toml), "--poses", str(tmp_path / "nowhere"),
                 "--out", str(out / "kin2.csv")]) == 2


def test_export_for_trial_with_missing_pose(tmp_path):
    r = writer.write_phantom(tmp_path / "ph", n_frames=3, image_size_px=64, voxel_size_mm=1.5)
    trial = load_trial(r.trial_toml)
    truth = tmp_path / "ph" / "truth"
    poses = {b: read_tra(truth / f"{b}.tra") for b in ("femur", "tibia")}
    poses["tibia"][1] = np.nan                                   # instant 1: tibia not tracked
    files = export_kinematics_for_trial(trial, poses, tmp_path / "out", force=False,
                                        endpoints=load_ligament_endpoints(truth / "ligaments.csv"))
    assert [p.name for p in files] == ["kinematics.csv", "ligaments.csv"]
    kin = (tmp_path / "out" / "kinematics.csv").read_text().splitlines()
    lig = (tmp_path / "out" / "ligaments.csv").read_text().splitlines()
    assert kin[2].endswith(",,,,,,") and lig[2].endswith(",,,,,,")
    assert all(v != "" for v in kin[1].split(","))
    with pytest.raises(OutputExistsError):
        export_kinematics_for_trial(trial, poses, tmp_path / "out")
