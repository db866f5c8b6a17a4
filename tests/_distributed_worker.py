"""One process of the studies of tests/test_distributed.py (started by it, never collected by pytest).

    python tests/_distributed_worker.py --devices D --out DIR --tasks tune,mc [--coordinator H:P --num-processes N --process-id I]

``tune``: three robust Adam steps (:func:`tuning.tune`, library call) on a small training batch; process 0 writes
DIR/tune.json (every step's loss, gradient norm and gains, and the returned gains).
``mc``: ``jaxmech montecarlo`` (the CLI's ``main``, given the distributed flags: the CLI starts jax.distributed)
on a small study into DIR/mc (process 0 writes).
"""

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # this checkout's jaxmech and tuning

STUDY = ["slider_crank", "--n", "16", "--spread", "m2=0.2,mB=0.2", "--q0-spread", "0.01",
         "--seed", "5", "--t-final", "0.3", "--dt", "1e-3", "--chunk", "1", "--step-check", "0"]
"""The Monte-Carlo study (16 chunks of 1 sample: a run can be killed between chunks; no friction, which
doubles the compilation)."""

TUNE = {"steps": 3, "batch": 3, "t_final": 0.3, "dt": 1e-3, "names": ("Lambda",)}
"""The robust tuning run (3 plants, masses ±20 %: padded to 4 on 2 and on 4 devices; no friction, which
doubles the compilation)."""


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--devices", type=int, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--tasks", required=True)
    p.add_argument("--coordinator", default=None)
    p.add_argument("--num-processes", type=int, default=1)
    p.add_argument("--process-id", type=int, default=0)
    a = p.parse_args(argv)

    from jaxmech.apps.cli import _setup_jax

    _setup_jax(devices=a.devices)  # float64, host devices, the compilation cache: as the CLI does
    import jax

    from jaxmech import distributed

    flags = ["--coordinator", a.coordinator, "--num-processes", str(a.num_processes), "--process-id", str(a.process_id),
             "--connect-timeout", "120"] if a.num_processes > 1 else []
    out = Path(a.out)
    for task in a.tasks.split(","):
        if task == "tune":
            if flags:
                distributed.initialize(a.coordinator, a.num_processes, a.process_id, config_hash=a.tasks, timeout=120)
            tune(out)
        elif task == "mc":
            from jaxmech.apps.cli import main as cli

            rc = cli(["montecarlo", *STUDY, "--devices", str(a.devices), "--out", str(out / "mc"), *flags])
            if rc:
                return rc
        else:
            raise SystemExit(f"unknown task {task!r}")
        flags = []  # jax.distributed runs from here on
        assert len(jax.devices()) == a.devices * a.num_processes and jax.process_count() == a.num_processes
    return 0


def tune(out: Path):
    import jaxmech as jm
    from jaxmech import distributed, paper
    from tuning import Objective, tune

    mech = jm.mechanism("slider_crank")
    objective = Objective.preset("paper", torque_limit=6.0)
    result = tune(mech, objective, paper.reference(mech), names=TUNE["names"], steps=TUNE["steps"],
                  spread=jm.Spread(relative={"m2": 0.2, "mB": 0.2}), batch=TUNE["batch"], t_final=TUNE["t_final"], dt=TUNE["dt"])
    if distributed.is_writer():
        out.mkdir(parents=True, exist_ok=True)
        steps = [{k: h[k] for k in ("step", "loss", "grad_norm", "gains", "z")} for h in result.history]
        (out / "tune.json").write_text(json.dumps({"history": steps, "gains": result.gains.as_dict(),
                                                   "best_step": result.best_step, "step_check": result.step_check}))


if __name__ == "__main__":
    from jaxmech.apps.cli import end

    end(main())  # as the jaxmech command ends: jax.distributed shut down without JAX's exit handler
