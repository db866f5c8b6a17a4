"""Evaluate a traced jaxpr with numpy, one equation at a time (a test utility).

The exactness tests compare two implementations over hundreds of configurations: traced once,
they are tens of thousands of small array operations, which XLA takes minutes to compile and
jax's op-by-op mode seconds to dispatch.  numpy runs them in a fraction of a second with the
same float64 arithmetic (IEEE operations, libm's transcendental functions).  Primitives without
a rule here are bound with jax itself, so nothing is silently skipped.
"""

from __future__ import annotations

import numpy as np
from jax.extend import core as jex_core


def _broadcast_in_dim(x, shape, broadcast_dimensions, **_):
    expanded = [1] * len(shape)
    for d, size in zip(broadcast_dimensions, np.shape(x)):
        expanded[d] = size
    return np.broadcast_to(np.reshape(x, expanded), shape)


def _dot_general(a, b, dimension_numbers, preferred_element_type=None, **_):
    (lc, rc), (lb, rb) = dimension_numbers
    lf = [d for d in range(a.ndim) if d not in lc and d not in lb]
    rf = [d for d in range(b.ndim) if d not in rc and d not in rb]
    a2 = np.transpose(a, [*lb, *lf, *lc])
    b2 = np.transpose(b, [*rb, *rf, *rc])
    nb, nc = len(lb), len(lc)
    batch = tuple(a2.shape[:nb])
    free_a, free_b, contract = a2.shape[nb:a2.ndim - nc], b2.shape[nb:b2.ndim - nc], a2.shape[a2.ndim - nc:]
    size = lambda dims: int(np.prod(dims, dtype=np.int64))  # noqa: E731
    a3 = a2.reshape(batch + (size(free_a), size(contract)))
    b3 = b2.reshape(batch + (size(free_b), size(contract)))
    out = np.matmul(a3, np.swapaxes(b3, -1, -2)).reshape(batch + tuple(free_a) + tuple(free_b))
    return out if preferred_element_type is None else out.astype(preferred_element_type)


def _pad(x, value, padding_config):
    out = x
    for axis, (lo, hi, interior) in enumerate(padding_config):
        if interior:
            n = out.shape[axis]
            shape = list(out.shape)
            shape[axis] = n + (n - 1) * interior if n else 0
            spread = np.full(shape, value, out.dtype)
            idx = [slice(None)] * out.ndim
            idx[axis] = slice(None, None, interior + 1)
            spread[tuple(idx)] = out
            out = spread
        for amount, at_end in ((lo, False), (hi, True)):
            if amount > 0:
                shape = list(out.shape)
                shape[axis] = amount
                block = np.full(shape, value, out.dtype)
                out = np.concatenate([out, block] if at_end else [block, out], axis=axis)
            elif amount < 0:
                idx = [slice(None)] * out.ndim
                idx[axis] = slice(None, amount) if at_end else slice(-amount, None)
                out = out[tuple(idx)]
    return out


def _iota(dtype, shape, dimension, **_):
    values = np.arange(shape[dimension], dtype=dtype)
    expanded = [1] * len(shape)
    expanded[dimension] = -1
    return np.broadcast_to(values.reshape(expanded), shape)


def _split(x, sizes, axis):
    return np.split(x, np.cumsum([int(s) for s in sizes])[:-1], axis=axis)


def _integer_pow(x, y):
    return x ** y if y >= 0 else 1.0 / x ** (-y)


def _slice(x, start_indices, limit_indices, strides):
    return x[tuple(slice(s, e, st) for s, e, st in zip(start_indices, limit_indices, strides or [1] * x.ndim))]


