"""jaxmech benchmarks: ``python benchmarks/run.py [--quick] [--float32] [--only a,b]``.

Prints each measurement as it goes, then one table of results and one of the project's speed
goals (met or missed, with the measured value), and writes ``benchmarks/results/<date>.json``
and ``benchmarks/results/latest.md``.  Every timing is a median over repeats after a warm-up
(compilation) call; rows compared with each other are timed interleaved in this one run, so
their ratios hold on a shared, noisy machine even where the absolute rates do not.  Two host
CPU devices are configured at start-up; "1 device" runs on the first alone.

Sections (``--only``): ``closed_form`` (jaxmech against the same closed loop written by hand in
JAX, numpy and scipy), ``mechanisms`` (the three paper mechanisms and the five-bar side by side), ``single``
(one interactive run), ``opcount`` (scalar operations per right-hand side), ``stiff`` (the
stiff mechanisms at 1 ms), ``gradient``, ``memory``, ``montecarlo``, ``compile``, ``horizon``,
``end_to_end`` (whole CLI commands).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", 2)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import baselines  # noqa: E402

import jaxmech as jm  # noqa: E402
from jaxmech import paper  # noqa: E402
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the project's tuning package, not benchmarks/tuning.py
from tuning.optimize import jacobian_by_directions  # noqa: E402

simulation = sys.modules["jaxmech.simulate"]  # the module (``jm.simulate`` is the function)

HERE = Path(__file__).resolve().parent
VARIED = {"slider_crank": "m2", "quick_return": "mC", "toggle": "mB", "five_bar": "mP"}
"""The mass each batch varies (±20 % across the batch)."""

FIVE_BAR_GAINS = jm.Gains(Lambda=jnp.array([[6.0, 1.5], [-1.0, 5.0]]), K=jnp.array([[20.0, 4.0], [-3.0, 15.0]]))
"""The five-bar's full 2 × 2 gains of the README's example (its set-point: ``FIVE_BAR_LAMBDA_D``)."""
FIVE_BAR_LAMBDA_D = (5.0, -2.0)
"""λ_d of the five-bar's set-point [N], the end-effector pin force (x, y)."""


def bench_case(mech):
    """``(gains, reference)`` of a mechanism's benchmark runs: the paper's for the paper mechanisms, the README's
    full matrix gains and pin force for the five-bar."""
    if mech.name == "five_bar":
        return FIVE_BAR_GAINS, jm.setpoint(mech.geometry.q_target, jnp.asarray(FIVE_BAR_LAMBDA_D))
    return paper.GAINS, paper.reference(mech)


def timed(fn, repeats):
    """(first-call seconds, median, min, max of the following calls)."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, float(np.median(times)), float(np.min(times)), float(np.max(times))


def interleaved(fns: dict, repeats: int) -> dict:
    """Median, min and max seconds of each (already compiled) callable, timed in turn so all see the same machine."""
    times = {k: [] for k in fns}
    for _ in range(repeats):
        for k, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[k].append(time.perf_counter() - t0)
    return {k: (float(np.median(v)), float(np.min(v)), float(np.max(v))) for k, v in times.items()}


class Goals:
    """The issue's speed targets, each checked against what this run measured."""

    def __init__(self):
        self.rows = []

    def check(self, name, value, target, *, at_most=False, unit="×"):
        met = value <= target if at_most else value >= target
        self.rows.append({"goal": name, "value": value, "target": target, "at_most": at_most, "unit": unit, "met": met})
        print(f"   goal {name}: {value:.4g}{unit} ({'≤' if at_most else '≥'} {target:g}{unit}) "
              f"{'met' if met else 'MISSED'}", flush=True)


