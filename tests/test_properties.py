"""Properties 2, 4 (corrected) and 5 of paper §2.2, numerically."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm

from conftest import ALL, random_states


@pytest.mark.parametrize("name", ALL)
def test_property2_mdot_minus_2nc_is_skew(name, rng):
    mech = jm.mechanism(name)

    @jax.jit
    def skew_part(Q, Qd):
        Mdot = jax.jvp(lambda Q_: jm.mass_matrix(mech, Q_), (Q,), (Qd,))[1]
        N = Mdot - 2.0 * jm.coriolis_matrix(mech, Q, Qd)
        return N + N.T, jnp.abs(Mdot).max()

    for _ in range(64):
        Q = rng.uniform(-np.pi, np.pi, mech.n)
        Qd = rng.normal(size=mech.n)
        sym, scale = skew_part(Q, Qd)
        assert float(jnp.abs(sym).max()) <= 1e-13 * max(float(scale), 1.0)


@pytest.mark.parametrize("name", ALL)
def test_property4_corrected_adot_minus_2_lt_n1(name, rng):
    """Ȧ − 2LᵀN1 is skew-symmetric (docs/paper-errata.md, item 3): identically zero for n − m = 1, a non-zero
    skew matrix for the five-bar's n − m = 2."""
    mech = jm.mechanism(name)

    @jax.jit
    def residual(q, qd):
        Adot = jax.jvp(lambda q_: jm.reduced_inertia(mech, q_), (q,), (qd,))[1]
        Q = jm.full_coordinates(mech, q)
        L = jm.velocity_map(mech, q)
        N1 = jm.mass_matrix(mech, Q) @ jm.velocity_map_rate(mech, q, qd) + jm.coriolis_matrix(mech, Q, L @ qd) @ L
        return Adot - 2.0 * L.T @ N1, jnp.abs(Adot).max()

    q, qd = random_states(name, rng, 64)
    largest = 0.0
    for i in range(64):
        r, scale = residual(q[i], qd[i])
        assert float(jnp.abs(r + r.T).max()) <= 2e-11 * max(float(scale), 1e-3)
        largest = max(largest, float(jnp.abs(r).max()) / max(float(scale), 1e-3))
    if mech.dof > 1:
        assert largest > 1e-3  # the skew part is not trivially zero: the property is tested, not implied


@pytest.mark.parametrize("name", ALL)
def test_property5_lt_phiq_t_is_zero(name, rng):
    mech = jm.mechanism(name)
    q, _ = random_states(name, rng, 64)
    prod = jax.jit(jax.vmap(lambda q_: jm.velocity_map(mech, q_).T @ jm.constraint_jacobian(mech, jm.full_coordinates(mech, q_)).T))(q)
    assert float(jnp.abs(prod).max()) < 1e-13


@pytest.mark.parametrize("name", ALL)
def test_mass_matrix_positive_definite_and_on_manifold(name, rng):
    mech = jm.mechanism(name)
    q, _ = random_states(name, rng, 64)
    eig = jax.jit(jax.vmap(lambda q_: jnp.linalg.eigvalsh(jm.mass_matrix(mech, jm.full_coordinates(mech, q_)))))(q)
    assert float(eig.min()) > 0
    res = jax.jit(jax.vmap(lambda q_: jm.constraint(mech, jm.full_coordinates(mech, q_))))(q)
    assert float(jnp.abs(res).max()) < 1e-14
