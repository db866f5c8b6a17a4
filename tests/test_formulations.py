"""'paper' and 'guide' formulations: same motion, multipliers that differ by the formula of docs/theory.md ("What λ means")."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm

from conftest import PAPER, random_states

# (rod body index, slider body index, constraint row) per rod-and-slider pair
PAIRS = {"slider_crank": [(1, 2, 0)], "quick_return": [(2, 3, 1)], "toggle": [(1, 2, 0), (3, 4, 1)]}


@pytest.mark.parametrize("name", PAPER)
def test_same_reduced_dynamics(name, rng):
    paper, guide = jm.mechanism(name, "paper"), jm.mechanism(name, "guide")
    q, qd = random_states(name, rng, 64)
    U = rng.normal(size=(64, paper.n))

    @jax.jit
    def both(q, qd, U):
        out = []
        for mech in (paper, guide):
            out.append((jm.reduced_inertia(mech, q), jm.forward_dynamics(mech, q, qd, U)))
        return out

    for i in range(64):
        (Ap, ap), (Ag, ag) = both(q[i], qd[i], U[i])
        np.testing.assert_allclose(Ap, Ag, rtol=1e-12)
        np.testing.assert_allclose(ap, ag, rtol=1e-10, atol=1e-10 * max(1.0, float(np.abs(ap).max())))


@pytest.mark.parametrize("name", PAPER)
def test_multiplier_difference_formula(name, rng):
    """λ_paper − λ_guide = m_rod ÿ_G,rod + (m_rod + m_slider) g on each rod-and-slider row."""
    paper, guide = jm.mechanism(name, "paper"), jm.mechanism(name, "guide")
    p = paper.params
    q, qd = random_states(name, rng, 32)
    U = rng.normal(size=(32, paper.n))

    def rod_height(qq, body):
        Q = jm.full_coordinates(paper, qq)
        return paper.geometry.bodies(Q, p, "guide")[body].y

    @jax.jit
    def check(q, qd, U):
        lam_p = jm.multipliers(paper, q, qd, U)
        lam_g = jm.multipliers(guide, q, qd, U)
        qdd = jm.forward_dynamics(paper, q, qd, U)
        Q = jm.full_coordinates(paper, q)
        bodies = paper.geometry.bodies(Q, p, "paper")
        predicted = jnp.zeros_like(lam_p)
        for rod, slider, row in PAIRS[name]:
            grad = jax.grad(rod_height)(q, rod)
            hess = jax.hessian(rod_height)(q, rod)
            yddot = grad @ qdd + qd @ hess @ qd
            predicted = predicted.at[row].set(bodies[rod].mass * yddot + (bodies[rod].mass + bodies[slider].mass) * p["g"])
        return lam_p - lam_g, predicted

    for i in range(32):
        diff, predicted = check(q[i], qd[i], U[i])
        np.testing.assert_allclose(diff, predicted, rtol=1e-9, atol=1e-9)


def test_slider_crank_at_rest_numbers():
    """docs/theory.md ("What λ means"): at rest at θ = 3π/2 with U = 0, λ_guide = −23.446 N, λ_paper = +5.788 N."""
    q, zero = jnp.array([1.5 * np.pi]), jnp.zeros(1)
    multipliers = jax.jit(jm.multipliers)  # compiled (op by op: hundreds of dispatches)
    lam_p = multipliers(jm.mechanism("slider_crank"), q, zero, jnp.zeros(2))
    lam_g = multipliers(jm.mechanism("slider_crank", "guide"), q, zero, jnp.zeros(2))
    assert abs(float(lam_p[0]) - 5.788) < 5e-4
    assert abs(float(lam_g[0]) + 23.446) < 5e-4
    # the guide carries the slider's weight and half the rod's
    p = jm.mechanism("slider_crank").params
    np.testing.assert_allclose(-lam_g[0], (p["mB"] + 0.5 * p["m2"]) * p["g"], rtol=1e-12)
