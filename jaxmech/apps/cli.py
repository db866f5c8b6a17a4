"""The ``jaxmech`` command line: ``reproduce``, ``simulate``, ``montecarlo``, ``tune``, ``animate``, ``models``.

Every command first checks all of its arguments (names, numbers, that the mechanism
assembles at its initial angle) and only then creates its output folder or prints
progress.  Bad input ends the program with one line ``jaxmech: error: …`` on stderr and
exit status 2; a simulation that stops (singular, non-finite, unstable step) writes what it
computed and exits 1.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import hashlib
import importlib
import json
import math
import os
import sys
import warnings
from pathlib import Path

from .._background import in_background

EPILOG_UNITS = "Units: SI throughout — angles in rad, times in s, forces in N, torques in N·m, lengths in m, masses in kg."
GAIN_HELP = {
    "Lambda": ("Λ, sliding-surface slope s1 = ė + Λe [1/s]", "Lambda"),
    "K": ("K, force feedback λ_c = λ_d − K(λ − λ_d) [-]", "K"),
    "eps": ("ε, boundary layer of sat/tanh, in units of s1ᵀLᵀY1 [N·m·rad/s]", "eps"),
    "alpha_bar": ("ᾱ, switching amplitude [-]", "alpha-bar"),
    "alpha": ("α, regressor parameter [-]", "alpha"),
}


def _setup_jax(devices: int | None = None) -> None:
    """float64, host devices and a persistent compilation cache, at the CLI's entry point only.

    The cache lives in ``$JAXMECH_CACHE_DIR`` (default ``~/.cache/jaxmech/xla``; empty: none).
    """
    import jax

    jax.config.update("jax_enable_x64", True)
    if devices:
        try:
            jax.config.update("jax_num_cpu_devices", int(devices))
        except RuntimeError:  # a backend is already up (e.g. main() called twice in one process)
            pass
    cache = os.environ.get("JAXMECH_CACHE_DIR", str(Path.home() / ".cache" / "jaxmech" / "xla"))
    if cache:
        try:
            Path(cache).mkdir(parents=True, exist_ok=True)
            jax.config.update("jax_compilation_cache_dir", cache)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
            jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        except OSError:
            pass


def _warning_line(message, category, filename, lineno, file=None, line=None):
    print(f"jaxmech: warning: {message}", file=sys.stderr)


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        print(f"jaxmech: error: {message} (see `{self.prog} --help`)", file=sys.stderr)
        raise SystemExit(2)


def _param_pair(text: str):
    if "=" not in text:
        raise argparse.ArgumentTypeError(f"--param {text!r} must look like NAME=VALUE, e.g. m2=1.3")
    k, v = text.split("=", 1)
    try:
        return k.strip(), float(v)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--param {text!r}: {v!r} is not a number") from None


def _floats(text: str):
    """``"1.2"`` -> 1.2; ``"2.26,0.88"`` -> (2.26, 0.88): one value per independent coordinate (or constraint)."""
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number or a comma-separated list of numbers") from None
    return values[0] if len(values) == 1 else values


def _check_lambda_d(lambda_d, mech) -> None:
    """``ValueError`` unless ``--lambda-d`` is one value (every constraint) or one per constraint of ``mech``."""
    import numpy as np

    if np.size(lambda_d) not in (1, mech.m):
        raise ValueError(f"--lambda-d {','.join(f'{v:g}' for v in np.ravel(lambda_d))}: {mech.name} has {mech.m} "
                         f"constraint(s): give one value or {mech.m}")
    if not np.all(np.isfinite(lambda_d)):
        raise ValueError(f"--lambda-d {','.join(f'{v:g}' for v in np.ravel(lambda_d))} is not finite")


def _gain_value(text: str):
    """``"5"`` -> 5.0; ``"6,1.5;-1,5"`` -> the 2 × 2 matrix with rows (6, 1.5) and (−1, 5) (a matrix gain: Λ, K)."""
    import numpy as np

    try:
        rows = [[float(v) for v in row.split(",")] for row in text.split(";")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number or a matrix 'a,b;c,d'") from None
    if len(rows) == 1 and len(rows[0]) == 1:
        return rows[0][0]
    if len({len(r) for r in rows}) != 1 or len(rows) != len(rows[0]):
        raise argparse.ArgumentTypeError(f"{text!r} is not a square matrix 'a,b;c,d' (rows separated by ';')")
    return np.array(rows)


def _gain_text(value) -> str:
    """A gain for a title: ``5`` or ``[[6, 1.5], [-1, 5]]``."""
    import numpy as np

    v = np.asarray(value, float)
    return f"{float(v):g}" if v.ndim == 0 else str(np.round(v, 4).tolist())


def _add_mechanism(parser, names):
    parser.add_argument("mechanism", metavar="MECH", help=f"one of: {', '.join(names)}")


DISTRIBUTED_ENV = {"coordinator": "JAXMECH_COORDINATOR", "num_processes": "JAXMECH_NUM_PROCESSES",
                   "process_id": "JAXMECH_PROCESS_ID"}
"""Environment variables a launcher may set in place of --coordinator, --num-processes, --process-id."""
DISTRIBUTED_FLAGS = {"coordinator": "--coordinator", "num_processes": "--num-processes", "process_id": "--process-id"}


def _add_distributed(parser):
    """Flags of a run over several processes (hosts) with jax.distributed (docs/scaling.md)."""
    group = parser.add_argument_group(
        "several processes (jax.distributed; docs/scaling.md)",
        "Start the same command once per process; each runs its share of the plants on its devices, process 0 "
        "writes every file (OUT must be a folder all processes see). In place of the three flags: the environment "
        f"variables {', '.join(DISTRIBUTED_ENV.values())}, or --distributed for JAX's detection (SLURM, Open MPI, ...).")
    group.add_argument("--coordinator", default=None, metavar="HOST:PORT",
                       help="address of process 0, which listens on PORT (the same in every process)")
    group.add_argument("--num-processes", type=int, default=None, metavar="N", help="number of processes")
    group.add_argument("--process-id", type=int, default=None, metavar="I", help="this process's id, 0 … N-1")
    group.add_argument("--distributed", action="store_true",
                       help="take what the three flags do not give from the scheduler's environment "
                            "(jax.distributed.initialize's cluster detection: SLURM's srun, Open MPI's mpirun, ...)")
    group.add_argument("--connect-timeout", type=float, default=300.0, metavar="S",
                       help="seconds to wait for every process to reach the coordinator (default 300)")


def _add_gains(parser, names=("Lambda", "K", "eps", "alpha_bar", "alpha")):
    """The gain flags (defaults: :class:`jaxmech.Gains`, the paper's case), in one group."""
    from ..control import Gains

    group = parser.add_argument_group("gains (paper §3; defaults: the paper's case)")
    for name in names:
        text, flag = GAIN_HELP[name]
        default = getattr(Gains(), name)
        kind = _gain_value if name in ("Lambda", "K") else float
        matrix = "; a matrix as 'a,b;c,d'" if name in ("Lambda", "K") else ""
        group.add_argument(f"--{flag}", dest=name, type=kind, default=default, help=f"{text} (default {default:g}{matrix})")
    return group


def build_parser() -> argparse.ArgumentParser:
    from tuning import DEFAULT_BOUNDS  # for --help (0.1 s of import beside jaxmech's 1.5 s)

    from .. import paper
    from ..integrators import INTEGRATORS
    from ..mechanisms import GEOMETRIES

    names = list(GEOMETRIES)
    p = _Parser(prog="jaxmech", description="Differentiable force/motion sliding-mode control of planar mechanisms (JAX).",
                epilog=EPILOG_UNITS)
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)

    r = sub.add_parser("reproduce", help="reproduce the paper's Figures 5-11 and report which claims hold",
                       description="Simulate the paper's three mechanisms with its gains (Λ = 5, ᾱ = α = 1, λ_d = 15), "
                                   "write the panels of Figures 5-11 as PNG files, metrics.json and report.md (a claims "
                                   "table).", epilog=EPILOG_UNITS)
    r.add_argument("--out", default="reproduce", help="output folder (created if missing; default: ./reproduce)")
    r.add_argument("--draws", type=int, default=32,
                   help="Monte-Carlo draws per mechanism for the robustness section (masses ±20 %%, friction 0-0.5); "
                        "0 skips it, 1000 is the full study (default 32)")
    r.add_argument("--tune-steps", type=int, default=16,
                   help="L-BFGS steps per mechanism for the 'tuned against paper gains' section: Λ, K, ε and the "
                        "duration of a minimum-jerk move to the target, nominal plant, paper objective with a peak "
                        "overshoot term; 0 skips it (default 16)")
    r.add_argument("--tuned", default=None, metavar="DIR",
                   help="take the tuned gains from DIR/MECH/gains.json (and a shaped move from DIR/MECH/reference.json "
                        "if there is one: both written by `jaxmech tune MECH --out DIR/MECH`) instead of tuning here")

    s = sub.add_parser("simulate", help="simulate one mechanism under the SMC and write .npz, .json and a PNG",
                       description="Simulate MECH under the force/motion SMC of the paper (Eq. 15) and write "
                                   "trajectory.npz (every field of the Trajectory), summary.json (inputs, metrics, "
                                   "status) and response.png.", epilog=EPILOG_UNITS)
    _add_mechanism(s, names)
    s.add_argument("--formulation", choices=["paper", "guide"], default="paper",
                   help="which Lagrangian defines λ: 'paper' (vertical pin force, the paper's figures) or 'guide' "
                        "(minus the guide's normal force); the motion is the same (default: paper)")
    s.add_argument("--param", type=_param_pair, action="append", default=[], metavar="NAME=VALUE",
                   help="override a plant parameter, e.g. --param m2=1.3 (repeatable; SI units; `jaxmech models` lists them)")
    g = _add_gains(s)
    g.add_argument("--switching", choices=["sat", "tanh", "sign"], default="sat", help="switching function (default sat)")
    g.add_argument("--regressor", choices=["reference", "desired"], default="reference",
                   help="Y1 built on q_r (Slotine-Li, the proof's form; default) or on q_d (Eq. 37)")
    ref = s.add_argument_group("reference")
    ref.add_argument("--reference", choices=["setpoint", "quintic", "periodic"], default="setpoint",
                     help="setpoint: constant target; quintic: smooth move q0 → target in --duration; periodic: "
                          "target + amplitude·sin(2πt/period) (default setpoint)")
    ref.add_argument("--q0", type=_floats, default=None,
                     help="initial crank angle [rad] (default: the paper's); several coordinates as 'a,b' (five_bar)")
    ref.add_argument("--qd0", type=_floats, default=0.0, help="initial crank rate [rad/s] (default 0; 'a,b' for several)")
    ref.add_argument("--target", type=_floats, default=None,
                     help="target crank angle θ_d [rad] (default: the paper's); 'a,b' for several")
    ref.add_argument("--duration", type=float, default=0.5, help="quintic move time [s] (default 0.5)")
    ref.add_argument("--amplitude", type=float, default=0.2, help="periodic amplitude [rad] (default 0.2)")
    ref.add_argument("--period", type=float, default=1.0, help="periodic period [s] (default 1)")
    ref.add_argument("--lambda-d", type=_floats, default=paper.LAMBDA_D,
                     help=f"desired multiplier λ_d [N] (default {paper.LAMBDA_D:g}); one per constraint as 'a,b'")
    ld = s.add_argument_group("loads on the sliders")
    ld.add_argument("--slider-force", type=float, default=0.0,
                    help="known force along +x on every slider (P, F_E, F_C), compensated by the controller [N]")
    ld.add_argument("--friction", type=float, default=0.0,
                    help="Coulomb coefficient μ on every slider, with the actual guide normal force; unknown to the controller")
    ld.add_argument("--viscous", type=float, default=0.0, help="viscous friction on every slider [N·s/m]")
    ld.add_argument("--smoothing", type=float, default=0.01, help="velocity scale of tanh that smooths sgn(v) [m/s]")
    num = s.add_argument_group("numerics and output")
    num.add_argument("--t-final", type=float, default=paper.T_FINAL, help=f"horizon [s] (default {paper.T_FINAL:g})")
    num.add_argument("--dt", type=float, default=None,
                     help="fixed step [s] (default: 1 ms, or less where the sliding mode is stiff: the largest of "
                          "1, 2, 5·10⁻ᵏ s within half the integrator's stability limit, e.g. 0.2 ms for the toggle)")
    num.add_argument("--integrator", choices=["auto", *INTEGRATORS], default="auto", help=INTEGRATOR_HELP)
    num.add_argument("--save-dt", type=float, default=paper.SAVE_DT,
                     help=f"output sample interval [s] (default {paper.SAVE_DT:g})")
    num.add_argument("--no-step-check", dest="step_check", action="store_false",
                     help="skip the re-run at dt/4 that checks every printed figure agrees within 2 %% (by default "
                          "it runs, and a failed check says so; summary.json step_check)")
    num.add_argument("--out", default=None, help="output folder (default ./out/simulate-MECH)")

    mc = sub.add_parser("montecarlo", help="robustness study: simulate N plants drawn from parameter spreads",
                        description="Draw N plants (relative spreads on named parameters, a friction range, "
                                    "initial-angle and load perturbations), simulate each under the nominal controller, "
                                    "and write samples.npz (per-sample parameters, metrics, status), summary.json "
                                    "(statistics, failures) and PNGs (θ envelope, histograms, settling-time scatter). "
                                    "Finished chunks are saved to OUT/chunks as they complete; rerunning the same "
                                    "command resumes from them.", epilog=EPILOG_UNITS)
    _add_mechanism(mc, names)
    mc.add_argument("--n", type=int, default=1000, help="number of samples (default 1000)")
    mc.add_argument("--spread", default="", metavar="NAME=R,...",
                    help="relative spreads, e.g. m2=0.2,mB=0.2 for ±20 %% (uniform) or σ = 20 %% (normal); with none "
                         "of --spread, --friction, --slider-force, --q0-spread: the paper's robustness study, every "
                         "body mass ±20 %% and friction μ ∈ [0, 0.5] on the sliders (as reproduce and tune --robust)")
    mc.add_argument("--distribution", choices=["uniform", "normal"], default="uniform",
                    help="shape of the relative spreads (default uniform); normal draws that make a positive "
                         "parameter ≤ 0 are rejected and redrawn, and counted in summary.json")
    mc.add_argument("--friction", default=None, metavar="LO:HI", help="Coulomb μ range on every slider, e.g. 0:0.5")
    mc.add_argument("--slider-force", default=None, metavar="LO:HI", help="range of a known load on every slider [N]")
    mc.add_argument("--q0-spread", type=float, default=0.0, help="± perturbation of the initial angle [rad]")
    mc.add_argument("--seed", type=int, default=0, help="random seed (the same seed gives the same samples on any "
                                                           "number of devices and chunk size)")
    _add_gains(mc, ("Lambda", "K", "eps"))
    mc.add_argument("--lambda-d", type=_floats, default=paper.LAMBDA_D,
                    help=f"λ_d [N] (default {paper.LAMBDA_D:g}); one per constraint as 'a,b'")
    mc.add_argument("--t-final", type=float, default=paper.T_FINAL, help=f"horizon [s] (default {paper.T_FINAL:g})")
    mc.add_argument("--dt", type=float, default=None, help="fixed step [s] (default: as for simulate)")
    mc.add_argument("--integrator", choices=["auto", *INTEGRATORS], default="auto",
                    help=INTEGRATOR_HELP + " (chosen for the nominal plant)")
    mc.add_argument("--chunk", type=int, default=None, help="samples per chunk (default: from --memory-mb)")
    mc.add_argument("--memory-mb", type=float, default=256.0, help="memory budget per chunk [MiB] (default 256)")
    mc.add_argument("--step-check", type=int, default=16, metavar="N",
                    help="re-run N of the ok samples at dt/4 and check that every figure agrees within 2 %% "
                         "(summary.json step_check; 0: no check; default 16)")
    mc.add_argument("--devices", type=int, default=None,
                    help="host CPU devices to shard over (default: one per core); ignored on GPU/TPU")
    mc.add_argument("--out", default=None, help="output folder (default ./out/montecarlo-MECH)")
    _add_distributed(mc)

    an = sub.add_parser("animate", help="GIF of the linkage moving under the controller",
                        description="Simulate MECH under the SMC (paper gains by default) and write a GIF drawn from "
                                    "the mechanism's named points: links, guides, the slider's trace and a time readout.",
                        epilog=EPILOG_UNITS)
    _add_mechanism(an, names)
    _add_gains(an, ("Lambda", "K", "eps"))
    an.add_argument("--target", type=_floats, default=None, help="θ_d [rad] (default: the paper's); 'a,b' for several")
    an.add_argument("--t-final", type=float, default=1.5, help="simulated time [s] (default 1.5)")
    an.add_argument("--fps", type=float, default=20.0, help="frames per second of simulated time (default 20)")
    an.add_argument("--out", default="motion.gif", help="GIF to write; its folder must exist (default motion.gif)")

    tu = sub.add_parser("tune", help="tune Λ, K, ε (and ᾱ) by gradient descent through the simulation (optax)",
                        description="Tune the SMC gains against a differentiable objective (tuning.Objective) by optax "
                                    "(Adam, or L-BFGS with --optimizer lbfgs), with exact gradients through the "
                                    "integrator. --robust tunes over a fixed batch of plants (masses ±20 %%, friction "
                                    "0-0.5) and reports a held-out batch. Writes gains.json, history.json, tuned.png "
                                    "and checkpoint.json (every few steps and on Ctrl-C; --resume continues "
                                    "bit-for-bit).", epilog=EPILOG_UNITS)
    _add_mechanism(tu, names)
    tu.add_argument("--objective", default="paper", help="preset: paper (settle fast, no overshoot, small force error, "
                                                           "torque ≤ the paper gains' peak), fast, gentle (default paper)")
    tu.add_argument("--weight", action="append", default=[], metavar="TERM=W",
                    help="set one term's weight in the objective, over the preset's (repeatable; W = 0 drops the term): "
                         "settling, settling_final, itse, overshoot, peak_overshoot (the largest overshoot, linear: at "
                         "W = 100, 0.1 %% costs as much as 0.1 s of settling), steady_state, force_error, effort, "
                         "chattering, torque_limit; e.g. --weight peak_overshoot=100")
    tu.add_argument("--tune", default=None,
                    help="values to tune, from Lambda,K,eps,alpha_bar,move_time (default Lambda,K,eps; with --robust also "
                         "alpha_bar, the switching amplitude that fights friction). move_time [s] turns the step to θ_d "
                         "into a minimum-jerk move of that duration (a reference prefilter; written to reference.json). "
                         "Many values: Lambda[n], K[n], eps[n], alpha_bar[n] schedule the gain over the crank angle (a cubic "
                         "B-spline with n >= 4 coefficients over the move); move_knots[n] shapes the move by n segment weights "
                         "(a spline reference over move_time). Quote the list in a shell: --tune 'Lambda[8],alpha_bar[8]'")
    tu.add_argument("--bound", action="append", default=[], metavar="NAME=LO:HI",
                    help="the bounds of one tuned value, in its units (repeatable; a schedule's or a move's name sets all "
                         "its numbers), over the defaults: " + ", ".join(f"{n} {lo:g}:{hi:g}" for n, (lo, hi) in
                                                                           DEFAULT_BOUNDS.items())
                         + ". Widen one the summary reports 'at a bound', e.g. --bound K=0:2000")
    tu.add_argument("--steps", type=int, default=40, help="optimiser steps (default 40)")
    tu.add_argument("--optimizer", choices=["adam", "lbfgs"], default="adam",
                    help="adam: Adam after gradient clipping (--lr, --clip); lbfgs: optax L-BFGS with a backtracking line "
                         "search on the loss, from the unit step, restarted along -g where it fails (its trials count as "
                         "rollouts; ignores --lr and --clip) (default adam)")
    tu.add_argument("--lr", type=float, default=0.05, help="Adam learning rate in the unconstrained space (default 0.05)")
    tu.add_argument("--clip", type=float, default=1.0, help="clip the gradient to this global norm before Adam (default 1)")
    tu.add_argument("--sample-clip", type=float, default=None, metavar="NORM",
                    help="clip each training plant's gradient to this norm before averaging, and drop plants whose "
                         "gradient is non-finite (for friction batches with stick-slip; forward mode) (default off)")
    tu.add_argument("--torque-limit", type=float, default=None,
                    help="peak |τ| limit [N·m] (default: the peak with the paper's gains on the nominal plant)")
    tu.add_argument("--robust", action="store_true", help="tune over a batch of plants: masses ±20 %%, friction μ ∈ [0, 0.5]")
    tu.add_argument("--batch", type=int, default=16, help="training plants with --robust (default 16)")
    tu.add_argument("--validation", type=int, default=64,
                    help="held-out plants (another seed) on which --robust compares paper and tuned gains (default 64)")
    tu.add_argument("--risk", choices=["mean", "cvar"], default="mean", help="batch loss: mean or CVaR (default mean)")
    tu.add_argument("--cvar-alpha", type=float, default=0.2, help="CVaR level: the worst fraction averaged (default 0.2)")
    tu.add_argument("--mode", choices=["auto", "forward", "reverse"], default="auto",
                    help="gradient mode: forward (a jvp per gain) for few gains, reverse with checkpointing for many (default auto)")
    tu.add_argument("--lambda-d", type=_floats, default=paper.LAMBDA_D,
                    help=f"λ_d [N] of the set-point (default {paper.LAMBDA_D:g}); one per constraint as 'a,b'")
    tu.add_argument("--t-final", type=float, default=paper.T_FINAL, help=f"horizon [s] (default {paper.T_FINAL:g})")
    tu.add_argument("--dt", type=float, default=None, help="fixed step [s] (default: as for simulate)")
    tu.add_argument("--integrator", choices=["auto", *INTEGRATORS], default="auto",
                    help=INTEGRATOR_HELP + " for every run; exprb43_sat takes forward-mode gradients (--mode reverse: "
                         "auto is rk4)")
    tu.add_argument("--resume", action="store_true", help="continue from OUT/checkpoint.json")
    tu.add_argument("--compare", action="store_true",
                    help="also run random search and Nelder-Mead on the same loss with the same budget in rollouts, "
                         "and plot loss against rollouts (loss_vs_rollouts.png)")
    tu.add_argument("--compare-budget", type=int, default=None, metavar="ROLLOUTS",
                    help="rollouts for each gradient-free method with --compare (default: as many as the gradient run "
                         "used; e.g. 5x that to test whether the gradient gets there with 5x fewer)")
    tu.add_argument("--devices", type=int, default=None,
                    help="host CPU devices to shard the training batch over (default 1); ignored on GPU/TPU")
    tu.add_argument("--out", default=None, help="output folder (default ./out/tune-MECH)")
    _add_distributed(tu)

    sub.add_parser("models", help="print each mechanism's model at its initial configuration",
                   description="Print, for each mechanism, its parameters, Q, M, A = LᵀML, L, N_G and λ at rest at the "
                               "paper's initial angle.", epilog=EPILOG_UNITS)
    return p


