"""Bounded optimisers over a search box around an initial guess.

The tracking code minimises a cost ``f(x) -> float`` of an increment vector
``x`` (6 DOF per bone, ``[t_mm(3), rotvec_deg(3)]`` as in
:mod:`core.geometry.transforms`, typically ``x0 = 0``) inside a box
``lower <= x <= upper``. Every method here

* works internally in *unit coordinates* ``z = (x - lower) / (upper - lower)``
  so that each dimension's box maps to ``[0, 1]`` (mm and deg are comparable);
  dimensions with ``lower == upper`` are held fixed and not searched;
* never evaluates ``fun`` outside the box (candidates are clipped/reflected);
* counts evaluations and never exceeds ``max_evals``;
* returns the best point it evaluated (at least ``x0``, which is always
  evaluated first), so a result is never worse than the initial guess;
* is deterministic for a given ``seed`` (own ``numpy.random.Generator``; no
  global random state is relied on).

Methods: :func:`cmaes` (default; the ``cma`` package), :func:`genetic` (the
papers' real-coded GA, population 50, 60 generations), :func:`local` (scipy
Powell / Nelder-Mead; BOBYQA if ``pybobyqa`` is installed) and
:func:`brent_scalar` (bounded 1-D Brent, the multibody method's inner step).
:func:`minimize` dispatches by name.

Population methods accept ``fun_batch(list of x) -> list of costs`` so the
caller can vectorise (e.g. render a whole population of DRRs at once); when
given, ``fun`` may be ``None``.
"""
from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import Callable

import numpy as np

__all__ = ["OptimResult", "minimize", "cmaes", "genetic", "local", "brent_scalar", "least_squares_fd", "METHODS"]

#: Names accepted by :func:`minimize`.
METHODS = ("cmaes", "ga", "genetic", "powell", "nelder-mead", "bobyqa", "local")


@dataclass
class OptimResult:
    """Outcome of a bounded minimisation.

    Attributes
    ----------
    x : (n,) best point found, in the caller's units (e.g. mm, deg).
    fun : cost at ``x``.
    n_evals : number of cost evaluations made (<= ``max_evals``).
    n_iters : iterations / generations completed.
    message : why it stopped.
    """

    x: np.ndarray
    fun: float
    n_evals: int
    n_iters: int
    message: str


class _Stop(Exception):
    """Raised inside a wrapped cost to end a run early."""


class _BudgetExhausted(_Stop):
    """``max_evals`` reached."""


class _Cancelled(_Stop):
    """The callback asked to stop."""


