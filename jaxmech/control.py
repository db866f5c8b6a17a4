"""The force/motion sliding-mode controller of paper §3 (``docs/theory.md``, "The controller").

With ``e = q − q_d`` (Eq. 13):

* sliding surface ``s1 = ė + Λ e`` (Eq. 14), ``q̇_r = q̇_d − Λ e``, ``q̈_r = q̈_d − Λ ė``;
* regressor (``r = 1``): ``"reference"`` (default, the Slotine–Li form the proof needs,
  Eqs. 18-21) ``Y1 α = M L q̈_r + N1 q̇_r + N_G`` with ``N1 = M L̇ + N_C L`` (Eq. 10);
  ``"desired"`` (Eq. 37) the same with ``q̇_d, q̈_d``;
* switching ``φ = −ᾱ sw(Σ_j s1_j (LᵀY1)_j / ε)`` (Eq. 25) with ``sw`` = ``sign``,
  ``sat`` (boundary layer, default) or ``tanh``;
* control ``U = Y1 φ − L s1 + Φ_Qᵀ λ_c − Q^A`` (Eq. 15), ``λ_c = λ_d − K(λ − λ_d)`` (Eq. 16).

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

from .dynamics import ForceFeedback, applied_force
from .model import Mechanism, unknown_name
from .terms import ModelTerms

REGRESSORS = ("reference", "desired")
SWITCHING = ("sat", "tanh", "sign")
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
    """

    Lambda: jax.Array | float = 5.0
    K: jax.Array | float = 20.0
    eps: jax.Array | float = 0.05
    alpha_bar: jax.Array | float = 1.0
    alpha: jax.Array | float = 1.0

    def as_dict(self) -> dict:
        """``{name: float}`` of scalar gains (for reports and JSON)."""
        return {k: float(getattr(self, k)) for k in GAIN_NAMES}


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


LAYER_SWITCHING = {"sat": "sat_layer", "tanh": "tanh_layer"}
"""Internal variants for :func:`jaxmech.stability.layer_linearization`: same values, slope 1 everywhere."""


def switch(name: str, x):
    """``sgn``, ``sat`` (clip to [−1, 1]) or ``tanh`` of ``x`` (already divided by ε)."""
    if name == "sat":
        return jnp.clip(x, -1.0, 1.0)
    if name == "tanh":
        return jnp.tanh(x)
    if name in ("sat_layer", "tanh_layer"):
        return _layer_slope(switch(name[:-6], x), x)
    if name == "sign":
        return jnp.sign(x)
    raise ValueError(unknown_name("switching", name, SWITCHING))


class ControlOutput(NamedTuple):
    U_m: jax.Array  # U without the force command: Y1 φ − L s1 − Q^A_known, shape (n,)
    s1: jax.Array  # sliding surface, shape (n−m,)
    feedback: ForceFeedback


def sliding_surface(gains: Gains, e, e_dot):
    """``s1 = ė + Λ e`` (Eq. 14)."""
    Lam = as_matrix(gains.Lambda, e.shape[0], e.dtype)
    return e_dot + Lam @ e


def control(
    controller: Mechanism,
    terms: ModelTerms,
    gains: Gains,
    q, qd, q_d, qd_d, qdd_d, lam_d,
    slider_force,
    regressor: str = "reference",
    switching: str = "sat",
) -> ControlOutput:
    """Evaluate the SMC law at one state with the controller's model (Eq. 15).

    ``terms`` are :func:`~jaxmech.terms.model_terms` of the ``controller`` model at the
    measured ``(q, q̇)``; ``slider_force`` the known loads it compensates (``Q^A``).
    """
    dtype = terms.M.dtype
    Lam = as_matrix(gains.Lambda, controller.dof, dtype)
    e, e_dot = q - q_d, qd - qd_d
    s1 = sliding_surface(gains, e, e_dot)
    N1 = terms.M @ terms.Ld + terms.Nc @ terms.L
    if regressor == "reference":
        v, a = qd_d - Lam @ e, qdd_d - Lam @ e_dot
    elif regressor == "desired":
        v, a = qd_d, qdd_d
    else:
        raise ValueError(unknown_name("regressor", regressor, REGRESSORS))
    Y1 = (terms.M @ terms.L @ a + N1 @ v + terms.gravity) / gains.alpha
    sigma = s1 @ (terms.L.T @ Y1)
    phi = -gains.alpha_bar * switch(switching, sigma / gains.eps)
    QA = applied_force(controller, terms.Q, slider_force) if controller.geometry.sliders else jnp.zeros_like(Y1)
    U_m = Y1 * phi - terms.L @ s1 - QA
    m = controller.m
    feedback = ForceFeedback(terms.Phi_Q, as_matrix(gains.K, m, dtype), jnp.broadcast_to(lam_d, (m,)).astype(dtype))
    return ControlOutput(U_m, s1, feedback)
