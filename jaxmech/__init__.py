"""jaxmech: differentiable constrained planar mechanisms under force/motion sliding-mode control."""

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
    assembly_margin,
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
from .control import Gains, control, sliding_surface
from .integrators import INTEGRATORS
from .reference import Reference, periodic, quintic, setpoint
from .simulate import MAX_STEPS, STATUS_NAMES, Trajectory, simulate
from . import integrators, metrics, reference  # noqa: E402  (submodules as namespaces: jm.metrics.settling_time)
from .montecarlo import MonteCarloResult, Spread, monte_carlo  # noqa: E402
