"""The command line: outputs, one-line errors with exit status 2, failures with exit status 1."""

import json
import math
import re
import subprocess
import sys

import numpy as np
import pytest

from jaxmech.apps.cli import main


def run_cli(*args, tmp_path=None):
    """Run the CLI in a subprocess (as a user would: its output to pipes, buffered), returning (rc, stdout, stderr)."""
    env_cache = {"JAXMECH_CACHE_DIR": str(tmp_path / "cache")} if tmp_path else {}
    import os

    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    p = subprocess.run([sys.executable, "-m", "jaxmech", *args], capture_output=True, text=True,
                       env={**env, **env_cache}, timeout=600)
    return p.returncode, p.stdout, p.stderr


def test_simulate_writes_npz_json_png(tmp_path):
    out = tmp_path / "run"
    rc = main(["simulate", "slider_crank", "--t-final", "0.5", "--out", str(out)])
    assert rc == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok" and summary["numerics"]["dt"] == 1e-3
    assert summary["numerics"]["integrator"] == "rk4"  # --integrator auto: RK4's suggested 1 ms is stable
    data = np.load(out / "trajectory.npz")
    assert data["q"].shape == (101, 1) and data["tau"].shape == (101, 1)
    assert (out / "response.png").stat().st_size > 10_000
    assert not list(out.glob(".*tmp"))  # no temporary files left


