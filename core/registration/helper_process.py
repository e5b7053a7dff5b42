"""A second Python process that takes half of a trial's registration work.

One view's registration is a chain of small numba kernels and Python glue:
on the 2-core reference machine two numba threads make it only 1.33x faster
than one (MbMBT on the lunge phantom: 1.10 s per instant with one thread,
0.83 s with two). Two processes of one thread each split the work instead, where it
is independent: the two bones' single-body chains, or different instants.

The helper is started with :mod:`subprocess` (``python -m core.registration.helper_process``),
not :mod:`multiprocessing`, so a user's script is never re-imported in the
child. It runs *tasks* in order: a task names a function ``module:function``
called as ``function(state, emit, **kwargs)``, where ``state`` is a dict the
helper keeps between tasks (e.g. its own Tracker of the trial) and ``emit(item)``
sends one item (e.g. one instant's result) back at once. Messages are pickled
frames on the helper's stdin / stdout (the helper's own prints go to stderr).

Main-process use::

    with HelperProcess() as h:
        h.submit("core.registration.mbmbt:helper_setup", trial_path=..., ...)
        h.submit("core.registration.mbmbt:helper_track", ...)
        ...                          # own work; h.pump(on_item) between steps
        h.wait(on_item=on_item)      # until the last submitted task is done

Errors in the helper come back as :class:`core.errors.InputError` (input
problems, one line) or :class:`HelperError`; leaving the ``with`` block stops
the helper (it is killed when leaving on an exception, e.g. a cancel).
"""
from __future__ import annotations

import importlib
import os
import pickle
import queue
import subprocess
import sys
import threading
import traceback
from pathlib import Path
from typing import Any, Callable

from core.errors import InputError

__all__ = ["HelperProcess", "HelperError", "numba_threads"]

_ROOT = Path(__file__).resolve().parent.parent


class HelperError(RuntimeError):
    """The helper process failed (its traceback went to stderr) or died."""


class numba_threads:
    """Context manager: this thread's numba kernels use ``n`` threads (None: unchanged)."""

    def __init__(self, n: int | None):
        self.n = n
        self._old = None

    def __enter__(self):
        if self.n is not None:
            import numba
            self._old = numba.get_num_threads()
            numba.set_num_threads(max(1, min(int(self.n), numba.config.NUMBA_NUM_THREADS)))
        return self

    def __exit__(self, *exc):
        if self._old is not None:
            import numba
            numba.set_num_threads(self._old)
        return False


