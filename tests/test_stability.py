"""Step-size safety (issue 15 item 1): the in-rollout check against what the step really does."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm
from jaxmech import integrators, stability

GAINS = jm.Gains()
T_FINAL = 0.2  # the toggle's fastest layer mode (4e3 1/s) is at t = 0.18 s on the paper move
DTS = tuple(T_FINAL / n for n in (1000, 320, 280, 250))  # 0.2 ms (resolved) and 0.63-0.8 ms, around RK4's limit on the sliding mode
STEPS = 1000  # every dt runs this many steps (0.2-0.8 s, each past T_FINAL): one compiled batch per kind of run for all dts
PER_DT = 64


def _toggle_runs(dt, steps, scales, step_check):
    nominal = jm.mechanism("toggle")
    ref = jm.setpoint(5.76, 15.0)

    def one(s):
        plant = nominal.with_params(**{k: nominal.params[k] * s[i] for i, k in enumerate(nominal.geometry.masses)})
        return jm.simulate(plant, GAINS, ref, [4.712], [0.0], steps * dt, dt, controller=nominal,
                           step_check=step_check)

    return jax.vmap(one)(scales)


def test_monte_carlo_near_the_limit_flags_exactly_the_wrong_runs():
    """256 toggles (masses ±20 %, dt around the limit): every run more than 1e-3 rad from the same run at dt/10
    is flagged unstable step, none that agrees within 1e-5 rad is.

    Each dt runs STEPS steps, so that the three kinds of run (checked, unchecked, at dt/10) are one compilation
    each for all four dts: the horizons are 0.2 s (the resolved dt) to 0.8 s, each covering T_FINAL and the
    layer mode's peak at 0.18 s."""
    rng = np.random.default_rng(0)
    nominal = jm.mechanism("toggle")
    wrong, right, flagged_wrong, flagged_right = 0, 0, 0, 0
    for dt in DTS:
        scales = jnp.asarray(rng.uniform(0.8, 1.2, (PER_DT, len(nominal.geometry.masses))))
        checked = _toggle_runs(dt, STEPS, scales, True)
        plain = _toggle_runs(dt, STEPS, scales, False)
        fine = _toggle_runs(dt / 10, 10 * STEPS, scales, False)
        stride = (fine.t.shape[1] - 1) // (plain.t.shape[1] - 1)
        np.testing.assert_allclose(np.asarray(fine.t[0, ::stride]), np.asarray(plain.t[0]), atol=1e-12)
        assert float(plain.t[0, -1]) >= T_FINAL - 1e-12  # every horizon covers the layer mode's peak
        diff = np.abs(np.asarray(plain.q[:, :, 0]) - np.asarray(fine.q[:, ::stride, 0])).max(axis=1)
        flagged = np.asarray(checked.status) == jm.Status.UNSTABLE_STEP
        assert not (np.asarray(plain.status) == jm.Status.UNSTABLE_STEP).any()  # step_check=False: never flagged
        wrong += int((diff > 1e-3).sum())
        right += int((diff < 1e-5).sum())
        flagged_wrong += int((flagged & (diff > 1e-3)).sum())
        flagged_right += int((flagged & (diff < 1e-5)).sum())
        # the flagged runs report their rate and a safe step that makes the step stable there
        rate, safe = np.asarray(checked.status_rate)[flagged], np.asarray(checked.safe_dt)[flagged]
        assert np.all(safe < dt) and np.all(np.abs(safe * rate - stability.REAL_LIMIT["rk4"]) < 1e-6 * safe * rate)
    print(f"wrong {wrong} (flagged {flagged_wrong}), right {right} (flagged {flagged_right})")
    assert wrong > 20 and right > 20  # both kinds are in the sample
    assert flagged_wrong == wrong
    assert flagged_right == 0


