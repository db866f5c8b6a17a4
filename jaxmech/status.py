"""What a run reports about itself: one status code shared by simulations, Monte Carlo and reports."""

from __future__ import annotations

import enum


class Status(enum.IntEnum):
    """Why a trajectory (or a Monte-Carlo sample) can or cannot be trusted.

    Carried inside jit as an integer (``Trajectory.status``); a run stops integrating at its
    first failure and holds its last good state.
    """

    OK = 0
    SINGULAR = 1  # the constraint Jacobian Φ_p lost rank: L is singular (a dead point)
    NON_FINITE = 2  # a state became inf or NaN, or a parameter of the run is (then at t = 0)
    UNSTABLE_STEP = 3  # the fixed step is beyond the integrator's stability limit for the closed loop's fastest mode
    CANNOT_ASSEMBLE = 4  # the mechanism cannot assemble at the initial angle (Monte-Carlo draws)

    @property
    def label(self) -> str:
        return self.name.lower().replace("_", " ").replace("non finite", "non-finite")
