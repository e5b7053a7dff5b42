"""Real radiographs: Autoscoper's wrist sample (radius, ulna), and the confidence figures on the phantom.

On ``../shared/data/autoscoper_wrist`` (``wrist.cfg`` as an Autoscoper user opens it: the radius
``rad_dcm_cropped`` given the femur role, 250 Hz, stored values rescaled to HU by 1, -1024), per
frame 2, 99 and 158:

* each camera's radiograph polarity as tracking decides it, and the sign of the gradient
  correlation of the reference pose's DRR in each view (a bone-dark radiograph scored as
  bone-bright gives a negative GC);
* a **reference pose** of the radius and the ulna: a wide global search (IPOP-CMA-ES, 4 seeds x
  6000 evaluations at 256 px over +/- 25 mm about the point triangulated from one hand-picked
  pixel per camera on the bone (:data:`SEED_PIXELS`), the long axis within +/- 35 deg of the
  forearm's direction in the images, any roll about it), refined by CMA-ES at 512 px; then the
  default keyframe registration from it; kept in :data:`REFERENCE_POSES` and ``--refs`` (JSON;
  ``--search`` recomputes);
* **repeatability** of the default keyframe registration from 10 starts perturbed by
  +/- 3 mm, +/- 3 deg (uniform per component, camera axes, fixed seeds) about the reference: the
  spread about the median pose (RMS and max over the starts of the RMS distance of the bone's
  voxel points, mm; rotation angle, deg; rotation about the bone's long axis, deg), how many
  results score more than 0.005 GC below the best known pose (the best of the reference and all
  results), seconds per registration;
* the **confidence figures** (:mod:`core.analysis.confidence`) of radius and ulna at their
  reference poses, and whether the ulna's ambiguity is flagged.

``--phantom``: the built-in phantom (``kneetrack phantom``, single-plane and synchronous biplane,
30 frames, 512 px) tracked with the defaults and with ``--preset quick`` (which fails more often):
how well the confidence flags (:meth:`core.analysis.review.ReviewConfig.confidence_reasons`)
separate bone-instants with mTRE > 1.5 mm from the rest (their flag rate, and the false-flag
rate of the others).

    python benchmarks/bench_wrist.py [--data DIR] [--refs FILE] [--search] [--starts 10]
        [--frames 0,1,2] [--bones femur,uln_dcm_cropped] [--phantom [--phantom-dir DIR]]

Targets (issue 15): <= 0.2 mm RMS / 0.5 deg RMS spread, no result more than 0.005 GC below the
best known pose; the ulna's ambiguity flagged.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.threads import limit_blas_threads  # noqa: E402

limit_blas_threads()

from scipy.spatial.transform import Rotation  # noqa: E402

from core.analysis.confidence import ConfidenceConfig, instant_confidence  # noqa: E402
from core.analysis.review import ReviewConfig  # noqa: E402
from core.geometry import transforms as tf  # noqa: E402
from core.io.trial import load_trial  # noqa: E402
from core.registration.increment import PoseIncrement  # noqa: E402
from core.registration.optimize import cmaes  # noqa: E402
from core.registration.stages import principal_axes_model  # noqa: E402
from core.registration.tracking import Tracker  # noqa: E402
from core.runs.config import load_run_config  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DATA = (REPO / ".." / "shared" / "data" / "autoscoper_wrist").resolve()
CFG_OPTIONS = dict(femur="rad_dcm_cropped", frame_rate_hz=250.0, rescale_slope=1.0, rescale_intercept=-1024.0)
FRAMES = (2, 99, 158)
BONE_NAMES = {"femur": "radius (rad_dcm_cropped)", "uln_dcm_cropped": "ulna (uln_dcm_cropped)"}

#: Hand-picked full-resolution pixels (u right, v down) near each bone's attenuation centre, (cam1, cam2),
#: per instant (frames 2, 99, 158): read off the radiographs (frame 2 from frame 99's by the shift of the
#: skin-marker clusters between the two frames: cam1 +70, -25 px; cam2 -95, -40 px); only the wide
#: search's starting point (it searches +/- 25 mm about their triangulation).
SEED_PIXELS = {
    "femur": {0: ((935, 1303), (718, 1337)), 1: ((865, 1328), (813, 1377)), 2: ((865, 1328), (813, 1377))},
    "uln_dcm_cropped": {0: ((953, 1338), (739, 1380)), 1: ((883, 1363), (834, 1420)),
                        2: ((883, 1363), (834, 1420))},
}

#: The reference poses found so far (T_world_from_model, kneetrack's model frame, row-major), per bone
#: and instant: the wide search's results, each replaced by a better-scoring pose when a repeatability
#: run or an ambiguity check found one (radius frame 2: the search did not find the bone, GC 0.196).
REFERENCE_POSES = {
    'femur': {
        0: [0.9079100747, 0.2593618916, 0.3292881798, 103.048715,
            -0.3005932353, -0.1446437684, 0.9427204714, 126.370468,
            0.2921352479, -0.954887213, -0.05336110449, 107.2825813,
            0, 0, 0, 1],
        1: [-0.9933226404, 0.11294355, 0.02353479659, 119.2901452,
            0.01710368228, -0.05757595009, 0.9981946073, 118.6173472,
            0.1140946808, 0.9919318346, 0.05525974417, 69.5004885,
            0, 0, 0, 1],
        2: [-0.9931146891, 0.1141608035, 0.02627784816, 118.1739797,
            0.02066194798, -0.0501007918, 0.9985304174, 117.7218588,
            0.1153095758, 0.9921981766, 0.04739704769, 70.94761617,
            0, 0, 0, 1],
    },
    'uln_dcm_cropped': {
        0: [-0.225032462, -0.9742132576, 0.01639877557, 142.2328459,
            -0.06762919771, 0.03240703453, 0.9971840731, 140.8879927,
            -0.97200138, 0.223289751, -0.07317789578, 105.7410992,
            0, 0, 0, 1],
        1: [-0.315185821, -0.9433694828, -0.1034983925, 129.0227723,
            -0.1697932001, -0.05124309895, 0.9841465409, 128.7389957,
            -0.9337173916, 0.3277623587, -0.1440266252, 126.8997738,
            0, 0, 0, 1],
        2: [0.3545576837, 0.9174177751, 0.1806473771, 113.7618636,
            -0.1260711203, -0.1445300132, 0.9814362679, 127.6123995,
            0.9264960451, -0.370750187, 0.06441566001, 101.2434824,
            0, 0, 0, 1],
    },
}


# --------------------------------------------------------------------------- helpers
def triangulate(cam1, cam2, uv1, uv2) -> np.ndarray:
    """(3,) world mm: midpoint of the closest points of the two pixels' rays."""
    o1, o2 = cam1.source_world_mm, cam2.source_world_mm
    d1 = cam1.pixel_rays_world(np.array([uv1], float))[0]
    d2 = cam2.pixel_rays_world(np.array([uv2], float))[0]
    d1, d2 = d1 / np.linalg.norm(d1), d2 / np.linalg.norm(d2)
    s, *_ = np.linalg.lstsq(np.stack([d1, -d2], 1), o2 - o1, rcond=None)
    return 0.5 * (o1 + s[0] * d1 + o2 + s[1] * d2)


