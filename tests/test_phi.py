"""φ-functions of the exponential integrators against scipy's ``expm`` of the augmented block matrix.

``expm([[Z, I, 0, …], [0, 0, I, …], …, [0, …, 0]])`` holds ``φ_0(Z) … φ_p(Z)`` in its first block row (Sidje,
*ACM TOMS* 24, 1998): an independent reference for :func:`jaxmech.integrators.phi_coefficients`, the closed form
for a ``2×2`` ``Z`` that every one-degree-of-freedom exponential step uses, on eigenvalues real, complex, double,
nearly double, far apart (stiff) and unstable.
"""

import jax
import numpy as np
import pytest
import scipy.linalg

from jaxmech import integrators

KMAX = 4
CASES = [(-2.0e2, -1.35e3), (-5.0, -0.3), (-0.25, -1.0), (-0.2500001, -1.0), (-4e4, -450.0), (1e-3, 2e-3),
         (3.0, 1.0), (-900.0, -1.0), (0.5, 0.0), (-1e-6, -2e-3)]
"""``(Fq, Fv)`` of ``Z = [[0, 1], [Fq, Fv]]`` (``h J`` of one degree of freedom)."""


def _reference(Z, kmax):
    n = Z.shape[0]
    big = np.zeros((n * (kmax + 1), n * (kmax + 1)))
    big[:n, :n] = Z
    for j in range(1, kmax + 1):
        big[(j - 1) * n:j * n, j * n:(j + 1) * n] = np.eye(n)
    E = scipy.linalg.expm(big)
    return [E[:n, j * n:(j + 1) * n] for j in range(kmax + 1)]


@pytest.mark.parametrize("fq, fv", CASES)
def test_phi_coefficients_match_the_block_exponential(fq, fv):
    Z = np.array([[0.0, 1.0], [fq, fv]])
    m = 0.5 * fv  # half-trace; d² = m² − det Z
    coef = jax.jit(lambda m, d2: integrators.phi_coefficients(m, d2, KMAX))(m, m * m + fq)
    N = Z - m * np.eye(2)
    # measured: 4.0e-14 relative at most (the unstable pair; 2.7e-14 the stiffest)
    for k, ((C, S), want) in enumerate(zip(coef, _reference(Z, KMAX))):
        got = float(C) * np.eye(2) + float(S) * N
        assert np.abs(got - want).max() <= 1e-13 * np.abs(want).max(), (k, got, want)


def test_phi_coefficients_of_python_numbers_are_those_of_arrays():
    """Called eagerly with Python floats (where ``~`` of a bool is its bitwise complement) it gives what it gives
    under ``jit``, on a real pair, a complex pair and a double eigenvalue."""
    for fq, fv in ((-2.0e2, -1.35e3), (-5.0, -0.3), (-0.25, -1.0)):
        m = 0.5 * fv
        eager = integrators.phi_coefficients(m, m * m + fq, KMAX)
        traced = jax.jit(lambda m, d2: integrators.phi_coefficients(m, d2, KMAX))(m, m * m + fq)
        np.testing.assert_allclose(np.asarray(eager), np.asarray(traced), rtol=1e-15, atol=0)
