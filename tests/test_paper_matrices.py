"""The autodiff model against the paper's printed matrices, Eqs. (27), (34)-(35), (38),
(43)-(44), (46), (52)-(53), with the overall sign fixed (docs/paper-errata.md, item 1)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm

from conftest import random_states

N_STATES = 128


def printed_slider_crank(Q, Qd, p):
    """Eq. (27) exactly as printed (the leading minus signs kept)."""
    phi, th = Q
    dphi, dth = Qd
    m1, m2, mB, r, l, g = (p[k] for k in ("m1", "m2", "mB", "r", "l", "g"))
    A = -(1 / 3) * m2 * l**2 - mB * l**2 * np.sin(phi) ** 2
    E = -(0.5 * m2 + mB) * r * l * np.sin(th) * np.sin(phi)
    B = -0.5 * m1 * r**2 - (m2 + mB) * r**2 * np.sin(th) ** 2
    K1 = -mB * l**2 * dphi * np.sin(phi) * np.cos(phi)
    K2 = -(0.5 * m2 + mB) * r * l * dth * np.cos(th) * np.sin(phi)
    K3 = -0.5 * m2 * g * l * np.cos(phi)
    P1 = -(0.5 * m2 + mB) * r * l * dphi * np.sin(th) * np.cos(phi)
    P2 = -(m2 + mB) * r**2 * dth * np.sin(th) * np.cos(th)
    P3 = 0.0
    M = np.array([[A, E], [E, B]])
    Nc = np.array([[K1, K2], [P1, P2]])
    NG = np.array([K3, P3])
    QA_per_force = np.array([l * np.sin(phi), r * np.sin(th)])  # times (F_B + F_E)
    return M, Nc, NG, QA_per_force


def printed_quick_return(Q, Qd, p):
    """Eq. (38) as printed."""
    phi, beta, th = Q
    dphi, dbeta, _ = Qd
    L, S, R = p["L"], p["S"], p["R"]
    m1, m2, m3, mC = p["m1"], p["m2"], p["m3"], p["mC"]
    A1 = -(1 / 3) * m1 * L**2 - (m2 + mC) * L**2 * np.cos(phi) ** 2
    G1 = -(0.5 * m2 + mC) * S * L * np.sin(beta) * np.cos(phi)
    H1 = G1
    B1 = -((1 / 3) * m2 + mC * np.sin(beta) ** 2) * S**2
    CC = -(1 / 3) * m3 * R**2
    P1 = (m2 + mC) * L**2 * dphi * np.cos(phi) * np.sin(phi)
    T1 = -(0.5 * m2 + mC) * S * L * dbeta * np.cos(beta) * np.cos(phi)
    Y1 = (0.5 * m2 + mC) * S * L * dphi * np.sin(beta) * np.sin(phi)
    R1 = -mC * S**2 * dbeta * np.sin(beta) * np.cos(beta)
    M = np.array([[A1, G1, 0], [H1, B1, 0], [0, 0, CC]])
    Nc = np.array([[P1, T1, 0], [Y1, R1, 0], [0, 0, 0]])
    QA_per_force = np.array([L * np.cos(phi), S * np.sin(beta), 0.0])  # times P
    return M, Nc, np.zeros(3), QA_per_force


def printed_toggle(Q, Qd, p):
    """Eq. (46) as printed; Q^A per unit force on B and per unit force on C."""
    t5, t2, t1 = Q
    d5, d2, d1 = Qd
    r1, r2, r3, r4, r5 = (p[k] for k in ("r1", "r2", "r3", "r4", "r5"))
    m2, m3, m5, mB, mC = (p[k] for k in ("m2", "m3", "m5", "mB", "mC"))
    ph = np.arccos((r1**2 + r4**2 - r2**2) / (2 * r1 * r4))
    s1p, c1p = np.sin(t1 + ph), np.cos(t1 + ph)
    A = -0.5 * ((2 / 3) * m5 + 2 * mC * np.sin(t5) ** 2) * r5**2
    B = -0.5 * ((2 / 3) * m3 + 2 * mB * np.sin(t2) ** 2) * r3**2
    Cw = -0.5 * (m2 * r1**2 * r4**2 / r2**2 * np.sin(ph) ** 2 + 2 * (m3 + mB) * r1**2 * np.sin(t1) ** 2
                 + 2 * (m5 + mC) * r4**2 * s1p**2)
    E = -0.5 * (2 * mC + m5) * r4 * r5 * s1p * np.sin(t5)
    H = -0.5 * (2 * mB + m3) * r1 * r3 * np.sin(t1) * np.sin(t2)
    Qw = -0.5 * (m3 + 2 * mB) * r1 * r3 * np.sin(t1) * np.cos(t2) * d2
    I = -0.5 * (2 * mC * r5**2 * np.sin(t5) * np.cos(t5)) * d5
    J = -0.5 * (m5 + 2 * mC) * r4 * r5 * c1p * np.sin(t5) * d1
    Kw = -0.5 * (2 * mB * r3**2 * np.sin(t2) * np.cos(t2)) * d2
    Lw = -0.5 * (m3 + 2 * mB) * r1 * r3 * np.cos(t1) * np.sin(t2) * d1
    Pw = -0.5 * (m5 + 2 * mC) * r4 * r5 * s1p * np.cos(t5) * d5
    Rw = -0.5 * (2 * (m3 + mB) * r1**2 * np.sin(t1) * np.cos(t1) + 2 * (m5 + mC) * r4**2 * s1p * c1p) * d1
    M = np.array([[A, 0, E], [0, B, H], [E, H, Cw]])
    Nc = np.array([[I, 0, J], [0, Kw, Lw], [Pw, Qw, Rw]])
    QA_B = np.array([0.0, r3 * np.sin(t2), r1 * np.sin(t1)])
    QA_C = np.array([r5 * np.sin(t5), 0.0, r4 * s1p])
    return M, Nc, np.zeros(3), np.stack([QA_B, QA_C])


PRINTED = {"slider_crank": printed_slider_crank, "quick_return": printed_quick_return, "toggle": printed_toggle}


def _close(a, b, rtol=1e-12):
    scale = max(np.max(np.abs(b)), 1e-300)
    np.testing.assert_allclose(a, b, rtol=0, atol=rtol * scale)


@pytest.mark.parametrize("name", list(PRINTED))
def test_matrices_equal_negated_print(name, rng):
    mech = jm.mechanism(name)
    p = {k: float(v) for k, v in mech.params.items()}
    Qs = rng.uniform(-np.pi, np.pi, size=(N_STATES, mech.n))  # off-manifold states too
    Qds = rng.normal(scale=2.0, size=(N_STATES, mech.n))
    M = jax.jit(jax.vmap(lambda Q: jm.mass_matrix(mech, Q)))(Qs)
    Nc = jax.jit(jax.vmap(lambda Q, Qd: jm.coriolis_matrix(mech, Q, Qd)))(Qs, Qds)
    NG = jax.jit(jax.vmap(lambda Q: jm.gravity_vector(mech, Q)))(Qs)
    QA = jax.jit(jax.vmap(lambda Q: jax.vmap(lambda e: jm.applied_force(mech, Q, e))(jnp.eye(len(mech.geometry.sliders)))))(Qs)
    for i in range(N_STATES):
        Mp, Ncp, NGp, QAp = PRINTED[name](Qs[i], Qds[i], p)
        _close(np.asarray(M[i]), -Mp)
        _close(np.asarray(Nc[i]), -Ncp)
        if np.any(NGp):
            _close(np.asarray(NG[i]), -NGp)
        else:
            assert np.all(np.abs(np.asarray(NG[i])) < 1e-14)
        _close(np.asarray(QA[i]).reshape(-1, mech.n), -np.reshape(QAp, (-1, mech.n)))


def test_slider_crank_gravity_term_is_k3():
    mech = jm.mechanism("slider_crank")
    Q = np.array([-0.3, 4.9])
    _, _, NGp, _ = printed_slider_crank(Q, np.zeros(2), mech.params)
    assert abs(NGp[0]) > 1.0  # the check above is not vacuous for gravity
    np.testing.assert_allclose(jm.gravity_vector(mech, Q), -NGp, rtol=1e-13)


def printed_L(name, Q, Qd, p):
    """Eqs. (34)-(35), (43)-(44), (52)-(53)."""
    if name == "slider_crank":
        phi, th = Q
        dphi, dth = Qd
        r, l = p["r"], p["l"]
        L = np.array([r * np.cos(th) / (l * np.cos(phi)), 1.0])
        Ld = np.array([(r * l * dphi * np.sin(phi) * np.cos(th) - r * l * dth * np.cos(phi) * np.sin(th)) / (l**2 * np.cos(phi) ** 2), 0.0])
        return L, Ld
    if name == "quick_return":
        phi, beta, th = Q
        dphi, dbeta, dth = Qd
        D, R, S, Lr = p["D"], p["R"], p["S"], p["L"]
        den = D**2 + R**2 + 2 * D * R * np.cos(th)
        num = D * R * np.cos(th) + R**2
        L = np.array([num / den, Lr * np.sin(phi) * num / (S * np.cos(beta) * den), 1.0])
        Ld11 = D * R * dth * np.sin(th) * (R**2 - D**2) / den**2
        Ld21 = (Lr * S * D * R * dth * np.sin(phi) * np.sin(th) * np.cos(beta) * (R**2 - D**2)
                + Lr * S * den * num * (dbeta * np.sin(phi) * np.sin(beta) + dphi * np.cos(phi) * np.cos(beta))) / (
            S**2 * np.cos(beta) ** 2 * den**2)
        return L, np.array([Ld11, Ld21, 0.0])
    t5, t2, t1 = Q
    d5, d2, d1 = Qd
    r1, r2, r3, r4, r5 = (p[k] for k in ("r1", "r2", "r3", "r4", "r5"))
    ph = np.arccos((r1**2 + r4**2 - r2**2) / (2 * r1 * r4))
    L = np.array([-r4 * np.cos(t1 + ph) / (r5 * np.cos(t5)), -r1 * np.cos(t1) / (r3 * np.cos(t2)), 1.0])
    Ld = np.array([
        (r4 * r5 * d1 * np.sin(t1 + ph) * np.cos(t5) - r4 * r5 * d5 * np.sin(t5) * np.cos(t1 + ph)) / (r5**2 * np.cos(t5) ** 2),
        (r1 * r3 * d1 * np.sin(t1) * np.cos(t2) - r1 * r3 * d2 * np.sin(t2) * np.cos(t1)) / (r3**2 * np.cos(t2) ** 2),
        0.0,
    ])
    return L, Ld


@pytest.mark.parametrize("name", list(PRINTED))
def test_velocity_map_closed_forms(name, rng):
    mech = jm.mechanism(name)
    p = {k: float(v) for k, v in mech.params.items()}
    q, qd = random_states(name, rng, N_STATES)
    Qs = np.asarray(jax.jit(jax.vmap(lambda qi: jm.full_coordinates(mech, qi)))(q))  # compiled, not op by op
    Ls = np.asarray(jax.jit(jax.vmap(lambda qi: jm.velocity_map(mech, qi)))(q))[:, :, 0]
    Lds = np.asarray(jax.jit(jax.vmap(lambda qi, qdi: jm.velocity_map_rate(mech, qi, qdi)))(q, qd))[:, :, 0]
    for Q, L, Ld, qdi in zip(Qs, Ls, Lds, qd):
        Lp, Ldp = printed_L(name, Q, L * qdi[0], p)
        np.testing.assert_allclose(L, Lp, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(Ld, Ldp, rtol=1e-10, atol=1e-12 * max(1.0, np.abs(Ldp).max()))
