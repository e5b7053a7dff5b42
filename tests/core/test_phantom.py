"""Built-in phantom: geometry, volume/mesh consistency, motion, radiographs, written trial."""
from __future__ import annotations

import csv
import tomllib

import cv2
import numpy as np
import pytest
import trimesh
from scipy.ndimage import map_coordinates

from core.geometry.camera import Camera
from core.errors import OutputExistsError
from core.io.tra import read_tra
from core.io.trial import load_trial, problems
from core.knee.kinematics import joint_from_relative_pose
from core.phantom import (BONES, SURFACE_HU, KneeShape, make_knee, make_motion, make_setup, relative_pose,
                          simulate_radiograph, walker_internal_rotation_deg, write_phantom)
from core.phantom.motion import rotx, roty, rotz
from core.geometry.transforms import invert, rotation_angle_deg

VOX = 1.0


@pytest.fixture(scope="module")
def knee():
    return make_knee(KneeShape(), VOX)


def _hu_at(vol, pts):
    ijk = vol.model_to_voxel(pts).T
    return map_coordinates(vol.voxels_hu, ijk, order=1, mode="nearest")


@pytest.mark.parametrize("bone", BONES)
def test_mesh_closed_and_on_the_volume_surface(knee, bone):
    mesh, vol = knee.meshes[bone], knee.volumes[bone]
    assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
    assert len(mesh.split(only_watertight=False)) == 1          # tibia + fibula: one body
    v, n = mesh.vertices, mesh.vertex_normals
    h_in = _hu_at(vol, v - 0.8 * VOX * n)
    h_out = _hu_at(vol, v + 0.8 * VOX * n)
    h_on = _hu_at(vol, v)
    assert np.mean(h_in > SURFACE_HU) > 0.97 and np.mean(h_out < SURFACE_HU) > 0.97
    assert abs(np.median(h_on) - SURFACE_HU) < 150.0
    # voxels well inside the mesh are bone, well outside are air
    rng = np.random.default_rng(1)
    ijk = rng.integers(0, np.array(vol.shape), size=(150, 3))
    pts = vol.voxel_to_model(ijk)
    d = knee.sdf(bone, pts)
    far = np.abs(d) > 1.5 * VOX
    inside = mesh.contains(pts[far])
    hu = vol.voxels_hu[tuple(ijk[far].T)]
    assert inside.sum() > 10 and (~inside).sum() > 10
    assert np.all(hu[inside] > -100.0) and np.all(hu[~inside] == -1000.0)     # bone (marrow ~40 HU) / air
    assert np.array_equal(inside, d[far] < 0)


@pytest.mark.parametrize("bone", BONES)
def test_volume_intensities_and_tight_crop(knee, bone):
    vol = knee.volumes[bone]
    hu = vol.voxels_hu
    inside_idx = np.argwhere(hu > SURFACE_HU)
    lo, hi = inside_idx.min(0), inside_idx.max(0)
    assert np.all(lo <= 5) and np.all(np.array(hu.shape) - 1 - hi <= 5)       # a few voxels margin
    for face in (hu[0], hu[-1], hu[:, 0], hu[:, -1], hu[:, :, 0], hu[:, :, -1]):
        assert np.all(face == -1000.0)
    assert np.allclose(vol.spacing_mm, VOX)
    pts = vol.voxel_to_model(np.argwhere(np.ones(hu.shape, bool))[::7])
    d = knee.sdf(bone, pts)
    h = hu.reshape(-1)[::7]
    cort = h[(d < -0.5) & (d > -1.0)]                    # inside the 1.5 mm shell
    deep = h[d < -6.0]
    assert 1150 < np.median(cort) < 1400
    assert np.percentile(deep, 90) < 600 and np.std(deep) > 20      # textured cancellous / marrow
    canc = h[(d < -6.0) & (h > 150)]
    assert 200 < np.median(canc) < 400


