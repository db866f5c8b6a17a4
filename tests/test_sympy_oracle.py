"""An independent oracle: Lagrange's equations derived symbolically with sympy from the mechanisms'
body positions (written here again by hand from docs/parameters.md, docs/theory.md and the mechanisms' docstrings, never
taken from jaxmech's geometry functions), against the engine.

For each mechanism and formulation the oracle derives, from ``T`` and ``V``: ``M = ∂²T/∂Q̇²``,
``N_C`` from the Christoffel symbols of ``M``, ``N_G = ∂V/∂Q``, ``Φ_Q`` and ``Φ̇_Q Q̇`` from the printed
constraint, the velocity map ``L = [−Φ_p⁻¹Φ_q; 1]`` and from the reduced Lagrangian the reduced
``A = LᵀML`` and bias ``½A' q̇² + V'`` (``'`` the derivative along the manifold), evaluated at
``Q = σ(q)`` from hand-written closed forms (atan2 for the quick-return's φ, a circle intersection
for the four-bar); the multipliers come from the KKT system
``[M Φ_Qᵀ; Φ_Q 0][Q̈; λ] = [U − N_C Q̇ − N_G; −Φ̇_Q Q̇]``.  All are compared at random states to a relative 1e-12 (measured: all within 1e-13).
"""

import jax
import numpy as np
import pytest
import sympy as sp

import jaxmech as jm

from conftest import random_states


def derive(oracle):
    """Symbolic M, N_C (Christoffel), N_G, Φ_Q, Φ̇_Q Q̇ and the reduced A, bias of one oracle."""
    Q, Qd, q, qd = oracle["Q"], oracle["Qd"], oracle["q"], oracle["qd"]
    n = len(Q)
    T, V = 0, 0
    for (x, y, angle, mass, inertia) in oracle["bodies"]:
        vx = sum(sp.diff(x, Qi) * Qdi for Qi, Qdi in zip(Q, Qd))
        vy = sum(sp.diff(y, Qi) * Qdi for Qi, Qdi in zip(Q, Qd))
        w = sum(sp.diff(angle, Qi) * Qdi for Qi, Qdi in zip(Q, Qd))
        T += sp.Rational(1, 2) * mass * (vx**2 + vy**2) + sp.Rational(1, 2) * inertia * w**2
        V += mass * oracle["g"] * y
    M = sp.hessian(T, Qd)
    # c[k, j, i] = ½(∂m_kj/∂Q_i + ∂m_ki/∂Q_j − ∂m_ij/∂Q_k);  N_C[k, j] = Σ_i c[k, j, i] Q̇_i
    Nc = sp.Matrix(n, n, lambda k, j: sum(
        sp.Rational(1, 2) * (sp.diff(M[k, j], Q[i]) + sp.diff(M[k, i], Q[j]) - sp.diff(M[i, j], Q[k])) * Qd[i]
        for i in range(n)))
    NG = sp.Matrix([sp.diff(V, Qk) for Qk in Q])
    Phi = sp.Matrix(oracle["constraint"])
    Phi_Q = Phi.jacobian(Q)
    Phid_Qd = (Phi_Q * sp.Matrix(Qd)).jacobian(Q) * sp.Matrix(Qd)
    # reduced: L = ∂Q/∂q = [−Φ_p⁻¹Φ_q; I_k] by the implicit-function theorem, so T = ½ q̇ᵀA q̇ with A = LᵀML and
    # Lagrange's equations in q read A q̈ + b = LᵀU with b_i = Σ_jl (∂_l A_ij − ½ ∂_i A_jl) q̇_j q̇_l + ∂_i V, where
    # ∂_l = d/dq_l along the manifold = Σ_r L[r, l] ∂/∂Q_r (for k = 1: b = ½ A' q̇² + V').  Everything stays a
    # function of Q; Q = σ(q) is the hand-written closed form ``dependent``, evaluated numerically.
    m = len(Phi)
    qs = list(q) if isinstance(q, (list, tuple)) else [q]
    qds = list(qd) if isinstance(qd, (list, tuple)) else [qd]
    k = len(qs)
    L = sp.Matrix.vstack(-Phi_Q[:, :m].inv() * Phi_Q[:, m:], sp.eye(k))
    A = L.T * M * L
    along = lambda expr, l: sum(sp.diff(expr, Qi) * L[i, l] for i, Qi in enumerate(Q))  # noqa: E731
    dA = [[[along(A[i, j], l) for l in range(k)] for j in range(k)] for i in range(k)]  # dA[i][j][l] = ∂_l A_ij
    bias = sp.Matrix([sum((dA[i][j][l] - dA[j][l][i] / 2) * qds[j] * qds[l] for j in range(k) for l in range(k))
                      + along(V, i) for i in range(k)])
    dep = sp.Matrix(oracle["dependent"] + qs)
    full = list(Q) + list(Qd)
    f = lambda expr, args: sp.lambdify(args, expr, "numpy")  # noqa: E731
    return {
        "M": f(M, full), "Nc": f(Nc, full), "NG": f(NG, full), "Phi_Q": f(Phi_Q, full), "Phid_Qd": f(Phid_Qd, full),
        "A": f(A, list(Q)), "bias": f(bias, [*Q, *qds]), "L": f(L, list(Q)), "dep": f(dep, qs),
    }