def bone_points_model(tracker: Tracker, bone: str) -> np.ndarray:
    """(N, 3) model mm: the bone's 4x4x4-block attenuation centres (the points the spread is measured at)."""
    db = tracker.drr_bones[bone]
    return db.splat_levels[min(2, len(db.splat_levels) - 1)].pts_model_mm.astype(np.float64)


def wide_search(tracker: Tracker, bone: str, index: int, uv1, uv2, *, seeds: int = 4, evals: int = 6000,
                box_mm: float = 25.0, tilt_deg: float = 35.0) -> tuple[np.ndarray, float]:
    """Global search of ``bone`` at ``index`` from two hand-picked pixels (module docstring); (T, GC at 512 px)."""
    trial = tracker.trial
    c1, c2 = trial.camera(trial.camera_names[0]), trial.camera(trial.camera_names[1])
    c0 = triangulate(c1, c2, uv1, uv2)
    axis_w = (triangulate(c1, c2, (uv1[0], uv1[1] - 300), (uv2[0], uv2[1] - 300))
              - triangulate(c1, c2, (uv1[0], uv1[1] + 300), (uv2[0], uv2[1] + 300)))
    axis_w /= np.linalg.norm(axis_w)                      # the forearm's direction, towards the hand
    db = tracker.drr_bones[bone]
    ax_m = principal_axes_model(db)[0][:, 0]
    lev = db.splat_levels[0]
    s = (lev.pts_model_mm - db.centre_model_mm) @ ax_m
    if (s > 0.5 * s.max()).sum() < (s < 0.5 * s.min()).sum():
        ax_m = -ax_m                                      # towards the wider (distal) end
    e1 = np.cross(axis_w, [0.0, 0.0, 1.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(axis_w, e1)
    R_align = Rotation.align_vectors([axis_w], [ax_m])[0]

    def pose(p):
        tilt = Rotation.from_rotvec(np.deg2rad(p[3]) * e1) * Rotation.from_rotvec(np.deg2rad(p[4]) * e2)
        R = (tilt * Rotation.from_rotvec(np.deg2rad(p[5]) * axis_w) * R_align).as_matrix()
        return tf.make_pose(R, c0 + p[:3] - R @ db.centre_model_mm)

    def gc(T, scale):
        return tracker.similarity(bone, T, index, scale=scale, method="splat")

    lo = np.array([-box_mm] * 3 + [-tilt_deg, -tilt_deg, -180.0])
    found = []
    for seed in range(seeds):
        r = cmaes(lambda p: -gc(pose(p), 0.5), np.zeros(6), lo, -lo, seed=seed, max_evals=evals, restarts=6,
                  sigma0_frac=0.3, popsize=16)
        T0 = pose(r.x)
        inc = PoseIncrement.about_centre_of(T0, db.centre_model_mm, c1, trial.camera_names[0])
        box = np.array([5.0, 5.0, 5.0, 8.0, 8.0, 8.0])
        r2 = cmaes(lambda p: -gc(inc.pose(p), 1.0), np.zeros(6), -box, box, seed=1, max_evals=800, popsize=12)
        found.append((-r2.fun, inc.pose(r2.x)))
    score, T = max(found, key=lambda f: f[0])
    return T, float(score)


def spread(Ts: list[np.ndarray], pts_model: np.ndarray, long_axis_model: np.ndarray) -> dict:
    """Spread of poses about their median pose: RMS / max of the per-pose RMS point distance (mm), angle (deg),
    and rotation about the bone's long axis (deg). The median pose: component-wise median of the
    translations and of the rotation vectors relative to the first pose."""
    R0 = Ts[0][:3, :3]
    rv = np.array([Rotation.from_matrix(T[:3, :3] @ R0.T).as_rotvec() for T in Ts])
    t = np.array([T[:3, 3] for T in Ts])
    R_med = Rotation.from_rotvec(np.median(rv, axis=0)).as_matrix() @ R0
    T_med = tf.make_pose(R_med, np.median(t, axis=0))
    d_mm, a_deg, roll_deg = [], [], []
    p_med = tf.apply(T_med, pts_model)
    for T in Ts:
        D = tf.apply(T, pts_model) - p_med
        d_mm.append(float(np.sqrt(np.mean(np.sum(D * D, axis=1)))))
        dR = T[:3, :3] @ R_med.T
        a_deg.append(tf.rotation_angle_deg(dR))
        axis_w = R_med @ long_axis_model
        roll_deg.append(float(np.degrees(Rotation.from_matrix(dR).as_rotvec() @ axis_w)))
    rms = lambda x: float(np.sqrt(np.mean(np.square(x))))   # noqa: E731
    return {"rms_mm": rms(d_mm), "max_mm": max(d_mm), "rms_deg": rms(a_deg), "max_deg": max(a_deg),
            "rms_long_deg": rms(roll_deg), "max_long_deg": float(np.max(np.abs(roll_deg))), "T_median": T_med}


def pose_distance(T_a: np.ndarray, T_b: np.ndarray, pts_model: np.ndarray) -> tuple[float, float]:
    """(RMS distance of the bone's points, mm; rotation angle, deg) between two poses."""
    D = tf.apply(T_a, pts_model) - tf.apply(T_b, pts_model)
    return float(np.sqrt(np.mean(np.sum(D * D, axis=1)))), tf.rotation_angle_deg(T_a[:3, :3] @ T_b[:3, :3].T)


def perturbed_starts(T_ref: np.ndarray, centre_world_mm, camera, n: int, seed: int = 15) -> list[np.ndarray]:
    """``n`` starts: ``T_ref`` moved by uniform +/- 3 mm and turned by uniform +/- 3 deg per camera axis."""
    rng = np.random.default_rng(seed)
    inc = PoseIncrement(T_ref, centre_world_mm, camera)
    return [inc.pose(rng.uniform(-3.0, 3.0, 6)) for _ in range(n)]


def load_refs(path: Path) -> dict:
    """bone -> instant -> (4, 4): ``path`` (JSON) if it exists, else :data:`REFERENCE_POSES`."""
    d = json.loads(path.read_text()) if path.is_file() else REFERENCE_POSES
    return {b: {int(k): np.array(v, float).reshape(4, 4) for k, v in f.items()} for b, f in d.items()}


def save_refs(path: Path, refs: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({b: {str(k): np.asarray(T).reshape(16).tolist() for k, T in f.items()}
                                for b, f in refs.items()}, indent=1))


# --------------------------------------------------------------------------- the wrist
def run_wrist(args) -> None:
    trial = load_trial(Path(args.data) / "wrist.cfg", cfg_options=CFG_OPTIONS)
    cfg = load_run_config(args.config, preset=args.preset).tracking
    cfg = replace(cfg, processes=1)
    bones = args.bones.split(",")
    frames = [int(f) for f in args.frames.split(",")]
    tracker = Tracker(trial, bones, cfg)
    cam_names = trial.camera_names
    print(f"data: {args.data} (wrist.cfg; radius = rad_dcm_cropped as 'femur'; frames {FRAMES}; "
          f"{trial.camera(cam_names[0]).width_px} px radiographs)")
    print(f"machine: {platform.node()} {platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
          f"python {platform.python_version()}; schedule: preset {args.preset or 'normal'} "
          f"(keyframe_levels {[lv.optimizer for lv in cfg.keyframe_levels]} + multi_view_levels "
          f"{[lv.optimizer for lv in cfg.multi_view_levels]})")
    for cam, dec in tracker.images.polarities().items():
        print(f"polarity {cam}: {dec.text()}")
    refs_path = Path(args.refs).expanduser()
    refs = {} if args.search else load_refs(refs_path)
    for b in bones:
        for k in frames:
            if k in refs.get(b, {}):
                continue
            t0 = time.perf_counter()
            uv1, uv2 = SEED_PIXELS[b][k]
            T, s = wide_search(tracker, b, k, uv1, uv2)
            T2, s2 = tracker.register_bone(b, k, T, wide=True)
            refs.setdefault(b, {})[k] = T2 if s2 >= s else T
            print(f"reference {b} frame {FRAMES[k]}: wide search GC {s:.4f}, registered {s2:.4f} "
                  f"({time.perf_counter() - t0:.0f} s)", flush=True)
            save_refs(refs_path, refs)
    print(f"reference poses: {refs_path}")
    review = ReviewConfig()
    conf_cfg = ConfidenceConfig.from_tracking(cfg)
    for b in bones:
        pts = bone_points_model(tracker, b)
        long_axis = principal_axes_model(tracker.drr_bones[b])[0][:, 0]
        print(f"\n== {BONE_NAMES.get(b, b)} ==")
        print(f"{'frame':>5} {'ref GC':>7} {'GC sign cam1/cam2':>18} | {'spread mm rms/max':>17} "
              f"{'deg rms/max':>12} {'long-axis deg':>13} | {'below best':>10} {'s/reg':>6} {'best GC':>8} "
              f"{'GC min/median':>14} {'median-ref mm/deg':>17}")
        for k in frames:
            T_ref = refs[b][k]
            s_ref = tracker.similarity(b, T_ref, k, scale=1.0, method="raymarch")
            signs = []
            for cam in cam_names:                 # each view alone, at 512 px
                signs.append(_view_gc(tracker, b, T_ref, k, cam))
            results, secs = [], []
            if args.starts > 0:
                c_world = tf.apply(T_ref, tracker.drr_bones[b].centre_model_mm)
                for T0 in perturbed_starts(T_ref, c_world, trial.camera(cam_names[0]), args.starts):
                    t0 = time.perf_counter()
                    results.append(tracker.register_bone(b, k, T0, wide=True))
                    secs.append(time.perf_counter() - t0)
                sc = [s for _, s in results]
                best = max([s_ref] + sc)
                below = sum(s < best - 0.005 for _, s in results)
                sp = spread([T for T, _ in results], pts, long_axis)
                T_top, s_top = max(results, key=lambda r: r[1])
                if s_top > s_ref:                 # a registration found a better pose: the best known one
                    refs[b][k] = T_top
                    save_refs(refs_path, refs)
                row = (f"{sp['rms_mm']:6.2f} / {sp['max_mm']:5.2f}   {sp['rms_deg']:4.2f} / {sp['max_deg']:4.2f}  "
                       f"{sp['rms_long_deg']:5.2f} / {sp['max_long_deg']:4.2f} | {below:>4d} of {len(results):<3d} "
                       f"{np.median(secs):6.1f} {best:8.4f} {min(sc):.4f}/{np.median(sc):.4f} "
                       "{:8.2f} / {:4.2f}".format(*pose_distance(sp["T_median"], T_ref, pts)))
                if args.verbose:
                    rv = Rotation.from_matrix(sp["T_median"][:3, :3] @ T_ref[:3, :3].T).as_rotvec(degrees=True)
                    R_cam = trial.camera(cam_names[0]).R
                    print(f"      median - reference rotation: {np.round(R_cam @ rv, 2)} deg (cam1 axes); about the "
                          f"long axis {rv @ (T_ref[:3, :3] @ long_axis):+.2f} deg")
            else:
                row = "(no repeatability: --starts 0)"
            print(f"{FRAMES[k]:>5} {s_ref:7.4f} {signs[0]:+8.3f}/{signs[1]:+.3f} | {row}", flush=True)
        print(f"confidence at the best known poses (margin {conf_cfg.margin} GC, scan +/-{conf_cfg.scan_mm:g} mm):")
        for k in frames:
            pts = bone_points_model(tracker, b)
            c = instant_confidence(tracker, b, k, refs[b][k], conf_cfg)
            reasons = review.confidence_reasons(c)
            rays = ", ".join(f"{v} {s:.2f}" for v, s in c.sigma_ray_by_view_mm.items())
            alt = (f"alternative {c.alt_offset_mm:.1f} mm along {c.alt_view}'s ray, gap {c.alt_gap:+.4f}"
                   if np.isfinite(c.alt_offset_mm) else "no alternative optimum")
            if c.alt_pose is not None:            # the alternative registered in full: is it as good?
                T_alt, s_alt = tracker.register_bone(b, k, c.alt_pose, wide=True)
                d_alt = pose_distance(T_alt, refs[b][k], pts)[0]
                alt += f" (registered from there: GC {s_alt:.4f} at {d_alt:.1f} mm RMS from the pose)"
                if s_alt > c.score + conf_cfg.margin:   # the other optimum is the better one: the reference next run
                    refs[b][k] = T_alt
                    save_refs(refs_path, refs)
                    alt += " -> the reference from now on"
            print(f"  frame {FRAMES[k]:>3}: score {c.score:.4f}; sigma ray {rays} mm; rot x/y/z "
                  f"{'/'.join(f'{x:.2f}' for x in c.sigma_rot_deg)} deg, long axis {c.sigma_long_deg:.2f} deg; {alt}; "
                  f"ambiguous {'YES' if c.ambiguous else 'no'}; flagged: {'; '.join(reasons) or 'no'} "
                  f"({c.seconds:.1f} s)", flush=True)


def _view_gc(tracker: Tracker, bone: str, T: np.ndarray, index: int, view: str) -> float:
    """GC of one view at 512 px (raymarch), the bone's projected box."""
    from core.registration.similarity import gradient_correlation
    from core.render.drr import projected_bbox, render_drr
    s = tracker.images.level_scale(view, 1.0)
    cam = tracker.images.camera(view, s)
    box = projected_bbox(tracker.drr_bones[bone], T, cam, margin_px=int(tracker.config.roi_margin_px * s) + 2)
    drr = render_drr([tracker.drr_bones[bone]], [T], cam, method="raymarch", roi=box)
    return float(gradient_correlation(tracker.images.fixed_image(view, index, s), drr, roi=box))


# --------------------------------------------------------------------------- the phantom
def run_phantom(args) -> None:
    from core.analysis.evaluation import mtre_mm, surface_points_model_mm
    from core.io.tra import read_tra
    from core.phantom import write_phantom
    from core.runs.pipeline import TrackerCache, read_init_poses, run_trial, write_run_outputs

    for views in args.phantom_views.split(","):
        d = Path(args.phantom_dir) / f"{views}_{args.phantom_frames}"
        if not (d / "trial" / "trial.toml").is_file():
            write_phantom(d, views=views, n_frames=args.phantom_frames, seed=0, image_size_px=512, overwrite=True)
        trial = load_trial(d / "trial")
        n = trial.timeline().n_instants
        bones = ("femur", "tibia")
        truth = {b: read_tra(d / "truth" / f"{b}.tra") for b in bones}
        init = read_init_poses(d / "init", bones, n)
        pts = {b: surface_points_model_mm(trial.load_mesh(b), 2000) for b in bones}
        print(f"\n== phantom {d} ({views}, {n} instants, {trial.camera('cam1').width_px} px) ==")
        for preset in args.phantom_presets.split(","):
            cfg = load_run_config(preset=preset)
            cfg = replace(cfg, tracking=replace(cfg.tracking, processes=1))      # one core
            *_, res = run_trial(trial, init, cfg, bones=list(bones), trackers=TrackerCache())
            write_run_outputs(trial, res, d / f"out_{preset}", force=True)   # e.g. for `kneetrack gui --init`
            cols = res.confidence_columns()
            tot = {"bad": 0, "good": 0, "bad_flag": 0, "good_flag": 0}
            lines = []
            for b in bones:
                m = mtre_mm(res.poses[b], truth[b], pts[b])
                flag = cols[b]["flagged"] == 1.0
                bad = m > 1.5
                tot["bad"] += int(bad.sum())
                tot["good"] += int((~bad).sum())
                tot["bad_flag"] += int((bad & flag).sum())
                tot["good_flag"] += int((~bad & flag).sum())
                med = lambda x: float(np.nanmedian(x)) if len(x) else float("nan")   # noqa: E731
                s_ray, s_rot = cols[b]["sigma_ray_mm"], np.nanmax(np.stack(
                    [cols[b][c] for c in ("sigma_rx_deg", "sigma_ry_deg", "sigma_rz_deg", "sigma_long_deg")]), axis=0)
                lines.append(f"  {b}: mmTRE {np.nanmean(m):.2f} mm, {int(bad.sum())} of {n} instants > 1.5 mm; flagged "
                             f"{int((bad & flag).sum())} of those, {int((~bad & flag).sum())} of the other "
                             f"{int((~bad).sum())}; median sigma_ray {med(s_ray[~bad]):.2f} / "
                             f"{med(s_ray[bad]):.2f} mm, "
                             f"worst-axis sigma_rot {med(s_rot[~bad]):.2f} / {med(s_rot[bad]):.2f} deg (good / bad); "
                             f"ambiguous {int(np.nansum(cols[b]['ambiguous']))}")
            rate = f"{tot['bad_flag']}/{tot['bad']}"
            if tot["bad"]:
                rate += f" = {100 * tot['bad_flag'] / tot['bad']:.0f} %"
            print(f"preset {preset}: tracking {res.wall_s:.0f} s, confidence {res.confidence_wall_s:.0f} s "
                  f"({res.confidence_wall_s / max(1, len(res.confidence) * len(bones)):.2f} s per bone-instant); "
                  f"flag rate of bone-instants with mTRE > 1.5 mm {rate}; false flags {tot['good_flag']}/{tot['good']}"
                  f" = {100 * tot['good_flag'] / max(tot['good'], 1):.0f} %")
            print("\n".join(lines), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default=str(DATA), help="the autoscoper_wrist folder")
    ap.add_argument("--refs", default="~/.cache/kneetrack/bench_wrist_refs.json",
                    help="reference poses (JSON, T_world_from_model per bone and instant); absent: REFERENCE_POSES "
                         "(written there when a better pose is found)")
    ap.add_argument("--search", action="store_true", help="recompute the reference poses (wide search, ~1-2 min "
                                                          "per bone and frame)")
    ap.add_argument("--starts", type=int, default=10, help="perturbed starts per frame (0 = none)")
    ap.add_argument("--frames", default="0,1,2", help="instants (0, 1, 2 = frames 2, 99, 158)")
    ap.add_argument("--bones", default="femur,uln_dcm_cropped")
    ap.add_argument("--preset", default=None, help="run-configuration preset (default: the defaults)")
    ap.add_argument("--config", default=None, help="a run-configuration file (as kneetrack track --config)")
    ap.add_argument("--verbose", action="store_true", help="also the median's offset from the reference by axis")
    ap.add_argument("--phantom", action="store_true", help="also the phantom's confidence separation")
    ap.add_argument("--phantom-only", action="store_true")
    ap.add_argument("--phantom-dir", default=str(Path(os.environ.get("TMPDIR", "/tmp")) / "bench_wrist_phantom"))
    ap.add_argument("--phantom-views", default="ml,biplane")
    ap.add_argument("--phantom-frames", type=int, default=30)
    ap.add_argument("--phantom-presets", default="normal,quick")
    args = ap.parse_args()
    if not args.phantom_only:
        if not (Path(args.data) / "wrist.cfg").is_file():
            sys.exit(f"{args.data}: no wrist.cfg (the shared data folder autoscoper_wrist)")
        run_wrist(args)
    if args.phantom or args.phantom_only:
        run_phantom(args)


if __name__ == "__main__":
    main()
