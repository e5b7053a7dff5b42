"""Kinematics and ligament exports of a trial: ``kinematics.csv`` and ``ligaments.csv``.

The file formats (and the OpenSim ``.mot``) are :mod:`core.io.kinematics_csv`;
the knee model behind ``ligaments.csv`` is :func:`core.knee.model.knee_model_for_trial`,
the one MbMBT and the GUI use, with the reference (CT) pose of
:func:`reference_pose_for`.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from core.errors import InputError, OutputExistsError
from core.io.kinematics_csv import write_kinematics_csv, write_ligaments_csv
from core.io.trial import read_trial_tra
from core.knee.anatomy import trial_acs
from core.knee.kinematics import _inv_stack, grood_suntay
from core.knee.model import knee_model_for_trial, ligament_lengths_mm

__all__ = ["export_kinematics_for_trial", "reference_pose_for"]


def reference_pose_for(T_femur_from_tibia, T_femur_from_facs, T_tibia_from_tacs, side: str):
    """The reference (CT) relative pose for strains, and how it was chosen.

    The meshes of a trial normally share the CT frame, so the CT pose is the
    identity; that is accepted when it is anatomically plausible (tibial origin
    5–60 mm below the femoral one, |flexion| < 60 deg). Otherwise (e.g. bones each
    built in its own anatomical frame, as the phantom's) the most extended tracked
    instant is used.

    Parameters
    ----------
    T_femur_from_tibia : (N, 4, 4) tracked relative poses (model frames, mm; NaN = none).
    T_femur_from_facs, T_tibia_from_tacs : (4, 4) ACS in the model frames.
    side : 'right' | 'left'.

    Returns
    -------
    ``(T_femur_from_tibia_ct (4, 4), "ct" | "most_extended_instant")``.
    """
    jc0 = grood_suntay(np.eye(4), np.eye(4), T_femur_from_facs, T_tibia_from_tacs, side)
    if -60.0 < jc0.proximal_mm < -5.0 and abs(jc0.flexion_deg) < 60.0:
        return np.eye(4), "ct"
    T_femur_from_tibia = np.asarray(T_femur_from_tibia, float).reshape(-1, 4, 4)
    jc = grood_suntay(np.tile(np.eye(4), (len(T_femur_from_tibia), 1, 1)), T_femur_from_tibia,
                      T_femur_from_facs, T_tibia_from_tacs, side)
    f = np.abs(np.asarray(jc.flexion_deg, float))
    if not np.any(np.isfinite(f)):
        return np.eye(4), "ct"
    return T_femur_from_tibia[int(np.nanargmin(f))], "most_extended_instant"


def export_kinematics_for_trial(trial, poses, out_dir, *, force: bool = False, ligaments: bool = True,
                                acs: dict | None = None, endpoints: dict | None = None,
                                kinematics_name: str = "kinematics.csv",
                                ligaments_name: str = "ligaments.csv") -> list:
    """Write ``kinematics.csv`` (and ``ligaments.csv``) of a trial's femur and tibia poses.

    Parameters
    ----------
    trial : core.io.trial.Trial (side, timeline, meshes).
    poses : ``{'femur': (N, 4, 4), 'tibia': (N, 4, 4)}`` ``T_world_from_model`` (NaN =
        no pose), or a folder holding ``femur.tra`` and ``tibia.tra`` (each in its bone's
        pose-file frame: :func:`core.io.trial.read_trial_tra`).
    out_dir : output folder.
    force : replace existing files.
    ligaments : also build the knee model and write ligament lengths/strains.
    acs : optional ``{'femur': T_model_from_acs, 'tibia': ...}`` overriding the automatic frames.
    endpoints : optional ligament endpoints ``{name: (pf, pt)}``; default the per-subject
        ``ligament_endpoints.csv`` beside trial.toml when present, else the template transfer.
    kinematics_name, ligaments_name : file names in ``out_dir`` (absolute paths used as given).

    Returns
    -------
    list of written paths.
    """
    n = trial.timeline().n_instants
    if not isinstance(poses, dict):
        d = Path(poses)
        poses = {b: read_trial_tra(trial, b, d / f"{b}.tra", n_instants=n) for b in ("femur", "tibia")}
    T_world_from_femur = np.asarray(poses["femur"], float).reshape(-1, 4, 4)
    T_world_from_tibia = np.asarray(poses["tibia"], float).reshape(-1, 4, 4)
    if len(T_world_from_femur) != n or len(T_world_from_tibia) != n:
        raise InputError(f"{trial.path}: {len(T_world_from_femur)} femur / {len(T_world_from_tibia)} tibia "
                         f"poses for {n} instants")
    side = trial.side
    T_femur_from_facs, T_tibia_from_tacs = trial_acs(trial, acs)
    jc = grood_suntay(T_world_from_femur, T_world_from_tibia, T_femur_from_facs, T_tibia_from_tacs, side)
    out = Path(out_dir)
    if not force:
        for name in (kinematics_name,) + ((ligaments_name,) if ligaments else ()):
            if (out / name).exists():
                raise OutputExistsError(f"{out / name}: already exists (use --force / overwrite=True to replace it)")
    times = trial.timeline().times_s
    written = []
    p = out / kinematics_name
    write_kinematics_csv(p, times, jc, overwrite=force)
    written.append(p)
    if ligaments:
        T_femur_from_tibia = _inv_stack(T_world_from_femur) @ T_world_from_tibia
        T_femur_from_tibia_ct, _how = reference_pose_for(T_femur_from_tibia, T_femur_from_facs, T_tibia_from_tacs,
                                                         side)
        model = knee_model_for_trial(trial, T_femur_from_tibia_ct=T_femur_from_tibia_ct, endpoints=endpoints,
                                     acs={"femur": T_femur_from_facs, "tibia": T_tibia_from_tacs})
        L = ligament_lengths_mm(model, T_femur_from_tibia)
        p = out / ligaments_name
        write_ligaments_csv(p, times, L, model.ref_lengths_mm, overwrite=force)
        written.append(p)
    return written
