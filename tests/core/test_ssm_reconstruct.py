"""SSM reconstruction: a shape with planted coefficients is recovered from synthetic static pairs.

The truth images are rendered from the *voxelised* pseudo-CT of the planted shape by the
project's ray-marching DRR (not by the surface renderer the reconstruction scores with), plus
noise; the reconstruction starts from the mean shape at a pose 3 mm / 3 deg off.
"""
from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh

from core.geometry.transforms import perturb_about
from core.phantom.setups import look_at_camera
from core.render.drr import DrrBone, render_drr
from core.ssm.mesh_drr import render_mesh_drr
from core.ssm.model import build_model, template_bone
from core.ssm.pseudo_ct import pseudo_ct_from_mesh
from core.ssm.reconstruct import ReconOptions, StaticPair, reconstruct


def _synthetic_model(bone="femur", n=12, seed=0, scale=False, face_count=1200):
    """A model of the template bone with 4 known smooth deformation modes (mm); ``scale``:
    similarity GPA (the model has a separate size; the training shapes get sizes of SD 3 %)."""
    tb = template_bone(bone, face_count=face_count)
    V = np.asarray(tb.mesh.vertices)
    c = V.mean(0)
    q = (V - c) / 40.0
    fields = [q * [1, 0, 0], q * [0, 0, 1], np.c_[np.zeros(len(q)), q[:, 0] ** 2, np.zeros(len(q))],
              np.c_[q[:, 1] ** 2, np.zeros(len(q)), np.zeros(len(q))]]
    amps = np.array([4.0, 3.0, 2.5, 2.0])
    rng = np.random.default_rng(seed)
    shapes = [V + sum(a * z * f for a, z, f in zip(amps, rng.standard_normal(4), fields)) for _ in range(n)]
    if scale:
        shapes = [s.mean(0) + np.exp(rng.normal(0, 0.03)) * (s - s.mean(0)) for s in shapes]
    return build_model(bone, shapes, tb.mesh.faces, [], np.zeros((0, len(V))), V, max_modes=6, scale=scale), tb


def _cameras(size_px=128):
    target = np.array([0.0, 30.0, 0.0])
    cams = []
    for az in (0.0, 90.0):
        a = np.deg2rad(az)
        src = target + 1000.0 * np.array([np.sin(a), 0.05, np.cos(a)])
        cams.append(look_at_camera(src, target, image_size_px=size_px, fov_at_target_mm=160.0, name=f"cam{int(az)}"))
    return cams


def _truth_images(vertices, faces, T, cams, rng):
    vol = pseudo_ct_from_mesh(vertices, faces, voxel_size_mm=0.75)
    bone = DrrBone.from_volume(vol)
    out = []
    for cam in cams:
        d = render_drr([bone], [T], cam)
        img = np.exp(-d) + rng.normal(0, 0.01, d.shape)       # bone dark, like a radiograph
        out.append(img.astype(np.float32))
    return out


def test_pseudo_ct_drr_matches_surface_drr():
    """The surface DRR (scoring) equals the ray-marched DRR of the 0.5 mm voxelised pseudo-CT."""
    m = trimesh.creation.icosphere(4, 20.0)
    m.apply_scale([1.0, 1.5, 0.8])
    m.apply_translation([5.0, 30.0, -3.0])
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    cam = _cameras()[0]
    T = perturb_about(np.eye(4), [0, 0, 0, 20.0, 10.0, 0], v.mean(0))
    vol = pseudo_ct_from_mesh(v, f)
    assert vol.voxels_hu.max() == 700.0 and vol.voxels_hu.min() == -1000.0
    assert np.allclose(np.linalg.norm(vol.T_model_from_voxel[:3, :3], axis=0), 0.5)
    inside_mm3 = (vol.voxels_hu > 0).sum() * 0.125
    assert inside_mm3 == pytest.approx(m.volume, rel=0.01)
    a = render_drr([DrrBone.from_volume(vol)], [T], cam)
    b = render_mesh_drr(v, f, T, cam)
    # same line integrals: total within 1 %, mean absolute pixel difference < 3 % of the peak
    assert b.sum() == pytest.approx(a.sum(), rel=0.01)
    assert np.abs(a - b)[a > 0].mean() < 0.03 * a.max()


