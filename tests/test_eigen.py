"""jaxmech.eigen: the 4 × 4 eigenvalues of the two-DOF step check, and the sharded five-bar study they unblock."""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm
from jaxmech import eigen, stability
from jaxmech.control import Gains

ROOT = Path(__file__).resolve().parents[1]


def _match(got, ref):
    """The largest distance between the two sets of eigenvalues (paired greedily), over the largest |eigenvalue|."""
    left = list(ref)
    err = 0.0
    for z in got:
        k = int(np.argmin(np.abs(np.array(left) - z)))
        err = max(err, abs(left.pop(k) - z))
    return err / max(np.max(np.abs(ref)), 1e-300)


def _eig(Ms):
    re, im = jax.jit(jax.vmap(eigen.eigvals4))(jnp.asarray(Ms))
    return np.asarray(re) + 1j * np.asarray(im)


def _first_order(Fq, Fv):
    J = np.zeros(Fq.shape[:-2] + (4, 4))
    J[..., :2, 2:] = np.eye(2)
    J[..., 2:, :2] = Fq
    J[..., 2:, 2:] = Fv
    return J


def test_charpoly4_against_numpy(rng):
    Ms = rng.normal(size=(50, 4, 4))
    got = np.asarray(jax.vmap(eigen.charpoly4)(jnp.asarray(Ms)))
    ref = np.array([np.poly(M)[::-1][:4] for M in Ms])  # numpy: highest power first, monic
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_eigvals4_against_lapack_random_and_closed_loop_like(rng):
    Ms = rng.normal(size=(500, 4, 4))
    assert max(_match(g, np.linalg.eigvals(M)) for g, M in zip(_eig(Ms), Ms)) < 1e-12
    # J = [[0, I], [Fq, Fv]] with the spread of scales of a closed loop (rates 1 … 1e5 1/s)
    count = 500
    Fq = -(10 ** rng.uniform(0, 9, size=(count, 1, 1))) * rng.normal(size=(count, 2, 2))
    Fv = -(10 ** rng.uniform(0, 5, size=(count, 1, 1))) * rng.normal(size=(count, 2, 2))
    J = _first_order(Fq, Fv)
    assert max(_match(g, np.linalg.eigvals(M)) for g, M in zip(_eig(J), J)) < 1e-12


def test_eigvals4_repeated_modes_against_closed_form(rng):
    """Two identical decoupled modes (a symmetric mechanism under diagonal gains): every eigenvalue twice.  A double
    root of a polynomial is found to about √ε of the scale."""
    a, b = rng.uniform(1.0, 1e4, 40), rng.uniform(1.0, 100.0, 40)
    Fq = np.einsum("k,ij->kij", -a, np.eye(2))
    Fv = np.einsum("k,ij->kij", -b, np.eye(2))
    got = _eig(_first_order(Fq, Fv))
    for g, ak, bk in zip(got, a, b):
        root = np.sqrt(complex(bk * bk - 4 * ak))
        exact = np.array([(-bk + root) / 2, (-bk + root) / 2, (-bk - root) / 2, (-bk - root) / 2])
        assert _match(g, exact) < 1e-6


def test_eigvals4_zero_and_diagonal():
    re, im = eigen.eigvals4(jnp.zeros((4, 4)))
    assert np.all(np.isfinite(re)) and np.max(np.hypot(re, im)) < 1e-12
    d = np.array([-3.0, -1e5, 2.0, -0.5])
    assert _match(_eig(np.diag(d)[None])[0], d) < 1e-14


def test_eigvals4_derivatives_forward_and_reverse_against_central_differences(rng):
    """The custom JVP (implicit function theorem at each simple root) in both modes, against central differences."""
    M = jnp.asarray(rng.normal(size=(4, 4)))
    f = lambda M: jnp.sum(jnp.hypot(*eigen.eigvals4(M)) ** 2 + eigen.eigvals4(M)[0])  # noqa: E731
    reverse, forward = jax.grad(f)(M), jax.jacfwd(f)(M)
    h, fd = 1e-6, np.zeros((4, 4))
    for i in range(4):
        for j in range(4):
            E = np.zeros((4, 4))
            E[i, j] = h
            fd[i, j] = (f(M + E) - f(M - E)) / (2 * h)
    assert np.abs(np.asarray(reverse) - fd).max() < 1e-7 * np.abs(fd).max()
    np.testing.assert_allclose(forward, reverse, rtol=1e-12, atol=1e-14)