class _Problem:
    """Box scaling, clipping, evaluation counting and best-so-far tracking."""

    def __init__(self, fun, x0, lower, upper, max_evals, fun_batch=None, callback=None):
        self.lower = np.asarray(lower, dtype=float).reshape(-1)
        self.upper = np.asarray(upper, dtype=float).reshape(-1)
        x0 = np.asarray(x0, dtype=float).reshape(-1)
        if not (len(x0) == len(self.lower) == len(self.upper)):
            raise ValueError(f"optimize: x0, lower, upper lengths differ "
                             f"({len(x0)}, {len(self.lower)}, {len(self.upper)})")
        if not (np.all(np.isfinite(self.lower)) and np.all(np.isfinite(self.upper))):
            raise ValueError("optimize: bounds must be finite")
        if np.any(self.lower > self.upper):
            raise ValueError("optimize: lower > upper in some dimension")
        if fun is None and fun_batch is None:
            raise ValueError("optimize: give fun or fun_batch")
        self.fun = fun
        self.fun_batch = fun_batch
        self.x0 = np.clip(x0, self.lower, self.upper)
        self.width = self.upper - self.lower
        self.free = self.width > 0
        self.n_free = int(np.count_nonzero(self.free))
        self.max_evals = None if max_evals is None else int(max_evals)
        if self.max_evals is not None and self.max_evals < 1:
            raise ValueError("optimize: max_evals must be >= 1")
        self.callback = callback
        self.cancelled = False
        self.n_evals = 0
        self.best_x = self.x0.copy()
        self.best_f = math.inf

    # unit coordinates of the free dimensions <-> caller's x
    def z_of_x(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=float)
        return (x[..., self.free] - self.lower[self.free]) / self.width[self.free]

    def x_of_z(self, z) -> np.ndarray:
        z = np.clip(np.asarray(z, dtype=float), 0.0, 1.0)
        x = np.array(self.x0, dtype=float)
        if z.ndim == 2:
            x = np.tile(x, (len(z), 1))
        x[..., self.free] = self.lower[self.free] + z * self.width[self.free]
        return np.clip(x, self.lower, self.upper)

    @property
    def remaining(self) -> float:
        return math.inf if self.max_evals is None else self.max_evals - self.n_evals

    def _record(self, x, f) -> float:
        f = float(f)
        if not np.isfinite(f):
            f = math.inf
        self.n_evals += 1
        if f < self.best_f:
            self.best_f = f
            self.best_x = np.array(x, dtype=float)
        return f

    def eval_x(self, x) -> float:
        """One evaluation at caller coordinates (clipped); raises when out of budget."""
        if self.remaining <= 0:
            raise _BudgetExhausted
        x = np.clip(np.asarray(x, dtype=float), self.lower, self.upper)
        f = self.fun(x) if self.fun is not None else self.fun_batch([x])[0]
        f = self._record(x, f)
        self._poll()
        return f

    def _poll(self) -> None:
        if self.callback is not None and self.callback(self.n_evals, self.best_f, self.best_x.copy()):
            self.cancelled = True
            raise _Cancelled

    def eval_z(self, z) -> float:
        return self.eval_x(self.x_of_z(z))

    def eval_batch_z(self, Z) -> np.ndarray:
        """Evaluate a batch of unit-coordinate points (caller checks the budget)."""
        X = self.x_of_z(np.atleast_2d(Z))
        if len(X) > self.remaining:
            raise _BudgetExhausted
        if self.fun_batch is not None:
            fs = list(self.fun_batch([x.copy() for x in X]))
            if len(fs) != len(X):
                raise ValueError(f"optimize: fun_batch returned {len(fs)} costs for {len(X)} points")
        else:
            fs = [self.fun(x.copy()) for x in X]
        out = np.array([self._record(x, f) for x, f in zip(X, fs)])
        self._poll()
        return out

    def stop_message(self, default: str) -> str:
        return "stopped by callback" if self.cancelled else default

    def result(self, n_iters: int, message: str) -> OptimResult:
        return OptimResult(self.best_x.copy(), float(self.best_f), int(self.n_evals), int(n_iters), message)


# ----------------------------------------------------------------------------
# CMA-ES
# ----------------------------------------------------------------------------

def _evaluate_start(P: "_Problem") -> "OptimResult | None":
    """Evaluate x0 first (the result is never worse than the start); a result if nothing is left to do."""
    try:
        P.eval_x(P.x0)
    except _Stop:
        return P.result(0, P.stop_message("stopped"))
    if P.n_free == 0:
        return P.result(0, "no free dimension")
    return None


