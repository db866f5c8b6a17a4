"""Figures converged in the step (jaxmech.convergence): the check, and what the tools report with it.

The case is the one a reviewer found: robustly tuned slider-crank gains (Λ, K, ε, ᾱ = 9.19, 15.0,
0.029, 1.82, a 0.336 s minimum-jerk move) whose boundary layer the tuner's 1 ms step does not resolve.
There the sampled torque chatters and its peak nearly doubles (5.07 against 2.73 N·m) while θ is
right.  The independent reference is tests/reference (own model, own law) integrated by scipy's
Radau: nothing the engine computes enters it.
"""

import logging

import jax
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jaxmech as jm
from jaxmech import convergence, metrics, paper
from reference import closed_loop as ref

GAINS = dict(Lambda=9.19, K=15.0, eps=0.0290, alpha_bar=1.82)
MOVE = 0.336  # [s]
T_FINAL = 0.6  # [s]: past the peak torque and the settling time (0.29 s)
SAVE_DT = 0.005


def minimum_jerk(q_start, q_end, duration):
    """``t -> (q_d, q̇_d, q̈_d)`` of the quintic ``s = 10τ³ − 15τ⁴ + 6τ⁵`` (written out here, not the engine's)."""
    d = q_end - q_start

    def at(t):
        u = min(max(t / duration, 0.0), 1.0)
        s = u ** 3 * (10 - 15 * u + 6 * u * u)
        ds = 30 * u * u * (1 - u) ** 2 / duration
        dds = 60 * u * (1 - u) * (1 - 2 * u) / duration ** 2
        return q_start + d * s, d * ds, d * dds

    return at


@pytest.fixture(scope="module")
def case():
    mech = jm.mechanism("slider_crank")
    q0, q1 = float(mech.geometry.q0[0]), float(mech.geometry.q_target[0])
    reference = jm.quintic(q0, q1, MOVE, lambda_d=paper.LAMBDA_D)
    return mech, jm.Gains(**GAINS), reference, q0, q1


@pytest.fixture(scope="module")
def independent(case):
    """Peak |τ| and the 2 % settling time of the closed loop on the 5 ms grid, by Radau (rtol 1e-10)."""
    mech, _, _, q0, q1 = case
    p = {k: float(v) for k, v in mech.params.items()}
    f = ref.closed_loop("slider_crank", p, p, ref.Gains(**GAINS, alpha=1.0), minimum_jerk(q0, q1, MOVE), paper.LAMBDA_D)
    sol = solve_ivp(lambda t, y: [y[1], f(t, y[0], y[1]).qdd], (0.0, T_FINAL), [q0, 0.0], method="Radau",
                    rtol=1e-10, atol=1e-12, dense_output=True, max_step=1e-3)
    t = np.arange(round(T_FINAL / SAVE_DT) + 1) * SAVE_DT
    q, qd = sol.sol(t)
    tau = np.array([f(ti, a, b).tau for ti, a, b in zip(t, q, qd)])
    outside = np.abs(q - q1) > 0.02 * abs(q1 - q0)
    return {"peak_torque": float(np.max(np.abs(tau))), "settling": float(t[np.flatnonzero(outside)[-1] + 1])}


def test_an_unresolved_layer_is_flagged_with_a_step_that_resolves_it(case):
    mech, gains, reference, _, _ = case
    coarse = jm.simulate(mech, gains, reference, t_final=T_FINAL, dt=1e-3, save_every=5)
    assert int(coarse.status) == jm.Status.UNSTABLE_STEP
    message = coarse.status_message()
    assert "boundary layer" in message and message.endswith("a step that resolves it: dt = 0.0002 s")
    assert jm.simulate(mech, gains, reference, t_final=T_FINAL, dt=2e-4, save_every=25).status_message() == "ok"


def test_converged_simulation_reports_the_closed_loop_not_the_step(case, independent):
    mech, gains, reference, _, _ = case
    traj, check = convergence.converged_simulation(mech, gains, reference, t_final=T_FINAL, dt=1e-3, save_every=5)
    # 1 ms fails (unstable step, chattering torque); a quarter of it agrees with an eighth... of a sixteenth
    assert check.converged and check.dt == pytest.approx(2.5e-4) and check.refined_dt == pytest.approx(6.25e-5)
    assert traj.status_message() == "ok" and float(traj.t[1] - traj.t[0]) == pytest.approx(SAVE_DT)
    m = metrics.summary(traj)
    assert m["peak_torque"] == pytest.approx(independent["peak_torque"], rel=0.02)  # issue 18: within 2 %
    assert abs(m["settling_time_2pct"] - independent["settling"]) <= 0.005  # and within 5 ms
    assert abs(check.coarse["peak_torque"] - check.fine["peak_torque"]) <= 0.02 * check.fine["peak_torque"]
    # the 1 ms run it replaced: its peak describes the integrator (nearly twice the closed loop's)
    coarse = jm.simulate(mech, gains, reference, t_final=T_FINAL, dt=1e-3, save_every=5)
    assert float(metrics.peak_torque(coarse)) > 1.5 * independent["peak_torque"]
    rejected = convergence.compare(metrics.summary(coarse), m, 1e-3, 2.5e-4, SAVE_DT, status=coarse.status)
    assert not rejected.converged and "peak_torque" in rejected.failing and rejected.unresolved == 1
    assert rejected.message().startswith("NOT converged: dt = 0.001 s against dt = 0.00025 s:")


