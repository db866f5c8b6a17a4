"""Closed-form linear algebra for the tiny systems of planar mechanisms (n ≤ 3).

XLA:CPU lowers ``jnp.linalg.solve``/``det`` to LAPACK calls that cost as much per 2×2
system as evaluating a whole mass matrix; under ``vmap`` that dominates a step.  These
explicit formulas (Cramer's rule) are exact to round-off for well-conditioned systems
and fall back to ``jnp.linalg`` above 3×3.
"""

from __future__ import annotations

import jax.numpy as jnp


def det(A):
    """Determinant of a square matrix (closed form up to 3×3)."""
    n = A.shape[-1]
    if n == 1:
        return A[..., 0, 0]
    if n == 2:
        return A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]
    if n == 3:
        return (A[..., 0, 0] * (A[..., 1, 1] * A[..., 2, 2] - A[..., 1, 2] * A[..., 2, 1])
                - A[..., 0, 1] * (A[..., 1, 0] * A[..., 2, 2] - A[..., 1, 2] * A[..., 2, 0])
                + A[..., 0, 2] * (A[..., 1, 0] * A[..., 2, 1] - A[..., 1, 1] * A[..., 2, 0]))
    return jnp.linalg.det(A)


def inv(A):
    """Inverse of a square matrix (adjugate / determinant up to 3×3)."""
    n = A.shape[-1]
    if n == 1:
        return 1.0 / A
    if n == 2:
        adj = jnp.array([[A[1, 1], -A[0, 1]], [-A[1, 0], A[0, 0]]])
        return adj / det(A)
    if n == 3:
        cof = jnp.array([[A[(i + 1) % 3, (j + 1) % 3] * A[(i + 2) % 3, (j + 2) % 3]
                          - A[(i + 1) % 3, (j + 2) % 3] * A[(i + 2) % 3, (j + 1) % 3] for i in range(3)] for j in range(3)])
        return cof / det(A)
    return jnp.linalg.inv(A)


def solve(A, b):
    """``A⁻¹ b`` for a vector or matrix right-hand side."""
    if A.shape[-1] > 3:
        return jnp.linalg.solve(A, b)
    return inv(A) @ b
