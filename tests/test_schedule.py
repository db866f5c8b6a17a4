"""Gain schedules (cubic B-splines over the crank angle), the spline reference, and the tuned parameterisations."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm
from jaxmech import schedule
from jaxmech.control import control
from jaxmech.terms import model_terms
from jaxmech.reference import evaluate
from tuning import params as gp

MECH = jm.mechanism("slider_crank")
REF = jm.setpoint(5.76, 15.0)
LO, HI = 4.712, 5.76


def _de_boor(c, lo, hi, x):
    """The same spline by the Cox–de Boor recursion on the uniform knot vector (an independent evaluation)."""
    n = len(c)
    h = (hi - lo) / (n - 3)
    knots = lo + h * (np.arange(n + 4) - 3)  # B_k is supported on [knots[k], knots[k+4]], centred at lo + (k−1)h
    x = min(max(x, lo), hi)

    def N(i, p, x):
        if p == 0:
            return 1.0 if knots[i] <= x < knots[i + 1] else 0.0
        a = (x - knots[i]) / (knots[i + p] - knots[i]) * N(i, p - 1, x)
        b = (knots[i + p + 1] - x) / (knots[i + p + 1] - knots[i + 1]) * N(i + 1, p - 1, x)
        return a + b

    return sum(c[k] * N(k, 3, x) for k in range(n))


def test_spline_matches_de_boor_and_its_derivatives_are_exact():
    rng = np.random.default_rng(0)
    c = rng.uniform(1.0, 9.0, 9)
    xs = np.linspace(LO - 0.2, HI + 0.2, 61)
    vals = np.array([float(schedule.spline(jnp.asarray(c), LO, HI, x)[0]) for x in xs])
    np.testing.assert_allclose(vals, [_de_boor(c, LO, HI, x) for x in xs], rtol=1e-13)
    inside = np.linspace(LO + 0.01, HI - 0.013, 17)  # off the knots (at a knot: the next test)
    d1 = jax.vmap(jax.grad(lambda x: schedule.spline(jnp.asarray(c), LO, HI, x)[0]))(jnp.asarray(inside))
    d2 = jax.vmap(jax.grad(lambda x: schedule.spline(jnp.asarray(c), LO, HI, x)[1]))(jnp.asarray(inside))
    _, s1, s2 = jax.vmap(lambda x: schedule.spline(jnp.asarray(c), LO, HI, x))(jnp.asarray(inside))
    np.testing.assert_allclose(s1, d1, rtol=1e-12)
    np.testing.assert_allclose(s2, d2, rtol=1e-11, atol=1e-9)
    # outside the domain the schedule holds its end values: zero slope there
    assert float(schedule.spline(jnp.asarray(c), LO, HI, HI + 1.0)[1]) == 0.0


def test_schedule_stays_within_its_coefficients_and_a_constant_one_is_constant():
    rng = np.random.default_rng(1)
    c = rng.uniform(0.5, 50.0, 12)
    xs = jnp.linspace(LO, HI, 301)
    s = schedule.Schedule(jnp.asarray(c), LO, HI)
    v = np.asarray(jax.vmap(s)(xs))
    assert v.min() >= c.min() - 1e-12 and v.max() <= c.max() + 1e-12
    k = np.asarray(jax.vmap(schedule.constant(7.25, 8, LO, HI))(xs))
    np.testing.assert_allclose(k, 7.25, rtol=1e-14)
    with pytest.raises(ValueError, match="at least 4"):
        schedule.Schedule(jnp.ones(3), LO, HI)
    with pytest.raises(ValueError, match="lo < hi"):
        schedule.Schedule(jnp.ones(5), HI, LO)


def test_constant_schedules_reproduce_the_scalar_gains():
    g = jm.Gains(Lambda=5.0, K=20.0, eps=0.05, alpha_bar=1.3)
    s = jm.Gains(*(schedule.constant(getattr(g, k), 8, LO, HI) for k in ("Lambda", "K", "eps", "alpha_bar")), alpha=1.0)
    a = jm.simulate(MECH, g, REF, [LO], [0.0], 0.6, 1e-3)
    b = jm.simulate(MECH, s, REF, [LO], [0.0], 0.6, 1e-3)
    np.testing.assert_allclose(b.q, a.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(b.tau, a.tau, rtol=0, atol=1e-10)


def test_scheduled_lambda_gives_the_exact_reference_acceleration():
    """q̈_r must be d/dt of q̇_r = q̇_d − Λ(q) e along any path, read back from the law's output."""
    lam = schedule.Schedule(jnp.array([3.0, 9.0, 4.0, 12.0, 6.0, 8.0]), LO, HI)
    gains = jm.Gains(Lambda=lam, K=20.0, eps=0.05, alpha_bar=1.0)
    ref = jm.quintic(LO, HI, 0.8)
    path = lambda t: (jnp.array([LO + 0.3 + 0.4 * jnp.sin(2.0 * t)]), jnp.array([0.8 * jnp.cos(2.0 * t)]))  # noqa: E731

    def qr_dot(t):  # q̇_r = q̇ − s1 from the public sliding_surface
        q, qd = path(t)
        q_d, qd_d, _, _ = evaluate(ref, t)
        return qd - jm.sliding_surface(gains, q - q_d, qd - qd_d, q)

    def law_qr_ddot(t):
        q, qd = path(t)
        q_d, qd_d, qdd_d, lam_d = evaluate(ref, t)
        terms = model_terms(MECH, q, qd)
        out = control(MECH, terms, gains, q, qd, q_d, qd_d, qdd_d, lam_d, 0.0)
        # Y1 = (U_m + L s1)/φ (no known loads); q̈_r = A⁻¹ Lᵀ (α Y1 − N1 q̇_r − N_G)
        Y1 = (out.U_m + terms.L @ out.s1) / out.phi
        N1 = terms.M @ terms.Ld + terms.Nc @ terms.L
        rhs = terms.L.T @ (Y1 - N1 @ qr_dot(t) - terms.gravity)
        return jnp.linalg.solve(terms.A, rhs)

    qr_dot, law_qr_ddot = jax.jit(qr_dot), jax.jit(law_qr_ddot)  # compiled (op by op: hundreds of dispatches each)
    for t in (0.1, 0.35, 0.6):
        numeric = (qr_dot(t + 1e-6) - qr_dot(t - 1e-6)) / 2e-6
        np.testing.assert_allclose(law_qr_ddot(t), numeric, rtol=1e-6)
        # and it differs from the constant-Λ formula q̈_d − Λ ė by the Λ'(q) q̇ e term
        q, qd = path(t)
        q_d, qd_d, qdd_d, _ = evaluate(ref, t)
        naive = qdd_d - lam(q[0]) * (qd - qd_d)
        assert float(jnp.abs(naive - numeric)[0]) > 1e-3


