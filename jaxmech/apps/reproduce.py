"""Reproduction of the paper's simulations (Figures 5-11) and a report of which claims hold.

``jaxmech reproduce --out DIR`` runs the cases below, writes the paper's panels as PNG
files, ``metrics.json`` and ``report.md``.  Every number in the report is computed here
from the trajectories; the criteria for "holds" are stated next to each claim.

The cases, gains and steps are :mod:`jaxmech.paper`'s; the reasons for the choices the
paper leaves open are in :data:`CHOICES` (and ``docs/parameters.md``).
"""

from __future__ import annotations

import functools
import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from tuning import Objective, lbfgs_optimizer, tune
from tuning.params import describe_at_bounds

from .. import convergence, metrics, paper
from ..control import GAIN_NAMES, Gains
from ..dynamics import multipliers
from .._background import in_background, serialized
from ..io import ensure_writable_dir, write_json, write_text
from ..mechanisms import PAPER_MECHANISMS, mechanism
from ..montecarlo import STEP_CHECK_SAMPLES, monte_carlo
from ..paper import CASES, LAMBDA_D, SAVE_DT, T_FINAL
from ..reference import quintic, spline
from ..simulate import quick_compiler_options, save_stride, short_run_compiler_options, simulate
from ..terms import model_terms
from .animate import animate
from .plotting import panel_figure

CHOICES = {
    "K": f"K = {paper.GAINS.K:g}: the force error is exactly (I+K)⁻¹λ_m (docs/theory.md, \"The exact force loop\"), so "
         "K = 20 cuts the multiplier that the motion alone would produce by 21×; larger K shrinks it further at no cost "
         "to the motion.",
    "eps": f"ε = {paper.GAINS.eps:g} (units of s1ᵀLᵀY1, Eq. 25), the same for all three: thin enough that the switching "
           f"term acts over most of the transient, thick enough for a smooth τ.  A thinner layer ε = {paper.EPS_THIN:g} "
           "is shown for the slider-crank, where gravity is left uncompensated inside the layer.",
    "dt": (f"Steps the step check accepts and that are converged (docs/parameters.md, docs/integrators.md): RK4 at "
           f"{paper.DT['slider_crank'] * 1e3:g} ms for the slider-crank ({paper.THIN_LAYER_DT * 1e3:g} ms for its thin "
           f"layer, whose mode at ε = {paper.EPS_THIN:g} is beyond RK4 at 1 ms), RK4 at {paper.DT['toggle'] * 1e3:g} ms for "
           f"the toggle (its sliding mode decays at ~4000 1/s) and {paper.INTEGRATOR['quick_return']} at "
           f"{paper.DT['quick_return'] * 1e3:g} ms for the quick-return (its boundary layer's mode reaches 1.35e6 1/s: "
           "RK4 is stable only to 2.06 µs; the exponential step, split where σ/ε crosses the layer's edge, is within "
           "7e-9 rad of RK4 at 0.5 µs).  The robustness and tuning runs take the steps and integrators of "
           "jaxmech.paper.ROBUST_DT and ROBUST_INTEGRATOR (the quick-return's the same as its case's)."),
    "friction": f"Toggle friction case: Coulomb μ = {paper.TOGGLE_FRICTION:g} on slider B (the paper's F_B), with the "
                "normal force taken from the guide reaction of the constraint solution; the controller does not know it.",
}


def _force_error_check(mech, traj, K):
    """Largest deviation of λ − λ_d from (I+K)⁻¹λ_m over the run, λ_m recomputed from U_m (docs/theory.md)."""
    return _force_error_program()(mech, traj, K)


@functools.cache
def _force_error_program():  # 401 samples, short beside their compilation
    return jax.jit(_force_error, compiler_options=quick_compiler_options())


def _force_error(mech, traj, K):
    def one(q, qd, U, lam_c, lam, lam_d):
        Phi = model_terms(mech, q, qd).Phi_Q
        lam_m = multipliers(mech, q, qd, U - Phi.T @ lam_c)
        return jnp.max(jnp.abs(lam - lam_d - lam_m / (1.0 + K)))

    return jnp.max(jax.vmap(one)(traj.q, traj.qd, traj.U, traj.lam_c, traj.lam, traj.lam_d))


