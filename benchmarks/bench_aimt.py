"""Interleaved biplane tracking: four ways side by side on interleaved phantoms (issue 16).

For each knee shape x motion (an interleaved phantom: cam1 and cam2 fire
alternately, 1/60 s apart at 30 Hz each), in one run:

(a) ``single``: every instant registered on its one real image (``--method single``: today's behaviour);
(b) ``nearest``: every instant paired with the other camera's nearest frame as if it were simultaneous
    (the lag ignored). ``--nearest-schedule aimt`` (default): AIMT itself with the interpolated image
    replaced by that frame (reliability 1), so (b) and (d) differ in stage 2 only; ``tracking``:
    registered as synchronous biplane with the tracking's multi-view schedule (as ``--method single``
    on a synchronous trial; CMA-ES, 5-20x slower);
(c) ``poseinterp``: pose interpolation between single-plane registrations (Lin et al. 2018's first
    AIMT): at an instant seen by camera A, the poses of (a) at the two neighbouring instants of camera B
    are interpolated to its time; the result takes its position along A's optical axis (which B sees
    in its image plane) from that interpolation, the rest and the rotation halfway between it and (a);
(d) ``aimt``: ``--method aimt`` (core.registration.aimt).

Printed per case and method: per-bone mmTRE (2000 surface points) and success (mTRE < 1.5 mm),
tibiofemoral kinematics errors (Grood-Suntay in the truth's anatomical frames for truth and estimate
alike) as MAD / bias / precision per DOF, median s per instant (both bones, the method's own tracking;
(c) is (a) plus its post-processing), and for (d) how much better stage 1's prediction is than constant
velocity (mean error of the bone centre, mm, and rotation, deg, over instants between keyframes).

    python benchmarks/bench_aimt.py [--shapes 0,1,2] [--knees TLEM2_CT_r] [--motions flexion,hop]
        [--frames 12] [--size 256] [--fraction 0.4] [--methods single,nearest,poseinterp,aimt]
        [--keep DIR] [--config FILE] [--seed 0] [--ct same|air|soft]

``--fraction``: the trial spans this fraction of the motion profile, so that few frames still move at a
realistic speed (0.4 with 12 frames per camera = the flexion profile's speed over 30 frames per camera,
a 0-70-0 deg flexion in one second; the hop is 2.3x as fast). ``--shapes``: procedural knees
(0 = the default shape, k = ``KneeShape.random(k)``); ``--knees``: real knees of ../shared/data/staple_knees
(CC BY-NC: benchmarks only; benchmarks/realknees.py). Targets (issue 16, phantom, 2 cores): AIMT
tibiofemoral MAD <= 0.2 mm and <= 0.2 deg in every DOF, 100 % success, mmTRE <= 0.3 mm per bone,
<= 0.5 s per instant; AIMT clearly better than (a)-(c) on the fast motion. The CPU is shared: timings
are upper bounds (the load average is printed).
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.threads import limit_blas_threads  # noqa: E402

limit_blas_threads()

from core.analysis.evaluation import kinematics_same_frames, mtre_mm, summary_tre, surface_points_model_mm  # noqa: E402
from core.geometry import transforms as tf  # noqa: E402
from core.io.tra import read_tra  # noqa: E402
from core.io.trial import load_trial  # noqa: E402
from core.phantom import write_phantom  # noqa: E402
from core.phantom.shapes import KneeShape  # noqa: E402
from core.registration.aimt import AimtInstantResult, AimtTracker, camera_times_s, track_aimt  # noqa: E402
from core.registration.frame_interpolation import Synthesised  # noqa: E402
from core.registration.images import ImagePyramid  # noqa: E402
from core.registration.tracking import Tracker  # noqa: E402
from core.runs.config import load_run_config  # noqa: E402
from core.runs.pipeline import RunResult, read_init_poses, run_trial  # noqa: E402
from scipy.spatial.transform import Rotation, Slerp  # noqa: E402

import realknees as rk  # noqa: E402

BONES = ("femur", "tibia")
DOFS = ("flexion_deg", "adduction_deg", "internal_rotation_deg", "anterior_mm", "proximal_mm", "medial_mm")


# ----------------------------------------------------------------------------- phantoms
def make_case(root: Path, knee: str, motion: str, frames: int, size: int, fraction: float, seed: int,
              data: Path, ct: str = "same") -> Path:
    d = root / (f"{knee}_{motion}_f{frames}_{size}px_x{fraction:g}_s{seed}"
                + ("" if ct == "same" or knee.startswith("shape") else f"_ct-{ct}"))
    if (d / "done").is_file():
        return d
    kw = dict(views="interleaved", n_frames=frames, seed=seed, image_size_px=size, motion=motion,
              motion_fraction=fraction, overwrite=True)
    if knee.startswith("shape"):
        k = int(knee[5:])
        write_phantom(d, shape=KneeShape() if k == 0 else KneeShape.random(k), **kw)
    else:
        prefix, side = rk.KNEES[knee]
        write_phantom(d, bones_dir=data / prefix, side=side, realism=1.0, ct_options=rk.CT_MODES[ct], **kw)
    (d / "done").write_text("ok\n")
    return d


# ----------------------------------------------------------------------------- (b) nearest frame
class NearestFrameImages(ImagePyramid):
    """Every instant shows both cameras: the missing one's nearest frame in time (the lag ignored)."""

    def __init__(self, trial, **kw):
        super().__init__(trial, **kw)
        self._times = {c: camera_times_s(self.timeline, c) for c in self.timeline.camera_names}

    def views_at(self, index):
        return list(self.timeline.camera_names)

    def _frame(self, view, index):
        f = int(self.timeline.camera_frames[view][index])
        if f >= 0:
            return f
        return int(np.argmin(np.abs(self._times[view] - self.timeline.times_s[index])))

    def fixed_image(self, view, index, scale):
        from core.registration.similarity import prepare_fixed
        key = (view, index, scale)
        if key not in self._cache:
            img = self.trial.frames(view)[self._frame(view, index)]
            if len(self._cache) > self._max_cached:
                self._cache.clear()
            self._cache[key] = prepare_fixed(img, polarity=self.polarity(view).polarity, level_factor=scale)
        return self._cache[key]


