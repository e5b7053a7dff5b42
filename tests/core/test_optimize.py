"""Bounded optimisers: planted minima found, box respected, budgets honoured, seeded."""
from __future__ import annotations

import numpy as np
import pytest

from core.registration.optimize import OptimResult, brent_scalar, cmaes, genetic, local, minimize

# 6-DOF increment with mixed scales: translations (mm) and rotations (deg).
X_TRUE = np.array([3.0, -2.0, 1.0, 4.0, -5.0, 2.0])
LO = -np.array([10.0, 10.0, 10.0, 15.0, 15.0, 15.0])
HI = -LO
W = np.array([1.0, 1.0, 1.0, 0.3, 0.3, 0.3])  # cost weight per DOF (1/mm, 1/deg)

RAST_C = np.array([0.7, -1.3])


def sphere6(x):
    return float(np.sum(((np.asarray(x) - X_TRUE) * W) ** 2))


def rosenbrock(x):
    return float((1 - x[0]) ** 2 + 100 * (x[1] - x[0] ** 2) ** 2)


def rastrigin(x):
    z = np.asarray(x) - RAST_C
    return float(10 * len(z) + np.sum(z ** 2 - 10 * np.cos(2 * np.pi * z)))


class Recorder:
    """Cost wrapper recording every point it is called with."""

    def __init__(self, f):
        self.f, self.xs = f, []

    def __call__(self, x):
        self.xs.append(np.array(x, dtype=float))
        return self.f(x)


@pytest.mark.parametrize("method,tol", [("cmaes", 0.01), ("ga", 0.1), ("powell", 1e-3), ("nelder-mead", 0.01)])
def test_shifted_sphere_6d_mixed_scales(method, tol):
    r = minimize(sphere6, np.zeros(6), LO, HI, method=method, seed=0, max_evals=3000)
    assert isinstance(r, OptimResult)
    np.testing.assert_allclose(r.x, X_TRUE, atol=tol)
    assert r.fun == pytest.approx(sphere6(r.x))
    assert r.n_evals <= 3000


@pytest.mark.parametrize("method", ["powell", "nelder-mead"])
def test_local_rosenbrock_2d(method):
    r = local(rosenbrock, [-1.2, 1.0], [-2.0, -1.0], [2.0, 3.0], method=method, max_evals=5000,
              xtol_frac=1e-7, ftol=1e-12)
    np.testing.assert_allclose(r.x, [1.0, 1.0], atol=2e-3)


def test_cmaes_rastrigin_2d_with_restarts():
    for seed in (0, 1, 2):
        r = cmaes(rastrigin, np.zeros(2), -5.12 * np.ones(2), 5.12 * np.ones(2), seed=seed,
                  max_evals=3000, restarts=4)
        np.testing.assert_allclose(r.x, RAST_C, atol=0.02)


def test_ga_rastrigin_2d_paper_defaults():
    for seed in (0, 1, 2):
        r = genetic(rastrigin, np.zeros(2), -5.12 * np.ones(2), 5.12 * np.ones(2), seed=seed)
        np.testing.assert_allclose(r.x, RAST_C, atol=0.02)
        assert r.n_evals == 50 + 59 * 48  # population 50, 60 generations, 2 elites kept
        assert r.n_iters == 60


@pytest.mark.parametrize("method", ["cmaes", "ga", "powell", "nelder-mead"])
def test_never_outside_box_and_budget(method):
    # Unconstrained minimum at X_TRUE lies outside this box: the optimum is on its face.
    lo, hi = np.full(6, -1.0), np.full(6, 2.5)
    rec = Recorder(sphere6)
    r = minimize(rec, np.zeros(6), lo, hi, method=method, seed=3, max_evals=400)
    X = np.array(rec.xs)
    assert len(X) == r.n_evals <= 400
    assert np.all(X >= lo) and np.all(X <= hi)
    assert np.all(r.x >= lo) and np.all(r.x <= hi)


@pytest.mark.parametrize("method", ["cmaes", "ga", "powell", "nelder-mead"])
def test_tiny_budget_honoured(method):
    rec = Recorder(sphere6)
    r = minimize(rec, np.zeros(6), LO, HI, method=method, seed=0, max_evals=7)
    assert r.n_evals == len(rec.xs) <= 7
    assert r.fun <= sphere6(np.zeros(6))  # never worse than the start


@pytest.mark.parametrize("method", ["cmaes", "ga"])
def test_deterministic_with_seed(method):
    a = minimize(rastrigin, np.zeros(2), -5 * np.ones(2), 5 * np.ones(2), method=method, seed=5, max_evals=600)
    b = minimize(rastrigin, np.zeros(2), -5 * np.ones(2), 5 * np.ones(2), method=method, seed=5, max_evals=600)
    c = minimize(rastrigin, np.zeros(2), -5 * np.ones(2), 5 * np.ones(2), method=method, seed=6, max_evals=600)
    np.testing.assert_array_equal(a.x, b.x)
    assert a.n_evals == b.n_evals
    assert not np.array_equal(a.x, c.x)