def _figures(out: Path, runs: dict) -> list[str]:
    sc, sc_thin = runs["slider_crank"][2], runs["slider_crank_thin_layer"][2]
    qr, tg, tgf = runs["quick_return"][2], runs["toggle"][2], runs["toggle_friction"][2]
    eps, thin = paper.GAINS.eps, paper.EPS_THIN
    lab = [(f"ε = {eps:g}", sc), (f"ε = {thin:g}", sc_thin)]
    tog = [("nominal", tg), (f"friction μ = {paper.TOGGLE_FRICTION:g}", tgf)]
    figs = [
        ("fig05_slider_crank.png", "Fig. 5 — slider-crank: θ, x_B (Eq. 29, without the offset lp), τ, s1",
         ["theta", "xB", "tau", "s1"], lab, {"theta": 5.76}),
        ("fig06_slider_crank.png", "Fig. 6 — slider-crank: λ_c, λ, f1, f2", ["lam_c", "lam", "f1", "f2"], lab,
         {"lam": LAMBDA_D}),
        ("fig07_quick_return.png", "Fig. 7 — quick-return: θ, x_C, τ, s1", ["theta", "xC", "tau", "s1"],
         [(f"ε = {eps:g}", qr)], {"theta": 4.712}),
        ("fig08_quick_return.png", "Fig. 8 — quick-return: λ_c, f1, f2, f3", ["lam_c", "f1", "f2", "f3"],
         [(f"ε = {eps:g}", qr)], {}),
        ("fig09_toggle.png", "Fig. 9 — toggle: θ1, θ2, θ5", ["theta1", "theta2", "theta5"], tog, {"theta1": 5.76}),
        ("fig10_toggle.png", "Fig. 10 — toggle: x_B, x_C, τ, s1", ["xB", "xC", "tau", "s1"], tog, {}),
        ("fig11_toggle.png", "Fig. 11 — toggle: λ_c, f1, f2, f3", ["lam_c", "f1", "f2", "f3"], tog, {}),
    ]
    for name, title, panels, rs, refs in figs:
        panel_figure(out / name, title, panels, rs, refs)
    return [f[0] for f in figs]


def _claims(m: dict, runs: dict) -> list[dict]:
    tau_nom = np.asarray(runs["toggle"][2].tau[:, 0])
    tau_fr = np.asarray(runs["toggle_friction"][2].tau[:, 0])
    tau_change = float(np.max(np.abs(tau_fr - tau_nom)) / np.max(np.abs(tau_nom)))
    sc, thin, qr, tg = m["slider_crank"], m["slider_crank_thin_layer"], m["quick_return"], m["toggle"]

    def about(value, target):
        return value is not None and np.isfinite(value) and abs(value - target) <= 0.25 * target

    def fmt(x, unit="s"):
        return "never" if x is None or not np.isfinite(x) else f"{x:.3f} {unit}"

    rows = [
        ("Slider-crank reaches θ_d in about 0.8 s (§4.1)",
         f"2 % band: {fmt(sc['settling_time_2pct'])} (around set-point), {fmt(sc['settling_time_2pct_final'])} "
         f"(around final value); 5 % band: {fmt(sc['settling_time_5pct'])}",
         "2 % band around the final value within 0.8 s ± 25 %", about(sc["settling_time_2pct_final"], 0.8)),
        ("Quick-return reaches θ_d in about 0.9 s (§4.2)",
         f"2 % band: {fmt(qr['settling_time_2pct'])}; 5 % band: {fmt(qr['settling_time_5pct'])}",
         "2 % band around the set-point within 0.9 s ± 25 %", about(qr["settling_time_2pct"], 0.9)),
        ("Toggle reaches θ_d in under 1 s (§5)",
         f"2 % band: {fmt(tg['settling_time_2pct'])} (nominal), {fmt(m['toggle_friction']['settling_time_2pct'])} (friction)",
         "2 % band around the set-point before 1 s, both cases",
         max(tg["settling_time_2pct"], m["toggle_friction"]["settling_time_2pct"]) < 1.0),
        ("No overshoot (§5), slider-crank", f"{100 * sc['overshoot']:.3f} % of the step", "overshoot < 0.1 % of the step",
         sc["overshoot"] < 1e-3),
        ("No overshoot (§5), quick-return", f"{100 * qr['overshoot']:.3f} % of the step", "overshoot < 0.1 % of the step",
         qr["overshoot"] < 1e-3),
        ("No overshoot (§5), toggle", f"{100 * tg['overshoot']:.3f} % of the step", "overshoot < 0.1 % of the step",
         tg["overshoot"] < 1e-3),
        ("λ follows λ_d = 15 (all)",
         "final |λ − λ_d|: " + ", ".join(f"{k} {m[k]['force_error_final']:.3g} N" for k in ("slider_crank", "quick_return", "toggle")),
         "final force error < 1 % of λ_d (0.15 N)",
         all(m[k]["force_error_final"] < 0.15 for k in ("slider_crank", "quick_return", "toggle"))),
        ("Force error equals (I+K)⁻¹λ_m (docs/theory.md)",
         "max deviation " + ", ".join(f"{k} {m[k]['force_loop_deviation']:.1e} N" for k in ("slider_crank", "quick_return", "toggle")),
         "deviation < 1e-9 N at every sample",
         all(m[k]["force_loop_deviation"] < 1e-9 for k in ("slider_crank", "quick_return", "toggle"))),
        ("Toggle: τ almost identical with and without friction (§4.3)",
         f"max |τ_friction − τ_nominal| = {100 * tau_change:.2f} % of max |τ_nominal|", "< 5 % of the peak torque",
         tau_change < 0.05),
        (f"ε = {paper.GAINS.eps:g} leaves a small slider-crank offset; a thinner layer reaches a strict 2 % band sooner "
         "(docs/theory.md)",
         f"offset {sc['steady_state_error']:.4f} rad (ε = {paper.GAINS.eps:g}) vs {thin['steady_state_error']:.4f} rad "
         f"(ε = {paper.EPS_THIN:g}); 2 % band {fmt(sc['settling_time_2pct'])} vs {fmt(thin['settling_time_2pct'])}",
         "offset larger and 2 % settling later with the thicker layer",
         sc["steady_state_error"] > thin["steady_state_error"] and thin["settling_time_2pct"] < sc["settling_time_2pct"]),
    ]
    return [dict(claim=c, measured=v, criterion=k, holds=bool(h)) for c, v, k, h in rows]


