"""Generate resources/knee_template/ from the shipped real knee (run once; output committed).

    python benchmarks/make_knee_template.py [--shared ../shared/data] [--force]

The knee template is the real knee of ``resources/real_knee`` (femur of subject DM, tibia +
fibula of the Lenhart et al. 2015 knee, Apache-2.0; built by ``benchmarks/make_real_knee.py``).
Writes, printing every number it decides on:

* ``femur.npz``, ``tibia.npz``: the template bones (knee frame, mm; arrays ``vertices_mm``
  float64 (V, 3) and ``faces`` int32 (F, 3)), read by :func:`core.knee.template.load_template`;
* ``ligament_endpoints.csv`` (also copied to ``resources/real_knee/``) from real anatomy:
  - **PCL** and **deep MCL**: the centroids of the fibre attachments of the OpenSim JAM model of
    subject DM (``dm_knee/ligaments.csv``: PCLal + PCLpm, MCLd). The femoral ones are on this
    very femur; the tibial ones are given in DM's tibia_r frame, which coincides with the knee
    frame at full extension, and are snapped onto the shipped tibia (the distance is printed);
  - **ACL** (DM is a TKA subject: no ACL in its model): tibial footprint centre by the
    radiographic rule of Stäubli & Rauschning (1994): 44 % of the plateau's anteroposterior
    depth from its anterior edge, 47.5 % of its mediolateral width from the medial edge, on the
    plateau surface; femoral footprint kept where the previous template put it (on the lateral
    condyle's notch wall, transferred by CPD from the procedural knee whose attachments follow
    published anatomy) and printed in the femoral ACS so it can be checked;
* ``template.toml``: names those files (and records their provenance);
* ``ratio_training.csv``: the training set of ``core.knee.ratio_model.default_ratio_model``:
  16 variants of the real knee (:func:`core.phantom.ratio_population.real_knee_variants`:
  size ~N(1, 6 %), anisotropy ~N(0, 5 %) per axis, attachments moved ~N(0, 3 mm) per axis,
  seed 1000) x 2 motions ('flexion', 'lunge', varied) x 40 instants; ``template.toml`` lists the
  ligaments predicted by the constant phi_CT instead (``ratio_constant``). No staple_knees data
  goes into it (CC BY-NC: never shipped); ``benchmarks/bench_ratio_model.py --population
  staple`` tests this shipped model on those real knees.
"""
from __future__ import annotations

import argparse
import csv
import io
import shutil
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.threads import limit_blas_threads  # noqa: E402

limit_blas_threads()

import trimesh  # noqa: E402

from core.io.atomic import atomic_write_bytes, atomic_write_text  # noqa: E402
from core.knee.anatomy import femur_acs, tibia_acs  # noqa: E402
from core.knee.ligaments import load_ligament_endpoints, save_ligament_endpoints  # noqa: E402
from core.knee.ratio_model import TRAINING_FILE, save_training_set  # noqa: E402
from core.knee.template import TEMPLATE_DIR, TEMPLATE_FILE, TEMPLATE_FORMAT  # noqa: E402
from core.phantom.ratio_population import mesh_population, real_knee_variants  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
REAL_KNEE = REPO / "resources" / "real_knee"
MESH_FILES = {"femur": "femur.npz", "tibia": "tibia.npz"}
#: DM's knee joint centre in its femur_r frame (mm): the knee frame's origin (make_real_knee.py).
JOINT_CENTRE_FEMUR_R_MM = np.array([-6.33, -426.67, -1.34])
#: Fibre-name prefixes of the DM model averaged into one attachment per ligament.
DM_FIBRES = {"PCL": ("PCLal", "PCLpm"), "MCL": ("MCLd",)}
#: Stäubli & Rauschning 1994: ACL tibial footprint centre (fractions of the plateau).
ACL_TIBIA_AP_FROM_ANTERIOR = 0.44
ACL_TIBIA_ML_FROM_MEDIAL = 0.475
N_SUBJECTS, N_FRAMES, SEED = 16, 40, 1000
#: Spread of the variants (real_knee_variants): attachment centres (mm per axis), anisotropy.
ATTACHMENT_SD_MM, ANISO_SD = 3.0, 0.05
#: Ligaments predicted with the constant ratio phi_CT (ConstantRatio): on the nine real staple knees
#: their forest trained on the variants was less accurate than phi_CT (bench_ratio_model.py).
RATIO_CONSTANT = ("ACL",)


