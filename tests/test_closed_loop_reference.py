"""The closed loop against an independent implementation integrated by scipy's solve_ivp."""

import jax
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import jaxmech as jm

# dt per mechanism: the toggle's sliding mode decays at ~4000 1/s (A/LᵀL = 0.25 ms),
# beyond RK4's stability limit at dt = 1e-3, so it is checked at dt = 1e-4.  The
# quick-return's A(θ) varies 300× within the stroke; RK4's error at dt = 1e-3 is 1.3e-5 rad
# (converging as dt⁴: 3.5e-7 rad at 5e-4), so it is checked at dt = 5e-4.
DT = {"slider_crank": 1e-3, "quick_return": 5e-4, "toggle": 1e-4, "four_bar": 1e-3}
# ε is in units of s1ᵀLᵀY1 (Eq. 25).  The quick-return's |LᵀY1| reaches hundreds of N·m,
# so ε = 0.05 makes a boundary layer 1e-4 rad/s thin whose dynamics (rate ~ |LᵀY1|²/(εA),
# 4e6 1/s) no fixed step of 1 ms resolves; with ε = 1000 the rate peaks at 57 1/s.
EPS = {"slider_crank": 0.05, "quick_return": 1000.0, "toggle": 0.05, "four_bar": 0.05}
LAMBDA, T_FINAL = 5.0, 1.5


def reference_rhs(mech, q_d, eps):
    """The SMC law of paper Eq. (15) with the Slotine–Li regressor and sat switching, in numpy."""

    @jax.jit
    def model(q, qd):
        Q = jm.full_coordinates(mech, q)
        L = jm.velocity_map(mech, q)
        Ld = jm.velocity_map_rate(mech, q, qd)
        M = jm.mass_matrix(mech, Q)
        return M, L, Ld, jm.coriolis_matrix(mech, Q, L @ qd), jm.gravity_vector(mech, Q)

    def rhs(t, x):
        q, qd = x[:1], x[1:]
        M, L, Ld, Nc, NG = (np.asarray(a) for a in model(q, qd))
        e, ed = q - q_d, qd
        s1 = ed + LAMBDA * e
        qd_r, qdd_r = -LAMBDA * e, -LAMBDA * ed
        N1 = M @ Ld + Nc @ L
        Y1 = M @ L @ qdd_r + N1 @ qd_r + NG
        phi = -np.clip(float(s1 @ (L.T @ Y1)) / eps, -1.0, 1.0)
        U = Y1 * phi - L @ s1
        A = L.T @ M @ L
        qdd = np.linalg.solve(A, L.T @ (U - Nc @ (L @ qd) - NG - M @ Ld @ qd))
        return np.concatenate([qd, qdd])

    return rhs


@pytest.mark.parametrize("name", list(DT))
def test_rk4_matches_solve_ivp(name):
    mech = jm.mechanism(name)
    q0, q_d = np.array(mech.geometry.q0), np.array(mech.geometry.q_target)
    dt = DT[name]
    save_every = round(0.01 / dt)
    traj = jm.simulate(mech, jm.Gains(Lambda=LAMBDA, K=20.0, eps=EPS[name]), jm.setpoint(q_d, 15.0), q0, [0.0], T_FINAL, dt,
                       save_every=save_every)
    assert traj.status_message() == "ok"
    t = np.asarray(traj.t)
    sol = solve_ivp(reference_rhs(mech, q_d, EPS[name]), (0.0, T_FINAL), np.r_[q0, 0.0], method="DOP853", rtol=1e-10, atol=1e-12,
                    t_eval=t)
    assert sol.success
    err = np.abs(np.asarray(traj.q[:, 0]) - sol.y[0])
    assert err.max() <= 1e-6, err.max()
    assert abs(sol.y[0, -1] - q0[0]) > 0.5 * abs(q_d[0] - q0[0])  # it really moved
