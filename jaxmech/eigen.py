"""Eigenvalues of a small real matrix (4 × 4) in plain array arithmetic: no LAPACK call.

The step check inside a rollout needs the eigenvalues of the closed loop's ``J = [[0, I], [Fq, Fv]]``
(:mod:`jaxmech.stability`), ``4 × 4`` for two degrees of freedom.  ``jnp.linalg.eigvals`` lowers to
LAPACK's ``geev`` as an XLA custom call, and jaxlib's CPU kernel splits a batch of matrices into
tasks on XLA's intra-op thread pool and blocks until they finish.  When the program that calls it
already runs on a worker of that pool (XLA's CPU executor runs independent operations there) and
every worker does so at once (one program per host device, as many devices as cores: a sharded
Monte-Carlo chunk of the five-bar on 2 host devices), no worker is left to run the tasks and the
process waits forever (``tests/test_eigen.py`` starts such a run in a subprocess with a time limit).
Here the eigenvalues are the roots of the characteristic polynomial instead: elementwise arithmetic
that ``vmap`` batches like the rest of the rollout.

* :func:`charpoly4`: ``det(z I − M) = z⁴ + c3 z³ + c2 z² + c1 z + c0`` from the sums of principal
  minors (``c3 = −tr M``, ``c2 = Σ 2 × 2``, ``c1 = −Σ 3 × 3``, ``c0 = det M``).
* :func:`polynomial_roots`: the Aberth–Ehrlich simultaneous iteration on the polynomial scaled so
  that its roots have modulus at most about 2 (Fujiwara's bound), from points on a circle, until no
  root moves by more than :data:`TOLERANCE` (of the scale) or :data:`MAX_ITERATIONS`.  Simple roots
  converge cubically; a multiple root as far as its conditioning allows (a double root to about
  ``√ε`` of the scale, as with any backward-stable method).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

TOLERANCE = 1e-15
"""Stop when no root moved by more than this, relative to the polynomial's root scale."""
MAX_ITERATIONS = 200


def charpoly4(M) -> jax.Array:
    """``(c0, c1, c2, c3)`` of ``det(z I − M) = z⁴ + c3 z³ + c2 z² + c1 z + c0`` for a ``(4, 4)`` matrix."""
    if M.shape != (4, 4):
        raise ValueError(f"charpoly4 needs a (4, 4) matrix, got {M.shape}")
    m = [[M[i, j] for j in range(4)] for i in range(4)]

    def det2(r, c):
        return m[r[0]][c[0]] * m[r[1]][c[1]] - m[r[0]][c[1]] * m[r[1]][c[0]]

    def det3(r):
        a, b, c = r
        return (m[a][a] * det2((b, c), (b, c)) - m[a][b] * det2((b, c), (a, c)) + m[a][c] * det2((b, c), (a, b)))

    pairs = [(i, j) for i in range(4) for j in range(i + 1, 4)]
    trace = m[0][0] + m[1][1] + m[2][2] + m[3][3]
    e2 = sum(det2(p, p) for p in pairs)
    e3 = sum(det3(r) for r in ((0, 1, 2), (0, 1, 3), (0, 2, 3), (1, 2, 3)))
    # det by the Laplace expansion along the first two rows (products of complementary 2 × 2 minors)
    det = 0.0
    for c in pairs:
        rest = tuple(k for k in range(4) if k not in c)
        sign = (-1) ** (0 + 1 + c[0] + c[1])
        det = det + sign * det2((0, 1), c) * det2((2, 3), rest)
    return jnp.stack([det, -e3, e2, -trace])


@jax.custom_jvp
def polynomial_roots(coeffs) -> jax.Array:
    """The complex roots of the monic ``z^N + c_{N−1} z^{N−1} + … + c0``, ``coeffs = (c0, …, c_{N−1})`` (real).

    Differentiable in both modes: the derivative of a simple root is ``dz = −(Σ_k dc_k z^k) / p′(z)`` (the
    implicit function theorem, not the iteration); it is set to 0 at a multiple root, where it does not exist.
    """
    coeffs = jnp.asarray(coeffs)
    n = coeffs.shape[0]
    real = coeffs.dtype
    cdtype = jnp.result_type(real, jnp.complex64)
    # scale z = s w: every root has |z| <= 2 s (Fujiwara), the scaled coefficients are at most 1 in modulus
    powers = jnp.abs(coeffs) ** (1.0 / jnp.arange(n, 0, -1, dtype=real))
    s = jnp.max(powers)
    s = jnp.where(s > 0, s, 1.0)
    a = coeffs / s ** jnp.arange(n, 0, -1, dtype=real)  # c_k / s^(N−k)

    def horner(w):
        p, dp = jnp.ones_like(w), jnp.zeros_like(w)
        for c in a[::-1]:
            dp = dp * w + p
            p = p * w + c
        return p, dp

    angles = 2.0 * jnp.pi * jnp.arange(n, dtype=real) / n + 0.4
    radius = jnp.maximum(jnp.abs(a[0]) ** (1.0 / n), 0.5)
    w0 = (radius * (jnp.cos(angles) + 1j * jnp.sin(angles))).astype(cdtype)
    off = ~jnp.eye(n, dtype=bool)

    def step(state):
        w, _, it = state
        p, dp = horner(w)
        diff = w[:, None] - w[None, :]
        inv = jnp.where(off, 1.0 / jnp.where(off, diff, 1.0), 0.0)
        denom = dp - p * jnp.sum(inv, axis=1)
        delta = jnp.where(denom != 0, p / jnp.where(denom != 0, denom, 1.0), 0.0)
        delta = jnp.where(jnp.isfinite(delta), delta, 0.0)
        return w - delta, jnp.max(jnp.abs(delta)), it + 1

    def going(state):
        _, moved, it = state
        return (moved > TOLERANCE) & (it < MAX_ITERATIONS)

    w, _, _ = jax.lax.while_loop(going, step, (w0, jnp.asarray(jnp.inf, real), jnp.asarray(0, jnp.int32)))
    return s * w


@polynomial_roots.defjvp
def _polynomial_roots_jvp(primals, tangents):
    (coeffs,), (dcoeffs,) = primals, tangents
    z = polynomial_roots(coeffs)
    n = coeffs.shape[0]
    powers = z[:, None] ** jnp.arange(n)  # z_i^k, k = 0 … N−1
    slope = n * z ** (n - 1) + powers[:, : n - 1] @ (jnp.arange(1, n) * coeffs[1:])  # p′(z_i)
    scale = jnp.max(jnp.abs(z))
    simple = jnp.abs(slope) > 1e-12 * jnp.maximum(scale, 1e-300) ** (n - 1)
    dz = -(powers @ dcoeffs.astype(z.dtype)) / jnp.where(simple, slope, 1.0)
    return z, jnp.where(simple, dz, 0.0)


def eigvals4(M):
    """Real and imaginary parts of the eigenvalues of a real ``(4, 4)`` matrix, each shape ``(4,)``."""
    z = polynomial_roots(charpoly4(M))
    return jnp.real(z), jnp.imag(z)
