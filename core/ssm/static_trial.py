"""Static biplane pairs from a trial folder, and the files a reconstruction writes.

A *static-pairs trial* is an ordinary ``trial.toml`` (``kneetrack-trial/1``) with (at least)
two cameras imaging the knee at the same instants: frame ``k`` of the first two cameras is
static pair ``k`` (the limb is moved, e.g. rotated on a turntable, between pairs). It needs no
``[[bones]]``. The lead beads of each pair are detected (:func:`core.ssm.beads.detect_beads`)
or read from a manual list (CSV ``pair,camera,bead,u_px,v_px``).

Outputs of :func:`write_reconstruction` in ``OUT_DIR`` (all atomic; nothing replaced without
``overwrite``), for bone ``B``:

* ``B.stl`` — the surface, in the model frame (the shape model's, mm);
* ``B.nii.gz`` — its homogeneous pseudo-CT (0.5 mm, 700 / -1000 HU), same frame;
* ``B.tra`` — the bone's pose in every pair (one line per pair = the trial's instants);
* ``B_coefficients.csv`` — ``mode,coefficient_sd``;
* ``B_landmarks.toml`` — the carried anatomical-frame landmarks (``kneetrack kinematics
  --landmarks`` format) and ``B_ligament_endpoints.csv`` (``ligament,bone,x_mm,y_mm,z_mm``);
* ``B_report.json`` — costs, GC per image, bead residuals, timings;
* ``B_bone.toml`` — the ``[[bones]]`` entry to paste into a trial that tracks with this bone.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import nibabel as nib
import numpy as np
import trimesh

from core.errors import InputError, OutputExistsError
from core.io.atomic import atomic_path, atomic_write_text
from core.io.meshes import write_mesh
from core.io.tra import read_tra, write_tra
from core.ssm.beads import co_register, detect_beads, pair_beads, read_bead_csv
from core.ssm.pseudo_ct import pseudo_ct_from_mesh
from core.ssm.reconstruct import ReconResult, StaticPair

__all__ = ["BeadReport", "load_static_pairs", "read_init_pose", "output_paths", "write_reconstruction"]


@dataclass
class BeadReport:
    """Per pair: beads triangulated, RMS triangulation residual (mm), RMS rigid-fit residual (mm)."""

    n_beads: list
    triangulation_rms_mm: list
    fit_rms_mm: list


def load_static_pairs(trial, n_pairs: int, *, beads_csv=None, bead_radius_px=(1.0, 8.0)) -> tuple[list, BeadReport]:
    """The first ``n_pairs`` static pairs of a trial, co-registered by their lead beads.

    Raises InputError (naming the trial or the bead list) before any long work: fewer than two
    cameras, fewer frames than pairs, frames of different sizes, a pair without enough beads.
    """
    if len(trial.cameras) < 2:
        raise InputError(f"{trial.path}: static pairs need two cameras, the trial has {len(trial.cameras)}")
    cams = [trial.camera(c.name) for c in trial.cameras[:2]]
    names = [c.name for c in trial.cameras[:2]]
    n_have = min(len(trial.frames(n)) for n in names)
    if n_pairs < 1 or n_pairs > n_have:
        raise InputError(f"{trial.path}: asked for {n_pairs} pair(s), the cameras have {n_have} frame(s) each")
    manual = read_bead_csv(beads_csv) if beads_csv else None
    pairs, beads = [], []
    for k in range(n_pairs):
        imgs = [np.asarray(trial.frames(n)[k], np.float32) for n in names]
        label = f"{trial.path}: pair {k}"
        if manual is not None:
            if k not in manual or any(n not in manual[k] for n in names):
                raise InputError(f"{beads_csv}: no beads for pair {k} in both cameras {', '.join(names)}")
            pb = pair_beads(cams, [manual[k][n] for n in names], name=f"{beads_csv}: pair {k}", labels=True)
        else:
            uvs = [detect_beads(im, radius_px=bead_radius_px) for im in imgs]
            pb = pair_beads(cams, uvs, name=label)
        beads.append(pb)
        pairs.append(StaticPair(cams, imgs, np.eye(4), f"pair{k}"))
    if n_pairs > 1:
        Ts, fit = co_register(beads, labelled=manual is not None,
                              names=[f"{beads_csv or trial.path}: pair {k}" for k in range(n_pairs)])
    else:
        Ts, fit = [np.eye(4)], [0.0]
    for p, T in zip(pairs, Ts):
        p.T_pair_from_ref = T
    rep = BeadReport([len(b.labels) for b in beads],
                     [float(np.sqrt(np.mean(b.residuals_mm ** 2))) for b in beads], [float(r) for r in fit])
    return pairs, rep


def read_init_pose(init_dir, bone: str) -> np.ndarray:
    """Initial pose of the model's mean shape in pair 0: line 0 of ``INIT_DIR/<bone>.tra``."""
    p = Path(init_dir) / f"{bone}.tra"
    if not p.is_file():
        raise InputError(f"{p}: initial-guess file not found")
    poses = read_tra(p)
    if len(poses) == 0 or not np.all(np.isfinite(poses[0])):
        raise InputError(f"{p}: line 1 (pair 0) holds no pose: the reconstruction starts from pair 0's pose")
    return poses[0]


