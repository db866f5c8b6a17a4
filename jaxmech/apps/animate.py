"""Animations of a linkage moving under control, drawn from the mechanism's named points.

Each geometry declares its points (pins, sliders) and the links that join them; every
frame draws exactly those points, so link lengths are the model's (checked by the tests
to 1e-9), sliders stay on their guides, and the slider's path is traced.
"""

from __future__ import annotations

from pathlib import Path

import jax
import numpy as np

from ..io import atomic_path
from ..kinematics import point_positions


def frames(mech, traj) -> dict:
    """``{point: array (T, 2)}`` of every named point along the trajectory [m]."""
    pts = jax.vmap(lambda Q: point_positions(mech, Q))(traj.Q)
    return {k: np.asarray(v) for k, v in pts.items()}


def animate(mech, traj, path, fps: float, title: str = "") -> Path:
    """Write a GIF of ``traj`` (sampled at ``fps`` frames per second of simulated time) to ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter

    path = Path(path)
    if not fps > 0:
        raise ValueError(f"frame rate fps={fps} must be > 0")
    if not path.parent.is_dir():
        raise ValueError(f"output folder {str(path.parent)!r} does not exist")
    if path.suffix.lower() != ".gif":
        raise ValueError(f"output {str(path)!r} must end in .gif")
    pts = frames(mech, traj)
    t = np.asarray(traj.t)
    step = max(1, int(round((t[1] - t[0]) ** -1 / fps))) if len(t) > 1 else 1
    idx = np.arange(0, len(t), step)
    allxy = np.concatenate([v for v in pts.values()])
    lo, hi = allxy.min(axis=0), allxy.max(axis=0)
    pad = 0.08 * max(hi - lo)
    fig, ax = plt.subplots(figsize=(6, 4.5))
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(title or mech.name, fontsize=10)
    for s in mech.geometry.sliders:  # guides
        ax.axhline(pts[s][0, 1], color="0.6", lw=1.0, ls="--")
    lines = [ax.plot([], [], "-", lw=3, color="C0", solid_capstyle="round")[0] for _ in mech.geometry.links]
    joints = ax.plot([], [], "o", color="k", ms=4)[0]
    sliders = ax.plot([], [], "s", color="C3", ms=10)[0]
    traces = [ax.plot([], [], "-", color="C3", lw=0.8, alpha=0.6)[0] for _ in mech.geometry.sliders]
    clock = ax.text(0.02, 0.95, "", transform=ax.transAxes, fontsize=9, va="top")

    def draw(k):
        i = idx[k]
        for line, (a, b) in zip(lines, mech.geometry.links):
            line.set_data([pts[a][i, 0], pts[b][i, 0]], [pts[a][i, 1], pts[b][i, 1]])
        xy = np.array([v[i] for v in pts.values()])
        joints.set_data(xy[:, 0], xy[:, 1])
        if mech.geometry.sliders:
            sxy = np.array([pts[s][i] for s in mech.geometry.sliders])
            sliders.set_data(sxy[:, 0], sxy[:, 1])
            for tr, s in zip(traces, mech.geometry.sliders):
                tr.set_data(pts[s][: i + 1, 0], pts[s][: i + 1, 1])
        angles = ", ".join(f"{float(v):.3f}" for v in traj.q[i])
        clock.set_text(f"t = {t[i]:.3f} s   θ = {angles} rad")
        return [*lines, joints, sliders, *traces, clock]

    anim = FuncAnimation(fig, draw, frames=len(idx), blit=False)
    with atomic_path(path) as tmp:
        anim.save(tmp, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path
