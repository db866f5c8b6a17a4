"""Sine and cosine from elementwise arithmetic, so that XLA:CPU vectorises them.

XLA:CPU lowers ``jnp.sin``/``jnp.cos`` to one scalar library call per element; in
these models (a few dozen of them per right-hand side, batched over thousands of
samples) those calls dominate the step (``benchmarks/run.py``, "profile").  The
functions here are the same algorithm as fdlibm/musl — a Cody–Waite reduction by
``π/2`` in three parts and minimax polynomials on ``[−π/4, π/4]`` — written with
``jnp`` multiplies, adds and selects, which XLA fuses and vectorises.

Accuracy: within 1 ulp of the correctly rounded result in float64 for
``|x| ≤ 2²⁰·π/2 ≈ 1.6e6`` rad (tested against numpy's ``sin``/``cos``); beyond that the
absolute error grows like ``|x|·2⁻⁵³``, the same size as the rounding error of ``x`` itself.
float32 inputs use the Cephes single-precision constants (about 1 ulp for ``|x| ≤ 8192``).

Derivatives are defined with ``jax.custom_jvp`` (``sin' = cos``, ``cos' = −sin``), so that
the engine's nested ``jacfwd`` (mass matrix, Christoffel symbols) stays on this path.
Mechanism geometries use these in place of ``jnp.sin``/``jnp.cos``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

# fdlibm/musl __rem_pio2: π/2 = pio2_1 + pio2_2 + pio2_3 + pio2_3t, each of the first three with 33 bits
_PIO2_64 = (1.57079632673412561417e00, 6.07710050630396597660e-11, 2.02226624871116645580e-21,
            8.47842766036889956997e-32)
# fdlibm __kernel_sin / __kernel_cos minimax coefficients on [−π/4, π/4]
_S = (-1.66666666666666324348e-01, 8.33333333332248946124e-03, -1.98412698298579493134e-04,
      2.75573137070700676789e-06, -2.50507602534068634195e-08, 1.58969099521155010221e-10)
_C = (4.16666666666666019037e-02, -1.38888888888741095749e-03, 2.48015872894767294178e-05,
      -2.75573143513906633035e-07, 2.08757232129817482790e-09, -1.13596475577881948265e-11)
# Cephes sinf/cosf: π/2 in three parts exact in float32, and their polynomials
_PIO2_32 = (1.5703125, 4.837512969970703125e-4, 7.54978995489188216e-8)
_S32 = (-1.6666654611e-1, 8.3321608736e-3, -1.9515295891e-4)
_C32 = (4.166664568298827e-2, -1.388731625493765e-3, 2.443315711809948e-5)


def _reduce64(x):
    """``x = n·π/2 + (y0 + y1)`` with ``|y0| ≲ π/4``: fdlibm's three rounds, all taken (no branches)."""
    n = jnp.round(x * (2.0 / np.pi))
    p1, p2, p3, p3t = _PIO2_64
    r = x - n * p1  # exact: n·p1 has ≤ 53 bits for |n| < 2²⁰
    w = n * p2
    t = r
    r = t - w
    w = n * p3 - ((t - r) - w)  # next piece, less the rounding error of r = t − w
    t = r
    r = t - w
    w = n * p3t - ((t - r) - w)
    y0 = r - w
    y1 = (r - y0) - w
    return n, y0, y1


def _kernel_sin64(y0, y1):
    z = y0 * y0
    w = z * z
    r = _S[1] + z * (_S[2] + z * _S[3]) + z * w * (_S[4] + z * _S[5])
    v = z * y0
    return y0 - ((z * (0.5 * y1 - v * r) - y1) - v * _S[0])


def _kernel_cos64(y0, y1):
    z = y0 * y0
    w = z * z
    r = z * (_C[0] + z * (_C[1] + z * _C[2])) + w * w * (_C[3] + z * (_C[4] + z * _C[5]))
    hz = 0.5 * z
    w = 1.0 - hz
    return w + (((1.0 - w) - hz) + (z * r - y0 * y1))