def batch_runner(mech, steps, dt, devices, dtype=jnp.float64, nominal_controller=True, integrator=None, **simulate_options):
    """A jitted function of a batch of masses -> final θ, sharded over ``devices``; ``make(B)`` binds a batch.

    ``nominal_controller``: the controller keeps the nominal model (a robustness study);
    otherwise it knows each plant exactly (as the hand-written baselines do).  The full law runs:
    the reference regressor, the multipliers and the force loop.
    """
    key = VARIED[mech.name]
    gains, ref = bench_case(mech)
    q0 = jnp.asarray(mech.geometry.q0, dtype)
    gains = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype), gains)
    nominal = mech.with_params(**{k: jnp.asarray(v, dtype) for k, v in mech.params.items()})
    options = {**({} if integrator is None else {"integrator": integrator}), **simulate_options}

    def one(m):
        tr = jm.simulate(nominal.with_params(**{key: m}), gains, ref, q0, jnp.zeros(mech.dof, dtype), steps * dt, dt,
                         save_every=steps, controller=nominal if nominal_controller else None, **options)
        return tr.q[-1, 0]

    # compiled as monte_carlo compiles its batches
    fused = simulation.fused_by_default(mech) if options.get("fuse") is None else options["fuse"]
    f, sharding = baselines.sharded(jax.vmap(one), devices,
                                    simulation.batch_compiler_options(fused, options.get("integrator", "rk4"),
                                                                     len(devices)))

    def make(B):
        masses = jax.device_put(jnp.asarray(spread_masses(mech, B), dtype), sharding)
        return lambda: f(masses)

    return make


def spread_masses(mech, B):
    return np.linspace(0.8, 1.2, B) * float(mech.params[VARIED[mech.name]])


def closed_form(args, rows, goals):
    """Slider-crank, 2 s at 1 ms, masses varied, the controller knowing each plant, 2 devices (RK4, float64).

    jaxmech's ``simulate`` (the whole law: reference regressor, multipliers, force loop) against the
    same closed loop written by hand (``baselines.py``): in JAX compiled the fastest way found, in
    numpy (vectorised RK4) and with scipy's ``solve_ivp`` in a loop.  Every baseline is checked to
    reach the same θ(2 s) as jaxmech before it is timed.
    """
    t_final, dt = (0.2 if args.quick else 2.0), 1e-3
    steps = round(t_final / dt)
    mech = jm.mechanism("slider_crank")
    devices = jax.devices()
    dtypes = (jnp.float64, jnp.float32) if args.float32 else (jnp.float64,)
    reference_theta = {}
    for B in ((256,) if args.quick else (1024, 16384)):
        masses = spread_masses(mech, B)
        fns = {}
        for dtype in dtypes:
            name = jnp.dtype(dtype).name
            jaxmech_fn = batch_runner(mech, steps, dt, devices, dtype, nominal_controller=False)(B)
            cf = baselines.jax_closed_form(devices, t_final, dt, dtype=dtype)
            m_in = jnp.asarray(masses, dtype)
            fns[f"jaxmech {name}"] = jaxmech_fn
            fns[f"closed-form JAX {name}"] = lambda cf=cf, m_in=m_in: cf(m_in)
        thetas = {k: np.asarray(fn(), np.float64) for k, fn in fns.items()}  # compiles, and the check
        ref_theta = thetas["jaxmech float64"]
        reference_theta[B] = ref_theta
        for k, th in thetas.items():
            err = float(np.abs(th - ref_theta).max())
            limit = 1e-9 if "float64" in k else 1e-2
            if err > limit:
                raise RuntimeError(f"{k} disagrees with jaxmech float64 by {err:.2e} rad: not the same closed loop")
            print(f"closed_form B={B:6d} {k:24s}: |Δθ(t_final)| vs jaxmech float64 {err:.1e} rad", flush=True)
        times = interleaved(fns, 1 if B > 4096 else 3)
        for k, (med, lo, hi) in times.items():
            rows.append({"bench": "closed_form", "variant": k, "batch": B, "steps": steps, "dt": dt, "devices": len(devices),
                         "median_s": med, "min_s": lo, "max_s": hi, "sample_steps_per_s": B * steps / med,
                         "max_abs_theta_diff": float(np.abs(thetas[k] - ref_theta).max())})
            print(f"closed_form B={B:6d} {k:24s}: {B * steps / med / 1e6:8.2f} M sample-steps/s", flush=True)
        ratio = times["closed-form JAX float64"][0] / times["jaxmech float64"][0]
        goals.check(f"jaxmech / closed-form JAX, slider-crank B={B}", ratio, 0.5)
    B = 256 if args.quick else 1024
    masses, th0 = spread_masses(mech, B), np.full(B, mech.geometry.q0[0])
    target, lam, eps = mech.geometry.q_target[0], paper.GAINS.Lambda, paper.GAINS.eps
    jaxmech_fn = batch_runner(mech, steps, dt, devices, nominal_controller=False)(B)
    jax.block_until_ready(jaxmech_fn())
    theta_np = baselines.numpy_rk4(th0, target, lam, eps, masses, t_final, dt)
    err_np = float(np.abs(theta_np - reference_theta[B]).max())
    n_sc = 4 if args.quick else 32
    theta_sc = baselines.scipy_loop(th0[:n_sc], target, lam, eps, masses[:n_sc], t_final)
    err_sc = float(np.abs(theta_sc - reference_theta[B][:n_sc]).max())
    if err_np > 1e-9 or err_sc > 1e-5:
        raise RuntimeError(f"numpy ({err_np:.1e} rad) or scipy ({err_sc:.1e} rad) baseline disagrees with jaxmech")
    times = interleaved({"jaxmech float64": jaxmech_fn,
                         "numpy RK4": lambda: baselines.numpy_rk4(th0, target, lam, eps, masses, t_final, dt),
                         f"scipy solve_ivp loop ({n_sc} samples)":
                             lambda: baselines.scipy_loop(th0[:n_sc], target, lam, eps, masses[:n_sc], t_final)}, 1)
    scaled = {k: tuple(x * (B / n_sc if k.startswith("scipy") else 1.0) for x in v) for k, v in times.items()}
    for k, (med, lo, hi) in scaled.items():
        rows.append({"bench": "closed_form", "variant": k, "batch": B, "steps": steps, "dt": dt, "median_s": med,
                     "min_s": lo, "max_s": hi, "sample_steps_per_s": B * steps / med,
                     "note": f"timed on {n_sc} samples, scaled to {B}" if k.startswith("scipy") else ""})
        print(f"closed_form B={B:6d} {k:24s}: {B * steps / med / 1e6:8.3f} M sample-steps/s "
              f"(|Δθ| numpy {err_np:.0e}, scipy {err_sc:.0e} rad)", flush=True)
    base = scaled["jaxmech float64"][0]
    goals.check(f"jaxmech / numpy RK4, B={B}", scaled["numpy RK4"][0] / base, 15)
    goals.check(f"jaxmech / scipy solve_ivp loop, B={B}",
                next(v[0] for k, v in scaled.items() if k.startswith("scipy")) / base, 500)


