"""The closed loop ``plant + SMC`` as a pure function of a pytree: ``q̈ = f(t, q, q̇)``.

A :class:`ClosedLoop` holds everything numeric that defines the loop — the plant, the
controller's model, the gains, the reference and the loads — with the law's options as
static fields.  :func:`acceleration` is the right-hand side the integrators step;
:func:`observe` adds every force and signal a :class:`~jaxmech.simulate.Trajectory` saves.

At each state: the reference gives ``q_d, q̇_d, q̈_d, λ_d``; the controller's model gives
the law's ``U_m = Y1 φ − L s1 − Q^A`` (Eq. 15); the plant's algebraic loops (force feedback,
friction with the actual normal force) are solved exactly, and the reduced dynamics give ``q̈``.

Two derivations of the same closed loop (static ``derivation``):

* ``"lean"`` (default; what ``simulate``, ``monte_carlo``, ``tune`` and the CLI run): from body
  kinematics along the manifold (:func:`jaxmech.kinematics.manifold_kinematics`) and sums over
  bodies (:mod:`jaxmech.lean`) — no ``M``, no Christoffel tensor, no projector.  The regressor is
  ``Y1 α = M L a + N1 v + N_G`` from the same sums.  When the controller knows the plant its model
  is evaluated once; when the two differ only in masses, inertias or ``g``
  (``shared_kinematics``, decided by :func:`jaxmech.kinematics.same_kinematics`) they share the
  kinematics, and ``P Φ_cᵀ = I``, ``Lᵀ Φ_cᵀ = 0`` are used exactly.
* ``"array"``: the array code (:func:`jaxmech.terms.model_terms`, :func:`jaxmech.control.control`,
  :func:`jaxmech.dynamics.solve_loads`), the analysis API and the reference the lean one is tested
  against (``tests/test_closed_loop.py``: equal to 1e-12 on every output).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _linalg
from .control import REGRESSORS, Gains, as_matrix, control, held_sat, switch
from .dynamics import _rows, applied_force, friction_loop, solve_loads
from .kinematics import ManifoldKinematics, manifold_kinematics, slider_positions
from .lean import Force, PlantResponse, body_sums, force, quadratic
from .loads import Loads
from .model import Mechanism, unknown_name
from .reference import Reference, evaluate
from .schedule import value_and_rate, value_at
from .terms import accelerations, model_terms

DERIVATIONS = ("lean", "array")


@partial(jax.tree_util.register_dataclass, data_fields=["plant", "controller", "gains", "reference", "loads", "regime"],
         meta_fields=["regressor", "switching", "shared_kinematics", "derivation"])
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
        shared_kinematics: the controller's model has the plant's kinematic parameters (it may differ in
            masses, inertias and ``g``), so the two share their kinematics; static.  Set it only where
            :func:`~jaxmech.kinematics.same_kinematics` says so (``simulate`` does); ``False`` is always right.
        derivation: ``"lean"`` (default) or ``"array"`` (see the module docstring); static.
        regime: ``None`` (the law as given), or the piece of ``sat``'s boundary layer the law is held in
            (:func:`~jaxmech.control.held_sat`: −1, +1 saturated, 0 linear beyond the edges too): the smooth
            extension of one piece, which :func:`jaxmech.integrators.exprb43_sat` steps; a traced scalar.
    """

    plant: Mechanism
    controller: Mechanism | None
    gains: Gains
    reference: Reference
    loads: Loads | None
    regressor: str = "reference"
    switching: str = "sat"
    shared_kinematics: bool = False
    derivation: str = "lean"
    regime: jax.Array | None = None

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


def _evaluate_array(system: ClosedLoop, t, q, qd):
    """``(q̈, Observation)`` from the array code."""
    plant, loads = system.plant, system.loads
    q_d, qd_d, qdd_d, lam_d = evaluate(system.reference, t)
    terms = model_terms(plant, q, qd)
    terms_c = terms if system.controller is None else model_terms(system.controller, q, qd)
    known = loads.slider_force if loads is not None else 0.0
    ctrl = control(system.model, terms_c, system.gains, q, qd, q_d, qd_d, qdd_d, lam_d, known, system.regressor,
                   system.switching, system.regime)
    G0 = ctrl.U_m
    if loads is not None and plant.geometry.sliders:
        G0 = G0 + applied_force(plant, terms.Q, loads.slider_force)
    sol = solve_loads(plant, terms, q, qd, G0, loads, ctrl.feedback)
    U = ctrl.U_m + ctrl.feedback.Phi_c.T @ sol.lam_c
    obs = Observation(Q=terms.Q, q_d=q_d, lam=sol.lam, lam_d=lam_d, lam_c=sol.lam_c, U=U, tau=terms.L.T @ U, s1=ctrl.s1,
                      f=-terms.Phi_Q.T @ sol.lam, x=slider_positions(plant, terms.Q), friction=sol.friction,
                      normal=sol.normal)
    return accelerations(terms, sol.G), obs


