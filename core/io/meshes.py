"""Bone surface meshes (STL, PLY, OBJ) via trimesh.

Vertices are in the bone's model frame, mm (the frame of its volume file).
Reading merges duplicate vertices (STL stores each triangle's corners) but
never moves a vertex.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from core.errors import InputError
from core.io.atomic import atomic_path

__all__ = ["read_mesh", "write_mesh", "MESH_SUFFIXES"]

MESH_SUFFIXES = (".stl", ".ply", ".obj")


def read_mesh(path) -> trimesh.Trimesh:
    """Read a triangle mesh -> ``trimesh.Trimesh`` (vertices (V, 3) mm, faces (F, 3)).

    Raises InputError naming the file if it is missing, of an unsupported
    type, unreadable, empty, or holds non-finite vertices.
    """
    p = Path(path)
    if not p.is_file():
        raise InputError(f"{p}: mesh file not found")
    suf = p.suffix.lower()
    if suf not in MESH_SUFFIXES:
        raise InputError(f"{p}: unsupported mesh format {suf!r} (expected .stl, .ply or .obj)")
    try:
        mesh = trimesh.load(str(p), file_type=suf[1:], force="mesh", process=True)
    except Exception as exc:
        msg = str(exc).strip().splitlines()
        raise InputError(f"{p}: unreadable mesh ({msg[0] if msg else type(exc).__name__})") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or len(mesh.vertices) == 0:
        raise InputError(f"{p}: mesh is empty (no triangles)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise InputError(f"{p}: mesh has non-finite vertex coordinates")
    return mesh


def write_mesh(path, mesh: trimesh.Trimesh, *, overwrite: bool = False) -> None:
    """Write ``mesh`` as STL (binary), PLY (binary) or OBJ, by extension; atomic."""
    p = Path(path)
    suf = p.suffix.lower()
    if suf not in MESH_SUFFIXES:
        raise ValueError(f"{p}: unsupported mesh format {suf!r} (expected .stl, .ply or .obj)")
    if len(mesh.faces) == 0:
        raise ValueError(f"{p}: refusing to write an empty mesh")
    with atomic_path(p, suffix=suf, overwrite=overwrite) as tmp:
        mesh.export(str(tmp), file_type=suf[1:])