def mechanisms(args, rows, goals):
    """The three paper mechanisms and the five-bar side by side, B = 1,024 on 2 devices, the controller keeping the
    nominal model.

    Each paper mechanism at an RK4 step the step check accepts on all its drawn plants (``jaxmech.paper.RK4_DT``),
    the five-bar (two DOF, full 2 × 2 gains, :func:`bench_case`) at its suggested step (:func:`jaxmech.suggested_dt`),
    with the default integrator; the rate is per sample-step, so it measures the cost of one step of each model.
    """
    B, steps = (64 if args.quick else 1024), (50 if args.quick else 500)
    fns, steps_of = {}, {}
    # the five-bar (array code by default) also fused and without the step check: where its time goes
    cases = [(name, name, {}) for name in ("slider_crank", "quick_return", "toggle", "five_bar")]
    cases += [("five_bar", "five_bar fuse=True", {"fuse": True}), ("five_bar", "five_bar step_check=False",
                                                                   {"step_check": False})]
    for name, key, options in cases:
        mech = jm.mechanism(name)
        if name in paper.RK4_DT:
            steps_of[key] = paper.RK4_DT[name]
        else:
            gains, ref = bench_case(mech)
            steps_of[key] = jm.suggested_dt(mech, gains=gains, reference=ref)
        fns[key] = batch_runner(mech, steps, steps_of[key], jax.devices(), **options)(B)
        jax.block_until_ready(fns[key]())
    times = interleaved(fns, 3)
    for (name, key, options), (med, lo, hi) in zip(cases, times.values()):
        variant = {"variant": f"{key.replace(name, name + f' dt={steps_of[key]:g},')}"} if options else {}
        rows.append({"bench": "mechanisms", "mechanism": name, **variant, "batch": B, "steps": steps, "dt": steps_of[key],
                     "devices": 2, "median_s": med, "min_s": lo, "max_s": hi, "sample_steps_per_s": B * steps / med})
        print(f"mechanisms {key:26s} B={B}: {B * steps / med / 1e6:8.3f} M sample-steps/s", flush=True)
    for name in ("quick_return", "toggle"):
        goals.check(f"{name} / slider-crank rate, B={B}", times["slider_crank"][0] / times[name][0], 0.5)


