"""The vectorisable trigonometric functions of jaxmech.trig against numpy's libm, to the ulp."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxmech import trig


def ulps(got, want):
    """Largest error of ``got`` in units of the float64 spacing at ``want`` (``want`` may be a long double)."""
    got, want = np.asarray(got), np.asarray(want)
    return np.max(np.abs(got.astype(want.dtype) - want) / np.spacing(np.abs(want).astype(np.float64)))


def exact(f, *args):
    """``f`` in long double where it has more bits than float64 (x86: 64), else in float64.

    numpy's float64 ``arcsin`` is itself up to ~2.4 ulp off in numpy 1.26 (0.8 ulp in 2.x),
    so the inverse functions are measured against the long-double libm instead.
    """
    dtype = np.longdouble if np.finfo(np.longdouble).nmant > np.finfo(np.float64).nmant else np.float64
    return f(*(np.asarray(a, dtype) for a in args))


@pytest.mark.parametrize("scale", [1.0, 10.0, 1e3, 1e5, 1.6e6])
def test_sin_cos_within_one_ulp(rng, scale):
    x = rng.uniform(-scale, scale, 100_000)
    assert ulps(jax.jit(trig.sin)(x), np.sin(x)) <= 1
    assert ulps(jax.jit(trig.cos)(x), np.cos(x)) <= 1


def test_sin_cos_near_multiples_of_half_pi():
    k = np.arange(-2000, 2001)
    x = np.concatenate([k * (np.pi / 2), np.nextafter(k * (np.pi / 2), np.inf), np.nextafter(k * (np.pi / 2), -np.inf)])
    assert np.max(np.abs(np.asarray(trig.sin(x)) - np.sin(x))) <= 2.3e-16
    assert np.max(np.abs(np.asarray(trig.cos(x)) - np.cos(x))) <= 2.3e-16


def test_huge_arguments_stay_backward_stable(rng):
    x = rng.uniform(-1e12, 1e12, 10_000)
    # the absolute error is of the size of the rounding of x itself
    assert np.max(np.abs(np.asarray(trig.sin(x)) - np.sin(x)) / np.spacing(x)) < 4


def test_float32(rng):
    x = rng.uniform(-8000, 8000, 100_000).astype(np.float32)
    assert np.asarray(trig.sin(x)).dtype == np.float32
    assert np.max(np.abs(np.asarray(trig.sin(x)) - np.sin(x.astype(float)))) < 2e-7
    assert np.max(np.abs(np.asarray(trig.cos(x)) - np.cos(x.astype(float)))) < 2e-7


def test_inverse_functions_within_two_ulp(rng):
    y = rng.standard_normal(100_000) * 10.0 ** rng.uniform(-5, 5, 100_000)
    x = rng.standard_normal(100_000) * 10.0 ** rng.uniform(-5, 5, 100_000)
    assert ulps(jax.jit(trig.arctan2)(y, x), exact(np.arctan2, y, x)) <= 2
    u = rng.uniform(-1, 1, 100_000)
    assert ulps(jax.jit(trig.arcsin)(u), exact(np.arcsin, u)) <= 2
    assert ulps(jax.jit(trig.arccos)(u), exact(np.arccos, u)) <= 2


def test_special_values_match_numpy():
    special = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 1.0, -1.0, 1e-300])
    Y, X = (a.ravel() for a in np.meshgrid(special, special))
    np.testing.assert_array_equal(np.asarray(trig.arctan2(Y, X)), np.arctan2(Y, X))
    for f, ref in ((trig.sin, np.sin), (trig.cos, np.cos), (trig.arcsin, np.arcsin), (trig.arccos, np.arccos)):
        with np.errstate(invalid="ignore"):
            want = ref(np.array([np.inf, -np.inf, np.nan, 0.0, 1.0, -1.0, 1.5]))
        got = np.asarray(f(jnp.array([np.inf, -np.inf, np.nan, 0.0, 1.0, -1.0, 1.5])))
        np.testing.assert_array_equal(got, want)


def test_derivatives_are_the_closed_forms():
    x = jnp.linspace(-0.9, 0.9, 7)
    d = jax.vmap(jax.grad(trig.sin))(x)
    np.testing.assert_allclose(d, np.cos(x), rtol=0, atol=2e-16)
    np.testing.assert_allclose(jax.vmap(jax.grad(jax.grad(trig.cos)))(x), -np.cos(x), rtol=0, atol=3e-16)
    np.testing.assert_allclose(jax.vmap(jax.grad(trig.arcsin))(x), 1 / np.sqrt(1 - x**2), rtol=1e-15)
    np.testing.assert_allclose(jax.vmap(jax.grad(trig.arccos))(x), -1 / np.sqrt(1 - x**2), rtol=1e-15)
    gy, gx = jax.grad(trig.arctan2, argnums=(0, 1))(0.3, -2.0)
    np.testing.assert_allclose([gy, gx], [-2.0 / 4.09, -0.3 / 4.09], rtol=1e-15)
