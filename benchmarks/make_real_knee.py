"""Build the shipped real knee ``resources/real_knee/`` from two Apache-2.0 subjects.

Sources (``../shared/data``, both from the opensim-jam-org/jam-resources repository):

* femur: ``dm_knee/femur.stl`` (Grand Challenge subject DM, full femur, metres, OpenSim
  frame femur_r: origin at the hip, X anterior, Y superior, Z lateral);
* tibia + fibula (+ patella): ``lenhart_knee/{tibia,fibula,patella}.stl`` (the healthy
  knee of Lenhart et al. 2015, metres, frames tibia_proximal_r / patella_r).

What this script does (printing every number it decides on):

1. converts to mm and moves the femur into the **knee frame**: femur_r translated so that
   its knee joint centre (-6.33, -426.67, -1.34) mm is the origin (axes unchanged: X
   anterior, Y superior, Z lateral, right knee);
2. crops the femur with a plane ``y = CROP_ABOVE_JOINT_MM`` (clean planar cut, capped by a
   fan from the section's centroid, so the mesh stays closed);
3. places the tibia + fibula under the femur: the automatic anatomical frames
   (:func:`core.knee.anatomy.femur_acs` / :func:`~core.knee.anatomy.tibia_acs`) are aligned
   (flexion, internal rotation, anterior and medial translation 0: long and mediolateral
   axes aligned, plateau centred under the condyles), then the proximal translation and a
   small adduction are solved so that the closest femur-tibia distance over each
   compartment is ``GAP_MM`` (cartilage); an isotropic tibia scale is applied only if the
   widths disagree badly (``SCALE_IF_RATIO_OUTSIDE``);
   the patella is placed in front of the trochlea (its own frame's axes kept, moved so that
   its closest distance to the femur is ``PATELLA_GAP_MM``, at the trochlea's height);
4. decimates each bone (vtkQuadricDecimation) to a size fit to ship and measures the
   symmetric surface error (RMS / max over area-uniform samples);
5. writes ``resources/real_knee/{femur,tibia,patella}.stl`` (binary STL, mm, knee frame;
   the tibia includes the fibula as a second component), ``LICENSE``, ``README.md``; the
   ``ligament_endpoints.csv`` beside them is written by ``benchmarks/make_knee_template.py``
   (this knee is the packaged knee template: PCL and deep MCL from the DM OpenSim model, ACL by
   the Staubli rule),
   ``LICENSE`` (the sources' Apache-2.0 text), ``README.md`` (attribution and the numbers).

Run: ``python benchmarks/make_real_knee.py [--shared ../shared/data] [--out resources/real_knee]``.
"""
from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

import numpy as np
import trimesh

from core.knee.anatomy import femur_acs, tibia_acs
from core.knee.kinematics import (
    JointCoordinates,
    grood_suntay,
    relative_pose_from_joint,
)

REPO = Path(__file__).resolve().parents[1]
#: Knee joint centre of subject DM in femur_r (mm); tibia_r's origin at full extension.
JOINT_CENTRE_FEMUR_R_MM = np.array([-6.33, -426.67, -1.34])
#: Femur kept below this height above the joint centre (knee frame y, mm).
CROP_ABOVE_JOINT_MM = 165.0
#: Target closest femur-tibia distance per compartment (cartilage gap), mm.
GAP_MM = 4.0
PATELLA_GAP_MM = 4.0
#: Tibial plateau width / femoral epicondylar width of one knee is about 0.9 (the plateau is
#: narrower than the epicondyles); outside this range the tibia is scaled isotropically to the middle.
SCALE_IF_RATIO_OUTSIDE = (0.85, 0.97)
#: Target triangle counts (binary STL: 84 + 50 bytes per triangle).
TARGET_TRIANGLES = {"femur": 16000, "tibia": 16000, "patella": 5000}
SIDE = "right"


# ----------------------------------------------------------------------------- mesh helpers

def load_mm(path: Path) -> trimesh.Trimesh:
    m = trimesh.load(str(path), force="mesh", process=True)
    m.apply_scale(1000.0)
    return m


