"""Shape model: PCA of a population with known modes, CPD, GPA, landmarks, model file, bad input."""
from __future__ import annotations

import numpy as np
import pytest
import trimesh

from core.errors import InputError
from core.ssm.build import subject_of, training_meshes
from core.ssm.correspondence import cpd_nonrigid, rigid_icp
from core.ssm.model import (build_model, compactness, fit_shape, gpa, landmark_weights, load_model,
                            prepare_bone_mesh, save_model, side_from_name, specificity)


def _rot(rv):
    from scipy.spatial.transform import Rotation
    return Rotation.from_rotvec(rv).as_matrix()


def _population(n=30, seed=0, size_sd=0.0):
    """Shapes = base + 3 planted orthogonal modes (SD 4, 2, 1 mm), each in a random rigid pose.

    ``size_sd`` > 0: each shape also scaled by ``exp(N(0, size_sd))`` about its centroid (the
    planted modes are then also orthogonal to a change of size, which similarity GPA removes).
    """
    rng = np.random.default_rng(seed)
    base = trimesh.creation.icosphere(2, 30.0)
    V = base.vertices * [1.0, 1.6, 0.8]
    # planted modes orthonormal and orthogonal to the 6 infinitesimal rigid motions of the base
    # (a mode's rigid part is indistinguishable from pose, GPA removes it)
    c0 = V - V.mean(0)
    rigid = [np.tile(e, (len(V), 1)).reshape(-1) for e in np.eye(3)]
    rigid += [np.cross(e, c0).reshape(-1) for e in np.eye(3)]
    if size_sd > 0:
        rigid.append(c0.reshape(-1))
    Rq, _ = np.linalg.qr(np.array(rigid).T)
    G = rng.standard_normal((V.size, 3))
    G -= Rq @ (Rq.T @ G)
    Q, _ = np.linalg.qr(G)
    modes = Q.T                                   # (3, 3V) orthonormal
    sds = np.array([4.0, 2.0, 1.0])
    coef = rng.standard_normal((n, 3))
    coef -= coef.mean(0)
    shapes, aligned = [], []
    sizes = np.exp(rng.normal(0.0, size_sd, n)) if size_sd > 0 else np.ones(n)
    for c, f in zip(coef, sizes):
        x = (V.reshape(-1) + (c * sds) @ modes).reshape(-1, 3)
        aligned.append(x)
        R = _rot(rng.normal(0, 0.3, 3))
        xc = x.mean(0)
        shapes.append((xc + f * (x - xc)) @ R.T + rng.normal(0, 20, 3))
    if size_sd > 0:
        return base, V, modes, sds, coef, shapes, np.array(aligned), sizes
    return base, V, modes, sds, coef, shapes, np.array(aligned)


def test_pca_recovers_planted_modes():
    base, V, modes, sds, coef, shapes, _ = _population()
    m = build_model("femur", shapes, base.faces, [], np.zeros((0, len(V))), V, max_modes=10)
    # only the 3 planted modes carry variance (the rigid poses were removed by GPA)
    assert m.n_modes >= 3
    var = m.variances_mm2
    assert var[3:].sum() < 1e-6 * var[:3].sum() if m.n_modes > 3 else True
    # each recovered direction spans the planted ones: |cos| with its subspace ~ 1
    proj = m.modes[:3] @ modes.T                  # (3, 3)
    assert np.allclose(np.linalg.svd(proj, compute_uv=False), 1.0, atol=5e-3)
    # variances match the sample variances of the planted coefficients within 2 %
    planted = np.sort(np.linalg.eigvalsh(np.cov((coef * sds).T)))[::-1]
    assert np.allclose(var[:3], planted, rtol=0.02)
    c = compactness(m, ks=(1, 3, 20))
    assert c[3] == pytest.approx(1.0, abs=1e-6) and c[20] == pytest.approx(1.0, abs=1e-6)
    assert 0.5 < c[1] < 1.0


def test_gpa_removes_rigid_poses_and_fit_shape_projects():
    base, V, modes, sds, coef, shapes, aligned = _population(n=10, seed=1)
    A = gpa(shapes, V)
    # GPA output equals the planted shapes up to one common rigid motion (here: none, mean aligned to V)
    err = np.sqrt(((A - aligned) ** 2).sum(-1).mean())
    assert err < 0.05
    m = build_model("femur", shapes, base.faces, [], np.zeros((0, len(V))), V)
    approx, b = fit_shape(m, shapes[0])
    assert np.sqrt(((approx - shapes[0]) ** 2).sum(1).mean()) < 1e-3
    assert specificity(m, shapes, n_samples=20) > 0


