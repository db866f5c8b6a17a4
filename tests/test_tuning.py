"""Gain tuning: exact gradients against finite differences, bounded parametrisation, resume, failures."""

import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

import jaxmech as jm
from tuning import Objective, TuningError, default_optimizer, initial_state, lbfgs_optimizer, make_loss, tune
from tuning import params as gp
from tuning.optimize import jacobian_by_directions

MECH = jm.mechanism("slider_crank")
REF = jm.setpoint(5.76, 15.0)
NAMES = ("Lambda", "K", "eps")
BOUNDS = gp.check(NAMES, None)
KW = dict(t_final=0.4, dt=1e-3)


def _jacfwd_and_value(loss):
    """``z -> (∂loss/∂z, loss(z))`` jitted: the tuner's forward-mode gradient (a jvp per direction) and the values
    the central differences need, from one compilation (each jvp computes the primal anyway)."""
    return jax.jit(jacobian_by_directions(lambda z: (lambda v: (v, v))(loss(z))))


@pytest.mark.parametrize("per_batch", [1, 2, 8])
def test_jacobian_by_directions_is_jacfwd_in_any_batching(per_batch):
    """Five directions one, two (three batches, the last padded with a zero row) or eight at a time: the Jacobian of
    jax.jacfwd, the aux of the primal, for a function whose outputs mix every input (and an extra argument)."""
    def f(z, a):
        v = jnp.stack([jnp.sin(z[0] * z[1]) + a * z[2] ** 3, jnp.exp(z[3] - z[4]) * z[0], jnp.sum(z ** 2)])
        return v, {"first": v[0], "a": a}

    z = jnp.array([0.3, -1.2, 0.7, 2.0, -0.4])
    jac, aux = jax.jit(jacobian_by_directions(f, per_batch))(z, 1.5)
    want, want_aux = jax.jacfwd(f, has_aux=True)(z, 1.5)
    assert jac.shape == (3, 5)
    np.testing.assert_allclose(jac, want, rtol=1e-14, atol=1e-15)
    np.testing.assert_allclose(aux["first"], want_aux["first"], rtol=1e-15)
    assert float(aux["a"]) == 1.5


