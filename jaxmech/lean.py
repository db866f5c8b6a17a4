"""The model terms the closed loop reads, as sums over bodies (no ``n × n`` matrix, no tensor over ``Q``).

The array code (:mod:`jaxmech.terms`, :func:`jaxmech.dynamics.solve_loads`) forms ``M``, the
Christoffel tensor and the projector ``P``; this module evaluates the same quantities from the body
kinematics along the manifold (:func:`jaxmech.kinematics.manifold_kinematics`), with far fewer
operations.  With ``W_b = diag(m_b, m_b, I_b)``, ``J_b = ∂c_b/∂Q``, ``j_b = dc_b/dq`` and
``H_b = d²c_b/dq²``:

* ``M L = Σ_b J_bᵀ W_b j_b`` (``n × k``), ``N1 v = (M L̇ + N_C L) v = Σ_b J_bᵀ W_b H_b[q̇, v]``
  (from ``M Q̈ + N_C Q̇ = Σ_b J_bᵀ W_b c̈_b`` with ``c̈_b = j_b q̈ + H_b[q̇, q̇]``: Lagrange's
  equations with the Christoffel-form ``N_C``), ``N_G = g Σ_b m_b ∂y_b/∂Q``;
* the reduced inertia ``A = Lᵀ M L = Σ_b j_bᵀ W_b j_b`` and bias ``Lᵀ N1 q̇ + Lᵀ N_G``, so
  ``q̈ = A⁻¹(LᵀG − bias)`` for an applied generalised force ``G``;
* the multipliers from the dependent rows alone: ``Φ_pᵀ λ = [G − N_G − N1 q̇ − M L q̈]_p`` (an
  ``m × m`` closed-form solve), affine in ``G`` as ``P(G − bias)`` is.

:func:`jaxmech.closed_loop.acceleration` composes these with the control law.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _linalg
from .kinematics import ManifoldKinematics
from .model import Mechanism

Array = jax.Array


class BodySums(NamedTuple):
    """A model's inertial terms at one state, as sums over bodies."""

    A: Array  # (k, k) reduced inertia Σ_b j_bᵀ W_b j_b = Lᵀ M L
    Gamma: Array  # (k, k, k) Σ_b j_bᵀ W_b H_b: Lᵀ N1 v = Gamma[q̇, v]
    dV: Array  # (k,) g Σ_b m_b ∂y_b/∂q = Lᵀ N_G
    ML: Array  # (n, k) M L = Σ_b J_bᵀ W_b j_b
    MH: Array  # (n, k, k) Σ_b J_bᵀ W_b H_b: N1 v = MH[q̇, v]
    NG: Array  # (n,) N_G = g Σ_b m_b ∂y_b/∂Q


def body_sums(mech: Mechanism, kin: ManifoldKinematics, formulation: str | None = None) -> BodySums:
    """:class:`BodySums` of ``mech``'s masses on the kinematics ``kin`` (its ``J`` of ``formulation``).

    The reduced terms are summed from ``j_b`` and ``H_b`` directly (fewer operations than ``Lᵀ`` of the
    ``Q``-space ones, which only the multipliers' dependent rows and a controller on other kinematics read).
    """
    formulation = mech.formulation if formulation is None else formulation
    bodies = mech.geometry.bodies(kin.Q, mech.params, formulation)
    mass = jnp.stack([b.mass for b in bodies])
    inertia = jnp.stack([b.inertia for b in bodies])
    J = kin.J[formulation]
    W = jnp.stack([mass, mass, inertia], axis=-1)  # (nb, 3)
    Wj = W[:, :, None] * kin.j
    WH = W[:, :, None, None] * kin.H
    g = mech.params.get("g", 0.0)
    return BodySums(A=jnp.einsum("bci,bck->ik", kin.j, Wj), Gamma=jnp.einsum("bci,bckl->ikl", kin.j, WH),
                    dV=g * (mass @ kin.j[:, 1, :]), ML=jnp.einsum("bcn,bck->nk", J, Wj),
                    MH=jnp.einsum("bcn,bckl->nkl", J, WH), NG=g * (mass @ J[:, 1, :]))


def quadratic(T, u, w):
    """``Σ_il T[..., i, l] u_i w_l``."""
    return T.reshape(*T.shape[:-2], -1) @ jnp.outer(u, w).reshape(-1)


class Force(NamedTuple):
    """A generalised force ``G`` as the plant reads it: ``LᵀG`` (moves ``q``) and ``G_p`` (the dependent rows).

    The two are all that ``q̈`` and ``λ`` depend on; a force known only through them (``LᵀY1`` from the
    reduced sums) needs no ``n``-vector.  Columns for a matrix of forces.
    """

    reduced: Array  # (k,) or (k, c)
    dependent: Array  # (m,) or (m, c)

    def __add__(self, other):
        return Force(self.reduced + other.reduced, self.dependent + other.dependent)

    def __matmul__(self, x):
        """The forces of the columns combined by ``x``."""
        return Force(self.reduced @ x, self.dependent @ x)


def force(kin: ManifoldKinematics, G) -> Force:
    """A full generalised force ``G`` (shape ``(n,)`` or ``(n, c)``) on the kinematics ``kin``."""
    return Force(kin.L.T @ G, G[:kin.Phi_Q.shape[0]])


class PlantResponse:
    """The plant's affine response to an applied generalised force at one state ``(q, q̇)``."""

    def __init__(self, kin: ManifoldKinematics, sums: BodySums, qd):
        self.kin, self.sums, self.qd, self.m = kin, sums, qd, kin.Phi_Q.shape[0]
        self.A_inv = _linalg.inv(sums.A)
        self.bias = quadratic(sums.Gamma, qd, qd) + sums.dV

    def acceleration(self, F: Force):
        """``q̈ = A⁻¹(LᵀG − Lᵀ N1 q̇ − Lᵀ N_G)``."""
        return self.A_inv @ (F.reduced - self.bias)

    def multipliers(self, F: Force, sums: BodySums | None = None):
        """``λ = Φ_p⁻ᵀ[G − N_G − N1 q̇ − M L q̈]_p`` (``sums``: another formulation's, for its ``λ``)."""
        s, m = (self.sums if sums is None else sums), self.m
        rhs = F.dependent - s.NG[:m] - quadratic(s.MH[:m], self.qd, self.qd) - s.ML[:m] @ self.acceleration(F)
        return self.kin.Phi_p_inv.T @ rhs

    def response(self, F: Force, sums: BodySums | None = None):
        """``P G``: the multipliers' response to generalised forces (columns of ``F`` for a matrix)."""
        s = self.sums if sums is None else sums
        return self.kin.Phi_p_inv.T @ (F.dependent - s.ML[:self.m] @ (self.A_inv @ F.reduced))