def test_ligament_points_on_the_surface_and_anatomical(knee):
    assert set(knee.ligaments) == {"ACL", "PCL", "MCLd"}
    for name, (pf, pt) in knee.ligaments.items():
        for bone, p in (("femur", pf), ("tibia", pt)):
            _, dist, _ = trimesh.proximity.closest_point(knee.meshes[bone], p[None])
            assert dist[0] < 1.0, (name, bone, dist)
    acl_f, acl_t = knee.ligaments["ACL"]
    pcl_f, pcl_t = knee.ligaments["PCL"]
    mcl_f, mcl_t = knee.ligaments["MCLd"]
    sep = knee.shape.mm("condyle_separation_mm")
    # right knee: lateral = +z, anterior = +x, proximal = +y
    assert 0 < acl_f[2] < sep / 2 and acl_f[0] < 0            # lateral condyle, medial wall, posterior
    assert acl_t[0] > 0 and abs(acl_t[2]) < 8                 # anterior intercondylar
    assert -sep / 2 < pcl_f[2] < 0 and pcl_f[0] > acl_f[0]    # medial condyle lateral wall, anterior of ACL
    assert pcl_t[0] < -10 and pcl_t[1] < -5                   # posterior fossa, below the plateau
    assert mcl_f[2] < -sep / 2 - 10                           # medial epicondyle
    assert mcl_t[2] < -30 and -14 < mcl_t[1] < -6             # ~1 cm below the medial rim


def _fit_circle(xy):
    A = np.column_stack([2 * xy, np.ones(len(xy))])
    b = (xy ** 2).sum(1)
    c = np.linalg.lstsq(A, b, rcond=None)[0]
    return c[:2], np.sqrt(c[2] + c[:2] @ c[:2])


def _posterior_condyle_radii(k):
    sep = k.shape.mm("condyle_separation_mm")
    v = k.meshes["femur"].vertices
    out = {}
    for name, zc in (("medial", -sep / 2), ("lateral", sep / 2)):
        sel = (np.abs(v[:, 2] - zc) < 2.0) & (v[:, 0] < -8.0) & (np.abs(v[:, 1]) < 8.0)
        assert sel.sum() > 20
        out[name] = _fit_circle(v[sel][:, :2])
    return out


def test_shape_parameters_change_the_geometry():
    s = KneeShape(medial_condyle_radius_mm=24.0, lateral_condyle_radius_mm=19.0, tibia_shaft_length_mm=40.0)
    k = make_knee(s, VOX)
    fits = _posterior_condyle_radii(k)
    for name, r_true in (("medial", 24.0), ("lateral", 19.0)):
        centre, r = fits[name]
        assert abs(r - r_true) < 0.5, (name, r)
        assert np.linalg.norm(centre) < 0.5
        assert abs(k.geometry[f"{name}_condyle_radius_mm"] - r_true) < 1e-9
    # shorter tibial shaft -> shorter tibia mesh
    k0_len = 1.5 * 24.0 + 65.0
    tib_len = -k.meshes["tibia"].bounds[0, 1]
    assert abs(tib_len - (1.5 * 24.0 + 40.0)) < 1.5 and tib_len < k0_len - 20
    # scale multiplies the lengths
    big = make_knee(KneeShape(scale=1.1), 1.5)
    assert abs(big.geometry["medial_condyle_radius_mm"] - 1.1 * 21.5) < 1e-9


def test_random_shapes_reproducible_and_plausible():
    a, b, c = KneeShape.random(3), KneeShape.random(3), KneeShape.random(4)
    assert a == b and a != c
    for s in (KneeShape.random(i) for i in range(20)):
        assert s.medial_condyle_radius_mm > s.lateral_condyle_radius_mm
        assert s.medial_plateau_concavity_mm > s.lateral_plateau_concavity_mm
        assert 0.85 < s.scale < 1.15 and 15 < s.mm("lateral_condyle_radius_mm") < 27


def test_left_knee_is_the_mirror():
    r = make_knee(KneeShape(), 1.5, side="right")
    l_ = make_knee(KneeShape(), 1.5, side="left")
    br, bl = r.meshes["femur"].bounds, l_.meshes["femur"].bounds
    assert np.allclose(br[:, :2], bl[:, :2], atol=1e-6) and np.allclose(br[::-1, 2], -bl[:, 2], atol=1e-6)
    M = np.array([1, 1, -1.0])
    for name in r.ligaments:
        assert np.allclose(r.ligaments[name][0] * M, l_.ligaments[name][0], atol=1e-4)
    assert l_.meshes["tibia"].is_watertight and l_.meshes["tibia"].volume > 0
    assert all(np.allclose(T, np.eye(4)) for T in l_.anatomical_frames().values())


