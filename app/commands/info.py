"""``kneetrack info TRIAL``: summarise a trial folder and list the problems found."""
from __future__ import annotations

import argparse

import numpy as np

from app.commands.trial_arg import add_cfg_options, load_trial_arg
from core.io.trial import problems
from core.registration.similarity import decide_sequence_polarity

#: At most this many instants are listed one by one (then the first and last few).
_MAX_LISTED = 12


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "info", help="describe a trial (cameras, frames, timeline, bones) and list problems",
        description="Read TRIAL (trial.toml or its folder, or an Autoscoper .cfg), validate it and print its "
                    "cameras (image size, frames and their numbers, frame rate, source distance), timeline "
                    "(each instant's time and frames; each camera's radiograph polarity as tracking decides it with "
                    "polarity = auto), bones (volume shape, spacing and value range, mesh "
                    "triangles) and any problems found.")
    p.add_argument("trial", metavar="TRIAL", help="trial.toml or the folder holding it, or an Autoscoper .cfg")
    p.add_argument("--strict", action="store_true", help="exit 1 if any problem is found")
    add_cfg_options(p)
    p.set_defaults(func=run)


def _fmt_s(x: float) -> str:
    return f"{x:.6g}"


def _numbers_text(nums) -> str:
    nums = [int(n) for n in nums]
    if len(nums) <= 8:
        return ", ".join(map(str, nums))
    return f"{', '.join(map(str, nums[:3]))}, ..., {', '.join(map(str, nums[-2:]))}"


def run(args: argparse.Namespace) -> int:
    trial = load_trial_arg(args.trial, args)
    tl = trial.timeline()
    ac = trial.autoscoper
    print(f"trial: {trial.name}  ({trial.path})")
    if ac is not None:
        v = f"{ac.version[0]}.{ac.version[1]}" + ("" if ac.has_version else " (no Version line)")
        if trial.path != ac.path:
            print(f"autoscoper cfg: {ac.path}")
        print(f"autoscoper cfg version {v}: render resolution {ac.render_resolution[0]}x{ac.render_resolution[1]}, "
              f"optimization offsets {' '.join(f'{x:g}' for x in ac.optimization_offsets)} (kept, not used "
              f"by kneetrack's tracking); .tra files in Autoscoper's volume frame")
    print(f"side: {trial.side}")
    print(f"cameras: {len(trial.cameras)}")
    for c in trial.cameras:
        cam = c.camera
        seq = trial.frames(c.name)
        n = len(seq)
        dist_mm = float(np.linalg.norm(cam.source_world_mm))
        kind = "video" if seq.is_video else "frames"
        nums = trial.frame_numbers(c.name)
        numbered = f" (numbers {_numbers_text(nums)} from the file names)" if nums is not None else ""
        print(f"  {c.name}: {cam.width_px}x{cam.height_px} px, {n} {kind}{numbered} at {_fmt_s(c.frame_rate_hz)} Hz, "
              f"first frame at {_fmt_s(c.first_frame_time_s)} s, source {dist_mm:.1f} mm from origin "
              f"(calibration {c.calibration_path.name})")
        if n:
            print(f"    radiograph polarity (tracking.polarity = \"auto\"): {decide_sequence_polarity(seq).text()}")
    if tl.n_instants:
        span = f"{_fmt_s(tl.times_s[0])} .. {_fmt_s(tl.times_s[-1])} s"
    else:
        span = "empty"
    print(f"timeline: {tl.n_instants} instants ({span}), {tl.kind}")
    listed = list(range(tl.n_instants))
    if len(listed) > _MAX_LISTED:
        listed = listed[:_MAX_LISTED - 3] + [-1] + listed[-2:]
    for i in listed:
        if i < 0:
            print("  ...")
            continue
        frames = ", ".join(f"{c} frame {int(tl.camera_frame_numbers[c][i])}" for c in tl.cameras_at(i))
        print(f"  instant {i}: {_fmt_s(tl.times_s[i])} s: {frames}")
    print(f"bones: {len(trial.bones)}" + ("" if trial.bones else
          " (no [[bones]]: a camera-only trial, which the GUI can show but nothing can track)"))
    for b in trial.bones:
        vol = trial.load_volume(b.name)
        sp = "x".join(f"{s:.3g}" for s in vol.spacing_mm)
        shape = "x".join(str(s) for s in vol.shape)
        mask = ", mask" if vol.mask is not None else ""
        vals = vol.voxels_hu
        vrange = f"values {float(vals.min()):.6g} .. {float(vals.max()):.6g}" if vals.size else "no values"
        if b.rescale_slope != 1.0 or b.rescale_intercept != 0.0:
            vrange += f" (HU = {b.rescale_slope:g} x stored {b.rescale_intercept:+g})"
        extra = ""
        if any(b.flip):
            extra += f", flip {' '.join(map(str, b.flip))}"
        if any(b.offset_mm):
            extra += f", offset {' '.join(f'{x:g}' for x in b.offset_mm)} mm"
        try:
            mesh = trial.load_mesh(b.name)
            src = b.mesh_path.name if b.mesh_path is not None else f"made from the volume at {b.mesh_threshold_hu:g}"
            mtext = f"mesh {len(mesh.faces)} triangles ({src})"
        except Exception as exc:  # noqa: BLE001 - reported again under problems
            if b.mesh_path is not None:
                raise
            mtext = f"no mesh ({str(exc).splitlines()[0]})"
        print(f"  {b.name}: volume {shape} voxels, spacing {sp} mm{mask}{extra}, {vrange} ({b.volume_path.name}); "
              f"{mtext}")
    found = problems(trial)
    if found:
        print(f"problems: {len(found)}")
        for f in found:
            print(f"  - {f}")
    else:
        print("problems: none")
    return 1 if (found and args.strict) else 0
