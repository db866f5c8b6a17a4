"""Baselines on the same loss and the same budget in rollouts, logged as (rollouts, wall time, best loss).

Every method gets a loss ``f(z) -> float`` over the same training batch (``per_eval``
rollouts an evaluation; ``f_batch(Z) -> values`` evaluates several points in one call where a
method proposes them together) and a budget of ``evaluations`` loss evaluations
(``evaluations × per_eval`` rollouts), and returns a :class:`Run`: the sequence of
``(rollouts so far, best loss so far)`` after each evaluation, with ``log`` holding the wall
seconds since the method started as well (compilation excluded: warm the functions up first).

* :func:`random_search`: ``z`` uniform in ``[−4, 4]ⁿ`` (every value across most of its bounds).
* :func:`nelder_mead`, :func:`powell`: ``scipy.optimize.minimize`` (Nelder–Mead from the simplex
  ``z0 + step·e_i``, non-adaptive; Powell with its default line searches), stopped at the budget.
* :func:`cma_es`: CMA-ES from the ``cma`` package (``sigma0`` in ``z``), one population per ``f_batch`` call.
* :func:`gradient`: an optax optimiser on ``value_and_grad``, each step counted at ``step_cost``
  rollouts: ``2n B`` for forward mode (``n`` jvps), or reverse mode's measured cost in rollout-equivalents
  (:func:`rollout_equivalents`).

The project's own Nelder–Mead (before issue 13) was a variant without outside contraction whose
iterates differed from scipy's on Rosenbrock and a scaled quadratic; it was dropped for scipy's.
``scipy`` and ``cma`` are benchmark extras (``pip install jaxmech[bench]``), imported when used.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np


class _Exhausted(Exception):
    pass


@dataclass
class Run:
    label: str
    log: list = field(default_factory=list)  # [{"rollouts", "wall_s", "best", "value"}, …]
    best_z: np.ndarray | None = None

    def __len__(self):
        return len(self.log)

    def __getitem__(self, i):
        return self.curve()[i]

    def __iter__(self):
        return iter(self.curve())

    @property
    def best(self) -> float:
        return self.log[-1]["best"] if self.log else math.inf

    def curve(self):
        """``[(rollouts, best loss so far), …]``."""
        return [(e["rollouts"], e["best"]) for e in self.log]

    def reach(self, target: float):
        """The first ``(rollouts, wall_s)`` at which the best loss is ≤ ``target`` (``None`` if never)."""
        return next(((e["rollouts"], e["wall_s"]) for e in self.log if e["best"] <= target), None)


class _Recorder:
    """Counts rollouts against the budget and logs each evaluation."""

    def __init__(self, label, budget, per_eval):
        self.run, self.budget, self.per_eval = Run(label), budget, per_eval
        self.rollouts, self.t0, self.best = 0, time.perf_counter(), math.inf

    def record(self, z, value, cost=None):
        value = float(value)
        value = value if math.isfinite(value) else math.inf
        self.rollouts += self.per_eval if cost is None else cost
        if value < self.best:
            self.best, self.run.best_z = value, np.asarray(z, float).copy()
        self.run.log.append({"rollouts": self.rollouts, "wall_s": time.perf_counter() - self.t0, "best": self.best,
                             "value": value})
        return value

    def room(self, cost=None) -> bool:
        return self.rollouts + (self.per_eval if cost is None else cost) <= self.budget

    def objective(self, f):
        def wrapped(z):
            if not self.room():
                raise _Exhausted
            return self.record(z, f(np.asarray(z, float)))

        return wrapped


def random_search(f, n: int, evaluations: int, seed: int = 0, per_eval: int = 1, f_batch=None, chunk: int = 16) -> Run:
    """Uniform samples of ``z ∈ [−4, 4]ⁿ``, ``chunk`` at a time through ``f_batch`` when given."""
    budget = evaluations * per_eval
    rec = _Recorder("random search", budget, per_eval)
    rng = np.random.default_rng(seed)
    while rec.room():
        k = min(chunk if f_batch is not None else 1, (budget - rec.rollouts) // per_eval)
        Z = rng.uniform(-4.0, 4.0, (k, n))
        values = _padded(f_batch, Z, chunk) if f_batch is not None else [f(Z[0])]
        for z, v in zip(Z, values):
            rec.record(z, v)
    return rec.run


def _padded(f_batch, Z, size):
    """``f_batch`` of the rows of ``Z``, called on ``size`` rows (the last repeated): one compiled batch size."""
    pad = np.concatenate([Z, np.repeat(Z[-1:], size - len(Z), axis=0)]) if len(Z) < size else Z
    return np.asarray(f_batch(pad))[: len(Z)]


def _scipy(method, f, z0, budget, per_eval, options):
    from scipy.optimize import minimize

    rec = _Recorder(method, budget, per_eval)
    try:
        minimize(rec.objective(f), np.asarray(z0, float), method=method, options=options)
    except _Exhausted:
        pass
    return rec.run


def nelder_mead(f, z0, evaluations: int, step: float = 0.5, per_eval: int = 1) -> Run:
    """scipy's Nelder–Mead from the simplex ``z0, z0 + step e_1, …`` (not adaptive), until the budget is spent."""
    z0 = np.asarray(z0, float)
    simplex = np.vstack([z0, z0 + step * np.eye(z0.size)])
    return _scipy("Nelder-Mead", f, z0, evaluations * per_eval, per_eval,
                  {"initial_simplex": simplex, "maxfev": 10**9, "maxiter": 10**9, "xatol": 0.0, "fatol": 0.0})