def test_motion_profile_coupling_and_construction():
    t = np.arange(31) / 30.0
    m = make_motion(t, profile="flexion", neutral_proximal_mm=-22.5)
    flex = m.column("flexion_deg")
    assert flex[0] == pytest.approx(0, abs=1e-9) and flex[-1] == pytest.approx(0, abs=1e-9)
    assert flex.max() == pytest.approx(70.0, abs=1e-6) and np.argmax(flex) == 15
    assert np.allclose(m.column("internal_rotation_deg"), walker_internal_rotation_deg(flex))
    assert walker_internal_rotation_deg(60.0) == pytest.approx(13.2)
    assert walker_internal_rotation_deg(30.0) == pytest.approx(0.5 * (6.3 + 10.5))
    assert 3.0 < m.column("anterior_mm").max() < 6.0
    assert np.abs(m.column("adduction_deg")).max() < 3.0
    # the relative pose is Rz(-flex) Rx(add) Ry(int) with the GS translation
    T = m.T_femur_from_tibia()
    for i in (0, 7, 15, 22):
        f, a, r, ant, prox, med = m.joint[i]
        R = rotz(-f) @ rotx(a) @ roty(r)
        assert np.allclose(T[i, :3, :3], R, atol=1e-12)
        e2 = rotz(-f)[:, 0]
        assert np.allclose(T[i, :3, 3], [0, 0, -med] + ant * e2 + prox * R[:, 1], atol=1e-12)
    # at 70 deg flexion the tibia's distal end points posteriorly and down
    assert T[15, 0, 1] > 0.9 and T[15, 1, 1] > 0.3
    lunge = make_motion(t, profile="lunge")
    assert lunge.column("internal_rotation_deg").max() > m.column("internal_rotation_deg").max() + 3
    assert lunge.column("anterior_mm").max() > m.column("anterior_mm").max() + 2


def test_motion_agrees_with_core_kinematics():
    t = np.arange(21) / 20.0
    for side in ("right", "left"):
        m = make_motion(t, profile="lunge", side=side)
        jc = joint_from_relative_pose(m.T_femur_from_tibia(), side).as_array()
        assert np.allclose(jc, m.joint, atol=1e-9)
        Tl = relative_pose(*m.joint[10], side=side)
        assert np.allclose(Tl, m.T_femur_from_tibia()[10], atol=1e-12)


def _silhouette(mesh, T, cam):
    uv = cam.project(trimesh.transform_points(mesh.vertices, T))
    tri = np.rint(uv[mesh.faces] * 8).astype(np.int32)          # 3 bits sub-pixel
    img = np.zeros(cam.shape, np.uint8)
    cv2.fillPoly(img, list(tri), 1, lineType=cv2.LINE_8, shift=3)
    return img.astype(bool)


def test_radiograph_bone_dark_on_bright_and_inside_the_silhouette(knee):
    setup = make_setup("ml", image_size_px=128)
    cam = setup.cameras[0]
    m = make_motion(np.arange(5) / 30.0)
    poses = {b: m.poses[b][2] for b in BONES}
    img = simulate_radiograph(knee, poses, cam, np.random.default_rng(0))
    assert img.shape == (128, 128) and img.dtype == np.uint8
    sil = np.zeros(cam.shape, bool)
    for b in BONES:
        sil |= _silhouette(knee.meshes[b], poses[b], cam)
    yy, xx = np.mgrid[0:128, 0:128]
    fov = np.hypot(xx - 63.5, yy - 63.5) < 0.45 * 128
    assert img[sil & fov].mean() + 30 < img[~sil & fov].mean()
    assert img[~fov & (np.hypot(xx - 63.5, yy - 63.5) > 0.5 * 128)].max() == 0     # black outside the II
    # darkening caused by the bones lies inside the (slightly dilated) projected mesh silhouette
    kw = dict(noise=False)
    with_b = simulate_radiograph(knee, poses, cam, np.random.default_rng(1), **kw).astype(float)
    from core.phantom.xray import line_integrals
    p_bone = line_integrals(knee, poses, cam, np.random.default_rng(1), supersample=1, soft_tissue=False)
    dark = p_bone > 0.05
    sil_d = cv2.dilate(sil.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert dark.sum() > 500 and np.mean(sil_d[dark]) > 0.99
    assert np.mean(dark[sil]) > 0.9
    assert with_b[sil & fov].mean() < with_b[~sil & fov].mean()


def test_camera_setups():
    ml = make_setup("ml", image_size_px=512)
    (c,) = ml.cameras
    d = np.linalg.norm(c.source_world_mm)
    assert 1000 <= d <= 1200 and abs(c.source_world_mm[2]) > 0.99 * d           # along the ML axis
    fov_mm = c.width_px * d / c.focal_length_px[0]
    assert 220 <= fov_mm <= 260
    uv = c.project(np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 10.0, 0.0]]))
    assert uv[1, 0] > uv[0, 0] and uv[2, 1] < uv[0, 1]                          # anterior right, up is up
    bi = make_setup("biplane")
    il = make_setup("interleaved", frame_rate_hz=30.0)
    ang = np.degrees(np.arccos(bi.cameras[0].optical_axis_world @ bi.cameras[1].optical_axis_world))
    assert 60 <= ang <= 90
    assert bi.first_frame_time_s == [0.0, 0.0]
    assert il.first_frame_time_s[1] == pytest.approx(0.5 / 30.0)


