"""Step-size safety: is a fixed step stable for the closed loop's fastest mode, and what step would be?

The closed loop is linearised at a state, ``J = [[0, I], [Fq, Fv]]`` with ``Fq = ∂q̈/∂q`` and
``Fv = ∂q̈/∂q̇`` (:func:`jaxmech.integrators.jacobian`: forward-mode AD of the whole right-hand
side, so the switching function's slope ``1/ε`` inside ``sat``'s or ``tanh``'s boundary layer is in
it — there ``φ = −ᾱσ/ε`` is a feedback of rate about ``ᾱ (LᵀY1)²/(α ε A)``, far faster than the
``A⁻¹LᵀL`` of the surface alone: up to 8.5e4 1/s on the quick-return's paper move).  A step ``dt`` is
**unstable** there when a mode the closed loop damps (``Re μ < 0``, ``μ`` an eigenvalue of ``J``)
is amplified by the step, ``|R(dt μ)| > 1`` with ``R`` the method's stability function
(:data:`jaxmech.integrators.STABILITY`; symplectic Euler, which has none: the spectral radius of its
exact one-step matrix against the flow's growth).  The linearly implicit methods
(:data:`jaxmech.integrators.IMPLICIT`) are stable on every decaying linear mode and are never flagged.

:func:`check` is what the rollout evaluates (every :data:`CHECK_EVERY` steps, inside the jitted
scan); :func:`safe_dt` the largest stable step at a failed state; :func:`path_rate` and
:func:`suggested_dt` the step ``simulate(dt=None)`` takes, from the linearisation at states on the
sliding surface along the move (inside the boundary layer, where the layer's rate is).

For one degree of freedom everything is closed form in real arithmetic; two degrees of freedom
(``J`` is ``4 × 4``) take the roots of its characteristic polynomial (:mod:`jaxmech.eigen`: no LAPACK
call inside the rollout, whose batched CPU kernel can deadlock a sharded run); more use
``jnp.linalg.eigvals`` (CPU only), which no mechanism of the project needs.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import eigen, integrators
from .closed_loop import ClosedLoop, acceleration
from .control import LAYER_SWITCHING, as_matrix
from .reference import evaluate

TOLERANCE = 1e-9
"""Relative excess of ``|R|`` over 1 that counts as unstable on a linear mode (round-off margin)."""

CHECK_EVERY = 10
"""The rollout checks the step every this many steps (from step 0): one fused linearisation per check.
Measured (toggle, RK4, 2,000 steps, median of 5, side by side): +16 % a step at B = 1, +27-37 % at B = 256."""

BISECTIONS = 60

REAL_LIMIT = {"rk4": 2.785293563405282, "rk4_scan": 2.785293563405282, "heun": 2.0, "euler": 2.0, "semi_implicit_euler": 2.0}
"""``dt·rate`` at which each explicit method stops damping a decaying real mode ``ẏ = −rate·y``
(``|R(−x)| = 1``; symplectic Euler: its one-step matrix on ``q̈ = −rate·q̇``).  Implicit methods: ∞."""

_POLYNOMIALS = {  # R(z) = Σ c_j z^j of the explicit Runge–Kutta methods
    "euler": (1.0, 1.0),
    "heun": (1.0, 1.0, 0.5),
    "rk4": (1.0, 1.0, 0.5, 1.0 / 6.0, 1.0 / 24.0),
    "rk4_scan": (1.0, 1.0, 0.5, 1.0 / 6.0, 1.0 / 24.0),
}


def eigenvalues(Fq, Fv):
    """Real and imaginary parts of the eigenvalues of ``J = [[0, I], [Fq, Fv]]``, each shape ``(2k,)``."""
    k = Fq.shape[0]
    if k == 1:
        a, b = Fq[0, 0], Fv[0, 0]  # μ² − b μ − a = 0
        m, disc = 0.5 * b, 0.25 * b * b + a
        root = jnp.sqrt(jnp.abs(disc))
        real = disc >= 0
        re = jnp.stack([m + jnp.where(real, root, 0.0), m - jnp.where(real, root, 0.0)])
        im = jnp.stack([jnp.where(real, 0.0, root), jnp.where(real, 0.0, -root)])
        return re, im
    lin = integrators.Linearization(jnp.zeros((k,), Fq.dtype), Fq, Fv, jnp.zeros((k,), Fq.dtype))
    J = integrators.first_order_jacobian(lin)
    if k == 2:
        return eigen.eigvals4(J)
    mu = jnp.linalg.eigvals(J)
    return jnp.real(mu), jnp.imag(mu)


def fast_rate(Fq, Fv) -> jax.Array:
    """``max |μ|`` over the decaying modes (``Re μ < 0``) of the linearisation [1/s]; 0 if none decays."""
    re, im = eigenvalues(Fq, Fv)
    return jnp.max(jnp.where(re < 0, jnp.hypot(re, im), 0.0))


def _abs_polynomial(coeffs, x, y):
    """``|Σ c_j z^j|`` at ``z = x + i y`` (Horner in real arithmetic)."""
    pr, pi = jnp.full_like(x, coeffs[-1]), jnp.zeros_like(x)
    for c in coeffs[-2::-1]:
        pr, pi = pr * x - pi * y + c, pr * y + pi * x
    return jnp.hypot(pr, pi)


def _spectral_radius_2x2(M):
    half, det = 0.5 * (M[0, 0] + M[1, 1]), M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]
    disc = half * half - det
    return jnp.where(disc >= 0, jnp.abs(half) + jnp.sqrt(jnp.abs(disc)), jnp.sqrt(jnp.abs(det)))


def growth(integrator: str, Fq, Fv, dt) -> jax.Array:
    """How much one step amplifies the modes the closed loop damps: ``max |R(dt μ)|`` over ``Re μ < 0``.

    ``> 1``: unstable step.  ``0`` when no mode decays; ``0`` for the implicit methods.  Symplectic
    Euler: the spectral radius of its one-step matrix over the flow's ``max(1, e^{dt max Re μ})``.
    """
    if integrator in integrators.IMPLICIT:
        return jnp.zeros((), Fq.dtype)
    re, im = eigenvalues(Fq, Fv)
    if integrator in _POLYNOMIALS:
        amp = _abs_polynomial(_POLYNOMIALS[integrator], dt * re, dt * im)
        return jnp.max(jnp.where(re < 0, amp, 0.0))
    M = integrators.amplification(integrator, Fq, Fv, dt)
    if M.shape[0] == 2:
        rho = _spectral_radius_2x2(M)
    elif M.shape[0] == 4:
        rho = jnp.max(jnp.hypot(*eigen.eigvals4(M)))
    else:
        rho = jnp.max(jnp.abs(jnp.linalg.eigvals(M)))
    return jnp.where(jnp.any(re < 0), rho / jnp.exp(jnp.maximum(dt * jnp.max(re), 0.0)), 0.0)


def unstable(integrator: str, Fq, Fv, dt) -> jax.Array:
    """``growth > 1 + TOLERANCE``."""
    return growth(integrator, Fq, Fv, dt) > 1.0 + TOLERANCE


def safe_dt(integrator: str, Fq, Fv, dt_max) -> jax.Array:
    """The largest ``h ≤ dt_max`` that :func:`unstable` accepts at this linearisation (bisection on ``log h``).

    ``dt_max`` itself when it is stable, ``inf`` for the implicit methods.
    """
    dtype = Fq.dtype
    dt_max = jnp.asarray(dt_max, dtype)
    if integrator in integrators.IMPLICIT:
        return jnp.full((), jnp.inf, dtype)
    ok = lambda h: ~unstable(integrator, Fq, Fv, h)  # noqa: E731

    def bisect(_, bounds):
        lo, hi = bounds
        mid = jnp.sqrt(lo * hi)
        good = ok(mid)
        return jnp.where(good, mid, lo), jnp.where(good, hi, mid)

    lo, _ = jax.lax.fori_loop(0, BISECTIONS, bisect, (dt_max * 1e-12, dt_max))
    return jnp.where(ok(dt_max), dt_max, lo)


class StepCheck(NamedTuple):
    """One check of the step at a state."""

    unstable: jax.Array  # bool: the step amplifies a mode the closed loop damps
    rate: jax.Array  # the fastest decaying mode there, max |μ| over Re μ < 0 [1/s] (0 if none decays)
    Fq: jax.Array  # the linearisation it was judged on, (k, k)
    Fv: jax.Array


def no_check(q0) -> StepCheck:
    """The :class:`StepCheck` of a step that was not checked."""
    k = q0.shape[0]
    zero = jnp.zeros((k, k), q0.dtype)
    return StepCheck(jnp.zeros((), bool), jnp.zeros((), q0.dtype), zero, zero)


def check(integrator: str, Fq, Fv, dt) -> StepCheck:
    """:class:`StepCheck` of step ``dt`` on the linearisation ``(Fq, Fv)``."""
    return StepCheck(unstable(integrator, Fq, Fv, dt), fast_rate(Fq, Fv), Fq, Fv)


def linearization(system: ClosedLoop, t, q, qd) -> integrators.Linearization:
    """The closed loop's ``q̈`` and its partial derivatives at ``(t, q, q̇)`` (forward-mode AD)."""
    return integrators.jacobian(lambda t_, q_, qd_: acceleration(system, t_, q_, qd_), t, q, qd)


