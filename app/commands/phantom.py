"""``kneetrack phantom OUT_DIR``: write the built-in phantom trial (or one built from real bone meshes,
``--bones DIR``), its truth and initial guesses; ``--realism`` and single knobs set the image formation."""
from __future__ import annotations

import argparse
import sys

from core.errors import InputError
from core.phantom import MOTIONS, VIEWS, write_phantom
from core.phantom.mesh_knee import CT_MODES

#: ``--bones builtin``: the shipped real knee (resources/real_knee).
BUILTIN = "builtin"


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "phantom", help="generate the built-in knee phantom (trial folder + truth + init)",
        description="Generate a procedural right knee (femur, tibia + fibula), its motion and simulated "
                    "fluoroscopy, and write OUT_DIR/trial (a kneetrack trial folder), OUT_DIR/truth "
                    "(true poses, kinematics, ligament points, shape) and OUT_DIR/init (initial guesses "
                    "at instant 0).")
    p.add_argument("out_dir", metavar="OUT_DIR", help="output folder (must be empty unless --force)")
    p.add_argument("--views", choices=VIEWS, default="ml",
                   help="camera set-up: single-plane mediolateral, synchronous or interleaved biplane (default ml)")
    p.add_argument("--frames", type=int, default=30, metavar="N", help="frames per camera (default 30)")
    p.add_argument("--seed", type=int, default=0, metavar="S", help="random seed (default 0)")
    p.add_argument("--size", type=int, default=512, metavar="PX", help="image width = height in pixels (default 512)")
    p.add_argument("--motion", choices=MOTIONS, default="flexion", help="motion profile (default flexion)")
    p.add_argument("--contact", choices=("prescribed", "seated"), default="prescribed",
                   help="prescribed: all six joint components as the profile says (a condyle may float); "
                        "seated: proximal translation and adduction keep both condyles on their plateaus")
    p.add_argument("--side", choices=("right", "left"), default=None,
                   help="which knee (default right; with --bones: from the _r / _l in the file names)")
    p.add_argument("--voxel", type=float, default=0.8, metavar="MM", help="CT voxel size in mm (default 0.8)")
    g = p.add_argument_group(
        "real bones", "build the knee from femur / tibia (+ fibula, patella) meshes given in one frame (e.g. the "
                      "scanner frame); the CT sub-volumes (cortical shell, cancellous texture, partial volume) are "
                      "made from the surfaces, the model frame of the trial is the mesh frame")
    g.add_argument("--bones", metavar="DIR", default=None,
                   help="folder of femur.*, tibia.*, fibula.*, patella.* (STL/PLY/OBJ; names may carry a prefix "
                        "and _l/_r, e.g. TLEM2_CT_femur_r.stl), or a path prefix DIR/NAME_ selecting DIR/NAME_*; "
                        f"'{BUILTIN}': the real knee shipped with kneetrack (resources/real_knee, the demo's knee; "
                        "its ligament endpoints are copied beside trial.toml)")
    for b in ("femur", "tibia", "fibula", "patella"):
        g.add_argument(f"--{b}", metavar="FILE", default=None, help=f"{b} mesh file (overrides --bones)")
    g.add_argument("--bones-units", choices=("auto", "mm", "m"), default="auto",
                   help="mesh units (default auto: metres when the femur is < 3 units long, reported)")
    g.add_argument("--cortex", type=float, default=1.5, metavar="MM",
                   help="cortical shell thickness at the joint, mm (3x in the diaphysis; default 1.5)")
    g.add_argument("--ct", choices=tuple(CT_MODES), default="same",
                   help="the CT the DRR uses vs the anatomy the radiographs are rendered from: 'same' (default: "
                        "the CT itself, an inverse crime), 'air' (radiographs from a 0.4 mm anatomy, the CT "
                        "0.8 mm with a 0.6-voxel blur, air around the bone: a masked CT), 'soft' (the same with "
                        "40 HU soft tissue around the bone: an unmasked CT crop); --bones only")
    x = p.add_argument_group(
        "image formation", "--realism L sets all knobs (0 = bones only, sharp, noise-free; 1 = the default; "
                           "2-3 = more blur, scatter, noise, soft tissue and a smaller field); the single "
                           "options override it")
    x.add_argument("--realism", type=float, default=None, metavar="L", help="preset level 0..3 (default 1)")
    x.add_argument("--blur-px", type=float, default=None, metavar="PX", help="detector blur, Gaussian sigma in pixels")
    x.add_argument("--blur-mm", type=float, default=None, metavar="MM",
                   help="detector blur, Gaussian sigma in mm in the plane of the knee (overrides --blur-px)")
    x.add_argument("--focal-spot", type=float, default=None, metavar="MM",
                   help="focal-spot size (FWHM, mm): blur grows with the magnification")
    x.add_argument("--scatter", type=float, default=None, metavar="F", help="scatter fraction of the primary")
    x.add_argument("--noise", type=float, default=None, metavar="N",
                   help="noise level relative to the default (photons = 4000 / N^2, read noise N gray; 0 = none)")
    x.add_argument("--photons", type=float, default=None, metavar="Q", help="quanta per pixel in air")
    x.add_argument("--gamma", type=float, default=None, help="display gamma (default 0.7)")
    x.add_argument("--display", choices=("log", "linear"), default=None, help="display curve (default log)")
    x.add_argument("--window", default=None, metavar="LO,HI",
                   help="display window percentiles inside the field (default 1,99.9)")
    x.add_argument("--fov", type=float, default=None, metavar="D",
                   help="image-intensifier field diameter as a fraction of the width (default 0.96; 0 = no circle)")
    x.add_argument("--soft-tissue", type=float, default=None, metavar="S",
                   help="soft-tissue attenuation factor (0 = bones only, default 1)")
    p.add_argument("--force", action="store_true", help="write into a non-empty OUT_DIR, replacing files")
    p.add_argument("--quiet", action="store_true", help="no progress messages")
    p.set_defaults(func=run)


