"""Matplotlib figures of trajectories (headless: the Agg backend, PNG files)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ._files import atomic_path  # noqa: E402

# what each panel shows: (label, function of a trajectory -> (T,) array, y-axis label)
PANELS = {
    "theta": ("θ", lambda tr: tr.q[:, 0], "θ [rad]"),
    "theta1": ("θ1", lambda tr: tr.q[:, 0], "θ1 [rad]"),
    "theta2": ("θ2", lambda tr: tr.Q[:, 1], "θ2 [rad]"),
    "theta5": ("θ5", lambda tr: tr.Q[:, 0], "θ5 [rad]"),
    "xB": ("x_B", lambda tr: tr.x[:, 0], "x_B [m]"),
    "xC": ("x_C", lambda tr: tr.x[:, -1], "x_C [m]"),
    "tau": ("τ", lambda tr: tr.tau[:, 0], "τ [N·m]"),
    "s1": ("s1", lambda tr: tr.s1[:, 0], "s1 [rad/s]"),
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
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
