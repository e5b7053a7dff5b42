"""Phantom knee from real bone meshes: CT sub-volumes made from femur / tibia (+ fibula, patella) surfaces.

Input: one mesh per bone (STL / PLY / OBJ), **all in one frame** (e.g. the
scanner frame of the CT or MRI they were segmented from), in mm or metres.
The fibula (a separate file, or a second component of the tibia file) belongs
to the tibia's rigid body; the patella is an optional extra body that is only
rendered (a distractor in the radiographs), riding on the femur.

CT sub-volumes, as a segmented CT would show them (per bone):

1. **Clean-up**: connected components of the mesh whose area is below
   ``min_component_area_frac`` (2 %) of the largest are dropped (stray
   fragments; the fibula, ~30 % of a tibia, is kept).
2. **Inside test** on a fine grid (``supersample`` points per CT voxel and
   axis, default 2): ray parity along each of the three grid axes, per
   component (components are OR-ed, so overlapping shells stay inside), and a
   2-of-3 majority vote, so a hole in a non-watertight mesh only spoils the
   rays through it along one axis.
3. **Partial volume**: the fine inside mask is averaged into the CT voxel
   (occupancy 0..1), so rim voxels get intermediate HU.
4. **HU**: ``AIR_HU`` (-1000) outside the bone (the crop holds bone only, no
   soft tissue); a cortical shell ``cortical_hu`` (1500 +- 40 HU) of
   ``cortical_thickness_mm`` (1.5 mm at the joint, 3x that in the diaphysis,
   > 70 mm from the joint line along the anatomical long axis); a textured
   cancellous interior (300 HU + smooth seeded noise of ~80 HU sd) blending
   into marrow (40 HU) in the diaphysis. Depth below the surface is the
   Euclidean distance transform of the CT-level inside mask.
   ``HU = AIR_HU + occupancy * (tissue_hu - AIR_HU)``.

Frames: the CT grid is axis-aligned in the **mesh frame** (``T_mesh_from_voxel``
= diag(voxel) + origin). The in-memory :class:`MeshKnee` holds volumes and
meshes in each bone's **automatic anatomical frame** (ACS,
:func:`core.knee.anatomy.femur_acs` / :func:`~core.knee.anatomy.tibia_acs`, or
frames given by the caller), exactly like the procedural :class:`~core.phantom.shapes.Knee`,
so motion and X-ray simulation are shared; ``T_mesh_from_acs`` maps them back
and the written trial's model frame is the mesh frame. ``joint_ct`` holds the
Grood-Suntay coordinates of the meshes' own relative pose (the motion starts
there). The patella volume is in the femoral ACS at the meshes' pose.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh
from numba import njit
from scipy.ndimage import distance_transform_edt, gaussian_filter

from core.errors import InputError
from core.geometry.volume import Volume
from core.io.meshes import MESH_SUFFIXES, read_mesh
from core.phantom.shapes import AIR_HU

__all__ = ["MeshKnee", "make_mesh_knee", "find_bone_files", "load_bone_meshes", "clean_mesh",
           "occupancy_grid", "ct_volume_from_mesh", "ct_blur", "MESH_BONES"]

#: Bones that can be given (fibula joins the tibia; patella is an extra rendered body).
MESH_BONES = ("femur", "tibia", "fibula", "patella")
_SIDE_TOKENS = {"r": "right", "right": "right", "l": "left", "left": "left"}


# ----------------------------------------------------------------------------- files

#: CT realism modes (``kneetrack phantom --ct``, the benchmarks' ``--ct``): :func:`make_mesh_knee`
#: options. 'same': the radiographs are rendered from the CT volumes themselves (an "inverse
#: crime"); 'air' / 'soft': from a 0.4 mm anatomy while the CT is 0.8 mm with partial volume and a
#: 0.6-voxel Gaussian PSF, its background air (a segmented / masked CT) or 40 HU (an unmasked crop).
CT_MODES = {
    "same": {},
    "air": dict(anatomy_voxel_mm=0.4, ct_blur_sigma_vox=0.6),
    "soft": dict(anatomy_voxel_mm=0.4, ct_blur_sigma_vox=0.6, ct_background_hu=40.0),
}


def _tokens(stem: str) -> list[str]:
    return [t for t in re.split(r"[_\-.\s]+", stem.lower()) if t]


def side_from_name(path) -> str | None:
    """'right' / 'left' from a ``_r`` / ``_l`` (or ``right`` / ``left``) token in a file name, else None."""
    for t in reversed(_tokens(Path(path).stem)):
        if t in _SIDE_TOKENS:
            return _SIDE_TOKENS[t]
    return None


def find_bone_files(path, side: str | None = None) -> dict:
    """Mesh files per bone in a folder, or among the files starting with a path prefix.

    Parameters
    ----------
    path : a folder (its files ``femur.*``, ``tibia.*``, ``fibula.*``, ``patella.*``,
        or names with the bone as one ``_``-separated token, e.g. ``TLEM2_CT_femur_r.stl``),
        or a prefix ``DIR/NAME_`` selecting ``DIR/NAME_*``.
    side : 'right' | 'left' | None: keeps files whose name has that side token
        (or none), to choose one knee of a folder holding both.

    Returns
    -------
    dict bone -> Path (femur and tibia required).
    """
    p = Path(path)
    if p.is_dir():
        folder, prefix = p, ""
    elif p.parent.is_dir() and p.name:
        folder, prefix = p.parent, p.name.lower()
    else:
        raise InputError(f"{p}: bones folder not found")
    files = sorted(f for f in folder.iterdir()
                   if f.is_file() and f.suffix.lower() in MESH_SUFFIXES and f.name.lower().startswith(prefix))
    out = {}
    for bone in MESH_BONES:
        cand = [f for f in files if bone in _tokens(f.stem[len(prefix):] if prefix else f.stem)]
        if side is not None:
            cand = [f for f in cand if side_from_name(f) in (None, side)]
        if len(cand) > 1:
            names = ", ".join(f.name for f in cand)
            raise InputError(f"{p}: several {bone} meshes ({names}); give a name prefix "
                             f"(e.g. {folder / (cand[0].stem.split(bone)[0])}) or --side")
        if cand:
            out[bone] = cand[0]
    for bone in ("femur", "tibia"):
        if bone not in out:
            raise InputError(f"{p}: no {bone} mesh (a file named {bone}.stl/.ply/.obj or *_{bone}_*)")
    return out


def load_bone_meshes(bones: dict, units: str = "auto") -> tuple[dict, float, str]:
    """Read meshes and convert to mm.

    Parameters
    ----------
    bones : bone -> path or ``trimesh.Trimesh`` (one frame for all).
    units : 'mm' | 'm' | 'auto' (metres when the femur's largest extent is < 3 units).

    Returns
    -------
    (meshes: bone -> Trimesh in mm, scale_to_mm, message about the units)
    """
    meshes = {}
    for b, m in bones.items():
        if b not in MESH_BONES:
            raise InputError(f"unknown bone {b!r} (expected one of {', '.join(MESH_BONES)})")
        meshes[b] = m.copy() if isinstance(m, trimesh.Trimesh) else read_mesh(m)
    ext = float(np.max(meshes["femur"].extents))
    if units == "auto":
        units = "m" if ext < 3.0 else "mm"
        msg = (f"bone units: metres detected (femur extent {ext:.3f}), scaled to mm" if units == "m"
               else f"bone units: mm (femur extent {ext:.1f})")
    elif units in ("mm", "m"):
        msg = f"bone units: {units} (given)"
    else:
        raise InputError(f"bones units must be 'mm', 'm' or 'auto', got {units!r}")
    s = 1000.0 if units == "m" else 1.0
    if s != 1.0:
        for m in meshes.values():
            m.apply_scale(s)
    return meshes, s, msg


def clean_mesh(mesh: trimesh.Trimesh, min_component_area_frac: float = 0.02) -> list:
    """Connected components (list of Trimesh, largest first) with area >= the fraction of the largest."""
    parts = mesh.split(only_watertight=False)
    if len(parts) == 0:
        parts = [mesh]
    parts = sorted(parts, key=lambda q: -q.area)
    a0 = parts[0].area
    return [q for q in parts if q.area >= min_component_area_frac * a0]


# ----------------------------------------------------------------------------- inside test

@njit(cache=True)
def _parity_toggles(tri, lo, hi, tog, carry):
    """Ray-parity toggles along axis 0 for rays through the grid columns (j, k).

    ``tri`` (F, 3, 3): triangle vertices in fine-grid index coordinates (ray axis
    first). Only the box ``lo <= index < hi`` is filled: ``tog`` has shape
    ``hi - lo``; a crossing before ``lo[0]`` toggles ``carry[j, k]`` instead.
    After ``tog[0] ^= carry`` an XOR-accumulate along axis 0 gives the parity.
    """
    for f in range(tri.shape[0]):
        ax, ay, az = tri[f, 0, 0], tri[f, 0, 1], tri[f, 0, 2]
        bx, by, bz = tri[f, 1, 0], tri[f, 1, 1], tri[f, 1, 2]
        cx, cy, cz = tri[f, 2, 0], tri[f, 2, 1], tri[f, 2, 2]
        j0 = max(int(np.ceil(min(ay, by, cy))), lo[1])
        j1 = min(int(np.floor(max(ay, by, cy))), hi[1] - 1)
        if j0 > j1:
            continue
        k0 = max(int(np.ceil(min(az, bz, cz))), lo[2])
        k1 = min(int(np.floor(max(az, bz, cz))), hi[2] - 1)
        if k0 > k1:
            continue
        det = (by - ay) * (cz - az) - (cy - ay) * (bz - az)
        if abs(det) < 1e-12:
            continue
        for j in range(j0, j1 + 1):
            for k in range(k0, k1 + 1):
                w1 = ((j - ay) * (cz - az) - (cy - ay) * (k - az)) / det
                w2 = ((by - ay) * (k - az) - (j - ay) * (bz - az)) / det
                w0 = 1.0 - w1 - w2
                if w0 < 0.0 or w1 < 0.0 or w2 < 0.0:
                    continue
                x = w0 * ax + w1 * bx + w2 * cx
                first = int(np.floor(x)) + 1          # first grid point after the crossing
                if first <= lo[0]:
                    carry[j - lo[1], k - lo[2]] ^= 1
                elif first < hi[0]:
                    tog[first - lo[0], j - lo[1], k - lo[2]] ^= 1


def _parity_inside(tri_idx: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """Inside mask (2-of-3 vote of the axis parities) of one closed-ish shell on a grid box."""
    votes = np.zeros(tuple(hi - lo), np.uint8)
    for a in range(3):
        order = [a] + [k for k in range(3) if k != a]
        t = np.ascontiguousarray(tri_idx[:, :, order])
        lo_p, hi_p = lo[order], hi[order]
        tog = np.zeros(tuple(hi_p - lo_p), np.uint8)
        carry = np.zeros(tuple(hi_p[1:] - lo_p[1:]), np.uint8)
        _parity_toggles(t, lo_p.astype(np.int64), hi_p.astype(np.int64), tog, carry)
        tog[0] ^= carry
        ins = np.bitwise_xor.accumulate(tog, axis=0)
        votes += np.transpose(ins, np.argsort(order))
    return votes >= 2


def occupancy_grid(parts: list, voxel_size_mm: float, *, supersample: int = 2, margin_vox: int = 3,
                   max_fine_voxels: int = 24_000_000, bounds_mm=None):
    """Fraction of each CT voxel inside the bone (partial volume), on an axis-aligned grid.

    Parameters
    ----------
    parts : list of Trimesh components (mm, mesh frame), OR-ed.
    voxel_size_mm : CT voxel size (isotropic).
    supersample : fine points per CT voxel and axis (``supersample ** 3`` per voxel).
    margin_vox : empty voxels around the bone.
    max_fine_voxels : the fine grid is processed in slabs along its longest axis of at most this size.
    bounds_mm : optional (2, 3) box (mesh frame) the grid is cropped to (e.g. the
        part of a long bone the camera sees); None: the whole bone.

    Returns
    -------
    occ : (I, J, K) float32 in [0, 1].
    T_mesh_from_voxel : (4, 4) affine (diag(voxel), origin), mesh frame.
    """
    v = float(voxel_size_mm)
    f = int(supersample)
    if f < 1:
        raise InputError(f"supersample must be >= 1, got {supersample}")
    V = np.vstack([np.asarray(q.vertices, float) for q in parts])
    lo_mm, hi_mm = V.min(0), V.max(0)
    if bounds_mm is not None:
        b = np.asarray(bounds_mm, float)
        lo_mm, hi_mm = np.maximum(lo_mm, b[0]), np.minimum(hi_mm, b[1])
        if np.any(hi_mm <= lo_mm):
            raise InputError("occupancy_grid: the crop box misses the bone")
    # grid origin off the mesh's round coordinates (no column exactly on an edge)
    origin = lo_mm - margin_vox * v - np.array([0.1234, 0.2345, 0.3456]) * v
    n = np.ceil((hi_mm - origin) / v).astype(int) + margin_vox + 1
    h = v / f
    fine_origin = origin - 0.5 * (v - h)
    nf = n * f
    L = int(np.argmax(n))
    plane = int(np.prod(nf)) // int(nf[L])
    slab_ct = max(1, int(max_fine_voxels // max(plane * f, 1)))
    tris = [(np.asarray(q.triangles, float) - fine_origin) / h for q in parts]
    occ = np.zeros(tuple(n), np.float32)
    for s0 in range(0, int(n[L]), slab_ct):
        s1 = min(int(n[L]), s0 + slab_ct)
        lo = np.zeros(3, np.int64)
        hi = nf.astype(np.int64).copy()
        lo[L], hi[L] = s0 * f, s1 * f
        ins = np.zeros(tuple(hi - lo), bool)
        for t in tris:
            ins |= _parity_inside(t, lo, hi)
        shp = tuple(hi - lo)
        blk = ins.reshape(shp[0] // f, f, shp[1] // f, f, shp[2] // f, f).mean(axis=(1, 3, 5), dtype=np.float32)
        sl = [slice(None)] * 3
        sl[L] = slice(s0, s1)
        occ[tuple(sl)] = blk
    A = np.eye(4)
    A[:3, :3] = np.diag([v, v, v])
    A[:3, 3] = origin
    return occ, A


# ----------------------------------------------------------------------------- HU

def _smoothstep(e0, e1, x):
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _outside_distance_mm(occ: np.ndarray, v: float) -> np.ndarray:
    """Lower bound (mm, >= 0) of each voxel's distance to the bone, from a 2x coarser grid.

    A voxel and the bone each lie within ``sqrt(3) v`` of their 2x2x2 block's
    centre, so the coarse centre-to-centre distance minus ``2 sqrt(3) v`` never
    exceeds the true distance (safe for empty-space skipping).
    """
    n = np.array(occ.shape)
    pad = [(0, int(k % 2)) for k in n]
    o = np.pad(occ > 0.0, pad)
    m = o.shape
    blk = o.reshape(m[0] // 2, 2, m[1] // 2, 2, m[2] // 2, 2).any(axis=(1, 3, 5))
    d = distance_transform_edt(~blk, sampling=2.0 * v).astype(np.float32)
    d = np.maximum(d - np.float32(2.0 * np.sqrt(3.0) * v), 0.0)
    d = np.repeat(np.repeat(np.repeat(d, 2, axis=0), 2, axis=1), 2, axis=2)
    return d[:n[0], :n[1], :n[2]]


def ct_volume_from_mesh(parts: list, voxel_size_mm: float, rng: np.random.Generator, *,
                        T_mesh_from_acs=None, bone: str = "femur", supersample: int = 2,
                        cortical_thickness_mm: float = 1.5, cortical_hu: float = 1500.0,
                        cancellous_hu: float = 300.0, marrow_hu: float = 40.0, bounds_mm=None,
                        texture=None, return_texture: bool = False, background_hu: float = AIR_HU):
    """CT sub-volume (HU) of one bone from its surface components (module docstring).

    Parameters
    ----------
    parts : Trimesh components (mm, mesh frame).
    voxel_size_mm : isotropic CT voxel.
    rng : seeds the cancellous texture.
    T_mesh_from_acs : (4, 4) anatomical frame (its y axis and origin locate the
        diaphysis: > 70 mm from the origin along y, distally for the tibia and
        patella-free proximally for the femur); None: no diaphysis.
    bone : 'femur' | 'tibia' | 'patella'.
    cortical_thickness_mm, cortical_hu, cancellous_hu, marrow_hu : tissue model.
    bounds_mm : optional (2, 3) crop box in the mesh frame (:func:`occupancy_grid`).
    texture : optional ``(tex, tex2, T_mesh_from_voxel)`` of another grid (the
        ``return_texture`` output of an earlier call): its texture fields are
        sampled (trilinear) here instead of drawing new ones from ``rng``, so a
        finer "anatomy" volume carries the same trabecular pattern as the CT.
    return_texture : also return that ``(tex, tex2, T_mesh_from_voxel)``.
    background_hu : what surrounds the bone (partial volume mixes the surface voxels with
        it): air (default, a segmented / masked CT) or soft tissue (e.g. 40, an unmasked CT crop).

    Returns
    -------
    hu : (I, J, K) float32; T_mesh_from_voxel : (4, 4); sdf_mm : (I, J, K) float32
    (approximate signed distance to the surface, < 0 inside); occ : (I, J, K) float32;
    (+ the texture tuple when ``return_texture``).
    """
    v = float(voxel_size_mm)
    occ, A = occupancy_grid(parts, v, supersample=supersample, bounds_mm=bounds_mm)
    inside = occ >= 0.5
    depth = distance_transform_edt(inside, sampling=v).astype(np.float32) - np.float32(0.5 * v)
    sdf = np.where(inside, -np.maximum(depth, 0.0), _outside_distance_mm(occ, v)).astype(np.float32)
    # diaphysis weight from the anatomical long axis
    if T_mesh_from_acs is not None and bone in ("femur", "tibia"):
        T = np.asarray(T_mesh_from_acs, float)
        yax, o = T[:3, 1], T[:3, 3]
        ii, jj, kk = (np.arange(s, dtype=np.float32) for s in occ.shape)
        c = A[:3, 3] - o
        y = ((c @ yax) + (v * yax[0]) * ii[:, None, None] + (v * yax[1]) * jj[None, :, None]
             + (v * yax[2]) * kk[None, None, :]).astype(np.float32)
        if bone == "tibia":
            y = -y
        w_dia = _smoothstep(50.0, 90.0, y).astype(np.float32)
    else:
        w_dia = np.zeros(occ.shape, np.float32)
    t = np.float32(cortical_thickness_mm) * (1.0 + 2.0 * w_dia)
    if texture is None:
        tex = gaussian_filter(rng.standard_normal(occ.shape).astype(np.float32), 1.0)
        tex /= max(float(tex.std()), 1e-6)
        tex2 = gaussian_filter(rng.standard_normal(occ.shape).astype(np.float32), 3.0)
        tex2 /= max(float(tex2.std()), 1e-6)
    else:
        tex, tex2 = _sample_texture(texture, A, occ.shape)
    canc = cancellous_hu + 70.0 * tex + 40.0 * tex2
    interior = canc + (marrow_hu + 15.0 * tex - canc) * w_dia
    cort = cortical_hu + 40.0 * tex2
    cfrac = np.clip((depth - t) / np.float32(0.5 * v) + 0.5, 0.0, 1.0)
    tissue = cort + (interior - cort) * cfrac
    bg = np.float32(background_hu)
    hu = (bg + occ * (tissue - bg)).astype(np.float32)
    if return_texture:
        return hu, A, sdf, occ, (tex, tex2, A)
    return hu, A, sdf, occ


def _sample_texture(texture, A, shape):
    """Texture fields of another grid ``(tex, tex2, A_src)`` sampled at this grid's voxel centres."""
    from scipy.ndimage import map_coordinates
    tex_s, tex2_s, A_src = texture
    M = np.linalg.inv(np.asarray(A_src, float)) @ np.asarray(A, float)    # this voxel -> source voxel
    out = []
    for f in (tex_s, tex2_s):
        idx = [np.arange(n, dtype=np.float32) for n in shape]
        # axis-aligned grids (diagonal M): separable coordinates
        c = [M[a, a] * idx[a] + M[a, 3] for a in range(3)]
        g = np.meshgrid(*c, indexing="ij", sparse=False)
        out.append(map_coordinates(f, g, order=1, mode="nearest").astype(np.float32))
        del g
    return out[0], out[1]


def ct_blur(hu: np.ndarray, sigma_vox: float) -> np.ndarray:
    """A CT's point-spread function: Gaussian blur (sigma in voxels) of the attenuation, in HU."""
    if sigma_vox <= 0:
        return hu
    return gaussian_filter(hu.astype(np.float32), float(sigma_vox), mode="nearest").astype(np.float32)


def _visible_box(parts: list, T_mesh_from_acs, crop_mm: float):
    """(2, 3) mesh-frame box of the vertices within ``crop_mm`` of the ACS origin along the ACS y axis."""
    V = np.vstack([np.asarray(q.vertices, float) for q in parts])
    if T_mesh_from_acs is None or crop_mm is None or crop_mm <= 0:
        return np.array([V.min(0), V.max(0)])
    T = np.asarray(T_mesh_from_acs, float)
    y = (V - T[:3, 3]) @ T[:3, 1]
    sel = V[np.abs(y) <= crop_mm]
    if len(sel) == 0:
        return np.array([V.min(0), V.max(0)])
    return np.array([sel.min(0), sel.max(0)])


# ----------------------------------------------------------------------------- knee

@dataclass
class MeshKnee:
    """A phantom knee built from real meshes (drop-in for :class:`core.phantom.shapes.Knee`).

    Attributes
    ----------
    side : 'right' | 'left'.
    volumes : 'femur' | 'tibia' (| 'patella') -> Volume in the bone's ACS (femoral ACS for the patella).
    meshes : same keys -> Trimesh (mm, same frames); the tibia includes the fibula.
    T_mesh_from_acs : 'femur' | 'tibia' | 'patella' -> (4, 4): in-memory frame -> input mesh frame.
    joint_ct : (6,) Grood-Suntay coordinates of the meshes' relative pose (flexion_deg ... medial_mm).
    sources : bone -> input file (or '<mesh>').
    notes : lines for the summary (units, side, dropped fragments, ...).
    params : CT parameters, for truth/shape.toml.
    ligaments : empty (real meshes have no analytic attachments).
    sdf_grids : bone -> approximate signed distance grids (mm) for the simulator's empty-space skipping.
    soft_tissue_scale : size factor of the simulated soft-tissue envelope.
    occupancy : bone -> (I, J, K) float32 fraction of each voxel inside the bone.
    anatomy_volumes : bone -> Volume (same frames) the radiographs are rendered from when given
        (a finer "anatomy" than the CT, :func:`make_mesh_knee` ``anatomy_voxel_mm``); empty: the
        radiographs come from ``volumes`` themselves (an "inverse crime" for a DRR of ``volumes``).
    anatomy_sdf_grids : bone -> signed distance grids (mm) of ``anatomy_volumes``.
    anatomy_occupancy : bone -> bone fraction of each voxel of ``anatomy_volumes``.
    """

    side: str
    volumes: dict
    meshes: dict
    T_mesh_from_acs: dict
    joint_ct: np.ndarray
    sources: dict = field(default_factory=dict)
    notes: list = field(default_factory=list)
    params: dict = field(default_factory=dict)
    ligaments: dict = field(default_factory=dict)
    geometry: dict = field(default_factory=dict)
    sdf_grids: dict = field(default_factory=dict, repr=False)
    soft_tissue_scale: float = 1.0
    occupancy: dict = field(default_factory=dict, repr=False)
    anatomy_volumes: dict = field(default_factory=dict, repr=False)
    anatomy_sdf_grids: dict = field(default_factory=dict, repr=False)
    anatomy_occupancy: dict = field(default_factory=dict, repr=False)
    _sdf: dict = field(default_factory=dict, repr=False)
    shape = None
    #: :meth:`sdf` is exact to this distance from the bone's CT grid (beyond it, a lower bound).
    SDF_MARGIN_MM = 25.0

    def sdf(self, bone: str, pts_mm: np.ndarray) -> np.ndarray:
        """Signed distance (mm; < 0 inside) of points (..., 3) in ``bone``'s ACS to its surface.

        From the bone's occupancy on its CT grid (the 0.5 level; exact distance
        transform, trilinear between voxel centres: about a quarter voxel off
        the mesh; on a grid grown by :attr:`SDF_MARGIN_MM`).
        Used by :func:`core.phantom.contact.seat_condyles`.
        """
        from scipy.ndimage import map_coordinates
        vol = self.volumes[bone]
        sp = vol.spacing_mm
        pad = np.ceil(self.SDF_MARGIN_MM / sp).astype(int)     # the CT grid hugs the bone: grow it
        if bone not in self._sdf:
            inside = np.pad(np.asarray(self.occupancy[bone]) >= 0.5, [(int(k), int(k)) for k in pad])
            d_out = distance_transform_edt(~inside, sampling=sp)
            d_in = distance_transform_edt(inside, sampling=sp)
            half = 0.5 * float(np.mean(sp))    # distances between voxel centres -> to the boundary between them
            self._sdf[bone] = np.where(inside, -(d_in - half), d_out - half).astype(np.float32)
        pts = np.asarray(pts_mm, float)
        ijk = vol.model_to_voxel(pts.reshape(-1, 3)) + pad
        d = map_coordinates(self._sdf[bone], ijk.T, order=1, mode="nearest")
        return d.reshape(pts.shape[:-1])

    def anatomical_frames(self) -> dict:
        """bone -> (4, 4) ``T_model_from_anatomical`` of the in-memory bones (identity)."""
        return {b: np.eye(4) for b in ("femur", "tibia")}

    def patella_pose_in_femur(self, flexion_change_deg: float) -> np.ndarray:
        """(4, 4) ``T_facs_from_patella`` at a flexion change from the meshes' pose.

        The patella turns about the femoral ML axis (ACS z through the origin) by
        0.7 x the flexion change: a distractor that follows the trochlea, not a
        patellofemoral model.
        """
        from core.phantom.motion import relative_pose
        R = relative_pose(0.7 * float(flexion_change_deg), 0.0, 0.0, 0.0, 0.0, 0.0, side=self.side)
        R[:3, 3] = 0.0
        return R


def _check_one_frame(meshes: dict) -> None:
    """The femur and tibia must touch (bounding boxes within 30 mm): one frame, not body frames."""
    a, b = meshes["femur"].bounds, meshes["tibia"].bounds
    gap = np.maximum(0.0, np.maximum(a[0] - b[1], b[0] - a[1]))
    if float(np.linalg.norm(gap)) > 30.0:
        raise InputError(f"femur and tibia meshes are {np.linalg.norm(gap):.0f} mm apart: they must be "
                         f"given in one frame (e.g. the scanner frame), not in separate body frames")


def make_mesh_knee(bones: dict, voxel_size_mm: float = 0.8, *, side: str | None = None, seed: int = 0,
                   units: str = "auto", acs: dict | None = None, supersample: int = 2,
                   cortical_thickness_mm: float = 1.5, cortical_hu: float = 1500.0,
                   min_component_area_frac: float = 0.02, anatomy_voxel_mm: float | None = None,
                   anatomy_crop_mm: float = 130.0, anatomy_supersample: int = 1,
                   ct_blur_sigma_vox: float = 0.0, ct_background_hu: float = AIR_HU,
                   progress=None) -> MeshKnee:
    """Build a :class:`MeshKnee` from meshes in one frame (module docstring).

    Parameters
    ----------
    bones : bone -> path or Trimesh ('femur', 'tibia' required; 'fibula', 'patella' optional).
    voxel_size_mm : CT voxel size.
    side : 'right' | 'left' | None (from the ``_r`` / ``_l`` tokens of the file names, else right).
    seed : cancellous texture seed.
    units : 'mm' | 'm' | 'auto'.
    acs : optional bone -> (4, 4) ``T_mesh_from_acs`` for 'femur' / 'tibia' (default:
        the automatic ACS of :mod:`core.knee.anatomy` on the cleaned meshes).
    supersample, cortical_thickness_mm, cortical_hu : CT model (:func:`ct_volume_from_mesh`).
    min_component_area_frac : fragments smaller than this fraction of the largest component are dropped.
    anatomy_voxel_mm : None (default): the radiographs are rendered from the CT volumes
        themselves. A size (e.g. ``voxel_size_mm / 2``): they are rendered from a finer
        "anatomy" volume per bone instead (same tissue model and trabecular pattern, its own
        partial volume at this voxel, cropped to ``anatomy_crop_mm`` either side of the ACS
        origin along the long axis: what a ~250 mm field of view sees), so the CT the DRR
        uses is a sampled copy of the anatomy, not the anatomy itself (no "inverse crime").
    anatomy_crop_mm : half-length of the anatomy crop along each bone's ACS y axis.
    anatomy_supersample : inside-test points per anatomy voxel and axis (1: the anatomy's own
        surface is resolved to its voxel, trilinear between voxels; 2 costs 8x the time).
    ct_blur_sigma_vox : Gaussian point-spread blur (sigma, CT voxels) of the CT volumes
        (0 = none; e.g. 0.6 for a clinical CT's resolution); the CT mask grows with it.
    ct_background_hu : HU around the bone in the CT volumes (default air: segmented; e.g. 40:
        an unmasked CT crop in soft tissue, which then has no mask). The radiographs' anatomy
        keeps air around the bone (their soft tissue is the simulator's envelope).
    progress : optional callable(str).

    Returns
    -------
    MeshKnee
    """
    from core.knee.anatomy import femur_acs, tibia_acs
    from core.knee.kinematics import joint_from_relative_pose

    say = progress or (lambda s: None)
    if "femur" not in bones or "tibia" not in bones:
        raise InputError("bones: a femur and a tibia mesh are required")
    notes = []
    if side is None:
        sides = {side_from_name(p) for p in bones.values() if not isinstance(p, trimesh.Trimesh)} - {None}
        if len(sides) > 1:
            raise InputError("bones: file names mix _l and _r; give the side")
        side = sides.pop() if sides else "right"
        notes.append(f"side: {side} ({'from the file names' if sides is not None and side_from_name(str(bones['femur'])) else 'default, none in the file names'})")
    else:
        notes.append(f"side: {side} (given)")
    if side not in ("right", "left"):
        raise InputError(f"side must be 'right' or 'left', got {side!r}")
    meshes, _, msg = load_bone_meshes(bones, units)
    notes.append(msg)
    _check_one_frame(meshes)
    sources = {b: (str(p) if not isinstance(p, trimesh.Trimesh) else "<mesh>") for b, p in bones.items()}
    parts = {}
    for b, m in meshes.items():
        kept = clean_mesh(m, min_component_area_frac)
        n_all = len(m.split(only_watertight=False)) or 1
        if n_all > len(kept):
            notes.append(f"{b}: kept {len(kept)} of {n_all} components (dropped fragments < "
                         f"{100 * min_component_area_frac:.0f} % of the largest's area)")
        parts[b] = kept
    if "fibula" in parts:
        parts["tibia"] = parts["tibia"] + parts.pop("fibula")
    body = {b: trimesh.util.concatenate(parts[b]) if len(parts[b]) > 1 else parts[b][0] for b in parts}
    say("anatomical frames")
    if acs is not None:
        T_acs = {b: np.asarray(acs[b], float) for b in ("femur", "tibia")}
        notes.append("anatomical frames: given")
    else:
        try:
            T_f, info = femur_acs(body["femur"], side, return_info=True)
            T_t = tibia_acs(body["tibia"], side)
        except InputError as exc:
            raise InputError(f"automatic anatomical frames failed ({exc}); pass acs= frames") from None
        T_acs = {"femur": T_f, "tibia": T_t}
        notes.append("anatomical frames: automatic ACS (core.knee.anatomy)")
    T_acs["patella"] = T_acs["femur"]
    J0 = joint_from_relative_pose(np.linalg.inv(T_acs["femur"]) @ T_acs["tibia"], side).as_array()
    J0 = np.asarray(J0, float).reshape(-1)
    rng = np.random.default_rng(seed)
    volumes, out_meshes, grids, occs, anat, anat_grids, anat_occ = {}, {}, {}, {}, {}, {}, {}
    for b in ("femur", "tibia", "patella"):
        if b not in parts:
            continue
        say(f"{b} CT volume")
        hu, A, sdf, occ, tex = ct_volume_from_mesh(parts[b], voxel_size_mm, rng, T_mesh_from_acs=T_acs[b],
                                                   bone=b, supersample=supersample,
                                                   cortical_thickness_mm=cortical_thickness_mm,
                                                   cortical_hu=cortical_hu, return_texture=True,
                                                   background_hu=ct_background_hu)
        soft_bg = ct_background_hu > AIR_HU + 1.0
        if soft_bg and anatomy_voxel_mm is None and ct_blur_sigma_vox <= 0:
            raise InputError("ct_background_hu above air needs anatomy_voxel_mm or ct_blur_sigma_vox "
                             "(the radiographs are rendered from a bone-only anatomy)")
        T_acs_from_mesh = np.linalg.inv(T_acs[b])
        if anatomy_voxel_mm is not None:
            say(f"{b} anatomy volume ({float(anatomy_voxel_mm):g} mm)")
            box = _visible_box(parts[b], T_acs[b] if b != "patella" else None, anatomy_crop_mm)
            ahu, aA, asdf, aocc = ct_volume_from_mesh(parts[b], float(anatomy_voxel_mm), rng, T_mesh_from_acs=T_acs[b],
                                                   bone=b, supersample=anatomy_supersample,
                                                   cortical_thickness_mm=cortical_thickness_mm,
                                                   cortical_hu=cortical_hu, bounds_mm=box, texture=tex)
            anat[b] = Volume(ahu, T_acs_from_mesh @ aA, source=f"mesh phantom {b} anatomy")
            anat_grids[b] = asdf
            anat_occ[b] = aocc
        mask = None if soft_bg else occ > 0.0
        if ct_blur_sigma_vox > 0:
            if b not in anat:          # the radiographs keep the sharp tissue model
                if soft_bg:
                    hu_air, *_ = ct_volume_from_mesh(parts[b], voxel_size_mm, rng, T_mesh_from_acs=T_acs[b],
                                                     bone=b, supersample=supersample,
                                                     cortical_thickness_mm=cortical_thickness_mm,
                                                     cortical_hu=cortical_hu, texture=tex)
                    anat[b] = Volume(hu_air, T_acs_from_mesh @ A, source=f"mesh phantom {b} anatomy")
                else:
                    anat[b] = Volume(hu, T_acs_from_mesh @ A, source=f"mesh phantom {b} anatomy")
                anat_grids[b] = sdf
                anat_occ[b] = occ
            hu = ct_blur(hu, ct_blur_sigma_vox)
            if not soft_bg:
                mask = hu > np.float32(AIR_HU + 1.0)
        volumes[b] = Volume(hu, T_acs_from_mesh @ A, mask=mask, source=f"mesh phantom {b}")
        grids[b] = sdf
        occs[b] = occ
        out_meshes[b] = body[b].copy().apply_transform(T_acs_from_mesh)
    # soft-tissue envelope size: the procedural knee (scale 1) is ~80 mm wide at the condyles
    w = np.ptp(out_meshes["femur"].vertices[np.abs(out_meshes["femur"].vertices[:, 1]) < 15.0][:, 2]) \
        if np.any(np.abs(out_meshes["femur"].vertices[:, 1]) < 15.0) else 80.0
    scale = float(np.clip(w / 80.0, 0.8, 1.4))
    params = dict(voxel_size_mm=float(voxel_size_mm), supersample=int(supersample),
                  cortical_thickness_mm=float(cortical_thickness_mm), cortical_hu=float(cortical_hu),
                  cancellous_hu=300.0, marrow_hu=40.0, air_hu=float(AIR_HU),
                  min_component_area_frac=float(min_component_area_frac), soft_tissue_scale=scale)
    if ct_background_hu != AIR_HU:
        params.update(ct_background_hu=float(ct_background_hu))
    if anatomy_voxel_mm is not None or ct_blur_sigma_vox > 0:
        params.update(anatomy_voxel_mm=float(anatomy_voxel_mm) if anatomy_voxel_mm is not None else 0.0,
                      anatomy_crop_mm=float(anatomy_crop_mm), anatomy_supersample=int(anatomy_supersample),
                      ct_blur_sigma_vox=float(ct_blur_sigma_vox))
        notes.append("radiographs rendered from a finer anatomy volume than the CT" if anatomy_voxel_mm is not None
                     else "radiographs rendered from the (unblurred) CT tissue model")
    return MeshKnee(side, volumes, out_meshes, T_acs, J0, sources, notes, params, {}, {}, grids, scale, occs,
                    anat, anat_grids, anat_occ)
