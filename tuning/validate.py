"""Held-out validation of tuned gains: a Monte-Carlo batch the optimiser never saw.

Training draws come from ``seed`` (default 0) of a :class:`jaxmech.Spread`; validation uses
another seed (default 1), so the two batches are independent samples of the same spread.
:func:`held_out` runs :func:`jaxmech.monte_carlo` once per set of gains on the same
validation plants and :func:`compare` reports the p95 of the settling time (2 % band around
``θ_d``, and around the final value) and of the peak ``|τ|``, with the change against the
first set (the paper's gains).
"""

from __future__ import annotations

import numpy as np

import jaxmech as jm
from jaxmech._files import atomic_path

KEYS = {"settling_time_2pct": "settling 2 % of θ_d [s]", "settling_time_2pct_final": "settling 2 % of final [s]",
        "peak_torque": "peak |τ| [N·m]", "overshoot": "overshoot [-]"}


def held_out(mech, gains: dict, spread, reference, *, n=64, seed=1, t_final=2.0, dt=1e-3, progress=False) -> dict:
    """``{label: MonteCarloResult}`` of each set of ``gains`` on the same ``n`` validation plants.

    A value of ``gains`` is a :class:`jaxmech.Gains` (run with ``reference``) or a pair
    ``(gains, its own reference)`` (as ``TuneResult.reference`` after tuning ``move_time``).
    """
    runs = {}
    for label, g in gains.items():
        g, ref = g if isinstance(g, tuple) else (g, reference)
        runs[label] = jm.monte_carlo(mech, g, ref, spread, n, seed=seed, t_final=t_final, dt=dt, progress=progress)
    return runs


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
        table[label] = {"ok": int(r.ok.sum()), "failed": int((~r.ok).sum()),
                        **{f"p95_{k}": _p95(r.metrics[k], r.ok) for k in KEYS}}
    base = table[labels[0]]
    for label in labels[1:]:
        row = table[label]
        for k in KEYS:
            b, a = base[f"p95_{k}"], row[f"p95_{k}"]
            row[f"change_{k}"] = (a - b) / b if np.isfinite(a) and np.isfinite(b) and b != 0 else None
    return table


def envelope_figure(path, results: dict, theta_d: float, title: str):
    """θ(t) and τ(t) p5–p95 envelopes and medians of each set of gains on the validation plants."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for i, (label, r) in enumerate(results.items()):
        for ax, arr, ylabel in ((axes[0], r.theta, "θ [rad]"), (axes[1], r.tau, "τ [N·m]")):
            good = arr[r.ok]
            if not good.size:
                continue
            lo, mid, hi = (np.percentile(good, p, axis=0) for p in (5, 50, 95))
            ax.fill_between(r.t_envelope, lo, hi, color=f"C{i}", alpha=0.25, label=f"{label} p5–p95")
            ax.plot(r.t_envelope, mid, color=f"C{i}", lw=1.4, label=f"{label} median")
            ax.set_ylabel(ylabel)
    axes[0].axhline(theta_d, color="k", ls="--", lw=0.8, label="θ_d")
    for ax in axes:
        ax.set_xlabel("t [s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    n = next(iter(results.values())).status.size
    fig.suptitle(f"{title}: {n} held-out plants", fontsize=11)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def loss_figure(path, history: list, title: str, curves: dict | None = None):
    """Loss against optimiser step, and (with ``curves``) best loss against simulated rollouts per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4))
    if curves:
        for label, pts in curves.items():
            ax.plot([p[0] for p in pts], [p[1] for p in pts], label=label)
        ax.set_xlabel("simulated rollouts")
        ax.set_ylabel("best loss so far")
    else:
        ax.plot([h["step"] for h in history], [h["loss"] for h in history], marker=".", label="loss")
        ax.set_xlabel("optimiser step")
        ax.set_ylabel("training loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path
