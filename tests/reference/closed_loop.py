"""The closed loop of plant and force/motion SMC in numpy, on the models of :mod:`reference.paper_models`.

Controller (paper §3, docs/theory.md), evaluated on the controller's own model (its parameters may
differ from the plant's):

    e = q − q_d,  s1 = ė + Λe,  q̇_r = q̇_d − Λe,  q̈_r = q̈_d − Λė            (Eqs. 13-14)
    Y1 = (M L q̈_r + (M L̇ + N_C L) q̇_r + N_G) / α                        (Slotine–Li, r = 1)
    φ = −ᾱ sat(s1 (LᵀY1) / ε)                                           (Eq. 25, boundary layer)
    U = Y1 φ − L s1 + Φ_cᵀ λ_c − Q^A_c,  λ_c = λ_d − K(λ − λ_d)          (Eqs. 15-16)

with ``Q^A_c = f_load ∂x/∂Q`` the known slider load as the controller's model sees it.

Plant (physical signs):  ``M (L q̈ + L̇ q̇) + N_C Q̇ + N_G = U + Jxᵀ(f_load + F) − Φ_Qᵀλ``, with the
friction on each slider ``F = −μ|N| tanh(v/v_s) − c v`` (``v`` the slider velocity) on the guide's
normal reaction ``N = (m_rod + m_slider) g + m_rod ÿ_G,rod − λ_row`` (rod-and-slider vertical balance).

Every unknown of one state — ``q̈``, ``λ``, ``λ_c``, ``N``, ``F`` — is found from one square linear
system per sign pattern of ``N`` (``|N| = s N``); the pattern whose solution has ``s N ≥ 0`` is the
exact solution.  No iteration, no projector: a different route from the engine's.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

from .paper_models import MODELS


class Gains(NamedTuple):
    Lambda: float = 5.0
    K: float = 20.0
    eps: float = 0.05
    alpha_bar: float = 1.0
    alpha: float = 1.0


class Friction(NamedTuple):
    coulomb: float = 0.0
    viscous: float = 0.0
    smoothing: float = 0.01


class Observation(NamedTuple):
    qdd: float
    lam: np.ndarray  # plant multipliers (paper formulation)
    lam_c: np.ndarray
    U: np.ndarray  # U_m + Φ_cᵀλ_c
    tau: float  # L_plantᵀ U
    s1: float
    sigma: float  # s1 (LᵀY1) on the controller's model, the argument of sat(·/ε)
    normal: np.ndarray  # guide normal reaction on each slider
    friction: np.ndarray  # friction force on each slider along +x
    x: np.ndarray  # slider positions


def sat(x: float) -> float:
    return min(1.0, max(-1.0, x))


def closed_loop(name: str, plant: dict, controller: dict, gains: Gains, q_d: float, lam_d: float,
                load=0.0, friction: Friction | None = None, switching: str = "sat"):
    """``f(t, q, q̇) -> Observation`` of the closed loop for a constant set-point ``q_d`` [rad], or for a moving
    reference given as a function ``q_d(t) -> (q_d, q̇_d, q̈_d)``."""
    model = MODELS[name]
    desired = q_d if callable(q_d) else (lambda t: (q_d, 0.0, 0.0))

    def evaluate(t, q, qd):
        P = model(q, qd, plant)
        C = model(q, qd, controller)
        n, m, ns = P.Q.size, P.Phi_Q.shape[0], P.x.size
        f_load = np.broadcast_to(np.asarray(load, float), (ns,))
        # --- control law on the controller's model
        q_des, qd_des, qdd_des = desired(t)
        e, ed = q - q_des, qd - qd_des
        s1 = ed + gains.Lambda * e
        v, a = qd_des - gains.Lambda * e, qdd_des - gains.Lambda * ed
        N1 = C.M @ C.Ld + C.Nc @ C.L
        Y1 = (C.M @ C.L * a + N1 * v + C.NG) / gains.alpha
        sigma = s1 * float(C.L @ Y1)
        if switching == "sat":
            phi = -gains.alpha_bar * sat(sigma / gains.eps)
        elif switching == "sign":
            phi = -gains.alpha_bar * float(np.sign(sigma))
        else:
            raise ValueError(switching)
        U_m = Y1 * phi - C.L * s1 - C.Jx.T @ f_load
        # --- plant, force loop and friction loop: one linear system per sign pattern
        fr = friction or Friction()
        vel = P.Jx @ P.Qd
        slip = np.tanh(vel / fr.smoothing)
        size = 1 + 2 * m + 2 * ns
        i_q, i_l, i_c, i_N, i_F = 0, 1, 1 + m, 1 + 2 * m, 1 + 2 * m + ns
        best = None
        for signs in itertools.product((1.0, -1.0), repeat=ns):
            Amat = np.zeros((size, size))
            b = np.zeros(size)
            # n dynamic rows: M L q̈ + Φᵀλ − Φ_cᵀλ_c − Jxᵀ F = U_m + Jxᵀ f_load − M L̇ q̇ − N_C Q̇ − N_G
            Amat[:n, i_q] = P.M @ P.L
            Amat[:n, i_l:i_l + m] = P.Phi_Q.T
            Amat[:n, i_c:i_c + m] = -C.Phi_Q.T
            Amat[:n, i_F:i_F + ns] = -P.Jx.T
            b[:n] = U_m + P.Jx.T @ f_load - P.M @ P.Ld * qd - P.Nc @ P.Qd - P.NG
            # m force-loop rows: λ_c + Kλ = (1 + K) λ_d
            r = n
            Amat[r:r + m, i_c:i_c + m] = np.eye(m)
            Amat[r:r + m, i_l:i_l + m] = gains.K * np.eye(m)
            b[r:r + m] = (1 + gains.K) * lam_d
            r += m
            for k, (row, m_rod, m_s, c1, c0) in enumerate(P.rods):
                # normal force: N − m_rod c1 q̈ + λ_row = (m_rod + m_s) g + m_rod c0
                Amat[r, i_N + k] = 1.0
                Amat[r, i_q] = -m_rod * c1
                Amat[r, i_l + row] = 1.0
                b[r] = (m_rod + m_s) * plant["g"] + m_rod * c0
                # friction: F + μ s tanh(v/v_s) N = −c v
                Amat[r + ns, i_F + k] = 1.0
                Amat[r + ns, i_N + k] = fr.coulomb * signs[k] * slip[k]
                b[r + ns] = -fr.viscous * vel[k]
                r += 1
            z = np.linalg.solve(Amat, b)
            N = z[i_N:i_N + ns]
            if np.all(np.asarray(signs) * N >= 0):
                best = z
                break
        if best is None:
            raise RuntimeError(f"no consistent sign of the normal force at t={t}, q={q}")
        z = best
        lam, lam_c = z[i_l:i_l + m], z[i_c:i_c + m]
        U = U_m + C.Phi_Q.T @ lam_c
        return Observation(qdd=float(z[i_q]), lam=lam, lam_c=lam_c, U=U, tau=float(P.L @ U), s1=s1, sigma=sigma,
                           normal=z[i_N:i_N + ns], friction=z[i_F:i_F + ns], x=P.x)

    return evaluate


def rk4(f, q0: float, qd0: float, t_final: float, dt: float, save_every: int = 1):
    """Classical RK4 on ``q̈ = f(t, q, q̇).qdd`` (a scalar or a vector state); returns the saved times, states and
    observations."""
    steps = round(t_final / dt)
    q, v = (float(q0), float(qd0)) if np.ndim(q0) == 0 else (np.asarray(q0, float), np.asarray(qd0, float))
    ts, qs, vs, obs = [], [], [], []
    for k in range(steps + 1):
        t = k * dt
        if k % save_every == 0:
            ts.append(t)
            qs.append(q)
            vs.append(v)
            obs.append(f(t, q, v))
        if k == steps:
            break
        a1 = f(t, q, v).qdd
        q2, v2 = q + 0.5 * dt * v, v + 0.5 * dt * a1
        a2 = f(t + 0.5 * dt, q2, v2).qdd
        q3, v3 = q + 0.5 * dt * v2, v + 0.5 * dt * a2
        a3 = f(t + 0.5 * dt, q3, v3).qdd
        q4, v4 = q + dt * v3, v + dt * a3
        a4 = f(t + dt, q4, v4).qdd
        q = q + dt * (v + 2 * v2 + 2 * v3 + v4) / 6
        v = v + dt * (a1 + 2 * a2 + 2 * a3 + a4) / 6
    return np.array(ts), np.array(qs), np.array(vs), obs