def _kernels32(x):
    n = jnp.round(x * np.float32(2.0 / np.pi))
    y = ((x - n * np.float32(_PIO2_32[0])) - n * np.float32(_PIO2_32[1])) - n * np.float32(_PIO2_32[2])
    z = y * y
    s = ((np.float32(_S32[2]) * z + np.float32(_S32[1])) * z + np.float32(_S32[0])) * z * y + y
    c = ((np.float32(_C32[2]) * z + np.float32(_C32[1])) * z + np.float32(_C32[0])) * z * z - np.float32(0.5) * z + 1
    return n, s, c


def _sin_cos(x):
    """``(sin x, cos x)`` sharing one reduction."""
    x = jnp.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    if x.dtype == jnp.float64:
        n, y0, y1 = _reduce64(x)
        s, c = _kernel_sin64(y0, y1), _kernel_cos64(y0, y1)
    elif x.dtype == jnp.float32:
        n, s, c = _kernels32(x)
    else:  # float16 / bfloat16: no table of constants here; the library calls are cheap enough
        return jnp.sin(x), jnp.cos(x)
    quadrant = n - 4.0 * jnp.floor(0.25 * n)  # n mod 4 in {0, 1, 2, 3}
    swap = (quadrant == 1.0) | (quadrant == 3.0)
    sin = jnp.where(swap, c, s)
    cos = jnp.where(swap, s, c)
    sin = jnp.where(quadrant >= 2.0, -sin, sin)
    cos = jnp.where((quadrant == 1.0) | (quadrant == 2.0), -cos, cos)
    # inf/nan in, nan out (as jnp.sin) with no test of its own: the reduction's x − n·π/2 is inf − inf or NaN, so are
    # the polynomials, and every comparison with the NaN quadrant is false, so each select keeps a NaN
    return sin, cos


@jax.custom_jvp
def sin_cos(x):
    """``(sin x, cos x)`` from one argument reduction (vectorisable; each as :func:`sin` and :func:`cos`)."""
    return _sin_cos(x)


@sin_cos.defjvp
def _sin_cos_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    s, c = sin_cos(x)
    return (s, c), (c * t, -s * t)


@jax.custom_jvp
def sin(x):
    """``sin x`` (vectorisable on XLA:CPU; same values as ``jnp.sin`` to 1 ulp)."""
    return _sin_cos(x)[0]


@jax.custom_jvp
def cos(x):
    """``cos x`` (vectorisable on XLA:CPU; same values as ``jnp.cos`` to 1 ulp)."""
    return _sin_cos(x)[1]


@sin.defjvp
def _sin_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    return sin(x), cos(x) * t


@cos.defjvp
def _cos_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    return cos(x), -sin(x) * t


# fdlibm s_atan.c: atan on [0, 7/16) by one odd polynomial, elsewhere after a shift to one of four points
_ATAN_HI = (4.63647609000806093515e-01, 7.85398163397448278999e-01, 9.82793723247329054082e-01,
            1.57079632679489655800e00)
_ATAN_LO = (2.26987774529616870924e-17, 3.06161699786838301793e-17, 1.39033110312309984516e-17,
            6.12323399573676603587e-17)
_AT = (3.33333333333329318027e-01, -1.99999999998764832476e-01, 1.42857142725034663711e-01,
       -1.11111104054623557880e-01, 9.09088713343650656196e-02, -7.69187620504482999495e-02,
       6.66107313738753120669e-02, -5.83357013379057348645e-02, 4.97687799461593236017e-02,
       -3.65315727442169155270e-02, 1.62858201153657823623e-02)
_PI_LO = 1.2246467991473531772e-16  # π − fl(π)


def _select(conditions, choices, default):
    """``jnp.select`` as nested ``where`` (the first true condition wins): elementwise, so XLA fuses it
    (``jnp.select`` reduces over a stacked axis, which splits the fused loop and duplicates its inputs)."""
    out = default
    for c, x in zip(reversed(conditions), reversed(choices)):
        out = jnp.where(c, x, out)
    return out


