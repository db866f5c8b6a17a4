"""Tests run in float64 (the library itself never flips the flag), and write only inside pytest's temporary folders.

They compile with XLA:CPU's earlier elemental emitters (``--xla_cpu_use_fusion_emitters=false``), set here before
JAX starts and inherited by the CLI's and the distributed test's subprocesses: the suite is mostly compilation, and
this halves that (backend compilation 860 → 453 s of CPU; the suite 13.4 → 8.8 minutes on the 2-core machine, the
same tests passing).  ``JAXMECH_TEST_XLA_DEFAULTS=1`` runs the suite with XLA's defaults, as the library compiles
everything for a user but its fused forward batches (:func:`jaxmech.batch_compiler_options`); the suite passes both
ways.  The flag is set only where this jaxlib knows it: XLA aborts on an unknown flag.
"""

import os
import subprocess
import sys

TEST_XLA_FLAG = "--xla_cpu_use_fusion_emitters=false"


def _compile_faster():
    """Append :data:`TEST_XLA_FLAG` to ``XLA_FLAGS`` if a throw-away interpreter accepts it (once per run: the
    pytest-xdist workers inherit the variable)."""
    flags = os.environ.get("XLA_FLAGS", "")
    if os.environ.get("JAXMECH_TEST_XLA_DEFAULTS") == "1" or TEST_XLA_FLAG in flags:
        return
    env = {**os.environ, "XLA_FLAGS": f"{flags} {TEST_XLA_FLAG}".strip(), "JAX_PLATFORMS": "cpu"}
    probe = subprocess.run([sys.executable, "-c", "import jax; jax.jit(lambda x: x + 1)(1.0).block_until_ready()"],
                           env=env, capture_output=True)
    if probe.returncode == 0:
        os.environ["XLA_FLAGS"] = env["XLA_FLAGS"]


_compile_faster()

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

import jaxmech as jm  # noqa: E402

ALL = ("slider_crank", "quick_return", "toggle", "four_bar", "five_bar")
PAPER = ("slider_crank", "quick_return", "toggle")

# the range of the paper's motion for each mechanism (where the reductions are regular)
Q_RANGE = {
    "slider_crank": (0.0, 2 * np.pi),
    "quick_return": (0.0, 2 * np.pi),
    "toggle": (0.0, 2 * np.pi),
    "four_bar": (0.0, 2 * np.pi),
    # two angles: a box of ±0.3 rad about the default start, inside the "up" assembly mode and clear of both
    # singularities (its smallest |det Φ_p|/ℓ² is 0.47; at ±0.4 rad it reaches 0.08 and at ±0.5 the loop opens)
    "five_bar": (np.array(jm.GEOMETRIES["five_bar"].q0) - 0.3, np.array(jm.GEOMETRIES["five_bar"].q0) + 0.3),
}


def pytest_sessionstart(session):
    """One persistent compilation cache for the whole run, in its temporary folder, set before the test modules
    are imported (JAX decides at its first compilation whether a cache is used): every program is compiled once,
    by whichever test first needs it, for the in-process tests, the CLI's subprocesses and both pytest-xdist
    workers, which share the run's base folder; another test that builds the same program reads it back."""
    base = session.config._tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):  # .../pytest-N/popen-gwK: the workers' common parent
        base = base.parent
    cache = base / "xla-cache"
    cache.mkdir(exist_ok=True)
    os.environ["JAXMECH_CACHE_DIR"] = str(cache)
    jax.config.update("jax_compilation_cache_dir", str(cache))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture
def rng():
    return np.random.default_rng(20261212)


def random_states(name, rng, count):
    lo, hi = Q_RANGE[name]
    dof = jm.GEOMETRIES[name].dof
    q = rng.uniform(lo, hi, size=(count, dof))
    qd = rng.normal(scale=3.0, size=(count, dof))
    return q, qd


def paper_mech(name, formulation="paper"):
    return jm.mechanism(name, formulation)


def full_state_terms(mech, q, qd):
    """``(Q, Q̇, M, h = N_C Q̇ + N_G, Φ_Q, Φ̇_Q Q̇)`` for the direct KKT solves of the tests."""
    import jax.numpy as jnp

    Q = jm.full_coordinates(mech, q)
    Qd = jm.velocity_map(mech, q) @ qd
    M = jm.mass_matrix(mech, Q)
    h = jm.coriolis_matrix(mech, Q, Qd) @ Qd + jm.gravity_vector(mech, Q)
    Phi_Q = jm.constraint_jacobian(mech, Q)
    Phi_dot_Qd = jnp.einsum("kij,i,j->k", jax.hessian(lambda Q_: jm.constraint(mech, Q_))(Q), Qd, Qd)
    return Q, Qd, M, h, Phi_Q, Phi_dot_Qd
