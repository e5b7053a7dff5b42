"""``kneetrack ssm build`` / ``kneetrack ssm reconstruct``: bones without CT (statistical shape model)."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

from core.errors import InputError, OutputExistsError


def add_parser(sub) -> None:
    p = sub.add_parser("ssm", help="statistical shape model: build one, reconstruct a bone from static X-ray pairs",
                       description="Bones without CT: build a statistical shape model of the femur or tibia from "
                                   "meshes, or reconstruct a subject's bone from 1-3 static biplane pairs.")
    ss = p.add_subparsers(dest="ssm_command", metavar="SUBCOMMAND")
    b = ss.add_parser("build", help="build a shape model (.npz) from bone meshes",
                      description="Correspond every mesh to the packaged template (rigid ICP, then non-rigid CPD), "
                                  "align (similarity GPA: size is a separate parameter; --gpa rigid keeps it in the modes) and PCA. Sides come from _l/_r in the file names. The tibia "
                                  "model is the tibia alone (fibula and fragments dropped).")
    b.add_argument("meshes", nargs="+", help="bone meshes (STL/PLY/OBJ, mm), one bone type")
    b.add_argument("--bone", required=True, choices=["femur", "tibia"], help="which bone the meshes are")
    b.add_argument("--out", required=True, metavar="MODEL", help="model file to write (.npz)")
    b.add_argument("--mirror-left", action="store_true", help="mirror left bones to right (needed to mix sides)")
    b.add_argument("--side", choices=["right", "left"], default=None,
                   help="side of meshes whose names carry no _l/_r token")
    b.add_argument("--max-modes", type=int, default=20, help="modes kept (at most meshes - 1; default 20)")
    b.add_argument("--gpa", choices=["similarity", "rigid"], default="similarity",
                   help="similarity (default): sizes normalised, the reconstruction fits a separate isotropic "
                        "size; rigid: size is part of the modes")
    b.add_argument("--force", action="store_true", help="replace an existing MODEL")
    b.set_defaults(func=run_build)
    r = ss.add_parser("reconstruct", help="reconstruct a bone from static biplane pairs",
                      description="Two-phase fit (pose + modes 1-10, then modes 11-20) of the model's DRR to the "
                                  "static pairs of TRIAL (frame k of its first two cameras = pair k), the pairs "
                                  "co-registered by lead beads. Writes BONE.stl, BONE.nii.gz (pseudo-CT), "
                                  "BONE.tra, coefficients, landmarks, ligament endpoints and a report into DIR.")
    r.add_argument("trial", help="trial.toml (or its folder) of the static pairs")
    r.add_argument("--model", required=True, help="shape model (.npz) of the bone")
    r.add_argument("--bone", required=True, choices=["femur", "tibia"])
    r.add_argument("--pairs", type=int, default=2, metavar="N", help="use pairs 0..N-1 (default 2)")
    r.add_argument("--init", required=True, metavar="INIT_DIR",
                   help="folder with BONE.tra whose line 1 is the mean shape's pose in pair 0")
    r.add_argument("--out", required=True, metavar="DIR", help="output folder")
    r.add_argument("--beads", default=None, metavar="CSV", help="manual bead list pair,camera,bead,u_px,v_px "
                                                                 "instead of detecting the beads")
    r.add_argument("--optimizer", default="cmaes", choices=["cmaes", "ga"])
    r.add_argument("--image-px", type=int, default=160, help="image width the cost is computed at (default 160)")
    r.add_argument("--evals", type=int, default=None, metavar="N", help="phase-1 evaluation budget (default 2400)")
    r.add_argument("--seed", type=int, default=0)
    r.add_argument("--force", action="store_true", help="replace existing outputs in DIR")
    r.set_defaults(func=run_reconstruct)
    p.set_defaults(func=lambda args: (p.print_help(), 1)[1])


def run_build(args) -> int:
    from core.io.meshes import MESH_SUFFIXES
    from core.ssm.build import build_from_meshes, training_meshes
    from core.ssm.model import compactness, save_model

    out = Path(args.out)
    if out.exists() and not args.force:
        raise OutputExistsError(f"{out}: already exists (use --force to replace it)")
    if out.suffix.lower() != ".npz":
        raise InputError(f"{out}: the model file must end in .npz")
    for m in args.meshes:
        if Path(m).suffix.lower() not in MESH_SUFFIXES:
            raise InputError(f"{m}: not a mesh file (expected .stl, .ply or .obj)")
    meshes = training_meshes(args.meshes, mirror_left=args.mirror_left, side=args.side, bone=args.bone)
    t0 = time.perf_counter()
    gen = build_from_meshes(meshes, args.bone, max_modes=args.max_modes, scale=args.gpa == "similarity")
    while True:
        try:
            i, n, name, rms = next(gen)
            print(f"[{i}/{n}] {name}: corresponded (CPD residual {rms:.2f} mm)", file=sys.stderr, flush=True)
        except StopIteration as stop:
            model = stop.value
            break
    save_model(out, model, overwrite=args.force)
    c = compactness(model)
    print(f"wrote {out}: {args.bone}, {len(meshes)} meshes, {model.n_modes} modes, {model.n_vertices} vertices; "
          f"variance explained by 1/5/10/20 modes: " + " / ".join(f"{100 * c[k]:.0f}%" for k in (1, 5, 10, 20))
          + f" ({time.perf_counter() - t0:.0f} s)")
    return 0


def run_reconstruct(args) -> int:
    from core.io.trial import load_trial
    from core.ssm.model import load_model
    from core.ssm.reconstruct import ReconOptions, reconstruct
    from core.ssm.static_trial import check_outputs, load_static_pairs, read_init_pose, write_reconstruction

    check_outputs(args.out, args.bone, args.force)
    model = load_model(args.model)
    if model.bone != args.bone:
        raise InputError(f"{args.model}: a {model.bone} model, but --bone {args.bone}")
    trial = load_trial(args.trial)
    T0 = read_init_pose(args.init, args.bone)
    pairs, beads = load_static_pairs(trial, args.pairs, beads_csv=args.beads)
    for k, (n, r, f) in enumerate(zip(beads.n_beads, beads.triangulation_rms_mm, beads.fit_rms_mm)):
        print(f"pair {k}: {n} beads, triangulation residual {r:.3f} mm RMS"
              + (f", fit to pair 0 {f:.3f} mm RMS" if k else ""), file=sys.stderr)
    opts = ReconOptions(optimizer=args.optimizer, image_px=args.image_px, seed=args.seed)
    if args.evals:
        opts.phase1_evals = int(args.evals)
    last = [0.0]

    def progress(p):
        now = time.perf_counter()
        if now - last[0] > 1.0:
            last[0] = now
            print(f"\rphase {p.phase}: {p.n_evals} evaluations, cost {p.best_cost:.4f}", end="", file=sys.stderr,
                  flush=True)

    res = reconstruct(model, pairs, T0, options=opts, side=trial.side, progress=progress)
    print("", file=sys.stderr)
    paths = write_reconstruction(args.out, args.bone, model, res, pairs, n_instants=trial.timeline().n_instants,
                                 bead_report=beads, overwrite=args.force)
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    print(json.dumps({"bone": args.bone, "pairs": len(pairs), "cost": round(res.cost, 4),
                      "size_factor": round(res.size_factor, 4), "n_evals": res.n_evals,
                      "time_s": round(res.time_s, 1)}))
    return 0
