"""Constrained-Lagrangian engine: every dynamic quantity derived by autodiff from geometry.

A mechanism is declared by its :class:`Geometry` alone: the generalised coordinates
``Q = [p; q]`` (``m`` dependent ones first, the ``n - m`` independent ones last, paper
Eq. 5), each rigid body's centre-of-mass position and angle as functions of ``Q``, the
holonomic constraint ``Φ(Q) = 0`` and a solver ``p = σ(q)``.  This module derives

* the inertia matrix ``M(Q) = Σ_b m_b J_bᵀ J_b + I_b J_θbᵀ J_θb`` (paper Eq. 3),
* the Coriolis/centrifugal matrix ``N_C(Q, Q̇)`` from the Christoffel symbols of ``M``,
  so that ``Ṁ − 2 N_C`` is skew-symmetric (Property 2, Appendix A),
* the gravity vector ``N_G = ∂V/∂Q`` (Eq. 2),
* the constraint Jacobian ``Φ_Q``, the velocity map ``L(q) = ∂Q/∂q = [−Φ_p⁻¹Φ_q; I]``
  (Eq. 6, implicit-function theorem) and its time derivative ``L̇`` (Eq. 8),
* the reduced dynamics ``A q̈ + Lᵀ(M L̇ + N_C L) q̇ + Lᵀ N_G = Lᵀ(Q^A + U)`` with
  ``A = LᵀML`` (Eqs. 9-12), the multipliers ``λ`` and the constraint forces
  ``F = −Φ_Qᵀ λ`` (Eq. 3).

Sign convention (see ``docs/paper-errata.md``): the physical one,
``M Q̈ + N_C Q̇ + N_G = Q^A + U − Φ_Qᵀ λ`` with ``M`` positive definite.  The paper
prints ``M, N_C, N_G, Q^A`` with the opposite overall sign.

Units: SI throughout (kg, m, rad, s, N, N·m).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp

from . import _linalg

Array = jax.Array
Params = Mapping[str, Any]

FORMULATIONS = ("paper", "guide")


class Body(NamedTuple):
    """One rigid body: centre of mass ``(x, y)`` [m], angle [rad], mass [kg], inertia about
    the centre of mass [kg·m²].  A point mass has ``inertia = 0`` and any angle."""

    x: Array
    y: Array
    angle: Array
    mass: Array
    inertia: Array


@dataclass(frozen=True, eq=False)
class Geometry:
    """Static declaration of a mechanism: everything the engine needs, nothing derived.

    Attributes:
        name: registry name (``"slider_crank"`` …).
        coordinates: names of ``Q = [p; q]``, dependent first.
        n_dependent: ``m``, the number of constraints (= dependent coordinates).
        defaults: default parameter values (SI units).
        bodies: ``(Q, params, formulation) -> tuple[Body, ...]``.
        constraint: ``(Q, params) -> Φ(Q)`` of shape ``(m,)``.
        dependent: ``(q, params) -> p = σ(q)``, closed form or :func:`newton_dependent`.
        points: ``(Q, params) -> dict[name, (x, y)]`` of named points (pins, sliders).
        sliders: names of points that slide on a horizontal guide.
        guide_rows: for each slider, the row of ``Φ`` that is its guide constraint
            (in the ``"guide"`` formulation that row is ``y_slider − y_guide``).
        links: pairs of point names that a drawing joins by a line.
        validate: ``params -> None`` raising ``ValueError`` for a geometry that
            cannot assemble or non-positive masses/lengths.
        assembles: ``(q, params) -> bool`` whether ``σ(q)`` exists (concrete inputs).
        q0, q_target: the paper's initial and target configuration.
        lengths: names of the length parameters (the largest sets the singularity scale).
        description: one line for ``--help`` and reports.
    """

    name: str
    coordinates: tuple[str, ...]
    n_dependent: int
    defaults: Mapping[str, float]
    bodies: Callable[..., tuple[Body, ...]]
    constraint: Callable[[Array, Params], Array]
    dependent: Callable[[Array, Params], Array]
    points: Callable[[Array, Params], dict]
    sliders: tuple[str, ...]
    guide_rows: tuple[int, ...]
    links: tuple[tuple[str, str], ...]
    validate: Callable[[Params], None]
    assembles: Callable[[Array, Params], Any]
    q0: tuple[float, ...]
    q_target: tuple[float, ...]
    lengths: tuple[str, ...]
    description: str = ""
    formulations: tuple[str, ...] = FORMULATIONS

    @property
    def n(self) -> int:
        return len(self.coordinates)

    @property
    def dof(self) -> int:
        return self.n - self.n_dependent


@partial(jax.tree_util.register_dataclass, data_fields=["params"], meta_fields=["geometry", "formulation"])
@dataclass(frozen=True)
class Mechanism:
    """A model: static :class:`Geometry` and formulation, plus traced ``params``.

    ``params`` is a dict of named floats (DESIGN.md §2 names).  Because only ``params``
    is a pytree leaf, a ``Mechanism`` can be passed straight through ``jit``/``vmap``/
    ``grad``; the geometry and formulation are static.
    """

    geometry: Geometry
    formulation: str
    params: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.geometry.name

    @property
    def n(self) -> int:
        return self.geometry.n

    @property
    def m(self) -> int:
        return self.geometry.n_dependent

    @property
    def dof(self) -> int:
        return self.geometry.dof

    def with_params(self, **overrides) -> "Mechanism":
        """A copy with some parameters replaced (validated)."""
        return make_mechanism(self.geometry, self.formulation, {**self.params, **overrides})

    def with_formulation(self, formulation: str) -> "Mechanism":
        return dataclasses.replace(self, formulation=formulation)

    def __repr__(self) -> str:
        return f"Mechanism({self.name!r}, formulation={self.formulation!r}, n={self.n}, m={self.m})"


def make_mechanism(geometry: Geometry, formulation: str, params: Params) -> Mechanism:
    """Validate names and values, then build the model (Python level, raises ``ValueError``)."""
    if formulation not in geometry.formulations:
        raise ValueError(
            f"unknown formulation {formulation!r} for {geometry.name}: choose one of {', '.join(geometry.formulations)}"
        )
    unknown = sorted(set(params) - set(geometry.defaults))
    if unknown:
        raise ValueError(
            f"unknown parameter {unknown[0]!r} for {geometry.name}: known are {', '.join(sorted(geometry.defaults))}"
        )
    merged = {**geometry.defaults, **params}
    if all_concrete(merged):
        for k, v in merged.items():
            if not jnp.all(jnp.isfinite(jnp.asarray(v))):
                raise ValueError(f"parameter {k}={v} of {geometry.name} is not finite")
        geometry.validate({k: float(v) for k, v in merged.items()})
    return Mechanism(geometry, formulation, merged)


def all_concrete(*trees) -> bool:
    """``True`` when no leaf is a tracer (so Python-level validation can look at the values)."""
    return not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(trees))


def require_positive(name: str, params: Params, keys) -> None:
    """Raise ``ValueError`` naming the first key of ``keys`` whose value is ≤ 0."""
    for k in keys:
        if not params[k] > 0:
            raise ValueError(f"{name}: {k}={params[k]} must be > 0")


def resolve_params(mech: Mechanism, params: Params | None) -> dict:
    """``None`` → the mechanism's own parameters; a partial dict overrides them."""
    if params is None:
        return mech.params
    if isinstance(params, Mechanism):
        return params.params
    return {**mech.params, **params}