def _atan_nonneg(a):
    """``atan(a)`` for ``a ≥ 0`` (fdlibm's reduction with selects instead of branches), float64."""
    k = jnp.where(a < 7 / 16, -1, jnp.where(a < 11 / 16, 0, jnp.where(a < 19 / 16, 1, jnp.where(a < 39 / 16, 2, 3))))
    num = _select([k == 0, k == 1, k == 2, k == 3], [2.0 * a - 1.0, a - 1.0, a - 1.5, -jnp.ones_like(a)], a)
    den = _select([k == 0, k == 1, k == 2, k == 3], [2.0 + a, a + 1.0, 1.0 + 1.5 * a, a], jnp.ones_like(a))
    x = num / den
    z = x * x
    w = z * z
    s1 = z * (_AT[0] + w * (_AT[2] + w * (_AT[4] + w * (_AT[6] + w * (_AT[8] + w * _AT[10])))))
    s2 = w * (_AT[1] + w * (_AT[3] + w * (_AT[5] + w * (_AT[7] + w * _AT[9]))))
    hi = _select([k == i for i in range(4)], list(_ATAN_HI), 0.0)
    lo = _select([k == i for i in range(4)], list(_ATAN_LO), 0.0)
    return jnp.where(k < 0, x - x * (s1 + s2), hi - ((x * (s1 + s2) - lo) - x))


def _atan2(y, x):
    y, x = jnp.broadcast_arrays(jnp.asarray(y), jnp.asarray(x))
    if y.dtype != jnp.float64:
        return jnp.arctan2(y, x)
    ay, ax = jnp.abs(y), jnp.abs(x)
    small, big = jnp.minimum(ay, ax), jnp.maximum(ay, ax)
    both_inf = jnp.isinf(ay) & jnp.isinf(ax)
    ratio = jnp.where(both_inf, 1.0, jnp.where(big == 0, 0.0, small / jnp.where(big == 0, 1.0, big)))
    t = _atan_nonneg(ratio)
    steep, left = ay > ax, jnp.signbit(x)
    pio2, pio2_lo = _ATAN_HI[3], _ATAN_LO[3]
    t = _select([steep & ~left, steep & left, left],  # π/2 − t, π/2 + t, π − t (hi + lo parts)
                   [pio2 - (t - pio2_lo), pio2 + (t + pio2_lo), np.pi - (t - _PI_LO)], t)
    t = jnp.where(jnp.isnan(x) | jnp.isnan(y), jnp.nan, t)
    return jnp.where(jnp.signbit(y), -t, t)


@jax.custom_jvp
def arctan2(y, x):
    """``atan2(y, x)`` (vectorisable on XLA:CPU; fdlibm's algorithm, within 2 ulp of ``jnp.arctan2`` in float64)."""
    return _atan2(y, x)


@arctan2.defjvp
def _arctan2_jvp(primals, tangents):
    (y, x), (ty, tx) = primals, tangents
    return arctan2(y, x), (x * ty - y * tx) / (x * x + y * y)


def _cosine_of_arcsin(x):
    return jnp.sqrt((1.0 - x) * (1.0 + x))


@jax.custom_jvp
def arcsin(x):
    """``asin x = atan2(x, √((1−x)(1+x)))`` (vectorisable; NaN for ``|x| > 1`` as ``jnp.arcsin``)."""
    return arctan2(x, _cosine_of_arcsin(x))


@arcsin.defjvp
def _arcsin_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    return arcsin(x), t / _cosine_of_arcsin(x)


@jax.custom_jvp
def arccos(x):
    """``acos x = atan2(√((1−x)(1+x)), x)`` (vectorisable; NaN for ``|x| > 1``)."""
    return arctan2(_cosine_of_arcsin(x), x)


@arccos.defjvp
def _arccos_jvp(primals, tangents):
    (x,), (t,) = primals, tangents
    return arccos(x), -t / _cosine_of_arcsin(x)