def _read_csv(p):
    with open(p, newline="") as fh:
        return list(csv.DictReader(fh))


def test_write_phantom_trial_truth_and_init(tmp_path):
    out = tmp_path / "ph"
    res = write_phantom(out, views="interleaved", n_frames=3, seed=5, image_size_px=64, voxel_size_mm=1.5,
                        init_offset_mm=3.0, init_offset_deg=3.0)
    n = 6                                                     # interleaved: 2 instants per frame period
    for rel in ("trial/trial.toml", "trial/calibration/cam1.txt", "trial/calibration/cam2.txt",
                "trial/radiographs/cam1/frame_0002.png", "trial/radiographs/cam2/frame_0000.png",
                "trial/volumes/femur.nii.gz", "trial/volumes/tibia.nii.gz", "trial/models/femur.stl",
                "trial/models/tibia.stl", "truth/femur.tra", "truth/tibia.tra", "truth/kinematics.csv",
                "truth/ligaments.csv", "truth/shape.toml", "init/femur.tra", "init/tibia.tra"):
        assert (out / rel).is_file(), rel
    img = cv2.imread(str(out / "trial/radiographs/cam2/frame_0001.png"), cv2.IMREAD_UNCHANGED)
    assert img.shape == (64, 64) and img.dtype == np.uint8
    kin = _read_csv(out / "truth/kinematics.csv")
    assert len(kin) == n and list(kin[0]) == ["index", "time_s", "flexion_deg", "adduction_deg",
                                              "internal_rotation_deg", "anterior_mm", "proximal_mm", "medial_mm"]
    assert float(kin[1]["time_s"]) == pytest.approx(0.5 / 30.0)
    lig = _read_csv(out / "truth/ligaments.csv")
    assert len(lig) == 6 and {r["bone"] for r in lig} == {"femur", "tibia"}
    shape = tomllib.loads((out / "truth/shape.toml").read_text())
    assert shape["shape"]["medial_condyle_radius_mm"] == 21.5
    assert shape["geometry"]["medial_condyle_centre_mm"][2] < 0
    for b in BONES:
        truth = read_tra(out / f"truth/{b}.tra")
        init = read_tra(out / f"init/{b}.tra", n_instants=n)
        assert truth.shape == (n, 4, 4) and np.all(np.isfinite(truth))
        assert np.all(np.isfinite(init[0])) and np.all(np.isnan(init[1:]))
        D = init[0] @ invert(truth[0])
        assert rotation_angle_deg(D) == pytest.approx(3.0, abs=1e-6)
        A = res.T_model_from_acs[b]  # the trial's model frame is the shared CT frame
        c_model = A[:3, :3] @ res.knee.volumes[b].centre_model_mm() + A[:3, 3]
        c = truth[0][:3, :3] @ c_model + truth[0][:3, 3]
        c_init = init[0][:3, :3] @ c_model + init[0][:3, 3]
        assert np.linalg.norm(c_init - c) == pytest.approx(3.0, abs=1e-6)
    # the written relative pose reproduces the written kinematics
    Tf, Tt = read_tra(out / "truth/femur.tra"), read_tra(out / "truth/tibia.tra")
    Af, At = res.T_model_from_acs["femur"], res.T_model_from_acs["tibia"]
    rel = invert(Af) @ invert(Tf[3]) @ Tt[3] @ At  # tibia ACS in femur ACS
    # both bones share one CT frame: their ACS differ by the extended (zero) joint pose
    from core.phantom.motion import relative_pose
    from core.phantom.shapes import neutral_proximal_mm
    ext = relative_pose(0, 0, 0, 0, neutral_proximal_mm(res.knee.shape), 0)
    assert np.allclose(invert(Af) @ At, ext, atol=1e-9)
    assert not np.allclose(Af, np.eye(4))
    assert np.allclose(rel[:3, :3], rotz(-float(kin[3]["flexion_deg"])) @ rotx(float(kin[3]["adduction_deg"]))
                       @ roty(float(kin[3]["internal_rotation_deg"])), atol=1e-5)
    # a non-empty folder is refused; overwrite replaces
    with pytest.raises(OutputExistsError):
        write_phantom(out, views="ml", n_frames=2, image_size_px=32, voxel_size_mm=2.0)
    write_phantom(out, views="ml", n_frames=2, image_size_px=32, voxel_size_mm=2.0, overwrite=True)
    assert sorted(p.name for p in (out / "trial/radiographs/cam1").iterdir()) == ["frame_0000.png",
                                                                                   "frame_0001.png"]
    # the written trial loads
    tr = load_trial(res.trial_toml)
    assert tr.camera_names == ["cam1"] and len(tr.frames("cam1")) == 2
    assert tr.timeline().n_instants == 2
    cam: Camera = tr.camera("cam1")
    assert (cam.width_px, cam.height_px) == (32, 32)
    assert problems(tr) == []


