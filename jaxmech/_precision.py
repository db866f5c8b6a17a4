"""Floating-point precision policy: float64 when the caller enabled it, else float32 with one warning.

The library never changes ``jax_enable_x64`` itself (the CLI and the tests do, at their
entry points).  A caller who runs in float32 without asking for it is told once.
"""

import warnings

import jax
import jax.numpy as jnp

_warned = False


def float_dtype(explicit: bool = False):
    """The working float dtype; warn once if it is float32 and ``explicit`` is false."""
    global _warned
    if jax.config.jax_enable_x64:
        return jnp.float64
    if not explicit and not _warned:
        _warned = True
        warnings.warn(
            "jaxmech is running in float32 because jax_enable_x64 is off; enable float64 with "
            "jax.config.update('jax_enable_x64', True) before using jaxmech, or pass float32 inputs on purpose",
            stacklevel=3,
        )
    return jnp.float32
