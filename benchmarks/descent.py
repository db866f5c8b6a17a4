"""Does the exact gradient point downhill?  The tuning-loss study behind the tuner's default surrogate.

    python benchmarks/descent.py [--variants sat,sat_rfloor,...] [--steps 40] [--probe-every 4] [--out DIR]

The problem is the 5-value robust slider-crank run that failed before (``jaxmech tune
slider_crank --robust --tune Lambda,K,eps,alpha_bar,move_time``: 16 plants, masses ±20 %,
μ ∈ [0, 0.5], the paper objective with the paper gains' peak torque as the limit, Adam lr 0.05
after clipping to norm 1).  For each variant (a :class:`tuning.surrogate.Surrogate` and an
objective) it

1. tunes with :func:`tuning.tune` for ``--steps`` steps (forward-mode gradients);
2. at every ``--probe-every``-th iterate ``z`` takes the exact gradient ``g`` of the loss the
   tuner sees and evaluates that loss at ``z − h g/|g|`` for ``h`` = 1e-6 … 0.1 (and the real
   law's loss, ``sat`` at the same gains, along the same direction): a probe "falls" where
   ``L(z − h ĝ) < L(z)``;
3. validates the best iterate with the real law (``sat``, the ε the surrogate used, floor
   included) on 64 held-out plants (seed 1): p95 settling into the 2 % band around θ_d and
   around the final value, p95 peak |τ|, and ``max r_sw dt`` on the nominal plant
   (:func:`tuning.surrogate.max_layer_rate`);
4. records the real law's training loss at the surrogate's optimum (the gap between the
   surrogate and the real loss).

Writes ``DIR/<variant>.json`` and prints one table row per variant.  Slow: each variant is
about 40 × 96 rollouts for tuning and ``steps/probe_every`` × 192 for the probes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import jaxmech as jm  # noqa: E402
from jaxmech import paper  # noqa: E402
from tuning import Objective, default_optimizer, make_loss, training_plants, tune, validate  # noqa: E402
from tuning import params as gp  # noqa: E402
from tuning.surrogate import Surrogate, layer_floor, max_layer_rate  # noqa: E402

SIZES = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2, 1e-1)
NAMES = ("Lambda", "K", "eps", "alpha_bar", "move_time")
PAPER = paper.GAINS
ITSE = {"itse": 1.0, "overshoot": 50.0, "force_error": 0.1, "torque_limit": 1.0}


def variants(rho):
    """name -> (surrogate, objective weights or None for the paper objective)."""
    return {
        "sat": (Surrogate(), None),
        "tanh": (Surrogate(switching="tanh"), None),
        "sat_floor": (Surrogate(eps_floor=rho), None),
        "tanh_floor": (Surrogate(switching="tanh", eps_floor=rho), None),
        "tanh_widen": (Surrogate(switching="tanh", widen=8.0, widen_steps=30), None),
        "tanh_floor_widen": (Surrogate(switching="tanh", eps_floor=rho, widen=8.0, widen_steps=30), None),
        "tanh_smooth": (Surrogate(switching="tanh", smoothing=0.05, samples=4), None),
        "tanh_floor_itse": (Surrogate(switching="tanh", eps_floor=rho), ITSE),
        "sat_itse": (Surrogate(), ITSE),
        "softsat": (Surrogate(switching="softsat"), None),
        "softsat_floor": (Surrogate(switching="softsat", eps_floor=rho), None),
        "softsat_itse": (Surrogate(switching="softsat"), ITSE),
        "softsat_floor_itse": (Surrogate(switching="softsat", eps_floor=rho), ITSE),
        "softsat_floor_widen": (Surrogate(switching="softsat", eps_floor=rho, widen=8.0, widen_steps=30), None),
        "softsat_smooth": (Surrogate(switching="softsat", smoothing=0.05, samples=4), None),
        "sat_rfloor": (Surrogate(floor_reference=True), None),
        "tanh_rfloor": (Surrogate(switching="tanh", floor_reference=True), None),
        "softsat_rfloor": (Surrogate(switching="softsat", floor_reference=True), None),
        "softsat_rfloor_itse": (Surrogate(switching="softsat", floor_reference=True), ITSE),
        "sat_rfloor_itse": (Surrogate(floor_reference=True), ITSE),
        "softsat_rfloor_widen": (Surrogate(switching="softsat", floor_reference=True, widen=8.0, widen_steps=30), None),
    }


def setting(mech_name="slider_crank"):
    mech = jm.mechanism(mech_name)
    dt = paper.RK4_DT[mech_name]
    ref = paper.reference(mech)
    nominal = jm.simulate(mech, PAPER, ref, t_final=2.0, dt=dt, save_every=jm.save_stride(2.0, dt, paper.SAVE_DT))
    limit = float(jm.metrics.peak_torque(nominal))
    return mech, ref, dt, limit, paper.robustness_spread(mech)


def run(name, surrogate, weights, args, mech, ref, dt, limit, spread, out):
    objective = Objective(weights=dict(weights), torque_limit=limit) if weights else Objective.preset("paper", torque_limit=limit)
    bounds = gp.check(NAMES, None)
    t0 = time.perf_counter()
    result = tune(mech, objective, ref, names=NAMES, steps=args.steps, optimizer=default_optimizer(0.05, 1.0),
                  spread=spread, batch=16, t_final=2.0, dt=dt, progress=_print if args.progress else None,
                  surrogate=surrogate)
    tune_s = time.perf_counter() - t0
    draws = training_plants(mech, spread, 16, 0)
    common = dict(t_final=2.0, dt=dt, friction=True)
    seen, _ = make_loss(mech, objective, ref, NAMES, bounds, PAPER, draws, surrogate=surrogate, **common)
    real, _ = make_loss(mech, objective, ref, NAMES, bounds, PAPER, draws, surrogate=surrogate.real(), **common)
    paper_real, _ = make_loss(mech, Objective.preset("paper", torque_limit=limit), ref, NAMES, bounds, PAPER, draws,
                              surrogate=surrogate.real(), **common)

    def value_and_grad(z, w):  # forward mode, value from the same pass (as tune does)
        g, v = jax.jacfwd(lambda z: (lambda v: (v, v))(seen(z, w)), has_aux=True)(z)
        return v, g

    vg = jax.jit(value_and_grad)
    seen_line = jax.jit(jax.vmap(seen, in_axes=(0, None)))
    real_one = jax.jit(real)
    real_line = jax.jit(jax.vmap(real))
    sizes = jnp.asarray(SIZES)
    probes = []
    for h in result.history[:: args.probe_every]:
        g0 = h["gains"]
        z = gp.from_gains(jm.Gains(**{k: g0[k] for k in NAMES if k != "move_time"}), NAMES, bounds, g0["move_time"])
        w = h.get("widen")
        w = None if w is None else jnp.asarray(w)
        v, g = vg(z, w)
        d = -g / jnp.linalg.norm(g)
        zs = z[None, :] + sizes[:, None] * d[None, :]
        along = np.asarray(seen_line(zs, w))
        r0 = float(real_one(z))
        r_along = np.asarray(real_line(zs))
        probes.append({"step": h["step"], "loss": float(v), "grad_norm": float(jnp.linalg.norm(g)),
                       "along": along.tolist(), "real_loss": r0, "real_along": r_along.tolist()})
    fell = np.array([[a < p["loss"] for a in p["along"]] for p in probes])
    real_fell = np.array([[a < p["real_loss"] for a in p["real_along"]] for p in probes])
    steps_fell = [x["fell"] for x in result.history if "fell" in x]
    q0 = jnp.atleast_1d(jnp.asarray(mech.geometry.q0, float))
    best_z = jnp.asarray(result.z)
    runs = validate.held_out(mech, {"paper gains": PAPER, "tuned": (result.gains, result.reference)}, spread, ref,
                             n=64, seed=1, t_final=2.0, dt=dt)
    table = validate.compare(runs)
    record = {
        "variant": name, "surrogate": surrogate.__dict__, "objective": objective.weights, "steps": args.steps,
        "tune_s": tune_s, "best_step": result.best_step, "best_loss_seen": min(x["loss"] for x in result.history),
        "real_loss_at_best": float(real_one(best_z)), "paper_real_loss_at_best": float(jax.jit(paper_real)(best_z)), "steps_fell": int(sum(steps_fell)), "steps_compared": len(steps_fell),
        "probe_fell_fraction": fell.mean(axis=0).tolist(), "probe_real_fell_fraction": real_fell.mean(axis=0).tolist(),
        "sizes": list(SIZES), "probes": probes, "max_grad_norm": max(x["grad_norm"] for x in result.history),
        "gains": {k: float(getattr(result.gains, k)) for k in ("Lambda", "K", "eps", "alpha_bar")},
        "move_time": float(result.reference.duration), "held_out": table,
        "max_layer_rate_dt": max_layer_rate(mech, result.gains, result.reference, q0, dt, 2.0),
        "history": result.history,
    }
    if args.refine:
        # how far is the surrogate's optimum from the real law's?  Nelder-Mead on the real loss from it
        from tuning import compare

        refined = compare.nelder_mead(lambda z: float(real_one(jnp.asarray(z))), np.asarray(best_z), args.refine,
                                      step=0.1, per_eval=16)
        record["refined"] = {"evaluations": args.refine, "real_loss": refined.best,
                             "z_distance": float(np.linalg.norm(refined.best_z - np.asarray(best_z))),
                             "z_distance_inf": float(np.max(np.abs(refined.best_z - np.asarray(best_z))))}
        print(f"  {name}: real loss at the surrogate's optimum {record['real_loss_at_best']:.4g}; Nelder-Mead on the real "
              f"loss from there, {args.refine} evaluations: {refined.best:.4g}, |Δz| = {record['refined']['z_distance']:.3g}",
              flush=True)
    (out / f"{name}.json").write_text(json.dumps(record, indent=1, default=float))
    t = table["tuned"]
    print(f"| {name} | {record['steps_fell']}/{record['steps_compared']} | "
          + " ".join(f"{x:.2f}" for x in record["probe_fell_fraction"]) + " | "
          + " ".join(f"{x:.2f}" for x in record["probe_real_fell_fraction"]) + f" | {record['max_grad_norm']:.3g} | "
          f"{record['best_loss_seen']:.4g} (step {record['best_step']}) | {record['real_loss_at_best']:.4g} | "
          f"{record['paper_real_loss_at_best']:.4g} | "
          f"{t['p95_settling_time_2pct']:.3f} / {t['p95_settling_time_2pct_final']:.3f} s | {t['p95_peak_torque']:.3f} | "
          f"{record['max_layer_rate_dt']:.2f} | {tune_s:.0f} s |", flush=True)
    return record


def _print(record):
    print(f"step {record['step'] + 1}/{record['steps']} loss {record['loss']:.6g} |grad| {record['grad_norm']:.3g}"
          + (f" fell {100 * record['fell_fraction']:.0f} %" if "fell_fraction" in record else ""), file=sys.stderr, flush=True)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--variants", default="sat,sat_rfloor", help="default: before (the law as it is) and the tuner's default")
    p.add_argument("--steps", type=int, default=40)
    p.add_argument("--probe-every", type=int, default=4)
    p.add_argument("--kappa", type=float, default=1.0, help="the floor keeps r_sw dt <= kappa at the initial gains")
    p.add_argument("--rho", type=float, default=None, help="the floor rho = eps/alpha_bar (default: from --kappa)")
    p.add_argument("--progress", action="store_true")
    p.add_argument("--refine", type=int, default=0,
                   help="then Nelder-Mead on the real loss from the surrogate's optimum, this many evaluations (default 0)")
    p.add_argument("--out", default=str(ROOT / "out" / "descent"))
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    mech, ref, dt, limit, spread = setting()
    q0 = mech.geometry.q0
    start_ref = jm.quintic(q0, ref.q_end, gp.MOVE_TIME_INIT, 15.0)
    rho = args.rho if args.rho is not None else layer_floor(mech, PAPER, start_ref, q0, dt, 2.0, kappa=args.kappa)
    print(f"slider-crank, dt = {dt:g} s, torque limit {limit:.4g} N·m, floor rho = eps/alpha_bar >= {rho:.4g}")
    print("| variant | steps whose loss fell | probes fell along −g (h = " + ", ".join(f"{h:g}" for h in SIZES)
          + ") | real law's loss fell along the same −g | max \\|g\\| | best tuning loss | real loss there | paper objective, real law | "
            "held-out p95 settling (θ_d / final) | p95 peak \\|τ\\| | max r_sw dt | tune time |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    table = variants(rho)
    for name in args.variants.split(","):
        surrogate, weights = table[name]
        run(name, surrogate, weights, args, mech, ref, dt, limit, spread, out)


if __name__ == "__main__":
    main()
