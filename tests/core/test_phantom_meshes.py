"""Phantom from real bone meshes (core.phantom.mesh_knee) and the X-ray image-formation knobs.

Synthetic bones: a capsule "femur" above a box "tibia" in one frame (a tilted,
offset "scanner" frame), written to STL; their anatomical frames are given
(the automatic ACS needs real condyles). The real-bone test reads
../shared/data/staple_knees (skips where absent).
"""
from __future__ import annotations

import tomllib

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from core.io.tra import read_tra
from core.knee.kinematics import grood_suntay
from core.phantom import make_setup, realism_options, simulate_radiograph, write_phantom
from core.phantom.mesh_knee import (
    AIR_HU,
    clean_mesh,
    find_bone_files,
    make_mesh_knee,
    occupancy_grid,
    side_from_name,
)

VOXEL_MM = 1.0
R_CAP_MM, H_CAP_MM = 12.0, 50.0                 # capsule radius, segment length
BOX_MM = np.array([40.0, 30.0, 50.0])           # box extents (x, y, z of its own frame)

# the "scanner" (mesh) frame: both bones tilted and offset; ACS -> mesh
T_MESH_FROM_BODY = np.eye(4)
T_MESH_FROM_BODY[:3, :3] = Rotation.from_euler("xyz", [20.0, -10.0, 35.0], degrees=True).as_matrix()
T_MESH_FROM_BODY[:3, 3] = [30.0, -40.0, 500.0]
# in the body frame: capsule axis along y from y=8 to 58 (radius 12), box below y=-2
CAP_A, CAP_B = np.array([0.0, 8.0 + R_CAP_MM, 0.0]), np.array([0.0, 8.0 + R_CAP_MM + H_CAP_MM, 0.0])
BOX_C = np.array([0.0, -2.0 - BOX_MM[1] / 2, 0.0])


def _to_mesh(p_body):
    return np.asarray(p_body, float) @ T_MESH_FROM_BODY[:3, :3].T + T_MESH_FROM_BODY[:3, 3]


def _meshes():
    cap = trimesh.creation.capsule(height=H_CAP_MM, radius=R_CAP_MM, count=[48, 48])   # along z, centred
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", -90.0, degrees=True).as_matrix()           # z -> y
    T[:3, 3] = 0.5 * (CAP_A + CAP_B)
    cap.apply_transform(T_MESH_FROM_BODY @ T)
    box = trimesh.creation.box(extents=BOX_MM)
    Tb = np.eye(4)
    Tb[:3, 3] = BOX_C
    box.apply_transform(T_MESH_FROM_BODY @ Tb)
    return cap, box