def single(args, rows, goals):
    """One interactive run: ``jm.simulate(slider_crank, paper gains, set-point, t_final=2, dt=1e-3)``, every step saved.

    Timed as a user calls it (input checks included) and as the compiled rollout alone, which returns q only
    (XLA drops the signals the call computes), beside the closed-form JAX baseline at B = 1 on one device.
    """
    mech = jm.mechanism("slider_crank")
    ref, t_final, dt = paper.reference(mech), 2.0, 1e-3
    call = lambda: jm.simulate(mech, paper.GAINS, ref, t_final=t_final, dt=dt).q  # noqa: E731
    rollout = jax.jit(lambda m: jm.simulate(m, paper.GAINS, ref, jnp.asarray(mech.geometry.q0), jnp.zeros(1), t_final,
                                            dt).q)
    cf = baselines.jax_closed_form(jax.devices()[:1], t_final, dt)
    m2 = jnp.asarray([mech.params["m2"]])
    fns = {"simulate() call": call, "compiled rollout": lambda: rollout(mech), "closed-form JAX, B=1": lambda: cf(m2)}
    for fn in fns.values():
        jax.block_until_ready(fn())
    times = interleaved(fns, 3 if args.quick else 7)
    steps = round(t_final / dt)
    for k, (med, lo, hi) in times.items():
        rows.append({"bench": "single", "variant": k, "steps": steps, "median_s": med, "min_s": lo, "max_s": hi,
                     "us_per_step": 1e6 * med / steps})
        print(f"single {k:22s}: {1e3 * med:.2f} ms = {1e6 * med / steps:.2f} µs/step", flush=True)
    goals.check("single slider-crank run (2 s at 1 ms), simulate() call", 1e3 * times["simulate() call"][0], 18 / 5,
                at_most=True, unit=" ms")


def opcount(args, rows, goals):
    """Scalar operations per right-hand side, counted in the compiled program (``benchmarks/opcount.py``)."""
    import opcount as oc

    for name in ("slider_crank", "quick_return", "toggle"):
        counts = oc.count_rhs(name)
        rows.append({"bench": "opcount", "mechanism": name, **counts})
        print(f"opcount {name:13s}: {counts['total']} operations per right-hand side "
              f"({counts['arithmetic']} arithmetic, {counts['transcendental']} transcendental, {counts['logic']} logic)",
              flush=True)
        if name == "slider_crank":
            goals.check("scalar operations per slider-crank right-hand side", counts["total"], 150, at_most=True, unit="")
    loop = oc.gradient_loop()  # what the reverse-mode gradient row's ratio comes from
    for k, counts in loop.items():
        rows.append({"bench": "opcount", "mechanism": f"slider_crank rollout step, {k} loop of a 3-gain gradient",
                     **counts})
    print(f"opcount slider_crank rollout step: forward {loop['forward']['total']} operations in "
          f"{loop['forward']['fusions']} kernels, checkpointed reverse {loop['reverse']['total']} in "
          f"{loop['reverse']['fusions']} ({loop['reverse']['total'] / loop['forward']['total']:.1f}x)", flush=True)


def stiff(args, rows, goals):
    """The toggle and the quick-return (paper gains, 2 s) at dt = 1 ms with each integrator, against RK4 at the
    reference step of ``benchmarks/stiff_integrators.py`` (``TABLE``: 10 µs for the toggle, 0.5 µs for the
    quick-return, whose boundary layer RK4 resolves only below 2.06 µs; at 0.1 ms RK4 is beyond that limit and no
    reference).

    Reports the largest |θ(t) − θ_ref(t)| over the 1 ms grid and the run's status (an unstable step
    is flagged, not timed as good); the error goal is met by the best integrator that runs ok.
    """
    from stiff_integrators import TABLE

    t_final = 0.5 if args.quick else 2.0
    for name in ("toggle", "quick_return"):
        mech = jm.mechanism(name)
        ref = paper.reference(mech)
        ref_dt = TABLE[name][0]
        truth = jm.simulate(mech, paper.GAINS, ref, t_final=t_final, dt=ref_dt, save_every=round(1e-3 / ref_dt),
                            integrator="rk4")
        if truth.status_message() != "ok":
            raise RuntimeError(f"stiff: the RK4 reference of {name} at {ref_dt:g} s is not ok: {truth.status_message()}")
        best = np.inf
        for integrator in jm.integrators.INTEGRATORS:
            tr = jm.simulate(mech, paper.GAINS, ref, t_final=t_final, dt=1e-3, integrator=integrator)
            err = float(np.abs(np.asarray(tr.q) - np.asarray(truth.q)).max())
            status = tr.status_message()
            if status == "ok":
                best = min(best, err)
            rows.append({"bench": "stiff", "mechanism": name, "integrator": integrator, "dt": 1e-3, "t_final": t_final,
                         "reference_dt": ref_dt, "max_abs_theta_err_vs_rk4_reference": err, "status": status})
            print(f"stiff {name:13s} {integrator:20s} dt=1 ms: |Δθ| {err:.2e} rad vs RK4 at {ref_dt * 1e6:g} µs "
                  f"({status})", flush=True)
        goals.check(f"{name} at dt = 1 ms against RK4 at {ref_dt * 1e6:g} µs (best integrator that runs ok)", best, 1e-6,
                    at_most=True, unit=" rad")