def output_paths(out_dir, bone: str) -> dict:
    d = Path(out_dir)
    return {"mesh": d / f"{bone}.stl", "volume": d / f"{bone}.nii.gz", "tra": d / f"{bone}.tra",
            "coefficients": d / f"{bone}_coefficients.csv", "landmarks": d / f"{bone}_landmarks.toml",
            "ligaments": d / f"{bone}_ligament_endpoints.csv", "report": d / f"{bone}_report.json",
            "bone_toml": d / f"{bone}_bone.toml"}


def check_outputs(out_dir, bone: str, overwrite: bool) -> None:
    """OutputExistsError before any work if an output exists and ``overwrite`` is False."""
    if overwrite:
        return
    for p in output_paths(out_dir, bone).values():
        if p.exists():
            raise OutputExistsError(f"{p}: already exists (use --force to replace it)")


def write_reconstruction(out_dir, bone: str, model, result: ReconResult, pairs: list, *, n_instants: int,
                         bead_report: BeadReport | None = None, overwrite: bool = False,
                         extra: dict | None = None) -> dict:
    """Write the files listed in the module docstring; returns their paths."""
    P = output_paths(out_dir, bone)
    check_outputs(out_dir, bone, overwrite)
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    mesh = trimesh.Trimesh(result.vertices_model_mm, result.faces, process=False)
    write_mesh(P["mesh"], mesh, overwrite=overwrite)
    vol = pseudo_ct_from_mesh(result.vertices_model_mm, result.faces)
    with atomic_path(P["volume"], suffix=".nii.gz", overwrite=overwrite) as tmp:
        nib.save(nib.Nifti1Image(vol.voxels_hu.astype(np.int16), vol.T_model_from_voxel), str(tmp))
    poses = np.full((n_instants, 4, 4), np.nan)
    for k, pr in enumerate(pairs):
        if k < n_instants:
            poses[k] = pr.T_pair_from_ref @ result.T_world_from_model
    write_tra(P["tra"], poses, overwrite=overwrite)
    atomic_write_text(P["coefficients"], "mode,coefficient_sd\n" + "".join(
        f"{i + 1},{c:.6f}\n" for i, c in enumerate(result.coefficients_sd)), overwrite=overwrite)
    lm = model.landmarks_mm(result.vertices_model_mm)
    acs = [f"side = \"{result.side}\"", f"[{bone}]"]
    lig = ["ligament,bone,x_mm,y_mm,z_mm"]
    for name, p in lm.items():
        if name.startswith("ligament:"):
            lig.append(f"{name.split(':', 1)[1]},{bone},{p[0]:.4f},{p[1]:.4f},{p[2]:.4f}")
        else:
            acs.append(f"{name} = [{p[0]:.4f}, {p[1]:.4f}, {p[2]:.4f}]")
    atomic_write_text(P["landmarks"], "\n".join(acs) + "\n", overwrite=overwrite)
    atomic_write_text(P["ligaments"], "\n".join(lig) + "\n", overwrite=overwrite)
    rep = {"bone": bone, "side": result.side, "pairs": len(pairs), "cost": result.cost,
           "phase_costs": result.phase_costs, "gc_per_image": result.per_image_gc, "n_evals": result.n_evals,
           "time_s": result.time_s, "cancelled": result.cancelled,
           "size_factor": float(getattr(result, "size_factor", 1.0)),
           "T_world_from_model_pair0": np.asarray(result.T_world_from_model).tolist(),
           "model": {"bone": model.bone, "n_modes": model.n_modes, "training": model.training_names}}
    if bead_report is not None:
        rep["beads"] = {"n_beads": bead_report.n_beads, "triangulation_rms_mm": bead_report.triangulation_rms_mm,
                        "pair_fit_rms_mm": bead_report.fit_rms_mm}
    rep.update(extra or {})
    atomic_write_text(P["report"], json.dumps(rep, indent=2) + "\n", overwrite=overwrite)
    atomic_write_text(P["bone_toml"], "[[bones]]\n" f"name = \"{bone}\"\n"
                      f"volume = \"{P['volume'].name}\"   # path relative to the trial.toml that uses it\n"
                      f"mesh = \"{P['mesh'].name}\"\n", overwrite=overwrite)
    return P
