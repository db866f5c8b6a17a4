"""``python -m jaxmech …`` is the ``jaxmech`` command (:mod:`jaxmech.apps.cli`)."""

from .apps.cli import run

run()