def kinematics(system: ClosedLoop, q) -> tuple[ManifoldKinematics, ManifoldKinematics]:
    """The plant's and the controller's :class:`~jaxmech.kinematics.ManifoldKinematics` at ``q`` (one
    object when they are shared), with the body Jacobians of every formulation the lean loop reads."""
    plant, loads = system.plant, system.loads
    shared = system.controller is None or system.shared_kinematics
    friction_on = bool(plant.geometry.sliders) and loads is not None and loads.friction
    forms = (("guide",) if friction_on else ()) + ((system.model.formulation,) if shared else ())
    kin = manifold_kinematics(plant, q, forms)
    return kin, (kin if shared else manifold_kinematics(system.model, q))


class _LawInputs(NamedTuple):
    q_d: jax.Array
    lam_d: jax.Array
    s1: jax.Array
    Y1: jax.Array
    LtY1: jax.Array
    sigma: jax.Array  # σ = s1ᵀ Lᵀ Y1, the switching function's argument before the division by ε


def _law_inputs(system: ClosedLoop, t, q, qd, kin_c, sums_c) -> _LawInputs:
    """The reference, the sliding surface, the regressor ``Y1`` and ``σ`` of the law (Eq. 15) on the controller's model."""
    gains, k, dtype = system.gains, system.plant.dof, q.dtype
    shared = system.controller is None or system.shared_kinematics
    q_d, qd_d, qdd_d, lam_d = evaluate(system.reference, t)
    Lam_value, Lam_rate = value_and_rate(gains.Lambda, q, qd)  # Λ and dΛ/dt (None for a constant Λ)
    Lam = as_matrix(Lam_value, k, dtype)
    e, e_dot = q - q_d, qd - qd_d
    s1 = e_dot + Lam @ e
    if system.regressor == "reference":
        v, a = qd_d - Lam @ e, qdd_d - Lam @ e_dot
        if Lam_rate is not None:  # q̈_r, the exact derivative of q̇_r = q̇_d − Λ(q) e
            a = a - Lam_rate * e
    elif system.regressor == "desired":
        v, a = qd_d, qdd_d
    else:
        raise ValueError(unknown_name("regressor", system.regressor, REGRESSORS))
    inv_alpha = 1.0 / gains.alpha
    Y1 = (sums_c.ML @ a + quadratic(sums_c.MH, qd, v) + sums_c.NG) * inv_alpha  # (n,): Y1 α = M L a + N1 v + N_G
    if shared:  # the plant's own L: Lᵀ Y1 from the reduced sums
        LtY1 = (sums_c.A @ a + quadratic(sums_c.Gamma, qd, v) + sums_c.dV) * inv_alpha
    else:
        LtY1 = kin_c.L.T @ Y1
    return _LawInputs(q_d, lam_d, s1, Y1, LtY1, s1 @ LtY1)


def switch_argument(system: ClosedLoop, t, q, qd) -> jax.Array:
    """``σ/ε`` at ``(t, q, q̇)``: the argument of the law's switching function (``sat``'s boundary layer is
    ``|σ/ε| < 1``), from the lean derivation (:func:`jaxmech.integrators.exprb43_sat` locates the layer's edges with it)."""
    _, kin_c = kinematics(system, q)
    sums_c = body_sums(system.model, kin_c)
    return _law_inputs(system, t, q, qd, kin_c, sums_c).sigma / value_at(system.gains.eps, q)


