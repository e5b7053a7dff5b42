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
``<figure>_<bone>`` of :data:`core.analysis.confidence.COLUMNS`; method ``aimt`` adds instead
``real_camera``, ``interp_mode``, ``interp_reliability_<bone>``: :func:`aimt_columns`) and, when femur
and tibia are both tracked, ``kinematics.csv`` and ``ligaments.csv``; MbMBT
adds ``step1/`` and ``step2/`` poses. Every file is written atomically;
existing outputs are only replaced with ``force``. :func:`track_trial` commits
the folder as a set (:mod:`core.runs.outputs`: a temporary sibling swapped into
place, ``run.json`` manifest written last), keeps an interrupted run's finished
instants in ``OUT.partial`` (``resume`` continues from it) and marks lost bones
(``lost_<bone>`` column of ``timeline.csv``: 1 = lost, NaN pose).
"""
from __future__ import annotations

import shutil
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Iterator, Sequence

import numpy as np

from core.analysis.confidence import COLUMNS as CONFIDENCE_COLUMNS
from core.analysis.confidence import ConfidenceConfig, confidence_arrays, run_confidence
from core.analysis.review import ReviewConfig
from core.errors import InputError, OutputExistsError, RunInterrupted
from core.io.atomic import atomic_write_text
from core.io.timeline import format_timeline_csv, read_timeline_csv
from core.io.tra import read_tra
from core.io.trial import check_for_run, read_trial_tra, write_trial_tra
from core.knee.export import export_kinematics_for_trial
from core.registration.aimt import INTERP_MODES, AimtTracker, check_interleaved, track_aimt_bones
from core.registration.mbmbt import MbmbtProgress, MbmbtResult, run_mbmbt
from core.registration.tracking import InstantResult, Tracker, track_bones
from core.runs.config import RunConfig
from core.runs.outputs import (MANIFEST, OutputFolder, check_output_path, partial_dir, read_manifest, recover,
                               verify_folder)

__all__ = ["METHODS", "RunResult", "RunSummary", "run_trial", "track_trial", "write_run_outputs",
           "read_init_poses", "write_timeline_csv", "TrackerCache", "InstantResult", "MbmbtProgress",
           "ConfidenceProgress"]

#: Tracking methods a run can use (``--method``).
METHODS = ("single", "mbmbt", "aimt")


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
    extra_columns : further ``timeline.csv`` columns, name -> (N,) (aimt: ``real_camera``, ``interp_mode``,
        ``interp_reliability_<bone>``; :func:`aimt_columns`).
    lost : bone -> (N,) 1 where the bone was lost (NaN pose: registration impossible and re-acquisition
        failed; :class:`core.registration.tracking.InstantResult`), 0 where tracked, NaN where not run.
    done : instants the run finished (tracked or lost), in the order done.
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
    extra_columns: dict = field(default_factory=dict)
    lost: dict = field(default_factory=dict)
    done: list = field(default_factory=list)

    def lost_instants(self) -> list[int]:
        """Instants where at least one bone was lost."""
        return sorted({int(i) for b in self.lost for i in np.flatnonzero(np.asarray(self.lost[b]) == 1)})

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
               + (" (interrupted)" if r.interrupted else "")]
        lost = r.lost_instants()
        if lost:
            per = ", ".join(f"{b} {int(np.sum(np.asarray(r.lost[b]) == 1))}" for b in r.bones if b in r.lost)
            out.append(f"lost {len(lost)} of {len(r.instants)} instant(s) ({per}; first at {lost[0]}): "
                       f"NaN poses there, lost_<bone> = 1 in timeline.csv")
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
        if not p.exists() and not p.is_symlink():
            raise InputError(f"{p}: no initial guess for bone {b}")
        # a folder, a link loop or a broken link there: read_tra says which
        P = read_tra(p, n_instants=n_instants) if trial is None else read_trial_tra(trial, b, p,
                                                                                      n_instants=n_instants)
        if not np.any(np.all(np.isfinite(P.reshape(len(P), 16)), axis=1)):
            raise InputError(f"{p}: no keyframe (every line is NaN)")
        out[b] = P
    return out


def write_timeline_csv(path: Path, times_s: np.ndarray, scores: dict[str, np.ndarray],
                       seconds: dict[str, np.ndarray], *, overwrite: bool,
                       confidence: dict[str, dict[str, np.ndarray]] | None = None,
                       extra: dict[str, np.ndarray] | None = None,
                       lost: dict[str, np.ndarray] | None = None) -> None:
    """timeline.csv: index,time_s,score_<bone>,seconds_<bone> (NaN = not tracked), then the confidence columns.

    ``lost``: bone -> (N,) 1 = lost, 0 = tracked, NaN = not run (:attr:`RunResult.lost`), written as
    ``lost_<bone>`` after the seconds (only when given).

    ``confidence``: bone -> column -> (N,) (:meth:`RunResult.confidence_columns`); its columns are
    appended as ``<column>_<bone>``, column by column (the spec allows added columns after index,time_s).
    """
    bones = list(scores)
    cols: dict[str, np.ndarray] = {}
    cols.update({f"score_{b}": scores[b] for b in bones})
    cols.update({f"seconds_{b}": seconds[b] for b in bones})
    digits = {}
    for b in bones:
        if lost and b in lost:
            cols[f"lost_{b}"] = lost[b]
            digits[f"lost_{b}"] = 0
    if confidence:
        for c in CONFIDENCE_COLUMNS:
            for b in bones:
                if b in confidence:
                    cols[f"{c}_{b}"] = confidence[b][c]
                    digits[f"{c}_{b}"] = 0 if c in ("views", "ambiguous", "flagged") else 4
    for name, values in (extra or {}).items():        # e.g. aimt's real_camera, interp_mode, interp_reliability_<bone>
        cols[name] = values
        digits[name] = 0 if name in ("real_camera", "interp_mode") else 6 if name.startswith("step1_score_") else 4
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
            counts = {c.name: len(trial.frames(c.name)) for c in trial.cameras}
            why = (" (frame counts differ: " + ", ".join(f"{k} {v}" for k, v in counts.items()) + ")"
                   if len(set(counts.values())) > 1 else "")
            raise InputError(f"{trial.path}: cameras are neither single-plane nor synchronous{why}")
    if method == "aimt":
        check_interleaved(trial)
    if method == "mbmbt":
        if sorted(bones) != ["femur", "tibia"]:
            raise InputError(f"{trial.path}: method mbmbt tracks femur and tibia together (--bones {','.join(bones)})")
        if len(trial.cameras) != 1:
            raise InputError(f"{trial.path}: method mbmbt needs a single-plane trial ({len(trial.cameras)} cameras)")
    return bones, instants


def run_trial(trial, init: dict[str, np.ndarray], config: RunConfig, *, method: str = "single",
              bones: Sequence[str] | None = None, instants: Sequence[int] | None = None,
              direction: str = "auto", cancel=None, trackers: TrackerCache | None = None,
              resume_from: dict | None = None) -> Iterator:
    """Track ``trial`` (a generator): the one run path of CLI, GUI and benchmarks.

    Parameters
    ----------
    trial : :class:`core.io.trial.Trial`.
    init : bone -> (N, 4, 4) initial guesses / keyframes (NaN lines = none).
    config : :class:`core.runs.config.RunConfig`.
    method : 'single' (each bone on its own; single plane or synchronous views) | 'mbmbt' |
        'aimt' (interleaved biplane: :mod:`core.registration.aimt`).
    bones : bones to track (default: all of the trial's; mbmbt: femur and tibia).
    instants : timeline instants (default: all).
    direction : single only: 'auto' | 'forward' | 'backward' (:meth:`Tracker.track`).
    cancel : :class:`core.cancel.CancelToken` checked between instants / pieces.
    trackers : a :class:`TrackerCache` to reuse loaded volumes (the GUI).
    resume_from : an interrupted run's finished instants, not tracked again (:func:`track_trial` ``resume``):
        single: :meth:`core.registration.tracking.Tracker.track`; mbmbt: its steps' poses and scores
        (:func:`core.registration.mbmbt.run_mbmbt`); aimt does not resume.

    Yields
    ------
    single: one :class:`core.registration.tracking.InstantResult` per instant;
    aimt: one :class:`core.registration.aimt.AimtInstantResult` per instant;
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
    if method in ("single", "aimt"):
        poses = {b: np.full((n, 4, 4), np.nan) for b in bones}
        scores = {b: np.full(n, np.nan) for b in bones}
        secs = {b: np.full(n, np.nan) for b in bones}
        lost = {b: np.full(n, np.nan) for b in bones}
        done = []
        if method == "aimt":            # interleaved biplane: core.registration.aimt
            tracker = AimtTracker(trial, bones, config.tracking, config.aimt)
            gen = track_aimt_bones(tracker, init, instants, direction=direction, cancel=cancel)
            extra = aimt_columns(trial, bones)
        else:
            tracker = trackers.get(trial, bones, config.tracking) if trackers else Tracker(trial, bones,
                                                                                            config.tracking)
            gen = track_bones(tracker, init, instants, direction=direction, cancel=cancel, resume_from=resume_from)
            extra = {}
        interrupted = False
        try:
            for r in gen:
                for b in bones:
                    poses[b][r.index], scores[b][r.index], secs[b][r.index] = r.poses[b], r.scores[b], r.seconds[b]
                    lost[b][r.index] = 1.0 if b in getattr(r, "lost", {}) else 0.0
                done.append(int(r.index))
                if extra:
                    _fill_aimt_columns(extra, trial, r)
                yield r
                if cancel is not None and cancel.is_set():
                    interrupted = True
                    break
        except KeyboardInterrupt:
            interrupted = True
        finally:
            gen.close()
        interrupted = interrupted or (cancel is not None and cancel.is_set())   # also set within an instant
        result = RunResult(method, bones, instants, poses, scores, secs, {}, interrupted, 0.0,
                           extra_columns=extra, lost=lost, done=done)
        if method == "aimt":
            tracker = None            # the confidence pass (below) scores the real images only
    else:
        res = None
        mb = run_mbmbt(trial, init, instants, config.tracking, config.mbmbt, cancel=cancel, resume_from=resume_from)
        try:
            for item in mb:
                if isinstance(item, MbmbtResult):
                    res = item
                    continue
                try:
                    yield item
                except KeyboardInterrupt:          # Ctrl-C while the caller had the item: run_mbmbt
                    res = mb.throw(KeyboardInterrupt)   # stops there and returns what it finished
                    break
        finally:
            mb.close()
        done = [i for i in instants if all(np.isfinite(res.scores[b][i]) for b in bones)]
        extra = {f"step1_score_{b}": res.step1_scores[b] for b in bones} if res.step1_scores else {}
        result = RunResult(method, bones, instants, res.poses, res.scores, res.seconds, res.steps, res.interrupted,
                           extra_columns=extra, done=done)
        tracker = None
    result.wall_s = time.perf_counter() - t0
    # aimt: no confidence pass yet (its figures score the real views only: on an interleaved trial they
    # would describe a single-plane registration, not the pseudo-synchronous pair)
    if config.tracking.confidence and not result.interrupted and method != "aimt":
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
            result.interrupted = True        # the poses are complete, the confidence pass is not
        finally:
            gen.close()
        result.confidence_wall_s = time.perf_counter() - t1
    yield result


def aimt_columns(trial, bones: Sequence[str]) -> dict[str, np.ndarray]:
    """Empty (NaN) per-instant columns of an aimt run's ``timeline.csv``.

    ``real_camera``: 0-based index (trial order) of the camera that imaged the instant;
    ``interp_mode``: how the other view was made (:data:`core.registration.aimt.INTERP_MODES`:
    0 none (registered on the real view alone), 1 interpolated, 2 extrapolated);
    ``interp_reliability_<bone>``: mean reliability (0..1) of the synthesised view in the bone's box.
    """
    n = trial.timeline().n_instants
    cols = {"real_camera": np.full(n, np.nan), "interp_mode": np.full(n, np.nan)}
    cols.update({f"interp_reliability_{b}": np.full(n, np.nan) for b in bones})
    return cols


def _fill_aimt_columns(cols: dict, trial, r) -> None:
    names = trial.camera_names
    if getattr(r, "real_camera", "") in names:
        cols["real_camera"][r.index] = names.index(r.real_camera)
    cols["interp_mode"][r.index] = INTERP_MODES.get(getattr(r, "interp_mode", "single"), 0)
    for b, v in getattr(r, "reliability", {}).items():
        if f"interp_reliability_{b}" in cols:
            cols[f"interp_reliability_{b}"][r.index] = v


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
                       overwrite=force, confidence=result.confidence_columns() if result.confidence else None,
                       extra=result.extra_columns or None, lost=result.lost or None)
    files.append(out_dir / "timeline.csv")
    if "femur" in result.bones and "tibia" in result.bones:
        written = export_kinematics_for_trial(trial, {b: result.poses[b] for b in ("femur", "tibia")}, out_dir,
                                              force=force)
        files += [Path(p) for p in (written or [])]
    return files


