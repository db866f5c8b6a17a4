"""Fixed-step integrators as pure functions: ``step(f, t, x, dt) -> x_next``.

``x`` is a pair ``(q, q̇)`` of arrays and ``f(t, q, q̇) -> q̈`` the (closed-loop) reduced
dynamics.  All are explicit and jit/vmap/grad-safe; the rollout over time is a
``lax.scan`` in :mod:`jaxmech.simulate`.

* ``rk4``: classical fourth-order Runge–Kutta (default), global error ``O(dt⁴)``; ``rk4_scan`` the same
  with its stages in a ``lax.scan`` (compiles the right-hand side once; slower to run).
* ``euler``: explicit Euler, ``O(dt)``.
* ``semi_implicit_euler``: symplectic Euler (velocity first, then position), ``O(dt)``.
* ``heun``: Heun's second-order method (explicit trapezoid), ``O(dt²)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


_RK4_C = (0.0, 0.5, 0.5, 1.0)  # stage times; stage i starts from x + c_i dt k_{i-1}
_RK4_B = (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)


def rk4(f, t, x, dt):
    """Classical RK4, its four stages written out (``f`` traced four times).

    Measured against :func:`rk4_scan` (slider-crank, B = 1,024, 2 host devices, the fused right-hand side
    of :mod:`jaxmech.simulate`): about 2× the throughput, because XLA then fuses the stages' bookkeeping
    into the right-hand side's kernels and runs no loop per stage.
    """
    q, v = x
    kq, kv = jnp.zeros_like(q), jnp.zeros_like(v)
    sq, sv = jnp.zeros_like(q), jnp.zeros_like(v)
    for c, b in zip(_RK4_C, _RK4_B):
        qs, vs = q + c * dt * kq, v + c * dt * kv
        a = f(t + c * dt, qs, vs)
        kq, kv, sq, sv = vs, a, sq + b * vs, sv + b * a
    return q + dt * sq, v + dt * sv


def rk4_scan(f, t, x, dt):
    """Classical RK4 with the four stages in a ``lax.scan``, so that ``f`` is traced and compiled once."""
    q, v = x
    dtype = q.dtype
    coeffs = (jnp.asarray(_RK4_C, dtype), jnp.asarray(_RK4_B, dtype))

    def stage(carry, cb):
        kq, kv, sq, sv = carry
        c, b = cb
        qs, vs = q + c * dt * kq, v + c * dt * kv
        a = f(t + c * dt, qs, vs)
        return (vs, a, sq + b * vs, sv + b * a), None

    zero = jnp.zeros_like(q)
    (_, _, sq, sv), _ = jax.lax.scan(stage, (zero, zero, zero, jnp.zeros_like(v)), coeffs)
    return q + dt * sq, v + dt * sv


def euler(f, t, x, dt):
    q, v = x
    return q + dt * v, v + dt * f(t, q, v)


def semi_implicit_euler(f, t, x, dt):
    q, v = x
    v_next = v + dt * f(t, q, v)
    return q + dt * v_next, v_next


def heun(f, t, x, dt):
    q, v = x
    a1 = f(t, q, v)
    qp, vp = q + dt * v, v + dt * a1
    a2 = f(t + dt, qp, vp)
    return q + 0.5 * dt * (v + vp), v + 0.5 * dt * (a1 + a2)


INTEGRATORS = {"rk4": rk4, "rk4_scan": rk4_scan, "euler": euler, "semi_implicit_euler": semi_implicit_euler,
               "heun": heun}
ORDER = {"rk4": 4, "rk4_scan": 4, "euler": 1, "semi_implicit_euler": 1, "heun": 2}
