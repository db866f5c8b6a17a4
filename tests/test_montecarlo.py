"""Monte-Carlo studies: determinism over chunks and devices, failure isolation, resume, statistics."""

import json
import math
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

import jaxmech as jm
from jaxmech.apps.cli import main

MECH = jm.mechanism("slider_crank")
GAINS = jm.Gains(Lambda=5.0, K=20.0, eps=0.05)
REF = jm.setpoint(5.76, 15.0)
SPREAD = jm.Spread(relative={"m2": 0.2, "mB": 0.2}, friction=(0.0, 0.5), q0=0.01)
# step_check=0: the re-run of samples at dt/4 (a second compilation per study) is tested in test_convergence.py and by
# the command line below; these tests are about the samples, their layout and statistics, which it does not change
KW = dict(t_final=0.6, dt=1e-3, save_dt=0.01, step_check=0)


def _same(a, b):
    for k in a.metrics:
        np.testing.assert_allclose(a.metrics[k], b.metrics[k], rtol=0, atol=1e-12, equal_nan=True)
    for k in a.params:
        np.testing.assert_array_equal(a.params[k], b.params[k])
    np.testing.assert_array_equal(a.mu, b.mu)
    np.testing.assert_array_equal(a.status, b.status)
    np.testing.assert_array_equal(a.safe_dt, b.safe_dt)
    np.testing.assert_allclose(a.theta, b.theta, rtol=0, atol=1e-12)


def test_same_samples_for_any_chunk_size():
    whole = jm.monte_carlo(MECH, GAINS, REF, SPREAD, 12, seed=3, chunk_size=12, **KW)
    pieces = jm.monte_carlo(MECH, GAINS, REF, SPREAD, 12, seed=3, chunk_size=5, **KW)
    assert whole.ok.all() and np.all(whole.safe_dt == np.inf)  # no step failed the check
    _same(whole, pieces)
    assert whole.summary["ok"] == 12
    other = jm.monte_carlo(MECH, GAINS, REF, SPREAD, 12, seed=4, chunk_size=12, **KW)
    assert not np.array_equal(other.params["m2"], whole.params["m2"])


def test_same_samples_on_two_devices(tmp_path):
    """Run the same study with two host devices in a subprocess (the device count is fixed at start-up)."""
    script = textwrap.dedent(f"""
        import jax
        jax.config.update("jax_enable_x64", True)
        jax.config.update("jax_num_cpu_devices", 2)
        import numpy as np, jaxmech as jm
        assert len(jax.devices()) == 2
        r = jm.monte_carlo(jm.mechanism("slider_crank"), jm.Gains(Lambda=5.0, K=20.0, eps=0.05), jm.setpoint(5.76, 15.0),
                           jm.Spread(relative={{"m2": 0.2, "mB": 0.2}}, friction=(0.0, 0.5), q0=0.01), 12, seed=3,
                           chunk_size=7, t_final=0.6, dt=1e-3, save_dt=0.01)
        np.savez({str(tmp_path / 'two.npz')!r}, theta=r.theta, m2=r.params["m2"], status=r.status,
                 **{{"metric_" + k: v for k, v in r.metrics.items()}})
    """)
    subprocess.run([sys.executable, "-c", script], check=True, timeout=600, env={**os.environ})
    two = np.load(tmp_path / "two.npz")
    one = jm.monte_carlo(MECH, GAINS, REF, SPREAD, 12, seed=3, chunk_size=12, **KW)
    np.testing.assert_array_equal(two["m2"], one.params["m2"])
    np.testing.assert_array_equal(two["status"], one.status)
    np.testing.assert_allclose(two["theta"], one.theta, rtol=0, atol=1e-12)
    for k, v in one.metrics.items():
        np.testing.assert_allclose(two["metric_" + k], v, rtol=0, atol=1e-12, equal_nan=True)


def test_compiler_options_give_the_same_study():
    """A study compiled with :func:`jaxmech.quick_compiler_options` (a small study's default): the same samples."""
    plain = jm.monte_carlo(MECH, GAINS, REF, SPREAD, 12, seed=3, chunk_size=12, compiler_options={}, **KW)
    quick = jm.monte_carlo(MECH, GAINS, REF, SPREAD, 12, seed=3, chunk_size=12, compiler_options=jm.quick_compiler_options(),
                           **KW)
    _same(plain, quick)
    assert quick.ok.all()