def _run_file_names(trial) -> set[str]:
    """Every relative path a run of any method over any of the trial's bones writes (and the manifest)."""
    names = {"timeline.csv", "kinematics.csv", "ligaments.csv", MANIFEST}
    for b in trial.bone_names:
        names |= {f"{b}.tra", f"step1/{b}.tra", f"step2/{b}.tra"}
    return names


@dataclass
class _Previous:
    """Poses and per-instant columns of an earlier run folder (a partial one to resume, or a complete one)."""

    folder: Path
    manifest: dict
    poses: dict
    scores: dict
    seconds: dict
    lost: dict
    done: list
    steps: dict = field(default_factory=dict)
    step1_scores: dict = field(default_factory=dict)


def _read_previous(trial, folder: Path, method: str, bones: Sequence[str], n: int) -> _Previous | None:
    """The run in ``folder`` when it is a run of ``method`` over ``bones`` on this trial, else None.

    Raises InputError when its files differ from what its manifest lists (a mixed folder).
    """
    doc = verify_folder(folder)
    if doc is None:
        return None
    if (doc.get("method") != method or list(doc.get("bones", [])) != list(bones) or doc.get("n_instants") != n
            or doc.get("trial") != str(trial.path)):
        return None
    poses = {b: read_trial_tra(trial, b, folder / f"{b}.tra", n_instants=n, exact=True) for b in bones}
    times_s, cols = read_timeline_csv(folder / "timeline.csv")
    if len(times_s) != n:
        raise InputError(f"{folder / 'timeline.csv'}: {len(times_s)} instants, the trial has {n}")
    nan = np.full(n, np.nan)
    steps, step1_scores = {}, {}
    if method == "mbmbt":             # its steps' poses and the step-1 scores: what run_mbmbt resumes from
        steps = {s: {b: read_trial_tra(trial, b, folder / s / f"{b}.tra", n_instants=n, exact=True) for b in bones}
                 for s in ("step1", "step2")}
        step1_scores = {b: cols.get(f"step1_score_{b}", nan).copy() for b in bones}
    return _Previous(folder, doc, poses, {b: cols.get(f"score_{b}", nan).copy() for b in bones},
                     {b: cols.get(f"seconds_{b}", nan).copy() for b in bones},
                     {b: cols.get(f"lost_{b}", nan).copy() for b in bones},
                     [int(i) for i in doc.get("done", [])], steps, step1_scores)