# ---------------------------------------------------------------------------------------
# Checks shared by the commands (all before anything is written)
# ---------------------------------------------------------------------------------------


def _bounds(items, names) -> dict | None:
    """``{name: (lo, hi)}`` of the ``--bound NAME=LO:HI`` options; each ``NAME`` a tuned value (or the base name of a
    tuned schedule or move, ``Lambda`` for ``Lambda[8]``); the numbers are checked with the tuned set
    (:func:`tuning.params.check`)."""
    from tuning.params import split

    from ..model import unknown_name

    valid = tuple(names) + tuple(split(n)[0] for n in names if split(n)[1] is not None)
    out = {}
    for item in items:
        name, sep, span = item.partition("=")
        lo, colon, hi = span.partition(":")
        name = name.strip()
        if not (sep and colon):
            raise ValueError(f"--bound {item}: expected NAME=LO:HI, e.g. K=0:2000")
        if name not in valid:
            raise ValueError(f"--bound {item}: " + unknown_name("tuned value", name, valid))
        numbers = []
        for text in (lo, hi):
            try:
                numbers.append(float(text))
            except ValueError:
                raise ValueError(f"--bound {item}: {text!r} is not a number") from None
        out[name] = tuple(numbers)
    return out or None


def _weights(items) -> dict:
    """``{term: weight}`` of the ``--weight TERM=W`` options, each checked (a known term, a finite ``W >= 0``)."""
    from tuning import TERMS

    from ..model import unknown_name

    out = {}
    for item in items:
        term, sep, value = item.partition("=")
        term = term.strip()
        if not sep:
            raise ValueError(f"--weight {item}: expected TERM=W, e.g. peak_overshoot=100")
        if term not in TERMS:
            raise ValueError(f"--weight {item}: " + unknown_name("objective term", term, TERMS))
        try:
            w = float(value)
        except ValueError:
            raise ValueError(f"--weight {item}: {value!r} is not a number") from None
        if not (math.isfinite(w) and w >= 0):
            raise ValueError(f"--weight {item}: the weight must be finite and >= 0")
        out[term] = w
    return out


