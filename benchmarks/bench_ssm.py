"""SSM benchmark: model statistics and leave-one-subject-out reconstruction from 1-3 static pairs.

Data: ``../shared/data/staple_knees`` (9 knees of 4 persons, msk-STAPLE, CC BY-NC 4.0; read
here, never copied). For every held-out knee (``--knees``) and bone:

1. the shape model is built without the knee's subject (left knees mirrored; TLEM2's CT and MRI
   segmentations are one subject; ``--gpa similarity`` (default): size a separate parameter);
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
vertex error, and RMS point-to-surface distance, of each held-out shape's best model fit) and
specificity, per bone, for rigid and for similarity GPA; and per reconstruction the "model's
best fit" of the true bone (its projection on the held-out model: the floor any reconstruction
with that model meets).

``--track-cli`` (right knees): a biplane phantom trial of the held-out knee's real bones
(``core.phantom.write_phantom``; 6 frames over the first 12 % of the flexion profile: 0-9.5 deg,
steps <= 3.3 deg, so the true bone tracks every instant) tracked by ``kneetrack track --method
single`` twice, with the true bones and with the 2-pair SSM bones (pseudo-CT + mesh written by
``write_reconstruction``). Printed per bone: (i) the mTRE of each tracking against the truth (the
SSM pose carried to the true bone by its best rigid fit, surface ICP), the shape floor (the SSM
mesh at that best fit: RMS point-to-surface distance to the true mesh) and the SSM ACS (from its
carried landmarks, and the automatic ACS of its mesh) against the true bone's ACS; (ii) the
tibiofemoral MAD between the two runs, each in its own bones' ACS, in one shared ACS (the pose
error alone) and the ACS difference alone (the true-bone poses in the two ACS).

    python benchmarks/bench_ssm.py --knees all --pairs 1,2,3
    python benchmarks/bench_ssm.py --knees MC22_r,TLEM2_CT_r,JIA_MRI_r,ICL_MRI_r --pairs 2 --no-stats --track-cli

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
from core.ssm.build import corresponded_shape, model_from_shapes, subject_of, training_meshes  # noqa: E402
from core.ssm.correspondence import _kabsch, rigid_icp  # noqa: E402
from core.ssm.model import compactness, generalisation_loso, specificity, template_bone  # noqa: E402
from core.ssm.reconstruct import ReconOptions, StaticPair, reconstruct  # noqa: E402

CORR_VERSION = "cpd3"   # bump when the correspondence (template, CPD settings) changes
ANGLES = {1: (0.0,), 2: (0.0, 45.0), 3: (0.0, 30.0, 60.0)}
SIZE_PX = 256


def corresponded(bone: str, cache: Path, data_dir: Path, tb):
    """name -> (vertices (V, 3), cut mesh) for every staple mesh of the bone (cached)."""
    files = sorted(data_dir.glob(f"*_{bone}_*.stl"))
    # a cache per template and correspondence version: stale correspondences are never reused
    cache = cache / f"{bone}_{len(tb.mesh.vertices)}v_{CORR_VERSION}"
    cache.mkdir(parents=True, exist_ok=True)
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


def loso_surface(bone, shapes, subjects, names, corr, tb, scale):
    """LOSO: RMS point-to-surface distance (mm) of each held-out shape's best model fit to its true (cut) surface."""
    from core.ssm.model import fit_shape
    out = []
    for s in sorted(set(subjects)):
        keep = [i for i, t in enumerate(subjects) if t != s]
        m = model_from_shapes(bone, [shapes[i] for i in keep], tb, landmarks=False, scale=scale)
        for i in (i for i, t in enumerate(subjects) if t == s):
            approx, _ = fit_shape(m, shapes[i])
            out.append(surface_rms_after_icp(approx, m.faces, corr[names[i]][1], np.eye(4), icp=False))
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


def surface_rms_after_icp(verts, faces, true_mesh, T_init, icp=True):
    """Symmetric RMS point-to-surface distance (mm) after rigid ICP from ``T_init`` (true frame <- verts)."""
    import trimesh
    T = rigid_icp(verts, true_mesh, T_init, max_iterations=30)[0] if icp else np.asarray(T_init, float)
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


