"""Closed-loop simulation: a :class:`~jaxmech.closed_loop.ClosedLoop` stepped over ``lax.scan``.

:func:`simulate` validates its inputs in Python (clear ``ValueError`` messages), then runs
one jitted rollout per static configuration (mechanism geometry, formulation, regressor,
switching, integrator, number of steps, decimation).  Everything numeric — parameters of
the plant and of the controller's model, gains, reference, initial state, loads, ``dt`` —
is traced, so new values do not retrace, and the whole call composes with ``vmap`` and
``grad``.  Failures are data: a :class:`~jaxmech.status.Status` in the trajectory.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass
from functools import cache, partial

import jax
import jax.numpy as jnp
import numpy as np

from . import _precision, integrators, stability
from ._scalarize import materialised, materialised_tree, scalarize
from .closed_loop import ClosedLoop, acceleration, observe, switch_argument
from .control import GAIN_NAMES, REGRESSORS, SWITCHING, Gains
from .integrators import INTEGRATORS
from .kinematics import check_assembly, placement, same_kinematics
from .loads import Loads
from .model import Mechanism, all_concrete, unknown_name
from .reference import KINDS, Reference, setpoint
from .schedule import coefficients, is_schedule
from .status import Status

MAX_STEPS = 10_000_000
"""Upper limit on ``t_final / dt`` for one call (a longer run should be split)."""


@partial(
    jax.tree_util.register_dataclass,
    data_fields=["t", "q", "qd", "Q", "q_d", "lam", "lam_d", "lam_c", "U", "tau", "s1", "f", "x",
                 "friction", "normal", "status", "t_status", "status_rate", "safe_dt"],
    meta_fields=["sliders", "integrator"],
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
        status: a :class:`~jaxmech.status.Status` code; the run stops integrating at a singular or
            non-finite state and holds its last good state; after an unstable step it goes on (a later
            singular or non-finite state replaces the status).
        t_status: time of the failure [s] (``inf`` when ok); for an unstable step, the time of the
            state whose linearisation failed the check (the step from it was not taken).
        status_rate: for an unstable step (also one a later singular or non-finite state replaced in
            ``status``), the fastest decaying closed-loop mode there [1/s]
            (:func:`jaxmech.stability.fast_rate`); 0 otherwise.
        safe_dt: for an unstable step (as ``status_rate``), the largest step the integrator is stable with
            there [s] (:func:`jaxmech.stability.safe_dt`); ``inf`` otherwise.
        sliders: slider names (static);  integrator: its name (static).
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
    status_rate: jax.Array
    safe_dt: jax.Array
    sliders: tuple = ()
    integrator: str = ""

    @property
    def valid(self) -> jax.Array:
        """``True`` for samples taken before a failure."""
        return self.t <= jnp.expand_dims(self.t_status, -1)

    def status_message(self) -> str:
        """``"ok"``, or what went wrong and when (for one trajectory), e.g. ``"unstable step at t = 0.03 s: the
        closed loop's fastest mode there (the boundary layer's included) has rate 4.29e+03 1/s, stable only for
        dt <= 0.00065 s (rk4); a step that resolves it: dt = 0.0002 s"`` (half the stability limit)."""
        code = Status(int(np.asarray(self.status)))
        if code == Status.OK:
            return "ok"
        text = f"{code.label} at t = {float(np.asarray(self.t_status)):.6g} s"
        if code == Status.NON_FINITE and float(np.asarray(self.t_status)) == 0.0:
            text += ": a parameter, a reference value or the initial state is inf or NaN"
        rate = float(np.asarray(self.status_rate))
        if code != Status.UNSTABLE_STEP and rate > 0:  # the cause may be the step or the mechanism (a dead point)
            text += (f", after a step beyond {self.integrator}'s stability: the closed loop's fastest mode had rate "
                     f"{rate:.3g} 1/s, stable only for dt <= {float(np.asarray(self.safe_dt)):.3g} s")
        if code == Status.UNSTABLE_STEP:
            text += (f": the closed loop's fastest mode there (the boundary layer's included) has rate {rate:.3g} 1/s, "
                     f"stable only for dt <= {float(np.asarray(self.safe_dt)):.3g} s"
                     + (f" ({self.integrator}); a step that resolves it: dt = "
                        f"{stability.suggested_dt(rate, self.integrator):g} s" if self.integrator in stability.REAL_LIMIT else ""))
        return text


def save_stride(t_final: float, dt: float, save_dt: float) -> int:
    """Steps between saved samples: the largest ``k ≤ save_dt/dt`` (at least 1) that divides the run."""
    n_steps = round(t_final / dt)
    k = max(1, round(save_dt / dt))
    while n_steps % k:
        k -= 1
    return k


