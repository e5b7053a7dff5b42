"""Build a shape model from bone meshes: sides, correspondence, GPA + PCA (the ``ssm build`` path).

:func:`corresponded_shape` moves the template onto one training mesh;
:func:`build_from_meshes` does it for every mesh (a generator yielding progress, so the
CLI shows a bar and the GUI can cancel) and returns the :class:`ShapeModel` as the
generator's value (``StopIteration.value``; :func:`run_build` drives it to the end).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from core.errors import InputError
from core.io.meshes import read_mesh
from core.knee.anatomy import femur_acs, tibia_acs
from core.ssm.correspondence import correspond
from core.ssm.model import (BONES, ShapeModel, build_model, landmark_weights, mirror_mesh, prepare_bone_mesh,
                            side_from_name, template_bone)

__all__ = ["TrainingMesh", "training_meshes", "corresponded_shape", "build_from_meshes", "run_build",
           "subject_of", "model_from_shapes"]


@dataclass
class TrainingMesh:
    """One training bone: its name, side, subject and the closed right-side surface."""

    name: str
    side: str
    subject: str
    mesh: trimesh.Trimesh


def subject_of(name: str) -> str:
    """Subject id from a file stem: the stem without its side and bone tokens and without the
    imaging-modality token (``TLEM2_CT_femur_l`` and ``TLEM2_MRI_femur_r`` -> ``TLEM2``)."""
    import re
    toks = [t for t in re.split(r"[^A-Za-z0-9]+", Path(name).stem) if t]
    drop = {"l", "r", "left", "right", "femur", "tibia", "ct", "mri"}
    keep = [t for t in toks if t.lower() not in drop]
    return "_".join(keep) or Path(name).stem


def training_meshes(paths, *, mirror_left: bool = False, side: str | None = None, bone: str = "femur") -> list:
    """Read, check and side-normalise training meshes (all checks before any long work).

    Parameters
    ----------
    paths : mesh files (STL/PLY/OBJ, mm).
    mirror_left : mirror left bones to right; without it a mix of left and right is an error.
    side : side of every mesh whose name carries no ``_l`` / ``_r`` token (None: such a name is an error).
    """
    if bone not in BONES:
        raise InputError(f"unknown bone {bone!r} (femur or tibia)")
    paths = [Path(p) for p in paths]
    if len(paths) < 2:
        raise InputError("ssm build needs at least 2 meshes")
    sides = []
    for p in paths:
        s = side_from_name(p) or side
        if s is None:
            raise InputError(f"{p}: side unknown (no _l / _r in the name): pass --side right|left")
        sides.append(s)
    if len(set(sides)) > 1 and not mirror_left:
        left = next(p for p, s in zip(paths, sides) if s == "left")
        raise InputError(f"{left}: left and right meshes mixed; pass --mirror-left to mirror left bones to right")
    out = []
    for p, s in zip(paths, sides):
        m = prepare_bone_mesh(read_mesh(p), str(p))
        if s == "left":
            m = mirror_mesh(m)
        out.append(TrainingMesh(p.stem, "right" if mirror_left or s == "right" else "left", subject_of(p.name), m))
    if any(t.side == "left" for t in out):
        # all left and not mirrored: the model is still built in the right-knee template frame
        out = [TrainingMesh(t.name, "right", t.subject, mirror_mesh(t.mesh)) for t in out]
    return out


def corresponded_shape(tm: TrainingMesh, bone: str, template=None, *, seed: int = 0):
    """Template vertices on one training bone -> ``(vertices (V, 3) training frame, CorrespondenceResult)``."""
    tb = template or template_bone(bone)
    acs = femur_acs if bone == "femur" else tibia_acs
    try:
        T_target_from_acs = acs(tm.mesh, "right")
    except Exception as exc:  # anatomy failures on odd meshes: one line naming the mesh
        raise InputError(f"{tm.name}: cannot find the {bone}'s anatomical frame ({exc})") from None
    T0 = T_target_from_acs @ np.linalg.inv(tb.T_model_from_acs)
    res = correspond(tb.mesh, tm.mesh, T0, tb.long_axis, seed=seed)
    return res.vertices_mm, res


def build_from_meshes(meshes: list, bone: str, *, max_modes: int = 20, template=None, shapes_cache: dict | None = None,
                      scale: bool = True):
    """Generator: yields ``(i, n, name, rms_cpd_mm)`` per corresponded mesh; returns the ShapeModel.

    ``scale``: similarity GPA (size a separate parameter, :func:`core.ssm.model.build_model`).

    ``shapes_cache`` (optional dict name -> (V, 3)) is read and filled, so repeated builds
    (leave-one-out) correspond each mesh once.
    """
    tb = template or template_bone(bone)
    shapes, rms = [], []
    for i, tm in enumerate(meshes):
        if shapes_cache is not None and tm.name in shapes_cache:
            v, r = shapes_cache[tm.name]
        else:
            v, res = corresponded_shape(tm, bone, tb)
            r = res.rms_cpd_mm
            if shapes_cache is not None:
                shapes_cache[tm.name] = (v, r)
        shapes.append(v)
        rms.append(r)
        yield i + 1, len(meshes), tm.name, r
    info = {"template": "resources/knee_template (isotropic remesh)", "fibula": "excluded (largest component only)",
            "correspondence": "isotropic template (gpytoolbox remesh_botsch), ACS init, rigid ICP, "
                              "non-rigid CPD (hand-written, sigma0 from the ICP residual)"}
    return model_from_shapes(bone, shapes, tb, max_modes=max_modes, names=[t.name for t in meshes],
                             subjects=[t.subject for t in meshes], correspondence_rms_mm=rms, info=info, scale=scale)


def model_from_shapes(bone: str, shapes_mm: list, template=None, *, landmarks: bool = True, **kw) -> ShapeModel:
    """GPA + PCA of shapes corresponded to the template, with the template's landmarks carried.

    Parameters
    ----------
    bone : 'femur' | 'tibia'.
    shapes_mm : list of (V, 3) template vertices on each training bone (any frames, mm).
    template : :func:`core.ssm.model.template_bone` result (default: the packaged one of ``bone``).
    landmarks : carry the template's anatomical-frame landmarks and ligament endpoints
        (affine vertex weights); False builds a model without landmarks.
    kw : passed to :func:`core.ssm.model.build_model` (``scale``, ``max_modes``, ``names``, ...).
    """
    tb = template or template_bone(bone)
    V0 = np.asarray(tb.mesh.vertices, float)
    names = list(tb.landmarks_mm) if landmarks else []
    W = (landmark_weights(V0, np.array([tb.landmarks_mm[n] for n in names])) if names
         else np.zeros((0, len(V0))))
    return build_model(bone, shapes_mm, tb.mesh.faces, names, W, V0, **kw)


def run_build(meshes: list, bone: str, **kw) -> ShapeModel:
    """Drive :func:`build_from_meshes` to the end and return the model."""
    gen = build_from_meshes(meshes, bone, **kw)
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            return stop.value
