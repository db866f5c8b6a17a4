"""Work on a thread beside the caller's (jaxmech._background): its result, its error, and the float64 setting."""

import threading

import jax
import jax.numpy as jnp
import pytest

from jaxmech._background import in_background, serialized


def test_the_result_comes_from_another_thread():
    callers = []

    def work():
        callers.append(threading.current_thread())
        return jax.jit(lambda x: x * 2.0)(jnp.arange(3.0))

    wait = in_background(work)
    result = wait()
    assert callers[0] is not threading.current_thread()
    assert result.dtype == jnp.float64 and result.tolist() == [0.0, 2.0, 4.0]
    assert wait() is result  # waited once, kept


def test_its_error_is_raised_by_wait_unless_the_caller_is_on_its_own_error_path():
    def work():
        raise ValueError("bad draw 7")

    with pytest.raises(ValueError, match="bad draw 7"):
        in_background(work)()
    assert in_background(work)(raise_error=False) is None


def test_under_a_thread_local_float32_setting_the_work_runs_on_the_callers_thread():
    callers = []

    def work():
        callers.append(threading.current_thread())
        return jnp.asarray(1.0).dtype

    with jax.enable_x64(False):  # the caller's thread only: a thread would trace in float64
        wait = in_background(work)
        assert wait() == jnp.float32
    assert callers == [threading.current_thread()]


def test_serialized_lines_do_not_interleave():
    lines, inside = [], []

    def say(line):
        inside.append(line)
        assert len(inside) == 1, "two threads inside the printer at once"
        lines.append(line)
        inside.pop()

    said = serialized(say)
    threads = [threading.Thread(target=lambda i=i: [said(f"{i}-{k}") for k in range(200)]) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert sorted(lines) == sorted(f"{i}-{k}" for i in range(4) for k in range(200))
