"""The baselines of tuning.compare: budgets in rollouts, honest logs, and that each one minimises."""

import math

import numpy as np
import optax
import pytest

from tuning import compare

TARGET = np.array([0.7, -1.2, 0.3])


def f(z):
    z = np.asarray(z)
    return float(np.sum(np.arange(1, 4) * (z - TARGET) ** 2))


def f_batch(Z):
    return np.array([f(z) for z in Z])


def _check_log(run, budget, per_eval):
    rollouts = [e["rollouts"] for e in run.log]
    assert rollouts[-1] <= budget and all(b > a for a, b in zip(rollouts, rollouts[1:]))
    best = [e["best"] for e in run.log]
    assert all(b <= a for a, b in zip(best, best[1:]))
    assert best[-1] == min(e["value"] for e in run.log) == pytest.approx(f(run.best_z))
    walls = [e["wall_s"] for e in run.log]
    assert all(b >= a for a, b in zip(walls, walls[1:]))


@pytest.mark.parametrize("method", ["nelder_mead", "powell", "cma_es", "random_search"])
def test_each_baseline_spends_its_budget_and_minimises(method):
    evaluations, per_eval = 600, 16
    budget = evaluations * per_eval
    z0 = np.zeros(3)
    if method == "cma_es":
        run = compare.cma_es(f_batch, z0, evaluations, per_eval, sigma0=0.5, seed=3)
    elif method == "random_search":
        run = compare.random_search(f, 3, evaluations, seed=3, per_eval=per_eval, f_batch=f_batch)
    else:
        run = getattr(compare, method)(f, z0, evaluations, per_eval=per_eval)
    _check_log(run, budget, per_eval)
    used = run.log[-1]["rollouts"] > budget - per_eval * (1 if method != "cma_es" else 10)
    assert used or (method == "powell" and run.best < 1e-20)  # the budget is used, unless Powell has converged
    assert run.best < (2.0 if method == "random_search" else 1e-8)  # random: 600 points in [−4, 4]³
    assert run.reach(run.best) is not None and run.reach(-1.0) is None
    assert list(run) == run.curve() and len(run) == len(run.log) and run[-1] == (run.log[-1]["rollouts"], run.best)


def test_scipy_nelder_mead_is_scipys():
    """The baseline's iterates are scipy's own: same best after the same evaluations as a direct call."""
    from scipy.optimize import minimize

    rosen = lambda z: float(100.0 * (z[1] - z[0] ** 2) ** 2 + (1.0 - z[0]) ** 2)  # noqa: E731
    z0 = np.array([-1.2, 1.0])
    run = compare.nelder_mead(rosen, z0, 150, step=0.5)
    seen = []
    minimize(lambda z: seen.append(rosen(z)) or seen[-1], z0, method="Nelder-Mead",
             options={"initial_simplex": np.vstack([z0, z0 + 0.5 * np.eye(2)]), "maxfev": 150, "xatol": 0.0, "fatol": 0.0})
    assert [e["value"] for e in run.log] == seen[:150]


def test_gradient_counts_each_step_at_its_cost_and_stops_on_non_finite():
    import jax
    import jax.numpy as jnp

    jax.config.update("jax_enable_x64", True)
    loss = lambda z: jnp.sum(jnp.arange(1, 4) * (z - TARGET) ** 2)  # noqa: E731
    run = compare.gradient(jax.jit(jax.value_and_grad(loss)), np.zeros(3), 1000, 64.0, optax.adam(0.1))
    assert [e["rollouts"] for e in run.log] == [64.0 * (k + 1) for k in range(15)]
    assert run.best < run.log[0]["value"]
    bad = compare.gradient(lambda z: (jnp.nan, jnp.zeros(3)), np.zeros(3), 1000, 64.0, optax.adam(0.1))
    assert len(bad.log) == 1 and math.isinf(bad.best)
