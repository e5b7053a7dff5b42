"""Training populations of the ligament-ratio model: knees in varied motions, phi = L3D / L2D per instant.

Two kinds of subjects, one code path (:func:`mesh_population`):

* **real-knee variants** (:func:`real_knee_variants`): the shipped real knee
  (``resources/real_knee``, Apache-2.0) scaled per subject (size and anisotropy
  from the spread of adult knees) with its ligament attachments jittered along
  the bone surface: the population of the shipped ``ratio_training.csv``
  (``benchmarks/make_knee_template.py``);
* **other mesh knees** (e.g. ``../shared/data/staple_knees``, never shipped) for
  leave-one-subject-out benchmarks (``benchmarks/bench_ratio_model.py``);
* :func:`phantom_population` keeps the procedural knees (analytic shapes) for tests.

Motions are the phantom's 'flexion' and 'lunge' profiles with per-trial variation
(:func:`varied_joint`), planted in Grood–Suntay coordinates about each knee's
CT pose. Test data: the run time never imports this module.
"""
from __future__ import annotations

import time

import numpy as np
import trimesh

from core.knee.kinematics import JointCoordinates, grood_suntay, relative_pose_from_joint
from core.knee.model import (
    build_knee_model,
    ligament_lengths_2d_mm,
    ligament_lengths_mm,
    load_template,
)
from core.knee.ratio_model import ratio_features
from core.phantom.motion import _profile, relative_pose
from core.phantom.shapes import KneeShape, make_knee, neutral_proximal_mm

__all__ = ["varied_joint", "phantom_population", "mesh_population", "real_knee_variants"]


def varied_joint(profile: str, n: int, neutral_mm: float, rng) -> np.ndarray:
    """(n, 6) Grood–Suntay values: the phantom's 'flexion'/'lunge' profile with per-trial variation.

    Amplitudes (flexion x0.8–1.15, adduction, internal rotation, anterior x0.5–1.5,
    proximal and medial x0.5–2) are scaled at random and smooth noise (three
    harmonics, vanishing at both ends) is added to every component.
    """
    s = np.linspace(0.0, 1.0, n)
    base = _profile(profile, s, neutral_mm)
    base[:, 4] -= neutral_mm
    k = np.array([rng.uniform(0.8, 1.15), rng.uniform(0.5, 1.5), rng.uniform(0.5, 1.5),
                  rng.uniform(0.5, 1.5), rng.uniform(0.5, 2.0), rng.uniform(0.5, 2.0)])
    out = base * k
    amp = np.array([1.5, 0.8, 2.0, 0.8, 0.4, 0.6])
    for c in range(6):
        ph = rng.uniform(0, 2 * np.pi, 3)
        out[:, c] += amp[c] * sum(np.sin((h + 1) * np.pi * s + ph[h]) / (h + 1) for h in range(3)) * np.sin(np.pi * s)
    out[:, 0] = np.maximum(out[:, 0], 0.0)
    out[:, 4] += neutral_mm
    return out


def _trials(model, side: str, jc_ct, rng, T_of_joint) -> list:
    """Two motions of one knee: ``T_of_joint(profile, rng)`` -> (N, 4, 4) T_femur_from_tibia."""
    trials = []
    for profile in ("flexion", "lunge"):
        T_femur_from_tibia = T_of_joint(profile, rng)
        eye = np.tile(np.eye(4), (len(T_femur_from_tibia), 1, 1))
        jc = grood_suntay(eye, T_femur_from_tibia, model.T_femur_from_facs, model.T_tibia_from_tacs, side)
        L3 = ligament_lengths_mm(model, T_femur_from_tibia)
        L2 = ligament_lengths_2d_mm(model, T_femur_from_tibia)
        trials.append(dict(profile=profile, T_femur_from_tibia=T_femur_from_tibia, jc=jc, L3=L3, L2=L2,
                           phi={n: L3[n] / L2[n] for n in model.names},
                           feats={n: ratio_features(model.phi_ct[n], jc, jc_ct) for n in model.names}))
    return trials


def phantom_population(n_subjects: int = 6, n_frames: int = 60, seed: int = 0, *,
                       voxel_size_mm: float = 1.5, side: str = "right", progress=None) -> list:
    """Procedural phantom subjects of different shapes with knee models and planted motions.

    Subject i has shape ``KneeShape.random(seed + 101 + i)``, a knee model built
    from its meshes (automatic ACS, endpoints transferred from the template) and
    two trials ('flexion', 'lunge', :func:`varied_joint`) of ``n_frames`` instants.

    Returns
    -------
    list of dicts ``{subject, model, trials: [{profile, T_femur_from_tibia (N, 4, 4), jc, L3, L2, phi, feats}]}``
    where L3/L2/phi/feats are ``{ligament: array}``.
    """
    tpl = load_template(side)
    rng = np.random.default_rng(seed)
    subjects = []
    for i in range(n_subjects):
        t0 = time.perf_counter()
        shape = KneeShape.random(seed + 101 + i)
        knee = make_knee(shape, voxel_size_mm=voxel_size_mm, side=side)
        neutral = neutral_proximal_mm(shape)
        T_femur_from_tibia_ct = relative_pose(0, 0, 0, 0, neutral, 0, side=side)
        model = build_knee_model(knee.meshes["femur"], knee.meshes["tibia"], side, T_femur_from_tibia_ct, template=tpl)
        jc_ct = grood_suntay(np.eye(4), T_femur_from_tibia_ct, model.T_femur_from_facs, model.T_tibia_from_tacs, side)

        def T_of_joint(profile, rng, neutral=neutral):
            return np.stack([relative_pose(*row, side=side) for row in varied_joint(profile, n_frames, neutral, rng)])

        trials = _trials(model, side, jc_ct, rng, T_of_joint)
        subjects.append(dict(subject=i, shape=shape, model=model, trials=trials))
        if progress:
            progress(f"  subject {i}: model + 2 motions in {time.perf_counter() - t0:.1f} s "
                     f"(phi_CT {', '.join(f'{n} {v:.3f}' for n, v in model.phi_ct.items())})")
    return subjects