class HelperProcess:
    """A helper process (one numba thread) running tasks sent by this process."""

    def __init__(self, threads: int = 1):
        env = dict(os.environ)
        env["NUMBA_NUM_THREADS"] = str(int(threads))
        env["OPENBLAS_NUM_THREADS"] = env["OMP_NUM_THREADS"] = env["MKL_NUM_THREADS"] = "1"
        env["PYTHONPATH"] = os.pathsep.join([str(_ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        self._proc = subprocess.Popen([sys.executable, "-m", "core.registration.helper_process"], stdin=subprocess.PIPE,
                                      stdout=subprocess.PIPE, env=env)
        self._inbox: queue.Queue = queue.Queue()
        self._reader = threading.Thread(target=self._read, name="kneetrack-helper-reader", daemon=True)
        self._reader.start()
        self._submitted = 0
        self._results: dict[int, Any] = {}

    # --- main-process side -----------------------------------------------------
    def _read(self) -> None:
        f = self._proc.stdout
        try:
            while True:
                self._inbox.put(pickle.load(f))
        except (EOFError, OSError, pickle.UnpicklingError):
            pass
        self._inbox.put(("exit", None))

    def submit(self, task: str, **kwargs) -> int:
        """Queue ``task`` ('module:function') with ``kwargs`` (picklable); returns its number for :meth:`wait`."""
        try:
            pickle.dump((task, kwargs), self._proc.stdin, protocol=pickle.HIGHEST_PROTOCOL)
            self._proc.stdin.flush()
        except (BrokenPipeError, OSError):
            raise HelperError(f"helper process ended (exit code {self._proc.poll()})") from None
        self._submitted += 1
        return self._submitted - 1

    def _handle(self, msg, on_item: Callable[[Any], None] | None) -> None:
        kind, payload = msg
        if kind == "item":
            if on_item is not None:
                on_item(payload)
            return
        if kind == "done":
            task_id, result = payload
            self._results[task_id] = result
            return
        if kind == "error":
            etype, text = payload
            if etype == "InputError":
                raise InputError(text)
            raise HelperError(f"helper process: {etype}: {text}")
        code = self._proc.wait()
        raise HelperError(f"helper process ended unexpectedly (exit code {code})")

    def pump(self, on_item: Callable[[Any], None] | None = None, timeout_s: float = 0.0) -> None:
        """Handle the messages that have arrived (items go to ``on_item``).

        With ``timeout_s`` > 0, waits that long for the first message if none is there.
        """
        block = timeout_s > 0
        while True:
            try:
                msg = self._inbox.get(timeout=timeout_s) if block else self._inbox.get_nowait()
            except queue.Empty:
                return
            block = False
            self._handle(msg, on_item)

    def done(self, task_id: int) -> bool:
        """Whether task ``task_id`` has finished (its result waits for :meth:`wait`)."""
        return task_id in self._results

    def wait(self, task_id: int | None = None, on_item: Callable[[Any], None] | None = None):
        """Block until task ``task_id`` (default: the last submitted) is done; its result.

        Items arriving meanwhile go to ``on_item``; a failed task raises here.
        """
        if task_id is None:
            task_id = self._submitted - 1
        if not 0 <= task_id < self._submitted:
            raise HelperError(f"wait: no task {task_id}")
        while task_id not in self._results:
            self._handle(self._inbox.get(), on_item)
        return self._results.pop(task_id)

    def close(self, kill: bool = False) -> None:
        """Stop the helper: ask it to exit (or kill it); does not wait for its interpreter to end.

        A background thread reaps it (killing it if it has not ended within
        a few seconds): the helper's shutdown (~0.5 s) is not the caller's time.
        """
        p = self._proc
        if p.poll() is None and not kill:
            try:
                pickle.dump(None, p.stdin)
                p.stdin.flush()
            except (BrokenPipeError, OSError):
                kill = True
        elif p.poll() is None:
            kill = True
        if kill and p.poll() is None:
            p.kill()

        def reap():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
            for f in (p.stdin, p.stdout):
                try:
                    f.close()
                except OSError:
                    pass
        threading.Thread(target=reap, name="kneetrack-helper-reaper", daemon=True).start()

    def __enter__(self) -> "HelperProcess":
        return self

    def __exit__(self, etype, exc, tb) -> bool:
        self.close(kill=etype is not None)
        return False


# --- helper-process side ----------------------------------------------------------
def _serve(inp, out) -> None:
    state: dict = {}
    lock = threading.Lock()
    task_id = -1

    def send(msg) -> None:
        with lock:
            pickle.dump(msg, out, protocol=pickle.HIGHEST_PROTOCOL)
            out.flush()

    def emit(item) -> None:
        send(("item", item))

    while True:
        try:
            msg = pickle.load(inp)
        except EOFError:
            return
        if msg is None:
            return
        task, kwargs = msg
        task_id += 1
        try:
            mod, _, fn = task.partition(":")
            result = getattr(importlib.import_module(mod), fn)(state, emit, **kwargs)
            send(("done", (task_id, result)))
        except BaseException as exc:  # noqa: BLE001 - every failure is reported to the main process
            if not isinstance(exc, InputError):
                traceback.print_exc(file=sys.stderr)
            send(("error", (type(exc).__name__, str(exc).splitlines()[0] if str(exc) else "")))
            if isinstance(exc, (KeyboardInterrupt, SystemExit)):
                return


def main() -> None:
    import signal
    from core.threads import limit_blas_threads
    limit_blas_threads()
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # Ctrl-C reaches the main process, which stops the helper
    inp = sys.stdin.buffer
    out = os.fdopen(os.dup(sys.stdout.fileno()), "wb")
    os.dup2(sys.stderr.fileno(), sys.stdout.fileno())   # stray prints go to stderr, not the channel
    sys.stdout = sys.stderr
    _serve(inp, out)


if __name__ == "__main__":
    main()
