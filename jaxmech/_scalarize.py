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


def scalarize(fun):
    """``fun`` with its arithmetic unrolled to scalars (see the module docstring); same signature and values."""

    def wrapped(*args):
        flat, in_tree = jax.tree_util.tree_flatten(args)
        flat = [jnp.asarray(x) for x in flat]

        def flat_fun(*xs):
            return fun(*jax.tree_util.tree_unflatten(in_tree, list(xs)))

        closed, out_shape = jax.make_jaxpr(flat_fun, return_shape=True)(*flat)
        out_tree = jax.tree_util.tree_structure(out_shape)
        outer = getattr(_local, "cache", None)
        _local.cache = {}
        try:
            outs = _eval_jaxpr(closed.jaxpr, closed.consts, [_to_scalars(x) for x in flat])
        except Unsupported:
            return fun(*args)
        finally:
            _local.cache = outer
        return jax.tree_util.tree_unflatten(out_tree, [_from_scalars(o, v.aval) for o, v in zip(outs, closed.jaxpr.outvars)])

    return wrapped


def scalarize_vjp(fun, forward=None):
    """``forward`` (default ``scalarize(fun)``) with a custom VJP: the scalarised ``jax.vjp`` of ``fun``.

    For reverse mode through a long scan.  Differentiating the scalarised function directly saves
    every scalar intermediate of each call as a residual and transposes the scalar graph as JAX
    builds it; inside a scan (the RK4 stages, the steps) each residual becomes a stacked buffer
    written and read by its own small kernel.  Here the residuals are the call's inputs alone
    (a loop-invariant input such as the gains is not stacked), and the backward pass is one
    scalarised function: the primal recomputed and transposed together, constants folded and
    common subexpressions shared, which XLA fuses like the forward pass.  Only what is needed is
    computed: outputs whose cotangent is symbolically zero (the loss does not read them) and
    inputs that are not differentiated (the plant's parameters, the time) are left out of the
    backward function.

    The result supports reverse mode (``grad``, ``vjp``) and ``vmap`` but not forward mode
    (``jvp``/``jacfwd``): JAX cannot push tangents through a ``custom_vjp``.
    """
    forward = forward or scalarize(fun)

    @jax.custom_vjp
    def f(*args):
        return forward(*args)

    primal = jax.custom_derivatives.CustomVJPPrimal

    def fwd(*args):  # with symbolic_zeros, each leaf of args arrives as a CustomVJPPrimal(value, perturbed)
        leaves, tree = jax.tree_util.tree_flatten(args, is_leaf=lambda x: isinstance(x, primal))
        values = [a.value for a in leaves]
        # which inputs are differentiated, kept static in the residuals' structure (None: not perturbed)
        marks = [np.zeros((0,)) if a.perturbed else None for a in leaves]
        args = jax.tree_util.tree_unflatten(tree, values)
        return forward(*args), (args, tuple(marks))  # a plain tuple: None entries survive as structure

    def bwd(res, ct):
        args, marks = res
        values, tree = jax.tree_util.tree_flatten(args)
        flat = jax.tree_util.tree_leaves(ct, is_leaf=lambda x: isinstance(x, jax.custom_derivatives.SymbolicZero))
        live = [not isinstance(c, jax.custom_derivatives.SymbolicZero) for c in flat]
        wanted = [m is not None for m in marks]
        fixed = [v for v, w in zip(values, wanted) if not w]

        def pullback(varying, fixed, cts):
            def picked(*var):  # fun of the perturbed inputs, to its outputs with a non-zero cotangent
                it_var, it_fixed = iter(var), iter(fixed)
                leaves = [next(it_var) if w else next(it_fixed) for w in wanted]
                out = jax.tree_util.tree_leaves(fun(*jax.tree_util.tree_unflatten(tree, leaves)))
                return [x for x, keep in zip(out, live) if keep]

            return jax.vjp(picked, *varying)[1](cts)

        varying = [v for v, w in zip(values, wanted) if w]
        grads = iter(scalarize(pullback)(varying, fixed, [c for c, keep in zip(flat, live) if keep]))
        cotangents = [next(grads) if w else None for w in wanted]  # None: a zero cotangent
        return tuple(jax.tree_util.tree_unflatten(tree, cotangents))

    f.defvjp(fwd, bwd, symbolic_zeros=True)
    return f


def split_leaves(tree):
    """``(parts, rebuild)``: every array leaf of more than one element as a tuple of its elements.

    For a function under :func:`scalarize_vjp` inside a loop: split once outside the loop, its
    inputs' cotangents are scalars.  A vector input (a schedule's coefficients) otherwise has a
    vector cotangent that XLA assembles in each iteration as one concatenate fusion, evaluating
    the expression behind each element separately (measured: the backward pass of the slider-crank
    with an 8-coefficient schedule 131 µs against 57 µs split, B = 16).  ``rebuild(parts)`` is
    ``tree`` again (inside :func:`scalarize` the stacking is bookkeeping).
    """
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    shapes = [np.shape(x) for x in leaves]
    split = [len(sh) > 0 and math.prod(sh) > 1 for sh in shapes]
    parts = tuple(tuple(jnp.unstack(jnp.reshape(x, (-1,)))) if s else x for x, s in zip(leaves, split))

    def rebuild(parts):
        leaves = [jnp.stack(p).reshape(sh) if s else p for p, sh, s in zip(parts, shapes, split)]
        return jax.tree_util.tree_unflatten(treedef, leaves)

    return parts, rebuild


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
        key = (prim.name, None if params is None else tuple(sorted(params.items())), tuple(_key(a) for a in args))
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
                return lax.neg(b)
        elif name == "div" and _is_const(b) and b == 1:
            return a
    if name == "select_n" and _is_const(args[0]):
        return args[1 + int(args[0])]
    if name in _TRIG:
        # materialised once: otherwise XLA copies the polynomial into every fusion that reads it
        return lax.optimization_barrier(_TRIG[name](*args))
    if name == "add_any":
        return lax.add(*args)
    args = [jnp.asarray(a, dtype=np.asarray(a).dtype) if _is_const(a) else a for a in args]
    if params is None:  # an operation of this module's own (not a jaxpr equation)
        return _LAX[name](*args)
    return prim.bind(*args, **params)


def _elementwise(eqn, ins):
    shape = eqn.outvars[0].aval.shape
    dtype = eqn.outvars[0].aval.dtype
    ins = [np.broadcast_to(x, shape) for x in ins]
    return _obj(shape, [_apply(eqn.primitive, eqn.params, [x[idx] for x in ins], dtype) for idx in np.ndindex(shape)])


_TRIG = {"sin": trig.sin, "cos": trig.cos, "asin": trig.arcsin, "acos": trig.arccos, "atan2": trig.arctan2}
_LAX = {"add": lax.add, "mul": lax.mul, "max": lax.max, "min": lax.min, "select_n": lax.select_n}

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