def test_a_study_short_beside_its_compilation_takes_the_quick_options(monkeypatch):
    """At most QUICK_SAMPLE_STEPS sample-steps (an implicit step counted IMPLICIT_STEP_COST times): the quick
    options on top of the batch's; beyond, or given ``{}``, the batch's alone (the chunk is not compiled here)."""
    import importlib

    from jaxmech.simulate import option_items

    montecarlo = importlib.import_module("jaxmech.montecarlo")
    chosen = []

    class Chosen(Exception):
        pass

    def chunk_function(*args):
        chosen.append(args[-1])
        raise Chosen

    monkeypatch.setattr(montecarlo, "_chunk_function", chunk_function)
    steps = round(KW["t_final"] / KW["dt"])
    most = montecarlo.QUICK_SAMPLE_STEPS // steps
    implicit = montecarlo.QUICK_SAMPLE_STEPS // (steps * montecarlo.IMPLICIT_STEP_COST)
    for n, kw in ((most, {}), (most + 1, {}), (12, dict(compiler_options={})), (implicit, dict(integrator="ros2")),
                  (implicit + 1, dict(integrator="ros2"))):
        with pytest.raises(Chosen):
            jm.monte_carlo(MECH, GAINS, REF, SPREAD, n, **{**KW, **kw})
    quick = option_items(jm.quick_compiler_options())
    assert quick and chosen == [quick, (), (), quick, ()]


def test_failures_are_isolated_and_reported():
    """Rod lengths ±80 %: some rods are shorter than the crank and cannot assemble at θ = 4.712."""
    spread = jm.Spread(relative={"l": 0.8})
    res = jm.monte_carlo(MECH, GAINS, REF, spread, 24, seed=0, chunk_size=10, **KW)
    bad = ~res.ok
    assert 0 < bad.sum() < 24
    cannot = res.status == jm.Status.CANNOT_ASSEMBLE
    assert cannot.any() and np.all(res.params["l"][cannot] < MECH.params["r"])  # the reason is the geometry
    failures = res.failures()
    assert {f["reason"] for f in failures} <= {"cannot assemble", "singular", "non-finite"}
    assert all("l" in f["params"] for f in failures)
    # the good samples are exactly what they are alone
    good = np.flatnonzero(res.ok)[:3]
    for k in good:
        alone = jm.simulate(MECH.with_params(l=float(res.params["l"][k])), GAINS, REF, res.q0[k], [0.0], 0.6, 1e-3,
                            save_every=10, controller=MECH)
        np.testing.assert_allclose(res.metrics["steady_state_error"][k], jm.metrics.steady_state_error(alone), atol=1e-12)
    assert res.summary["failed"] == int(bad.sum())
    assert res.summary["metrics"]["peak_torque"]["count"] == int(res.ok.sum())


def test_a_sample_diverging_after_an_unstable_step_keeps_that_steps_safe_dt(tmp_path, capsys):
    """The toggle at 2 ms: flagged unstable at t = 0, non-finite 4 steps later (simulate's status message says both);
    each failure record keeps the safe step of the check that failed, and the command says so."""
    out = tmp_path / "mc"
    assert main(["montecarlo", "toggle", "--n", "2", "--spread", "mB=0.1", "--dt", "2e-3", "--t-final", "0.02",
                 "--step-check", "0", "--out", str(out)]) == 1  # no sample ok
    with np.load(out / "samples.npz") as samples:
        assert list(samples["status"]) == [jm.Status.NON_FINITE] * 2
        assert np.all((9e-4 < samples["safe_dt"]) & (samples["safe_dt"] < 1e-3))  # the nominal's 0.000953 s at t = 0
    records = json.loads((out / "summary.json").read_text())["failures"]
    assert [r["reason"] for r in records] == ["non-finite"] * 2 and all(9e-4 < r["safe_dt"] < 1e-3 for r in records)
    assert "2 of the failed samples had a step beyond rk4's stability before they failed" in capsys.readouterr().out