# ---------------------------------------------------------------------------------------
# Coordinates and kinematics
# ---------------------------------------------------------------------------------------


def full_coordinates(mech: Mechanism, q, params: Params | None = None) -> Array:
    """``Q = [σ(q); q]`` (Eq. 5): the full coordinate vector on the constraint manifold, shape ``(n,)``."""
    p = resolve_params(mech, params)
    q = jnp.atleast_1d(jnp.asarray(q))
    return jnp.concatenate([jnp.atleast_1d(mech.geometry.dependent(q, p)), q])


def constraint(mech: Mechanism, Q, params: Params | None = None) -> Array:
    """``Φ(Q)``, shape ``(m,)`` [m]."""
    return jnp.atleast_1d(mech.geometry.constraint(jnp.asarray(Q), resolve_params(mech, params)))


def constraint_jacobian(mech: Mechanism, Q, params: Params | None = None) -> Array:
    """``Φ_Q = ∂Φ/∂Q``, shape ``(m, n)`` (Eqs. 32, 42, 51)."""
    p = resolve_params(mech, params)
    return jax.jacfwd(lambda Q_: jnp.atleast_1d(mech.geometry.constraint(Q_, p)))(jnp.asarray(Q))


def _body_coordinates(mech: Mechanism, p: Params):
    def coords(Q):
        return jnp.stack([jnp.stack([b.x, b.y, b.angle]) for b in mech.geometry.bodies(Q, p, mech.formulation)])

    return coords