class NearestFrameAimt(AimtTracker):
    """AIMT whose 'synthesised' view is the other camera's nearest frame in time (the lag ignored)."""

    def synthesise(self, index):
        for c in self.timeline.camera_names:
            if self.images.is_real(c, index) or (c, index) in self.images.synthetic:
                continue
            k = int(np.argmin(np.abs(self._times[c] - self.timeline.times_s[index])))
            img = np.asarray(self.trial.frames(c)[k], np.float32)
            self.images.set_synthetic(c, index, Synthesised(img, np.ones(img.shape, np.float32), "interpolated",
                                                            0.0, (k, k)))
        return "interpolated"


def run_nearest_aimt(trial, init, cfg):
    tr = NearestFrameAimt(trial, list(BONES), cfg.tracking, replace(cfg.aimt, processes=1))
    n = trial.timeline().n_instants
    poses = {b: np.full((n, 4, 4), np.nan) for b in BONES}
    secs = np.full(n, np.nan)
    t0 = time.perf_counter()
    for r in track_aimt(tr, init, range(n)):
        for b in BONES:
            poses[b][r.index] = r.poses[b]
        secs[r.index] = sum(r.seconds.values())
    return poses, secs, time.perf_counter() - t0


def run_nearest(trial, init, cfg):
    tr = Tracker(trial, list(BONES), cfg.tracking)
    tr.images = NearestFrameImages(trial, polarity=cfg.tracking.polarity)
    tr.costs.images = tr.images
    n = trial.timeline().n_instants
    poses = {b: np.full((n, 4, 4), np.nan) for b in BONES}
    secs = np.full(n, np.nan)
    t0 = time.perf_counter()
    for r in tr.track(init):
        for b in BONES:
            poses[b][r.index] = r.poses[b]
        secs[r.index] = sum(r.seconds.values())
    return poses, secs, time.perf_counter() - t0


