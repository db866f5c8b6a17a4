"""The tuning surrogate: softsat, the boundary-layer rate and its floors, continuation and smoothing."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm
from jaxmech.control import SOFTSAT_SHARPNESS, switch
from tuning import Objective, make_loss
from tuning import params as gp
from tuning.surrogate import RK4_LIMIT, Surrogate, layer_floor, max_layer_rate, reference_floor, switching_rate

MECH = jm.mechanism("slider_crank")


def test_softsat_is_a_smooth_sat_within_its_bound():
    x = jnp.linspace(-6.0, 6.0, 24001)
    s, c = switch("softsat", x), switch("sat", x)
    gap = np.log(2.0) / (2.0 * SOFTSAT_SHARPNESS)
    assert float(jnp.max(jnp.abs(s - c))) <= gap + 1e-12
    assert float(jnp.max(jnp.abs(s - c))) > 0.99 * gap  # the bound is attained (at ±1)
    np.testing.assert_allclose(s, -s[::-1], atol=1e-15)
    assert np.all(np.diff(np.asarray(s)) >= -1e-15)  # non-decreasing, to the round-off of the difference of log-coshes
    assert float(switch("softsat", 1e8)) == 1.0 and float(switch("softsat", -1e8)) == -1.0
    slope = jax.vmap(jax.grad(lambda x: switch("softsat", x)))(x)
    assert float(slope[12000]) == pytest.approx(np.tanh(SOFTSAT_SHARPNESS), rel=1e-12)
    assert bool(jnp.all(jnp.isfinite(slope)))


def test_layer_ratio_is_the_feedforward_torque_squared_over_the_inertia():
    """(LᵀY1)²/A on the desired motion against inverse dynamics through the engine's forward dynamics."""
    ref = jm.quintic(4.712, 5.76, 0.4)
    g = jm.Gains(Lambda=7.0, eps=0.03, alpha_bar=2.0)
    n = MECH.geometry.n_dependent + MECH.dof
    # compiled once for the three times (op by op each call is hundreds of dispatches)
    accel = jax.jit(lambda q, qd, tau: jm.forward_dynamics(MECH, q, qd, jnp.zeros(n).at[-1].set(tau))[0])
    rate_of = jax.jit(switching_rate)
    for t in (0.05, 0.13, 0.3):
        q, qd, qdd, _ = jm.reference.evaluate(ref, t)
        a0, a1 = accel(q, qd, 0.0), accel(q, qd, 1.0)
        tau_ff, inertia = (qdd[0] - a0) / (a1 - a0), 1.0 / (a1 - a0)
        ratio, rate = rate_of(MECH, g, ref, t, q, qd)
        np.testing.assert_allclose(ratio, tau_ff**2 / inertia, rtol=1e-10)
        np.testing.assert_allclose(rate, 2.0 * ratio / 0.03, rtol=1e-12)


def test_reference_floor_bounds_the_layer_rate_and_follows_the_move():
    dt = 1e-3
    slow, fast = jm.quintic(4.712, 5.76, 0.5, 15.0), jm.quintic(4.712, 5.76, 0.3, 15.0)
    floor = jax.jit(reference_floor)  # one compilation for both moves (op by op: thousands of dispatches)
    rho_slow, rho_fast = float(floor(MECH, slow, dt)), float(floor(MECH, fast, dt))
    assert rho_fast > 4.0 * rho_slow  # (LᵀY1)² grows like 1/T⁴ with the move's accelerations
    # ε = ρ ᾱ keeps r_sw dt ≤ κ along a run that tracks the move (with margin for the tracking error)
    gains = jm.Gains(Lambda=8.0, K=20.0, eps=rho_fast * 2.0, alpha_bar=2.0)
    assert max_layer_rate(MECH, gains, fast, 4.712, dt, 0.6) <= 1.0
    # a ten times thinner layer is past RK4's limit somewhere on the same move
    thin = jm.Gains(Lambda=8.0, K=20.0, eps=rho_fast * 0.2, alpha_bar=2.0)
    assert max_layer_rate(MECH, thin, fast, 4.712, dt, 0.6) > RK4_LIMIT
    # and the trajectory-based floor agrees with it within the p-norm's slack
    on_run = layer_floor(MECH, gains, fast, 4.712, dt, 0.6)
    assert 0.7 * rho_fast < on_run < 1.1 * rho_fast
    # differentiable in the move time
    d = jax.jit(jax.grad(lambda T: reference_floor(MECH, jm.quintic(4.712, 5.76, T, 15.0), dt)))(0.3)
    assert float(d) < 0


