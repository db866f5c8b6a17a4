"""The command line's progress bar: its rate and ETA from the work after the first report."""

import io

from jaxmech.apps.progress import ProgressBar


def test_rate_and_eta_leave_out_what_came_before_the_first_report():
    """A first chunk that took 9 s to compile and the rest 0.5 s each: the ETA after the second chunk is the 4 s the
    eight left take, not the 40 s an average from the start gives; before a second report it is unknown."""
    times = iter([0.0, 9.0, 9.5, 13.5])
    out = io.StringIO()
    bar = ProgressBar("samples", stream=out, clock=lambda: next(times))
    bar(100, 1000)
    assert out.getvalue().endswith("100/1000 samples, 11.1 samples/s, ETA ?  ")
    bar(200, 1000)
    assert out.getvalue().endswith("200/1000 samples, 200 samples/s, ETA 4 s  ")
    bar(1000, 1000)
    assert out.getvalue().endswith("1000/1000 samples, 200 samples/s, ETA 0 s  \n")
