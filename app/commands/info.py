"""``kneetrack info TRIAL``: summarise a trial folder and list the problems found."""
from __future__ import annotations

import argparse

import numpy as np

from core.io.trial import load_trial, problems


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "info", help="describe a trial (cameras, frames, timeline, bones) and list problems",
        description="Read TRIAL (trial.toml or its folder), validate it and print its cameras "
                    "(image size, frames, frame rate, source distance), timeline, bones (volume "
                    "shape and spacing, mesh triangles) and any problems found.")
    p.add_argument("trial", metavar="TRIAL", help="trial.toml or the folder holding it")
    p.add_argument("--strict", action="store_true", help="exit 1 if any problem is found")
    p.set_defaults(func=run)


def _fmt_s(x: float) -> str:
    return f"{x:.6g}"


def run(args: argparse.Namespace) -> int:
    trial = load_trial(args.trial)
    tl = trial.timeline()
    print(f"trial: {trial.name}  ({trial.path})")
    print(f"side: {trial.side}")
    print(f"cameras: {len(trial.cameras)}")
    for c in trial.cameras:
        cam = c.camera
        n = len(trial.frames(c.name))
        dist_mm = float(np.linalg.norm(cam.source_world_mm))
        kind = "video" if trial.frames(c.name).is_video else "frames"
        print(f"  {c.name}: {cam.width_px}x{cam.height_px} px, {n} {kind} at {_fmt_s(c.frame_rate_hz)} Hz, "
              f"first frame at {_fmt_s(c.first_frame_time_s)} s, source {dist_mm:.1f} mm from origin "
              f"(calibration {c.calibration_path.name})")
    if tl.n_instants:
        span = f"{_fmt_s(tl.times_s[0])} .. {_fmt_s(tl.times_s[-1])} s"
    else:
        span = "empty"
    print(f"timeline: {tl.n_instants} instants ({span}), {tl.kind}")
    print(f"bones: {len(trial.bones)}")
    for b in trial.bones:
        vol = trial.load_volume(b.name)
        mesh = trial.load_mesh(b.name)
        sp = "x".join(f"{s:.3g}" for s in vol.spacing_mm)
        shape = "x".join(str(s) for s in vol.shape)
        mask = ", mask" if vol.mask is not None else ""
        print(f"  {b.name}: volume {shape} voxels, spacing {sp} mm{mask} ({b.volume_path.name}); "
              f"mesh {len(mesh.faces)} triangles ({b.mesh_path.name})")
    found = problems(trial)
    if found:
        print(f"problems: {len(found)}")
        for f in found:
            print(f"  - {f}")
    else:
        print("problems: none")
    return 1 if (found and args.strict) else 0