def test_surrogate_settings_and_their_checks():
    s = Surrogate(switching="tanh", widen=8.0, widen_steps=4, smoothing=0.1, samples=4, seed=2)
    assert [s.widening(k) for k in range(6)] == pytest.approx([8.0, 8.0**0.75, 8.0**0.5, 8.0**0.25, 1.0, 1.0])
    d = s.directions(3)
    np.testing.assert_allclose(d[:2], -d[2:])
    assert d.shape == (4, 3) and s.real() == Surrogate()
    for kw, msg in (({"switching": "relu"}, "unknown switching"), ({"eps_floor": -1.0}, "eps_floor"),
                    ({"widen": 0.5}, "widen"), ({"smoothing": 0.1, "samples": 3}, "even number")):
        with pytest.raises(ValueError, match=msg):
            Surrogate(**kw)


def test_surrogate_loss_uses_its_law_floor_and_widening():
    names = ("Lambda", "eps", "alpha_bar")
    b = gp.check(names, None)
    ref = jm.quintic(4.712, 5.76, 0.3, 15.0)
    draws = {"params": {}, "mu": jnp.zeros(1)}
    obj = Objective(weights={"itse": 1.0, "effort": 1e-3})
    kw = dict(t_final=0.5, dt=1e-3)
    z = gp.from_gains(jm.Gains(Lambda=6.0, eps=0.02, alpha_bar=1.5), names, b)
    rho = 0.1
    floored, _ = make_loss(MECH, obj, ref, names, b, jm.Gains(), draws, surrogate=Surrogate(eps_floor=rho), **kw)
    plain, _ = make_loss(MECH, obj, ref, names, b, jm.Gains(), draws, **kw)
    # the floor is max(ε, ρ ᾱ): the same loss as the plain law at that ε, and none above it
    z_same = gp.from_gains(jm.Gains(Lambda=6.0, eps=rho * 1.5, alpha_bar=1.5), names, b)
    np.testing.assert_allclose(floored(z), plain(z_same), rtol=1e-12)
    z_above = gp.from_gains(jm.Gains(Lambda=6.0, eps=0.2, alpha_bar=1.5), names, b)
    np.testing.assert_allclose(floored(z_above), plain(z_above), rtol=1e-14)
    widened = float(plain(z, jnp.asarray(3.0)))
    z_wide = gp.from_gains(jm.Gains(Lambda=6.0, eps=0.06, alpha_bar=1.5), names, b)
    np.testing.assert_allclose(widened, plain(z_wide), rtol=1e-12)
    tanh, _ = make_loss(MECH, obj, ref, names, b, jm.Gains(), draws, surrogate=Surrogate(switching="tanh"), **kw)
    assert abs(float(tanh(z)) - float(plain(z))) > 1e-6
    # the reference floor: the same as a static floor at the value it computes for this move
    dyn, _ = make_loss(MECH, obj, ref, names, b, jm.Gains(), draws, surrogate=Surrogate(floor_reference=True), **kw)
    static, _ = make_loss(MECH, obj, ref, names, b, jm.Gains(), draws,
                          surrogate=Surrogate(eps_floor=float(reference_floor(MECH, ref, 1e-3))), **kw)
    np.testing.assert_allclose(dyn(z), static(z), rtol=1e-12)


def test_history_records_whether_each_step_fell_along_the_gradient():
    """fell, agreement and fell_fraction read back from the losses and gradients the history holds."""
    from tuning import tune

    seen = []
    obj = Objective(weights={"itse": 1.0, "effort": 1e-3})
    res = tune(MECH, obj, jm.setpoint(5.76, 15.0), names=("Lambda", "eps"), init=jm.Gains(eps=0.5), steps=4,
               t_final=0.3, dt=1e-3, progress=seen.append)
    h = res.history
    assert "fell" not in h[0] and all("fell" in x for x in h[1:])
    for prev, cur in zip(h, h[1:]):
        assert cur["fell"] == (cur["loss"] < prev["loss"])
        np.testing.assert_allclose(cur["agreement"], (cur["loss"] - prev["loss"]) / prev["predicted"], rtol=1e-12)
    fell = [x["fell"] for x in h[1:]]
    assert h[-1]["fell_fraction"] == pytest.approx(sum(fell) / len(fell))
    assert [r["step"] for r in seen] == [0, 1, 2, 3] and seen[-1]["fell_fraction"] == h[-1]["fell_fraction"]
    # a smooth, wide layer: the first-order prediction holds at Adam's step (agreement near 1)
    assert all(0.5 < x["agreement"] < 1.5 for x in h[1:])
