"""Gradient-based gain tuning for jaxmech (losses, bounded parametrisation, optax, robust batches).

    from tuning import Objective, tune
    result = tune(jm.mechanism("slider_crank"), Objective.preset("paper", torque_limit=5.3), jm.setpoint(5.76, 15.0))

It builds on :mod:`jaxmech` (plants are ``Mechanism`` s, runs are ``jaxmech.simulate``) and
reports progress through a callback; the ``jaxmech tune`` command prints it.
"""

from .objective import PRESETS, TERMS, Objective, check_preset
from .optimize import (DEFAULT_SURROGATE, TuneResult, TuningError, check_options, default_optimizer, initial_state,
                       lbfgs_optimizer, make_loss, training_plants, tune)
from .params import DEFAULT_BOUNDS, TUNABLE
from .surrogate import Surrogate

__all__ = ["DEFAULT_BOUNDS", "DEFAULT_SURROGATE", "PRESETS", "TERMS", "TUNABLE", "Objective", "Surrogate", "TuneResult", "TuningError", "check_options",
           "check_preset", "default_optimizer", "initial_state", "lbfgs_optimizer", "make_loss", "training_plants", "tune"]
