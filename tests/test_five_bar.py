"""The five-bar (two degrees of freedom): inverse kinematics, a reference from an end-effector path, the metrics
for a vector q, and the closed loop with full 2 × 2 Λ and K against an independent numpy model
(tests/reference/five_bar.py: its own terms, law and force loop).

Cheap on purpose: one compilation of the closed loop (array code, the two-DOF default; 0.3 s at dt = 5e-4 s), the
rest small compiled functions.
"""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm
from jaxmech import metrics
from jaxmech.mechanisms import five_bar
from reference import five_bar as ref

MECH = jm.mechanism("five_bar")


@pytest.mark.parametrize("elbows", [(1.0, -1.0), (1.0, 1.0), (-1.0, -1.0), (-1.0, 1.0)])
def test_inverse_kinematics_inverts_the_direct_kinematics(elbows):
    """In each working mode, IK(P) places the end effector at P (direct kinematics of the engine, both assembly modes)."""
    P = jnp.array(five_bar.P_START)

    @jax.jit
    def round_trip(mode):
        mech = MECH.with_params(mode=mode)
        q = five_bar.inverse_kinematics(P, mech.params, elbows)
        return q, five_bar.end_effector(jm.full_coordinates(mech, q), mech.params)

    hits = 0
    for mode in (1.0, -1.0):
        q, got = round_trip(mode)
        # each working mode of this P is in one assembly mode: the other puts P at the circles' other intersection
        hits += bool(np.abs(np.asarray(got) - np.asarray(P)).max() < 1e-14)
    assert hits == 1
    out = five_bar.inverse_kinematics(jnp.array([0.5, 0.5]), MECH.params, elbows)  # 0.71 m away: out of reach
    assert np.all(np.isnan(np.asarray(out)))


def test_trajectory_reference_differentiates_the_path():
    """``reference.trajectory``: q̇_d, q̈_d by forward mode equal the derivatives of the IK of a circle, by finite
    differences of q_d (central, h = 1e-5 s: error ~1e-9 relative)."""
    circle = lambda t: jnp.array(five_bar.P_START) + 0.03 * jnp.stack([jnp.sin(4 * jnp.pi * t), 1 - jnp.cos(4 * jnp.pi * t)])  # noqa: E731
    path = five_bar.joint_path(circle, MECH.params)
    r = jm.reference.trajectory(path, 0.5, lambda_d=[5.0, 0.0])
    np.testing.assert_allclose(r.q_start, MECH.geometry.q0, rtol=0, atol=1e-12)
    evaluate = jax.jit(lambda t: jm.reference.evaluate(r, t))
    h = 1e-5
    for t in (0.05, 0.2, 0.37):
        q, qd, qdd, lam_d = evaluate(t)
        qp, qm = evaluate(t + h)[0], evaluate(t - h)[0]
        np.testing.assert_allclose(qd, (qp - qm) / (2 * h), rtol=1e-7)
        np.testing.assert_allclose(qdd, (qp - 2 * q + qm) / h**2, rtol=1e-4)
        assert np.abs(np.asarray(qdd)).max() > 0.1
        np.testing.assert_allclose(lam_d, [5.0, 0.0])
    with pytest.raises(ValueError, match="path=3.0 must be a function"):
        jm.reference.trajectory(3.0, 1.0)