def layer_system(system: ClosedLoop) -> ClosedLoop:
    """``system`` with its switching function at its boundary-layer slope ``1/ε`` wherever the state is (``sat``,
    ``tanh``, ``softsat``; any other as it is): the same values, the layer's derivatives."""
    if system.switching in LAYER_SWITCHING:
        return dataclasses.replace(system, switching=LAYER_SWITCHING[system.switching])
    return system


def layer_linearization(system: ClosedLoop, t, q, qd) -> integrators.Linearization:
    """:func:`linearization` of :func:`layer_system`: the switching function at its boundary-layer slope ``1/ε``
    wherever the state is: the fast mode a step must resolve once the run enters the layer.

    A check on the plain linearisation misses the layer when the step is too long: an unresolved run
    never lands inside the layer (measured: the quick-return at 0.1 and 1 ms is saturated at every step
    and reported stable, 8.4e-4 rad off after 1 s), while the layer's mode is what it fails to resolve."""
    return linearization(layer_system(system), t, q, qd)


def layer_jacobians(system: ClosedLoop, t, q, qd) -> tuple[jax.Array, jax.Array]:
    """``(Fq, Fv)`` of :func:`layer_linearization` alone (:func:`jaxmech.integrators.state_jacobians`): what the
    rollout's step check judges a step on, without ``q̈`` and ``∂q̈/∂t``."""
    system = layer_system(system)
    return integrators.state_jacobians(lambda t_, q_, qd_: acceleration(system, t_, q_, qd_), t, q, qd)


