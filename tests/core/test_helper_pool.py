"""PoolHelper (concurrent.futures; ``KNEETRACK_HELPER=pool``) keeps HelperProcess's contract: ordered
tasks, shared state, streamed items (all of a task's items in before its wait returns), errors as
exceptions, a dead helper reported. (HelperProcess itself: tests/core/test_helper_process.py.)"""
from __future__ import annotations

import numpy as np
import pytest

from core.errors import InputError
from core.registration.helper_process import HelperError, HelperProcess, PoolHelper

MOD = "tests.core.test_helper_process"


def test_pool_helper_keeps_the_helper_contract(monkeypatch):
    monkeypatch.setenv("KNEETRACK_HELPER", "pool")
    got = []
    with HelperProcess() as h:                          # the environment switch selects the pool
        assert isinstance(h, PoolHelper)
        h.submit(f"{MOD}:task_store", value=[1.0, 2.0])
        t = h.submit(f"{MOD}:task_scaled", factors=list(range(1, 41)))
        res = h.wait(t, on_item=got.append)
        assert res == {"n": 40, "threads": 1}          # one numba thread in the helper
        assert [f for f, _ in got] == list(range(1, 41))   # every item before wait returns, in order
        np.testing.assert_array_equal(got[-1][1], [40.0, 80.0])
        with pytest.raises(InputError, match="no camera named 'cam9'"):
            h.wait(h.submit(f"{MOD}:task_bad_input"))
        with pytest.raises(HelperError, match="ZeroDivisionError: planted"):
            h.wait(h.submit(f"{MOD}:task_crash"))
        got.clear()
        t = h.submit(f"{MOD}:task_scaled", factors=[7])   # the state survives the failures
        while not h.done(t):
            h.pump(got.append, timeout_s=0.5)
        assert h.wait(t)["n"] == 1 and [f for f, _ in got] == [7]
        with pytest.raises(HelperError, match="ended unexpectedly"):
            h.wait(h.submit(f"{MOD}:task_die"))
    monkeypatch.delenv("KNEETRACK_HELPER")
    assert HelperProcess.__new__(HelperProcess).__class__ is HelperProcess   # the default: the subprocess helper