@pytest.mark.parametrize("method", ["cmaes", "ga"])
def test_fun_batch_used(method):
    calls = []

    def batch(xs):
        calls.append(len(xs))
        return [sphere6(x) for x in xs]

    r = minimize(None, np.zeros(6), LO, HI, method=method, fun_batch=batch, max_evals=1500)
    assert sum(calls) == r.n_evals
    assert max(calls) > 1
    assert r.fun < sphere6(np.zeros(6))


def test_fixed_dimension_held():
    lo, hi = LO.copy(), HI.copy()
    lo[2] = hi[2] = 0.5  # dimension 2 not searched
    r = minimize(sphere6, np.zeros(6), lo, hi, method="cmaes", max_evals=3000)
    assert r.x[2] == 0.5
    np.testing.assert_allclose(np.delete(r.x, 2), np.delete(X_TRUE, 2), atol=0.01)


def test_bobyqa_missing_gives_clear_error():
    # pybobyqa is optional (not a dependency): without it, a one-line ImportError naming it
    try:
        import pybobyqa  # noqa: F401
    except ImportError:
        with pytest.raises(ImportError, match="pybobyqa"):
            local(sphere6, np.zeros(6), LO, HI, method="bobyqa")
    else:  # pragma: no cover - only where pybobyqa is installed
        r = local(sphere6, np.zeros(6), LO, HI, method="bobyqa")
        np.testing.assert_allclose(r.x, X_TRUE, atol=0.01)


def test_unknown_method():
    with pytest.raises(ValueError, match="unknown method"):
        minimize(sphere6, np.zeros(6), LO, HI, method="simplex-annealing")


def test_brent_scalar_planted_minimum():
    x_true = 1.2345
    seen = []

    def f(x):
        seen.append(x)
        return (x - x_true) ** 2 + 0.5

    x, fx, n = brent_scalar(f, -5.0, 5.0, xtol=1e-3)
    assert abs(x - x_true) < 1e-3
    assert fx == pytest.approx(0.5, abs=1e-6)
    assert n == len(seen) and all(-5.0 <= s <= 5.0 for s in seen)


def test_brent_scalar_budget():
    x, fx, n = brent_scalar(lambda x: abs(x - 0.3), -5.0, 5.0, xtol=1e-9, max_evals=5)
    assert n <= 5


@pytest.mark.parametrize("method", ["cmaes", "ga", "powell", "nelder-mead"])
def test_callback_stops_early(method):
    seen = []

    def cb(n_evals, best_f, best_x):
        seen.append((n_evals, best_f))
        return n_evals >= 60

    r = minimize(sphere6, np.zeros(6), LO, HI, method=method, max_evals=3000, callback=cb)
    assert r.message == "stopped by callback"
    assert 60 <= r.n_evals <= 60 + 50  # at most one population past the request
    assert all(b >= a for (_, a), (_, b) in zip(seen[1:], seen[:-1]))  # best never worsens


@pytest.mark.parametrize("solver", ["trf", "normal"])
def test_least_squares_fd_planted_minimum_and_budget(solver):
    from functools import partial

    from core.registration.optimize import least_squares_fd as lsq
    least_squares_fd = partial(lsq, solver=solver)

    A = np.random.default_rng(1).normal(size=(40, 6)) * W      # mixed scales, like mm / deg
    def resid(x):
        d = np.asarray(x) - X_TRUE
        return A @ d + 0.05 * np.sin(d).repeat(40 // 6 + 1)[:40]   # mildly non-linear
    rec = Recorder(resid)
    r = least_squares_fd(rec, np.zeros(6), LO, HI, step=[0.1, 0.1, 0.1, 0.1, 0.1, 0.1], max_evals=80)
    np.testing.assert_allclose(r.x, X_TRUE, atol=0.02)
    assert r.fun == pytest.approx(float(resid(r.x) @ resid(r.x)))
    assert len(rec.xs) == r.n_evals <= 80
    assert all(np.all(x >= LO) and np.all(x <= HI) for x in rec.xs)
    # a planted minimum outside the box ends on the bound; a tiny budget is honoured
    hi = np.full(6, 2.5)
    r2 = least_squares_fd(resid, np.zeros(6), -hi, hi, step=np.full(6, 0.1), max_evals=200)
    assert r2.x[0] == pytest.approx(2.5, abs=1e-3) and np.all(np.abs(r2.x) <= 2.5)
    rec3 = Recorder(resid)
    r3 = least_squares_fd(rec3, np.zeros(6), LO, HI, step=np.full(6, 0.1), max_evals=9)
    assert len(rec3.xs) <= 9 and r3.fun <= float(resid(np.zeros(6)) @ resid(np.zeros(6)))
    with pytest.raises(ValueError, match="solver"):
        lsq(resid, np.zeros(6), LO, HI, step=np.full(6, 0.1), solver="svd")
