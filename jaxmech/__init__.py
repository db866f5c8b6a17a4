"""jaxmech: differentiable constrained planar mechanisms under force/motion sliding-mode control.

The library never enables float64 itself; call ``jax.config.update("jax_enable_x64", True)``
first (the CLI and the tests do).  In float32 it warns once.  The layers, bottom to top, are
listed in ``docs/architecture.md``.
"""

from . import convergence, integrators, kinematics, loads, metrics, paper, reference, schedule, terms
from .closed_loop import ClosedLoop, acceleration, observe
from .control import GAIN_NAMES, Gains, control, sliding_surface
from .dynamics import applied_force, constraint_forces, forward_dynamics, multipliers, normal_forces
from .kinematics import (
    check_assembly,
    constraint,
    constraint_jacobian,
    full_coordinates,
    is_singular,
    newton_dependent,
    point_positions,
    slider_positions,
    velocity_map,
    velocity_map_rate,
)
from .loads import Loads
from .mechanisms import GEOMETRIES, PAPER_MECHANISMS, mechanism
from .model import Body, Geometry, Mechanism
from .montecarlo import MonteCarloResult, Spread, monte_carlo
from .reference import Reference, periodic, quintic, setpoint
from .schedule import Schedule
from .simulate import (MAX_STEPS, Trajectory, batch_compiler_options, merged_compiler_options, quick_compiler_options,
                       save_stride, simulate, suggested_dt, suggested_integrator)
from .status import Status
from .terms import (
    christoffel,
    coriolis_matrix,
    energy,
    gravity_vector,
    kinetic_energy,
    mass_matrix,
    model_terms,
    potential_energy,
    reduced_inertia,
)

__all__ = [
    "Body", "ClosedLoop", "GAIN_NAMES", "GEOMETRIES", "Gains", "Geometry", "Loads", "MAX_STEPS", "Mechanism",
    "MonteCarloResult", "PAPER_MECHANISMS", "Reference", "Schedule", "Spread", "Status", "Trajectory", "acceleration",
    "applied_force", "batch_compiler_options", "check_assembly", "christoffel", "constraint", "constraint_forces",
    "constraint_jacobian",
    "control", "convergence", "coriolis_matrix", "energy", "forward_dynamics", "full_coordinates", "gravity_vector", "integrators",
    "is_singular", "kinematics", "kinetic_energy", "loads", "mass_matrix", "mechanism", "merged_compiler_options", "metrics",
    "model_terms",
    "monte_carlo", "multipliers", "newton_dependent", "normal_forces", "observe", "paper", "periodic",
    "point_positions", "potential_energy", "quick_compiler_options", "quintic", "reduced_inertia", "reference", "save_stride",
    "schedule", "setpoint",
    "simulate", "slider_positions", "sliding_surface", "suggested_dt", "suggested_integrator", "terms", "velocity_map",
    "velocity_map_rate",
]