def gradient(args, rows, goals):
    """One gradient of a 3-gain loss (Λ, K, ε) over a batch of plants, relative to one forward rollout."""
    import opcount as oc

    B, steps = (8 if args.quick else 256), (100 if args.quick else 500)
    loss, x = oc.three_gain_loss(B, steps, jnp.asarray(spread_masses(jm.mechanism("slider_crank"), B)))
    by_directions = jacobian_by_directions(lambda x: (lambda v: (v, None))(loss(x)))
    variants = {"forward": jax.jit(loss), "forward mode (jacfwd)": jax.jit(jax.jacfwd(loss)),
                "forward mode (a jvp per gain)": jax.jit(lambda x: by_directions(x)[0]),
                "reverse mode": jax.jit(jax.grad(loss)),
                "reverse mode, checkpointed": jax.jit(jax.grad(lambda x: loss(x, checkpoint=True)))}
    compile_s, values = {}, {}
    for k, f in variants.items():
        t0 = time.perf_counter()
        values[k] = np.asarray(f(x))
        compile_s[k] = time.perf_counter() - t0
    g_ref = values["forward mode (jacfwd)"]
    times = interleaved({k: (lambda f=f: f(x)) for k, f in variants.items()}, 3)
    base = times["forward"][0]
    for k, (med, lo, hi) in times.items():
        agree = 0.0 if k == "forward" else float(np.abs(values[k] - g_ref).max() / np.abs(g_ref).max())
        rows.append({"bench": "gradient", "variant": k, "batch": B, "steps": steps, "median_s": med, "min_s": lo,
                     "max_s": hi, "relative_to_forward": med / base, "first_call_s": compile_s[k],
                     "rel_diff_vs_jacfwd": agree})
        print(f"gradient {k:28s}: {med:.3f} s = {med / base:.2f}x forward (first call {compile_s[k]:.1f} s, "
              f"rel. diff vs jacfwd {agree:.1e})", flush=True)
    goals.check(f"forward-mode gradient (the tuner's, a jvp per gain) / forward, B={B}, {steps} steps",
                times["forward mode (a jvp per gain)"][0] / base, 3, at_most=True)
    goals.check(f"reverse-mode checkpointed gradient / forward, B={B}, {steps} steps",
                times["reverse mode, checkpointed"][0] / base, 4, at_most=True)
    tuner_gradient(args, rows)


def tuner_gradient(args, rows):
    """The robust tuner's gradients, in loss evaluations: slider-crank, 4 gains (Λ, K, ε, ᾱ), 16 training plants
    (``jaxmech.paper.robustness_spread``), 1.5 s at 1 ms, the tuner's default loss and surrogate; ``jax.jacfwd``, a
    jvp per gain (what ``tuning.tune`` runs in forward mode) and checkpointed reverse mode."""
    from tuning import DEFAULT_SURROGATE, Objective, make_loss, training_plants
    from tuning import params as gp

    mech = jm.mechanism("slider_crank")
    names = ("Lambda", "K", "eps", "alpha_bar")
    bounds = gp.check(names, None)
    z0 = gp.from_gains(paper.GAINS, names, bounds)
    draws = training_plants(mech, paper.robustness_spread(mech), 4 if args.quick else 16, 0)
    kw = dict(t_final=0.5 if args.quick else 1.5, dt=1e-3, friction=True, surrogate=DEFAULT_SURROGATE, with_status=True)
    objective = Objective.preset("paper", torque_limit=5.3)
    loss, _ = make_loss(mech, objective, paper.reference(mech), names, bounds, paper.GAINS, draws, **kw)
    loss_ck, _ = make_loss(mech, objective, paper.reference(mech), names, bounds, paper.GAINS, draws, checkpoint=True, **kw)
    variants = {"loss": jax.jit(lambda z: loss(z)[0]),
                "jax.jacfwd": jax.jit(lambda z: jax.jacfwd(loss, has_aux=True)(z)[0]),  # loss(z) = (value, status)
                "a jvp per gain (the tuner's forward mode)": jax.jit(lambda z: jacobian_by_directions(loss)(z)[0]),
                "reverse mode, checkpointed": jax.jit(jax.grad(lambda z: loss_ck(z)[0]))}
    first = {}
    for k, f in variants.items():
        t0 = time.perf_counter()
        jax.block_until_ready(f(z0))
        first[k] = time.perf_counter() - t0
    times = interleaved({k: (lambda f=f: f(z0)) for k, f in variants.items()}, 5)
    base = times["loss"][0]
    for k, (med, lo, hi) in times.items():
        rows.append({"bench": "gradient", "variant": f"tuner: {k}", "batch": int(draws["mu"].shape[0]),
                     "steps": round(kw["t_final"] / kw["dt"]), "median_s": med,
                     "min_s": lo, "max_s": hi, "relative_to_forward": med / base, "first_call_s": first[k]})
        print(f"gradient tuner, {k:42s}: {med * 1e3:.1f} ms = {med / base:.2f} loss evaluations "
              f"(first call {first[k]:.1f} s)", flush=True)


