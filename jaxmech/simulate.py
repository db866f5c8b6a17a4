"""Closed-loop simulation: the SMC of :mod:`jaxmech.control` on a mechanism, over ``lax.scan``.

:func:`simulate` validates its inputs in Python (clear ``ValueError`` messages), then runs
one jitted rollout per static configuration (mechanism geometry, formulation, regressor,
switching, integrator, number of steps, decimation).  Everything numeric — parameters,
gains, reference, initial state, loads, ``dt`` — is traced, so new values do not
retrace, and the whole call composes with ``vmap`` and ``grad``.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp

from . import _linalg
import numpy as np

from . import _precision
from ._scalarize import scalarize
from .control import REGRESSORS, SWITCHING, Gains, control
from .dynamics import applied_force, slider_positions, solve_loads
from .engine import (
    SINGULAR_MARGIN,
    Mechanism,
    all_concrete,
    accelerations,
    assembly_margin,
    check_assembly,
    constraint_jacobian,
    full_coordinates,
    length_scale,
    model_terms,
    reduced_inertia,
    resolve_params,
    velocity_map,
)
from .integrators import INTEGRATORS
from .loads import Loads
from .reference import KINDS, Reference, evaluate

MAX_STEPS = 10_000_000
"""Upper limit on ``t_final / dt`` for one call (a longer run should be split)."""

OK, SINGULAR, NON_FINITE = 0, 1, 2
STATUS_NAMES = {OK: "ok", SINGULAR: "singular", NON_FINITE: "non-finite"}


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["t", "q", "qd", "Q", "q_d", "lam", "lam_d", "lam_c", "U", "tau", "s1", "f", "x",
                 "friction", "normal", "status", "t_status"],
    meta_fields=["sliders"],
)
@dataclass(frozen=True)
class Trajectory:
    """A closed-loop run, sampled every ``save_every`` steps (leading axis: time).

    Attributes (SI units):
        t: sample times [s], shape ``(T,)``.
        q, qd: crank angle(s) and rate [rad, rad/s], ``(T, n−m)``.
        Q: full coordinates ``[p; q]``, ``(T, n)``.
        q_d: the reference ``q_d(t)``, ``(T, n−m)``.
        lam, lam_d, lam_c: multipliers ``λ``, desired ``λ_d`` and the force command ``λ_c`` [N], ``(T, m)``.
        U: generalised control force, ``(T, n)``;  tau: actuator torque ``τ = LᵀU`` [N·m], ``(T, n−m)``.
        s1: sliding surface ``ė + Λe`` [rad/s], ``(T, n−m)``.
        f: constraint forces ``F = −Φ_Qᵀλ`` (paper's f1…fn), ``(T, n)``.
        x: slider positions [m], ``(T, sliders)``; friction, normal: friction force and guide
            normal reaction on each slider [N].
        status: ``0`` ok, ``1`` singular, ``2`` non-finite (see :data:`STATUS_NAMES`); the run
            stops integrating at the first failure and holds its last good state.
        t_status: time of the failure [s] (``inf`` when ok).
        sliders: slider names (static).
    """

    t: jax.Array
    q: jax.Array
    qd: jax.Array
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
    status: jax.Array
    t_status: jax.Array
    sliders: tuple = ()

    @property
    def valid(self) -> jax.Array:
        """``True`` for samples taken before a failure."""
        return self.t <= jnp.expand_dims(self.t_status, -1)

    def status_message(self) -> str:
        code = int(np.asarray(self.status))
        if code == OK:
            return "ok"
        return f"{STATUS_NAMES[code]} at t = {float(np.asarray(self.t_status)):.6g} s"


def _closed_loop(mech, plant_p, ctrl_p, gains, reference, loads, regressor, switching, shared_model):
    """``f(t, q, q̇) -> (q̈, extras)`` of the closed loop."""

    def evaluate_all(t, q, qd):
        q_d, qd_d, qdd_d, lam_d = evaluate(reference, t)
        terms = model_terms(mech, q, qd, plant_p)
        terms_c = terms if shared_model else model_terms(mech, q, qd, ctrl_p)
        known = loads.slider_force if loads is not None else 0.0
        ctrl = control(mech, terms_c, gains, q, qd, q_d, qd_d, qdd_d, lam_d, known, regressor, switching, ctrl_p)
        G0 = ctrl.U_m
        if loads is not None and mech.geometry.sliders:
            G0 = G0 + applied_force(mech, terms.Q, loads.slider_force, plant_p)
        sol = solve_loads(mech, terms, q, qd, G0, loads, ctrl.feedback, plant_p)
        return accelerations(terms, sol.G), (terms, ctrl, sol, q_d, lam_d)

    return evaluate_all


@partial(jax.jit, static_argnames=("regressor", "switching", "integrator", "n_save", "save_every", "shared_model",
                                   "checkpoint", "fuse"))
def _rollout(mech, plant_p, ctrl_p, gains, reference, loads, q0, qd0, dt, *, regressor, switching, integrator,
             n_save, save_every, shared_model, checkpoint, fuse):
    step = INTEGRATORS[integrator]
    dtype = q0.dtype
    env = (mech, plant_p, ctrl_p, gains, reference, loads)
    maybe_fused = scalarize if fuse else (lambda fn: fn)

    # the right-hand side and the per-step check run 4 and 1 times a step: fused.  The observation
    # runs once per saved sample and has many outputs; fused it compiles twice as long and runs
    # slower (the toggle at B = 1: 111 against 45 µs a step with save_every = 1), so it stays as written.
    @maybe_fused
    def rhs(env, t, q, qd):
        return _closed_loop(*env, regressor, switching, shared_model)(t, q, qd)[0]

    def observe(t, q, qd):
        _, (terms, ctrl, sol, q_d, lam_d) = _closed_loop(*env, regressor, switching, shared_model)(t, q, qd)
        U = ctrl.U_m + ctrl.feedback.Phi_c.T @ sol.lam_c
        x = slider_positions(mech, terms.Q, plant_p) if mech.geometry.sliders else jnp.zeros((0,), dtype)
        return dict(t=t, q=q, qd=qd, Q=terms.Q, q_d=q_d, lam=sol.lam, lam_d=lam_d, lam_c=sol.lam_c, U=U,
                    tau=terms.L.T @ U, s1=ctrl.s1, f=-terms.Phi_Q.T @ sol.lam, x=x, friction=sol.friction,
                    normal=sol.normal)

    @maybe_fused
    def coordinates_and_margin(env, q):
        mech, plant_p = env[0], env[1]
        Q = full_coordinates(mech, q, plant_p)
        return Q, assembly_margin(constraint_jacobian(mech, Q, plant_p), mech.m, length_scale(mech, plant_p))

    def f(t, q, qd):
        return rhs(env, t, q, qd)

    def one_step(carry, _):
        q, qd, k, status, t_status = carry
        t = k * dt
        q_new, qd_new = step(f, t, (q, qd), dt)
        Q_new, margin = coordinates_and_margin(env, q_new)
        finite = jnp.all(jnp.isfinite(q_new)) & jnp.all(jnp.isfinite(qd_new)) & jnp.all(jnp.isfinite(Q_new))
        singular = finite & ~(margin > SINGULAR_MARGIN)
        new_status = jnp.where(finite, jnp.where(singular, SINGULAR, OK), NON_FINITE)
        fail_now = (status == OK) & (new_status != OK)
        running = (status == OK) & (new_status == OK)
        q = jnp.where(running, q_new, q)
        qd = jnp.where(running, qd_new, qd)
        t_status = jnp.where(fail_now, t + dt, t_status)
        status = jnp.where(status == OK, new_status, status)
        return (q, qd, k + 1, status, t_status), None

    step_fn = jax.checkpoint(one_step) if checkpoint else one_step

    def save_block(carry, index):
        # observe the state at the start of the block, then advance it (except after the last sample)
        obs = observe(carry[2] * dt, carry[0], carry[1])
        advance = lambda c: jax.lax.scan(step_fn, c, None, length=save_every)[0]  # noqa: E731
        carry = jax.lax.cond(index < n_save - 1, advance, lambda c: c, carry)
        return carry, obs

    init = (q0, qd0, jnp.zeros((), dtype), jnp.asarray(OK), jnp.asarray(jnp.inf, dtype))
    final, out = jax.lax.scan(save_block, init, jnp.arange(n_save))
    return out, final[3], final[4]


STABILITY_LIMIT = {"rk4": 2.78, "heun": 2.0, "euler": 2.0, "semi_implicit_euler": 2.0}
"""``dt·rate`` beyond which each integrator is unstable on a decaying mode ``ẋ = −rate·x``."""


def sliding_rate(mech: Mechanism, q, params=None) -> jax.Array:
    """``max eig(A⁻¹ LᵀL)`` [1/s]: how fast ``−L s1`` (Eq. 15) drives ``s1`` to zero, the stiffest closed-loop mode."""
    p = resolve_params(mech, params)
    L = velocity_map(mech, q, p)
    return jnp.max(jnp.real(jnp.linalg.eigvals(_linalg.solve(reduced_inertia(mech, q, p), L.T @ L))))


def suggested_dt(mech: Mechanism, q_start, q_end, integrator: str = "rk4", params=None) -> float:
    """The largest of ``{1, 2, 5}·10^k`` s at most 1 ms that keeps ``dt·rate`` ≤ half the stability limit on the path."""
    rate = _max_rate(mech, q_start, q_end, params)
    if not math.isfinite(rate):
        return 1e-3
    limit = 0.5 * STABILITY_LIMIT[integrator] / rate
    for k in range(3, 9):
        for mant in (5, 2, 1):
            dt = mant * 10.0 ** (-k)
            if dt <= min(limit, 1e-3):
                return dt
    return 1e-9


@jax.jit
def _path_rate(mech, q_start, q_end, params):
    qs = jnp.linspace(q_start, q_end, 17)
    return jnp.nanmax(jax.vmap(lambda q: sliding_rate(mech, q, params))(qs))  # NaN where it cannot assemble


def _max_rate(mech, q_start, q_end, params):
    as_vec = lambda x: jnp.atleast_1d(jnp.asarray(x, float))  # noqa: E731
    return float(_path_rate(mech, as_vec(q_start), as_vec(q_end), params))


def _check_gains(gains: Gains, mech: Mechanism, switching: str) -> None:
    for name in ("Lambda", "K", "eps", "alpha_bar", "alpha"):
        v = np.asarray(getattr(gains, name), dtype=float)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"gain {name}={v.tolist()} is not finite")
        if name != "alpha" and np.any(v < 0):
            raise ValueError(f"gain {name}={v.tolist()} must be non-negative")
        expected = {"Lambda": mech.dof, "K": mech.m}.get(name)
        if expected and v.ndim and v.shape != (expected, expected):
            raise ValueError(f"gain {name} has shape {v.shape}; {mech.name} needs a scalar or ({expected}, {expected})")
    if np.any(np.asarray(gains.Lambda) == 0) and np.ndim(gains.Lambda) == 0:
        raise ValueError("gain Lambda=0 gives no position feedback: it must be > 0")
    if switching in ("sat", "tanh") and not np.all(np.asarray(gains.eps, float) > 0):
        raise ValueError(f"gain eps={np.asarray(gains.eps).tolist()} must be > 0 with switching={switching!r}")
    if float(np.asarray(gains.alpha)) == 0:
        raise ValueError("gain alpha=0: the regressor Y1 = (...)/alpha is undefined")


def simulate(
    mech: Mechanism,
    gains: Gains,
    reference: Reference,
    q0,
    qd0,
    t_final: float,
    dt: float,
    params=None,
    regressor: str = "reference",
    switching: str = "sat",
    integrator: str = "rk4",
    save_every: int = 1,
    loads: Loads | None = None,
    controller_params=None,
    checkpoint: bool = False,
    fuse: bool = True,
) -> Trajectory:
    """Simulate the closed loop ``plant + SMC`` from ``(q0, q̇0)`` for ``t_final`` seconds.

    Args:
        mech: the plant model (:func:`jaxmech.mechanism`).
        gains: :class:`~jaxmech.control.Gains`.
        reference: :func:`~jaxmech.reference.setpoint`, ``quintic`` or ``periodic``.
        q0, qd0: initial crank angle(s) and rate(s), length ``n−m`` [rad, rad/s].
        t_final, dt: horizon and fixed step [s]; ``t_final/dt`` must be an integer
            multiple of ``save_every`` and at most :data:`MAX_STEPS`.
        params: plant parameters (``None``: ``mech.params``; a partial dict overrides).
        regressor: ``"reference"`` (Slotine–Li, default) or ``"desired"`` (Eq. 37).
        switching: ``"sat"`` (default), ``"tanh"`` or ``"sign"``.
        integrator: ``"rk4"`` (default), ``"euler"``, ``"semi_implicit_euler"``, ``"heun"``.
        save_every: keep every k-th step (decimation).
        loads: known slider forces and friction on the plant (:class:`~jaxmech.loads.Loads`).
        controller_params: the controller's model parameters (``None``: the plant's own,
            a perfectly known model).  Monte-Carlo studies pass the nominal ones here.
        checkpoint: rematerialise each step under reverse-mode differentiation
            (``jax.checkpoint``): memory O(steps) of states only, at about one extra forward pass.
        fuse: evaluate the right-hand side unrolled to scalar arithmetic (:mod:`jaxmech._scalarize`),
            which XLA fuses and vectorises over a batch (3.8–5.7× faster under ``vmap`` at B = 1,024,
            ``benchmarks/run.py``); ``False`` runs the array code as written.  Same values to round-off.

    Returns:
        :class:`Trajectory` with ``t_final/dt/save_every + 1`` samples (``t = 0`` included).

    Raises:
        ValueError: for a bad step, horizon, gain, name, or an initial angle at which the
            mechanism cannot assemble (checked only for concrete, non-traced inputs).
    """
    for value, names, what in ((regressor, REGRESSORS, "regressor"), (switching, SWITCHING, "switching"),
                               (integrator, tuple(INTEGRATORS), "integrator"), (reference.kind, KINDS, "reference kind")):
        if value not in names:
            raise ValueError(f"unknown {what} {value!r}: choose one of {', '.join(names)}")
    if not isinstance(save_every, int) or save_every < 1:
        raise ValueError(f"save_every={save_every!r} must be a positive integer")
    if not all_concrete(t_final, dt):
        raise ValueError("t_final and dt set the number of steps and must be concrete Python numbers, not traced")
    t_final, dt = float(t_final), float(dt)
    if not (math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt={dt} must be > 0")
    if not (math.isfinite(t_final) and t_final > 0):
        raise ValueError(f"t_final={t_final} must be > 0")
    n_steps = round(t_final / dt)
    if n_steps > MAX_STEPS:
        raise ValueError(f"t_final/dt = {n_steps} steps exceeds the limit of {MAX_STEPS}: split the run or raise dt")
    if abs(n_steps * dt - t_final) > 1e-9 * max(t_final, 1.0) or n_steps % save_every:
        raise ValueError(f"t_final={t_final} must be a whole number of steps dt={dt} and of blocks save_every={save_every}")
    plant_p = resolve_params(mech, params)
    ctrl_p = plant_p if controller_params is None else resolve_params(mech, controller_params)
    dtype = _precision.float_dtype()
    q0 = jnp.atleast_1d(jnp.asarray(q0, dtype))
    qd0 = jnp.atleast_1d(jnp.asarray(qd0, dtype))
    if q0.shape != (mech.dof,) or qd0.shape != (mech.dof,):
        raise ValueError(f"q0 and qd0 must have length {mech.dof} for {mech.name}; got {q0.shape} and {qd0.shape}")
    if all_concrete(gains):
        _check_gains(gains, mech, switching)
    if all_concrete(q0, plant_p):
        check_assembly(mech, q0, plant_p)
        if all_concrete(reference):
            rate = _max_rate(mech, q0, reference.q_end, plant_p)
            if rate * dt > STABILITY_LIMIT[integrator]:
                warnings.warn(
                    f"dt={dt} is beyond the {integrator} stability limit for {mech.name}: the sliding-surface mode "
                    f"decays at {rate:.4g} 1/s (A/LᵀL = {1e3 / rate:.3g} ms), so dt·rate = {rate * dt:.3g} > "
                    f"{STABILITY_LIMIT[integrator]}; use dt <= {suggested_dt(mech, q0, reference.q_end, integrator, plant_p):g}",
                    stacklevel=2,
                )
    out, status, t_status = _rollout(
        mech, plant_p, ctrl_p, gains, reference, loads, q0, qd0, jnp.asarray(dt, dtype),
        regressor=regressor, switching=switching, integrator=integrator, n_save=n_steps // save_every + 1,
        save_every=save_every, shared_model=controller_params is None, checkpoint=checkpoint,
        fuse=fuse,
    )
    return Trajectory(**out, status=status, t_status=t_status, sliders=mech.geometry.sliders)