def track_cli_compare(knee: str, recons: dict, work: Path, data_dir: Path, *, n_frames: int = 6, size_px: int = 256,
                      preset: str | None = None, motion_fraction: float = 0.12, reuse_tracking: bool = False) -> dict:
    """Track a phantom trial of ``knee``'s real bones through ``kneetrack track``: once with the true
    bones (the phantom's CT-like volumes and meshes), once with the SSM bones (their pseudo-CT and
    mesh written by :func:`core.ssm.static_trial.write_reconstruction`, ``[[bones]]`` pointing at
    them); same images, same initial guesses (the SSM bone's guess = the true guess composed with
    the SSM bone's surface-ICP placement on the true bone).

    The motion: the first ``motion_fraction`` of the phantom's flexion profile over ``n_frames``
    instants (defaults 6 / 0.12: 0-9.5 deg of flexion, at most 3.3 deg between instants, so the
    true bone tracks every instant; 4 frames over 0.2 had a 12.6 deg last step that both runs lost).

    ``recons``: bone -> (ShapeModel, ReconResult, pairs, T_subject_from_model (4, 4) the SSM
    bone's placement on the true bone (surface ICP), cut true mesh (subject frame)). Right knees
    only (the phantom's model frame is then the staple mesh frame = the subject frame).

    Returns a dict with, per bone: the mTRE (mm, over the true bone's vertices the SSM covers) of
    SSM vs true tracking and of each vs the truth (the SSM pose carried to the true bone through
    its ICP placement), the shape floor (RMS / mean point-to-surface distance of the SSM mesh at
    its best rigid fit to the true mesh: the part of the shape error no pose removes), the
    placement ambiguity (mTRE between the ICP placement and the vertex-correspondence placement),
    and the SSM ACS (from its carried landmarks) against the true ACS (``acs_difference``); and
    the tibiofemoral agreement tables (MAD ...): ``kin_same_frames`` (both runs in the true ACS:
    the pose error alone), ``kin_own_frames`` (each run in its own bone's ACS: the SSM run in the
    SSM landmarks' ACS, the true run in the true ACS: what a user sees), ``kin_acs_only`` (the
    true-bone run's poses in the SSM ACS vs in the true ACS: the ACS difference alone),
    ``kin_true_vs_truth``, ``kin_ssm_own_vs_truth`` and ``kin_auto_frames`` (each run's
    kinematics.csv, kneetrack's automatic frames of each mesh).
    """
    import shutil
    import subprocess
    import trimesh
    from benchmarks.realknees import anatomical_frames
    from core.analysis.evaluation import acs_difference, agreement_table, kinematics_same_frames
    from core.io.kinematics_csv import read_kinematics_csv
    from core.io.tra import read_tra, write_tra
    from core.knee.anatomy import femur_acs, frames_from_landmarks, tibia_acs
    from core.knee.kinematics import JC_NAMES, grood_suntay
    from core.ssm.static_trial import write_reconstruction

    if KNEES[knee][1] != "right":
        raise SystemExit(f"--track-cli: right knees only ({knee})")
    from benchmarks.realknees import _generator_digest
    from core.phantom import write_phantom
    label = f"{knee}_biplane_flexion_f{n_frames}_{size_px}px_frac{motion_fraction:g}_{_generator_digest()}"
    d = work / "phantoms" / label
    if not (d / "complete").is_file():
        write_phantom(d, bones_dir=data_dir / KNEES[knee][0], side="right", views="biplane", motion="flexion",
                      realism=1.0, n_frames=n_frames, image_size_px=size_px, seed=0, voxel_size_mm=0.8,
                      motion_fraction=motion_fraction, overwrite=True)
        (d / "complete").write_text("")
    trial_dir = d / "trial"
    n = len(read_tra(d / "truth" / "femur.tra"))
    ssm_trial = work / f"{label}_ssm_trial"
    if ssm_trial.exists():
        shutil.rmtree(ssm_trial)
    shutil.copytree(trial_dir, ssm_trial, ignore=shutil.ignore_patterns("volumes", "models"))
    init_true, init_ssm = d / "init", work / f"{label}_ssm_init"
    init_ssm.mkdir(parents=True, exist_ok=True)
    T_true_from_ssm = {}
    entries = []
    for b in BONES_TF:
        model, res, pairs, T_sub_from_model = recons[b][:4]
        P = write_reconstruction(ssm_trial / "ssm", b, model, res, pairs, n_instants=len(pairs), overwrite=True)
        entries.append(f'[[bones]]\nname = "{b}"\nvolume = "ssm/{P["volume"].name}"\nmesh = "ssm/{P["mesh"].name}"\n')
        T_true_from_ssm[b] = T_sub_from_model
        Ti = read_tra(init_true / f"{b}.tra", n_instants=n)
        write_tra(init_ssm / f"{b}.tra", Ti @ T_sub_from_model, overwrite=True)
    text = (trial_dir / "trial.toml").read_text()
    text = text[:text.index("[[bones]]")] if "[[bones]]" in text else text
    (ssm_trial / "trial.toml").write_text(text.rstrip() + "\n\n" + "\n".join(entries))
    runs = {}
    for kind, trial, init in (("true", trial_dir, init_true), ("ssm", ssm_trial, init_ssm)):
        out = work / f"{label}_track_{kind}"
        if reuse_tracking and (out / "run.json").is_file() and all((out / f"{b}.tra").is_file() for b in BONES_TF):
            runs[kind] = (out, float("nan"))        # an earlier run of the same trial (--reuse-tracking)
            continue
        cmd = [sys.executable, "-m", "app.cli", "track", str(trial / "trial.toml"), "--method", "single",
               "--init", str(init), "--out", str(out), "--force", "--quiet"] + (["--preset", preset] if preset else [])
        t0 = time.perf_counter()
        r = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
        if r.returncode != 0:
            raise SystemExit(f"kneetrack track ({kind}) failed: {r.stderr.strip()[-400:]}")
        runs[kind] = (out, time.perf_counter() - t0)
    truth = {b: read_tra(d / "truth" / f"{b}.tra", n_instants=n) for b in BONES_TF}
    est_true = {b: read_tra(runs["true"][0] / f"{b}.tra", n_instants=n) for b in BONES_TF}
    est_ssm_raw = {b: read_tra(runs["ssm"][0] / f"{b}.tra", n_instants=n) for b in BONES_TF}   # world <- SSM model
    # the SSM-tracked poses expressed for the true bone's frame (through the SSM bone's placement on it)
    est_ssm = {b: est_ssm_raw[b] @ np.linalg.inv(T_true_from_ssm[b]) for b in BONES_TF}
    acs = anatomical_frames(d)                      # true ACS, subject (= phantom model) frame
    acs_ssm = {}                                    # SSM ACS from its carried landmarks, SSM model frame
    acs_auto = {}                                   # automatic ACS of the SSM mesh, SSM model frame
    out = {"phantom": str(d), "instants": n, "track_s": {k: v[1] for k, v in runs.items()},
           "max_flexion_step_deg": float(np.max(np.abs(np.diff(grood_suntay(truth["femur"], truth["tibia"],
                                                                             acs["femur"], acs["tibia"],
                                                                             "right").as_array()[:, 0]))))}
    for b in BONES_TF:
        model, res, _pairs, T_sub_from_model, cut = recons[b][:5]
        pts = np.asarray(cut.vertices)        # the true bone's region the SSM covers (subject frame)

        def mtre(Ta, Tb, pts=pts):
            return np.array([np.linalg.norm((pts @ A[:3, :3].T + A[:3, 3]) - (pts @ B[:3, :3].T + B[:3, 3]),
                                            axis=1).mean() for A, B in zip(Ta, Tb)])
        # shape floor: the SSM mesh at its best rigid fit (ICP) on the true mesh, point-to-surface both ways
        V = res.vertices_model_mm @ T_sub_from_model[:3, :3].T + T_sub_from_model[:3, 3]
        _, d1, _ = trimesh.proximity.closest_point(cut, V)
        _, d2, _ = trimesh.proximity.closest_point(trimesh.Trimesh(V, res.faces, process=False),
                                                   cut.sample(4000, seed=0))
        dd = np.r_[d1, d2]
        # placement ambiguity: ICP placement vs the rigid fit of corresponded vertices (SSM vertex i on the
        # true bone's corresponded vertex i, from the correspondence cache) -- two "true poses" of the SSM bone
        T_corr = _kabsch(res.vertices_model_mm, recons[b][5]) if len(recons[b]) > 5 else None
        lm = model.landmarks_mm(res.vertices_model_mm)
        acs_ssm[b] = frames_from_landmarks(b, lm, "right")
        # the automatic ACS of the SSM mesh (what kneetrack computes for any mesh without --landmarks)
        acs_auto[b] = (femur_acs if b == "femur" else tibia_acs)(
            trimesh.Trimesh(res.vertices_model_mm, res.faces, process=False), "right")
        # the carried landmarks on the true bone's own correspondence: the carriage error without the shape error
        acs_carried_true = (frames_from_landmarks(b, model.landmarks_mm(recons[b][5]), "right")
                            if len(recons[b]) > 5 else None)
        out[b] = {"mtre_ssm_vs_true_mm": mtre(est_ssm[b], est_true[b]),
                  "mtre_true_vs_truth_mm": mtre(est_true[b], truth[b]),
                  "mtre_ssm_vs_truth_mm": mtre(est_ssm[b], truth[b]),
                  "floor_rms_mm": float(np.sqrt(np.mean(dd ** 2))), "floor_mean_mm": float(dd.mean()),
                  "placement_mtre_mm": (float(mtre([T_sub_from_model], [T_corr], pts=res.vertices_model_mm)[0])
                                        if T_corr is not None else float("nan")),    # over the SSM's own vertices
                  "acs_diff": acs_difference(T_sub_from_model @ acs_ssm[b], acs[b]),
                  "acs_diff_auto": acs_difference(T_sub_from_model @ acs_auto[b], acs[b]),
                  "acs_diff_carried_on_true": (acs_difference(acs_carried_true, acs[b]) if acs_carried_true is not None
                                               else None)}
    acs_ssm_in_true = {b: T_true_from_ssm[b] @ acs_ssm[b] for b in BONES_TF}

    def gs(poses, frames):
        j = np.atleast_2d(grood_suntay(poses["femur"], poses["tibia"], frames["femur"], frames["tibia"],
                                       "right").as_array())
        return {k: j[:, i] for i, k in enumerate(JC_NAMES)}
    out["kin_same_frames"] = kinematics_same_frames(est_ssm, est_true, acs["femur"], acs["tibia"], "right")
    out["kin_own_frames"] = agreement_table(gs(est_ssm_raw, acs_ssm), gs(est_true, acs))
    out["kin_acs_only"] = agreement_table(gs(est_true, acs_ssm_in_true), gs(est_true, acs))
    out["kin_own_auto"] = agreement_table(gs(est_ssm_raw, acs_auto), gs(est_true, acs))
    out["kin_acs_only_auto"] = agreement_table(gs(est_true, {b: T_true_from_ssm[b] @ acs_auto[b] for b in BONES_TF}),
                                               gs(est_true, acs))
    out["kin_true_vs_truth"] = kinematics_same_frames(est_true, truth, acs["femur"], acs["tibia"], "right")
    out["kin_ssm_own_vs_truth"] = agreement_table(gs(est_ssm_raw, acs_ssm), gs(truth, acs))
    ka = read_kinematics_csv(runs["ssm"][0] / "kinematics.csv").values
    kb = read_kinematics_csv(runs["true"][0] / "kinematics.csv").values
    out["kin_auto_frames"] = agreement_table({k: ka[:, i] for i, k in enumerate(JC_NAMES)},
                                             {k: kb[:, i] for i, k in enumerate(JC_NAMES)})
    return out