def test_metrics_for_a_vector_q_take_the_worst_coordinate():
    """A hand-made two-coordinate record: coordinate 0 steps by 1.0 and settles at 0.3 s; coordinate 1 steps by 0.1
    but is 0.05 off until 0.6 s, which is outside 2 % of the largest step (0.02) but inside 10 %."""
    t = jnp.linspace(0.0, 1.0, 11)
    q0 = jnp.where(t < 0.3, 0.5 * t, 1.0)
    q1 = jnp.where(t < 0.6, 0.05, 0.1) + jnp.where(t == 0.0, -0.05, 0.0)
    q = jnp.stack([q0, q1], axis=-1)
    q_d = jnp.broadcast_to(jnp.array([1.0, 0.1]), q.shape)
    tau = jnp.stack([jnp.where(t < 0.5, 1.0, -2.0), jnp.zeros_like(t) + 0.5], axis=-1)
    s1 = jnp.stack([jnp.where(t < 0.4, 1.0, 0.0), jnp.where(t < 0.7, 0.5, 0.001)], axis=-1)
    traj = type("T", (), dict(t=t, q=q, q_d=q_d, tau=tau, s1=s1, lam=jnp.zeros((11, 2)), lam_d=jnp.zeros((11, 2))))
    assert float(metrics.settling_time(traj, 0.02)) == pytest.approx(0.6)
    assert float(metrics.settling_time(traj, 0.1)) == pytest.approx(0.3)
    assert float(metrics.steady_state_error(traj)) == 0.0
    assert float(metrics.overshoot(traj)) == 0.0
    assert float(metrics.peak_torque(traj)) == 2.0
    assert float(metrics.torque_variation(traj)) == 3.0
    assert float(metrics.reaching_time(traj, 1e-2)) == pytest.approx(0.7)
    assert float(metrics.tracking_error(traj)) == pytest.approx(0.05)  # coordinate 1 at t = 0.5, the second half's start


# --- the closed loop against the independent model -------------------------------------------------------------

LAMBDA = np.array([[6.0, 1.5], [-1.0, 5.0]])  # full, not symmetric
K = np.array([[20.0, 4.0], [-3.0, 15.0]])
EPS, ALPHA_BAR, ALPHA = 0.25, 1.0, 1.0  # ε: σ both inside and outside the layer on this run
LAMBDA_D = np.array([5.0, -2.0])  # the pin force at P [N] (x, y), first leg on the second
DT, T_FINAL, SAVE_EVERY, MOVE = 5e-4, 0.3, 40, 0.25  # the layer mode scales as 1/ε: at ε = 0.05 RK4 needed dt ≤ 0.97 ms on this move (the step check), so 0.5 ms is safe at ε = 0.25
PLANT = {"mP": 0.5 * 1.2, "mb1": five_bar.DEFAULTS["mb1"] * 0.8, "ma2": five_bar.DEFAULTS["ma2"] * 1.2}
CONTROLLER = {"b2": 0.25 * 1.01}  # the controller's model: nominal masses, one distal length 1 % off
QD0 = np.array([1.0, -1.0])  # moving at the start: σ starts outside the boundary layer


def _quintic(q0, q1, T):
    def desired(t):
        s = min(t / T, 1.0)
        inside = 1.0 if t < T else 0.0
        h, dh, ddh = 10 * s**3 - 15 * s**4 + 6 * s**5, (30 * s**2 - 60 * s**3 + 30 * s**4) / T, (60 * s - 180 * s**2 + 120 * s**3) / T**2
        return q0 + (q1 - q0) * h, (q1 - q0) * dh * inside, (q1 - q0) * ddh * inside
    return desired


@functools.cache  # one run for the two tests below when they share a worker
def _runs():
    nominal = MECH
    q0, q1 = np.array(nominal.geometry.q0), np.array(nominal.geometry.q_target)  # IK of P_START, P_TARGET
    plant, controller = nominal.with_params(**PLANT), nominal.with_params(**CONTROLLER)
    gains = jm.Gains(Lambda=LAMBDA, K=K, eps=EPS, alpha_bar=ALPHA_BAR, alpha=ALPHA)
    traj = jm.simulate(plant, gains, jm.quintic(q0, q1, MOVE, lambda_d=LAMBDA_D), q0, QD0, T_FINAL, DT,
                       controller=controller, save_every=SAVE_EVERY, step_check=False,
                       fuse=False)  # unfused: 19 s of compilation instead of 51 (measured under load)
    floats = lambda m: {k: float(v) for k, v in m.params.items()}  # noqa: E731
    f = ref.closed_loop(floats(plant), floats(controller), LAMBDA, K, EPS, ALPHA_BAR, ALPHA, _quintic(q0, q1, MOVE), LAMBDA_D)
    return traj, f, ref.rk4(f, q0, QD0, T_FINAL, DT, SAVE_EVERY), (floats(plant), floats(controller), q0, q1)


