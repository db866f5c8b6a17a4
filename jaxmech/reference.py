"""References ``q_d(t)`` (with ``q̇_d``, ``q̈_d``) and ``λ_d(t)`` for the controller (paper §3.1).

A :class:`Reference` is a pytree (its kind static), so batches of references ``vmap``.

* :func:`setpoint`: constant ``q_d`` — the paper's simulations.
* :func:`quintic`: smooth point-to-point move from ``q_start`` to ``q_end`` in ``duration``
  seconds with zero velocity and acceleration at both ends, then held.
* :func:`periodic`: ``q_d = q_center + amplitude sin(2π t / period)``.
* :func:`spline`: a move ``q_start → q_end`` shaped by knots:
  ``q_d = q_start + (q_end − q_start) s(t)`` with ``s`` the uniform cubic B-spline of
  :mod:`jaxmech.schedule` over ``[0, duration]`` whose coefficients are
  ``[0, 0, 0, p_1, …, p_m, 1, 1, 1]`` (``p`` = ``points``, fractions of the move), then held.
  The three zeros and ones make ``s``, ``ṡ`` and ``s̈`` zero at the start and ``s = 1``,
  ``ṡ = s̈ = 0`` at the end; ``q̈_d`` is continuous.  Increasing ``points`` give a monotone
  move (a B-spline with monotone coefficients is monotone).

* :func:`trajectory`: ``q_d = path(t)`` for any traceable function ``path`` (e.g. the joint path of an
  end-effector path through a mechanism's inverse kinematics, :func:`jaxmech.mechanisms.five_bar.joint_path`);
  ``q̇_d`` and ``q̈_d`` by forward-mode differentiation.  The function is static (part of the
  reference's kind), so it cannot be batched or written to JSON.

``λ_d(t) = lambda_d + lambda_amplitude sin(2π t / lambda_period)`` (constant by default) [N].
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from .schedule import spline as _bspline

KINDS = ("setpoint", "quintic", "periodic", "spline", "trajectory")


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["q_start", "q_end", "duration", "amplitude", "period", "lambda_d", "lambda_amplitude", "lambda_period",
                 "points"],
    meta_fields=["kind", "path"],
)
@dataclass(frozen=True)
class Reference:
    """A desired motion and multiplier.  Build it with :func:`setpoint`, :func:`quintic`, :func:`periodic`, :func:`spline`."""

    kind: str
    q_start: jax.Array
    q_end: jax.Array
    duration: jax.Array
    amplitude: jax.Array
    period: jax.Array
    lambda_d: jax.Array
    lambda_amplitude: jax.Array
    lambda_period: jax.Array
    points: jax.Array  # the spline's interior control points (empty for the other kinds)
    path: object = None  # "trajectory": the function t -> q_d(t) (static; compared by identity)


def _ref(kind, q_start, q_end, duration=1.0, amplitude=0.0, period=1.0, lambda_d=0.0, lambda_amplitude=0.0, lambda_period=1.0,
         points=()):
    dtype = jnp.result_type(float)
    values = (q_start, q_end, duration, amplitude, period, lambda_d, lambda_amplitude, lambda_period, points)
    if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(values)):
        f = lambda x: jnp.atleast_1d(jnp.asarray(x, dtype=dtype))  # noqa: E731
        g = lambda x: f(x)[0]  # noqa: E731
        flat = jnp.asarray(points, dtype=dtype).reshape(-1)
    else:  # concrete numbers: shaped by numpy and placed as they are (no one-operation XLA programs to compile)
        names = ("q_start", "q_end", "duration", "amplitude", "period", "lambda_d", "lambda_amplitude", "lambda_period",
                 "points")
        for name, x in zip(names, values):
            if not np.all(np.isfinite(v := np.asarray(x, dtype=dtype))):
                raise ValueError(f"{kind} reference: {name}={v.tolist()} is not finite")
        f = lambda x: jax.device_put(np.atleast_1d(np.asarray(x, dtype=dtype)))  # noqa: E731
        g = lambda x: jax.device_put(np.atleast_1d(np.asarray(x, dtype=dtype))[0])  # noqa: E731
        flat = jax.device_put(np.asarray(points, dtype=dtype).reshape(-1))
    return Reference(kind, f(q_start), f(q_end), g(duration), f(amplitude), g(period), f(lambda_d),
                     f(lambda_amplitude), g(lambda_period), flat)


def setpoint(q_d, lambda_d=0.0, lambda_amplitude=0.0, lambda_period=1.0) -> Reference:
    """Constant set-point ``q_d`` [rad] and desired multiplier ``λ_d`` [N] (a scalar or one per constraint)."""
    return _ref("setpoint", q_d, q_d, lambda_d=lambda_d, lambda_amplitude=lambda_amplitude, lambda_period=lambda_period)


def quintic(q_start, q_end, duration, lambda_d=0.0, lambda_amplitude=0.0, lambda_period=1.0) -> Reference:
    """Minimum-jerk move ``q_start → q_end`` [rad] over ``duration`` [s], then held."""
    return _ref("quintic", q_start, q_end, duration, lambda_d=lambda_d, lambda_amplitude=lambda_amplitude,
                lambda_period=lambda_period)


def periodic(q_center, amplitude, period, lambda_d=0.0, lambda_amplitude=0.0, lambda_period=1.0) -> Reference:
    """``q_d = q_center + amplitude sin(2πt/period)`` [rad, rad, s]."""
    return _ref("periodic", q_center, q_center, amplitude=amplitude, period=period, lambda_d=lambda_d,
                lambda_amplitude=lambda_amplitude, lambda_period=lambda_period)


def spline(q_start, q_end, duration, points, lambda_d=0.0, lambda_amplitude=0.0, lambda_period=1.0) -> Reference:
    """A move ``q_start → q_end`` [rad] over ``duration`` [s] shaped by the control points ``points`` (fractions of the move)."""
    return _ref("spline", q_start, q_end, duration, lambda_d=lambda_d, lambda_amplitude=lambda_amplitude,
                lambda_period=lambda_period, points=points)


def trajectory(path, duration, lambda_d=0.0, lambda_amplitude=0.0, lambda_period=1.0) -> Reference:
    """``q_d(t) = path(t)`` [rad] for a traceable ``path``; ``q_start = path(0)``, ``q_end = path(duration)`` [s] (what
    the step check and the metrics read as the move's start and end)."""
    if not callable(path):
        raise ValueError(f"trajectory: path={path!r} must be a function of t [s] returning q_d [rad]")
    ref = _ref("trajectory", path(0.0), path(float(duration)), duration, lambda_d=lambda_d,
               lambda_amplitude=lambda_amplitude, lambda_period=lambda_period)
    return Reference(**{**{f: getattr(ref, f) for f in ref.__dataclass_fields__}, "path": path})


def evaluate(ref: Reference, t):
    """``(q_d, q̇_d, q̈_d, λ_d)`` at time ``t`` [s]."""
    w_l = 2.0 * jnp.pi / ref.lambda_period
    lam_d = ref.lambda_d + ref.lambda_amplitude * jnp.sin(w_l * t)
    if ref.kind == "setpoint":
        zero = jnp.zeros_like(ref.q_end)
        return ref.q_end, zero, zero, lam_d
    if ref.kind == "quintic":
        T = ref.duration
        s = jnp.clip(t / T, 0.0, 1.0)
        inside = (t < T).astype(ref.q_end.dtype)
        h = 10 * s**3 - 15 * s**4 + 6 * s**5
        dh = (30 * s**2 - 60 * s**3 + 30 * s**4) / T * inside
        ddh = (60 * s - 180 * s**2 + 120 * s**3) / T**2 * inside
        delta = ref.q_end - ref.q_start
        return ref.q_start + delta * h, delta * dh, delta * ddh, lam_d
    if ref.kind == "spline":
        pad = jnp.zeros((3,), ref.points.dtype)
        c = jnp.concatenate([pad, ref.points, pad + 1.0])
        h, dh, ddh = _bspline(c, 0.0, ref.duration, t)
        delta = ref.q_end - ref.q_start
        return ref.q_start + delta * h, delta * dh, delta * ddh, lam_d
    if ref.kind == "periodic":
        w = 2.0 * jnp.pi / ref.period
        return (ref.q_end + ref.amplitude * jnp.sin(w * t), ref.amplitude * w * jnp.cos(w * t),
                -ref.amplitude * w**2 * jnp.sin(w * t), lam_d)
    if ref.kind == "trajectory":
        t = jnp.asarray(t, ref.q_end.dtype)
        velocity = lambda t_: jax.jvp(ref.path, (t_,), (jnp.ones_like(t_),))  # noqa: E731
        (q, qd), (_, qdd) = jax.jvp(velocity, (t,), (jnp.ones_like(t),))
        return q, qd, qdd, lam_d
    raise ValueError(f"unknown reference kind {ref.kind!r}: choose one of {', '.join(KINDS)}")
