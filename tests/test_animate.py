"""Animations draw the real geometry: constant link lengths, sliders on their guides; bad input is one line."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmech as jm
from jaxmech.apps.animate import animate, frames
from jaxmech.apps.cli import main

GUIDES = {"slider_crank": {"B": 0.0}, "quick_return": {"C": "L"}, "toggle": {"B": "f", "C": "h+f"}}


def _swept(mech, q):
    """A trajectory-like record of the configurations ``q`` (T, dof): what :func:`frames` reads (``t``, ``Q``)."""
    q = jnp.asarray(q, float).reshape(len(q), -1)
    return type("T", (), dict(t=np.linspace(0.0, 0.6, len(q)), q=q,
                              Q=jax.vmap(lambda q_: jm.full_coordinates(mech, q_))(q)))


@pytest.mark.parametrize("name", ["slider_crank", "quick_return", "toggle", "four_bar"])
def test_frames_keep_link_lengths_and_guides(name):
    """Over the paper's move (31 configurations from the initial angle to the target; a simulated trajectory's
    ``Q`` is checked against the closed forms and the array code in test_simulate.py and test_closed_loop.py)."""
    mech = jm.mechanism(name)
    pts = frames(mech, _swept(mech, np.linspace(mech.geometry.q0[0], mech.geometry.q_target[0], 31)))
    for a, b in mech.geometry.links:
        length = np.linalg.norm(pts[a] - pts[b], axis=1)
        assert np.ptp(length) < 1e-9, (a, b, np.ptp(length))
    p = mech.params
    for s, y in GUIDES.get(name, {}).items():
        y = {"L": p.get("L"), "f": p.get("f"), "h+f": p.get("h", 0) + p.get("f", 0)}.get(y, y)
        np.testing.assert_allclose(pts[s][:, 1], y, atol=1e-9)
    assert np.ptp(pts[mech.geometry.links[0][1]][:, 0]) > 1e-3  # it really moves


def test_five_bar_frames_keep_link_lengths_and_a_gif_is_written(tmp_path):
    """Two angles: the frames of a swept pair (θ1, θ2) keep every link's length; the GIF's clock shows both angles."""
    mech = jm.mechanism("five_bar")
    q = np.asarray(mech.geometry.q0) + np.outer(np.linspace(0.0, 0.2, 5), [1.0, -0.5])
    traj = _swept(mech, q)
    pts = frames(mech, traj)
    p = mech.params
    want = {("O1", "A"): p["a1"], ("A", "P"): p["b1"], ("O2", "B"): p["a2"], ("B", "P"): p["b2"], ("O1", "O2"): p["d"]}
    for (a, b), length in want.items():
        np.testing.assert_allclose(np.linalg.norm(pts[a] - pts[b], axis=1), length, rtol=0, atol=1e-12)
    assert np.ptp(pts["P"][:, 0]) > 1e-3
    from PIL import Image

    assert Image.open(animate(mech, traj, tmp_path / "f.gif", fps=20)).n_frames == len(traj.t)


def test_gif_is_written_atomically(tmp_path):
    mech = jm.mechanism("slider_crank")
    traj = jm.simulate(mech, jm.Gains(), jm.setpoint(5.76, 15.0), [4.712], [0.0], 0.2, 1e-3, save_every=50)
    out = animate(mech, traj, tmp_path / "m.gif", fps=20)
    from PIL import Image

    assert Image.open(out).n_frames == len(traj.t)
    assert [p.name for p in tmp_path.iterdir()] == ["m.gif"]
    with pytest.raises(ValueError, match="fps=0 must be > 0"):
        animate(mech, traj, tmp_path / "n.gif", fps=0)


@pytest.mark.parametrize("args,needle", [
    (["animate", "crank"], "unknown mechanism 'crank'"),
    (["animate", "toggle", "--fps", "0"], "--fps=0.0 must be > 0"),
    (["animate", "toggle", "--out", "/nonexistent/dir/m.gif"], "does not exist"),
])
def test_animate_bad_input(args, needle, tmp_path, capsys, monkeypatch):
    """In-process (the command line's own process is tested by test_cli.py::test_help_explains_units)."""
    monkeypatch.chdir(tmp_path)  # where the default output would go
    rc = main(args)
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert rc == 2 and len(lines) == 1 and lines[0].startswith("jaxmech: error:") and needle in lines[0], captured.err
    assert not list(tmp_path.rglob("*.gif"))