def _acs():
    """Given anatomical frames (mesh frame): femur origin at the capsule's bottom centre, tibia at the box top."""
    Tf = T_MESH_FROM_BODY @ np.array([[1, 0, 0, 0], [0, 1, 0, CAP_A[1]], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    Tt = T_MESH_FROM_BODY @ np.array([[1, 0, 0, 0], [0, 1, 0, -2.0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    return {"femur": Tf, "tibia": Tt}


def _sdf_body(p_mesh):
    """Analytic signed distance (mm) of capsule and box, points in the mesh frame: (cap, box)."""
    q = (np.asarray(p_mesh, float) - T_MESH_FROM_BODY[:3, 3]) @ T_MESH_FROM_BODY[:3, :3]
    ab = CAP_B - CAP_A
    h = np.clip(((q - CAP_A) @ ab) / (ab @ ab), 0.0, 1.0)
    d_cap = np.linalg.norm(q - CAP_A - h[:, None] * ab, axis=1) - R_CAP_MM
    e = np.abs(q - BOX_C) - BOX_MM / 2
    d_box = np.linalg.norm(np.maximum(e, 0.0), axis=1) + np.minimum(e.max(axis=1), 0.0)
    return d_cap, d_box


@pytest.fixture(scope="module")
def stl_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("bones")
    cap, box = _meshes()
    cap.export(str(d / "femur_r.stl"))
    box.export(str(d / "tibia_r.stl"))
    return d


@pytest.fixture(scope="module")
def knee(stl_dir):
    return make_mesh_knee({"femur": stl_dir / "femur_r.stl", "tibia": stl_dir / "tibia_r.stl"}, VOXEL_MM,
                          acs=_acs(), seed=1)


def _voxel_centres_mesh(knee, bone):
    v = knee.volumes[bone]
    A = knee.T_mesh_from_acs[bone] @ v.T_model_from_voxel          # voxel -> mesh frame
    ijk = np.indices(v.shape).reshape(3, -1).T
    return ijk @ A[:3, :3].T + A[:3, 3]


# ----------------------------------------------------------------------------- CT volumes

def test_files_side_and_units(stl_dir, tmp_path):
    f = find_bone_files(stl_dir)
    assert f["femur"].name == "femur_r.stl" and f["tibia"].name == "tibia_r.stl"
    assert side_from_name("TLEM2_CT_femur_l.stl") == "left" and side_from_name("femur.stl") is None
    cap, box = _meshes()
    cap.apply_scale(1e-3)
    box.apply_scale(1e-3)
    k = make_mesh_knee({"femur": cap, "tibia": box}, 2.0, acs={b: T.copy() for b, T in _acs().items()})
    assert any("metres detected" in n for n in k.notes)
    assert abs(k.meshes["femur"].volume - _meshes()[0].volume) < 1e-3 * _meshes()[0].volume


def test_bone_voxels_cover_the_interior(knee):
    """Dice >= 0.97 between the CT's bone voxels (occupancy >= 0.5) and the analytic inside test; the
    occupancy integrates to the mesh volume within 1 %."""
    for bone, which in (("femur", 0), ("tibia", 1)):
        v = knee.volumes[bone]
        d = _sdf_body(_voxel_centres_mesh(knee, bone))[which].reshape(v.shape)
        ref = d < 0
        occ = knee.occupancy[bone] >= 0.5
        dice = 2 * (ref & occ).sum() / (ref.sum() + occ.sum())
        assert dice >= 0.97, (bone, dice)
    cap, box = _meshes()
    occ, _ = occupancy_grid(clean_mesh(cap), VOXEL_MM)
    assert abs(occ.sum() * VOXEL_MM ** 3 / cap.volume - 1.0) < 0.01


def test_partial_volume_rim_and_tissues(knee):
    """Voxels cut by the surface hold intermediate HU; outside is air; the interior is cancellous."""
    v = knee.volumes["femur"]
    hu = v.voxels_hu.reshape(-1)
    d = _sdf_body(_voxel_centres_mesh(knee, "femur"))[0]
    rim = np.abs(d) < 0.25 * VOXEL_MM
    inter = (hu[rim] > AIR_HU + 200.0) & (hu[rim] < 1200.0)
    assert inter.mean() > 0.9
    assert np.all(hu[d > 1.0 * VOXEL_MM] == AIR_HU)
    deep = d < -5.0
    assert 150.0 < np.median(hu[deep]) < 450.0 and np.std(hu[deep]) > 30.0       # textured cancellous
    shell = (d < -0.7) & (d > -1.2)
    assert np.median(hu[shell]) > 1200.0                                           # cortical shell


# ----------------------------------------------------------------------------- written trial

@pytest.fixture(scope="module")
def written(stl_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("ph") / "out"
    res = write_phantom(out, bones_dir=stl_dir, n_frames=3, image_size_px=96, voxel_size_mm=2.0,
                        ct_options={"acs": _acs()}, seed=2)
    return out, res


def test_model_frame_is_the_mesh_frame(written):
    import nibabel as nib
    out, res = written
    cap, box = _meshes()
    stl = trimesh.load(str(out / "trial" / "models" / "femur.stl"))
    assert np.allclose(np.sort(stl.vertices, axis=0), np.sort(cap.vertices, axis=0), atol=1e-3)
    img = nib.load(str(out / "trial" / "volumes" / "femur.nii.gz"))
    A = img.affine
    assert np.allclose(A[:3, :3], 2.0 * np.eye(3), atol=1e-5)        # axis-aligned in the mesh frame
    data = np.asarray(img.dataobj)
    inv = np.linalg.inv(A)
    for p_body, inside in ((0.5 * (CAP_A + CAP_B), True), (0.5 * (CAP_A + CAP_B) + [R_CAP_MM + 4.0, 0, 0], False)):
        ijk = np.rint(inv[:3, :3] @ _to_mesh(p_body) + inv[:3, 3]).astype(int)
        assert (data[tuple(ijk)] > 0) == inside
    sh = tomllib.loads((out / "truth" / "shape.toml").read_text())
    assert np.allclose(np.reshape(sh["anatomical_frames"]["femur"], (4, 4)), _acs()["femur"])
    assert not (out / "truth" / "ligaments.csv").exists() and "none written" in sh["ligaments"]


def test_truth_kinematics_match_the_planted_motion(written):
    out, res = written
    Tf, Tt = read_tra(out / "truth" / "femur.tra"), read_tra(out / "truth" / "tibia.tra")
    # instant 0: the meshes' own relative pose (identity between the two mesh frames)
    assert np.allclose(np.linalg.inv(Tf[0]) @ Tt[0], np.eye(4), atol=1e-9)
    acs = _acs()
    jc = grood_suntay(Tf, Tt, acs["femur"], acs["tibia"], "right").as_array()
    kin = np.loadtxt(out / "truth" / "kinematics.csv", delimiter=",", skiprows=1)[:, 2:]
    assert np.allclose(jc, kin, atol=1e-5)
    assert np.allclose(kin[0], res.knee.joint_ct, atol=1e-5)
    assert kin[:, 0].max() - kin[0, 0] > 40.0                         # the flexion profile on top


@pytest.mark.shared_data
def test_staple_knee_phantom_opens_and_matches_its_drr(tmp_path):
    """A TLEM2 CT knee: the trial loads, and at the true pose the DRR's gradient correlation with the
    simulated radiograph is > 0.5 (at 128 px, 1.5 mm voxels)."""
    from core.io.trial import load_trial
    from core.registration.similarity import gradient_correlation, prepare_fixed
    from core.render.drr import DrrBone, render_drr
    from tests.conftest import shared_data_dir
    d = shared_data_dir("staple_knees")
    out = tmp_path / "ph"
    res = write_phantom(out, bones={"femur": d / "TLEM2_CT_femur_r.stl", "tibia": d / "TLEM2_CT_tibia_r.stl"},
                        n_frames=2, image_size_px=128, voxel_size_mm=1.5)
    assert res.knee.side == "right"
    trial = load_trial(out / "trial")
    cam = trial.camera(trial.camera_names[0])
    fixed = prepare_fixed(trial.frames(trial.camera_names[0])[0])
    bones = [DrrBone.from_volume(trial.load_volume(b)) for b in ("femur", "tibia")]
    poses = [read_tra(out / "truth" / f"{b}.tra")[0] for b in ("femur", "tibia")]
    drr = render_drr(bones, poses, cam)
    gc = gradient_correlation(fixed, drr)
    assert gc > 0.5, gc
    # and worse 8 mm off in the image plane
    off = [p.copy() for p in poses]
    for p in off:
        p[:3, 3] += 8.0 * cam.R[1]
    assert gradient_correlation(fixed, render_drr(bones, off, cam)) < gc


# ----------------------------------------------------------------------------- image-formation knobs

@pytest.fixture(scope="module")
def scene(knee):
    cam = make_setup("ml", image_size_px=96, fov_at_knee_mm=160.0).cameras[0]
    Tf = np.eye(4)
    Tf[:3, 3] = [0.0, 5.0, 0.0]
    Tt = Tf @ np.linalg.inv(knee.T_mesh_from_acs["femur"]) @ knee.T_mesh_from_acs["tibia"]
    return knee, {"femur": Tf, "tibia": Tt}, cam


def _img(scene, **kw):
    knee, poses, cam = scene
    return simulate_radiograph(knee, poses, cam, np.random.default_rng(5), **kw).astype(int)


def test_realism_1_is_the_default(scene):
    assert np.array_equal(_img(scene), _img(scene, **realism_options(1)))
    assert np.array_equal(_img(scene, noise=False), _img(scene, **{**realism_options(1), "noise": False}))


@pytest.mark.parametrize("knob", [
    dict(blur_px=2.0), dict(blur_mm=1.5), dict(focal_spot_mm=3.0, detector_distance_mm=1400.0),
    dict(scatter_fraction=0.3), dict(photons=300.0), dict(read_noise_gray=6.0), dict(display="linear"),
    dict(window_percentiles=(5.0, 99.0)), dict(gamma=1.2), dict(fov_diameter=0.7),
    dict(soft_tissue_density=2.0), dict(soft_tissue_scale=1.3), dict(heel=0.3)])
def test_each_knob_changes_the_image(scene, knob):
    a = _img(scene)
    b = _img(scene, **knob)
    assert np.abs(a - b).mean() > 0.3, knob


def test_realism_levels_degrade(scene):
    """Higher levels: less edge contrast (blur, scatter), more noise, a smaller field."""
    ims = [_img(scene, **realism_options(L)) for L in (0, 1, 2, 3)]
    black = [(im == 0).mean() for im in ims]
    assert black[0] == 0.0 and black[1] < black[2] < black[3]
    r = realism_options(1.5)
    assert realism_options(1)["blur_px"] < r["blur_px"] < realism_options(2)["blur_px"]
    with pytest.raises(ValueError):
        realism_options(4)


def test_cli_knobs(tmp_path):
    from app.cli import main
    out = tmp_path / "p"
    assert main(["phantom", str(out), "--frames", "1", "--size", "48", "--voxel", "2.5", "--quiet",
                 "--realism", "2", "--noise", "0", "--fov", "0"]) == 0
    im = tomllib.loads((out / "truth" / "imaging.toml").read_text())
    assert im["realism"] == 2.0 and im["options"]["noise"] is False and im["options"]["fov_circle"] is False
    assert im["options"]["blur_px"] == 1.0


def test_fibula_joins_the_tibia_and_patella_is_rendered(tmp_path):
    cap, box = _meshes()
    fib = trimesh.creation.cylinder(radius=5.0, height=40.0)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("x", -90.0, degrees=True).as_matrix()
    T[:3, 3] = BOX_C + [0.0, -10.0, BOX_MM[2] / 2 + 8.0]
    fib.apply_transform(T_MESH_FROM_BODY @ T)
    pat = trimesh.creation.icosphere(subdivisions=3, radius=10.0)
    pat.apply_translation(_to_mesh([R_CAP_MM + 14.0, CAP_A[1] + 10.0, 0.0]))
    kw = dict(n_frames=2, image_size_px=64, voxel_size_mm=2.0, ct_options={"acs": _acs()}, seed=4)
    r1 = write_phantom(tmp_path / "a", bones={"femur": cap, "tibia": box, "fibula": fib, "patella": pat}, **kw)
    write_phantom(tmp_path / "b", bones={"femur": cap, "tibia": box, "fibula": fib}, **kw)
    assert abs(r1.knee.meshes["tibia"].volume - box.volume - fib.volume) < 1e-6 * box.volume
    for f in ("patella.nii.gz", "patella.stl", "patella.tra"):
        assert (tmp_path / "a" / "truth" / f).is_file()
    P = read_tra(tmp_path / "a" / "truth" / "patella.tra")
    Tf = read_tra(tmp_path / "a" / "truth" / "femur.tra")
    assert np.allclose(np.linalg.inv(Tf[0]) @ P[0], np.eye(4), atol=1e-9)       # the meshes' pose at instant 0
    import cv2
    a = cv2.imread(str(tmp_path / "a" / "trial" / "radiographs" / "cam1" / "frame_0000.png"), 0).astype(int)
    b = cv2.imread(str(tmp_path / "b" / "trial" / "radiographs" / "cam1" / "frame_0000.png"), 0).astype(int)
    assert np.abs(a - b).max() > 15 and (np.abs(a - b) > 5).sum() > 10


def test_ct_background_soft_tissue_keeps_the_partial_volume_model():
    """ct_volume_from_mesh with a 40 HU background: each voxel mixes the same tissue with 40 HU
    instead of air by the same occupancy (hu = bg + occ (tissue - bg)), faces read 40 HU."""
    from core.geometry.volume import Volume
    from core.phantom.mesh_knee import ct_volume_from_mesh
    from core.render.drr import estimate_background_hu
    ball = trimesh.creation.icosphere(subdivisions=3, radius=8.0)
    air, A, _, occ = ct_volume_from_mesh([ball], 1.0, np.random.default_rng(1), bone="patella")
    soft, A2, _, occ2 = ct_volume_from_mesh([ball], 1.0, np.random.default_rng(1), bone="patella",
                                            background_hu=40.0)
    np.testing.assert_array_equal(A, A2)
    np.testing.assert_array_equal(occ, occ2)
    m = occ > 0.05
    tissue = -1000.0 + (air[m] + 1000.0) / occ[m]
    np.testing.assert_allclose(soft[m], 40.0 + occ[m] * (tissue - 40.0), atol=0.05)
    assert np.all(soft[occ == 0] == 40.0) and np.all(air[occ == 0] == -1000.0)
    assert estimate_background_hu(Volume(soft, A)) == 40.0


@pytest.mark.slow
def test_phantom_cli_ct_soft_writes_an_unmasked_ct_crop(tmp_path, capsys):
    """`kneetrack phantom --bones builtin --ct soft`: the CT volumes have 40 HU around the bone
    (what the DRR's auto model reads as soft tissue) and shape.toml records it; `--ct soft`
    without mesh bones is a one-line error, exit 2."""
    from app.cli import main
    from core.io.trial import load_trial
    from core.render.drr import auto_bone_model
    out = tmp_path / "ph"
    assert main(["phantom", str(out), "--bones", "builtin", "--ct", "soft", "--frames", "2", "--size", "96",
                 "--quiet"]) == 0
    trial = load_trial(out / "trial")
    thr, sub, sharpen = auto_bone_model(trial.load_volume("femur"))
    assert sub == pytest.approx(40.0, abs=1.0) and thr == pytest.approx(90.0, abs=1.0) and sharpen > 0
    shape = tomllib.loads((out / "truth" / "shape.toml").read_text())
    assert shape["ct"]["ct_background_hu"] == 40.0 and shape["ct"]["anatomy_voxel_mm"] == 0.4
    assert main(["phantom", str(tmp_path / "p2"), "--ct", "soft", "--frames", "2", "--size", "96"]) == 2
    assert "--ct" in capsys.readouterr().err


def test_seated_contact_keeps_a_real_knees_compartment_gaps():
    """'seated' on real meshes: the planted lunge lifts a condyle by mm; seated keeps both gaps (trimesh check)."""
    from pathlib import Path

    from core.phantom.contact import compartment_gaps_mm, condyle_points_mm, seat_condyles
    from core.phantom.mesh_knee import find_bone_files
    from core.phantom.motion import make_motion, relative_pose

    root = Path(__file__).resolve().parents[2] / "resources" / "real_knee"
    bones = {b: p for b, p in find_bone_files(root).items() if b in ("femur", "tibia")}
    knee = make_mesh_knee(bones, 1.0)
    offset = np.array(knee.joint_ct, float)
    offset[4] = 0.0
    mot = make_motion(np.linspace(0.0, 1.0, 8), profile="lunge", side=knee.side,
                      neutral_proximal_mm=float(knee.joint_ct[4]), seed=0, joint_offset=offset)
    pts = condyle_points_mm(knee)
    assert min(len(pts["medial"]), len(pts["lateral"])) > 200

    def gaps(joint):
        return np.array([compartment_gaps_mm(knee, relative_pose(*row, side=knee.side), pts) for row in joint])

    prescribed = gaps(mot.joint)
    assert np.ptp(prescribed, axis=0).max() > 2.0           # the planted lunge floats a condyle by > 2 mm
    seated = seat_condyles(mot, knee)
    np.testing.assert_allclose(gaps(seated.joint), prescribed[:1].repeat(8, 0), atol=0.05)
    np.testing.assert_allclose(seated.joint[:, [0, 2, 3, 5]], mot.joint[:, [0, 2, 3, 5]])
    # independent of the grid: trimesh's exact distances to the tibia mesh, at extension and deep flexion
    pq = trimesh.proximity.ProximityQuery(knee.meshes["tibia"])
    exact = []
    for i in (0, 4):
        T_tibia_from_femur = np.linalg.inv(relative_pose(*seated.joint[i], side=knee.side))
        exact.append([-pq.signed_distance(pts[c] @ T_tibia_from_femur[:3, :3].T + T_tibia_from_femur[:3, 3]).max()
                      for c in ("medial", "lateral")])
    assert np.abs(np.subtract(*exact)).max() < 0.4           # mm: the gaps at 0 and at peak flexion agree
