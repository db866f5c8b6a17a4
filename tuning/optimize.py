"""Gradient-based gain tuning with optax, robust over a batch of parameter draws.

The loss is an :class:`~tuning.objective.Objective` of the closed-loop trajectory, averaged
(``risk="mean"``) or taken as a CVaR (``risk="cvar"``: the mean of the worst
``cvar_alpha`` fraction) over a fixed training batch of plants drawn from a
:class:`jaxmech.Spread`; the controller keeps the nominal model.  Gradients run end to
end through the integrator: forward mode (a ``jvp`` per tuned value) for a handful of gains,
reverse mode with a ``jax.checkpoint`` per step for many (``mode="auto"`` picks forward
for up to 8 values: a forward-mode gradient is ``n`` jvps, each a rollout and its tangent, counted as ``2n``
rollouts; reverse mode is counted as 3, its measured cost is higher: ``benchmarks/run.py``'s gradient rows).

During tuning the law is a :class:`~tuning.surrogate.Surrogate` of the user's: by default
(:data:`DEFAULT_SURROGATE`) the user's ``sat`` with the boundary layer bounded below by what the
step resolves along the reference being tuned (``ε/ᾱ ≥ ρ``, ``floor_reference``), so that the
exact gradient describes the loss's trend at the scale of an optimiser step
(``benchmarks/descent.py``); ``Surrogate()`` tunes the law unchanged.

Every reported iterate holds at a finer step: the training plants' runs must end ok (a run
flagged for an unstable step, :mod:`jaxmech.stability`, describes the integrator; such iterates
are counted in ``history[i]["not_ok"]`` and ranked after every unflagged one), and the returned
iterate's training loss at ``dt / 4`` (the same plants and law) must agree with its loss at ``dt``
within 2 % (:data:`jaxmech.convergence.RTOL`; ``TuneResult.step_check``); an iterate that fails is
rejected for the next best, at most :data:`STEP_CHECK_CANDIDATES` of them (if none passes, the best
is returned with ``step_check["converged"] = False``).

Checkpoints (``checkpoint.json``: iterate, optimiser state, history, configuration) are
written atomically every ``checkpoint_every`` steps and on Ctrl-C; ``resume=True``
continues bit-for-bit.

Several devices, several processes: the training batch is one global array over a 1-D mesh of
``jax.devices()`` (padded to a multiple of the device count with copies of the last plant, which
the loss leaves out), so each device runs its share of the plants and the batch loss and its
gradient are one ``jit`` whose sum over plants is XLA's all-reduce (a nominal run, one plant, stays on
one device).  Under ``jax.distributed`` (:func:`jaxmech.distributed.initialize`) every process runs the
same optimiser on the same (replicated) iterate; only process 0 writes the checkpoint, and processes
started for another run (the configuration hash) are refused before the first step.  A non-finite loss or gradient stops the run with
:class:`TuningError`, leaving the last good checkpoint in place.
"""

from __future__ import annotations

import functools
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import optax

import jaxmech as jm
from jaxmech import convergence, distributed
from jaxmech._background import in_background
from jaxmech.io import config_hash, write_json
from jaxmech.model import unknown_name

from . import params as gainparams
from .objective import Objective
from .surrogate import Surrogate, widened

DEFAULT_SURROGATE = Surrogate(floor_reference=True)
"""The tuner's default law during tuning: the user's, with ``ε/ᾱ`` floored along the reference (see the module docstring)."""


class TuningError(ValueError):
    """A tuning run stopped: non-finite loss or gradient, or a checkpoint that does not match."""


@dataclass
class TuneResult:
    gains: jm.Gains
    initial: jm.Gains
    history: list = field(default_factory=list)
    z: np.ndarray | None = None
    best_step: int | None = None
    mode: str = "forward"  # how the gradients were taken: "forward" or "reverse"
    reference: object = None  # the reference the tuned gains go with (the given one unless move_time was tuned)
    eps_floor: float | None = None  # ρ: the tuned ε is at least ρ ᾱ (None: no floor)
    step_check: dict | None = None  # the returned iterate's training losses at dt against dt/4 (see the module docstring)
    at_bounds: list = field(default_factory=list)  # the returned iterate's numbers at a bound (tuning.params.at_bounds)


STEP_CHECK_CANDIDATES = 5
"""How many of the best iterates :func:`tune` checks at ``dt / 4`` before it gives up (and says so)."""

STEP_CHECK_LOSS_FLOOR = 1e-3
"""The per-plant loss below which the step check compares absolutely (``RTOL × 1e-3``)."""


def training_plants(mech, spread, n, seed) -> dict:
    """``{"params": {name: (n,)}, "mu": (n,)}``: the plants a robust loss averages over (one nominal plant without a spread)."""
    if spread is None or n == 0:
        return {"params": {}, "mu": jnp.zeros((max(n, 1),))}
    d = jm.montecarlo.draw_samples(mech, spread, seed, np.arange(n))
    return {"params": d["params"], "mu": d["mu"]}


