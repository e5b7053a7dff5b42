"""``kneetrack batch``: a study on a dask LocalCluster, --resume, a failing trial, bad study files.

Tiny phantoms (64 px, 3 instants, 1.5 mm voxels) and a tiny tracking schedule: the point is the
batch machinery (tasks, hashes, provenance, merging), not the accuracy.
"""
from __future__ import annotations

import csv
import hashlib
import json
import shutil

import numpy as np
import pytest

from app.cli import main
from core.errors import InputError
from core.io.kinematics_csv import read_kinematics_csv
from core.io.timeline import read_timeline_csv
from core.phantom import write_phantom
from core.runs.study import KINEMATICS_DOFS, load_study

TINY = """
[tracking]
confidence = false
single_view_levels = []
multi_view_levels = []
[[tracking.keyframe_levels]]
scale = 0.5
optimizer = "lm"
max_evals = 16
box_frac = 0.3
drr_method = "splat"
[[tracking.levels]]
scale = 0.5
optimizer = "lm"
max_evals = 8
box_frac = 0.25
drr_method = "splat"
"""


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    d = tmp_path_factory.mktemp("batch")
    for k in (1, 2):
        write_phantom(d / f"ph{k}", views="ml", n_frames=3, seed=k, image_size_px=64, voxel_size_mm=1.5)
    (d / "tiny.toml").write_text(TINY)
    shutil.copytree(d / "ph1", d / "bad")              # a trial whose femur volume is not a NIfTI file
    (d / "bad" / "trial" / "volumes" / "femur.nii.gz").write_bytes(b"not a volume" * 10)
    return d


def study_text(trials: list[tuple[str, str]], **method) -> str:
    m = {"name": "tiny", "method": "single", "config": "tiny.toml", **method}
    out = ['format = "kneetrack-study/1"', 'name = "test study"', "[[methods]]"]
    out += [f"{k} = {json.dumps(v)}" for k, v in m.items()]
    for path, subject in trials:
        out += ["[[trials]]", f'path = "{path}"', 'init = "../init"', f'subject = "{subject}"',
                'activity = "flexion"']
    return "\n".join(out) + "\n"


def read_csv(path):
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


def one_line_error(capsys, argv) -> str:
    rc = main(argv)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2, err
    assert len(err) == 1 and "Traceback" not in err[0], err
    return err[0]


def test_bad_study_files_give_one_line_errors(root, tmp_path, capsys):
    cases = {
        "format": ('name = "x"\n', "format"),
        "unknown key": (study_text([("ph1/trial", "S01")]).replace('subject = "S01"', 'subject = "S01"\ncolour = 1'),
                        "trials[0]: unknown key 'colour'"),
        "no subject": (study_text([("ph1/trial", "S01")]).replace('subject = "S01"\n', ""),
                       "trials[0]: missing key 'subject'"),
        "method": (study_text([("ph1/trial", "S01")], method="fancy"), "methods[0]: unknown method 'fancy'"),
        "glob": (study_text([("ph1/trial", "S01"), ("nowhere/*/trial.toml", "S02")]),
                 "trials[1]: path 'nowhere/*/trial.toml' matches no trial"),
        "config file": (study_text([("ph1/trial", "S01")], config="missing.toml"), "methods[0]: config file"),
        "config key": (study_text([("ph1/trial", "S01")]).replace("[[trials]]", "[methods.tracking]\nsede = 3\n"
                                                                                "[[trials]]", 1),
                       "unknown key 'tracking.sede'"),
        "config value": (study_text([("ph1/trial", "S01")], preset="huge"), "methods[0]: unknown preset 'huge'"),
        "side": (study_text([("ph1/trial", "S01")]).replace('activity = "flexion"', 'activity = "flexion"\n'
                                                                                    'side = "left"'),
                 "trials[0]: side 'left' but"),
        "twice": (study_text([("ph1/trial", "S01"), ("ph*/trial", "S02")]), "trials[1]: trial"),
    }
    for name, (text, expected) in cases.items():
        p = root / f"bad_{name.replace(' ', '_')}.toml"
        p.write_text(text)
        line = one_line_error(capsys, ["batch", str(p), "--out", str(tmp_path / "o")])
        assert str(p) in line and expected in line, (name, line)
    # two trials that would share an output folder (same labels) -> name the clash
    p = root / "bad_same_label.toml"
    p.write_text(study_text([("ph1/trial", "S01"), ("ph2/trial", "S01")]).replace(
        'activity = "flexion"', 'activity = "flexion"\nlabel = "t1"'))
    line = one_line_error(capsys, ["batch", str(p), "--out", str(tmp_path / "o")])
    assert "trials[1]" in line and "trials[0]" in line and "label" in line
    assert not (tmp_path / "o").exists()                # nothing written before the study is valid
    # and a good file loads into one task per (trial, method)
    p = root / "good.toml"
    p.write_text(study_text([("ph*/trial", "S01")]))
    s = load_study(p)
    assert [t.task_id for t in s.tasks] == ["S01/flexion/-/phantom_ml_flexion_s1/tiny",
                                            "S01/flexion/-/phantom_ml_flexion_s2/tiny"]
    assert s.tasks[0].method.config.tracking.confidence is False   # the method's config file was applied
    with pytest.raises(InputError, match="study file not found"):
        load_study(root / "nope.toml")