def _robust_claims(robust: dict) -> list[dict]:
    rows = []
    for name, r in robust.items():
        st = r["settling_time_2pct_final"]
        pt = r["peak_torque"]
        st, pt = _nan_for_none(st), _nan_for_none(pt)  # every draw failed (e.g. unstable step): no percentiles
        spread_st = (st["p95"] - st["p5"]) / st["p50"] if st["p50"] else float("inf")
        spread_pt = (pt["p95"] - pt["p5"]) / pt["p50"] if pt["p50"] else float("inf")
        rows.append(dict(
            claim=f"{name}: insensitive to mass (±20 %) and friction (μ ≤ 0.5) variation (§1, §5)",
            measured=f"{r['ok']}/{r['draws']} settle; settling time (2 %, final value) p5–p95 {st['p5']:.3f}–{st['p95']:.3f} s "
                     f"(width {100 * spread_st:.0f} % of the median); peak |τ| p5–p95 {pt['p5']:.4g}–{pt['p95']:.4g} N·m",
            criterion="every draw ok, the p5–p95 width of the settling time and of peak |τ| ≤ 20 % of their medians, "
                      "the figures converged at dt/4",
            holds=bool(r["failed"] == 0 and spread_st <= 0.2 and spread_pt <= 0.2 and r["step_check"]["converged"])))
    return rows


