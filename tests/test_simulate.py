"""simulate(): compilation once per configuration, vmap, decimation, status, integrators, signs."""

import sys
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm
from reference import paper_models
from jaxmech.model import Mechanism
from jaxmech.simulate import QUICK_COMPILER_OPTIONS, _rollout, _rollout_compiled_with, host_cores, option_items

SC = jm.mechanism("slider_crank")


GAINS = jm.Gains(Lambda=5.0, K=20.0, eps=0.05)
REF = jm.setpoint(5.76, 15.0)


def test_jit_traces_once_for_new_numbers():
    jm.simulate(SC, GAINS, REF, [4.712], [0.0], 0.2, 1e-3)
    before = _rollout._cache_size()
    for k, m2 in enumerate((1.0, 1.3, 1.6)):
        jm.simulate(SC.with_params(m2=m2), jm.Gains(Lambda=4.0 + k, K=10.0 * k, eps=0.02 + k),
                     jm.setpoint(5.5 + 0.1 * k, 10.0 + k), [4.712 + 0.01 * k], [0.1 * k], 0.2, 1e-3)
    assert _rollout._cache_size() == before
    jm.simulate(SC, GAINS, REF, [4.712], [0.0], 0.3, 1e-3)  # a new horizon is a new static configuration
    assert _rollout._cache_size() == before + 1


def test_traced_stride_shares_one_compilation_and_gives_the_same_run():
    """``traced_stride=True``: runs with the same number of samples (dt, save_every) = (1 ms, 5) and (0.25 ms, 20), as
    the step check makes them, compile once and equal the static-stride runs bit for bit; reverse mode is refused."""
    runs = {}
    before = _rollout._cache_size()
    for dt, k in ((1e-3, 5), (2.5e-4, 20)):
        runs[dt] = jm.simulate(SC, GAINS, REF, [4.712], [0.0], 0.4, dt, save_every=k, traced_stride=True)
    assert _rollout._cache_size() == before + 1
    for dt, k in ((1e-3, 5), (2.5e-4, 20)):
        static = jm.simulate(SC, GAINS, REF, [4.712], [0.0], 0.4, dt, save_every=k)
        for field in ("t", "q", "qd", "tau", "lam"):
            np.testing.assert_array_equal(np.asarray(getattr(runs[dt], field)), np.asarray(getattr(static, field)))
    assert runs[1e-3].t.shape == (81,) and np.asarray(runs[2.5e-4].t)[-1] == pytest.approx(0.4, abs=1e-15)
    assert np.abs(np.asarray(runs[1e-3].q) - np.asarray(runs[2.5e-4].q)).max() > 0  # two different runs

    def loss(lam, traced):
        traj = jm.simulate(SC, jm.Gains(Lambda=lam, K=20.0, eps=0.05), REF, [4.712], [0.0], 0.02, 1e-3, save_every=5,
                           traced_stride=traced)
        return traj.q[-1, 0]

    assert float(jax.jacfwd(loss)(5.0, True)) == pytest.approx(float(jax.grad(loss)(5.0, False)), rel=1e-10)
    with pytest.raises(ValueError, match="Reverse-mode"):
        jax.grad(loss)(5.0, True)


def test_vmap_over_params_gains_states_and_references():
    masses = jnp.array([1.0, 1.18, 1.5])
    lams = jnp.array([4.0, 5.0, 6.0])
    q0s = jnp.array([[4.70], [4.712], [4.72]])
    targets = jnp.array([5.6, 5.76, 5.9])

    def run(m2, lam, q0, target):
        return jm.simulate(SC.with_params(m2=m2), jm.Gains(Lambda=lam, K=20.0, eps=0.05), jm.setpoint(target, 15.0), q0,
                            jnp.zeros(1), 0.3, 1e-3, save_every=10)

    batch = jax.vmap(run)(masses, lams, q0s, targets)
    assert batch.q.shape == (3, 31, 1)
    single = run(masses[2], lams[2], q0s[2], targets[2])
    np.testing.assert_allclose(batch.q[2], single.q, rtol=0, atol=1e-13)
    np.testing.assert_allclose(batch.lam[2], single.lam, rtol=0, atol=1e-10)