def num(x):
    return np.array(x, dtype=float)


# ----------------------------------------------------------------------------------------------
# Body positions, by hand.  Each body: (x, y, angle, mass, inertia about its centre of mass).
# ----------------------------------------------------------------------------------------------


def slider_crank_oracle(p, formulation):
    """Crank disk about O; rod A→B along (cos φ, −sin φ); slider B on y = 0 (docs/parameters.md)."""
    phi, th, dphi, dth = sp.symbols("phi theta dphi dtheta")
    r, l, m1, m2, mB, g = (sp.Float(p[k], 30) for k in ("r", "l", "m1", "m2", "mB", "g"))
    z = 0 * th
    if formulation == "paper":  # heights from the guide
        y_rod, y_B = l / 2 * sp.sin(phi), z
    else:  # open chain from the crank
        y_rod, y_B = r * sp.sin(th) - l / 2 * sp.sin(phi), r * sp.sin(th) - l * sp.sin(phi)
    bodies = [(z, z, th, m1, m1 * r**2 / 2),
              (r * sp.cos(th) + l / 2 * sp.cos(phi), y_rod, -phi, m2, m2 * l**2 / 12),
              (r * sp.cos(th) + l * sp.cos(phi), y_B, z, mB, 0)]
    return dict(Q=[phi, th], Qd=[dphi, dth], q=th, qd=dth, g=g, bodies=bodies,
                constraint=[r * sp.sin(th) - l * sp.sin(phi)],  # Eq. (28)
                dependent=[sp.asin(r * sp.sin(th) / l)])


def quick_return_oracle(p, formulation):
    """Rocker O1→T, crank O2→P (pin sliding in the rocker), link T→C, slider C on y = L (docs/parameters.md)."""
    phi, be, th, dphi, dbe, dth = sp.symbols("phi beta theta dphi dbeta dtheta")
    S, D, R, L = (sp.Float(p[k], 30) for k in ("S", "D", "R", "L"))
    m1, m2, m3, mC, g = (sp.Float(p[k], 30) for k in ("m1", "m2", "m3", "mC", "g"))
    z = 0 * th
    Tx, Ty = -L * sp.sin(phi), L * sp.cos(phi)  # rocker tip T
    if formulation == "paper":  # link and slider heights from the guide y = L
        y_link, y_C = L - S / 2 * sp.sin(be), L + z
    else:  # open chain from the rocker
        y_link, y_C = Ty + S / 2 * sp.sin(be), Ty + S * sp.sin(be)
    bodies = [(Tx / 2, Ty / 2, phi, m1, m1 * L**2 / 12),  # uniform rocker: I about O1 = m1 L²/3
              (-R / 2 * sp.sin(th), D + R / 2 * sp.cos(th), th, m3, m3 * R**2 / 12),  # uniform crank about O2
              (Tx + S / 2 * sp.cos(be), y_link, be, m2, m2 * S**2 / 12),
              (Tx + S * sp.cos(be), y_C, z, mC, 0)]
    constraint = [sp.sin(phi) * (D + R * sp.cos(th)) - R * sp.sin(th) * sp.cos(phi),  # Eq. (39)
                  S * sp.sin(be) - L * (1 - sp.cos(phi))]
    phi_q = sp.atan2(R * sp.sin(th), D + R * sp.cos(th))  # Eq. (40) with atan2
    return dict(Q=[phi, be, th], Qd=[dphi, dbe, dth], q=th, qd=dth, g=g, bodies=bodies, constraint=constraint,
                dependent=[phi_q, sp.asin(L * (1 - sp.cos(phi_q)) / S)])


