"""Scalar operations per closed-loop right-hand side, counted from the compiled program.

``python benchmarks/opcount.py`` prints, for each mechanism and for both derivations of the closed loop
(:mod:`jaxmech.closed_loop`: ``"lean"``, what ``simulate`` runs, and ``"array"``, the array code), the
operations one sample's right-hand side executes, and writes them to ``benchmarks/results/opcount.json``.

What is counted: the right-hand side ``q̈(t, q, q̇)`` exactly as the rollout builds it (scalarised by
:func:`jaxmech._scalarize.scalarize`, ``vmap``-ed over a batch of states, the controller knowing
the plant, the paper's set-point and ``λ_d = 15``, no loads) is compiled by XLA:CPU; in the
optimised HLO every instruction inside a fused computation whose shape carries the batch dimension
is one operation per sample for each of its elements (a ``(2, B)`` divide is two).  That counts the
work XLA really emits, including what it copies into several kernels.  Instructions are grouped as

* ``arithmetic``: add, subtract, multiply, divide, negate, abs, max/min/clamp, floor/ceil/round, sign;
* ``transcendental``: sqrt, rsqrt, exp, log, tanh, sine, cosine, atan2, power, …;
* ``logic``: compare, select, and/or/not, is-finite, shifts and bit casts (the branch-free parts of
  the vectorised trigonometry);

and data movement (parameters, constants, broadcasts, bitcasts, slices, concatenates) is not counted.
Operations on the batch-independent parameters (``f64[]``, done once per batch) are reported apart.

Two variants: ``polynomial`` is the program that runs (sin/cos as :mod:`jaxmech.trig`'s vectorised
polynomials, dozens of operations each); ``native`` compiles the same model with XLA's own
``sine``/``cosine``/``atan2`` (one instruction each), so it counts the model's own arithmetic.
"""

from __future__ import annotations

import json
import math
import re
from collections import Counter
from contextlib import nullcontext
from pathlib import Path

import jax
import jax.numpy as jnp

ARITHMETIC = {"add", "subtract", "multiply", "divide", "negate", "abs", "maximum", "minimum", "clamp", "floor", "ceil",
              "round-nearest-even", "round-nearest-afz", "sign", "remainder"}
TRANSCENDENTAL = {"sqrt", "rsqrt", "cbrt", "exponential", "exponential-minus-one", "log", "log-plus-one", "logistic",
                  "tanh", "sine", "cosine", "tan", "atan2", "power", "erf"}
