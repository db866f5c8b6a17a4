"""Fixed-step integrators on the stiff closed loops (issue 12 item 4): ``python benchmarks/stiff_integrators.py``.

For each case (paper gains Λ = 5, K = 20, ε = 0.05, ᾱ = α = 1; set-point θ_target with λ_d = 15,
2 s, the controller knowing the plant) and each integrator at dt = 1, 0.5, 0.2 ms it reports
the largest |θ(t) − θ_ref(t)| over the 1 ms samples against three references: RK4 at 0.1 ms,
RK4 at 0.01 ms, and an adaptive DOP853 (scipy, rtol = atol = 1e-13, checked against Radau),
with the time of the largest error and the largest error after the first 10 ms; the observed
order between successive dt; and the cost of one step in right-hand-side equivalents (XLA's
flop estimate of the fused right-hand side, its fused linearisation and the step's own
arithmetic) and measured time per step relative to RK4 at the same dt (B plants under vmap).

The runs use the closed-loop right-hand side of ``jaxmech.simulate``
(:func:`jaxmech.closed_loop.acceleration` of a ``ClosedLoop``, fused as in ``_rollout``) in a loop whose number of sub-steps per sample is traced, so that
one compilation per (case, integrator) serves every dt.

Writes ``benchmarks/results/stiff_integrators.json``.

``--table`` instead measures what a run costs through :func:`jaxmech.simulate` (the rollout the tools use, its
step check on): for each of the paper's cases (``jaxmech.paper.CASES``: nominal plant, the paper's move, 2 s,
saved every 1 ms) and each integrator and step, the largest error of θ and of λ against RK4 at a fine step,
the change of peak |τ| (as the reproduce report samples it, every 5 ms), the run's status, the CPU time of
one run after compilation (``time.process_time``, best of ``--repeats``, all rows of a case in one process,
one after another) and the speedup against RK4 at the case's converged step (``jaxmech.paper`` before this
benchmark's adoption: 2 µs for the quick-return, 0.1 ms for the toggle); writes
``benchmarks/results/stiff_table.json`` and prints a Markdown table.

``--drawn N`` checks the quick-return's robustness runs (``jaxmech.paper.ROBUST_INTEGRATOR`` at its steps): ``N``
plants drawn as the robustness study draws them (``jaxmech.paper.robustness_spread``, seed 0, 2 s, the nominal
controller) through :func:`jaxmech.monte_carlo` with ``exprb43_sat`` at 1, 0.25 and 0.1 ms and RK4 at 1 µs, each
against RK4 at 0.5 µs: the largest and the median over the draws of max |Δθ| (the study's decimated θ(t)), the
largest relative change of the peak |τ| and of the overshoot, and each study's wall time (its compilation
included); writes ``benchmarks/results/stiff_drawn.json``.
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

import jaxmech as jm  # noqa: E402
from jaxmech import integrators  # noqa: E402
from jaxmech._scalarize import scalarize  # noqa: E402
from jaxmech.closed_loop import ClosedLoop, acceleration  # noqa: E402

HERE = Path(__file__).resolve().parent
GAINS = jm.Gains(Lambda=5.0, K=20.0, eps=0.05, alpha_bar=1.0, alpha=1.0)
CASES = {
    "toggle": ("toggle", None),
    "toggle_friction": ("toggle", jm.Loads(coulomb=np.array([0.3, 0.0]))),
    "quick_return": ("quick_return", None),
    "slider_crank": ("slider_crank", None),
}
T_FINAL, SAMPLE = 2.0, 1e-3
N_SAMPLES = round(T_FINAL / SAMPLE)


def setup(case):
    name, loads = CASES[case]
    mech = jm.mechanism(name)
    ref = jm.setpoint(mech.geometry.q_target[0], 15.0)
    return mech, ref, jnp.asarray(mech.geometry.q0, float), loads


def closed_loop(case):
    """The fused right-hand side ``f(plant, t, q, q̇)`` and its fused linearisation, as the rollout builds them
    (``plant``: a :class:`jaxmech.Mechanism`, the controller knowing it)."""
    _, ref, _, loads = setup(case)

    def raw(plant, t, q, v):
        return acceleration(ClosedLoop(plant, None, GAINS, ref, loads), t, q, v)

    rhs = scalarize(raw)
    lin = scalarize(lambda p, t, q, v: integrators.jacobian(lambda a, b, c: raw(p, a, b, c), t, q, v))
    return raw, rhs, lin


def rhs_for(method, rhs, lin, p):
    f = lambda t, q, v: rhs(p, t, q, v)  # noqa: E731
    if method in integrators.IMPLICIT:
        return integrators.RHS(f, lambda t, q, v: lin(p, t, q, v))
    return f


def trajectory_runner(case, method):
    """``run(dt, substeps) -> θ at t = 0, 1 ms, …, 2 s`` (``substeps·dt = 1 ms``), compiled once for all dt."""
    mech, _, q0, _ = setup(case)
    _, rhs, lin = closed_loop(case)
    step = integrators.INTEGRATORS[method]
    f = rhs_for(method, rhs, lin, mech)

    @jax.jit
    def run(dt, substeps):
        def sample(carry, i):
            def sub(j, c):
                x, k = c
                return step(f, k * dt, x, dt), k + 1.0

            carry = jax.lax.fori_loop(0, substeps, sub, carry)
            return carry, carry[0][0][0]

        init = ((q0, jnp.zeros_like(q0)), jnp.zeros((), q0.dtype))
        _, th = jax.lax.scan(sample, init, jnp.arange(N_SAMPLES))
        return jnp.concatenate([q0, th])

    return run


def dop853_truth(case):
    """Adaptive DOP853 (rtol = atol = 1e-13) and Radau (1e-12) on the same right-hand side, at the 1 ms samples."""
    from scipy.integrate import solve_ivp

    mech, _, q0, _ = setup(case)
    raw, rhs, _ = closed_loop(case)
    p = mech
    F = jax.jit(lambda t, y: jnp.concatenate([y[1:], rhs(p, t, y[:1], y[1:])]))
    Jac = jax.jit(jax.jacfwd(lambda t, y: jnp.concatenate([y[1:], raw(p, t, y[:1], y[1:])]), argnums=1))
    t_eval = np.arange(N_SAMPLES + 1) * SAMPLE
    t_eval[-1] = T_FINAL
    y0 = np.array([float(q0[0]), 0.0])
    out = {}
    for method, tol, extra in (("DOP853", 1e-13, {}), ("Radau", 1e-12, {"jac": lambda t, y: np.asarray(Jac(t, jnp.asarray(y)))})):
        sol = solve_ivp(lambda t, y: np.asarray(F(t, jnp.asarray(y))), (0.0, T_FINAL), y0, method=method, t_eval=t_eval,
                        rtol=tol, atol=tol, **extra)
        assert sol.status == 0, sol.message
        out[method] = sol.y[0]
    return out["DOP853"], float(np.abs(out["DOP853"] - out["Radau"]).max())


def flops(fn, *args):
    cost = jax.jit(fn).lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, list) else cost
    return float(cost.get("flops", float("nan")))


def step_cost(case, methods):
    """One step in right-hand-side equivalents: evaluations of f, plus the fused linearisation (value and
    Jacobian, XLA's flop estimate relative to one fused right-hand side) for the implicit methods, whose
    first evaluation it replaces.  The steps' own arithmetic (a few hundred flops) is left out."""
    mech, _, q0, _ = setup(case)
    _, rhs, lin = closed_loop(case)
    args = (mech, 0.0, q0, jnp.zeros_like(q0))
    f_rhs, f_lin = flops(rhs, *args), flops(lin, *args)
    out = {"rhs_flops": f_rhs, "linearization_rhs": f_lin / f_rhs}
    for m in methods:
        implicit = m in integrators.IMPLICIT
        out[m] = {"rhs_equivalents": integrators.EVALUATIONS[m] - implicit + implicit * f_lin / f_rhs}
    return out


def time_ratio(case, methods, batch, steps=400, repeats=7):
    """Median time of ``steps`` steps of ``batch`` plants (mB varied) per method, relative to the first (same dt = 1 ms)."""
    mech, _, q0, _ = setup(case)
    _, rhs, lin = closed_loop(case)
    heavy = mech.geometry.masses[-1]  # the last body's mass varied ±10 %
    masses = mech.params[heavy] * jnp.linspace(0.9, 1.1, batch)
    fns = {}
    for m in methods:
        step = integrators.INTEGRATORS[m]

        def one(mB, step=step, m=m, heavy=heavy):
            f = rhs_for(m, rhs, lin, mech.with_params(**{heavy: mB}))
            body = lambda x, k: (step(f, k * 1e-3, x, 1e-3), None)  # noqa: E731
            x, _ = jax.lax.scan(body, (q0, jnp.zeros_like(q0)), jnp.arange(steps, dtype=q0.dtype))
            return x[0]

        fns[m] = jax.jit(jax.vmap(one))
        t0 = time.perf_counter()
        fns[m](masses).block_until_ready()
        print(f"    compiled {case} {m} (B={batch}) in {time.perf_counter() - t0:.0f} s", flush=True)
    times = {m: [] for m in methods}
    for _ in range(repeats):
        for m in methods:
            t0 = time.perf_counter()
            fns[m](masses).block_until_ready()
            times[m].append(time.perf_counter() - t0)
    base = np.median(times[methods[0]])
    return {m: {"ratio": float(np.median(times[m]) / base), "min": float(np.min(times[m]) / base),
                "max": float(np.max(times[m]) / base), "ns_per_sample_step": float(np.median(times[m]) / (batch * steps) * 1e9)}
            for m in methods}


TABLE = {  # case: (reference step, RK4's converged step, [(integrator, dt), ...])
    "quick_return": (5e-7, 2e-6, [("rk4", 2e-6), ("rk4", 1e-6), ("exprb43", 1e-3), ("exprb43", 1e-4), ("exprb43", 1e-5),
                                  ("rodas4", 1e-4), ("rodas4", 1e-5), ("exprb43_sat", 1e-3), ("exprb43_sat", 5e-4),
                                  ("exprb43_sat", 2.5e-4), ("exprb43_sat", 1e-4), ("exprb43_sat", 1e-5)]),
    "toggle": (1e-5, 1e-4, [("rk4", 1e-4), ("rk4", 2e-4), ("exprb43", 1e-3), ("rodas4", 1e-3), ("exprb43_sat", 1e-3),
                            ("exprb43_sat", 5e-4), ("exprb43_sat", 2.5e-4)]),
    "toggle_friction": (1e-5, 1e-4, [("rk4", 1e-4), ("rk4", 2e-4), ("exprb43", 1e-3), ("exprb43_sat", 1e-3),
                                     ("exprb43_sat", 5e-4), ("exprb43_sat", 2e-4)]),
}


def table(cases, repeats, out):
    """The accuracy and CPU time per run of each (integrator, dt) through ``jaxmech.simulate`` (see the module docstring)."""
    from jaxmech import paper
    from jaxmech.metrics import summary

    by_key = {c.key: c for c in paper.CASES}
    results = {"sample": SAMPLE, "t_final": paper.T_FINAL, "cases": {}}
    lines = ["| case | integrator | dt [s] | max abs dθ [rad] | max abs dλ [N] | Δ peak abs τ [N·m] | status | CPU per run [s] | speedup vs RK4 at its converged step |",
             "|---|---|---:|---:|---:|---:|---|---:|---:|"]
    for key in cases:
        case = by_key[key]
        ref_dt, rk4_dt, rows = TABLE[key]
        mech = jm.mechanism(case.mechanism)
        loads = jm.Loads(coulomb=np.array([paper.TOGGLE_FRICTION, 0.0])) if case.friction else None

        def run(integrator, dt, k):
            tr = jm.simulate(mech, case.gains, paper.reference(mech), t_final=paper.T_FINAL, dt=dt, save_every=k,
                             integrator=integrator, loads=loads)
            tr.q.block_until_ready()
            return tr

        def sampled(integrator, dt):
            return run(integrator, dt, round(SAMPLE / dt)), run(integrator, dt, round(paper.SAVE_DT / dt))

        ref, ref_5ms = sampled("rk4", ref_dt)
        peak_ref = float(summary(ref_5ms)["peak_torque"])
        out_rows = []
        for integrator, dt in rows:
            tr, tr_5ms = sampled(integrator, dt)
            k = round(SAMPLE / dt)
            times = []
            for _ in range(repeats):
                t0 = time.process_time()
                run(integrator, dt, k)
                times.append(time.process_time() - t0)
            row = {"integrator": integrator, "dt": dt, "status": tr.status_message(),
                   "theta_err": float(np.abs(np.asarray(tr.q) - np.asarray(ref.q)).max()),
                   "lambda_err": float(np.abs(np.asarray(tr.lam) - np.asarray(ref.lam)).max()),
                   "peak_torque_change": float(summary(tr_5ms)["peak_torque"]) - peak_ref,
                   "cpu_s": float(min(times))}
            out_rows.append(row)
            print(f"  {key} {integrator} dt={dt:g}: dθ {row['theta_err']:.2e} dλ {row['lambda_err']:.2e} "
                  f"Δpeak τ {row['peak_torque_change']:.1e} cpu {row['cpu_s']:.4f} s ({row['status'][:40]})", flush=True)
        base = next(r["cpu_s"] for r in out_rows if r["integrator"] == "rk4" and r["dt"] == rk4_dt)
        for r in out_rows:
            r["speedup_vs_rk4_converged"] = base / r["cpu_s"]
            status = "ok" if r["status"] == "ok" else r["status"].split(" at ")[0]
            lines.append(f"| {key} | {r['integrator']} | {r['dt']:g} | {r['theta_err']:.1e} | {r['lambda_err']:.1e} | "
                         f"{r['peak_torque_change']:.1e} | {status} | {r['cpu_s']:.3g} | {r['speedup_vs_rk4_converged']:.3g} |")
        results["cases"][key] = {"reference": f"rk4 at {ref_dt:g} s", "rk4_converged_dt": rk4_dt, "rows": out_rows}
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(results, indent=1))
    print("\n".join(lines))
    return results


