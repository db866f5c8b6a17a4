"""Gradient-free baselines on the same loss and the same budget, counted in simulated rollouts.

A loss evaluation over a batch of ``B`` plants costs ``B`` rollouts; a forward-mode gradient
step with ``n`` gains costs ``(n + 1) B`` (one primal and ``n`` tangent passes).

* :func:`random_search`: ``z`` uniform in ``[−4, 4]ⁿ`` (every gain across most of its bounds),
  keeping the best.
* :func:`nelder_mead`: the standard simplex method (reflection 1, expansion 2, contraction ½,
  shrink ½) from the initial gains.
"""

from __future__ import annotations

import numpy as np


def random_search(f, n: int, evaluations: int, seed: int = 0, per_eval: int = 1):
    """``[(rollouts, best loss so far), …]`` after each evaluation."""
    rng = np.random.default_rng(seed)
    best, out = np.inf, []
    for k in range(evaluations):
        best = min(best, float(f(rng.uniform(-4.0, 4.0, n))))
        out.append(((k + 1) * per_eval, best))
    return out


def nelder_mead(f, z0, evaluations: int, step: float = 0.5, per_eval: int = 1):
    """``[(rollouts, best loss so far), …]`` after each evaluation, at most ``evaluations`` of them."""
    z0 = np.asarray(z0, float)
    n = z0.size
    log, count, best = [], [0], [np.inf]

    def F(z):
        if count[0] >= evaluations:
            raise StopIteration
        v = float(f(z))
        v = v if np.isfinite(v) else np.inf
        count[0] += 1
        best[0] = min(best[0], v)
        log.append((count[0] * per_eval, best[0]))
        return v

    try:
        simplex = [z0] + [z0 + step * e for e in np.eye(n)]
        values = [F(z) for z in simplex]
        while True:
            order = np.argsort(values)
            simplex = [simplex[i] for i in order]
            values = [values[i] for i in order]
            centroid = np.mean(simplex[:-1], axis=0)
            xr = centroid + (centroid - simplex[-1])
            fr = F(xr)
            if fr < values[0]:
                xe = centroid + 2.0 * (centroid - simplex[-1])
                fe = F(xe)
                simplex[-1], values[-1] = (xe, fe) if fe < fr else (xr, fr)
            elif fr < values[-2]:
                simplex[-1], values[-1] = xr, fr
            else:
                xc = centroid + 0.5 * (simplex[-1] - centroid)
                fc = F(xc)
                if fc < values[-1]:
                    simplex[-1], values[-1] = xc, fc
                else:
                    simplex = [simplex[0]] + [simplex[0] + 0.5 * (z - simplex[0]) for z in simplex[1:]]
                    values = [values[0]] + [F(z) for z in simplex[1:]]
    except StopIteration:
        pass
    return log