def test_stability_functions_and_limits():
    """R(z) of each registered method against its one-step matrix on ẏ = λy (as q̈ = λ q̇), and the real-axis limits."""
    amplification = jax.jit(integrators.amplification, static_argnums=0)  # one compilation per method, not op by op
    for name in ("euler", "heun", "rk4", "ros2", "rodas3", "rodas4", "exprb22", "exprb32", "exprb43", "exprb43_sat"):
        for z in (-0.5, -2.0, -2.7, -10.0):
            M = amplification(name, jnp.zeros((1, 1)), jnp.full((1, 1), z), 1.0)
            assert abs(float(M[1, 1]) - float(np.real(integrators.STABILITY[name](z)))) < 1e-12 * max(1.0, abs(float(M[1, 1])))
    for name, x in stability.REAL_LIMIT.items():
        if name in stability._POLYNOMIALS:
            assert abs(float(stability._abs_polynomial(stability._POLYNOMIALS[name], jnp.asarray(-x), jnp.asarray(0.0))) - 1) < 1e-12
    # the linearly implicit methods are stable on every decaying mode: never flagged
    assert not bool(stability.unstable("rodas4", jnp.full((1, 1), -1e8), jnp.full((1, 1), -1e5), 1e-3))
    assert bool(stability.unstable("rk4", jnp.zeros((1, 1)), jnp.full((1, 1), -3000.0), 1e-3))
    assert not bool(stability.unstable("rk4", jnp.zeros((1, 1)), jnp.full((1, 1), -2700.0), 1e-3))


def test_layer_slope_is_in_the_check():
    """The quick-return at 1 ms: its states are outside the boundary layer (sat's slope 0), but the layer's mode
    (up to 1.4e6 1/s) is what the step fails to resolve: flagged, with the layer's rate."""
    qr = jm.mechanism("quick_return")
    tr = jm.simulate(qr, GAINS, jm.setpoint(4.712, 15.0), [np.pi], [0.0], 0.5, 1e-3)
    assert int(tr.status) == jm.Status.UNSTABLE_STEP, tr.status_message()
    assert float(tr.status_rate) > 1e4


def test_suggested_integrator_takes_the_split_exponential_step_where_rk4_would_need_microseconds():
    """The quick-return's layer along its paper move needs RK4 below 2e-6 s (jaxmech.paper.DT): ``exprb43_sat`` at
    1 ms instead (2,000 steps for 2 s against millions); the slider-crank's 1 ms stays on RK4, as does any law but
    ``sat`` (whose edges ``exprb43_sat`` splits its steps at)."""
    from jaxmech.simulate import STIFF_DT

    qr, sc = jm.mechanism("quick_return"), jm.mechanism("slider_crank")
    assert jm.suggested_dt(qr) < 2e-6 and jm.suggested_integrator(qr) == "exprb43_sat"
    assert jm.suggested_integrator(qr, switching="tanh") == "rk4"
    assert jm.suggested_dt(sc) == 1e-3 >= STIFF_DT and jm.suggested_integrator(sc) == "rk4"
    assert jm.suggested_dt(qr, integrator="exprb43_sat") == 1e-3


def test_simulate_without_dt_takes_the_suggested_integrator_and_its_step(monkeypatch):
    """``simulate(qr, gains, ref)`` had run 4,000,000 RK4 steps of 5e-7 s (21 s, 4 M samples); with neither ``dt`` nor
    an integrator it now takes ``suggested_integrator``'s at its step.  A given ``dt`` keeps RK4; ``"auto"`` under
    ``vmap`` is refused (the rollout itself is replaced: only the choice is tested)."""
    import importlib

    simulate_module = importlib.import_module("jaxmech.simulate")
    chosen = []
    monkeypatch.setattr(simulate_module, "closed_loop_rollout",
                        lambda *a, integrator, **k: chosen.append((integrator, float(a[5]))))
    qr, sc = jm.mechanism("quick_return"), jm.mechanism("slider_crank")
    ref = jm.setpoint(5.76, 15.0)
    jm.simulate(qr, jm.Gains(), ref, t_final=0.1)
    jm.simulate(sc, jm.Gains(), ref, t_final=0.1)
    jm.simulate(qr, jm.Gains(), ref, t_final=0.1, dt=1e-4)
    jm.simulate(qr, jm.Gains(), ref, t_final=0.1, dt=1e-4, integrator="auto")
    assert chosen == [("exprb43_sat", 1e-3), ("rk4", 1e-3), ("rk4", 1e-4), ("exprb43_sat", 1e-4)]
    with pytest.raises(ValueError, match="integrator='auto' picks an integrator from the plant's concrete parameters"):
        jax.vmap(lambda m2: jm.simulate(sc.with_params(m2=m2), jm.Gains(), ref, t_final=0.1, dt=1e-3,
                                        integrator="auto"))(jnp.array([1.0, 1.1]))