def _positive(value, flag, strict=True):
    if not (math.isfinite(value) and (value > 0 if strict else value >= 0)):
        raise ValueError(f"--{flag}={value} " + ("is not finite" if not math.isfinite(value) else
                                                  f"must be {'> 0' if strict else '>= 0'}"))
    return value


def _at_least(value, flag, low):
    if value < low:
        raise ValueError(f"--{flag}={value} must be >= {low}")
    return value


INTEGRATOR_HELP = ("fixed-step integrator (default auto: rk4, or exprb43_sat at 1 ms where the sat law's boundary "
                   "layer is so stiff that rk4 would need a step below 5e-05 s, as the quick-return's; the choice is "
                   "printed; docs/integrators.md)")


def _step(args, mech, q_start, q_end, save_dt=None, **closed_loop):
    """``(dt, save_every, note)`` after checking the horizon, the step and the sample interval, with
    ``--integrator auto`` resolved into ``args.integrator`` (:func:`jaxmech.suggested_integrator`; RK4 under
    ``--mode reverse``: ``exprb43_sat`` takes forward-mode gradients only) and ``note`` what the progress line adds
    when auto chose other than RK4.

    No ``--dt``: :func:`jaxmech.suggested_dt` for the closed loop (``closed_loop``: its gains, reference,
    loads, switching, regressor), which accounts for the boundary layer's rate."""
    from ..simulate import MAX_STEPS, STIFF_DT, check_horizon, resolved_step, save_stride

    t_final = _positive(args.t_final, "t-final")
    auto = args.integrator == "auto"
    if auto and getattr(args, "mode", None) == "reverse":
        args.integrator = "rk4"
    suggested = args.dt is None
    integrator, dt = resolved_step(mech, q_start, q_end, args.integrator, args.dt, t_final=t_final, **closed_loop)
    args.integrator = integrator
    note = f"; auto: rk4 would need a step below {STIFF_DT:g} s" if auto and integrator != "rk4" else ""
    _positive(dt, "dt")
    save_every = 1 if save_dt is None else save_stride(t_final, dt, _positive(save_dt, "save-dt"))
    try:
        check_horizon(t_final, dt, save_every)
    except ValueError as e:
        if not suggested:
            raise
        raise ValueError(f"the suggested step dt = {dt:g} s, which keeps {integrator} stable for the closed loop's fastest "
                         f"mode along the move from {q_start} to {q_end} rad, needs {round(t_final / dt)} steps for "
                         f"--t-final {t_final:g}: beyond the limit of {MAX_STEPS}; shorten --t-final, start nearer "
                         f"the target, widen the boundary layer (--eps), or take --integrator exprb43_sat (1 ms)") from e
    return dt, save_every, note