# ----------------------------------------------------------------------------- (c) pose interpolation
def pose_interpolation(trial, single: dict) -> dict:
    """(c) from the single-plane poses (module docstring)."""
    tl = trial.timeline()
    n = tl.n_instants
    names = tl.camera_names
    out = {}
    for b in BONES:
        P = single[b]
        Q = P.copy()
        for i in range(n):
            a = tl.cameras_at(i)[0]
            other = [c for c in names if c != a][0]
            idx = np.flatnonzero(tl.camera_frames[other] >= 0)
            before, after = idx[idx < i], idx[idx > i]
            if not len(before) or not len(after) or not np.all(np.isfinite(P[i])):
                continue
            i0, i1 = int(before[-1]), int(after[0])
            if not (np.all(np.isfinite(P[i0])) and np.all(np.isfinite(P[i1]))):
                continue
            w = (tl.times_s[i] - tl.times_s[i0]) / (tl.times_s[i1] - tl.times_s[i0])
            rots = Rotation.from_matrix(np.stack([P[i0][:3, :3], P[i1][:3, :3]]))
            R_b = Slerp([0.0, 1.0], rots)([w]).as_matrix()[0]
            t_b = (1 - w) * P[i0][:3, 3] + w * P[i1][:3, 3]
            R_mid = Slerp([0.0, 1.0], Rotation.from_matrix(np.stack([P[i][:3, :3], R_b])))([0.5]).as_matrix()[0]
            axis = trial.camera(a).optical_axis_world
            t_a = P[i][:3, 3]
            t = t_a + ((t_b - t_a) @ axis) * axis          # depth along A's axis from B's interpolation
            Q[i] = tf.make_pose(R_mid, t)
        out[b] = Q
    return out


# ----------------------------------------------------------------------------- evaluation
def evaluate(d: Path, trial, poses: dict) -> dict:
    truth = {b: read_tra(d / "truth" / f"{b}.tra") for b in BONES}
    A = rk.anatomical_frames(d)
    out = {}
    for b in BONES:
        s = summary_tre(mtre_mm(poses[b], truth[b], surface_points_model_mm(trial.load_mesh(b), 2000)))
        out[b] = {"mmTRE": s["mmTRE"], "success": 100.0 * s["success_rate"]}
    kin = kinematics_same_frames(poses, truth, A["femur"], A["tibia"], trial.side)
    out["kin"] = {k: (kin[k]["MAD"], kin[k]["bias"], kin[k]["precision"]) for k in DOFS}
    return out


def prediction_gain(d: Path, trial, items: list) -> dict:
    """Stage 1 vs constant velocity: mean centre error (mm) and rotation error (deg) over instants."""
    truth = {b: read_tra(d / "truth" / f"{b}.tra") for b in BONES}
    out = {}
    for b in BONES:
        c = trial.load_volume(b).centre_model_mm()
        e = {"aimt": [], "velocity": []}
        for it in items:
            p = it.predictions.get(b)
            if not p or p.get("velocity") is None:
                continue
            T = truth[b][it.index]
            for k in e:
                P = p[k]
                e[k].append((np.linalg.norm(tf.apply(P, c[None]) - tf.apply(T, c[None])), tf.rotation_angle_deg(
                    P @ tf.invert(T))))
        out[b] = {k: np.mean(v, axis=0) if v else (np.nan, np.nan) for k, v in e.items()}
    return out


