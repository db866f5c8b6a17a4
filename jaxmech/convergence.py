"""Are a run's figures converged in the step?  The metrics at ``dt`` against those at ``dt / REFINE``.

A step inside the integrator's stability limit (:mod:`jaxmech.stability`) can still describe the
integrator rather than the mechanism: with a boundary layer the step barely resolves, the sampled
torque alternates from step to step and its peak and total variation are the step's.  The figures
a tool reports (:func:`jaxmech.metrics.compute`: settling, overshoot, peak ``|τ|``, torque variation,
force errors) therefore count as *converged* at ``dt`` only when the same run at ``dt / REFINE``,
sampled at the same times, gives each of them within its tolerance (:data:`TOLERANCES`), and the
run at ``dt`` has status ok.  The check is reported, never hidden: :class:`StepConvergence` holds
both sets of figures side by side.

:func:`compare` judges two sets of figures (a single run or a batch, sample by sample);
:func:`converged_simulation` runs :func:`jaxmech.simulate` at ``dt`` and ``dt / REFINE`` and, while
they disagree, moves to the finer step (at most ``levels`` times).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from . import metrics
from .simulate import MAX_STEPS, Trajectory, simulate
from .status import Status

REFINE = 4
"""The refined step is ``dt / REFINE``."""

RTOL = 0.02
"""Relative agreement of every figure between ``dt`` and ``dt / REFINE`` (2 %)."""

TIMES = ("settling_time_2pct", "settling_time_5pct", "settling_time_2pct_final", "settling_time_5pct_final",
         "reaching_time")
"""Figures that are sample times: they may also differ by one sample interval (their resolution)."""

TOLERANCES = {
    "overshoot": 1e-4,  # [-] of the step
    "steady_state_error": 1e-4,  # [rad]
    "tracking_error": 1e-4,  # [rad]
    "force_error_final": 1e-2,  # [N]
    "force_error_rms": 1e-2,  # [N]
    "peak_torque": 1e-3,  # [N·m]
    "torque_variation": 1e-2,  # [N·m]
}
"""Absolute floor of each figure's tolerance ``max(RTOL·|fine|, floor)`` (a figure near zero)."""


TOO_LONG = "refined run beyond MAX_STEPS"

MESSAGE_FIGURES = 4
"""Failing figures :meth:`StepConvergence.message` names (the rest counted; :meth:`StepConvergence.as_dict` has
every one)."""


def _floor(key, sample_dt):
    return sample_dt * (1 + 1e-9) if key in TIMES else TOLERANCES.get(key, 0.0)


def _agree(key, coarse, fine, sample_dt, rtol):
    coarse, fine = np.asarray(coarse, float), np.asarray(fine, float)
    floor = _floor(key, sample_dt)
    both_inf = np.isinf(coarse) & np.isinf(fine) & (np.sign(coarse) == np.sign(fine))
    with np.errstate(invalid="ignore"):
        close = np.abs(coarse - fine) <= np.maximum(rtol * np.abs(fine), floor)
    return both_inf | close


@dataclass(frozen=True)
class StepConvergence:
    """The figures at ``dt`` and at ``refined_dt`` side by side, and whether they agree.

    ``coarse``/``fine``: ``{metric: value}`` (floats for one run; lists, one per checked sample, for a
    batch).  ``failing``: the metrics outside tolerance (for a batch: on any checked sample).
    ``unresolved``: how many of the runs that had to end ok did not (e.g. an unstable step at ``dt``); any fails
    the check.
    """

    dt: float
    refined_dt: float
    coarse: dict
    fine: dict
    failing: tuple = ()
    unresolved: int = 0
    samples: list = field(default_factory=list)  # the checked samples' indices (a batch)
    sample_dt: float = 0.0  # the runs' sample interval [s]

    @property
    def converged(self) -> bool:
        return not self.failing and not self.unresolved

    def worst(self) -> tuple[str, float] | None:
        """The figure with the largest relative difference and that difference, among the values the relative
        tolerance governs (not those within their absolute floor of zero); ``None`` if there are none."""
        diffs = {}
        for k in self.coarse:
            c, f = np.asarray(self.coarse[k], float), np.asarray(self.fine[k], float)
            finite = np.isfinite(c) & np.isfinite(f) & (RTOL * np.abs(f) >= _floor(k, self.sample_dt))
            if finite.any():
                c, f = c[finite], f[finite]
                d = np.abs(c - f) / np.maximum(np.abs(f), 1e-300)
                diffs[k] = float(np.max(d))
        return max(diffs.items(), key=lambda kv: kv[1]) if diffs else None

    def as_dict(self) -> dict:
        worst = self.worst()
        return {"dt": self.dt, "refined_dt": self.refined_dt, "converged": self.converged,
                "largest_difference": None if worst is None else {"figure": worst[0], "relative": worst[1]},
                "failing": list(self.failing), "unresolved": self.unresolved, "rtol": RTOL,
                **({"samples": self.samples} if self.samples else {}),
                "at_dt": _jsonable(self.coarse), "at_refined_dt": _jsonable(self.fine)}

    def message(self) -> str:
        """One line: ``"converged: dt = 0.001 s against dt = 0.00025 s agree within 2 %; largest difference …"``, or
        ``"NOT converged: …"`` with each failing figure at both steps."""
        where = f"dt = {self.dt:g} s against dt = {self.refined_dt:g} s"
        if self.converged:
            worst = self.worst()
            detail = f"; largest difference {100 * worst[1]:.2g} % ({worst[0]})" if worst else ""
            return f"converged: {where} agree within {100 * RTOL:g} %{detail}"
        parts = []
        if self.unresolved:
            parts.append(f"{self.unresolved} run(s) not ok (e.g. an unstable step)")
        for k in self.failing:
            if k not in self.coarse:
                parts.append(k)
                continue
            c, f = np.asarray(self.coarse[k], float), np.asarray(self.fine[k], float)
            with np.errstate(invalid="ignore"):
                gap = np.where(np.isinf(c) | np.isinf(f), np.where(c == f, 0.0, np.inf), np.abs(c - f))
            i = int(np.nanargmax(gap)) if c.ndim else None
            c, f = (c, f) if i is None else (c[i], f[i])
            parts.append(f"{k} {float(c):.4g} against {float(f):.4g}")
        shown = 1 + MESSAGE_FIGURES if self.unresolved else MESSAGE_FIGURES
        more = f"; and {len(parts) - shown} more figures" if len(parts) > shown else ""
        return f"NOT converged: {where}: " + "; ".join(parts[:shown]) + more


