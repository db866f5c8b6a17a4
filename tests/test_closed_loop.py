"""The lean closed loop (closed_loop derivation "lean") against the array code (derivation "array").

At random states of every mechanism, in both formulations, with no loads, a known slider force,
Coulomb + viscous friction, a controller whose model differs in masses only (shared kinematics) and
one whose masses and a length differ (its own kinematics): the unloaded plant under every law (both
regressors × the three switchings sat, tanh, sign), each load and controller case under both regressors
(the switching function enters the law only as sat/tanh/sign of s/ε, the same in both derivations):
q̈ and every Observation field agree to 1e-12 relative (max |Δ| over max |·| of
each output), and so do the directional derivatives (jvp) of q̈ and λ along random directions in
(q, q̇, plant parameters).

The reference is the array code — ``model_terms`` (M, the Christoffel tensor, the projector P),
``control``, ``applied_force``, ``solve_loads`` — which shares only the geometries with the lean path
(``manifold_kinematics``, the body sums of ``jaxmech.lean``).  So that the configurations of a
mechanism trace once, the lean side evaluates its kinematics once per state and formulation
(``closed_loop.kinematics``) and every variant of the law and the loads on them; the traced program
is run by numpy (``_numpy_eval``).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import _numpy_eval
from conftest import ALL, random_states

import jaxmech as jm
from jaxmech import closed_loop
from jaxmech.kinematics import kinematic_parameters, same_kinematics

FIELDS = closed_loop.Observation._fields
MASS = {"slider_crank": "m2", "quick_return": "mC", "toggle": "mB", "four_bar": "mb", "five_bar": "mP"}
LENGTH = {"slider_crank": "l", "quick_return": "S", "toggle": "r3", "four_bar": "b", "five_bar": "b2"}
FORMS = ("paper", "guide")
CASES = ("none", "force", "friction", "masses", "controller")
LAWS = [(reg, sw) for reg in ("reference", "desired") for sw in ("sat", "tanh", "sign")]
CASE_LAWS = [("reference", "sat"), ("desired", "tanh")]  # the load and controller cases: both regressors
RTOL = 1e-12
GAINS = jm.Gains(Lambda=5.0, K=20.0, eps=0.5, alpha_bar=1.3, alpha=0.9)  # ε: sat both inside and outside its layer
# two degrees of freedom: full (non-symmetric) 2 × 2 Λ and K, so that every matrix product of the law is exercised
MATRIX_GAINS = jm.Gains(Lambda=np.array([[5.0, 1.0], [0.5, 4.0]]), K=np.array([[20.0, 3.0], [-2.0, 15.0]]), eps=0.5,
                        alpha_bar=1.3, alpha=0.9)


def _gains(geometry):
    return GAINS if geometry.dof == 1 else MATRIX_GAINS


def _forms_cases(geometry):
    """Without sliders the "guide" formulation is the "paper" one and slider loads act on nothing: one form, no load cases."""
    if geometry.sliders:
        return FORMS, CASES
    return FORMS[:1], tuple(c for c in CASES if c not in ("force", "friction"))


def _reference(geometry):
    # a moving reference and a varying λ_d, so that every term of the law is non-zero
    return jm.quintic(geometry.q0, geometry.q_target, 0.6, lambda_d=15.0, lambda_amplitude=2.0, lambda_period=0.7)


def _case(plant, case):
    """``(controller or None, loads)``."""
    name, p = plant.name, plant.params
    friction = jm.Loads(slider_force=2.0, coulomb=0.3, viscous=0.5, smoothing=0.05)
    if case in ("none", "force", "friction"):
        return None, {"none": None, "force": jm.Loads(slider_force=3.0, friction=False), "friction": friction}[case]
    changes = {MASS[name]: 1.2 * p[MASS[name]]}
    if case == "controller":
        changes[LENGTH[name]] = 1.01 * p[LENGTH[name]]
    return plant.with_params(**changes), friction


def _all_cases(name, plant_p, t, x, laws=None):
    """``{(form, case, reg, sw): ((q̈, Observation) lean, (q̈, Observation) array)}`` at ``x = (q, q̇)``: ``laws``
    for every case, or (``None``) :data:`LAWS` for the unloaded plant and :data:`CASE_LAWS` for the others."""
    geometry = jm.GEOMETRIES[name]
    k = geometry.dof
    q, qd = x[:k], x[k:]
    ref = _reference(geometry)
    GAINS = _gains(geometry)
    out = {}
    forms, cases = _forms_cases(geometry)
    for form in forms:
        plant = jm.mechanism(name, form).with_params(**plant_p)
        friction = _case(plant, "friction")[1]
        # the plant's kinematics with every formulation's J, shared by all cases but the last
        shared_kin = closed_loop.kinematics(closed_loop.ClosedLoop(plant, None, GAINS, ref, friction), q)
        for case in cases:
            controller, loads = _case(plant, case)
            shared = controller is not None and same_kinematics(plant, controller)
            assert shared == (case == "masses")
            kin = shared_kin if case != "controller" else closed_loop.kinematics(
                closed_loop.ClosedLoop(plant, controller, GAINS, ref, friction), q)
            for reg, sw in (laws or (LAWS if case == "none" else CASE_LAWS)):
                system = closed_loop.ClosedLoop(plant, controller, GAINS, ref, loads, reg, sw, shared)
                lean = closed_loop.evaluate_closed_loop(system, t, q, qd, kin)
                array = closed_loop.evaluate_closed_loop(
                    dataclasses.replace(system, shared_kinematics=False, derivation="array"), t, q, qd)
                out[form, case, reg, sw] = (lean, array)
    return out


def _relative(new, old):
    new, old = np.asarray(new), np.asarray(old)
    assert new.shape == old.shape
    if old.size == 0:
        return 0.0
    return float(np.max(np.abs(new - old)) / max(float(np.max(np.abs(old))), 1e-300))


def _assert_close(errors):
    bad = {k: v for k, v in errors.items() if not v <= RTOL}
    assert not bad, bad


def _states(name, rng, count=3, near_reference=True):
    geometry = jm.GEOMETRIES[name]
    k = geometry.dof
    ts = rng.uniform(0.0, 0.8, count)
    if k == 1:
        lo, hi = sorted((geometry.q0[0], geometry.q_target[0]))
        xs = np.c_[rng.uniform(lo - 0.3, hi + 0.3, count), rng.normal(scale=2.0, size=count)]
    else:  # inside the box where the mechanism is regular (conftest.Q_RANGE)
        q, qd = random_states(name, rng, count)
        xs = np.c_[q, qd * 2.0 / 3.0]
    if near_reference:  # at rest near the reference: inside the boundary layer
        ts[0], xs[0] = 0.0, np.r_[np.asarray(geometry.q0) + 1e-4, np.zeros(k)]
    return jnp.asarray(ts), jnp.asarray(xs)


def _at_states(fn, *batched):
    """``fn`` at each of a batch of inputs (leading axis): traced once, run by numpy (:mod:`_numpy_eval`).

    The configurations of a mechanism are tens of thousands of small array operations: XLA takes
    minutes to compile them and jax's op-by-op mode seconds to dispatch them; numpy runs them in a
    fraction of one.
    """
    first = jax.tree_util.tree_map(lambda a: a[0], batched)
    closed, shape = jax.make_jaxpr(fn, return_shape=True)(*first)
    out = []
    for i in range(len(jax.tree_util.tree_leaves(batched)[0])):
        args = jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a: a[i], batched))
        flat = _numpy_eval.eval_jaxpr(closed.jaxpr, closed.consts, *args)
        out.append(jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(shape), flat))
    return out


def _defaults(name):
    return {k: jnp.asarray(v, float) for k, v in jm.GEOMETRIES[name].defaults.items()}


@pytest.mark.parametrize("name", ALL)
def test_lean_closed_loop_equals_array_code(name, rng):
    plant_p = _defaults(name)
    ts, xs = _states(name, rng)
    sliders = bool(jm.GEOMETRIES[name].sliders)
    effect = {}
    for results in _at_states(lambda t, x: _all_cases(name, plant_p, t, x), ts, xs):
        _assert_close({(*key, k): _relative(a, b) for key, ((qdd, obs), (qdd_a, obs_a)) in results.items()
                       for k, a, b in [("qdd", qdd, qdd_a)] + [(f, getattr(obs, f), getattr(obs_a, f)) for f in FIELDS]})
        # not vacuous (at some state): the loads act, each controller's model differs from the plant, the laws differ
        for form in _forms_cases(jm.GEOMETRIES[name])[0]:
            base = results[form, "none", "reference", "sat"][0][1]
            for case in ("masses", "controller") + (("force", "friction") if sliders else ()):
                other = results[form, case, "reference", "sat"][0][1]
                effect[form, case, "U"] = max(effect.get((form, case, "U"), 0.0), _relative(other.U, base.U))
                if case != "force":  # a known load, compensated exactly, moves U and nothing else
                    effect[form, case, "lam"] = max(effect.get((form, case, "lam"), 0.0), _relative(other.lam, base.lam))
            U = {law: results[(form, "none") + law][0][1].U for law in LAWS}
            for sw in ("sat", "tanh", "sign"):
                effect[form, sw, "regressor"] = max(effect.get((form, sw, "regressor"), 0.0),
                                                    _relative(U["desired", sw], U["reference", sw]))
            for reg in ("reference", "desired"):  # inside the layer (the first state) sign is ±1, tanh and sat small
                effect[form, reg, "switching"] = max(effect.get((form, reg, "switching"), 0.0),
                                                     _relative(U[reg, "tanh"], U[reg, "sign"]))
            if sliders:
                friction = float(np.max(np.abs(results[form, "friction", "desired", "tanh"][0][1].friction)))
                effect[form, "friction", "force"] = max(effect.get((form, "friction", "force"), 0.0), friction / 0.05)
    weak = {k: v for k, v in effect.items() if not v > (1e-4 if k[2] == "U" else 1e-6)}
    assert not weak, weak


@pytest.mark.parametrize("name", ALL)
def test_lean_closed_loop_derivatives_equal_array_code(name, rng):
    """jvp of q̈ and λ along random directions in (q, q̇, every plant parameter); every form and case, tanh."""
    plant_p = _defaults(name)
    ts, xs = _states(name, rng, 2, near_reference=False)
    dxs = jnp.asarray(rng.normal(size=(2, 2 * jm.GEOMETRIES[name].dof)))
    dps = {k: v * jnp.asarray(rng.normal(scale=0.1, size=2)) for k, v in plant_p.items()}

    def tangents(t, x, dx, dp):
        def derivatives(x, p):
            return {k: ((a[0], a[1].lam), (b[0], b[1].lam)) for k, (a, b) in _all_cases(name, p, t, x, LAWS[1:2]).items()}

        return jax.jvp(derivatives, (x, plant_p), (dx, dp))[1]

    for results in _at_states(tangents, ts, xs, dxs, dps):
        _assert_close({(*key, k): _relative(a, b) for key, ((dqdd, dlam), (dqdd_a, dlam_a)) in results.items()
                       for k, a, b in (("jvp qdd", dqdd, dqdd_a), ("jvp lam", dlam, dlam_a))})
        assert max(float(np.max(np.abs(v[1][0]))) for v in results.values()) > 1e-3  # a derivative, not zeros


def test_simulate_runs_the_lean_loop_and_shares_kinematics_only_when_safe():
    """simulate steps the lean loop: its trajectory equals a rollout of the array derivation (RK4, 0.3 s)."""
    from jaxmech.simulate import _rollout

    plant = jm.mechanism("slider_crank")
    ref = _reference(plant.geometry)
    loads = jm.Loads(slider_force=2.0, coulomb=0.3, viscous=0.5, smoothing=0.05)
    for controller in (None, plant.with_params(m2=1.2 * plant.params["m2"]), plant.with_params(l=1.01 * plant.params["l"])):
        traj = jm.simulate(plant, GAINS, ref, t_final=0.3, dt=1e-3, controller=controller, loads=loads, save_every=30)
        system = closed_loop.ClosedLoop(plant, controller, GAINS, ref, loads, derivation="array")
        out, status, *_ = _rollout(system, jnp.asarray(plant.geometry.q0, float), jnp.zeros(1), jnp.asarray(1e-3),
                                  integrator="rk4", n_save=11, save_every=30, checkpoint=False, fuse=False,
                                  step_check=False)
        assert int(status) == int(traj.status) == 0
        for f in ("q", "qd", *FIELDS):
            assert _relative(getattr(traj, f), out[f]) <= 1e-11, f
    kinematic = kinematic_parameters(plant.geometry)
    assert "l" in kinematic and not kinematic & set(plant.geometry.masses)
    assert same_kinematics(plant, plant.with_params(**{k: 2.0 for k in plant.geometry.masses}))
    assert not same_kinematics(plant, plant.with_params(l=1.01 * plant.params["l"]))


def test_gradients_through_simulate_match_central_differences():
    """jax.grad (checkpointed, as the tuner takes it) and jacfwd of a loss of a lean rollout w.r.t. gains and plant
    parameters (a length and a mass, the controller keeping the nominal model: shared kinematics for the mass).
    Reverse mode without checkpointing (the same transpose rules, 12.6 s more of compilation here) is checked in
    test_simulate.py::test_traced_stride_shares_one_compilation_and_gives_the_same_run."""
    nominal = jm.mechanism("slider_crank")
    ref = _reference(nominal.geometry)
    loads = jm.Loads(slider_force=2.0, coulomb=0.3, viscous=0.5, smoothing=0.05)

    def loss(x, checkpoint=False):
        lam, eps, l, m2 = x
        plant = nominal.with_params(l=l, m2=m2)
        traj = jm.simulate(plant, jm.Gains(Lambda=lam, K=20.0, eps=eps), ref, t_final=0.2, dt=1e-3, controller=nominal,
                           loads=loads, save_every=10, checkpoint=checkpoint)
        return jnp.sum((traj.q[:, 0] - traj.q_d[:, 0]) ** 2) + 1e-3 * jnp.sum(traj.lam ** 2)

    x = jnp.asarray([5.0, 0.5, nominal.params["l"], nominal.params["m2"]])
    f = jax.jit(loss)
    fd = np.array([(f(x.at[i].add(h)) - f(x.at[i].add(-h))) / (2 * h)
                   for i, h in enumerate(1e-6 * np.abs(np.asarray(x)))])
    assert np.all(np.abs(fd) > 1e-8)
    for g in (jax.jit(jax.grad(lambda x: loss(x, True)))(x), jax.jit(jax.jacfwd(loss))(x)):
        np.testing.assert_allclose(np.asarray(g), fd, rtol=1e-5, atol=1e-9)
