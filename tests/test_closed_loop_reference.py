"""The closed loop against an independent implementation (tests/reference), sharing no code with jaxmech.

The reference has its own model of each paper mechanism (the printed Eqs. 27/38/46 with the
physical sign, L and L̇ of Eqs. 34/35, 43/44, 52/53), its own control law (Eq. 15, Slotine–Li
regressor, sat switching, λ_c = λ_d − K(λ − λ_d)), its own plant with a known slider load and
Coulomb–viscous friction on the guide's normal force (from the rod-and-slider free body), and every
algebraic loop solved as one linear system.  It is integrated twice:

* by its own RK4 in numpy at the engine's dt: the same discrete map, so every saved field (θ, θ̇, λ,
  λ_c, U, τ, normal force, friction, x) must agree to round-off (checked to a relative 1e-10);
* by scipy's Radau (implicit, rtol 1e-10): the closed loop itself, which the engine's fixed step
  must reach to the bound of issue 15 — 1e-8 rad for the slider-crank and the toggle at dt = 1e-4 s.

Each case runs the path that Monte-Carlo and robust-tuning numbers depend on: the plant's masses
±20 % from the controller's model, one length different too, a slider load and friction, at the
paper's gains (ε = 0.05, K = 20, Λ = 5, ᾱ = α = 1, λ_d = 15).

The quick-return at ε = 0.05 is stiff inside its boundary layer: there ``φ = −ᾱσ/ε`` acts like a
feedback of rate ``ᾱ (LᵀY1)²/(α ε A)``, up to 1.4e6 1/s on this path, which RK4 resolves only for
dt ≲ 2e-6 s.  At dt = 2e-4 s (the engine's stability check, based on ``A⁻¹LᵀL``, calls it safe) its θ is
1.3e-4 rad from the closed loop (3.3e-3 rad at 1e-4 s; 1.4e-7 rad at 1e-6 s): that comparison is an
expected failure until the step control of issue 15 item 1 accounts for the boundary layer.
"""

import functools

import jax.numpy as jnp
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jaxmech as jm
from reference import closed_loop as ref

GAINS = dict(Lambda=5.0, K=20.0, eps=0.05, alpha_bar=1.0, alpha=1.0)
LAMBDA_D = 15.0
FRICTION = dict(coulomb=0.3, viscous=0.5, smoothing=0.05)

# Each starts moving (qd0): from rest σ = s1ᵀLᵀY1 starts at 0 and never leaves sat's boundary layer;
# moving, it starts saturated (the toggle's for one step only: its sliding mode decays in 0.25 ms).
# Plant masses ±20 % from the nominal model; the controller's model has the nominal masses and
# one crank-side length changed by 1-2 %.  (A change of the rod length alone would leave the load's
# generalised force l sin φ = r sin θ unchanged, so the controller would cancel the load exactly.)
CASES = {
    "slider_crank": dict(
        plant=dict(m1=3.64 * 1.2, m2=1.18 * 0.8, mB=1.8 * 1.2), controller=dict(r=0.1 * 1.02),
        load=-8.0, qd0=1.0, dt=1e-4, t_final=0.6, save_every=100, tol=1e-8),
    "quick_return": dict(
        plant=dict(m1=1.0 * 1.2, m2=1.0 * 0.8, m3=0.5 * 1.2, mC=2.0 * 1.2), controller=dict(R=0.5 * 1.01),
        load=-5.0, qd0=1.0, dt=2e-4, t_final=0.5, save_every=25, tol=1e-6),
    "toggle": dict(
        plant=dict(m2=0.3 * 1.2, m3=0.15 * 0.8, m5=0.15 * 1.2, mB=1.0 * 1.2, mC=1.0 * 0.8),
        controller=dict(r1=0.016542768671738727 * 1.01), load=[-6.0, 3.0], qd0=-4.0, dt=1e-4, t_final=0.4,
        save_every=100, tol=1e-8),
}
SAME_MAP_TOL = 1e-10  # engine against the reference's RK4 at the same dt (measured: 2e-13 at most)