def toggle_oracle(p, formulation):
    """Ternary crank about O (arms r1 at θ1, r4 at θ1 + ϕ); link r3 to slider B on y = f; link r5 to C on y = h + f."""
    t5, t2, t1, d5, d2, d1 = sp.symbols("t5 t2 t1 d5 d2 d1")
    r1, r2, r3, r4, r5, f, hh = (sp.Float(p[k], 30) for k in ("r1", "r2", "r3", "r4", "r5", "f", "h"))
    m2, m3, m5, mB, mC, g = (sp.Float(p[k], 30) for k in ("m2", "m3", "m5", "mB", "mC", "g"))
    ph = sp.acos((r1**2 + r4**2 - r2**2) / (2 * r1 * r4))  # Eq. (48)
    z = 0 * t1
    if formulation == "paper":
        y3, yB, y5, yC = f - r3 / 2 * sp.sin(t2), f + z, hh + f - r5 / 2 * sp.sin(t5), hh + f + z
    else:
        y3, yB = r1 * sp.sin(t1) + r3 / 2 * sp.sin(t2), r1 * sp.sin(t1) + r3 * sp.sin(t2)
        y5, yC = r4 * sp.sin(t1 + ph) + r5 / 2 * sp.sin(t5), r4 * sp.sin(t1 + ph) + r5 * sp.sin(t5)
    ht = r1 * r4 * sp.sin(ph) / r2
    bodies = [(z, z, t1, m2, m2 * ht**2 / 2),
              (r1 * sp.cos(t1) + r3 / 2 * sp.cos(t2), y3, t2, m3, m3 * r3**2 / 12),
              (r1 * sp.cos(t1) + r3 * sp.cos(t2), yB, z, mB, 0),
              (r4 * sp.cos(t1 + ph) + r5 / 2 * sp.cos(t5), y5, t5, m5, m5 * r5**2 / 12),
              (r4 * sp.cos(t1 + ph) + r5 * sp.cos(t5), yC, z, mC, 0)]
    constraint = [r1 * sp.sin(t1) + r3 * sp.sin(t2) - f, r5 * sp.sin(t5) + r4 * sp.sin(t1 + ph) - hh - f]  # Eq. (47)
    dependent = [sp.asin((hh + f - r4 * sp.sin(t1 + ph)) / r5), sp.asin((f - r1 * sp.sin(t1)) / r3)]
    return dict(Q=[t5, t2, t1], Qd=[d5, d2, d1], q=t1, qd=d1, g=g, bodies=bodies, constraint=constraint,
                dependent=dependent)


def four_bar_oracle(p, formulation):
    """Crank O→A (a, θ), coupler A→B (b, β), rocker O4→B (c, γ), O4 = (d, 0); uniform bars; open assembly."""
    be, ga, th, dbe, dga, dth = sp.symbols("beta gamma theta dbeta dgamma dtheta")
    a, b, c, d = (sp.Float(p[k], 30) for k in ("a", "b", "c", "d"))
    ma, mb, mc, g = (sp.Float(p[k], 30) for k in ("ma", "mb", "mc", "g"))
    Ax, Ay = a * sp.cos(th), a * sp.sin(th)
    bodies = [(Ax / 2, Ay / 2, th, ma, ma * a**2 / 12),
              (Ax + b / 2 * sp.cos(be), Ay + b / 2 * sp.sin(be), be, mb, mb * b**2 / 12),
              (d + c / 2 * sp.cos(ga), c / 2 * sp.sin(ga), ga, mc, mc * c**2 / 12)]
    constraint = [Ax + b * sp.cos(be) - d - c * sp.cos(ga), Ay + b * sp.sin(be) - c * sp.sin(ga)]
    # B: intersection of the circles |B − A| = b and |B − O4| = c, on the left of the direction A → O4
    ex, ey = d - Ax, -Ay
    ell = sp.sqrt(ex**2 + ey**2)
    cos_a = (b**2 + ell**2 - c**2) / (2 * b * ell)
    sin_a = sp.sqrt(1 - cos_a**2)
    Bx = Ax + b * (cos_a * ex - sin_a * ey) / ell
    By = Ay + b * (cos_a * ey + sin_a * ex) / ell
    return dict(Q=[be, ga, th], Qd=[dbe, dga, dth], q=th, qd=dth, g=g, bodies=bodies, constraint=constraint,
                dependent=[sp.atan2(By - Ay, Bx - Ax), sp.atan2(By, Bx - d)])



