"""Tests run in float64 (the library itself never flips the flag)."""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jaxmech as jm  # noqa: E402

ALL = ("slider_crank", "quick_return", "toggle", "four_bar")
PAPER = ("slider_crank", "quick_return", "toggle")

# the range of the paper's motion for each mechanism (where the reductions are regular)
Q_RANGE = {
    "slider_crank": (0.0, 2 * np.pi),
    "quick_return": (0.0, 2 * np.pi),
    "toggle": (0.0, 2 * np.pi),
    "four_bar": (0.0, 2 * np.pi),
}


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)


def random_states(name, rng, count):
    lo, hi = Q_RANGE[name]
    q = rng.uniform(lo, hi, size=(count, 1))
    qd = rng.normal(scale=3.0, size=(count, 1))
    return q, qd


def paper_mech(name, formulation="paper"):
    return jm.mechanism(name, formulation)
