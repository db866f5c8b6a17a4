"""The tunable gains and their bounds, through a smooth transform from unconstrained ``z``.

A gain with bounds ``(lo, hi)`` is ``lo + (hi − lo) σ(z)`` (``σ`` logistic), or, for a gain whose
lower bound is positive (``Λ``, ``ε``, ``ᾱ``), the same in log space:
``exp(log lo + (log hi − log lo) σ(z))``.  So every iterate is inside its bounds and ``ε`` never
reaches zero.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from jaxmech import Gains

TUNABLE = ("Lambda", "K", "eps", "alpha_bar")
DEFAULT_BOUNDS = {"Lambda": (0.5, 50.0), "K": (0.0, 500.0), "eps": (0.01, 10.0), "alpha_bar": (0.1, 10.0)}


def check(names, bounds) -> dict:
    """Validate the tunable set and bounds; return the bounds for ``names``."""
    if not names:
        raise ValueError("nothing to tune: name at least one of " + ", ".join(TUNABLE))
    out = {}
    for n in names:
        if n not in TUNABLE:
            raise ValueError(f"unknown gain {n!r}: tunable gains are {', '.join(TUNABLE)}")
        lo, hi = (bounds or {}).get(n, DEFAULT_BOUNDS[n])
        if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
            raise ValueError(f"bounds for {n}: lower {lo} must be < upper {hi}")
        if n in ("eps", "Lambda", "alpha_bar") and not lo > 0:
            raise ValueError(f"bounds for {n}: the lower bound {lo} must be > 0")
        if n == "K" and lo < 0:
            raise ValueError(f"bounds for K: the lower bound {lo} must be >= 0")
        out[n] = (float(lo), float(hi))
    return out


def _log_scale(name, lo):
    return lo > 0 and name != "K"


def to_gains(z, names, bounds, base: Gains) -> Gains:
    values = {}
    for i, n in enumerate(names):
        lo, hi = bounds[n]
        s = jax.nn.sigmoid(z[i])
        v = jnp.exp(math.log(lo) + (math.log(hi) - math.log(lo)) * s) if _log_scale(n, lo) else lo + (hi - lo) * s
        values[n] = jnp.clip(v, lo, hi)  # exp(log hi) can round one ulp past hi
    return Gains(**{**{k: getattr(base, k) for k in ("Lambda", "K", "eps", "alpha_bar", "alpha")}, **values})


def from_gains(gains: Gains, names, bounds):
    z = []
    for n in names:
        lo, hi = bounds[n]
        v = float(getattr(gains, n))
        s = (math.log(v) - math.log(lo)) / (math.log(hi) - math.log(lo)) if _log_scale(n, lo) else (v - lo) / (hi - lo)
        if not 0.0 < s < 1.0:
            raise ValueError(f"initial {n}={v} lies outside its bounds ({lo}, {hi})")
        z.append(math.log(s / (1.0 - s)))
    return jnp.asarray(z)
