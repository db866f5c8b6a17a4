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