def _body_inertias(mech: Mechanism, Q, p: Params):
    bodies = mech.geometry.bodies(Q, p, mech.formulation)
    return jnp.stack([b.mass for b in bodies]), jnp.stack([b.inertia for b in bodies])


def mass_matrix(mech: Mechanism, Q, params: Params | None = None) -> Array:
    """``M(Q) = Σ_b m_b (J_xᵀJ_x + J_yᵀJ_y) + I_b J_θᵀJ_θ``, shape ``(n, n)`` [kg, kg·m, kg·m²].

    ``J`` are the body Jacobians from autodiff of the bodies' positions.  Paper Eqs. (27),
    (38), (46) print ``−M`` (see DESIGN.md §1).
    """
    p = resolve_params(mech, params)
    Q = jnp.asarray(Q)
    J = jax.jacfwd(_body_coordinates(mech, p))(Q)  # (bodies, 3, n)
    mass, inertia = _body_inertias(mech, Q, p)
    weights = jnp.stack([mass, mass, inertia], axis=-1)  # (bodies, 3)
    return jnp.einsum("bk,bki,bkj->ij", weights, J, J)


def christoffel(mech: Mechanism, Q, params: Params | None = None) -> Array:
    """Christoffel symbols of the first kind ``c[k, j, i] = ½(∂m_kj/∂Q_i + ∂m_ki/∂Q_j − ∂m_ij/∂Q_k)``."""
    p = resolve_params(mech, params)
    dM = jax.jacfwd(lambda Q_: mass_matrix(mech, Q_, p))(jnp.asarray(Q))  # dM[k, j, i] = ∂m_kj/∂Q_i
    return 0.5 * (dM + jnp.swapaxes(dM, 1, 2) - jnp.transpose(dM, (2, 1, 0)))


def coriolis_matrix(mech: Mechanism, Q, Qd, params: Params | None = None) -> Array:
    """``N_C(Q, Q̇)[k, j] = Σ_i c[k, j, i] Q̇_i`` (Christoffel form, so Property 2 holds), shape ``(n, n)``."""
    return christoffel(mech, Q, params) @ jnp.asarray(Qd)


def potential_energy(mech: Mechanism, Q, params: Params | None = None) -> Array:
    """``V(Q) = Σ_b m_b g y_b`` [J]; ``g`` is the parameter ``"g"`` (0 for horizontal mechanisms)."""
    p = resolve_params(mech, params)
    bodies = mech.geometry.bodies(jnp.asarray(Q), p, mech.formulation)
    return p.get("g", 0.0) * sum(b.mass * b.y for b in bodies)


def gravity_vector(mech: Mechanism, Q, params: Params | None = None) -> Array:
    """``N_G(Q) = ∂V/∂Q``, shape ``(n,)`` [N or N·m]."""
    p = resolve_params(mech, params)
    return jax.grad(lambda Q_: potential_energy(mech, Q_, p))(jnp.asarray(Q, dtype=jnp.result_type(float)))


