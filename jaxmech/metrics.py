"""Performance metrics of a :class:`~jaxmech.simulate.Trajectory`, for any number of independent coordinates.

All are ``jnp`` expressions of the saved samples, so they ``vmap`` over batches of
trajectories and (where noted) are differentiable.  Let ``e_i(t) = q_i(t) − q_d,i(t_end)`` for each
independent coordinate ``i``, ``Δ_i = q_d,i(t_end) − q_i(0)`` its step and ``‖Δ‖_∞ = max_i |Δ_i|`` the
largest step.  With several coordinates (the five-bar's θ1, θ2) every metric takes the worst coordinate:
the error is ``max_i |e_i|`` normalised by ``‖Δ‖_∞`` (so a coordinate that does not move still counts,
and with one coordinate every definition is the scalar one).

* :func:`settling_time`: the first sample time after which ``max_i |q_i − target_i| ≤ band·‖Δ‖_∞``
  for all later samples; ``target`` is the set-point (``around="setpoint"``) or the final value
  (``"final"``).  ``inf`` if the last sample is outside.  Piecewise constant (not
  differentiable; :mod:`tuning` has smooth surrogates).
* :func:`overshoot`: ``max(0, max_{t,i} (q_i − q_d,i(t_end))·sgn Δ_i) / ‖Δ‖_∞`` [fraction]; differentiable.
* :func:`steady_state_error`: ``max_i |q_i(t_end) − q_d,i(t_end)|`` [rad]; differentiable.
* :func:`force_error_final`, :func:`force_error_rms`: ``‖λ − λ_d‖`` at the end, and its RMS
  over the run [N]; differentiable.
* :func:`peak_torque`: ``max_{t,i} |τ_i|`` [N·m]; :func:`torque_variation`: ``Σ_i Σ_k |τ_i,k+1 − τ_i,k|``, the
  total variation of ``τ`` summed over the actuators (chattering) [N·m]; differentiable.
* :func:`reaching_time`: the first sample time with ``max_i |s1_i| ≤ tol`` (the sliding surface
  reached) [s].
* :func:`tracking_error`: ``max_{t,i} |q_i(t) − q_d,i(t)|`` over the second half of the run [rad]: how closely a
  moving reference (``periodic``) is followed once the start's transient has passed, which settling and
  overshoot (defined against the reference's final value) do not describe; differentiable.  Not in
  :func:`compute` (the set-point studies' figures); ``jaxmech simulate --reference periodic`` reports it.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from .simulate import quick_compiler_options


def _step(traj):
    """``(target (…, k), Δ (…, k), ‖Δ‖_∞ (…,))``."""
    target = traj.q_d[..., -1, :]
    step = target - traj.q[..., 0, :]
    return target, step, jnp.max(jnp.abs(step), axis=-1)


def _last_exit_time(t, outside):
    """First time after which ``outside`` is false for good (``inf`` if the last sample is outside)."""
    n = outside.shape[-1]
    idx = jnp.arange(n)
    last = jnp.max(jnp.where(outside, idx, -1), axis=-1)
    settle = jnp.where(last < 0, t[..., 0], jnp.take_along_axis(t, jnp.minimum(last + 1, n - 1)[..., None], axis=-1)[..., 0])
    return jnp.where(last == n - 1, jnp.inf, settle)


def settling_time(traj, band: float = 0.02, around: str = "setpoint"):
    """Settling time into ``max_i |q_i − target_i| ≤ band·‖Δ‖_∞`` around the set-point or the final value [s]."""
    target, _, scale = _step(traj)
    if around == "final":
        target = traj.q[..., -1, :]
    elif around != "setpoint":
        raise ValueError(f"around={around!r}: choose 'setpoint' or 'final'")
    error = jnp.max(jnp.abs(traj.q - target[..., None, :]), axis=-1)
    return _last_exit_time(traj.t, error > band * scale[..., None])


def overshoot(traj):
    """Overshoot past the set-point as a fraction of the largest step (0 when none), worst coordinate."""
    target, step, scale = _step(traj)
    past = (traj.q - target[..., None, :]) * jnp.sign(step)[..., None, :]
    return jnp.maximum(jnp.max(past, axis=(-2, -1)), 0.0) / scale


def steady_state_error(traj):
    """``max_i |q_i(t_end) − q_d,i(t_end)|`` [rad]."""
    return jnp.max(jnp.abs(traj.q[..., -1, :] - traj.q_d[..., -1, :]), axis=-1)


def force_error_final(traj):
    """``‖λ(t_end) − λ_d(t_end)‖`` [N]."""
    return jnp.linalg.norm(traj.lam[..., -1, :] - traj.lam_d[..., -1, :], axis=-1)


def force_error_rms(traj):
    """``sqrt(mean_t ‖λ − λ_d‖²)`` over the saved samples [N]."""
    return jnp.sqrt(jnp.mean(jnp.sum((traj.lam - traj.lam_d) ** 2, axis=-1), axis=-1))


def peak_torque(traj):
    """``max_t |τ|`` [N·m]."""
    return jnp.max(jnp.abs(traj.tau), axis=(-2, -1))


def torque_variation(traj):
    """Total variation ``Σ_i Σ_k |τ_i,k+1 − τ_i,k|`` of the saved torques [N·m] (chattering measure)."""
    return jnp.sum(jnp.abs(jnp.diff(traj.tau, axis=-2)), axis=(-2, -1))


def reaching_time(traj, tol: float = 1e-2):
    """First sample time with ``max_i |s1_i| ≤ tol`` [s] (``inf`` if never)."""
    inside = jnp.max(jnp.abs(traj.s1), axis=-1) <= tol
    n = inside.shape[-1]
    first = jnp.min(jnp.where(inside, jnp.arange(n), n), axis=-1)
    return jnp.where(first == n, jnp.inf, jnp.take_along_axis(traj.t, jnp.minimum(first, n - 1)[..., None], axis=-1)[..., 0])


def tracking_error(traj, after: float = 0.5):
    """``max_i |q_i(t) − q_d,i(t)|`` over the samples with ``t ≥ after·t_end`` [rad] (the second half of the run)."""
    late = traj.t >= after * traj.t[..., -1:]
    error = jnp.max(jnp.abs(traj.q - traj.q_d), axis=-1)
    return jnp.max(jnp.where(late, error, 0.0), axis=-1)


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
    """All metrics of one trajectory as a dict of floats (for JSON reports).

    One compiled program (XLA's quick options: it runs once, on a few hundred samples): op by op, a trajectory's first
    summary compiled some hundred one-operation programs (1.4 s for a slider-crank run against 0.2 s; the same values)."""
    return {k: float(v) for k, v in _compute_compiled()(traj).items()}


@functools.cache
def _compute_compiled():
    return jax.jit(compute, compiler_options=quick_compiler_options())