def _progress(quiet: bool):
    if quiet or not sys.stderr.isatty():
        return None
    return lambda msg: print(f"\r  {msg:<40s}", end="", file=sys.stderr, flush=True)


#: command-line option (argparse dest) -> simulate_radiograph keyword, for the knobs passed as they are
_DIRECT_KNOBS = {"blur_px": "blur_px", "blur_mm": "blur_mm", "focal_spot": "focal_spot_mm",
                 "scatter": "scatter_fraction", "photons": "photons", "gamma": "gamma", "display": "display"}


def xray_options(args: argparse.Namespace) -> dict:
    """Single image-formation knobs given on the command line -> simulate_radiograph keywords."""
    o = {kw: getattr(args, dest) for dest, kw in _DIRECT_KNOBS.items() if getattr(args, dest) is not None}
    if args.noise is not None:           # N: 4000 / N^2 photons and N gray levels of read noise; 0 = none
        o["noise"] = args.noise > 0
        if args.noise > 0:
            o.setdefault("photons", 4000.0 / args.noise ** 2)
            o["read_noise_gray"] = 1.0 * args.noise
    if args.window is not None:
        try:
            lo, hi = (float(t) for t in args.window.split(","))
        except ValueError:
            raise InputError(f"--window must be LO,HI percentiles, got {args.window!r}") from None
        o["window_percentiles"] = (lo, hi)
    if args.fov is not None:
        o["fov_circle"] = args.fov > 0
        if args.fov > 0:
            o["fov_diameter"] = args.fov
    if args.soft_tissue is not None:
        o["soft_tissue"] = args.soft_tissue > 0
        o["soft_tissue_density"] = args.soft_tissue
    return o


def run(args: argparse.Namespace) -> int:
    prog = _progress(args.quiet)
    if args.realism is not None and not 0.0 <= args.realism <= 3.0:
        raise InputError(f"--realism must be in 0..3, got {args.realism}")
    files = {b: getattr(args, b) for b in ("femur", "tibia", "fibula", "patella") if getattr(args, b)}
    mesh_kw = {}
    bones_dir = args.bones
    builtin = bones_dir == BUILTIN
    if builtin:
        from resources import resource_path
        bones_dir = resource_path("real_knee")
    if bones_dir or files:
        mesh_kw = dict(bones_dir=bones_dir, bones=files or None, bones_units=args.bones_units,
                       ct_options={"cortical_thickness_mm": args.cortex, **CT_MODES[args.ct]})
    elif args.ct != "same":
        raise InputError("--ct air|soft needs mesh bones (--bones DIR|builtin)")
    res = write_phantom(args.out_dir, views=args.views, n_frames=args.frames, seed=args.seed,
                        image_size_px=args.size, motion=args.motion, contact=args.contact, side=args.side,
                        voxel_size_mm=args.voxel, overwrite=args.force, progress=prog,
                        realism=args.realism, **mesh_kw, **xray_options(args))
    if builtin:
        import shutil
        src = bones_dir / "ligament_endpoints.csv"
        if src.is_file() and not files:
            shutil.copyfile(src, res.trial_toml.parent / src.name)
            res.notes.append(f"ligament endpoints: {src.name} of the built-in knee, copied beside trial.toml")
    if prog:
        print("\r" + " " * 44 + "\r", end="", file=sys.stderr)
    print(res.summary())
    return 0
