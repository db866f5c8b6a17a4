"""The paper's misprints and ambiguities, each resolved as docs/paper-errata.md says."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm
from jaxmech.terms import model_terms
from reference import paper_models


def test_slider_crank_printed_positions_include_lp():
    mech = jm.mechanism("slider_crank")
    lp = 0.055
    for theta, printed in ((4.712, 0.343), (5.76, 0.443)):
        x = float(jm.slider_positions(mech, jm.full_coordinates(mech, [theta]))[0])
        assert abs(x + lp - printed) < 1.5e-3, (theta, x)
        assert abs(x - printed) > 0.05  # without the offset the printed value is far off


def test_eq31_branch():
    """Eq. (31) inverts x_B only with θ = 2π − acos(·) on the paper's range (3π/2, 2π)."""
    mech = jm.mechanism("slider_crank")
    r, l = mech.params["r"], mech.params["l"]
    for theta in np.linspace(4.75, 6.2, 7):
        xB = float(jm.slider_positions(mech, jm.full_coordinates(mech, [theta]))[0])
        principal = np.arccos((xB**2 + r**2 - l**2) / (2 * r * xB))
        assert abs(2 * np.pi - principal - theta) < 1e-12
        assert abs(principal - theta) > 1.0


def test_eq40_atan2():
    """Eq. (40) needs atan2: plain atan is right only for D > R.

    The check is geometric: the crank pin P = O2 + R(−sin θ, cos θ) must lie on the rocker's half-line
    from O1 along (−sin φ, cos φ), at the distance |O1P|.  (The constraint row sin φ (D + R cos θ) − R sin θ cos φ
    vanishes for φ + π as well, so it cannot tell the two apart.)  With D < R the crank circle encloses O1 and
    the rocker turns fully (a Whitworth drive): the engine's quick-return refuses that geometry, but its φ(θ)
    is still built unvalidated here to show that it is the atan2 branch.
    """
    def pin_on_rocker(theta, phi, D, R, atol):
        P = np.array([-R * np.sin(theta), D + R * np.cos(theta)])
        return np.allclose(P, np.hypot(*P) * np.array([-np.sin(phi), np.cos(phi)]), rtol=0, atol=atol)

    defaults = dict(jm.mechanism("quick_return").params)
    with pytest.raises(ValueError, match="must exceed R"):
        jm.mechanism("quick_return", D=0.4, R=0.5)
    thetas = np.linspace(0.0, 2 * np.pi, 25)
    for D, R in ((1.0, 0.5), (0.4, 0.5)):
        mech = jm.Mechanism(jm.GEOMETRIES["quick_return"], "paper", {**defaults, "D": D, "R": R})
        for theta in thetas:
            assert pin_on_rocker(theta, float(jm.full_coordinates(mech, [theta])[0]), D, R, atol=1e-14), (D, R, theta)
        plain_atan_fails = [not pin_on_rocker(t, np.arctan(R * np.sin(t) / (D + R * np.cos(t))), D, R, atol=1e-9)
                            for t in thetas]
        assert any(plain_atan_fails) == (D < R)  # plain atan puts the rocker on the wrong side exactly when D < R


def test_toggle_initial_angle_is_theta1():
    mech = jm.mechanism("toggle")
    Q0 = jm.full_coordinates(mech, [4.712])
    assert abs(float(Q0[1]) - 1.5 * np.pi) > 1.0  # θ2(t0) is not 4.712 ...
    xB0 = float(jm.slider_positions(mech, Q0)[0])
    xB1 = float(jm.slider_positions(mech, jm.full_coordinates(mech, [5.76]))[0])
    assert abs(xB0 - 0.104) < 5e-4 and abs(xB1 - 0.114) < 5e-4  # ... θ1 is, and x_B goes 0.104 → 0.114 m
    # with θ2 = 3π/2 (cos θ2 = 0), L21 = −r1 cos θ1 /(r3 cos θ2) of Eq. (52) would be infinite; at θ1 it is finite
    assert np.isfinite(float(jm.velocity_map(mech, [4.712])[1, 0]))


