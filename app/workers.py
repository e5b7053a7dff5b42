"""The only place threads start: core generators run in a QThread.

:class:`GeneratorWorker` pulls items from a generator in a worker thread and
emits each one (``yielded``) to the GUI thread through a queued signal; Cancel
sets a flag checked between items, then closes the generator (so a core
generator's ``finally`` runs in the thread that ran it); a worker made with a
:class:`core.cancel.CancelToken` instead sets the token and lets the core
generator stop itself and yield what it finished. Results are applied to the
state only in the GUI thread, item by item, so a cancelled run leaves every
instant either fully updated or untouched.

:class:`RegistrationRunner` adapts the one run path
(:func:`core.runs.pipeline.run_trial`, as ``kneetrack track`` runs it) to a
:class:`app.state.SessionState`: it only builds the run's inputs from the
session, forwards progress and cancel, and applies the results. Method ``aimt``
(interleaved biplane) runs the same path; its stages (interpolation, template
motion, registration) are reported as they start (``stage``, ``progress``).
"""
from __future__ import annotations

import threading
import traceback
from typing import Callable, Iterator

import numpy as np
from qtpy.QtCore import QObject, QThread, Signal

from app.state import InstantStatus, RunStatus, SessionState
from core.cancel import CancelToken
from core.errors import InputError
from core.io.trial import load_trial
from core.registration.aimt import AimtInstantResult
from core.registration.mbmbt import MbmbtProgress
from core.registration.tracking import InstantResult
from core.runs.config import RunConfig, load_run_config
from core.runs.pipeline import ConfidenceProgress, RunResult, TrackerCache, run_trial

__all__ = ["GeneratorWorker", "RegistrationRunner", "BackgroundFsync"]


class BackgroundFsync:
    """fsync a file descriptor in a daemon thread, so that the GUI thread never waits for the disk.

    ``syncer(fd)`` asks for an fsync of ``fd`` (coalesced: several requests before the thread gets to
    it are one fsync); :meth:`flush` waits until the requests so far are done (before closing the file).
    """

    def __init__(self):
        self._cv = threading.Condition()
        self._pending: set[int] = set()
        self._busy = False
        self._stop = False
        self._thread = threading.Thread(target=self._loop, name="kneetrack-fsync", daemon=True)
        self._thread.start()

    def __call__(self, fd: int) -> None:
        with self._cv:
            self._pending.add(int(fd))
            self._cv.notify_all()

    def _loop(self) -> None:
        import os
        while True:
            with self._cv:
                while not self._pending and not self._stop:
                    self._cv.wait()
                if self._stop and not self._pending:
                    return
                fds, self._pending = self._pending, set()
                self._busy = True
            for fd in fds:
                try:
                    os.fsync(fd)
                except OSError:
                    pass               # the file was closed meanwhile: its data was flushed by then
            with self._cv:
                self._busy = False
                self._cv.notify_all()

    def flush(self, timeout_s: float = 10.0) -> None:
        with self._cv:
            self._cv.wait_for(lambda: not self._pending and not self._busy, timeout=timeout_s)

    def stop(self) -> None:
        with self._cv:
            self._stop = True
            self._cv.notify_all()
        self._thread.join(10.0)


class _Runner(QObject):
    yielded = Signal(object)
    failed = Signal(str)
    done = Signal(bool)  # cancelled?

    def __init__(self, factory: Callable[[], Iterator], cancel: threading.Event, token: CancelToken | None):
        super().__init__()
        self._factory = factory
        self._cancel = cancel
        self._token = token   # set: the generator stops itself (and yields its result)

    def run(self) -> None:
        gen = None
        cancelled = False
        try:
            gen = self._factory()
            for item in gen:
                if self._cancel.is_set() and self._token is None:
                    cancelled = True
                    break
                self.yielded.emit(item)
                if self._cancel.is_set() and self._token is None:
                    cancelled = True
                    break
        except InputError as exc:
            self.failed.emit(str(exc).splitlines()[0] if str(exc) else "bad input")
        except Exception as exc:  # noqa: BLE001 - reported as one line, details on stderr
            traceback.print_exc()
            msg = str(exc).splitlines()[0] if str(exc) else ""
            self.failed.emit(f"{type(exc).__name__}: {msg}")
        finally:
            if gen is not None and hasattr(gen, "close"):
                try:
                    gen.close()
                except Exception:  # noqa: BLE001
                    traceback.print_exc()
            self.done.emit(cancelled or self._cancel.is_set())
            QThread.currentThread().quit()  # the thread ends even if the GUI thread is blocked waiting


