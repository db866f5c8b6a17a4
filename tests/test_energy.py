"""Passive motion (U = 0, no friction) conserves energy and stays on the constraint manifold."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm
from jaxmech.integrators import rk4

DT, T_FINAL = 1e-4, 5.0

# (q0, qd0): each spins the crank through several full turns
CASES = {
    "slider_crank": (0.3, 12.0),
    "quick_return": (3.1416, 0.9),  # A(θ) varies 300×: θ̇ peaks at 15.5 rad/s
    "toggle": (4.712, 15.0),
    "four_bar": (1.0, 12.0),
}


@pytest.mark.parametrize("formulation", ["paper", "guide"])
@pytest.mark.parametrize("name", list(CASES))
def test_energy_conserved_over_full_turns(name, formulation):
    mech = jm.mechanism(name, formulation)
    q0, qd0 = CASES[name]
    zero_U = jnp.zeros(mech.n)

    def f(t, q, qd):
        return jm.forward_dynamics(mech, q, qd, zero_U)

    @jax.jit
    def run(x0):
        def body(x, _):
            x = rk4(f, 0.0, x, DT)
            Q = jm.full_coordinates(mech, x[0])
            return x, (jm.energy(mech, x[0], x[1]), jnp.abs(jm.constraint(mech, Q)).max(), x[0][0])

        return jax.lax.scan(body, x0, None, length=int(round(T_FINAL / DT)))[1]

    x0 = (jnp.array([q0]), jnp.array([qd0]))
    E, residual, theta = run(x0)
    E0 = float(jax.jit(jm.energy)(mech, *x0))  # compiled like the energies of the run (op by op it takes a second)
    drift = float(jnp.abs(E - E0).max()) / abs(E0)
    assert drift < 1e-9, drift
    assert float(residual.max()) < 1e-12
    assert abs(float(theta[-1]) - q0) > 4 * np.pi  # at least two full turns


def test_five_bar_energy_conserved_while_swinging():
    """The five-bar hanging in its "down" assembly mode (cranks near −π/2, P below them) swings for 1 s without
    reaching a singularity: energy and the loop closure are kept, and both cranks travel."""
    mech = jm.mechanism("five_bar", mode=-1.0)
    zero_U = jnp.zeros(mech.n)

    def f(t, q, qd):
        return jm.forward_dynamics(mech, q, qd, zero_U)

    @jax.jit
    def run(x0):
        def body(x, _):
            x = rk4(f, 0.0, x, DT)
            Q = jm.full_coordinates(mech, x[0])
            margin = jm.kinematics.assembly_margin(mech, Q)
            return x, (jm.energy(mech, x[0], x[1]), jnp.abs(jm.constraint(mech, Q)).max(), margin, x[0])

        return (jax.lax.scan(body, x0, None, length=int(round(1.0 / DT)))[1], jm.energy(mech, *x0))

    x0 = (jnp.array([-1.57, -1.57]), jnp.array([4.0, 4.0]))
    (E, residual, margin, q), E0 = run(x0)
    drift = float(jnp.abs(E - E0).max()) / abs(float(E0))
    assert drift < 1e-9, drift
    assert float(residual.max()) < 1e-12
    assert float(margin.min()) > 0.1  # regular all along (the singularity check flags 1e-9)
    assert float((q.max(0) - q.min(0)).min()) > 0.5  # both cranks swing by more than 0.5 rad
