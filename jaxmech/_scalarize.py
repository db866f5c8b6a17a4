"""Re-express a small-array function as scalar operations, so that a batch of it fuses into a few loops.

The models' tensors are tiny (``3×3`` inertia matrices, ``2×3×3`` Christoffel symbols).
Under ``vmap`` each becomes a ``(B, 3, 3)`` array with the batch as its major axis, and
XLA:CPU runs every small ``dot``, ``stack`` and ``concatenate`` as its own kernel over
strided data — a right-hand side of the slider-crank is ~70 kernels (``benchmarks/run.py``,
"profile").  :func:`scalarize` traces a function once to a jaxpr, then evaluates that jaxpr
with every array held as a numpy object array of 0-d values.  Each ``dot_general`` becomes
explicit sums of products, each reshape/slice/concatenate mere bookkeeping, and what is
left is elementwise arithmetic on scalars: under ``vmap`` these are ``(B,)`` vectors that
XLA fuses into a few loops and vectorises.  On the way it

* folds constants: entries known at trace time (the identity block of ``L``, zeros of the
  Jacobians) stay numpy scalars, and ``0·x``, ``1·x``, ``x + 0`` are simplified away;
* computes each distinct scalar operation once (common subexpressions: the nested
  ``jacfwd`` of the Christoffel symbols asks for the same ``cos θ`` dozens of times);
* replaces ``sin``, ``cos``, ``asin``, ``acos`` and ``atan2`` by :mod:`jaxmech.trig`, which vectorises.

The result is the same function (same values to float64 round-off; ``0·x`` is taken as 0
even for non-finite ``x``), pure ``jnp`` code that ``jit``, ``vmap`` and ``grad`` compose
with.  Primitives without a rule here (e.g. ``gather``, a data-dependent ``while_loop``)
raise :class:`Unsupported`; :func:`scalarize` then falls back to the original function.
"""

from __future__ import annotations

import contextlib
import itertools
import math
import threading
from functools import reduce

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.extend import core as jex_core

from . import trig


class Unsupported(NotImplementedError):
    """The jaxpr holds a primitive that :func:`scalarize` has no rule for."""


@contextlib.contextmanager
def native_transcendentals():
    """Within this block :func:`scalarize` emits XLA's own ``sin``, ``cos``, ``asin``, ``acos``, ``atan2``
    (one instruction each) instead of :mod:`jaxmech.trig`'s polynomials: for counting a model's
    operations (``benchmarks/opcount.py``), not for speed (XLA:CPU calls libm once per element)."""
    before = getattr(_local, "native", False)
    _local.native = True
    try:
        yield
    finally:
        _local.native = before


def scalarize(fun):
    """``fun`` with its arithmetic unrolled to scalars (see the module docstring); same signature and values.

    On traced arguments (under ``jit``, ``vmap``, ``grad``) the scalar program is made once per function,
    argument structure and abstract values, kept in :data:`_PROGRAMS` as a jitted function and called after
    that (:class:`_Program`: one equation in the caller's trace, which XLA inlines).  The four stages of an
    RK4 step share one interpretation, and so do the traces of runs that differ only in what stays outside
    ``fun`` (horizon, decimation, integrator).
    A ``fun`` that closes over values, and calls with concrete arguments (whose values the interpreter
    folds in), are interpreted every time.
    """

    def wrapped(*args):
        flat, in_tree = jax.tree_util.tree_flatten(args)
        flat = [jnp.asarray(x) for x in flat]
        key = _program_key(fun, in_tree, flat)
        if key is None:
            outs, out_tree = _interpret(fun, in_tree, flat)
            if outs is None:
                return fun(*args)
            return jax.tree_util.tree_unflatten(out_tree, outs)
        program = _PROGRAMS.get(key)
        if program is None:
            program = _PROGRAMS[key] = _Program(fun, in_tree)
            if len(_PROGRAMS) > _MAX_PROGRAMS:
                del _PROGRAMS[next(iter(_PROGRAMS))]
        if not program.supported:
            return fun(*args)
        try:
            outs = program.call(*flat)
        except Unsupported:  # met while tracing the program (its first call)
            program.supported = False
            return fun(*args)
        return jax.tree_util.tree_unflatten(program.out_tree, outs)

    return wrapped


_PROGRAMS: dict = {}
"""The scalar programs :func:`scalarize` made, ``(fun, argument tree, abstract values, native) -> _Program``; at most
:data:`_MAX_PROGRAMS`, the oldest dropped first."""

