"""What a user would otherwise write: the slider-crank closed loop by hand, in numpy, scipy and JAX.

The model is the paper's Eq. (27) with the sign fixed (docs/paper-errata.md, item 1), ``L`` and
``L̇`` from Eqs. (34)-(35), and the SMC law of Eq. (15) with the Slotine–Li regressor and
``sat`` switching — the same closed loop jaxmech simulates (the force loop does not move it).
The formulas are written once (:func:`closed_loop`); the numpy, scipy and JAX baselines
differ only in how they evaluate the trigonometry and step the batch.
"""

from __future__ import annotations

import numpy as np
from scipy.integrate import solve_ivp

P = {"m1": 3.64, "m2": 1.18, "mB": 1.8, "r": 0.1, "l": 0.305, "g": 9.81}


def closed_loop(st, ct, sp, cp, dtheta, e, Lam, eps, m2, clip):
    """``θ̈`` from ``sin θ, cos θ, sin φ, cos φ``, the rate and the error ``θ − θ_d``; any array module's arrays."""
    m1, mB, r, l, g = P["m1"], P["mB"], P["r"], P["l"], P["g"]
    L1 = r * ct / (l * cp)
    dphi = L1 * dtheta
    Ld1 = (r * l * dphi * sp * ct - r * l * dtheta * cp * st) / (l**2 * cp**2)
    A_ = m2 * l**2 / 3 + mB * l**2 * sp**2
    E_ = (0.5 * m2 + mB) * r * l * st * sp
    B_ = 0.5 * m1 * r**2 + (m2 + mB) * r**2 * st**2
    K1 = mB * l**2 * dphi * sp * cp
    K2 = (0.5 * m2 + mB) * r * l * dtheta * ct * sp
    K3 = 0.5 * m2 * g * l * cp
    P1 = (0.5 * m2 + mB) * r * l * dphi * st * cp
    P2 = (m2 + mB) * r**2 * dtheta * st * ct
    # N1 = M L̇ + N_C L (columns: one dof)
    N1_0 = A_ * Ld1 + K1 * L1 + K2
    N1_1 = E_ * Ld1 + P1 * L1 + P2
    ed = dtheta
    s1 = ed + Lam * e
    v, a = -Lam * e, -Lam * ed
    Y0 = (A_ * L1 + E_) * a + N1_0 * v + K3
    Y1 = (E_ * L1 + B_) * a + N1_1 * v
    sigma = s1 * (L1 * Y0 + Y1)
    phi_sw = -clip(sigma / eps, -1.0, 1.0)
    U0 = Y0 * phi_sw - L1 * s1
    U1 = Y1 * phi_sw - s1
    Ared = L1 * (A_ * L1 + E_) + (E_ * L1 + B_)
    bias0 = N1_0 * dtheta + K3
    bias1 = N1_1 * dtheta
    return (L1 * (U0 - bias0) + (U1 - bias1)) / Ared


def rhs(theta, dtheta, theta_d, Lam, eps, m2):
    """``θ̈`` of the closed loop in numpy, vectorised over any array shape."""
    phi = np.arcsin(P["r"] * np.sin(theta) / P["l"])
    return closed_loop(np.sin(theta), np.cos(theta), np.sin(phi), np.cos(phi), dtheta, theta - theta_d, Lam, eps, m2,
                       np.clip)


def numpy_rk4(theta0, theta_d, Lam, eps, m2, t_final, dt):
    """Fixed-step RK4 vectorised over the batch (the arrays' shape); returns θ(t_final)."""
    th = np.array(theta0, dtype=float)
    w = np.zeros_like(th)
    for _ in range(round(t_final / dt)):
        a1 = rhs(th, w, theta_d, Lam, eps, m2)
        q2, w2 = th + 0.5 * dt * w, w + 0.5 * dt * a1
        a2 = rhs(q2, w2, theta_d, Lam, eps, m2)
        q3, w3 = th + 0.5 * dt * w2, w + 0.5 * dt * a2
        a3 = rhs(q3, w3, theta_d, Lam, eps, m2)
        q4, w4 = th + dt * w3, w + dt * a3
        a4 = rhs(q4, w4, theta_d, Lam, eps, m2)
        th = th + dt / 6 * (w + 2 * w2 + 2 * w3 + w4)
        w = w + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)
    return th


