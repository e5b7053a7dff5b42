"""SSM benchmark: model statistics and leave-one-subject-out reconstruction from 1-3 static pairs.

Data: ``../shared/data/staple_knees`` (9 knees of 7 subjects, msk-STAPLE, CC BY-NC 4.0; read
here, never copied). For every held-out knee (``--knees``) and bone:

1. the shape model is built without the knee's subject (left knees mirrored; TLEM2's CT and MRI
   segmentations are one subject);
2. its static pairs are synthesised: the subject's real bone (cut to the template's extent, as
   the training shapes) made into a CT-like volume (cortical shell, textured cancellous bone:
   ``core.phantom.mesh_knee.ct_volume_from_mesh``, 0.6 mm), rendered by the ray-marching DRR
   through two orthogonal cameras (256 px, 1 m source distance) with six lead beads (analytic
   spheres of 1 mm radius) and noise; the limb is rotated about the vertical axis between pairs
   as in the paper (0 deg; 0 / 45 deg; 0 / 30 / 60 deg);
3. the beads are detected and triangulated, the pairs co-registered from them (not from the truth);
4. the bone is reconstructed (two phases, CMA-ES) from the mean shape at a pose 3 mm / 3 deg off
   the truth; reported: RMS point-to-surface distance of the reconstruction to the true surface
   after rigid ICP (the paper's measure), and seconds per reconstruction.

Also printed: compactness (variance explained by 1, 5, 10, 20 modes), generalisation (LOSO RMS
vertex error of each held-out shape's best model fit) and specificity, per bone.

    python benchmarks/bench_ssm.py --knees ICL_MRI_r,MC22_r --pairs 1,2,3 --cache /tmp/ssm_cache

Correspondences (~1 min per mesh on a loaded 2-core machine) are cached in ``--cache``.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from benchmarks.realknees import KNEES, STAPLE_DIR, machine_lines, parse_knees  # noqa: E402
from core.geometry.transforms import perturb_about  # noqa: E402
from core.geometry.volume import Volume  # noqa: E402
from core.io.meshes import read_mesh, write_mesh  # noqa: E402
from core.phantom.mesh_knee import ct_volume_from_mesh  # noqa: E402
from core.phantom.setups import look_at_camera  # noqa: E402
from core.render.drr import DrrBone, render_drr  # noqa: E402
from core.ssm.beads import co_register, detect_beads, pair_beads  # noqa: E402
from core.ssm.build import corresponded_shape, subject_of, training_meshes  # noqa: E402
from core.ssm.correspondence import _kabsch, rigid_icp  # noqa: E402
from core.ssm.model import (build_model, compactness, generalisation_loso, landmark_weights,  # noqa: E402
                            specificity, template_bone)
from core.ssm.reconstruct import ReconOptions, StaticPair, reconstruct  # noqa: E402

ANGLES = {1: (0.0,), 2: (0.0, 45.0), 3: (0.0, 30.0, 60.0)}
SIZE_PX = 256


def corresponded(bone: str, cache: Path, data_dir: Path, tb):
    """name -> (vertices (V, 3), cut mesh) for every staple mesh of the bone (cached)."""
    files = sorted(data_dir.glob(f"*_{bone}_*.stl"))
    out = {}
    for tm in training_meshes(files, mirror_left=True, bone=bone):
        f = cache / f"{tm.name}.npz"
        if not f.exists():
            v, res = corresponded_shape(tm, bone, tb)
            np.savez(f, vertices_mm=v, rms_cpd_mm=res.rms_cpd_mm, T=res.T_target_from_template)
            write_mesh(cache / f"{tm.name}_cut.stl", res.cut_target, overwrite=True)
        z = np.load(f)
        out[tm.name] = (np.asarray(z["vertices_mm"]), read_mesh(cache / f"{tm.name}_cut.stl"), float(z["rms_cpd_mm"]))
    return out


def cameras():
    t = np.zeros(3)
    return [look_at_camera(t + 1000.0 * np.array([np.sin(np.deg2rad(a)), 0.03, np.cos(np.deg2rad(a))]), t,
                           image_size_px=SIZE_PX, fov_at_target_mm=200.0, name=f"cam{i + 1}")
            for i, a in enumerate((0.0, 90.0))]


def bead_layer(cam, pts_world, shape, radius_mm=1.0, ss=3):
    """Line integrals (H, W) of lead spheres (mu 3 /mm) at ``pts_world``, analytic, supersampled."""
    H, W = shape
    v, u = np.mgrid[0:H * ss, 0:W * ss]
    uu, vv = (u + 0.5) / ss - 0.5, (v + 0.5) / ss - 0.5
    L = np.zeros((H * ss, W * ss))
    for p in pts_world:
        (pu, pv), = cam.project(p[None])
        r_px = radius_mm * cam.K[0, 0] / cam.to_cam(p[None])[0, 2]
        rho2 = ((uu - pu) ** 2 + (vv - pv) ** 2) / r_px ** 2
        L += 3.0 * 2.0 * radius_mm * np.sqrt(np.clip(1.0 - rho2, 0.0, None))
    return L.reshape(H, ss, W, ss).mean((1, 3))


def synth_pairs(cut_mesh, bone: str, n_pairs: int, rng, T_world_from_subject):
    """Static pairs of the true bone (subject frame) + beads fixed to it; returns pairs and truth motions."""
    from core.knee.anatomy import femur_acs, tibia_acs
    acs = (femur_acs if bone == "femur" else tibia_acs)(cut_mesh, "right")
    hu, A, _, _ = ct_volume_from_mesh([cut_mesh], 0.6, rng, T_mesh_from_acs=acs, bone=bone)
    drr_bone = DrrBone.from_volume(Volume(hu, A))
    c = cut_mesh.vertices.mean(0)
    beads = c + np.array([[40, 25, 30], [-38, 20, 28], [35, -30, -32], [-30, -35, -34], [8, 45, 40],
                          [42, 0, -30]], float)
    cams = cameras()
    pairs, motions = [], []
    for a in ANGLES[n_pairs]:
        Tm = perturb_about(np.eye(4), [0, 0, 0, 0, a, 0], np.zeros(3))     # limb rotation about world y
        T = Tm @ T_world_from_subject
        imgs = []
        for cam in cams:
            L = render_drr([drr_bone], [T], cam) + bead_layer(cam, beads @ T[:3, :3].T + T[:3, 3], cam.shape)
            I = np.exp(-0.5 * L) + rng.normal(0, 0.01, L.shape)
            imgs.append(np.clip(I, 0, None).astype(np.float32))
        pairs.append(StaticPair(cams, imgs, np.eye(4), f"{a:.0f}deg"))
        motions.append(Tm)
    pbs = [pair_beads(cams, [detect_beads(im) for im in p.images], name=p.name) for p in pairs]
    Ts, fit = co_register(pbs) if n_pairs > 1 else ([np.eye(4)], [0.0])
    for p, T in zip(pairs, Ts):
        p.T_pair_from_ref = T
    tri = float(np.sqrt(np.mean(np.concatenate([b.residuals_mm for b in pbs]) ** 2)))
    return pairs, motions, tri, max(fit)


def surface_rms_after_icp(verts, faces, true_mesh, T_init):
    """Symmetric RMS point-to-surface distance (mm) after rigid ICP from ``T_init`` (true frame <- verts)."""
    import trimesh
    T, _ = rigid_icp(verts, true_mesh, T_init, max_iterations=30)
    P = verts @ T[:3, :3].T + T[:3, 3]
    _, d, _ = trimesh.proximity.closest_point(true_mesh, P)
    rec = trimesh.Trimesh(P, faces, process=False)
    q = true_mesh.sample(4000, seed=0) if hasattr(true_mesh, "sample") else true_mesh.vertices
    _, d2, _ = trimesh.proximity.closest_point(rec, q)
    return float(np.sqrt(np.mean(np.r_[d, d2] ** 2)))


def track_compare(res, model_faces, cut, bone, T_world_from_subject, rng, *, n_frames=4, evals=400, image_px=128):
    """Register the SSM bone and the true bone (pose only) to new biplane frames of the true bone.

    Frames: the true bone's CT-like DRR at ``n_frames`` poses (flexion-like rotations up to 40 deg
    about the world x axis, a few mm of translation); both models start 2 mm / 2 deg off the truth
    and are scored the same way (homogeneous-surface DRR, GC summed over both views, CMA-ES).
    Returns per-frame mTRE (mm) between the two results over the true bone's vertices, and the
    rotation (deg) / translation (mm, at the bone's centroid) differences.
    """
    import trimesh
    from core.knee.anatomy import femur_acs, tibia_acs
    from core.ssm.model import ShapeModel

    def fixed_model(v, f):
        return ShapeModel(bone, np.asarray(v, float), np.zeros((0, v.size)), np.zeros(0), np.asarray(f), [],
                          np.zeros((0, len(v))))

    acs = (femur_acs if bone == "femur" else tibia_acs)(cut, "right")
    hu, A, _, _ = ct_volume_from_mesh([cut], 0.6, rng, T_mesh_from_acs=acs, bone=bone)
    drr_bone = DrrBone.from_volume(Volume(hu, A))
    cams = cameras()
    # the SSM bone's frame in the subject frame (surface ICP, as the RMS figure)
    T_sub_from_ssm_guess = np.linalg.inv(T_world_from_subject) @ res.T_world_from_model
    T_sub_from_ssm, _ = rigid_icp(res.vertices_model_mm, cut, T_sub_from_ssm_guess, max_iterations=30)
    m_true = fixed_model(np.asarray(cut.vertices), np.asarray(cut.faces))
    m_ssm = fixed_model(res.vertices_model_mm, res.faces)
    out = []
    for k in range(n_frames):
        flex = 10.0 * (k + 1)
        Tm = perturb_about(np.eye(4), [1.0 * k, -0.5 * k, 0.5, flex, 3.0, 0.0], np.zeros(3))
        T = Tm @ T_world_from_subject
        imgs = [np.clip(np.exp(-0.5 * render_drr([drr_bone], [T], c)) + rng.normal(0, 0.01, c.shape), 0, None)
                .astype(np.float32) for c in cams]
        pair = [StaticPair(cams, imgs, np.eye(4), f"frame{k}")]
        off = [2.0, -2.0, 1.5, 2.0, -1.5, 2.0]
        opts = ReconOptions(phase1_evals=evals, image_px=image_px, search_mm=5, search_deg=5)
        c_world = T[:3, :3] @ np.asarray(cut.vertices).mean(0) + T[:3, 3]    # offsets about the bone's centroid
        rt = reconstruct(m_true, pair, perturb_about(T, off, c_world), options=opts)
        T_ssm0 = T @ T_sub_from_ssm
        rs = reconstruct(m_ssm, pair, perturb_about(T_ssm0, off, c_world), options=opts)
        Ta = rt.T_world_from_model                                  # world <- subject
        Tb = rs.T_world_from_model @ np.linalg.inv(T_sub_from_ssm)  # world <- subject, via the SSM bone
        P = np.asarray(cut.vertices)
        d = np.linalg.norm((P @ Ta[:3, :3].T + Ta[:3, 3]) - (P @ Tb[:3, :3].T + Tb[:3, 3]), axis=1)
        D = Tb @ np.linalg.inv(Ta)
        ang = float(np.degrees(np.arccos(np.clip((np.trace(D[:3, :3]) - 1) / 2, -1, 1))))
        c0 = Ta[:3, :3] @ P.mean(0) + Ta[:3, 3]
        tr = float(np.linalg.norm(D[:3, :3] @ c0 + D[:3, 3] - c0))
        te = np.linalg.norm((P @ Ta[:3, :3].T + Ta[:3, 3]) - (P @ T[:3, :3].T + T[:3, 3]), axis=1).mean()
        out.append((float(d.mean()), ang, tr, float(te)))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--knees", default="ICL_MRI_r", help="held-out knees (comma list or all)")
    ap.add_argument("--bones", default="femur,tibia")
    ap.add_argument("--pairs", default="1,2,3")
    ap.add_argument("--cache", default="/tmp/ssm_cache", help="correspondence cache folder")
    ap.add_argument("--data", default=str(STAPLE_DIR))
    ap.add_argument("--evals", type=int, default=1200, help="phase-1 evaluations")
    ap.add_argument("--image-px", type=int, default=128, help="image width the cost is computed at")
    ap.add_argument("--optimizer", default="cmaes", choices=["cmaes", "ga"])
    ap.add_argument("--stats-only", action="store_true")
    ap.add_argument("--track", action="store_true",
                    help="after each 2-pair reconstruction, register the SSM bone and the true bone to 4 new "
                         "biplane frames and report the mTRE between the two")
    a = ap.parse_args(argv)
    data = Path(a.data)
    if not data.is_dir():
        print(f"{data}: not found (the staple_knees data set)")
        return 2
    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    knees = parse_knees(a.knees)
    bones = [b for b in a.bones.split(",") if b]
    npairs = [int(x) for x in a.pairs.split(",")]
    print("# SSM benchmark (bench_ssm.py)")
    print(f"data: {data} (msk-STAPLE staple_knees, 9 knees / 7 subjects, left knees mirrored)")
    for ln in machine_lines():
        print(ln)
    rows, tracks = [], []
    for bone in bones:
        tb = template_bone(bone)
        corr = corresponded(bone, cache, data, tb)
        names = list(corr)
        shapes = [corr[n][0] for n in names]
        subjects = [subject_of(n) for n in names]
        V0 = np.asarray(tb.mesh.vertices)
        full = build_model(bone, shapes, tb.mesh.faces, [], np.zeros((0, len(V0))), V0)
        c = compactness(full)
        gen = generalisation_loso(bone, shapes, subjects, tb.mesh.faces, V0)
        g = [e for v in gen.values() for e in v]
        print(f"\n## {bone}: {len(shapes)} shapes, {full.n_vertices} vertices, {full.n_modes} modes; "
              f"CPD residual median {np.median([corr[n][2] for n in names]):.2f} mm")
        print("compactness (variance explained by 1 / 5 / 10 / 20 modes): "
              + " / ".join(f"{100 * c[k]:.1f}%" for k in (1, 5, 10, 20)) + f" (at most {full.n_modes} modes exist)")
        print(f"generalisation (LOSO, all modes of the reduced model): RMS vertex error median {np.median(g):.2f} mm, "
              f"range {min(g):.2f}-{max(g):.2f} mm over {len(g)} held-out shapes")
        print(f"specificity (200 random instances): {specificity(full, shapes):.2f} mm")
        if a.stats_only:
            continue
        for knee in knees:
            prefix, side = KNEES[knee]
            name = f"{prefix}{bone}_{side[0]}"
            subj = subject_of(name)
            keep = [i for i, s in enumerate(subjects) if s != subj]
            model = build_model(bone, [shapes[i] for i in keep], tb.mesh.faces, [], np.zeros((0, len(V0))), V0,
                                names=[names[i] for i in keep])
            v_true, cut, _ = corr[name]
            from core.ssm.model import fit_shape
            approx, _ = fit_shape(model, v_true)        # the model's best approximation of the true bone
            floor = surface_rms_after_icp(approx, model.faces, cut, np.eye(4))
            # truth: the subject's bone at the world origin; the mean shape's true pose from the correspondence
            T_world_from_subject = np.eye(4)
            T_world_from_subject[:3, 3] = -cut.vertices.mean(0)
            T_subject_from_model = _kabsch(model.mean_mm, v_true)
            T_true = T_world_from_subject @ T_subject_from_model
            for n in npairs:
                rng = np.random.default_rng(100 + n)
                pairs, motions, tri, fit = synth_pairs(cut, bone, n, rng, T_world_from_subject)
                T_init = perturb_about(T_true, [3.0, -3.0, 2.0, 3.0, -2.0, 3.0], T_true[:3, 3])
                res = reconstruct(model, pairs, T_init, options=ReconOptions(optimizer=a.optimizer,
                                                                             phase1_evals=a.evals,
                                                                             image_px=a.image_px))
                T_subject_from_world = np.linalg.inv(T_world_from_subject)
                rms = surface_rms_after_icp(res.vertices_model_mm, res.faces, cut,
                                            T_subject_from_world @ res.T_world_from_model)
                rms_mean = surface_rms_after_icp(model.mean_mm, model.faces, cut, T_subject_from_model)
                rows.append((bone, knee, n, rms, rms_mean, res.time_s, res.n_evals, tri, fit, floor))
                print(f"{bone} {knee} pairs={n}: RMS after ICP {rms:.2f} mm (mean shape {rms_mean:.2f} mm, "
                      f"model's best fit of the true bone {floor:.2f} mm); "
                      f"{res.time_s:.1f} s, {res.n_evals} evals; beads: triangulation {tri:.3f} mm, "
                      f"pair fit {fit:.3f} mm", flush=True)
                if a.track and n == 2:
                    tc = track_compare(res, model.faces, cut, bone, T_world_from_subject, np.random.default_rng(7),
                                       image_px=a.image_px)
                    tracks.append((bone, knee, tc))
                    print(f"  tracking, SSM bone vs true bone over {len(tc)} frames: mTRE median "
                          f"{np.median([t[0] for t in tc]):.2f} mm (max {max(t[0] for t in tc):.2f}), rotation "
                          f"{np.median([t[1] for t in tc]):.2f} deg, translation {np.median([t[2] for t in tc]):.2f} mm; "
                          f"true bone vs truth mTRE {np.median([t[3] for t in tc]):.2f} mm", flush=True)
    if rows:
        print("\n| bone | pairs | RMS after ICP, median (mm) | mean shape (mm) | model's best fit (mm) | s per bone (median) | knees |")
        print("|---|---|---|---|---|---|---|")
        for bone in bones:
            for n in npairs:
                r = [x for x in rows if x[0] == bone and x[2] == n]
                if r:
                    print(f"| {bone} | {n} | {np.median([x[3] for x in r]):.2f} | {np.median([x[4] for x in r]):.2f} | {np.median([x[9] for x in r]):.2f} | "
                          f"{np.median([x[5] for x in r]):.1f} | {', '.join(x[1] for x in r)} |")
    la = __import__("os").getloadavg()
    print(f"\nload average at the end: {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
