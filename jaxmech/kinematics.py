"""Kinematics on the constraint manifold, derived by autodiff from a :class:`~jaxmech.model.Geometry`.

* ``Q = [σ(q); q]`` (Eq. 5) — :func:`full_coordinates`;
* the constraint ``Φ(Q)`` and its Jacobian ``Φ_Q`` (Eqs. 32, 42, 51);
* the velocity map ``L(q) = ∂Q/∂q = [−Φ_p⁻¹Φ_q; I]`` (Eq. 6, implicit-function theorem) and
  its rate ``L̇ = Σ_i ∂L/∂Q_i Q̇_i`` (Eq. 8);
* named points and slider positions (Eqs. 29, 41, 49–50) and their Jacobians;
* whether the mechanism assembles, and how far it is from a singular configuration;
* body kinematics along the manifold by directional derivatives (:func:`manifold_kinematics`):
  the body Jacobians, ``dc_b/dq`` and ``d²c_b/dq²`` without any tensor over ``Q``
  (what :mod:`jaxmech.lean` builds the closed loop from).

Every function takes the :class:`~jaxmech.model.Mechanism` whose parameters it uses.
Units: SI (m, rad).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _linalg
from .model import Array, Geometry, Mechanism, all_concrete

SINGULAR_MARGIN = 1e-9
"""Below this :func:`assembly_margin` a configuration is reported as singular."""


def full_coordinates(mech: Mechanism, q) -> Array:
    """``Q = [σ(q); q]`` (Eq. 5): the full coordinate vector on the constraint manifold, shape ``(n,)``."""
    q = jnp.atleast_1d(jnp.asarray(q))
    return jnp.concatenate([jnp.atleast_1d(mech.geometry.dependent(q, mech.params)), q])


def constraint(mech: Mechanism, Q) -> Array:
    """``Φ(Q)``, shape ``(m,)`` [m]."""
    return jnp.atleast_1d(mech.geometry.constraint(jnp.asarray(Q), mech.params))


def constraint_jacobian(mech: Mechanism, Q) -> Array:
    """``Φ_Q = ∂Φ/∂Q``, shape ``(m, n)`` (Eqs. 32, 42, 51)."""
    return jax.jacfwd(lambda Q_: constraint(mech, Q_))(jnp.asarray(Q))


def velocity_map_at(mech: Mechanism, Q) -> Array:
    """``L = [−Φ_p⁻¹ Φ_q; I]`` at a full configuration ``Q`` on the manifold, shape ``(n, n−m)``."""
    m = mech.m
    Phi_Q = constraint_jacobian(mech, Q)
    upper = -_linalg.solve(Phi_Q[:, :m], Phi_Q[:, m:])
    return jnp.concatenate([upper, jnp.eye(mech.dof, dtype=upper.dtype)], axis=0)


def velocity_map(mech: Mechanism, q) -> Array:
    """``L(q) = ∂Q/∂q = [−Φ_p⁻¹ Φ_q; I]``, shape ``(n, n−m)`` (Eq. 6; closed forms Eqs. 34, 43, 52)."""
    return velocity_map_at(mech, full_coordinates(mech, q))


def velocity_map_rate(mech: Mechanism, q, qd) -> Array:
    """``L̇ = Σ_i ∂L/∂Q_i Q̇_i`` with ``Q̇ = L q̇``, shape ``(n, n−m)`` (Eqs. 35, 44, 53)."""
    Q = full_coordinates(mech, q)
    L = velocity_map_at(mech, Q)
    Qd = L @ jnp.atleast_1d(jnp.asarray(qd))
    return jax.jvp(lambda Q_: velocity_map_at(mech, Q_), (Q,), (Qd,))[1]


def point_positions(mech: Mechanism, Q) -> dict:
    """Named points (pins, sliders) as ``{name: array([x, y])}`` [m]."""
    return {k: jnp.stack(v) for k, v in mech.geometry.points(jnp.asarray(Q), mech.params).items()}


def slider_positions(mech: Mechanism, Q) -> Array:
    """Horizontal positions of the sliders, in ``mech.geometry.sliders`` order [m] (Eqs. 29, 41, 49-50)."""
    Q = jnp.asarray(Q)
    if not mech.geometry.sliders:
        return jnp.zeros((0,), Q.dtype)
    pts = mech.geometry.points(Q, mech.params)
    return jnp.stack([pts[s][0] for s in mech.geometry.sliders])


def body_coordinates(mech: Mechanism, Q, formulation: str | None = None) -> Array:
    """Each body's ``c_b = (x_b, y_b, ϑ_b)`` (centre of mass and angle), shape ``(bodies, 3)`` [m, rad]."""
    formulation = mech.formulation if formulation is None else formulation
    return jnp.stack([jnp.stack([b.x, b.y, b.angle]) for b in mech.geometry.bodies(Q, mech.params, formulation)])