_MAX_PROGRAMS = 256


class _Program:
    """``fun`` interpreted to scalar operations as a jitted function of the flat arguments.  ``jit`` traces it (runs
    the interpreter) on the first call and keeps the trace: a later call is one equation in the caller's trace,
    its transformations (``vmap``, ``jvp``, transposition) cached by JAX, and XLA inlines it."""

    def __init__(self, fun, in_tree):
        self.supported = True
        self.out_tree = None

        def program(*xs):
            outs, self.out_tree = _interpret(fun, in_tree, list(xs))
            if outs is None:
                raise Unsupported(getattr(fun, "__name__", "fun"))
            return outs

        self.call = jax.jit(program)


def _program_key(fun, in_tree, flat):
    """The memo key of a call, or ``None`` when it is not memoised: a concrete argument, a closure, or an
    unhashable piece of static structure."""
    if getattr(fun, "__closure__", None) or not all(isinstance(x, jax.core.Tracer) for x in flat):
        return None
    key = (fun, in_tree, tuple(jax.typeof(x) for x in flat), getattr(_local, "native", False))
    try:
        hash(key)
    except TypeError:
        return None
    return key


def _interpret(fun, in_tree, flat):
    """``(scalar outputs as arrays, output tree)`` of ``fun`` interpreted on ``flat``; ``(None, None)`` if unsupported."""

    def flat_fun(*xs):
        return fun(*jax.tree_util.tree_unflatten(in_tree, list(xs)))

    closed, out_shape = jax.make_jaxpr(flat_fun, return_shape=True)(*flat)
    outer = getattr(_local, "cache", None)
    _local.cache = {}
    try:
        outs = _eval_jaxpr(closed.jaxpr, closed.consts, [_to_scalars(x) for x in flat])
    except Unsupported:
        return None, None
    finally:
        _local.cache = outer
    return ([_from_scalars(o, v.aval) for o, v in zip(outs, closed.jaxpr.outvars)],
            jax.tree_util.tree_structure(out_shape))


# ---------------------------------------------------------------------------------------
# Values: numpy object arrays of 0-d jax values (traced) or numpy scalars (known constants)
# ---------------------------------------------------------------------------------------


def _is_const(x) -> bool:
    return isinstance(x, (np.generic, np.ndarray))


def _obj(shape, items=None) -> np.ndarray:
    out = np.empty(shape, dtype=object)
    if items is not None:
        for idx, item in zip(np.ndindex(shape), items):
            out[idx] = item
    return out


def _to_scalars(x) -> np.ndarray:
    if isinstance(x, jax.core.Tracer):
        return _obj(x.shape, jnp.unstack(x.reshape(-1)) if x.size else [])
    x = np.asarray(x)
    return _obj(x.shape, [v for v in x.reshape(-1)])


def _from_scalars(o: np.ndarray, aval) -> jax.Array:
    items = [jnp.asarray(v, aval.dtype) for v in o.reshape(-1)]
    if not items:
        return jnp.zeros(aval.shape, aval.dtype)
    return jnp.stack(items).reshape(aval.shape)


# ---------------------------------------------------------------------------------------
# The interpreter
# ---------------------------------------------------------------------------------------


def _eval_jaxpr(jaxpr, consts, args):
    env = {}

    def read(v):
        return _obj((), [np.asarray(v.val, v.aval.dtype)[()]]) if isinstance(v, jex_core.Literal) else env[v]

    for v, c in zip(jaxpr.constvars, consts):
        env[v] = _to_scalars(c)
    for v, a in zip(jaxpr.invars, args):
        env[v] = a
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if name in _ELEMENTWISE:
            outs = [_elementwise(eqn, ins)]
        elif name in _RULES:
            outs = _RULES[name](eqn, *ins)
            outs = outs if eqn.primitive.multiple_results else [outs]
        else:
            raise Unsupported(name)
        for v, o in zip(eqn.outvars, outs):
            env[v] = o
    return [read(v) for v in jaxpr.outvars]


def _zero(dtype):
    return np.zeros((), dtype)[()]


_local = threading.local()  # the common-subexpression table of the scalarize call being traced


def _key(x):
    return ("c", x.item(), str(x.dtype)) if _is_const(x) else ("v", id(x))


