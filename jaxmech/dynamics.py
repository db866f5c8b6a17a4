"""Forward dynamics, multipliers and constraint forces under applied loads and friction.

The multipliers are affine in the applied generalised force (:class:`~jaxmech.terms.ModelTerms`),
and so are the guide normal forces.  That makes the two algebraic loops of a closed-loop
step exactly solvable:

* force feedback ``λ_c = λ_d − K(λ − λ_d)`` with ``λ`` depending on ``Φ_Qᵀλ_c``
  (paper Eqs. 15-17; ``docs/theory.md``, "The exact force loop"): a linear solve;
* Coulomb friction ``F = −μ|N| sgn(v)`` with ``N`` the guide reaction that itself
  depends on ``F``: a piecewise-linear equation in ``N``, solved by a fixed number of
  Newton steps, which is exact once the sign of each ``N`` is found (the first step for
  any ``μ`` small enough that ``|∂N/∂F| μ < 1``; four steps are taken).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _linalg
from .kinematics import slider_jacobian
from .loads import Loads, friction_force
from .model import Mechanism
from .terms import ModelTerms, accelerations, model_terms

NEWTON_STEPS = 4


def applied_force(mech: Mechanism, Q, slider_force) -> jax.Array:
    """``Q^A = Σ_s f_s ∂x_s/∂Q`` for forces ``f_s`` along ``+x`` on the sliders [N]."""
    J = slider_jacobian(mech, Q)
    return J.T @ jnp.broadcast_to(jnp.asarray(slider_force, J.dtype), (J.shape[0],))


class LoopSolution(NamedTuple):
    """The algebraic part of one state: total generalised force and the forces it makes."""

    G: jax.Array  # total applied generalised force (U + Q^A + friction), shape (n,)
    lam: jax.Array  # multipliers λ, shape (m,)
    lam_c: jax.Array  # force command λ_c (zeros without force feedback), shape (m,)
    friction: jax.Array  # friction force on each slider along +x [N]
    normal: jax.Array  # guide normal reaction on each slider (+ pushes up) [N]


class ForceFeedback(NamedTuple):
    """``U ∋ Φ_cᵀ λ_c`` with ``λ_c = λ_d − K(λ − λ_d)`` (Eq. 16); ``Φ_c`` the controller's Jacobian."""

    Phi_c: jax.Array
    K: jax.Array
    lam_d: jax.Array


def _guide_terms(mech: Mechanism, terms: ModelTerms, q, qd) -> ModelTerms:
    if mech.formulation == "guide":
        return terms
    return model_terms(mech.with_formulation("guide"), q, qd)


def solve_loads(
    mech: Mechanism,
    terms: ModelTerms,
    q,
    qd,
    G0,
    loads: Loads | None = None,
    feedback: ForceFeedback | None = None,
) -> LoopSolution:
    """Solve the force-feedback and friction loops exactly at one state of the plant ``mech``.

    Args:
        terms: :func:`~jaxmech.terms.model_terms` of the plant at ``(q, q̇)``.
        G0: applied generalised force without friction and without ``Φ_cᵀλ_c`` [N, N·m].
        loads: friction model; ``None`` or ``friction=False`` means none.
        feedback: the force loop of the controller, or ``None``.
    """
    geo = mech.geometry
    m, dtype = mech.m, terms.M.dtype
    ns = len(geo.sliders)
    Jx = slider_jacobian(mech, terms.Q) if ns else jnp.zeros((0, mech.n), dtype)
    lam0 = terms.P @ (G0 - terms.bias)
    if feedback is not None:
        K = feedback.K
        I = jnp.eye(m, dtype=dtype)
        C = terms.P @ feedback.Phi_c.T  # = I when controller and plant share the geometry
        D = terms.P @ Jx.T
        lhs = I + K @ C
        E0 = _linalg.solve(lhs, (I + K) @ feedback.lam_d - K @ lam0)
        E1 = _linalg.solve(lhs, -K @ D) if ns else jnp.zeros((m, 0), dtype)
        Phi_c = feedback.Phi_c
    else:
        E0, E1 = jnp.zeros((m,), dtype), jnp.zeros((m, ns), dtype)
        Phi_c = jnp.zeros((m, mech.n), dtype)

    friction = jnp.zeros((ns,), dtype)
    normal = jnp.zeros((ns,), dtype)
    if ns and loads is not None and loads.friction:
        gt = _guide_terms(mech, terms, q, qd)
        # normal force N = -λ_guide[rows], affine in the friction forces F: N = a + B F
        a = -_rows(gt.P @ (G0 - gt.bias) + gt.P @ Phi_c.T @ E0, geo.guide_rows)
        B = -_rows(gt.P @ Jx.T + gt.P @ Phi_c.T @ E1, geo.guide_rows)
        normal, friction = friction_loop(loads, a, B, Jx @ terms.Qd)
    lam_c = E0 + E1 @ friction
    G = G0 + Jx.T @ friction + Phi_c.T @ lam_c
    lam = terms.P @ (G - terms.bias)
    return LoopSolution(G, lam, lam_c if feedback is not None else jnp.zeros((m,), dtype), friction, normal)


