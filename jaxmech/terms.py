"""The dynamics terms of a mechanism in full coordinates, derived by autodiff (the analysis API).

* ``M(Q) = Σ_b m_b J_bᵀJ_b + I_b J_θbᵀJ_θb`` (paper Eq. 3) from the body Jacobians,
* ``N_C(Q, Q̇)`` from the Christoffel symbols of ``M``, so that ``Ṁ − 2 N_C`` is
  skew-symmetric (Property 2, Appendix A),
* ``N_G = ∂V/∂Q`` (Eq. 2), the energies,
* the reduced dynamics ``A q̈ + Lᵀ(M L̇ + N_C L) q̇ + Lᵀ N_G = Lᵀ(Q^A + U)``, ``A = LᵀML``
  (Eqs. 9–12), and the affine maps from the applied force to ``q̈`` and ``λ``
  (:func:`model_terms`).

Sign convention (``docs/theory.md``): the physical one,
``M Q̈ + N_C Q̇ + N_G = Q^A + U − Φ_Qᵀ λ`` with ``M`` positive definite; the paper prints
``M, N_C, N_G, Q^A`` with the opposite overall sign (``docs/paper-errata.md``, item 1).

These are small-array expressions meant to be read, inspected and tested; the closed loop
evaluates the same quantities in a leaner form (:mod:`jaxmech.closed_loop`).
Units: SI throughout (kg, m, rad, s, N, N·m).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _linalg
from .kinematics import body_coordinates, constraint_jacobian, full_coordinates, velocity_map_at
from .model import Array, Mechanism


def _body_inertias(mech: Mechanism, Q):
    bodies = mech.geometry.bodies(Q, mech.params, mech.formulation)
    return jnp.stack([b.mass for b in bodies]), jnp.stack([b.inertia for b in bodies])


def mass_matrix(mech: Mechanism, Q) -> Array:
    """``M(Q) = Σ_b m_b (J_xᵀJ_x + J_yᵀJ_y) + I_b J_θᵀJ_θ``, shape ``(n, n)`` [kg, kg·m, kg·m²].

    ``J`` are the body Jacobians from autodiff of the bodies' positions.  Paper Eqs. (27),
    (38), (46) print ``−M`` (``docs/paper-errata.md``, item 1).
    """
    Q = jnp.asarray(Q)
    J = jax.jacfwd(lambda Q_: body_coordinates(mech, Q_))(Q)  # (bodies, 3, n)
    mass, inertia = _body_inertias(mech, Q)
    weights = jnp.stack([mass, mass, inertia], axis=-1)  # (bodies, 3)
    return jnp.einsum("bk,bki,bkj->ij", weights, J, J)


def christoffel(mech: Mechanism, Q) -> Array:
    """Christoffel symbols of the first kind ``c[k, j, i] = ½(∂m_kj/∂Q_i + ∂m_ki/∂Q_j − ∂m_ij/∂Q_k)``."""
    dM = jax.jacfwd(lambda Q_: mass_matrix(mech, Q_))(jnp.asarray(Q))  # dM[k, j, i] = ∂m_kj/∂Q_i
    return 0.5 * (dM + jnp.swapaxes(dM, 1, 2) - jnp.transpose(dM, (2, 1, 0)))


def coriolis_matrix(mech: Mechanism, Q, Qd) -> Array:
    """``N_C(Q, Q̇)[k, j] = Σ_i c[k, j, i] Q̇_i`` (Christoffel form, so Property 2 holds), shape ``(n, n)``."""
    return christoffel(mech, Q) @ jnp.asarray(Qd)


def potential_energy(mech: Mechanism, Q) -> Array:
    """``V(Q) = Σ_b m_b g y_b`` [J]; ``g`` is the parameter ``"g"`` (0 for horizontal mechanisms)."""
    bodies = mech.geometry.bodies(jnp.asarray(Q), mech.params, mech.formulation)
    return mech.params.get("g", 0.0) * sum(b.mass * b.y for b in bodies)


def gravity_vector(mech: Mechanism, Q) -> Array:
    """``N_G(Q) = ∂V/∂Q``, shape ``(n,)`` [N or N·m]."""
    return jax.grad(lambda Q_: potential_energy(mech, Q_))(jnp.asarray(Q, dtype=jnp.result_type(float)))


def kinetic_energy(mech: Mechanism, Q, Qd) -> Array:
    """``T = ½ Q̇ᵀ M(Q) Q̇`` [J]."""
    Qd = jnp.asarray(Qd)
    return 0.5 * Qd @ mass_matrix(mech, Q) @ Qd


def energy(mech: Mechanism, q, qd) -> Array:
    """Total mechanical energy ``T + V`` [J] at the reduced state ``(q, q̇)``."""
    Q = full_coordinates(mech, q)
    Qd = velocity_map_at(mech, Q) @ jnp.atleast_1d(jnp.asarray(qd))
    return kinetic_energy(mech, Q, Qd) + potential_energy(mech, Q)


def reduced_inertia(mech: Mechanism, q) -> Array:
    """``A(q) = Lᵀ M L``, shape ``(n−m, n−m)`` [kg·m²] (Eq. 12)."""
    Q = full_coordinates(mech, q)
    L = velocity_map_at(mech, Q)
    return L.T @ mass_matrix(mech, Q) @ L


class ModelTerms(NamedTuple):
    """Everything the dynamics needs at one reduced state, evaluated once.

    The dynamics are affine in the applied generalised force ``G = Q^A + U``:
    ``q̈ = A⁻¹ Lᵀ (G − bias)`` and ``λ = P (G − bias)`` with
    ``bias = N_C Q̇ + N_G + M L̇ q̇`` and ``P = (Φ_QΦ_Qᵀ)⁻¹Φ_Q (I − M L A⁻¹ Lᵀ)``.
    """

    Q: Array
    Qd: Array
    M: Array
    L: Array
    Ld: Array
    Nc: Array
    gravity: Array
    Phi_Q: Array
    A: Array
    bias: Array
    P: Array


def model_terms(mech: Mechanism, q, qd) -> ModelTerms:
    """Evaluate ``M, L, L̇, N_C, N_G, Φ_Q, A`` and the affine response at ``(q, q̇)``."""
    q = jnp.atleast_1d(jnp.asarray(q))
    qd = jnp.atleast_1d(jnp.asarray(qd))
    Q = full_coordinates(mech, q)
    L = velocity_map_at(mech, Q)
    Qd = L @ qd
    Ld = jax.jvp(lambda Q_: velocity_map_at(mech, Q_), (Q,), (Qd,))[1]
    M = mass_matrix(mech, Q)
    Nc = coriolis_matrix(mech, Q, Qd)
    NG = gravity_vector(mech, Q)
    Phi_Q = constraint_jacobian(mech, Q)
    A = L.T @ M @ L
    bias = Nc @ Qd + NG + M @ (Ld @ qd)
    projector = jnp.eye(mech.n, dtype=M.dtype) - M @ L @ _linalg.solve(A, L.T)
    P = _linalg.solve(Phi_Q @ Phi_Q.T, Phi_Q @ projector)
    return ModelTerms(Q, Qd, M, L, Ld, Nc, NG, Phi_Q, A, bias, P)


def accelerations(terms: ModelTerms, G: Array) -> Array:
    """``q̈ = A⁻¹ Lᵀ (G − bias)`` for a total applied generalised force ``G`` (Eq. 9 reduced)."""
    return _linalg.solve(terms.A, terms.L.T @ (G - terms.bias))
