"""Tests run in float64 (the library itself never flips the flag), and write only inside pytest's temporary folders.

The suite is mostly XLA compilation, so it compiles faster than the library does for a user, with two XLA:CPU
options set here before JAX starts (inherited by the CLI's and the distributed test's subprocesses):

* ``--xla_cpu_use_fusion_emitters=false``, the earlier elemental emitters (backend compilation 860 → 453 s of CPU;
  the suite 13.4 → 8.8 minutes on the 2-core machine, the same tests passing);
* ``--xla_backend_optimization_level=0``, LLVM without its optimisations (the suite 7.5 → 6.0 minutes, the same
  tests passing; the programs run slower, which the tests' small batches hardly feel).

``JAXMECH_TEST_XLA_DEFAULTS=1`` runs the suite with XLA's defaults, as the library compiles everything for a user but
its fused forward batches (:func:`jaxmech.batch_compiler_options`): the suite passes both ways, and CI (``.ci/run``)
runs its derivative tests that way too, since an optimising compiler is where a wrong derivative was once found
(`docs/performance.md`).  Each option is set only where this jaxlib knows it: XLA aborts on an unknown
flag.
"""

import os
import subprocess
import sys

TEST_XLA_FLAGS = ("--xla_cpu_use_fusion_emitters=false", "--xla_backend_optimization_level=0")


def _accepted(flags: str) -> bool:
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    probe = subprocess.run([sys.executable, "-c", "import jax; jax.jit(lambda x: x + 1)(1.0).block_until_ready()"],
                           env=env, capture_output=True)
    return probe.returncode == 0


def _compile_faster():
    """Append :data:`TEST_XLA_FLAGS` to ``XLA_FLAGS``, each if a throw-away interpreter accepts it (once per run: the
    pytest-xdist workers inherit the variable)."""
    flags = os.environ.get("XLA_FLAGS", "")
    missing = [f for f in TEST_XLA_FLAGS if f not in flags]
    if os.environ.get("JAXMECH_TEST_XLA_DEFAULTS") == "1" or not missing:
        return
    together = f"{flags} {' '.join(missing)}".strip()
    if _accepted(together):
        os.environ["XLA_FLAGS"] = together
        return
    for flag in missing:
        if _accepted(f"{flags} {flag}".strip()):
            flags = f"{flags} {flag}".strip()
    os.environ["XLA_FLAGS"] = flags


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
