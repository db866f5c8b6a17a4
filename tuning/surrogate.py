"""What the law looks like while it is tuned: smooth switching, a resolvable boundary layer, continuation, smoothing.

The exact gradient of a tuning loss is only useful where it describes the loss's trend at the
scale of an optimiser step.  With a thin ``sat`` boundary layer it does not: inside the layer
the switching term is a feedback of rate

    r_sw = ᾱ (LᵀY1)² / (ε A)            [1/s]

on the sliding variable (``A = LᵀML``), and once ``r_sw dt`` passes RK4's stability limit
(2.79) the discrete loop chatters across the layer.  The loss is then a rough function of the
gains below any usable step, and its exact gradient (up to 1e18 measured) describes that
roughness.  A :class:`Surrogate` says how the law is changed *during tuning* only:

* ``switching``: ``"tanh"`` (smooth) instead of the user's ``"sat"``;
* ``eps_floor = ρ``: the law uses ``max(ε, ρ ᾱ)`` so that ``ε/ᾱ ≥ ρ``; :func:`layer_floor`
  computes the ``ρ`` at which ``r_sw dt ≤ κ`` along a trajectory (``κ = 1``: the layer's
  dynamics resolved by the step, not merely stable);
* ``floor_reference``: the floor follows the reference being tuned, ``ρ(z)`` =
  :func:`reference_floor` of the iterate's reference (``(LᵀY1)²/A`` along the desired motion,
  where a sliding trajectory is), at least ``eps_floor``: a faster move raises the floor with it;
* ``widen``/``widen_steps``: continuation, the layer ``ε`` widened by ``widen`` at the first
  step and narrowed geometrically to ``ε`` over ``widen_steps`` steps;
* ``smoothing``/``samples``: Gaussian smoothing of the loss in the unconstrained space,
  ``E_u L(z + σu)`` over ``samples`` fixed antithetic draws (common random numbers; it
  multiplies the cost of a loss by ``samples``).

The tuned gains are reported with the floor included (the ``ε`` the law used) and are
validated with the user's real law (``sat`` at that ``ε``) on held-out plants.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

import jaxmech as jm
from jaxmech import schedule as schedules
from jaxmech.control import SWITCHING, as_matrix
from jaxmech.model import unknown_name
from jaxmech.reference import evaluate
from jaxmech.terms import model_terms

RK4_LIMIT = 2.785  # dt·rate at which RK4 stops damping a decaying mode x' = −rate·x


@dataclass(frozen=True)
class Surrogate:
    """The law during tuning (see the module docstring).  ``Surrogate()`` is the real law unchanged."""

    switching: str | None = None  # None: the user's switching
    eps_floor: float | None = None  # ρ, the lower bound on ε/ᾱ
    widen: float = 1.0
    widen_steps: int = 0
    smoothing: float = 0.0
    samples: int = 0
    seed: int = 0
    floor_reference: bool = False
    kappa: float = 1.0  # the floor_reference target for r_sw dt

    def __post_init__(self):
        if self.switching is not None and self.switching not in SWITCHING:
            raise ValueError(unknown_name("switching", self.switching, SWITCHING))
        if self.eps_floor is not None and not (math.isfinite(self.eps_floor) and self.eps_floor >= 0):
            raise ValueError(f"eps_floor={self.eps_floor} must be a non-negative number")
        if not (math.isfinite(self.widen) and self.widen >= 1):
            raise ValueError(f"widen={self.widen} must be >= 1")
        if not (isinstance(self.widen_steps, int) and self.widen_steps >= 0):
            raise ValueError(f"widen_steps={self.widen_steps} must be a non-negative integer")
        if not (math.isfinite(self.smoothing) and self.smoothing >= 0):
            raise ValueError(f"smoothing={self.smoothing} must be >= 0")
        if self.smoothing > 0 and not (self.samples >= 2 and self.samples % 2 == 0):
            raise ValueError(f"smoothing needs an even number of samples >= 2 (antithetic pairs), got {self.samples}")

    def real(self) -> "Surrogate":
        """The same parameterisation (floors included) under the user's law: what validation runs."""
        return Surrogate(eps_floor=self.eps_floor, floor_reference=self.floor_reference, kappa=self.kappa)

    def floor(self, mech, reference, dt, integrator="rk4"):
        """``ρ`` for a reference (``None`` without a floor); traced where the reference is.  Under a linearly implicit
        ``integrator`` (``jaxmech.integrators.IMPLICIT``, stable on every decaying mode) only ``eps_floor``: the floor
        along the reference is what an explicit step resolves."""
        if not self.floor_reference or integrator in jm.integrators.IMPLICIT:
            return self.eps_floor
        rho = reference_floor(mech, reference, dt, self.kappa)
        return rho if self.eps_floor is None else jnp.maximum(rho, self.eps_floor)

    def widening(self, step: int) -> float:
        """The factor on ``ε`` at optimiser step ``step``: ``widen`` at 0, down to 1 at ``widen_steps``."""
        if self.widen_steps == 0 or step >= self.widen_steps:
            return 1.0
        return float(self.widen ** (1.0 - step / self.widen_steps))

    def directions(self, n: int) -> jax.Array | None:
        """The fixed ``σ u`` perturbations, antithetic pairs ``±u`` (``None`` without smoothing)."""
        if not self.smoothing > 0:
            return None
        u = np.random.default_rng(self.seed).standard_normal((self.samples // 2, n))
        return jnp.asarray(self.smoothing * np.concatenate([u, -u]))


def widened(gains: jm.Gains, factor) -> jm.Gains:
    """``gains`` with ``ε`` multiplied by ``factor`` (a schedule coefficient by coefficient)."""
    eps = gains.eps
    eps = schedules.Schedule(eps.values * factor, eps.lo, eps.hi, eps.coordinate) if schedules.is_schedule(eps) else eps * factor
    return jm.Gains(gains.Lambda, gains.K, eps, gains.alpha_bar, gains.alpha)


def switching_rate(mech, gains: jm.Gains, reference, t, q, qd):
    """``(LᵀY1)²/A`` and ``r_sw = ᾱ (LᵀY1)²/(ε A)`` [1/s] at one state, with the controller's model ``mech``.

    The rate of the switching feedback inside the boundary layer (one degree of freedom; for
    more, the largest eigenvalue of ``A⁻¹ (LᵀY1)(LᵀY1)ᵀ`` is the same expression with a norm).
    ``Y1`` is the reference regressor of :func:`jaxmech.control.control` (Slotine–Li form).
    """
    terms = model_terms(mech, q, qd)
    q_d, qd_d, qdd_d, _ = evaluate(reference, t)
    lam, lam_rate = schedules.value_and_rate(gains.Lambda, q, qd)
    Lam = as_matrix(lam, mech.dof, q.dtype)
    e, ed = q - q_d, qd - qd_d
    v, a = qd_d - Lam @ e, qdd_d - Lam @ ed
    if lam_rate is not None:
        a = a - lam_rate * e
    N1 = terms.M @ terms.Ld + terms.Nc @ terms.L
    Y1 = (terms.M @ terms.L @ a + N1 @ v + terms.gravity) / gains.alpha
    LY = terms.L.T @ Y1
    ratio = LY @ jnp.linalg.solve(terms.A, LY)  # (LᵀY1)ᵀ A⁻¹ (LᵀY1)
    return ratio, schedules.value_at(gains.alpha_bar, q) * ratio / schedules.value_at(gains.eps, q)


def reference_floor(mech, reference, dt: float, kappa: float = 1.0, samples: int = 128, p: float = 16.0, alpha=1.0):
    """``ρ = dt ‖(LᵀY1)²/A‖_p / κ`` along the desired motion ``(q_d, q̇_d, q̈_d)`` on the nominal model.

    On the sliding surface ``q ≈ q_d``, so ``Y1 ≈ M L q̈_d + N1 q̇_d + N_G``; the ``p``-norm over
    ``samples`` times in ``[0, duration]`` (a set-point: its end point alone) is a smooth upper
    bound of the maximum (within ``samples^(1/p)`` = 1.35 of it at the defaults), so ``ρ`` is
    differentiable in the reference's parameters (move time, knots).  Jitted: called outside a trace (a tuner's
    floor for its result), op by op it compiled some hundred one-operation programs (6.6 s for the slider-crank).
    """
    return _reference_floor(mech, reference, dt, kappa, samples, p, alpha)


@functools.partial(jax.jit, static_argnames=("samples",))
def _reference_floor(mech, reference, dt, kappa, samples, p, alpha):
    if reference.kind in ("quintic", "spline"):
        ts = reference.duration * jnp.linspace(0.0, 1.0, samples)
    else:
        ts = jnp.zeros((1,))

    def ratio(t):
        q, qd, qdd, _ = evaluate(reference, t)
        terms = model_terms(mech, q, qd)
        N1 = terms.M @ terms.Ld + terms.Nc @ terms.L
        LY = terms.L.T @ (terms.M @ terms.L @ qdd + N1 @ qd + terms.gravity) / alpha
        return LY @ jnp.linalg.solve(terms.A, LY)

    r = jax.vmap(ratio)(ts)
    return dt * jnp.sum(r ** p) ** (1.0 / p) / kappa


def layer_floor(mech, gains: jm.Gains, reference, q0, dt: float, t_final: float, *, kappa: float = 1.0,
                switching: str = "tanh") -> float:
    """The ``ρ`` such that ``ε/ᾱ ≥ ρ`` keeps ``r_sw dt ≤ kappa`` along the run of ``gains`` on ``mech``.

    ``ρ = dt max_t (LᵀY1)²/A / kappa`` over the saved states of a :func:`jaxmech.simulate` run
    (every step).  The maximum depends on the move (the reference's accelerations) and on ``Λ``;
    it is a floor for gains near ``gains``, so a tuner re-checks it on the result
    (:func:`max_layer_rate`).
    """
    tr = _run(mech, gains, reference, q0, dt, t_final, switching)
    ratio, _ = _largest_rates(mech, gains, reference, tr.t, tr.q, tr.qd)
    return float(dt * ratio / kappa)


def max_layer_rate(mech, gains: jm.Gains, reference, q0, dt: float, t_final: float, *,
                   switching: str = "sat") -> float:
    """``max_t r_sw dt`` along a run of ``mech`` (below ~1 the layer is resolved, above 2.79 RK4 chatters in it)."""
    tr = _run(mech, gains, reference, q0, dt, t_final, switching)
    _, rate = _largest_rates(mech, gains, reference, tr.t, tr.q, tr.qd)
    return float(dt * rate)


@jax.jit
def _largest_rates(mech, gains, reference, t, q, qd):
    """The largest :func:`switching_rate` ``(ratio, rate)`` over the states of a run (jitted, as :func:`reference_floor`)."""
    ratio, rate = jax.vmap(lambda t_, q_, qd_: switching_rate(mech, gains, reference, t_, q_, qd_))(t, q, qd)
    return jnp.max(ratio), jnp.max(rate)


def _run(mech, gains, reference, q0, dt, t_final, switching):
    q0 = jnp.atleast_1d(jnp.asarray(q0, float))
    return jm.simulate(mech, gains, reference, q0, jnp.zeros_like(q0), t_final, dt, switching=switching)
