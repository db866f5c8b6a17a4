"""The exact force-feedback and friction loops against brute-force solves."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm

from conftest import PAPER, full_state_terms


def _kkt_with_feedback(mech, q, qd, U_m, K, lam_d):
    """Direct solve of M Q̈ + Φᵀλ = U_m + Φᵀλ_c − h, Φ Q̈ = −Φ̇Q̇ with λ_c = λ_d − K(λ − λ_d)."""
    n, m = mech.n, mech.m
    _, _, M, h, Phi, Phid = full_state_terms(mech, q, qd)
    I = jnp.eye(m)
    lhs = jnp.block([[M, Phi.T @ (I + K)], [Phi, jnp.zeros((m, m))]])
    rhs = jnp.concatenate([U_m + Phi.T @ ((I + K) @ lam_d) - h, -Phid])
    return jnp.linalg.solve(lhs, rhs)[n:]


@jax.jit
def _force_loop_check(mech, K, lam_d, q, qd, U, lam_c, Q):
    """At each saved sample (leading axis): the brute-force λ and λ_m from the saved state and U_m = U − Φ_Qᵀλ_c.

    One compilation per mechanism (the gain and λ_d are arguments), shared by every K."""
    def one(q, qd, U, lam_c, Q):
        Phi = jm.constraint_jacobian(mech, Q)
        U_m = U - Phi.T @ lam_c
        return _kkt_with_feedback(mech, q, qd, U_m, K * jnp.eye(mech.m), lam_d), jm.multipliers(mech, q, qd, U_m)

    return jax.vmap(one)(q, qd, U, lam_c, Q)


@pytest.mark.parametrize("K", [0.0, 2.0, 20.0, 200.0])
@pytest.mark.parametrize("name", PAPER)
def test_force_loop_matches_full_dae_solve(name, K):
    mech = jm.mechanism(name)
    dt = 1e-4 if name == "toggle" else 1e-3
    traj = jm.simulate(mech, jm.Gains(Lambda=5.0, K=K, eps=0.05), jm.setpoint(mech.geometry.q_target, 15.0),
                       mech.geometry.q0, [0.0], 0.5, dt, save_every=round(0.05 / dt))
    lam_d = jnp.full((mech.m,), 15.0)
    brute, lam_m = _force_loop_check(mech, K, lam_d, traj.q, traj.qd, traj.U, traj.lam_c, traj.Q)
    for k in range(len(traj.t)):
        lam_brute = brute[k]
        scale = max(1.0, float(jnp.abs(lam_brute).max()))
        np.testing.assert_allclose(traj.lam[k], lam_brute, rtol=0, atol=1e-10 * scale)
        # the force error is exactly (I + K)^-1 λ_m
        np.testing.assert_allclose(traj.lam[k] - lam_d, lam_m[k] / (1.0 + K), rtol=0, atol=1e-10 * scale)


@pytest.mark.parametrize("name", ["slider_crank", "toggle"])
def test_friction_normal_force_loop_is_consistent(name, rng):
    """solve_loads' normal force equals a brute-force fixed-point iteration through the guide multipliers."""
    mech = jm.mechanism(name)
    guide = mech.with_formulation("guide")
    loads = jm.Loads(slider_force=3.0, coulomb=0.3, viscous=0.5, smoothing=0.01)
    rows = jnp.array(mech.geometry.guide_rows)

    @jax.jit
    def brute(q, qd, U):
        Q = jm.full_coordinates(mech, q)
        v = jm.kinematics.slider_jacobian(mech, Q) @ (jm.velocity_map(mech, q) @ qd)
        def iterate(_, N):
            F = jm.loads.friction_force(loads, N, v)
            return -jm.multipliers(guide, q, qd, U, loads=jm.Loads(slider_force=3.0 + F, friction=False))[rows]

        return jax.lax.fori_loop(0, 200, iterate, jnp.zeros(len(rows)))

    normal = jax.jit(lambda q, qd, U: jm.normal_forces(mech, q, qd, U, loads=loads))  # compiled, not op by op
    for _ in range(16):
        q = rng.uniform(4.7, 5.8, 1)
        qd = rng.normal(scale=2.0, size=1)
        U = rng.normal(size=mech.n)
        N = normal(q, qd, U)
        np.testing.assert_allclose(N, brute(q, qd, U), rtol=1e-10, atol=1e-10)
        assert float(jnp.abs(N).max()) > 1.0  # the slider really presses on its guide
