"""Planar five-bar parallel mechanism (not in the paper): ``Q = [β1, β2, θ1, θ2]``, two constraints, two DOF.

The first mechanism with ``n − m = 2``: two actuated cranks on the ground and two distal links
joined at the end-effector pin P.

* Ground pivots O1 at the origin and O2 at ``(d, 0)``.
* Proximal (crank) links O1→A of length ``a1`` at angle θ1 and O2→B of length ``a2`` at angle θ2:
  the independent (actuated) coordinates ``q = [θ1, θ2]``.
* Distal links A→P of length ``b1`` at angle β1 and B→P of length ``b2`` at angle β2: the dependent
  coordinates ``p = [β1, β2]``.
* Four uniform bars (masses ``ma1, ma2, mb1, mb2``, inertia ``m ℓ²/12`` about their middles) and a
  point payload ``mP`` at P carried by the first distal link; gravity ``g`` along ``−y`` (the
  mechanism stands in a vertical plane).

Constraint (loop closure at P, 2 rows): ``Φ = A + b1 e(β1) − B − b2 e(β2) = 0`` with
``e(α) = (cos α, sin α)``.  There are no sliders, so ``"paper"`` and ``"guide"`` coincide; with
``M Q̈ + N_C Q̇ + N_G = U − Φ_Qᵀλ`` the multipliers ``λ = (λ_x, λ_y)`` are the force [N] that the first
leg (O1-A-P) exerts on the second (O2-B-P) through the end-effector pin P (the second leg exerts
``−λ`` on the first).

**Assembly modes** (the two solutions of the direct kinematics, P from θ1, θ2): P is the intersection
of the circles of radius ``b1`` about A and ``b2`` about B; the parameter ``mode`` picks it, ``+1`` with
P on the left of the direction A → B (above the line AB in the default pose: the usual "up" mode),
``−1`` on the right.  :func:`dependent` returns NaN where the circles do not meet
(``|B − A| > b1 + b2`` or ``< |b1 − b2|``); :func:`assembles` says so, and
:func:`jaxmech.check_assembly` raises naming θ1, θ2.

**Singularities.**  ``det Φ_p = b1 b2 sin(β1 − β2)``: the *parallel* (type-2) singularity is where
the distal links are aligned (``β1 = β2`` mod π); there ``L = [−Φ_p⁻¹Φ_q; I]`` does not exist and the
library's singularity check (:func:`jaxmech.kinematics.assembly_margin`, ``|det Φ_p| / ℓ²``) flags it.
It includes the boundary of the direct kinematics (the circles touching).  The *serial* (type-1)
singularity, a leg stretched or folded (``θ_i = β_i`` mod π), leaves ``L`` finite: the dynamics
are regular there, but the inverse kinematics (:func:`inverse_kinematics`) loses a solution, so a
Cartesian path must stay clear of it.

**Working modes** (the four solutions of the inverse kinematics, θ from P): ``elbows = (s1, s2)``,
``s_i = +1`` puts elbow i counter-clockwise of the line O_i → P.  The default ``(+1, −1)`` has both
elbows outward (A left of O1→P, B right of O2→P), the usual working mode of the "up" assembly.

**Parameters** (not from a cited machine; sized as a desktop five-bar robot such as those built for
pick-and-place research): base ``d = 0.15`` m, proximal ``a1 = a2 = 0.20`` m, distal ``b1 = b2 = 0.25`` m;
links of aluminium 6061 (density 2700 kg/m³) of section 25 mm × 10 mm, 0.675 kg/m, so
``ma1 = ma2 = 0.135`` kg and ``mb1 = mb2 = 0.16875`` kg; a 0.5 kg tool and payload at P; ``g = 9.81`` m/s².
The default move (:data:`P_START` → :data:`P_TARGET`) stays inside the workspace of this mode and
away from both singularities (``docs/parameters.md``).
"""

import math

import jax.numpy as jnp

from ..model import Body, Geometry, require_positive

