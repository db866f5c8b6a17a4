"""Monte-Carlo robustness studies: vmapped, chunked, sharded over every device.

:func:`monte_carlo` draws ``n`` plants from a :class:`Spread` (relative spreads on named
parameters, a friction range, initial-angle and load perturbations), simulates each
under the *nominal* controller model (``controller`` = the nominal mechanism),
and returns per-sample metrics, status and summary statistics with percentile envelopes.

Guarantees:

* **Same samples, any layout.**  Sample ``i`` is drawn from ``fold_in(PRNGKey(seed), i)``
  alone, so the draws and every metric are the same for any chunk size and device count.
* **Bounded memory.**  Samples run in chunks sized from ``memory_mb``; only metrics and a
  decimated copy of θ(t), τ(t), λ(t) (for the envelopes) are kept.
* **Every device.**  Each chunk is split over a 1-D mesh of ``jax.devices()`` with
  ``jax.shard_map`` (on a CPU host, start with ``jax_num_cpu_devices`` > 1).
* **Every process.**  Started under ``jax.distributed`` (:func:`jaxmech.distributed.initialize`;
  ``docs/scaling.md``), every process draws each chunk's parameters (cheap, deterministic),
  simulates the samples on its own devices, and gathers the chunk's results; only process 0
  writes files, into a folder every process must see.  Processes whose study settings differ
  (the configuration hash) are refused before any sample runs.
* **Nothing lost.**  A sample that fails (cannot assemble, singular, non-finite) is
  reported with its parameters and reason; the others are unaffected.  Each finished
  chunk is written to ``out_dir/chunks/`` as it completes, and a rerun with the same
  configuration resumes from them.

Positivity: a relative spread on a positive parameter must keep it positive.  Uniform
spreads must be ``< 1``; a normal draw that comes out ``≤ 0`` is *rejected* and redrawn
(up to 32 candidates), and the number of rejected draws is counted in the summary.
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
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

from . import _precision, convergence, distributed, integrators
from . import metrics as _metrics
from .control import Gains
from .io import config_hash, ensure_writable_dir, write_json, write_npz
from .loads import Loads
from .model import Mechanism, unknown_name
from .reference import Reference
from .simulate import (MAX_STEPS, batch_compiler_options, check_horizon, closed_loop_rollout, fused_by_default,
                       merged_compiler_options, option_items, quick_compiler_options, resolved_step, save_stride)
from .status import Status

CANDIDATES = 32
ENVELOPE_POINTS = 201
STEP_CHECK_SAMPLES = 16
"""Samples a study re-runs at ``dt / 4`` to check that its figures are converged in the step."""


@dataclass(frozen=True)
class Spread:
    """What varies between samples.

    Attributes:
        relative: ``{name: r}`` relative spread per parameter: ``p = p_nom (1 + r u)`` with
            ``u ~ U(−1, 1)`` (``distribution="uniform"``) or ``u ~ N(0, 1)`` (``"normal"``).
        distribution: ``"uniform"`` or ``"normal"``.
        friction: ``(lo, hi)``: Coulomb μ on every slider, uniform in the range; ``None``: none.
        q0: half-width of a uniform perturbation of the initial angle [rad].
        slider_force: ``(lo, hi)``: a known load on every slider, uniform [N]; ``None``: none.
    """

    relative: dict = field(default_factory=dict)
    distribution: str = "uniform"
    friction: tuple | None = None
    q0: float = 0.0
    slider_force: tuple | None = None


def validate_spread(spread: Spread, mech: Mechanism) -> None:
    """Raise ``ValueError`` for unknown names, negative spreads or ranges that break positivity."""
    if spread.distribution not in ("uniform", "normal"):
        raise ValueError(unknown_name("distribution", spread.distribution, ("uniform", "normal")))
    for name, r in spread.relative.items():
        if name not in mech.params:
            raise ValueError(unknown_name("parameter", name, mech.params, f"the spread of {mech.name}"))
        if not (isinstance(r, (int, float)) and math.isfinite(r) and r >= 0):
            raise ValueError(f"spread {name}={r} must be a non-negative number (a relative spread, 0.2 = ±20 %)")
        if spread.distribution == "uniform" and r >= 1 and float(mech.params[name]) > 0:
            raise ValueError(f"spread {name}={r} with a uniform distribution can make {name} non-positive: it must be < 1")
    for what, rng in (("friction", spread.friction), ("slider_force", spread.slider_force)):
        if rng is not None:
            lo, hi = rng
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"{what} range {lo}:{hi} is not finite")
            if not lo <= hi:
                raise ValueError(f"{what} range {lo}:{hi} must have lo <= hi")
            if what == "friction" and lo < 0:
                raise ValueError(f"friction range {lo}:{hi} must be non-negative")
            if not mech.geometry.sliders:
                raise ValueError(f"{mech.name} has no sliders: a {what} range does not apply")
    if not (math.isfinite(spread.q0) and spread.q0 >= 0):
        raise ValueError(f"q0 spread {spread.q0} must be a non-negative angle [rad]")


def draw_samples(mech: Mechanism, spread: Spread, seed: int, indices) -> dict:
    """The parameters of samples ``indices`` (each from ``fold_in(PRNGKey(seed), i)`` alone)."""
    names = tuple(sorted(spread.relative))
    interval = lambda r: None if r is None else (float(r[0]), float(r[1]))  # noqa: E731
    sampler = _sampler(names, tuple(float(spread.relative[n]) for n in names), tuple(float(mech.params[n]) for n in names),
                       spread.distribution, interval(spread.friction), float(spread.q0), interval(spread.slider_force),
                       mech.dof)
    return sampler(jax.random.PRNGKey(seed), jnp.asarray(indices))


@functools.lru_cache(maxsize=16)
def _sampler(names, relative, nominal, distribution, friction, q0_spread, slider_force, dof):
    """:func:`draw_samples` for one spread, compiled once (every chunk of a study calls it)."""

    def draw(base, i):
        key = jax.random.fold_in(base, i)
        out, rejected = {}, jnp.zeros((), jnp.int32)
        for j, (name, r, p) in enumerate(zip(names, relative, nominal)):
            k = jax.random.fold_in(key, j)
            shape = (CANDIDATES,)
            u = jax.random.uniform(k, shape, minval=-1.0, maxval=1.0) if distribution == "uniform" else jax.random.normal(k, shape)
            values = p * (1.0 + r * u)
            ok = (values > 0) if p > 0 else jnp.ones(shape, bool)
            first = jnp.argmax(ok)
            out[name] = values[first]
            rejected = rejected + first
        extra = jax.random.split(jax.random.fold_in(key, len(names)), 3)
        mu = (jax.random.uniform(extra[0], (), minval=friction[0], maxval=friction[1])
              if friction is not None else jnp.zeros(()))
        dq0 = q0_spread * jax.random.uniform(extra[1], (dof,), minval=-1.0, maxval=1.0)
        force = (jax.random.uniform(extra[2], (), minval=slider_force[0], maxval=slider_force[1])
                 if slider_force is not None else jnp.zeros(()))
        return {"params": out, "mu": mu, "dq0": dq0, "slider_force": force, "rejected": rejected}

    # XLA's quick options: 1.05 -> 0.25 s of compilation, 1.3 -> 5.9 ms a chunk of 1,072 draws (the same draws)
    return jax.jit(jax.vmap(draw, in_axes=(None, 0)), compiler_options=quick_compiler_options())


@dataclass
class MonteCarloResult:
    """Per-sample results (numpy arrays, sample index first) and their summary."""

    index: np.ndarray
    params: dict
    mu: np.ndarray
    q0: np.ndarray
    slider_force: np.ndarray
    metrics: dict
    status: np.ndarray  # Status codes
    t_status: np.ndarray
    rejected: np.ndarray
    t_envelope: np.ndarray
    theta: np.ndarray  # decimated θ(t) per sample, (n, ENVELOPE_POINTS): the first independent coordinate (θ1)
    tau: np.ndarray
    lam: np.ndarray  # (n, ENVELOPE_POINTS, m)
    safe_dt: np.ndarray | None = None  # where a step failed the check (whatever the final status): the largest
    # stable step there [s]; inf elsewhere
    summary: dict = field(default_factory=dict)

    @property
    def ok(self) -> np.ndarray:
        return self.status == 0

    def failures(self) -> list[dict]:
        """One record per failed sample: index, reason, time and its parameters; ``safe_dt`` where a step failed
        the step check, also before a singular or non-finite state (:attr:`jaxmech.Trajectory.safe_dt`)."""
        out = []
        for k in np.flatnonzero(~self.ok):
            out.append({"index": int(self.index[k]), "reason": Status(int(self.status[k])).label,
                        "t": None if not np.isfinite(self.t_status[k]) else float(self.t_status[k]),
                        "params": {n: float(v[k]) for n, v in self.params.items()}, "mu": float(self.mu[k]),
                        **({"safe_dt": float(self.safe_dt[k])}
                           if self.safe_dt is not None and np.isfinite(self.safe_dt[k]) else {})})
        return out


PERCENTILES = (5, 50, 95)
"""The percentiles a study's summary gives of each metric and of the envelopes (p5, p50, p95)."""