def slider_jacobian(mech: Mechanism, Q) -> Array:
    """``∂x_s/∂Q``, shape ``(sliders, n)``: maps slider forces to generalised forces."""
    return jax.jacfwd(lambda Q_: slider_positions(mech, Q_))(jnp.asarray(Q))


def length_scale(mech: Mechanism) -> Array:
    """The largest of the mechanism's length parameters [m]."""
    return jnp.max(jnp.stack([jnp.abs(jnp.asarray(mech.params[k])) for k in mech.geometry.lengths]))


def assembly_margin(mech: Mechanism, Q) -> Array:
    """``|det Φ_p| / ℓ^m`` with ``ℓ`` the largest length: 0 where ``Φ_p`` loses rank (``L`` singular)."""
    m = mech.m
    return jnp.abs(_linalg.det(constraint_jacobian(mech, Q)[:, :m])) / length_scale(mech) ** m


def placement(mech: Mechanism, q) -> tuple[Array, Array]:
    """``(σ(q) exists, Φ_p keeps its rank)`` at ``q``: two jit-safe flags (:data:`SINGULAR_MARGIN`)."""
    Q = full_coordinates(mech, q)
    return jnp.all(jnp.isfinite(Q)), assembly_margin(mech, Q) > SINGULAR_MARGIN


def is_singular(mech: Mechanism, q) -> Array:
    """``True`` where ``σ(q)`` does not exist or ``Φ_p`` loses rank (``L`` singular); jit-safe."""
    exists, regular = placement(mech, q)
    return ~(exists & regular)


@jax.jit
def _cannot_assemble(mech: Mechanism, q) -> Array:
    """``True`` where the geometry's own assembly test fails at ``q`` or :func:`is_singular`: one compiled call."""
    return jnp.logical_not(jnp.asarray(mech.geometry.assembles(q, mech.params))) | is_singular(mech, q)


def check_assembly(mech: Mechanism, q) -> None:
    """Raise ``ValueError`` if the mechanism cannot assemble (or is singular) at the concrete angle ``q``."""
    qa = np.atleast_1d(np.asarray(q, dtype=float))
    independent = mech.geometry.coordinates[mech.m:]
    if qa.shape != (mech.dof,):
        raise ValueError(f"{mech.name}: q={q} must have {mech.dof} entr{'y' if mech.dof == 1 else 'ies'} {independent}")
    try:  # one compiled call (the geometry's own numbers are concrete outside a trace)
        cannot = bool(_cannot_assemble(mech, qa))
    except jax.errors.ConcretizationTypeError:  # inside a caller's jit trace the call gives a tracer: evaluate it now
        with jax.ensure_compile_time_eval():
            cannot = bool(_cannot_assemble(mech, qa))
    if cannot:
        at = ", ".join(f"{c}={float(v)}" for c, v in zip(independent, qa))
        raise ValueError(f"{mech.name}: cannot assemble at {at} rad with these lengths")