def _apply(prim, params, args, dtype):
    """One scalar operation, memoised on its operands (so each ``sin θ`` is computed once)."""
    try:
        key = (prim.name, tuple(sorted(params.items())) if params else None, tuple(_key(a) for a in args))
        hash(key)
    except TypeError:  # an unhashable parameter: no memo
        return _apply_new(prim, params, args, dtype)
    hit = _local.cache.get(key)
    if hit is None:
        hit = _local.cache[key] = (_apply_new(prim, params, args, dtype), args)  # args kept alive: ids stay unique
    return hit[0]


def _apply_new(prim, params, args, dtype):
    """One scalar operation, with constants folded and trivial products skipped."""
    name = prim.name
    if all(_is_const(a) for a in args):
        folded = _fold_on_host(name, params, args, dtype)
        if folded is not None:
            return folded
        with jax.ensure_compile_time_eval():
            consts = [jnp.asarray(a) for a in args]
            value = _LAX[name](*consts) if params is None else prim.bind(*consts, **params)
            return np.asarray(value, dtype)[()]
    if name in ("mul", "add", "add_any", "sub", "div"):
        a, b = args
        if name == "mul":
            if (_is_const(a) and a == 0) or (_is_const(b) and b == 0):
                return _zero(dtype)
            if _is_const(a) and a == 1:
                return b
            if _is_const(b) and b == 1:
                return a
        elif name in ("add", "add_any"):
            if _is_const(a) and a == 0:
                return b
            if _is_const(b) and b == 0:
                return a
        elif name == "sub":
            if _is_const(b) and b == 0:
                return a
            if _is_const(a) and a == 0:
                return _op("neg", b)
        elif name == "div" and _is_const(b) and b == 1:
            return a
        # signs folded exactly (IEEE negation is exact): −1·x = −x, (−a)(−b) = ab, a + (−c) = a − c, a − (−c) = a + c
        na, nb = _negated(a), _negated(b)
        if name == "mul":
            if _is_const(a) and a == -1:
                return _op("neg", b)
            if _is_const(b) and b == -1:
                return _op("neg", a)
            if na is not None and nb is not None:
                return _op("mul", na, nb)
        elif name in ("add", "add_any"):
            if nb is not None:
                return _op("sub", a, nb)
            if na is not None:
                return _op("sub", b, na)
        elif name == "sub" and nb is not None:
            return _op("add", a, nb)
        elif name == "div" and na is not None and nb is not None:
            return _op("div", na, nb)
        if name == "div" and np.issubdtype(dtype, np.floating) and not (_is_const(a) and a == 1):
            # x/y as x·(1/y), the reciprocal shared by every quotient of y (1 ulp of rounding more): a
            # reciprocal of a parameter is one scalar operation per batch, not a division per sample, and
            # fewer divisions mean fewer of the kernel boundaries XLA:CPU draws at them
            return _op("mul", a, _op("div", np.ones((), dtype)[()], b))
    if name == "neg" and _negated(args[0]) is not None:
        return _negated(args[0])
    if name == "is_finite":
        # exact: asin u and acos u are finite iff |u| ≤ 1, atan2(y, w) iff neither is NaN (its value unneeded)
        origin = _local.cache.get(("origin", id(args[0])))
        if origin is not None and origin[0] in ("asin", "acos"):
            return _op("le", _op("abs", origin[1][0]), np.ones((), origin[1][0].dtype)[()])
        if origin is not None and origin[0] == "atan2":
            y, w = origin[1]
            return _op("and", _op("eq", y, y), _op("eq", w, w))
    if name in ("convert_element_type", "copy", "copy_p") and (name != "convert_element_type"
                                                               or args[0].dtype == params["new_dtype"]):
        return args[0]  # a no-op on a scalar (a weak type made strong): keep the value, and what made it
    if name == "select_n" and _is_const(args[0]):
        return args[1 + int(args[0])]
    if name in ("sin", "cos"):
        return _sin_cos(args[0], dtype)[0 if name == "sin" else 1]
    if name in _TRIG and not getattr(_local, "native", False):
        return _made(name, args, _TRIG[name](*args))
    if name == "add_any":
        return _made("add", args, lax.add(*args))
    operands = [jnp.asarray(a, dtype=np.asarray(a).dtype) if _is_const(a) else a for a in args]
    if params is None:  # an operation of this module's own (not a jaxpr equation)
        return _made(name, args, _LAX[name](*operands))
    return _made(name, args, prim.bind(*operands, **params))