def memory(args, rows, goals):
    """XLA's buffer plan (temporaries) for one gradient of a 3-gain loss over a 10,000-step horizon, B = 64."""
    steps, B, dt = (1000 if args.quick else 10_000), 64, 1e-3
    mech = jm.mechanism("slider_crank")
    masses = jnp.asarray(spread_masses(mech, B))
    target = mech.geometry.q_target[0]

    def loss(x, checkpoint=False):
        def one(m2):
            tr = jm.simulate(mech.with_params(m2=m2), jm.Gains(Lambda=x[0], K=x[1], eps=x[2]), paper.reference(mech),
                             mech.geometry.q0, [0.0], steps * dt, dt, save_every=10, controller=mech,
                             checkpoint=checkpoint)
            return jnp.mean(tr.t * (tr.q[:, 0] - target) ** 2)

        return jnp.mean(jax.vmap(one)(masses))

    x = jnp.array([5.0, 20.0, 0.05])
    for label, f in {"forward": loss, "forward mode (jacfwd)": jax.jacfwd(loss), "reverse mode": jax.grad(loss),
                     "reverse mode, checkpointed": jax.grad(lambda x: loss(x, checkpoint=True))}.items():
        mem = jax.jit(f).lower(x).compile().memory_analysis()
        temp = getattr(mem, "temp_size_in_bytes", None) if mem is not None else None
        rows.append({"bench": "memory", "variant": label, "steps": steps, "batch": B, "temp_bytes": temp})
        print(f"memory {label:28s}: {('n/a' if temp is None else f'{temp / 2**20:.1f} MiB')} of temporaries "
              f"({steps} steps, B={B})", flush=True)


def _python(code: str, timeout=3600) -> str:
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout)
    if p.returncode:
        raise RuntimeError(p.stderr[-2000:])
    return p.stdout.strip().splitlines()[-1]


def montecarlo(args, rows, goals):
    """``monte_carlo`` (chunks, checks, statistics) on 1 and 2 devices, in fresh processes, after a warm-up study."""
    n = 256 if args.quick else 10_000
    for nd in (1, 2):
        code = (f"import jax, time, json; jax.config.update('jax_enable_x64', True); "
                f"jax.config.update('jax_num_cpu_devices', {nd}); import jaxmech as jm; from jaxmech import paper;"
                f"m=jm.mechanism('slider_crank'); sp=paper.robustness_spread(m); r=paper.reference(m);"
                f"kw=dict(t_final=2.0, dt=paper.ROBUST_DT['slider_crank'], chunk_size=min({n}, 2048));"
                f"jm.monte_carlo(m,paper.GAINS,r,sp,{n},seed=1,**kw);"
                f"t0=time.perf_counter(); jm.monte_carlo(m,paper.GAINS,r,sp,{n},seed=0,**kw); "
                f"print(json.dumps(time.perf_counter()-t0))")
        seconds = float(_python(code))
        steps = round(2.0 / paper.ROBUST_DT["slider_crank"])
        rows.append({"bench": "montecarlo", "devices": nd, "samples": n, "steps": steps, "seconds": seconds,
                     "sample_steps_per_s": n * steps / seconds})
        print(f"montecarlo {nd} device(s), n={n}: {seconds:.2f} s (compiled), "
              f"{n * steps / seconds / 1e6:.2f} M sample-steps/s", flush=True)


