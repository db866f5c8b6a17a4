"""The force/motion sliding-mode controller of paper §3 (``docs/theory.md``, "The controller").

With ``e = q − q_d`` (Eq. 13):

* sliding surface ``s1 = ė + Λ e`` (Eq. 14), ``q̇_r = q̇_d − Λ e``, ``q̈_r = q̈_d − Λ ė``;
* regressor (``r = 1``): ``"reference"`` (default, the Slotine–Li form the proof needs,
  Eqs. 18-21) ``Y1 α = M L q̈_r + N1 q̇_r + N_G`` with ``N1 = M L̇ + N_C L`` (Eq. 10);
  ``"desired"`` (Eq. 37) the same with ``q̇_d, q̈_d``;
* switching ``φ = −ᾱ sw(Σ_j s1_j (LᵀY1)_j / ε)`` (Eq. 25) with ``sw`` = ``sign``,
  ``sat`` (boundary layer, default), ``tanh`` or ``softsat`` (a smooth ``sat``, see :func:`switch`);
* control ``U = Y1 φ − L s1 + Φ_Qᵀ λ_c − Q^A`` (Eq. 15), ``λ_c = λ_d − K(λ − λ_d)`` (Eq. 16).

Any of ``Λ``, ``K``, ``ε``, ``ᾱ`` may be a :class:`jaxmech.schedule.Schedule` over an
independent coordinate (gain scheduling over the crank angle): it is evaluated at the
measured ``q``.  With a scheduled ``Λ(q)``, ``q̈_r`` is the exact time derivative of
``q̇_r = q̇_d − Λ(q) e``: ``q̈_r = q̈_d − Λ ė − Λ'(q) q̇ e``, so that ``ṡ1 = q̈ − q̈_r`` as the
proof needs.

``λ`` depends algebraically on ``λ_c``; :func:`jaxmech.dynamics.solve_loads` solves the
loop exactly, giving ``λ = λ_d + (I + K)⁻¹ λ_m`` (``docs/theory.md``, "The exact force loop").
The actuator torque is ``τ = Lᵀ U`` [N·m].
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import ForceFeedback, applied_force
from .model import Mechanism, unknown_name
from .schedule import is_schedule, value_and_rate, value_at
from .terms import ModelTerms

REGRESSORS = ("reference", "desired")
SWITCHING = ("sat", "tanh", "sign", "softsat")
SOFTSAT_SHARPNESS = 5.0  # β of "softsat": within log(2)/(2β) = 0.069 of sat, at x = ±1
GAIN_NAMES = ("Lambda", "K", "eps", "alpha_bar", "alpha")


@partial(jax.tree_util.register_dataclass, data_fields=list(GAIN_NAMES), meta_fields=[])
@dataclass(frozen=True)
class Gains:
    """Controller gains (a pytree: batches of gains ``vmap``).

    The defaults are the paper's ``Λ = 5``, ``ᾱ = α = 1`` (§4) and this project's choice of
    the two it leaves open, ``K = 20`` and ``ε = 0.05`` (``docs/parameters.md``).

    Attributes:
        Lambda: ``Λ``, sliding-surface slope [1/s]; scalar or ``(n−m, n−m)``.
        K: ``K``, force-feedback gain [-]; scalar or ``(m, m)``.
        eps: ``ε``, boundary-layer width of ``sat``/``tanh`` [units of ``s1ᵀLᵀY1``, N·m·rad/s].
        alpha_bar: ``ᾱ``, switching amplitude [-] (the proof needs ``ᾱ ≥ |α|``).
        alpha: ``α``, the equivalent parameter of the ``r = 1`` regressor [-].

    ``Lambda``, ``K``, ``eps`` and ``alpha_bar`` may each be a scalar
    :class:`~jaxmech.schedule.Schedule` instead (a gain scheduled over the crank angle).
    """

    Lambda: jax.Array | float = 5.0
    K: jax.Array | float = 20.0
    eps: jax.Array | float = 0.05
    alpha_bar: jax.Array | float = 1.0
    alpha: jax.Array | float = 1.0

    def as_dict(self) -> dict:
        """``{name: float}`` of scalar gains (for reports and JSON); a matrix gain as a list of rows; a schedule as
        ``{"values", "lo", "hi", "coordinate"}``."""
        return {k: _gain_json(getattr(self, k)) for k in GAIN_NAMES}


def _gain_json(gain):
    if is_schedule(gain):
        return {"values": [float(v) for v in gain.values], "lo": gain.lo, "hi": gain.hi, "coordinate": gain.coordinate}
    value = np.asarray(gain, dtype=float)
    return float(value) if value.ndim == 0 else value.tolist()  # a matrix gain as nested lists (rows)


def as_matrix(x, k: int, dtype) -> jax.Array:
    """A scalar gain becomes ``x I_k``; a matrix is kept."""
    x = jnp.asarray(x, dtype)
    return x * jnp.eye(k, dtype=dtype) if x.ndim == 0 else x.reshape(k, k)


@jax.custom_jvp
def _layer_slope(value, x):
    """``value`` with the derivative of ``x`` (slope 1): the switching function linearised as inside its layer."""
    return value


@_layer_slope.defjvp
def _layer_slope_jvp(primals, tangents):
    return _layer_slope(*primals), tangents[1]


LAYER_SWITCHING = {"sat": "sat_layer", "tanh": "tanh_layer", "softsat": "softsat_layer"}
"""Internal variants for :func:`jaxmech.stability.layer_linearization`: same values, slope 1 everywhere."""

def _log_cosh(y):
    a = jnp.abs(y)
    return a + jnp.log1p(jnp.exp(-2.0 * a))  # log cosh y + log 2, overflow-free


def held_sat(regime, x):
    """``sat`` held in one of its pieces: ``regime`` −1 or +1 gives that saturated value, 0 the linear part ``x``,
    beyond the layer's edges too — the smooth extension of the piece a state is in, which
    :func:`jaxmech.integrators.exprb43_sat` steps to locate where the piece ends (``regime`` may be traced)."""
    return jnp.where(regime == 0, x, jnp.asarray(regime, x.dtype))


def switch(name: str, x):
    """``sgn``, ``sat`` (clip to [−1, 1]), ``tanh`` or ``softsat`` of ``x`` (already divided by ε).

    ``softsat`` is a smooth ``sat``: ``(log cosh β(x+1) − log cosh β(x−1)) / 2β`` with
    ``β`` = :data:`SOFTSAT_SHARPNESS`, odd, increasing from −1 to 1, slope ``tanh(β) ≈ 1`` at 0,
    and within ``log 2 / 2β`` of ``sat`` everywhere (the largest gap at ``x = ±1``; ``tanh`` is
    0.24 below ``sat`` there).  A tuning surrogate for ``sat`` (:mod:`tuning.surrogate`).
    """
    if name == "sat":
        return jnp.clip(x, -1.0, 1.0)
    if name == "tanh":
        return jnp.tanh(x)
    if name in ("sat_layer", "tanh_layer", "softsat_layer"):
        return _layer_slope(switch(name[:-6], x), x)

    if name == "softsat":
        b = SOFTSAT_SHARPNESS
        return (_log_cosh(b * (x + 1.0)) - _log_cosh(b * (x - 1.0))) / (2.0 * b)
    if name == "sign":
        return jnp.sign(x)
    raise ValueError(unknown_name("switching", name, SWITCHING))


class ControlOutput(NamedTuple):
    U_m: jax.Array  # U without the force command: Y1 φ − L s1 − Q^A_known, shape (n,)
    s1: jax.Array  # sliding surface, shape (n−m,)
    feedback: ForceFeedback
    phi: jax.Array = None  # the switching term φ = −ᾱ sw(σ/ε) [-]


def sliding_surface(gains: Gains, e, e_dot, q=None):
    """``s1 = ė + Λ e`` (Eq. 14); ``q`` (the measured angle) is needed where ``Λ`` is a schedule."""
    Lam = as_matrix(value_at(gains.Lambda, q), e.shape[0], e.dtype)
    return e_dot + Lam @ e


def control(
    controller: Mechanism,
    terms: ModelTerms,
    gains: Gains,
    q, qd, q_d, qd_d, qdd_d, lam_d,
    slider_force,
    regressor: str = "reference",
    switching: str = "sat",
    regime=None,
) -> ControlOutput:
    """Evaluate the SMC law at one state with the controller's model (Eq. 15).

    ``terms`` are :func:`~jaxmech.terms.model_terms` of the ``controller`` model at the
    measured ``(q, q̇)``; ``slider_force`` the known loads it compensates (``Q^A``).
    """
    dtype = terms.M.dtype
    Lam_value, Lam_rate = value_and_rate(gains.Lambda, q, qd)  # Λ and dΛ/dt (None for a constant Λ)
    Lam = as_matrix(Lam_value, controller.dof, dtype)
    e, e_dot = q - q_d, qd - qd_d
    s1 = e_dot + Lam @ e
    N1 = terms.M @ terms.Ld + terms.Nc @ terms.L
    if regressor == "reference":
        v, a = qd_d - Lam @ e, qdd_d - Lam @ e_dot
        if Lam_rate is not None:
            a = a - Lam_rate * e
    elif regressor == "desired":
        v, a = qd_d, qdd_d
    else:
        raise ValueError(unknown_name("regressor", regressor, REGRESSORS))
    Y1 = (terms.M @ terms.L @ a + N1 @ v + terms.gravity) / gains.alpha
    sigma = s1 @ (terms.L.T @ Y1)
    x = sigma / value_at(gains.eps, q)
    phi = -value_at(gains.alpha_bar, q) * (switch(switching, x) if regime is None else held_sat(regime, x))
    QA = applied_force(controller, terms.Q, slider_force) if controller.geometry.sliders else jnp.zeros_like(Y1)
    U_m = Y1 * phi - terms.L @ s1 - QA
    m = controller.m
    feedback = ForceFeedback(terms.Phi_Q, as_matrix(value_at(gains.K, q), m, dtype), jnp.broadcast_to(lam_d, (m,)).astype(dtype))
    return ControlOutput(U_m, s1, feedback, phi)
