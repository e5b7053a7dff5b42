"""Whole-trial tracking run: read initial guesses, track, write the output folder.

Used by ``kneetrack track`` and ``kneetrack demo``; the GUI drives
:class:`core.registration.tracking.Tracker` directly. Output folder (spec
``kneetrack-trial/1``): ``<bone>.tra`` per tracked bone, ``timeline.csv``
(index, time_s, score_<bone>, seconds_<bone>) and, when femur and tibia are
both tracked, ``kinematics.csv`` and ``ligaments.csv``. Every file is written
atomically; existing outputs are only replaced with ``force``.
"""
from __future__ import annotations

import io
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from core.errors import InputError, OutputExistsError
from core.io.atomic import atomic_write_text
from core.io.tra import read_tra, write_tra

__all__ = ["RunSummary", "run_tracking", "read_init_poses", "write_timeline_csv"]


@dataclass
class RunSummary:
    """What a tracking run did (for printing)."""

    out_dir: Path
    bones: list[str]
    n_tracked: int
    seconds_per_instant: float        # wall time of the run over the instants tracked
    mean_score: dict[str, float]
    files: list[Path] = field(default_factory=list)
    interrupted: bool = False

    def lines(self) -> list[str]:
        out = [f"tracked {self.n_tracked} instant(s) of {', '.join(self.bones)} "
               f"in {self.seconds_per_instant:.3f} s per instant (wall)"
               + (" (interrupted: partial results written)" if self.interrupted else "")]
        for b, s in self.mean_score.items():
            out.append(f"  {b}: mean similarity {s:.4f}")
        out += [f"wrote {p}" for p in self.files]
        return out


def read_init_poses(init_dir: Path, bones: Sequence[str], n_instants: int) -> dict[str, np.ndarray]:
    """Read ``INIT_DIR/<bone>.tra`` for each bone -> (N, 4, 4) with NaN lines."""
    init_dir = Path(init_dir)
    if not init_dir.is_dir():
        raise InputError(f"{init_dir}: initial-guess folder not found")
    out = {}
    for b in bones:
        p = init_dir / f"{b}.tra"
        if not p.is_file():
            raise InputError(f"{p}: no initial guess for bone {b}")
        P = read_tra(p, n_instants=n_instants)
        if not np.any(np.all(np.isfinite(P.reshape(len(P), 16)), axis=1)):
            raise InputError(f"{p}: no keyframe (every line is NaN)")
        out[b] = P
    return out


def write_timeline_csv(path: Path, times_s: np.ndarray, scores: dict[str, np.ndarray],
                       seconds: dict[str, np.ndarray], *, overwrite: bool) -> None:
    """timeline.csv: index,time_s,score_<bone>,seconds_<bone> (NaN = not tracked)."""
    bones = list(scores)
    buf = io.StringIO()
    buf.write(",".join(["index", "time_s"] + [f"score_{b}" for b in bones] + [f"seconds_{b}" for b in bones]) + "\n")
    for i, t in enumerate(times_s):
        vals = [f"{scores[b][i]:.6f}" for b in bones] + [f"{seconds[b][i]:.4f}" for b in bones]
        buf.write(f"{i},{t:.6f}," + ",".join(vals) + "\n")
    atomic_write_text(path, buf.getvalue().replace("nan", "NaN"), overwrite=overwrite)


def _load_config(config_path, optimizer: str):
    from core.runs.config import load_tracking_config
    cfg = load_tracking_config(config_path)
    return cfg if optimizer is None else cfg.with_optimizer(optimizer)