def _gains(args):
    from ..control import GAIN_NAMES, Gains

    return Gains(**{k: getattr(args, k) for k in GAIN_NAMES if hasattr(args, k)})


def _output(path):
    from ..io import ensure_writable_dir

    return ensure_writable_dir(path)


def _shared_output(path):
    """The output folder of a command that may run over several processes: process 0 creates it, the others
    check that they see it (one error in all of them)."""
    from .. import distributed

    return distributed.shared_dir(path)


def _distributed_settings(args):
    """``(coordinator, num_processes, process_id, auto)`` from the flags (first) and the environment, checked;
    ``None`` for a run in one process.  Nothing is started here."""
    if not hasattr(args, "coordinator"):
        return None
    from ..distributed import parse_address

    values, names = {}, {}
    for key, env in DISTRIBUTED_ENV.items():
        value, names[key] = getattr(args, key), DISTRIBUTED_FLAGS[key]
        if value is None and os.environ.get(env, "").strip():
            value, names[key] = os.environ[env].strip(), env
            if key != "coordinator":
                try:
                    value = int(value)
                except ValueError:
                    raise ValueError(f"{env}={value!r} must be an integer") from None
        values[key] = value
    given = [k for k, v in values.items() if v is not None]
    if not given and not args.distributed:
        return None
    if not args.distributed and len(given) < 3:
        missing = ", ".join(DISTRIBUTED_FLAGS[k] for k in values if values[k] is None)
        raise ValueError(f"--coordinator, --num-processes and --process-id go together (or add --distributed to take "
                         f"the rest from the scheduler's environment): missing {missing}")
    n, i = values["num_processes"], values["process_id"]
    if n is not None and n < 1:
        raise ValueError(f"{names['num_processes']}={n} must be >= 1")
    if i is not None and i < 0:
        raise ValueError(f"{names['process_id']}={i} must be >= 0")
    if n is not None and i is not None and i >= n:
        raise ValueError(f"{names['process_id']}={i} must be < {names['num_processes']}={n} (process ids are 0 … {n - 1})")
    if values["coordinator"] is not None:
        parse_address(values["coordinator"])
    if not (math.isfinite(args.connect_timeout) and args.connect_timeout > 0):
        raise ValueError(f"--connect-timeout={args.connect_timeout} must be > 0")
    return values["coordinator"], n, i, bool(args.distributed)