def _statistics(values: np.ndarray) -> dict:
    v = values[np.isfinite(values)]
    if v.size == 0:
        return {"mean": None, "std": None, "p5": None, "p50": None, "p95": None, "max": None, "count": 0,
                "non_finite": int(values.size)}
    p5, p50, p95 = np.percentile(v, PERCENTILES)
    return {"mean": float(v.mean()), "std": float(v.std()), "p5": float(p5), "p50": float(p50), "p95": float(p95),
            "max": float(v.max()), "count": int(v.size), "non_finite": int(values.size - v.size)}


def summarize(result: MonteCarloResult) -> dict:
    """Mean, std, p5/p50/p95/max of each metric over the ok samples; failure and rejection counts."""
    ok = result.ok
    stats = {k: _statistics(np.asarray(v)[ok]) for k, v in result.metrics.items()}
    envelopes = {}
    for name, arr in (("theta", result.theta), ("tau", result.tau), ("lam", result.lam)):
        good = arr[ok]
        # the three from one partial sort of each column (10,000 samples at 201 points: 0.3-0.5 -> 0.2 s)
        levels = np.percentile(good, PERCENTILES, axis=0) if good.size else [[]] * len(PERCENTILES)
        envelopes[name] = {p: np.asarray(level).tolist() for p, level in zip(PERCENTILES, levels)}
    return {
        "samples": int(result.status.size),
        "ok": int(ok.sum()),
        "failed": int((~ok).sum()),
        "failures_by_reason": {c.label: int((result.status == c).sum()) for c in Status
                               if c != Status.OK and (result.status == c).any()},
        "rejected_draws": int(result.rejected.sum()),
        "metrics": stats,
        "envelope_percentiles": {"t": result.t_envelope.tolist(), **envelopes},
    }