def clip_below(mesh: trimesh.Trimesh, y_cut_mm: float) -> trimesh.Trimesh:
    """The part of a surface with ``y <= y_cut_mm``; crossing triangles are clipped, new
    vertices shared between the two faces of each cut edge (so the result stays manifold)."""
    V = np.asarray(mesh.vertices, float).copy()
    V[np.abs(V[:, 1] - y_cut_mm) < 1e-6, 1] -= 1e-5        # no vertex exactly on the plane
    below = V[:, 1] < y_cut_mm
    new_v, edge_vid = [], {}

    def cut_vertex(a, b):
        k = (min(a, b), max(a, b))
        if k not in edge_vid:
            t = (y_cut_mm - V[a, 1]) / (V[b, 1] - V[a, 1])
            edge_vid[k] = len(V) + len(new_v)
            new_v.append(V[a] + t * (V[b] - V[a]))
        return edge_vid[k]

    faces = []
    for f in np.asarray(mesh.faces):
        inside = below[f]
        n_in = int(inside.sum())
        if n_in == 3:
            faces.append(list(f))
        elif n_in == 0:
            continue
        else:
            # rotate so that the lone vertex (inside if n_in == 1, outside if 2) comes first
            lone = int(np.flatnonzero(inside if n_in == 1 else ~inside)[0])
            a, b, c = f[lone], f[(lone + 1) % 3], f[(lone + 2) % 3]
            ab, ac = cut_vertex(a, b), cut_vertex(a, c)
            if n_in == 1:
                faces.append([a, ab, ac])
            else:
                faces += [[ab, b, c], [ab, c, ac]]
    allv = np.vstack([V, np.array(new_v).reshape(-1, 3)])
    out = trimesh.Trimesh(allv, np.array(faces), process=False)
    out.remove_unreferenced_vertices()
    return out


def cap_planar_cut(mesh: trimesh.Trimesh, y_cut_mm: float) -> trimesh.Trimesh:
    """Keep ``y <= y_cut_mm`` (clean planar cut) and close the section with :func:`fill_boundaries`.

    Parameters
    ----------
    mesh : closed surface (mm).
    y_cut_mm : height of the cutting plane (normal +y).
    """
    return fill_boundaries(clip_below(mesh, y_cut_mm))


def fill_boundaries(cut: trimesh.Trimesh) -> trimesh.Trimesh:
    """Close every boundary loop of a surface with a fan from the loop's centroid.

    Closed when each loop is star-shaped from its centroid (a long-bone section, a small hole).
    """
    # boundary edges: directed edges whose reverse is absent
    e = cut.edges  # (3F, 2), directed as in the faces
    key = {tuple(x) for x in e.tolist()}
    boundary = [tuple(x) for x in e.tolist() if (x[1], x[0]) not in key]
    nxt = {a: b for a, b in boundary}
    if len(nxt) != len(boundary):
        raise RuntimeError("boundary is not a set of simple loops")
    V = np.asarray(cut.vertices, float)
    new_v, new_f = [V], [np.asarray(cut.faces)]
    n_v = len(V)
    seen = set()
    for start in list(nxt):
        if start in seen:
            continue
        loop = [start]
        seen.add(start)
        while nxt[loop[-1]] != start:
            loop.append(nxt[loop[-1]])
            seen.add(loop[-1])
        c = V[loop].mean(axis=0)
        new_v.append(c[None])
        ci = n_v
        n_v += 1
        # the mesh's face uses edge (a, b); the cap face uses (b, a) -> consistent orientation
        new_f.append(np.array([[loop[(i + 1) % len(loop)], loop[i], ci] for i in range(len(loop))]))
    out = trimesh.Trimesh(np.vstack(new_v), np.vstack(new_f), process=True)
    out.fix_normals()
    return out


def decimate(mesh: trimesh.Trimesh, n_triangles: int) -> trimesh.Trimesh:
    """Quadric decimation (VTK) of each connected component to ~``n_triangles`` in total."""
    import vtk
    from vtk.util.numpy_support import (
        numpy_to_vtk,
        numpy_to_vtkIdTypeArray,
        vtk_to_numpy,
    )

    if len(mesh.faces) <= n_triangles:
        return mesh.copy()
    parts = mesh.split(only_watertight=False)
    total = sum(len(p.faces) for p in parts)
    out = []
    for p in parts:
        target = max(200, round(n_triangles * len(p.faces) / total))
        pts = vtk.vtkPoints()
        pts.SetData(numpy_to_vtk(np.ascontiguousarray(p.vertices, float), deep=True))
        cells = vtk.vtkCellArray()
        cells.SetData(numpy_to_vtkIdTypeArray(np.arange(0, 3 * len(p.faces) + 1, 3, dtype=np.int64), deep=True),
                      numpy_to_vtkIdTypeArray(np.asarray(p.faces, np.int64).ravel(), deep=True))
        pd = vtk.vtkPolyData()
        pd.SetPoints(pts)
        pd.SetPolys(cells)
        dec = vtk.vtkQuadricDecimation()
        dec.SetInputData(pd)
        dec.SetTargetReduction(max(0.0, 1.0 - target / len(p.faces)))
        dec.VolumePreservationOn()
        dec.Update()
        tri = vtk.vtkTriangleFilter()
        tri.SetInputConnection(dec.GetOutputPort())
        tri.Update()
        r = tri.GetOutput()
        v = vtk_to_numpy(r.GetPoints().GetData()).astype(float)
        f = vtk_to_numpy(r.GetPolys().GetConnectivityArray()).reshape(-1, 3)
        q = trimesh.Trimesh(v, f, process=True)
        q.fix_normals()
        out.append(q)
    return trimesh.util.concatenate(out) if len(out) > 1 else out[0]