def make_loss(mech, objective, reference, names, bounds, base, draws, *, q0=None, t_final=2.0, dt=1e-3, save_dt=0.005,
              risk="mean", cvar_alpha=0.2, friction=False, checkpoint=False, switching="sat",
              surrogate: Surrogate | None = None, move_time=None, with_status=False, floor_dt=None, plants=None,
              integrator="rk4"):
    """``z -> loss`` (a scalar) and ``z -> per-sample losses``, pure and differentiable.

    ``z`` holds ``names`` in the unconstrained space of :mod:`tuning.params`; the other gains
    are ``base``'s.  With ``move_time`` among ``names``, ``reference`` (a set-point) becomes a
    minimum-jerk move to it from ``q0``; with ``move_knots[n]``, a spline move (over the tuned
    ``move_time``, or the fixed ``move_time`` given here).  Schedules ``name[n]`` span ``[q0, q_d]``.

    ``switching`` is the user's law; ``surrogate`` (:class:`tuning.surrogate.Surrogate`, default
    ``Surrogate()``: the law unchanged) what the law is during tuning.  Both returned functions
    take an optional second argument ``widen``, the continuation factor on ``ε`` (``None``: 1), and a third,
    ``batch``: plants in place of ``draws`` (the same structure and size; a jitted caller passes its global batch).
    ``with_status=True``: each returns ``(value, status)``, ``status`` the per-plant
    :class:`jaxmech.Status` codes of the runs (the largest over smoothing samples).  ``floor_dt``
    (default ``dt``): the step the surrogate's ``ε`` floor is computed for, so that a run at a finer
    ``dt`` can check the same law.  ``plants`` (default: all): only the first ``plants`` of ``draws``
    count (the rest pad a sharded batch to a multiple of the device count).  ``integrator``: the rollouts' (a name
    in :data:`jaxmech.integrators.INTEGRATORS`; :meth:`Surrogate.floor` says which floor it gets).
    """
    q0 = jnp.atleast_1d(jnp.asarray(mech.geometry.q0 if q0 is None else q0, float))
    save_every = jm.save_stride(t_final, dt, save_dt)
    sur = surrogate or Surrogate()
    law = sur.switching or switching
    domain = schedule_domain(q0, reference)
    shifts = sur.directions(gainparams.total_size(names))

    def one(gains, ref, p, mu):
        loads = jm.Loads(coulomb=mu) if friction else None
        traj = jm.simulate(mech.with_params(**p), gains, ref, q0, jnp.zeros_like(q0), t_final, dt, controller=mech,
                           save_every=save_every, loads=loads, switching=law, checkpoint=checkpoint,
                           integrator=integrator)
        return objective(traj), traj.status

    def unsmoothed(z, widen, batch):
        ref = gainparams.to_reference(z, names, bounds, reference, q0, move_time)
        rho = sur.floor(mech, ref, dt if floor_dt is None else floor_dt, integrator)
        g = gainparams.to_gains(z, names, bounds, base, domain, rho)
        g = g if widen is None else widened(g, widen)
        return jax.vmap(lambda p, mu: one(g, ref, p, mu))(batch["params"], batch["mu"])

    def per_sample(z, widen=None, batch=None):
        batch = draws if batch is None else batch
        if shifts is None:
            v, status = unsmoothed(z, widen, batch)
        else:
            v, status = jax.vmap(lambda d: unsmoothed(z + d, widen, batch))(shifts)
            v, status = jnp.mean(v, axis=0), jnp.max(status, axis=0)
        if plants is not None:
            v, status = v[:plants], status[:plants]
        return (v, status) if with_status else v

    def loss(z, widen=None, batch=None):
        v, status = per_sample(z, widen, batch) if with_status else (per_sample(z, widen, batch), None)
        value = jnp.sum(risk_weights(v, risk, cvar_alpha) * v)
        return (value, status) if with_status else value

    return loss, per_sample


def schedule_domain(q0, reference):
    """``(q0, q_d)``: the crank-angle range a schedule ``name[n]`` spans (the move being tuned)."""
    return float(np.ravel(np.asarray(q0))[0]), float(np.ravel(np.asarray(reference.q_end))[0])


def risk_weights(values, risk="mean", cvar_alpha=0.2):
    """``∂ loss / ∂ values``: ``1/B`` each for the mean; ``1/k`` on the worst ``k = ⌈αB⌉`` for the CVaR."""
    if risk == "mean":
        return jnp.full_like(values, 1.0 / values.shape[0])
    k = max(1, math.ceil(cvar_alpha * values.shape[0]))
    worst = jnp.argsort(values)[-k:]
    return jnp.zeros_like(values).at[worst].set(1.0 / k)


def _and_value(f):
    """``z -> (v, (v, status))`` of ``f(z) = (v, status)`` from one evaluation: with ``has_aux``, the forward-mode
    Jacobian returns the primal it computed anyway."""

    def both(z, *args):
        v, status = f(z, *args)
        return v, (v, status)

    return both