def print_per_instant(d: Path, trial, items: list) -> None:
    """AIMT per instant (timeline order): real camera, interpolation mode, and per bone the mTRE (mm), the final
    score, the interpolated view's reliability in the bone's box and the stage-1 prediction's centre error (mm)."""
    truth = {b: read_tra(d / "truth" / f"{b}.tra") for b in BONES}
    pts = {b: surface_points_model_mm(trial.load_mesh(b), 500) for b in BONES}
    cen = {b: trial.load_volume(b).centre_model_mm() for b in BONES}
    from core.knee.kinematics import grood_suntay
    A = rk.anatomical_frames(d)
    n = len(truth["femur"])
    est = {b: np.full((n, 4, 4), np.nan) for b in BONES}
    for it in items:
        for b in BONES:
            if it.poses.get(b) is not None:
                est[b][it.index] = it.poses[b]
    dflex = (np.atleast_2d(grood_suntay(est["femur"], est["tibia"], A["femur"], A["tibia"], trial.side).as_array())
             - np.atleast_2d(grood_suntay(truth["femur"], truth["tibia"], A["femur"], A["tibia"],
                                          trial.side).as_array()))[:, 0]
    print("             per instant: index cam mode flexion error deg | bone mTRE mm, score, reliability, "
          "prediction centre error mm")
    for it in sorted(items, key=lambda r: r.index):
        parts = []
        for b in BONES:
            T = it.poses.get(b)
            if T is None:
                continue
            e = float(mtre_mm(T[None], truth[b][it.index][None], pts[b])[0])
            p = (it.predictions.get(b) or {}).get("aimt")
            pe = np.nan if p is None else float(np.linalg.norm(tf.apply(p, cen[b][None]) - tf.apply(
                truth[b][it.index], cen[b][None])))
            parts.append(f"{b} {e:.2f}, {it.scores.get(b, np.nan):.3f}, {it.reliability.get(b, np.nan):.2f}, "
                         f"{fmt(pe)}")
        print(f"             {it.index:3d} {it.real_camera} {it.interp_mode[:6]:<6} {dflex[it.index]:+.2f} | "
              + " | ".join(parts),
              flush=True)