def cmaes(fun: Callable | None, x0, lower, upper, *, sigma0_frac: float = 0.3,
          popsize: int | None = None, max_evals: int | None = 2000, tol_fun: float = 1e-6,
          tol_x_frac: float = 1e-4, seed: int = 0, fun_batch: Callable | None = None,
          restarts: int = 0, callback: Callable | None = None,
          cma_options: dict | None = None) -> OptimResult:
    """CMA-ES (``cma`` package) inside the box.

    Parameters
    ----------
    fun : cost ``f(x (n,)) -> float``; may be ``None`` if ``fun_batch`` is given.
    x0 : (n,) start (clipped into the box); it is evaluated first.
    lower, upper : (n,) box, caller's units; ``lower == upper`` fixes a dimension.
    sigma0_frac : initial step size as a fraction of each box width.
    popsize : population per iteration (``cma`` default ``4 + 3 ln n`` if None).
    max_evals : evaluation budget (incl. ``x0``); a generation that would exceed
        it is not started. ``None`` = unlimited (stops on tolerances).
    tol_fun : stop when the cost range over recent generations is below this.
    tol_x_frac : stop when steps are below this fraction of the box width.
    seed : random seed (deterministic).
    fun_batch : optional ``f(list of x) -> list of float`` evaluating a generation.
    restarts : IPOP restarts after a converged run (population doubled, start
        uniform in the box) while budget remains; 0 = a single run.
    callback : optional ``callback(n_evals, best_f, best_x) -> bool``, called
        after each generation; returning True stops the run (best so far kept).
    cma_options : extra ``cma`` options (override the above).

    Returns
    -------
    OptimResult
    """
    import cma

    P = _Problem(fun, x0, lower, upper, max_evals, fun_batch, callback)
    early = _evaluate_start(P)
    if early is not None:
        return early
    rng = np.random.default_rng(seed)
    z0 = P.z_of_x(P.x0)
    opts = {
        "bounds": [0.0, 1.0],
        "verbose": -9,
        "seed": int(seed) + 1,  # cma treats 0 / None as "seed from time"
        "randn": lambda *shape: rng.standard_normal(shape),
        "tolfun": float(tol_fun),
        "tolx": float(tol_x_frac),
        "maxfevals": np.inf,
    }
    if cma_options:
        opts.update(cma_options)
    n_iters, message, run = 0, "", 0
    pop_k = None if popsize is None else int(popsize)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            for run in range(int(restarts) + 1):
                o = dict(opts)
                if run > 0:  # IPOP: double the population, restart from a uniform random point
                    pop_k = 2 * (pop_k if pop_k is not None else es.popsize)
                    o["seed"] = int(seed) + 1 + 7919 * run
                if pop_k is not None:
                    o["popsize"] = pop_k
                start = z0 if run == 0 else rng.random(P.n_free)
                es = cma.CMAEvolutionStrategy(start.tolist(), float(sigma0_frac), o)
                budget_hit = False
                while True:
                    stop = es.stop()
                    if stop:
                        message = "cma: " + ", ".join(f"{k}={v}" for k, v in stop.items())
                        break
                    if P.remaining < es.popsize:
                        message, budget_hit = f"max_evals={P.max_evals} reached", True
                        break
                    Z = es.ask()
                    # BoundTransform already maps into [0, 1]; clipping is a no-op safeguard.
                    costs = P.eval_batch_z(np.clip(np.array(Z), 0.0, 1.0))
                    es.tell(Z, costs.tolist())
                    n_iters += 1
                # cma's recommendation (distribution mean) may beat the sampled best.
                if P.remaining >= 1:
                    P.eval_z(np.clip(np.asarray(es.result.xfavorite, dtype=float), 0.0, 1.0))
                if budget_hit:
                    break
        except _Stop:
            message = P.stop_message(f"max_evals={P.max_evals} reached")
        if restarts and not P.cancelled:
            message += f" ({run} restart{'s' if run != 1 else ''})"
    return P.result(n_iters, message)


# ----------------------------------------------------------------------------
# Genetic algorithm (real-coded)
# ----------------------------------------------------------------------------

def _reflect01(z: np.ndarray) -> np.ndarray:
    """Fold values back into [0, 1] by reflection at the bounds."""
    z = np.mod(z, 2.0)
    return np.clip(np.where(z > 1.0, 2.0 - z, z), 0.0, 1.0)