def _sha(p) -> str:
    return hashlib.sha256(p.read_bytes()).hexdigest()


def _check_merged_equals_tasks(out, task_ids):
    rows = read_csv(out / "study_kinematics.csv")
    import pyarrow.parquet as pq
    pt = pq.read_table(out / "study_kinematics.parquet").to_pydict()
    assert len(pt["task_id"]) == len(rows)
    for tid in task_ids:
        d = out / "tasks" / tid
        mine = [r for r in rows if r["task_id"] == tid]
        kin = read_kinematics_csv(d / "kinematics.csv")
        times, tl = read_timeline_csv(d / "timeline.csv")
        assert len(mine) == len(times) == 3
        lig = read_csv(d / "ligaments.csv")
        for i, r in enumerate(mine):
            assert int(r["instant"]) == i and float(r["time_s"]) == pytest.approx(times[i], abs=1e-6)
            for j, dof in enumerate(KINEMATICS_DOFS):
                assert float(r[dof]) == pytest.approx(kin.values[i, j], abs=1e-6), (tid, i, dof)
            for c in ("ACL_length_mm", "PCL_length_mm", "MCL_length_mm"):
                assert float(r[c]) == pytest.approx(float(lig[i][c]), abs=1e-6)
            for b in ("femur", "tibia"):
                assert float(r[f"score_{b}"]) == pytest.approx(tl[f"score_{b}"][i], abs=1e-6)
            assert r["suspect"] in ("0", "1")
        k = [n for n, t in enumerate(pt["task_id"]) if t == tid]
        np.testing.assert_allclose([pt["flexion_deg"][n] for n in k], kin.values[:, 0], atol=1e-6)
    return rows


