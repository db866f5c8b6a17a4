"""Matplotlib figures of trajectories (headless: the Agg backend, PNG files)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ..io import atomic_path  # noqa: E402


def _columns(x):
    """``(T,)`` for one column (one curve, as before), ``(T, k)`` for several (one curve each: θ1, θ2 …)."""
    return x[:, 0] if x.shape[1] == 1 else x


# what each panel shows: (label, function of a trajectory -> (T,) or (T, k) array, y-axis label)
PANELS = {
    "theta": ("θ", lambda tr: _columns(tr.q), "θ [rad]"),
    "theta1": ("θ1", lambda tr: tr.q[:, 0], "θ1 [rad]"),
    "theta2": ("θ2", lambda tr: tr.Q[:, 1], "θ2 [rad]"),
    "theta5": ("θ5", lambda tr: tr.Q[:, 0], "θ5 [rad]"),
    "xB": ("x_B", lambda tr: tr.x[:, 0], "x_B [m]"),
    "xC": ("x_C", lambda tr: tr.x[:, -1], "x_C [m]"),
    "tau": ("τ", lambda tr: _columns(tr.tau), "τ [N·m]"),
    "s1": ("s1", lambda tr: _columns(tr.s1), "s1 [rad/s]"),
    "lam_c": ("λ_c", lambda tr: tr.lam_c, "λ_c [N]"),
    "lam": ("λ", lambda tr: tr.lam, "λ [N]"),
    "f1": ("f1", lambda tr: tr.f[:, 0], "f1 [N]"),
    "f2": ("f2", lambda tr: tr.f[:, 1], "f2 [N]"),
    "f3": ("f3", lambda tr: tr.f[:, 2], "f3 [N]"),
}


def panel_figure(path, title, panels, runs, reference_lines=None, ncols=2):
    """Write a grid of time-series panels.

    Args:
        panels: keys of :data:`PANELS`, one per subplot, labelled (a), (b), …
        runs: ``[(label, trajectory), …]``; each is drawn in every panel.
        reference_lines: ``{panel: value}`` dashed horizontal lines (set-points, λ_d).
    """
    reference_lines = reference_lines or {}
    nrows = int(np.ceil(len(panels) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(5.2 * ncols, 2.9 * nrows), squeeze=False)
    styles = ["-", "--", ":", "-."]
    for k, key in enumerate(panels):
        ax = axes.flat[k]
        name, get, ylabel = PANELS[key]
        for j, (label, tr) in enumerate(runs):
            y = np.asarray(get(tr))
            t = np.asarray(tr.t)
            if y.ndim == 2:
                for i in range(y.shape[1]):
                    ax.plot(t, y[:, i], styles[j % 4], lw=1.4, label=f"{label} {name}{i + 1}" if y.shape[1] > 1 else label)
            else:
                ax.plot(t, y, styles[j % 4], lw=1.4, label=label)
        if key in reference_lines:
            ax.axhline(reference_lines[key], color="k", lw=0.8, ls="--", alpha=0.6, label="desired")
        ax.set_title(f"({chr(97 + k)}) {name}", loc="left", fontsize=10)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(ylabel)
        ax.grid(alpha=0.3)
        if len(runs) > 1 or key in reference_lines or (np.asarray(get(runs[0][1])).ndim == 2):
            ax.legend(fontsize=7, loc="best")
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.suptitle(title, fontsize=11)
    _save(fig, path)


def montecarlo_figures(out, result, reference_theta: float, title: str) -> list[str]:
    """Envelope of θ(t), histograms of four metrics, and settling time against the most influential parameter."""
    out_files = []
    ok = result.ok
    t = result.t_envelope
    fig, ax = plt.subplots(figsize=(7, 4))
    if ok.any():
        p5, p50, p95 = (np.asarray(result.summary["envelope_percentiles"]["theta"][p]) for p in (5, 50, 95))
        ax.fill_between(t, p5, p95, alpha=0.3, label="p5–p95")
        ax.plot(t, p50, lw=1.6, label="median")
    ax.axhline(reference_theta, color="k", ls="--", lw=0.8, label="θ_d")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("θ [rad]")
    ax.set_title(f"{title}: θ(t) over {int(ok.sum())} samples ({int((~ok).sum())} failed)", fontsize=10)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    out_files.append(_save(fig, out / "envelope_theta.png"))

    keys = [("settling_time_2pct_final", "settling time, 2 % band [s]"), ("overshoot", "overshoot [fraction of step]"),
            ("force_error_final", "final |λ − λ_d| [N]"), ("peak_torque", "peak |τ| [N·m]")]
    fig, axes = plt.subplots(2, 2, figsize=(9, 6))
    for ax, (k, label) in zip(axes.flat, keys):
        v = np.asarray(result.metrics[k])[ok]
        v = v[np.isfinite(v)]
        spread = float(np.ptp(v)) if v.size else 0.0
        bins = 40 if spread > 1e-9 * max(1.0, float(np.abs(v).max(initial=0.0))) else 1
        ax.hist(v, bins=bins, color="C0", alpha=0.8)
        ax.set_xlabel(label)
        ax.set_ylabel("samples")
        ax.grid(alpha=0.3)
    fig.suptitle(title, fontsize=11)
    out_files.append(_save(fig, out / "histograms.png"))

    settle = np.asarray(result.metrics["settling_time_2pct_final"])
    drivers = {**{k: np.asarray(v) for k, v in result.params.items()}, "mu": np.asarray(result.mu)}
    good = ok & np.isfinite(settle)
    best, best_r = None, -1.0
    for k, v in drivers.items():
        if good.sum() > 2 and np.std(v[good]) > 0 and np.std(settle[good]) > 0:
            r = abs(np.corrcoef(v[good], settle[good])[0, 1])
            if r > best_r:
                best, best_r = k, r
    fig, ax = plt.subplots(figsize=(6, 4))
    if best is not None:
        ax.scatter(drivers[best][good], settle[good], s=6, alpha=0.6)
        ax.set_xlabel(f"{best} (|corr| = {best_r:.2f})")
    ax.set_ylabel("settling time, 2 % band [s]")
    ax.set_title(f"{title}: settling time against the most influential parameter", fontsize=10)
    ax.grid(alpha=0.3)
    out_files.append(_save(fig, out / "scatter_settling.png"))
    return out_files


def _save(fig, path):
    path = Path(path)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path.name


def heldout_figure(path, results: dict, theta_d: float, title: str):
    """θ(t) and τ(t) p5–p95 envelopes and medians of each set of gains on the validation plants."""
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
    return _save(fig, path)


def loss_figure(path, history: list, title: str, curves: dict | None = None):
    """Loss against optimiser step, and (with ``curves``) best loss against simulated rollouts per method."""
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
    return _save(fig, path)