def test_similarity_gpa_separates_size():
    """Planted sizes (SD 6 %) on top of 3 planted modes: similarity GPA puts the size in ``size_sd``
    and leaves the modes (and their variances) as planted; rigid GPA needs an extra mode for it."""
    base, V, modes, sds, coef, shapes, aligned, sizes = _population(n=30, seed=2, size_sd=0.06)
    m = build_model("femur", shapes, base.faces, [], np.zeros((0, len(V))), V, max_modes=10, scale=True)
    planted_sd = float(np.std(np.log(sizes / np.exp(np.log(sizes).mean())), ddof=1))
    assert m.size_sd == pytest.approx(planted_sd, rel=0.03)
    proj = m.modes[:3] @ modes.T
    assert np.allclose(np.linalg.svd(proj, compute_uv=False), 1.0, atol=5e-3)
    assert m.variances_mm2[3:].sum() < 1e-3 * m.variances_mm2[:3].sum()
    # the mean keeps real mm: its centroid size is the training set's mean centroid size
    cs = [np.sqrt(((x - x.mean(0)) ** 2).sum(1).mean()) for x in shapes]
    mc = np.sqrt(((m.mean_mm - m.mean_mm.mean(0)) ** 2).sum(1).mean())
    assert mc == pytest.approx(np.mean(cs), rel=1e-3)
    # the fit has the size free: a held-out-like scaled shape is represented exactly
    approx, _ = fit_shape(m, shapes[0])
    assert np.sqrt(((approx - shapes[0]) ** 2).sum(1).mean()) < 1e-3
    # rigid GPA: the size is variance of its own (a 4th mode carries it)
    r = build_model("femur", shapes, base.faces, [], np.zeros((0, len(V))), V, max_modes=10, scale=False)
    assert r.size_sd == 0.0 and r.variances_mm2[3] > 0.05 * r.variances_mm2[2]


def test_correspondence_keeps_vertices_on_their_anatomical_points():
    """The template corresponded onto a copy of its own (full-resolution, differently triangulated)
    bone, rigidly moved: every vertex lands near its planted image (CPD does not slide the
    vertices along the surface; with CPD's default initial width they slid 17 mm RMS)."""
    from core.knee.template import load_template
    from core.ssm.correspondence import correspond
    from core.ssm.model import template_bone

    tb = template_bone("tibia", face_count=1000)
    full = prepare_bone_mesh(load_template("right").tibia_mesh, "tibia")
    T = np.eye(4)
    T[:3, :3] = _rot([0.1, -0.2, 0.15])
    T[:3, 3] = [12.0, -30.0, 7.0]
    target = full.copy()
    target.apply_transform(T)
    T_init = np.eye(4)
    T_init[:3, :3] = _rot([0.1, -0.2, 0.15]) @ _rot([0.03, 0.0, -0.03])
    T_init[:3, 3] = T[:3, 3] + [2.0, -1.0, 1.5]
    res = correspond(tb.mesh, target, T_init, tb.long_axis)
    planted = np.asarray(tb.mesh.vertices) @ T[:3, :3].T + T[:3, 3]
    err = np.linalg.norm(res.vertices_mm - planted, axis=1)
    assert res.rms_cpd_mm < 0.4
    assert np.sqrt((err ** 2).mean()) < 1.0, np.sqrt((err ** 2).mean())
    assert np.percentile(err, 95) < 2.0


def test_landmark_weights_follow_rigid_motion():
    base = trimesh.creation.icosphere(2, 30.0)
    V = np.asarray(base.vertices)
    pts = np.array([[0, 0, 31.0], [10.0, 5.0, 0.0], [0.0, 0.0, 80.0]])
    W = landmark_weights(V, pts)
    assert np.allclose(W @ V, pts, atol=1e-6)
    assert np.allclose(W.sum(1), 1.0)
    R = _rot([0.3, -0.2, 0.5])
    assert np.allclose(W @ (V @ R.T + [5, 6, 7]), pts @ R.T + [5, 6, 7], atol=1e-6)


