"""The lean closed loop against the array code and the closed-form JAX baseline, side by side in one process.

``python benchmarks/lean_vs_array.py [--groups sc1024,qr1024,tg1024,sc1] [--base DIR] [--out FILE]``

Each row is a jitted, vmapped ``simulate`` (save only the end, the rod/slider mass varied over the
batch from 0.8 to 1.2 of nominal, the controller knowing each plant, the paper's set-point, λ_d = 15,
Λ = 5, K = 20, ε = 0.05, sat, RK4, float64), sharded over the 2 host devices with ``jax.shard_map``
(B = 1 runs on one device).  Rows of a group:

* ``lean``: ``jaxmech.simulate`` as it is (the lean derivation, fused);
* ``array``: the same rollout of the array-code derivation (``ClosedLoop(derivation="array")``);
* ``base``: with ``--base DIR`` (DIR holding another checkout's package renamed ``jaxmech_base``, e.g.
  ``git archive REV jaxmech | tar -x -C DIR && mv DIR/jaxmech DIR/jaxmech_base``) its
  ``simulate``: the code before this work;
* ``closed form``: :func:`baselines.jax_closed_form` (the slider-crank's closed form, Eq. 37's law with
  the known plant, compiled the fastest way found), the reference row of every group (for the
  quick-return and the toggle it is the slider-crank's rate: the issue's goal is ≥ 0.5× of it);
* ``… vw512``: compiled with ``xla_cpu_prefer_vector_width = 512``.

Everything is compiled and run once first (θ at the end checked against ``lean``: 1e-9 rad, and the
closed form against the slider-crank's lean rows), then all rows are timed interleaved, ``--repeats``
times each, so that all see the same (possibly loaded) machine.  The table gives medians, minima and
each row's ratio of sample-steps/s to the group's ``closed form`` row.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import json
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
jax.config.update("jax_num_cpu_devices", 2)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax.sharding import Mesh, NamedSharding  # noqa: E402
from jax.sharding import PartitionSpec as P  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import baselines  # noqa: E402

MASS = {"slider_crank": "m2", "quick_return": "mC", "toggle": "mB"}
DT = {"slider_crank": 1e-3, "quick_return": 1e-3, "toggle": 2e-4}
VW512 = {"xla_cpu_prefer_vector_width": 512}
GROUPS = {"sc1024": ("slider_crank", 1024, 2), "sc16384": ("slider_crank", 16384, 2), "qr1024": ("quick_return", 1024, 2),
          "tg1024": ("toggle", 1024, 2), "sc1": ("slider_crank", 1, 1)}


def runner(name, B, steps, devices, variant, compiler_options=None):
    """``fn()``: θ after ``steps`` steps for B masses (``variant``: "lean", "array" or "base")."""
    pkg = importlib.import_module("jaxmech_base" if variant == "base" else "jaxmech")
    mech = pkg.mechanism(name)
    dt = DT[name]
    ref = pkg.setpoint(mech.geometry.q_target, 15.0)
    gains = pkg.Gains(Lambda=5.0, K=20.0, eps=0.05)
    q0 = jnp.asarray(mech.geometry.q0, float)

    def one(m):
        plant = mech.with_params(**{MASS[name]: m})
        if variant == "array":
            rollout = importlib.import_module("jaxmech.simulate")._rollout
            system = dataclasses.replace(pkg.ClosedLoop(plant, None, gains, ref, None), derivation="array")
            out, _, _ = rollout(system, q0, jnp.zeros(1), jnp.asarray(dt), integrator="rk4", n_save=2, save_every=steps,
                                checkpoint=False, fuse=True)
            return out["q"][-1, 0]
        return pkg.simulate(plant, gains, ref, q0, jnp.zeros(1), steps * dt, dt, save_every=steps).q[-1, 0]

    f, sharding = baselines.sharded(jax.vmap(one), devices, compiler_options)
    masses = jax.device_put(jnp.asarray(np.linspace(0.8, 1.2, B) * float(mech.params[MASS[name]])), sharding)
    return lambda: f(masses)


def closed_form(B, steps, devices, vector_width):
    import jaxmech as jm

    f = baselines.jax_closed_form(devices, steps * 1e-3, 1e-3, vector_width=vector_width)
    sharding = NamedSharding(Mesh(np.array(devices), ("b",)), P("b")) if len(devices) > 1 else \
        jax.sharding.SingleDeviceSharding(devices[0])
    masses = jax.device_put(jnp.asarray(np.linspace(0.8, 1.2, B) * float(jm.mechanism("slider_crank").params["m2"])),
                            sharding)
    return lambda: f(masses)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--groups", default="sc1024,qr1024,tg1024,sc1", help=f"comma-separated subset of {', '.join(GROUPS)}")
    ap.add_argument("--base", default=None, help="folder holding another checkout's package as jaxmech_base")
    ap.add_argument("--variants", default="lean,lean vw512,array,base,closed form,closed form vw512")
    ap.add_argument("--out", default=None, help="write the rows as JSON here")
    args = ap.parse_args(argv)
    if args.base:
        sys.path.insert(0, args.base)
    wanted = [v.strip() for v in args.variants.split(",") if args.base or not v.strip().startswith("base")]
    configs = []
    for g in args.groups.split(","):
        name, B, nd = GROUPS[g]
        devices = jax.devices()[:nd]
        for label in wanted:
            kind, _, vw = label.partition(" vw")
            opts = VW512 if vw else None
            if kind == "closed form":
                fn = closed_form(B, args.steps, devices, 512 if vw else None)
            else:
                fn = runner(name, B, args.steps, devices, kind, opts)
            configs.append((g, name, B, label, fn))
    theta, times, first = {}, {}, {}
    for g, name, B, label, fn in configs:
        t0 = time.perf_counter()
        theta[g, label] = np.asarray(jax.block_until_ready(fn()))
        first[g, label] = time.perf_counter() - t0
        print(f"compiled and ran {g} {label}: {first[g, label]:.1f} s", flush=True)
    for g, name, B, label, fn in configs:
        if label.startswith("closed form") and name != "slider_crank":
            continue
        err = float(np.max(np.abs(theta[g, label] - theta[g, "lean"])))
        if not err < 1e-9:
            raise RuntimeError(f"{g} {label}: θ differs from lean by {err:.2e} rad")
    for _ in range(args.repeats):
        for g, name, B, label, fn in configs:
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times.setdefault((g, label), []).append(time.perf_counter() - t0)
    rows = []
    print(f"\n{'group':8s} {'variant':18s} {'median s':>9s} {'min s':>8s} {'M sample-steps/s':>17s} {'vs closed form':>15s}")
    for g, name, B, label, fn in configs:
        med = float(np.median(times[g, label]))
        ref = float(np.median(times[g, "closed form vw512"])) if (g, "closed form vw512") in times else float("nan")
        rows.append(dict(group=g, mechanism=name, batch=B, variant=label, steps=args.steps, median_s=med,
                         times=times[g, label], first_call_s=first[g, label], sample_steps_per_s=B * args.steps / med,
                         ratio_to_closed_form_vw512=ref / med))
        print(f"{g:8s} {label:18s} {med:9.4f} {min(times[g, label]):8.4f} {B * args.steps / med / 1e6:17.3f} "
              f"{ref / med:15.3f}", flush=True)
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