def test_closed_loop_with_matrix_gains_is_the_reference_discrete_map():
    """Same RK4, same dt: every saved field of the engine equals the independent model's to 1e-10 relative; and the
    end-effector move settles with the pin force held (one compilation for both)."""
    traj, f, (t, q, qd, obs), (plant, controller, q0, q1) = _runs()
    assert traj.status_message() == "ok"
    np.testing.assert_allclose(np.asarray(traj.t), t, rtol=0, atol=1e-12)
    want = {k: np.array([getattr(o, k) for o in obs]) for k in ("lam", "lam_c", "U", "tau", "s1")}
    # not vacuous: the run moves most of the way, the force loop works, sat is both saturated and inside its layer,
    # the controller's model error matters
    assert np.all(np.abs(q[-1] - q0) > 0.5 * np.abs(q1 - q0))
    assert np.abs(want["lam"] - LAMBDA_D).max() > 0.01
    sigma = np.array([o.sigma for o in obs])
    assert (np.abs(sigma) < EPS).any() and (np.abs(sigma) >= EPS).any()
    exact = ref.closed_loop(plant, plant, LAMBDA, K, EPS, ALPHA_BAR, ALPHA, _quintic(q0, q1, MOVE), LAMBDA_D)
    assert np.abs(exact(t[1], q[1], qd[1]).qdd - f(t[1], q[1], qd[1]).qdd).max() > 1e-3
    err = {"q": np.abs(np.asarray(traj.q) - q).max() / np.abs(q).max(),
           "qd": np.abs(np.asarray(traj.qd) - qd).max() / np.abs(qd).max()}
    err.update({k: np.abs(np.asarray(getattr(traj, k)) - v).max() / np.abs(v).max() for k, v in want.items()})
    assert all(v <= 1e-10 for v in err.values()), err
    # the move P_START → P_TARGET (9.0 cm) under these gains, plant masses ±20 % and a 1 % length error in the
    # controller's model.  Measured at 0.3 s: the end effector 6.8 mm from the target (the wide layer ε = 0.25 leaves
    # the model error uncompensated: an offset), within 5 % of the step from 0.22 s, the pin force 0.027 N from λ_d
    P = five_bar.end_effector(traj.Q[-1], MECH.with_params(**PLANT).params)
    assert float(jnp.linalg.norm(P - jnp.array(five_bar.P_TARGET))) < 1e-2
    assert float(metrics.force_error_final(traj)) < 0.05
    assert float(metrics.settling_time(traj, 0.05)) < 0.25


def test_matrix_gains_are_checked_by_their_eigenvalues():
    """Negative entries are fine where the eigenvalues are right; a Λ with an eigenvalue ≤ 0, a K with one < 0 or a
    wrong shape is refused naming the value; as_dict writes a matrix as its rows."""
    from jaxmech.simulate import check_gains

    ok = jm.Gains(Lambda=np.array([[6.0, 1.5], [-1.0, 5.0]]), K=np.array([[20.0, 4.0], [-3.0, 15.0]]))
    check_gains(ok, MECH)
    assert ok.as_dict()["Lambda"] == [[6.0, 1.5], [-1.0, 5.0]]
    with pytest.raises(ValueError, match=r"gain Lambda=\[\[1.0, 2.0\], \[2.0, 1.0\]\] has eigenvalues"):
        check_gains(jm.Gains(Lambda=np.array([[1.0, 2.0], [2.0, 1.0]])), MECH)  # eigenvalues 3, −1
    with pytest.raises(ValueError, match=r"gain K=.* has eigenvalues"):
        check_gains(jm.Gains(K=np.array([[-1.0, 0.0], [0.0, 5.0]])), MECH)
    with pytest.raises(ValueError, match=r"gain Lambda has shape \(3, 3\); five_bar needs a scalar or \(2, 2\)"):
        check_gains(jm.Gains(Lambda=np.eye(3)), MECH)


