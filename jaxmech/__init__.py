"""jaxmech: differentiable constrained planar mechanisms under force/motion sliding-mode control.

The library never enables float64 itself; call ``jax.config.update("jax_enable_x64", True)``
first (the CLI and the tests do).  In float32 it warns once.
"""

from . import engine, integrators, loads, metrics, reference
from .control import Gains, control, sliding_surface
from .dynamics import (
    applied_force,
    constraint_forces,
    forward_dynamics,
    multipliers,
    normal_forces,
    point_positions,
    slider_positions,
)
from .engine import (
    Body,
    Geometry,
    Mechanism,
    christoffel,
    constraint,
    constraint_jacobian,
    coriolis_matrix,
    energy,
    full_coordinates,
    gravity_vector,
    kinetic_energy,
    mass_matrix,
    model_terms,
    newton_dependent,
    potential_energy,
    reduced_inertia,
    velocity_map,
    velocity_map_rate,
)
from .loads import Loads
from .mechanisms import GEOMETRIES, PAPER_MECHANISMS, mechanism
from .montecarlo import MonteCarloResult, Spread, monte_carlo
from .reference import Reference, periodic, quintic, setpoint
from .simulate import MAX_STEPS, STATUS_NAMES, Trajectory, simulate

__all__ = [
    "Body", "Gains", "Geometry", "GEOMETRIES", "Loads", "MAX_STEPS", "Mechanism", "MonteCarloResult", "PAPER_MECHANISMS",
    "Reference", "STATUS_NAMES", "Spread", "Trajectory", "applied_force", "christoffel", "constraint",
    "constraint_forces", "constraint_jacobian", "control", "coriolis_matrix", "energy", "engine", "forward_dynamics",
    "full_coordinates", "gravity_vector", "integrators", "kinetic_energy", "loads", "mass_matrix", "mechanism",
    "metrics", "model_terms", "monte_carlo", "multipliers", "newton_dependent", "normal_forces", "periodic",
    "point_positions", "potential_energy", "quintic", "reduced_inertia", "reference", "setpoint", "simulate",
    "slider_positions", "sliding_surface", "velocity_map", "velocity_map_rate",
]
