"""The one run path: track a trial with a :class:`core.runs.config.RunConfig`.

:func:`run_trial` is the generator every caller drives: ``kneetrack track`` /
``kneetrack demo`` (through :func:`track_trial`, which also checks the output
folder and writes it), the GUI's background worker and the benchmarks. It
yields progress and ends with one :class:`RunResult`; a
:class:`core.cancel.CancelToken` stops it between instants (single-body) or
between finished pieces (MbMBT), and the result then holds what was finished.

Output folder (spec ``kneetrack-trial/1``): ``<bone>.tra`` per tracked bone
(in the bone's pose-file frame: Autoscoper's volume frame for the TIFF bones of
an Autoscoper cfg, so Autoscoper opens them as they are; initial guesses are
read in the same frame: :func:`core.io.trial.read_trial_tra`),
``timeline.csv`` (index, time_s, score_<bone>, seconds_<bone>, then, when the
run computes them (``tracking.confidence``), the confidence figures
``<figure>_<bone>`` of :data:`core.analysis.confidence.COLUMNS`) and, when femur
and tibia are both tracked, ``kinematics.csv`` and ``ligaments.csv``; MbMBT
adds ``step1/`` and ``step2/`` poses. Every file is written atomically;
existing outputs are only replaced with ``force``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from core.analysis.confidence import COLUMNS as CONFIDENCE_COLUMNS
from core.analysis.confidence import ConfidenceConfig, confidence_arrays, run_confidence
from core.analysis.review import ReviewConfig
from core.errors import InputError, OutputExistsError
from core.io.atomic import atomic_write_text
from core.io.timeline import format_timeline_csv
from core.io.tra import read_tra
from core.io.trial import read_trial_tra, write_trial_tra
from core.knee.export import export_kinematics_for_trial
from core.registration.mbmbt import MbmbtProgress, MbmbtResult, run_mbmbt
from core.registration.tracking import InstantResult, Tracker, track_bones
from core.runs.config import RunConfig

__all__ = ["METHODS", "RunResult", "RunSummary", "run_trial", "track_trial", "write_run_outputs",
           "read_init_poses", "write_timeline_csv", "TrackerCache", "InstantResult", "MbmbtProgress",
           "ConfidenceProgress"]

#: Tracking methods a run can use (``--method``).
METHODS = ("single", "mbmbt")


@dataclass
class RunResult:
    """What a run computed, over a timeline of N instants.

    Attributes
    ----------
    method : 'single' | 'mbmbt'.
    bones : bones tracked.
    instants : instants asked for.
    poses : bone -> (N, 4, 4) T_world_from_model (NaN = not tracked).
    scores : bone -> (N,) final similarity (NaN = not tracked).
    seconds : bone -> (N,) wall time per instant, s.
    steps : MbMBT's intermediate poses {'step1': {bone: (N, 4, 4)}, 'step2': ...}; {} for single.
    interrupted : cancelled or Ctrl-C before the end.
    wall_s : wall time of the whole run, s.
    confidence : instant -> bone -> :class:`core.analysis.confidence.InstantConfidence`
        ({} when ``tracking.confidence`` is off or the run was interrupted before it).
    confidence_wall_s : wall time of the confidence pass after the tracking, s (not in ``wall_s``).
    """

    method: str
    bones: list[str]
    instants: list[int]
    poses: dict[str, np.ndarray]
    scores: dict[str, np.ndarray]
    seconds: dict[str, np.ndarray]
    steps: dict = field(default_factory=dict)
    interrupted: bool = False
    wall_s: float = 0.0
    confidence: dict = field(default_factory=dict)
    confidence_wall_s: float = 0.0

    def tracked(self) -> list[int]:
        """Instants where every bone has a score."""
        return [i for i in self.instants if all(np.isfinite(self.scores[b][i]) for b in self.bones)]

    def confidence_columns(self, review: ReviewConfig | None = None) -> dict[str, dict[str, np.ndarray]]:
        """bone -> confidence column (:data:`core.analysis.confidence.COLUMNS`) -> (N,), NaN where not computed.

        ``flagged`` is 1 where :meth:`core.analysis.review.ReviewConfig.confidence_reasons` finds a reason.
        """
        n = len(next(iter(self.scores.values()))) if self.scores else 0
        rc = review or ReviewConfig()
        flags = {(i, b): bool(rc.confidence_reasons(c)) for i, by in self.confidence.items() for b, c in by.items()}
        return confidence_arrays(self.confidence, self.bones, n, flags=flags)


@dataclass
class ConfidenceProgress:
    """The confidence figures of one instant, computed after its tracking (``step`` 'confidence').

    ``confidence``: bone -> :class:`core.analysis.confidence.InstantConfidence`;
    ``done`` of ``total`` instants.
    """

    index: int
    confidence: dict
    done: int = 0
    total: int = 0
    step: str = "confidence"


@dataclass
class RunSummary:
    """What :func:`track_trial` did (for printing)."""

    out_dir: Path
    result: RunResult
    files: list[Path] = field(default_factory=list)

    def lines(self) -> list[str]:
        r = self.result
        n = len(r.tracked())
        out = [f"tracked {n} instant(s) of {', '.join(r.bones)} "
               f"in {r.wall_s / max(n, 1):.3f} s per instant (wall)"
               + (" (interrupted: partial results written)" if r.interrupted else "")]
        if r.confidence:
            cols = r.confidence_columns()
            n_flag = sum(int(np.nansum(cols[b]["flagged"])) for b in r.bones)
            n_amb = sum(int(np.nansum(cols[b]["ambiguous"])) for b in r.bones)
            out.append(f"confidence: {len(r.confidence)} instant(s) in {r.confidence_wall_s:.1f} s; "
                       f"{n_flag} bone-instant(s) flagged ({n_amb} ambiguous)")
        for b in r.bones:
            s = float(np.nanmean(r.scores[b])) if n else float("nan")
            out.append(f"  {b}: mean similarity {s:.4f}")
        out += [f"wrote {p}" for p in self.files]
        return out


class TrackerCache:
    """Trackers kept between runs (the GUI's repeated runs reuse the loaded volumes).

    A tracker is reused for the same trial object, bones and tracking config.
    """

    def __init__(self) -> None:
        self._items: dict = {}

    def get(self, trial, bones: Sequence[str], tracking) -> Tracker:
        key = (id(trial), tuple(bones), tracking)
        if key not in self._items:
            self._items = {k: v for k, v in self._items.items() if k[0] == id(trial)}
            self._items[key] = Tracker(trial, list(bones), tracking)
        return self._items[key]


def read_init_poses(init_dir: Path, bones: Sequence[str], n_instants: int, *, trial=None) -> dict[str, np.ndarray]:
    """Read ``INIT_DIR/<bone>.tra`` for each bone -> (N, 4, 4) ``T_world_from_model`` with NaN lines.

    With ``trial``, each file is in its bone's pose-file frame (:func:`core.io.trial.read_trial_tra`).
    """
    init_dir = Path(init_dir)
    if not init_dir.is_dir():
        raise InputError(f"{init_dir}: initial-guess folder not found")
    out = {}
    for b in bones:
        p = init_dir / f"{b}.tra"
        if not p.is_file():
            raise InputError(f"{p}: no initial guess for bone {b}")
        P = read_tra(p, n_instants=n_instants) if trial is None else read_trial_tra(trial, b, p,
                                                                                      n_instants=n_instants)
        if not np.any(np.all(np.isfinite(P.reshape(len(P), 16)), axis=1)):
            raise InputError(f"{p}: no keyframe (every line is NaN)")
        out[b] = P
    return out


def write_timeline_csv(path: Path, times_s: np.ndarray, scores: dict[str, np.ndarray],
                       seconds: dict[str, np.ndarray], *, overwrite: bool,
                       confidence: dict[str, dict[str, np.ndarray]] | None = None) -> None:
    """timeline.csv: index,time_s,score_<bone>,seconds_<bone> (NaN = not tracked), then the confidence columns.

    ``confidence``: bone -> column -> (N,) (:meth:`RunResult.confidence_columns`); its columns are
    appended as ``<column>_<bone>``, column by column (the spec allows added columns after index,time_s).
    """
    bones = list(scores)
    cols: dict[str, np.ndarray] = {}
    cols.update({f"score_{b}": scores[b] for b in bones})
    cols.update({f"seconds_{b}": seconds[b] for b in bones})
    digits = {}
    if confidence:
        for c in CONFIDENCE_COLUMNS:
            for b in bones:
                if b in confidence:
                    cols[f"{c}_{b}"] = confidence[b][c]
                    digits[f"{c}_{b}"] = 0 if c in ("views", "ambiguous", "flagged") else 4
    atomic_write_text(path, format_timeline_csv(times_s, cols, digits=digits), overwrite=overwrite)


def check_run(trial, method: str, bones: Sequence[str] | None, instants: Sequence[int] | None):
    """Validated (bones, instants) of a run, or an InputError naming the trial, before any work."""
    if method not in METHODS:
        raise InputError(f"unknown method {method!r} (choose {', '.join(METHODS)})")
    names = [b.name for b in trial.bones]
    bones = list(bones) if bones else (["femur", "tibia"] if method == "mbmbt" else names)
    for b in bones:
        if b not in names:
            raise InputError(f"{trial.path}: no bone named {b!r} (trial has {', '.join(names)})")
    if len(set(bones)) != len(bones):
        raise InputError(f"--bones: a bone is named twice ({', '.join(bones)})")
    tl = trial.timeline()
    n = tl.n_instants
    instants = list(range(n)) if instants is None else [int(i) for i in instants]
    if not instants:
        raise InputError(f"{trial.path}: no instant to track")
    for i in instants:
        if not 0 <= i < n:
            raise InputError(f"{trial.path}: instant {i} outside the timeline (0..{n - 1})")
    if method == "single":
        views = {len(tl.cameras_at(i)) for i in instants}
        if len(trial.cameras) > 1 and not tl.is_synchronous and max(views) > 1:
            raise InputError(f"{trial.path}: cameras are neither single-plane nor synchronous")
    if method == "mbmbt":
        if sorted(bones) != ["femur", "tibia"]:
            raise InputError(f"{trial.path}: method mbmbt tracks femur and tibia together (--bones {','.join(bones)})")
        if len(trial.cameras) != 1:
            raise InputError(f"{trial.path}: method mbmbt needs a single-plane trial ({len(trial.cameras)} cameras)")
    return bones, instants


def run_trial(trial, init: dict[str, np.ndarray], config: RunConfig, *, method: str = "single",
              bones: Sequence[str] | None = None, instants: Sequence[int] | None = None,
              direction: str = "auto", cancel=None, trackers: TrackerCache | None = None) -> Iterator:
    """Track ``trial`` (a generator): the one run path of CLI, GUI and benchmarks.

    Parameters
    ----------
    trial : :class:`core.io.trial.Trial`.
    init : bone -> (N, 4, 4) initial guesses / keyframes (NaN lines = none).
    config : :class:`core.runs.config.RunConfig`.
    method : 'single' (each bone on its own; single plane or synchronous views) | 'mbmbt'.
    bones : bones to track (default: all of the trial's; mbmbt: femur and tibia).
    instants : timeline instants (default: all).
    direction : single only: 'auto' | 'forward' | 'backward' (:meth:`Tracker.track`).
    cancel : :class:`core.cancel.CancelToken` checked between instants / pieces.
    trackers : a :class:`TrackerCache` to reuse loaded volumes (the GUI).

    Yields
    ------
    single: one :class:`core.registration.tracking.InstantResult` per instant;
    mbmbt: one :class:`core.registration.mbmbt.MbmbtProgress` per finished piece;
    then, with ``tracking.confidence``, one :class:`ConfidenceProgress` per tracked instant
    (:mod:`core.analysis.confidence`; cancelling stops it, the result keeps what was done);
    then one :class:`RunResult` (the last item).
    """
    bones, instants = check_run(trial, method, bones, instants)
    n = trial.timeline().n_instants
    for b in bones:
        if b not in init:
            raise InputError(f"no initial guess for bone {b}")
    t0 = time.perf_counter()
    if method == "single":
        poses = {b: np.full((n, 4, 4), np.nan) for b in bones}
        scores = {b: np.full(n, np.nan) for b in bones}
        secs = {b: np.full(n, np.nan) for b in bones}
        tracker = trackers.get(trial, bones, config.tracking) if trackers else Tracker(trial, bones, config.tracking)
        interrupted = False
        gen = track_bones(tracker, init, instants, direction=direction, cancel=cancel)
        try:
            for r in gen:
                for b in bones:
                    poses[b][r.index], scores[b][r.index], secs[b][r.index] = r.poses[b], r.scores[b], r.seconds[b]
                yield r
                if cancel is not None and cancel.is_set():
                    interrupted = True
                    break
        except KeyboardInterrupt:
            interrupted = True
        finally:
            gen.close()
        interrupted = interrupted or (cancel is not None and cancel.is_set())   # also set within an instant
        result = RunResult(method, bones, instants, poses, scores, secs, {}, interrupted, 0.0)
    else:
        res = None
        for item in run_mbmbt(trial, init, instants, config.tracking, config.mbmbt, cancel=cancel):
            if isinstance(item, MbmbtResult):
                res = item
            else:
                yield item
        result = RunResult(method, bones, instants, res.poses, res.scores, res.seconds, res.steps, res.interrupted)
        tracker = None
    result.wall_s = time.perf_counter() - t0
    if config.tracking.confidence and not result.interrupted:
        t1 = time.perf_counter()
        if tracker is None:
            tracker = trackers.get(trial, bones, config.tracking) if trackers else Tracker(trial, bones,
                                                                                            config.tracking)
        done = result.tracked()
        gen = run_confidence(tracker, result.poses, done, ConfidenceConfig.from_tracking(config.tracking),
                             cancel=cancel)
        try:
            for k, (i, by_bone) in enumerate(gen):
                result.confidence[i] = by_bone
                yield ConfidenceProgress(i, by_bone, k + 1, len(done))
        except KeyboardInterrupt:
            pass
        finally:
            gen.close()
        result.confidence_wall_s = time.perf_counter() - t1
    yield result


def output_files(trial, method: str, bones: Sequence[str]) -> list[str]:
    """Relative paths a run of ``method`` over ``bones`` writes."""
    both = "femur" in bones and "tibia" in bones
    out = [f"{b}.tra" for b in bones] + ["timeline.csv"] + (["kinematics.csv", "ligaments.csv"] if both else [])
    if method == "mbmbt":
        out += [f"{s}/{b}.tra" for s in ("step1", "step2") for b in bones]
    return out


def write_run_outputs(trial, result: RunResult, out_dir: Path, *, force: bool = False) -> list[Path]:
    """Write a :class:`RunResult` into ``out_dir`` (module docstring); the files written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    files = []
    for step, step_poses in result.steps.items():
        for b in result.bones:
            p = out_dir / step / f"{b}.tra"
            write_trial_tra(trial, b, p, step_poses[b], overwrite=force)
            files.append(p)
    for b in result.bones:
        p = out_dir / f"{b}.tra"
        write_trial_tra(trial, b, p, result.poses[b], overwrite=force)
        files.append(p)
    write_timeline_csv(out_dir / "timeline.csv", trial.timeline().times_s, result.scores, result.seconds,
                       overwrite=force, confidence=result.confidence_columns() if result.confidence else None)
    files.append(out_dir / "timeline.csv")
    if "femur" in result.bones and "tibia" in result.bones:
        written = export_kinematics_for_trial(trial, {b: result.poses[b] for b in ("femur", "tibia")}, out_dir,
                                              force=force)
        files += [Path(p) for p in (written or [])]
    return files


def track_trial(trial, init_dir: Path, out_dir: Path, config: RunConfig, *, method: str = "single",
                bones: Sequence[str] | None = None, instants: Sequence[int] | None = None, force: bool = False,
                progress: Callable | None = None, cancel=None) -> RunSummary:
    """Track ``trial`` from ``INIT_DIR/<bone>.tra`` and write the output folder (``kneetrack track``).

    Everything is checked before the run starts (bones, instants, initial
    guesses, existing outputs). ``progress`` is an optional factory
    ``progress(total, label)`` returning an object with ``update(text)`` and ``close()``.
    """
    bones, instants = check_run(trial, method, bones, instants)
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise InputError(f"{out_dir}: exists and is not a folder")
    if not force:
        clash = [o for o in output_files(trial, method, bones) if (out_dir / o).exists()]
        if clash:
            raise OutputExistsError(f"{out_dir}: would overwrite {', '.join(clash)} (use --force)")
    init = read_init_poses(init_dir, bones, trial.timeline().n_instants, trial=trial)
    total = len(instants) * (4 if method == "mbmbt" else 1) + (len(instants) if config.tracking.confidence else 0)
    bar = progress(total, method) if progress else None
    result = None
    try:
        for item in run_trial(trial, init, config, method=method, bones=bones, instants=instants, cancel=cancel):
            if isinstance(item, RunResult):
                result = item
            elif bar and isinstance(item, InstantResult):
                bar.update(" ".join(f"{b}={item.scores[b]:.3f}" for b in bones))
            elif bar:
                bar.update(f"{item.step}, instant {item.index}")
    finally:
        if bar:
            bar.close()
    return RunSummary(out_dir, result, write_run_outputs(trial, result, out_dir, force=force))