def _settings_hash(args) -> str:
    """A hash of the command's settings, without what may differ between its processes (id, devices)."""
    skip = {"process_id", "devices", "connect_timeout", "coordinator", "distributed", "num_processes"}
    kept = {k: v for k, v in sorted(vars(args).items()) if k not in skip}
    return hashlib.sha256(json.dumps(kept, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _start_distributed(args, settings) -> None:
    """Start jax.distributed for ``settings`` (:func:`_distributed_settings`); ``ValueError`` on a bad start."""
    from .. import distributed

    coordinator, n, i, auto = settings
    if not auto:
        distributed.initialize(coordinator, n, i, config_hash=_settings_hash(args), timeout=args.connect_timeout)
        return
    import jax

    try:
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
    except (AttributeError, KeyError, ValueError):  # pragma: no cover - versions without the option
        pass
    try:
        jax.distributed.initialize(coordinator, n, i, initialization_timeout=max(1, math.ceil(args.connect_timeout)))
    except (ValueError, RuntimeError, TypeError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ValueError(f"--distributed: jax.distributed.initialize could not start from this environment ({first})") from None
    distributed.check_same(_settings_hash(args), "command line")


# ---------------------------------------------------------------------------------------
# Commands
# ---------------------------------------------------------------------------------------


def _cmd_models(args) -> int:
    import jax.numpy as jnp
    import numpy as np

    from .. import kinematics, terms
    from ..dynamics import multipliers
    from ..mechanisms import GEOMETRIES, mechanism

    import jax

    @jax.jit
    def model(mech, q):  # compiled: op by op the five mechanisms' terms take tens of seconds
        Q = kinematics.full_coordinates(mech, q)
        return (Q, terms.mass_matrix(mech, Q), kinematics.velocity_map(mech, q), terms.reduced_inertia(mech, q),
                terms.gravity_vector(mech, Q), multipliers(mech, q, jnp.zeros_like(q), jnp.zeros(mech.n)))

    np.set_printoptions(precision=6, suppress=False, linewidth=120)
    for name, geo in GEOMETRIES.items():
        mech = mechanism(name)
        q = jnp.array(geo.q0, dtype=float)
        Q, M, L, A, NG, lam = (np.asarray(x) for x in model(mech, q))
        print(f"== {name}: {geo.description}")
        print("   params: " + ", ".join(f"{k}={float(v):.6g}" for k, v in mech.params.items()))
        at = ", ".join(f"{c} = {v}" for c, v in zip(geo.coordinates[geo.n_dependent:], geo.q0))
        print(f"   Q = [{', '.join(geo.coordinates)}] = {np.asarray(Q)} at {at}")
        print(f"   M(Q) =\n{M}")
        if geo.dof == 1:
            print(f"   L = {L[:, 0]},  A = LᵀML = {float(A[0, 0]):.6g} kg·m²")
        else:
            print(f"   L =\n{L}\n   A = LᵀML [kg·m²] =\n{A}")
        print(f"   N_G = {NG},  λ at rest (U = 0) = {lam} N")
    return 0


def _cmd_simulate(args) -> int:
    import numpy as np

    from .. import metrics
    from ..convergence import REFINE, TOO_LONG, StepConvergence, compare
    from ..io import write_json, write_npz
    from ..kinematics import check_assembly
    from ..loads import Loads
    from ..mechanisms import mechanism
    from ..reference import periodic, quintic, setpoint
    from ..simulate import MAX_STEPS, check_gains, short_run_compiler_options, simulate

    mech = mechanism(args.mechanism, args.formulation, **dict(args.param))
    geo = mech.geometry
    one = lambda x: x[0] if len(x) == 1 else list(x)  # noqa: E731  a float for one coordinate
    q0 = one(geo.q0) if args.q0 is None else args.q0
    target = one(geo.q_target) if args.target is None else args.target
    qd0 = args.qd0 if np.ndim(args.qd0) or geo.dof == 1 else [args.qd0] * geo.dof
    for what, v in (("q0", q0), ("target", target), ("qd0", qd0)):
        if np.size(v) != geo.dof:
            raise ValueError(f"--{what} {v}: {mech.name} has {geo.dof} independent coordinate(s) "
                             f"{geo.coordinates[geo.n_dependent:]}")
    for what, v in (("q0", q0), ("target", target), ("qd0", qd0), ("amplitude", args.amplitude),
                    ("slider-force", args.slider_force)):
        if not np.all(np.isfinite(v)):
            raise ValueError(f"--{what} {v} is not finite")
    _check_lambda_d(args.lambda_d, mech)
    check_assembly(mech, np.atleast_1d(q0))
    if args.reference == "setpoint":
        ref = setpoint(target, args.lambda_d)
    elif args.reference == "quintic":
        ref = quintic(q0, target, _positive(args.duration, "duration"), args.lambda_d)
    else:
        ref = periodic(target, args.amplitude, _positive(args.period, "period"), args.lambda_d)
    has_loads = args.friction or args.viscous or args.slider_force
    _positive(args.friction, "friction", strict=False)
    _positive(args.viscous, "viscous", strict=False)
    _positive(args.smoothing, "smoothing")
    if has_loads and not geo.sliders:
        raise ValueError(f"{mech.name} has no sliders: --friction, --viscous and --slider-force do not apply")
    loads = Loads(slider_force=args.slider_force, coulomb=args.friction, viscous=args.viscous,
                  smoothing=args.smoothing, friction=bool(args.friction or args.viscous)) if has_loads else None
    gains = _gains(args)
    check_gains(gains, mech, args.switching)
    dt, save_every, note = _step(args, mech, q0, target, args.save_dt, gains=gains, reference=ref, loads=loads,
                                 switching=args.switching, regressor=args.regressor)
    out = _output(args.out or Path("out") / f"simulate-{mech.name}")

    n_steps = round(args.t_final / dt)
    print(f"simulating {mech.name} for {args.t_final:g} s at dt = {dt:g} s ({n_steps} {args.integrator} steps{note}) ...",
          file=sys.stderr)
    options = short_run_compiler_options(n_steps * (1 + REFINE * bool(args.step_check)))  # its check's run counted
    run = lambda h, k: simulate(mech, gains, ref, np.atleast_1d(q0), np.atleast_1d(qd0), args.t_final, h,  # noqa: E731
                                regressor=args.regressor,
                                switching=args.switching, integrator=args.integrator, save_every=k, loads=loads,
                                traced_stride=True,  # the step check's run at dt/4 shares the compilation
                                compiler_options=options)
    tracking = args.reference == "periodic"  # settling and overshoot describe a set-point or a move's end

    def figures(tr):
        return {**metrics.summary(tr), **({"tracking_error": float(metrics.tracking_error(tr))} if tracking else {})}

    traj = run(dt, save_every)
    check = None
    if args.step_check and n_steps * REFINE > MAX_STEPS:  # as converged_simulation and monte_carlo: not tried
        check = StepConvergence(dt, dt / REFINE, {}, {}, (TOO_LONG,))
    elif args.step_check:
        fine = run(dt / REFINE, save_every * REFINE)
        check = compare(figures(traj), figures(fine), dt, dt / REFINE, save_every * dt, status=traj.status)
    fields = {k: getattr(traj, k) for k in ("t", "q", "qd", "Q", "q_d", "lam", "lam_d", "lam_c", "U", "tau", "s1",
                                             "f", "x", "friction", "normal")}
    summary = {
        "mechanism": mech.name, "formulation": mech.formulation, "params": {k: float(v) for k, v in mech.params.items()},
        "gains": gains.as_dict(),
        "reference": {"kind": args.reference, "q0": q0, "target": target, "lambda_d": args.lambda_d},
        "numerics": {"t_final": args.t_final, "dt": dt, "integrator": args.integrator, "save_every": save_every,
                     "switching": args.switching, "regressor": args.regressor},
        "loads": {"slider_force": args.slider_force, "coulomb": args.friction, "viscous": args.viscous},
        "status": traj.status_message(), "t_status": float(traj.t_status),
        "metrics": figures(traj), "sliders": list(geo.sliders),
        "step_check": None if check is None else check.as_dict(),
    }
    write_npz(out / "trajectory.npz", status=traj.status, t_status=traj.t_status, **fields)
    write_json(out / "summary.json", summary)
    panels = ["theta", "tau", "s1", "lam"] + (["xB" if geo.sliders[0] == "B" else "xC"] if geo.sliders else []) + ["f1"]
    lines = {k: v for k, v in (("theta", target), ("lam", args.lambda_d)) if np.ndim(v) == 0}  # scalars: dashed lines
    from .plotting import panel_figure

    panel_figure(out / "response.png", f"{mech.name}: Λ = {_gain_text(gains.Lambda)}, K = {_gain_text(gains.K)}, "
                 f"ε = {gains.eps:g}", panels, [(mech.name, traj)], lines)
    m = summary["metrics"]
    motion = (f"tracking error (second half of the run): max |θ − θ_d| {m['tracking_error']:.3g} rad" if tracking else
              f"settling (2 %): {m['settling_time_2pct']:.3f} s, overshoot {100 * m['overshoot']:.2f} %")
    stopped = "" if traj.status_message() == "ok" else f" (of the run up to t = {float(traj.t_status):g} s, where it stopped)"
    print(f"{motion}, peak |τ| {m['peak_torque']:.4g} N·m, final |λ − λ_d| {m['force_error_final']:.3g} N{stopped}")
    if check is not None:
        print(f"step check: {check.message()}"  # advice only where the step limit, not the run, failed it
              + (f": {_rerun_hint(check.failing, check.refined_dt, args.integrator)}" if TOO_LONG in check.failing else ""))
    print(f"wrote {out / 'trajectory.npz'}, {out / 'summary.json'}, {out / 'response.png'}")
    if traj.status_message() != "ok":
        print(f"jaxmech: simulation stopped: {traj.status_message()} (results up to then are in {out})", file=sys.stderr)
        return 1
    return 0


def _rerun_hint(failing, refined_dt: float, integrator: str) -> str:
    """What to do about a step check that failed on ``failing`` (:attr:`StepConvergence.failing`)."""
    from ..convergence import TOO_LONG
    from ..integrators import SPLIT_AT_LAYER

    if TOO_LONG not in failing:
        return f"rerun with --dt {refined_dt:g}"
    return ("the run at dt/4 would exceed the step limit: shorten --t-final"
            + ("" if integrator in SPLIT_AT_LAYER else f", or take --integrator {SPLIT_AT_LAYER[0]}, stable for the "
               "boundary layer's fast mode at 1 ms"))


def _range(text, what):
    try:
        lo, hi = (float(x) for x in text.split(":"))
    except ValueError:
        raise ValueError(f"--{what} {text!r} must look like LO:HI, e.g. 0:0.5") from None
    return lo, hi


def _spreads(text):
    out = {}
    for item in filter(None, (t.strip() for t in text.split(","))):
        if "=" not in item:
            raise ValueError(f"--spread item {item!r} must look like NAME=R, e.g. m2=0.2")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError:
            raise ValueError(f"--spread item {item!r}: {v!r} is not a number") from None
    return out


def _spread_text(spread) -> str:
    """What a study varies, in words: ``m2, mB ±20 % (uniform), μ ∈ [0, 0.5]``."""
    parts = []
    by_size = {}
    for name, r in spread.relative.items():
        by_size.setdefault(r, []).append(name)
    sign = "±" if spread.distribution == "uniform" else "σ = "
    parts += [f"{', '.join(names)} {sign}{100 * r:g} %" for r, names in by_size.items()]
    if spread.friction is not None:
        parts.append(f"μ ∈ [{spread.friction[0]:g}, {spread.friction[1]:g}]")
    if spread.slider_force is not None:
        parts.append(f"slider force ∈ [{spread.slider_force[0]:g}, {spread.slider_force[1]:g}] N")
    if spread.q0:
        parts.append(f"q0 ±{spread.q0:g} rad")
    return ", ".join(parts) or "nothing varied"


def _cmd_montecarlo(args) -> int:
    import dataclasses

    import jax
    import numpy as np

    from .. import paper
    from ..io import write_json, write_npz
    from ..kinematics import check_assembly
    from ..mechanisms import mechanism
    from ..montecarlo import Spread, monte_carlo, validate_spread
    from ..reference import setpoint
    from ..simulate import check_gains
    from ..status import Status
    from .progress import ProgressBar

    mech = mechanism(args.mechanism)
    geo = mech.geometry
    _at_least(args.n, "n", 1)
    if args.chunk is not None:
        _at_least(args.chunk, "chunk", 1)
    _positive(args.memory_mb, "memory-mb")
    _at_least(args.step_check, "step-check", 0)
    if args.spread or args.friction or args.slider_force or args.q0_spread:
        spread = Spread(relative=_spreads(args.spread), distribution=args.distribution,
                        friction=_range(args.friction, "friction") if args.friction else None,
                        q0=args.q0_spread,
                        slider_force=_range(args.slider_force, "slider-force") if args.slider_force else None)
    else:  # nothing given to vary: the paper's robustness study, not N copies of the nominal plant
        spread = dataclasses.replace(paper.robustness_spread(mech), distribution=args.distribution)
    validate_spread(spread, mech)
    check_assembly(mech, geo.q0)
    _check_lambda_d(args.lambda_d, mech)
    gains = _gains(args)
    check_gains(gains, mech)
    dt, _, note = _step(args, mech, geo.q0, geo.q_target, gains=gains)  # auto: chosen for the nominal plant
    out = _shared_output(args.out or Path("out") / f"montecarlo-{mech.name}")

    processes = f" in {jax.process_count()} processes" if jax.process_count() > 1 else ""
    print(f"{args.n} samples of {mech.name} ({_spread_text(spread)}) on {len(jax.devices())} device(s){processes}, "
          f"dt = {dt:g} s ({args.integrator}{note}) ...", file=sys.stderr)
    result = monte_carlo(mech, gains, setpoint(geo.q_target, args.lambda_d), spread, args.n, args.seed,
                         t_final=args.t_final, dt=dt, integrator=args.integrator, chunk_size=args.chunk,
                         memory_mb=args.memory_mb, out_dir=out,
                         progress=ProgressBar("samples"), step_check=args.step_check)
    s = result.summary
    if jax.process_index() != 0:  # process 0 writes every file
        return 0 if s["ok"] else 1
    write_npz(out / "samples.npz", index=result.index, mu=result.mu, q0=result.q0, slider_force=result.slider_force,
              status=result.status, t_status=result.t_status, safe_dt=result.safe_dt, rejected=result.rejected,
              t_envelope=result.t_envelope,
              theta=result.theta, tau=result.tau, lam=result.lam,
              **{f"param_{k}": v for k, v in result.params.items()}, **{f"metric_{k}": v for k, v in result.metrics.items()})
    write_json(out / "summary.json", {**result.summary, "failures": result.failures()[:100],
                                      "devices": len(jax.devices()), "processes": jax.process_count()})
    from .plotting import montecarlo_figures

    montecarlo_figures(out, result, geo.q_target[0], mech.name)
    st = s["metrics"]["settling_time_2pct_final"]
    pt = s["metrics"]["peak_torque"]
    shown = lambda v: "n/a" if v is None else f"{v:.4g}"  # noqa: E731  (None: no ok sample)
    print(f"{s['ok']} ok, {s['failed']} failed, {s['rejected_draws']} rejected draws; settling (2 %) p50 {shown(st['p50'])} s, "
          f"p95 {shown(st['p95'])} s; peak |τ| p95 {shown(pt['p95'])} N·m")
    before = ~result.ok & (result.status != Status.UNSTABLE_STEP) & np.isfinite(result.safe_dt)
    if before.any():  # singular or non-finite after a flagged step (the mechanism's dead point, or the step)
        print(f"{int(before.sum())} of the failed samples had a step beyond {args.integrator}'s stability before they "
              f"failed (the largest stable step there: {float(result.safe_dt[before].min()):.3g} s)")
    if "step_check" in s:
        check = s["step_check"]
        print(f"step check ({len(check.get('samples', []))} samples at dt = {check['refined_dt']:g} s): "
              + ("converged, every figure within 2 %" if check["converged"] else
                 "NOT converged (" + ", ".join(check["failing"]) + "): " + _rerun_hint(check["failing"], check["refined_dt"], args.integrator)))
    if s["read_back"]:
        print(f"{s['read_back']} of the {s['samples']} samples read back from {out / 'chunks'} (computed by an earlier "
              "run of this study)")
    print(f"wrote {out / 'samples.npz'}, {out / 'summary.json'} and PNGs in {out}")
    return 0 if s["ok"] else 1


def _cmd_animate(args) -> int:
    import numpy as np

    from .. import paper
    from ..mechanisms import mechanism
    from ..reference import setpoint
    from ..simulate import check_gains, short_run_compiler_options, simulate, suggested_dt, suggested_integrator
    from .animate import animate

    out = Path(args.out)
    _positive(args.fps, "fps")
    _positive(args.t_final, "t-final")
    if not out.parent.is_dir():
        raise ValueError(f"output folder {str(out.parent)!r} does not exist")
    if not os.access(out.parent, os.W_OK):
        raise ValueError(f"output folder {str(out.parent)!r} is not writable")
    mech = mechanism(args.mechanism)
    geo = mech.geometry
    target = (geo.q_target[0] if geo.dof == 1 else list(geo.q_target)) if args.target is None else args.target
    if np.size(target) != geo.dof:
        raise ValueError(f"--target {target}: {mech.name} has {geo.dof} independent coordinate(s)")
    gains = _gains(args)
    check_gains(gains, mech)
    # as simulate's --integrator auto: the quick-return's layer would hold RK4 at 5e-7 s (3 M steps for 1.5 s)
    integrator = suggested_integrator(mech, geo.q0, target, gains=gains, t_final=args.t_final)
    dt = suggested_dt(mech, geo.q0, target, integrator, gains=gains, t_final=args.t_final)
    frame_steps = max(1, round(1.0 / (args.fps * dt)))
    t_final = max(1, round(args.t_final / dt) // frame_steps) * frame_steps * dt
    traj = simulate(mech, gains, setpoint(target, paper.LAMBDA_D), t_final=t_final, dt=dt, save_every=frame_steps,
                    integrator=integrator,
                    compiler_options=short_run_compiler_options(round(t_final / dt)))
    animate(mech, traj, out, fps=args.fps,
            title=f"{mech.name}: Λ = {_gain_text(gains.Lambda)}, K = {_gain_text(gains.K)}, ε = {gains.eps:g}")
    print(f"wrote {out} ({len(traj.t)} frames; {round(t_final / dt)} {integrator} steps of {dt:g} s)")
    if traj.status_message() != "ok":
        print(f"jaxmech: simulation stopped: {traj.status_message()} (the frames up to then are in {out})",
              file=sys.stderr)
        return 1
    return 0


QUICK_TUNE_ROLLOUTS = 256
"""``jaxmech tune`` compiles its training and its converged runs with :func:`jaxmech.quick_compiler_options` where
its steps times its plants are at most this: then compiling is the larger part of the command.  Measured 2026-12-25
(fresh processes, empty caches, the slider-crank's defaults, 40 steps): the nominal plant 23.6 → 18.5 s; 16 plants
(``--robust``, 640 in all) 42.1 → 39.6 s, the first step 2.2× faster, but the cumulative rate at the 40th
368 → 316 rollouts/s: past about 640 the default's faster program pays for its compilation."""


def _cmd_tune(args) -> int:
    import numpy as np

    from tuning import Objective, check_options, check_preset, default_optimizer, lbfgs_optimizer, tune, validate
    from tuning.params import describe_at_bounds, from_gains

    from .. import metrics, paper
    from ..convergence import TOO_LONG, converged_simulation
    from ..io import write_json
    from ..mechanisms import mechanism
    from ..reference import setpoint
    from ..simulate import short_run_compiler_options
    from .progress import print_tuning_step

    mech = mechanism(args.mechanism)
    geo = mech.geometry
    _check_lambda_d(args.lambda_d, mech)
    ref = setpoint(geo.q_target, args.lambda_d)  # paper.reference(mech) at the default λ_d
    default_names = "Lambda,K,eps,alpha_bar" if args.robust else "Lambda,K,eps"
    names = tuple(n.strip() for n in (args.tune or default_names).split(",") if n.strip())
    spread = paper.robustness_spread(mech) if args.robust else None
    given_bounds = _bounds(args.bound, names)
    bounds, _ = check_options(mech, names, given_bounds, args.steps, spread, args.batch, args.risk, args.cvar_alpha,
                              args.mode, args.sample_clip, "rk4" if args.integrator == "auto" else args.integrator)
    from_gains(paper.GAINS, names, bounds)  # the paper's gains, where tuning starts, inside the bounds
    check_preset(args.objective)
    weights = _weights(args.weight)
    _positive(args.lr, "lr")
    _positive(args.clip, "clip")
    _at_least(args.validation, "validation", 1)
    if args.compare_budget is not None:
        _at_least(args.compare_budget, "compare-budget", 1)
    if args.torque_limit is not None:
        _positive(args.torque_limit, "torque-limit")
    dt, save_every, note = _step(args, mech, geo.q0, geo.q_target, paper.SAVE_DT)  # the paper's gains, where tuning starts
    out = _shared_output(args.out or Path("out") / f"tune-{mech.name}")
    n_plants = args.batch if spread is not None else 1
    quick = short_run_compiler_options(args.steps * n_plants, QUICK_TUNE_ROLLOUTS)
    plants = f"{args.batch} plants" if spread is not None else "the nominal plant"
    print(f"tuning {', '.join(names)} of {mech.name} on {plants}, {args.t_final:g} s at dt = {dt:g} s "
          f"({round(args.t_final / dt)} {args.integrator} steps{note}) ...", file=sys.stderr)
    before, before_check = converged_simulation(mech, paper.GAINS, ref, t_final=args.t_final, dt=dt, save_every=save_every,
                                                integrator=args.integrator, compiler_options=quick)
    limit = args.torque_limit if args.torque_limit is not None else float(metrics.peak_torque(before))
    objective = Objective.preset(args.objective, torque_limit=limit).with_weights(**weights)
    optimizer = lbfgs_optimizer() if args.optimizer == "lbfgs" else default_optimizer(args.lr, args.clip)
    import jax

    writer = jax.process_index() == 0  # with several processes, process 0 writes every file

    result = tune(mech, objective, ref, names=names, bounds=given_bounds, init=paper.GAINS, steps=args.steps,
                  optimizer=optimizer, spread=spread,
                  batch=args.batch, risk=args.risk, cvar_alpha=args.cvar_alpha, mode=args.mode, t_final=args.t_final,
                  dt=dt, out_dir=out, resume=args.resume, sample_clip=args.sample_clip, progress=print_tuning_step,
                  integrator=args.integrator, compiler_options=quick)
    g = result.gains
    gains = g.as_dict()
    # the reported figures at a step where they are converged (the tuned layer may need a finer one than training)
    after, after_check = converged_simulation(mech, g, result.reference, t_final=args.t_final, dt=dt, save_every=save_every,
                                              integrator=args.integrator, compiler_options=quick)
    written = [out / "gains.json"]
    if writer:
        write_json(out / "gains.json", gains)
    if result.reference.kind != ref.kind and writer:  # the tuned gains go with a shaped reference (move_time, move_knots[n])
        r = result.reference
        write_json(out / "reference.json", {"kind": r.kind, "q_start": np.asarray(r.q_start).tolist(),
                                            "q_end": np.asarray(r.q_end).tolist(), "duration": float(r.duration),
                                            "lambda_d": np.asarray(r.lambda_d).tolist(),
                                            **({"points": np.asarray(r.points).tolist()} if r.kind == "spline" else {})})
        written.append(out / "reference.json")
    from .plotting import heldout_figure, loss_figure, panel_figure

    comparison = _compare(mech, objective, ref, names, bounds, result, spread, args, dt, out) if args.compare and writer else None
    written += [out / "history.json", out / "tuned.png", out / "loss.png"]
    heldout = None
    if spread is not None:
        print(f"held-out validation: {args.validation} plants (seed 1), paper and tuned gains ...", file=sys.stderr)
        runs = validate.held_out(mech, {"paper gains": paper.GAINS, "tuned": (g, result.reference)}, spread, ref,
                                 n=args.validation, seed=1, t_final=args.t_final, dt=min(before_check.dt, after_check.dt),
                                 integrator=args.integrator)
        heldout = validate.compare(runs)
        if writer:
            heldout_figure(out / "heldout_envelope.png", runs, geo.q_target[0], f"{mech.name}, paper against tuned")
        written.append(out / "heldout_envelope.png")
    if not writer:
        return 0
    write_json(out / "history.json", {"history": result.history, "objective": objective.weights, "torque_limit": limit,
                                      "names": list(names), "at_bounds": result.at_bounds, "before": metrics.summary(before),
                                      "after": metrics.summary(after), "comparison": comparison, "held_out": heldout,
                                      "step_check": {"training": result.step_check, "before": before_check.as_dict(),
                                                     "after": after_check.as_dict()}})
    panel_figure(out / "tuned.png", f"{mech.name}: paper gains against tuned", ["theta", "tau", "s1", "lam"],
                 [("paper gains", before), ("tuned", after)],
                 {**({"theta": geo.q_target[0]} if geo.dof == 1 else {}),
                  **({"lam": args.lambda_d} if np.ndim(args.lambda_d) == 0 else {})})
    loss_figure(out / "loss.png", result.history, f"{mech.name}: training loss ({args.objective})")
    b, a = metrics.summary(before), metrics.summary(after)
    move = f", move_time={float(result.reference.duration):.4g} s" if result.reference.kind != ref.kind else ""
    shown = {k: (f"{v:.4g}" if isinstance(v, float) else _gain_text(v) if isinstance(v, list)
                 else f"schedule [{min(v['values']):.4g} … {max(v['values']):.4g}]") for k, v in gains.items()}
    # the step as the progress lines number it (from 1; history.json's "step" and "best_step" count from 0)
    which = ("no step taken: the initial gains" if result.best_step is None else
             f"best training loss, step {result.best_step + 1}/{len(result.history)}")
    print(f"tuned ({which}) {', '.join(f'{k}={v}' for k, v in shown.items())}{move}")
    if result.at_bounds:
        print("at a bound, where the gradient no longer moves it (--bound NAME=LO:HI widens a bound): "
              + describe_at_bounds(result.at_bounds))
    train = result.step_check
    print(f"training step check (best iterate's losses at dt = {train['dt']:g} s against {train['refined_dt']:g} s): "
          + ("converged" if train["converged"] else "NOT converged")
          + (f" ({TOO_LONG}): " + _rerun_hint(train["failing"], train["refined_dt"], args.integrator)
             if TOO_LONG in train.get("failing", ()) else "")
          + (f", {len(train['rejected'])} better iterate(s) rejected" if train["rejected"] else ""))
    print(f"settling (2 %): {b['settling_time_2pct']:.3f} → {a['settling_time_2pct']:.3f} s; overshoot "
          f"{100 * b['overshoot']:.2f} → {100 * a['overshoot']:.2f} %; peak |τ| {b['peak_torque']:.4g} → {a['peak_torque']:.4g} N·m"
          f" (at dt = {before_check.dt:g} → {after_check.dt:g} s)")
    for label, check in (("paper gains", before_check), ("tuned", after_check)):
        print(f"step check, {label}: {check.message()}")
    if heldout is not None:
        for label, row in heldout.items():
            change = "" if label == "paper gains" else " (" + ", ".join(
                f"{k} {100 * row[f'change_{k}']:+.1f} %" for k in ("settling_time_2pct_final", "peak_torque")
                if row.get(f"change_{k}") is not None) + ")"
            print(f"held-out {label}: p95 settling {row['p95_settling_time_2pct']:.3f} s (θ_d band), "
                  f"{row['p95_settling_time_2pct_final']:.3f} s (final-value band), p95 peak |τ| "
                  f"{row['p95_peak_torque']:.4g} N·m, p95 force error {row['p95_force_error_rms']:.4g} N rms "
                  f"({row['p95_force_error_final']:.3g} N final){change}; {row['failed']} of {row['ok'] + row['failed']} "
                  f"plants failed; dt = {row['dt']:g} s")
            fine = row["p95_at_refined_dt"]
            print(f"  at dt = {row['refined_dt']:g} s: p95 settling {fine['settling_time_2pct']:.3f} s (θ_d band), "
                  f"{fine['settling_time_2pct_final']:.3f} s (final-value band), p95 peak |τ| {fine['peak_torque']:.4g} N·m; "
                  + ("every plant's figures agree within 2 %" if row["converged"] else
                     "NOT converged: " + ", ".join(row["step_check"]["failing"] or ["runs not ok"])))
    print("wrote " + ", ".join(str(p) for p in written))
    return 0


def _compare(mech, objective, ref, names, bounds, result, spread, args, dt, out):
    """Random search and Nelder–Mead with the gradient run's budget; a loss-against-rollouts figure."""
    import jax

    from tuning import DEFAULT_SURROGATE, compare, make_loss, training_plants
    from tuning import params as gainparams

    from .plotting import loss_figure

    draws = training_plants(mech, spread, args.batch if spread is not None else 1, 0)
    per_eval = int(draws["mu"].shape[0])
    loss, _ = make_loss(mech, objective, ref, names, bounds, result.initial, draws, t_final=args.t_final, dt=dt,
                        risk=args.risk, cvar_alpha=args.cvar_alpha, friction=spread is not None and spread.friction is not None,
                        surrogate=DEFAULT_SURROGATE, integrator=args.integrator)  # the loss tune() descended
    f = jax.jit(loss)
    budget_gradient = result.history[-1]["rollouts"] if result.history else per_eval
    budget = args.compare_budget or budget_gradient
    evaluations = max(1, budget // per_eval)
    print(f"gradient-free baselines: {evaluations} loss evaluations each ({budget} rollouts) ...", file=sys.stderr)
    z0 = gainparams.from_gains(result.initial, names, bounds, result.history[0]["gains"].get("move_time") if result.history else None)
    label = f"gradient ({'L-BFGS' if args.optimizer == 'lbfgs' else 'Adam'}, {result.mode} mode)"
    runs = {label: [(h["rollouts"], min(x["loss"] for x in result.history[: k + 1])) for k, h in enumerate(result.history)],
            "random search": list(compare.random_search(f, gainparams.total_size(names), evaluations, per_eval=per_eval)),
            "Nelder-Mead": list(compare.nelder_mead(f, z0, evaluations, per_eval=per_eval))}
    loss_figure(out / "loss_vs_rollouts.png", result.history, f"{mech.name}: equal budget in rollouts", runs)
    best = {k: v[-1][1] for k, v in runs.items()}
    print(f"best loss (gradient {budget_gradient} rollouts, gradient-free {budget} each): " + ", ".join(f"{k} {v:.4g}" for k, v in best.items()))
    target = min(v for k, v in best.items() if not k.startswith("gradient"))
    reach = {k: next((r for r, v in pts if v <= target), None) for k, pts in runs.items()}
    print(f"rollouts to reach the best gradient-free loss {target:.4g}: "
          + ", ".join(f"{k} {'not reached' if r is None else r}" for k, r in reach.items()))
    return {"budget_rollouts": budget, "curves": runs, "best": best, "target": target, "rollouts_to_reach": reach}


def _cmd_reproduce(args) -> int:
    from .reproduce import reproduce

    reproduce(args.out, progress=lambda msg: print(msg, file=sys.stderr, flush=True), draws=args.draws,
              tune_steps=args.tune_steps, tuned_dir=args.tuned)
    return 0


@contextlib.contextmanager
def _quiet_unless_writer(command):
    """Processes other than 0 of a run over several processes print nothing (their errors are printed after)."""
    if command not in ("montecarlo", "tune"):
        yield
        return
    import jax

    if jax.process_index() == 0:
        yield
        return
    with open(os.devnull, "w") as null, contextlib.redirect_stdout(null), contextlib.redirect_stderr(null):
        yield


COMMANDS = {"reproduce": _cmd_reproduce, "simulate": _cmd_simulate, "montecarlo": _cmd_montecarlo,
            "animate": _cmd_animate, "tune": _cmd_tune, "models": _cmd_models}


def main(argv=None) -> int:
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:  # --help (0) or a usage error (2), already printed
        return int(exc.code or 0)
    if getattr(args, "devices", None) is not None and args.devices < 1:
        print(f"jaxmech: error: --devices={args.devices} must be >= 1", file=sys.stderr)
        return 2
    try:
        settings = _distributed_settings(args)
    except ValueError as exc:
        print(f"jaxmech: error: {exc}", file=sys.stderr)
        return 2
    _setup_jax(devices=getattr(args, "devices", None) or (os.cpu_count() if args.command in ("montecarlo", "reproduce") else None))
    warnings.showwarning = _warning_line
    try:
        if settings is not None:
            _start_distributed(args, settings)
        if args.command in ("simulate", "montecarlo", "tune"):  # they draw figures once their runs are done:
            # matplotlib's import (0.8 s) on a thread, beside their XLA compilation (which releases the GIL)
            in_background(lambda: importlib.import_module(f"{__package__}.plotting"))
        with _quiet_unless_writer(args.command):
            return COMMANDS[args.command](args)
    except ValueError as exc:
        print(f"jaxmech: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:
        return 0
    except KeyboardInterrupt:
        print("jaxmech: interrupted", file=sys.stderr)
        return 130


def run() -> None:
    """The ``jaxmech`` command (console script and ``python -m jaxmech``): :func:`main`, then :func:`end`."""
    end(main())


def end(rc: int) -> None:
    """End the process with status ``rc`` without the interpreter's teardown and without JAX's exit handler, which
    frees every compiled program and cache one by one (2.8 s after ``jaxmech reproduce``; with Python's teardown
    0.5 s after a 10,000-sample study: docs/performance.md).  What that handler also does is done here: wait for
    JAX's pending effects and shut ``jax.distributed`` down (nothing when it was not started); the other exit handlers
    (matplotlib's) run; stdout and stderr are flushed.  Every file a command writes is closed by then."""
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (BrokenPipeError, ValueError):  # a reader that went away, or a stream already closed
            pass
    if "jax" in sys.modules:  # not imported by --help or a usage error
        import jax

        jax.effects_barrier()
        jax.distributed.shutdown()
        jax_exit = getattr(sys.modules.get("jax._src.api"), "clean_up", None)
        if jax_exit is not None:
            atexit.unregister(jax_exit)
    atexit._run_exitfuncs()
    os._exit(rc)


if __name__ == "__main__":
    run()