def genetic(fun: Callable | None, x0, lower, upper, *, population: int = 50, generations: int = 60,
            seed: int = 0, elite: int = 2, crossover: float = 0.9, mutation: float = 0.1,
            mutation_rate: float | None = None, sbx_eta: float = 15.0, tournament: int = 2,
            mutation_final_frac: float = 0.02, max_evals: int | None = None,
            fun_batch: Callable | None = None, callback: Callable | None = None) -> OptimResult:
    """Real-coded genetic algorithm (the papers' optimiser: population 50, 60 generations).

    Generation 1 is ``x0`` plus ``population - 1`` points drawn uniformly in
    the box. Each following generation keeps the ``elite`` best individuals and
    fills the rest with children: parents by tournament selection (size
    ``tournament``), simulated binary crossover (SBX, index ``sbx_eta``) with
    probability ``crossover``, then Gaussian mutation of each gene with
    probability ``mutation_rate`` (default ``1/n``, at least one gene per
    child) and SD ``mutation`` x box width, shrinking geometrically to
    ``mutation * mutation_final_frac`` at the last generation. Children are
    reflected back into the box. Total evaluations:
    ``population + (generations - 1) * (population - elite)`` (2950 with the
    defaults), capped by ``max_evals``.

    Parameters
    ----------
    fun, x0, lower, upper, seed, max_evals, fun_batch, callback : as in :func:`cmaes`.
    population, generations, elite : GA sizes.
    crossover : SBX crossover probability per pair.
    mutation : initial mutation SD as a fraction of each box width.

    Returns
    -------
    OptimResult
    """
    P = _Problem(fun, x0, lower, upper, max_evals, fun_batch, callback)
    population, generations = int(population), int(generations)
    elite = int(np.clip(elite, 0, population - 1))
    if population < 2 or generations < 1:
        raise ValueError("genetic: need population >= 2 and generations >= 1")
    if P.n_free == 0:
        try:
            P.eval_x(P.x0)
        except _Stop:
            pass
        return P.result(0, "no free dimension")
    rng = np.random.default_rng(seed)
    n = P.n_free
    pm = (1.0 / n) if mutation_rate is None else float(mutation_rate)

    n_gen = 0
    message = f"{generations} generations"
    try:
        n0 = int(min(population, P.remaining))
        pop = np.vstack([P.z_of_x(P.x0)[None, :], rng.random((n0 - 1, n))])
        fit = P.eval_batch_z(pop)
        n_gen = 1
        for g in range(1, generations):
            n_child = population - elite
            if P.remaining < n_child or len(pop) < 2:
                message = f"max_evals={P.max_evals} reached"
                break
            sigma = mutation * (mutation_final_frac ** (g / max(1, generations - 1)))
            order = np.argsort(fit, kind="stable")
            elites, elite_fit = pop[order[:elite]], fit[order[:elite]]

            def pick(k, pop=pop, fit=fit):
                idx = rng.integers(0, len(pop), size=(k, tournament))
                return idx[np.arange(k), np.argmin(fit[idx], axis=1)]

            n_pairs = (n_child + 1) // 2
            pa, pb = pop[pick(n_pairs)], pop[pick(n_pairs)]
            # SBX crossover
            u = rng.random((n_pairs, n))
            beta = np.where(u <= 0.5, (2 * u) ** (1 / (sbx_eta + 1)), (1 / (2 * (1 - u))) ** (1 / (sbx_eta + 1)))
            do_x = (rng.random(n_pairs) < crossover)[:, None] & (rng.random((n_pairs, n)) < 0.5)
            ca = np.where(do_x, 0.5 * ((1 + beta) * pa + (1 - beta) * pb), pa)
            cb = np.where(do_x, 0.5 * ((1 - beta) * pa + (1 + beta) * pb), pb)
            children = np.vstack([ca, cb])[:n_child]
            # Gaussian mutation, at least one gene per child
            mask = rng.random(children.shape) < pm
            mask[np.arange(n_child), rng.integers(0, n, n_child)] = True
            children = children + mask * rng.normal(0.0, sigma, children.shape)
            children = _reflect01(children)
            child_fit = P.eval_batch_z(children)
            pop = np.vstack([elites, children])
            fit = np.concatenate([elite_fit, child_fit])
            n_gen += 1
    except _Stop:
        message = P.stop_message(f"max_evals={P.max_evals} reached")
    return P.result(n_gen, message)


# ----------------------------------------------------------------------------
# Local refinement
# ----------------------------------------------------------------------------