def compile_times(args, rows, goals):
    """Compile of one simulate configuration in a fresh process: cold, then with the persistent cache warm."""
    cache = tempfile.mkdtemp(prefix="jaxmech-bench-cache-")
    code = ("import time, jax; jax.config.update('jax_enable_x64', True);"
            f"jax.config.update('jax_compilation_cache_dir', {cache!r});"
            "jax.config.update('jax_persistent_cache_min_compile_time_secs', 0.0);"
            "import jaxmech as jm; from jaxmech import paper; m=jm.mechanism('slider_crank');"
            "t0=time.perf_counter(); jm.simulate(m, paper.GAINS, paper.reference(m), t_final=2.0, dt=1e-3).q.block_until_ready();"
            "t1=time.perf_counter(); jm.simulate(m, paper.GAINS, jm.setpoint(5.7, 15.0), t_final=2.0, dt=1e-3).q.block_until_ready();"
            "print(t1-t0, time.perf_counter()-t1)")
    for label in ("cold", "cache warm"):
        first, second = (float(x) for x in _python(code, 600).split())
        rows.append({"bench": "compile", "variant": label, "first_call_s": first, "run_s": second,
                     "compile_s": first - second})
        print(f"compile {label:10s}: first call {first:.2f} s, of which compile ~{first - second:.2f} s", flush=True)
    goals.check("compile of one configuration, persistent cache warm", rows[-1]["compile_s"], 1.0, at_most=True, unit=" s")


def horizon(args, rows, goals):
    """B = 1 against the horizon: the fixed cost of a call against the per-step cost."""
    mech = jm.mechanism("slider_crank")
    for steps in ((1000,) if args.quick else (1000, 10_000, 100_000)):
        make = batch_runner(mech, steps, 1e-3, jax.devices()[:1])
        _, med, lo, hi = timed(make(1), 3 if steps <= 10_000 else 1)
        rows.append({"bench": "horizon", "steps": steps, "batch": 1, "median_s": med, "min_s": lo, "max_s": hi,
                     "us_per_step": 1e6 * med / steps})
        print(f"horizon {steps:7d} steps, B=1: {med:.3f} s = {1e6 * med / steps:.2f} µs/step", flush=True)


def end_to_end(args, rows, goals):
    """Whole CLI commands in fresh processes, compilation included, the persistent cache empty."""
    if args.quick:
        print("end_to_end: skipped in --quick")
        return
    commands = {"reproduce": (["reproduce"], 60.0),
                "montecarlo": (["montecarlo", "slider_crank", "--n", "10000"], 10.0),  # the paper's variation by default
                "tune": (["tune", "slider_crank", "--steps", "100"], None)}
    for label, (cmd, target) in commands.items():
        with tempfile.TemporaryDirectory() as tmp:
            env = {**os.environ, "JAXMECH_CACHE_DIR": os.path.join(tmp, "cache")}
            t0 = time.perf_counter()
            p = subprocess.run([sys.executable, "-m", "jaxmech", *cmd, "--out", os.path.join(tmp, "out")],
                               capture_output=True, text=True, env=env, timeout=3600)
            seconds = time.perf_counter() - t0
        if p.returncode:
            raise RuntimeError(f"{' '.join(cmd)} failed: {p.stderr[-1000:]}")
        rows.append({"bench": "end_to_end", "variant": label, "command": "jaxmech " + " ".join(cmd), "seconds": seconds})
        print(f"end_to_end jaxmech {' '.join(cmd):40s}: {seconds:.1f} s", flush=True)
        if target is not None:
            goals.check(f"`jaxmech {' '.join(cmd)}`, cold cache", seconds, target, at_most=True, unit=" s")


BENCHES = {"closed_form": closed_form, "mechanisms": mechanisms, "single": single, "opcount": opcount, "stiff": stiff,
           "gradient": gradient, "memory": memory, "montecarlo": montecarlo, "compile": compile_times,
           "horizon": horizon, "end_to_end": end_to_end}


def environment():
    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    try:
        load = round(os.getloadavg()[0], 2)
    except OSError:
        load = None
    return {"python": platform.python_version(), "jax": jax.__version__, "numpy": np.__version__,
            "scipy": scipy.__version__, "cpu": cpu, "cores": os.cpu_count(), "load_1min_at_end": load,
            "devices": [str(d) for d in jax.devices()]}


