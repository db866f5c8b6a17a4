"""The closed loop ``plant + SMC`` as a pure function of a pytree: ``q̈ = f(t, q, q̇)``.

A :class:`ClosedLoop` holds everything numeric that defines the loop — the plant, the
controller's model, the gains, the reference and the loads — with the law's options as
static fields.  :func:`acceleration` is the right-hand side the integrators step;
:func:`observe` adds every force and signal a :class:`~jaxmech.simulate.Trajectory` saves.

At each state: the reference gives ``q_d, q̇_d, q̈_d, λ_d``; the controller's model gives
the law's ``U_m = Y1 φ − L s1 − Q^A`` (:func:`jaxmech.control.control`); the plant's
algebraic loops (force feedback, friction with the actual normal force) are solved
exactly (:func:`jaxmech.dynamics.solve_loads`), and the reduced dynamics give ``q̈``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from .control import Gains, control
from .dynamics import applied_force, solve_loads
from .kinematics import slider_positions
from .loads import Loads
from .model import Mechanism
from .reference import Reference, evaluate
from .terms import accelerations, model_terms


@partial(jax.tree_util.register_dataclass, data_fields=["plant", "controller", "gains", "reference", "loads"],
         meta_fields=["regressor", "switching"])
@dataclass(frozen=True)
class ClosedLoop:
    """A plant under the SMC.

    Attributes:
        plant: the simulated mechanism.
        controller: the controller's model of it; ``None``: the controller knows the plant.
        gains, reference: the law's gains and the desired motion and multiplier.
        loads: known slider forces (compensated) and friction (a disturbance), or ``None``.
        regressor: ``"reference"`` (Slotine–Li) or ``"desired"`` (Eq. 37); static.
        switching: ``"sat"``, ``"tanh"``, ``"softsat"`` or ``"sign"``; static.
    """

    plant: Mechanism
    controller: Mechanism | None
    gains: Gains
    reference: Reference
    loads: Loads | None
    regressor: str = "reference"
    switching: str = "sat"

    @property
    def model(self) -> Mechanism:
        """The controller's model (the plant itself when ``controller`` is ``None``)."""
        return self.plant if self.controller is None else self.controller


class Observation(NamedTuple):
    """The signals at one state (shapes for one sample; SI units, see :class:`~jaxmech.simulate.Trajectory`)."""

    Q: jax.Array
    q_d: jax.Array
    lam: jax.Array
    lam_d: jax.Array
    lam_c: jax.Array
    U: jax.Array
    tau: jax.Array
    s1: jax.Array
    f: jax.Array
    x: jax.Array
    friction: jax.Array
    normal: jax.Array


def _evaluate(system: ClosedLoop, t, q, qd):
    plant, loads = system.plant, system.loads
    q_d, qd_d, qdd_d, lam_d = evaluate(system.reference, t)
    terms = model_terms(plant, q, qd)
    terms_c = terms if system.controller is None else model_terms(system.controller, q, qd)
    known = loads.slider_force if loads is not None else 0.0
    ctrl = control(system.model, terms_c, system.gains, q, qd, q_d, qd_d, qdd_d, lam_d, known, system.regressor,
                   system.switching)
    G0 = ctrl.U_m
    if loads is not None and plant.geometry.sliders:
        G0 = G0 + applied_force(plant, terms.Q, loads.slider_force)
    sol = solve_loads(plant, terms, q, qd, G0, loads, ctrl.feedback)
    return accelerations(terms, sol.G), (terms, ctrl, sol, q_d, lam_d)


def acceleration(system: ClosedLoop, t, q, qd) -> jax.Array:
    """``q̈`` of the closed loop at time ``t`` [s] and state ``(q, q̇)``, shape ``(n−m,)`` [rad/s²]."""
    return _evaluate(system, t, q, qd)[0]


def observe(system: ClosedLoop, t, q, qd) -> Observation:
    """Every saved signal of the closed loop at ``(t, q, q̇)``."""
    _, (terms, ctrl, sol, q_d, lam_d) = _evaluate(system, t, q, qd)
    U = ctrl.U_m + ctrl.feedback.Phi_c.T @ sol.lam_c
    return Observation(Q=terms.Q, q_d=q_d, lam=sol.lam, lam_d=lam_d, lam_c=sol.lam_c, U=U, tau=terms.L.T @ U, s1=ctrl.s1,
                       f=-terms.Phi_Q.T @ sol.lam, x=slider_positions(system.plant, terms.Q), friction=sol.friction,
                       normal=sol.normal)