_HOST_FOLD = {"add": np.add, "add_any": np.add, "sub": np.subtract, "mul": np.multiply, "div": np.divide,
              "neg": np.negative, "sqrt": np.sqrt, "abs": np.abs, "eq": np.equal, "ne": np.not_equal, "lt": np.less,
              "le": np.less_equal, "gt": np.greater, "ge": np.greater_equal, "and": np.logical_and,
              "or": np.logical_or, "not": np.logical_not}
"""Operations on constants that numpy evaluates as XLA does (IEEE 754 floating point, correctly rounded; integers
wrapping), folded without compiling a one-operation XLA program for each."""

_HOST_FOLD_INT = {"add", "add_any", "sub", "mul", "neg", "eq", "ne", "lt", "le", "gt", "ge"}  # no integer division
_HOST_FOLD_BOOL = {"eq", "ne", "and", "or", "not"}


def _fold_on_host(name, params, args, dtype):
    """``name(*args)`` on constants of one dtype computed by numpy, or ``None`` (then XLA folds it).  Only the
    operations of :data:`_HOST_FOLD` without parameters, and no subnormal float operand or result (XLA:CPU flushes
    those); a ``convert_element_type`` that rounds the same in both (not float to integer)."""
    if name == "convert_element_type":
        (a,) = args
        new = np.dtype(params["new_dtype"])
        if (not isinstance(a, np.generic) or (np.issubdtype(a.dtype, np.floating) and not np.issubdtype(new, np.floating))
                or _subnormal(a) or np.issubdtype(new, np.complexfloating) or np.issubdtype(a.dtype, np.complexfloating)):
            return None
        value = np.asarray(a).astype(new)[()]
        return None if _subnormal(value) else value
    fn = _HOST_FOLD.get(name)
    if fn is None or params or not all(isinstance(a, np.generic) and a.dtype == args[0].dtype for a in args):
        return None
    kind = args[0].dtype
    if np.issubdtype(kind, np.floating):
        if name in ("and", "or", "not") or any(_subnormal(a) for a in args):
            return None
    elif np.issubdtype(kind, np.integer):
        if name not in _HOST_FOLD_INT:
            return None
    elif kind != np.bool_ or name not in _HOST_FOLD_BOOL:
        return None
    with np.errstate(all="ignore"):
        value = fn(*args)
    if _subnormal(value):
        return None
    return np.asarray(value, dtype)[()]


def _subnormal(x) -> bool:
    return bool(np.issubdtype(x.dtype, np.floating) and x != 0 and abs(x) < np.finfo(x.dtype).tiny)


def _made(name, args, out):
    """``out``, a value just computed from ``args``: remembered for the rewrites that look at producers."""
    if name in _ORIGINS:
        _local.cache[("origin", id(out))] = (name, args)
    return out


# ---------------------------------------------------------------------------------------
# sin and cos: one reduction per angle, and none for angles whose sine and cosine are algebraic
# ---------------------------------------------------------------------------------------

_ORIGINS = {"asin", "acos", "atan2", "neg", "add", "add_any", "sub"}  # results whose producer the trig rewrites look at


def _op(name, *args):
    """One scalar operation of this module's own, through :func:`_apply` (folded, memoised)."""
    if name in ("le", "lt", "eq", "and"):
        dtype = np.dtype(bool)
    else:
        operands = args[1:] if name == "select_n" else args
        dtype = np.result_type(*(np.asarray(a).dtype if _is_const(a) else a.dtype for a in operands))
    return _apply(_PRIMS[name], None, list(args), dtype)


def _negated(x):
    """``y`` when ``x = −y`` was made here, else ``None``."""
    if _is_const(x):
        return None
    origin = _local.cache.get(("origin", id(x)))
    return origin[1][0] if origin is not None and origin[0] == "neg" else None


def _cheap(x) -> bool:
    """Whether ``sin x`` and ``cos x`` cost no polynomial: constants, known pairs, inverse-trig results."""
    if _is_const(x) or ("sincos", id(x)) in _local.cache:
        return True
    origin = _local.cache.get(("origin", id(x)))
    return origin is not None and (origin[0] in ("asin", "acos", "atan2") or (origin[0] == "neg" and _cheap(origin[1][0])))