def _describe(r) -> tuple[str, str, str]:
    """(configuration, median, throughput or ratio) of one result row, for the markdown table."""
    b = r["bench"]
    if b in ("closed_form", "mechanisms"):
        cfg = r.get("variant") or f"{r['mechanism']} dt={r['dt']:g}"
        return f"{cfg}, B={r['batch']}", f"{r['median_s']:.4f} s", f"{r['sample_steps_per_s'] / 1e6:.2f} M sample-steps/s"
    if b in ("single", "horizon"):
        return r.get("variant", f"{r['steps']} steps, B=1"), f"{r['median_s'] * 1e3:.2f} ms", f"{r['us_per_step']:.2f} µs/step"
    if b == "opcount":
        what = "per sample and step" if "rollout step" in r["mechanism"] else "per right-hand side"
        return r["mechanism"], "", f"{r['total']} operations {what}"
    if b == "stiff":
        return f"{r['mechanism']} {r['integrator']} at 1 ms", "", f"{r['max_abs_theta_err_vs_rk4_reference']:.1e} rad ({r['status']})"
    if b == "gradient":
        return f"{r['variant']}, B={r['batch']}, {r['steps']} steps", f"{r['median_s']:.3f} s", f"{r['relative_to_forward']:.2f}× forward"
    if b == "memory":
        temp = "n/a" if r["temp_bytes"] is None else f"{r['temp_bytes'] / 2**20:.1f} MiB"
        return f"{r['variant']}, {r['steps']} steps, B={r['batch']}", "", f"{temp} of temporaries"
    if b == "montecarlo":
        return f"{r['devices']} device(s), n={r['samples']}", f"{r['seconds']:.2f} s", f"{r['sample_steps_per_s'] / 1e6:.2f} M sample-steps/s"
    if b == "compile":
        return r["variant"], f"{r['first_call_s']:.2f} s first call", f"compile ≈ {r['compile_s']:.2f} s"
    if b == "end_to_end":
        return f"`{r['command']}`", f"{r['seconds']:.1f} s", "whole command, cold cache"
    return "", "", ""


def markdown(rows, goals, env, args):
    lines = [f"# jaxmech benchmarks ({'quick' if args.quick else 'full'}, {datetime.date.today()})", "",
             f"{env['cpu']}, {env['cores']} cores, load {env['load_1min_at_end']}; python {env['python']}, "
             f"jax {env['jax']}, numpy {env['numpy']}, scipy {env['scipy']}. float64 unless marked; medians after "
             "compilation (min–max in the JSON); rows compared with each other were timed interleaved.", "",
             "| section | configuration | median | result |", "|---|---|---|---|"]
    lines += [f"| {r['bench']} | " + " | ".join(_describe(r)) + " |" for r in rows]
    lines += ["", "| goal | measured | target | |", "|---|---:|---:|---|"]
    lines += [f"| {g['goal']} | {g['value']:.4g}{g['unit']} | {'≤' if g['at_most'] else '≥'} {g['target']:g}{g['unit']} | "
              f"{'met' if g['met'] else '**missed**'} |" for g in goals.rows]
    return "\n".join(lines) + "\n"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes (a few minutes); for smoke tests")
    ap.add_argument("--float32", action="store_true", help="also time the closed-form comparison in float32")
    ap.add_argument("--out", default=str(HERE / "results"), help="results folder (default benchmarks/results)")
    ap.add_argument("--only", default=None, help="comma-separated subset of: " + ",".join(BENCHES))
    args = ap.parse_args(argv)
    chosen = args.only.split(",") if args.only else list(BENCHES)
    unknown = [k for k in chosen if k not in BENCHES]
    if unknown:
        ap.error(f"unknown section {unknown[0]!r}; choose from {', '.join(BENCHES)}")
    rows, goals = [], Goals()
    t0 = time.perf_counter()
    for k in chosen:
        BENCHES[k](args, rows, goals)
    env = environment()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    stamp = datetime.datetime.now().strftime("%Y-%m-%dT%H%M%S")
    record = {"quick": args.quick, "sections": chosen, "environment": env, "rows": rows, "goals": goals.rows,
              "seconds": time.perf_counter() - t0}
    (out / f"{stamp}.json").write_text(json.dumps(record, indent=2))
    md = markdown(rows, goals, env, args)
    (out / "latest.md").write_text(md)
    print()
    print(md)
    print(f"wrote {out / (stamp + '.json')} and {out / 'latest.md'} in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