def surface_error_mm(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 20000) -> tuple[float, float]:
    """Symmetric surface distance (RMS, max; mm) from area-uniform samples on both meshes."""
    d = []
    for s, t in ((a, b), (b, a)):
        p, _ = trimesh.sample.sample_surface(s, n, seed=0)
        d.append(trimesh.proximity.closest_point(t, p)[1])
    d = np.concatenate(d)
    return float(np.sqrt(np.mean(d ** 2))), float(d.max())


def to_acs(pts_mm: np.ndarray, T_model_from_acs: np.ndarray) -> np.ndarray:
    return (np.asarray(pts_mm, float) - T_model_from_acs[:3, 3]) @ T_model_from_acs[:3, :3]


def apply(T: np.ndarray, pts_mm: np.ndarray) -> np.ndarray:
    return np.asarray(pts_mm, float) @ T[:3, :3].T + T[:3, 3]


# ----------------------------------------------------------------------------- placement

def plateau_vertices(tibia_only: trimesh.Trimesh, T_tib_from_tacs: np.ndarray) -> dict:
    """Plateau vertices (tibia frame) per compartment: top 12 mm, upward-facing, by side of the spines."""
    V = np.asarray(tibia_only.vertices, float)
    N = np.asarray(tibia_only.vertex_normals, float)
    q = to_acs(V, T_tib_from_tacs)
    up = N @ T_tib_from_tacs[:3, 1]
    top = q[:, 1] > q[:, 1].max() - 12.0
    sel = top & (up > 0.5)
    lat = q[:, 2] > 0 if SIDE == "right" else q[:, 2] < 0
    return {"lateral": V[sel & lat], "medial": V[sel & ~lat]}


def compartment_gaps_mm(femur: trimesh.Trimesh, plateau_femur_frame: dict) -> dict:
    """Closest femur distance (mm) of each compartment's plateau points (femur frame)."""
    return {c: float(trimesh.proximity.closest_point(femur, p)[1].min()) for c, p in plateau_femur_frame.items()}


def place_tibia(femur, T_fem_from_facs, tibia_only, T_tib_from_tacs, gap_mm):
    """``T_knee_from_tibia`` aligning the ACS and seating both compartments at ``gap_mm``.

    Solves proximal translation and adduction (Gauss-Newton on the two compartment
    gaps); flexion, internal rotation, anterior and medial translation are 0.
    """
    plat = plateau_vertices(tibia_only, T_tib_from_tacs)

    def pose(prox, add):
        return relative_pose_from_joint(JointCoordinates(0.0, add, 0.0, 0.0, prox, 0.0),
                                        T_fem_from_facs, T_tib_from_tacs, SIDE)

    def gaps(x):
        T = pose(*x)
        g = compartment_gaps_mm(femur, {c: apply(T, p) for c, p in plat.items()})
        return np.array([g["medial"], g["lateral"]])

    x = np.array([-40.0, 0.0])
    for _ in range(12):
        r = gaps(x) - gap_mm
        if np.max(np.abs(r)) < 0.02:
            break
        J = np.empty((2, 2))
        for k, h in enumerate((0.2, 0.1)):
            dx = np.zeros(2)
            dx[k] = h
            J[:, k] = (gaps(x + dx) - gap_mm - r) / h
        x = x - np.linalg.lstsq(J, r, rcond=None)[0]
    return pose(*x), x, gaps(x)


