"""Fixed-step integrators as pure functions: ``step(f, t, x, dt) -> x_next``.

``x`` is a pair ``(q, q̇)`` of arrays and ``f(t, q, q̇) -> q̈`` the (closed-loop) reduced
dynamics.  All are jit/vmap/grad-safe; the rollout over time is a ``lax.scan`` in
:mod:`jaxmech.simulate`.

Explicit:

* ``rk4``: classical fourth-order Runge–Kutta (default), global error ``O(dt⁴)``; ``rk4_scan`` the same
  with its stages in a ``lax.scan`` (compiles the right-hand side once; slower to run).
* ``euler``: explicit Euler, ``O(dt)``.
* ``semi_implicit_euler``: symplectic Euler (velocity first, then position), ``O(dt)``.
* ``heun``: Heun's second-order method (explicit trapezoid), ``O(dt²)``.

Linearly implicit, for stiff closed loops (the sliding surface's ``−L s1`` mode, the
boundary layer of ``sat`` and smoothed friction are fast, linear-looking modes).  Each
step takes the Jacobian ``J = ∂(q̇, q̈)/∂(q, q̇)`` of the first-order right-hand side once
(forward-mode AD, :func:`linearize`; for one degree of freedom a ``2×2`` matrix):

* ``ros2`` (2 stages, order 2), ``rodas3`` (4 stages, order 3), ``rodas4`` (6 stages,
  order 4): L-stable Rosenbrock methods (Hairer & Wanner, *Solving ODEs II*, §IV.7;
  coefficients in the form of Sandu et al., Atmos. Environ. 31, 1997).  Each stage solves
  ``(I/(γ dt) − J) k = …``, a ``k×k`` solve after eliminating the position block.
* ``exprb22``, ``exprb32``, ``exprb43``: exponential Rosenbrock methods of order 2, 3, 4
  (Hochbruck, Ostermann & Schweitzer, SIAM J. Numer. Anal. 47, 2009).  They integrate
  the linearisation ``u̇ = F_n + J (u − u_n) + F_t (t − t_n)`` exactly through the
  φ-functions of ``dt J`` (closed form for a ``2×2`` ``J``, :func:`phi_2x2`) and
  correct for the nonlinear remainder; exact on linear constant-coefficient problems.
* ``exprb43_sat``: ``exprb43`` with a step that crosses an edge of ``sat``'s boundary layer split
  at the edge and re-linearised there (:func:`exprb43_sat`), so that the layer's fast mode is
  never stepped over explicitly.

The stability function of each method is :data:`STABILITY` (``R(z)`` on ``ẏ = λ y``,
``z = λ dt``) and :func:`amplification` gives the one-step matrix of any of them on the
linearised second-order system, which :mod:`jaxmech.stability` checks against the flow.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _linalg, trig


_RK4_C = (0.0, 0.5, 0.5, 1.0)  # stage times; stage i starts from x + c_i dt k_{i-1}
_RK4_B = (1.0 / 6.0, 1.0 / 3.0, 1.0 / 3.0, 1.0 / 6.0)


def rk4(f, t, x, dt):
    """Classical RK4, its four stages written out (``f`` traced four times).

    Measured against :func:`rk4_scan` (slider-crank, B = 1,024, 2 host devices, the fused right-hand side
    of :mod:`jaxmech.simulate`): about 2× the throughput, because XLA then fuses the stages' bookkeeping
    into the right-hand side's kernels and runs no loop per stage.
    """
    q, v = x
    kq, kv = jnp.zeros_like(q), jnp.zeros_like(v)
    sq, sv = jnp.zeros_like(q), jnp.zeros_like(v)
    for c, b in zip(_RK4_C, _RK4_B):
        qs, vs = q + c * dt * kq, v + c * dt * kv
        a = f(t + c * dt, qs, vs)
        kq, kv, sq, sv = vs, a, sq + b * vs, sv + b * a
    return q + dt * sq, v + dt * sv


def rk4_scan(f, t, x, dt):
    """Classical RK4 with the four stages in a ``lax.scan``, so that ``f`` is traced and compiled once."""
    q, v = x
    dtype = q.dtype
    coeffs = (jnp.asarray(_RK4_C, dtype), jnp.asarray(_RK4_B, dtype))

    def stage(carry, cb):
        kq, kv, sq, sv = carry
        c, b = cb
        qs, vs = q + c * dt * kq, v + c * dt * kv
        a = f(t + c * dt, qs, vs)
        return (vs, a, sq + b * vs, sv + b * a), None

    zero = jnp.zeros_like(q)
    (_, _, sq, sv), _ = jax.lax.scan(stage, (zero, zero, zero, jnp.zeros_like(v)), coeffs)
    return q + dt * sq, v + dt * sv


def euler(f, t, x, dt):
    q, v = x
    return q + dt * v, v + dt * f(t, q, v)


def semi_implicit_euler(f, t, x, dt):
    q, v = x
    v_next = v + dt * f(t, q, v)
    return q + dt * v_next, v_next


def heun(f, t, x, dt):
    q, v = x
    a1 = f(t, q, v)
    qp, vp = q + dt * v, v + dt * a1
    a2 = f(t + dt, qp, vp)
    return q + 0.5 * dt * (v + vp), v + 0.5 * dt * (a1 + a2)


# ---------------------------------------------------------------------------------------
# The linearisation of the second-order right-hand side
# ---------------------------------------------------------------------------------------


class Linearization(NamedTuple):
    """``f`` and its partial derivatives at one point ``(t, q, q̇)``."""

    f: jax.Array  # q̈ = f(t, q, q̇), shape (k,)
    Fq: jax.Array  # ∂f/∂q, (k, k)
    Fv: jax.Array  # ∂f/∂q̇, (k, k)
    Ft: jax.Array  # ∂f/∂t, (k,)


def jacobian(f, t, q, v) -> Linearization:
    """``f(t, q, q̇)`` and its partial derivatives by forward-mode AD (``2k + 1`` tangents, one ``jacfwd``).

    The first-order right-hand side ``F(t, q, q̇) = (q̇, f)`` then has the Jacobian
    ``J = [[0, I], [Fq, Fv]]`` and ``∂F/∂t = (0, Ft)``.
    """
    k = q.shape[0]
    z = jnp.concatenate([jnp.asarray(t, q.dtype)[None], q, v])
    # the value apart from the jacfwd (not as its aux): fused, the two share every subexpression,
    # and the program is 4.4 right-hand sides of the toggle instead of 7.4 (XLA's flop estimate)
    f0 = f(t, q, v)
    D = jax.jacfwd(lambda z: f(z[0], z[1:1 + k], z[1 + k:]))(z)  # (k, 2k + 1)
    return Linearization(f0, D[:, 1:1 + k], D[:, 1 + k:], D[:, 0])


def state_jacobians(f, t, q, v) -> tuple[jax.Array, jax.Array]:
    """``(∂f/∂q, ∂f/∂q̇)`` of ``f(t, q, q̇)`` by forward-mode AD (``2k`` tangents), without ``f`` or ``∂f/∂t``:
    what a step check reads (fewer tangents than :func:`jacobian` and no primal evaluation of its own to trace)."""
    k = q.shape[0]
    D = jax.jacfwd(lambda x: f(t, x[:k], x[k:]))(jnp.concatenate([q, v]))  # (k, 2k)
    return D[:, :k], D[:, k:]


class RHS:
    """A right-hand side ``f(t, q, q̇)`` that carries its own ``linearize(t, q, q̇) -> Linearization``.

    The rollout passes one so that the Jacobian is evaluated from a fused program
    (:mod:`jaxmech._scalarize` of :func:`jacobian`: 3.7–4.9 right-hand sides for value and
    Jacobian of the paper's mechanisms, against about 10 for AD through the fused right-hand side).

    ``switch_argument(t, q, q̇)`` (optional): the argument ``σ/ε`` of the law's ``sat``, whose edges ``±1``
    are where the right-hand side has its kinks; ``piece(regime)`` (optional): the :class:`RHS` of the law held in
    one piece of ``sat`` (``regime`` −1, +1: saturated, 0: linear, :func:`jaxmech.control.held_sat`), smooth
    across the edges.  With both, :func:`exprb43_sat` splits a step at the layer's edge.
    """

    def __init__(self, f, linearize, switch_argument=None, piece=None):
        self.f = f
        self.linearize = linearize
        self.switch_argument = switch_argument
        self.piece = piece

    def __call__(self, t, q, v):
        return self.f(t, q, v)


def linearize(f, t, q, v) -> Linearization:
    """``f.linearize`` where ``f`` is an :class:`RHS`, else :func:`jacobian` (AD)."""
    own = getattr(f, "linearize", None)
    return own(t, q, v) if own is not None else jacobian(f, t, q, v)


def first_order_jacobian(lin: Linearization) -> jax.Array:
    """``J = [[0, I], [Fq, Fv]]``, shape ``(2k, 2k)``."""
    k = lin.Fq.shape[0]
    top = jnp.concatenate([jnp.zeros((k, k), lin.Fq.dtype), jnp.eye(k, dtype=lin.Fq.dtype)], axis=1)
    return jnp.concatenate([top, jnp.concatenate([lin.Fq, lin.Fv], axis=1)], axis=0)


# ---------------------------------------------------------------------------------------
# Rosenbrock methods
# ---------------------------------------------------------------------------------------


class RosenbrockTableau(NamedTuple):
    """``(I/(γh) − J) K_i = F(t + α_i h, y + Σ A_ij K_j) + Σ C_ij K_j / h + γ_i h F_t``;  ``y⁺ = y + Σ m_i K_i``."""

    gamma: float
    A: tuple  # strictly lower triangular, s×s
    C: tuple  # strictly lower triangular, s×s
    m: tuple
    alpha: tuple
    gammas: tuple


def _lower(s, rows):
    """Strictly lower-triangular ``s×s`` tuple from its rows below the diagonal."""
    out = [[0.0] * s for _ in range(s)]
    for i, row in enumerate(rows, start=1):
        out[i][: len(row)] = row
    return tuple(tuple(r) for r in out)


_G2 = 1.0 + 1.0 / math.sqrt(2.0)
ROS2 = RosenbrockTableau(
    gamma=_G2, A=_lower(2, [[1.0 / _G2]]), C=_lower(2, [[-2.0 / _G2]]),
    m=(1.5 / _G2, 0.5 / _G2), alpha=(0.0, 1.0), gammas=(_G2, -_G2),
)
RODAS3 = RosenbrockTableau(
    gamma=0.5, A=_lower(4, [[0.0], [2.0, 0.0], [2.0, 0.0, 1.0]]),
    C=_lower(4, [[4.0], [1.0, -1.0], [1.0, -1.0, -8.0 / 3.0]]),
    m=(2.0, 0.0, 1.0, 1.0), alpha=(0.0, 0.0, 1.0, 1.0), gammas=(0.5, 1.5, 0.0, 0.0),
)
_R4_A6 = (1.221224509226641, 6.019134481288629, 12.53708332932087, -0.6878860361058950)
RODAS4 = RosenbrockTableau(
    gamma=0.25,
    A=_lower(6, [[1.544], [0.9466785280815826, 0.2557011698983284],
                 [3.314825187068521, 2.896124015972201, 0.9986419139977817],
                 list(_R4_A6), list(_R4_A6) + [1.0]]),
    C=_lower(6, [[-5.6688], [-2.430093356833875, -0.2063599157091915],
                 [-0.1073529058151375, -9.594562251023355, -20.47028614809616],
                 [7.496443313967647, -10.24680431464352, -33.99990352819905, 11.70890893206160],
                 [8.083246795921522, -7.981132988064893, -31.52159432874371, 16.31930543123136, -6.058818238834054]]),
    m=_R4_A6 + (1.0, 1.0), alpha=(0.0, 0.386, 0.21, 0.63, 1.0, 1.0),
    gammas=(0.25, -0.1043, 0.1035, -0.0362, 0.0, 0.0),
)


def _rosenbrock(tab: RosenbrockTableau):
    s = len(tab.m)

    def step(f, t, x, dt):
        q, v = x
        dtype = q.dtype
        k = q.shape[0]
        lin = linearize(f, t, q, v)
        c = 1.0 / (tab.gamma * dt)
        B = c * jnp.eye(k, dtype=dtype) - lin.Fv
        # (I c − J) [Kq; Kv] = [r1; r2]  ⇔  (c B − Fq) Kq = r2 + B r1,  Kv = c Kq − r1
        S_inv = _linalg.inv(c * B - lin.Fq)

        def solve(r1, r2):
            kq = S_inv @ (r2 + B @ r1)
            return jnp.concatenate([kq, c * kq - r1])

        K0 = solve(v, lin.f + tab.gammas[0] * dt * lin.Ft)
        Ks = jnp.zeros((s, 2 * k), dtype).at[0].set(K0)

        # the later stages as a scan, so that f is compiled once (not s − 1 times)
        def stage(Ks, row):
            i, a_row, c_row, alpha, g = row
            Y = jnp.concatenate([q, v]) + a_row @ Ks
            a = f(t + alpha * dt, Y[:k], Y[k:])
            r = jnp.concatenate([Y[k:], a]) + (c_row @ Ks) / dt
            Ki = solve(r[:k], r[k:] + g * dt * lin.Ft)
            return jax.lax.dynamic_update_slice(Ks, Ki[None], (i, 0)), None

        rows = (jnp.arange(1, s), jnp.asarray(tab.A[1:], dtype), jnp.asarray(tab.C[1:], dtype),
                jnp.asarray(tab.alpha[1:], dtype), jnp.asarray(tab.gammas[1:], dtype))
        Ks, _ = jax.lax.scan(stage, Ks, rows)
        new = jnp.concatenate([q, v]) + jnp.asarray(tab.m, dtype) @ Ks
        return new[:k], new[k:]

    return step


def _rosenbrock_stability(tab: RosenbrockTableau):
    """``R(z)``: the method on ``ẏ = λ y`` (``z = λh``, ``y = 1``), ``(1/γ − z) K_i = z(1 + Σ A_ij K_j) + Σ C_ij K_j``."""

    def R(z):
        z = jnp.asarray(z, complex)
        K = []
        for i in range(len(tab.m)):
            rhs = z * (1.0 + sum(tab.A[i][j] * K[j] for j in range(i))) + sum(tab.C[i][j] * K[j] for j in range(i))
            K.append(rhs / (1.0 / tab.gamma - z))
        return 1.0 + sum(mi * ki for mi, ki in zip(tab.m, K))

    return R


ros2 = _rosenbrock(ROS2)
rodas3 = _rosenbrock(RODAS3)
rodas4 = _rosenbrock(RODAS4)


# ---------------------------------------------------------------------------------------
# φ-functions and exponential Rosenbrock methods
# ---------------------------------------------------------------------------------------

_SERIES_TERMS = 20


def phi_scalar(z, kmax: int) -> list:
    """``[φ_0(z), …, φ_kmax(z)]`` of real ``z``: ``φ_0 = e^z``, ``φ_{k+1}(z) = (φ_k(z) − 1/k!)/z``.

    A Taylor series inside ``|z| < 1`` (no cancellation), the recurrence outside; both branches
    are finite everywhere, so ``where`` keeps gradients finite.
    """
    return _phi_real(z, kmax)


def _phi_complex(x, y, kmax: int):
    """Real and imaginary parts of ``φ_0 … φ_kmax`` at ``z = x + i y``, in real arithmetic.

    Inside ``|z| < 1``: the Taylor series of ``φ_kmax`` (``Σ_j z^j/(j+kmax)!``), then downwards
    ``φ_k = z φ_{k+1} + 1/k!`` (no cancellation there); outside: upwards from ``e^z`` by
    ``φ_{k+1} = (φ_k − 1/k!)/z``.  (Complex dtypes would do, but XLA:CPU fuses and vectorises
    a batch of real arithmetic better.)
    """
    small = x * x + y * y < 1.0
    xs, ys = jnp.where(small, x, 0.0), jnp.where(small, y, 0.0)
    ar = jnp.zeros_like(xs) + 1.0 / math.factorial(_SERIES_TERMS + kmax)
    ai = jnp.zeros_like(xs)
    for j in range(_SERIES_TERMS - 1, -1, -1):
        ar, ai = ar * xs - ai * ys + 1.0 / math.factorial(j + kmax), ar * ys + ai * xs
    series_re, series_im = [ar], [ai]
    for k in range(kmax - 1, -1, -1):
        ar, ai = ar * xs - ai * ys + 1.0 / math.factorial(k), ar * ys + ai * xs
        series_re.insert(0, ar)
        series_im.insert(0, ai)
    xl, yl = jnp.where(small, 1.0, x), jnp.where(small, 0.0, y)
    inv_r2 = 1.0 / (xl * xl + yl * yl)
    ex = jnp.exp(xl)
    rec_re, rec_im = [ex * trig.cos(yl)], [ex * trig.sin(yl)]
    for k in range(kmax):
        a, b = rec_re[-1] - 1.0 / math.factorial(k), rec_im[-1]
        rec_re.append((a * xl + b * yl) * inv_r2)
        rec_im.append((b * xl - a * yl) * inv_r2)
    pick = lambda s, r: [jnp.where(small, si, ri) for si, ri in zip(s, r)]  # noqa: E731
    return pick(series_re, rec_re), pick(series_im, rec_im)


def _phi_real(x, kmax: int) -> list:
    """:func:`_phi_complex` for real ``x`` (half the arithmetic)."""
    small = jnp.abs(x) < 1.0
    xs = jnp.where(small, x, 0.0)
    a = jnp.zeros_like(xs) + 1.0 / math.factorial(_SERIES_TERMS + kmax)
    for j in range(_SERIES_TERMS - 1, -1, -1):
        a = a * xs + 1.0 / math.factorial(j + kmax)
    series = [a]
    for k in range(kmax - 1, -1, -1):
        a = a * xs + 1.0 / math.factorial(k)
        series.insert(0, a)
    xl = jnp.where(small, 1.0, x)
    inv = 1.0 / xl
    rec = [jnp.exp(xl)]
    for k in range(kmax):
        rec.append((rec[-1] - 1.0 / math.factorial(k)) * inv)
    return [jnp.where(small, s, r) for s, r in zip(series, rec)]


def _phi_derivative(phis_m, k: int, n: int):
    """``φ_k^{(n)}(m) = Σ_i C(n, i) (−1)^i (k−1+i)!/(k−1)! φ_{k+i}(m)`` (``k ≥ 1``; ``e^m`` for ``k = 0``)."""
    if k == 0:
        return phis_m[0]
    return sum(math.comb(n, i) * (-1) ** i * math.factorial(k - 1 + i) / math.factorial(k - 1) * phis_m[k + i]
               for i in range(n + 1))


_CONFLUENT = 1e-3


def phi_coefficients(m, d2, kmax: int) -> list:
    """``[(C_0, S_0), …, (C_kmax, S_kmax)]`` with ``φ_k(Z) = C_k I + S_k (Z − m I)`` for a ``2×2`` ``Z``
    of half-trace ``m`` and ``d² = m² − det Z`` (eigenvalues ``m ± d``).

    ``N = Z − m I`` has ``N² = d² I``, so every analytic ``φ`` gives ``φ(Z) = C I + S N`` with
    ``C = (φ(m+d) + φ(m−d))/2`` and ``S = (φ(m+d) − φ(m−d))/(2d)``; for a complex pair
    (``d = iω``) ``C = Re φ(m+iω)``, ``S = Im φ(m+iω)/ω``.  When ``|d| < 10⁻³ max(1, |m|)``
    the eigenvalues nearly coincide and ``C, S`` come from their Taylor series in ``d²``
    about ``m`` instead (relative error ``O(d⁴)``).  Real scalar arithmetic only.
    """
    m, d2 = jnp.asarray(m), jnp.asarray(d2)  # arrays: `~` of a Python bool is its bitwise complement
    confluent = jnp.abs(d2) < (_CONFLUENT * jnp.maximum(1.0, jnp.abs(m))) ** 2
    real = d2 > 0
    d = jnp.sqrt(jnp.where(confluent | ~real, 1.0, d2))
    w = jnp.sqrt(jnp.where(confluent | real, 1.0, -d2))
    plus, minus = phi_scalar(m + d, kmax), phi_scalar(m - d, kmax)
    cre, cim = _phi_complex(m, w, kmax)
    pm = phi_scalar(m, kmax + 4)
    out = []
    for k in range(kmax + 1):
        C_real, S_real = 0.5 * (plus[k] + minus[k]), (plus[k] - minus[k]) / (2.0 * d)
        C_cplx, S_cplx = cre[k], cim[k] / w
        C_ser = pm[k] + _phi_derivative(pm, k, 2) * d2 / 2.0 + _phi_derivative(pm, k, 4) * d2**2 / 24.0
        S_ser = _phi_derivative(pm, k, 1) + _phi_derivative(pm, k, 3) * d2 / 6.0
        out.append((jnp.where(confluent, C_ser, jnp.where(real, C_real, C_cplx)),
                    jnp.where(confluent, S_ser, jnp.where(real, S_real, S_cplx))))
    return out


def phi_2x2(Z, kmax: int) -> list:
    """``[φ_0(Z), …, φ_kmax(Z)]`` of a real ``2×2`` matrix in closed form (:func:`phi_coefficients`)."""
    m = 0.5 * (Z[0, 0] + Z[1, 1])
    N = Z - m * jnp.eye(2, dtype=Z.dtype)
    d2 = N[0, 0] ** 2 + N[0, 1] * N[1, 0]
    return [C * jnp.eye(2, dtype=Z.dtype) + S * N for C, S in phi_coefficients(m, d2, kmax)]


def phi_matrices(Z, kmax: int) -> list:
    """``[φ_0(Z), …, φ_kmax(Z)]`` of a square matrix: closed form for ``2×2``, else from one
    ``expm`` of the block matrix ``[[Z, I, 0, …], [0, 0, I, …], …]`` (its first block row)."""
    n = Z.shape[0]
    if n == 2:
        return phi_2x2(Z, kmax)
    p = kmax + 1
    big = jnp.zeros((n * p, n * p), Z.dtype).at[:n, :n].set(Z)
    for j in range(1, p):
        big = big.at[(j - 1) * n:j * n, j * n:(j + 1) * n].set(jnp.eye(n, dtype=Z.dtype))
    E = jax.scipy.linalg.expm(big)
    return [E[:n, j * n:(j + 1) * n] for j in range(p)]


def _exprb(order: int):
    """Exponential Rosenbrock method of the given order (2: exponential Rosenbrock–Euler, 3: exprb32, 4: exprb43).

    With ``J``, ``v = ∂F/∂t`` at ``(t_n, u_n)`` and the remainder ``D_i = F(t_n + c_i h, U_i) − F_n − J(U_i − u_n) − v c_i h``:

    * ``exprb22``: ``u⁺ = u + h φ1 F_n + h² φ2 v``;
    * ``exprb32``: ``U2 = u + h φ1 F_n + h² φ2 v``,  ``u⁺ = U2 + 2h φ3 D2``;
    * ``exprb43``: ``U2 = u + (h/2) φ1(hJ/2) F_n + (h/2)² φ2(hJ/2) v``,  ``U3 = u + h φ1 F_n + h² φ2 v + h φ1 D2``,
      ``u⁺ = u + h φ1 F_n + h² φ2 v + h (16 φ3 − 48 φ4) D2 + h (−2 φ3 + 12 φ4) D3``  (φ_k of ``hJ`` unless noted).

    Vectors of the first-order system are kept as pairs ``(position part, velocity part)``
    and, for one degree of freedom, ``φ_k(hJ)`` is applied through its two scalar coefficients
    (:func:`phi_coefficients`): no ``2×2`` array is assembled, which would make XLA:CPU
    re-evaluate the fused Jacobian once per matrix entry (measured 10–100× slower).
    """
    kmax = order

    def step_from(f, lin, t, x, dt):
        q, v = x
        k = q.shape[0]
        if k == 1:  # elementwise: a 1×1 dot becomes a reduce that XLA:CPU fuses badly
            Jmul = lambda a, b: (b, lin.Fq[:, 0] * a + lin.Fv[:, 0] * b)  # noqa: E731   J (a, b)
        else:
            Jmul = lambda a, b: (b, lin.Fq @ a + lin.Fv @ b)  # noqa: E731
        add = lambda *ps: (sum(p[0] for p in ps), sum(p[1] for p in ps))  # noqa: E731
        scale = lambda s, p: (s * p[0], s * p[1])  # noqa: E731

        if k == 1:
            def phis(h, kk):
                # h J has half-trace m = h Fv / 2 and determinant −h² Fq
                m = 0.5 * h * lin.Fv[0, 0]
                coef = phi_coefficients(m, m * m + h * h * lin.Fq[0, 0], kk)

                def apply(j, p):
                    C, S = coef[j]
                    Np = add(scale(h, Jmul(*p)), scale(-m, p))
                    return add(scale(C, p), scale(S, Np))
                return apply
        else:
            def phis(h, kk):
                P = phi_matrices(h * first_order_jacobian(lin), kk)

                def apply(j, p):
                    w = P[j] @ jnp.concatenate(p)
                    return w[:k], w[k:]
                return apply

        F0 = (v, lin.f)
        Ft = (jnp.zeros_like(lin.Ft), lin.Ft)
        full = phis(dt, kmax)
        lin_step = add(scale(dt, full(1, F0)), scale(dt**2, full(2, Ft)))

        def remainder(c, U):
            Uq, Uv = U
            JU = Jmul(Uq - q, Uv - v)
            return (Uv - v - JU[0], f(t + c * dt, Uq, Uv) - lin.f - JU[1] - c * dt * lin.Ft)

        if order == 2:
            inc = lin_step
        elif order == 3:
            inc = add(lin_step, scale(2.0 * dt, full(3, remainder(1.0, add((q, v), lin_step)))))
        else:
            half = phis(0.5 * dt, 2)
            w2 = add(scale(0.5 * dt, half(1, F0)), scale(0.25 * dt**2, half(2, Ft)))
            # U2 = u + w2,  U3 = u + w3 + h φ1 D2: the two stages as one scan compiles f once
            def stage(D_prev, row):
                c, wq, wv, first = row
                Uq, Uv = add((q, v), (wq, wv), scale(1.0 - first, scale(dt, full(1, D_prev))))
                D = remainder(c, (Uq, Uv))
                return D, D

            rows = (jnp.asarray([0.5, 1.0], q.dtype), jnp.stack([w2[0], lin_step[0]]), jnp.stack([w2[1], lin_step[1]]),
                    jnp.asarray([1.0, 0.0], q.dtype))
            _, (Dq, Dv) = jax.lax.scan(stage, (jnp.zeros_like(q), jnp.zeros_like(v)), rows)
            D2, D3 = (Dq[0], Dv[0]), (Dq[1], Dv[1])
            inc = add(lin_step, scale(dt, full(3, add(scale(16.0, D2), scale(-2.0, D3)))),
                      scale(dt, full(4, add(scale(-48.0, D2), scale(12.0, D3)))))
        return q + inc[0], v + inc[1]

    def step(f, t, x, dt):
        return step_from(f, linearize(f, t, *x), t, x, dt)

    step.from_linearization = step_from  # the step from a given linearisation at (t, x)
    return step


exprb22 = _exprb(2)
exprb32 = _exprb(3)
exprb43 = _exprb(4)


def _layer_regime(x):
    """``−1``, ``0`` or ``+1``: below, inside or above ``sat``'s boundary layer ``|x| < 1``."""
    return jnp.where(jnp.abs(x) < 1.0, jnp.zeros_like(x), jnp.sign(x))


MAX_EDGES = 4
"""Edges of ``sat``'s layer :func:`exprb43_sat` locates in one step (the last piece goes on from there)."""

EDGE_ITERATIONS = 6
"""Newton iterations that place a split at the layer's edge, each one partial step, its right-hand side and a ``jvp``
of ``σ/ε`` (from the piece's start, a step outside the bracket bisecting it)."""


def exprb43_sat(f, t, x, dt):
    """:func:`exprb43`, with a step that crosses an edge of ``sat``'s boundary layer split there.

    ``sat(σ/ε)`` makes the closed loop piecewise smooth: outside the layer the switching term is
    constant, inside it is a feedback ``−ᾱσ/ε`` whose mode is fast (1.35e6 1/s on the quick-return's
    paper move).  An exponential step is exact on the linearisation at its start, so a step that starts
    saturated and ends inside the layer treats the layer's mode explicitly: measured on the
    quick-return, plain ``exprb43`` jumps across the whole layer (σ/ε from +72 to −4 in one 10 µs step,
    where the closed loop settles at −0.99999) and then drifts back slowly, 2.8e-2 rad off at 1 ms.

    This step steps the law held in the piece of ``sat`` it starts in (:class:`RHS` ``piece``: saturated at
    ±1, or linear beyond the edges too), from that piece's linearisation at its start, so that no stage
    crosses the kink.  When ``σ/ε`` ends in another regime (below, inside, above the layer) than the piece
    started in, it finds the fraction ``u`` of the step where ``σ/ε`` reaches the edge crossed
    (:data:`EDGE_ITERATIONS` Newton iterations on ``u``, each a partial step of the piece from the same
    linearisation; the slope from ``d(σ/ε)/dt`` along the piece's vector field), steps there, linearises the
    piece entered and repeats with the rest of the step, for up to :data:`MAX_EDGES` edges (a run that flies
    through the layer in microseconds crosses two in one step).  ``f`` must be an :class:`RHS` with
    ``switch_argument`` and ``piece`` (the rollout of :func:`jaxmech.simulate` passes them for the ``sat``
    law); for any other ``f`` it is :func:`exprb43`.  Cost: the plain step and ``σ/ε`` at its end (and at its
    start); per edge crossed, the Newton iterations, one more linearisation and the rest of the step (a
    ``lax.while_loop`` entered only when the step crosses an edge: under ``vmap`` its body runs for every
    lane while any lane has one, and a step in which no lane crosses costs the plain step alone).  Forward
    mode differentiates it; reverse mode has no rule for the loop (:data:`FORWARD_ONLY`).
    """
    arg = getattr(f, "switch_argument", None)
    piece = getattr(f, "piece", None)
    if arg is None or piece is None:
        return exprb43(f, t, x, dt)
    step_from = exprb43.from_linearization
    q, v = x
    dtype = q.dtype

    def plain(ta, xa, h, lin, r_a, n):  # the piece's step over the rest, and whether it crosses an edge to place
        end = step_from(piece(r_a), lin, ta, xa, h)
        s_end = arg(ta + h, *end)
        r1 = _layer_regime(s_end)
        return end, s_end, r1, (r1 != r_a) & (n < MAX_EDGES)

    def cond(state):  # the plain step crossed an edge (the docstring: entered only then)
        return state[-1]

    def body(state):
        ta, xa, h, lin, r_a, n, _, s_end, r1, _ = state
        f_a = piece(r_a)
        edge = jnp.where(r_a != 0, r_a, r1)

        def distance_and_slope(tu, y, acc):  # σ/ε − edge, and h d(σ/ε)/dt along the piece's vector field
            s, ds = jax.jvp(arg, (tu, *y), (jnp.ones_like(tu), y[1], acc))
            return s - edge, h * ds

        def g(u):  # the piece's partial step of a fraction u of the rest, and the distance and slope there
            tu = ta + u * h
            y = step_from(f_a, lin, ta, xa, u * h)
            return (y, *distance_and_slope(tu, y, f_a(tu, *y)))

        def newton(_, c):  # safeguarded: a step outside the bracket [lo, hi] (a sign change of g) bisects it
            lo, hi, u, y, gu, dgu = c
            un = u - gu / jnp.where(dgu != 0, dgu, 1.0)
            # an iterate on an end of the bracket is kept: Newton converged there to rounding
            un = jnp.where((un >= lo) & (un <= hi) & (dgu != 0), un, 0.5 * (lo + hi))
            yn, gn, dgn = g(un)
            right = jnp.sign(gn) == jnp.sign(g_lo)  # the root is in [un, hi]
            return jnp.where(right, un, lo), jnp.where(right, hi, un), un, yn, gn, dgn

        # Newton on the fraction u ∈ [0, 1] from the piece's start (g at u = 0 and at the plain end are of
        # opposite signs); from the left it follows the layer's exponential approach to the edge
        g_lo, dg_lo = distance_and_slope(ta, xa, lin.f)
        zero, one = jnp.zeros((), dtype), jnp.ones((), dtype)
        _, _, u, ye, _, _ = jax.lax.fori_loop(0, EDGE_ITERATIONS, newton, (zero, one, zero, xa, g_lo, dg_lo))
        h1 = u * h
        te = ta + h1
        r_new = jnp.where(r_a != 0, 0.0, r1).astype(dtype)  # entering the layer, or leaving it through r1
        lin_e = piece(r_new).linearize(te, *ye)
        return (te, ye, h - h1, lin_e, r_new, n + 1, *plain(te, ye, h - h1, lin_e, r_new, n + 1))

    t = jnp.asarray(t, dtype)
    dt = jnp.asarray(dt, dtype)
    r0 = _layer_regime(arg(t, q, v))
    lin = piece(r0).linearize(t, q, v)
    n0 = jnp.zeros((), jnp.int32)
    init = (t, (q, v), dt, lin, r0, n0, *plain(t, (q, v), dt, lin, r0, n0))
    return jax.lax.while_loop(cond, body, init)[6]


# ---------------------------------------------------------------------------------------
# Registry, orders, costs and stability functions
# ---------------------------------------------------------------------------------------

INTEGRATORS = {"rk4": rk4, "rk4_scan": rk4_scan, "euler": euler, "semi_implicit_euler": semi_implicit_euler, "heun": heun,
               "ros2": ros2, "rodas3": rodas3, "rodas4": rodas4,
               "exprb22": exprb22, "exprb32": exprb32, "exprb43": exprb43, "exprb43_sat": exprb43_sat}
ORDER = {"rk4": 4, "rk4_scan": 4, "euler": 1, "semi_implicit_euler": 1, "heun": 2,
         "ros2": 2, "rodas3": 3, "rodas4": 4, "exprb22": 2, "exprb32": 3, "exprb43": 4, "exprb43_sat": 4}
EVALUATIONS = {"rk4": 4, "rk4_scan": 4, "euler": 1, "semi_implicit_euler": 1, "heun": 2,
               "ros2": 2, "rodas3": 4, "rodas4": 6, "exprb22": 1, "exprb32": 2, "exprb43": 3, "exprb43_sat": 3}
"""Evaluations of ``f`` per step; the linearly implicit methods take one Jacobian (``linearize``) on top
(``exprb43_sat``: and ``σ/ε`` twice; on a step that crosses the layer's edge, 4 more and a second Jacobian)."""
IMPLICIT = ("ros2", "rodas3", "rodas4", "exprb22", "exprb32", "exprb43", "exprb43_sat")
"""The methods that linearise ``f`` each step (and are stable for every decaying linear mode)."""
SPLIT_AT_LAYER = ("exprb43_sat",)
"""The methods that read ``σ/ε`` and the law held in each piece of ``sat`` from an :class:`RHS` (the rollout passes
them for ``sat``)."""

FORWARD_ONLY = SPLIT_AT_LAYER
"""The methods only forward mode differentiates: the edge search is a ``lax.while_loop``, which has no reverse-mode
rule (``jax.jvp`` goes through it, and through the Newton iterations that place an edge)."""

STABILITY = {
    "euler": lambda z: 1.0 + z,
    "heun": lambda z: 1.0 + z + z**2 / 2.0,
    "rk4": lambda z: 1.0 + z + z**2 / 2.0 + z**3 / 6.0 + z**4 / 24.0,
    "rk4_scan": lambda z: 1.0 + z + z**2 / 2.0 + z**3 / 6.0 + z**4 / 24.0,
    "ros2": _rosenbrock_stability(ROS2),
    "rodas3": _rosenbrock_stability(RODAS3),
    "rodas4": _rosenbrock_stability(RODAS4),
    "exprb22": jnp.exp, "exprb32": jnp.exp, "exprb43": jnp.exp, "exprb43_sat": jnp.exp,
}
"""``R(z)``, ``z = λ dt``: one step on ``ẏ = λ y`` multiplies ``y`` by ``R(z)``.  (Symplectic Euler is a
partitioned method with no scalar ``R``; :func:`amplification` covers it.)"""


def amplification(integrator: str, Fq, Fv, dt) -> jax.Array:
    """The one-step matrix of ``integrator`` on the linear system ``q̈ = Fq q + Fv q̇``, shape ``(2k, 2k)``.

    For every method with a stability function its eigenvalues are ``R(dt μ)``, ``μ`` the
    eigenvalues of ``J = [[0, I], [Fq, Fv]]``; it is exact for the partitioned ones too.
    """
    step = INTEGRATORS[integrator]
    k = Fq.shape[0]
    f = lambda t, q, v: Fq @ q + Fv @ v  # noqa: E731

    def one(u):
        qn, vn = step(f, jnp.zeros((), Fq.dtype), (u[:k], u[k:]), dt)
        return jnp.concatenate([qn, vn])

    return jax.vmap(one, out_axes=1)(jnp.eye(2 * k, dtype=Fq.dtype))