def test_save_every_decimates_the_same_run():
    full = jm.simulate(SC, GAINS, REF, [4.712], [0.0], 0.5, 1e-3)
    every = jm.simulate(SC, GAINS, REF, [4.712], [0.0], 0.5, 1e-3, save_every=25)
    assert full.t.shape == (501,) and every.t.shape == (21,)
    np.testing.assert_allclose(every.q, full.q[::25], rtol=0, atol=1e-14)
    np.testing.assert_allclose(every.t, full.t[::25], rtol=0, atol=1e-12)
    np.testing.assert_allclose(every.tau, full.tau[::25], rtol=0, atol=1e-10)


def test_trajectory_fields_against_the_printed_closed_forms():
    """Every saved field of a run with a slider load and friction, against the paper's printed slider-crank
    (tests/reference/paper_models.py: Eqs. 27-35), not against the expressions simulate evaluates.

    From the saved state, ``U`` and friction, the printed model gives ``θ̈`` and ``λ`` (the rows
    ``M(Lθ̈ + L̇θ̇) + N_C Q̇ + N_G = U + Jxᵀ(f_load + F) − Φ_Qᵀλ``): ``λ`` must be the saved ``λ``, and the
    rod-and-slider vertical balance ``N = (m2 + mB) g + m2 ÿ_G2 − λ`` the saved normal force.
    """
    dt, load, mu, visc, vs = 1e-3, -8.0, 0.3, 0.5, 0.05
    tr = jm.simulate(SC, GAINS, REF, [4.712], [1.0], 0.3, dt,
                      loads=jm.Loads(slider_force=load, coulomb=mu, viscous=visc, smoothing=vs))
    p = {k: float(v) for k, v in SC.params.items()}
    r, l, g = p["r"], p["l"], p["g"]
    th, thd = np.asarray(tr.q[:, 0]), np.asarray(tr.qd[:, 0])
    lam, U, F, N = np.asarray(tr.lam[:, 0]), np.asarray(tr.U), np.asarray(tr.friction[:, 0]), np.asarray(tr.normal[:, 0])
    phi = np.arcsin(r * np.sin(th) / l)  # Eq. (28), cos φ > 0
    np.testing.assert_allclose(np.asarray(tr.Q), np.stack([phi, th], 1), rtol=0, atol=1e-15)
    np.testing.assert_allclose(np.asarray(tr.x[:, 0]), r * np.cos(th) + np.sqrt(l**2 - r**2 * np.sin(th) ** 2),
                               rtol=0, atol=1e-15)  # Eq. (30)
    L_phi = r * np.cos(th) / (l * np.cos(phi))  # Eq. (34)
    np.testing.assert_allclose(np.asarray(tr.tau[:, 0]), L_phi * U[:, 0] + U[:, 1], rtol=0, atol=1e-12)
    # f1 = l cos φ λ and f2 = −r cos θ λ (the text after Eq. 36)
    np.testing.assert_allclose(np.asarray(tr.f), np.stack([l * np.cos(phi) * lam, -r * np.cos(th) * lam], 1),
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.asarray(tr.s1[:, 0]), thd + 5.0 * (th - 5.76), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(tr.q_d[:, 0]), 5.76, rtol=0, atol=0)
    np.testing.assert_allclose(np.asarray(tr.lam_c[:, 0]), 15.0 - 20.0 * (lam - 15.0), rtol=0, atol=1e-11)  # Eq. (16)
    v = -r * np.sin(th) * thd - l * np.sin(phi) * L_phi * thd  # ẋ_B from Eq. (29)
    np.testing.assert_allclose(F, -mu * np.abs(N) * np.tanh(v / vs) - visc * v, rtol=0, atol=1e-12)
    for k in range(len(th)):
        P = paper_models.slider_crank(th[k], thd[k], p)
        G = U[k] + P.Jx[0] * (load + F[k])
        lhs = np.stack([P.M @ P.L, P.Phi_Q[0]], 1)
        qdd, lam_k = np.linalg.solve(lhs, G - P.M @ P.Ld * thd[k] - P.Nc @ P.Qd - P.NG)
        np.testing.assert_allclose(lam[k], lam_k, rtol=1e-12, err_msg=f"lambda at sample {k}")
        (_, m_rod, m_s, c1, c0), = P.rods
        np.testing.assert_allclose(N[k], (m_rod + m_s) * g + m_rod * (c1 * qdd + c0) - lam_k, rtol=1e-12,
                                   err_msg=f"normal force at sample {k}")
    assert np.abs(F).max() > 1.0 and abs(float(lam[-1]) - 15.0) < 0.5  # friction acts; λ near λ_d (error λ_m/(1+K))