def min_distance_and_penetration(a: trimesh.Trimesh, b: trimesh.Trimesh) -> tuple[float, int]:
    """Closest distance of b's vertices to a (mm) and how many of them lie inside a."""
    d = trimesh.proximity.closest_point(a, b.vertices)[1]
    near = d < 10.0
    inside = int(np.sum(a.contains(b.vertices[near]))) if np.any(near) else 0
    return float(d.min()), inside


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=str(REPO.parent / "shared" / "data"), help="the shared data folder")
    ap.add_argument("--out", default=str(REPO / "resources" / "real_knee"), help="output folder")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    src = Path(args.shared)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    report = []

    def say(s=""):
        print(s)
        report.append(s)

    # 1-2. femur: mm, knee frame, planar crop
    fem_full = load_mm(src / "dm_knee" / "femur.stl")
    fem_full.apply_translation(-JOINT_CENTRE_FEMUR_R_MM)
    femur = cap_planar_cut(fem_full, CROP_ABOVE_JOINT_MM)
    say(f"femur: {len(fem_full.faces)} -> {len(femur.faces)} triangles after the cut at y = "
        f"{CROP_ABOVE_JOINT_MM:g} mm above the joint centre; watertight {femur.is_watertight}, "
        f"length {np.ptp(femur.vertices[:, 1]):.1f} mm")
    T_fem_from_facs = femur_acs(femur, SIDE)
    q = to_acs(femur.vertices, T_fem_from_facs)
    fem_width_mm = float(np.ptp(q[q[:, 1] < q[:, 1].min() + 30.0, 2]))

    # 3. tibia (+ fibula) in tibia_proximal_r
    tib = load_mm(src / "lenhart_knee" / "tibia.stl")
    fib = load_mm(src / "lenhart_knee" / "fibula.stl")
    n_fib = len(fib.faces)
    fib_parts = fib.split(only_watertight=False)
    fib = max(fib_parts, key=lambda p: p.area)
    fib = fill_boundaries(fib)
    say(f"fibula: kept the largest of {len(fib_parts)} components ({n_fib} -> {len(fib.faces)} triangles, "
        f"the others are zero-area triangles), holes filled: watertight {fib.is_watertight}")
    tib_body = trimesh.util.concatenate([tib, fib])
    T_tib_from_tacs = tibia_acs(tib_body, SIDE)
    qt = to_acs(tib.vertices, T_tib_from_tacs)
    tib_width_mm = float(np.ptp(qt[qt[:, 1] > qt[:, 1].max() - 15.0, 2]))
    ratio = tib_width_mm / fem_width_mm
    scale = 1.0
    if not SCALE_IF_RATIO_OUTSIDE[0] <= ratio <= SCALE_IF_RATIO_OUTSIDE[1]:
        scale = 0.5 * sum(SCALE_IF_RATIO_OUTSIDE) / ratio      # to the middle of the range
    say(f"widths: femoral condyles {fem_width_mm:.1f} mm (distal 30 mm, ACS z), tibial plateau "
        f"{tib_width_mm:.1f} mm (top 15 mm): ratio {ratio:.3f}; tibia scale {scale:.3f}"
        + (" (widths disagree: scaled isotropically)" if scale != 1.0 else " (not scaled)"))
    if scale != 1.0:
        for m in (tib, fib):
            m.apply_scale(scale)
        tib_body = trimesh.util.concatenate([tib, fib])
        T_tib_from_tacs = tibia_acs(tib_body, SIDE)
    T_knee_from_tib, (prox_mm, add_deg), g = place_tibia(femur, T_fem_from_facs, tib, T_tib_from_tacs, GAP_MM)
    say(f"tibia placed: ACS aligned, proximal {prox_mm:.2f} mm, adduction {add_deg:.2f} deg; "
        f"closest femur distance medial {g[0]:.2f} mm, lateral {g[1]:.2f} mm")
    for m in (tib, fib):
        m.apply_transform(T_knee_from_tib)

    # patella: own axes kept; in front of the trochlea at the gap
    pat = load_mm(src / "lenhart_knee" / "patella.stl")
    pat.apply_scale(scale)                      # the tibia's subject: same scale
    pat.apply_translation(-pat.centroid)
    qf = to_acs(femur.vertices, T_fem_from_facs)
    ant = qf[(qf[:, 1] > 10.0) & (qf[:, 1] < 40.0) & (np.abs(qf[:, 2]) < 10.0)]
    target = np.array([ant[:, 0].max() + 12.0, 28.0, 0.0])     # in the femoral ACS
    pat.apply_translation(apply(T_fem_from_facs, target[None])[0])
    ax = T_fem_from_facs[:3, 0]
    for _ in range(20):
        d = float(trimesh.proximity.closest_point(femur, pat.vertices)[1].min())
        if abs(d - PATELLA_GAP_MM) < 0.05:
            break
        pat.apply_translation(-(d - PATELLA_GAP_MM) * ax)
    say(f"patella: closest femur distance {d:.2f} mm (in front of the trochlea)")

    # 4. decimation
    tibia = trimesh.util.concatenate([tib, fib])
    full = {"femur": femur, "tibia": tibia, "patella": pat}
    shipped = {}
    for b, m in full.items():
        d = decimate(m, TARGET_TRIANGLES[b])
        rms, mx = surface_error_mm(m, d)
        shipped[b] = d
        say(f"{b}: {len(m.faces)} -> {len(d.faces)} triangles, surface error RMS {rms:.3f} mm, max {mx:.3f} mm; "
            f"components {len(d.split(only_watertight=False))}, watertight {d.is_watertight}")

    # checks on the shipped meshes
    Tf = femur_acs(shipped["femur"], SIDE)
    Tt = tibia_acs(shipped["tibia"], SIDE)
    jc = grood_suntay(np.eye(4), np.eye(4), Tf, Tt, SIDE)
    say("shipped pose (automatic ACS of the shipped meshes): " + ", ".join(
        f"{k} {float(v):.2f}" for k, v in zip(jc.__dataclass_fields__, jc.as_array())))
    tib_only = max(shipped["tibia"].split(only_watertight=False), key=lambda p: p.area)
    g2 = compartment_gaps_mm(shipped["femur"], plateau_vertices(tib_only, Tt))
    dmin, n_in = min_distance_and_penetration(shipped["femur"], shipped["tibia"])
    say(f"shipped gaps: medial {g2['medial']:.2f} mm, lateral {g2['lateral']:.2f} mm; closest tibia vertex "
        f"{dmin:.2f} mm from the femur, {n_in} tibia vertices inside the femur")

    # 5. files
    for b, m in shipped.items():
        m.export(str(out / f"{b}.stl"), file_type="stl")
        say(f"wrote {b}.stl ({(out / (b + '.stl')).stat().st_size / 1e6:.2f} MB)")
    say("ligament endpoints: run benchmarks/make_knee_template.py next (it writes ligament_endpoints.csv)")
    shutil.copyfile(src / "lenhart_knee" / "LICENSE", out / "LICENSE")
    (out / "README.md").write_text(_readme(report, scale), encoding="utf-8")
    print(f"done in {time.perf_counter() - t0:.1f} s")
    return 0