def run_engine(plant, controller, gains, reference, q0, qd0, t_final, dt, loads, save_every, step_check=False):
    """The one call of ``jm.simulate`` in this file.  These tests compare discrete maps and their limit, so the
    step check is off by default (the quick-return's dt = 2e-4 s is flagged by it: see the test below; the check
    only records the flag, the run goes on with the same states)."""
    return jm.simulate(plant, gains, reference, q0, qd0, t_final, dt, controller=controller, loads=loads,
                       save_every=save_every, step_check=step_check)


def floats(params):
    return {k: float(v) for k, v in params.items()}


def models(name):
    """``(plant, controller)`` parameter dicts of a case."""
    nominal = jm.mechanism(name)
    case = CASES[name]
    return floats({**nominal.params, **case["plant"]}), floats({**nominal.params, **case["controller"]})


def reference_loop(name, plant=None, controller=None, load=None, friction=True):
    case, (p, c) = CASES[name], models(name)
    q_d = jm.mechanism(name).geometry.q_target[0]
    return ref.closed_loop(name, plant or p, controller or c, ref.Gains(**GAINS), q_d, LAMBDA_D,
                           load=case["load"] if load is None else load,
                           friction=ref.Friction(**FRICTION) if friction else None)


FLAGGED = {"quick_return"}
"""Cases whose own step the check flags: their engine run is the checked one (the flag test's, one compilation), which
is the same discrete map."""


@functools.lru_cache(maxsize=None)
def engine_run(name, dt=None, save_every=None, step_check=False):
    """The engine's run of a case (at the case's dt, or at ``dt`` saving every ``save_every`` steps): status ok, or for
    a case of FLAGGED at its own step, checked and flagged unstable step."""
    flagged = name in FLAGGED and dt is None
    step_check = step_check or flagged
    case, (p, c) = CASES[name], models(name)
    nominal = jm.mechanism(name)
    plant = nominal.with_params(**p)
    controller = nominal.with_params(**c)
    traj = run_engine(plant, controller, jm.Gains(**GAINS), jm.setpoint(nominal.geometry.q_target[0], LAMBDA_D),
                      [nominal.geometry.q0[0]], [case["qd0"]], case["t_final"], dt or case["dt"],
                      jm.Loads(slider_force=jnp.asarray(case["load"], float), **FRICTION),
                      save_every or case["save_every"], step_check=step_check)
    if flagged:
        assert int(traj.status) == jm.Status.UNSTABLE_STEP, traj.status_message()
    else:
        assert traj.status_message() == "ok"
    return traj


def test_engine_flags_the_unresolved_boundary_layer():
    """The quick-return case's RK4 step (2e-4 s) is beyond the limit of its boundary layer's mode: status unstable step."""
    case = CASES["quick_return"]
    traj = engine_run("quick_return")  # checked (FLAGGED): the run the discrete-map test compares
    assert int(traj.status) == jm.Status.UNSTABLE_STEP, traj.status_message()
    assert float(traj.status_rate) * case["dt"] > 2.785 and float(traj.safe_dt) < case["dt"]


def fields(traj):
    """The engine's saved fields, as numpy arrays shaped like the reference's."""
    return {"theta_dot": np.asarray(traj.qd[:, 0]), "lam": np.asarray(traj.lam), "lam_c": np.asarray(traj.lam_c),
            "tau": np.asarray(traj.tau[:, 0]), "U": np.asarray(traj.U), "normal": np.asarray(traj.normal),
            "friction": np.asarray(traj.friction), "x": np.asarray(traj.x)}


def reference_fields(f, t, q, qd):
    obs = [f(tk, qk, vk) for tk, qk, vk in zip(t, q, qd)]

    def stack(field):
        return np.array([np.atleast_1d(getattr(o, field)) for o in obs])

    out = {"theta_dot": np.asarray(qd), "tau": stack("tau")[:, 0]}
    out.update({k: stack(k) for k in ("lam", "lam_c", "U", "normal", "friction", "x", "sigma")})
    return out


def relative_errors(traj, q, want):
    got = fields(traj)
    err = {"theta": np.abs(np.asarray(traj.q[:, 0]) - q).max()}  # rad
    err.update({k: np.abs(got[k] - want[k]).max() / np.abs(want[k]).max() for k in got})  # relative to the signal
    return err