def _rollout_program(system, q0, qd0, dt, stride=None, *, integrator, n_save, save_every, checkpoint, fuse,
                     step_check=True, group_checks=False):
    """``n_save`` samples, each ``save_every`` steps of ``dt`` apart; ``save_every=None``: ``stride`` steps apart, a
    traced whole number (the blocks in a ``fori_loop``), so runs with the same ``n_save`` share one compilation.
    ``group_checks``: the loop layout for one run (below), the same trajectory and status."""
    step = INTEGRATORS[integrator]
    dtype = q0.dtype
    maybe_fused = scalarize if fuse else (lambda fn: fn)
    # the right-hand side, the per-step check and the observation are fused (the lean closed loop's
    # observation fused: slider-crank, B = 1,024, 3.7x the throughput with save_every = 1).  The check
    # fused sees that only whether σ(q) is finite is needed: for asin/acos/atan2 a test of their arguments.
    rhs = maybe_fused(acceleration)
    placed = maybe_fused(placement)
    observed = maybe_fused(observe)

    def rhs_of(loop):
        if fuse:  # each stage's q̈ computed once (XLA would copy the fused arithmetic into every reader)
            return lambda t_, q_, qd_: materialised(rhs(loop, t_, q_, qd_))
        return lambda t_, q_, qd_: rhs(loop, t_, q_, qd_)

    f = rhs_of(system)
    fused_linearization = maybe_fused(stability.linearization)  # the implicit steps' Jacobian

    def linearized(loop, t_, q_, qd_):
        # fused, f and its Jacobian computed once, by one kernel: the step reads them in dozens of kernels, into each
        # of which XLA:CPU would copy the whole program (the quick-return's exprb43_sat, 256 plants: compiled in 34
        # instead of 49 s, run in 0.40 instead of 0.81 s; `jaxmech reproduce` 155 -> 122 s; docs/performance.md)
        lin = fused_linearization(loop, t_, q_, qd_)
        return materialised_tree(lin) if fuse else lin

    if integrator in integrators.IMPLICIT:  # they linearise f every step: from one fused program
        kink = {}
        if integrator in integrators.SPLIT_AT_LAYER and system.switching == "sat":  # σ/ε locates the layer's edges
            arg = maybe_fused(switch_argument)

            def piece(regime):  # the law held in one piece of sat: smooth across the edges
                held = dataclasses.replace(system, regime=regime)
                return integrators.RHS(rhs_of(held), lambda t_, q_, qd_: linearized(held, t_, q_, qd_))

            kink = dict(switch_argument=lambda t_, q_, qd_: arg(system, t_, q_, qd_), piece=piece)
        f = integrators.RHS(f, lambda t_, q_, qd_: linearized(system, t_, q_, qd_), **kink)
    check_step = step_check and integrator not in integrators.IMPLICIT  # those are stable on every decaying mode
    no_check = stability.no_check(q0)
    layer = maybe_fused(stability.layer_jacobians)

    def check(t, q, qd):  # is the step stable for the closed loop's fastest mode here, the layer's included?
        Fq, Fv = jax.lax.stop_gradient(layer(system, t, q, qd))  # status only: no gradient
        return stability.check(integrator, Fq, Fv, dt)

    every = stability.CHECK_EVERY
    n_steps = (n_save - 1) * save_every if save_every is not None else None

    def advance(carry, now, padded):
        """One step; ``now``: the step check made at the start of this step's group of ``CHECK_EVERY`` steps, which
        only a step with ``k % CHECK_EVERY == 0`` acts on.  ``padded``: steps past the run's end change nothing."""
        q, qd, k, status, t_status, failed = carry
        t = k * dt
        q_new, qd_new = step(f, t, (q, qd), dt)
        exists, regular = placed(system.plant, q_new)
        finite = jnp.all(jnp.isfinite(q_new)) & jnp.all(jnp.isfinite(qd_new)) & exists
        hard = jnp.where(finite, jnp.where(regular, Status.OK, Status.SINGULAR), Status.NON_FINITE)
        # a singular or non-finite state stops the run; an unstable step is recorded and the run goes on
        # (its later samples are not to be trusted: Trajectory.valid), so a singularity after it still shows
        alive = (status == Status.OK) | (status == Status.UNSTABLE_STEP)
        if padded:
            alive = alive & (k < n_steps)
        stop_now = alive & (hard != Status.OK)
        running = alive & (hard == Status.OK)
        flag_now = (status == Status.OK) & now.unstable & (hard == Status.OK) & alive & (k % every == 0)
        q = jnp.where(running, q_new, q)
        qd = jnp.where(running, qd_new, qd)
        t_status = jnp.where(stop_now, t + dt, jnp.where(flag_now, t, t_status))
        failed = jax.tree_util.tree_map(lambda old, new: jnp.where(flag_now, new, old), failed, now)
        status = jnp.where(stop_now, hard, jnp.where(flag_now, Status.UNSTABLE_STEP, status))
        return q, qd, k + 1, status, t_status, failed

    step_fn = jax.checkpoint(advance, static_argnums=(2,)) if checkpoint else advance

    def checked(carry):  # the step check at the carry's state
        return check(carry[2] * dt, carry[0], carry[1])

    def steps(carry, now, count, padded=False):  # ``count`` steps under one check result
        if count == 1:
            return step_fn(carry, now, padded)
        return jax.lax.scan(lambda c, _: (step_fn(c, now, padded), None), carry, None, length=count)[0]

    # With group_checks, where samples are saved more often than the step is checked (one run saving every step),
    # the check is made at the start of each group of CHECK_EVERY steps, outside the steps, so that no step carries a
    # branch: a lax.cond in every step cost one slider-crank run 4.5 against 3.0 ms.  Under vmap the nested loop is
    # the slower (B = 256 rollouts of 500 steps saving each: 0.020 against 0.011 s, their derivatives 1.4-2.1x), so
    # batches and derivatives keep a branch on k in every step.
    if not check_step:
        layout = "unchecked"
    elif group_checks and save_every is not None and save_every < every and every % save_every == 0:
        layout = "blocks in each group"
    else:
        layout = "branching"

    def branching_step(carry, _):
        now = jax.lax.cond(carry[2] % every == 0, checked, lambda c: no_check, carry)
        return step_fn(carry, now, False), None

    def save_block(carry, _):  # save_every steps, then the state reached: only (q, q̇) leave the loop
        if save_every is not None:
            carry = (jax.lax.scan(branching_step, carry, None, length=save_every)[0] if layout == "branching"
                     else steps(carry, no_check, save_every))
        else:  # a while loop: forward-mode derivatives only
            body = (lambda _, c: branching_step(c, None)[0]) if layout == "branching" else \
                (lambda _, c: step_fn(c, no_check, False))
            carry = jax.lax.fori_loop(0, stride, body, carry)
        return carry, (carry[0], carry[1])

    init = (q0, qd0, jnp.zeros((), dtype), jnp.asarray(Status.OK, jnp.int32), jnp.asarray(jnp.inf, dtype), no_check)
    if layout == "blocks in each group":  # the last group padded past the run's end, its extra samples dropped
        per_group = every // save_every
        groups = -(-(n_save - 1) // per_group)
        padded = groups * per_group != n_save - 1

        def group(carry, _):
            now = checked(carry)

            def block(c, _):
                c = steps(c, now, save_every, padded)
                return c, (c[0], c[1])

            return jax.lax.scan(block, carry, None, length=per_group)

        final, saved = jax.lax.scan(group, init, None, length=groups)
        q_saved, qd_saved = (x.reshape(-1, *x.shape[2:])[: n_save - 1] for x in saved)
    else:
        final, (q_saved, qd_saved) = jax.lax.scan(save_block, init, None, length=n_save - 1)
    q_all = jnp.concatenate([q0[None], q_saved])
    qd_all = jnp.concatenate([qd0[None], qd_saved])
    # sample i is the state after i·save_every steps, at t = (i·save_every)·dt (the loop's step count k is the
    # same whole number in floating point); the signals are the same function of the same states, evaluated
    # for all samples at once after the loop (a single run: 2.6x faster than saving 17 signals every step)
    t_all = (jnp.arange(n_save) * (stride if save_every is None else save_every)).astype(dtype) * dt
    obs = jax.vmap(observed, in_axes=(None, 0, 0, 0))(system, t_all, q_all, qd_all)
    out = dict(t=t_all, q=q_all, qd=qd_all, **obs._asdict())
    status, t_status, failed = final[3], final[4], final[5]
    flagged = failed.unstable  # a step failed the check, whether or not a later failure replaced the status
    if check_step:  # the bisection only for a run that failed the check (a branch for one run; under vmap both run)
        safe = jax.lax.cond(flagged, lambda f: stability.safe_dt(integrator, f.Fq, f.Fv, dt),
                            lambda f: jnp.full((), jnp.inf, dtype), failed)
    else:
        safe = jnp.full((), jnp.inf, dtype)
    return out, status, t_status, jnp.where(flagged, failed.rate, 0.0), jnp.where(flagged, safe, jnp.inf)


def option_items(compiler_options: dict | None) -> tuple:
    """XLA options as sorted ``(name, value)`` pairs: hashable, a cache key for the program compiled with them."""
    return tuple(sorted((compiler_options or {}).items()))


@cache
def _rollout_compiled_with(options: tuple = ()):
    """:func:`_rollout_program` jitted with the XLA options ``options`` (sorted ``(name, value)`` pairs)."""
    return jax.jit(_rollout_program, compiler_options=dict(options) or None,
                   static_argnames=("integrator", "n_save", "save_every", "checkpoint", "fuse", "step_check",
                                    "group_checks"))


_rollout = _rollout_compiled_with()


BATCH_COMPILER_OPTIONS = {"xla_cpu_prefer_vector_width": 512}
"""XLA options for a batch of rollouts (``vmap``) compiled for the CPU: 512-bit vectors (AVX-512 where the CPU
has it).  Measured (``benchmarks/lean_vs_array.py``, 2 host devices, loaded machine): 1.4–1.6× the
throughput of the default at B = 1,024 and 16,384 for the slider-crank, quick-return and toggle; no
clear effect at B = 1."""

FUSED_BATCH_COMPILER_OPTIONS = {"xla_cpu_use_fusion_emitters": False}
"""Added for a batch of fused closed loops stepped by an explicit integrator: XLA:CPU's elemental emitters instead
of its fusion emitters.  Measured in back-to-back runs of ``benchmarks/run.py --only closed_form,mechanisms``
(2 host devices, 2026-12-15; ``benchmarks/results/2026-12-15T181551-before-elemental-emitters.json`` against
``…T181829.json``): the slider-crank at B = 16,384 35.8 → 47.9 M sample-steps/s, at B = 1,024 the slider-crank,
quick-return (RK4, 1 µs) and toggle 1.2× faster, the fused five-bar 0.26 → 3.9 M.  With the option set for every
program (``XLA_FLAGS``, ``…T181656-elemental-emitters-everywhere.json``) the five-bar's array code ran 0.27 → 0.23 M,
and a one-off script measured an ``exprb43_sat`` batch 1.1× and the gradients 1.2–1.4× slower: so only fused
explicit batches get it.  Set only where this XLA knows the option (later releases drop it)."""


SHARDED_BATCH_COMPILER_OPTIONS = {"xla_disable_hlo_passes": "cpu-parallel-task-assigner"}
"""Added for a batch sharded over at least as many host devices as the process has CPU cores
(:func:`host_cores`): XLA:CPU without its parallel task assignment, which splits each kernel whose estimated cost
is large enough (a fused right-hand side or sine–cosine of 512 samples is) into tasks for the intra-op
thread pool.  Where every core already runs one device's loop the split adds only dispatch and
synchronisation to every step.  Measured 2026-12-23 (one-off scripts on ``benchmarks/run.py``'s batch runner,
interleaved, 500 steps, B = 1,024 on 2 host devices of a 2-core machine, the same final states to the bit): the
slider-crank at 1 ms 34.6 → 24.3 ms, the quick-return at 1 µs 47.6 → 39.3 ms, the toggle at 0.2 ms 42.3 → 28.2 ms,
an ``exprb43_sat`` quick-return batch 429 → 404 ms; on one device, the split is what uses the second core
(32.5 against 41.9 ms without it), so a batch on fewer devices than cores keeps it."""


def host_cores() -> int:
    """The CPU cores this process may run on (its affinity where the OS reports one), as XLA:CPU counts them."""
    try:
        return len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def merged_compiler_options(*options: dict | None) -> dict | None:
    """XLA option dictionaries merged left to right, a later value replacing an earlier one, except for
    ``xla_disable_hlo_passes``, whose lists of pass names are joined; ``None`` where nothing is set."""
    merged, passes = {}, []
    for opts in options:
        for name, value in (opts or {}).items():
            if name == "xla_disable_hlo_passes":
                passes += [p for p in str(value).split(",") if p and p not in passes]
            else:
                merged[name] = value
    if passes:
        merged["xla_disable_hlo_passes"] = ",".join(passes)
    return merged or None


@cache
def _xla_accepts(option: str, value) -> bool:
    """Whether this XLA's CPU compiler takes ``option`` (a trivial program compiled with it, once)."""
    try:
        jax.jit(lambda x: x + 1).lower(1.0).compile(compiler_options={option: value})
    except Exception:  # an unknown option is an XlaRuntimeError, whose class moved between jaxlib releases
        return False
    return True


def batch_compiler_options(fused: bool = False, integrator: str = "rk4", devices: int = 1) -> dict | None:
    """XLA options for ``jax.jit`` of a batch of rollouts: :data:`BATCH_COMPILER_OPTIONS` when the default backend is
    the CPU, with :data:`FUSED_BATCH_COMPILER_OPTIONS` where the closed loop is ``fused`` (:func:`fused_by_default`
    for ``fuse=None``) and ``integrator`` explicit, and :data:`SHARDED_BATCH_COMPILER_OPTIONS` where the batch is
    sharded over ``devices`` host devices, at least as many as :func:`host_cores`; ``None`` on other backends."""
    if jax.default_backend() != "cpu":
        return None
    options = dict(BATCH_COMPILER_OPTIONS)
    if fused and integrator not in integrators.IMPLICIT:
        options.update({k: v for k, v in FUSED_BATCH_COMPILER_OPTIONS.items() if _xla_accepts(k, v)})
    if devices >= host_cores():
        options = merged_compiler_options(options, SHARDED_BATCH_COMPILER_OPTIONS)
    return options


QUICK_COMPILER_OPTIONS = {
    "xla_disable_hlo_passes": "while-loop-invariant-code-motion,simplify-while-loops",
    "xla_backend_optimization_level": 0,
    "xla_cpu_use_fusion_emitters": False,
}
"""XLA:CPU options for a program that runs for less time than it takes to compile: without the two while-loop
passes that dominate the compilation of the nested loops of :func:`jaxmech.integrators.exprb43_sat` (its edge
search inside the time loop), LLVM without its optimisations and the elemental emitters (the options the test suite
compiles with, ``tests/conftest.py``).  ``jaxmech reproduce`` compiles its cases and its short tuning runs with them,
:func:`jaxmech.monte_carlo` its short studies (:data:`jaxmech.montecarlo.QUICK_SAMPLE_STEPS`).

Measured 2026-12-23 on the 2-core machine (one-off scripts; ``benchmarks/results/2026-12-23-quick-compile/``):

* XLA's pass timings (``TF_CPP_VMODULE=hlo_pass_pipeline=1``) for the quick-return's forward-mode tuning gradient
  (29,000 HLO operations before optimisation): of its HLO passes, while-loop-invariant code motion and the while-loop
  simplifier, run again and again inside the simplification pipeline, took the largest shares; its compilation
  56 → 45 s without them, 34 s with all three options;
* the quick-return's 32-draw robustness study: compiled and run 66 → 55 s, but its run (32 draws and the check of 16
  at dt/4) 2.6 → 9.4 s: past about 80 draws the default compiles the faster program overall;
* reproduce's tuning of the quick-return (nominal plant, 1.5 s at 1 ms, ``exprb43_sat``, forward mode), on a loaded
  machine: 8 Adam steps 89.7 → 65.4 s, 24 steps 103.9 → 69.2 s (the steps themselves too short to tell apart);
* ``jaxmech reproduce`` back to back with empty caches: 222 s wall, 383 s CPU before, 161 s and 251 s with these
  options, 178 s and 276 s without the LLVM level; every figure of its report the same."""

QUICK_STEPS = 1_000_000
"""A single run of at most this many steps (its check at ``dt/4`` counted) is short beside its compilation: the
``simulate`` and ``animate`` commands compile it with :func:`quick_compiler_options`.  Measured 2026-12-25 (one-off
script, fresh processes, empty caches, 2 s at the paper's gains and its check at ``dt/4`` sharing the compilation):
the first run slider-crank (RK4, 1 ms) 3.41 → 2.02 s, toggle (RK4, 0.1 ms) 5.38 → 3.29 s, quick-return
(``exprb43_sat``, 1 ms) 12.5 → 6.2 s; the compiled runs at ``dt/4`` 0.016 → 0.019 s, 0.177 → 0.216 s (2.2 → 2.7 µs
a step) and 0.045 → 0.049 s; the final states the same to the bit.  At 0.5 µs more a step, a million steps cost
0.5 s, less than the compilation saved."""


def short_run_compiler_options(work: int, limit: int = QUICK_STEPS) -> dict | None:
    """:func:`quick_compiler_options` for work of at most ``limit`` (default: a run of at most :data:`QUICK_STEPS`
    steps, everything it compiles for, a check at ``dt/4`` included), else ``None`` (XLA's defaults): what the
    commands pass for a program short beside its compilation (``tune``: steps × plants against its own limit)."""
    return quick_compiler_options() if work <= limit else None


def quick_compiler_options() -> dict | None:
    """:data:`QUICK_COMPILER_OPTIONS` that this XLA knows, on the CPU backend (``None`` on others)."""
    if jax.default_backend() != "cpu":
        return None
    return {k: v for k, v in QUICK_COMPILER_OPTIONS.items() if _xla_accepts(k, v)}


def suggested_dt(plant: Mechanism, q_start=None, q_end=None, integrator: str = "rk4", *, gains: Gains | None = None,
                 reference: Reference | None = None, controller: Mechanism | None = None, loads: Loads | None = None,
                 regressor: str = "reference", switching: str = "sat", t_final: float = 2.0) -> float:
    """A safe fixed step for the closed loop: the largest of ``{1, 2, 5}·10^k`` s at most 1 ms that keeps
    ``dt·rate`` within half the integrator's stability limit, ``rate`` the fastest decaying closed-loop mode
    on the sliding surface along the move (:func:`jaxmech.stability.path_rate`: the boundary layer's
    ``ᾱ (LᵀY1)²/(α ε A)`` included).  1 ms for the implicit integrators.

    ``q_start``, ``q_end`` default to the geometry's default move (``q0 → q_target``), ``gains`` to the
    paper's, ``reference`` to the set-point ``q_end``.  Needs concrete values.
    """
    if integrator in integrators.IMPLICIT:
        return stability.suggested_dt(math.inf, integrator)
    q_start = plant.geometry.q0 if q_start is None else q_start
    q_end = (plant.geometry.q_target if reference is None else reference.q_end) if q_end is None else q_end
    reference = setpoint(q_end) if reference is None else reference
    system = ClosedLoop(plant, controller, Gains() if gains is None else gains, reference, loads, regressor, switching)
    # a run of 3 ms beside its compilation: XLA's quick options (0.81 -> 0.25 s for the slider-crank, cold cache)
    return stability.suggested_dt(stability.path_rate(system, q_start, q_end, t_final, quick_compiler_options()),
                                  integrator)


STIFF_DT = 5e-5
"""The RK4 step [s] below which ``exprb43_sat`` at 1 ms costs less (:func:`suggested_integrator`): one of its steps
costs 10–20 RK4 steps (``docs/integrators.md``'s table, one run after compilation: the quick-return 18 µs a step
against RK4's 1.8 µs, the toggle 30 against 1.6 µs)."""


def suggested_integrator(plant: Mechanism, q_start=None, q_end=None, *, switching: str = "sat", **closed_loop) -> str:
    """``"rk4"``, or ``"exprb43_sat"`` where the ``sat`` law's boundary layer is so stiff along the move that RK4's
    :func:`suggested_dt` is below :data:`STIFF_DT` (the quick-return at the paper's gains: 5e-7 s, 4 M steps for 2 s,
    against 2,000 steps of ``exprb43_sat`` at 1 ms).  The choice is about stability and cost; whether a run's figures
    hold at its step is what :func:`jaxmech.converged_simulation` checks.  ``closed_loop`` are
    :func:`suggested_dt`'s keyword arguments (``gains``, ``reference``, ``controller``, ``loads``, ``regressor``,
    ``t_final``); other laws than ``sat`` get ``"rk4"`` (``exprb43_sat`` splits its steps at ``sat``'s edges only)."""
    if switching != "sat":
        return "rk4"
    return "rk4" if suggested_dt(plant, q_start, q_end, "rk4", switching=switching, **closed_loop) >= STIFF_DT else "exprb43_sat"


def resolved_step(plant: Mechanism, q_start, q_end, integrator: str | None, dt: float | None,
                  **closed_loop) -> tuple[str, float]:
    """``(integrator, dt)`` with their defaults filled in (needs concrete values where one is left to choose):
    ``integrator=None`` is ``"auto"`` where ``dt`` is ``None``, else ``"rk4"``; ``"auto"`` is
    :func:`suggested_integrator`'s choice; ``dt=None`` is :func:`suggested_dt` for the integrator.
    ``closed_loop``: their keyword arguments."""
    if integrator is None:
        integrator = "auto" if dt is None else "rk4"
    if integrator not in (*INTEGRATORS, "auto"):
        raise ValueError(unknown_name("integrator", integrator, (*INTEGRATORS, "auto")))
    if integrator == "auto":
        integrator = suggested_integrator(plant, q_start, q_end, **closed_loop)
    if dt is None:
        dt = suggested_dt(plant, q_start, q_end, integrator, **closed_loop)
    return integrator, dt


def check_gains(gains: Gains, mech: Mechanism, switching: str = "sat") -> None:
    """Raise ``ValueError`` naming the first gain that is non-finite, negative or of the wrong shape.

    A matrix ``Λ`` (``(n−m, n−m)``) needs eigenvalues with positive real parts (so ``ė = −Λe`` decays on the
    sliding surface) and a matrix ``K`` (``(m, m)``) eigenvalues with non-negative real parts; their entries may
    be negative.
    """
    for name in GAIN_NAMES:
        gain = getattr(gains, name)
        if is_schedule(gain) and name == "alpha":
            raise ValueError("alpha (the regressor's model parameter) cannot be scheduled")
        if is_schedule(gain) and not 0 <= gain.coordinate < mech.dof:
            raise ValueError(f"gain {name} is scheduled on coordinate {gain.coordinate}; {mech.name} has {mech.dof}")
        v = coefficients(gain)  # a schedule lies between its smallest and largest coefficient
        if not np.all(np.isfinite(v)):
            raise ValueError(f"gain {name}={v.tolist()} is not finite")
        expected = {"Lambda": mech.dof, "K": mech.m}.get(name)
        matrix = bool(expected) and v.ndim == 2 and not is_schedule(gain)
        if expected and v.ndim and not is_schedule(gain) and v.shape != (expected, expected):
            raise ValueError(f"gain {name} has shape {v.shape}; {mech.name} needs a scalar or ({expected}, {expected})")
        if matrix:
            # a matrix gain: its eigenvalues take the place of the scalar's sign (docs/theory.md, "Matrix gains")
            real = np.linalg.eigvals(v).real
            if name == "Lambda" and not np.all(real > 0):
                raise ValueError(f"gain Lambda={v.tolist()} has eigenvalues with real parts {real.tolist()}: the sliding "
                                 "surface's error dynamics ė = −Λe decay only if every one is > 0")
            if name == "K" and not np.all(real >= 0):
                raise ValueError(f"gain K={v.tolist()} has eigenvalues with real parts {real.tolist()}: each must be ≥ 0")
        elif name != "alpha" and np.any(v < 0):
            raise ValueError(f"gain {name}={v.tolist()} must be non-negative")
    if np.any(coefficients(gains.Lambda) == 0) and (np.ndim(gains.Lambda) == 0 or is_schedule(gains.Lambda)):
        raise ValueError("gain Lambda=0 gives no position feedback: it must be > 0")
    if switching in ("sat", "tanh", "softsat") and not np.all(coefficients(gains.eps) > 0):
        raise ValueError(f"gain eps={coefficients(gains.eps).tolist()} must be > 0 with switching={switching!r}")
    if float(np.asarray(gains.alpha)) == 0:
        raise ValueError("gain alpha=0: the regressor Y1 = (...)/alpha is undefined")


def check_finite(q0=None, qd0=None, loads: Loads | None = None) -> None:
    """Raise ``ValueError`` naming the first non-finite initial state or load (concrete values only; under
    ``jit``/``vmap`` they are not known).  A reference's values are checked where it is built
    (:mod:`jaxmech.reference`): a NaN multiplier target λ_d had left the motion finite (the force loop does not
    enter the reduced dynamics) and the run's status ok, with NaN torques and forces."""
    named = [("q0", q0), ("qd0", qd0)]
    if loads is not None:
        named += [(f"loads {f.name}", getattr(loads, f.name)) for f in dataclasses.fields(loads)]
    for name, value in named:
        if value is None or isinstance(value, bool) or not all_concrete(value):  # Loads.friction: a static switch
            continue
        v = np.asarray(value, float)
        if not np.all(np.isfinite(v)):
            raise ValueError(f"{name}={v.tolist() if v.ndim else float(v)} is not finite")


def check_horizon(t_final, dt, save_every: int = 1) -> int:
    """The number of steps ``t_final / dt``; ``ValueError`` unless it is a whole number of blocks ``save_every``."""
    if not isinstance(save_every, (int, np.integer)) or isinstance(save_every, bool) or save_every < 1:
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
    if n_steps < 1 or abs(n_steps * dt - t_final) > 1e-9 * max(t_final, 1.0) or n_steps % save_every:
        raise ValueError(f"t_final={t_final} must be a whole number of steps dt={dt} and of blocks save_every={save_every}")
    return n_steps


def simulate(
    plant: Mechanism,
    gains: Gains,
    reference: Reference,
    q0=None,
    qd0=None,
    t_final: float = 2.0,
    dt: float | None = None,
    *,
    controller: Mechanism | None = None,
    loads: Loads | None = None,
    save_every: int = 1,
    regressor: str = "reference",
    switching: str = "sat",
    integrator: str | None = None,
    checkpoint: bool = False,
    fuse: bool | None = None,
    step_check: bool = True,
    traced_stride: bool = False,
    compiler_options: dict | None = None,
) -> Trajectory:
    """Simulate the closed loop ``plant + SMC`` from ``(q0, q̇0)`` for ``t_final`` seconds.

    Args:
        plant: the simulated mechanism (:func:`jaxmech.mechanism`; a variant by ``with_params``).
        gains: :class:`~jaxmech.control.Gains`.
        reference: :func:`~jaxmech.reference.setpoint`, ``quintic``, ``periodic`` or ``spline``.
        q0, qd0: initial crank angle(s) and rate(s), length ``n−m`` [rad, rad/s]; default the
            geometry's ``q0`` at rest.
        t_final, dt: horizon and fixed step [s]; ``t_final/dt`` must be an integer multiple of
            ``save_every`` and at most :data:`MAX_STEPS`.  ``dt=None`` takes :func:`suggested_dt`
            for the move, the boundary layer's rate included (needs concrete values).
        controller: the controller's model (``None``: it knows the plant exactly).  Robustness
            studies pass the nominal mechanism here and a drawn one as ``plant``.
        loads: known slider forces and friction on the plant (:class:`~jaxmech.loads.Loads`).
        save_every: keep every k-th step (decimation); :func:`save_stride` picks one.
        regressor: ``"reference"`` (Slotine–Li, default) or ``"desired"`` (Eq. 37).
        switching: ``"sat"`` (default), ``"tanh"``, ``"softsat"`` or ``"sign"``.
        integrator: ``"auto"`` (:func:`suggested_integrator`: RK4, or ``"exprb43_sat"`` where the ``sat`` law's layer
            would hold RK4 below :data:`STIFF_DT`, as the quick-return's does; needs concrete values), or a name in
            :data:`jaxmech.integrators.INTEGRATORS`: ``"rk4"``, ``"rk4_scan"``
            (its stages in a ``lax.scan``: compiles faster, runs slower), ``"euler"``, ``"semi_implicit_euler"``,
            ``"heun"``, or a linearly implicit one for stiff loops (``"ros2"``, ``"rodas3"``, ``"rodas4"``,
            ``"exprb22"``, ``"exprb32"``, ``"exprb43"``; ``docs/integrators.md``).  ``None`` (default): ``"auto"``
            where ``dt`` is ``None``, else ``"rk4"``.
        checkpoint: rematerialise each step under reverse-mode differentiation
            (``jax.checkpoint``): memory O(steps) of states only, at about one extra forward pass.
        fuse: evaluate the closed loop (:mod:`jaxmech.closed_loop`: right-hand side, step check and
            observation) unrolled to scalar arithmetic (:mod:`jaxmech._scalarize`), which XLA fuses and
            vectorises over a batch; ``False`` runs the same closed loop as array code.  Same values to
            round-off.  ``None`` (default): :func:`fused_by_default`, fused for one degree of freedom.
        step_check: check the step's stability for the closed loop's fastest mode while the run goes
            (every :data:`jaxmech.stability.CHECK_EVERY` steps, the boundary layer included); a step
            beyond it gives status ``UNSTABLE_STEP``, its time, the mode's rate (``status_rate``) and
            the largest stable step there (``safe_dt``).  ``False`` skips it.
        traced_stride: compile ``save_every`` as a traced value (the steps between samples in a
            ``lax.fori_loop``), so runs that differ only in ``dt`` and ``save_every`` with the same number
            of samples share one compilation, as the step check at ``dt / 4`` does
            (:func:`jaxmech.converged_simulation`).  Forward-mode derivatives only (a while loop).
        compiler_options: XLA options for the run's compilation (as ``jax.jit``'s), e.g.
            :func:`quick_compiler_options` for a run that is short beside its compilation.  Only for a call
            outside ``jit``/``vmap`` (inside them the enclosing compilation's options apply).

    Returns:
        :class:`Trajectory` with ``t_final/dt/save_every + 1`` samples (``t = 0`` included).

    Raises:
        ValueError: for a bad step, horizon, gain, name, or an initial angle at which the
            mechanism cannot assemble (checked only for concrete, non-traced inputs).
    """
    for value, names, what in ((regressor, REGRESSORS, "regressor"), (switching, SWITCHING, "switching"),
                               (reference.kind, KINDS, "reference kind")):  # the integrator: resolved_step
        if value not in names:
            raise ValueError(unknown_name(what, value, names))
    if controller is not None and controller.geometry is not plant.geometry:
        raise ValueError(f"the controller's model is a {controller.name}, the plant a {plant.name}: they must share a geometry")
    dtype = _precision.float_dtype()
    # concrete initial states stay on the host (numpy): the checks read them there, and jit takes them as they are
    xp = np if all_concrete(q0, qd0) else jnp
    q0 = xp.atleast_1d(xp.asarray(plant.geometry.q0 if q0 is None else q0, dtype))
    qd0 = xp.atleast_1d(xp.zeros_like(q0) if qd0 is None else xp.asarray(qd0, dtype))
    if q0.shape != (plant.dof,) or qd0.shape != (plant.dof,):
        raise ValueError(f"q0 and qd0 must have length {plant.dof} for {plant.name}; got {q0.shape} and {qd0.shape}")
    concrete = all_concrete(q0, plant)
    check_finite(q0, qd0, loads)
    if all_concrete(gains):
        check_gains(gains, plant, switching)
        # strongly typed arrays: gains given as Python numbers (weakly typed) and as arrays, such as the paper's and
        # tuned ones, share one compilation (reproduce's tuned quick-return compiled its run a second time, 8.5 s)
        gains = jax.tree_util.tree_map(lambda x: np.asarray(x, dtype), gains)
    if concrete:
        check_assembly(plant, q0)
    if (dt is None or integrator == "auto") and not (concrete and all_concrete(reference, gains, controller, loads)):
        raise ValueError(("dt=None picks a safe step" if dt is None else "integrator='auto' picks an integrator")
                         + " from the plant's concrete parameters; under jit or vmap pass dt and integrator")
    integrator, dt = resolved_step(plant, q0, reference.q_end, integrator, dt, gains=gains, reference=reference,
                                   controller=controller, loads=loads, regressor=regressor, switching=switching,
                                   t_final=t_final)
    n_steps = check_horizon(t_final, dt, save_every)
    return closed_loop_rollout(plant, gains, reference, q0, qd0, np.asarray(float(dt), dtype), n_steps // save_every + 1,
                               np.asarray(save_every, np.int32) if traced_stride else save_every, controller=controller,
                               loads=loads, regressor=regressor, switching=switching, integrator=integrator,
                               checkpoint=checkpoint, fuse=fuse, step_check=step_check, compiler_options=compiler_options)


def fused_by_default(mech: Mechanism) -> bool:
    """Whether :func:`simulate` fuses ``mech``'s closed loop when ``fuse=None``: for one degree of freedom.

    Measured once on the five-bar (a one-off script, not in ``benchmarks/``; two DOF, 0.3 s at 0.5 ms, a controller
    model 1 % off in one length, 2 host devices):
    fused, a ``vmap`` of 64 plants ran 16.3 s against 1.2 s as array code (4.7 s against 1.0 s without the step
    check; with the nominal controller 1.41 against 0.64 s) and compiled in 58 s of CPU against 40 s; one run
    (B = 1) 0.083 against 0.076 s (with the nominal controller 0.016 against 0.033 s: ``fuse=True`` pays there).
    For the one-DOF mechanisms fusing is the 3-4x of ``docs/theory.md``."""
    return mech.dof == 1


def closed_loop_rollout(plant, gains, reference, q0, qd0, dt, n_save: int, save_every, *, controller=None, loads=None,
                        regressor="reference", switching="sat", integrator="rk4", checkpoint=False, fuse=None,
                        step_check=True, compiler_options=None) -> Trajectory:
    """The rollout behind :func:`simulate`, without its checks: ``n_save`` samples ``save_every`` steps of ``dt``
    apart (``dt`` may be traced; ``save_every`` a Python int, or a traced integer array: then the runs with the
    same ``n_save`` share one compilation, forward-mode derivatives only).  For callers that have checked
    the inputs themselves (:func:`jaxmech.monte_carlo`); ``compiler_options`` as :func:`simulate`'s."""
    shared = controller is not None and same_kinematics(plant, controller)  # a model differing only in masses
    system = ClosedLoop(plant, controller, gains, reference, loads, regressor, switching, shared)
    static = isinstance(save_every, (int, np.integer))
    fuse = fused_by_default(plant) if fuse is None else bool(fuse)
    # a direct call (no jit, vmap or derivative around it) runs one plant: the layout that is faster for one run
    direct = not any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((system, q0, qd0, dt, save_every)))
    out, status, t_status, status_rate, safe_dt = _rollout_compiled_with(option_items(compiler_options))(
        system, q0, qd0, dt, None if static else save_every, integrator=integrator, n_save=n_save,
        save_every=int(save_every) if static else None, checkpoint=checkpoint, fuse=fuse, step_check=step_check,
        group_checks=direct,
    )
    if not direct:  # traced inputs escape the checks of simulate's arguments
        status, t_status = _fail_non_finite_inputs((system, q0, qd0), status, t_status)
    return Trajectory(**out, status=status, t_status=t_status, status_rate=status_rate, safe_dt=safe_dt,
                      sliders=plant.geometry.sliders, integrator=integrator)


def _fail_non_finite_inputs(inputs, status, t_status):
    """``status`` non-finite at ``t = 0`` where a floating-point leaf of ``inputs`` is inf or NaN: a NaN ``λ_d``
    traced under ``jit`` enters only the force loop's signals (λ_c, τ, f), so the motion, and with it the loop's own
    check, stays finite.  Outside the rollout's program: inside it, XLA:CPU compiled the loop an ulp differently."""
    finite = jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in jax.tree_util.tree_leaves(inputs)
                                if jnp.issubdtype(jnp.result_type(x), jnp.inexact)]))
    return jnp.where(finite, status, Status.NON_FINITE), jnp.where(finite, t_status, 0.0)