def test_cli_without_a_spread_studies_the_papers_variation(tmp_path, monkeypatch, capsys):
    """`jaxmech montecarlo MECH` with nothing given to vary ran N copies of the nominal plant; it now draws the
    paper's robustness study (every body mass ±20 %, μ ∈ [0, 0.5]), and the progress line says what varies."""
    import jaxmech.montecarlo

    class Drawn(Exception):
        pass

    spreads = []

    def study(mech, gains, reference, spread, *args, **kwargs):  # the spread the command hands over, then stop
        spreads.append(spread)
        raise Drawn

    monkeypatch.setattr(jaxmech.montecarlo, "monte_carlo", study)
    for extra in ([], ["--spread", "m2=0.1"]):
        with pytest.raises(Drawn):
            main(["montecarlo", "slider_crank", "--n", "4", "--dt", "1e-3", "--out", str(tmp_path / "o"), *extra])
    masses = jm.GEOMETRIES["slider_crank"].masses
    assert spreads[0] == jm.Spread(relative={k: 0.2 for k in masses}, friction=(0.0, 0.5))
    assert spreads[1] == jm.Spread(relative={"m2": 0.1})
    err = capsys.readouterr().err.splitlines()
    assert f"4 samples of slider_crank ({', '.join(masses)} ±20 %, μ ∈ [0, 0.5]) on" in err[0]
    assert "4 samples of slider_crank (m2 ±10 %) on" in err[1]


