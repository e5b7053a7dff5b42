"""The helper process: tasks run in order, items stream back, errors come back as one line."""
from __future__ import annotations

import numpy as np
import pytest

from core.errors import InputError
from core.registration.helper_process import HelperError, HelperProcess, numba_threads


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


@pytest.fixture(scope="module")
def helper_phantom(tmp_path_factory):
    """A 4-frame 128 px single-plane phantom both tracking tests below read (never modify)."""
    from core.phantom import write_phantom
    d = tmp_path_factory.mktemp("helper") / "ph"
    write_phantom(d, views="ml", n_frames=4, seed=2, image_size_px=128)
    return d


@pytest.mark.slow
def test_without_a_second_interpreter_tracking_stays_in_one_process(helper_phantom, monkeypatch):
    # HelperProcess cannot start (OSError): track_bones falls back to this process, same poses
    import core.registration.helper_process as hp
    from core.runs.config import load_run_config
    from core.io.trial import load_trial
    from core.runs.pipeline import read_init_poses
    from core.registration.tracking import Tracker, track_bones
    d = helper_phantom                      # read only
    trial = load_trial(d / "trial")
    init = read_init_poses(d / "init", ["femur", "tibia"], 4)
    ref = {r.index: r.poses for r in Tracker(trial, ["femur", "tibia"], load_run_config().tracking).track(init)}

    def no_process(*a, **k):
        raise OSError("no interpreter")
    monkeypatch.setattr(hp.HelperProcess, "__init__", no_process)
    got = {r.index: r.poses for r in track_bones(Tracker(trial, ["femur", "tibia"], load_run_config().tracking),
                                                  init, range(4))}
    assert sorted(got) == [0, 1, 2, 3]
    for i in got:
        for b in ("femur", "tibia"):
            np.testing.assert_array_equal(got[i][b], ref[i][b])


def test_cancelled_two_process_tracking_stops_the_helper(helper_phantom, monkeypatch):
    # a cancel after the first instant: that instant comes back (as in one process), the helper is stopped
    import core.registration.helper_process as hp
    from core.cancel import CancelToken
    from core.runs.config import load_run_config
    from core.io.trial import load_trial
    from core.runs.pipeline import read_init_poses
    from core.registration.tracking import Tracker, track_bones
    d = helper_phantom                      # read only
    trial = load_trial(d / "trial")
    init = read_init_poses(d / "init", ["femur", "tibia"], 4)
    cfg = load_run_config(preset="quick").tracking
    assert cfg.processes == 2
    closed = []
    close = hp.HelperProcess.close

    def recording_close(self, kill=False):
        closed.append(kill)
        close(self, kill)
    monkeypatch.setattr(hp.HelperProcess, "close", recording_close)
    token = CancelToken()
    got = []
    for r in track_bones(Tracker(trial, ["femur", "tibia"], cfg), init, range(4), cancel=token):
        got.append(r)
        token.cancel()
    assert len(got) == 1 and closed == [True]
    ref = next(iter(Tracker(trial, ["femur", "tibia"], cfg).track(init)))
    assert got[0].index == ref.index
    for b in ("femur", "tibia"):
        np.testing.assert_array_equal(got[0].poses[b], ref.poses[b])