_RULES = {
    "add": np.add, "add_any": np.add, "sub": np.subtract, "mul": np.multiply, "div": np.divide, "neg": np.negative,
    "max": np.maximum, "min": np.minimum, "abs": np.abs, "sign": np.sign, "square": np.square, "sqrt": np.sqrt,
    "rsqrt": lambda x: 1.0 / np.sqrt(x), "tanh": np.tanh, "sin": np.sin, "cos": np.cos, "asin": np.arcsin,
    "acos": np.arccos, "atan2": np.arctan2, "exp": np.exp, "log": np.log, "floor": np.floor, "ceil": np.ceil,
    "eq": np.equal, "ne": np.not_equal, "lt": np.less, "le": np.less_equal, "gt": np.greater, "ge": np.greater_equal,
    "and": np.logical_and, "or": np.logical_or, "not": np.logical_not, "is_finite": np.isfinite,
    "select_n": lambda p, *cases: np.choose(np.asarray(p).astype(int), cases),
    "clamp": lambda lo, x, hi: np.clip(x, lo, hi),
    "integer_pow": _integer_pow,
    "convert_element_type": lambda x, new_dtype, **_: np.asarray(x).astype(new_dtype),
    "copy": lambda x: x, "copy_p": lambda x: x,
    "broadcast_in_dim": _broadcast_in_dim,
    "reshape": lambda x, new_sizes, **_: np.reshape(x, new_sizes),
    "squeeze": lambda x, dimensions: np.squeeze(x, axis=tuple(dimensions)),
    "expand_dims": lambda x, dimensions: np.expand_dims(x, tuple(dimensions)),
    "transpose": lambda x, permutation: np.transpose(x, permutation),
    "slice": _slice,
    "concatenate": lambda *xs, dimension: np.concatenate(xs, axis=dimension),
    "stack": lambda *xs, axis: np.stack(xs, axis=axis),
    "split": _split,
    "pad": _pad,
    "iota": _iota,
    "dot_general": _dot_general,
    "reduce_sum": lambda x, axes, **_: np.sum(x, axis=tuple(axes)),
    "reduce_max": lambda x, axes, **_: np.max(x, axis=tuple(axes)),
    "reduce_min": lambda x, axes, **_: np.min(x, axis=tuple(axes)),
}
_CALLS = {"jit": "jaxpr", "pjit": "jaxpr", "closed_call": "call_jaxpr", "custom_jvp_call": "call_jaxpr",
          "custom_vjp_call": "call_jaxpr"}


def eval_jaxpr(jaxpr, consts, *args):
    """The outputs of ``jaxpr`` (a ``jax.core.Jaxpr``) at ``args``, as numpy arrays."""
    env = {}

    def read(v):
        return np.asarray(v.val) if isinstance(v, jex_core.Literal) else env[v]

    for v, x in zip(jaxpr.constvars, consts):
        env[v] = np.asarray(x)
    for v, x in zip(jaxpr.invars, args):
        env[v] = np.asarray(x)
    for eqn in jaxpr.eqns:
        ins = [read(v) for v in eqn.invars]
        name = eqn.primitive.name
        if name in _CALLS:
            sub = eqn.params[_CALLS[name]]
            outs = eval_jaxpr(sub.jaxpr, sub.consts, *ins)
        else:
            params = {k: v for k, v in eqn.params.items() if k not in ("sharding", "accuracy", "out_sharding")}
            rule = _RULES.get(name)
            if rule is None:  # anything else: jax's own implementation
                outs = eqn.primitive.bind(*ins, **eqn.params)
            else:
                with np.errstate(all="ignore"):
                    outs = rule(*ins) if isinstance(rule, np.ufunc) else rule(*ins, **params)
            outs = list(outs) if eqn.primitive.multiple_results else [outs]
        for v, x in zip(eqn.outvars, outs):
            env[v] = np.asarray(x, dtype=v.aval.dtype)
    return [read(v) for v in jaxpr.outvars]


def evaluate(fn, *args):
    """``fn(*args)`` (pytrees in and out), traced once and run by :func:`eval_jaxpr`."""
    import jax

    closed, shape = jax.make_jaxpr(fn, return_shape=True)(*args)
    flat = eval_jaxpr(closed.jaxpr, closed.consts, *jax.tree_util.tree_leaves(args))
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(shape), flat)