def five_bar_oracle(p, formulation):
    """Cranks O1→A (a1, θ1), O2→B (a2, θ2), O2 = (d, 0); distal A→P (b1, β1), B→P (b2, β2); uniform bars; a point
    mass mP at P; P on the left of A→B for mode = +1 (on the right for −1)."""
    b1s, b2s, t1, t2, db1, db2, dt1, dt2 = sp.symbols("beta1 beta2 theta1 theta2 dbeta1 dbeta2 dtheta1 dtheta2")
    d, a1, a2, l1, l2 = (sp.Float(p[k], 30) for k in ("d", "a1", "a2", "b1", "b2"))
    ma1, ma2, mb1, mb2, mP, g = (sp.Float(p[k], 30) for k in ("ma1", "ma2", "mb1", "mb2", "mP", "g"))
    Ax, Ay = a1 * sp.cos(t1), a1 * sp.sin(t1)
    Bx, By = d + a2 * sp.cos(t2), a2 * sp.sin(t2)
    Px, Py = Ax + l1 * sp.cos(b1s), Ay + l1 * sp.sin(b1s)
    z = 0 * t1
    bodies = [(Ax / 2, Ay / 2, t1, ma1, ma1 * a1**2 / 12),
              ((d + Bx) / 2, By / 2, t2, ma2, ma2 * a2**2 / 12),
              (Ax + l1 / 2 * sp.cos(b1s), Ay + l1 / 2 * sp.sin(b1s), b1s, mb1, mb1 * l1**2 / 12),
              (Bx + l2 / 2 * sp.cos(b2s), By + l2 / 2 * sp.sin(b2s), b2s, mb2, mb2 * l2**2 / 12),
              (Px, Py, z, mP, 0)]
    constraint = [Px - Bx - l2 * sp.cos(b2s), Py - By - l2 * sp.sin(b2s)]
    # P: intersection of the circles |P − A| = b1 and |P − B| = b2, on the side of A → B that mode picks
    ex, ey = Bx - Ax, By - Ay
    ell = sp.sqrt(ex**2 + ey**2)
    cos_a = (l1**2 + ell**2 - l2**2) / (2 * l1 * ell)
    sin_a = int(p["mode"]) * sp.sqrt(1 - cos_a**2)
    Xp = Ax + l1 * (cos_a * ex - sin_a * ey) / ell
    Yp = Ay + l1 * (cos_a * ey + sin_a * ex) / ell
    return dict(Q=[b1s, b2s, t1, t2], Qd=[db1, db2, dt1, dt2], q=[t1, t2], qd=[dt1, dt2], g=g, bodies=bodies,
                constraint=constraint, dependent=[sp.atan2(Yp - Ay, Xp - Ax), sp.atan2(Yp - By, Xp - Bx)])

ORACLES = {"slider_crank": slider_crank_oracle, "quick_return": quick_return_oracle, "toggle": toggle_oracle,
           "four_bar": four_bar_oracle, "five_bar": five_bar_oracle}

@jax.jit
def engine(mech, Qv, Qdv, q, qd, U):
    """The engine's terms (the mechanism is an argument: variants that differ only in parameters share a compilation)."""
    t = jm.model_terms(mech, q, qd)
    return dict(M=jm.mass_matrix(mech, Qv), Nc=jm.coriolis_matrix(mech, Qv, Qdv), NG=jm.gravity_vector(mech, Qv),
                Phi_Q=jm.constraint_jacobian(mech, Qv), Qm=jm.full_coordinates(mech, q),
                A=jm.reduced_inertia(mech, q), bias=t.L.T @ t.bias, L=t.L,
                qdd=jm.forward_dynamics(mech, q, qd, U), lam=jm.multipliers(mech, q, qd, U))


CASES = [
    ("slider_crank", "paper", {}),
    ("slider_crank", "guide", {}),
    ("toggle", "paper", {}),
    ("toggle", "paper", {"g": 9.81}),
    ("toggle", "guide", {"g": 9.81}),
    ("quick_return", "paper", {}),
    ("quick_return", "paper", {"g": 9.81}),
    ("quick_return", "guide", {"g": 9.81}),
    ("four_bar", "paper", {}),
    ("four_bar", "paper", {"g": 0.0}),
    ("five_bar", "paper", {}),
    ("five_bar", "paper", {"mode": -1.0, "g": 0.0, "b2": 0.3, "mP": 0.2}),
]