DIRECTIONS_PER_BATCH = 8
"""Directions :func:`jacobian_by_directions` pushes through together, as one batch of rollouts (its primal with them)."""


def jacobian_by_directions(f, per_batch: int = DIRECTIONS_PER_BATCH):
    """``z -> (∂f/∂z, aux)`` of ``f(z, *args) = (value, aux)``, as ``jax.jacfwd(f, has_aux=True)``, from one ``jvp``
    per direction of ``z``, ``per_batch`` directions at a time under one ``vmap`` with the primal batched beside them
    (``lax.map`` over the batches; the directions padded with zeros to whole batches, so one program is compiled).

    ``jacfwd`` pushes all directions through the rollout at once, as a batch of tangents beside one primal; fused,
    XLA:CPU then runs every tangent operation on ``(n, B)`` arrays next to broadcast copies of the primal (slider-crank,
    3 gains, 256 fused 500-step rollouts: twice the time, ``benchmarks/run.py --only gradient``).  Recomputing the
    primal with each direction keeps every operation on one batch; batching the directions launches each kernel of
    the loop once for all of them, which is what a small batch of plants is bounded by (the tuning study's loss,
    slider-crank, 16 plants, 1.5 s at 1 ms, 2026-12-24, one at a time against 8 at a time: 4 gains 63–71 → 52–55 ms,
    8 values 155–163 → 70–79 ms, 33 values 850–1,005 → 502–613 ms in two alternating pairs; 3 gains, the same loss
    over 256 plants, 392–413 → 361–383 ms).
    Memory: ``per_batch`` forward rollouts (trajectories and tangents) at once; ``per_batch=1`` runs them in turn."""

    def jac(z, *args):
        n = z.shape[0]
        batches = -(-n // per_batch)
        size = -(-n // batches)

        def along(e):  # z + 0·e (exact): the primal batched with its direction
            _, tangent, aux = jax.jvp(lambda z_: f(z_, *args), (z + 0 * e,), (e,), has_aux=True)
            return tangent, aux

        directions = jnp.eye(batches * size, n, dtype=z.dtype)  # the rows past n are zero
        tangents, aux = jax.lax.map(along, directions, batch_size=size)
        return jnp.moveaxis(tangents[:n], 0, -1), jax.tree_util.tree_map(lambda a: a[0], aux)

    return jac


def _not_ok(status):
    return jnp.sum(status != jm.Status.OK)


def _clipped_value_and_grad(per_sample, risk, cvar_alpha, sample_clip):
    """Loss and a gradient in which each plant's gradient is clipped to norm ``sample_clip``.

    Forward mode gives every plant's gradient at no extra cost (the Jacobian of the per-plant
    losses).  A plant whose gradient is non-finite (its sensitivities overflowed, as through
    stick–slip under the switching term) contributes none and is counted in ``dropped``.
    """

    def value_and_grad(z, widen=None):
        jac, (v, status) = jacobian_by_directions(_and_value(per_sample))(z, *(() if widen is None else (widen,)))
        norms = jnp.linalg.norm(jac, axis=-1)
        finite = jnp.isfinite(norms)
        scale = jnp.where(finite, jnp.minimum(1.0, sample_clip / jnp.where(finite & (norms > 0), norms, 1.0)), 0.0)
        w = risk_weights(v, risk, cvar_alpha)
        g = jnp.sum((w * scale)[:, None] * jnp.where(finite[:, None], jac, 0.0), axis=0)
        return jnp.sum(w * v), g, jnp.sum(~finite), _not_ok(status)

    return value_and_grad


def _save(path, z, opt_state, step, history, config):
    leaves = jax.tree_util.tree_leaves(opt_state)
    write_json(path, {"config": config, "hash": config_hash(config), "step": step, "z": np.asarray(z).tolist(),
                      "opt_state": [{"dtype": str(np.asarray(x).dtype), "value": np.asarray(x).tolist()} for x in leaves],
                      "history": history})


def _load(path, config, opt_state_template):
    try:
        ck = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise TuningError(f"cannot resume: {path} is unreadable ({exc})") from None
    if ck.get("hash") != config_hash(config):
        old = ck.get("config", {})
        what = ", ".join(k for k in config if old.get(k) != json.loads(json.dumps(config, default=str)).get(k)) or "?"
        raise TuningError(f"cannot resume from {path}: it was written for another run (differs in: {what})")
    treedef = jax.tree_util.tree_structure(opt_state_template)
    leaves = [jnp.asarray(np.asarray(x["value"], dtype=x["dtype"])) for x in ck["opt_state"]]
    return jnp.asarray(ck["z"]), jax.tree_util.tree_unflatten(treedef, leaves), ck["step"], ck["history"]


def check_options(mech, names, bounds, steps, spread, batch, risk, cvar_alpha, mode, sample_clip, integrator="rk4"):
    """Validate :func:`tune`'s options (``ValueError`` naming the bad one); return the bounds and the gradient mode."""
    bounds = gainparams.check(tuple(names), bounds)
    if risk not in ("mean", "cvar"):
        raise ValueError(unknown_name("risk", risk, ("mean", "cvar")))
    if not 0 < cvar_alpha <= 1:
        raise ValueError(f"cvar_alpha={cvar_alpha} must be in (0, 1]")
    if mode not in ("auto", "forward", "reverse"):
        raise ValueError(unknown_name("mode", mode, ("auto", "forward", "reverse")))
    if not (isinstance(steps, int) and steps >= 0):
        raise ValueError(f"steps={steps} must be a non-negative integer")
    if spread is not None:
        jm.montecarlo.validate_spread(spread, mech)
        if not (isinstance(batch, int) and batch >= 1):
            raise ValueError(f"batch={batch} must be a positive integer")
    if integrator not in jm.integrators.INTEGRATORS:
        raise ValueError(unknown_name("integrator", integrator, tuple(jm.integrators.INTEGRATORS)))
    forward_only = integrator in jm.integrators.FORWARD_ONLY
    if mode == "reverse" and forward_only:
        raise ValueError(f"mode='reverse' cannot differentiate integrator={integrator!r} (its edge search is a while "
                         "loop, which has no reverse-mode rule): use mode='forward'")
    mode = ("forward" if forward_only or gainparams.total_size(names) <= 8 else "reverse") if mode == "auto" else mode
    if sample_clip is not None and not (sample_clip > 0 and mode == "forward"):
        raise ValueError(f"sample_clip={sample_clip} must be > 0, with forward-mode gradients (mode={mode!r})")
    return bounds, mode


def tune(mech, objective: Objective, reference, *, names=("Lambda", "K", "eps"), bounds=None, init: jm.Gains | None = None,
         steps: int = 60, optimizer: optax.GradientTransformation | None = None, spread: jm.Spread | None = None,
         batch: int = 16, seed: int = 0, risk: str = "mean", cvar_alpha: float = 0.2, mode: str = "auto",
         t_final: float = 2.0, dt: float = 1e-3, out_dir=None, resume: bool = False, checkpoint_every: int = 5,
         progress: Callable[[dict], None] | None = None, move_time: float | None = None,
         sample_clip: float | None = None, switching: str = "sat", surrogate: Surrogate | None = None,
         integrator: str = "rk4", compiler_options: dict | None = None) -> TuneResult:
    """Tune ``names`` of ``init`` (default: the paper's gains) against ``objective`` with optax.

    ``progress`` is called with each step's history record (``step``, ``loss``, ``grad_norm``,
    ``rollouts``, ``rollouts_per_s``, ``gains``, ``dropped``, ``fell``, ``fell_fraction``); the CLI
    prints it as a line.  ``rollouts_per_s``: the first step's (its compilation included), then the rate since the
    first step's end (a cumulative rate from the start had shown 11.7 and, 40 steps later, 368 rollouts/s).

    ``names`` are gains of :class:`jaxmech.Gains` and optionally ``move_time`` (start value
    ``move_time``, default :data:`tuning.params.MOVE_TIME_INIT`), which turns the set-point
    ``reference`` into a minimum-jerk move of that duration (``TuneResult.reference``).

    ``sample_clip`` clips each training plant's gradient to that norm before the batch average
    and drops plants whose gradient is non-finite (counted in ``history[i]["dropped"]``): for
    batches in which a few plants' sensitivities blow up (stick–slip under friction).

    The default optimiser is Adam (learning rate 0.1) after clipping the gradient to norm 1:
    through a thin boundary layer the exact gradient of a switching law can spike by many orders
    of magnitude for one step, and unclipped that spike would steer Adam's moments for dozens
    of steps.  The result holds the iterate with the lowest training loss seen (``best_step``;
    with continuation, among the iterates at the final ``ε`` only) whose training runs ended ok
    and whose losses hold at ``dt / 4`` (``TuneResult.step_check``; the module docstring).

    ``switching`` is the user's law; ``surrogate`` (:class:`tuning.surrogate.Surrogate`, default
    :data:`DEFAULT_SURROGATE`) changes it during tuning (smooth switching, a floor on ``ε/ᾱ``,
    continuation in ``ε``, Gaussian smoothing).  The returned gains include the floor (the ``ε``
    the law used), so that the user's law at them is what was tuned.

    Gradient diagnostic: ``history[i]["fell"]`` says whether the loss fell over the step taken
    from iterate ``i−1`` (recorded from ``i = 1``; under continuation only between iterates at
    the same ``ε``), ``history[i]["agreement"]`` is that change over its first-order prediction
    ``g_{i−1}·(z_i − z_{i−1})`` (1 where the exact gradient describes the loss at the step's
    scale; ≤ 0 where it points the wrong way), ``history[i]["fell_fraction"]`` the fraction of
    the steps so far whose loss fell.

    ``integrator`` steps every rollout (default RK4).  ``"exprb43_sat"`` follows a thin ``sat`` layer at long steps
    (``docs/integrators.md``; no floor along the reference, :meth:`Surrogate.floor`); it takes forward-mode gradients
    (``integrators.FORWARD_ONLY``).

    ``compiler_options``: XLA options for every program the run compiles (as ``jax.jit``'s), e.g.
    :func:`jaxmech.quick_compiler_options` for a few steps, short beside their compilation.
    """
    names = tuple(names)
    bounds, mode = check_options(mech, names, bounds, steps, spread, batch, risk, cvar_alpha, mode, sample_clip, integrator)
    init = init or jm.Gains()
    surrogate = DEFAULT_SURROGATE if surrogate is None else surrogate
    draws = training_plants(mech, spread, batch if spread is not None else 1, seed)
    n_plants = int(draws["mu"].shape[0])
    draws, replicated = _place(draws)
    friction = spread is not None and spread.friction is not None
    loss, per_sample = make_loss(mech, objective, reference, names, bounds, init, draws, t_final=t_final, dt=dt,
                                 risk=risk, cvar_alpha=cvar_alpha, friction=friction, checkpoint=(mode == "reverse"),
                                 switching=switching, surrogate=surrogate, move_time=move_time, with_status=True,
                                 plants=n_plants, integrator=integrator)
    # the jitted functions take the batch as an argument (a global array is no constant to close over)
    jit = functools.partial(jax.jit, compiler_options=compiler_options)
    if sample_clip is None and mode == "forward":
        value_and_grad = jit(lambda z, w, d: (lambda g, aux: (aux[0], g, 0, _not_ok(aux[1])))(
            *jacobian_by_directions(_and_value(functools.partial(loss, batch=d)))(z, w)))
    elif sample_clip is None:
        value_and_grad = jit(lambda z, w, d: (lambda aux, g: (aux[0], g, 0, _not_ok(aux[1])))(
            *jax.value_and_grad(functools.partial(loss, batch=d), has_aux=True)(z, w)))
    else:
        value_and_grad = jit(lambda z, w, d: _clipped_value_and_grad(functools.partial(per_sample, batch=d), risk,
                                                                     cvar_alpha, sample_clip)(z, w))
    check_loss = functools.partial(make_loss, mech, objective, reference, names, bounds, init, draws, t_final=t_final,
                                   risk=risk, cvar_alpha=cvar_alpha, friction=friction, switching=switching,
                                   surrogate=surrogate, move_time=move_time, with_status=True, plants=n_plants,
                                   integrator=integrator)
    opt = optimizer or default_optimizer()
    if isinstance(opt, optax.GradientTransformationExtraArgs):  # line searches (optax.lbfgs) call the loss themselves
        update = jit(lambda g, state, z, val, d: opt.update(g, state, z, value=val, grad=g,
                                                            value_fn=lambda z_: loss(z_, None, d)[0]))
    else:
        update = jit(lambda g, state, z, val, d: opt.update(g, state, z))
    z = gainparams.from_gains(init, names, bounds, move_time)
    state = initial_state(opt, z)
    if surrogate.widen_steps and optax.tree_utils.tree_get(state, "num_linesearch_steps", default=None) is not None:
        raise ValueError("continuation in eps (widen_steps) changes the loss between steps; it needs an optimiser "
                         "without a line search (Adam)")
    config = {"mechanism": mech.name, "params": {k: float(v) for k, v in mech.params.items()},
              "objective": {"weights": objective.weights, "band": objective.band, "smooth": objective.smooth,
                            "torque_limit": objective.torque_limit},
              "names": list(names), "bounds": bounds, "init": init.as_dict(),
              "spread": asdict(spread) if spread is not None else None, "batch": batch, "seed": seed, "risk": risk,
              "cvar_alpha": cvar_alpha, "mode": mode, "t_final": t_final, "dt": dt, "move_time": move_time,
              "sample_clip": sample_clip, "switching": switching, "surrogate": asdict(surrogate), "integrator": integrator}
    config = json.loads(json.dumps(config, default=str))
    distributed.check_same(config_hash(config), "tuning run")
    history, start = [], 0
    ck_path = None
    if out_dir is not None:
        ck_path = distributed.shared_dir(out_dir) / "checkpoint.json"
        error = None
        try:
            if resume and ck_path.exists():
                z, state, start, history = _load(ck_path, config, state)
            elif resume:
                raise TuningError(f"cannot resume: {ck_path} does not exist")
        except TuningError as exc:
            error = str(exc)
        distributed.agree(error, TuningError)
        distributed.check_same(config_hash({"step": start, "z": np.asarray(z).tolist()}), "checkpoint")
    z_like = np.asarray(z)
    if replicated is not None:  # the iterate and the optimiser's state: the same on every device
        z, state = distributed.to_global(jax.tree_util.tree_map(np.asarray, (z, state)), replicated)
    if start < steps:  # the first step's program traced here, so that what runs beside the thread below is its
        widen = surrogate.widening(start)  # compilation (without the GIL), not its tracing
        value_and_grad.lower(z, None if widen == 1.0 else jnp.asarray(widen), draws)
    # the loss at dt/4 that checks the result, traced and compiled on a thread (no collective runs there); not tried
    # where that run would exceed MAX_STEPS (the check then fails, as jaxmech.converged_simulation's does)
    checkable = round(t_final / dt) * convergence.REFINE <= jm.MAX_STEPS
    at_refined = in_background(lambda: _refined_loss(check_loss, dt, draws, replicated, z_like, jit) if checkable else None)
    batch_size = n_plants * max(1, surrogate.samples if surrogate.smoothing > 0 else 1)
    # forward mode: n jvps, each a rollout and its tangent; reverse mode counted as 3 rollouts (its measured cost
    # is higher: benchmarks/run.py's gradient rows)
    rollouts_per_step = batch_size * (2 * gainparams.total_size(names) if mode == "forward" else 3)
    # the progress line's rate: the first step's (its compilation included), then that of the steps after it
    since = (time.perf_counter(), history[-1]["rollouts"] if history else 0)
    first_reported = False
    step = start
    try:
        while step < steps:
            widen = surrogate.widening(step)
            val, g, dropped, not_ok = value_and_grad(z, None if widen == 1.0 else jnp.asarray(widen), draws)
            val, gnorm, dropped, not_ok = float(val), float(jnp.linalg.norm(g)), int(dropped), int(not_ok)
            if not (math.isfinite(val) and math.isfinite(gnorm)):
                cause = "loss" if not math.isfinite(val) else "gradient"
                raise TuningError(f"non-finite {cause} at step {step}; the last good checkpoint is kept"
                                  + (f" in {ck_path}" if ck_path else ""))
            tuned = gainparams.values(z, names, bounds)
            updates, new_state = update(g, state, z, val, draws)
            new_z = optax.apply_updates(z, updates)
            rollouts = (history[-1]["rollouts"] if history else 0) + rollouts_per_step \
                + batch_size * _line_search_evaluations(new_state)
            entry = {"step": step, "loss": val, "grad_norm": gnorm, "rollouts": rollouts,
                     "gains": {n: np.asarray(v).tolist() for n, v in tuned.items()}, **({"dropped": dropped} if dropped else {}),
                     **({"not_ok": not_ok} if not_ok else {}), "z": np.asarray(z).tolist()}
            if widen != 1.0:
                entry["widen"] = widen
            previous = history[-1] if history else None
            if previous is not None and "predicted" in previous and previous.get("widen", 1.0) == widen:
                change = val - previous["loss"]
                entry["fell"] = bool(change < 0)
                entry["agreement"] = change / previous["predicted"] if previous["predicted"] != 0 else None
            fell = [h["fell"] for h in history + [entry] if "fell" in h]
            if fell:
                entry["fell_fraction"] = sum(fell) / len(fell)
            history.append(entry)
            if not bool(jnp.all(jnp.isfinite(new_z))):
                raise TuningError(f"non-finite gains after the update of step {step}; the last good checkpoint is kept"
                                  + (f" in {ck_path}" if ck_path else ""))
            history[-1]["predicted"] = float(jnp.dot(g, new_z - z))  # first-order change of the loss over this step
            z, state = new_z, new_state
            step += 1
            if progress is not None:
                now = time.perf_counter()
                rate = (history[-1]["rollouts"] - since[1]) / max(now - since[0], 1e-9)
                if not first_reported:
                    since, first_reported = (now, history[-1]["rollouts"]), True
                progress({**history[-1], "steps": steps, "rollouts_per_s": rate})
            if ck_path is not None and (step % checkpoint_every == 0 or step == steps) and distributed.is_writer():
                _save(ck_path, z, state, step, history, config)
    except KeyboardInterrupt:
        if ck_path is not None and len(history) == step and distributed.is_writer():
            _save(ck_path, z, state, step, history, config)
        raise
    except Exception:  # the run's own error, once the compilation beside it has ended (not in mid-compilation at exit)
        at_refined(raise_error=False)
        raise
    if checkable:
        best_step, best_z, step_check = _checked_best(history, z, check_loss, dt, draws, replicated, at_refined(), jit)
    else:
        best_step, best_z, step_check = _unchecked_best(history, z, dt)
    q0 = jnp.atleast_1d(jnp.asarray(mech.geometry.q0, float))
    best_ref = gainparams.to_reference(best_z, names, bounds, reference, q0, move_time)
    rho = surrogate.floor(mech, best_ref, dt, integrator)
    rho = None if rho is None else float(rho)
    return TuneResult(gainparams.to_gains(best_z, names, bounds, init, schedule_domain(q0, reference), rho), init, history,
                      np.asarray(best_z), best_step, mode, best_ref, rho, step_check,
                      gainparams.at_bounds(best_z, names, bounds))


def _placed(z, replicated):
    """An iterate where the jitted losses take it: as it is on one device, else replicated on every device."""
    return z if replicated is None else distributed.to_global(np.asarray(z), replicated)


def _refined_loss(make_checked_loss, dt, draws=None, replicated=None, z=None, jit=jax.jit):
    """``(z, batch) -> (loss, status)`` at ``dt / 4`` with the same law (its ``ε`` floor for ``dt``), jitted (by
    ``jit``); compiled ahead for iterates like ``z`` when one is given.  ``make_checked_loss(dt=…)`` builds the loss."""
    refined_loss = make_checked_loss(dt=dt / convergence.REFINE, floor_dt=dt)[0]
    jitted = jit(lambda z_, d: refined_loss(z_) if d is None else refined_loss(z_, None, d))
    return jitted if z is None else jitted.lower(_placed(z, replicated), draws).compile()


def _ranked(history):
    """The iterates at the final ``ε`` (no continuation factor) with a finite loss: those whose runs all ended ok
    first, each group by loss."""
    final = [h for h in history if "widen" not in h and math.isfinite(h["loss"])]
    return sorted(final, key=lambda h: ("not_ok" in h, h["loss"]))


def _checked_best(history, z_last, make_checked_loss, dt, draws=None, replicated=None, compiled=None, jit=jax.jit):
    """``(step, z, step_check)``: the lowest-loss iterate whose training runs all ended ok and whose loss at
    ``dt / 4`` agrees with its loss at ``dt`` (:data:`jaxmech.convergence.RTOL`), among the
    :data:`STEP_CHECK_CANDIDATES` best; the best of them, marked not converged, when none does.

    Candidates are the iterates at the final ``ε`` (no continuation factor; their loss at ``dt`` is in
    the history); without history, the initial one.  One compilation: the loss at ``dt / 4`` (``compiled``: that
    program already compiled, :func:`_refined_loss`).  ``make_checked_loss(dt=…)`` builds the loss, jitted with
    ``draws`` as its argument (``None``: the loss's own plants); ``replicated``: where an iterate goes (several
    devices); ``jit`` compiles the programs.
    """
    ranked = _ranked(history)[:STEP_CHECK_CANDIDATES]
    refined_dt = dt / convergence.REFINE
    at_refined_jit = compiled or _refined_loss(make_checked_loss, dt, jit=jit)
    place = functools.partial(_placed, replicated=replicated)
    at_refined = lambda z: at_refined_jit(place(z), draws)  # noqa: E731
    if ranked:
        candidates = [(h["step"], jnp.asarray(h["z"]), h["loss"], h.get("not_ok", 0)) for h in ranked]
    else:
        coarse_loss = make_checked_loss(dt=dt)[0]
        value, status = jit(lambda z, d: coarse_loss(z) if d is None else coarse_loss(z, None, d))(place(z_last), draws)
        candidates = [(None, z_last, float(value), int(np.sum(distributed.to_host(status) != jm.Status.OK)))]
    rejected = []
    for step, z, coarse, not_ok in candidates:
        fine, status = at_refined(z)
        fine = float(fine)
        not_ok_fine = int(np.sum(distributed.to_host(status) != jm.Status.OK))
        record = {"step": step, "dt": dt, "refined_dt": refined_dt, "loss_at_dt": coarse, "loss_at_refined_dt": fine,
                  "not_ok": not_ok + not_ok_fine}
        if abs(coarse - fine) <= convergence.RTOL * max(abs(fine), STEP_CHECK_LOSS_FLOOR) and record["not_ok"] == 0:
            return step, z, {**record, "converged": True, "rejected": rejected}
        rejected.append(record)
    step, z = candidates[0][:2]
    return step, z, {**rejected[0], "converged": False, "rejected": rejected[1:]}


def _unchecked_best(history, z_last, dt):
    """``(step, z, step_check)`` where the loss at ``dt / 4`` is beyond :data:`jaxmech.MAX_STEPS` steps: the
    lowest-loss iterate at the final ``ε`` whose runs ended ok (as :func:`_checked_best` ranks them), marked not
    converged with ``failing = ["refined run beyond MAX_STEPS"]``; without history, the initial one."""
    best = next(iter(_ranked(history)), None)
    step, z, coarse = (None, z_last, None) if best is None else (best["step"], jnp.asarray(best["z"]), best["loss"])
    return step, z, {"step": step, "dt": dt, "refined_dt": dt / convergence.REFINE, "loss_at_dt": coarse,
                     "loss_at_refined_dt": None, "not_ok": 0 if best is None else best.get("not_ok", 0),
                     "converged": False, "failing": [convergence.TOO_LONG], "rejected": []}


def _place(draws):
    """``(draws, replicated)``: on one device as they are (``replicated`` None); on several, padded to a multiple
    of the device count with copies of the last plant and sharded over a mesh of every device (of every
    process), with the sharding an iterate takes (the same on every device).  One plant (a nominal run) stays on
    one device: padded copies would only repeat it, and its loss then has no cross-device sum (each process
    computes the same run)."""
    devices = jax.devices()
    n = int(draws["mu"].shape[0])
    if len(devices) == 1 or n == 1:
        return draws, None
    from jax.sharding import Mesh, NamedSharding
    from jax.sharding import PartitionSpec as P

    mesh = Mesh(np.array(devices), ("batch",))
    rows = np.minimum(np.arange(-(-n // len(devices)) * len(devices)), n - 1)
    padded = jax.tree_util.tree_map(lambda x: np.asarray(x)[rows], draws)
    return distributed.to_global(padded, NamedSharding(mesh, P("batch"))), NamedSharding(mesh, P())


def default_optimizer(learning_rate: float = 0.1, clip: float = 1.0) -> optax.GradientTransformation:
    """Adam after clipping the gradient's global norm (see :func:`tune`)."""
    return optax.chain(optax.clip_by_global_norm(clip), optax.adam(learning_rate))


def lbfgs_optimizer(memory_size: int = 10, max_backtracking_steps: int = 12) -> optax.GradientTransformationExtraArgs:
    """``optax.lbfgs`` with a backtracking (Armijo) line search that evaluates only the loss, restarted where it fails.

    optax's default zoom line search evaluates the gradient at every trial step by reverse
    mode; backtracking needs only loss values, one batch of rollouts each (halving the step
    from 1), so a step costs one forward-mode gradient plus the trials, all counted in
    ``history[i]["rollouts"]``.  Every search starts from the unit step, the length a quasi-Newton step is scaled
    to (optax's default starts from 1.5× the step last taken, so that one short step shortens all that follow, and
    after a failed search the next starts from 1.5× its smallest trial); where a search fails, :func:`restarting`.
    """
    search = optax.scale_by_backtracking_linesearch(max_backtracking_steps=max_backtracking_steps, decrease_factor=0.5,
                                                    increase_factor=math.inf, max_learning_rate=1.0, store_grad=False)
    return restarting(optax.lbfgs(memory_size=memory_size, linesearch=search))


def restarting(lbfgs: optax.GradientTransformationExtraArgs) -> optax.GradientTransformationExtraArgs:
    """``lbfgs`` that, when its line search ends without sufficient decrease, takes no step and forgets its curvature
    pairs, so that its next step searches along −g (as its first step did).

    optax's backtracking line search, failing, returns its last, smallest trial step, and L-BFGS keeps its memory,
    so from nearly the same iterate the same direction is tried again.  On the 33-value study's slider-crank loss
    (``benchmarks/tuning.py --optimizer lbfgs``, 2026-12-24, before this and the unit first trial of
    :func:`lbfgs_optimizer`) L-BFGS stalled after 6 steps (best 0.016532), its iterate at 0.016543 for the other 38
    steps, 12 failed trials each, while at its best point the loss fell along −g as the gradient predicted (to 4 %
    at a step of length 0.03; the gradient equal to central differences; a one-off check).
    """

    def update(updates, state, params=None, **extra):
        new_updates, new_state = lbfgs.update(updates, state, params, **extra)
        failed = optax.tree_utils.tree_get(new_state, "decrease_error") > 0

        def forget(s):
            if isinstance(s, optax.ScaleByLBFGSState):  # count 0: no curvature pair, −g scaled by min(1, 1/|g|)
                return s._replace(count=jnp.where(failed, 0, s.count),
                                  weights_memory=jnp.where(failed, 0.0, s.weights_memory))
            return s

        new_state = jax.tree_util.tree_map(forget, new_state, is_leaf=lambda s: isinstance(s, optax.ScaleByLBFGSState))
        new_updates = jax.tree_util.tree_map(lambda u: jnp.where(failed, jnp.zeros_like(u), u), new_updates)
        return new_updates, new_state

    return optax.GradientTransformationExtraArgs(lbfgs.init, update)


def initial_state(optimizer: optax.GradientTransformation, z):
    """``optimizer.init(z)`` with every leaf strongly typed, like the state an update returns.

    ``optax.lbfgs`` starts its ``num_linesearch_steps`` as a weakly typed integer and returns it
    strongly typed, so a jitted update compiled for the initial state compiled again at the second
    step (measured on the 33-value study: 9.3 s, which that run timed as the optimiser's).
    """
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.asarray(x).dtype), optimizer.init(z))


def _line_search_evaluations(state) -> int:
    """Loss evaluations the optimiser's line search made in its last update (0 without one).

    A zoom line search (store_grad) also evaluates the gradient, by reverse mode: counted as 3.
    """
    n = optax.tree_utils.tree_get(state, "num_linesearch_steps", default=None)
    if n is None:
        return 0
    per_evaluation = 1 if optax.tree_utils.tree_get(state, "grad", default=None) is None else 3
    return int(n) * per_evaluation