@functools.lru_cache(maxsize=16)
def _chunk_function(geometry, formulation, nominal_items, n_save, integrator, switching, regressor, has_friction,
                    has_force, mesh, envelope_stride, extra_options=()):
    """The jitted (and sharded) chunk runner for one static configuration.

    Gains, reference, initial state, the step and the steps between samples are traced arguments, so
    studies that differ only in them (the paper's and the tuned gains, say, or a study and its step check
    at dt/4 on as many samples) share one compilation.  The nominal parameters (``nominal_items``, sorted
    ``(name, value)`` pairs) stay constants the trace can fold.  ``extra_options``: XLA options (sorted pairs) merged
    into :func:`jaxmech.batch_compiler_options` for the mesh's devices on this host (:func:`merged_compiler_options`).
    """
    nominal = Mechanism(geometry, formulation, dict(nominal_items))

    def one(gains, reference, q0, qd0, dt, stride, params, mu, dq0, force):
        plant = nominal.with_params(**params)
        loads = None
        if has_friction or has_force:
            loads = Loads(slider_force=force, coulomb=mu, friction=has_friction)
        q_start = q0 + dq0
        traj = closed_loop_rollout(plant, gains, reference, q_start, qd0, dt, n_save, stride, controller=nominal,
                                   regressor=regressor, switching=switching, integrator=integrator, loads=loads)
        assembles = jnp.asarray(geometry.assembles(q_start, plant.params), bool) & jnp.all(jnp.isfinite(traj.Q[0]))
        status = jnp.where(assembles, traj.status, Status.CANNOT_ASSEMBLE)
        t_status = jnp.where(assembles, traj.t_status, 0.0)
        safe_dt = jnp.where(assembles, traj.safe_dt, jnp.inf)  # finite where a step failed the check
        env = slice(None, None, envelope_stride)
        return (_metrics.compute(traj), status, t_status, traj.q[env, 0], traj.tau[env, 0], traj.lam[env], q_start,
                safe_dt)

    batched = jax.vmap(one, in_axes=(None,) * 6 + (0,) * 4)
    if mesh.devices.size > 1:
        batched = jax.shard_map(batched, mesh=mesh, in_specs=(P(),) * 6 + (P("batch"),) * 4, out_specs=P("batch"),
                                check_vma=False)
    options = merged_compiler_options(
        batch_compiler_options(fused_by_default(nominal), integrator, len(mesh.local_devices)), dict(extra_options))
    return jax.jit(batched, compiler_options=options)


