"""The benchmark script's --quick mode runs and writes its JSON and table (format only, no timing asserted)."""

import json
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_quick_benchmark_output_format(tmp_path):
    p = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "run.py"), "--quick", "--only",
                        "closed_form,single,horizon", "--out", str(tmp_path)],
                       capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    (record_path,) = tmp_path.glob("*.json")
    record = json.loads(record_path.read_text())
    assert {"python", "jax", "numpy", "scipy", "cpu"} <= set(record["environment"])
    benches = {r["bench"] for r in record["rows"]}
    assert benches == {"closed_form", "single", "horizon"}
    assert {g["goal"] for g in record["goals"]}  # each section checks its goals
    for r in record["rows"]:
        if "median_s" in r:
            assert r["min_s"] <= r["median_s"] <= r["max_s"]
    table = (tmp_path / "latest.md").read_text()
    assert table.startswith("# jaxmech benchmarks (quick") and "| section | configuration | median |" in table and "| goal | measured |" in table


def test_loop_bodies_count_one_iteration_per_sample():
    """benchmarks/opcount.py's loop count (the reverse-mode step's cost in its gradient row) on a loop whose body is
    known: y ← 3y + sin y over 64 samples is two arithmetic operations and one transcendental per sample."""
    import jax
    import jax.numpy as jnp

    sys.path.insert(0, str(ROOT / "benchmarks"))
    import opcount

    loop = jax.jit(lambda x: jax.lax.fori_loop(0, 10, lambda i, y: y * 3.0 + jnp.sin(y), x))
    (body,) = opcount.loop_bodies(loop.lower(jnp.ones(64)).compile().as_text(), 64)
    assert (body["arithmetic"], body["transcendental"], body["total"]) == (2, 1, 3) and body["fusions"] >= 1
    inner = lambda y: jax.lax.fori_loop(0, 5, lambda j, z: jnp.sin(z * z), y)  # noqa: E731
    nested = jax.jit(lambda x: jax.lax.fori_loop(0, 3, lambda i, y: inner(y), x))
    bodies = opcount.loop_bodies(nested.lower(jnp.ones(64)).compile().as_text(), 64)
    assert len(bodies) == 2 and bodies[0]["total"] == 2  # both loops found; the inner body's z·z and sin, once each