def test_step_check_for_two_dof_against_the_reference_linearisation():
    """On the sliding surface (σ = 0: sat in its layer) the engine's linearisation equals central differences of the
    independent model's q̈; its fastest decaying rate is that of the 4 × 4 J = [[0, I], [Fq, Fv]] (numpy eigenvalues)
    and its safe RK4 step is where |R(dt μ)| of that J's decaying modes crosses 1."""
    from jaxmech import closed_loop, stability

    q0, q1 = np.array(MECH.geometry.q0), np.array(MECH.geometry.q_target)
    plant, controller = MECH.with_params(**PLANT), MECH.with_params(**CONTROLLER)
    gains = jm.Gains(Lambda=LAMBDA, K=K, eps=0.05, alpha_bar=ALPHA_BAR, alpha=ALPHA)
    system = closed_loop.ClosedLoop(plant, controller, gains, jm.quintic(q0, q1, MOVE, lambda_d=LAMBDA_D), None)
    t = 0.1
    desired = _quintic(q0, q1, MOVE)
    q_d, qd_d, _ = desired(t)
    q = q_d + np.array([0.01, -0.02])
    qd = qd_d - LAMBDA @ (q - q_d)  # s1 = 0
    lin = jax.jit(stability.linearization)(system, t, jnp.asarray(q), jnp.asarray(qd))
    floats = lambda m: {k: float(v) for k, v in m.params.items()}  # noqa: E731
    f = ref.closed_loop(floats(plant), floats(controller), LAMBDA, K, 0.05, ALPHA_BAR, ALPHA, desired, LAMBDA_D)
    assert abs(f(t, q, qd).sigma) < 1e-12
    h = 1e-7
    Fq = np.stack([(f(t, q + h * e, qd).qdd - f(t, q - h * e, qd).qdd) / (2 * h) for e in np.eye(2)], axis=1)
    Fv = np.stack([(f(t, q, qd + h * e).qdd - f(t, q, qd - h * e).qdd) / (2 * h) for e in np.eye(2)], axis=1)
    np.testing.assert_allclose(lin.Fq, Fq, rtol=1e-5, atol=1e-5 * np.abs(Fq).max())
    np.testing.assert_allclose(lin.Fv, Fv, rtol=1e-5, atol=1e-5 * np.abs(Fv).max())
    mu = np.linalg.eigvals(np.block([[np.zeros((2, 2)), np.eye(2)], [Fq, Fv]]))
    decaying = mu[mu.real < 0]
    rate = np.abs(decaying).max()
    assert rate > 100.0  # the layer's mode, far faster than Λ
    np.testing.assert_allclose(float(stability.fast_rate(lin.Fq, lin.Fv)), rate, rtol=1e-5)
    safe = float(jax.jit(stability.safe_dt, static_argnums=0)("rk4", lin.Fq, lin.Fv, 1.0))
    R = lambda z: 1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24  # noqa: E731  RK4's stability function
    assert np.abs(R(0.999 * safe * decaying)).max() <= 1 + 1e-6
    assert np.abs(R(1.001 * safe * decaying)).max() > 1