@pytest.mark.parametrize("integrator", ["rk4", "heun", "euler", "semi_implicit_euler"])
def test_integrators_converge_at_their_order(integrator):
    """With smooth (tanh) switching and a wide layer (ε = 5): sat's kinks, and the stiff
    inside of a thin layer (rate |LᵀY1|²/(εA)), would hide the asymptotic order."""
    order = jm.integrators.ORDER[integrator]
    gains = jm.Gains(Lambda=5.0, K=20.0, eps=5.0)
    ref = jm.simulate(SC, gains, REF, [4.712], [0.0], 0.4, 1e-5, save_every=400, switching="tanh")
    errs = []
    for dt in (4e-3, 2e-3):
        tr = jm.simulate(SC, gains, REF, [4.712], [0.0], 0.4, dt, integrator=integrator, save_every=round(4e-3 / dt),
                         switching="tanh")
        errs.append(float(jnp.abs(tr.q[:, 0] - ref.q[:, 0]).max()))
    rate = np.log2(errs[0] / errs[1])
    assert rate > order - 0.6, (errs, rate)


def test_literal_printed_signs_diverge():
    """docs/paper-errata.md, item 1: the paper's M, N_C, N_G carry a leading minus; used literally (in plant
    and controller alike) the loop runs away: |θ̇| passes 200 rad/s within about 0.11 s.
    That is why jaxmech uses physical signs (M positive definite)."""
    p = dict(SC.params)
    literal = Mechanism(SC.geometry, "paper", {**p, "m1": -p["m1"], "m2": -p["m2"], "mB": -p["mB"]})
    M = jm.mass_matrix(literal, jm.full_coordinates(literal, jnp.array([4.712])))
    np.testing.assert_allclose(M, -jm.mass_matrix(SC, jm.full_coordinates(SC, jnp.array([4.712]))))
    tr = jm.simulate(literal, GAINS, REF, [4.712], [0.0], 0.2, 1e-4, save_every=10)
    fast = np.asarray(jnp.abs(tr.qd[:, 0]) > 200.0) | ~np.asarray(tr.valid)
    assert fast.any()
    assert float(tr.t[np.argmax(fast)]) <= 0.12
    physical = jm.simulate(SC, GAINS, REF, [4.712], [0.0], 0.2, 1e-4, save_every=10)
    assert float(jnp.abs(physical.qd).max()) < 20.0


def test_singular_run_stops_and_reports():
    mech = jm.mechanism("slider_crank", r=0.22, l=0.21)  # r > l: the rod cannot follow past θ = 1.27 rad
    tr = jm.simulate(mech, jm.Gains(Lambda=5.0, K=0.0, eps=0.05), jm.setpoint(1.6, 0.0), [0.5], [0.0], 2.0, 1e-3)
    assert jm.Status(int(tr.status)) in (jm.Status.SINGULAR, jm.Status.NON_FINITE)
    assert 0 < float(tr.t_status) < 2.0
    assert "at t =" in tr.status_message()
    good = np.asarray(tr.valid)
    assert good[0] and not good[-1]
    assert np.all(np.isfinite(np.asarray(tr.q)[good]))


@pytest.mark.parametrize(
    "kwargs,match",
    [
        (dict(dt=0.0), "dt=0.0 must be > 0"),
        (dict(dt=-1e-3), "dt=-0.001 must be > 0"),
        (dict(t_final=0.0), "t_final=0.0 must be > 0"),
        (dict(t_final=1e5, dt=1e-4), "exceeds the limit"),
        (dict(t_final=0.1005), "whole number of steps"),
        (dict(gains=jm.Gains(eps=0.0)), "eps=0.0 must be > 0"),
        (dict(gains=jm.Gains(Lambda=float("nan"))), "Lambda=nan is not finite"),
        (dict(gains=jm.Gains(K=-1.0)), "K=-1.0 must be non-negative"),
        (dict(switching="smooth"), "unknown switching 'smooth'"),
        (dict(regressor="exact"), "unknown regressor 'exact'"),
        (dict(integrator="rk45"), "unknown integrator 'rk45'"),
        (dict(q0=[1.0, 2.0]), "must have length 1"),
        (dict(qd0=[float("nan")]), r"qd0=\[nan\] is not finite"),
        (dict(loads=jm.Loads(coulomb=float("inf"))), "loads coulomb=inf is not finite"),
    ],
)
def test_bad_simulation_input(kwargs, match):
    args = dict(gains=GAINS, reference=REF, q0=[4.712], qd0=[0.0], t_final=0.1, dt=1e-3)
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        jm.simulate(SC, args.pop("gains"), args.pop("reference"), args.pop("q0"), args.pop("qd0"), **args)