def local(fun: Callable, x0, lower, upper, *, method: str = "powell", max_evals: int | None = 500,
          xtol_frac: float = 1e-4, ftol: float = 1e-6, init_step_frac: float = 0.1,
          seed: int = 0, callback: Callable | None = None) -> OptimResult:
    """Local refinement from ``x0`` inside the box (scipy, or pybobyqa for BOBYQA).

    Parameters
    ----------
    fun, x0, lower, upper, max_evals : as in :func:`cmaes` (``fun`` required).
    method : ``'powell'``, ``'nelder-mead'`` or ``'bobyqa'`` (needs ``pybobyqa``;
        raises ``ImportError`` naming the alternatives if absent).
    xtol_frac : step tolerance as a fraction of each box width.
    ftol : cost tolerance.
    init_step_frac : initial step (Powell directions, Nelder-Mead simplex edge,
        BOBYQA radius) as a fraction of each box width.
    seed : unused (deterministic methods); accepted for a uniform signature.
    callback : as in :func:`cmaes`, called after every evaluation.

    Returns
    -------
    OptimResult
    """
    from scipy import optimize as so

    m = method.lower().replace("_", "-")
    if m in ("nelder", "neldermead", "nm"):
        m = "nelder-mead"
    if m not in ("powell", "nelder-mead", "bobyqa"):
        raise ValueError(f"local: unknown method {method!r} (powell, nelder-mead, bobyqa)")
    P = _Problem(fun, x0, lower, upper, max_evals, callback=callback)
    early = _evaluate_start(P)
    if early is not None:
        return early
    z0 = P.z_of_x(P.x0)
    n = P.n_free
    h = float(init_step_frac)

    def fz(z):
        return P.eval_z(z)

    n_iters, message = 0, ""
    try:
        if m == "bobyqa":
            try:
                import pybobyqa  # type: ignore
            except ImportError:
                raise ImportError("local: method 'bobyqa' needs the pybobyqa package, which is not "
                                  "installed; use 'powell' or 'nelder-mead'") from None
            budget = int(min(P.remaining, 10 ** 6))
            soln = pybobyqa.solve(fz, z0, bounds=(np.zeros(n), np.ones(n)), rhobeg=h,
                                  rhoend=xtol_frac, maxfun=max(budget, n + 2), seek_global_minimum=False)
            message = f"bobyqa: {soln.msg}"
        elif m == "powell":
            maxfev = None if P.max_evals is None else max(1, int(P.remaining))
            res = so.minimize(fz, z0, method="Powell", bounds=[(0.0, 1.0)] * n,
                              options={"xtol": xtol_frac, "ftol": ftol, "maxfev": maxfev,
                                       "direc": np.eye(n) * h})
            n_iters, message = int(getattr(res, "nit", 0)), f"powell: {res.message}"
        else:
            sim = np.tile(z0, (n + 1, 1))
            for i in range(n):
                step = h if z0[i] + h <= 1.0 else -h
                sim[i + 1, i] = np.clip(z0[i] + step, 0.0, 1.0)
            maxfev = None if P.max_evals is None else max(1, int(P.remaining))
            res = so.minimize(fz, z0, method="Nelder-Mead", bounds=[(0.0, 1.0)] * n,
                              options={"xatol": xtol_frac, "fatol": ftol, "maxfev": maxfev,
                                       "initial_simplex": sim})
            n_iters, message = int(getattr(res, "nit", 0)), f"nelder-mead: {res.message}"
    except _Stop:
        message = P.stop_message(f"max_evals={P.max_evals} reached")
    return P.result(n_iters, message)


# ----------------------------------------------------------------------------
# Bounded Gauss-Newton / Levenberg-Marquardt on residual vectors
# ----------------------------------------------------------------------------