def _kin_line(tab: dict) -> str:
    rot = [k for k in tab if k.endswith("_deg")]
    tr = [k for k in tab if k.endswith("_mm")]
    return (f"MAD rotations max {max(tab[k]['MAD'] for k in rot):.2f} deg ("
            + ", ".join(f"{k.split('_')[0]} {tab[k]['MAD']:.2f}" for k in rot)
            + f"), translations max {max(tab[k]['MAD'] for k in tr):.2f} mm ("
            + ", ".join(f"{k.split('_')[0]} {tab[k]['MAD']:.2f}" for k in tr) + ")")


BONES_TF = ("femur", "tibia")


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
    ap.add_argument("--gpa", default="similarity", choices=["rigid", "similarity"],
                    help="GPA of the held-out models: similarity (size a separate fitted parameter) or rigid")
    ap.add_argument("--shape-prior", type=float, default=0.0,
                    help="ReconOptions.shape_prior (Gaussian prior on the coefficients; 0 = none)")
    ap.add_argument("--stats-only", action="store_true")
    ap.add_argument("--no-stats", action="store_true", help="skip the model statistics")
    ap.add_argument("--track", action="store_true",
                    help="after each 2-pair reconstruction, register the SSM bone and the true bone to 4 new "
                         "biplane frames and report the mTRE between the two")
    ap.add_argument("--track-cli", action="store_true",
                    help="after the 2-pair reconstructions of both bones of a (right) knee, track a 4-frame biplane "
                         "phantom trial of its real bones with `kneetrack track` twice: SSM bones vs true bones")
    ap.add_argument("--track-frames", type=int, default=6)
    ap.add_argument("--track-fraction", type=float, default=0.12,
                    help="fraction of the phantom's flexion profile the tracked trial spans (0.12 over 6 frames: "
                         "0-9.5 deg, steps <= 3.3 deg)")
    ap.add_argument("--track-preset", default=None, choices=[None, "quick", "normal", "thorough"])
    ap.add_argument("--reuse-tracking", action="store_true",
                    help="--track-cli: reuse the tracking outputs already in --work (same phantom label)")
    ap.add_argument("--work", default="/tmp/ssm_bench_work", help="phantom / tracking work folder")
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
    print(f"data: {data} (msk-STAPLE staple_knees, 9 knees of 4 persons, left knees mirrored)")
    for ln in machine_lines():
        print(ln)
    rows, tracks = [], []
    recons = {}
    for bone in bones:
        tb = template_bone(bone)
        corr = corresponded(bone, cache, data, tb)
        names = list(corr)
        shapes = [corr[n][0] for n in names]
        subjects = [subject_of(n) for n in names]
        V0 = np.asarray(tb.mesh.vertices)
        print(f"\n## {bone}: {len(shapes)} shapes, {len(V0)} vertices; "
              f"CPD residual median {np.median([corr[n][2] for n in names]):.2f} mm")
        for gpa_kind in (() if a.no_stats else ("rigid", "similarity")):
            sc = gpa_kind == "similarity"
            full = model_from_shapes(bone, shapes, tb, landmarks=False, scale=sc)
            c = compactness(full)
            gen = generalisation_loso(bone, shapes, subjects, tb.mesh.faces, V0, scale=sc)
            g = [e for v in gen.values() for e in v]
            gs = loso_surface(bone, shapes, subjects, names, corr, tb, sc)
            print(f"### GPA {gpa_kind}{' (size a separate parameter, SD %.1f %%)' % (100 * full.size_sd) if sc else ''}: "
                  f"{full.n_modes} modes")
            print("compactness (variance explained by 1 / 5 / 10 / 20 modes): "
                  + " / ".join(f"{100 * c[k]:.1f}%" for k in (1, 5, 10, 20)) + f" (at most {full.n_modes} modes exist)")
            print(f"generalisation (LOSO, all modes of the reduced model): RMS vertex error median {np.median(g):.2f} mm, "
                  f"range {min(g):.2f}-{max(g):.2f} mm; RMS point-to-surface median {np.median(gs):.2f} mm, "
                  f"range {min(gs):.2f}-{max(gs):.2f} mm over {len(g)} held-out shapes")
            held = [n for sj in sorted(set(subjects)) for n, t in zip(names, subjects) if t == sj]
            print("  per held-out shape (vertex / point-to-surface RMS, mm): "
                  + ", ".join(f"{n} {e:.2f} / {es:.2f}" for n, e, es in zip(held, g, gs)))
            print(f"specificity (200 random instances): {specificity(full, shapes):.2f} mm")
        if a.stats_only:
            continue
        for knee in knees:
            prefix, side = KNEES[knee]
            name = f"{prefix}{bone}_{side[0]}"
            subj = subject_of(name)
            keep = [i for i, s in enumerate(subjects) if s != subj]
            # the held-out model carries the template's landmarks (the SSM bone's ACS, --track-cli)
            model = model_from_shapes(bone, [shapes[i] for i in keep], tb, names=[names[i] for i in keep],
                                      scale=a.gpa == "similarity")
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
                                                                             image_px=a.image_px,
                                                                             shape_prior=a.shape_prior))
                T_subject_from_world = np.linalg.inv(T_world_from_subject)
                rms = surface_rms_after_icp(res.vertices_model_mm, res.faces, cut,
                                            T_subject_from_world @ res.T_world_from_model)
                rms_mean = surface_rms_after_icp(model.mean_mm, model.faces, cut, T_subject_from_model)
                rows.append((bone, knee, n, rms, rms_mean, res.time_s, res.n_evals, tri, fit, floor))
                if a.track_cli and n == 2:
                    T_sub_from_model, _ = rigid_icp(res.vertices_model_mm, cut,
                                                    T_subject_from_world @ res.T_world_from_model, max_iterations=30)
                    recons[(knee, bone)] = (model, res, pairs, T_sub_from_model, cut, v_true)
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
    if rows:
        print("\nper knee, RMS after ICP (mm) for " + " / ".join(map(str, npairs)) + " pairs (model floor):")
        for knee in knees:
            parts = []
            for bone in bones:
                r = sorted((x for x in rows if x[0] == bone and x[1] == knee), key=lambda x: x[2])
                if r:
                    parts.append(f"{bone} " + " / ".join(f"{x[3]:.2f}" for x in r) + f" ({r[0][9]:.2f})")
            print(f"  {knee}: " + "; ".join(parts))
    if a.track_cli:
        print("\n## tracking through `kneetrack track` (method single, biplane phantom of the held-out knee's "
              f"real bones, {a.track_frames} frames over {100 * a.track_fraction:g} % of the flexion profile, 256 px, "
              "realism 1): SSM bones (2 pairs) vs true bones")
        summary = []
        for knee in knees:
            if not all((knee, b) in recons for b in BONES_TF):
                continue
            r = track_cli_compare(knee, {b: recons[(knee, b)] for b in BONES_TF}, Path(a.work), data,
                                  n_frames=a.track_frames, preset=a.track_preset, motion_fraction=a.track_fraction,
                                  reuse_tracking=a.reuse_tracking)
            summary.append((knee, r))
            print(f"{knee}: {r['instants']} instants, largest flexion step {r['max_flexion_step_deg']:.1f} deg")
            for b in BONES_TF:
                x = r[b]
                ad = x["acs_diff"]
                print(f"{knee} {b}: (i) mTRE vs the truth per instant: true bone "
                      + " ".join(f"{v:.2f}" for v in x['mtre_true_vs_truth_mm'])
                      + " mm; SSM bone " + " ".join(f"{v:.2f}" for v in x['mtre_ssm_vs_truth_mm'])
                      + f" mm (median {np.median(x['mtre_ssm_vs_truth_mm']):.2f}); SSM vs true-bone tracking median "
                      f"{np.median(x['mtre_ssm_vs_true_mm']):.2f} mm (max {np.max(x['mtre_ssm_vs_true_mm']):.2f}); "
                      f"shape floor (SSM mesh at its best rigid fit on the true mesh) RMS {x['floor_rms_mm']:.2f} / "
                      f"mean {x['floor_mean_mm']:.2f} mm; placement ambiguity (surface ICP vs vertex correspondence) "
                      f"{x['placement_mtre_mm']:.2f} mm")
                au, ct = x["acs_diff_auto"], x["acs_diff_carried_on_true"]
                print(f"{knee} {b}: SSM ACS (carried landmarks) vs true ACS: {ad['angle_deg']:.2f} deg "
                      f"(x {ad['x_axis_deg']:.2f}, y {ad['y_axis_deg']:.2f}, z {ad['z_axis_deg']:.2f}), origin "
                      f"{ad['origin_mm']:.2f} mm (" + ", ".join(f"{v:.2f}" for v in ad['origin_ref_mm']) + "); "
                      f"automatic ACS of the SSM mesh vs true ACS: {au['angle_deg']:.2f} deg, {au['origin_mm']:.2f} mm"
                      + (f"; the landmarks carried on the true bone's own correspondence: {ct['angle_deg']:.2f} deg, "
                         f"{ct['origin_mm']:.2f} mm" if ct else ""))
            print(f"{knee} (ii) tibiofemoral SSM vs true-bone tracking, each bone's own ACS: {_kin_line(r['kin_own_frames'])}")
            print(f"{knee}      same (true) ACS for both = pose error only: {_kin_line(r['kin_same_frames'])}")
            print(f"{knee}      ACS difference only (true-bone poses, SSM ACS vs true ACS): {_kin_line(r['kin_acs_only'])}")
            print(f"{knee}      SSM run in the automatic ACS of the SSM mesh vs true run in the true ACS: {_kin_line(r['kin_own_auto'])}")
            print(f"{knee}      ACS difference only, automatic ACS of the SSM mesh: {_kin_line(r['kin_acs_only_auto'])}")
            print(f"{knee}      kneetrack's automatic frames of each mesh (kinematics.csv): {_kin_line(r['kin_auto_frames'])}")
            print(f"{knee}      true-bone tracking vs the truth: {_kin_line(r['kin_true_vs_truth'])}")
            print(f"{knee}      SSM tracking (own ACS) vs the truth: {_kin_line(r['kin_ssm_own_vs_truth'])}")
            print(f"{knee}: tracking took {r['track_s']['true']:.0f} s (true) / {r['track_s']['ssm']:.0f} s (SSM); "
                  f"phantom {r['phantom']}", flush=True)
        if summary:
            def mx(tab, unit):
                return max(v["MAD"] for k, v in tab.items() if k.endswith(unit))
            def acs_s(d):
                return f"{d['angle_deg']:.1f} / {d['origin_mm']:.1f}" if d else "-"
            print("\n| knee | bone | mTRE true vs truth (mm) | mTRE SSM vs truth (mm) | SSM vs true tracking (mm) | "
                  "shape floor RMS (mm) | ACS diff, carried landmarks (deg / mm) | same, on the true bone's "
                  "correspondence | automatic ACS of the SSM mesh |")
            print("|---|---|---|---|---|---|---|---|---|")
            for knee, r in summary:
                for b in BONES_TF:
                    x = r[b]
                    print(f"| {knee} | {b} | {np.median(x['mtre_true_vs_truth_mm']):.2f} | "
                          f"{np.median(x['mtre_ssm_vs_truth_mm']):.2f} | {np.median(x['mtre_ssm_vs_true_mm']):.2f} | "
                          f"{x['floor_rms_mm']:.2f} | {acs_s(x['acs_diff'])} | {acs_s(x['acs_diff_carried_on_true'])} | "
                          f"{acs_s(x['acs_diff_auto'])} |")
            cols = ("kin_same_frames", "kin_own_frames", "kin_acs_only", "kin_own_auto", "kin_acs_only_auto",
                    "kin_true_vs_truth")
            print("\nmax MAD over the 3 rotations (deg) / 3 translations (mm), SSM vs true-bone tracking:")
            print("| knee | same (true) ACS: pose only | own ACS, carried landmarks | ACS only (carried) | "
                  "own ACS, automatic | ACS only (automatic) | true bone vs truth |")
            print("|---|---|---|---|---|---|---|")
            for knee, r in summary:
                print(f"| {knee} | " + " | ".join(f"{mx(r[k], '_deg'):.2f} / {mx(r[k], '_mm'):.2f}" for k in cols) + " |")
            for k, what in (("kin_same_frames", "same ACS (pose only)"), ("kin_own_frames", "own ACS, carried"),
                            ("kin_acs_only", "ACS only, carried"), ("kin_own_auto", "own ACS, automatic"),
                            ("kin_acs_only_auto", "ACS only, automatic")):
                print(f"median over {len(summary)} knees of the max MAD, {what}: "
                      f"{np.median([mx(r[k], '_deg') for _, r in summary]):.2f} deg / "
                      f"{np.median([mx(r[k], '_mm') for _, r in summary]):.2f} mm")
    la = __import__("os").getloadavg()
    print(f"\nload average at the end: {la[0]:.2f} / {la[1]:.2f} / {la[2]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
