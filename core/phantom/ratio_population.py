"""Training population of the ligament-ratio model: phantom knees of different shapes in varied motions.

Used by ``benchmarks/make_knee_template.py`` (writes the packaged
``resources/knee_template/ratio_training.csv`` that
:func:`core.knee.ratio_model.default_ratio_model` trains on) and
``benchmarks/bench_ratio_model.py``. Test data: the run time never imports it.
"""
from __future__ import annotations

import time

import numpy as np

from core.knee.kinematics import grood_suntay
from core.knee.model import (
    build_knee_model,
    ligament_lengths_2d_mm,
    ligament_lengths_mm,
    load_template,
)
from core.knee.ratio_model import ratio_features
from core.phantom.motion import _profile, relative_pose
from core.phantom.shapes import KneeShape, make_knee, neutral_proximal_mm

__all__ = ["varied_joint", "phantom_population"]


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


def phantom_population(n_subjects: int = 6, n_frames: int = 60, seed: int = 0, *,
                       voxel_size_mm: float = 1.5, side: str = "right", progress=None) -> list:
    """Phantom subjects of different shapes with knee models and planted motions.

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
        trials = []
        for profile in ("flexion", "lunge"):
            joint = varied_joint(profile, n_frames, neutral, rng)
            T_femur_from_tibia = np.stack([relative_pose(*row, side=side) for row in joint])
            eye = np.tile(np.eye(4), (len(T_femur_from_tibia), 1, 1))
            jc = grood_suntay(eye, T_femur_from_tibia, model.T_femur_from_facs, model.T_tibia_from_tacs, side)
            L3 = ligament_lengths_mm(model, T_femur_from_tibia)
            L2 = ligament_lengths_2d_mm(model, T_femur_from_tibia)
            trials.append(dict(profile=profile, T_femur_from_tibia=T_femur_from_tibia, jc=jc, L3=L3, L2=L2,
                               phi={n: L3[n] / L2[n] for n in model.names},
                               feats={n: ratio_features(model.phi_ct[n], jc, jc_ct) for n in model.names}))
        subjects.append(dict(subject=i, shape=shape, model=model, trials=trials))
        if progress:
            progress(f"  subject {i}: model + 2 motions in {time.perf_counter() - t0:.1f} s "
                     f"(phi_CT {', '.join(f'{n} {v:.3f}' for n, v in model.phi_ct.items())})")
    return subjects
