"""Every code block in the README and docs runs, and the examples run on a tiny horizon."""

import re
import runpy
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


def _python_blocks():
    for path in DOCS:
        for k, block in enumerate(re.findall(r"```python\n(.*?)```", path.read_text(), re.S)):
            yield pytest.param(block, id=f"{path.name}-{k}")


@pytest.mark.parametrize("block", list(_python_blocks()))
def test_code_blocks_run(block, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    exec(compile(block, "<doc>", "exec"), {"__name__": "__doc__"})


@pytest.mark.parametrize("script,args", [
    ("single_simulation.py", ["--t-final", "0.05"]),
    ("mass_sweep.py", ["--t-final", "0.05", "--n", "4"]),
    ("robust_tuning.py", ["--t-final", "0.1", "--steps", "2", "--batch", "2"]),
])
def test_examples_run(script, args, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "argv", [script, *args])
    runpy.run_path(str(ROOT / "examples" / script), run_name="__main__")
    assert any(tmp_path.rglob("*.png"))
