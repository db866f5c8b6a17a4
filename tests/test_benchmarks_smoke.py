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