def test_a_reference_with_a_non_finite_value_is_refused_where_it_is_built():
    """A NaN λ_d had left the motion finite (the force loop does not enter the reduced dynamics) and the run's status
    ok, with NaN torques and forces."""
    nan, inf = float("nan"), float("inf")
    for build, match in ((lambda: jm.setpoint(5.76, nan), "setpoint reference: lambda_d=nan is not finite"),
                         (lambda: jm.periodic(5.76, inf, 1.0, 15.0), "periodic reference: amplitude=inf"),
                         (lambda: jm.quintic(4.712, nan, 0.5), "quintic reference: q_end=nan")):
        with pytest.raises(ValueError, match=match):
            build()


def test_a_non_finite_value_traced_under_vmap_fails_its_sample_from_the_start():
    """Traced values escape the checks of the arguments: a NaN λ_d (also from a vmapped or jitted caller) had given
    status ok with NaN torques, the motion finite.  Its sample is non-finite at t = 0; the others are untouched."""
    import dataclasses

    def run(lambda_d):
        return jm.simulate(SC, GAINS, dataclasses.replace(REF, lambda_d=lambda_d), [4.712], [0.0], 0.02, 1e-3)

    batch = jax.vmap(run)(jnp.array([15.0, jnp.nan]))
    assert np.asarray(batch.status).tolist() == [jm.Status.OK, jm.Status.NON_FINITE]
    assert np.asarray(batch.t_status).tolist() == [np.inf, 0.0]
    assert np.isnan(np.asarray(batch.tau[1])).all() and np.isfinite(np.asarray(batch.q[1])).all()
    one = run(15.0)
    np.testing.assert_allclose(np.asarray(batch.tau[0]), np.asarray(one.tau), rtol=1e-12)
    bad = jax.tree_util.tree_map(lambda x: x[1], batch)
    assert bad.status_message() == ("non-finite at t = 0 s: a parameter, a reference value or the initial state is "
                                    "inf or NaN")


def test_cannot_assemble_initial_angle():
    mech = jm.mechanism("slider_crank", r=0.4, l=0.305)
    with pytest.raises(ValueError, match="cannot assemble at theta=1.5"):
        jm.simulate(mech, GAINS, REF, [1.5], [0.0], 0.1, 1e-3)


def test_eps_zero_is_fine_with_sign_switching():
    tr = jm.simulate(SC, jm.Gains(eps=0.0), REF, [4.712], [0.0], 0.1, 1e-3, switching="sign")
    assert tr.status_message() == "ok"


def test_unstable_step_is_a_status_with_the_safe_step():
    """Issue 15: RK4 at 1 ms is beyond the toggle's sliding-mode limit (rate ~2.9e3 1/s): the run says so, in-jit."""
    toggle = jm.mechanism("toggle")
    bad = jm.simulate(toggle, GAINS, jm.setpoint(5.76, 15.0), [4.712], [0.0], 0.01, 1e-3)
    assert int(bad.status) == jm.Status.UNSTABLE_STEP == 3
    assert float(bad.t_status) == 0.0
    assert 2.5e3 < float(bad.status_rate) < 4.5e3
    # the safe step is the RK4 limit on that rate, and the run at it is stable
    assert abs(float(bad.safe_dt) * float(bad.status_rate) - 2.785293563405282) < 1e-6
    assert bad.status_message().startswith("unstable step at t = 0 s: the closed loop's fastest mode there")
    assert "stable only for dt <= 0.00095" in bad.status_message()
    # the step offered: within half the limit on that rate (2.785 / 2 / 2.92e3 = 4.8e-4 s), of the form {1, 2, 5}·10^k
    assert bad.status_message().endswith("a step that resolves it: dt = 0.0002 s")
    assert not np.asarray(bad.valid)[1:].any()  # every later sample is marked untrustworthy
    # at 2 ms the run goes non-finite 4 steps after that check (before the next one): the final status, and the
    # unstable step before it (10 steps: the same compiled program)
    worse = jm.simulate(toggle, GAINS, jm.setpoint(5.76, 15.0), [4.712], [0.0], 0.02, 2e-3)
    assert int(worse.status) == jm.Status.NON_FINITE and float(worse.t_status) == pytest.approx(0.008)
    assert float(worse.status_rate) == float(bad.status_rate)  # the same state's check
    assert float(worse.safe_dt) == pytest.approx(float(bad.safe_dt), rel=1e-9)
    assert worse.status_message() == ("non-finite at t = 0.008 s, after a step beyond rk4's stability: the closed "
                                      "loop's fastest mode had rate 2.92e+03 1/s, stable only for dt <= 0.000953 s")
    good = jm.simulate(toggle, GAINS, jm.setpoint(5.76, 15.0), [4.712], [0.0], 0.01, 1e-4)
    assert good.status_message() == "ok" and float(good.safe_dt) == np.inf and float(good.status_rate) == 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        jm.simulate(toggle, GAINS, jm.setpoint(5.76, 15.0), [4.712], [0.0], 0.01, 1e-3)  # a status, no warning


