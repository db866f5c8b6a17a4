"""Gradients through the model with respect to parameters and states, against central differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm
from jaxmech.kinematics import newton_dependent

from conftest import ALL

# the five-bar (two DOF) is left out: its compilation here costs 23 s (measured under load); its derivatives are
# checked by tests/test_closed_loop.py (jvp of the lean loop against the array code)
ONE_DOF = tuple(n for n in ALL if n != "five_bar")

PARAM = {"slider_crank": "l", "quick_return": "R", "toggle": "r3", "four_bar": "b"}
MASS = {"slider_crank": "m2", "quick_return": "mC", "toggle": "mB", "four_bar": "mb"}


def _central(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


@pytest.mark.parametrize("name", ONE_DOF)
def test_gradients_match_central_differences(name):
    mech = jm.mechanism(name)
    q0 = jnp.array([mech.geometry.q0[0] + 0.3])
    qd0 = jnp.array([1.3])
    U = jnp.linspace(0.2, -0.4, mech.n)

    def out(plant, q, qd):
        qdd = jm.forward_dynamics(plant, q, qd, U)[0]
        lam = jm.multipliers(plant, q, qd, U)
        return qdd + jnp.sum(jnp.sin(lam))

    value_and_grad = jax.jit(jax.value_and_grad(out, argnums=(0, 1, 2)))  # one compilation: gradients and the
    grads = value_and_grad(mech, q0, qd0)[1]  # values of the central differences

    def f(*args):
        return value_and_grad(*args)[0]

    for key in (PARAM[name], MASS[name]):
        h = 1e-6 * abs(float(mech.params[key]))
        fd = _central(lambda x: f(mech.with_params(**{key: x}), q0, qd0), mech.params[key], h)
        g = grads[0].params[key]
        assert np.isfinite(g)
        np.testing.assert_allclose(g, fd, rtol=2e-6, atol=1e-8 * max(1.0, abs(float(fd))))
    for i, x in ((1, q0), (2, qd0)):
        fd = _central(lambda v: f(mech, *((v, qd0) if i == 1 else (q0, v))), x, 1e-6)
        np.testing.assert_allclose(grads[i], fd, rtol=2e-6, atol=1e-7)


def test_newton_dependent_matches_closed_form_and_its_derivative():
    mech = jm.mechanism("four_bar")
    geo, p = mech.geometry, mech.params

    def p_newton(theta, b):
        prm = {**p, "b": b}
        q = jnp.array([theta])
        guess = geo.dependent(q, prm) + 0.05  # perturbed start, same branch
        return newton_dependent(geo.constraint, q, guess, prm)

    def p_closed(theta, b):
        return geo.dependent(jnp.array([theta]), {**p, "b": b})

    # compiled once for the four angles (op by op each Newton solve and its derivative is a new trace)
    newton, closed = jax.jit(p_newton), jax.jit(p_closed)
    d_newton = [jax.jit(jax.jacfwd(p_newton, argnums=arg)) for arg in (0, 1)]
    d_closed = [jax.jit(jax.jacfwd(p_closed, argnums=arg)) for arg in (0, 1)]
    for theta in (0.0, 1.0, 2.5, 4.0):
        np.testing.assert_allclose(newton(theta, p["b"]), closed(theta, p["b"]), rtol=0, atol=1e-14)
        for arg in (0, 1):
            jn = d_newton[arg](theta, p["b"])
            jc = d_closed[arg](theta, p["b"])
            np.testing.assert_allclose(jn, jc, rtol=1e-10, atol=1e-12)