def test_the_paper_gains_are_converged_at_the_mechanisms_step():
    mech = jm.mechanism("slider_crank")
    traj, check = convergence.converged_simulation(mech, paper.GAINS, paper.reference(mech), t_final=T_FINAL,
                                                   dt=paper.DT["slider_crank"], save_every=5)
    assert check.converged and check.dt == paper.DT["slider_crank"]
    assert check.message().startswith("converged: dt = 0.001 s against dt = 0.00025 s agree within 2 %")


def test_message_names_a_few_failing_figures_and_counts_the_rest():
    """A diverged run fails every figure: the line names four, counts the rest; as_dict() keeps them all."""
    coarse, fine = {f"figure{i}": 1.0 for i in range(7)}, {f"figure{i}": 2.0 for i in range(7)}
    check = convergence.compare(coarse, fine, 1e-3, 2.5e-4, 5e-3)
    message = check.message()
    assert [f"figure{i} 1 against 2" in message for i in range(7)] == [True] * 4 + [False] * 3
    assert message.endswith("; and 3 more figures")
    assert check.as_dict()["failing"] == list(coarse)


def test_compare_tolerances():
    coarse = {"settling_time_2pct": np.array([0.30, 0.30, np.inf]), "peak_torque": np.array([2.0, 2.0, 2.0]),
              "overshoot": np.array([0.0, 5e-5, 0.0])}
    fine = {"settling_time_2pct": np.array([0.305, 0.295, np.inf]), "peak_torque": np.array([2.039, 1.961, 2.0]),
            "overshoot": np.array([0.0, 0.0, 0.0])}
    ok = convergence.compare(coarse, fine, 1e-3, 2.5e-4, 0.005)
    assert ok.converged and ok.failing == ()  # one sample interval; 2 % of the refined value; the floor near zero
    fine["settling_time_2pct"][0] = 0.311  # more than one sample apart
    fine["peak_torque"][1] = 1.95  # 2.56 % apart
    fine["overshoot"][1] = 2.5e-4  # beyond the 1e-4 floor
    bad = convergence.compare(coarse, fine, 1e-3, 2.5e-4, 0.005)
    assert set(bad.failing) == {"settling_time_2pct", "peak_torque", "overshoot"}
    fine["settling_time_2pct"][2] = 1.0  # settles at one step, never at the other
    assert "settling_time_2pct" in convergence.compare(coarse, fine, 1e-3, 2.5e-4, 0.005).failing
    status = np.array([jm.Status.OK, jm.Status.UNSTABLE_STEP, jm.Status.OK])
    assert convergence.compare(coarse, coarse, 1e-3, 2.5e-4, 0.005, status=status).unresolved == 1


def test_monte_carlo_reports_its_step_check(case, caplog):
    mech, gains, reference, _, _ = case
    spread = paper.robustness_spread(mech)
    with jax.log_compiles(), caplog.at_level(logging.WARNING, logger="jax._src.interpreters.pxla"):
        good = jm.monte_carlo(mech, paper.GAINS, paper.reference(mech), spread, 6, seed=1, t_final=T_FINAL, dt=1e-3,
                              step_check=4)
    check = good.summary["step_check"]
    assert check["converged"] and check["refined_dt"] == 2.5e-4 and len(check["samples"]) == 4
    # the 4 re-runs at dt/4, padded to the study's chunk of 6, go through the study's compiled runner: one compilation
    assert sum(r.getMessage().startswith("Compiling jit(one)") for r in caplog.records) == 1
    assert len(check["at_dt"]["peak_torque"]) == 4
    # the unresolved gains: every plant flagged at 1 ms (no ok sample to check), so the check fails
    bad = jm.monte_carlo(mech, gains, reference, spread, 6, seed=1, t_final=T_FINAL, dt=1e-3, step_check=4)
    assert bad.summary["failures_by_reason"] == {"unstable step": 6} and not bad.summary["step_check"]["converged"]
    with pytest.raises(ValueError, match="step_check=-1"):
        jm.monte_carlo(mech, gains, reference, spread, 6, step_check=-1)


def test_a_study_in_chunks_checks_through_its_compiled_chunk_when_that_is_measured_cheaper(case, caplog):
    """One sample re-run at dt/4 in a study of 2 chunks of 3: padding it to a chunk more than doubles it, but a
    chunk's run (milliseconds) is measured to cost less than compiling for one sample (the first chunk's extra
    seconds), so the check goes through the study's program: one compilation."""
    mech = case[0]
    with jax.log_compiles(), caplog.at_level(logging.WARNING, logger="jax._src.interpreters.pxla"):
        study = jm.monte_carlo(mech, paper.GAINS, paper.reference(mech), paper.robustness_spread(mech), 6, seed=1,
                               t_final=T_FINAL, dt=1e-3, chunk_size=3, step_check=1)
    assert study.summary["step_check"]["converged"] and len(study.summary["step_check"]["samples"]) == 1
    assert sum(r.getMessage().startswith("Compiling jit(one)") for r in caplog.records) == 1
    assert jm.montecarlo._rerun_costs_less([3.0, 0.1, 0.1]) and not jm.montecarlo._rerun_costs_less([1.0, 0.5, 0.5])
    assert not jm.montecarlo._rerun_costs_less([3.0])  # one chunk: its compilation is not measured