def least_squares_fd(residual: Callable[[np.ndarray], np.ndarray], x0, lower, upper, step, *,
                     max_evals: int | None = 50, xtol: float = 1e-3, ftol: float = 1e-6,
                     solver: str = "trf") -> OptimResult:
    """Minimise ``||residual(x)||^2`` in a box by trust-region Gauss-Newton.

    ``scipy.optimize.least_squares`` (method 'trf', bounded) with a
    forward-difference Jacobian at fixed absolute steps ``step`` (caller's
    units; the trust region is scaled by them too). Near the optimum of a
    smooth image-similarity residual it needs a handful of iterations, each
    ``1 + n`` evaluations, where derivative-free searches need hundreds.

    Parameters
    ----------
    residual : ``r(x (n,)) -> (m,)``; the same length m for every x.
    x0, lower, upper : (n,) start and box (x0 is clipped into it).
    step : (n,) finite-difference steps (> 0), caller's units.
    max_evals : budget of residual evaluations, Jacobian columns included.
    xtol, ftol : scipy's relative tolerances on the step and the cost.
    solver : 'trf' (scipy; an SVD of the whole Jacobian per iteration) or
        'normal' (:func:`_levenberg_marquardt_box`: the n x n normal
        equations, for residuals much longer than n).

    Returns
    -------
    OptimResult with ``fun = ||r||^2`` at the best point seen.
    """
    from scipy.optimize import least_squares

    h = np.asarray(step, dtype=float).reshape(-1)
    P = _Problem(lambda x: 0.0, x0, lower, upper, max_evals)
    if len(h) != len(P.x0) or np.any(h <= 0):
        raise ValueError("least_squares_fd: step must be (n,) and > 0")
    free = P.free
    cache: dict = {}

    def r_of(xf: np.ndarray) -> np.ndarray:
        x = P.x0.copy()
        x[free] = xf
        x = np.clip(x, P.lower, P.upper)
        key = x.tobytes()
        if key in cache:
            return cache[key]
        if P.remaining <= 0:
            raise _BudgetExhausted
        r = np.asarray(residual(x), dtype=float).reshape(-1)
        f = float(r @ r) if np.all(np.isfinite(r)) else math.inf
        P._record(x, f)
        if len(cache) > 64:
            cache.clear()
        cache[key] = r
        return r

    def jac(xf: np.ndarray) -> np.ndarray:
        r0 = r_of(xf)
        J = np.empty((len(xf), len(r0))).T          # column-major: each column written contiguously
        for j, i in enumerate(np.flatnonzero(free)):
            xj = xf.copy()
            hj = h[i] if xf[j] + h[i] <= P.upper[i] else -h[i]   # step back at the upper bound
            xj[j] += hj
            J[:, j] = (r_of(xj) - r0) / hj
        return J

    n_iters, message = 0, ""
    if solver not in ("trf", "normal"):
        raise ValueError(f"least_squares_fd: solver must be 'trf' or 'normal', not {solver!r}")
    if P.n_free == 0:
        r_of(P.x0[free])
        return P.result(0, "no free dimension")
    lo, hi = P.lower[free], P.upper[free]
    x0f = P.x0[free]
    # least_squares needs a strictly interior start
    x0f = np.clip(x0f, lo + 1e-9 * (hi - lo), hi - 1e-9 * (hi - lo))
    try:
        if solver == "normal":
            n_iters, message = _levenberg_marquardt_box(r_of, jac, x0f, lo, hi, h[free], xtol, ftol)
        else:
            res = least_squares(r_of, x0f, jac=jac, bounds=(lo, hi), method="trf", x_scale=h[free],
                                xtol=xtol, ftol=ftol, gtol=1e-12, max_nfev=10_000)
            n_iters, message = int(res.nfev), f"least_squares: {res.message}"
    except _Stop:
        message = f"max_evals={P.max_evals} reached"
    return P.result(n_iters, message)


def _levenberg_marquardt_box(r_of, jac, x, lo, hi, h, xtol, ftol) -> tuple[int, str]:
    """Bounded Levenberg-Marquardt on the normal equations, in units of the steps ``h``.

    Damping ``mu`` (Nielsen's update); variables at a bound whose gradient
    points outwards are held; steps are clipped into the box. Stops on a
    step below ``xtol * (xtol + |x / h|)`` or a relative cost decrease below
    ``ftol``; the caller's budget raises out of ``r_of``.
    """
    r = r_of(x)
    f = float(r @ r)
    mu, nu, it = None, 2.0, 0
    while True:
        Js = jac(x) * h[None, :]
        A = Js.T @ Js
        g = Js.T @ r
        if mu is None:
            mu = 1e-3 * max(float(np.max(np.diag(A))), 1e-300)
        held = ((x <= lo) & (g > 0)) | ((x >= hi) & (g < 0))
        fr = ~held
        while True:
            it += 1
            dy = np.zeros_like(x)
            if fr.any():
                Af = A[np.ix_(fr, fr)] + mu * np.eye(int(fr.sum()))
                dy[fr] = np.linalg.solve(Af, -g[fr])
            x_new = np.clip(x + h * dy, lo, hi)
            dy = (x_new - x) / h
            if np.linalg.norm(dy) <= xtol * (xtol + np.linalg.norm(x / h)):
                return it, "normal: step below xtol"
            pred = -(2.0 * float(g @ dy) + float(dy @ A @ dy))
            r_new = r_of(x_new)
            f_new = float(r_new @ r_new)
            if f_new < f:
                rho = (f - f_new) / pred if pred > 0 else 0.0
                mu *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                converged = (f - f_new) <= ftol * f
                x, r, f = x_new, r_new, f_new
                if converged:
                    return it, "normal: cost decrease below ftol"
                break
            mu *= nu
            nu *= 2.0
            if not np.isfinite(mu) or mu > 1e30:
                return it, "normal: no decrease"


