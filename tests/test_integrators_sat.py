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


def _toy():
    """A plain right-hand side (no σ/ε, no layer linearisations) with sat's kinks."""
    def f(t, q, v):
        return -G * jnp.clip(v / EPS, -1.0, 1.0)

    return integrators.RHS(f, lambda t, q, v: integrators.jacobian(f, t, q, v))


def _run(step, f, v0):
    def body(x, k):
        x = step(f, k * DT, x, DT)
        return x, (x[0][0], x[1][0])

    _, (q, v) = jax.jit(lambda: jax.lax.scan(body, (jnp.zeros(1), jnp.full(1, v0)), jnp.arange(round(T / DT), dtype=float)))()
    return np.stack([np.asarray(q), np.asarray(v)], axis=1)


def test_without_switch_argument_it_is_exprb43():
    plain = _toy()
    a = _run(integrators.exprb43_sat, plain, 0.0123456)
    b = _run(integrators.exprb43, plain, 0.0123456)
    assert np.array_equal(a, b)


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
