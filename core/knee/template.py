"""The generic knee template: packaged bone meshes carrying known ligament endpoints.

``resources/knee_template/`` holds ``template.toml`` (names the files below),
``femur.npz`` and ``tibia.npz`` (right-side bones, model frame, mm: arrays
``vertices_mm`` (V, 3) float64 and ``faces`` (F, 3), stored exactly),
``ligament_endpoints.csv`` (:func:`core.knee.ligaments.load_ligament_endpoints`)
and ``ratio_training.csv`` (:mod:`core.knee.ratio_model`). All of them are
written once by ``benchmarks/make_knee_template.py``; the run time only reads them.
"""
from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from core.errors import InputError
from core.knee.anatomy import femur_acs, tibia_acs
from core.knee.ligaments import load_ligament_endpoints

__all__ = ["KneeTemplate", "load_template", "read_template_mesh", "TEMPLATE_DIR", "TEMPLATE_FILE",
           "TEMPLATE_FORMAT"]

#: Folder of the packaged generic template.
TEMPLATE_DIR = Path(__file__).resolve().parents[2] / "resources" / "knee_template"
#: Description file in :data:`TEMPLATE_DIR`.
TEMPLATE_FILE = "template.toml"
#: Value of ``format`` in :data:`TEMPLATE_FILE`.
TEMPLATE_FORMAT = "kneetrack-knee-template/2"

#: Mirror in z: the template of a left knee is the mirror image of the right one.
_T_left_from_right = np.diag([1.0, 1.0, -1.0, 1.0])


@dataclass
class KneeTemplate:
    """Generic bones carrying known ligament endpoints (model frames, mm)."""

    femur_mesh: trimesh.Trimesh
    tibia_mesh: trimesh.Trimesh
    side: str
    ligaments: dict
    T_femur_from_facs: np.ndarray
    T_tibia_from_tacs: np.ndarray


def read_template_mesh(path) -> trimesh.Trimesh:
    """Read a template bone ``.npz`` (``vertices_mm`` (V, 3), ``faces`` (F, 3)) -> Trimesh, unprocessed.

    Raises InputError naming the file when it is missing or lacks either array.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: knee template mesh not found")
    with np.load(p) as z:
        if "vertices_mm" not in z or "faces" not in z:
            raise InputError(f"{p}: expected arrays 'vertices_mm' and 'faces'")
        vertices_mm = np.asarray(z["vertices_mm"], np.float64)
        faces = np.asarray(z["faces"], np.int64)
    return trimesh.Trimesh(vertices_mm, faces, process=False)


@functools.lru_cache(maxsize=4)
def _template_cached(folder: str, side: str) -> KneeTemplate:
    d = Path(folder)
    toml_path = d / TEMPLATE_FILE
    if not toml_path.is_file():
        raise InputError(f"{toml_path}: knee template description not found")
    doc = tomllib.loads(toml_path.read_text(encoding="utf-8"))
    if doc.get("format") != TEMPLATE_FORMAT or doc.get("side") != "right":
        raise InputError(f"{toml_path}: expected format = {TEMPLATE_FORMAT!r} and side = 'right'")
    try:
        files = {k: d / doc[k] for k in ("femur_mesh", "tibia_mesh", "ligaments")}
    except KeyError as exc:
        raise InputError(f"{toml_path}: missing key {exc.args[0]!r}") from None
    femur_mesh = read_template_mesh(files["femur_mesh"])
    tibia_mesh = read_template_mesh(files["tibia_mesh"])
    lig = load_ligament_endpoints(files["ligaments"])
    if side == "left":
        femur_mesh.apply_transform(_T_left_from_right)
        tibia_mesh.apply_transform(_T_left_from_right)
        lig = {n: (pf * [1, 1, -1], pt * [1, 1, -1]) for n, (pf, pt) in lig.items()}
    return KneeTemplate(femur_mesh, tibia_mesh, side, lig, femur_acs(femur_mesh, side),
                        tibia_acs(tibia_mesh, side))


def load_template(side: str = "right", folder=None) -> KneeTemplate:
    """The generic template knee (cached per folder and side).

    Parameters
    ----------
    side : 'right' | 'left' (a left template is the mirror image in z of the right one).
    folder : template folder (default :data:`TEMPLATE_DIR`).
    """
    side = "right" if str(side).lower().startswith("r") else "left"
    return _template_cached(str(folder or TEMPLATE_DIR), side)
