"""The mechanism registry: ``mechanism(name, formulation="paper", **param_overrides)``."""

from ..model import Mechanism, make_mechanism, unknown_name
from . import five_bar, four_bar, quick_return, slider_crank, toggle

GEOMETRIES = {g.name: g for g in (slider_crank.GEOMETRY, quick_return.GEOMETRY, toggle.GEOMETRY, four_bar.GEOMETRY,
                                    five_bar.GEOMETRY)}
PAPER_MECHANISMS = ("slider_crank", "quick_return", "toggle")


def mechanism(name: str, formulation: str = "paper", **param_overrides) -> Mechanism:
    """Build a mechanism model by name with its default parameters (``docs/parameters.md``).

    Args:
        name: ``"slider_crank"``, ``"quick_return"``, ``"toggle"``, ``"four_bar"`` or ``"five_bar"`` (two degrees of freedom).
        formulation: ``"paper"`` (default; λ as in the paper's figures) or ``"guide"``
            (λ is minus the guide normal force); ``docs/theory.md``, "What λ means".
        **param_overrides: any default parameter by name, in SI units.

    Raises:
        ValueError: unknown name, formulation or parameter; non-positive masses or
            lengths; a geometry that cannot assemble.
    """
    if name not in GEOMETRIES:
        raise ValueError(unknown_name("mechanism", name, GEOMETRIES))
    return make_mechanism(GEOMETRIES[name], formulation, param_overrides)
