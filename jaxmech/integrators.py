"""Fixed-step integrators as pure functions: ``step(f, t, x, dt) -> x_next``.

``x`` is a pair ``(q, q̇)`` of arrays and ``f(t, q, q̇) -> q̈`` the (closed-loop) reduced
dynamics.  All are explicit and jit/vmap/grad-safe; the rollout over time is a
``lax.scan`` in :mod:`jaxmech.simulate`.

* ``rk4``: classical fourth-order Runge–Kutta (default), global error ``O(dt⁴)``.
* ``euler``: explicit Euler, ``O(dt)``.
* ``semi_implicit_euler``: symplectic Euler (velocity first, then position), ``O(dt)``.
* ``heun``: Heun's second-order method (explicit trapezoid), ``O(dt²)``.
"""

from __future__ import annotations


def rk4(f, t, x, dt):
    q, v = x
    a1 = f(t, q, v)
    q2, v2 = q + 0.5 * dt * v, v + 0.5 * dt * a1
    a2 = f(t + 0.5 * dt, q2, v2)
    q3, v3 = q + 0.5 * dt * v2, v + 0.5 * dt * a2
    a3 = f(t + 0.5 * dt, q3, v3)
    q4, v4 = q + dt * v3, v + dt * a3
    a4 = f(t + dt, q4, v4)
    return (
        q + dt / 6.0 * (v + 2.0 * v2 + 2.0 * v3 + v4),
        v + dt / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4),
    )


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


INTEGRATORS = {"rk4": rk4, "euler": euler, "semi_implicit_euler": semi_implicit_euler, "heun": heun}
ORDER = {"rk4": 4, "euler": 1, "semi_implicit_euler": 1, "heun": 2}
