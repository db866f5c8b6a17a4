"""Bad model input raises ValueError naming the value and the rule; singularity is a flag."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm
from jaxmech.kinematics import check_assembly, is_singular


@pytest.mark.parametrize(
    "name,override,match",
    [
        ("slider_crank", {"m1": -1.0}, "m1=-1.0 must be > 0"),
        ("slider_crank", {"l": 0.0}, "l=0.0 must be > 0"),
        ("quick_return", {"D": 0.4}, "D=0.4 must exceed R=0.5"),
        ("quick_return", {"mC": 0.0}, "mC=0.0"),
        ("toggle", {"r3": 0.01}, "r3=0.01 cannot reach"),
        ("toggle", {"r2": 0.5}, "triangle inequality"),
        ("four_bar", {"a": 0.5}, "not a Grashof crank-rocker"),
        ("five_bar", {"mode": 0.5}, "mode=0.5 must be"),
        ("five_bar", {"d": 1.0}, "d=1.0 is not below a1 \\+ b1 \\+ a2 \\+ b2"),
        ("five_bar", {"mP": 0.0}, "mP=0.0 must be > 0"),
        ("slider_crank", {"mB": float("nan")}, "mB=nan"),
    ],
)
def test_bad_parameters(name, override, match):
    with pytest.raises(ValueError, match=match):
        jm.mechanism(name, **override)


def test_unknown_names():
    with pytest.raises(ValueError, match="unknown mechanism 'crank'"):
        jm.mechanism("crank")
    with pytest.raises(ValueError, match="unknown parameter 'mass'"):
        jm.mechanism("slider_crank", mass=1.0)
    with pytest.raises(ValueError, match="unknown formulation 'lagrange'"):
        jm.mechanism("toggle", "lagrange")


def test_params_are_named_pytree():
    mech = jm.mechanism("slider_crank", m2=2.0)
    assert set(mech.params) == {"m1", "m2", "mB", "r", "l", "g"}
    assert mech.params["m2"] == 2.0
    leaves = jax.tree_util.tree_leaves(mech)
    assert len(leaves) == 6  # only the parameters are traced


def test_slider_crank_cannot_assemble_at_angle():
    mech = jm.mechanism("slider_crank", r=0.4, l=0.305)  # r > l: only some angles assemble
    check_assembly(mech, [0.1])
    with pytest.raises(ValueError, match="cannot assemble at theta=1.5"):
        check_assembly(mech, [1.5])


def test_singular_configuration_is_a_flag_inside_jit():
    mech = jm.mechanism("slider_crank", r=0.305, l=0.305)  # rod vertical at θ = π/2: Φ_p = 0
    flag = jax.jit(lambda q: is_singular(mech, q))
    assert bool(flag(jnp.array([np.pi / 2])))
    assert not bool(flag(jnp.array([0.3])))
    toggle = jm.mechanism("toggle")
    assert not bool(jax.jit(lambda q: is_singular(toggle, q))(jnp.array([5.0])))


def test_five_bar_assembly_modes_and_errors():
    """Both assembly modes close the loop with P on either side of A→B; outside the reach the error names θ1 and θ2."""
    up, down = jm.mechanism("five_bar"), jm.mechanism("five_bar", mode=-1.0)
    q = jnp.array(up.geometry.q0)

    @jax.jit
    def pose(mech):
        Q = jm.full_coordinates(mech, q)
        pts = jm.point_positions(mech, Q)
        A, B, P = pts["A"], pts["B"], pts["P"]
        side = (B - A)[0] * (P - A)[1] - (B - A)[1] * (P - A)[0]  # > 0: P on the left of A→B
        return jm.constraint(mech, Q), side

    for mech, sign in ((up, 1.0), (down, -1.0)):
        residual, side = pose(mech)
        assert float(jnp.abs(residual).max()) < 1e-15
        assert float(side) * sign > 0
    check_assembly(up, q)
    with pytest.raises(ValueError, match="cannot assemble at theta1=3.14159.*, theta2=0.0 rad"):
        check_assembly(up, [np.pi, 0.0])  # |AB| = 0.55 m > b1 + b2 = 0.5 m
    with pytest.raises(ValueError, match="must have 2 entries"):
        check_assembly(up, [1.0])


def test_five_bar_parallel_singularity_is_flagged():
    """With d = b1 + b2, θ1 = θ2 = π/2 stretches both distal links along one line (det Φ_p = b1 b2 sin(β1 − β2) = 0)."""
    mech = jm.mechanism("five_bar", d=0.5)
    flag = jax.jit(lambda q: is_singular(mech, q))
    assert bool(flag(jnp.array([np.pi / 2, np.pi / 2])))
    assert not bool(flag(jnp.array([1.2, 1.9])))  # |AB| = 0.36 m: regular
    assert not bool(jax.jit(lambda q: is_singular(jm.mechanism("five_bar"), q))(jnp.array(mech.geometry.q0)))
