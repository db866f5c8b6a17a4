"""Differentiable losses on a :class:`jaxmech.Trajectory`, composable by weight.

With ``e(t) = q(t) − q_d(t_end)``, the step ``Δ = q_d(t_end) − q(0)``, samples ``t_k`` spaced
``h`` apart, and ``σ`` the logistic function:

* ``settling``  soft time outside the ±band·|Δ| band: ``Σ_k h σ((|e_k| − b|Δ|)/(w|Δ|))`` [s]
  (``w`` = ``smooth``; for a response that leaves the band once it tends to the settling time as
  ``w → 0``, and at ``w > 0`` also counts ``σ(−b/w)`` of the time after it: 1.8 % at the defaults)
* ``settling_final`` the same around the run's own final value ``q(t_end)`` instead of
  ``q_d`` [s]: the time still moving, which keeps a signal when friction leaves an offset
  outside the set-point band (pair it with ``steady_state`` so that stopping early does not pay)
* ``itse``      time-weighted squared error ``Σ_k h t_k (e_k/Δ)²`` [s²]
* ``overshoot`` ``Σ_k h relu((q_k − q_d)·sgn Δ / |Δ|)² / t_end`` [-] (zero without overshoot)
* ``peak_overshoot`` ``max_k relu((q_k − q_d)·sgn Δ) / |Δ|`` [-]: the overshoot :func:`jaxmech.metrics.overshoot`
  reports, exactly (its gradient flows through the largest sample; linear where ``overshoot`` is quadratic, so a
  weight of ``w`` prices 0.1 % of overshoot at ``w / 1000`` however briefly it lasts)
* ``steady_state`` ``(e_end/Δ)²`` [-]
* ``force_error`` RMS of ``λ − λ_d`` over the run, over ``max(|λ_d|, 1)`` [-]
* ``effort``    ``Σ_k h τ_k²`` [N²·m²·s]
* ``chattering`` smooth total variation ``Σ_k (sqrt(Δτ_k² + δ²) − δ)`` [N·m], ``δ = 1e-3``
* ``torque_limit`` ``softplus(β(max_soft|τ| − τ_max))/β`` with ``max_soft`` a log-sum-exp [N·m]
  (zero well below the limit; needs ``torque_limit``)

With several independent coordinates (the five-bar) ``|e|`` is the worst coordinate's ``max_i |e_i|``, ``|Δ|`` the
largest step ``max_i |Δ_i|`` (as in :mod:`jaxmech.metrics`), the squared terms (``itse``, ``overshoot``,
``steady_state``) sum over the coordinates and the torque terms over the actuators; with one coordinate every
term is the scalar one.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp

from jaxmech.model import unknown_name

TERMS = ("settling", "settling_final", "itse", "overshoot", "peak_overshoot", "steady_state", "force_error", "effort", "chattering", "torque_limit")

PRESETS = {
    # the paper's objective: settle fast, no overshoot, small force error, bounded torque
    "paper": {"settling": 1.0, "overshoot": 50.0, "force_error": 0.1, "torque_limit": 1.0},
    "fast": {"settling": 1.0, "itse": 1.0},
    "gentle": {"settling": 1.0, "effort": 0.01, "chattering": 0.01},
}


def _terms(traj, band, smooth, torque_limit):
    t = traj.t
    h = t[..., 1] - t[..., 0]
    target = traj.q_d[..., -1, :]  # (..., k)
    step = target - traj.q[..., 0, :]
    e = traj.q - target[..., None, :]  # (..., T, k)
    absstep = jnp.max(jnp.abs(step), axis=-1)[..., None]  # ‖Δ‖_∞, (..., 1)
    worst = lambda err: jnp.max(jnp.abs(err), axis=-1)  # noqa: E731  the worst coordinate (|e| for one)
    soft_outside = lambda err: h * jnp.sum(jax.nn.sigmoid((worst(err) - band * absstep) / (smooth * absstep)), axis=-1)  # noqa: E731
    out = {
        "settling": soft_outside(e),
        "settling_final": soft_outside(traj.q - traj.q[..., -1:, :]),
        "itse": h * jnp.sum(t * jnp.sum(e**2, axis=-1) / absstep**2, axis=-1),
        "overshoot": h * jnp.sum(jnp.sum(jax.nn.relu(e * jnp.sign(step)[..., None, :] / absstep[..., None]) ** 2, axis=-1),
                                 axis=-1) / t[..., -1],
        "peak_overshoot": jax.nn.relu(jnp.max(e * jnp.sign(step)[..., None, :], axis=(-2, -1))) / absstep[..., 0],
        "steady_state": jnp.sum(e[..., -1, :] ** 2, axis=-1) / absstep[..., 0] ** 2,
        "force_error": jnp.sqrt(jnp.mean(jnp.sum((traj.lam - traj.lam_d) ** 2, axis=-1), axis=-1))
        / jnp.maximum(jnp.max(jnp.abs(traj.lam_d), axis=(-1, -2)), 1.0),
        "effort": h * jnp.sum(traj.tau ** 2, axis=(-2, -1)),
        "chattering": jnp.sum(jnp.sqrt(jnp.diff(traj.tau, axis=-2) ** 2 + 1e-6) - 1e-3, axis=(-2, -1)),
    }
    if torque_limit is not None:
        beta = 200.0 / torque_limit
        peak = jax.nn.logsumexp(beta * jnp.abs(traj.tau), axis=(-2, -1)) / beta
        out["torque_limit"] = jax.nn.softplus(beta * (peak - torque_limit)) / beta
    return out


def check_preset(name: str) -> None:
    """``ValueError`` naming the presets (and the closest) unless ``name`` is one."""
    if name not in PRESETS:
        raise ValueError(unknown_name("objective", name, PRESETS))


@dataclass(frozen=True)
class Objective:
    """A weighted sum of the terms above.  ``Objective.preset("paper", torque_limit=6.0)`` …"""

    weights: dict = field(default_factory=lambda: dict(PRESETS["paper"]))
    band: float = 0.02
    smooth: float = 0.005
    torque_limit: float | None = None

    def __post_init__(self):
        unknown = sorted(set(self.weights) - set(TERMS))
        if unknown:
            raise ValueError(unknown_name("objective term", unknown[0], TERMS))
        if "torque_limit" in self.weights and self.torque_limit is None:
            raise ValueError("the torque_limit term needs torque_limit=<N·m>")
        if self.torque_limit is not None and not self.torque_limit > 0:
            raise ValueError(f"torque_limit={self.torque_limit} must be > 0")
        for k, w in self.weights.items():
            if not w >= 0:
                raise ValueError(f"weight {k}={w} must be non-negative")

    @classmethod
    def preset(cls, name: str, **kw) -> "Objective":
        check_preset(name)
        return cls(weights=dict(PRESETS[name]), **kw)

    def with_weights(self, **weights: float) -> "Objective":
        """This objective with ``weights`` set over its own (a weight of 0 drops its term), checked as a new one."""
        merged = {k: w for k, w in {**self.weights, **weights}.items() if w != 0}
        return replace(self, weights=merged)

    def terms(self, traj) -> dict:
        return _terms(traj, self.band, self.smooth, self.torque_limit)

    def __call__(self, traj):
        terms = self.terms(traj)
        return sum(w * terms[k] for k, w in self.weights.items())
