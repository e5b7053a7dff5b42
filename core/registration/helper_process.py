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

__all__ = ["HelperProcess", "PoolHelper", "HelperError", "numba_threads"]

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
    """A helper process (one numba thread) running tasks sent by this process.

    ``KNEETRACK_HELPER=pool`` in the environment makes ``HelperProcess()`` a :class:`PoolHelper`
    (the same interface on :mod:`concurrent.futures`), for comparing the two.
    """

    def __new__(cls, threads: int = 1):
        if cls is HelperProcess and os.environ.get("KNEETRACK_HELPER") == "pool":
            return PoolHelper(threads)
        return super().__new__(cls)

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


class PoolHelper:
    """:class:`HelperProcess`'s interface on a one-process :class:`concurrent.futures.ProcessPoolExecutor`.

    The pool's process is started with multiprocessing's ``spawn`` method, which imports the
    main script of this process again in the child (as ``__mp_main__``: a script without an
    ``if __name__ == "__main__"`` guard runs again there); items travel on a multiprocessing
    queue, results and errors on the futures. Kept for the comparison of the README
    (*Helper process*): the default is :class:`HelperProcess`.
    """

    def __init__(self, threads: int = 1):
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor
        ctx = multiprocessing.get_context("spawn")
        self._items = ctx.Queue()
        keys = ("NUMBA_NUM_THREADS", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
        self._pool = ProcessPoolExecutor(max_workers=1, mp_context=ctx, initializer=_pool_init,
                                         initargs=(self._items, int(threads)))
        old = {k: os.environ.get(k) for k in keys}
        os.environ.update({"NUMBA_NUM_THREADS": str(int(threads)), "OPENBLAS_NUM_THREADS": "1",
                           "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"})
        try:
            self._futures = [self._pool.submit(_pool_noop)]      # starts the process with this environment
        finally:
            for k, v in old.items():
                if v is None:
                    os.environ.pop(k, None)
                else:
                    os.environ[k] = v
        self._futures = []
        self._received: dict[int, int] = {}

    def submit(self, task: str, **kwargs) -> int:
        from concurrent.futures.process import BrokenProcessPool
        k = len(self._futures)
        try:
            self._futures.append(self._pool.submit(_pool_run, k, task, kwargs))
        except (BrokenProcessPool, RuntimeError) as exc:
            raise HelperError(f"helper process ended ({exc})") from None
        self._received[k] = 0
        return k

    def pump(self, on_item: Callable[[Any], None] | None = None, timeout_s: float = 0.0) -> None:
        block = timeout_s > 0
        while True:
            try:
                k, item = self._items.get(timeout=timeout_s) if block else self._items.get_nowait()
            except queue.Empty:
                return
            block = False
            self._received[k] += 1
            if on_item is not None:
                on_item(item)

    def _finished(self, task_id: int) -> bool:
        f = self._futures[task_id]
        if not f.done():
            return False
        if f.exception() is not None:
            return True
        return self._received[task_id] >= f.result()[0]

    def done(self, task_id: int) -> bool:
        return self._finished(task_id)

    def wait(self, task_id: int | None = None, on_item: Callable[[Any], None] | None = None):
        from concurrent.futures.process import BrokenProcessPool
        if task_id is None:
            task_id = len(self._futures) - 1
        if not 0 <= task_id < len(self._futures):
            raise HelperError(f"wait: no task {task_id}")
        while not self._finished(task_id):
            self.pump(on_item, timeout_s=0.05)
        f = self._futures[task_id]
        exc = f.exception()
        if exc is None:
            return f.result()[1]
        if isinstance(exc, InputError):
            raise InputError(str(exc))
        if isinstance(exc, BrokenProcessPool):
            raise HelperError(f"helper process ended unexpectedly ({exc})")
        raise HelperError(f"helper process: {type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}")

    def close(self, kill: bool = False) -> None:
        """Stop the pool (killing its process with ``kill``) without waiting: a thread reaps it."""
        if kill:
            for p in list(getattr(self._pool, "_processes", {}).values()):
                p.kill()
        pool, items = self._pool, self._items      # the queue lives until the child has gone
        pool.shutdown(wait=False, cancel_futures=True)   # the child is told to exit now (and joined at exit)

        def reap():
            pool.shutdown(wait=True)
            items.close()
        threading.Thread(target=reap, name="kneetrack-pool-reaper", daemon=True).start()

    def __enter__(self) -> "PoolHelper":
        return self

    def __exit__(self, etype, exc, tb) -> bool:
        self.close(kill=etype is not None)
        return False


_pool_state: dict = {}
_pool_queue = None


def _pool_init(items, threads: int) -> None:
    import signal
    global _pool_queue
    _pool_queue = items
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from core.threads import limit_blas_threads
    limit_blas_threads()


def _pool_noop() -> None:
    return None


def _pool_run(task_id: int, task: str, kwargs: dict):
    n = 0

    def emit(item) -> None:
        nonlocal n
        _pool_queue.put((task_id, item))
        n += 1

    mod, _, fn = task.partition(":")
    result = getattr(importlib.import_module(mod), fn)(_pool_state, emit, **kwargs)
    return n, result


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
