"""Bone surface meshes (STL, PLY, OBJ) via trimesh.

Vertices are in the bone's model frame, mm (the frame of its volume file).
Reading merges duplicate vertices (STL stores each triangle's corners) but
never moves a vertex. :func:`mesh_from_volume` makes a bone's surface from its
CT volume (marching cubes at the bone threshold) where no mesh file is given.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from core.errors import InputError
from core.io.atomic import atomic_path

__all__ = ["read_mesh", "write_mesh", "mesh_from_volume", "MESH_SUFFIXES", "DEFAULT_MESH_THRESHOLD_HU"]

MESH_SUFFIXES = (".stl", ".ply", ".obj")

#: Iso-value of surfaces made from a volume: the DRR's default bone threshold
#: (``tracking.drr_threshold_hu`` in resources/kneetrack.toml), so the surface
#: bounds what the DRR renders as bone.
DEFAULT_MESH_THRESHOLD_HU = 150.0


def read_mesh(path) -> trimesh.Trimesh:
    """Read a triangle mesh -> ``trimesh.Trimesh`` (vertices (V, 3) mm, faces (F, 3)).

    Raises InputError naming the file if it is missing, of an unsupported
    type, unreadable, empty, holds non-finite vertices (checked before
    trimesh's processing, which would drop them silently), or is degenerate
    (fewer than 4 triangles, no area, or flat: a bone surface has extent in
    all three axes).
    """
    p = Path(path)
    if p.is_dir():
        raise InputError(f"{p}: is a folder, not a mesh file")
    if not p.is_file():
        raise InputError(f"{p}: mesh file not found" if not p.is_symlink() else f"{p}: broken symbolic link")
    suf = p.suffix.lower()
    if suf not in MESH_SUFFIXES:
        raise InputError(f"{p}: unsupported mesh format {suf!r} (expected .stl, .ply or .obj)")
    try:
        raw = trimesh.load(str(p), file_type=suf[1:], force="mesh", process=False)
    except Exception as exc:
        msg = str(exc).strip().splitlines()
        raise InputError(f"{p}: unreadable mesh ({msg[0] if msg else type(exc).__name__})") from None
    if not isinstance(raw, trimesh.Trimesh) or len(raw.faces) == 0 or len(raw.vertices) == 0:
        raise InputError(f"{p}: mesh is empty (no triangles)")
    v = np.asarray(raw.vertices, float)
    if not np.all(np.isfinite(v)):
        bad = int(np.sum(~np.all(np.isfinite(v), axis=1)))
        raise InputError(f"{p}: mesh has {bad} vertex(es) with non-finite coordinates")
    mesh = trimesh.Trimesh(raw.vertices, raw.faces, process=True)
    if len(mesh.faces) < 4:
        raise InputError(f"{p}: degenerate mesh ({len(mesh.faces)} triangle(s); a bone surface needs many)")
    ext = np.ptp(np.asarray(mesh.vertices, float), axis=0)
    if not float(mesh.area) > 0 or np.min(ext) <= 1e-6 * max(float(np.max(ext)), 1e-12):
        raise InputError(f"{p}: degenerate mesh (flat or no area: extent {', '.join(f'{e:.3g}' for e in ext)} mm)")
    if np.max(ext) > 5000.0:
        raise InputError(f"{p}: mesh is {np.max(ext):.3g} mm across: not a bone in mm")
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


def mesh_from_volume(vol, threshold_hu: float = DEFAULT_MESH_THRESHOLD_HU, *,
                     max_voxels: int = 4_000_000, min_component_fraction: float = 0.01) -> trimesh.Trimesh:
    """The iso-surface of ``vol`` at ``threshold_hu`` (marching cubes), in its model frame, mm.

    Parameters
    ----------
    vol : core.geometry.volume.Volume (values in HU after any rescale; mask respected:
        voxels outside a mask count as below the threshold).
    threshold_hu : iso-value.
    max_voxels : volumes larger than this are sampled every 2nd (3rd, ...) voxel
        (marching cubes ``step_size``) to keep the mesh a manageable size.
    min_component_fraction : connected pieces with fewer triangles than this
        fraction of the largest piece's are dropped (specks of noise).

    Returns
    -------
    trimesh.Trimesh, vertices = ``T_model_from_voxel`` applied to the fractional
    voxel positions of the surface, outward normals. The volume is padded by one
    voxel below the threshold first, so a bone touching the crop's edge still
    gives a closed surface.

    Raises
    ------
    InputError naming the volume if no voxel reaches the threshold.
    """
    from skimage import measure

    data = np.asarray(vol.voxels_hu, dtype=np.float32)
    t = float(threshold_hu)
    src = getattr(vol, "source", "") or "volume"
    if vol.mask is not None:
        data = np.where(vol.mask, data, np.float32(min(t - 1.0, float(data.min())))).astype(np.float32)
    if not data.size or not np.any(data >= t):
        vmax = float(data.max()) if data.size else float("nan")
        raise InputError(f"{src}: no voxel reaches the surface threshold {t:g} (max value {vmax:g}): "
                         f"no mesh can be made from this volume (give a mesh file, or a rescale to HU)")
    low = np.float32(min(t - 1.0, float(data.min())))
    padded = np.pad(data, 1, mode="constant", constant_values=low)
    step = 1
    while data.size / step ** 3 > max_voxels:
        step += 1
    # Just below the threshold: a voxel exactly at it (integer CT values) stays inside, and no
    # vertex lands on a voxel centre, where marching cubes makes degenerate, non-manifold triangles.
    level = t - 1e-3 * max(1.0, abs(t))
    verts, faces, _n, _v = measure.marching_cubes(padded, level=level, step_size=step, allow_degenerate=False)
    ijk = verts.astype(float) - 1.0  # undo the padding
    A = np.asarray(vol.T_model_from_voxel, float)
    pts_model_mm = ijk @ A[:3, :3].T + A[:3, 3]
    mesh = trimesh.Trimesh(pts_model_mm, faces.astype(np.int64), process=True)
    if min_component_fraction > 0 and len(mesh.faces):
        # drop specks (noise, loose trabeculae): components under a fraction of the largest one
        lab = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
        counts = np.bincount(lab)
        keep = counts[lab] >= min_component_fraction * counts.max()
        if not keep.all():
            mesh.update_faces(keep)
            mesh.remove_unreferenced_vertices()
    if mesh.volume < 0:  # winding follows the voxel axes: a mirrored affine turns it inside out
        mesh.invert()
    return mesh
