"""Progress on the terminal for long runs: the core reports through callbacks, this draws them."""

from __future__ import annotations

import math
import sys
import time


def _rate(per_s: float) -> str:
    """A rate for a progress line: whole numbers from 100 up, three significant digits below (0.203, not 0)."""
    return f"{per_s:.0f}" if per_s >= 100 else f"{per_s:.3g}"


class ProgressBar:
    """``progress(done, total)`` callback drawing ``[####....] done/total things, rate/s, ETA`` on stderr.

    The rate and the ETA are those since the first report: what comes before it (the first chunk's compilation,
    chunks read back on a resume) says nothing about the rest (``montecarlo --n 10000`` had shown ``ETA 75 s`` after
    its first chunk and finished 9 s later).  Until a second report, the rate is the whole elapsed time's and the ETA
    ``?``."""

    def __init__(self, unit: str, stream=None, width: int = 30, clock=time.perf_counter):
        self.unit, self.stream, self.width, self.clock = unit, stream or sys.stderr, width, clock
        self.start, self.first = clock(), None

    def __call__(self, done: int, total: int) -> None:
        now = self.clock()
        if self.first is None:
            self.first = (now, done)
            rate, eta = done / max(now - self.start, 1e-9), math.inf
        else:
            rate = (done - self.first[1]) / max(now - self.first[0], 1e-9)
            eta = (total - done) / rate if rate > 0 else math.inf
        filled = int(self.width * done / max(total, 1))
        eta_s = "0 s" if done >= total else f"{eta:.0f} s" if math.isfinite(eta) else "?"
        self.stream.write(f"\r[{'#' * filled}{'.' * (self.width - filled)}] {done}/{total} {self.unit}, "
                          f"{_rate(rate)} {self.unit}/s, ETA {eta_s}  ")
        if done >= total:
            self.stream.write("\n")
        self.stream.flush()


def print_tuning_step(record: dict, stream=None) -> None:
    """One line per optimiser step of :func:`tuning.tune` (its ``progress`` callback)."""
    dropped = record.get("dropped", 0)
    fell = record.get("fell_fraction")
    print(f"step {record['step'] + 1:4d}/{record['steps']}  loss {record['loss']:.6g}  |grad| {record['grad_norm']:.3g}  "
          f"{_rate(record['rollouts_per_s'])} rollouts/s  "
          + (f"fell along -g {100 * fell:.0f} %  " if fell is not None else "")
          + (f"({dropped} plants' gradients non-finite, dropped)  " if dropped else "")
          + " ".join(_value(n, v) for n, v in record["gains"].items()), file=stream or sys.stderr, flush=True)


def _value(name, value) -> str:
    """``name=1.234`` for a number, ``name=[lo…hi]`` for a schedule's or a shape's values."""
    if isinstance(value, list):
        return f"{name}=[{min(value):.3g}…{max(value):.3g}]"
    return f"{name}={value:.4g}"
