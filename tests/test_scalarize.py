"""The scalarised (fused) right-hand side is the same function as the array code."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import ALL, random_states

import jaxmech as jm
from jaxmech._scalarize import scalarize

# the five-bar (two DOF) is left out: its compilation here costs 48-140 s (measured under load); its derivatives are
# checked by tests/test_closed_loop.py (jvp of the lean loop against the array code)
ONE_DOF = tuple(n for n in ALL if n != "five_bar")



def closed_loop(mech, ctrl_params, regressor, switching, loads):
    """The closed loop with a controller whose model is ``ctrl_params`` (a pytree that ``vmap`` and ``grad`` see)."""
    controller = dataclasses.replace(mech, params=ctrl_params)
    return jm.ClosedLoop(mech, controller, jm.Gains(5.0, 20.0, 0.05), jm.setpoint(mech.geometry.q_target, 15.0), loads,
                         regressor, switching)


@pytest.mark.parametrize("name", ONE_DOF)
@pytest.mark.parametrize("regressor,switching", [("reference", "sat"), ("desired", "sign")])
def test_same_values_and_gradients(rng, name, regressor, switching):
    mech = jm.mechanism(name)
    loads = jm.Loads(slider_force=2.0, coulomb=0.3, viscous=0.1) if mech.geometry.sliders else None
    rhs = jm.acceleration
    env = closed_loop(mech, {k: 1.1 * v for k, v in mech.params.items()}, regressor, switching, loads)  # a wrong model
    fused = jax.jit(scalarize(rhs))
    plain = jax.jit(rhs)

    def value_and_grad(f):  # q ↦ (∂f(q)[0]/∂q, f(q)) of the jitted f: one compilation for the six states
        return jax.jit(jax.grad(lambda q_, qd_: (lambda v: (v[0], v))(f(env, 0.1, q_, qd_)), has_aux=True))

    grad_plain, grad_fused = value_and_grad(plain), value_and_grad(fused)
    qs, qds = random_states(name, rng, 6)
    for q, qd in zip(qs, qds):
        (ga, a), (gb, b) = grad_plain(q, qd), grad_fused(q, qd)
        np.testing.assert_allclose(b, a, rtol=1e-12, atol=1e-12 * (1 + np.max(np.abs(a))))
        np.testing.assert_allclose(gb, ga, rtol=1e-10, atol=1e-10 * (1 + np.max(np.abs(ga))))


def test_fused_simulation_matches_array_code():
    mech = jm.mechanism("slider_crank")
    ref = jm.setpoint(mech.geometry.q_target, 15.0)
    runs = [jm.simulate(mech, jm.Gains(5.0, 20.0, 0.05), ref, mech.geometry.q0, [0.0], 1.0, 1e-3, save_every=50,
                        loads=jm.Loads(coulomb=0.2), fuse=fuse) for fuse in (True, False)]
    for field in ("q", "qd", "lam", "tau", "friction"):
        np.testing.assert_allclose(getattr(runs[0], field), getattr(runs[1], field), rtol=1e-11, atol=1e-11)


def test_under_vmap_the_batch_runs_elementwise():
    mech = jm.mechanism("slider_crank")
    rhs = jm.acceleration
    env = closed_loop(mech, mech.params, "reference", "sat", None)
    batched = jax.vmap(scalarize(rhs), in_axes=(None, None, 0, 0))
    hlo = jax.jit(batched).lower(env, 0.1, jnp.ones((64, 1)), jnp.ones((64, 1))).as_text()
    assert "dot_general" not in hlo and "stablehlo.sine" not in hlo and "asin" not in hlo
    # compiled (op by op the scalar program is thousands of dispatches)
    np.testing.assert_allclose(jax.jit(batched)(env, 0.1, jnp.full((3, 1), 4.0), jnp.zeros((3, 1))),
                               jax.jit(jax.vmap(rhs, in_axes=(None, None, 0, 0)))(env, 0.1, jnp.full((3, 1), 4.0),
                                                                                  jnp.zeros((3, 1))), rtol=1e-12)


def test_control_flow_constant_folding_and_fallback():
    def f(x, i):
        y = jax.lax.fori_loop(0, 3, lambda k, acc: acc * x + k, x)  # a scan once unrolled
        z = jax.lax.cond(x[0] > 0, lambda v: v * 2.0, lambda v: -v, y)  # traced predicate: both branches
        eye = jnp.eye(2)  # folded to constants
        return eye @ z + jnp.sum(z) * jnp.sin(x)

    x = jnp.array([0.3, -1.2])
    np.testing.assert_allclose(scalarize(f)(x, 0), f(x, 0), rtol=1e-15)
    np.testing.assert_allclose(scalarize(f)(-x, 0), f(-x, 0), rtol=1e-15)

    def gathers(x, idx):  # no rule for a traced-index gather: falls back to the function itself
        return x[idx] * 2.0

    np.testing.assert_array_equal(jax.jit(scalarize(gathers))(x, 1), gathers(x, 1))


def test_derivatives_of_the_scalar_program():
    """Derivatives of a scalarised function against JAX on the function itself: forward and reverse mode, a batch
    of tangents, inputs without a tangent, integer outputs, a second derivative."""
    def f(x, y, k):
        s = jnp.sin(x) * y + jnp.cos(x) ** 2 / (1.0 + y ** 2)
        return jnp.atan2(s, y), jnp.sqrt(1.0 + x * x) * k, (k > 1) & (x > 0.0)

    fused = scalarize(f)
    x, y, k = jnp.array([0.3, -1.1]), jnp.array([1.5, 2.0]), jnp.array(3)

    def loss(g, x_, y_):
        a, b, flag = g(x_, y_, k)
        return jnp.sum(a * b) + jnp.sum(jnp.where(flag, a, 0.0))

    for transform in (jax.grad, jax.jacfwd, jax.hessian):
        np.testing.assert_allclose(jax.jit(transform(lambda x_: loss(fused, x_, y)))(x),
                                   transform(lambda x_: loss(f, x_, y))(x), rtol=1e-13, atol=1e-14)
    both = jax.jit(jax.grad(lambda x_, y_: loss(fused, x_, y_), argnums=(0, 1)))(x, y)
    for got, want in zip(both, jax.grad(lambda x_, y_: loss(f, x_, y_), argnums=(0, 1))(x, y)):
        np.testing.assert_allclose(got, want, rtol=1e-13)
    xs = jnp.stack([x, x + 0.5, -x])
    np.testing.assert_allclose(jax.jit(jax.vmap(jax.grad(lambda x_: loss(fused, x_, y))))(xs),
                               jax.vmap(jax.grad(lambda x_: loss(f, x_, y)))(xs), rtol=1e-13)
    _, tangents = jax.jit(lambda x_: jax.jvp(lambda v: fused(v, y, k), (x_,), (jnp.ones(2),)))(x)
    assert tangents[2].dtype == jax.dtypes.float0  # the flag's tangent


def test_simulate_under_jit_with_a_concrete_plant():
    """Only the gains traced: the assembly check at the concrete q0 runs at trace time instead of failing."""
    mech = jm.mechanism("slider_crank")
    ref = jm.setpoint(mech.geometry.q_target, 15.0)
    run = jax.jit(lambda g: jm.simulate(mech, g, ref, mech.geometry.q0, [0.0], 0.2, 1e-3).q[-1, 0])
    want = jm.simulate(mech, jm.Gains(5.0, 20.0, 0.05), ref, mech.geometry.q0, [0.0], 0.2, 1e-3).q[-1, 0]
    np.testing.assert_allclose(run(jm.Gains(5.0, 20.0, 0.05)), want, rtol=1e-14)
