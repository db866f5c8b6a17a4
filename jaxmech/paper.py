"""The paper's simulation cases, written once: gains, desired force, moves, steps and the robustness spread.

The chapter (*Force/Motion Sliding Mode Control of Three Typical Mechanisms*, §4) gives
``Λ = 5``, ``ᾱ = α = 1`` and ``λ_d = 15`` for all three mechanisms, the moves
``θ: 4.712 → 5.76`` (slider-crank, toggle) and ``π → 4.712`` (quick-return; declared with each
geometry as ``q0``, ``q_target``), and a friction case for the toggle.  It gives no ``K`` or
``ε``; the values used here (the :class:`~jaxmech.control.Gains` defaults) and the reasons for
them, the steps, and the robustness study's spreads are in ``docs/parameters.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .control import Gains
from .loads import Loads
from .mechanisms import mechanism
from .model import Mechanism
from .montecarlo import Spread
from .reference import Reference, quintic, setpoint
from .simulate import Trajectory, save_stride, simulate

GAINS = Gains()
"""Λ = 5, ᾱ = α = 1 (the paper's), K = 20, ε = 0.05 (this project's choice)."""

LAMBDA_D = 15.0
"""The desired multiplier λ_d [N] of all three simulations."""

EPS_THIN = 0.005
"""The thinner boundary layer shown beside ε = 0.05 for the slider-crank (Fig. 5-6)."""

TOGGLE_FRICTION = 0.3
"""Coulomb μ on the toggle's slider B in its friction case (the paper's f_r)."""

T_FINAL = 2.0
"""Horizon of every reproduced run [s]."""

SAVE_DT = 0.005
"""Sample interval of saved trajectories and metrics [s]."""

DT = {"slider_crank": 1e-3, "quick_return": 1e-3, "toggle": 1e-4}
"""Step of the reproduced figures [s] with each mechanism's :data:`INTEGRATOR`, converged (``docs/parameters.md``:
the error against a reference).  The quick-return's boundary layer at ε = 0.05 has a mode of up to 1.35e6 1/s
on its move: RK4 is stable there only below 2.06e-6 s (``jaxmech.stability``; at 1e-4 s it was 1.5e-3 rad off),
so the quick-return takes ``exprb43_sat`` at 1 ms (``docs/integrators.md``: θ within 7.2e-9 rad of RK4 at 0.5 µs
over the 2 s, 3.8e-11 rad at the 0.25 ms of its dt/4 check; ``benchmarks/stiff_integrators.py --table``)."""

INTEGRATOR = {"slider_crank": "rk4", "quick_return": "exprb43_sat", "toggle": "rk4"}
"""Integrator of each mechanism's reproduced figures at :data:`DT`.  The toggle stays on RK4 at 0.1 ms: ``exprb43``
holds 1.7e-7 rad at 1 ms on its nominal move, but its friction case needs 0.2 ms (8.4e-6 rad at 1 ms), where it
costs about what RK4 at 0.1 ms does (``docs/integrators.md``)."""

THIN_LAYER_DT = 2e-4
"""RK4 step of the thin-layer slider-crank case [s]: at ε = 0.005 its layer's mode (3.2e3 1/s) needs
dt ≤ 0.88 ms, so the mechanism's 1 ms is beyond RK4's stability limit (the step check flags it); at 2e-4 s
θ(t) is within 2e-9 rad of RK4 at 2e-5 s."""

RK4_DT = {"slider_crank": 1e-3, "quick_return": 1e-6, "toggle": 2e-4}
"""An RK4 step [s] the step check accepts on every drawn plant of the robustness study (the benchmarks' per-step
costs and their RK4 tuning studies take it).  The quick-return's heavier drawn plants (masses
+20 %) have a layer mode of 1.39e6 1/s, beyond RK4 at 2 µs (the check flags them), so it takes 1 µs."""

ROBUST_DT = {**RK4_DT, "quick_return": 1e-3}
"""Step of the robustness and tuning runs [s] with each mechanism's :data:`ROBUST_INTEGRATOR` (:data:`RK4_DT` where
that is RK4; their figures and the tuned losses are checked at a quarter of it)."""

ROBUST_INTEGRATOR = {"slider_crank": "rk4", "quick_return": "exprb43_sat", "toggle": "rk4"}
"""Integrator of the robustness and tuning runs at :data:`ROBUST_DT`.  The quick-return takes ``exprb43_sat`` at 1 ms,
as its reproduced case does: on 16 drawn plants (masses ±20 %, μ ∈ [0, 0.5]) its θ(t) is within 2.4e-6 rad of RK4 at
0.5 µs (median 1.2e-7), and within 4.3e-8 rad at 0.1 ms, where RK4 at 1 µs is 1.5e-7 rad off
(``docs/integrators.md``; ``benchmarks/stiff_integrators.py --drawn 16``)."""

MASS_SPREAD = 0.2
"""Relative spread of every body mass in the robustness study (uniform, ±20 %)."""

FRICTION_RANGE = (0.0, 0.5)
"""Coulomb μ on every slider in the robustness study (uniform)."""


def reference(mech: Mechanism, as_move: bool = False) -> Reference:
    """The set-point of the paper's simulation of ``mech``: its target angle and λ_d = 15 N.

    ``as_move``: the same ``q_d(t)`` written as a minimum-jerk move from the target to itself (kind ``"quintic"``:
    ``q_d`` the target and ``q̇_d``, ``q̈_d`` zero, exactly), whose runs compile the same programs as those of a real
    move (``jaxmech reproduce`` runs the paper's rows so, and its tuned moves reuse their programs)."""
    if as_move:
        return quintic(mech.geometry.q_target, mech.geometry.q_target, 1.0, LAMBDA_D)
    return setpoint(mech.geometry.q_target, LAMBDA_D)


def robustness_spread(mech: Mechanism) -> Spread:
    """Masses ±20 % and, where the mechanism has sliders, friction μ ∈ [0, 0.5] (the paper's "parametric variation")."""
    friction = FRICTION_RANGE if mech.geometry.sliders else None
    return Spread(relative={k: MASS_SPREAD for k in mech.geometry.masses}, friction=friction)


@dataclass(frozen=True)
class Case:
    """One reproduced simulation: a mechanism at the paper's gains with a boundary layer, a step and loads."""

    key: str
    mechanism: str
    eps: float
    friction: bool = False
    step: float | None = None
    """RK4 step [s] where the case needs a smaller one than its mechanism's :data:`DT` (with RK4)."""

    @property
    def dt(self) -> float:
        return DT[self.mechanism] if self.step is None else self.step

    @property
    def integrator(self) -> str:
        """:data:`INTEGRATOR` of the mechanism, RK4 for a case with its own :attr:`step`."""
        return INTEGRATOR[self.mechanism] if self.step is None else "rk4"

    @property
    def gains(self) -> Gains:
        return Gains(eps=self.eps)

    def run(self, refine: int = 1, compiler_options: dict | None = None,
            as_move: bool = False) -> tuple[Mechanism, Gains, Trajectory]:
        """The case at its step ``dt / refine`` (``refine > 1``: the check that its figures are converged), sampled
        every :data:`SAVE_DT`, with its :attr:`integrator` (the check at ``dt / refine`` uses the same one);
        ``compiler_options`` as :func:`jaxmech.simulate`'s; ``as_move`` as :func:`reference`'s."""
        mech = mechanism(self.mechanism)
        loads = Loads(coulomb=np.array([TOGGLE_FRICTION, 0.0])) if self.friction else None
        dt = self.dt / refine
        traj = simulate(mech, self.gains, reference(mech, as_move), t_final=T_FINAL, dt=dt,
                        save_every=save_stride(T_FINAL, dt, SAVE_DT), loads=loads, integrator=self.integrator,
                        traced_stride=True, compiler_options=compiler_options)  # the refined run shares the compilation
        return mech, self.gains, traj


CASES = (
    Case("slider_crank", "slider_crank", GAINS.eps),
    Case("slider_crank_thin_layer", "slider_crank", EPS_THIN, step=THIN_LAYER_DT),
    Case("quick_return", "quick_return", GAINS.eps),
    Case("toggle", "toggle", GAINS.eps),
    Case("toggle_friction", "toggle", GAINS.eps, friction=True),
)
"""The cases behind Figures 5-11."""