def test_gradients_match_central_differences():
    spread = jm.Spread(relative={"m2": 0.2, "mB": 0.2}, friction=(0.0, 0.5))
    draws = jm.montecarlo.draw_samples(MECH, spread, 0, np.arange(3))
    obj = Objective(weights={"settling": 1.0, "itse": 1.0, "force_error": 0.1, "effort": 1e-3})
    z0 = gp.from_gains(jm.Gains(Lambda=5.0, K=20.0, eps=0.5), NAMES, BOUNDS)
    batch = {"params": draws["params"], "mu": draws["mu"]}
    loss, _ = make_loss(MECH, obj, REF, NAMES, BOUNDS, jm.Gains(), batch, friction=True, **KW)
    loss_ck, _ = make_loss(MECH, obj, REF, NAMES, BOUNDS, jm.Gains(), batch, friction=True, checkpoint=True, **KW)
    jacfwd_and_value = _jacfwd_and_value(loss)
    g_fwd = jacfwd_and_value(z0)[0]
    g_rev = jax.jit(jax.grad(loss_ck))(z0)  # reverse mode through the checkpointed scan

    def f(z):
        return jacfwd_and_value(z)[1]

    h = 1e-5
    fd = np.array([(f(z0 + h * e) - f(z0 - h * e)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(g_fwd, fd, rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(g_rev, g_fwd, rtol=1e-10, atol=1e-12)


def test_move_time_shapes_the_reference_and_its_gradient_is_exact():
    names = ("Lambda", "move_time")
    bounds = gp.check(names, None)
    # off the 1 ms grid: at T = 0.3 s the jerk's jump at t = T falls on a step boundary, a kink in T
    z0 = gp.from_gains(jm.Gains(), names, bounds, move_time=0.3137)
    ref = gp.to_reference(z0, names, bounds, REF, jnp.array([4.712]))
    assert ref.kind == "quintic" and float(ref.duration) == pytest.approx(0.3137, rel=1e-12)
    np.testing.assert_allclose(ref.q_start, [4.712])
    np.testing.assert_allclose(ref.q_end, REF.q_end)
    assert gp.to_reference(z0, ("Lambda",), bounds, REF, jnp.array([4.712])) is REF
    with pytest.raises(ValueError, match="move_time shapes a set-point reference"):
        gp.to_reference(z0, names, bounds, jm.reference.quintic(4.712, 5.76, 1.0), jnp.array([4.712]))
    obj = Objective(weights={"settling": 1.0, "itse": 1.0, "effort": 1e-2})
    loss, _ = make_loss(MECH, obj, REF, names, bounds, jm.Gains(eps=0.5), {"params": {}, "mu": jnp.zeros(1)}, **KW)
    jacfwd_and_value = _jacfwd_and_value(loss)
    g = jacfwd_and_value(z0)[0]

    def f(z):
        return jacfwd_and_value(z)[1]

    h = 1e-5
    fd = np.array([(f(z0 + h * e) - f(z0 - h * e)) / (2 * h) for e in np.eye(2)])
    np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-8)
    assert abs(g[1]) > 1e-3  # the move time does steer this loss


def test_settling_terms_on_a_first_order_response_with_an_offset():
    from types import SimpleNamespace

    t = jnp.linspace(0.0, 2.0, 4001)
    step, tc, offset, band = 1.0, 0.1, 0.1, 0.02  # stops 10 % short of q_d, time constant 0.1 s
    q = (1.0 - offset) * step * (1.0 - jnp.exp(-t / tc))
    traj = SimpleNamespace(t=t, q=q[:, None], q_d=jnp.full((t.size, 1), step), tau=jnp.zeros((t.size, 1)),
                           lam=jnp.zeros((t.size, 1)), lam_d=jnp.zeros((t.size, 1)))
    terms = Objective(weights={"settling": 1.0}, band=band, smooth=1e-5).terms(traj)  # a sharp logistic
    assert float(terms["settling"]) == pytest.approx(2.0, abs=1e-3)  # never inside the band around q_d
    # inside the band around its own final value once (1 − offset) e^(−t/tc) < band
    assert float(terms["settling_final"]) == pytest.approx(tc * np.log((1.0 - offset) / band), abs=1e-3)
    assert float(terms["steady_state"]) == pytest.approx(offset**2, rel=1e-6)


def test_peak_overshoot_is_the_largest_excursion_past_the_target_linear_in_it():
    from types import SimpleNamespace

    t = jnp.linspace(0.0, 1.0, 1001)
    step, past = 2.0, 0.003  # a move 1 → 3 rad that passes its target by 0.3 % of the step at t = 0.5 s, briefly
    q = 1.0 + step * jnp.minimum(t / 0.4, 1.0) + past * step * jnp.exp(-((t - 0.5) / 0.01) ** 2)
    traj = SimpleNamespace(t=t, q=q[:, None], q_d=jnp.full((t.size, 1), 3.0), tau=jnp.zeros((t.size, 1)),
                           lam=jnp.zeros((t.size, 1)), lam_d=jnp.zeros((t.size, 1)))
    terms = Objective(weights={"peak_overshoot": 1.0}).terms(traj)
    assert float(terms["peak_overshoot"]) == pytest.approx(past, rel=1e-12)
    assert float(terms["overshoot"]) < past / 1e4  # the squared, time-integrated term all but ignores it
    below = SimpleNamespace(**{**vars(traj), "q": jnp.minimum(q, 3.0)[:, None]})  # never past the target: 0
    assert float(Objective(weights={"peak_overshoot": 1.0}).terms(below)["peak_overshoot"]) == 0.0


def test_sample_clip_clips_each_plant_and_drops_non_finite_ones():
    from tuning.optimize import _clipped_value_and_grad

    def per_sample(z):  # three "plants": gradients -2, 200 and +inf at z = 0; the third one's run not ok
        values = jnp.stack([(z[0] - 1.0) ** 2, 100.0 * (z[0] + 1.0) ** 2, jnp.sqrt(jnp.abs(z[0]))])
        return values, jnp.array([jm.Status.OK, jm.Status.OK, jm.Status.UNSTABLE_STEP])

    val, g, dropped, not_ok = _clipped_value_and_grad(per_sample, "mean", 0.2, 50.0)(jnp.zeros(1))
    assert float(val) == pytest.approx(101.0 / 3.0) and int(dropped) == 1 and int(not_ok) == 1
    np.testing.assert_allclose(g, [(-2.0 + 50.0) / 3.0])  # 200 clipped to 50, the infinite one left out
    val, g, _, _ = _clipped_value_and_grad(per_sample, "cvar", 1 / 3, 50.0)(jnp.zeros(1))  # the worst plant alone
    assert float(val) == pytest.approx(100.0) and float(g[0]) == pytest.approx(50.0)
    with pytest.raises(ValueError, match="sample_clip=0.0 must be > 0"):
        tune(MECH, Objective.preset("paper", torque_limit=5.3), REF, steps=1, sample_clip=0.0, **KW)


def test_bounded_parametrisation_round_trips_and_stays_inside():
    g = jm.Gains(Lambda=7.0, K=33.0, eps=0.02, alpha_bar=1.5)
    names = ("Lambda", "K", "eps", "alpha_bar")
    b = gp.check(names, None)
    back = gp.to_gains(gp.from_gains(g, names, b), names, b, g)
    for n in names:
        np.testing.assert_allclose(float(getattr(back, n)), float(getattr(g, n)), rtol=1e-12)
    for z in (jnp.full(4, -40.0), jnp.full(4, 40.0)):
        out = gp.to_gains(z, names, b, g)
        for n in names:
            lo, hi = b[n]
            assert lo <= float(getattr(out, n)) <= hi
    assert float(gp.to_gains(jnp.full(4, -40.0), names, b, g).eps) >= b["eps"][0] > 0


def test_at_bounds_names_the_numbers_the_gradient_cannot_move():
    """A number is at its bound where its logistic place σ(z) is within 1e-3 of 0 or 1, i.e. where the value's slope
    in z (relative to its range, on its own scale) has fallen below ~1e-3; the values are the bounded ones."""
    names = ("Lambda", "K", "eps[4]", "move_time")
    b = gp.check(names, None)
    z = np.array([6.8, 8.0, -7.5, 0.1, 3116.0, -7.0, -2.0])
    place = 1.0 / (1.0 + np.exp(-np.clip(z, -700, 700)))
    pinned = gp.at_bounds(z, names, b)
    assert [(p["name"], p["index"], p["bound"]) for p in pinned] == [
        ("K", None, "upper"), ("eps[4]", 0, "lower"), ("eps[4]", 2, "upper"), ("eps[4]", 3, "lower")]
    assert [p["limit"] for p in pinned] == [500.0, 0.01, 10.0, 0.01]
    np.testing.assert_allclose(pinned[0]["value"], 500.0 * place[1], rtol=1e-14)  # K: linear scale from 0
    np.testing.assert_allclose([p["value"] for p in pinned[1:]], 0.01 * 1000.0 ** place[[2, 4, 5]], rtol=1e-12)
    # each number's slope in z relative to its range on its own scale (log for Λ, ε, move_time; linear for K)
    flat = lambda z_: jnp.concatenate([jnp.atleast_1d(v) for v in gp.values(z_, names, b).values()])  # noqa: E731
    value, slope = np.asarray(flat(jnp.asarray(z))), np.diag(np.asarray(jax.jacfwd(flat)(jnp.asarray(z))))
    span = np.array([np.log(100.0), 500.0, *[np.log(1000.0)] * 4, np.log(40.0)])
    relative = np.abs(slope) / np.where(np.arange(7) == 1, 1.0, value) / span
    reported = np.isin(np.arange(7), [1, 2, 4, 5])
    assert np.all(relative[reported] < 1e-3) and np.all(relative[~reported] > 1e-3)
    assert gp.describe_at_bounds(pinned[:2]) == "K = 499.8 (upper), eps[4] #0 = 0.01004 (lower)"
    assert gp.at_bounds(np.zeros(7), names, b) == []


def test_resume_is_bit_for_bit(tmp_path):
    obj = Objective.preset("paper", torque_limit=5.3)
    straight = tune(MECH, obj, REF, steps=4, out_dir=tmp_path / "a", checkpoint_every=2, **KW)
    tune(MECH, obj, REF, steps=2, out_dir=tmp_path / "b", checkpoint_every=2, **KW)
    resumed = tune(MECH, obj, REF, steps=4, out_dir=tmp_path / "b", resume=True, checkpoint_every=2, **KW)
    np.testing.assert_array_equal(straight.z, resumed.z)
    assert straight.history == resumed.history
    with pytest.raises(TuningError, match="written for another run"):
        tune(jm.mechanism("slider_crank", m2=1.3), obj, REF, steps=4, out_dir=tmp_path / "b", resume=True,
             **KW)


def test_a_training_step_check_beyond_max_steps_is_not_tried_and_says_so(monkeypatch):
    """As jaxmech.converged_simulation's: the losses at dt/4 would exceed MAX_STEPS, so the best iterate is returned
    unchecked, marked so (it raised ValueError after the whole run, in `jaxmech tune quick_return` at rk4's 5e-7 s)."""
    monkeypatch.setattr(jm, "MAX_STEPS", 1000)  # KW's 400 steps fit, their 1,600 at dt/4 do not
    res = tune(MECH, Objective.preset("paper", torque_limit=5.3), REF, steps=2, **KW)
    check = res.step_check
    assert not check["converged"] and check["failing"] == [jm.convergence.TOO_LONG]
    assert check["loss_at_refined_dt"] is None and check["refined_dt"] == KW["dt"] / 4
    assert check["step"] == res.best_step == min(range(2), key=lambda k: res.history[k]["loss"])
    assert check["loss_at_dt"] == res.history[res.best_step]["loss"]


def test_tuning_improves_the_paper_objective():
    obj = Objective.preset("paper", torque_limit=5.3)
    res = tune(MECH, obj, REF, steps=20, t_final=1.5, dt=1e-3)  # the default optimiser
    best = res.history[res.best_step]["loss"]
    assert best == min(h["loss"] for h in res.history) < 0.85 * res.history[0]["loss"]
    assert [h["rollouts"] for h in res.history] == [6 * (k + 1) for k in range(20)]  # forward mode: 3 jvps


def test_lbfgs_descends_and_counts_its_line_search(tmp_path):
    obj = Objective.preset("paper", torque_limit=5.3)
    res = tune(MECH, obj, REF, steps=4, optimizer=lbfgs_optimizer(), out_dir=tmp_path / "a",
               checkpoint_every=2, **KW)
    losses = [h["loss"] for h in res.history]
    assert all(b < a for a, b in zip(losses, losses[1:]))  # Armijo: every accepted step decreases the loss
    spent = np.diff([0] + [h["rollouts"] for h in res.history])
    assert np.all(spent >= 6 + 1)  # a forward-mode gradient (3 jvps) plus at least one trial step
    tune(MECH, obj, REF, steps=2, optimizer=lbfgs_optimizer(), out_dir=tmp_path / "b", checkpoint_every=2,
         **KW)
    resumed = tune(MECH, obj, REF, steps=4, optimizer=lbfgs_optimizer(), out_dir=tmp_path / "b",
                   resume=True, checkpoint_every=2, **KW)
    np.testing.assert_array_equal(res.z, resumed.z)  # the L-BFGS memory survives the checkpoint
    assert res.history == resumed.history


def test_lbfgs_restarts_where_its_line_search_fails():
    """Given a direction along which the loss rises (a gradient of the wrong sign), optax's backtracking search fails
    and plain L-BFGS takes its last trial step anyway; ``lbfgs_optimizer`` takes none and forgets its curvature pairs,
    so its next step is the first step of a fresh L-BFGS. Where the search succeeds the two are the same."""
    loss = lambda z: jnp.sum((z - 1.0) ** 2) + jnp.sum(z ** 4)  # noqa: E731
    plain = optax.lbfgs(memory_size=10, linesearch=optax.scale_by_backtracking_linesearch(  # the same search
        max_backtracking_steps=12, decrease_factor=0.5, increase_factor=math.inf, max_learning_rate=1.0))
    ours = lbfgs_optimizer()
    z = jnp.array([0.3, -0.7, 2.0])
    states = {k: initial_state(o, z) for k, o in (("plain", plain), ("ours", ours))}
    opts = {"plain": plain, "ours": ours}
    for _ in range(3):  # successful steps: the same iterates and curvature pairs
        v, g = jax.value_and_grad(loss)(z)
        steps = {}
        for k, o in opts.items():
            steps[k], states[k] = o.update(g, states[k], z, value=v, grad=g, value_fn=loss)
        np.testing.assert_array_equal(steps["ours"], steps["plain"])
        z = optax.apply_updates(z, steps["ours"])
    assert int(optax.tree_utils.tree_get(states["ours"], "count")) == 3
    v, g = jax.value_and_grad(loss)(z)
    steps = {}
    for k, o in opts.items():
        steps[k], states[k] = o.update(-g, states[k], z, value=v, grad=-g, value_fn=loss)
        assert float(optax.tree_utils.tree_get(states[k], "decrease_error")) > 0  # the search failed in both
    assert float(jnp.max(jnp.abs(steps["plain"]))) > 0 and float(loss(z + steps["plain"])) > float(v)
    np.testing.assert_array_equal(steps["ours"], jnp.zeros(3))
    assert int(optax.tree_utils.tree_get(states["ours"], "count")) == 0
    np.testing.assert_array_equal(optax.tree_utils.tree_get(states["ours"], "weights_memory"), jnp.zeros(10))
    after, _ = ours.update(g, states["ours"], z, value=v, grad=g, value_fn=loss)
    fresh, _ = plain.update(g, initial_state(plain, z), z, value=v, grad=g, value_fn=loss)
    np.testing.assert_allclose(after, fresh, rtol=1e-15, atol=0)
    assert float(loss(z + after)) < float(v)


def test_line_search_update_compiles_once():
    """The state from ``initial_state`` has the types every update returns, so the jitted L-BFGS update (a loss
    rollout inside) compiles once, not again at the second step (optax starts a counter weakly typed)."""
    loss = lambda z: jnp.sum((z - 1.0) ** 2) + jnp.sum(z ** 4)  # noqa: E731
    for opt in (lbfgs_optimizer(), default_optimizer()):
        z = jnp.zeros(3)
        state = initial_state(opt, z)
        extra = isinstance(opt, optax.GradientTransformationExtraArgs)
        update = jax.jit(lambda g, s, z_, v: opt.update(g, s, z_, value=v, grad=g, value_fn=loss) if extra
                         else opt.update(g, s, z_))
        for _ in range(3):
            v, g = jax.value_and_grad(loss)(z)
            updates, state = update(g, state, z, v)
            z = optax.apply_updates(z, updates)
        assert update._cache_size() == 1
        assert float(loss(z)) < float(loss(jnp.zeros(3)))


def test_result_is_the_best_iterate_and_spikes_are_clipped():
    obj = Objective.preset("paper", torque_limit=5.3)
    ascent = optax.sgd(-0.5)  # climbs the loss: the best iterate is the first
    res = tune(MECH, obj, REF, steps=3, optimizer=ascent, init=jm.Gains(K=499.9), **KW)
    assert res.best_step == 0 and res.history[-1]["loss"] > res.history[0]["loss"]
    assert float(res.gains.Lambda) == pytest.approx(5.0, rel=1e-12) and float(res.gains.eps) == pytest.approx(0.05, rel=1e-12)
    (pinned,) = res.at_bounds  # K started 0.02 % below its upper bound and is returned there
    assert (pinned["name"], pinned["bound"], pinned["limit"]) == ("K", "upper", 500.0)
    assert pinned["value"] == pytest.approx(499.9, rel=1e-12) == float(res.gains.K)
    opt = default_optimizer(0.1, clip=1.0)
    state = opt.init(jnp.zeros(3))
    updates, _ = opt.update(jnp.array([1e140, -1e140, 0.0]), state)
    assert np.all(np.abs(np.asarray(updates)) <= 0.1 + 1e-12)


def _nan_after(n):
    def init(params):
        return jnp.zeros((), jnp.int32)

    def update(updates, count, params=None):
        bad = count >= n
        return jax.tree_util.tree_map(lambda u: jnp.where(bad, jnp.nan, u), updates), count + 1

    return optax.GradientTransformation(init, update)


def test_non_finite_stops_and_keeps_the_last_good_checkpoint(tmp_path):
    obj = Objective.preset("paper", torque_limit=5.3)
    opt = optax.chain(optax.adam(0.05), _nan_after(3))
    with pytest.raises(TuningError, match="non-finite gains after the update of step 3"):
        tune(MECH, obj, REF, steps=10, optimizer=opt, out_dir=tmp_path, checkpoint_every=2, **KW)
    ck = json.loads((tmp_path / "checkpoint.json").read_text())
    assert ck["step"] == 2 and all(np.isfinite(ck["z"]))


@pytest.mark.parametrize("kwargs,match", [
    (dict(names=("Lambda", "mass")), "unknown gain 'mass'"),
    (dict(bounds={"Lambda": (5.0, 1.0)}), "lower 5.0 must be < upper 1.0"),
    (dict(bounds={"eps": (0.0, 1.0)}), "lower bound 0.0 must be > 0"),
    (dict(risk="worst"), "unknown risk 'worst'"),
    (dict(mode="sideways"), "unknown mode"),
    (dict(integrator="rk5"), "unknown integrator 'rk5'"),
    (dict(integrator="exprb43_sat", mode="reverse"), "mode='reverse' cannot differentiate integrator='exprb43_sat'"),
])
def test_bad_tuning_input(kwargs, match):
    with pytest.raises(ValueError, match=match):
        tune(MECH, Objective.preset("paper", torque_limit=5.3), REF, steps=1, **KW, **kwargs)


def test_bad_objectives():
    with pytest.raises(ValueError, match="unknown objective term 'speed'"):
        Objective(weights={"speed": 1.0})
    with pytest.raises(ValueError, match="unknown objective 'best'"):
        Objective.preset("best")
    with pytest.raises(ValueError, match="needs torque_limit"):
        Objective.preset("paper")
    paper = Objective.preset("paper", torque_limit=5.0)
    assert paper.with_weights(peak_overshoot=100.0, force_error=0.0).weights == {
        "settling": 1.0, "overshoot": 50.0, "torque_limit": 1.0, "peak_overshoot": 100.0}
    with pytest.raises(ValueError, match="unknown objective term 'speed'"):
        paper.with_weights(speed=1.0)
    with pytest.raises(ValueError, match="weight settling=-1.0 must be non-negative"):
        paper.with_weights(settling=-1.0)


def test_gradient_free_baselines_count_rollouts_and_minimise():
    from tuning.compare import nelder_mead, random_search

    f = lambda z: float(np.sum((np.asarray(z) - np.array([1.0, -2.0])) ** 2))  # noqa: E731
    nm = nelder_mead(f, np.zeros(2), evaluations=200, per_eval=16)
    assert len(nm) == 200 and nm[-1][0] == 200 * 16
    assert nm[-1][1] < 1e-8
    rs = random_search(f, 2, 50, seed=1, per_eval=16)
    assert [r[0] for r in rs] == [16 * (k + 1) for k in range(50)]
    assert all(b >= a for a, b in zip([r[1] for r in rs][1:], [r[1] for r in rs][:-1]))  # best-so-far never rises


def test_no_flagged_or_unconverged_iterate_is_returned():
    from tuning import Surrogate

    obj = Objective.preset("paper", torque_limit=5.3)
    # ε/ᾱ = 0.005 under the real law (no surrogate floor): the layer's mode is beyond RK4 at 1 ms
    init = jm.Gains(eps=0.05, alpha_bar=10.0)
    res = tune(MECH, obj, REF, steps=3, init=init, surrogate=Surrogate(), **KW)
    flagged = [h["step"] for h in res.history if h.get("not_ok")]
    assert 0 in flagged and res.best_step not in flagged
    check = res.step_check
    assert check["converged"] and check["step"] == res.best_step and check["refined_dt"] == KW["dt"] / 4
    assert check["loss_at_dt"] == res.history[res.best_step]["loss"]
    assert check["loss_at_refined_dt"] == pytest.approx(check["loss_at_dt"], rel=0.02)
    # a flagged iterate is ranked after every iterate whose runs ended ok, whatever its loss; an iterate whose
    # loss does not hold at dt/4 is rejected for the next
    from tuning.optimize import _checked_best

    def fake(dt, floor_dt=None):  # the "loss at dt/4": z[0] itself, every run ok
        return (lambda z: (z[0], jnp.zeros(1, int))), None

    history = [{"step": 0, "loss": 0.1, "not_ok": 1, "z": [0.1]}, {"step": 1, "loss": 0.2, "z": [0.3]},
               {"step": 2, "loss": 0.5, "z": [0.5]}]
    step, z, check = _checked_best(history, None, fake, 1e-3)
    assert step == 2 and float(z[0]) == 0.5 and check["converged"]
    assert [r["step"] for r in check["rejected"]] == [1]  # 0.2 at dt against 0.3 at dt/4