def mesh_population(knees: list, n_frames: int = 60, seed: int = 0, *, template=None, progress=None) -> list:
    """Mesh knees with knee models and planted motions about their CT pose.

    Parameters
    ----------
    knees : list of dicts ``{subject, name, femur (Trimesh), tibia (Trimesh), side,
        T_femur_from_tibia_ct (4, 4) (identity when both are in one scanner frame),
        ligaments (optional {name: (pt_femur_mm, pt_tibia_mm)}; default: transferred from the template)}``.
        Several knees may share one ``subject`` (left and right knee of one person).
    n_frames : instants per motion; two motions ('flexion', 'lunge') per knee.
    template : :class:`core.knee.template.KneeTemplate` for the transfer (default: the packaged one).

    Returns
    -------
    list of dicts as :func:`phantom_population` (plus ``name``); each motion is the
    :func:`varied_joint` deviation added to the knee's Grood–Suntay values at its CT pose.
    """
    rng = np.random.default_rng(seed)
    out = []
    for k in knees:
        t0 = time.perf_counter()
        side = k["side"]
        T_ct = np.asarray(k.get("T_femur_from_tibia_ct", np.eye(4)), float)
        model = build_knee_model(k["femur"], k["tibia"], side, T_ct, ligaments=k.get("ligaments"),
                                 template=template or (None if k.get("ligaments") else load_template(side)))
        jc_ct = grood_suntay(np.eye(4), T_ct, model.T_femur_from_facs, model.T_tibia_from_tacs, side)
        a_ct = jc_ct.as_array().reshape(6)

        def T_of_joint(profile, rng, a_ct=a_ct, model=model, side=side):
            dev = varied_joint(profile, n_frames, 0.0, rng)
            jc = JointCoordinates.from_array(dev + a_ct)
            return relative_pose_from_joint(jc, model.T_femur_from_facs, model.T_tibia_from_tacs, side)

        trials = _trials(model, side, jc_ct, rng, T_of_joint)
        out.append(dict(subject=k["subject"], name=k.get("name", str(k["subject"])), model=model, trials=trials))
        if progress:
            progress(f"  {out[-1]['name']} (subject {k['subject']}): model + 2 motions in "
                     f"{time.perf_counter() - t0:.1f} s (phi_CT "
                     f"{', '.join(f'{n} {v:.3f}' for n, v in model.phi_ct.items())})")
    return out


def _snap(mesh: trimesh.Trimesh, p_mm: np.ndarray) -> np.ndarray:
    return trimesh.proximity.closest_point(mesh, np.asarray(p_mm, float).reshape(1, 3))[0][0]


def real_knee_variants(femur: trimesh.Trimesh, tibia: trimesh.Trimesh, ligaments: dict, n_subjects: int,
                       seed: int = 0, *, size_sd: float = 0.06, aniso_sd: float = 0.03,
                       attachment_sd_mm: float = 1.5) -> list:
    """``n_subjects`` variants of one real knee (right side, both bones in one frame, mm).

    Subject i: the two bones scaled about the frame origin (the knee joint centre) by
    ``s * (1 + a_x, 1 + a_y, 1 + a_z)`` with ``s ~ N(1, size_sd)`` (adult knee size spread, ~6 %)
    and ``a ~ N(0, aniso_sd)`` per axis; each ligament attachment scaled with its bone, moved
    by ``N(0, attachment_sd_mm)`` per axis (inter-subject spread of footprint centres) and
    snapped back onto the bone surface. Subject 0 is the knee itself.

    Returns
    -------
    list of :func:`mesh_population` knee dicts (side 'right', identity CT pose).
    """
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_subjects):
        if i == 0:
            S = np.ones(3)
            jitter = {n: (np.zeros(3), np.zeros(3)) for n in ligaments}
        else:
            S = rng.normal(1.0, size_sd) * (1.0 + rng.normal(0.0, aniso_sd, 3))
            jitter = {n: (rng.normal(0, attachment_sd_mm, 3), rng.normal(0, attachment_sd_mm, 3)) for n in ligaments}
        T = np.diag([*S, 1.0])
        f = femur.copy()
        f.apply_transform(T)
        t = tibia.copy()
        t.apply_transform(T)
        lig = {n: (_snap(f, pf * S + jitter[n][0]), _snap(t, pt * S + jitter[n][1]))
               for n, (pf, pt) in ligaments.items()}
        out.append(dict(subject=i, name=f"real_knee variant {i} (scale {', '.join(f'{v:.3f}' for v in S)})",
                        femur=f, tibia=t, side="right", T_femur_from_tibia_ct=np.eye(4), ligaments=lig))
    return out