def test_two_dof_step_check_has_no_lapack_call():
    """The cause of the hang: the step check of a two-DOF rollout lowered to LAPACK's geev, whose batched CPU kernel
    blocks on XLA's intra-op pool.  The compiled five-bar rollout must call no LAPACK kernel."""
    mech = jm.mechanism("five_bar")
    gains = Gains(Lambda=jnp.array([[6.0, 1.5], [-1.0, 5.0]]), K=jnp.array([[20.0, 4.0], [-3.0, 15.0]]))
    ref = jm.setpoint(mech.geometry.q_target, jnp.array([5.0, -2.0]))

    def final(mP):
        return jm.simulate(mech.with_params(mP=mP), gains, ref, t_final=0.02, dt=5e-4, controller=mech).q[-1]

    hlo = jax.jit(jax.vmap(final)).lower(jnp.full(4, 0.5)).as_text()
    assert "lapack" not in hlo.lower()


def test_growth_and_rate_match_lapack_on_five_bar_linearisations():
    mech = jm.mechanism("five_bar")
    gains = Gains(Lambda=jnp.array([[6.0, 1.5], [-1.0, 5.0]]), K=jnp.array([[20.0, 4.0], [-3.0, 15.0]]))
    system = jm.ClosedLoop(mech, None, gains, jm.setpoint(mech.geometry.q_target, jnp.array([5.0, -2.0])), None)
    q0 = jnp.asarray(mech.geometry.q0)
    for qd in ([0.0, 0.0], [1.0, -2.0], [-3.0, 0.5]):
        lin = stability.layer_linearization(system, 0.0, q0, jnp.asarray(qd))
        mu = np.linalg.eigvals(np.asarray(jax.jit(lambda f, v: jnp.block([[jnp.zeros((2, 2)), jnp.eye(2)], [f, v]]))(
            lin.Fq, lin.Fv)))
        rate = np.max(np.where(mu.real < 0, np.abs(mu), 0.0))
        np.testing.assert_allclose(float(stability.fast_rate(lin.Fq, lin.Fv)), rate, rtol=1e-12)
        dt = 1.4 / rate
        amp = np.abs(1 + dt * mu + (dt * mu) ** 2 / 2 + (dt * mu) ** 3 / 6 + (dt * mu) ** 4 / 24)
        np.testing.assert_allclose(float(stability.growth("rk4", lin.Fq, lin.Fv, dt)),
                                   np.max(np.where(mu.real < 0, amp, 0.0)), rtol=1e-12)


def test_sharded_five_bar_study_with_large_chunks_finishes(tmp_path):
    """Regression: `jaxmech montecarlo five_bar` on 2 host devices with one 1,000-sample chunk waited forever
    (0 % CPU) on a 2-core host, both device programs blocked inside the LAPACK eigenvalue kernel; with 200-sample
    chunks it ran.  A time limit turns a hang into a failure."""
    out = tmp_path / "mc"
    cmd = [sys.executable, "-m", "jaxmech", "montecarlo", "five_bar", "--n", "1000", "--t-final", "0.01",
           "--step-check", "0", "--lambda-d", "5,-2", "--devices", "2", "--out", str(out)]
    try:
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=300, cwd=ROOT, env={**os.environ})
    except subprocess.TimeoutExpired:
        pytest.fail("the sharded five-bar study did not finish within 300 s (the LAPACK deadlock is back?)")
    assert p.returncode == 0, p.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert summary["samples"] == 1000 and summary["ok"] == 1000
    assert json.loads((out / "manifest.json").read_text())["config"]["chunk_size"] == 1000