PATH_POINTS = 33
PATH_TIMES = 17


def surface_states(system: ClosedLoop, q_start, q_end, t_final):
    """States on the sliding surface ``s1 = 0`` along the move: ``q`` on the segment ``q_start → q_end``
    and ``q̇ = q̇_d − Λ(q − q_d)`` at times in ``[0, t_final]`` (one time for a set-point).
    There ``σ = s1ᵀLᵀY1 = 0``: the switching function is in its linear region, as in a sliding run."""
    dtype = q_start.dtype
    n_t = 1 if system.reference.kind == "setpoint" else PATH_TIMES
    ts = jnp.linspace(0.0, t_final, n_t, dtype=dtype)
    qs = jnp.linspace(q_start, q_end, PATH_POINTS)
    Lam = as_matrix(system.gains.Lambda, q_start.shape[0], dtype)

    def at(t, q):
        q_d, qd_d, _, _ = evaluate(system.reference, t)
        return t, q, qd_d - Lam @ (q - q_d)

    T, Qs = jnp.meshgrid(jnp.arange(n_t), jnp.arange(PATH_POINTS), indexing="ij")
    return jax.vmap(at)(ts[T.ravel()], qs[Qs.ravel()])


def _path_rate(system, q_start, q_end, t_final):
    t, q, qd = surface_states(system, q_start, q_end, t_final)

    def rate(t, q, qd):
        lin = layer_linearization(system, t, q, qd)
        return fast_rate(lin.Fq, lin.Fv)

    return jnp.nanmax(jax.vmap(rate)(t, q, qd))  # NaN where it cannot assemble


@functools.cache
def _path_rate_compiled_with(options: tuple = ()):
    return jax.jit(_path_rate, compiler_options=dict(options) or None)


def path_rate(system: ClosedLoop, q_start, q_end, t_final: float = 2.0, compiler_options: dict | None = None) -> float:
    """The fastest decaying closed-loop mode on the sliding surface along the move [1/s] (boundary layer included);
    ``compiler_options``: XLA options for its compilation (as ``jax.jit``'s)."""
    as_vec = lambda x: jnp.atleast_1d(jnp.asarray(x, jnp.result_type(float)))  # noqa: E731
    rate = _path_rate_compiled_with(tuple(sorted((compiler_options or {}).items())))
    return float(rate(system, as_vec(q_start), as_vec(q_end), jnp.asarray(t_final, jnp.result_type(float))))


def suggested_dt(rate: float, integrator: str = "rk4", dt_max: float = 1e-3) -> float:
    """The largest of ``{1, 2, 5}·10^k`` s at most ``dt_max`` that keeps ``dt·rate`` within half the
    integrator's real-axis limit (:data:`REAL_LIMIT`); ``dt_max`` for the implicit methods."""
    if integrator in integrators.IMPLICIT or not math.isfinite(rate) or rate <= 0:
        return dt_max
    limit = 0.5 * REAL_LIMIT[integrator] / rate
    for k in range(3, 12):
        for mant in (5, 2, 1):
            dt = mant * 10.0 ** (-k)
            if dt <= min(limit, dt_max):
                return dt
    return 1e-12
