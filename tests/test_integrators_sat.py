"""exprb43_sat: the exponential step split at the edges of sat's boundary layer (issue 12 item 4).

On the quick-return's paper move against RK4 at a step that resolves its 1.35e6 1/s layer mode, and without
the layer's information (a plain right-hand side) identical to exprb43.
"""

import jax
import jax.numpy as jnp
import numpy as np

import jaxmech as jm
from jaxmech import integrators, paper

G, EPS = 10.0, 1e-4  # v̇ = −G sat(v/ε): the layer's mode is G/ε = 1e5 1/s, 100/dt at dt = 1 ms
DT, T = 1e-3, 0.03


def _toy(eps=EPS):
    """A plain right-hand side (no σ/ε, no layer linearisations) with sat's kinks."""
    def f(t, q, v):
        return -G * jnp.clip(v / eps, -1.0, 1.0)

    return integrators.RHS(f, lambda t, q, v: integrators.jacobian(f, t, q, v))


def _lane(step, f, v0):
    """``(q, v)`` after each of the ``T/DT`` steps from ``(0, v0)``, shape ``(steps, 2)``."""
    def body(x, k):
        x = step(f, k * DT, x, DT)
        return x, jnp.stack([x[0][0], x[1][0]])

    return jax.lax.scan(body, (jnp.zeros(1), jnp.full(1, v0)), jnp.arange(round(T / DT), dtype=float))[1]


def _run(step, f, v0):
    return np.asarray(jax.jit(lambda: _lane(step, f, v0))())


def test_without_switch_argument_it_is_exprb43():
    plain = _toy()
    a = _run(integrators.exprb43_sat, plain, 0.0123456)
    b = _run(integrators.exprb43, plain, 0.0123456)
    assert np.array_equal(a, b)


LAYER = 0.02  # the toy with a layer a 1 ms step can enter: a step moves v by G dt = ε/2; the layer's mode is 500 1/s


def _toy_with_layer(gain=G, layer=LAYER):
    """v̇ = −gain sat(v/layer) with what the rollout gives exprb43_sat for ``sat``: σ/ε and the law held in each piece
    of sat (saturated at ±1, linear beyond the edges)."""
    def plain(t, q, v):
        return -gain * jnp.clip(v / layer, -1.0, 1.0)

    def piece(regime):
        def f(t, q, v):
            return -gain * jnp.where(regime == 0, v / layer, regime)

        return integrators.RHS(f, lambda t, q, v: integrators.jacobian(f, t, q, v))

    return integrators.RHS(plain, lambda t, q, v: integrators.jacobian(plain, t, q, v),
                           switch_argument=lambda t, q, v: v[0] / layer, piece=piece)


def _exact(v0, t, gain=G):
    """q, v of q̈ = −gain sat(q̇/ε) from (0, v0 ≥ 0), ε = LAYER: v falls at the rate gain to the layer's edge ε (at t1),
    then decays as ε exp(−gain (t − t1)/ε)."""
    t1 = max(v0 - LAYER, 0.0) / gain
    v1 = min(v0, LAYER)
    before = t < t1
    tau = np.maximum(t - t1, 0.0)
    q = np.where(before, v0 * t - 0.5 * gain * t**2,
                 v0 * t1 - 0.5 * gain * t1**2 + v1 * LAYER / gain * (1 - np.exp(-gain * tau / LAYER)))
    v = np.where(before, v0 - gain * t, v1 * np.exp(-gain * tau / LAYER))
    return np.stack([q, v], axis=1)


def test_split_step_is_exact_on_the_toy_layer_and_each_lane_of_a_batch_is_its_own_run():
    """On v̇ = −G sat(v/ε) (piecewise linear: an exponential step is exact on each piece) exprb43_sat at 1 ms follows
    the exact solution through the entry into the layer, where plain exprb43 does not.  Under vmap, a lane that
    starts inside the layer (it never crosses) and lanes entering it in different steps give their own single
    runs: the edge search's while loop, entered for some lanes, leaves the others be."""
    rhs = _toy_with_layer()
    v0s = (0.5 * LAYER, 0.0323456, 0.0434567)  # inside the layer from t = 0; entering it at 1.23 and 2.35 ms
    t = np.arange(1, round(T / DT) + 1) * DT

    def lane(v0):
        return _lane(integrators.exprb43_sat, rhs, v0)

    one = jax.jit(lane)  # one compilation for the three single runs
    single = [np.asarray(one(v0)) for v0 in v0s]
    for v0, run in zip(v0s, single):
        # measured: 1.4e-9 relative at most (EDGE_ITERATIONS Newton iterations place the edge)
        np.testing.assert_allclose(run, _exact(v0, t), rtol=1e-8, atol=1e-12 * v0)
    assert np.abs(_run(integrators.exprb43, rhs, v0s[1]) - _exact(v0s[1], t)).max() > 1e-6
    batched = np.asarray(jax.jit(jax.vmap(lane))(jnp.asarray(v0s)))
    np.testing.assert_allclose(batched, np.stack(single), rtol=1e-14, atol=1e-20)


def test_derivative_through_split_steps_matches_the_exact_solution():
    """jax.jvp of the split steps in the gain (through the Newton iterations that place the edge) against the
    derivative of the exact solution (central differences of its closed form), through the entry into the layer
    (measured: 1.7e-13 against a scale of 2e-3)."""
    v0, t = 0.0434567, np.arange(1, round(T / DT) + 1) * DT

    def run(gain):
        return _lane(integrators.exprb43_sat, _toy_with_layer(gain), v0)

    tangent = np.asarray(jax.jit(lambda k: jax.jvp(run, (k,), (1.0,))[1])(G))
    h = 1e-6 * G
    exact = (_exact(v0, t, G + h) - _exact(v0, t, G - h)) / (2 * h)
    np.testing.assert_allclose(tangent, exact, rtol=1e-6, atol=1e-9 * np.abs(exact).max())