@pytest.mark.parametrize("name,formulation,overrides", CASES, ids=[f"{n}-{f}-{o}" for n, f, o in CASES])
def test_engine_matches_sympy_lagrange(name, formulation, overrides, rng):
    mech = jm.mechanism(name, formulation, **overrides)
    p = {k: float(v) for k, v in mech.params.items()}
    o = derive(ORACLES[name](p, formulation))
    n, m, k = mech.n, mech.m, mech.dof

    for _ in range(16):
        # full coordinates: any Q, on the manifold or not
        Qv, Qdv = rng.uniform(-np.pi, np.pi, n), rng.normal(size=n)
        # reduced state (inside the mechanism's regular range) and a random generalised force on all coordinates
        q, qd = (x[0] for x in random_states(name, rng, 1))
        U = rng.normal(size=n)
        e = engine(mech, Qv, Qdv, q, qd, U)
        args = (*Qv, *Qdv)
        for key in ("M", "Nc", "NG", "Phi_Q"):
            want = num(o[key](*args)).reshape(np.shape(e[key]))
            np.testing.assert_allclose(e[key], want, rtol=1e-12, atol=1e-14 * (1 + np.abs(want).max()), err_msg=key)
        # on the manifold
        Qm = num(o["dep"](*q)).ravel()
        np.testing.assert_allclose(e["Qm"], Qm, rtol=0, atol=1e-12, err_msg="sigma(q)")
        L = num(o["L"](*Qm)).reshape(n, k)
        np.testing.assert_allclose(e["L"], L, rtol=1e-12, atol=1e-14 * np.abs(L).max(), err_msg="L")
        A, bias = num(o["A"](*Qm)).reshape(k, k), num(o["bias"](*Qm, *qd)).ravel()
        np.testing.assert_allclose(e["A"], A, rtol=1e-12, atol=1e-14 * np.abs(A).max(), err_msg="A")
        np.testing.assert_allclose(e["bias"], bias, rtol=1e-12, atol=1e-14 * np.abs(A).max() * (1 + qd @ qd), err_msg="bias")
        np.testing.assert_allclose(e["qdd"], np.linalg.solve(A, L.T @ U - bias), rtol=1e-12, atol=1e-12, err_msg="qdd")
        # multipliers from the KKT system of the oracle's own terms
        Qdm = L @ qd
        margs = (*Qm, *Qdm)
        M, Phi_Q = num(o["M"](*margs)), num(o["Phi_Q"](*margs)).reshape(m, n)
        h = num(o["Nc"](*margs)) @ Qdm + num(o["NG"](*margs)).ravel()
        kkt = np.block([[M, Phi_Q.T], [Phi_Q, np.zeros((m, m))]])
        sol = np.linalg.solve(kkt, np.concatenate([U - h, -num(o["Phid_Qd"](*margs)).ravel()]))
        np.testing.assert_allclose(sol[n - k:n], e["qdd"], rtol=1e-11, atol=1e-11, err_msg="KKT qdd")
        lam = sol[n:]
        np.testing.assert_allclose(e["lam"], lam, rtol=1e-12, atol=1e-14 * (1 + np.abs(lam).max()), err_msg="lambda")


@pytest.mark.parametrize("name", ["slider_crank", "quick_return", "toggle"])
def test_normal_forces_are_minus_the_guide_multipliers(name, rng):
    """The guide's normal reaction (the friction loop's N) against the guide-formulation oracle's λ."""
    mech = jm.mechanism(name, "paper", g=9.81)
    guide_rows = {"slider_crank": [0], "quick_return": [1], "toggle": [0, 1]}[name]
    p = {k: float(v) for k, v in mech.params.items()}
    o = derive(ORACLES[name](p, "guide"))
    n, m = mech.n, mech.m
    normal = jax.jit(lambda q, qd, U: jm.normal_forces(mech, q, qd, U))
    for _ in range(8):
        q, qd, U = rng.uniform(0, 2 * np.pi, 1), rng.normal(scale=3.0, size=1), rng.normal(size=n)
        Qm = num(o["dep"](q[0])).ravel()
        Qdm = num(o["L"](*Qm)).ravel() * qd[0]
        margs = (*Qm, *Qdm)
        M, Phi_Q = num(o["M"](*margs)), num(o["Phi_Q"](*margs)).reshape(m, n)
        h = num(o["Nc"](*margs)) @ Qdm + num(o["NG"](*margs)).ravel()
        kkt = np.block([[M, Phi_Q.T], [Phi_Q, np.zeros((m, m))]])
        lam = np.linalg.solve(kkt, np.concatenate([U - h, -num(o["Phid_Qd"](*margs)).ravel()]))[n:]
        np.testing.assert_allclose(normal(q, qd, U), -lam[guide_rows], rtol=1e-12, atol=1e-12)