_SECTION = 0.025 * 0.010 * 2700.0  # kg/m: aluminium 6061 bar, 25 mm × 10 mm
DEFAULTS = {
    "d": 0.15, "a1": 0.20, "a2": 0.20, "b1": 0.25, "b2": 0.25,
    "ma1": 0.20 * _SECTION, "ma2": 0.20 * _SECTION, "mb1": 0.25 * _SECTION, "mb2": 0.25 * _SECTION,
    "mP": 0.5, "g": 9.81, "mode": 1.0,
}
MODES = (1.0, -1.0)
ELBOWS = (1.0, -1.0)
"""The default working mode of :func:`inverse_kinematics` (both elbows outward)."""

P_START = (0.075, 0.30)
"""End-effector start of the default move [m] (above the middle of the base)."""
P_TARGET = (0.0, 0.25)
"""End-effector target of the default move [m] (down and to the left, 9.0 cm away)."""


def _e(angle):
    return jnp.cos(angle), jnp.sin(angle)


def bodies(Q, p, formulation):
    b1, b2, t1, t2 = Q[0], Q[1], Q[2], Q[3]
    a1, a2, l1, l2, d = p["a1"], p["a2"], p["b1"], p["b2"], p["d"]
    Ax, Ay = a1 * jnp.cos(t1), a1 * jnp.sin(t1)
    Bx, By = d + a2 * jnp.cos(t2), a2 * jnp.sin(t2)
    Px, Py = Ax + l1 * jnp.cos(b1), Ay + l1 * jnp.sin(b1)
    zero = jnp.zeros_like(t1)
    return (
        Body(0.5 * Ax, 0.5 * Ay, t1, p["ma1"], p["ma1"] * a1**2 / 12.0),
        Body(d + 0.5 * a2 * jnp.cos(t2), 0.5 * By, t2, p["ma2"], p["ma2"] * a2**2 / 12.0),
        Body(Ax + 0.5 * l1 * jnp.cos(b1), Ay + 0.5 * l1 * jnp.sin(b1), b1, p["mb1"], p["mb1"] * l1**2 / 12.0),
        Body(Bx + 0.5 * l2 * jnp.cos(b2), By + 0.5 * l2 * jnp.sin(b2), b2, p["mb2"], p["mb2"] * l2**2 / 12.0),
        Body(Px, Py, zero, p["mP"], zero),
    )


def constraint(Q, p):
    b1, b2, t1, t2 = Q[0], Q[1], Q[2], Q[3]
    return jnp.stack([
        p["a1"] * jnp.cos(t1) + p["b1"] * jnp.cos(b1) - p["d"] - p["a2"] * jnp.cos(t2) - p["b2"] * jnp.cos(b2),
        p["a1"] * jnp.sin(t1) + p["b1"] * jnp.sin(b1) - p["a2"] * jnp.sin(t2) - p["b2"] * jnp.sin(b2),
    ])


def dependent(q, p):
    """Direct kinematics ``[β1, β2] = σ(θ1, θ2)`` in the assembly mode ``p["mode"]`` [rad] (NaN where P does not exist)."""
    t1, t2 = q[0], q[1]
    Ax, Ay = p["a1"] * jnp.cos(t1), p["a1"] * jnp.sin(t1)
    Bx, By = p["d"] + p["a2"] * jnp.cos(t2), p["a2"] * jnp.sin(t2)
    ex, ey = Bx - Ax, By - Ay
    c2 = ex**2 + ey**2
    alpha = jnp.arccos((p["b1"] ** 2 + c2 - p["b2"] ** 2) / (2.0 * p["b1"] * jnp.sqrt(c2)))
    beta1 = jnp.arctan2(ey, ex) + p["mode"] * alpha
    Px, Py = Ax + p["b1"] * jnp.cos(beta1), Ay + p["b1"] * jnp.sin(beta1)
    beta2 = jnp.arctan2(Py - By, Px - Bx)
    return jnp.stack([beta1, beta2])


def points(Q, p):
    b1, t1, t2 = Q[0], Q[2], Q[3]
    zero = jnp.zeros_like(t1)
    A = (p["a1"] * jnp.cos(t1), p["a1"] * jnp.sin(t1))
    B = (p["d"] + p["a2"] * jnp.cos(t2), p["a2"] * jnp.sin(t2))
    return {
        "O1": (zero, zero),
        "A": A,
        "P": (A[0] + p["b1"] * jnp.cos(b1), A[1] + p["b1"] * jnp.sin(b1)),
        "B": B,
        "O2": (p["d"] + zero, zero),
    }


