"""Kinematics and ligament exports: kinematics.csv, ligaments.csv, OpenSim .mot.

All writers are atomic and refuse to replace an existing file unless
``overwrite=True`` (``--force``).

* ``kinematics.csv``: ``index,time_s,flexion_deg,adduction_deg,
  internal_rotation_deg,anterior_mm,proximal_mm,medial_mm`` — Grood–Suntay
  coordinates of the tibia relative to the femur (signs: :mod:`core.knee.kinematics`);
  empty fields (NaN) where a bone has no pose.
* ``ligaments.csv``: ``index,time_s`` then ``<name>_length_mm,<name>_strain`` per
  ligament; strain = (L − L_ref) / L_ref with L_ref the length at the reference
  (CT) pose (dimensionless; 0.05 = 5 % elongation).
* ``.mot`` (OpenSim motion, inDegrees=yes): columns ``time`` then
  ``knee_flexion_<s>, knee_adduction_<s>, knee_rotation_<s>`` (deg) and
  ``knee_tx_<s>, knee_ty_<s>, knee_tz_<s>`` (m: anterior, proximal, medial
  translation, OpenSim lengths are metres), ``<s>`` = r | l.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from core.errors import InputError
from core.io.atomic import atomic_write_text
from core.knee.kinematics import JC_NAMES, JointCoordinates

__all__ = ["write_kinematics_csv", "read_kinematics_csv", "write_ligaments_csv", "write_mot",
           "export_kinematics_for_trial", "reference_pose_for", "KINEMATICS_COLUMNS"]

KINEMATICS_COLUMNS = ("index", "time_s") + JC_NAMES


def _fmt(v: float, nd: int = 6) -> str:
    return "" if not math.isfinite(v) else f"{v:.{nd}f}"


def _jc_array(jc, n: int) -> np.ndarray:
    a = jc.as_array() if hasattr(jc, "as_array") else np.asarray(jc, float)
    a = np.atleast_2d(np.asarray(a, float))
    if a.shape != (n, 6):
        raise ValueError(f"joint coordinates: expected ({n}, 6), got {a.shape}")
    return a


def write_kinematics_csv(path, times_s, jc, *, overwrite: bool = False) -> None:
    """Write ``kinematics.csv`` (columns :data:`KINEMATICS_COLUMNS`; NaN -> empty field).

    Parameters
    ----------
    times_s : (N,) instant times, s. jc : JointCoordinates with (N,) arrays, or (N, 6).
    """
    t = np.asarray(times_s, float).reshape(-1)
    a = _jc_array(jc, len(t))
    lines = [",".join(KINEMATICS_COLUMNS)]
    for i, (ti, row) in enumerate(zip(t, a)):
        lines.append(",".join([str(i), _fmt(ti, 6)] + [_fmt(v) for v in row]))
    atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)


def read_kinematics_csv(path):
    """Read ``kinematics.csv`` -> ``(times_s (N,), JointCoordinates of (N,) arrays)``; empty = NaN."""
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: kinematics file not found")
    lines = [ln for ln in p.read_text(encoding="utf-8-sig").splitlines() if ln.strip()]
    if not lines:
        raise InputError(f"{p}: empty file")
    head = [h.strip() for h in lines[0].split(",")]
    missing = [c for c in KINEMATICS_COLUMNS[1:] if c not in head]
    if missing:
        raise InputError(f"{p}: missing column(s) {', '.join(missing)}")
    idx = [head.index(c) for c in KINEMATICS_COLUMNS[1:]]
    rows = []
    for k, ln in enumerate(lines[1:], 2):
        f = ln.split(",")
        if len(f) < len(head):
            raise InputError(f"{p}:{k}: expected {len(head)} fields, got {len(f)}")
        try:
            rows.append([float(f[i]) if f[i].strip() not in ("", "nan", "NaN") else np.nan for i in idx])
        except ValueError:
            raise InputError(f"{p}:{k}: not a number") from None
    a = np.array(rows, float).reshape(-1, 7)
    return a[:, 0], JointCoordinates.from_array(a[:, 1:])


def write_ligaments_csv(path, times_s, lengths: dict, ref_lengths: dict, *, overwrite: bool = False) -> None:
    """Write ``ligaments.csv``: length (mm) and strain per ligament per instant.

    Parameters
    ----------
    times_s : (N,) s. lengths : ``{name: (N,) L3D mm}`` (NaN where unknown).
    ref_lengths : ``{name: L_ref mm}`` (length at the CT pose); strain = (L - L_ref) / L_ref.
    """
    t = np.asarray(times_s, float).reshape(-1)
    names = list(lengths)
    head = ["index", "time_s"]
    for n in names:
        head += [f"{n}_length_mm", f"{n}_strain"]
    L = {n: np.asarray(lengths[n], float).reshape(-1) for n in names}
    for n in names:
        if len(L[n]) != len(t):
            raise ValueError(f"ligament {n}: {len(L[n])} lengths for {len(t)} instants")
    lines = [",".join(head)]
    for i, ti in enumerate(t):
        row = [str(i), _fmt(ti)]
        for n in names:
            ref = float(ref_lengths[n])
            row += [_fmt(L[n][i], 4), _fmt((L[n][i] - ref) / ref, 6)]
        lines.append(",".join(row))
    atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)


def write_mot(path, times_s, jc, *, side: str = "right", name: str = "kneetrack",
              overwrite: bool = False) -> None:
    """Write an OpenSim ``.mot`` of the six knee coordinates (module docstring).

    Rows with NaN are kept with NaN values (OpenSim reads ``nan``).
    """
    t = np.asarray(times_s, float).reshape(-1)
    a = _jc_array(jc, len(t))
    s = "r" if str(side).lower().startswith("r") else "l"
    cols = ["time", f"knee_flexion_{s}", f"knee_adduction_{s}", f"knee_rotation_{s}",
            f"knee_tx_{s}", f"knee_ty_{s}", f"knee_tz_{s}"]
    lines = [name, "version=1", f"nRows={len(t)}", f"nColumns={len(cols)}", "inDegrees=yes",
             "endheader", "\t".join(cols)]
    for ti, row in zip(t, a):
        vals = list(row[:3]) + list(row[3:] / 1000.0)
        lines.append("\t".join([f"{ti:.6f}"] + [("nan" if not math.isfinite(v) else f"{v:.8f}") for v in vals]))
    atomic_write_text(path, "\n".join(lines) + "\n", overwrite=overwrite)


# ----------------------------------------------------------------------------- trial export

def reference_pose_for(T_femur_from_tibia, T_femur_from_facs, T_tibia_from_tacs, side: str):
    """The reference (CT) relative pose for strains, and how it was chosen.

    The meshes of a trial normally share the CT frame, so the CT pose is the
    identity; that is accepted when it is anatomically plausible (tibial origin
    5–60 mm below the femoral one, |flexion| < 60 deg). Otherwise (e.g. bones each
    built in its own anatomical frame, as the phantom's) the most extended tracked
    instant is used.

    Returns ``(T (4, 4), "ct" | "most_extended_instant")``.
    """
    from core.knee.kinematics import grood_suntay

    jc0 = grood_suntay(np.eye(4), np.eye(4), T_femur_from_facs, T_tibia_from_tacs, side)
    if -60.0 < jc0.proximal_mm < -5.0 and abs(jc0.flexion_deg) < 60.0:
        return np.eye(4), "ct"
    T = np.asarray(T_femur_from_tibia, float).reshape(-1, 4, 4)
    jc = grood_suntay(np.tile(np.eye(4), (len(T), 1, 1)), T, T_femur_from_facs, T_tibia_from_tacs, side)
    f = np.abs(np.asarray(jc.flexion_deg, float))
    if not np.any(np.isfinite(f)):
        return np.eye(4), "ct"
    return T[int(np.nanargmin(f))], "most_extended_instant"


def export_kinematics_for_trial(trial, poses, out_dir, *, force: bool = False, ligaments: bool = True,
                                acs: dict | None = None, endpoints: dict | None = None,
                                kinematics_name: str = "kinematics.csv",
                                ligaments_name: str = "ligaments.csv") -> list:
    """Write ``kinematics.csv`` (and ``ligaments.csv``) of a trial's femur and tibia poses.

    Parameters
    ----------
    trial : core.io.trial.Trial (side, timeline, meshes).
    poses : ``{'femur': (N, 4, 4), 'tibia': (N, 4, 4)}`` ``T_world_from_model`` (NaN =
        no pose), or a folder holding ``femur.tra`` and ``tibia.tra``.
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
    from core.knee.anatomy import trial_acs
    from core.knee.kinematics import grood_suntay

    n = trial.timeline().n_instants
    if not isinstance(poses, dict):
        from core.io.tra import read_tra
        d = Path(poses)
        poses = {b: read_tra(d / f"{b}.tra", n_instants=n) for b in ("femur", "tibia")}
    Twf = np.asarray(poses["femur"], float).reshape(-1, 4, 4)
    Twt = np.asarray(poses["tibia"], float).reshape(-1, 4, 4)
    if len(Twf) != n or len(Twt) != n:
        raise InputError(f"{trial.path}: {len(Twf)} femur / {len(Twt)} tibia poses for {n} instants")
    side = trial.side
    Tfa, Tta = trial_acs(trial, acs)
    jc = grood_suntay(Twf, Twt, Tfa, Tta, side)
    out = Path(out_dir)
    if not force:
        from core.errors import OutputExistsError
        for name in (kinematics_name,) + ((ligaments_name,) if ligaments else ()):
            if (out / name).exists():
                raise OutputExistsError(f"{out / name}: already exists (use --force / overwrite=True to replace it)")
    times = trial.timeline().times_s
    written = []
    p = out / kinematics_name
    write_kinematics_csv(p, times, jc, overwrite=force)
    written.append(p)
    if ligaments:
        from core.knee.kinematics import _inv_stack
        from core.knee.model import ENDPOINTS_FILE, build_knee_model, ligament_lengths_mm, load_ligament_endpoints
        if endpoints is None and (Path(trial.root) / ENDPOINTS_FILE).is_file():
            endpoints = load_ligament_endpoints(Path(trial.root) / ENDPOINTS_FILE)
        T_ft = _inv_stack(Twf) @ Twt
        T_ref, _how = reference_pose_for(T_ft, Tfa, Tta, side)
        model = build_knee_model(trial.load_mesh("femur"), trial.load_mesh("tibia"), side, T_ref,
                                 T_femur_from_facs=Tfa, T_tibia_from_tacs=Tta,
                                 ligaments=endpoints)
        L = ligament_lengths_mm(model, T_ft)
        p = out / ligaments_name
        write_ligaments_csv(p, times, L, model.ref_lengths_mm, overwrite=force)
        written.append(p)
    return written