def _merge_previous(result: RunResult, prev: _Previous, rows: Sequence[int]) -> None:
    """Copy the earlier run's poses and columns into ``result`` at ``rows`` (instants this run did not run)."""
    rows = [int(i) for i in rows]
    if not rows:
        return
    for b in result.bones:
        for arr, src in ((result.poses, prev.poses), (result.scores, prev.scores), (result.seconds, prev.seconds)):
            arr[b][rows] = src[b][rows]
        if b not in result.lost:
            result.lost[b] = np.full(len(result.scores[b]), np.nan)
        result.lost[b][rows] = prev.lost[b][rows]
    result.done = sorted(set(result.done) | set(rows))


def _confidence_pass(trial, result: RunResult, config: RunConfig, cancel=None) -> None:
    """The confidence figures of every tracked instant of ``result`` (after a resume)."""
    t1 = time.perf_counter()
    tracker = Tracker(trial, result.bones, config.tracking)
    done = result.tracked()
    gen = run_confidence(tracker, result.poses, done, ConfidenceConfig.from_tracking(config.tracking), cancel=cancel)
    try:
        for i, by_bone in gen:
            result.confidence[i] = by_bone
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        gen.close()
    result.confidence_wall_s = time.perf_counter() - t1


def _finish_interrupted(gen) -> RunResult:
    """The :class:`RunResult` of a :func:`run_trial` generator interrupted while suspended at a yield.

    The interrupt is thrown into it (it stops as on Ctrl-C inside it, keeping what it finished);
    where that piece of the run cannot stop cleanly, the KeyboardInterrupt goes on (nothing written).
    """
    try:
        item = gen.throw(KeyboardInterrupt)
        while not isinstance(item, RunResult):
            item = next(gen)
    except StopIteration:
        raise KeyboardInterrupt from None
    gen.close()
    item.interrupted = True
    return item


