"""The only place threads start: core generators run in a QThread.

:class:`GeneratorWorker` pulls items from a generator in a worker thread and
emits each one (``yielded``) to the GUI thread through a queued signal; Cancel
sets a flag checked between items, then closes the generator (so a core
generator's ``finally`` runs in the thread that ran it). Results are applied
to the state only in the GUI thread, item by item, so a cancelled run leaves
every instant either fully updated or untouched.

:class:`RegistrationRunner` wires a :class:`core.registration.tracking.Tracker` run
(``register_instant`` or ``track``) to a :class:`app.state.SessionState`.
"""
from __future__ import annotations

import threading
import traceback
from typing import Callable, Iterator

import numpy as np
from qtpy.QtCore import QObject, QThread, Signal

from app.state import InstantStatus, RunStatus, SessionState
from core.errors import InputError

__all__ = ["GeneratorWorker", "RegistrationRunner"]


class _Runner(QObject):
    yielded = Signal(object)
    failed = Signal(str)
    done = Signal(bool)  # cancelled?

    def __init__(self, factory: Callable[[], Iterator], cancel: threading.Event):
        super().__init__()
        self._factory = factory
        self._cancel = cancel

    def run(self) -> None:
        gen = None
        cancelled = False
        try:
            gen = self._factory()
            for item in gen:
                if self._cancel.is_set():
                    cancelled = True
                    break
                self.yielded.emit(item)
                if self._cancel.is_set():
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
    """

    yielded = Signal(object)
    failed = Signal(str)
    finished = Signal(bool)

    def __init__(self, factory: Callable[[], Iterator], parent: QObject | None = None):
        super().__init__(parent)
        self._cancel = threading.Event()
        self._thread = QThread()
        self._runner = _Runner(factory, self._cancel)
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


class RegistrationRunner(QObject):
    """Background registration on a :class:`SessionState`.

    Signals: ``progress(done, total, message)``, ``finished(cancelled, error)``.
    Each instant's result is one undo step group ('registration'); the user's
    hand-set keyframes are never overwritten by a track run.
    """

    progress = Signal(int, int, str)
    finished = Signal(bool, str)

    def __init__(self, state: SessionState, parent: QObject | None = None):
        super().__init__(parent)
        self.state = state
        self._tracker = None
        self._tracker_key = None
        self.worker: GeneratorWorker | None = None
        self._total = 0
        self._done = 0
        self._error = ""
        self.config = None

    # ---------------------------------------------------------------- tracker
    def tracker(self):
        from core.registration.tracking import Tracker, TrackingConfig
        cfg = self.config or TrackingConfig()
        key = id(cfg)
        if self._tracker is None or self._tracker_key != key:
            # the worker gets its own Trial (frame caches are not shared across threads)
            trial = self.state.trial
            if self.state.trial_path:
                from core.io.trial import load_trial
                trial = load_trial(self.state.trial_path)
            self._tracker = Tracker(trial, self.state.bone_names, cfg)
            self._tracker_key = key
        return self._tracker

    @property
    def running(self) -> bool:
        return self.worker is not None and self.worker.running

    # ---------------------------------------------------------------- runs
    def optimise_instant(self, index: int | None = None) -> None:
        """Register every bone at ``index`` (default current) from its current pose."""
        st = self.state
        i = st.current_index if index is None else int(index)
        T_init = st.display_poses(i)

        def gen():
            tr = self.tracker()
            res = tr.register_instant(i, T_init)
            yield ("instant", i, {b: r[0] for b, r in res.items()}, {b: r[1] for b, r in res.items()})

        self._start(gen, 1, f"optimising instant {i}")

    def track(self, direction: str, start: int | None = None, stop: int | None = None) -> None:
        """Track forward (to the end or ``stop``) or backward (to 0) from ``start``.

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
        init = {}
        for b in st.bone_names:
            P = np.full((st.n_instants, 4, 4), np.nan)
            P[s] = st.display_pose(b, s)
            for k in st.keyframes:
                if st.has_pose(b, k):
                    P[k] = st.poses[b][k]
            init[b] = P
        keyframes = set(st.keyframes)

        def gen():
            from core.registration.tracking import track_bones
            tr = self.tracker()
            for r in track_bones(tr, init, instants, direction=direction):   # half of the bones in a helper process
                yield ("instant", r.index, r.poses, r.scores, r.index in keyframes)

        self._start(gen, len(instants), f"tracking {direction} from instant {s}")

    def track_mbmbt(self) -> None:
        """Multibody MbMBT over the whole timeline (its step 3 needs every instant).

        Progress arrives per step and instant; the poses are applied when the
        run ends. Cancel interrupts it between instants; what was finished by
        then is applied (core.registration.mbmbt returns it), the rest stays untouched.
        """
        st = self.state
        init = {}
        for b in ("femur", "tibia"):
            P = np.full((st.n_instants, 4, 4), np.nan)
            P[st.current_index] = st.display_pose(b, st.current_index)
            for k in st.keyframes:
                if st.has_pose(b, k):
                    P[k] = st.poses[b][k]
            init[b] = P
        instants = list(range(st.n_instants))
        keyframes = set(st.keyframes)
        runner = self

        class _Bar:
            def __init__(self, total, label):
                self.done = 0
                runner._total = total

            def update(self, text=""):
                self.done += 1
                runner.progress.emit(self.done, runner._total, text)  # queued to the GUI thread
                if runner.worker is not None and runner.worker._cancel.is_set():
                    raise KeyboardInterrupt  # core.registration.mbmbt stops and returns what it finished

            def close(self):
                pass

        def gen():
            from core.io.trial import load_trial
            from core.registration.mbmbt import run_mbmbt
            from core.registration.tracking import TrackingConfig
            trial = load_trial(st.trial_path)
            poses, scores, _secs, _steps, interrupted = run_mbmbt(
                trial, init, instants, self.config or TrackingConfig(), progress=_Bar)
            yield ("trial", poses, scores, keyframes, interrupted)

        self._start(gen, 3 * len(instants), "MbMBT over the whole trial")

    def _apply_trial(self, poses, scores, keyframes) -> None:
        st = self.state
        st.begin_group("registration (MbMBT)")
        for i in range(st.n_instants):
            if not all(np.all(np.isfinite(poses[b][i])) for b in poses):
                continue
            for b in poses:
                sc = float(scores[b][i]) if np.isfinite(scores[b][i]) else None
                if i in keyframes and st.status[b][i] == InstantStatus.EDITED and st.has_pose(b, i):
                    st.set_pose(b, i, st.poses[b][i], status=InstantStatus.EDITED, score=sc)
                else:
                    st.set_pose(b, i, poses[b][i], status=InstantStatus.AUTOMATIC, score=sc)
        st.end_group()

    def _start(self, factory, total: int, message: str) -> None:
        if self.running:
            raise RuntimeError("a registration is already running")
        self._total, self._done, self._error = total, 0, ""
        self.worker = GeneratorWorker(factory, self)
        self.worker.yielded.connect(self._on_item)
        self.worker.failed.connect(self._on_failed)
        self.worker.finished.connect(self._on_finished)
        self.state.set_run_status(RunStatus.RUNNING, message)
        self.progress.emit(0, total, message)
        self.worker.start()

    def cancel(self) -> None:
        if self.running:
            self.state.set_run_status(RunStatus.CANCELLING, "cancelling…")
            self.worker.cancel()

    def _on_item(self, item) -> None:
        if item[0] == "trial":
            _, poses, scores, keyframes, interrupted = item
            self._apply_trial(poses, scores, keyframes)
            if interrupted:
                self._cancelled_inside = True
            return
        kind, i, poses, scores, *rest = item
        keep_hand = bool(rest and rest[0])
        st = self.state
        st.begin_group("registration")
        for b, T in poses.items():
            if keep_hand and st.status[b][i] == InstantStatus.EDITED and st.has_pose(b, i):
                # keep the user's keyframe pose but record its score
                st.set_pose(b, i, st.poses[b][i], status=InstantStatus.EDITED, score=scores.get(b))
                continue
            st.set_pose(b, i, T, status=InstantStatus.AUTOMATIC, score=scores.get(b))
        st.end_group()
        self._done += 1
        if st.run_status == RunStatus.RUNNING:
            st.set_current(i)
        self.progress.emit(self._done, self._total, f"instant {i}: score " +
                           ", ".join(f"{b} {s:.3f}" for b, s in scores.items()))

    def _on_failed(self, msg: str) -> None:
        self._error = msg

    def _on_finished(self, cancelled: bool) -> None:
        cancelled = cancelled or getattr(self, "_cancelled_inside", False)
        self._cancelled_inside = False
        self.worker = None
        self.state.set_run_status(RunStatus.IDLE, "cancelled" if cancelled else (self._error or "done"))
        self.finished.emit(cancelled, self._error)

    def shutdown(self) -> None:
        """Cancel and wait for the thread (window close)."""
        if self.worker is not None:
            self.worker.cancel()
            self.worker.wait(60000)