def newton_dependent(constraint_fn, q, p_guess, params, iterations: int = 30):
    """Solve ``Φ([p; q]) = 0`` for ``p`` by a fixed number of Newton steps, safe to differentiate.

    For a :attr:`Geometry.dependent` without a closed form.  The iterations run under
    ``stop_gradient``; one last Newton step is taken with gradients on, so that
    ``∂p/∂(q, params) = −Φ_p⁻¹ ∂Φ/∂(q, params)`` exactly (the implicit-function theorem) at
    the converged point.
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


class ManifoldKinematics(NamedTuple):
    """Kinematics of one mechanism at one reduced configuration ``q`` (shapes for ``n`` coordinates,
    ``m`` constraints, ``k = n − m`` degrees of freedom, ``nb`` bodies, ``ns`` sliders).

    ``c_b(Q) = (x_b, y_b, ϑ_b)`` are the bodies' coordinates (:func:`body_coordinates`) and, along the
    manifold, ``c_b(q) := c_b(Q(q))``.
    """

    Q: Array  # (n,) full coordinates [σ(q); q]
    Phi_Q: Array  # (m, n) constraint Jacobian
    Phi_p_inv: Array  # (m, m) inverse of its dependent block
    L: Array  # (n, k) velocity map ∂Q/∂q
    J: dict  # formulation -> (nb, 3, n) body Jacobians ∂c_b/∂Q
    j: Array  # (nb, 3, k) dc_b/dq along the manifold (the same for every formulation)
    H: Array  # (nb, 3, k, k) d²c_b/dq² along the manifold (the same for every formulation)
    slider_x: Array  # (ns,) slider positions
    slider_J: Array  # (ns, n) ∂x_s/∂Q


def manifold_kinematics(mech: Mechanism, q, formulations=()) -> ManifoldKinematics:
    """Evaluate :class:`ManifoldKinematics` at ``q`` (shape ``(k,)``) by forward derivatives only.

    * ``Φ_Q``, the body Jacobians ``J_b = ∂c_b/∂Q`` (those of ``mech.formulation`` and of each of
      ``formulations``: off the manifold the formulations differ) and ``∂x_s/∂Q``: one ``jvp`` along
      each unit direction (constant tangents, which :mod:`jaxmech._scalarize` folds to the few
      non-zero partials);
    * ``Φ_p⁻¹`` (closed form for ``m ≤ 3``), ``L = [−Φ_p⁻¹Φ_q; I]`` (Eq. 6), ``j_b = J_b L``;
    * ``H_b[:, i, l] = d²c_b/dq_i dq_l`` by one nested ``jvp`` of ``c_b`` and ``Φ`` along the columns
      of ``L`` and the implicit-function theorem for the curvature of ``σ``:
      ``d²Q/dq_i dq_l = [−Φ_p⁻¹ D²Φ[L_i, L_l]; 0]``, so ``H_b[:, i, l] = D²c_b[L_i, L_l] + ∂c_b/∂p · d²p/dq_i dq_l``.

    A body's acceleration along the manifold is then ``c̈_b = j_b q̈ + H_b[q̇, q̇]``; ``j`` and ``H`` are
    the same in every formulation (they agree on the manifold).
    """
    geo = mech.geometry
    m, n, k = mech.m, mech.n, mech.dof
    forms = tuple(dict.fromkeys((mech.formulation, *formulations)))
    Q = full_coordinates(mech, q)
    dtype = Q.dtype

    def first_order(Q_):
        return constraint(mech, Q_), tuple(body_coordinates(mech, Q_, f) for f in forms), slider_positions(mech, Q_)

    Phi_Q, d_c, slider_J = jax.vmap(lambda e: jax.jvp(first_order, (Q,), (e,))[1], out_axes=-1)(jnp.eye(n, dtype=dtype))
    J = dict(zip(forms, d_c))
    Phi_p_inv = _linalg.inv(Phi_Q[:, :m])
    L = jnp.concatenate([-(Phi_p_inv @ Phi_Q[:, m:]), jnp.eye(k, dtype=dtype)], axis=0)
    J0 = J[mech.formulation]
    j = J0 @ L

    def curvature(U, W):
        def along(Q_):
            return jax.jvp(lambda Q__: (constraint(mech, Q__), body_coordinates(mech, Q__)), (Q_,), (W,))[1]

        d2_phi, d2_c = jax.jvp(along, (Q,), (U,))[1]
        return d2_c + J0[:, :, :m] @ -(Phi_p_inv @ d2_phi)  # + ∂c_b/∂p · d²p/dq_i dq_l

    pairs = {}
    for i in range(k):
        for l in range(i, k):
            pairs[i, l] = pairs[l, i] = curvature(L[:, i], L[:, l])
    H = jnp.stack([jnp.stack([pairs[i, l] for l in range(k)], axis=-1) for i in range(k)], axis=-2)
    return ManifoldKinematics(Q, Phi_Q, Phi_p_inv, L, J, j, H, slider_positions(mech, Q), slider_J)


@functools.lru_cache(maxsize=None)
def kinematic_parameters(geometry: Geometry) -> frozenset:
    """Names of the parameters that the kinematics depend on (σ, Φ, body coordinates, points).

    Found by tracing those functions and keeping the parameters their outputs depend on; masses,
    inertias and ``g`` are not among them, so two models that differ only in those share their
    kinematics (:func:`same_kinematics`).
    """
    names = sorted(geometry.defaults)
    n, m = geometry.n, geometry.n_dependent

    def kin(values, q, Q):
        p = dict(zip(names, values))
        out = [geometry.dependent(q, p), geometry.constraint(Q, p)]
        for f in geometry.formulations:
            out.append(body_coordinates(Mechanism(geometry, f, p), Q))
        out.extend(jnp.stack([jnp.asarray(c, Q.dtype) for c in v]) for v in geometry.points(Q, p).values())
        return out

    values = [jnp.asarray(float(geometry.defaults[k])) for k in names]
    jaxpr = jax.make_jaxpr(kin)(values, jnp.zeros(n - m), jnp.zeros(n)).jaxpr
    literal = jax.extend.core.Literal
    live = {v for v in jaxpr.outvars if not isinstance(v, literal)}
    for eqn in reversed(jaxpr.eqns):
        if any(v in live for v in eqn.outvars):
            live.update(v for v in eqn.invars if not isinstance(v, literal))
    return frozenset(k for k, v in zip(names, jaxpr.invars[:len(names)]) if v in live)


def same_kinematics(plant: Mechanism, controller: Mechanism) -> bool:
    """``True`` when the two models provably share their kinematics (a trace-time check).

    Same geometry, and each of :func:`kinematic_parameters` is the same object in both or concrete and
    equal.  Traced values that are different objects cannot be compared at trace time and count as
    different.
    """
    if plant.geometry is not controller.geometry:
        return False
    for k in kinematic_parameters(plant.geometry):
        a, b = plant.params[k], controller.params[k]
        if a is b:
            continue
        if not (all_concrete(a, b) and np.array_equal(np.asarray(a), np.asarray(b))):
            return False
    return True
