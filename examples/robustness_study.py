"""A Monte-Carlo robustness study: masses ±20 %, friction 0-0.5, on every device.

    python examples/robustness_study.py [--n 256] [--t-final 2.0] [--out study/]
"""

import argparse
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jaxmech as jm  # noqa: E402
from jaxmech.plotting import montecarlo_figures  # noqa: E402


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--n", type=int, default=256, help="number of draws")
    ap.add_argument("--t-final", type=float, default=2.0, help="horizon [s]")
    ap.add_argument("--out", default="study", help="output folder (chunks, PNGs)")
    args = ap.parse_args(argv)
    mech = jm.mechanism("slider_crank")
    spread = jm.Spread(relative={"m1": 0.2, "m2": 0.2, "mB": 0.2}, friction=(0.0, 0.5))
    result = jm.monte_carlo(mech, jm.Gains(Lambda=5.0, K=20.0, eps=0.05), jm.setpoint(5.76, 15.0), spread, args.n,
                            seed=0, t_final=args.t_final, out_dir=args.out, progress=True)
    st = result.summary["metrics"]["settling_time_5pct_final"]
    print(f"{result.summary['ok']} ok; 5 % settling p50 {st['p50']} s, p95 {st['p95']} s")
    montecarlo_figures(Path(args.out), result, 5.76, "slider_crank")
    return result


if __name__ == "__main__":
    main()