def _jsonable(d):
    return {k: (np.asarray(v, float).tolist()) for k, v in d.items()}


def compare(coarse: dict, fine: dict, dt: float, refined_dt: float, sample_dt: float, *, status=None,
            rtol: float = RTOL, samples=()) -> StepConvergence:
    """Judge the figures ``coarse`` (at ``dt``) against ``fine`` (at ``refined_dt``), sampled every ``sample_dt`` s.

    ``status``: the :class:`~jaxmech.status.Status` of the runs that must be ok (a code or an array); any not ok
    fails the check (counted in ``unresolved``).
    """
    keys = [k for k in coarse if k in fine]
    failing = tuple(k for k in keys if not np.all(_agree(k, coarse[k], fine[k], sample_dt, rtol)))
    unresolved = 0 if status is None else int(np.sum(np.asarray(status) != Status.OK))
    as_float = lambda d: {k: (float(v) if np.ndim(v) == 0 else np.asarray(v, float)) for k, v in d.items()}  # noqa: E731
    return StepConvergence(float(dt), float(refined_dt), as_float({k: coarse[k] for k in keys}),
                           as_float({k: fine[k] for k in keys}), failing, unresolved, [int(i) for i in samples],
                           float(sample_dt))


def converged_simulation(plant, gains, reference, q0=None, qd0=None, t_final: float = 2.0, dt: float = 1e-3, *,
                         save_every: int = 1, levels: int = 2, **options) -> tuple[Trajectory, StepConvergence]:
    """:func:`jaxmech.simulate` at a step whose figures are converged, and the check that says so.

    Runs at ``dt`` and ``dt / REFINE`` (``save_every · REFINE``: the same sample times) and compares
    :func:`jaxmech.metrics.compute`; while they disagree (or the run at ``dt`` is not ok) the finer
    step becomes ``dt``, at most ``levels`` times.  Returns the run at the step accepted (the last
    tried when none converged: ``check.converged`` is then ``False``) and its :class:`StepConvergence`.
    A refined run longer than :data:`jaxmech.MAX_STEPS` steps is not tried (the check then fails with
    ``failing = ("refined run beyond MAX_STEPS",)``).  ``options`` are :func:`jaxmech.simulate`'s keyword arguments.
    """
    # the runs at dt and dt/4 have the same samples: one compilation serves them (save_every traced)
    run = lambda h, k: simulate(plant, gains, reference, q0, qd0, t_final, h, save_every=k,  # noqa: E731
                                traced_stride=True, **options)
    coarse = run(dt, save_every)
    for level in range(levels + 1):
        h = dt / REFINE ** level
        if round(t_final / h) * REFINE > MAX_STEPS:
            return coarse, StepConvergence(h, h / REFINE, {}, {}, (TOO_LONG,))
        fine = run(h / REFINE, save_every * REFINE ** (level + 1))
        sample_dt = float(coarse.t[1] - coarse.t[0]) if coarse.t.shape[0] > 1 else h
        check = compare(metrics.summary(coarse), metrics.summary(fine), h, h / REFINE, sample_dt,
                        status=coarse.status)
        if check.converged or level == levels:
            return coarse, check
        coarse = fine
    raise AssertionError("unreachable")
