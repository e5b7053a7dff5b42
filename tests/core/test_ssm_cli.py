"""``kneetrack ssm build`` / ``ssm reconstruct`` from the command line: outputs, bead co-registration, bad input."""
from __future__ import annotations

import json

import cv2
import nibabel as nib
import numpy as np
import pytest
import trimesh

from app.cli import main
from core.geometry.transforms import perturb_about
from core.io.calibration import write_mayacam2
from core.io.tra import read_tra, write_tra
from core.phantom.setups import look_at_camera
from core.render.drr import DrrBone, render_drr
from core.ssm.build import model_from_shapes
from core.ssm.model import save_model, template_bone
from core.ssm.pseudo_ct import pseudo_ct_from_mesh

BEADS = np.array([[40.0, 60.0, 35.0], [-38.0, 50.0, 30.0], [35.0, 5.0, -32.0], [-30.0, 0.0, -34.0],
                  [8.0, 80.0, 40.0]])


def _model(tmp_path):
    tb = template_bone("femur", face_count=1000)
    V = np.asarray(tb.mesh.vertices)
    rng = np.random.default_rng(0)
    q = (V - V.mean(0)) / 40.0
    shapes = [V + 3.0 * rng.standard_normal() * q * [1, 0, 0] + 2.0 * rng.standard_normal() * q * [0, 0, 1]
              for _ in range(6)]
    m = model_from_shapes("femur", shapes, tb)
    p = tmp_path / "femur_ssm.npz"
    save_model(p, m)
    return m, p


def _bead_L(cam, pts, shape, r_mm=1.0, ss=3):
    H, W = shape
    v, u = np.mgrid[0:H * ss, 0:W * ss]
    uu, vv = (u + 0.5) / ss - 0.5, (v + 0.5) / ss - 0.5
    L = np.zeros((H * ss, W * ss))
    for p in pts:
        (pu, pv), = cam.project(p[None])
        r = r_mm * cam.K[0, 0] / cam.to_cam(p[None])[0, 2]
        L += 6.0 * np.sqrt(np.clip(1 - ((uu - pu) ** 2 + (vv - pv) ** 2) / r ** 2, 0, None))
    return L.reshape(H, ss, W, ss).mean((1, 3))


def _static_trial(tmp_path, model, beads=True, size=160):
    t = np.array([0.0, 30.0, 0.0])
    cams = [look_at_camera(t + 1000.0 * np.array([np.sin(np.deg2rad(a)), 0.03, np.cos(np.deg2rad(a))]), t,
                           image_size_px=size, fov_at_target_mm=200.0, name=f"cam{i + 1}")
            for i, a in enumerate((0.0, 90.0))]
    root = tmp_path / "static"
    v = model.instance_mm([1.0, -0.5])
    bone = DrrBone.from_volume(pseudo_ct_from_mesh(v, model.faces, voxel_size_mm=0.75))
    motions = [np.eye(4), perturb_about(np.eye(4), [0, 0, 0, 0, 40.0, 0], t)]
    for i, cam in enumerate(cams):
        write_mayacam2(root / "calibration" / f"{cam.name}.txt", cam)
        (root / "radiographs" / cam.name).mkdir(parents=True)
        for k, Tm in enumerate(motions):
            L = render_drr([bone], [Tm], cam)
            if beads:
                L = L + _bead_L(cam, BEADS @ Tm[:3, :3].T + Tm[:3, 3], cam.shape)
            img = np.clip(np.exp(-0.5 * L) * 60000, 0, 65535).astype(np.uint16)
            cv2.imwrite(str(root / "radiographs" / cam.name / f"f{k:03d}.png"), img)
    (root / "trial.toml").write_text(
        'format = "kneetrack-trial/1"\nname = "static"\nside = "right"\n' + "".join(
            f'\n[[cameras]]\nname = "{c.name}"\ncalibration = "calibration/{c.name}.txt"\n'
            f'frames = "radiographs/{c.name}"\nframe_rate_hz = 1.0\nfirst_frame_time_s = 0.0\n' for c in cams))
    init = tmp_path / "init"
    write_tra(init / "femur.tra", perturb_about(np.eye(4), [1.0, -1.0, 1.0, 1.0, 0, 0], v.mean(0))[None])
    return root, init, motions