def _sin_cos(x, dtype):
    """``(sin x, cos x)``, memoised per ``x``, by exact identities where ``x``'s producer allows.

    * ``x = asin u``: ``(u, √((1−u)(1+u)))``; ``x = acos u``: ``(√((1−u)(1+u)), u)`` (NaN for ``|u| > 1``, as
      the inverse functions);
    * ``x = atan2(y, w)``: ``(y/r, w/r)`` with ``r = √(w² + y²)`` (``r = 0``: ``(y, ±1)``, as ``atan2`` there);
    * ``x = −a``: ``(−sin a, cos a)``; ``x = a ± b`` with the pair of ``a`` or of ``b`` cheap: the addition theorems;
    * otherwise :func:`jaxmech.trig.sin_cos`, one Cody–Waite reduction for both.

    The identities hold exactly; in floating point they agree with the functions to a few ulp, and a
    mechanism whose dependent angles come from ``asin``/``acos``/``atan2`` needs no polynomial for them.
    """
    if _is_const(x):
        with jax.ensure_compile_time_eval():
            v = jnp.asarray(x)
            return np.asarray(lax.sin(v), dtype)[()], np.asarray(lax.cos(v), dtype)[()]
    key = ("sincos", id(x))
    hit = _local.cache.get(key)
    if hit is not None:
        return hit[0]
    one = np.ones((), dtype)[()]
    origin = _local.cache.get(("origin", id(x)))
    pair = None
    if origin is not None:
        op, args = origin
        if op in ("asin", "acos"):
            u = args[0]
            root = _op("sqrt", _op("mul", _op("sub", one, u), _op("add", one, u)))
            inside = _op("select_n", _op("le", _op("abs", u), one), np.asarray(np.nan, dtype)[()], u)
            pair = (inside, root) if op == "asin" else (root, inside)
        elif op == "atan2":
            y, w = args
            # scaled by a power of two (exact) where w² + y² would underflow or overflow
            size = _op("max", _op("abs", w), _op("abs", y))
            scale = _op("select_n", _op("lt", size, np.asarray(2.0 ** -500, dtype)[()]), one,
                        np.asarray(2.0 ** 600, dtype)[()])
            scale = _op("select_n", _op("lt", np.asarray(2.0 ** 500, dtype)[()], size), scale,
                        np.asarray(2.0 ** -600, dtype)[()])
            y, w = _op("mul", y, scale), _op("mul", w, scale)
            r = _op("sqrt", _op("add", _op("mul", w, w), _op("mul", y, y)))
            zero_r = _op("eq", r, _zero(dtype))
            r_safe = _op("select_n", zero_r, r, one)
            # atan2(±0, ±0) is ±0 or ±π: the cosine is the sign of w, −0 included (1/−0 = −∞)
            sign_w = _op("select_n", _op("lt", _op("div", one, w), _zero(dtype)), one, -one)
            pair = (_op("div", y, r_safe), _op("select_n", zero_r, _op("div", w, r_safe), sign_w))
        elif op == "neg":
            sa, ca = _sin_cos(args[0], dtype)
            pair = (_op("neg", sa), ca)
        elif op in ("add", "sub") and (_cheap(args[0]) or _cheap(args[1])):
            (sa, ca), (sb, cb) = _sin_cos(args[0], dtype), _sin_cos(args[1], dtype)
            if op == "add":
                pair = (_op("add", _op("mul", sa, cb), _op("mul", ca, sb)), _op("sub", _op("mul", ca, cb), _op("mul", sa, sb)))
            else:
                pair = (_op("sub", _op("mul", sa, cb), _op("mul", ca, sb)), _op("add", _op("mul", ca, cb), _op("mul", sa, sb)))
    if pair is None and getattr(_local, "native", False):
        pair = (lax.sin(x), lax.cos(x))
    if pair is None:
        pair = _materialised(trig.sin_cos(x), x)
    _local.cache[key] = (pair, x)
    return pair


def _materialised(values, x):
    """``values``, stacked and divided by a run-time 1 (``0·x + 1``: exact; NaN where ``x`` is not finite, as they are).

    XLA:CPU fuses a chain of cheap elementwise operations (a polynomial) into every kernel that reads
    it, copying it, and it drops ``optimization_barrier`` before fusion.  A floating-point division is
    "expensive" and never copied: the stack of values it divides is computed once, by one kernel, and
    read from memory by the rest (measured: the quick-return's right-hand side computed the crank's
    sine and cosine in six kernels without it).
    """
    stacked = _divided_by_one(jnp.stack(values), _run_time_one(x))  # one kernel writes them all
    return tuple(stacked[i] for i in range(len(values)))


