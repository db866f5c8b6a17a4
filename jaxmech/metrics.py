"""Performance metrics of a :class:`~jaxmech.simulate.Trajectory` (first independent coordinate).

All are ``jnp`` expressions of the saved samples, so they ``vmap`` over batches of
trajectories and (where noted) are differentiable.  Let ``e(t) = q(t) − q_d(t_end)``,
``Δ = q_d(t_end) − q(0)`` the step.

* :func:`settling_time`: the first sample time after which ``|q − target| ≤ band·|Δ|`` for
  all later samples; ``target`` is the set-point (``around="setpoint"``) or the final value
  (``"final"``).  ``inf`` if the last sample is outside.  Piecewise constant (not
  differentiable; :mod:`tuning` has smooth surrogates).
* :func:`overshoot`: ``max(0, max_t (q − q_d(t_end))·sgn Δ) / |Δ|`` [fraction]; differentiable.
* :func:`steady_state_error`: ``|q(t_end) − q_d(t_end)|`` [rad]; differentiable.
* :func:`force_error_final`, :func:`force_error_rms`: ``‖λ − λ_d‖`` at the end, and its RMS
  over the run [N]; differentiable.
* :func:`peak_torque`: ``max |τ|`` [N·m]; :func:`torque_variation`: ``Σ |τ_{k+1} − τ_k|``, the
  total variation of ``τ`` (chattering) [N·m]; differentiable.
* :func:`reaching_time`: the first sample time with ``|s1| ≤ tol`` (the sliding surface
  reached) [s].
"""

from __future__ import annotations

import jax.numpy as jnp


def _step(traj):
    target = traj.q_d[..., -1, 0]
    return target, target - traj.q[..., 0, 0]


def _last_exit_time(t, outside):
    """First time after which ``outside`` is false for good (``inf`` if the last sample is outside)."""
    n = outside.shape[-1]
    idx = jnp.arange(n)
    last = jnp.max(jnp.where(outside, idx, -1), axis=-1)
    settle = jnp.where(last < 0, t[..., 0], jnp.take_along_axis(t, jnp.minimum(last + 1, n - 1)[..., None], axis=-1)[..., 0])
    return jnp.where(last == n - 1, jnp.inf, settle)


def settling_time(traj, band: float = 0.02, around: str = "setpoint"):
    """Settling time into ``±band·|Δ|`` around the set-point or the final value [s]."""
    target, step = _step(traj)
    if around == "final":
        target = traj.q[..., -1, 0]
    elif around != "setpoint":
        raise ValueError(f"around={around!r}: choose 'setpoint' or 'final'")
    outside = jnp.abs(traj.q[..., :, 0] - target[..., None]) > band * jnp.abs(step)[..., None]
    return _last_exit_time(traj.t, outside)


def overshoot(traj):
    """Overshoot past the set-point as a fraction of the step (0 when none)."""
    target, step = _step(traj)
    past = (traj.q[..., :, 0] - target[..., None]) * jnp.sign(step)[..., None]
    return jnp.maximum(jnp.max(past, axis=-1), 0.0) / jnp.abs(step)


def steady_state_error(traj):
    """``|q(t_end) − q_d(t_end)|`` [rad]."""
    return jnp.abs(traj.q[..., -1, 0] - traj.q_d[..., -1, 0])


def force_error_final(traj):
    """``‖λ(t_end) − λ_d(t_end)‖`` [N]."""
    return jnp.linalg.norm(traj.lam[..., -1, :] - traj.lam_d[..., -1, :], axis=-1)


def force_error_rms(traj):
    """``sqrt(mean_t ‖λ − λ_d‖²)`` over the saved samples [N]."""
    return jnp.sqrt(jnp.mean(jnp.sum((traj.lam - traj.lam_d) ** 2, axis=-1), axis=-1))


def peak_torque(traj):
    """``max_t |τ|`` [N·m]."""
    return jnp.max(jnp.abs(traj.tau[..., 0]), axis=-1)


def torque_variation(traj):
    """Total variation ``Σ_k |τ_{k+1} − τ_k|`` of the saved torque [N·m] (chattering measure)."""
    return jnp.sum(jnp.abs(jnp.diff(traj.tau[..., 0], axis=-1)), axis=-1)


def reaching_time(traj, tol: float = 1e-2):
    """First sample time with ``|s1| ≤ tol`` [s] (``inf`` if never)."""
    inside = jnp.abs(traj.s1[..., 0]) <= tol
    n = inside.shape[-1]
    first = jnp.min(jnp.where(inside, jnp.arange(n), n), axis=-1)
    return jnp.where(first == n, jnp.inf, jnp.take_along_axis(traj.t, jnp.minimum(first, n - 1)[..., None], axis=-1)[..., 0])


def compute(traj) -> dict:
    """All metrics as a dict of arrays (works on a batch of trajectories too)."""
    return {
        "settling_time_2pct": settling_time(traj, 0.02),
        "settling_time_5pct": settling_time(traj, 0.05),
        "settling_time_2pct_final": settling_time(traj, 0.02, "final"),
        "settling_time_5pct_final": settling_time(traj, 0.05, "final"),
        "overshoot": overshoot(traj),
        "steady_state_error": steady_state_error(traj),
        "force_error_final": force_error_final(traj),
        "force_error_rms": force_error_rms(traj),
        "peak_torque": peak_torque(traj),
        "torque_variation": torque_variation(traj),
        "reaching_time": reaching_time(traj),
    }


def summary(traj) -> dict:
    """All metrics of one trajectory as a dict of floats (for JSON reports)."""
    return {k: float(v) for k, v in compute(traj).items()}