@pytest.mark.slow
def test_planted_coefficients_and_size_recovered_from_two_pairs():
    """A model with a separate size (similarity GPA); the truth is an instance with planted
    coefficients, 5 % larger than the model's mean size."""
    # the default template resolution (1,200 faces), shared with the other tests here: one remesh per session
    model, _ = _synthetic_model(scale=True)
    assert 0.01 < model.size_sd < 0.06
    rng = np.random.default_rng(3)
    b_true = np.zeros(model.n_modes)
    b_true[:2] = [1.5, -1.0]
    size_true = 1.05
    v0 = model.instance_mm(b_true)
    c = model.mean_mm.mean(0)
    v_true = c + size_true * (v0 - c)
    cams = _cameras()
    T_true = np.eye(4)
    pairs = []
    for k, yaw in enumerate((0.0, 40.0)):
        Tp = perturb_about(np.eye(4), [0, 0, 0, 0, yaw, 0], [0.0, 30.0, 0.0])
        pairs.append(StaticPair(cams, _truth_images(v_true, model.faces, Tp @ T_true, cams, rng), Tp, f"p{k}"))
    T_init = perturb_about(T_true, [3.0, -2.0, 2.0, 3.0, -2.0, 2.0], v_true.mean(0))
    t0 = time.perf_counter()
    res = reconstruct(model, pairs, T_init, options=ReconOptions(image_px=112, phase1_evals=1000, phase2_evals=60,
                                                                  search_mm=6, search_deg=6))
    dt = time.perf_counter() - t0
    P = res.vertices_model_mm @ res.T_world_from_model[:3, :3].T + res.T_world_from_model[:3, 3]
    rms = float(np.sqrt(((P - v_true) ** 2).sum(1).mean()))
    rms0 = float(np.sqrt(((model.mean_mm - v_true) ** 2).sum(1).mean()))
    # the mean shape is > 3 mm off; the reconstruction (pose + size + shape) within 0.8 mm RMS per vertex
    assert rms0 > 3.0
    assert rms < 0.8, (rms, res.size_factor, res.coefficients_sd[:4], dt)
    # the size: the reconstruction's centroid size is the truth's within 0.5 % (the planted stretch
    # modes change the size too, so the size factor alone is not the planted 1.05), and the size
    # parameter was used
    def cs(X):
        return float(np.sqrt(((X - X.mean(0)) ** 2).sum(1).mean()))
    assert cs(P) == pytest.approx(cs(v_true), rel=0.005), (cs(P), cs(v_true))
    assert res.size_factor > 1.02, res.size_factor
    # the largest mode individually (smaller ones trade off against pose, size and each other)
    assert res.coefficients_sd[0] == pytest.approx(b_true[0], abs=0.35), res.coefficients_sd[:4]
    print(f'rms {rms:.3f} mm (mean shape {rms0:.2f}), size {res.size_factor:.4f}, {res.n_evals} evals, {dt:.1f} s')


def test_ga_and_cancel_paths():
    """The papers' GA runs both phases within its budget; a set cancel token stops after the first generation."""
    from core.cancel import CancelToken

    model, _ = _synthetic_model()
    rng = np.random.default_rng(5)
    cams = _cameras(size_px=64)
    v = model.instance_mm([1.0])
    pairs = [StaticPair(cams, _truth_images(v, model.faces, np.eye(4), cams, rng))]
    T_init = perturb_about(np.eye(4), [2.0, 0, 0, 0, 2.0, 0], v.mean(0))
    opts = ReconOptions(optimizer="ga", image_px=64, phase1_evals=100, phase2_evals=50, popsize=20)
    seen = []
    res = reconstruct(model, pairs, T_init, options=opts, progress=seen.append)
    assert res.n_evals <= 150 and len(res.phase_costs) == 1 + (model.n_modes > 10)
    assert res.cost <= res.phase_costs[0] + 1e-9 and seen and seen[-1].n_evals <= res.n_evals
    tok = CancelToken()
    tok.cancel()
    res2 = reconstruct(model, pairs, T_init, options=opts, cancel=tok)
    assert res2.cancelled and res2.n_evals <= 20