def materialised(x):
    """``x / (0·x + 1)``: the same values (NaN where ``x`` is infinite), computed once.

    For the output of a fused function that several kernels read (the right-hand side inside an
    unrolled RK4 step): XLA:CPU would otherwise copy its cheap arithmetic into each of them.  Its
    derivatives are materialised the same way (:func:`_divided_by_one`).
    """
    return _divided_by_one(x, _run_time_one(x))


def materialised_tree(tree):
    """:func:`materialised` of every leaf of ``tree`` (one dtype) at once: one kernel computes them all."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    flat = materialised(jnp.concatenate([jnp.ravel(x) for x in leaves]))
    cuts = np.cumsum([x.size for x in leaves])[:-1]
    return jax.tree_util.tree_unflatten(treedef, [part.reshape(x.shape) for part, x in zip(jnp.split(flat, cuts), leaves)])


def _run_time_one(x):
    """``0·x + 1``: a 1 that XLA cannot fold (NaN where ``x`` is not finite)."""
    return lax.add(lax.mul(x, jnp.zeros((), x.dtype)), jnp.ones((), x.dtype))


@jax.custom_jvp
def _divided_by_one(values, one):
    """``values / one`` for a run-time ``one`` (:func:`_run_time_one`), whose tangent and cotangent are divided by
    it as well, so that they too are computed once.  Without this rule the tangent of a division,
    ``ṫ/one − values·(0·ẋ)/one²``, ends in a cheap sum that XLA copies into every reader, with the whole
    tangent computation behind it (measured, ``benchmarks/run.py --only gradient``, slider-crank, 3 gains, 256
    fused 500-step rollouts: ``jacfwd`` 17.4× → 13.1× the forward rollout, checkpointed reverse mode 11.8× → 6.9×;
    one ``jvp`` went from about 6× to 2.5× the forward's fused operations per step)."""
    return values / one


@_divided_by_one.defjvp
def _divided_by_one_jvp(primals, tangents):
    values, one = primals
    return values / one, tangents[0] / one  # d(one) = 0·ẋ is zero wherever ``one`` is finite


def _elementwise(eqn, ins):
    shape = eqn.outvars[0].aval.shape
    dtype = eqn.outvars[0].aval.dtype
    ins = [np.broadcast_to(x, shape) for x in ins]
    return _obj(shape, [_apply(eqn.primitive, eqn.params, [x[idx] for x in ins], dtype) for idx in np.ndindex(shape)])


_TRIG = {"asin": trig.arcsin, "acos": trig.arccos, "atan2": trig.arctan2}  # sin and cos: _sin_cos
_LAX = {"add": lax.add, "mul": lax.mul, "max": lax.max, "min": lax.min, "select_n": lax.select_n, "sub": lax.sub,
        "div": lax.div, "neg": lax.neg, "abs": lax.abs, "sqrt": lax.sqrt, "le": lax.le, "lt": lax.lt, "eq": lax.eq,
        "and": lax.bitwise_and, "or": lax.bitwise_or}
_PRIMS = {"add": lax.add_p, "mul": lax.mul_p, "max": lax.max_p, "sub": lax.sub_p, "div": lax.div_p, "neg": lax.neg_p, "abs": lax.abs_p,
          "sqrt": lax.sqrt_p, "le": lax.le_p, "lt": lax.lt_p, "eq": lax.eq_p, "select_n": lax.select_n_p,
          "and": lax.and_p}

_ELEMENTWISE = {
    "abs", "acos", "acosh", "add", "add_any", "and", "asin", "asinh", "atan", "atan2", "atanh", "cbrt", "ceil",
    "clamp", "convert_element_type", "copy", "copy_p", "cos", "cosh", "div", "eq", "erf", "erf_inv", "erfc", "exp",
    "exp2", "expm1", "floor", "ge", "gt", "integer_pow", "is_finite", "le", "log", "log1p", "logistic", "lt", "max",
    "min", "mul", "ne", "neg", "nextafter", "not", "or", "pow", "rem", "round", "rsqrt", "select_n", "sign", "sin",
    "sinh", "sqrt", "square", "sub", "tan", "tanh", "xor", "reduce_precision",
}


def _binary(prim):
    def op(a, b):
        return _apply(prim, None, [a, b], np.result_type(*(np.asarray(x).dtype if _is_const(x) else x.dtype for x in (a, b))))

    return op


_add, _mul = _binary(lax.add_p), _binary(lax.mul_p)


def _sum(items, dtype):
    return reduce(_add, items, _zero(dtype))


def _dot_general(eqn, lhs, rhs):
    (lc, rc), (lb, rb) = eqn.params["dimension_numbers"]
    dtype = eqn.outvars[0].aval.dtype
    lf = [d for d in range(lhs.ndim) if d not in lc and d not in lb]
    rf = [d for d in range(rhs.ndim) if d not in rc and d not in rb]
    batch_shape = [lhs.shape[d] for d in lb]
    nb, nc = math.prod(batch_shape), math.prod(lhs.shape[d] for d in lc)
    nl, nr = math.prod(lhs.shape[d] for d in lf), math.prod(rhs.shape[d] for d in rf)
    L = np.transpose(lhs, [*lb, *lf, *lc]).reshape(nb, nl, nc)
    R = np.transpose(rhs, [*rb, *rf, *rc]).reshape(nb, nr, nc)
    out = _obj((nb, nl, nr))
    for b, i, j in itertools.product(range(nb), range(L.shape[1]), range(R.shape[1])):
        out[b, i, j] = _sum([_mul(L[b, i, k], R[b, j, k]) for k in range(nc)], dtype)
    return out.reshape(eqn.outvars[0].aval.shape)


def _reduce(op):
    def rule(eqn, x):
        axes = tuple(eqn.params["axes"])
        dtype = eqn.outvars[0].aval.dtype
        keep = [d for d in range(x.ndim) if d not in axes]
        flat = np.transpose(x, keep + list(axes)).reshape(math.prod(x.shape[d] for d in keep),
                                                           math.prod(x.shape[d] for d in axes))
        return _obj(eqn.outvars[0].aval.shape, [op(list(row), dtype) for row in flat])

    return rule


def _fold(prim):
    def combine(items, dtype):
        if not items:
            raise Unsupported(f"{prim.name} over an empty axis")
        return reduce(lambda a, b: _apply(prim, None, [a, b], dtype), items)

    return combine


def _broadcast_in_dim(eqn, x, *dyn):
    if dyn:
        raise Unsupported("dynamic broadcast_in_dim")
    shape, dims = eqn.params["shape"], eqn.params["broadcast_dimensions"]
    expanded = [1] * len(shape)
    for d, size in zip(dims, x.shape):
        expanded[d] = size
    return np.broadcast_to(x.reshape(expanded), shape)


def _pad(eqn, x, value):
    config = eqn.params["padding_config"]
    if any(interior for _, _, interior in config):
        raise Unsupported("interior padding")
    shape = eqn.outvars[0].aval.shape
    out = np.broadcast_to(value, shape).copy()
    src, dst = [], []
    for (lo, hi, _), n in zip(config, x.shape):
        lo, hi = int(lo), int(hi)
        src.append(slice(max(0, -lo), n - max(0, -hi)))
        dst.append(slice(max(0, lo), max(0, lo) + (n - max(0, -lo) - max(0, -hi))))
    out[tuple(dst)] = x[tuple(src)]
    return out


def _iota(eqn):
    p = eqn.params
    values = np.arange(p["shape"][p["dimension"]], dtype=p["dtype"])
    shape = [1] * len(p["shape"])
    shape[p["dimension"]] = -1
    arr = np.broadcast_to(values.reshape(shape), p["shape"])
    return _obj(arr.shape, [v for v in arr.reshape(-1)])


def _split(eqn, x):
    cuts = np.cumsum([int(s) for s in eqn.params["sizes"]])[:-1]
    return list(np.split(x, cuts, axis=eqn.params["axis"]))


def _call(key):
    def rule(eqn, *ins):
        closed = eqn.params[key]
        return _eval_jaxpr(closed.jaxpr, closed.consts, list(ins))

    return rule


def _scan(eqn, *ins):
    p = eqn.params
    body, length = p["jaxpr"], p["length"]
    if "num_consts" in p:
        nc, ncarry = p["num_consts"], p["num_carry"]
    else:  # jax >= 0.11: the operands are grouped by a flat tree (consts, carry, xs) instead of two counts
        nc, ncarry = (len(group) for group in p["ft_in"].unpack()[:2])
    consts, carry, xs = list(ins[:nc]), list(ins[nc:nc + ncarry]), list(ins[nc + ncarry:])
    ys = []
    order = range(length - 1, -1, -1) if p["reverse"] else range(length)
    for i in order:
        outs = _eval_jaxpr(body.jaxpr, body.consts, consts + carry + [x[i] for x in xs])
        carry, y = outs[:ncarry], outs[ncarry:]
        ys.append(y)
    if p["reverse"]:
        ys = ys[::-1]
    stacked = [np.stack([y[k] for y in ys]) if ys else _obj((0, *v.aval.shape[1:]))
               for k, v in enumerate(eqn.outvars[ncarry:])]
    return carry + stacked


def _cond(eqn, index, *ops):
    branches = eqn.params["branches"]
    i = index[()]
    if _is_const(i):
        b = branches[int(np.clip(i, 0, len(branches) - 1))]
        return _eval_jaxpr(b.jaxpr, b.consts, list(ops))
    results = [_eval_jaxpr(b.jaxpr, b.consts, list(ops)) for b in branches]
    outs = []
    for k, v in enumerate(eqn.outvars):
        cases = [r[k] for r in results]
        outs.append(_obj(v.aval.shape, [_apply(lax.select_n_p, None, [i, *[c[idx] for c in cases]], v.aval.dtype)
                                         for idx in np.ndindex(v.aval.shape)]))
    return outs


def _while(eqn, *ins):
    p = eqn.params
    cc, bc = p["cond_nconsts"], p["body_nconsts"]
    cconsts, bconsts, carry = list(ins[:cc]), list(ins[cc:cc + bc]), list(ins[cc + bc:])
    for _ in range(10_000):
        (go,) = _eval_jaxpr(p["cond_jaxpr"].jaxpr, p["cond_jaxpr"].consts, cconsts + carry)
        if not _is_const(go[()]):
            raise Unsupported("while_loop with a traced condition")
        if not go[()]:
            return carry
        carry = _eval_jaxpr(p["body_jaxpr"].jaxpr, p["body_jaxpr"].consts, bconsts + carry)
    raise Unsupported("while_loop longer than 10,000 iterations")


def _dynamic_slice(eqn, x, *starts):
    if not all(_is_const(s[()]) for s in starts):
        raise Unsupported("dynamic_slice at a traced index")
    sizes = eqn.params["slice_sizes"]
    idx = tuple(slice(int(np.clip(s[()], 0, n - k)), int(np.clip(s[()], 0, n - k)) + k)
                for s, n, k in zip(starts, x.shape, sizes))
    return x[idx]


_RULES = {
    "dot_general": _dot_general,
    "reduce_sum": _reduce(_sum),
    "reduce_max": _reduce(_fold(lax.max_p)),
    "reduce_min": _reduce(_fold(lax.min_p)),
    "reduce_prod": _reduce(_fold(lax.mul_p)),
    "reduce_and": _reduce(_fold(lax.and_p)),
    "reduce_or": _reduce(_fold(lax.or_p)),
    "broadcast_in_dim": _broadcast_in_dim,
    "reshape": lambda eqn, x, *dyn: x.reshape(eqn.params["new_sizes"]),
    "squeeze": lambda eqn, x: np.squeeze(x, axis=tuple(eqn.params["dimensions"])) if x.ndim else x,
    "expand_dims": lambda eqn, x: np.expand_dims(x, eqn.params["dimensions"]),
    "transpose": lambda eqn, x: np.transpose(x, eqn.params["permutation"]),
    "rev": lambda eqn, x: np.flip(x, axis=tuple(eqn.params["dimensions"])),
    "slice": lambda eqn, x: x[tuple(slice(s, e, st) for s, e, st in zip(
        eqn.params["start_indices"], eqn.params["limit_indices"], eqn.params["strides"] or [1] * x.ndim))],
    "concatenate": lambda eqn, *xs: np.concatenate(xs, axis=eqn.params["dimension"]),
    "stack": lambda eqn, *xs: np.stack(xs, axis=eqn.params["axis"]),
    "unstack": lambda eqn, x: [np.take(x, [i], axis=eqn.params["axis"]).reshape(np.delete(x.shape, eqn.params["axis"]))
                               for i in range(x.shape[eqn.params["axis"]])],  # 0-d object arrays, not bare elements
    "split": _split,
    "pad": _pad,
    "iota": _iota,
    "dynamic_slice": _dynamic_slice,
    "jit": _call("jaxpr"),
    "pjit": _call("jaxpr"),
    "closed_call": _call("call_jaxpr"),
    "custom_jvp_call": _call("call_jaxpr"),  # the primal; derivatives come from differentiating the result
    "custom_vjp_call": _call("call_jaxpr"),
    "scan": _scan,
    "cond": _cond,
    "while": _while,
    "sharding_constraint": lambda eqn, x: x,
    "optimization_barrier": lambda eqn, *xs: list(xs),
}