class GeneratorWorker(QObject):
    """Run ``factory()`` (a generator) in a QThread.

    Signals: ``yielded(object)`` per item (GUI thread), ``failed(str)`` one-line
    message, ``finished(bool cancelled)`` once, after the thread has stopped.
    With ``token``, :meth:`cancel` sets it and the generator runs on until it
    stops itself (core runs check the token between instants and stages).
    """

    yielded = Signal(object)
    failed = Signal(str)
    finished = Signal(bool)

    def __init__(self, factory: Callable[[], Iterator], parent: QObject | None = None, *,
                 token: CancelToken | None = None):
        super().__init__(parent)
        self._cancel = threading.Event()
        self._token = token
        self._thread = QThread()
        self._runner = _Runner(factory, self._cancel, token)
        self._runner.moveToThread(self._thread)
        self._thread.started.connect(self._runner.run)
        self._runner.yielded.connect(self.yielded)
        self._runner.failed.connect(self.failed)
        self._runner.done.connect(self._on_done)
        self._cancelled = False
        self._running = False

    def start(self) -> None:
        self._running = True
        self._thread.start()

    def cancel(self) -> None:
        self._cancel.set()
        if self._token is not None:
            self._token.cancel()

    @property
    def running(self) -> bool:
        return self._running

    def _on_done(self, cancelled: bool) -> None:
        self._cancelled = cancelled
        self._thread.wait()
        self._running = False
        self.finished.emit(cancelled)

    def wait(self, ms: int = 30000) -> bool:
        """Block until the thread ends (for shutdown only)."""
        return self._thread.wait(ms)


def _method_kw(method: str) -> dict:
    """``method=`` only when it is not the default 'single' (callers and stand-ins written before AIMT)."""
    return {} if method == "single" else {"method": method}


def _aimt_summary(r: AimtInstantResult) -> str:
    """'; cam1 real, the other view interpolated (reliability 0.93); interpolation 0.04 s, ...' of an AIMT instant."""
    rel = [v for v in r.reliability.values() if np.isfinite(v)]
    how = {"interpolated": "interpolated", "extrapolated": "extrapolated", "single": "none (real view only)",
           "frame": "real"}.get(r.interp_mode, r.interp_mode)
    out = f"; {r.real_camera} real, other view {how}" + (f" (reliability {np.mean(rel):.2f})" if rel else "")
    if r.stage_seconds:
        out += "; " + ", ".join(f"{k} {v:.2f} s" for k, v in r.stage_seconds.items())
    return out