def friction_loop(loads: Loads, a, B, v):
    """``(N, F)`` solving ``N = a + B F(N, v)`` with ``F`` the friction of :func:`~jaxmech.loads.friction_force`.

    ``a, B``: the guide normal forces' affine dependence on the friction forces; ``v``: the slider
    velocities.  Newton's method on the piecewise-linear equation, :data:`NEWTON_STEPS` steps.
    """
    ns = v.shape[0]
    mu = jnp.broadcast_to(loads.coulomb, (ns,))
    slip = jnp.tanh(v / loads.smoothing)
    N = a - B @ (jnp.broadcast_to(loads.viscous, (ns,)) * v)
    for _ in range(NEWTON_STEPS):
        residual = N - a - B @ friction_force(loads, N, v)
        jac = jnp.eye(ns, dtype=v.dtype) + B * (mu * jnp.sign(N) * slip)[None, :]
        N = N - _linalg.solve(jac, residual)
    return N, friction_force(loads, N, v)


def _solve_open_loop(mech, q, qd, U, loads):
    terms = model_terms(mech, q, qd)
    U = jnp.asarray(U, terms.M.dtype)
    G0 = U
    if loads is not None:
        G0 = U + applied_force(mech, terms.Q, loads.slider_force)
    return terms, solve_loads(mech, terms, q, qd, G0, loads, None)


def forward_dynamics(mech: Mechanism, q, qd, U, loads: Loads | None = None):
    """``q̈`` of the reduced dynamics ``A q̈ = Lᵀ(Q^A + U − N_C Q̇ − N_G − M L̇ q̇)`` (Eq. 9), shape ``(n−m,)``.

    Args:
        q, qd: independent coordinates and velocities, shape ``(n−m,)`` [rad, rad/s].
        U: generalised control force on all ``n`` coordinates [N·m or N].
        loads: slider forces and friction (:class:`~jaxmech.loads.Loads`), or ``None``.
    """
    terms, sol = _solve_open_loop(mech, q, qd, U, loads)
    return accelerations(terms, sol.G)


def multipliers(mech: Mechanism, q, qd, U, loads: Loads | None = None):
    """Lagrange multipliers ``λ`` (shape ``(m,)``) such that ``M Q̈ + N_C Q̇ + N_G = Q^A + U − Φ_Qᵀλ``.

    What ``λ`` means depends on the formulation (``docs/theory.md``, "What λ means"): ``"paper"``, the vertical
    pin force at the crank-side joint [N]; ``"guide"``, minus the guide's normal force.
    """
    return _solve_open_loop(mech, q, qd, U, loads)[1].lam


def constraint_forces(mech: Mechanism, q, qd, U, loads: Loads | None = None):
    """``F = −Φ_Qᵀ λ`` (Eq. 3), shape ``(n,)``: the paper's ``f_1 … f_n``."""
    terms, sol = _solve_open_loop(mech, q, qd, U, loads)
    return -terms.Phi_Q.T @ sol.lam


def normal_forces(mech: Mechanism, q, qd, U, loads: Loads | None = None):
    """Guide normal reaction on each slider [N] (positive pushes the slider up): ``−λ_guide`` of its guide row."""
    lam = multipliers(mech.with_formulation("guide"), q, qd, U, loads)
    return -_rows(lam, mech.geometry.guide_rows)


def _rows(x, rows):
    """``x[rows]`` for a static tuple of rows, as slices (not a gather: see :mod:`jaxmech._scalarize`)."""
    return jnp.stack([x[i] for i in rows])