def fmt(v, digits=2):
    return "nan" if v is None or not np.isfinite(v) else f"{v:.{digits}f}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shapes", default="0,1,2")
    ap.add_argument("--knees", default="")
    ap.add_argument("--motions", default="flexion,hop")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--size", type=int, default=256)
    ap.add_argument("--fraction", type=float, default=0.4)
    ap.add_argument("--methods", default="single,nearest,poseinterp,aimt")
    ap.add_argument("--keep", default=None)
    ap.add_argument("--config", default=None)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--nearest-schedule", default="aimt", choices=("aimt", "tracking"),
                    help="(b): AIMT with the nearest frame for the interpolated image (default), or the "
                         "tracking's synchronous multi-view schedule")
    ap.add_argument("--per-instant", action="store_true", help="print AIMT's figures per instant (diagnosis)")
    ap.add_argument("--data", default=str(rk.STAPLE_DIR))
    ap.add_argument("--ct", default="same", choices=tuple(rk.CT_MODES),
                    help="real knees: CT of the DRR vs the radiographs' anatomy (as bench_tracking.py --ct; "
                         "'soft': finer anatomy with soft tissue around the bones; default %(default)s)")
    a = ap.parse_args(argv)
    cfg = load_run_config(a.config)
    methods = [m for m in a.methods.split(",") if m]
    knees = [f"shape{int(k)}" for k in a.shapes.split(",") if k.strip()] + \
        rk.available_knees(rk.parse_knees(a.knees), Path(a.data)) if a.knees else \
        [f"shape{int(k)}" for k in a.shapes.split(",") if k.strip()]
    root = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="kt_bench_aimt_"))
    root.mkdir(parents=True, exist_ok=True)
    print("bench_aimt: interleaved biplane tracking, four methods (issue 16)")
    for line in rk.machine_lines():
        print("  " + line)
    print(f"  data: interleaved phantoms ({', '.join(knees)}; shapeK = procedural knee, others = staple_knees "
          f"meshes, realism 1, CT {a.ct}), {a.frames} frames per camera at 30 Hz (cam2 1/60 s after cam1), {a.size} px, "
          f"{a.fraction:g} of each motion profile; initial guess at instant 0 only (3 mm / 3 deg off); "
          f"config {' + '.join(Path(x).name for x in cfg.sources)}; phantoms in {root}", flush=True)
    rows = []
    for motion in a.motions.split(","):
        for knee in knees:
            d = make_case(root, knee, motion, a.frames, a.size, a.fraction, a.seed, Path(a.data), a.ct)
            trial = load_trial(d / "trial" / "trial.toml")
            n = trial.timeline().n_instants
            init = read_init_poses(d / "init", BONES, n, trial=trial)
            flex = np.loadtxt(d / "truth" / "kinematics.csv", delimiter=",", skiprows=1)[:, 2]
            print(f"\n{knee} {motion}: {n} instants, max flexion step {np.max(np.abs(np.diff(flex))):.1f} deg "
                  f"per instant (1/60 s); load {os.getloadavg()[0]:.1f}", flush=True)
            single = None
            for m in methods:
                t0 = time.perf_counter()
                extra = ""
                if m in ("single", "poseinterp"):
                    if single is None:
                        *_, res = run_trial(trial, init, replace(cfg, tracking=replace(cfg.tracking, confidence=False)),
                                            method="single", bones=BONES)
                        single = res
                    res = single
                    poses = res.poses if m == "single" else pose_interpolation(trial, res.poses)
                    secs = res.seconds["femur"] + res.seconds["tibia"]
                elif m == "nearest":
                    poses, secs, _ = (run_nearest_aimt if a.nearest_schedule == "aimt" else run_nearest)(
                        trial, init, cfg)
                elif m == "aimt":
                    items = []
                    for it in run_trial(trial, init, cfg, method="aimt", bones=BONES):
                        if isinstance(it, AimtInstantResult):
                            items.append(it)
                        elif isinstance(it, RunResult):
                            res = it
                    poses = res.poses
                    secs = res.seconds["femur"] + res.seconds["tibia"]
                    g = prediction_gain(d, trial, items)
                    extra = "; stage-1 prediction vs constant velocity (centre mm / rotation deg): " + ", ".join(
                        f"{b} {g[b]['aimt'][0]:.2f}/{g[b]['aimt'][1]:.2f} vs {g[b]['velocity'][0]:.2f}/"
                        f"{g[b]['velocity'][1]:.2f}" for b in BONES)
                    if a.per_instant:
                        print_per_instant(d, trial, items)
                    st = {k: np.median([it.stage_seconds[k] for it in items]) for k in items[0].stage_seconds}
                    extra += "; median s per instant by stage: " + ", ".join(f"{k} {v:.2f}" for k, v in st.items())
                else:
                    raise SystemExit(f"unknown method {m}")
                ev = evaluate(d, trial, poses)
                wall = time.perf_counter() - t0
                kf = np.isfinite(secs)
                sp = float(np.median(secs[1:][kf[1:]])) if kf[1:].any() else float("nan")   # instant 0: keyframe
                rows.append((motion, knee, m, ev, sp))
                print(f"  {m:<10} femur mmTRE {fmt(ev['femur']['mmTRE'])} mm ({ev['femur']['success']:.0f} %), tibia "
                      f"{fmt(ev['tibia']['mmTRE'])} mm ({ev['tibia']['success']:.0f} %); {sp:.2f} s per instant "
                      f"(median, both bones, keyframe excluded; run {wall:.0f} s){extra}", flush=True)
                print("             kinematics MAD/bias/precision: " + "; ".join(
                    f"{k} {fmt(v[0])}/{fmt(v[1])}/{fmt(v[2])}" for k, v in ev["kin"].items()), flush=True)
    # summary: mean over knees per motion x method
    print("\nsummary (mean over knees): motion, method, femur / tibia mmTRE mm, success %, max kinematics MAD "
          "(deg rotations, mm translations), s per instant")
    for motion in a.motions.split(","):
        for m in methods:
            rr = [r for r in rows if r[0] == motion and r[2] == m]
            if not rr:
                continue
            mm = {b: np.mean([r[3][b]["mmTRE"] for r in rr]) for b in BONES}
            su = {b: np.mean([r[3][b]["success"] for r in rr]) for b in BONES}
            rot = max(np.mean([r[3]["kin"][k][0] for r in rr]) for k in DOFS[:3])
            tra = max(np.mean([r[3]["kin"][k][0] for r in rr]) for k in DOFS[3:])
            sp = np.mean([r[4] for r in rr])
            print(f"  {motion:<8} {m:<10} {mm['femur']:.2f} / {mm['tibia']:.2f} mm, {su['femur']:.0f} / "
                  f"{su['tibia']:.0f} %, MAD <= {rot:.2f} deg / {tra:.2f} mm, {sp:.2f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