def mesh_npz_bytes(mesh) -> bytes:
    """A mesh as compressed .npz bytes: ``vertices_mm`` (V, 3) float64, ``faces`` (F, 3) int32."""
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices_mm=np.asarray(mesh.vertices, np.float64),
                        faces=np.asarray(mesh.faces, np.int32))
    return buf.getvalue()


def apply(T, p):
    return np.asarray(p, float) @ T[:3, :3].T + T[:3, 3]


def dm_attachment(rows, prefixes, bone: str) -> np.ndarray:
    """Centroid (mm, knee frame) of the DM fibres' attachments on ``bone`` ('femur' | 'tibia')."""
    P = np.array([[float(r[k]) * 1000.0 for k in ("x_m", "y_m", "z_m")] for r in rows
                  if r["frame"].endswith(bone + "_r")
                  and any(r["ligament"].startswith(p) and r["ligament"][len(p):].isdigit() for p in prefixes)])
    c = P.mean(0)
    return c - JOINT_CENTRE_FEMUR_R_MM if bone == "femur" else c     # tibia_r = knee frame at extension


def acl_tibia_staubli(tibia: trimesh.Trimesh, T_tibia_from_tacs) -> tuple[np.ndarray, dict]:
    """ACL tibial footprint centre on the plateau (mm, tibia frame) by the Stäubli rule."""
    body = max(tibia.split(only_watertight=False), key=lambda m: m.area)     # the tibia, not the fibula
    q = apply(np.linalg.inv(T_tibia_from_tacs), body.vertices)
    top = q[q[:, 1] > q[:, 1].max() - 12.0]
    x = top[:, 0].max() - ACL_TIBIA_AP_FROM_ANTERIOR * np.ptp(top[:, 0])
    z = top[:, 2].min() + ACL_TIBIA_ML_FROM_MEDIAL * np.ptp(top[:, 2])
    if T_tibia_from_tacs[:3, 2] @ np.array([0, 0, 1.0]) < 0:     # ACS z points medially: mirror the rule
        z = top[:, 2].max() - ACL_TIBIA_ML_FROM_MEDIAL * np.ptp(top[:, 2])
    origin = apply(T_tibia_from_tacs, [[x, q[:, 1].max() + 20.0, z]])
    down = -T_tibia_from_tacs[:3, 1]
    hits, _, _ = body.ray.intersects_location(origin, down[None])
    p = hits[np.argmax(hits @ -down)]                       # the highest hit: the plateau surface
    return p, dict(ap_range_mm=(top[:, 0].min(), top[:, 0].max()), ml_range_mm=(top[:, 2].min(), top[:, 2].max()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shared", default=str(REPO.parent / "shared" / "data"), help="the shared data folder")
    ap.add_argument("--force", action="store_true", help="replace existing files")
    args = ap.parse_args(argv)
    femur = trimesh.load(REAL_KNEE / "femur.stl")
    tibia = trimesh.load(REAL_KNEE / "tibia.stl")
    Tf, Tt = femur_acs(femur, "right"), tibia_acs(tibia, "right")
    rows = list(csv.DictReader(open(Path(args.shared) / "dm_knee" / "ligaments.csv", encoding="utf-8")))
    old = load_ligament_endpoints(REAL_KNEE / "ligament_endpoints.csv")
    lig = {}
    for name, prefixes in DM_FIBRES.items():
        pf, pt = dm_attachment(rows, prefixes, "femur"), dm_attachment(rows, prefixes, "tibia")
        sf, df, _ = trimesh.proximity.closest_point(femur, pf[None])
        st, dt, _ = trimesh.proximity.closest_point(tibia, pt[None])
        lig[name] = (sf[0], st[0])
        print(f"{name}: DM fibre centroids snapped onto the femur ({df[0]:.2f} mm) and the tibia ({dt[0]:.2f} mm)")
    acl_t, info = acl_tibia_staubli(tibia, Tt)
    lig = {"ACL": (old["ACL"][0], acl_t), **lig}
    print(f"ACL tibia (Staubli rule; plateau AP {info['ap_range_mm'][0]:.1f}..{info['ap_range_mm'][1]:.1f} mm, "
          f"ML {info['ml_range_mm'][0]:.1f}..{info['ml_range_mm'][1]:.1f} mm in the tibial ACS): "
          f"{np.round(apply(np.linalg.inv(Tt), acl_t[None])[0], 2)} (ACS), moved "
          f"{np.linalg.norm(acl_t - old['ACL'][1]):.1f} mm from the previous template's")
    print(f"ACL femur (kept): {np.round(apply(np.linalg.inv(Tf), old['ACL'][0][None])[0], 2)} in the femoral ACS")
    for n, (pf, pt) in lig.items():
        print(f"  {n}: length at the shipped (extended) pose {np.linalg.norm(pf - pt):.1f} mm")

    for bone, name in MESH_FILES.items():
        atomic_write_bytes(TEMPLATE_DIR / name, mesh_npz_bytes(femur if bone == "femur" else tibia),
                           overwrite=args.force)
    save_ligament_endpoints(TEMPLATE_DIR / "ligament_endpoints.csv", lig, overwrite=args.force)
    shutil.copyfile(TEMPLATE_DIR / "ligament_endpoints.csv", REAL_KNEE / "ligament_endpoints.csv")
    lines = ["# Generic knee template (core.knee.template): right-side femur and tibia (+ fibula) meshes",
             "# (knee frame, mm; exact float64 vertices) with ligament endpoints, generated by",
             "# benchmarks/make_knee_template.py from the shipped real knee (resources/real_knee:",
             "# femur of subject DM, tibia + fibula of Lenhart et al. 2015; Apache-2.0, see its README).",
             f'format = "{TEMPLATE_FORMAT}"', 'side = "right"',
             f'femur_mesh = "{MESH_FILES["femur"]}"', f'tibia_mesh = "{MESH_FILES["tibia"]}"',
             'ligaments = "ligament_endpoints.csv"',
             "# Ligaments whose L3D/L2D is predicted by the constant phi_CT (core.knee.ratio_model.ConstantRatio):",
             "# their forest was less accurate than phi_CT on the nine real staple knees (bench_ratio_model.py).",
             "ratio_constant = [" + ", ".join(f'"{n}"' for n in RATIO_CONSTANT) + "]", "",
             "# Provenance only (not read at run time).",
             "[generated_from]",
             'bones = "resources/real_knee (femur.stl, tibia.stl)"',
             'PCL = "centroid of PCLal + PCLpm fibre attachments, OpenSim JAM model of subject DM"',
             'MCL = "centroid of MCLd fibre attachments, OpenSim JAM model of subject DM"',
             f'ACL_tibia = "Staubli & Rauschning 1994: {ACL_TIBIA_AP_FROM_ANTERIOR:g} AP from anterior, '
             f'{ACL_TIBIA_ML_FROM_MEDIAL:g} ML from medial"',
             'ACL_femur = "lateral notch wall, kept from the previous (procedural) template"',
             f'ratio_training = "{N_SUBJECTS} real-knee variants x 2 motions x {N_FRAMES} instants, seed {SEED}"']
    atomic_write_text(TEMPLATE_DIR / TEMPLATE_FILE, "\n".join(lines) + "\n", overwrite=args.force)
    knees = real_knee_variants(femur, tibia, lig, N_SUBJECTS, seed=SEED, attachment_sd_mm=ATTACHMENT_SD_MM,
                               aniso_sd=ANISO_SD)
    subjects = mesh_population(knees, N_FRAMES, seed=SEED, progress=print)
    save_training_set(TEMPLATE_DIR / TRAINING_FILE, subjects, overwrite=args.force)
    print(f"wrote {TEMPLATE_DIR}/{TEMPLATE_FILE}, {', '.join(MESH_FILES.values())}, ligament_endpoints.csv "
          f"(and {REAL_KNEE}/ligament_endpoints.csv) and {TRAINING_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