def scipy_loop(theta0, theta_d, Lam, eps, m2, t_final, rtol=1e-8, atol=1e-10):
    """``solve_ivp`` (RK45) sample by sample in a Python loop; returns θ(t_final) per sample."""
    out = []
    for th0, m in zip(np.ravel(theta0), np.ravel(m2)):
        sol = solve_ivp(lambda t, x: [x[1], rhs(x[0], x[1], theta_d, Lam, eps, m)], (0.0, t_final), [th0, 0.0],
                        rtol=rtol, atol=atol)
        out.append(sol.y[0, -1])
    return np.array(out)


def sharded(f, devices, compiler_options=None):
    """``(jit(f) sharded over devices on its leading axis, the input sharding)``: ``shard_map`` over 2+ devices."""
    import jax
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as Spec

    if len(devices) > 1:
        mesh = Mesh(np.array(devices), ("b",))
        f = jax.shard_map(f, mesh=mesh, in_specs=Spec("b"), out_specs=Spec("b"), check_vma=False)
        sharding = NamedSharding(mesh, Spec("b"))
    else:
        sharding = jax.sharding.SingleDeviceSharding(devices[0])
    return jax.jit(f, compiler_options=compiler_options), sharding


def jax_closed_form(devices, t_final, dt, theta0=4.712, theta_d=5.76, Lam=5.0, eps=0.05, vector_width=512, dtype=None):
    """The same closed loop in JAX, compiled the fastest way found: a batch of rod masses ``m2 -> θ(t_final)``.

    ``sin θ``, ``cos θ`` from :mod:`jaxmech.trig` (vectorisable polynomials, materialised once behind
    ``optimization_barrier``), ``sin φ = r sin θ / l`` and ``cos φ = √(1 − sin²φ)`` from the constraint
    (no ``asin``), RK4 stages unrolled inside a ``lax.scan`` over steps, ``vmap`` over the batch,
    ``shard_map`` over ``devices`` and the XLA CPU vector width set to ``vector_width`` bits.
    """
    import jax
    import jax.numpy as jnp

    from jaxmech import trig

    dtype = dtype or jnp.float64
    steps = round(t_final / dt)
    r, l = P["r"], P["l"]

    def accel(th, w, m2):
        st, ct = jax.lax.optimization_barrier((trig.sin(th), trig.cos(th)))
        sp = (r / l) * st
        cp = jnp.sqrt(1.0 - sp * sp)
        return closed_loop(st, ct, sp, cp, w, th - theta_d, Lam, eps, m2, jnp.clip)

    def one(m2):
        def step(x, _):
            th, w = x
            a1 = accel(th, w, m2)
            q2, w2 = th + 0.5 * dt * w, w + 0.5 * dt * a1
            a2 = accel(q2, w2, m2)
            q3, w3 = th + 0.5 * dt * w2, w + 0.5 * dt * a2
            a3 = accel(q3, w3, m2)
            q4, w4 = th + dt * w3, w + dt * a3
            a4 = accel(q4, w4, m2)
            return (th + dt / 6 * (w + 2 * w2 + 2 * w3 + w4), w + dt / 6 * (a1 + 2 * a2 + 2 * a3 + a4)), None

        x0 = (jnp.asarray(theta0, dtype), jnp.zeros((), dtype))
        return jax.lax.scan(step, x0, None, length=steps)[0][0]

    options = {"xla_cpu_prefer_vector_width": vector_width} if vector_width else None
    return sharded(jax.vmap(one), devices, options)[0]
