"""Gradient-based gain tuning for jaxmech (losses, bounded parametrisation, optax, robust batches).

    from tuning import Objective, tune
    result = tune(jm.mechanism("slider_crank"), Objective.preset("paper", torque_limit=5.3), jm.setpoint(5.76, 15.0))
"""

from .objective import PRESETS, TERMS, Objective
from .optimize import TuneResult, TuningError, default_optimizer, lbfgs_optimizer, make_loss, tune
from .params import DEFAULT_BOUNDS, TUNABLE

__all__ = ["DEFAULT_BOUNDS", "PRESETS", "TERMS", "TUNABLE", "Objective", "TuneResult", "TuningError", "default_optimizer",
           "lbfgs_optimizer", "make_loss", "tune"]