def test_a_step_that_jumps_the_whole_layer_is_split():
    """A 1 ms step that would cross the whole layer (ε = 1e-4, G dt = 100 ε, from v = 23.5 ε): held in its saturated
    piece the step ends beyond the far edge, so the entry is placed and the step is exact.  With the closed loop's
    own sat in its stages the plain step ends back above the layer (56.8 ε) and hides the crossing."""
    v0 = 23.5 * EPS
    rhs = _toy_with_layer(layer=EPS)
    q, v = jax.jit(lambda: integrators.exprb43_sat(rhs, 0.0, (jnp.zeros(1), jnp.full(1, v0)), DT))()
    t1 = (v0 - EPS) / G  # the entry; then v = ε exp(−G (t − t1)/ε), gone within the step
    q_exact = v0 * t1 - 0.5 * G * t1**2 + EPS**2 / G * (1 - np.exp(-G * (DT - t1) / EPS))
    np.testing.assert_allclose(float(q[0]), q_exact, rtol=1e-12)
    assert abs(float(v[0])) < 1e-9 * EPS
    _, v_plain = jax.jit(lambda: integrators.exprb43(rhs, 0.0, (jnp.zeros(1), jnp.full(1, v0)), DT))()
    assert float(v_plain[0]) > EPS  # the plain step stays above the layer


def test_an_edge_newton_lands_on_exactly_is_kept():
    """Dyadic numbers make the saturated piece's σ/ε exactly linear in the step fraction, so Newton's first iterate is
    the edge itself (u = 1/2) and the next one lands on the bracket's end: kept there, the split step is exact.  (A
    strict bracket test bisected it away, and the step ended 3e-5 relative off.)"""
    gain, layer, h = 8.0, 2.0**-6, 2.0**-10
    v0 = layer + gain * h / 2  # enters the layer half-way through the step
    rhs = _toy_with_layer(gain, layer)
    q, v = jax.jit(lambda: integrators.exprb43_sat(rhs, 0.0, (jnp.zeros(1), jnp.full(1, v0)), h))()
    t1 = h / 2
    decay = np.exp(-gain * (h - t1) / layer)
    np.testing.assert_allclose(float(v[0]), layer * decay, rtol=1e-13)
    np.testing.assert_allclose(float(q[0]), v0 * t1 - gain * t1**2 / 2 + layer**2 / gain * (1 - decay), rtol=1e-13)


def test_heavy_quick_return_plant_flies_through_the_layer_at_1ms():
    """The quick-return with every mass +20 % under the nominal controller crosses the whole layer in about 2 µs at
    t = 0.437 s and twice more by 0.56 s: exprb43_sat at 1 ms within 1e-6 rad of RK4 at 1 µs over 0.6 s (measured
    1.3e-7 rad against RK4 at 0.5 µs, from which RK4 at 1 µs is 1.6e-7; 1.1e-3 rad when the partial steps saw the
    kink of sat, docs/integrators.md)."""
    nominal = jm.mechanism("quick_return")
    heavy = nominal.with_params(**{k: 1.2 * nominal.params[k] for k in nominal.geometry.masses})
    ref = paper.reference(nominal)
    run = lambda integrator, dt: np.asarray(jm.simulate(  # noqa: E731
        heavy, paper.GAINS, ref, t_final=0.6, dt=dt, controller=nominal, save_every=round(5e-3 / dt),
        integrator=integrator, step_check=False).q[:, 0])
    assert np.abs(run("exprb43_sat", 1e-3) - run("rk4", 1e-6)).max() < 1e-6


def test_quick_return_at_1ms_against_rk4_at_1us():
    """The paper's quick-return move through the layer's entry at t = 0.38 s: exprb43_sat at 1 ms (the paper's
    DT) within 1e-6 rad of RK4 at 1 µs; the plain exponential step is off by more than 1e-3 rad."""
    mech = jm.mechanism("quick_return")
    ref = paper.reference(mech)
    run = lambda integrator, dt: np.asarray(jm.simulate(mech, paper.GAINS, ref, t_final=0.6, dt=dt,  # noqa: E731
                                                        save_every=round(5e-3 / dt), integrator=integrator).q[:, 0])
    truth = run("rk4", 1e-6)
    assert paper.INTEGRATOR["quick_return"] == "exprb43_sat" and paper.DT["quick_return"] == 1e-3
    assert np.abs(run("exprb43_sat", paper.DT["quick_return"]) - truth).max() < 1e-6
    assert np.abs(run("exprb43", 1e-3) - truth).max() > 1e-3


def test_dt4_check_accepts_the_split_step_and_catches_the_plain_one():
    """The implicit methods are never flagged by the step check; the figures' check at dt/4 is what guards a too
    long step with them: the quick-return at 1 ms with plain exprb43 (2.8e-2 rad off) is NOT converged, with
    exprb43_sat it is (the reproduced case's check)."""
    from jaxmech import convergence

    mech = jm.mechanism("quick_return")
    check = lambda integrator: convergence.converged_simulation(  # noqa: E731
        mech, paper.GAINS, paper.reference(mech), t_final=paper.T_FINAL, dt=1e-3, save_every=5, levels=0,
        integrator=integrator)[1]
    assert check("exprb43_sat").converged
    plain = check("exprb43")
    assert not plain.converged and "steady_state_error" in plain.failing