# ----------------------------------------------------------------------------
# 1-D bounded Brent
# ----------------------------------------------------------------------------

def brent_scalar(fun: Callable[[float], float], lower: float, upper: float, *, xtol: float = 1e-3,
                 max_evals: int = 500) -> tuple[float, float, int]:
    """Bounded scalar minimisation (Brent's method, ``scipy.optimize.minimize_scalar``).

    Parameters
    ----------
    fun : ``f(x: float) -> float`` (e.g. the tibia's translation along the optical axis, mm).
    lower, upper : interval, same units as ``x``; ``fun`` is never evaluated outside.
    xtol : absolute tolerance on ``x`` (same units).
    max_evals : evaluation budget.

    Returns
    -------
    (x, f, n_evals) : best point, its cost, evaluations made (<= ``max_evals``).
    """
    from scipy.optimize import minimize_scalar

    lo, hi = float(lower), float(upper)
    if not (np.isfinite(lo) and np.isfinite(hi)) or lo > hi:
        raise ValueError(f"brent_scalar: bad interval [{lower}, {upper}]")
    P = _Problem(lambda x: fun(float(x[0])), [0.5 * (lo + hi)], [lo], [hi], max_evals)
    if lo == hi:
        f = P.eval_x([lo])
        return lo, f, P.n_evals
    try:
        minimize_scalar(lambda x: P.eval_x([x]), bounds=(lo, hi), method="bounded",
                        options={"xatol": float(xtol), "maxiter": int(max_evals)})
    except _Stop:
        pass
    return float(P.best_x[0]), float(P.best_f), int(P.n_evals)


# ----------------------------------------------------------------------------
# Dispatcher
# ----------------------------------------------------------------------------

def minimize(fun: Callable | None, x0, lower, upper, *, method: str = "cmaes", seed: int = 0,
             max_evals: int | None = None, **options) -> OptimResult:
    """Minimise ``fun`` over the box ``[lower, upper]`` starting from ``x0``.

    Parameters
    ----------
    fun : cost ``f(x (n,)) -> float`` in the caller's units (mm, deg).
    x0, lower, upper : (n,) start and box.
    method : ``'cmaes'`` (default), ``'ga'``/``'genetic'``, ``'powell'``,
        ``'nelder-mead'``, ``'bobyqa'`` (or ``'local'`` with ``local_method=``).
    seed : random seed (deterministic).
    max_evals : evaluation budget; ``None`` = the method's default.
    **options : passed to the method (e.g. ``sigma0_frac``, ``popsize``,
        ``fun_batch``, ``population``, ``generations``, ``xtol_frac``).

    Returns
    -------
    OptimResult
    """
    m = method.lower().replace("_", "-")
    if max_evals is not None:
        options["max_evals"] = max_evals
    if m in ("cmaes", "cma-es", "cma"):
        return cmaes(fun, x0, lower, upper, seed=seed, **options)
    if m in ("ga", "genetic"):
        return genetic(fun, x0, lower, upper, seed=seed, **options)
    if m in ("powell", "nelder-mead", "neldermead", "bobyqa", "local"):
        lm = options.pop("local_method", "powell") if m == "local" else m
        fb = options.pop("fun_batch", None)
        if fun is None:
            if fb is None:
                raise ValueError("minimize: give fun or fun_batch")
            fun = lambda x: fb([x])[0]  # noqa: E731
        return local(fun, x0, lower, upper, method=lm, seed=seed, **options)
    raise ValueError(f"minimize: unknown method {method!r}; choose one of {', '.join(METHODS)}")
