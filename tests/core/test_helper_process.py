"""The helper process: tasks run in order, items stream back, errors come back as one line."""
from __future__ import annotations

import numpy as np
import pytest

from core.errors import InputError
from core.helper_process import HelperError, HelperProcess, numba_threads


def task_store(state, emit, *, value):
    state["value"] = np.asarray(value)
    return None


def task_scaled(state, emit, *, factors):
    for f in factors:
        emit((f, state["value"] * f))
    import numba
    return {"n": len(factors), "threads": numba.get_num_threads()}


def task_bad_input(state, emit):
    raise InputError("trial.toml: no camera named 'cam9'")


def task_crash(state, emit):
    raise ZeroDivisionError("planted")


def task_die(state, emit):
    import os
    os._exit(9)


MOD = "tests.core.test_helper_process"


def test_tasks_share_state_and_stream_items():
    got = []
    with HelperProcess() as h:
        h.submit(f"{MOD}:task_store", value=[1.0, 2.0])
        t = h.submit(f"{MOD}:task_scaled", factors=[2, 3, 5])
        res = h.wait(t, on_item=got.append)
    assert res == {"n": 3, "threads": 1}          # the helper's numba kernels run on one thread
    assert [f for f, _ in got] == [2, 3, 5]
    np.testing.assert_array_equal(got[2][1], [5.0, 10.0])


def test_errors_come_back_as_exceptions_and_the_helper_goes_on():
    with HelperProcess() as h:
        t = h.submit(f"{MOD}:task_bad_input")
        with pytest.raises(InputError, match="no camera named 'cam9'"):
            h.wait(t)
        t = h.submit(f"{MOD}:task_crash")
        with pytest.raises(HelperError, match="ZeroDivisionError: planted"):
            h.wait(t)
        h.submit(f"{MOD}:task_store", value=[4.0])
        assert h.wait(h.submit(f"{MOD}:task_scaled", factors=[1]))["n"] == 1


def test_leaving_on_an_exception_kills_the_helper():
    with pytest.raises(KeyboardInterrupt):
        with HelperProcess() as h:
            h.submit(f"{MOD}:task_store", value=[0.0])
            proc = h._proc
            raise KeyboardInterrupt
    proc.wait(timeout=5)                 # killed, not waited for in close()
    assert proc.returncode is not None


def test_close_lets_the_helper_exit():
    with HelperProcess() as h:
        proc = h._proc
    assert proc.wait(timeout=10) == 0


def test_numba_threads_is_restored():
    import numba
    before = numba.get_num_threads()
    with numba_threads(1):
        assert numba.get_num_threads() == 1
    assert numba.get_num_threads() == before


def test_pump_waits_for_a_message_and_done_reports_the_task():
    got = []
    with HelperProcess() as h:
        h.submit(f"{MOD}:task_store", value=[1.0])
        t = h.submit(f"{MOD}:task_scaled", factors=[7])
        while not h.done(t):
            h.pump(got.append, timeout_s=0.5)
        assert h.wait(t)["n"] == 1
    assert [f for f, _ in got] == [7]


def test_a_helper_that_dies_is_reported_not_waited_for_forever():
    with HelperProcess() as h:
        t = h.submit(f"{MOD}:task_die")
        with pytest.raises(HelperError, match="ended unexpectedly .exit code 9"):
            h.wait(t)