def test_write_phantom_interleaved_loads(tmp_path):
    res = write_phantom(tmp_path / "p", views="interleaved", n_frames=3, image_size_px=48, voxel_size_mm=2.0)
    tr = load_trial(res.trial_toml)
    tl = tr.timeline()
    assert tl.n_instants == 6 and tl.kind == "interleaved"
    assert all(len(tr.frames(c)) == 3 for c in tr.camera_names)
    assert tr.load_volume("femur").shape == res.knee.volumes["femur"].shape
    vol = tr.load_volume("tibia")
    assert np.allclose(vol.T_model_from_voxel,
                       res.T_model_from_acs["tibia"] @ res.knee.volumes["tibia"].T_model_from_voxel, atol=1e-4)


def test_cli_phantom(tmp_path, capsys):
    from app.cli import main
    out = tmp_path / "c"
    assert main(["phantom", str(out), "--views", "biplane", "--frames", "2", "--size", "32",
                 "--voxel", "2.0", "--seed", "1"]) == 0
    text = capsys.readouterr().out
    assert "trial.toml" in text and "biplane" in text
    assert main(["phantom", str(out), "--frames", "2", "--size", "32", "--voxel", "2.0"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out) in err[0]


@pytest.mark.parametrize("side", ["right", "left"])
def test_seated_contact_keeps_both_compartment_gaps(side):
    """Seating solves proximal translation and adduction so both condyles keep their extension gap."""
    from core.phantom import neutral_proximal_mm
    from core.phantom.contact import compartment_gaps_mm, seat_condyles

    shape = KneeShape()
    knee_s = make_knee(shape, 1.2, side=side, seed=5)
    m = make_motion(np.linspace(0.0, 1.0, 9), profile="lunge", side=side,
                    neutral_proximal_mm=neutral_proximal_mm(shape))
    s = seat_condyles(m, knee_s)
    g_planted = np.array([compartment_gaps_mm(knee_s, relative_pose(*j, side=side)) for j in m.joint])
    g_seated = np.array([compartment_gaps_mm(knee_s, relative_pose(*j, side=side)) for j in s.joint])
    # the prescribed lunge lifts the lateral condyle by more than 1 mm at deep flexion ...
    assert np.ptp(g_planted[:, 1]) > 1.0
    # ... the seated one keeps both gaps at their value at instant 0 (to 0.01 mm)
    assert np.allclose(g_seated, g_seated[0], atol=0.01), g_seated
    # flexion, internal rotation, anterior and medial translation are kept; tibia poses follow the joint
    assert np.allclose(s.joint[:, [0, 2, 3, 5]], m.joint[:, [0, 2, 3, 5]])
    assert np.abs(s.joint[:, 1]).max() < np.abs(m.joint[:, 1]).max()
    for i in (0, 4, 8):
        T_ft = np.linalg.inv(s.T_world_from_femur[i]) @ s.T_world_from_tibia[i]
        assert np.allclose(T_ft, relative_pose(*s.joint[i], side=side), atol=1e-9)


def test_write_phantom_seated_contact(tmp_path):
    from core.errors import InputError
    from core.phantom import write_phantom

    common = dict(views="ml", n_frames=4, image_size_px=32, voxel_size_mm=2.0, motion="lunge")
    a = write_phantom(tmp_path / "a", **common)
    b = write_phantom(tmp_path / "b", contact="seated", **common)
    # same flexion profile; the seated truth has its own adduction and proximal translation
    assert np.allclose(a.motion.joint[:, 0], b.motion.joint[:, 0])
    assert not np.allclose(a.motion.joint[:, 1], b.motion.joint[:, 1])
    rows = list(csv.DictReader(open(tmp_path / "b" / "truth" / "kinematics.csv")))
    assert np.allclose([float(r["adduction_deg"]) for r in rows], b.motion.joint[:, 1], atol=1e-5)
    with pytest.raises(InputError, match="contact"):
        write_phantom(tmp_path / "c", contact="floating", **common)