def kinetic_energy(mech: Mechanism, Q, Qd, params: Params | None = None) -> Array:
    """``T = ½ Q̇ᵀ M(Q) Q̇`` [J]."""
    Qd = jnp.asarray(Qd)
    return 0.5 * Qd @ mass_matrix(mech, Q, params) @ Qd


def energy(mech: Mechanism, q, qd, params: Params | None = None) -> Array:
    """Total mechanical energy ``T + V`` [J] at the reduced state ``(q, q̇)``."""
    Q = full_coordinates(mech, q, params)
    Qd = velocity_map(mech, q, params) @ jnp.atleast_1d(jnp.asarray(qd))
    return kinetic_energy(mech, Q, Qd, params) + potential_energy(mech, Q, params)


def _velocity_map_Q(mech: Mechanism, Q, p: Params) -> Array:
    m = mech.m
    Phi_Q = constraint_jacobian(mech, Q, p)
    upper = -_linalg.solve(Phi_Q[:, :m], Phi_Q[:, m:])
    return jnp.concatenate([upper, jnp.eye(mech.dof, dtype=upper.dtype)], axis=0)


def velocity_map(mech: Mechanism, q, params: Params | None = None) -> Array:
    """``L(q) = ∂Q/∂q = [−Φ_p⁻¹ Φ_q; I]``, shape ``(n, n−m)`` (Eq. 6; closed forms Eqs. 34, 43, 52)."""
    p = resolve_params(mech, params)
    return _velocity_map_Q(mech, full_coordinates(mech, q, p), p)


def velocity_map_rate(mech: Mechanism, q, qd, params: Params | None = None) -> Array:
    """``L̇ = Σ_i ∂L/∂Q_i Q̇_i`` with ``Q̇ = L q̇``, shape ``(n, n−m)`` (Eqs. 35, 44, 53)."""
    p = resolve_params(mech, params)
    Q = full_coordinates(mech, q, p)
    L = _velocity_map_Q(mech, Q, p)
    Qd = L @ jnp.atleast_1d(jnp.asarray(qd))
    return jax.jvp(lambda Q_: _velocity_map_Q(mech, Q_, p), (Q,), (Qd,))[1]


def reduced_inertia(mech: Mechanism, q, params: Params | None = None) -> Array:
    """``A(q) = Lᵀ M L``, shape ``(n−m, n−m)`` [kg·m²] (Eq. 12)."""
    p = resolve_params(mech, params)
    Q = full_coordinates(mech, q, p)
    L = _velocity_map_Q(mech, Q, p)
    return L.T @ mass_matrix(mech, Q, p) @ L


def assembly_margin(Phi_Q: Array, m: int, length_scale) -> Array:
    """``|det Φ_p| / ℓ^m`` with ``ℓ`` the mechanism's largest length: 0 where ``Φ_p`` loses rank (``L`` singular)."""
    return jnp.abs(_linalg.det(Phi_Q[:, :m])) / length_scale**m


def length_scale(mech: Mechanism, params: Params | None = None) -> Array:
    """The largest of the mechanism's length parameters [m]."""
    p = resolve_params(mech, params)
    return jnp.max(jnp.stack([jnp.abs(jnp.asarray(p[k])) for k in mech.geometry.lengths]))


SINGULAR_MARGIN = 1e-9
"""Below this :func:`assembly_margin` a configuration is reported as singular."""


# ---------------------------------------------------------------------------------------
# Dynamics on the manifold
# ---------------------------------------------------------------------------------------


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