@pytest.mark.slow
def test_reconstruct_cli_writes_a_usable_bone(tmp_path, capsys):
    model, mp = _model(tmp_path)
    root, init, motions = _static_trial(tmp_path, model)
    out = tmp_path / "out"
    args = ["ssm", "reconstruct", str(root), "--model", str(mp), "--bone", "femur", "--pairs", "2",
            "--init", str(init), "--out", str(out), "--evals", "150", "--image-px", "96"]
    assert main(args) == 0
    for f in ("femur.stl", "femur.nii.gz", "femur.tra", "femur_coefficients.csv", "femur_landmarks.toml",
              "femur_ligament_endpoints.csv", "femur_report.json", "femur_bone.toml"):
        assert (out / f).is_file(), f
    mesh = trimesh.load(out / "femur.stl")
    assert mesh.is_watertight
    img = nib.load(out / "femur.nii.gz")
    assert set(np.unique(np.asarray(img.dataobj))) == {-1000, 700}
    assert np.allclose(np.abs(np.diag(img.affine)[:3]), 0.5)
    rep = json.loads((out / "femur_report.json").read_text())
    assert min(rep["beads"]["n_beads"]) >= 4 and max(rep["beads"]["triangulation_rms_mm"]) < 0.15
    # the pose in pair 1 is pair 0's moved by the limb motion the beads measured (40 deg about y)
    P = read_tra(out / "femur.tra")
    D = P[1] @ np.linalg.inv(P[0])
    assert np.allclose(D[:3, :3], motions[1][:3, :3], atol=3e-3)
    assert (out / "femur_ligament_endpoints.csv").read_text().startswith("ligament,bone,x_mm")
    from core.knee.anatomy import load_landmark_frames
    assert "femur" in load_landmark_frames(out / "femur_landmarks.toml")
    # the result is a trial bone: a trial with [[bones]] from femur_bone.toml tracks with it
    bone_toml = (out / "femur_bone.toml").read_text().replace('"femur.nii.gz"', f'"{out / "femur.nii.gz"}"')
    bone_toml = bone_toml.replace('"femur.stl"', f'"{out / "femur.stl"}"')
    (root / "trial.toml").write_text((root / "trial.toml").read_text() + "\n" + bone_toml)
    from core.io.trial import check_for_run, load_trial
    trial = load_trial(root)
    check_for_run(trial, ["femur"])
    drr = render_drr([DrrBone.from_volume(trial.load_volume("femur"))], [P[0]], trial.camera("cam1"))
    assert drr.max() > 0.5 and trial.load_mesh("femur").is_watertight
    # nothing replaced without --force
    capsys.readouterr()
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "already exists" in err[0]


def test_reconstruct_cli_refuses_pairs_without_beads(tmp_path, capsys):
    model, mp = _model(tmp_path)
    root, init, _ = _static_trial(tmp_path, model, beads=False, size=96)
    rc = main(["ssm", "reconstruct", str(root), "--model", str(mp), "--bone", "femur", "--pairs", "2",
               "--init", str(init), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
    assert "pair 0" in err[0] and "at least 3" in err[0] and "trial.toml" in err[0]
    rc = main(["ssm", "reconstruct", str(root), "--model", str(mp), "--bone", "tibia", "--pairs", "2",
               "--init", str(init), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and "a femur model, but --bone tibia" in err[0]


def test_build_cli_bad_input(tmp_path, capsys):
    box = trimesh.creation.box((40, 40, 80))
    for n in ("a_femur_r.stl", "a_femur_l.stl"):
        box.export(tmp_path / n)
    rc = main(["ssm", "build", str(tmp_path / "a_femur_r.stl"), str(tmp_path / "a_femur_l.stl"), "--bone", "femur",
               "--out", str(tmp_path / "m.npz")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "--mirror-left" in err[0]
    rc = main(["ssm", "build", str(tmp_path / "a_femur_r.stl"), "--bone", "femur", "--out", str(tmp_path / "m.txt")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1
