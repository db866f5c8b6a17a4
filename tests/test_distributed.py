"""Monte Carlo and robust tuning over two real processes (jax.distributed on 127.0.0.1, host CPU devices).

One test, so that three launches serve every check (each is a JAX start-up and a compilation per process):

* 1 process × 2 devices, the reference: three robust tuning steps, then a Monte-Carlo study (``jaxmech montecarlo``);
* beside it, 2 processes × 1 device: the same study through the CLI's distributed flags, killed (SIGKILL, the
  process that does not write first) once 4 of its 16 chunks are on disk;
* then 2 processes × 2 devices: the same command again, which resumes from the kept chunks, then the three
  tuning steps.

Checked: the same per-sample results (1e-12) in every layout (the killed run's chunks against the reference's, the
resumed ``samples.npz`` against the uninterrupted one) and the same statistics, the kept chunks read back rather
than recomputed, and the same losses, gradients and gains at every tuning step.
"""

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))
from _distributed_worker import STUDY  # noqa: E402

WORKER = ROOT / "tests" / "_distributed_worker.py"
TIMEOUT = 600.0
"""The whole test's bound [s] (every process is killed by then); it took 331 s at load average 8-9 on 2 cores."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _layout(processes, devices, port):
    if processes == 1:
        return [[]]
    return [["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(processes), "--process-id", str(i)]
            for i in range(processes)]


@contextlib.contextmanager
def _launched(commands, logs):
    """Start every command (stdout and stderr to its log); kill whatever still runs on the way out."""
    procs = []
    try:
        for cmd, log in zip(commands, logs):
            with open(log, "w") as f:
                procs.append(subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=ROOT, env={**os.environ}))
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for p in procs:
            p.wait()


def _wait(procs, logs, deadline):
    for p, log in zip(procs, logs):
        try:
            p.wait(timeout=max(1.0, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            raise AssertionError(f"a process ran past the test's bound; its log:\n{Path(log).read_text()[-3000:]}") from None
        assert p.returncode == 0, Path(log).read_text()[-3000:]


def _worker(tasks, out, processes, devices, port):
    return [[sys.executable, str(WORKER), "--devices", str(devices), "--out", str(out), "--tasks", tasks, *flags]
            for flags in _layout(processes, devices, port)]


def _same_samples(got, want, index=16):
    with np.load(got) as a, np.load(want) as b:
        assert sorted(a.files) == sorted(b.files)
        if index is not None:
            np.testing.assert_array_equal(a["index"], np.arange(index))
        for k in ("index", "status", "rejected"):
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)
        for k in a.files:
            np.testing.assert_allclose(a[k], b[k], rtol=0, atol=1e-12, equal_nan=True, err_msg=k)


def _same_statistics(got, want):
    a, b = (json.loads(Path(p).read_text()) for p in (got, want))
    for k in ("samples", "ok", "failed", "rejected_draws", "failures_by_reason"):
        assert a[k] == b[k], k
    for name, stats in b["metrics"].items():
        for k, v in stats.items():
            if v is None or isinstance(v, int):
                assert a["metrics"][name][k] == v, (name, k)
            else:
                np.testing.assert_allclose(a["metrics"][name][k], v, rtol=1e-12, atol=1e-12, err_msg=f"{name} {k}")
    return a, b


def test_layouts_agree_and_a_killed_study_resumes(tmp_path):
    deadline = time.monotonic() + TIMEOUT
    ref, four = tmp_path / "1x2", tmp_path / "2x2"
    study = four / "mc"  # where the 2 × 1 run starts the study and the 2 × 2 run finishes it
    chunks = study / "chunks"

    # 1 process × 2 devices (tuning, then the study) beside 2 processes × 1 device (the study, killed)
    commands = _worker("tune,mc", ref, 1, 2, None) + [
        [sys.executable, str(WORKER), "--devices", "1", "--out", str(four), "--tasks", "mc", *flags]
        for flags in _layout(2, 1, _free_port())]
    logs = [tmp_path / f"{n}.log" for n in ("ref", "two0", "two1")]
    with _launched(commands, logs) as procs:
        while len(list(chunks.glob("chunk_*.npz"))) < 4:
            assert all(p.poll() is None for p in procs[1:]), "the 2-process study ended before it was killed:\n" + \
                "\n".join(log.read_text()[-2000:] for log in logs[1:])
            assert time.monotonic() < deadline, "the 2-process study wrote no 4 chunks in time"
            time.sleep(0.002)
        procs[2].send_signal(signal.SIGKILL)  # the process that does not write, then the writer
        procs[1].send_signal(signal.SIGKILL)
        _wait(procs[:1], logs[:1], deadline)
    assert "samples of" not in logs[2].read_text()  # process 1 prints nothing of its own (process 0 reports)
    kept = sorted(chunks.glob("chunk_*.npz"))
    assert 4 <= len(kept) < 16 and not (study / "samples.npz").exists()
    before = {f.name: (f.stat().st_ino, f.stat().st_mtime_ns) for f in kept}
    for f in kept:  # what 2 processes × 1 device computed, against 1 process × 2 devices
        _same_samples(f, ref / "mc" / "chunks" / f.name, index=None)

    # 2 processes × 2 devices: the same command resumes, then the tuning steps
    logs = [tmp_path / f"four{i}.log" for i in range(2)]
    with _launched(_worker("mc,tune", four, 2, 2, _free_port()), logs) as procs:
        _wait(procs, logs, deadline)
    assert len(list(chunks.glob("chunk_*.npz"))) == 16
    assert {f.name: (f.stat().st_ino, f.stat().st_mtime_ns) for f in kept} == before  # read back, not recomputed
    _same_samples(study / "samples.npz", ref / "mc" / "samples.npz")
    a, b = _same_statistics(study / "summary.json", ref / "mc" / "summary.json")
    assert (a["processes"], a["devices"], b["processes"], b["devices"]) == (2, 4, 1, 2)

    tuned = [json.loads((d / "tune.json").read_text()) for d in (ref, four)]
    assert [h["step"] for h in tuned[0]["history"]] == [0, 1, 2]
    for h0, h1 in zip(*(t["history"] for t in tuned)):
        np.testing.assert_allclose([h1["loss"], h1["grad_norm"], *h1["z"]], [h0["loss"], h0["grad_norm"], *h0["z"]],
                                   rtol=1e-12, atol=0)
        for name, v in h0["gains"].items():
            np.testing.assert_allclose(h1["gains"][name], v, rtol=1e-12, atol=0, err_msg=name)
    assert tuned[0]["history"][0]["z"] != tuned[0]["history"][2]["z"]  # the steps moved the gains
    assert tuned[1]["best_step"] == tuned[0]["best_step"]
    for name, v in tuned[0]["gains"].items():
        np.testing.assert_allclose(tuned[1]["gains"][name], v, rtol=1e-12, atol=0, err_msg=name)
