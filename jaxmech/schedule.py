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
* it is evaluated as a sum over *all* basis functions, elementwise (comparisons, selects,
  products): no gather at a traced index, so :mod:`jaxmech._scalarize` unrolls and fuses it.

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


def basis(u):
    """``(B(u), B'(u), B''(u))`` of the cardinal cubic B-spline (support ``|u| < 2``).

    Each unit piece is its own cubic in ``u``, a knot ``u = i`` belonging to the piece on its right, so that
    the derivatives of these three in ``u`` (and in whatever places the knots, such as a spline move's
    duration) are the right-sided ones at a knot, alike for every basis function.  Written with ``|u|``,
    ``max`` and ``sign`` instead, automatic differentiation took the derivative of ``|u|`` at 0 as +1, of a
    ``max`` at a tie as 1/2 and of ``sign`` as 0: at a knot on the step grid the duration derivative of
    ``q̇_d`` came out 13× too large (``tests/test_schedule.py``).
    """
    s, r = u + 2.0, 2.0 - u
    pieces = ((s * s * s / 6.0, s * s / 2.0, s),  # [-2, -1)
              ((4.0 - u * u * (6.0 + 3.0 * u)) / 6.0, -u * (2.0 + 1.5 * u), -2.0 - 3.0 * u),  # [-1, 0)
              ((4.0 - u * u * (6.0 - 3.0 * u)) / 6.0, -u * (2.0 - 1.5 * u), -2.0 + 3.0 * u),  # [0, 1)
              (r * r * r / 6.0, -r * r / 2.0, r))  # [1, 2)
    within = [(u >= left) & (u < left + 1.0) for left in (-2.0, -1.0, 0.0, 1.0)]
    out = [jnp.zeros_like(u)] * 3
    for mask, piece in zip(within, pieces):
        out = [jnp.where(mask, p, o) for p, o in zip(piece, out)]
    return tuple(out)


def spline(coefficients, lo, hi, x):
    """``(g(x), g'(x), g''(x))`` of the uniform cubic B-spline with ``coefficients`` over ``[lo, hi]``.

    ``lo < hi`` are Python numbers or arrays; ``x`` is a scalar.  The derivatives are zero
    outside the domain (the spline is held there).  They are exact everywhere; so is automatic
    differentiation of ``g`` and ``g'`` in ``x``, at a knot too, and of ``g''`` (whose slope jumps at a knot) it
    gives the right-sided value there (:func:`basis`).
    """
    c = jnp.asarray(coefficients)
    n = c.shape[-1]
    if n < MIN_COEFFICIENTS:
        raise ValueError(f"a cubic B-spline needs at least {MIN_COEFFICIENTS} coefficients, got {n}")
    h = (hi - lo) / (n - 3)
    xc = jnp.clip(x, lo, hi)
    inside = jnp.asarray((x > lo) & (x < hi), c.dtype)
    u = (xc - lo) / h
    value = first = second = 0.0
    for k in range(n):  # every basis function, elementwise: nothing is gathered at a traced index
        b, db, ddb = basis(u - (k - 1))
        value = value + c[..., k] * b
        first = first + c[..., k] * db
        second = second + c[..., k] * ddb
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
