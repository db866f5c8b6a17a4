"""λ from the reduced formula against a direct solve of the full KKT system."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm

from conftest import ALL, full_state_terms, random_states


# the five-bar has no sliders, so its "guide" formulation is its "paper" one: run once
CASES = [(name, f) for name in ALL for f in ("paper", "guide") if not (name == "five_bar" and f == "guide")]


@pytest.mark.parametrize("name,formulation", CASES)
def test_multipliers_match_kkt(name, formulation, rng):
    mech = jm.mechanism(name, formulation)
    n, m = mech.n, mech.m
    q, qd = random_states(name, rng, 32)
    U = rng.normal(size=(32, n))
    force = rng.normal(size=(32, len(mech.geometry.sliders)))

    @jax.jit
    def both(q, qd, U, f):
        loads = jm.Loads(slider_force=f, friction=False)
        Q, _, M, h, Phi_Q, Phi_dot_Qd = full_state_terms(mech, q, qd)
        G = U + jm.applied_force(mech, Q, f)
        kkt = jnp.block([[M, Phi_Q.T], [Phi_Q, jnp.zeros((m, m))]])
        sol = jnp.linalg.solve(kkt, jnp.concatenate([G - h, -Phi_dot_Qd]))
        Qdd_reduced = jm.velocity_map(mech, q) @ jm.forward_dynamics(mech, q, qd, U, loads=loads) + jm.velocity_map_rate(mech, q, qd) @ qd
        return sol[n:], jm.multipliers(mech, q, qd, U, loads=loads), sol[:n], Qdd_reduced

    for i in range(32):
        lam_kkt, lam, Qdd_kkt, Qdd = both(q[i], qd[i], U[i], force[i])
        scale = max(1.0, float(np.abs(lam_kkt).max()))
        np.testing.assert_allclose(lam, lam_kkt, rtol=0, atol=1e-10 * scale)
        np.testing.assert_allclose(Qdd, Qdd_kkt, rtol=0, atol=1e-10 * max(1.0, float(np.abs(Qdd_kkt).max())))
