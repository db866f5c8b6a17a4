"""An independent oracle: Lagrange's equations derived symbolically with sympy from the
mechanisms' positions (written here again, not imported), against the engine."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import sympy as sp

import jaxmech as jm


def _lagrange(positions, masses, inertias, angles, Q, Qd, g):
    """Full M(Q) and bias h(Q, Q̇) = N_C Q̇ + N_G from T and V by sympy."""
    T = 0
    V = 0
    for (x, y), m, I, a in zip(positions, masses, inertias, angles):
        vx = sum(sp.diff(x, Qi) * Qdi for Qi, Qdi in zip(Q, Qd))
        vy = sum(sp.diff(y, Qi) * Qdi for Qi, Qdi in zip(Q, Qd))
        w = sum(sp.diff(a, Qi) * Qdi for Qi, Qdi in zip(Q, Qd))
        T += sp.Rational(1, 2) * m * (vx**2 + vy**2) + sp.Rational(1, 2) * I * w**2
        V += m * g * y
    M = sp.hessian(T, Qd)
    # d/dt(∂T/∂Q̇) − ∂T/∂Q + ∂V/∂Q with Q̈ = 0
    h = sp.Matrix([
        sum(sp.diff(sp.diff(T, Qdk), Qi) * Qdi for Qi, Qdi in zip(Q, Qd)) - sp.diff(T, Qk) + sp.diff(V, Qk)
        for Qk, Qdk in zip(Q, Qd)
    ])
    return M, h, T, V


def _reduced(T, V, Q, Qd, dep, q, qd):
    """One-DOF reduced equation: A(q) q̈ + ½A'(q) q̇² + V'(q) = τ, by substituting p = σ(q)."""
    subs = {Qi: e for Qi, e in zip(Q, dep)}
    subs_d = {Qdi: sp.diff(e, q) * qd for Qdi, e in zip(Qd, dep)}
    Tr = T.subs(subs_d).subs(subs)
    Vr = V.subs(subs)
    A = sp.diff(Tr, qd, 2)
    return A, sp.diff(A, q) * qd**2 / 2 + sp.diff(Vr, q)


def slider_crank_oracle(p):
    phi, th, dphi, dth = sp.symbols("phi theta dphi dtheta")
    r, l, m1, m2, mB, g = (sp.Float(p[k], 30) for k in ("r", "l", "m1", "m2", "mB", "g"))
    positions = [(0 * th, 0 * th), (r * sp.cos(th) + l / 2 * sp.cos(phi), l / 2 * sp.sin(phi)),
                 (r * sp.cos(th) + l * sp.cos(phi), 0 * th)]
    M, h, T, V = _lagrange(positions, [m1, m2, mB], [m1 * r**2 / 2, m2 * l**2 / 12, 0], [th, -phi, 0 * th],
                           [phi, th], [dphi, dth], g)
    A, bias = _reduced(T, V, [phi, th], [dphi, dth], [sp.asin(r * sp.sin(th) / l), th], th, dth)
    return (phi, th, dphi, dth), M, h, A, bias


def toggle_oracle(p):
    t5, t2, t1, d5, d2, d1 = sp.symbols("t5 t2 t1 d5 d2 d1")
    r1, r2, r3, r4, r5, f, hh = (sp.Float(p[k], 30) for k in ("r1", "r2", "r3", "r4", "r5", "f", "h"))
    m2, m3, m5, mB, mC = (sp.Float(p[k], 30) for k in ("m2", "m3", "m5", "mB", "mC"))
    ph = sp.acos((r1**2 + r4**2 - r2**2) / (2 * r1 * r4))
    z = 0 * t1
    positions = [
        (z, z),
        (r1 * sp.cos(t1) + r3 / 2 * sp.cos(t2), f - r3 / 2 * sp.sin(t2)),
        (r1 * sp.cos(t1) + r3 * sp.cos(t2), f + z),
        (r4 * sp.cos(t1 + ph) + r5 / 2 * sp.cos(t5), hh + f - r5 / 2 * sp.sin(t5)),
        (r4 * sp.cos(t1 + ph) + r5 * sp.cos(t5), hh + f + z),
    ]
    ht = r1 * r4 * sp.sin(ph) / r2
    M, h, T, V = _lagrange(positions, [m2, m3, mB, m5, mC], [m2 * ht**2 / 2, m3 * r3**2 / 12, 0, m5 * r5**2 / 12, 0],
                           [t1, t2, z, t5, z], [t5, t2, t1], [d5, d2, d1], 0)
    dep = [sp.asin((hh + f - r4 * sp.sin(t1 + ph)) / r5), sp.asin((f - r1 * sp.sin(t1)) / r3), t1]
    A, bias = _reduced(T, V, [t5, t2, t1], [d5, d2, d1], dep, t1, d1)
    return (t5, t2, t1, d5, d2, d1), M, h, A, bias


@pytest.mark.parametrize("name,oracle", [("slider_crank", slider_crank_oracle), ("toggle", toggle_oracle)])
def test_engine_matches_sympy_lagrange(name, oracle, rng):
    mech = jm.mechanism(name)
    syms, M, h, A, bias = oracle({k: float(v) for k, v in mech.params.items()})
    n = mech.n
    Q, Qd = syms[:n], syms[n:]
    M_f = sp.lambdify([*Q, *Qd], M, "numpy")
    h_f = sp.lambdify([*Q, *Qd], h, "numpy")
    A_f = sp.lambdify([Q[-1], Qd[-1]], A, "numpy")
    b_f = sp.lambdify([Q[-1], Qd[-1]], bias, "numpy")

    @jax.jit
    def engine(Qv, Qdv, q, qd, tau):
        U = jnp.zeros(n).at[-1].set(tau)
        h_e = jm.coriolis_matrix(mech, Qv, Qdv) @ Qdv + jm.gravity_vector(mech, Qv)
        return jm.mass_matrix(mech, Qv), h_e, jm.reduced_inertia(mech, q)[0, 0], jm.forward_dynamics(mech, q, qd, U)[0]

    for _ in range(24):
        Qv = rng.uniform(-np.pi, np.pi, n)
        Qdv = rng.normal(size=n)
        q = rng.uniform(0, 2 * np.pi, 1)
        qd = rng.normal(scale=3.0, size=1)
        tau = rng.normal()
        M_e, h_e, A_e, qdd_e = engine(Qv, Qdv, q, qd, tau)
        np.testing.assert_allclose(M_e, np.array(M_f(*Qv, *Qdv), float), rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(h_e, np.array(h_f(*Qv, *Qdv), float).ravel(), rtol=1e-10, atol=1e-12)
        A_o = float(A_f(q[0], qd[0]))
        qdd_o = (tau - float(b_f(q[0], qd[0]))) / A_o
        np.testing.assert_allclose(A_e, A_o, rtol=1e-10)
        np.testing.assert_allclose(qdd_e, qdd_o, rtol=1e-10, atol=1e-10)
