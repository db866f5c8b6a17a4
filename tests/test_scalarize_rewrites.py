"""The scaliser's exact rewrites: trigonometric identities, signs, reciprocals, finiteness tests.

Each is checked against the function as written (jnp, XLA's own sin/cos/asin/...) on ordinary and
edge inputs (outside the inverse functions' domains, NaN, ±inf, atan2 at the origin), including
that the rewritten program no longer computes what the identity avoids.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmech._scalarize import native_transcendentals, scalarize

EDGE = [0.3, -0.7, 1.0, -1.0, 1.5, -2.0, 0.0, -0.0, np.nan, np.inf, -np.inf]


def _agree(f, *args, rtol=4e-16, atol=4e-16):
    got = np.asarray(jax.jit(scalarize(f))(*args))
    want = np.asarray(f(*args))
    np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
    np.testing.assert_allclose(got[~np.isnan(want)], want[~np.isnan(want)], rtol=rtol, atol=atol)


@pytest.mark.parametrize("u", EDGE)
def test_sine_and_cosine_of_inverse_functions(u):
    _agree(lambda x: jnp.stack([jnp.sin(jnp.arcsin(x)), jnp.cos(jnp.arcsin(x)),
                                jnp.sin(jnp.arccos(x)), jnp.cos(jnp.arccos(x))]), u)


@pytest.mark.parametrize("y", [0.3, -2.0, 0.0, -0.0, np.nan, 1e-300])
@pytest.mark.parametrize("w", [0.7, -0.4, 0.0, -0.0, np.nan, 1e-300])
def test_sine_and_cosine_of_atan2(y, w):
    # at y = w = 0 atan2 is ±0 or ±π: cos is ±1 and sin is ±0 (or sin(±π) = ±1.2e-16, within atol)
    _agree(lambda a, b: jnp.stack([jnp.sin(jnp.arctan2(a, b)), jnp.cos(jnp.arctan2(a, b))]), y, w, atol=2e-16)


@pytest.mark.parametrize("x", [0.3, 4.712, -5.76, 1e3])
def test_addition_theorems_and_negation(x):
    """Against long double: the identities evaluate sin(a ± b) of the exact sum, the function as written of its
    rounding (at x = 1e3 that alone is 1e-13), so the reference is the exact sum's value."""
    phi = 1.1
    b1, b2, b3 = (float(np.asarray(jnp.arccos(0.2))), float(np.asarray(jnp.arcsin(0.4))),
                  float(np.asarray(jnp.arcsin(x / 2e3))))
    f = lambda a: jnp.stack([jnp.sin(a + jnp.arccos(0.2)), jnp.cos(a - jnp.arcsin(0.4)),  # noqa: E731
                             jnp.sin(-jnp.arcsin(a / 2e3)), jnp.cos(a + phi), jnp.sin(a) * jnp.cos(a)])
    got = np.asarray(jax.jit(scalarize(f))(x))
    X, ld = np.longdouble(x), np.longdouble
    want = np.array([np.sin(X + ld(b1)), np.cos(X - ld(b2)), -np.sin(ld(b3)), np.cos(X + ld(phi)), np.sin(X) * np.cos(X)],
                    dtype=np.longdouble)
    np.testing.assert_allclose(got.astype(np.longdouble), want, rtol=0, atol=1e-15)


@pytest.mark.parametrize("u", EDGE)
def test_finiteness_of_inverse_functions_by_their_arguments(u):
    f = lambda x, y: jnp.stack([jnp.isfinite(jnp.arcsin(x)), jnp.isfinite(jnp.arccos(y)),  # noqa: E731
                                jnp.isfinite(jnp.arctan2(x, y)), jnp.isfinite(jnp.arcsin(x) + 1.0)])
    for v in EDGE:
        np.testing.assert_array_equal(np.asarray(scalarize(f)(u, v)), np.asarray(f(u, v)))


def test_signs_and_reciprocals_are_exact_or_within_an_ulp():
    f = lambda a, b: jnp.stack([(-a) * (-b), a + (-b), a - (-b), -(-a), -1.0 * b, (-a) / (-b), a / b, b / 12.0])  # noqa: E731
    for a, b in [(0.3, 1.7), (-2.5, 1e-3), (1e200, 3.0), (0.0, -0.0)]:
        a, b = jnp.asarray(a), jnp.asarray(b)
        got, want = np.asarray(scalarize(f)(a, b)), np.asarray(f(a, b))
        np.testing.assert_array_equal(got[:6], want[:6])  # sign folds: bit for bit
        np.testing.assert_allclose(got[6:], want[6:], rtol=2.3e-16)  # x/y as x·(1/y): one more rounding


def test_what_the_rewrites_remove():
    """sin/cos of an asin need no polynomial and no asin; finiteness of an atan2 needs no atan2."""
    def f(u, y, w):
        phi = jnp.arcsin(u)
        return jnp.sin(phi) * jnp.cos(phi) + jnp.isfinite(jnp.arctan2(y, w))

    with native_transcendentals():
        hlo = jax.jit(scalarize(f)).lower(0.3, 1.0, 2.0).compile().as_text()
    assert "atan2" not in hlo and "sine" not in hlo and "cosine" not in hlo
    np.testing.assert_allclose(scalarize(f)(0.3, 1.0, 2.0), f(0.3, 1.0, 2.0), rtol=1e-15)


def test_one_reduction_per_angle():
    """sin x and cos x (and their derivatives' cos x, −sin x) share one argument reduction."""
    def f(x):
        return jnp.sin(x) * 2.0 + jnp.cos(x) + jax.grad(lambda z: jnp.sin(z) * jnp.cos(z))(x)

    hlo = jax.jit(jax.vmap(scalarize(f))).lower(jnp.ones(64)).compile().as_text()
    assert hlo.count("round-nearest-even") == 1
    x = jnp.linspace(-7.0, 7.0, 64)
    np.testing.assert_allclose(jax.vmap(scalarize(f))(x), jax.vmap(f)(x), rtol=1e-15, atol=1e-15)