def test_a_direct_call_and_a_jitted_one_give_the_same_run_and_status():
    """A direct call groups the step checks outside the steps (10 at a time, the last group padded past the end:
    1,203 steps); under jit each step branches on its count.  The thin layer's slider-crank at 1 ms is flagged at
    t = 0.08 s, not at the first check: the same samples, status, time, rate and safe step both ways."""
    mech = jm.mechanism("slider_crank")
    gains, ref = jm.Gains(eps=0.005), jm.setpoint(5.76, 15.0)
    run = lambda m: jm.simulate(m, gains, ref, jnp.asarray([4.712]), jnp.zeros(1), 1.203, 1e-3)  # noqa: E731
    direct, jitted = run(mech), jax.jit(run)(mech)
    assert int(direct.status) == jm.Status.UNSTABLE_STEP and float(direct.t_status) == pytest.approx(0.08)
    for name in ("q", "qd", "status", "t_status"):  # what the loop computes
        np.testing.assert_array_equal(np.asarray(getattr(direct, name)), np.asarray(getattr(jitted, name)), err_msg=name)
    for name in ("tau", "lam", "status_rate", "safe_dt"):  # evaluated after it, in another program: rounding apart
        np.testing.assert_allclose(np.asarray(getattr(direct, name)), np.asarray(getattr(jitted, name)), rtol=1e-13,
                                   atol=0, err_msg=name)


def test_gains_as_python_numbers_and_as_arrays_share_one_compilation():
    """The paper's gains (Python numbers, weakly typed) and tuned ones (arrays) are the same program: simulate takes
    concrete gains as strongly typed arrays, so the second run compiles nothing (reproduce's tuned section)."""
    ref = jm.setpoint(5.76, 15.0)
    run = lambda g: jm.simulate(SC, g, ref, [4.712], [0.0], 0.037, 1e-3, save_every=1)  # noqa: E731
    before = _rollout._cache_size()
    paper_gains = run(jm.Gains(eps=0.05))
    compiled = _rollout._cache_size()
    tuned = run(jm.Gains(Lambda=jnp.asarray(5.5), K=jnp.asarray(30.0), eps=jnp.asarray(0.1), alpha_bar=np.float64(1.2),
                         alpha=jnp.asarray(1.0)))
    assert compiled == before + 1 and _rollout._cache_size() == compiled
    assert float(jnp.abs(tuned.q - paper_gains.q).max()) > 0  # other gains, another run of the same program


def test_quick_compiler_options_compile_another_program_with_the_same_run():
    """``compiler_options`` (reproduce's short runs): a program of its own, the same run to round-off."""
    options = jm.quick_compiler_options()
    assert options and set(options) <= set(QUICK_COMPILER_OPTIONS)
    ref = jm.setpoint(5.76, 15.0)
    run = lambda **kw: jm.simulate(SC, jm.Gains(), ref, [4.712], [0.0], 0.041, 1e-3, **kw)  # noqa: E731
    variant = _rollout_compiled_with(option_items(options))
    before, before_variant = _rollout._cache_size(), variant._cache_size()
    quick = run(compiler_options=options)
    assert variant._cache_size() == before_variant + 1 and _rollout._cache_size() == before
    plain = run()
    assert quick.status_message() == plain.status_message() == "ok"
    np.testing.assert_allclose(quick.q, plain.q, rtol=1e-13, atol=0)
    np.testing.assert_allclose(quick.tau, plain.tau, rtol=1e-11, atol=1e-12)
    assert float(jnp.abs(quick.q[-1] - quick.q[0]).max()) > 1e-3  # a run that moves