def test_model_file_roundtrip(tmp_path):
    base, V, *_, shapes, _ = _population(n=6)
    W = landmark_weights(V, V[:2])
    m = build_model("tibia", shapes, base.faces, ["a", "ligament:ACL"], W, V, names=list("abcdef"))
    p = tmp_path / "m.npz"
    save_model(p, m)
    with pytest.raises(InputError, match="already exists"):
        save_model(p, m)
    r = load_model(p)
    assert r.bone == "tibia" and r.landmark_names == ["a", "ligament:ACL"]
    assert np.allclose(r.instance_mm([1.0, -0.5]), m.instance_mm([1.0, -0.5]))
    lm = r.landmarks_mm(r.mean_mm)
    assert set(lm) == {"a", "ligament:ACL"}
    bad = tmp_path / "bad.npz"
    np.savez(bad, x=np.zeros(3))
    with pytest.raises(InputError, match="not a kneetrack shape model"):
        load_model(bad)


def test_cpd_matches_pycpd_and_recovers_a_planted_deformation():
    pycpd = pytest.importorskip("pycpd")
    rng = np.random.default_rng(0)
    Y = np.asarray(trimesh.creation.icosphere(2, 20.0).vertices)           # 162 points
    # smooth planted deformation: bulge along x on the +z side
    X = Y + np.c_[3.0 * np.exp(-((Y[:, 2] - 20) / 15) ** 2), np.zeros(len(Y)), np.zeros(len(Y))]
    X = X + rng.normal(0, 0.05, X.shape)
    ours = cpd_nonrigid(Y, X, beta_frac=0.3, alpha=1.0, n_control=None, max_iterations=150, w=0.0)
    c = Y.mean(0)
    s = np.sqrt(((Y - c) ** 2).sum(1).mean())
    ref, _ = pycpd.DeformableRegistration(X=(X - c) / s, Y=(Y - c) / s, alpha=1.0, beta=0.3, w=0.0,
                                          max_iterations=150, tolerance=1e-6 / 1).register()
    ref = ref * s + c
    # same algorithm: same answer (to 0.05 mm); both recover the deformation (points to their partners)
    assert np.abs(ours - ref).max() < 0.05
    assert np.sqrt(((ours - X) ** 2).sum(1).mean()) < 0.3
    # the control-point variant stays close to the exact one
    fast = cpd_nonrigid(Y, X, beta_frac=0.3, alpha=1.0, n_control=80, max_iterations=150, w=0.0)
    assert np.sqrt(((fast - X) ** 2).sum(1).mean()) < 0.4


def test_rigid_icp_recovers_planted_pose():
    m = trimesh.creation.icosphere(3, 25.0)
    m.apply_scale([1.0, 1.8, 0.7])
    T = np.eye(4)
    T[:3, :3] = _rot([0.05, -0.08, 0.1])
    T[:3, 3] = [2.0, -3.0, 1.5]
    src = m.vertices @ np.linalg.inv(T)[:3, :3].T + np.linalg.inv(T)[:3, 3]
    Test, rms = rigid_icp(src, m, np.eye(4))
    assert rms < 0.5
    assert np.abs(Test[:3, 3] - T[:3, 3]).max() < 0.3


def test_bad_training_input(tmp_path):
    box = trimesh.creation.box((40, 40, 80))
    sph = trimesh.creation.icosphere(2, 30.0)
    open_box = trimesh.Trimesh(sph.vertices, sph.faces[3:], process=False)     # three triangles removed: a hole
    assert not open_box.is_watertight
    with pytest.raises(InputError, match="not closed"):
        prepare_bone_mesh(open_box, "open.stl")
    for name in ("knee_femur_r.stl", "knee_femur_l.stl", "other_femur.stl"):
        box.export(tmp_path / name)
    with pytest.raises(InputError, match="left and right meshes mixed; pass --mirror-left"):
        training_meshes([tmp_path / "knee_femur_r.stl", tmp_path / "knee_femur_l.stl"], bone="femur")
    with pytest.raises(InputError, match="side unknown"):
        training_meshes([tmp_path / "knee_femur_r.stl", tmp_path / "other_femur.stl"], bone="femur")
    open_box.export(tmp_path / "open_femur_r.stl")
    with pytest.raises(InputError, match="open_femur_r.stl: the bone surface is not closed"):
        training_meshes([tmp_path / "knee_femur_r.stl", tmp_path / "open_femur_r.stl"], bone="femur")
    ok = training_meshes([tmp_path / "knee_femur_r.stl", tmp_path / "knee_femur_l.stl"], bone="femur",
                         mirror_left=True)
    assert [t.side for t in ok] == ["right", "right"]
    assert side_from_name("TLEM2_CT_femur_l.stl") == "left" and subject_of("TLEM2_CT_femur_l.stl") == "TLEM2"
    assert subject_of("TLEM2_MRI_tibia_r") == "TLEM2"
