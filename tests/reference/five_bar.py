"""The five-bar's closed loop in numpy with its own equations (two degrees of freedom, matrix gains).

Nothing here comes from jaxmech: the geometry is written again from docs/parameters.md and the module
docstring of ``jaxmech/mechanisms/five_bar.py`` (Q = [β1, β2, θ1, θ2], O1 = (0, 0), O2 = (d, 0), cranks
a1, a2, distal links b1, b2, uniform bars, a point mass mP at P), and every term is written by hand:

* each body's position is ``c_b + Σ_i ℓ_bi e(Q_i)`` with ``e(α) = (cos α, sin α)``, so its Jacobian column
  ``i`` is ``ℓ_bi e⊥(Q_i)`` (``e⊥(α) = (−sin α, cos α)``) and ``∂(column i)/∂Q_i = −ℓ_bi e(Q_i)``: the mass
  matrix ``M = Σ_b m_b JᵀJ + I_b j_θᵀj_θ``, its derivatives and the Christoffel ``N_C`` follow in closed form;
* ``Φ = a1 e(θ1) + b1 e(β1) − (d, 0) − a2 e(θ2) − b2 e(β2)``, ``Φ_Q`` by columns, ``L = [−Φ_p⁻¹Φ_q; I]`` and
  ``L̇ = [−Φ_p⁻¹ Φ̇_Q L; 0]`` (from ``d/dt(Φ_Q L) = 0``);
* the law (paper Eqs. 13-16 with matrix Λ, K): ``s1 = ė + Λe``, ``Y1 = (M L q̈_r + (M L̇ + N_C L) q̇_r + N_G)/α``,
  ``φ = −ᾱ sat(s1·(LᵀY1)/ε)``, ``U = Y1 φ − L s1 + Φ_cᵀλ_c``, ``λ_c = λ_d − K(λ − λ_d)``;
* the plant ``M(L q̈ + L̇ q̇) + N_C Q̇ + N_G = U − Φ_Qᵀλ`` and the force loop solved together as one square
  linear system in ``(q̈, λ, λ_c)``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .closed_loop import rk4  # noqa: F401  (the same classical RK4, on a vector state)


class Model(NamedTuple):
    Q: np.ndarray
    Qd: np.ndarray
    M: np.ndarray
    Nc: np.ndarray
    NG: np.ndarray
    Phi_Q: np.ndarray
    L: np.ndarray
    Ld: np.ndarray


def _e(a):
    return np.array([np.cos(a), np.sin(a)])


def _perp(a):
    return np.array([-np.sin(a), np.cos(a)])


def dependent(q, p):
    """β1, β2 with P the intersection of |P − A| = b1, |P − B| = b2 on the side of A → B that ``mode`` picks."""
    A = p["a1"] * _e(q[0])
    B = np.array([p["d"], 0.0]) + p["a2"] * _e(q[1])
    u = B - A
    c = np.linalg.norm(u)
    x = (p["b1"] ** 2 - p["b2"] ** 2 + c**2) / (2 * c)  # distance from A along A → B
    h = p["mode"] * np.sqrt(p["b1"] ** 2 - x**2)  # and to its left
    P = A + (x * u + h * np.array([-u[1], u[0]])) / c
    return np.array([np.arctan2(*(P - A)[::-1]), np.arctan2(*(P - B)[::-1])])


def model(q, qd, p) -> Model:
    """Every term at the reduced state ``(q, q̇)`` (shapes (2,)) for the parameter dict ``p``."""
    Q = np.concatenate([dependent(q, p), q])
    n = 4
    # bodies: (mass, inertia, angle index or None, [(coordinate index, lever)])
    bodies = [
        (p["ma1"], p["ma1"] * p["a1"] ** 2 / 12, 2, [(2, p["a1"] / 2)]),
        (p["ma2"], p["ma2"] * p["a2"] ** 2 / 12, 3, [(3, p["a2"] / 2)]),
        (p["mb1"], p["mb1"] * p["b1"] ** 2 / 12, 0, [(2, p["a1"]), (0, p["b1"] / 2)]),
        (p["mb2"], p["mb2"] * p["b2"] ** 2 / 12, 1, [(3, p["a2"]), (1, p["b2"] / 2)]),
        (p["mP"], 0.0, None, [(2, p["a1"]), (0, p["b1"])]),
    ]
    M = np.zeros((n, n))
    dM = np.zeros((n, n, n))  # dM[k, j, i] = ∂M_kj/∂Q_i
    NG = np.zeros(n)
    for mass, inertia, angle, terms in bodies:
        J = np.zeros((2, n))
        dJ = np.zeros((n, 2, n))  # dJ[i] = ∂J/∂Q_i: only column i, −ℓ e(Q_i)
        for i, lever in terms:
            J[:, i] += lever * _perp(Q[i])
            dJ[i][:, i] += -lever * _e(Q[i])
        M += mass * J.T @ J
        if angle is not None:
            M[angle, angle] += inertia
        for i in range(n):
            dM[:, :, i] += mass * (dJ[i].T @ J + J.T @ dJ[i])
        NG += mass * p["g"] * J[1]
    c = 0.5 * (dM + np.swapaxes(dM, 1, 2) - np.transpose(dM, (2, 1, 0)))
    # Φ_Q by columns, and Φ̇_Q = Σ_i ∂Φ_Q/∂Q_i Q̇_i (column i depends on Q_i only)
    signs_levers = [(1.0, p["b1"]), (-1.0, p["b2"]), (1.0, p["a1"]), (-1.0, p["a2"])]
    Phi_Q = np.stack([s * lev * _perp(Q[i]) for i, (s, lev) in enumerate(signs_levers)], axis=1)
    Phi_p_inv = np.linalg.inv(Phi_Q[:, :2])
    L = np.vstack([-Phi_p_inv @ Phi_Q[:, 2:], np.eye(2)])
    Qd = L @ qd
    Phid_Q = np.stack([-s * lev * _e(Q[i]) * Qd[i] for i, (s, lev) in enumerate(signs_levers)], axis=1)
    Ld = np.vstack([-Phi_p_inv @ Phid_Q @ L, np.zeros((2, 2))])
    Nc = c @ Qd
    return Model(Q, Qd, M, Nc, NG, Phi_Q, L, Ld)


class Observation(NamedTuple):
    qdd: np.ndarray
    lam: np.ndarray
    lam_c: np.ndarray
    U: np.ndarray
    tau: np.ndarray
    s1: np.ndarray
    sigma: float


def closed_loop(plant: dict, controller: dict, Lambda, K, eps, alpha_bar, alpha, desired, lam_d):
    """``f(t, q, q̇) -> Observation``; ``desired(t) -> (q_d, q̇_d, q̈_d)``; Λ, K as 2 × 2 arrays; λ_d shape (2,)."""
    Lambda, K, lam_d = np.asarray(Lambda, float), np.asarray(K, float), np.asarray(lam_d, float)

    def evaluate(t, q, qd):
        P, C = model(q, qd, plant), model(q, qd, controller)
        q_des, qd_des, qdd_des = desired(t)
        e, ed = q - q_des, qd - qd_des
        s1 = ed + Lambda @ e
        v, a = qd_des - Lambda @ e, qdd_des - Lambda @ ed
        Y1 = (C.M @ C.L @ a + (C.M @ C.Ld + C.Nc @ C.L) @ v + C.NG) / alpha
        sigma = float(s1 @ (C.L.T @ Y1))
        U_m = Y1 * (-alpha_bar * min(1.0, max(-1.0, sigma / eps))) - C.L @ s1
        # unknowns z = [q̈ (2), λ (2), λ_c (2)]: 4 dynamic rows and 2 force-loop rows
        A = np.zeros((6, 6))
        b = np.zeros(6)
        A[:4, 0:2] = P.M @ P.L
        A[:4, 2:4] = P.Phi_Q.T
        A[:4, 4:6] = -C.Phi_Q.T
        b[:4] = U_m - P.M @ P.Ld @ qd - P.Nc @ P.Qd - P.NG
        A[4:, 4:6] = np.eye(2)
        A[4:, 2:4] = K
        b[4:] = (np.eye(2) + K) @ lam_d
        z = np.linalg.solve(A, b)
        U = U_m + C.Phi_Q.T @ z[4:6]
        return Observation(z[0:2], z[2:4], z[4:6], U, P.L.T @ U, s1, sigma)

    return evaluate