def end_effector(Q, p):
    """The end-effector pin P ``(x, y)`` [m] at full coordinates ``Q``."""
    return jnp.stack(points(Q, p)["P"])


def _ik(P, p, elbows, atan2, acos, sqrt):
    out = []
    for (ox, a, b, s) in ((0.0, p["a1"], p["b1"], elbows[0]), (p["d"], p["a2"], p["b2"], elbows[1])):
        dx, dy = P[0] - ox, P[1]
        r2 = dx**2 + dy**2
        out.append(atan2(dy, dx) + s * acos((a**2 + r2 - b**2) / (2.0 * a * sqrt(r2))))
    return out


def inverse_kinematics(P, p, elbows=ELBOWS):
    """``q = [θ1, θ2]`` [rad] placing the end effector at ``P = (x, y)`` [m] in the working mode ``elbows``.

    ``θ_i = atan2(P − O_i) + s_i acos((a_i² + r_i² − b_i²) / (2 a_i r_i))`` with ``r_i = |P − O_i|``; NaN where
    P is out of reach of leg i (``r_i > a_i + b_i`` or ``< |a_i − b_i|``; its boundary is a serial
    singularity).  Traceable and differentiable (a Cartesian path's joint reference: :func:`joint_path`).
    """
    return jnp.stack(_ik(P, p, elbows, jnp.arctan2, jnp.arccos, jnp.sqrt))


def joint_path(path, p, elbows=ELBOWS):
    """``t ↦ q_d(t) = inverse_kinematics(path(t))``: a joint-space reference from an end-effector path.

    ``path(t) -> (x, y)`` [m] at time ``t`` [s]; use it with :func:`jaxmech.reference.trajectory`, which
    takes ``q̇_d, q̈_d`` by forward-mode differentiation.
    """
    return lambda t: inverse_kinematics(path(t), p, elbows)


def _ik_float(P, elbows=ELBOWS):
    """:func:`inverse_kinematics` of the defaults in plain floats (the declared default move)."""
    return tuple(_ik(P, DEFAULTS, elbows, math.atan2, math.acos, math.sqrt))


def validate(p):
    require_positive("five_bar", p, ("d", "a1", "a2", "b1", "b2", "ma1", "ma2", "mb1", "mb2", "mP"))
    if p["mode"] not in MODES:
        raise ValueError(f"five_bar: mode={p['mode']} must be +1 (P left of A→B) or -1 (P right of A→B)")
    reach = p["a1"] + p["b1"] + p["a2"] + p["b2"]
    if not p["d"] < reach:
        raise ValueError(f"five_bar: d={p['d']} is not below a1 + b1 + a2 + b2 = {reach}: the loop can never close")


def assembles(q, p):
    t1, t2 = q[0], q[1]
    ex = p["d"] + p["a2"] * jnp.cos(t2) - p["a1"] * jnp.cos(t1)
    ey = p["a2"] * jnp.sin(t2) - p["a1"] * jnp.sin(t1)
    c = jnp.sqrt(ex**2 + ey**2)
    return (c < p["b1"] + p["b2"]) & (c > jnp.abs(p["b1"] - p["b2"]))


GEOMETRY = Geometry(
    name="five_bar",
    coordinates=("beta1", "beta2", "theta1", "theta2"),
    n_dependent=2,
    defaults=DEFAULTS,
    masses=("ma1", "ma2", "mb1", "mb2", "mP"),
    bodies=bodies,
    constraint=constraint,
    dependent=dependent,
    points=points,
    sliders=(),
    guide_rows=(),
    links=(("O1", "A"), ("A", "P"), ("O2", "B"), ("B", "P"), ("O1", "O2")),
    validate=validate,
    assembles=assembles,
    q0=_ik_float(P_START),
    q_target=_ik_float(P_TARGET),
    lengths=("d", "a1", "a2", "b1", "b2"),
    description="five-bar parallel robot (not in the paper): cranks θ1, θ2 drive the end-effector pin P (2 DOF)",
)