def test_resume_after_interruption(tmp_path):
    out = tmp_path / "study"  # chunks of 5 (the shape of the chunk-size test above), the last one partial
    full = jm.monte_carlo(MECH, GAINS, REF, SPREAD, 18, seed=1, chunk_size=5, out_dir=out, **KW)
    chunks = sorted((out / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == 4
    chunks[-1].unlink()  # as if the run had been killed during the last chunk
    chunks[1].unlink()
    with np.load(chunks[2]) as data:  # a chunk as the code before safe_dt wrote it: read as "no step failed the check"
        old = {k: data[k] for k in data.files if k != "safe_dt"}
    np.savez(chunks[2], **old)
    kept = chunks[0].stat().st_mtime_ns
    reports = []
    resumed = jm.monte_carlo(MECH, GAINS, REF, SPREAD, 18, seed=1, chunk_size=5, out_dir=out,
                             progress=lambda done, total: reports.append((done, total)), **KW)
    _same(full, resumed)
    # after each chunk computed, the chunks read back counted in: a rate measured between reports is one of computing
    assert reports == [(15, 18), (18, 18)]
    assert (full.summary["read_back"], resumed.summary["read_back"]) == (0, 10)
    reports.clear()
    jm.monte_carlo(MECH, GAINS, REF, SPREAD, 18, seed=1, chunk_size=5, out_dir=out, progress=lambda *r: reports.append(r),
                   **KW)
    assert reports == [(18, 18)]  # every chunk read back: one report
    assert chunks[0].stat().st_mtime_ns == kept  # finished chunks were read, not recomputed
    with pytest.raises(ValueError, match="holds a different study"):
        jm.monte_carlo(MECH, GAINS, REF, SPREAD, 18, seed=2, chunk_size=5, out_dir=out, **KW)
    (out / "manifest.json").write_text("{not json")
    with pytest.raises(ValueError, match="manifest.json is unreadable"):
        jm.monte_carlo(MECH, GAINS, REF, SPREAD, 18, seed=1, chunk_size=5, out_dir=out, **KW)


def _mean(v):
    return math.fsum(v) / len(v)


def _std(v):
    m = _mean(v)
    return math.sqrt(math.fsum((x - m) ** 2 for x in v) / len(v))  # population (ddof = 0)


def _percentile(v, p):
    """Linear interpolation between order statistics at rank (n − 1) p/100 (Hyndman–Fan type 7)."""
    x = sorted(v)
    h = (len(x) - 1) * p / 100
    lo = math.floor(h)
    return x[lo] if lo + 1 == len(x) else x[lo] + (h - lo) * (x[lo + 1] - x[lo])


def test_statistics_on_a_hand_computed_case():
    """summarize() on values whose statistics are known by hand: failed samples and NaN left out."""
    status = np.array([0, 0, 0, 0, 0, 0, 1])  # the last sample failed
    metric = np.array([3.0, 1.0, 4.0, 1.0, 5.0, np.nan, 100.0])
    theta = np.array([[0, 1, 2], [0, 3, 4], [0, 5, 6], [0, 7, 8], [0, 9, 10], [0, 11, 12], [9, 9, 9]], float)
    res = jm.MonteCarloResult(
        index=np.arange(7), params={"m2": np.ones(7)}, mu=np.zeros(7), q0=np.zeros((7, 1)), slider_force=np.zeros(7),
        metrics={"x": metric}, status=status, t_status=np.full(7, np.inf), rejected=np.array([0, 2, 0, 0, 1, 0, 0]),
        t_envelope=np.array([0.0, 0.5, 1.0]), theta=theta, tau=theta, lam=theta[:, :, None])
    s = jm.montecarlo.summarize(res)
    # finite ok values 1, 1, 3, 4, 5: mean 14/5, variance (3.24 + 3.24 + 0.04 + 1.44 + 4.84)/5 = 2.56,
    # p5 at rank 0.2 → 1, p50 at rank 2 → 3, p95 at rank 3.8 → 4 + 0.8 (5 − 4)
    x = s["metrics"]["x"]
    assert (x["count"], x["non_finite"]) == (5, 1)
    for key, want in (("mean", 2.8), ("std", 1.6), ("p5", 1.0), ("p50", 3.0), ("p95", 4.8), ("max", 5.0)):
        assert x[key] == pytest.approx(want, rel=1e-15, abs=1e-15), key
    assert (s["samples"], s["ok"], s["failed"], s["rejected_draws"]) == (7, 6, 1, 3)
    # envelope over the 6 ok samples: column 1 holds 1, 3, 5, 7, 9, 11 → p5 at rank 0.25 = 1.5, p95 at 4.75 = 10.5
    env = s["envelope_percentiles"]
    assert env["theta"][5][1] == pytest.approx(1.5) and env["theta"][95][1] == pytest.approx(10.5)
    assert env["theta"][50] == pytest.approx([0.0, 6.0, 7.0])


def test_statistics_of_a_run_follow_the_definitions():
    """A real study: its summary against the definitions written out in plain Python (no numpy)."""
    res = jm.monte_carlo(MECH, GAINS, REF, SPREAD, 20, seed=5, chunk_size=12, **KW)  # the chunk shape of the tests above
    assert res.summary["ok"] == int(res.ok.sum()) > 10
    for k in ("overshoot", "settling_time_5pct_final", "force_error_final", "peak_torque"):
        v = [float(x) for x, ok in zip(res.metrics[k], res.ok) if ok and math.isfinite(x)]
        s = res.summary["metrics"][k]
        assert s["count"] == len(v) > 10
        assert s["mean"] == pytest.approx(_mean(v), rel=1e-13, abs=1e-15)
        assert s["std"] == pytest.approx(_std(v), rel=1e-12, abs=1e-15)
        for p in (5, 50, 95):
            assert s[f"p{p}"] == pytest.approx(_percentile(v, p), rel=1e-13, abs=1e-15)
        assert s["max"] == max(v)
    env = res.summary["envelope_percentiles"]
    good = [row for row, ok in zip(res.theta.tolist(), res.ok) if ok]
    for j in (0, len(good[0]) // 2, len(good[0]) - 1):
        assert env["theta"][95][j] == pytest.approx(_percentile([row[j] for row in good], 95), rel=1e-13)
    lo, hi = SPREAD.friction
    assert np.all((res.mu >= lo) & (res.mu <= hi)) and np.ptp(res.mu) > 0.2 * (hi - lo)
    assert np.all(np.abs(res.params["m2"] / MECH.params["m2"] - 1) <= 0.2)
    assert np.abs(res.params["m2"] / MECH.params["m2"] - 1).max() > 0.1  # the spread is used, not only bounded


def test_normal_spread_rejects_non_positive_draws():
    spread = jm.Spread(relative={"m2": 0.6}, distribution="normal")  # σ = 60 %: P(m2 <= 0) ≈ 5 %
    res = jm.monte_carlo(MECH, GAINS, REF, spread, 64, seed=2, t_final=0.1, dt=1e-3, save_dt=0.01)
    assert np.all(res.params["m2"] > 0)
    assert res.summary["rejected_draws"] == int(res.rejected.sum()) > 0


@pytest.mark.parametrize(
    "spread,n,match",
    [
        (jm.Spread(relative={"mass": 0.2}), 4, "unknown parameter 'mass'"),
        (jm.Spread(relative={"m2": -0.1}), 4, "spread m2=-0.1 must be a non-negative number"),
        (jm.Spread(relative={"m2": 1.2}), 4, "can make m2 non-positive"),
        (jm.Spread(friction=(0.5, 0.1)), 4, "lo <= hi"),
        (jm.Spread(friction=(-0.1, 0.1)), 4, "must be non-negative"),
        (jm.Spread(), 0, "n=0 must be a positive integer"),
        (jm.Spread(distribution="cauchy"), 4, "unknown distribution"),
    ],
)
def test_bad_spreads(spread, n, match):
    with pytest.raises(ValueError, match=match):
        jm.monte_carlo(MECH, GAINS, REF, spread, n, **KW)


def _cli_study(out, n):
    return [sys.executable, "-m", "jaxmech", "montecarlo", "slider_crank", "--n", str(n), "--spread", "m2=0.2,mB=0.2",
            "--friction", "0:0.5", "--t-final", "0.5", "--chunk", "2", "--out", str(out)]


def _run_and_kill_after_a_chunk(args, out, env, log):
    """Start the CLI and SIGKILL it as soon as one finished chunk file is there; its exit status."""
    with open(log, "w") as err:
        p = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=err, env=env)
        try:
            deadline = time.monotonic() + 600
            while p.poll() is None and time.monotonic() < deadline:
                if any((out / "chunks").glob("chunk_*.npz")):
                    p.kill()  # SIGKILL: no handler runs, nothing is tidied up
                    break
                time.sleep(0.005)
        finally:
            if p.poll() is None:
                p.kill()
            p.wait()
    return p.returncode


def test_cli_montecarlo_writes_outputs_and_resumes(tmp_path, capsys):
    """Killed (SIGKILL) after a few chunks, the same command resumes: finished chunks are reused, not rewritten,
    and the result is that of an uninterrupted in-process study."""
    env = {**os.environ, "JAXMECH_CACHE_DIR": str(tmp_path / "cache")}
    for attempt, n in enumerate((24, 96, 384)):  # 12, 48, 192 chunks of 2: more if a run ends before the kill lands
        out = tmp_path / f"mc{attempt}"
        args = _cli_study(out, n)
        rc = _run_and_kill_after_a_chunk(args, out, env, tmp_path / f"killed{attempt}.log")
        kept = sorted((out / "chunks").glob("chunk_*.npz"))
        assert rc in (0, -signal.SIGKILL), (tmp_path / f"killed{attempt}.log").read_text()
        if rc == -signal.SIGKILL and 0 < len(kept) < n // 2:
            break
    else:
        pytest.fail("three runs of the CLI finished every chunk before they could be killed")
    assert not (out / "samples.npz").exists()
    before = {f.name: (f.stat().st_ino, f.stat().st_mtime_ns) for f in kept}

    p = subprocess.run(args, capture_output=True, text=True, timeout=600, env=env)
    assert p.returncode == 0, p.stderr
    assert "samples/s" in p.stderr and "ETA" in p.stderr
    assert f"{2 * len(kept)} of the {n} samples read back from {out / 'chunks'}" in p.stdout  # chunks of 2
    chunks = sorted((out / "chunks").glob("chunk_*.npz"))
    assert len(chunks) == n // 2
    assert {f.name: (f.stat().st_ino, f.stat().st_mtime_ns) for f in kept} == before  # read back, not recomputed
    for name in ("samples.npz", "summary.json", "envelope_theta.png", "histograms.png", "scatter_settling.png"):
        assert (out / name).exists(), name
    summary = json.loads((out / "summary.json").read_text())
    assert summary["samples"] == n and summary["devices"] >= 1

    # the same study in-process, uninterrupted (one chunk, one device; the defaults the CLI documents; the samples
    # compared here do not depend on the dt/4 re-run, which the command itself did)
    whole = jm.monte_carlo(MECH, jm.Gains(), jm.setpoint(MECH.geometry.q_target, 15.0),
                           jm.Spread(relative={"m2": 0.2, "mB": 0.2}, friction=(0.0, 0.5)), n, seed=0, t_final=0.5,
                           step_check=0)
    with np.load(out / "samples.npz") as got:
        np.testing.assert_array_equal(got["index"], np.arange(n))
        np.testing.assert_array_equal(got["status"], whole.status)
        for k in ("mu", "q0", "slider_force"):
            np.testing.assert_array_equal(got[k], getattr(whole, k))
        for k, v in whole.params.items():
            np.testing.assert_array_equal(got["param_" + k], v)
        for k in ("theta", "tau", "lam", "t_envelope", "t_status"):
            np.testing.assert_allclose(got[k], getattr(whole, k), rtol=0, atol=1e-12)
        assert {k[7:] for k in got.files if k.startswith("metric_")} == set(whole.metrics)
        for k, v in whole.metrics.items():
            np.testing.assert_allclose(got["metric_" + k], v, rtol=0, atol=1e-12, equal_nan=True)
    assert summary["ok"] == whole.summary["ok"] == n
    assert (summary["integrator"], summary["dt"]) == (whole.summary["integrator"], whole.summary["dt"]) == ("rk4", 1e-3)

    # a bad spread: one line, exit status 2 (in-process: the command's process was started twice above)
    capsys.readouterr()
    assert main(args[3:-4] + ["--spread", "m2=-1", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("jaxmech: error:") and not (tmp_path / "x").exists()