def _robust_report(robust: dict, m: dict) -> str:
    if not robust:
        return ""
    lines = ["## Robustness (Monte Carlo)", "",
             "Masses ±20 % (uniform, every body), Coulomb friction μ ∈ [0, 0.5] on every slider (unknown to the controller, "
             "which keeps the nominal model), seed 0. Percentiles over the draws:", "",
             "| mechanism | draws | failed | dt [s] | settle 2 % (final) p5 / p50 / p95 [s] | overshoot p95 [%] | "
             "peak |τ| p5 / p50 / p95 [N·m] | final |λ−λ_d| p95 [N] | at dt/4 | time [s] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in robust.items():
        st, pt = _nan_for_none(r["settling_time_2pct_final"]), _nan_for_none(r["peak_torque"])
        r = {**r, "overshoot": _nan_for_none(r["overshoot"]), "force_error_final": _nan_for_none(r["force_error_final"])}
        lines.append(f"| {name} | {r['draws']} | {r['failed']} | {r['dt']:g} | {st['p5']:.3f} / {st['p50']:.3f} / "
                     f"{st['p95']:.3f} | {100 * r['overshoot']['p95']:.2f} | {pt['p5']:.4g} / {pt['p50']:.4g} / "
                     f"{pt['p95']:.4g} | {r['force_error_final']['p95']:.3g} | {_check_cell(r['step_check'])} | "
                     f"{r['seconds']:.1f} |")
    lines += ["", f"At dt/4: up to {STEP_CHECK_SAMPLES} of the ok draws re-run at a quarter of the step, every figure "
              "compared (`jaxmech.convergence`).",
              "", "`jaxmech reproduce --draws 1000` runs the full study (1,000 draws per mechanism, several minutes on "
              "2 cores); the default is 32 draws (`--draws 0` skips the study).", ""]
    return "\n".join(lines)


def _report(claims, m, cases, elapsed) -> str:
    lines = [
        "# jaxmech reproduction of the paper's simulations (Figures 5–11)",
        "",
        "Generated by `jaxmech reproduce`. Every number below is measured from the simulated trajectories in this run.",
        "",
        "## Claims",
        "",
        "| claim | measured | criterion | holds |",
        "|---|---|---|---|",
    ]
    lines += [f"| {c['claim']} | {c['measured']} | {c['criterion']} | {'yes' if c['holds'] else '**no**'} |" for c in claims]
    lines += [
        "",
        "## Gains and choices",
        "",
        f"Paper: Λ = {paper.GAINS.Lambda:g}, ᾱ = {paper.GAINS.alpha_bar:g}, α = {paper.GAINS.alpha:g}, "
        f"λ_d = {LAMBDA_D:g}, regressor in the Slotine–Li form (`reference`), `sat` switching, physical signs "
        "(docs/theory.md), the `paper` formulation of λ (docs/theory.md, \"What λ means\"). Parameters and the "
        "reconstructed geometries: docs/parameters.md; the paper's misprints: docs/paper-errata.md.",
        "",
    ]
    lines += [f"- {v}" for v in CHOICES.values()]
    lines += [
        "",
        "## Cases",
        "",
        "| case | mechanism | ε | dt [s] (integrator) | friction | settle 2 % [s] | settle 5 % [s] | overshoot [%] | offset [rad] | final |λ−λ_d| [N] | peak |τ| [N·m] | status | at dt/4 |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in cases:
        r = m[c.key]
        s2 = r["settling_time_2pct"]
        s5 = r["settling_time_5pct"]
        lines.append(
            f"| {c.key} | {c.mechanism} | {c.eps:g} | {c.dt:g} ({c.integrator}) | {'μ = 0.3 on B' if c.friction else '—'} | "
            f"{'never' if not np.isfinite(s2) else f'{s2:.3f}'} | {'never' if not np.isfinite(s5) else f'{s5:.3f}'} | "
            f"{100 * r['overshoot']:.3f} | {r['steady_state_error']:.2e} | {r['force_error_final']:.3g} | "
            f"{r['peak_torque']:.4g} | {r['status']} | {_check_cell(r['step_check'])} |"
        )
    lines += [
        "",
        f"The last column re-runs each case at a quarter of its step: every figure of `metrics.json` agrees within "
        f"{100 * convergence.RTOL:g} % (times within one sample; floors near zero in `jaxmech.convergence.TOLERANCES`), "
        "or the figures that do not are named.",
        "Settling times are the first time after which θ stays within ±2 % (±5 %) of the step around θ_d; "
        "`metrics.json` also has them around the final value, and the reaching time of the sliding surface.",
        "The paper's printed x_B (0.343 → 0.443 m) include an offset lp = 0.055 m that Eq. (29) leaves out; "
        "the figures plot Eq. (29).",
        "",
        "## Figures",
        "",
        "fig05–fig06 slider-crank, fig07–fig08 quick-return, fig09–fig11 toggle (nominal against friction).",
        "",
        f"Run time: {elapsed:.1f} s.",
        "",
    ]
    return "\n".join(lines)


def _check_cell(check: dict) -> str:
    """A report cell for a :class:`jaxmech.convergence.StepConvergence` record."""
    if check is None:
        return "—"
    if check["converged"]:
        return f"converged (≤ {100 * check['rtol']:g} %)"
    return "**not converged**: " + ", ".join(check["failing"] or ["runs not ok"])


def _nan_for_none(stats: dict) -> dict:
    """Percentiles with ``None`` (no successful draw) as NaN, for formatting."""
    return {k: (float("nan") if v is None else v) for k, v in stats.items()}


QUICK_TUNE_STEPS = 16
"""Tunings of at most this many steps and every case are compiled with :func:`jaxmech.quick_compiler_options`: they
run for less time than they compile (measured: :data:`jaxmech.simulate.QUICK_COMPILER_OPTIONS`); the robustness
studies as :func:`jaxmech.monte_carlo` chooses (:data:`jaxmech.montecarlo.QUICK_SAMPLE_STEPS`)."""


def _paper_step(mech):
    """The paper's set-point as a move from the target to itself (:func:`jaxmech.paper.reference`, ``as_move``): every
    paper row runs so, and the tuned rows' minimum-jerk moves then reuse the programs compiled for them."""
    return paper.reference(mech, as_move=True)


def _is_step(ref) -> bool:
    """Whether ``ref`` holds ``q_d`` at one value (a set-point, or a move from the target to itself)."""
    return ref.kind == "setpoint" or (ref.kind == "quintic" and bool(np.all(np.asarray(ref.q_start) == np.asarray(ref.q_end))))


def _robust_study(name: str, gains: Gains, draws: int, dt: float | None = None, reference=None, progress=None):
    """``(result, dt)``: ``draws`` plants of ``name`` (seed 0): masses ±20 %, friction μ ∈ [0, 0.5], the nominal
    controller, with :data:`jaxmech.paper.ROBUST_INTEGRATOR`, following ``reference`` (default the paper's set-point,
    as a move: :func:`_paper_step`), at ``dt`` (default :data:`jaxmech.paper.ROBUST_DT`) or, while the study's step
    check says its figures are not converged there, at a quarter of it (at most twice, as
    :func:`jaxmech.convergence.converged_simulation`; ``progress`` is told); the last study run is returned, its check
    saying so."""
    mech = mechanism(name)
    reference = _paper_step(mech) if reference is None else reference
    dt = paper.ROBUST_DT[name] if dt is None else dt
    for level in range(3):
        res = monte_carlo(mech, gains, reference, paper.robustness_spread(mech), draws, seed=0,
                          t_final=T_FINAL, dt=dt, save_dt=SAVE_DT, integrator=paper.ROBUST_INTEGRATOR[name])
        if res.summary["step_check"]["converged"] or level == 2:
            return res, dt
        if progress is not None:
            failing = ", ".join(res.summary["step_check"].get("failing") or ["runs not ok"])
            progress(f"robustness: {draws} draws of {name} not converged at dt = {dt:g} s ({failing}); again at "
                     f"{dt / convergence.REFINE:g} s ...")
        dt /= convergence.REFINE


def _robustness(draws: int, progress) -> dict:
    """The paper's "insensitive to parametric variation" with its gains (see :func:`_robust_study`)."""
    out = {}
    for name in PAPER_MECHANISMS:
        progress(f"robustness: {draws} draws of {name} (masses ±20 %, μ ∈ [0, 0.5]), dt = {paper.ROBUST_DT[name]:g} s "
                 f"({paper.ROBUST_INTEGRATOR[name]}) ...")
        t0 = time.perf_counter()
        res, dt = _robust_study(name, paper.GAINS, draws, progress=progress)
        s = res.summary["metrics"]
        out[name] = {"draws": draws, "ok": res.summary["ok"], "failed": res.summary["failed"], "dt": dt,
                     "settling_time_2pct_final": s["settling_time_2pct_final"], "settling_time_5pct": s["settling_time_5pct"],
                     "overshoot": s["overshoot"], "peak_torque": s["peak_torque"], "force_error_final": s["force_error_final"],
                     "step_check": res.summary["step_check"], "seconds": time.perf_counter() - t0}
    return out


TUNED_NAMES = ("Lambda", "K", "eps", "move_time")
"""What the "tuned against paper gains" section tunes: three gains and the duration of a minimum-jerk move to the
paper's target.  With the paper's step the sliding variable starts at ``Λ e(0)`` and the first torque is ``LᵀL Λ |e(0)|``:
on the toggle settling (``ln 50 / Λ`` for a 2 % band) and peak torque are then both set by ``Λ`` alone, whatever ``K``,
``ε`` and ``ᾱ`` are, so no gains settle faster without more torque.  A shaped move starts on the surface."""
TUNE_STEPS = 16  # L-BFGS steps of each tuning run (the CLI's --tune-steps default)
TUNE_T_FINAL = 1.5  # past every paper gain's settling time; the tuning runs use paper.ROBUST_DT and ROBUST_INTEGRATOR
TUNE_OVERSHOOT_WEIGHT = 100.0
"""Weight of ``peak_overshoot`` added to the paper objective: 0.1 % of overshoot costs as much as 0.1 s of settling
(the paper preset's squared, time-integrated ``overshoot`` term prices a brief 0.1 % at about 1e-6)."""
OVERSHOOT_TOLERANCE = 1e-3
"""Overshoot [fraction of the step] below which a tuned row counts as not overshooting more than the paper gains' (a
twentieth of the 2 % settling band; a shaped move is followed with a lag of order the boundary layer, and on the
toggle every minimum-jerk move measured overshoots by 0.003-0.10 %: docs/tuning.md)."""
CRITERIA = ("settling_time_2pct", "overshoot", "peak_torque", "force_error_final")
"""What a tuned row is compared on: it improves when it settles (2 % band) sooner and overshoots, peaks in |τ| and ends
with a force error no more than the paper gains (overshoot: or below :data:`OVERSHOOT_TOLERANCE`)."""


def tuning_objective(torque_limit: float) -> Objective:
    """The objective of the section's tuning runs: the paper preset with ``peak_overshoot`` and ``torque_limit``."""
    return Objective.preset("paper", torque_limit=torque_limit).with_weights(peak_overshoot=TUNE_OVERSHOOT_WEIGHT)


def improvements(paper_summary: dict, tuned_summary: dict) -> dict:
    """``{criterion: bool}`` over :data:`CRITERIA`: whether the tuned row is at least as good as the paper gains'."""
    better = {k: tuned_summary[k] <= paper_summary[k] for k in CRITERIA}
    better["settling_time_2pct"] = tuned_summary["settling_time_2pct"] < paper_summary["settling_time_2pct"]
    better["overshoot"] = better["overshoot"] or tuned_summary["overshoot"] < OVERSHOOT_TOLERANCE
    return better


def _reference_file(path: Path):
    """The shaped reference ``jaxmech tune --out`` writes as ``reference.json`` next to ``gains.json``."""
    try:
        r = json.loads(path.read_text())
        if r["kind"] == "quintic":
            return quintic(r["q_start"], r["q_end"], r["duration"], r["lambda_d"])
        if r["kind"] == "spline":
            return spline(r["q_start"], r["q_end"], r["duration"], r["points"], r["lambda_d"])
        raise ValueError(f"kind {r['kind']!r} is not a shaped move (quintic or spline)")
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ValueError(f"cannot read tuned reference {path}: {exc}") from None


def _tuned_gains(name, runs, tune_steps, tuned_dir, progress):
    """``(gains, reference, source)`` for the "tuned against paper gains" section: from ``tuned_dir`` or a short
    nominal tuning run (:data:`TUNED_NAMES` with L-BFGS on :func:`tuning_objective`)."""
    mech, gains, traj = runs[name]
    for folder in ((Path(tuned_dir) / name, Path(tuned_dir) / f"tune-{name}") if tuned_dir else ()):
        candidate = folder / "gains.json"
        if candidate.exists():
            try:
                g = json.loads(candidate.read_text())
                tuned = Gains(**{k: float(g[k]) for k in GAIN_NAMES})
            except (OSError, ValueError, KeyError, TypeError) as exc:
                raise ValueError(f"cannot read tuned gains {candidate}: {exc}") from None
            shaped = folder / "reference.json"
            ref = _reference_file(shaped) if shaped.exists() else _paper_step(mech)
            return tuned, ref, str(candidate)
    objective = tuning_objective(float(metrics.peak_torque(traj)))
    progress(f"tuning {name}: {tune_steps} L-BFGS steps on Λ, K, ε and a move time (paper objective with peak "
             f"overshoot, nominal plant, {TUNE_T_FINAL:g} s at dt = {paper.ROBUST_DT[name]:g} s, "
             f"{paper.ROBUST_INTEGRATOR[name]}) ...")
    res = tune(mech, objective, paper.reference(mech), names=TUNED_NAMES, init=gains, steps=tune_steps,
               optimizer=lbfgs_optimizer(), t_final=TUNE_T_FINAL, dt=paper.ROBUST_DT[name],
               integrator=paper.ROBUST_INTEGRATOR[name],
               compiler_options=short_run_compiler_options(tune_steps, QUICK_TUNE_STEPS))
    pinned = f"; at a bound: {describe_at_bounds(res.at_bounds)}" if res.at_bounds else ""
    return res.gains, res.reference, (f"best of {tune_steps} L-BFGS steps of `tuning.tune` (paper objective + "
                                      f"{TUNE_OVERSHOOT_WEIGHT:g} × peak overshoot, torque limit = the paper gains' "
                                      f"peak |τ|, {TUNE_T_FINAL:g} s horizon){pinned}")


def _tuned_row(name, runs, cases, draws, tune_steps, tuned_dir, progress) -> dict:
    """The "tuned against paper gains" row of one mechanism (its nominal case in ``runs`` and ``cases``)."""
    t0 = time.perf_counter()
    mech, paper_gains, paper_traj = runs[name]
    gains, ref, source = _tuned_gains(name, runs, tune_steps, tuned_dir, progress)
    case = next(c for c in CASES if c.key == name)
    # tuned gains may need a finer step than the paper's: the one at which their figures are converged
    traj, check = convergence.converged_simulation(mech, gains, ref, t_final=T_FINAL, dt=case.dt,
                                                   save_every=save_stride(T_FINAL, case.dt, SAVE_DT),
                                                   integrator=case.integrator, compiler_options=quick_compiler_options())
    row = {"source": source, "gains": gains.as_dict(), "dt": check.dt, "step_check": check.as_dict(),
           "reference": {"kind": "setpoint"} if _is_step(ref) else {"kind": ref.kind, "move_time": float(ref.duration)},
           "paper_step_check": cases[name]["step_check"],
           "paper": metrics.summary(paper_traj), "tuned": metrics.summary(traj), "status": traj.status_message()}
    row["improves"] = improvements(row["paper"], row["tuned"])
    if draws:
        res, dt = _robust_study(name, gains, draws, dt=min(check.dt, paper.ROBUST_DT[name]), reference=ref,
                                progress=progress)
        s = res.summary["metrics"]
        row["robust"] = {"dt": dt, "failed": res.summary["failed"], "settling_time_2pct_final": s["settling_time_2pct_final"],
                         "peak_torque": s["peak_torque"], "step_check": res.summary["step_check"]}
    row["seconds"] = time.perf_counter() - t0
    return row


def _tuned_report(tuned: dict, robust: dict) -> str:
    if not tuned:
        return ""
    lines = ["## Tuned against paper gains", "",
             "Each mechanism with the paper's gains and with tuned gains, nominal plant (and, with draws, the robustness "
             "draws above). Settling: 2 % band around θ_d. Tuned here: Λ, K, ε and the duration of a minimum-jerk move "
             "to the paper's target, which replaces the paper's step (with the step, the first torque grows with Λ and, "
             "on the toggle, so does every later one: no gains settle sooner without more torque). A tuned row "
             "improves when it settles sooner, overshoots no more (or under "
             f"{100 * OVERSHOOT_TOLERANCE:g} % of the step), peaks in |τ| no higher and ends with no larger force error "
             "than the paper gains.", "",
             "| mechanism | gains (Λ, K, ε, ᾱ) | reference | dt [s] | settle 2 % [s] | overshoot [%] | peak |τ| [N·m] | "
             "final |λ−λ_d| [N] | robust p95 settle (final) [s] | robust p95 peak |τ| [N·m] | at dt/4 (nominal; robust, at its dt) | "
             "improves | source |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def settle(x):
        return "never" if not np.isfinite(x) else f"{x:.3f}"

    for name, row in tuned.items():
        for label in ("paper", "tuned"):
            m = row[label]
            g = row["gains"] if label == "tuned" else paper.GAINS.as_dict()
            rb_run = robust.get(name) if label == "paper" else row.get("robust")
            rb = None if rb_run is None else (rb_run["settling_time_2pct_final"]["p95"], rb_run["peak_torque"]["p95"])
            nominal_check = row["paper_step_check"] if label == "paper" else row["step_check"]
            checks = _check_cell(nominal_check) + "; " + ("—" if rb_run is None else _check_cell(rb_run["step_check"])
                                                          + f" at {rb_run['dt']:g} s")
            # p95 is None where every draw failed (e.g. each flagged unstable at this step): say so
            rb_text = ("—", "—") if rb is None else tuple("all failed" if v is None else format(v, spec)
                                                          for v, spec in zip(rb, (".3f", ".4g")))
            dt = nominal_check["dt"]
            ref = row.get("reference", {}) if label == "tuned" else {}
            ref_text = f"min-jerk {ref['move_time']:.3g} s" if "move_time" in ref else "step"
            worse = [k for k, ok in row["improves"].items() if not ok] if label == "tuned" else None
            verdict = "—" if worse is None else "yes" if not worse else "no: " + ", ".join(worse)
            lines.append(f"| {name} ({label}) | {g['Lambda']:.4g}, {g['K']:.4g}, {g['eps']:.4g}, {g['alpha_bar']:.4g} | "
                         f"{ref_text} | {dt:g} | {settle(m['settling_time_2pct'])} | {100 * m['overshoot']:.2f} | "
                         f"{m['peak_torque']:.4g} | {m['force_error_final']:.3g} | {rb_text[0]} | {rb_text[1]} | {checks} | "
                         f"{verdict} | {'paper' if label == 'paper' else row['source']} |")
    lines += ["", "`jaxmech reproduce --tuned DIR` takes the gains from `DIR/<mechanism>/gains.json` (and a shaped move "
              "from `reference.json` beside it, as `jaxmech tune MECH --out DIR/MECH` writes them, e.g. robustly tuned "
              "ones) instead of tuning here.", ""]
    return "\n".join(lines)


def reproduce(out_dir, progress=print, draws: int = 32, tune_steps: int = TUNE_STEPS, tuned_dir=None) -> dict:
    """Run every case, write figures, ``metrics.json`` and ``report.md`` to ``out_dir``; return the metrics.

    ``draws`` plants per mechanism for the robustness section (0 skips it).  ``tune_steps``
    L-BFGS steps per mechanism for the "tuned against paper gains" section (0 skips it unless
    ``tuned_dir`` holds gains; :func:`_tuned_gains`), or gains read from ``tuned_dir/<mechanism>/gains.json``
    (with ``reference.json`` beside it, a shaped move).
    """
    if not (isinstance(draws, int) and draws >= 0):
        raise ValueError(f"draws={draws} must be a non-negative integer")
    if not (isinstance(tune_steps, int) and tune_steps >= 0):
        raise ValueError(f"tune_steps={tune_steps} must be a non-negative integer")
    if tuned_dir is not None and not Path(tuned_dir).is_dir():
        raise ValueError(f"--tuned {tuned_dir}: no such folder")
    out = ensure_writable_dir(out_dir)
    start = time.perf_counter()
    progress = serialized(progress)
    # each mechanism's cases and tuned row, and the robustness studies, on threads side by side: none depends on
    # another, and none of their programs has a cross-device collective (jaxmech._background); the quick-return's,
    # the longest, first
    lanes = {name: in_background(functools.partial(_lane, name, draws, tune_steps, tuned_dir, progress))
             for name in sorted(PAPER_MECHANISMS, key=lambda n: n != "quick_return")}
    robustness = in_background(lambda: _robustness(draws, progress)) if draws else (lambda raise_error=True: {})
    try:
        done = {name: wait() for name, wait in lanes.items()}
        robust = robustness()
    except Exception:  # the error itself, once the work beside has ended (not in mid-compilation at exit)
        for wait in (*lanes.values(), robustness):
            wait(raise_error=False)
        raise
    runs = {k: v for name in PAPER_MECHANISMS for k, v in done[name][0].items()}
    m = {case.key: done[case.mechanism][1][case.key] for case in CASES}
    tuned = {name: done[name][2] for name in PAPER_MECHANISMS if done[name][2] is not None}
    progress("writing figures and animations ...")
    figures = _figures(out, runs)
    for key in ("slider_crank", "quick_return", "toggle"):
        mech, _, traj = runs[key]
        animate(mech, traj, out / f"motion_{key}.gif", fps=10, title=f"{key} under the paper's SMC")
        figures.append(f"motion_{key}.gif")
    claims = _claims(m, runs) + _robust_claims(robust)
    elapsed = time.perf_counter() - start
    write_json(out / "metrics.json", {"cases": m, "claims": claims, "choices": CHOICES, "robustness": robust, "tuned": tuned,
                                      "gains": {**paper.GAINS.as_dict(), "lambda_d": LAMBDA_D},
                                      "figures": figures, "seconds": elapsed})
    write_text(out / "report.md", _report(claims, m, CASES, elapsed) + _robust_report(robust, m) + _tuned_report(tuned, robust))
    held = sum(c["holds"] for c in claims)
    progress(f"done in {elapsed:.1f} s: {held} of {len(claims)} claims hold; see {out / 'report.md'}")
    return {"cases": m, "claims": claims}


def _case(i, case, progress):
    """``(run, metrics)`` of case ``i`` of :data:`jaxmech.paper.CASES`, its figures checked at a quarter of the step."""
    t0 = time.perf_counter()
    progress(f"[{i}/{len(CASES)}] {case.key}: ε = {case.eps:g}, dt = {case.dt:g} s ({case.integrator}), {T_FINAL:g} s ...")
    mech, gains, traj = case.run(compiler_options=quick_compiler_options(), as_move=True)  # _paper_step
    s = metrics.summary(traj)
    fine = case.run(refine=convergence.REFINE, compiler_options=quick_compiler_options(), as_move=True)[2]  # every figure at dt/4
    check = convergence.compare(s, metrics.summary(fine), case.dt, case.dt / convergence.REFINE,
                                float(traj.t[1] - traj.t[0]), status=traj.status)
    s["step_check"] = check.as_dict()
    s["status"] = traj.status_message()
    s["force_loop_deviation"] = float(_force_error_check(mech, traj, gains.K))
    s["final_theta"] = float(traj.q[-1, 0])
    s["target_theta"] = float(mech.geometry.q_target[0])
    progress(f"      {case.key} settles (2 %) at {s['settling_time_2pct']:.3f} s, overshoot {100 * s['overshoot']:.2f} %, "
             f"peak |τ| {s['peak_torque']:.3g} N·m; step check: {check.message()}  [{time.perf_counter() - t0:.1f} s]")
    return (mech, gains, traj), s


def _lane(name, draws, tune_steps, tuned_dir, progress):
    """``(runs, metrics, tuned row or None)``: mechanism ``name``'s cases, then its tuned row."""
    runs, m = {}, {}
    for i, case in enumerate(CASES, 1):
        if case.mechanism == name:
            runs[case.key], m[case.key] = _case(i, case, progress)
    tuned = _tuned_row(name, runs, m, draws, tune_steps, tuned_dir, progress) if (tune_steps or tuned_dir) else None
    return runs, m, tuned