def run_tracking(trial, init_dir: Path, out_dir: Path, *, method: str = "single",
                 bones: Sequence[str] | None = None, optimizer: str = "cmaes",
                 instants: Sequence[int] | None = None, config_path=None, force: bool = False,
                 progress: Callable | None = None) -> RunSummary:
    """Track ``trial`` and write the output folder.

    Parameters
    ----------
    trial : :class:`core.io.trial.Trial`.
    init_dir : folder of ``<bone>.tra`` initial guesses.
    out_dir : output folder (created).
    method : 'single' | 'mbmbt' | 'aimt'.
    progress : optional factory ``progress(total, label)`` returning an object
        with ``update(text)`` and ``close()``.
    """
    from core.registration.tracking import Tracker, track_bones

    names = [b.name for b in trial.bones]
    bones = list(bones) if bones else names
    for b in bones:
        if b not in names:
            raise InputError(f"{trial.path}: no bone named {b!r} (trial has {', '.join(names)})")
    tl = trial.timeline()
    n = tl.n_instants
    instants = list(range(n)) if instants is None else list(instants)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a folder")
    both = "femur" in bones and "tibia" in bones
    outputs = [f"{b}.tra" for b in bones] + ["timeline.csv"] + (["kinematics.csv", "ligaments.csv"] if both else [])
    if method == "mbmbt":
        outputs += [f"step1/{b}.tra" for b in bones] + [f"step2/{b}.tra" for b in bones]
    if not force:
        clash = [o for o in outputs if (out_dir / o).exists()]
        if clash:
            raise OutputExistsError(f"{out_dir}: would overwrite {', '.join(clash)} (use --force)")
    init = read_init_poses(init_dir, bones, n)
    cfg = _load_config(config_path, optimizer)

    t_start = time.perf_counter()
    if method == "single":
        views = {len(tl.cameras_at(i)) for i in instants}
        if len(trial.cameras) > 1 and not tl.is_synchronous and max(views) > 1:
            raise InputError(f"{trial.path}: cameras are neither single-plane nor synchronous")
        tracker = Tracker(trial, bones, cfg)
        poses = {b: np.full((n, 4, 4), np.nan) for b in bones}
        scores = {b: np.full(n, np.nan) for b in bones}
        secs = {b: np.full(n, np.nan) for b in bones}
        bar = progress(len(instants), "track") if progress else None
        interrupted = False
        gen = track_bones(tracker, init, instants)
        try:
            for res in gen:
                for b in bones:
                    poses[b][res.index] = res.poses[b]
                    scores[b][res.index] = res.scores[b]
                    secs[b][res.index] = res.seconds[b]
                if bar:
                    bar.update(" ".join(f"{b}={res.scores[b]:.3f}" for b in bones))
        except KeyboardInterrupt:
            interrupted = True
        finally:
            gen.close()
            if bar:
                bar.close()
        extra_steps = {}
    elif method == "mbmbt":
        try:
            from core.registration.mbmbt import run_mbmbt
        except ImportError:
            raise InputError("method mbmbt is not available in this version yet") from None
        poses, scores, secs, extra_steps, interrupted = run_mbmbt(trial, init, instants, cfg, progress=progress)
    elif method == "aimt":
        raise InputError("method aimt (interleaved biplane interpolation) is not available in this version yet")
    else:
        raise InputError(f"unknown method {method!r}")

    wall_s = time.perf_counter() - t_start
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    for step, step_poses in extra_steps.items():
        for b in bones:
            p = out_dir / step / f"{b}.tra"
            write_tra(p, step_poses[b], overwrite=force)
            files.append(p)
    for b in bones:
        p = out_dir / f"{b}.tra"
        write_tra(p, poses[b], overwrite=force)
        files.append(p)
    write_timeline_csv(out_dir / "timeline.csv", tl.times_s, scores, secs, overwrite=force)
    files.append(out_dir / "timeline.csv")
    if both:
        try:
            from core.knee.export import export_kinematics_for_trial
        except ImportError:
            export_kinematics_for_trial = None
        if export_kinematics_for_trial is not None:
            written = export_kinematics_for_trial(trial, {b: poses[b] for b in ("femur", "tibia")}, out_dir, force=force)
            files += [Path(p) for p in (written or [])]
    tracked = [i for i in instants if all(np.isfinite(scores[b][i]) for b in bones)]
    return RunSummary(out_dir, bones, len(tracked), wall_s / max(len(tracked), 1),
                      {b: float(np.nanmean(scores[b])) if tracked else float("nan") for b in bones},
                      files, interrupted)