@pytest.mark.parametrize("name", list(CASES))
def test_engine_is_the_reference_discrete_map(name):
    """Same dt, same RK4: the engine and the reference must agree to round-off in every field."""
    case = CASES[name]
    nominal = jm.mechanism(name)
    q0, q_d = nominal.geometry.q0[0], nominal.geometry.q_target[0]
    traj = engine_run(name)
    f = reference_loop(name)
    t, q, qd, _ = ref.rk4(f, q0, case["qd0"], case["t_final"], case["dt"], case["save_every"])
    np.testing.assert_allclose(np.asarray(traj.t), t, rtol=0, atol=1e-12)
    want = reference_fields(f, t, q, qd)

    # the run really moves, and every ingredient is exercised with a weight far above the tolerance
    assert abs(q[-1] - q0) > 0.5 * abs(q_d - q0)
    assert np.abs(want["friction"]).max() > 1.0  # N
    assert np.ptp(want["normal"]) > 1.0  # the normal force changes along the run
    assert np.abs(want["lam"] - LAMBDA_D).max() > 0.1  # the force loop is not idle
    inside = np.abs(want["sigma"][:, 0]) < GAINS["eps"]
    assert inside.any() and not inside.all()  # sat both saturated and inside its boundary layer
    k = len(t) // 3
    plant, _ = models(name)
    for what, g in {"the controller's model": reference_loop(name, controller=plant),
                    "friction": reference_loop(name, friction=False), "the load": reference_loop(name, load=0.0)}.items():
        # q̈ changes by more than 1e-3 rad/s² at one state: dropping it would be seen at the tolerance
        assert abs(g(t[k], q[k], qd[k]).qdd - f(t[k], q[k], qd[k]).qdd) > 1e-3, what

    err = relative_errors(traj, q, want)
    print(name, "same discrete map:", {key: f"{v:.1e}" for key, v in err.items()})
    for key, v in err.items():
        assert v <= SAME_MAP_TOL, (key, err)


@pytest.mark.parametrize("name", [
    "slider_crank",
    pytest.param("quick_return", marks=pytest.mark.xfail(
        strict=True, reason="RK4 at dt = 2e-4 s does not resolve the boundary layer at eps = 0.05 (rate up to "
                            "1.4e6 1/s): theta is 1.3e-4 rad from the closed loop; see the module docstring")),
    "toggle",
])
def test_engine_reaches_the_closed_loop(name):
    """The engine's fixed step against the closed loop itself (Radau at rtol 1e-10: within 4e-11 rad of rtol 1e-12)."""
    assert_reaches_the_closed_loop(name, engine_run(name))


def test_quick_return_at_its_converged_step_reaches_the_closed_loop():
    """At a step that resolves its boundary layer RK4 reaches the quick-return's closed loop: the step check
    accepts the run and θ is within the issue's 1e-6 rad.  (This case's heavier plant has a layer mode of
    1.39e6 1/s: the nominal figure step, 2 µs, is just beyond its limit and flagged; 1 µs is inside.)"""
    # measured: θ 1.4e-7 rad, θ̇ 3.7e-7, τ 5e-8, U 2.6e-7; the multipliers, computed from q̈ where the layer's
    # slope (1.39e6 1/s) multiplies every state error, λ 1.3e-5 and λ_c 3.5e-5 relative, friction 1.9e-6
    assert_reaches_the_closed_loop("quick_return", engine_run("quick_return", dt=1e-6, save_every=5000, step_check=True),
                                   field_tol=1e-4)


def assert_reaches_the_closed_loop(name, traj, field_tol=1e-6):
    case = CASES[name]
    nominal = jm.mechanism(name)
    t = np.asarray(traj.t)
    f = reference_loop(name)
    sol = solve_ivp(lambda tk, x: [x[1], f(tk, x[0], x[1]).qdd], (0.0, case["t_final"]),
                    [nominal.geometry.q0[0], case["qd0"]], method="Radau", rtol=1e-10, atol=1e-12, t_eval=t)
    assert sol.success
    err = relative_errors(traj, sol.y[0], reference_fields(f, t, sol.y[0], sol.y[1]))
    print(name, "closed loop:", {key: f"{v:.1e}" for key, v in err.items()})
    assert err["theta"] <= case["tol"], err
    for key, v in err.items():  # measured: 5.6e-7 (λ_c, slider-crank), 2.2e-9 (toggle)
        assert v <= field_tol, (key, err)