LOGIC = {"compare", "select", "and", "or", "not", "xor", "is-finite", "shift-right-arithmetic", "shift-right-logical",
         "shift-left", "bitcast-convert", "convert", "popcnt", "count-leading-zeros"}
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%\S+\s*=\s*(\w+)\[([\d,]*)\][^ ]*\s+([a-z][a-z\-]*)\(")


def count_hlo(hlo_text: str, batch: int) -> dict:
    """Operations in the fused computations of an optimised HLO module (see the module docstring)."""
    per_sample, shared = Counter(), Counter()
    in_fusion = False
    for line in hlo_text.splitlines():
        if not line.startswith(" "):
            in_fusion = line.startswith("%fused_computation") or line.startswith("%wrapped_")
            continue
        m = _INSTRUCTION.match(line)
        if not (in_fusion and m):
            continue
        _, dims, opcode = m.groups()
        shape = [int(d) for d in dims.split(",") if d]
        if batch in shape:
            per_sample[opcode] += math.prod(shape) // batch
        else:
            shared[opcode] += 1

    def group(c):
        out = {"arithmetic": sum(v for k, v in c.items() if k in ARITHMETIC),
               "transcendental": sum(v for k, v in c.items() if k in TRANSCENDENTAL),
               "logic": sum(v for k, v in c.items() if k in LOGIC),
               "divide": c["divide"], "sqrt": c["sqrt"] + c["rsqrt"]}
        out["total"] = out["arithmetic"] + out["transcendental"] + out["logic"]
        return out

    return {"per_sample": group(per_sample), "batch_independent": group(shared), "opcodes": dict(per_sample)}


def rhs_hlo(mech, derivation: str = "lean", batch: int = 1024, native: bool = False, regressor: str = "reference",
            switching: str = "sat", loads=None) -> str:
    """The optimised HLO of the fused, vmapped closed-loop right-hand side that ``simulate`` steps."""
    import jaxmech as jm
    from jaxmech._scalarize import native_transcendentals, scalarize

    system = jm.ClosedLoop(mech, None, jm.Gains(Lambda=5.0, K=20.0, eps=0.05), jm.setpoint(mech.geometry.q_target, 15.0),
                           loads, regressor, switching, derivation=derivation)
    fused = jax.vmap(scalarize(jm.acceleration), in_axes=(None, None, 0, 0))
    q = jnp.full((batch, mech.dof), mech.geometry.q0[0])
    with native_transcendentals() if native else nullcontext():
        return jax.jit(fused).lower(system, 0.1, q, jnp.zeros_like(q)).compile().as_text()


def rhs_operations(mech, derivation: str = "lean", batch: int = 1024, native: bool = False, **kwargs) -> dict:
    """:func:`count_hlo` of :func:`rhs_hlo`."""
    return count_hlo(rhs_hlo(mech, derivation, batch, native, **kwargs), batch)


def count_rhs(name: str, derivation: str = "lean") -> dict:
    """Per-sample operations of one right-hand side of the mechanism ``name``, as ``simulate`` runs it.

    ``arithmetic``, ``transcendental``, ``logic``, ``divide``, ``sqrt``, ``total``: the program that runs
    (trigonometry as polynomials); ``model_total``: the same model with XLA's own sin/cos/asin/atan2 (one
    operation each), i.e. the model's own arithmetic.
    """
    import jaxmech as jm

    mech = jm.mechanism(name)
    counts = rhs_operations(mech, derivation)["per_sample"]
    return {**counts, "model_total": rhs_operations(mech, derivation, native=True)["per_sample"]["total"]}


def loop_bodies(hlo_text: str, batch: int) -> list[dict]:
    """Each ``while`` loop body of an optimised HLO module: its kernels (``fusions``) and :func:`count_hlo` of the
    fused computations they call (one iteration; per sample where a shape carries the batch), largest first."""
    computations, name = {}, None
    for line in hlo_text.splitlines():
        if line and not line.startswith(" ") and "{" in line:
            name = line.split()[1] if line.startswith("ENTRY") else line.split()[0]
            computations[name] = []
        elif name is not None and line.startswith(" "):
            computations[name].append(line)
    bodies = []
    for lines in computations.values():
        for line in lines:
            body = re.search(r" while\(.*body=(%[\w.\-]+)", line)
            if not body:
                continue
            called = [re.search(r"calls=(%[\w.\-]+)", x).group(1) for x in computations.get(body.group(1), [])
                      if " fusion(" in x]
            text = "\n".join(f"{c} {{\n" + "\n".join(computations[c]) + "\n}" for c in called)
            bodies.append({"fusions": len(called), **count_hlo(text, batch)["per_sample"]})
    return sorted(bodies, key=lambda b: -b["total"])


def three_gain_loss(batch: int, steps: int, masses=None):
    """``(loss(x, checkpoint=False), x0)``: the benchmarks' 3-gain loss (``x = (Λ, K, ε)``, the paper's gains at
    ``x0``) over ``batch`` slider-crank plants whose ``m2`` is ``masses`` (default: 0.8–1.2× the nominal), ``steps``
    steps of 1 ms, the controller on the nominal model: the ITAE-like tracking error plus a force-error term."""
    import jaxmech as jm
    from jaxmech import paper

    mech = jm.mechanism("slider_crank")
    masses = jnp.linspace(0.8, 1.2, batch) * mech.params["m2"] if masses is None else masses
    ref, target, dt = paper.reference(mech), mech.geometry.q_target[0], 1e-3

    def loss(x, checkpoint=False):
        gains = jm.Gains(Lambda=x[0], K=x[1], eps=x[2])

        def one(m2):
            tr = jm.simulate(mech.with_params(m2=m2), gains, ref, mech.geometry.q0, [0.0], steps * dt, dt,
                             save_every=10, controller=mech, checkpoint=checkpoint)
            return jnp.mean(tr.t * (tr.q[:, 0] - target) ** 2) + 1e-3 * jnp.mean((tr.lam - tr.lam_d) ** 2)

        return jnp.mean(jax.vmap(one)(masses))

    return loss, jnp.array([paper.GAINS.Lambda, paper.GAINS.K, paper.GAINS.eps])


def gradient_loop(batch: int = 16, steps: int = 100) -> dict:
    """Kernels and per-sample operations of one step of the slider-crank's rollout loop, forward and in the
    checkpointed reverse pass, for the gradient of :func:`three_gain_loss` (``benchmarks/run.py``'s ``gradient``
    row): what a reverse-mode step executes beside a forward one (the reverse pass recomputes the step, then
    transposes it)."""
    loss, x = three_gain_loss(batch, steps)
    programs = {"forward": jax.jit(loss), "reverse": jax.jit(jax.grad(lambda x: loss(x, checkpoint=True)))}
    return {k: loop_bodies(f.lower(x).compile().as_text(), batch)[0] for k, f in programs.items()}


def table(names=("slider_crank", "quick_return", "toggle", "four_bar", "five_bar"), derivations=("array", "lean"),
          variants=(False, True)) -> list[dict]:
    """One row per mechanism, derivation and trigonometry variant: per-sample operations of a right-hand side."""
    import jaxmech as jm

    rows = []
    for name in names:
        mech = jm.mechanism(name)
        for derivation in derivations:
            for native in variants:
                c = rhs_operations(mech, derivation, native=native)
                rows.append({"mechanism": name, "derivation": derivation, "trig": "native" if native else "polynomial",
                             **c["per_sample"], "batch_independent": c["batch_independent"]["total"]})
    return rows


def main(argv=None):
    import argparse

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"), help="results folder")
    ap.add_argument("--lean-only", action="store_true", help="only the lean derivation (faster)")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", True)
    loop = gradient_loop()
    for k, b in loop.items():
        print(f"slider-crank rollout step, 3-gain gradient's {k:7s} loop: {b['fusions']:4d} kernels, {b['total']:6d} "
              "operations per sample")
    print(f"the reverse step executes {loop['reverse']['total'] / loop['forward']['total']:.1f}x the forward step's "
          "operations")
    rows = table(derivations=("lean",) if args.lean_only else ("array", "lean"))
    print(f"{'mechanism':13s} {'derivation':10s} {'trig':10s} {'arith':>6s} {'transc':>6s} {'logic':>6s} {'total':>6s} "
          f"{'div':>4s} {'sqrt':>4s} {'shared':>6s}")
    for r in rows:
        print(f"{r['mechanism']:13s} {r['derivation']:10s} {r['trig']:10s} {r['arithmetic']:6d} {r['transcendental']:6d} "
              f"{r['logic']:6d} {r['total']:6d} {r['divide']:4d} {r['sqrt']:4d} {r['batch_independent']:6d}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    record = {"jax": jax.__version__, "rows": rows, "gradient_loop": loop}
    (out / "opcount.json").write_text(json.dumps(record, indent=1))
    print(f"wrote {out / 'opcount.json'}")


if __name__ == "__main__":
    main()