def _evaluate_lean(system: ClosedLoop, t, q, qd, kin_pair=None):
    """``(q̈, Observation)`` from the body sums; ``kin_pair``: :func:`kinematics` at ``q`` if already evaluated."""
    plant, gains, loads, controller = system.plant, system.gains, system.loads, system.model
    geo = plant.geometry
    m, k, ns = plant.m, plant.dof, len(geo.sliders)
    dtype = q.dtype
    friction_on = bool(ns) and loads is not None and loads.friction
    is_plant = system.controller is None
    shared = is_plant or system.shared_kinematics

    kin, kin_c = kinematics(system, q) if kin_pair is None else kin_pair
    sums = body_sums(plant, kin)
    sums_c = sums if is_plant else body_sums(controller, kin_c)
    dyn = PlantResponse(kin, sums, qd)

    # the control law (Eq. 15) on the controller's model
    law = _law_inputs(system, t, q, qd, kin_c, sums_c)
    q_d, lam_d, s1, Y1, LtY1, sigma = law.q_d, law.lam_d, law.s1, law.Y1, law.LtY1, law.sigma
    x = sigma / value_at(gains.eps, q)
    phi = -value_at(gains.alpha_bar, q) * (switch(system.switching, x) if system.regime is None
                                           else held_sat(system.regime, x))
    U_m = Y1 * phi - kin_c.L @ s1
    known_load = loads is not None and bool(ns)
    if known_load:
        load = jnp.broadcast_to(jnp.asarray(loads.slider_force, dtype), (ns,))
        U_m = U_m - kin_c.slider_J.T @ load  # the compensation −Q^A of the known load
    if shared:  # G0 = Y1 φ − L s1 (a known load is compensated exactly: −Q^A + Q^A)
        L_p = kin.L[:m]
        G0 = Force(LtY1 * phi - (L_p.T @ L_p + jnp.eye(k, dtype=dtype)) @ s1, Y1[:m] * phi - L_p @ s1)
    else:
        G0 = force(kin, U_m + kin.slider_J.T @ load if known_load else U_m)  # and the load on the plant

    # the force-feedback loop λ_c = λ_d − K(λ − λ_d) and the friction loop (as dynamics.solve_loads)
    K = as_matrix(value_at(gains.K, q), m, dtype)
    eye_m = jnp.eye(m, dtype=dtype)
    lam_d_m = jnp.broadcast_to(lam_d, (m,)).astype(dtype)
    Phi_c = kin_c.Phi_Q
    Phi_F = None if shared else force(kin, Phi_c.T)  # Φ_cᵀ as the plant reads it
    lam0 = dyn.multipliers(G0)
    C = eye_m if shared else dyn.response(Phi_F)  # P Φ_cᵀ (= I with the plant's own Φ)
    lhs_inv = _linalg.inv(eye_m + K @ C)
    E0 = lhs_inv @ ((eye_m + K) @ lam_d_m - K @ lam0)
    friction = jnp.zeros((ns,), dtype)
    normal = jnp.zeros((ns,), dtype)
    lam_c = E0
    G_motion = G0
    if friction_on:
        Jx = force(kin, kin.slider_J.T)  # (k, ns), (m, ns)
        E1 = lhs_inv @ (-K @ dyn.response(Jx))
        sums_g = sums if plant.formulation == "guide" else body_sums(plant, kin, "guide")
        rows = geo.guide_rows
        # normal force N = −λ_guide[rows], affine in the friction forces F: N = a + B F
        if shared:  # P_g Φᵀ = I
            a_N = -_rows(dyn.multipliers(G0, sums_g) + E0, rows)
            B_N = -_rows(dyn.response(Jx, sums_g) + E1, rows)
        else:
            a_N = -_rows(dyn.multipliers(G0 + Phi_F @ E0, sums_g), rows)
            B_N = -_rows(dyn.response(Jx, sums_g) + dyn.response(Phi_F, sums_g) @ E1, rows)
        normal, friction = friction_loop(loads, a_N, B_N, Jx.reduced.T @ qd)  # v_s = ∂x_s/∂Q L q̇
        lam_c = E0 + E1 @ friction
        G_motion = G0 + Jx @ friction
    if shared:  # Lᵀ Φᵀ = 0 and P Φᵀ = I: λ_c moves nothing and adds to λ one for one
        qdd = dyn.acceleration(G_motion)
        lam = dyn.multipliers(G_motion) + lam_c
    else:
        G = G_motion + Phi_F @ lam_c
        qdd = dyn.acceleration(G)
        lam = dyn.multipliers(G)
    U = U_m + Phi_c.T @ lam_c
    obs = Observation(Q=kin.Q, q_d=q_d, lam=lam, lam_d=lam_d, lam_c=lam_c, U=U, tau=kin.L.T @ U, s1=s1,
                      f=-kin.Phi_Q.T @ lam, x=kin.slider_x, friction=friction, normal=normal)
    return qdd, obs


def evaluate_closed_loop(system: ClosedLoop, t, q, qd, kin_pair=None) -> tuple[jax.Array, Observation]:
    """``(q̈, Observation)`` at ``(t, q, q̇)`` by the system's ``derivation``.

    ``kin_pair`` (lean only): :func:`kinematics` ``(system, q)`` if already evaluated; it depends on ``q``
    and the models only, so variants of the law or the loads on the same models can share it.
    """
    if system.derivation == "lean":
        return _evaluate_lean(system, t, q, qd, kin_pair)
    if system.derivation == "array":
        return _evaluate_array(system, t, q, qd)
    raise ValueError(unknown_name("derivation", system.derivation, DERIVATIONS))


def acceleration(system: ClosedLoop, t, q, qd) -> jax.Array:
    """``q̈`` of the closed loop at time ``t`` [s] and state ``(q, q̇)``, shape ``(n−m,)`` [rad/s²]."""
    return evaluate_closed_loop(system, t, q, qd)[0]


def observe(system: ClosedLoop, t, q, qd) -> Observation:
    """Every saved signal of the closed loop at ``(t, q, q̇)``."""
    return evaluate_closed_loop(system, t, q, qd)[1]