def test_references_quintic_and_periodic():
    q = jm.reference.evaluate(jm.quintic(4.712, 5.76, 0.5), 0.25)
    np.testing.assert_allclose(q[0], 0.5 * (4.712 + 5.76))
    end = jm.reference.evaluate(jm.quintic(4.712, 5.76, 0.5), 0.7)
    np.testing.assert_allclose(end[0], 5.76)
    assert float(end[1][0]) == 0.0 and float(end[2][0]) == 0.0
    # derivatives consistent with finite differences
    for ref in (jm.quintic(4.712, 5.76, 0.5), jm.periodic(5.0, 0.3, 0.8, lambda_d=15.0, lambda_amplitude=2.0)):
        t, h = 0.3, 1e-6
        qd_fd = (jm.reference.evaluate(ref, t + h)[0] - jm.reference.evaluate(ref, t - h)[0]) / (2 * h)
        qdd_fd = (jm.reference.evaluate(ref, t + h)[1] - jm.reference.evaluate(ref, t - h)[1]) / (2 * h)
        np.testing.assert_allclose(jm.reference.evaluate(ref, t)[1], qd_fd, rtol=1e-7)
        np.testing.assert_allclose(jm.reference.evaluate(ref, t)[2], qdd_fd, rtol=1e-6)
    tr = jm.simulate(SC, GAINS, jm.quintic(4.712, 5.76, 0.5, lambda_d=15.0), [4.712], [0.0], 1.0, 1e-3, save_every=10)
    assert float(jnp.abs(tr.q[:, 0] - tr.q_d[:, 0]).max()) < 0.05


def test_batch_compiler_options_add_the_elemental_emitters_only_to_fused_explicit_batches(monkeypatch):
    """512-bit vectors for every CPU batch; XLA:CPU's elemental emitters only for a fused closed loop under an explicit
    integrator (where they were measured faster), and only if this XLA takes the option (an unknown one is refused)."""
    from jaxmech.simulate import _xla_accepts

    simulation = sys.modules["jaxmech.simulate"]  # the module (``jm.simulate`` is the function)
    monkeypatch.setattr(simulation, "host_cores", lambda: 2)  # one device of two cores
    assert jm.batch_compiler_options() == {"xla_cpu_prefer_vector_width": 512}
    assert jm.batch_compiler_options(True, "exprb43_sat") == {"xla_cpu_prefer_vector_width": 512}
    fused = jm.batch_compiler_options(True, "rk4")
    assert fused["xla_cpu_prefer_vector_width"] == 512
    assert ("xla_cpu_use_fusion_emitters" in fused) == _xla_accepts("xla_cpu_use_fusion_emitters", False)
    assert not _xla_accepts("xla_cpu_no_such_option", True)
    assert _xla_accepts("xla_cpu_prefer_vector_width", 512)


def test_a_batch_on_every_core_is_compiled_without_xla_splitting_its_kernels(monkeypatch):
    """A batch sharded over as many host devices as there are cores: without XLA:CPU's parallel task assignment
    (every core runs a device already); on fewer devices it keeps it.  The option reaches XLA: a large elementwise
    kernel is split into tasks without it (where there is a second core to split for), and not with it."""
    simulation = sys.modules["jaxmech.simulate"]
    monkeypatch.setattr(simulation, "host_cores", lambda: 2)
    assert "xla_disable_hlo_passes" not in jm.batch_compiler_options(devices=1)
    sharded = jm.batch_compiler_options(True, "rk4", devices=2)
    assert sharded["xla_disable_hlo_passes"] == "cpu-parallel-task-assigner"
    assert sharded["xla_cpu_prefer_vector_width"] == 512
    # merged with reproduce's quick options, the lists of disabled passes are joined, not replaced
    quick = {"xla_disable_hlo_passes": "simplify-while-loops", "xla_backend_optimization_level": 0}
    merged = jm.merged_compiler_options(sharded, quick)
    assert merged["xla_disable_hlo_passes"] == "cpu-parallel-task-assigner,simplify-while-loops"
    assert merged["xla_backend_optimization_level"] == 0 and merged["xla_cpu_prefer_vector_width"] == 512
    assert jm.merged_compiler_options(None, {}) is None

    def compiled(options):
        x = jnp.linspace(0.0, 1.0, 1 << 20)
        return jax.jit(lambda x: jnp.tanh(x) * x + jnp.exp(-x), compiler_options=options).lower(x).compile().as_text()

    assert "outer_dimension_partitions" not in compiled(simulation.SHARDED_BATCH_COMPILER_OPTIONS)
    if host_cores() > 1:
        assert "outer_dimension_partitions" in compiled(None)
