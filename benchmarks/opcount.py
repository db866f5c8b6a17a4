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
    rows = table(derivations=("lean",) if args.lean_only else ("array", "lean"))
    print(f"{'mechanism':13s} {'derivation':10s} {'trig':10s} {'arith':>6s} {'transc':>6s} {'logic':>6s} {'total':>6s} "
          f"{'div':>4s} {'sqrt':>4s} {'shared':>6s}")
    for r in rows:
        print(f"{r['mechanism']:13s} {r['derivation']:10s} {r['trig']:10s} {r['arithmetic']:6d} {r['transcendental']:6d} "
              f"{r['logic']:6d} {r['total']:6d} {r['divide']:4d} {r['sqrt']:4d} {r['batch_independent']:6d}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "opcount.json").write_text(json.dumps({"jax": jax.__version__, "rows": rows}, indent=1))
    print(f"wrote {out / 'opcount.json'}")


if __name__ == "__main__":
    main()
