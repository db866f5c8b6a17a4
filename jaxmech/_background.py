"""Work started on a thread, so that XLA compiles (and runs) it beside the caller's own work.

XLA compiles and executes with the GIL released, so on a machine with two or more cores a program
traced and compiled on a thread costs the caller little of its own time.  Only work without
cross-device collectives is started here (a program with one blocks each device until every
device reaches it; two such programs started from two threads could wait on each other).
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import jax


def in_background(work):
    """Start ``work()`` on a daemon thread; returns ``wait()``, which gives its result (or raises its error, unless
    ``wait(raise_error=False)``: for a caller on its own error path, which should not leave the thread mid-compilation
    at exit).

    The thread sees the caller's float64 setting; where it would not (a thread-local ``enable_x64``
    context), ``work`` runs when ``wait()`` is called, on the caller's thread.
    """
    x64, box = jax.config.jax_enable_x64, {}

    def run():
        if jax.config.jax_enable_x64 != x64:
            return
        try:
            box["value"] = work()
        except BaseException as exc:  # noqa: BLE001 (re-raised by wait)
            box["error"] = exc

    thread = threading.Thread(target=run, name="jaxmech-background", daemon=True)
    thread.start()

    def wait(raise_error=True):
        thread.join()
        if not raise_error:
            return box.get("value")
        if "error" in box:
            raise box["error"]
        if "value" not in box:  # not run on the thread (see above)
            box["value"] = work()
        return box["value"]

    return wait


def serialized(say: Callable[[str], object]) -> Callable[[str], None]:
    """``say`` (a progress printer) called by one thread at a time, so that lines from threads do not interleave."""
    lock = threading.Lock()

    def said(line: str) -> None:
        with lock:
            say(line)

    return said
