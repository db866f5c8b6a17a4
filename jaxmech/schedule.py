"""Smooth schedules: a gain as a function of a coordinate (the crank angle), and spline shapes over time.

A :class:`Schedule` is a uniform cubic B-spline ``g(x) = Σ_k c_k B((x − x_lo)/h − k + 1)``,
``k = 0 … n−1``, over the domain ``[x_lo, x_hi]`` with ``h = (x_hi − x_lo)/(n − 3)`` (so
``n`` coefficients, ``n ≥ 4``; the first and last centre lie one spacing outside the domain),
``B`` the cardinal cubic B-spline

    B(u) = ((2 − |u|)₊³ − 4 (1 − |u|)₊³) / 6.

Outside the domain the argument is clamped: the schedule holds its end values and its
derivative is zero there.  Properties that the tuning relies on:

* partition of unity and ``B ≥ 0``: ``g(x)`` lies between the smallest and largest
  coefficient, so bounds on the coefficients are bounds on the gain everywhere, and equal
  coefficients give a constant gain (:func:`constant`);
* ``g`` is twice continuously differentiable in ``x`` inside the domain and linear in the
  coefficients, so its exact gradient is smooth;
* it is evaluated as the cubic of the interval ``x`` lies in, picked by comparisons with the
  knots and selects (:func:`spline`): no gather at a traced index, so :mod:`jaxmech._scalarize`
  unrolls and fuses it.

A gain of :class:`jaxmech.Gains` may be a :class:`Schedule` over an independent coordinate
``q[coordinate]`` (see :func:`value_and_rate`); :func:`jaxmech.control.control` then evaluates
it at the measured state.  :func:`spline` (value and two derivatives of the same spline) also
shapes the ``"spline"`` reference of :mod:`jaxmech.reference`.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

MIN_COEFFICIENTS = 4


def _interval_cubics(c):
    """``(a0, a1, a2, a3)``, each of shape ``(..., n − 3)``: on the unit interval ``[j, j + 1)`` of ``u`` the spline is
    ``a0 + a1 t + a2 t² + a3 t³`` in ``t = u − j``, from the four coefficients ``c_j … c_{j+3}`` whose basis
    functions are nonzero there (the uniform cubic B-spline's matrix form)."""
    n = c.shape[-1]
    p0, p1, p2, p3 = (c[..., k:n - 3 + k] for k in range(4))
    return ((p0 + 4.0 * p1 + p2) / 6.0, (p2 - p0) / 2.0, (p0 - 2.0 * p1 + p2) / 2.0,
            (p3 - p0 + 3.0 * (p1 - p2)) / 6.0)


def spline(coefficients, lo, hi, x):
    """``(g(x), g'(x), g''(x))`` of the uniform cubic B-spline with ``coefficients`` over ``[lo, hi]``.

    ``lo < hi`` are Python numbers or arrays; ``x`` is a scalar.  The derivatives are zero
    outside the domain (the spline is held there).  They are exact everywhere; so is automatic
    differentiation of ``g`` and ``g'`` in ``x``, at a knot too, and of ``g''`` (whose slope jumps at a knot) it
    gives the right-sided value there.

    Evaluated as the cubic of the interval ``x`` lies in, whose four polynomial coefficients are picked by ``n − 4``
    comparisons of ``u = (x − lo)/h`` with the interior knots and selects (no gather at a traced index, so
    :mod:`jaxmech._scalarize` unrolls and fuses it): a knot belongs to the interval on its right, so the derivatives
    of all three outputs, in ``x`` and in whatever places the knots (a spline move's duration), are that interval's,
    the right-sided ones.  Written with ``|u|``, ``max`` and ``sign`` instead, automatic differentiation took the
    derivative of ``|u|`` at 0 as +1, of a ``max`` at a tie as 1/2 and of ``sign`` as 0: at a knot on the step grid
    the duration derivative of ``q̇_d`` came out 13× too large (``tests/test_schedule.py``).  A sum over all ``n``
    basis functions, each a select among its four pieces, gives the same values but took 8 comparisons and 4
    ``and``s per basis function: in a checkpointed reverse pass each predicate became its own XLA:CPU kernel
    (``docs/performance.md``).
    """
    c = jnp.asarray(coefficients)
    n = c.shape[-1]
    if n < MIN_COEFFICIENTS:
        raise ValueError(f"a cubic B-spline needs at least {MIN_COEFFICIENTS} coefficients, got {n}")
    h = (hi - lo) / (n - 3)
    xc = jnp.clip(x, lo, hi)
    inside = jnp.asarray((x > lo) & (x < hi), c.dtype)
    u = (xc - lo) / h
    cubics = _interval_cubics(c)
    left = jnp.zeros_like(u)
    a0, a1, a2, a3 = (a[..., 0] for a in cubics)
    for j in range(1, n - 3):  # u = n − 3, the right end, stays in the last interval
        right = u >= j
        left = jnp.where(right, float(j), left)
        a0, a1, a2, a3 = (jnp.where(right, a[..., j], b) for a, b in zip(cubics, (a0, a1, a2, a3)))
    t = u - left
    value = ((a3 * t + a2) * t + a1) * t + a0
    first = (3.0 * a3 * t + 2.0 * a2) * t + a1
    second = 6.0 * a3 * t + 2.0 * a2
    return value, first * inside / h, second * inside / (h * h)


@partial(jax.tree_util.register_dataclass, data_fields=["values"], meta_fields=["lo", "hi", "coordinate"])
@dataclass(frozen=True)
class Schedule:
    """A gain scheduled over ``q[coordinate]`` as a cubic B-spline (see the module docstring).

    Attributes:
        values: the ``n ≥ 4`` B-spline coefficients (in the gain's units).
        lo, hi: the domain of the independent coordinate [rad], ``lo < hi`` (static).
        coordinate: index of the independent coordinate it is scheduled on (static).
    """

    values: jax.Array
    lo: float
    hi: float
    coordinate: int = 0

    def __post_init__(self):
        if not (np.isfinite(self.lo) and np.isfinite(self.hi) and self.lo < self.hi):
            raise ValueError(f"schedule domain ({self.lo}, {self.hi}): need finite lo < hi")
        # JAX rebuilds pytrees with placeholder leaves (tracers, None, symbolic zeros): check real arrays only
        concrete = isinstance(self.values, (np.ndarray, jax.Array)) and not isinstance(self.values, jax.core.Tracer)
        shape = np.shape(self.values) if concrete else None
        if concrete and (len(shape) < 1 or shape[-1] < MIN_COEFFICIENTS):  # leading axes: a batch of schedules
            raise ValueError(f"schedule values must be a vector of at least {MIN_COEFFICIENTS} coefficients, got shape {shape}")

    def __call__(self, x):
        """The gain at ``x`` (a scalar value of the coordinate)."""
        return spline(self.values, self.lo, self.hi, x)[0]


def constant(value, n: int, lo: float, hi: float, coordinate: int = 0) -> Schedule:
    """A schedule equal to ``value`` everywhere (``n`` equal coefficients)."""
    return Schedule(jnp.full((n,), value, dtype=jnp.result_type(float)), float(min(lo, hi)), float(max(lo, hi)), coordinate)


def is_schedule(gain) -> bool:
    return isinstance(gain, Schedule)


def value_and_rate(gain, q, qd):
    """``(g, ġ)`` of a gain at the state ``(q, q̇)``: a constant gives ``(gain, None)``.

    For a :class:`Schedule` ``g = g(q_i)`` and ``ġ = g'(q_i) q̇_i`` with ``i = coordinate``.
    """
    if not is_schedule(gain):
        return gain, None
    value, slope, _ = spline(gain.values, gain.lo, gain.hi, q[gain.coordinate])
    return value, slope * qd[gain.coordinate]


def value_at(gain, q):
    """The gain's value at ``q`` (a constant is returned as it is)."""
    return gain(q[gain.coordinate]) if is_schedule(gain) else gain


def coefficients(gain) -> np.ndarray:
    """The numbers that bound a gain: a schedule's coefficients, or the constant itself."""
    return np.asarray(gain.values if is_schedule(gain) else gain, dtype=float)