def powell(f, z0, evaluations: int, per_eval: int = 1) -> Run:
    """scipy's Powell method (derivative-free line searches along a direction set), until the budget is spent."""
    return _scipy("Powell", f, z0, evaluations * per_eval, per_eval, {"maxfev": 10**9, "maxiter": 10**9, "xtol": 1e-12, "ftol": 0.0})


def cma_es(f_batch, z0, evaluations: int, per_eval: int = 1, sigma0: float = 0.3, seed: int = 0,
           popsize: int | None = None) -> Run:
    """CMA-ES (``cma.CMAEvolutionStrategy``) from ``z0`` with step ``sigma0``; a population per ``f_batch`` call.

    Restarts from the best point with the initial ``sigma0`` when CMA-ES stops before the budget
    (its own termination criteria), so that the whole budget is used.
    """
    import cma

    budget = evaluations * per_eval
    rec = _Recorder("CMA-ES", budget, per_eval)
    start = np.asarray(z0, float)
    restart = 0
    while rec.room():
        opts = {"seed": seed + 1 + restart, "verbose": -9, "tolfun": 0.0, "tolx": 0.0, "tolfunhist": 0.0}
        if popsize:
            opts["popsize"] = popsize
        es = cma.CMAEvolutionStrategy(start, sigma0, opts)
        while not es.stop() and rec.room():
            Z = np.asarray(es.ask())
            k = min(len(Z), (budget - rec.rollouts) // per_eval)
            if k < len(Z):  # the last, partial population: evaluated and logged, not told
                for z, v in zip(Z[:k], _padded(f_batch, Z[:k], len(Z))):
                    rec.record(z, v)
                break
            values = [rec.record(z, v) for z, v in zip(Z, np.asarray(f_batch(Z)))]
            es.tell(list(Z), [v if math.isfinite(v) else 1e300 for v in values])
        start = rec.run.best_z if rec.run.best_z is not None else start
        restart += 1
    return rec.run


def gradient(value_and_grad, z0, budget: float, step_cost: float, optimizer, label: str = "gradient",
             per_eval: int | None = None, loss=None) -> Run:
    """Optax ``optimizer`` steps on ``value_and_grad(z) -> (loss, g)``, each counted as ``step_cost`` rollouts.

    ``budget`` is in rollouts (a gradient's cost is not a whole number of evaluations).  The
    loss logged at a step is that of the iterate the gradient was taken at.  Optimisers with a
    line search (``optax.lbfgs``) get ``loss`` for their trials, each counted as ``per_eval``.
    """
    import jax
    import optax

    from .optimize import initial_state

    z = jax.numpy.asarray(z0, float)
    state = initial_state(optimizer, z)  # the types every later step's state has: one compilation of the update
    extra = isinstance(optimizer, optax.GradientTransformationExtraArgs)
    update = jax.jit((lambda g, s, z, v: optimizer.update(g, s, z, value=v, grad=g, value_fn=loss)) if extra
                     else (lambda g, s, z, v: optimizer.update(g, s, z)))
    # compiled before the clock starts, as the other methods' functions are (a line search's update holds a
    # whole loss rollout: some 10-20 s of compilation); this warm-up is not counted
    v, g = value_and_grad(z)
    jax.block_until_ready(update(g, state, z, v))
    rec = _Recorder(label, budget, per_eval or step_cost)
    while rec.room(step_cost):
        v, g = value_and_grad(z)
        if not (math.isfinite(float(v)) and bool(jax.numpy.all(jax.numpy.isfinite(g)))):
            rec.record(z, math.inf, step_cost)
            break
        updates, state = update(g, state, z, v)
        trials = int(optax.tree_utils.tree_get(state, "num_linesearch_steps", default=0) or 0) if extra else 0
        rec.record(z, v, step_cost + trials * (per_eval or 0))
        z = optax.apply_updates(z, updates)
    return rec.run


def rollout_equivalents(loss, value_and_grad, z, per_eval: int, repeats: int = 5) -> float:
    """What a gradient costs in rollouts: ``per_eval ×`` its wall time over a loss evaluation's.

    Both are warmed up, then timed alternately ``repeats`` times each; the ratio of the fastest
    of each (the least disturbed by other load on the machine).
    """
    import jax

    times = {id(loss): [], id(value_and_grad): []}
    for fn in (loss, value_and_grad):
        jax.block_until_ready(fn(z))
    for _ in range(repeats):
        for fn in (loss, value_and_grad):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(z))
            times[id(fn)].append(time.perf_counter() - t0)
    return per_eval * min(times[id(value_and_grad)]) / min(times[id(loss)])