@pytest.mark.slow
def test_study_on_local_cluster_resume_and_failure(root, capsys):
    study = root / "study.toml"
    study.write_text(study_text([("ph1/trial", "S01"), ("ph2/trial", "S02"), ("bad/trial", "S03")]))
    out = root / "out"
    rc = main(["batch", str(study), "--out", str(out), "--workers", "2", "--quiet"])
    text = capsys.readouterr().out
    assert rc == 1                                     # one task failed; the others completed
    status = {r["subject"]: r for r in read_csv(out / "study_status.csv")}
    assert status["S01"]["status"] == status["S02"]["status"] == "ok"
    assert status["S03"]["status"] == "failed" and "femur.nii.gz" in status["S03"]["error"]
    assert "\n" not in status["S03"]["error"] and "FAILED" in text and "femur.nii.gz" in text
    good = [status[s]["task_id"] for s in ("S01", "S02")]
    rows = _check_merged_equals_tasks(out, good)
    assert {r["subject"] for r in rows} == {"S01", "S02"}
    # provenance beside the outputs: version, config as run, input hashes, timings, machine
    rec = json.loads((out / "tasks" / good[0] / "provenance.json").read_text())
    assert rec["kneetrack_version"] and rec["config"]["tracking"]["processes"] == 1   # no nested pools
    assert rec["config"]["tracking"]["confidence"] is False
    vol = root / "ph1" / "trial" / "volumes" / "femur.nii.gz"
    assert rec["inputs"]["files"]["volumes/femur.nii.gz"] == _sha(vol)
    assert rec["inputs"]["init"]["tibia"] == _sha(root / "ph1" / "init" / "tibia.tra")
    assert rec["timings"]["instants_tracked"] == 3 and rec["machine"]["numba_threads"] == 1
    assert rec["machine"]["dask_worker"].startswith("tcp://")
    assert {r["task_sha256"] for r in rows if r["subject"] == "S01"} == {rec["task_sha256"]}
    assert "<img" in (out / "study_report.html").read_text()
    # without --resume / --force nothing is overwritten
    rc = main(["batch", str(study), "--out", str(out), "--quiet"])
    assert rc == 2 and "--resume" in capsys.readouterr().err
    # change one trial's input: --resume re-runs that one only (and retries the failed one)
    before = {tid: json.loads((out / "tasks" / tid / "provenance.json").read_text()) for tid in good}
    p = root / "ph2" / "init" / "femur.tra"
    vals = p.read_text().splitlines()
    first = [float(x) for x in vals[0].split(",")]
    first[3] += 0.5                                    # the keyframe's x translation, +0.5 mm
    p.write_text("\n".join([",".join(repr(x) for x in first)] + vals[1:]) + "\n")
    # ... this time on a cluster started separately (--scheduler ADDRESS), as a lab's would be
    from distributed import LocalCluster
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        rc = main(["batch", str(study), "--out", str(out), "--scheduler", cluster.scheduler_address, "--resume",
                   "--quiet"])
        worker = next(iter(cluster.scheduler_info["workers"]))
    text = capsys.readouterr().out
    assert rc == 1 and "1 ran, 1 skipped" in text and "1 failed" in text
    after = {tid: json.loads((out / "tasks" / tid / "provenance.json").read_text()) for tid in good}
    assert after[good[1]]["machine"]["dask_worker"] == worker and after[good[1]]["machine"]["numba_threads"] == 1
    assert after[good[0]] == before[good[0]]           # S01 untouched
    assert after[good[1]]["timings"]["start_utc"] >= before[good[1]]["timings"]["start_utc"]
    assert after[good[1]]["task_sha256"] != before[good[1]]["task_sha256"]
    assert after[good[1]]["inputs"]["init"]["femur"] == _sha(p)
    rows2 = _check_merged_equals_tasks(out, good)
    assert [r for r in rows2 if r["subject"] == "S01"] == [r for r in rows if r["subject"] == "S01"]


def test_a_trial_with_bad_input_fails_alone_before_any_cluster(root, tmp_path, capsys):
    # a trial.toml that does not parse and one without its initial guesses: both fail as tasks (one line
    # each, naming the file), decided before a cluster is started; the study file itself is valid
    for name in ("broken", "noinit"):
        shutil.copytree(root / "ph1" / "trial", tmp_path / name / "trial")
    (tmp_path / "broken" / "trial" / "trial.toml").write_text('format = "kneetrack-trial/1"\nname = 3\n')
    (tmp_path / "tiny.toml").write_text(TINY)
    study = tmp_path / "study.toml"
    study.write_text(study_text([("broken/trial", "S01"), ("noinit/trial", "S02")]))
    rc = main(["batch", str(study), "--out", str(tmp_path / "out"), "--quiet", "--no-report"])
    text = capsys.readouterr().out
    assert rc == 1 and "0 ran, 0 skipped" in text and "2 failed" in text
    status = {r["subject"]: r for r in read_csv(tmp_path / "out" / "study_status.csv")}
    assert status["S01"]["status"] == "failed" and "broken/trial/trial.toml" in status["S01"]["error"]
    assert status["S02"]["status"] == "failed" and "noinit" in status["S02"]["error"]
    assert "initial-guess folder not found" in status["S02"]["error"]
    assert not (tmp_path / "out" / "study_kinematics.csv").exists()     # nothing to merge
