"""The distributed runtime's overhead: one Monte-Carlo study on 1 process × 2 devices against 2 processes × 1 device.

``python benchmarks/distributed.py [--n 256] [--t-final 1.0] [--repeats 3] [--out benchmarks/results/distributed.json]``

Both layouts shard the same study (slider-crank, masses ±20 %, friction μ ∈ [0, 0.5], RK4 at 1 ms, float64,
``step_check=0``) over two host CPU devices; the second puts each device in a process of its own, started
with :func:`jaxmech.distributed.initialize` on 127.0.0.1 (gloo collectives between the processes).  Each
launch times, in process 0:

* ``start_s``: from the interpreter's start to the runtime being up (imports, the rendezvous, jax.distributed);
* ``first_s``: the first study of one chunk (tracing and compiling the chunk runner; no persistent compilation
  cache, which JAX does not fill for a computation over several processes);
* ``run_s``: the whole study, ``--n`` samples in chunks of ``--n / 4`` (compiled; draws, the sharded runs, the
  gathers of every chunk's results to every process);

and the parent the launch's wall time.  Launches of the two layouts alternate, ``--repeats`` times each, so
that both see the same (possibly loaded) machine; the table gives medians and the ratios 2 × 1 over 1 × 2.
The per-sample results of the two layouts are compared (the largest difference of any metric is printed).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def worker(a) -> None:
    t0 = time.perf_counter()
    sys.path.insert(0, str(ROOT))
    from jaxmech.apps.cli import _setup_jax

    _setup_jax(devices=a.devices)
    import numpy as np

    import jaxmech as jm
    from jaxmech import distributed

    if a.num_processes > 1:
        distributed.initialize(a.coordinator, a.num_processes, a.process_id, timeout=120)
    import jax

    assert len(jax.devices()) == 2, jax.devices()
    start = time.perf_counter() - t0
    mech = jm.mechanism("slider_crank")
    study = dict(mech=mech, gains=jm.Gains(), reference=jm.setpoint(mech.geometry.q_target, 15.0),
                 spread=jm.Spread(relative={"m2": 0.2, "mB": 0.2}, friction=(0.0, 0.5)), seed=0, t_final=a.t_final,
                 dt=1e-3, step_check=0, chunk_size=max(2, a.n // 4))
    t = time.perf_counter()
    jm.monte_carlo(n=study["chunk_size"], **study)
    first = time.perf_counter() - t
    t = time.perf_counter()
    result = jm.monte_carlo(n=a.n, **study)
    run = time.perf_counter() - t
    if distributed.is_writer():
        np.savez(a.samples, **{k: v for k, v in result.metrics.items()})
        print("RESULT " + json.dumps({"start_s": start, "first_s": first, "run_s": run, "ok": int(result.ok.sum())}),
              flush=True)


def _difference(a, b) -> float:
    """The largest ``|a - b|`` where both are finite; inf where a NaN or an infinity is not in both."""
    import numpy as np

    both = np.isfinite(a) & np.isfinite(b)
    if not np.array_equal(a[~both], b[~both], equal_nan=True):  # NaN and inf must match exactly
        return float("inf")
    return float(np.max(np.abs(a[both] - b[both]), initial=0.0))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def launch(processes: int, devices: int, a, samples: Path) -> dict:
    port = _free_port()
    commands = []
    for i in range(processes):
        flags = ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes), "--process-id", str(i)]
        commands.append([sys.executable, __file__, "--worker", "--devices", str(devices), "--n", str(a.n),
                         "--t-final", str(a.t_final), "--samples", str(samples), *(flags if processes > 1 else [])])
    t = time.perf_counter()
    env = {**os.environ, "JAXMECH_CACHE_DIR": ""}  # no persistent compilation cache: both layouts compile cold
    procs = [subprocess.Popen(c, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
             for c in commands]
    try:
        outs = [p.communicate(timeout=900) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    wall = time.perf_counter() - t
    for p, (_, err) in zip(procs, outs):
        if p.returncode:
            raise SystemExit(f"a {processes} x {devices} launch failed:\n{err[-3000:]}")
    line = next(x for x in outs[0][0].splitlines() if x.startswith("RESULT "))
    return {**json.loads(line[7:]), "wall_s": wall}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--n", type=int, default=256)
    p.add_argument("--t-final", type=float, default=1.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "distributed.json"))
    p.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--devices", type=int, default=2, help=argparse.SUPPRESS)
    p.add_argument("--coordinator", help=argparse.SUPPRESS)
    p.add_argument("--num-processes", type=int, default=1, help=argparse.SUPPRESS)
    p.add_argument("--process-id", type=int, default=0, help=argparse.SUPPRESS)
    p.add_argument("--samples", help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.worker:
        return worker(a)
    import numpy as np

    layouts = {"1 x 2": (1, 2), "2 x 1": (2, 1)}
    runs = {k: [] for k in layouts}
    scratch = Path(tempfile.mkdtemp(prefix="jaxmech-distributed-"))
    for r in range(a.repeats):
        for label, (procs, devs) in layouts.items():
            row = launch(procs, devs, a, scratch / f"{label.replace(' ', '')}.npz")
            runs[label].append(row)
            print(f"repeat {r + 1}/{a.repeats} {label}: " + ", ".join(f"{k} {v:.3f}" for k, v in row.items() if k != "ok"),
                  file=sys.stderr, flush=True)
    with np.load(scratch / "1x2.npz") as one, np.load(scratch / "2x1.npz") as two:
        diff = max(_difference(one[k], two[k]) for k in one.files)
    shutil.rmtree(scratch)
    med = {label: {k: statistics.median(row[k] for row in rows) for k in ("start_s", "first_s", "run_s", "wall_s")}
           for label, rows in runs.items()}
    ratio = {k: med["2 x 1"][k] / med["1 x 2"][k] for k in med["1 x 2"]}
    load = os.getloadavg()
    record = {"n": a.n, "t_final": a.t_final, "dt": 1e-3, "repeats": a.repeats, "runs": runs, "median": med,
              "ratio_2x1_over_1x2": ratio, "max_metric_difference": diff, "load_average": load,
              "cpus": os.cpu_count(), "when": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    Path(a.out).write_text(json.dumps(record, indent=2) + "\n")
    print(f"| layout | start [s] | first chunk [s] | study of {a.n} [s] | launch [s] |")
    print("|---|---|---|---|---|")
    for label, m in med.items():
        print(f"| {label} | {m['start_s']:.2f} | {m['first_s']:.2f} | {m['run_s']:.2f} | {m['wall_s']:.2f} |")
    print(f"| 2 x 1 / 1 x 2 | {ratio['start_s']:.2f} | {ratio['first_s']:.2f} | {ratio['run_s']:.2f} | {ratio['wall_s']:.2f} |")
    print(f"largest per-sample metric difference between the layouts: {diff:.3g}; load average {load[0]:.1f} "
          f"on {os.cpu_count()} CPUs; wrote {a.out}")


if __name__ == "__main__":
    main()