def test_derivatives_at_a_knot_exactly_are_exact():
    """At a knot, where g' and g'' are continuous, autodiff of g and g' gives them, and the duration derivative of a
    spline move at a knot on the step grid (the tuner's start: knots every 0.05 s, steps of 1 ms) agrees with
    central differences.  Written with |u| and sign(u), autodiff of g' at a knot lost B''(0) (sign' = 0): q̇_d's
    duration derivative came out -65 against -5."""
    c = jnp.asarray(np.random.default_rng(1).uniform(1.0, 9.0, 9))
    knots = jnp.arange(1.0, 6.0)  # lo = 0, hi = 6, 9 coefficients: unit spacing, knots exactly at the integers
    g = lambda x: schedule.spline(c, 0.0, 6.0, x)  # noqa: E731
    _, s1, s2 = jax.vmap(g)(knots)
    np.testing.assert_allclose(jax.vmap(jax.grad(lambda x: g(x)[0]))(knots), s1, rtol=1e-13)
    np.testing.assert_allclose(jax.vmap(jax.grad(lambda x: g(x)[1]))(knots), s2, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(jax.vmap(jax.jacfwd(lambda x: g(x)[1]))(knots), s2, rtol=1e-12, atol=1e-12)

    def move(duration, t):
        q, qd, _, _ = evaluate(jm.reference.spline(0.0, 1.0, duration, np.arange(1, 8) / 8.0), t)
        return jnp.concatenate([q, qd])

    T = float(np.nextafter(0.5, 0.0))  # as the tuner's transform gives the paper's 0.5 s
    for t in (0.15, 0.25, 0.35):  # 3, 5 and 7 knot spacings: u exactly a whole number
        want = (move(T + 1e-6, t) - move(T - 1e-6, t)) / 2e-6
        np.testing.assert_allclose(jax.jacfwd(move)(T, t), want, rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(jax.jacrev(move)(T, t), want, rtol=1e-7, atol=1e-7)


def test_spline_reference_starts_and_ends_at_rest_and_is_monotone():
    r = jm.reference.spline(LO, HI, 0.4, [0.05, 0.2, 0.5, 0.9])
    q0, v0, a0, _ = evaluate(r, 0.0)
    q1, v1, a1, _ = evaluate(r, 0.4)
    np.testing.assert_allclose([q0[0], v0[0], a0[0]], [LO, 0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose([q1[0], v1[0], a1[0]], [HI, 0.0, 0.0], atol=1e-12)
    ts = jnp.linspace(0.0, 0.5, 501)
    qs, vs, acc, _ = jax.vmap(lambda t: evaluate(r, t))(ts)
    assert np.all(np.diff(np.asarray(qs[:, 0])) >= -1e-15)
    # velocity and acceleration are the exact derivatives of the position
    dq = jax.vmap(jax.grad(lambda t: evaluate(r, t)[0][0]))(ts[1:-1])
    np.testing.assert_allclose(dq, vs[1:-1, 0], rtol=1e-10, atol=1e-10)
    dv = jax.vmap(jax.grad(lambda t: evaluate(r, t)[1][0]))(ts[1:-1])
    np.testing.assert_allclose(dv, acc[1:-1, 0], rtol=1e-9, atol=1e-8)


def test_vector_parameterisations_round_trip_and_respect_bounds():
    names = ("Lambda[6]", "K", "eps[5]", "move_knots[4]", "move_time")
    b = gp.check(names, {"Lambda": (1.0, 20.0)})
    assert b["Lambda[6]"] == (1.0, 20.0) and gp.total_size(names) == 6 + 1 + 5 + 4 + 1
    z0 = gp.from_gains(jm.Gains(Lambda=5.0, K=20.0, eps=0.05), names, b, move_time=0.3)
    assert z0.shape == (17,)
    g = gp.to_gains(z0, names, b, jm.Gains(), domain=(LO, HI))
    np.testing.assert_allclose(g.Lambda.values, 5.0, rtol=1e-12)
    np.testing.assert_allclose(g.eps.values, 0.05, rtol=1e-12)
    assert (g.Lambda.lo, g.Lambda.hi) == (LO, HI)
    ref = gp.to_reference(z0, names, b, REF, jnp.array([LO]))
    assert ref.kind == "spline" and float(ref.duration) == pytest.approx(0.3)
    np.testing.assert_allclose(ref.points, [0.25, 0.5, 0.75], rtol=1e-12)  # equal weights: evenly spaced points
    for z in (jnp.full(17, -40.0), jnp.full(17, 40.0)):
        g = gp.to_gains(z, names, b, jm.Gains(), domain=(LO, HI))
        assert np.all(np.asarray(g.Lambda.values) >= 1.0) and np.all(np.asarray(g.Lambda.values) <= 20.0)
        p = np.asarray(gp.to_reference(z, names, b, REF, jnp.array([LO])).points)
        assert np.all(np.diff(p) >= 0) and 0 <= p.min() and p.max() <= 1
    # the floor on ε/ᾱ raises ε to ρ ᾱ coefficient by coefficient, and leaves a wider layer as it is
    g = gp.to_gains(z0, names, b, jm.Gains(alpha_bar=2.0), domain=(LO, HI), eps_floor=0.1)
    np.testing.assert_allclose(g.eps.values, 0.2, rtol=1e-12)
    g = gp.to_gains(z0, names, b, jm.Gains(alpha_bar=2.0), domain=(LO, HI), eps_floor=0.01)
    np.testing.assert_allclose(g.eps.values, 0.05, rtol=1e-12)
    with pytest.raises(ValueError, match="domain"):
        gp.to_gains(z0, names, b, jm.Gains())
    for bad, msg in ((("Lambda[3]",), "at least 4"), (("Lambda", "Lambda[5]"), "named twice"), (("move_knots",), "unknown"),
                     (("move_time[4]",), "unknown"), (("move_knots[1]",), "two segment")):
        with pytest.raises(ValueError, match=msg):
            gp.check(bad, None)


def test_schedule_gradients_match_central_differences():
    from tuning import Objective, make_loss

    names = ("Lambda[5]", "alpha_bar[4]", "move_knots[3]")
    b = gp.check(names, None)
    obj = Objective(weights={"itse": 1.0, "effort": 1e-3})
    loss, _ = make_loss(MECH, obj, REF, names, b, jm.Gains(eps=0.5), {"params": {}, "mu": jnp.zeros(1)}, t_final=0.4,
                        dt=1e-3, move_time=0.3137)
    z0 = gp.from_gains(jm.Gains(eps=0.5), names, b) + 0.1 * jnp.sin(jnp.arange(12.0))
    value_and_grad = jax.jit(jax.value_and_grad(loss))  # one compilation: the gradient and the central differences' values
    g = value_and_grad(z0)[1]

    def f(z):
        return value_and_grad(z)[0]

    h = 1e-5
    fd = np.array([(f(z0 + h * e) - f(z0 - h * e)) / (2 * h) for e in np.eye(12)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-9)
    assert np.all(np.abs(fd[:5]) > 0)  # every Λ coefficient steers the loss