def test_reconstructed_geometry_statements():
    qr = jm.mechanism("quick_return")
    x = [float(jm.slider_positions(qr, jm.full_coordinates(qr, [t]))[0]) for t in (np.pi, 4.712)]
    assert abs(x[0] - 2.167) < 1e-12 and abs(x[1] - x[0] - 0.85) < 1e-4
    th = jnp.linspace(np.pi, 1.5 * np.pi, 4001)[:, None]
    A = jax.vmap(lambda q: jm.reduced_inertia(qr, q)[0, 0])(th)
    assert abs(float(A.min()) - 0.042) < 1e-3 and abs(float(A.max()) - 12.35) < 1e-2
    xC = jax.vmap(lambda q: jm.slider_positions(qr, jm.full_coordinates(qr, q))[0])(th)
    assert float(jnp.max(xC)) > float(xC[-1]) + 1e-3  # x_C is not monotonic: the rocker passes its dead point
    sc = jm.mechanism("slider_crank")
    assert abs(float(jm.full_coordinates(sc, [4.712])[0]) + 0.33405) < 1e-5


def test_eq54_corrected_rows(rng):
    """Eq. (54): row 3's A×L21 is H×L21 and row 2's K_W×T is K_W×L21.

    The rows are built from the entries printed in Eq. (46) (physical sign) and L, L̇ of Eqs. (52)-(53),
    as written out in tests/reference/paper_models.py, and compared with the engine's M L and N1 = M L̇ + N_C L.
    """
    mech = jm.mechanism("toggle")
    p = {k: float(v) for k, v in mech.params.items()}
    terms = jax.jit(jm.model_terms)  # compiled once for the eight states (op by op: hundreds of dispatches each)
    for _ in range(8):
        q, qd = rng.uniform(4.7, 5.8, 1), rng.normal(size=1)
        t = terms(mech, q, qd)
        ML = np.asarray(t.M @ t.L)[:, 0]
        N1 = np.asarray(t.M @ t.Ld + t.Nc @ t.L)[:, 0]
        P = paper_models.toggle(q[0], qd[0], p)
        A_, E_, B_, H_, Cw = P.M[0, 0], P.M[0, 2], P.M[1, 1], P.M[1, 2], P.M[2, 2]  # Eq. (46)
        Kw, Lw = P.Nc[1, 1], P.Nc[1, 2]
        L11, L21 = P.L[0], P.L[1]  # Eq. (52)
        Ld21 = P.Ld[1]  # Eq. (53)
        np.testing.assert_allclose(ML, [A_ * L11 + E_, B_ * L21 + H_, E_ * L11 + H_ * L21 + Cw], rtol=1e-12)
        row2_corrected = B_ * Ld21 + Kw * L21 + Lw
        np.testing.assert_allclose(N1[1], row2_corrected, rtol=1e-10, atol=1e-14)
        row3_printed = E_ * L11 + A_ * L21 + Cw
        # the printed row misses by (A − H) L21: 1e4 times the tolerance the corrected row meets
        assert abs(row3_printed - ML[2]) > 1e-8 * abs(ML[2])


def test_toggle_f2_uses_lambda1():
    mech = jm.mechanism("toggle")
    tr = jm.simulate(mech, jm.Gains(), jm.setpoint(5.76, 15.0), [4.712], [0.0], 0.01, 1e-4, save_every=100)
    k = -1
    theta2 = float(tr.Q[k, 1])
    np.testing.assert_allclose(tr.f[k, 1], -mech.params["r3"] * np.cos(theta2) * tr.lam[k, 0], rtol=1e-12)
    Phi = jm.constraint_jacobian(mech, tr.Q[k])
    assert float(Phi[1, 1]) == 0.0  # row 2 (λ2's) has no θ2 entry: f2 cannot involve λ2


def test_desired_regressor_is_eq37():
    """For a constant set-point Eq. (37)'s Y1 is N_G/α (zero for the quick-return): U = (N_G/α)φ − L s1."""
    @jax.jit  # compiled (op by op the terms and the law are hundreds of dispatches)
    def terms_and_law(mech, gains, q, qd, qdes):
        t = model_terms(mech, q, qd)
        return t, jm.control(mech, t, gains, q, qd, qdes, jnp.zeros(1), jnp.zeros(1), 15.0, 0.0, regressor="desired")

    for name in ("slider_crank", "quick_return"):
        mech = jm.mechanism(name)
        q, qd = jnp.array([5.0 if name == "slider_crank" else 3.5]), jnp.array([0.7])
        gains = jm.Gains(Lambda=5.0, K=0.0, eps=0.05, alpha=2.0)
        qdes = jnp.array([5.76 if name == "slider_crank" else 4.712])
        t, out = terms_and_law(mech, gains, q, qd, qdes)
        Y1 = t.gravity / 2.0
        s1 = qd + 5.0 * (q - qdes)
        phi = -np.clip(float(s1 @ (t.L.T @ Y1)) / 0.05, -1, 1)
        np.testing.assert_allclose(out.U_m, Y1 * phi - t.L @ s1, atol=1e-14)
