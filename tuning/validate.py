"""Held-out validation of tuned gains: a Monte-Carlo batch the optimiser never saw.

Training draws come from ``seed`` (default 0) of a :class:`jaxmech.Spread`; validation uses
another seed (default 1), so the two batches are independent samples of the same spread.
:func:`held_out` runs :func:`jaxmech.monte_carlo` once per set of gains on the same
validation plants, at a step whose figures are converged: the whole study is re-run at a
quarter of its step and every plant's figures must agree (:mod:`jaxmech.convergence`; where
they do not, the quarter step becomes the study's step).  :func:`compare` reports the p95 of
the settling time (2 % band around ``θ_d``, and around the final value), of the peak
``|τ|`` and of the force error (rms and final ``‖λ − λ_d‖``) at the step used and at its quarter side by side, with the change against the first
set (the paper's gains).
"""

from __future__ import annotations

import numpy as np

import jaxmech as jm

KEYS = {"settling_time_2pct": "settling 2 % of θ_d [s]", "settling_time_2pct_final": "settling 2 % of final [s]",
        "peak_torque": "peak |τ| [N·m]", "overshoot": "overshoot [-]", "force_error_rms": "rms ‖λ − λ_d‖ [N]",
        "force_error_final": "final ‖λ − λ_d‖ [N]"}


def held_out(mech, gains: dict, spread, reference, *, n=64, seed=1, t_final=2.0, dt=None, levels=2,
             integrator="rk4") -> dict:
    """``{label: MonteCarloResult}`` of each set of ``gains`` on the same ``n`` validation plants.

    A value of ``gains`` is a :class:`jaxmech.Gains` (run with ``reference``) or a pair
    ``(gains, its own reference)`` (as ``TuneResult.reference`` after tuning ``move_time``).
    Each study starts at ``dt`` (``None``: :func:`jaxmech.suggested_dt`) and runs again at a
    quarter of its step; while some plant's figures disagree (or its run at ``dt`` is not ok) the
    quarter step becomes the study's, at most ``levels`` times.  ``summary["step_check"]`` is the
    check of every plant; ``summary["refined"]`` the p95 of each figure of :data:`KEYS` at the quarter step.
    Every run takes ``integrator``.
    """
    runs = {}
    for label, g in gains.items():
        g, ref = g if isinstance(g, tuple) else (g, reference)
        run = lambda h: jm.monte_carlo(mech, g, ref, spread, n, seed=seed, t_final=t_final, dt=h,  # noqa: E731
                                       integrator=integrator, step_check=0)
        h = dt if dt is not None else jm.suggested_dt(mech, mech.geometry.q0, ref.q_end, integrator, gains=g,
                                                        reference=ref, t_final=t_final)
        coarse = run(h)
        for level in range(levels + 1):
            fine = run(h / jm.convergence.REFINE)
            ok = coarse.ok | fine.ok
            check = jm.convergence.compare({k: v[ok] for k, v in coarse.metrics.items()},
                                           {k: v[ok] for k, v in fine.metrics.items()}, h, h / jm.convergence.REFINE,
                                           _sample_dt(t_final, h), status=coarse.status[ok])
            if check.converged or level == levels:
                break
            coarse, h = fine, h / jm.convergence.REFINE
        coarse.summary["step_check"] = check.as_dict()
        coarse.summary["refined"] = {"p95": {k: _p95(fine.metrics[k], fine.ok) for k in KEYS}, "ok": int(fine.ok.sum())}
        runs[label] = coarse
    return runs


def _sample_dt(t_final, dt, save_dt=0.005):
    return jm.save_stride(t_final, dt, save_dt) * dt


def _p95(values, ok):
    v = np.asarray(values, float)[ok]
    # a sample that never settles counts as settling at +inf: the p95 is then +inf if more than 5 % never do
    return float(np.percentile(np.where(np.isnan(v), np.inf, v), 95, method="higher")) if v.size else float("nan")


def compare(results: dict) -> dict:
    """p95 of each metric in :data:`KEYS` per set of gains, and its change relative to the first set."""
    labels = list(results)
    table = {}
    for label in labels:
        r = results[label]
        check = r.summary.get("step_check", {})
        table[label] = {"ok": int(r.ok.sum()), "failed": int((~r.ok).sum()),
                        **{f"p95_{k}": _p95(r.metrics[k], r.ok) for k in KEYS},
                        "dt": check.get("dt"), "converged": check.get("converged"),
                        "refined_dt": check.get("refined_dt"), "p95_at_refined_dt": r.summary.get("refined", {}).get("p95"),
                        "step_check": check}
    base = table[labels[0]]
    for label in labels[1:]:
        row = table[label]
        for k in KEYS:
            b, a = base[f"p95_{k}"], row[f"p95_{k}"]
            row[f"change_{k}"] = (a - b) / b if np.isfinite(a) and np.isfinite(b) and b != 0 else None
    return table