class _signals_deferred:
    """Ctrl-C / SIGTERM wait while the outputs are written and committed.

    The Python-level handlers of SIGINT / SIGTERM are replaced by one that only records the
    signal (blocking the signal would not do: the kernel hands a process signal to any thread
    that does not block it, e.g. a numba or BLAS worker, and Python then raises in the main
    thread anyway). Signals recorded are in :attr:`pending` on leaving; the caller reports them
    (the run was interrupted, but its results were committed whole). Outside the main thread
    (the GUI's worker) nothing is changed: no signal reaches a run there.
    """

    def __enter__(self):
        import signal
        import threading
        self.pending: list[int] = []
        self._old = {}
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, lambda signum, frame: self.pending.append(int(signum)))
        return self

    def __exit__(self, *exc):
        import signal
        for sig, h in self._old.items():
            signal.signal(sig, h if h is not None else signal.SIG_DFL)
        return False


def track_trial(trial, init_dir: Path, out_dir: Path, config: RunConfig, *, method: str = "single",
                bones: Sequence[str] | None = None, instants: Sequence[int] | None = None, force: bool = False,
                progress: Callable | None = None, cancel=None, resume: bool = False) -> RunSummary:
    """Track ``trial`` from ``INIT_DIR/<bone>.tra`` and write the output folder (``kneetrack track``).

    Everything is checked before the run starts (bones, instants, initial
    guesses, existing outputs, that the output folder can be written: its
    temporary sibling is made first). ``progress`` is an optional factory
    ``progress(total, label)`` returning an object with ``update(text)`` and ``close()``.

    The folder is committed as a set (:mod:`core.runs.outputs`): ``OUT`` is
    the complete old run or the complete new one, with a ``run.json``
    manifest. With ``force`` the old run's outputs are replaced as a whole;
    when that run tracked the same bones of this trial with the same method,
    the instants outside ``instants`` keep its poses and scores (their
    confidence columns are not carried). An interrupted run (Ctrl-C, SIGTERM
    or ``cancel``) commits what it finished into ``OUT.partial`` and raises
    :class:`core.errors.RunInterrupted`; ``resume`` continues from
    ``OUT.partial`` (method ``single``), tracking only the instants it had not
    finished, and removes it once ``OUT`` is committed.
    """
    if not trial.bones:
        raise InputError(f"{trial.path}: the trial has no [[bones]] to track (a camera-only trial)")
    bones, instants = check_run(trial, method, bones, instants)
    out_dir = check_output_path(out_dir)
    n = trial.timeline().n_instants
    recover(out_dir)
    previous = None
    if resume:
        part = partial_dir(out_dir)
        if method == "aimt":
            raise InputError("--resume: --method aimt does not resume (run it again; single and mbmbt resume)")
        if not part.is_dir():
            raise InputError(f"{part}: no interrupted run to resume")
        previous = _read_previous(trial, part, method, bones, n)
        if previous is None:
            raise InputError(f"{part}: not an interrupted run of --method {method} --bones {','.join(bones)} "
                             f"of {trial.path}")
    if not force:
        clash = [o for o in output_files(trial, method, bones) if (out_dir / o).exists()]
        if clash:
            raise OutputExistsError(f"{out_dir}: would overwrite {', '.join(clash)} (use --force)")
    old_doc = read_manifest(out_dir) if out_dir.is_dir() else None
    init = read_init_poses(init_dir, bones, n, trial=trial)
    # volumes, meshes, every frame, initial poses in view: before any work
    check_for_run(trial, bones, frames="all", init=init, init_dir=init_dir)
    earlier = None
    if force and previous is None and old_doc is not None and old_doc.get("status") == "complete" \
            and len(set(instants)) < n:
        earlier = _read_previous(trial, out_dir, method, bones, n)       # instants outside this run keep it
    folder = OutputFolder(out_dir)                                      # can it be written? before any work
    try:
        todo = list(instants)
        run_config = config
        resume_from = None
        if previous is not None:            # the chain goes on from the finished instants' poses
            todo = [i for i in instants if i not in set(previous.done)]
            resume_from = {"done": previous.done, "poses": previous.poses, "scores": previous.scores}
            if method == "mbmbt":           # run_mbmbt skips what each step finished
                resume_from.update(steps=previous.steps, step1_scores=previous.step1_scores,
                                   seconds=previous.seconds)
            run_config = replace(config, tracking=replace(config.tracking, confidence=False))
        result = None
        if todo:
            total = len(todo) * (4 if method == "mbmbt" else 1) + (len(todo) if run_config.tracking.confidence else 0)
            if method == "mbmbt" and previous is not None:     # the pieces each step has still to do
                fin = lambda P, i: all(np.all(np.isfinite(P[b][i])) for b in bones)  # noqa: E731
                total = sum(2 * (not fin(previous.steps["step1"], i)) + (not fin(previous.steps["step2"], i))
                            + (not fin(previous.poses, i)) for i in instants)
            bar = progress(total, method) if progress else None
            gen = run_trial(trial, init, run_config, method=method, bones=bones, instants=instants,
                            cancel=cancel, resume_from=resume_from)
            try:
                for item in gen:
                    if isinstance(item, RunResult):
                        result = item
                    elif bar and isinstance(item, InstantResult):
                        bar.update(" ".join(f"{b}={item.scores[b]:.3f}" for b in bones))
                    elif bar:
                        bar.update(f"{item.step}, instant {item.index}")
            except KeyboardInterrupt:          # Ctrl-C outside the generator (e.g. in the progress bar):
                result = _finish_interrupted(gen)   # hand it to the run, which returns what it finished
            finally:
                if bar:
                    bar.close()
        else:
            nan = np.full(n, np.nan)
            result = RunResult(method, list(bones), list(instants), {b: np.full((n, 4, 4), np.nan) for b in bones},
                               {b: nan.copy() for b in bones}, {b: nan.copy() for b in bones},
                               lost={b: nan.copy() for b in bones})
        if previous is not None:
            _merge_previous(result, previous, [i for i in previous.done if i not in set(todo)])
            result.instants = list(instants)
            if config.tracking.confidence and not result.interrupted and method != "aimt":
                _confidence_pass(trial, result, config, cancel)   # aimt: it would score the real view only
        elif earlier is not None and not result.interrupted:
            _merge_previous(result, earlier, [i for i in range(n) if i not in set(instants)])
        done = sorted(set(result.done or result.tracked()))
        info = {"trial": str(trial.path), "method": method, "bones": list(bones), "n_instants": n,
                "instants": [int(i) for i in instants], "done": done,
                "lost": {b: [int(i) for i in np.flatnonzero(np.asarray(result.lost.get(b, [])) == 1)]
                         for b in bones},
                "interrupted": bool(result.interrupted), "config": list(config.sources)}
        with _signals_deferred() as deferred:
            written = write_run_outputs(trial, result, folder.tmp, force=True)
            own = [Path(p).relative_to(folder.tmp).as_posix() for p in written]
            if result.interrupted:
                target = folder.commit_partial(own, info)
            else:
                drop = (set(old_doc["files"]) if old_doc else _run_file_names(trial)) if force else set()
                target = folder.commit(own, {**info, "status": "complete"}, drop_old=drop)
                if resume:
                    shutil.rmtree(partial_dir(out_dir), ignore_errors=True)
    finally:
        folder.discard()
    summary = RunSummary(target, result, [target / f for f in own])
    if deferred.pending and not result.interrupted:
        raise RunInterrupted(f"interrupted while the results were being written: {target} holds the complete "
                             f"new run", partial=None, summary=summary, signum=deferred.pending[-1])
    if result.interrupted:
        raise RunInterrupted(f"interrupted: {len(done)} of {len(instants)} instant(s) finished, kept in {target} "
                             f"(continue with --resume); {out_dir} untouched", partial=target, summary=summary)
    return summary