DRAWN = (("exprb43_sat", 1e-3), ("exprb43_sat", 2.5e-4), ("exprb43_sat", 1e-4), ("rk4", 1e-6))


def drawn(n, out):
    """The quick-return's drawn plants with each of :data:`DRAWN` against RK4 at 0.5 µs (the module docstring)."""
    from jaxmech import paper

    mech = jm.mechanism("quick_return")
    ref = paper.reference(mech)

    def study(integrator, dt):
        t0 = time.perf_counter()
        res = jm.monte_carlo(mech, paper.GAINS, ref, paper.robustness_spread(mech), n, dt=dt, integrator=integrator,
                             step_check=0)
        return res, time.perf_counter() - t0

    truth, truth_s = study("rk4", 5e-7)
    rows = []
    for integrator, dt in DRAWN:
        res, seconds = study(integrator, dt)
        d = np.abs(res.theta - truth.theta).max(axis=1)
        rel = {k: float(np.nanmax(np.abs(res.metrics[k] - truth.metrics[k]) / np.maximum(np.abs(truth.metrics[k]), 1e-12)))
               for k in ("peak_torque", "overshoot")}
        rows.append({"integrator": integrator, "dt": dt, "max_dtheta": float(d.max()), "median_dtheta": float(np.median(d)),
                     "worst_draw": int(d.argmax()), "ok": int(res.ok.sum()), "max_rel_change": rel, "seconds": seconds})
        print(f"  {integrator:12s} dt={dt:g}: max |Δθ| {d.max():.2e} (draw {int(d.argmax())}), median {np.median(d):.2e}; "
              f"peak |τ| {rel['peak_torque']:.1e}, overshoot {rel['overshoot']:.1e} (relative); {res.ok.sum()}/{n} ok; "
              f"{seconds:.1f} s", flush=True)
    Path(out).write_text(json.dumps({"draws": n, "seed": 0, "reference": {"integrator": "rk4", "dt": 5e-7,
                                                                          "seconds": truth_s}, "rows": rows}, indent=1))
    print(f"wrote {out}")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--table", action="store_true", help="accuracy and CPU time per run through jaxmech.simulate")
    ap.add_argument("--table-cases", default=",".join(TABLE))
    ap.add_argument("--drawn", type=int, default=0, metavar="N",
                    help="check the quick-return's robustness runs on N drawn plants instead (writes stiff_drawn.json)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--cases", default=",".join(CASES))
    ap.add_argument("--methods", default="rk4,exprb43,exprb32,rodas4,rodas3")
    ap.add_argument("--dts", default="1e-3,5e-4,2e-4")
    ap.add_argument("--batch", type=int, default=256, help="plants per timing batch (0: skip timing)")
    ap.add_argument("--out", default=str(HERE / "results" / "stiff_integrators.json"))
    args = ap.parse_args(argv)
    if args.drawn:
        drawn(args.drawn, HERE / "results" / "stiff_drawn.json")
        return 0
    if args.table:
        out = args.out if args.out != str(HERE / "results" / "stiff_integrators.json") else str(HERE / "results" / "stiff_table.json")
        table(args.table_cases.split(","), args.repeats, out)
        return 0
    methods, dts = args.methods.split(","), [float(x) for x in args.dts.split(",")]
    results = {"gains": "Lambda=5, K=20, eps=0.05, alpha_bar=alpha=1", "t_final": T_FINAL, "sample": SAMPLE, "cases": {}}
    for case in args.cases.split(","):
        print(f"== {case}", flush=True)
        t0 = time.perf_counter()
        truth, dop_radau = dop853_truth(case)
        print(f"  DOP853 reference in {time.perf_counter() - t0:.0f} s; |DOP853 − Radau| = {dop_radau:.2e}", flush=True)
        rk4 = trajectory_runner(case, "rk4")
        ref_1e4 = np.asarray(rk4(1e-4, 10))
        ref_1e5 = np.asarray(rk4(1e-5, 100))
        res = {"dop853_vs_radau": dop_radau,
               "rk4_1e-4_vs_dop853": float(np.abs(ref_1e4 - truth).max()),
               "rk4_1e-5_vs_dop853": float(np.abs(ref_1e5 - truth).max()), "runs": {}}
        print(f"  RK4 0.1 ms vs DOP853 {res['rk4_1e-4_vs_dop853']:.2e}; RK4 0.01 ms vs DOP853 {res['rk4_1e-5_vs_dop853']:.2e}")
        t = np.arange(N_SAMPLES + 1) * SAMPLE
        for m in methods:
            run = rk4 if m == "rk4" else trajectory_runner(case, m)
            rows = []
            for dt in dts:
                th = np.asarray(run(dt, round(SAMPLE / dt)))
                e = {name: np.abs(th - r) for name, r in (("rk4_1e-4", ref_1e4), ("rk4_1e-5", ref_1e5), ("dop853", truth))}
                row = {"dt": dt, "finite": bool(np.all(np.isfinite(th))),
                       **{f"max_vs_{k}": float(np.nanmax(v)) for k, v in e.items()},
                       "t_of_max_vs_dop853": float(t[np.nanargmax(e["dop853"])]),
                       "max_after_10ms_vs_dop853": float(np.nanmax(e["dop853"][10:])),
                       "final_vs_dop853": float(e["dop853"][-1])}
                rows.append(row)
                print(f"  {m:8s} dt={dt:g}: max|Δθ| vs RK4 0.1 ms {row['max_vs_rk4_1e-4']:.2e}, vs RK4 0.01 ms "
                      f"{row['max_vs_rk4_1e-5']:.2e}, vs DOP853 {row['max_vs_dop853']:.2e} (at t = {row['t_of_max_vs_dop853']:.3f} s;"
                      f" after 10 ms {row['max_after_10ms_vs_dop853']:.2e})", flush=True)
            for a, b in zip(rows, rows[1:]):
                b["order_vs_previous_dt"] = float(np.log(a["max_vs_dop853"] / b["max_vs_dop853"]) / np.log(a["dt"] / b["dt"]))
            res["runs"][m] = rows
        res["cost"] = step_cost(case, methods)
        print("  cost in RHS equivalents:", {m: round(res["cost"][m]["rhs_equivalents"], 2) for m in methods},
              f"(fused linearisation = {res['cost']['linearization_rhs']:.2f} RHS)", flush=True)
        if args.batch:
            res["time"] = time_ratio(case, methods, args.batch)
            print("  time per step relative to rk4:", {m: round(v["ratio"], 2) for m, v in res["time"].items()}, flush=True)
        results["cases"][case] = res
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        Path(args.out).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