QUICK_SAMPLE_STEPS = 2_000_000
"""A study of at most this many sample-steps (an implicit integrator's step counted :data:`IMPLICIT_STEP_COST` times)
runs for less time than its chunk takes to compile: :func:`monte_carlo` compiles it with
:func:`jaxmech.quick_compiler_options`.  Measured 2026-12-25 (fresh processes, empty caches, the paper's robustness
spread, 2 s at ``jaxmech.paper.ROBUST_DT``; single runs on a noisy machine): the slider-crank at 1 ms, 64 draws 10.2 →
7.4 s, 256 draws 10.9 → 7.7 s, 1,024 draws 11.8 → 10.7 s, 4,096 draws 8.7 → 14.3 s; the toggle at 0.1 ms, 64 draws 26.1
→ 22.1 s, 256 draws 22.6 → 24.6 s; the same figures.  The quick-return's 32 draws with ``exprb43_sat`` at 1 ms
(2026-12-23, ``jaxmech reproduce``): 66 → 55 s, its run 2.6 → 9.4 s, past about 80 draws the slower."""

IMPLICIT_STEP_COST = 15
"""About what one step of an implicit integrator costs in RK4 steps (``docs/integrators.md``: 10–20)."""


def monte_carlo(
    mech: Mechanism,
    gains: Gains,
    reference: Reference,
    spread: Spread,
    n: int,
    seed: int = 0,
    *,
    q0=None,
    qd0=None,
    t_final: float = 2.0,
    dt: float | None = None,
    save_dt: float = 0.005,
    integrator: str | None = None,
    switching: str = "sat",
    regressor: str = "reference",
    chunk_size: int | None = None,
    memory_mb: float = 256.0,
    out_dir=None,
    progress: Callable[[int, int], None] | None = None,
    step_check: int = STEP_CHECK_SAMPLES,
    compiler_options: dict | None = None,
) -> MonteCarloResult:
    """Simulate ``n`` plants drawn from ``spread`` under the nominal controller.

    Args:
        mech: the nominal mechanism (its ``params`` are the controller's model).
        q0, qd0: nominal initial state (default: the geometry's ``q0`` at rest).
        t_final, dt: horizon and fixed step [s]; ``dt=None`` takes :func:`jaxmech.suggested_dt`
            for the nominal move.
        integrator: as :func:`jaxmech.simulate`'s (``None``: ``"auto"`` where ``dt`` is ``None``, else ``"rk4"``),
            chosen for the nominal plant.
        save_dt: metric resolution [s] (trajectories are sampled this often).
        chunk_size: samples per chunk (default: from ``memory_mb``), rounded up to a
            multiple of the device count.
        out_dir: where finished chunks are saved; a rerun with the same configuration
            resumes from them (a folder from another study is refused).
        progress: called as ``progress(done, n)`` after each chunk computed, ``done`` the samples finished so far
            (chunks read back on a resume included; once at the end if every chunk was read back).  The CLI draws a
            bar from it, whose rate is that since its first report: the chunks read back and the first chunk's
            compilation are left out of it.
        step_check: re-run this many of the ok samples (evenly spread over them) at ``dt / 4`` and
            compare their figures (:mod:`jaxmech.convergence`); the verdict is ``summary["step_check"]``
            (0: no check).
        compiler_options: XLA options for the chunk's compilation, on top of :func:`jaxmech.batch_compiler_options`;
            ``None``: :func:`jaxmech.quick_compiler_options` for a study short beside its compilation (at most
            :data:`QUICK_SAMPLE_STEPS`), none for a longer one; ``{}``: none.

    Returns:
        :class:`MonteCarloResult` (``.summary`` holds the statistics, the step ``dt`` and the ``integrator`` run, and
        ``read_back``: how many of the samples were read back from ``out_dir``'s chunks rather than computed).
    """
    if not (isinstance(n, (int, np.integer)) and n > 0):
        raise ValueError(f"n={n} must be a positive integer")
    validate_spread(spread, mech)
    q0 = np.atleast_1d(np.asarray(mech.geometry.q0 if q0 is None else q0, float))
    qd0 = np.atleast_1d(np.asarray(np.zeros(mech.dof) if qd0 is None else qd0, float))
    integrator, dt = resolved_step(mech, q0, reference.q_end, integrator, dt, gains=gains, reference=reference,
                                   switching=switching, regressor=regressor, t_final=t_final)
    if not (math.isfinite(save_dt) and save_dt > 0):
        raise ValueError(f"save_dt={save_dt} must be > 0")
    if not (isinstance(step_check, (int, np.integer)) and step_check >= 0):
        raise ValueError(f"step_check={step_check!r} must be a non-negative integer (samples re-run at dt/4)")
    check_horizon(t_final, dt)
    n_steps = round(t_final / dt)
    if compiler_options is None:
        work = n * n_steps * (IMPLICIT_STEP_COST if integrator in integrators.IMPLICIT else 1)
        compiler_options = quick_compiler_options() if work <= QUICK_SAMPLE_STEPS else {}
    save_every = save_stride(t_final, dt, save_dt)
    n_saved = n_steps // save_every + 1
    envelope_stride = max(1, (n_saved - 1) // (ENVELOPE_POINTS - 1))
    devices = jax.devices()
    mesh = Mesh(np.array(devices), ("batch",))
    n_dev = len(devices)
    per_sample_bytes = n_saved * (6 * mech.n + 4 * mech.m + 6 + 4 * len(mech.geometry.sliders)) * 8 * 3
    if chunk_size is None:
        chunk_size = max(1, min(n, int(memory_mb * 2**20 // per_sample_bytes)))
    if not (isinstance(chunk_size, (int, np.integer)) and chunk_size > 0):
        raise ValueError(f"chunk_size={chunk_size} must be a positive integer")

    config = {"mechanism": mech.name, "formulation": mech.formulation,
              "params": {k: float(v) for k, v in mech.params.items()}, "gains": jax.tree_util.tree_map(lambda x: np.asarray(x).tolist(), asdict(gains)),
              "reference": {k: np.asarray(v).tolist() for k, v in asdict(reference).items()},
              "spread": asdict(spread), "seed": int(seed), "q0": q0.tolist(), "qd0": qd0.tolist(), "t_final": t_final,
              "dt": dt, "save_every": save_every, "integrator": integrator, "switching": switching,
              "regressor": regressor, "chunk_size": int(chunk_size)}
    distributed.check_same(config_hash(config), "Monte-Carlo study")
    chunk_dir = None
    if out_dir is not None:
        chunk_dir = _prepare_resume(Path(out_dir), config)
        chunk_size = config["chunk_size"]
    padded_chunk = int(math.ceil(chunk_size / n_dev) * n_dev)

    run_chunk = _chunk_function(mech.geometry, mech.formulation, tuple(sorted((k, float(v)) for k, v in mech.params.items())),
                                n_saved, integrator, switching, regressor, spread.friction is not None,
                                spread.slider_force is not None, mesh, envelope_stride,
                                option_items(compiler_options))
    # shared by every sample: host values, replicated over the mesh (on every process alike)
    shared = jax.tree_util.tree_map(np.asarray, (gains, reference, q0, qd0))
    steps = (np.asarray(dt, _precision.float_dtype()), np.asarray(save_every, np.int32))  # dt, steps between samples
    sharding = NamedSharding(mesh, P("batch"))
    starts = list(range(0, n, chunk_size))
    done = _finished_chunks(chunk_dir, len(starts))
    pieces = _load_finished(chunk_dir, done)
    seconds = []  # wall time of each chunk computed here: the first includes the compilation
    read_back = finished = sum(p["index"].size for p in pieces.values())  # counted from the first report on
    for c, lo in enumerate(starts):
        hi = min(n, lo + chunk_size)
        if c not in pieces:
            idx = np.arange(lo, hi)
            padded = np.concatenate([idx, np.full(padded_chunk - idx.size, idx[-1])]) if idx.size < padded_chunk else idx
            draws = draw_samples(mech, spread, seed, padded)
            args = (draws["params"], draws["mu"], draws["dq0"], draws["slider_force"])
            if n_dev > 1:
                args = distributed.to_global(args, sharding)
            started = time.perf_counter()
            mets, status, t_status, theta, tau, lam, q_start, safe_dt = distributed.to_host(
                run_chunk(*shared, *steps, *args))
            seconds.append(time.perf_counter() - started)
            keep = slice(0, idx.size)
            piece = {"index": idx, "mu": np.asarray(draws["mu"])[keep], "q0": np.asarray(q_start)[keep],
                     "slider_force": np.asarray(draws["slider_force"])[keep], "rejected": np.asarray(draws["rejected"])[keep],
                     "status": np.asarray(status)[keep], "t_status": np.asarray(t_status)[keep],
                     "safe_dt": np.asarray(safe_dt)[keep],
                     "theta": np.asarray(theta)[keep], "tau": np.asarray(tau)[keep], "lam": np.asarray(lam)[keep]}
            piece.update({f"param_{k}": np.asarray(v)[keep] for k, v in draws["params"].items()})
            piece.update({f"metric_{k}": np.asarray(v)[keep] for k, v in mets.items()})
            if chunk_dir is not None and distributed.is_writer():  # one writer on a multi-process run
                write_npz(chunk_dir / f"chunk_{c:05d}.npz", **piece)
            pieces[c] = piece
            finished += hi - lo
            if progress is not None:
                progress(finished, n)
    if progress is not None and not seconds:  # every chunk read back: one report that all are done
        progress(n, n)
    pieces = [pieces[c] for c in range(len(starts))]
    merged = {k: np.concatenate([p[k] for p in pieces]) for k in pieces[0]}
    t_all = np.arange(n_saved) * save_every * dt
    result = MonteCarloResult(
        index=merged["index"], params={k[6:]: v for k, v in merged.items() if k.startswith("param_")}, mu=merged["mu"],
        q0=merged["q0"], slider_force=merged["slider_force"],
        metrics={k[7:]: v for k, v in merged.items() if k.startswith("metric_")}, status=merged["status"],
        t_status=merged["t_status"], safe_dt=merged["safe_dt"], rejected=merged["rejected"],
        t_envelope=t_all[::envelope_stride],
        theta=merged["theta"], tau=merged["tau"], lam=merged["lam"])
    result.summary = {**summarize(result), "dt": dt, "integrator": integrator, "read_back": int(read_back)}
    if step_check and n_steps * convergence.REFINE > MAX_STEPS:
        result.summary["step_check"] = convergence.StepConvergence(dt, dt / convergence.REFINE, {}, {},
                                                                   (convergence.TOO_LONG,)).as_dict()
    elif step_check:
        refined = (np.asarray(dt / convergence.REFINE, steps[0].dtype), steps[1] * convergence.REFINE)
        check = _step_check(run_chunk, (*shared, *refined), mech, spread, seed, result, step_check, n_dev, sharding, dt,
                            save_every * dt, padded_chunk, _rerun_costs_less(seconds))
        result.summary["step_check"] = check.as_dict()
    return result


def _rerun_costs_less(seconds) -> bool:
    """Whether a chunk re-run at ``dt / 4`` is measured to cost less than compiling the chunk function for another
    batch size: the first chunk's wall time less a later one's is the compilation (process 0's verdict on every
    process, so that all run the same program)."""
    if len(seconds) < 2:
        return False
    run = float(np.median(seconds[1:]))
    return bool(distributed.broadcast(np.asarray(convergence.REFINE * run < seconds[0] - run)))


def _step_check(run_chunk, shared, mech, spread, seed, result, k, n_dev, sharding, dt, sample_dt, chunk, pad_to_chunk):
    """:class:`jaxmech.convergence.StepConvergence` of ``k`` ok samples (evenly spread) re-run at ``dt / 4``, padded
    to the study's ``chunk`` (the compiled chunk runs them, no second compilation) where that at most doubles them or
    ``pad_to_chunk`` says the re-run costs less than a compilation."""
    ok = np.flatnonzero(result.ok)
    refined_dt = dt / convergence.REFINE
    if ok.size == 0:
        return convergence.StepConvergence(dt, refined_dt, {}, {}, ("no ok sample",))
    rows = ok[np.unique(np.linspace(0, ok.size - 1, min(k, ok.size)).round().astype(int))]
    ids = result.index[rows]
    size = ids.size + -ids.size % n_dev
    through_chunk = size <= chunk and (chunk <= 2 * size or pad_to_chunk)
    padded = np.concatenate([ids, np.full((chunk if through_chunk else size) - ids.size, ids[-1])])
    draws = draw_samples(mech, spread, seed, padded)
    args = (draws["params"], draws["mu"], draws["dq0"], draws["slider_force"])
    if n_dev > 1:
        args = distributed.to_global(args, sharding)
    mets, status, *_ = distributed.to_host(run_chunk(*shared, *args))
    fine = {name: np.asarray(v)[: ids.size] for name, v in mets.items()}
    coarse = {name: np.asarray(v)[rows] for name, v in result.metrics.items()}
    return convergence.compare(coarse, fine, dt, refined_dt, sample_dt, status=np.asarray(status)[: ids.size],
                               samples=ids.tolist())


def _prepare_resume(out: Path, config: dict) -> Path:
    """The chunk folder: process 0 creates or checks ``out`` and its manifest (a folder of another study is
    refused, and a resumed study keeps its chunk size); every other process then checks that it sees the
    same manifest.  Any process's error is raised in all of them."""
    chunks = out / "chunks"
    error = None
    if distributed.is_writer():
        try:
            _prepare_here(out, config)
        except ValueError as exc:
            error = str(exc)
    distributed.agree(error)
    if not distributed.is_writer():
        error = distributed.visible_dir(chunks)
        if error is None:
            try:
                old = json.loads((out / "manifest.json").read_text())
                config["chunk_size"] = int(old["config"]["chunk_size"])
                if old.get("hash") != config_hash(config):
                    error = f"the manifest in {str(out)!r} is not this study's (another study, or a stale copy of the folder)"
            except (OSError, ValueError, KeyError, TypeError) as exc:
                error = f"cannot read {str(out / 'manifest.json')!r} that process 0 wrote ({exc})"
    distributed.agree(error)
    return chunks


def _prepare_here(out: Path, config: dict) -> None:
    out = ensure_writable_dir(out)
    manifest = out / "manifest.json"
    if manifest.exists():
        try:
            old = json.loads(manifest.read_text())
        except (OSError, ValueError) as exc:
            raise ValueError(f"cannot resume from {str(out)!r}: manifest.json is unreadable ({exc})") from None
        old_cfg = old.get("config", {})
        same = {k: v for k, v in old_cfg.items() if k != "chunk_size"} == json.loads(json.dumps(
            {k: v for k, v in config.items() if k != "chunk_size"}, default=str))
        if not same or old.get("hash") is None:
            raise ValueError(f"cannot resume from {str(out)!r}: it holds a different study (other mechanism, spread, "
                             "seed, gains or numerics); use another --out")
        config["chunk_size"] = int(old_cfg["chunk_size"])
    else:
        write_json(manifest, {"hash": config_hash(config), "config": json.loads(json.dumps(config, default=str))})
    (out / "chunks").mkdir(exist_ok=True)


def _finished_chunks(chunk_dir, count: int) -> np.ndarray:
    """Which chunk files exist, as process 0 sees them (the same list in every process)."""
    if chunk_dir is None:
        return np.zeros(count, bool)
    here = np.array([(chunk_dir / f"chunk_{c:05d}.npz").exists() for c in range(count)], np.int32)
    return distributed.broadcast(here).astype(bool)


def _load_finished(chunk_dir, done) -> dict:
    pieces, error = {}, None
    for c in np.flatnonzero(done):
        try:
            pieces[int(c)] = _load_chunk(chunk_dir / f"chunk_{int(c):05d}.npz")
        except ValueError as exc:
            error = str(exc)
            break
    distributed.agree(error)
    return pieces


def _load_chunk(path: Path) -> dict:
    try:
        with np.load(path) as data:
            piece = {k: data[k] for k in data.files}
    except (OSError, ValueError) as exc:
        raise ValueError(f"cannot resume: chunk file {str(path)!r} is unreadable ({exc}); delete it to recompute") from None
    piece.setdefault("safe_dt", np.full(piece["index"].shape, np.inf))  # a chunk written before the field existed
    return piece