def _readme(report: list, scale: float) -> str:
    scaled = (f"scaled isotropically by {scale:.3f} (the two subjects' widths disagree: see the build\nlog) and "
              if scale != 1.0 else "")
    return f"""# A real right knee (femur, tibia + fibula, patella) for the demo and the tests

**Attribution.** Derived from the opensim-jam-org/jam-resources repository (Apache License 2.0,
see `LICENSE` beside this file): `femur.stl` from the femur of the "Grand Challenge" subject DM
(knee_tka/grand_challenge/DM, `femur.stl`); `tibia.stl` (tibia + fibula) and `patella.stl` from the
healthy knee of the Lenhart et al. 2015 model (models/knee_healthy/lenhart2015, Geometry
`lenhart2015-R-{{tibia,fibula,patella}}-bone.stl`). Modified by the kneetrack project with
`benchmarks/make_real_knee.py`: converted from metres to mm, the femur cropped with a plane
{CROP_ABOVE_JOINT_MM:g} mm above the knee joint centre and capped, the tibia, fibula and patella
(another subject) {scaled}moved rigidly under / in front of the femur, the fibula's zero-area
stray triangles dropped and its holes filled, the tibia and patella decimated.
It is a composite of two people, not one subject's knee.

**Frame** (all files, mm, binary STL): the **knee frame** = subject DM's OpenSim femur_r frame
translated so that its knee joint centre (-6.33, -426.67, -1.34) mm (femur_r) is the origin:
X anterior, Y superior, Z lateral (right knee). The bones are at a natural extended pose
(automatic anatomical frames aligned, cartilage gap {GAP_MM:g} mm per compartment). `tibia.stl`
holds the tibia and the fibula (two closed components).
`ligament_endpoints.csv`: ACL, PCL, deep MCL attachments (ligament,bone,x_mm,y_mm,z_mm, knee
frame), written by `benchmarks/make_knee_template.py` (this knee is kneetrack's knee template): PCL
and deep MCL at the centroids of the fibre attachments of subject DM's OpenSim JAM model
(jam-resources, Apache-2.0; the tibial ones mapped through the knee frame and snapped onto this
tibia), the ACL's tibial footprint by the Staubli & Rauschning (1994) rule, its femoral footprint
on the lateral notch wall.

## Build log

```
""" + "\n".join(report) + "\n```\n"


if __name__ == "__main__":
    raise SystemExit(main())