def model_terms(mech: Mechanism, q, qd, params: Params | None = None) -> ModelTerms:
    """Evaluate ``M, L, L̇, N_C, N_G, Φ_Q, A`` and the affine response at ``(q, q̇)``."""
    p = resolve_params(mech, params)
    q = jnp.atleast_1d(jnp.asarray(q))
    qd = jnp.atleast_1d(jnp.asarray(qd))
    Q = full_coordinates(mech, q, p)
    L = _velocity_map_Q(mech, Q, p)
    Qd = L @ qd
    Ld = jax.jvp(lambda Q_: _velocity_map_Q(mech, Q_, p), (Q,), (Qd,))[1]
    M = mass_matrix(mech, Q, p)
    Nc = coriolis_matrix(mech, Q, Qd, p)
    NG = gravity_vector(mech, Q, p)
    Phi_Q = constraint_jacobian(mech, Q, p)
    A = L.T @ M @ L
    bias = Nc @ Qd + NG + M @ (Ld @ qd)
    ML = M @ L
    projector = jnp.eye(mech.n, dtype=M.dtype) - ML @ _linalg.solve(A, L.T)
    P = _linalg.solve(Phi_Q @ Phi_Q.T, Phi_Q @ projector)
    return ModelTerms(Q, Qd, M, L, Ld, Nc, NG, Phi_Q, A, bias, P)


def accelerations(terms: ModelTerms, G: Array) -> Array:
    """``q̈ = A⁻¹ Lᵀ (G − bias)`` for a total applied generalised force ``G`` (Eq. 9 reduced)."""
    return _linalg.solve(terms.A, terms.L.T @ (G - terms.bias))


def multipliers_from(terms: ModelTerms, G: Array) -> Array:
    """``λ = P (G − bias)``: the multipliers for a total applied generalised force ``G``."""
    return terms.P @ (G - terms.bias)


def newton_dependent(constraint_fn, q, p_guess, params, iterations: int = 30):
    """Solve ``Φ([p; q]) = 0`` for ``p`` by a fixed number of Newton steps, safe to differentiate.

    The iterations run under ``stop_gradient``; one last Newton step is taken with
    gradients on, so that ``∂p/∂(q, params) = −Φ_p⁻¹ ∂Φ/∂(q, params)`` exactly (the
    implicit-function theorem) at the converged point.
    """
    m = p_guess.shape[0]

    def residual(p, q_, prm):
        return jnp.atleast_1d(constraint_fn(jnp.concatenate([p, q_]), prm))

    def step(p, q_, prm):
        J = jax.jacfwd(residual)(p, q_, prm)
        return p - _linalg.solve(J.reshape(m, m), residual(p, q_, prm))

    q_sg = jax.lax.stop_gradient(q)
    prm_sg = jax.lax.stop_gradient(params)
    p = jax.lax.fori_loop(0, iterations, lambda _, p_: step(p_, q_sg, prm_sg), jax.lax.stop_gradient(p_guess))
    return step(jax.lax.stop_gradient(p), q, params)


def is_singular(mech: Mechanism, q, params: Params | None = None) -> Array:
    """``True`` where ``Φ_p`` loses rank (``L`` singular) or ``σ(q)`` does not exist; jit-safe flag."""
    p = resolve_params(mech, params)
    Q = full_coordinates(mech, q, p)
    margin = assembly_margin(constraint_jacobian(mech, Q, p), mech.m, length_scale(mech, p))
    return ~(jnp.all(jnp.isfinite(Q)) & (margin > SINGULAR_MARGIN))


_is_singular_jit = jax.jit(is_singular)


def check_assembly(mech: Mechanism, q, params: Params | None = None) -> None:
    """Raise ``ValueError`` if the mechanism cannot assemble at the concrete angle ``q``."""
    p = resolve_params(mech, params)
    qa = jnp.atleast_1d(jnp.asarray(q, dtype=float))
    if qa.shape != (mech.dof,):
        raise ValueError(f"{mech.name}: q={q} must have {mech.dof} entr{'y' if mech.dof == 1 else 'ies'} ({mech.geometry.coordinates[mech.m:]})")
    if not bool(mech.geometry.assembles(qa, p)) or bool(_is_singular_jit(mech, qa, p)):
        raise ValueError(f"{mech.name}: cannot assemble at {mech.geometry.coordinates[mech.m]}={float(qa[0])} rad with these lengths")