class RegistrationRunner(QObject):
    """Background registration on a :class:`SessionState` through :func:`core.runs.pipeline.run_trial`.

    Signals: ``progress(done, total, message)``, ``finished(cancelled, error)``, ``stage(message)`` (an AIMT
    stage starting: 'AIMT instant 5: interpolation' / 'template motion (femur)' / 'registration (femur)').
    ``config`` is the :class:`core.runs.config.RunConfig` of the next run
    (default: the packaged defaults). Each instant's result is one undo step
    group ('registration'); the user's hand-set keyframes are never
    overwritten by a track run.
    """

    progress = Signal(int, int, str)
    finished = Signal(bool, str)
    stage = Signal(str)
    _stage_in = Signal(object)          # AimtStage from the worker thread (queued to the GUI thread)

    def __init__(self, state: SessionState, parent: QObject | None = None):
        super().__init__(parent)
        self.state = state
        self.config: RunConfig | None = None
        self.worker: GeneratorWorker | None = None
        self._trial = None                 # the worker thread's own Trial (frame caches are per thread)
        self._trackers = TrackerCache()    # volumes loaded once across runs
        self._total = 0
        self._done = 0
        self._error = ""
        self._cancelled_inside = False
        self._keep: set = set()
        self._user_edits: set = set()      # (bone, instant) the user edited while the run went on: kept
        self._writing = False
        self._passes_left = 0
        self._next_pass = None
        state.poses_changed.connect(self._on_pose_changed)
        self._stage_in.connect(self._on_stage)
        self.stages: list[str] = []        # the stage messages of the last run (tests, the status bar)

    def _on_stage(self, item) -> None:
        if self.worker is None:
            return
        msg = item.message()
        self.stages.append(msg)
        self.stage.emit(msg)
        self.progress.emit(self._done, self._total, msg)

    def _on_pose_changed(self, bone: str, i: int) -> None:
        if self.worker is not None and self.state.run_status != RunStatus.IDLE and not self._writing:
            self._user_edits.add((bone, int(i)))

    @property
    def running(self) -> bool:
        return self.worker is not None and self.worker.running

    def _run_config(self) -> RunConfig:
        return self.config if self.config is not None else load_run_config()

    def _worker_trial(self):
        if self._trial is None:
            self._trial = load_trial(self.state.trial_path) if self.state.trial_path else self.state.trial
        return self._trial

    def _init(self, bones, current: int) -> dict[str, np.ndarray]:
        """bone -> (N, 4, 4): the shown pose at ``current`` and the session's keyframe poses."""
        st = self.state
        init = {}
        for b in bones:
            P = np.full((st.n_instants, 4, 4), np.nan)
            P[current] = st.display_pose(b, current)
            for k in st.keyframes:
                if st.has_pose(b, k):
                    P[k] = st.poses[b][k]
            init[b] = P
        return init

    # ---------------------------------------------------------------- runs
    def optimise_instant(self, index: int | None = None, *, method: str = "single") -> None:
        """Register every bone at ``index`` (default current) from its current pose (wide search);
        ``method`` 'aimt': on the pair of the real image and the other camera's interpolated one."""
        st = self.state
        i = st.current_index if index is None else int(index)
        init = {}
        for b in st.bone_names:
            P = np.full((st.n_instants, 4, 4), np.nan)
            P[i] = st.display_pose(b, i)
            init[b] = P
        self._start(dict(method=method, init=init, instants=[i]), 1, f"optimising instant {i}"
                    + (" (AIMT)" if method == "aimt" else ""), keep=set())

    def track(self, direction: str, start: int | None = None, stop: int | None = None, *,
              method: str = "single") -> None:
        """Track forward (to the end or ``stop``) or backward (to 0) from ``start``, with ``method``
        'single' or 'aimt' (interleaved biplane).

        The start instant's current pose (shown in the views) is the initial
        guess; instants that are keyframes keep their hand-set pose.
        """
        st = self.state
        s = st.current_index if start is None else int(start)
        if direction == "forward":
            e = st.n_instants - 1 if stop is None else int(stop)
            instants = list(range(s, e + 1))
        elif direction == "backward":
            e = 0 if stop is None else int(stop)
            instants = list(range(s, e - 1, -1))
        else:
            raise ValueError(direction)
        self._start(dict(method=method, init=self._init(st.bone_names, s), instants=instants, direction=direction),
                    len(instants), f"tracking {direction} from instant {s}" + (" (AIMT)" if method == "aimt" else ""),
                    keep=set(st.keyframes))

    def track_range(self, start: int, stop: int, direction: str = "forward", *, passes: int = 1,
                    suspects_only: bool = False, method: str = "single") -> None:
        """The tracking dialog's run: instants ``start`` .. ``stop`` (inclusive, either order; tracked in
        ``direction``), ``passes`` times (each pass after the first re-registers every instant of the
        range from its pose of the pass before), or only the suspect instants of the range (each from
        its current pose, wide search). ``method``: 'single' | 'aimt'."""
        st = self.state
        lo, hi = sorted((int(np.clip(start, 0, st.n_instants - 1)), int(np.clip(stop, 0, st.n_instants - 1))))
        rng = list(range(lo, hi + 1)) if direction == "forward" else list(range(hi, lo - 1, -1))
        if suspects_only:
            sus = set(st.suspect_indices())
            rng = [i for i in rng if i in sus]
            if not rng:
                raise InputError(f"no suspect instant between {lo} and {hi}")
            self._start_instants(rng, direction, f"re-tracking {len(rng)} suspect instant(s)", all_from_pose=True,
                                 **_method_kw(method))
            return
        self._passes_left = max(int(passes), 1) - 1
        self._next_pass = (rng, direction, method)
        self._start_instants(rng, direction, f"tracking {direction}, instants {lo}-{hi}"
                             + (f", pass 1 of {passes}" if passes > 1 else ""), all_from_pose=False,
                             **_method_kw(method))

    def _start_instants(self, instants: list, direction: str, message: str, *, all_from_pose: bool,
                        method: str = "single") -> None:
        st = self.state
        first = instants[0]
        init = self._init(st.bone_names, first)
        if all_from_pose:
            for b in st.bone_names:
                for i in instants:
                    init[b][i] = st.display_pose(b, i)
        self._start(dict(method=method, init=init, instants=instants, direction=direction),
                    len(instants), message + (" (AIMT)" if method == "aimt" else ""), keep=set(st.keyframes))

    def track_mbmbt(self) -> None:
        """Multibody MbMBT over the whole timeline (its step 3 needs every instant).

        Progress arrives per step and instant; the poses are applied when the
        run ends. Cancel stops it between pieces; what was finished by then is
        applied, the rest stays untouched.
        """
        st = self.state
        self._start(dict(method="mbmbt", init=self._init(("femur", "tibia"), st.current_index),
                         instants=list(range(st.n_instants))),
                    4 * st.n_instants, "MbMBT over the whole trial", keep=set(st.keyframes))

    def _start(self, request: dict, total: int, message: str, *, keep: set) -> None:
        if self.running:
            raise RuntimeError("a registration is already running")
        config = self._run_config()
        self._total, self._done, self._error, self._keep = total, 0, "", keep
        self._user_edits = set()
        self.stages = []
        token = CancelToken()
        if request["method"] == "aimt":
            token.on_stage = self._stage_in.emit      # core.registration.aimt reports each stage (worker thread)

        def gen():
            trial = self._worker_trial()
            yield from run_trial(trial, request["init"], config, method=request["method"],
                                 instants=request["instants"], direction=request.get("direction", "auto"),
                                 cancel=token, trackers=self._trackers,
                                 bones=None if request["method"] == "mbmbt" else self.state.bone_names)

        self.worker = GeneratorWorker(gen, self, token=token)
        self.worker.yielded.connect(self._on_item)
        self.worker.failed.connect(self._on_failed)
        self.worker.finished.connect(self._on_finished)
        self.state.set_run_status(RunStatus.RUNNING, message)
        self.progress.emit(0, total, message)
        self.worker.start()

    def cancel(self) -> None:
        self._passes_left = 0
        if self.running:
            self.state.set_run_status(RunStatus.CANCELLING, "cancelling…")
            self.worker.cancel()

    # ---------------------------------------------------------------- results (GUI thread)
    def _set(self, bone: str, i: int, T: np.ndarray, score) -> None:
        st = self.state
        self._writing = True
        try:
            if (bone, i) in self._user_edits:
                return                                   # edited by the user during the run: theirs
            if i in self._keep and st.status[bone][i] == InstantStatus.EDITED and st.has_pose(bone, i):
                st.set_pose(bone, i, st.poses[bone][i], status=InstantStatus.EDITED, score=score)  # keep the user's
            else:
                st.set_pose(bone, i, T, status=InstantStatus.AUTOMATIC, score=score)
        finally:
            self._writing = False

    def _on_item(self, item) -> None:
        st = self.state
        if isinstance(item, InstantResult):
            st.begin_group("registration")
            for b, T in item.poses.items():
                self._set(b, item.index, T, item.scores.get(b))
            st.end_group()
            self._done += 1
            if st.run_status == RunStatus.RUNNING and st.view.follow_tracker:
                st.set_current(item.index)         # only when asked: the user may be reviewing elsewhere
            self.progress.emit(self._done, self._total, f"instant {item.index}: score " +
                               ", ".join(f"{b} {s:.3f}" for b, s in item.scores.items())
                               + (_aimt_summary(item) if isinstance(item, AimtInstantResult) else ""))
        elif isinstance(item, MbmbtProgress):
            self.progress.emit(item.done, item.total, f"{item.step}, instant {item.index}")
        elif isinstance(item, ConfidenceProgress):
            st.set_confidence(item.index, item.confidence)
            self.progress.emit(item.done, item.total, f"confidence, instant {item.index}")
        elif isinstance(item, RunResult):
            if item.method == "mbmbt":
                st.begin_group("registration (MbMBT)")
                for i in item.tracked():
                    for b in item.bones:
                        s = float(item.scores[b][i])
                        self._set(b, i, item.poses[b][i], s)
                st.end_group()
            self._cancelled_inside = item.interrupted

    def _on_failed(self, msg: str) -> None:
        self._error = msg

    def _on_finished(self, cancelled: bool) -> None:
        cancelled = cancelled or self._cancelled_inside
        self._cancelled_inside = False
        self.worker = None
        if not cancelled and not self._error and self._passes_left > 0 and self._next_pass is not None:
            self._passes_left -= 1                 # the next pass: every instant from the last pass's pose
            rng, direction, method = self._next_pass
            self._start_instants(rng, direction, f"tracking {direction}, another pass "
                                 f"({self._passes_left} more after it)", all_from_pose=True, **_method_kw(method))
            return
        self._passes_left, self._next_pass = 0, None
        self.state.set_run_status(RunStatus.IDLE, "cancelled" if cancelled else (self._error or "done"))
        self.finished.emit(cancelled, self._error)

    def shutdown(self) -> None:
        """Cancel and wait for the thread (window close)."""
        self._passes_left = 0
        try:
            self.state.poses_changed.disconnect(self._on_pose_changed)
        except Exception:  # noqa: BLE001
            pass
        if self.worker is not None:
            self.worker.cancel()
            self.worker.wait(60000)