def test_simulate_a_periodic_reference_reports_its_tracking_error(tmp_path, capsys):
    """Settling and overshoot are measured against the reference's final value, which a periodic reference passes
    through: the printed figure is the tracking error over the second half, in summary.json and the step check."""
    out = tmp_path / "run"
    assert main(["simulate", "slider_crank", "--reference", "periodic", "--t-final", "0.5", "--save-dt", "0.001",
                 "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    data = np.load(out / "trajectory.npz")
    late = data["t"] >= 0.25
    want = np.max(np.abs(data["q"][late, 0] - data["q_d"][late, 0]))
    assert summary["metrics"]["tracking_error"] == pytest.approx(want, rel=1e-12) and want > 0
    assert "tracking_error" in summary["step_check"]["at_refined_dt"]
    line = next(x for x in capsys.readouterr().out.splitlines() if x.startswith("tracking error"))
    assert f"max |θ − θ_d| {want:.3g} rad" in line and "settling" not in line


def test_simulate_whose_step_check_is_too_long_reports_it_unchecked(tmp_path, monkeypatch, capsys):
    """The run at dt/4 beyond MAX_STEPS is not tried (as in converged_simulation and monte_carlo): the run itself is
    written and its check says why it failed, and what to do, instead of an error after the run."""
    monkeypatch.setattr(sys.modules["jaxmech.simulate"], "MAX_STEPS", 1000)  # the run's 500 steps fit, 2,000 do not
    out = tmp_path / "run"
    assert main(["simulate", "slider_crank", "--t-final", "0.5", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "ok"
    assert summary["step_check"]["failing"] == ["refined run beyond MAX_STEPS"] and not summary["step_check"]["converged"]
    check_line = next(line for line in capsys.readouterr().out.splitlines() if line.startswith("step check"))
    assert "NOT converged" in check_line and "shorten --t-final, or take --integrator exprb43_sat" in check_line


@pytest.mark.parametrize(
    "args,needle",
    [
        (["simulate", "slider_crank", "--dt", "-1"], "--dt=-1.0 must be > 0"),
        (["simulate", "slider_crank", "--param", "mass=3"], "unknown parameter 'mass'"),
        (["simulate", "quick_return", "--param", "D=0.3"], "D=0.3 must exceed R=0.5"),
        (["simulate", "slider_crank", "--eps", "0"], "eps=0.0 must be > 0"),
        (["simulate", "slider_crank", "--t-final", "0"], "--t-final=0.0 must be > 0"),
        (["simulate", "slider_crank", "--t-final", "-1"], "--t-final=-1.0 must be > 0"),
        (["simulate", "slider_crank", "--t-final", "nan"], "--t-final=nan is not finite"),
        (["simulate", "slider_crank", "--qd0", "nan"], "--qd0 nan is not finite"),
        (["simulate", "slider_crank", "--target", "inf"], "--target inf is not finite"),
        (["simulate", "slider_crank", "--lambda-d", "nan"], "--lambda-d nan is not finite"),
        (["simulate", "slider_crank", "--reference", "periodic", "--amplitude", "nan"], "--amplitude nan is not finite"),
        (["montecarlo", "slider_crank", "--friction", "0:inf"], "friction range 0.0:inf is not finite"),
        (["tune", "slider_crank", "--lambda-d", "inf"], "--lambda-d inf is not finite"),
        # a start 5.4 turns from the target: the boundary layer's rate needs a step of 2e-8 s (1e8 steps)
        (["simulate", "slider_crank", "--q0", "40", "--integrator", "rk4"],
         "the suggested step dt = 2e-08 s, which keeps rk4 stable"),
        (["simulate", "crank"], "unknown mechanism 'crank': choose one of slider_crank"),
        (["simulate", "no_such_mechanism"], "unknown mechanism 'no_such_mechanism'"),
        (["simulate", "toggle", "--q0", "1.2", "--param", "r3=0.05"], "cannot assemble at theta1=1.2"),
        (["simulate", "four_bar", "--friction", "0.3"], "four_bar has no sliders"),
        (["simulate", "five_bar", "--q0", "1.0"], "five_bar has 2 independent coordinate(s)"),
        (["simulate", "five_bar", "--lambda-d", "1,2,3"], "--lambda-d 1,2,3: five_bar has 2 constraint(s)"),
        (["montecarlo", "five_bar", "--lambda-d", "1,2,3"], "--lambda-d 1,2,3: five_bar has 2 constraint(s)"),
        (["tune", "five_bar", "--lambda-d", "1,2,3"], "--lambda-d 1,2,3: five_bar has 2 constraint(s)"),
        (["simulate", "five_bar", "--Lambda", "1,2;3"], "is not a square matrix 'a,b;c,d'"),
        (["simulate", "five_bar", "--Lambda", "1,2;2,1"], "gain Lambda=[[1.0, 2.0], [2.0, 1.0]] has eigenvalues"),
        (["montecarlo", "slider_crank", "--n", "0"], "--n=0 must be >= 1"),
        (["montecarlo", "slider_crank", "--spread", "nosuchparam=0.2"], "unknown parameter 'nosuchparam'"),
        (["montecarlo", "slider_crank", "--spread", "m2=-0.5"], "spread m2=-0.5 must be a non-negative number"),
        (["montecarlo", "slider_crank", "--spread", "mB=0.2", "--friction", "0.5:0.1"], "must have lo <= hi"),
        (["tune", "slider_crank", "--steps", "-3"], "steps=-3 must be a non-negative integer"),
        (["tune", "slider_crank", "--tune", "Lambda,nosuchgain"], "unknown gain 'nosuchgain'"),
        (["tune", "quick_return", "--integrator", "exprb43_sat", "--mode", "reverse"],
         "mode='reverse' cannot differentiate integrator='exprb43_sat'"),
        (["tune", "slider_crank", "--tune", "Lamda"], "did you mean 'Lambda'?"),
        (["tune", "slider_crank", "--objective", "fastest"], "unknown objective 'fastest'"),
        (["tune", "slider_crank", "--weight", "peak_overshot=100"], "did you mean 'peak_overshoot'?"),
        (["tune", "slider_crank", "--weight", "itse=-1"], "--weight itse=-1: the weight must be finite and >= 0"),
        (["tune", "slider_crank", "--weight", "itse"], "--weight itse: expected TERM=W"),
        (["tune", "slider_crank", "--robust", "--validation", "0"], "--validation=0 must be >= 1"),
        (["tune", "slider_crank", "--bound", "K=0:2000x"], "--bound K=0:2000x: '2000x' is not a number"),
        (["tune", "slider_crank", "--bound", "K"], "--bound K: expected NAME=LO:HI"),
        (["tune", "slider_crank", "--bound", "move_time=0.1:1"], "unknown tuned value 'move_time': choose one of Lambda"),
        (["tune", "slider_crank", "--bound", "K=5:1"], "bounds for K: lower 5.0 must be < upper 1.0"),
        (["tune", "slider_crank", "--bound", "K=30:100"], "initial K=20.0 lies outside its bounds (30.0, 100.0)"),
        # several processes (docs/scaling.md): checked before jax.distributed starts, nothing written
        (["montecarlo", "slider_crank", "--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "2"],
         "--process-id=2 must be < --num-processes=2"),
        (["tune", "slider_crank", "--robust", "--coordinator", "127.0.0.1:1234", "--num-processes", "0",
          "--process-id", "0"], "--num-processes=0 must be >= 1"),
        (["montecarlo", "slider_crank", "--num-processes", "2", "--process-id", "1"], "missing --coordinator"),
        (["montecarlo", "slider_crank", "--coordinator", "host-without-port", "--num-processes", "2", "--process-id", "1"],
         "coordinator address 'host-without-port' must look like HOST:PORT"),
        (["tune", "slider_crank", "--coordinator", "127.0.0.1:1234", "--num-processes", "2", "--process-id", "1",
          "--connect-timeout", "0"], "--connect-timeout=0.0 must be > 0"),
    ],
)
def test_bad_input_is_one_line_exit_2_and_writes_nothing(args, needle, tmp_path, capsys):
    """Every argument is checked before the output folder is created or progress is printed."""
    out = tmp_path / "o"
    rc = main([*args, "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 2
    lines = captured.err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("jaxmech: error:") and needle in lines[0], captured.err
    assert captured.out == ""
    assert not out.exists()


def test_bad_distributed_environment_and_unreachable_coordinator(tmp_path, capsys, monkeypatch):
    """The launcher's environment variables are checked like the flags; a process that cannot reach process 0
    says so within --connect-timeout (no jax.distributed start, nothing written)."""
    import socket
    import time

    out = tmp_path / "o"
    monkeypatch.setenv("JAXMECH_NUM_PROCESSES", "two")
    assert main(["montecarlo", "slider_crank", "--distributed", "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "JAXMECH_NUM_PROCESSES='two' must be an integer" in err[0]
    monkeypatch.delenv("JAXMECH_NUM_PROCESSES")
    for var in ("SLURM_JOB_ID", "OMPI_MCA_orte_hnp_uri", "PMIX_SERVER_URI2", "JAX_COORDINATOR_ADDRESS"):
        monkeypatch.delenv(var, raising=False)  # no scheduler here: JAX's detection finds nothing
    assert main(["montecarlo", "slider_crank", "--distributed", "--connect-timeout", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("jaxmech: error: --distributed: jax.distributed.initialize could not "
                                               "start from this environment"), err
    assert not out.exists()
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monkeypatch.setenv("JAXMECH_COORDINATOR", f"127.0.0.1:{port}")
    monkeypatch.setenv("JAXMECH_NUM_PROCESSES", "2")
    monkeypatch.setenv("JAXMECH_PROCESS_ID", "1")
    start = time.monotonic()
    rc = main(["montecarlo", "slider_crank", "--n", "2", "--connect-timeout", "1.5", "--out", str(out)])
    took = time.monotonic() - start
    err = capsys.readouterr().err.splitlines()
    assert rc == 2 and len(err) == 1, err
    assert err[0].startswith(f"jaxmech: error: cannot reach the coordinator 127.0.0.1:{port} within 1.5 s"), err
    assert 1.5 <= took < 10 and not out.exists()


def test_processes_with_other_settings_or_missing_peers_are_refused(tmp_path, capsys):
    """Process 0 refuses a process started with other study settings (a hash of its arguments), and gives up on
    peers that do not come within --connect-timeout: every process exits 2 with one line, before jax.distributed
    starts or anything is written (the two processes are threads here: the start-up is sockets alone)."""
    import socket
    import threading

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    common = ["montecarlo", "slider_crank", "--n", "4", "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2",
              "--connect-timeout", "20"]
    rcs = {}
    peer = threading.Thread(target=lambda: rcs.setdefault(1, main([*common, "--process-id", "1", "--seed", "1",
                                                                    "--out", str(tmp_path / "b")])))
    peer.start()
    try:
        rcs[0] = main([*common, "--process-id", "0", "--seed", "0", "--out", str(tmp_path / "a")])
    finally:
        peer.join(60)
    err = capsys.readouterr().err.splitlines()
    assert rcs == {0: 2, 1: 2} and len(err) == 2, err
    assert all(line.startswith("jaxmech: error: process 1 was started with other settings than process 0") for line in err)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()

    rc = main([*common[:-1], "1", "--process-id", "0", "--out", str(tmp_path / "a")])
    err = capsys.readouterr().err.splitlines()
    assert rc == 2 and err == [f"jaxmech: error: only 1 of 2 processes reached the coordinator 127.0.0.1:{port} within "
                               "1 s (start every process, with the same --coordinator)"]
    assert not (tmp_path / "a").exists()


def test_usage_errors_are_one_line_too(capsys):
    assert main(["simulate", "slider_crank", "--Lambda", "fast"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and "'fast' is not a number or a matrix 'a,b;c,d'" in err[0] and "--help" in err[0]


def test_failed_simulation_exits_1_and_keeps_data(tmp_path):
    out = tmp_path / "fail"
    # fails at t = 0.335 s; a 0.5 s horizon at a given step (the step suggested for this plant is 2 µs: 5e6 steps over
    # the default 2 s with its dt/4 re-run; the suggested step is tested above)
    rc = main(["simulate", "slider_crank", "--param", "r=0.22", "--param", "l=0.21", "--q0", "0.5", "--target", "1.6",
               "--t-final", "0.5", "--dt", "1e-4", "--out", str(out)])
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"].startswith("non-finite at t =") or summary["status"].startswith("singular at t =")
    assert np.isfinite(np.load(out / "trajectory.npz")["q"][0]).all()


def test_models_prints_every_mechanism(capsys):
    assert main(["models"]) == 0
    text = capsys.readouterr().out
    for name in ("slider_crank", "quick_return", "toggle", "four_bar", "five_bar"):
        assert f"== {name}" in text
    assert "5.788" in text  # slider-crank λ at rest (paper formulation)
    assert "at theta1 = 2.26409" in text and "theta2 = 0.87750" in text  # the five-bar's two angles


def test_help_explains_units():
    rc, out, _ = run_cli("simulate", "--help")
    assert rc == 0
    for text in ("[1/s]", "[rad]", "[s]", "[N]", "--friction", "--formulation"):
        assert text in out


def test_the_command_ends_with_mains_status_and_all_of_its_output(capsys):
    """The command's process ends without the interpreter's teardown (``jaxmech.apps.cli.run``): what it printed, to a
    pipe, arrives whole, and its exit status is main's."""
    rc, out, err = run_cli("models")
    assert (rc, err) == (0, "")
    assert main(["models"]) == 0
    assert out == capsys.readouterr().out
    rc, out, err = run_cli("simulate", "no_such_mechanism")
    assert (rc, out) == (2, "") and err.count("\n") == 1
    assert err.startswith("jaxmech: error: unknown mechanism 'no_such_mechanism'")


def test_reproduce_writes_figures_metrics_and_report(tmp_path, capsys):
    out = tmp_path / "rep"
    tuned = tmp_path / "tuned"
    for name in ("slider_crank", "quick_return", "toggle"):  # gains as `jaxmech tune MECH --out tuned/MECH` writes them
        (tuned / name).mkdir(parents=True)
        # ε/ᾱ = 0.083, wider than the paper's 0.05, and Λ = 5.5: gains that differ from the paper's in every value
        (tuned / name / "gains.json").write_text(json.dumps({"Lambda": 5.5, "K": 30.0, "eps": 0.1, "alpha_bar": 1.2,
                                                             "alpha": 1.0}))
    # two draws: the robustness runs and their checks at dt/4 compile once per mechanism.  In-process
    # (the command line's own process is tested by test_help_explains_units): no second start-up of jax
    rc = main(["reproduce", "--out", str(out), "--draws", "2", "--tuned", str(tuned)])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "[5/5]" in err  # progress
    for k in (5, 6, 7, 8, 9, 10, 11):
        assert list(out.glob(f"fig{k:02d}_*.png")), k
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics["cases"]) == {"slider_crank", "slider_crank_thin_layer", "quick_return", "toggle", "toggle_friction"}
    assert all(c["status"] == "ok" for c in metrics["cases"].values())
    report = (out / "report.md").read_text()
    assert "| claim | measured | criterion | holds |" in report
    assert len(metrics["claims"]) >= 13  # ten deterministic claims and one robustness claim per mechanism
    # the claims' values as the README quotes them (settling times on the 5 ms sample grid: exact samples)
    cases = metrics["cases"]
    assert cases["slider_crank"]["settling_time_2pct_final"] == pytest.approx(0.81, abs=2.5e-3)
    assert cases["quick_return"]["settling_time_2pct"] == pytest.approx(1.06, abs=2.5e-3)
    assert cases["quick_return"]["overshoot"] == pytest.approx(0.0092, abs=5e-5)  # the claim that fails
    assert cases["toggle"]["settling_time_2pct"] == pytest.approx(0.785, abs=2.5e-3)
    assert cases["toggle_friction"]["settling_time_2pct"] == pytest.approx(0.79, abs=2.5e-3)
    failing = [c["claim"] for c in metrics["claims"][:10] if not c["holds"]]
    assert failing == ["No overshoot (§5), quick-return"]
    friction = next(c["measured"] for c in metrics["claims"] if c["claim"].startswith("Toggle: τ almost identical"))
    assert re.search(r"= 1\.3[6-8] % of max", friction), friction
    assert set(metrics["robustness"]) == {"slider_crank", "quick_return", "toggle"}
    assert all(r["draws"] == 2 and r["step_check"]["converged"] for r in metrics["robustness"].values())
    assert all(c["step_check"]["converged"] for c in metrics["cases"].values())  # every claim's figures hold at dt/4
    assert "| at dt/4 |" in report
    assert "## Robustness (Monte Carlo)" in report
    assert "## Tuned against paper gains" in report and "| toggle (tuned) | 5.5, 30, 0.1, 1.2 | step | 0.0001 |" in report
    assert all(r["source"].endswith("gains.json") and r["tuned"]["peak_torque"] > r["paper"]["peak_torque"]
               for r in metrics["tuned"].values())  # Λ = 5.5 > 5 raises τ(0) = LᵀLΛ|e0|
    # so none improves on every criterion, and the report says which it does not
    assert all(r["reference"] == {"kind": "setpoint"} and not r["improves"]["peak_torque"] for r in metrics["tuned"].values())
    assert re.search(r"\| toggle \(tuned\) \|[^\n]*\| step \|[^\n]*\| no: [^|]*peak_torque", report)
    assert main(["reproduce", "--out", str(tmp_path / "x"), "--tuned", str(tmp_path / "missing")]) == 2
    assert not (tmp_path / "x").exists()


def test_reproduce_reads_a_tuned_move_and_judges_each_criterion(tmp_path):
    from jaxmech.apps.reproduce import OVERSHOOT_TOLERANCE, _reference_file, improvements

    path = tmp_path / "reference.json"  # as `jaxmech tune MECH --tune ...,move_time --out DIR` writes it
    path.write_text(json.dumps({"kind": "quintic", "q_start": [4.712], "q_end": [5.76], "duration": 0.3,
                                "lambda_d": [15.0]}))
    ref = _reference_file(path)
    assert ref.kind == "quintic" and float(ref.duration) == 0.3 and float(ref.q_end[0]) == 5.76
    path.write_text(json.dumps({"kind": "setpoint"}))
    with pytest.raises(ValueError, match="cannot read tuned reference .*reference.json"):
        _reference_file(path)
    paper = {"settling_time_2pct": 1.0, "overshoot": 0.0, "peak_torque": 5.0, "force_error_final": 0.1}
    assert all(improvements(paper, {**paper, "settling_time_2pct": 0.5, "overshoot": OVERSHOOT_TOLERANCE / 2}).values())
    worse = improvements(paper, {**paper, "overshoot": 2 * OVERSHOOT_TOLERANCE, "force_error_final": 0.2})
    assert [k for k, ok in worse.items() if not ok] == ["settling_time_2pct", "overshoot", "force_error_final"]


def test_reproduce_refines_a_robustness_study_until_its_step_check_holds(monkeypatch):
    from types import SimpleNamespace

    from jaxmech.apps import reproduce as rep

    steps = []

    def fake_study(mech, gains, reference, spread, draws, *, dt, **kw):  # converged from 1/16 of the step on
        steps.append(dt)
        return SimpleNamespace(summary={"step_check": {"converged": dt < 1e-4}})

    monkeypatch.setattr(rep, "monte_carlo", fake_study)
    said = []
    res, dt = rep._robust_study("toggle", rep.paper.GAINS, 2, dt=1e-3, progress=said.append)
    assert steps == pytest.approx([1e-3, 2.5e-4, 6.25e-5]) and dt == pytest.approx(6.25e-5)
    assert len(said) == 2 and "not converged at dt = 0.001 s" in said[0] and said[1].endswith("again at 6.25e-05 s ...")
    assert res.summary["step_check"]["converged"]
    steps.clear()
    res, dt = rep._robust_study("toggle", rep.paper.GAINS, 2, dt=1e-2)  # never converged: the last try, saying so
    assert steps == pytest.approx([1e-2, 2.5e-3, 6.25e-4]) and not res.summary["step_check"]["converged"]


def test_tune_writes_gains_and_resumes(tmp_path, capsys):
    out = tmp_path / "tune"
    tuned = ["--tune", "Lambda,K,eps,move_time", "--weight", "peak_overshoot=100", "--weight", "force_error=0"]
    assert main(["tune", "slider_crank", "--steps", "3", "--t-final", "0.5", "--compare", *tuned, "--out", str(out)]) == 0
    printed = capsys.readouterr()
    history = json.loads((out / "history.json").read_text())["history"]
    best = min(range(3), key=lambda i: history[i]["loss"])
    assert f"tuned (best training loss, step {best + 1}/3)" in printed.out  # numbered as the progress lines are
    assert re.search(rf"^step +{best + 1}/3  loss {history[best]['loss']:.6g} ", printed.err, re.M), printed.err
    objective = json.loads((out / "history.json").read_text())["objective"]  # the paper preset, one term added, one off
    assert objective == {"settling": 1.0, "overshoot": 50.0, "torque_limit": 1.0, "peak_overshoot": 100.0}
    assert (out / "loss_vs_rollouts.png").exists()
    reference = json.loads((out / "reference.json").read_text())
    assert reference["kind"] == "quintic" and 0.05 <= reference["duration"] <= 2.0
    comparison = json.loads((out / "history.json").read_text())["comparison"]
    assert set(comparison["best"]) == {"gradient (Adam, forward mode)", "random search", "Nelder-Mead"}
    gains = json.loads((out / "gains.json").read_text())
    assert set(gains) == {"Lambda", "K", "eps", "alpha_bar", "alpha"}
    assert len(json.loads((out / "history.json").read_text())["history"]) == 3
    assert main(["tune", "slider_crank", "--steps", "4", "--t-final", "0.5", "--resume", *tuned, "--out", str(out)]) == 0
    assert len(json.loads((out / "history.json").read_text())["history"]) == 4
    assert main(["tune", "slider_crank", "--tune", "Lambda,mass", "--out", str(tmp_path / "x")]) == 2
    capsys.readouterr()
    # no step: the initial gains, checked and reported (best_step None; it raised TypeError in the summary line)
    assert main(["tune", "slider_crank", "--steps", "0", "--t-final", "0.5", *tuned, "--out", str(tmp_path / "zero")]) == 0
    assert "tuned (no step taken: the initial gains) Lambda=5, K=20, eps=0.05" in capsys.readouterr().out
    assert (out / "loss.png").exists() and comparison["target"] == min(comparison["best"]["random search"],
                                                                      comparison["best"]["Nelder-Mead"])


def test_robust_tune_validates_on_held_out_plants(tmp_path, capsys):
    out = tmp_path / "robust"
    assert main(["tune", "slider_crank", "--robust", "--batch", "2", "--validation", "4", "--steps", "1",
                 "--t-final", "0.5", "--optimizer", "lbfgs", "--bound", "K=19.99:21", "--out", str(out)]) == 0
    (step,) = json.loads((out / "history.json").read_text())["history"]
    assert step["rollouts"] >= 2 * (8 + 1)  # 2 plants x (a 4-gain forward-mode gradient, 4 jvps, + at least one line-search trial)
    held = json.loads((out / "history.json").read_text())["held_out"]
    assert set(held) == {"paper gains", "tuned"} and held["tuned"]["ok"] == 4
    assert json.loads((out / "history.json").read_text())["names"] == ["Lambda", "K", "eps", "alpha_bar"]
    # --bound reached the tuner: K = 20 starts at 1 % of the range given (linear for K), z = logit(0.0099), inside it
    place = (20.0 - 19.99) / (21.0 - 19.99)
    assert step["z"][1] == pytest.approx(math.log(place / (1 - place)), rel=1e-12)
    assert json.loads((out / "history.json").read_text())["at_bounds"] == []
    assert (out / "heldout_envelope.png").stat().st_size > 10_000
    printed = capsys.readouterr().out
    assert "held-out tuned: p95 settling" in printed and "p95 force error" in printed and "of 4 plants failed" in printed
    assert held["tuned"]["p95_force_error_rms"] > 0 and held["paper gains"]["failed"] == 0