def test_matrix_entries_are_tunable_values():
    """Λ_ij, K_ij as tunables: the round trip z ↔ gains keeps a full initial matrix; a scalar initial gain is that
    multiple of the identity; off-diagonal bounds are linear and may be negative; bad names and bounds are refused."""
    from tuning import params

    names = ("Lambda_11", "Lambda_12", "Lambda_21", "Lambda_22", "K_11", "K_12", "K_21", "K_22", "eps", "alpha_bar")
    bounds = params.check(names, None)
    assert bounds["Lambda_12"] == params.OFF_DIAGONAL_BOUNDS["Lambda"] and bounds["Lambda_11"] == params.DEFAULT_BOUNDS["Lambda"]
    init = jm.Gains(Lambda=LAMBDA, K=K, eps=0.25)
    z = params.from_gains(init, names, bounds)
    assert z.shape == (10,)
    g = params.to_gains(z, names, bounds, init)
    np.testing.assert_allclose(g.Lambda, LAMBDA, rtol=1e-12)
    np.testing.assert_allclose(g.K, K, rtol=1e-12)
    g = params.to_gains(params.from_gains(jm.Gains(), names, bounds), names, bounds, jm.Gains())
    np.testing.assert_allclose(g.Lambda, 5.0 * np.eye(2), atol=1e-12)
    moved = params.to_gains(z.at[1].set(z[1] + 1.0), names, bounds, init)  # Λ_12 only
    assert float(moved.Lambda[0, 1]) != LAMBDA[0, 1] and np.allclose(np.asarray(moved.Lambda)[[0, 1, 1], [0, 0, 1]], LAMBDA[[0, 1, 1], [0, 0, 1]])
    with pytest.raises(ValueError, match="Lambda_12 is named twice"):
        params.check(("Lambda", "Lambda_12"), None)
    with pytest.raises(ValueError, match="diagonal entry of Lambda needs a lower bound > 0, not -1.0"):
        params.check(("Lambda_11",), {"Lambda_11": (-1.0, 2.0)})


def test_fused_and_unfused_closed_loop_agree():
    """``fuse=True`` (the closed loop unrolled to scalar arithmetic, :mod:`jaxmech._scalarize`; for two DOF not the
    default, :func:`jaxmech.simulate.fused_by_default`) gives the array code's right-hand side, step-check
    linearisation, placement flags and signals to round-off, under full matrix gains and a mismatched controller, at
    the saved states of a run (0.3 s, σ inside and outside the layer).  The rollout around them is the same code."""
    from jaxmech import closed_loop, stability
    from jaxmech._scalarize import scalarize
    from jaxmech.kinematics import placement

    run, _, _, (_, _, q0, q1) = _runs()  # the run of the test above (one compilation for both)
    assert run.status_message() == "ok"
    layer = np.abs(np.asarray(run.s1)) / EPS
    assert layer.min() < 1 < layer.max()  # states inside and outside the boundary layer
    plant, controller = MECH.with_params(**PLANT), MECH.with_params(**CONTROLLER)
    gains = jm.Gains(Lambda=LAMBDA, K=K, eps=EPS, alpha_bar=ALPHA_BAR, alpha=ALPHA)
    system = closed_loop.ClosedLoop(plant, controller, gains, jm.quintic(q0, q1, MOVE, lambda_d=LAMBDA_D), None)
    t, q, qd = (jnp.asarray(x) for x in (run.t, run.q, run.qd))

    def everything(system_, t_, q_, qd_):  # one program per form: the kinematics they share compiled once
        return {"acceleration": closed_loop.acceleration(system_, t_, q_, qd_),
                "observe": closed_loop.observe(system_, t_, q_, qd_),
                "layer_linearization": stability.layer_linearization(system_, t_, q_, qd_),
                "placement": placement(system_.plant, q_)}

    fused, array = (jax.jit(jax.vmap(g, in_axes=(None, 0, 0, 0)))(system, t, q, qd) for g in (scalarize(everything), everything))
    assert set(fused) == set(array) == {"acceleration", "observe", "layer_linearization", "placement"}
    for name in array:
        for x, y in zip(jax.tree_util.tree_leaves(fused[name]), jax.tree_util.tree_leaves(array[name]), strict=True):
            x, y = np.asarray(x, float), np.asarray(y, float)  # the placement flags as 0/1
            assert x.shape == y.shape and np.all(np.isfinite(y)), name
            if y.size == 0:  # the slider signals of a linkage without sliders
                continue
            assert np.abs(x - y).max() <= 1e-12 * max(np.abs(y).max(), 1.0), name  # measured: ≤ 1.1e-15 relative
    assert np.abs(np.asarray(run.q[-1]) - q0).min() > 0.5 * np.abs(q1 - q0).min()  # it moved