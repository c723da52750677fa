"""A linear map with a hand-written transpose, under jit, grad, jvp and vmap.

Derivative rules in clothjax are ``jax.custom_jvp``, so that forward mode (``jacfwd``, which
optimistix's Levenberg–Marquardt uses) works. Reverse mode then transposes the rule's tangent
code, and for element code that transpose is slow on XLA:CPU. :func:`linear` lets a rule give
its tangent as a linear map *and* that map's transpose (:mod:`clothjax.forces_vjp`): forward
mode evaluates the map, reverse mode the transpose.

It is ``jax.custom_derivatives.linear_call`` with three rules registered on its primitive,
which JAX does not provide:

* batching: a batched call is a ``linear_call`` of the vmapped map and the vmapped transpose
  (unbatched residuals stay unbatched), so ``vmap`` of a gradient works;
* a derivative rule for residuals r that carry tangents (second derivatives such as
  ``jacfwd(jacfwd(...))`` or ``grad`` of a ``jvp``),

      d[T(r) l] = T(r) dl + (∂/∂r [T(r) l]) dr,

  the second term by autodiff of the map itself;
* a transpose for linear inputs that are known constants (they take no cotangent).

The rules need private JAX names (:mod:`clothjax.jax_private`). Where those are unavailable,
:data:`HAND_TRANSPOSE` is ``False`` and :func:`linear` returns the map's value, so that JAX
transposes the map itself: the same derivatives, slower reverse mode.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.custom_derivatives import SymbolicZero, linear_call
from jax.extend import core

from .jax_private import PRIVATE as _P

HAND_TRANSPOSE: bool = _P is not None
"""Whether :func:`linear` uses the hand-written transpose (``False``: JAX's own)."""


def is_symbolic_zero(t) -> bool:
    """Whether a tangent given to a ``symbolic_zeros=True`` derivative rule is a symbolic zero."""
    return isinstance(t, SymbolicZero)


def partial_jvp(fn, primals: tuple, tangents: tuple):
    """The tangent of ``fn(*primals)`` along ``tangents`` (pytrees like ``primals``, as a
    ``symbolic_zeros=True`` rule receives them), taken over the leaves that have a tangent only:
    the others enter as constants, so that a function with its own derivative rule sees their
    tangents as symbolic zeros. ``None`` when no leaf has one."""
    leaves, tree = jax.tree_util.tree_flatten(primals)
    d_leaves = jax.tree_util.tree_leaves(tangents, is_leaf=is_symbolic_zero)
    live = [i for i, t in enumerate(d_leaves) if not is_symbolic_zero(t)]
    if not live:
        return None

    def f(*vals):
        full = list(leaves)
        for i, val in zip(live, vals):
            full[i] = val
        return fn(*jax.tree_util.tree_unflatten(tree, full))

    return jax.jvp(f, tuple(leaves[i] for i in live), tuple(d_leaves[i] for i in live))[1]


def linear(fun, fun_transpose, residuals, linear_args):
    """``fun(residuals, linear_args)``, linear in ``linear_args``, whose transpose with respect
    to them is ``fun_transpose(residuals, cotangents)`` (``jax.custom_derivatives.linear_call``).

    Both are pytree functions; ``fun_transpose`` returns cotangents shaped like
    ``linear_args``. Without :data:`HAND_TRANSPOSE`, ``fun_transpose`` is not used.
    """
    if not HAND_TRANSPOSE:
        return fun(residuals, linear_args)
    return linear_call(fun, fun_transpose, residuals, linear_args)


def _batch_linear_call(args, dims, *, callee, transpose_thunk, num_callee_consts, num_res):
    size = next(a.shape[d] for a, d in zip(args, dims) if d is not None)
    k = num_callee_consts + num_res
    # Unbatched residuals stay unbatched (jacfwd's tangents share one primal state: broadcasting
    # it would repeat every primal computation of the map per tangent); linear inputs are batched.
    res = [a if d is None else jnp.moveaxis(a, d, 0) for a, d in zip(args[:k], dims[:k])]
    res_axes = [None if d is None else 0 for d in dims[:k]]
    lin = [jnp.broadcast_to(a, (size,) + jnp.shape(a)) if d is None else jnp.moveaxis(a, d, 0)
           for a, d in zip(args[k:], dims[k:])]
    t_jaxpr, t_consts = transpose_thunk()
    run = lambda jaxpr, *a: core.jaxpr_as_fun(jaxpr)(*a)

    def fun(r, l):
        return jax.vmap(lambda r, l: run(callee, *r, *l), in_axes=(res_axes, 0))(r, l)

    def fun_t(r, ct):
        return jax.vmap(lambda r, ct: run(t_jaxpr, *t_consts, *r[num_callee_consts:], *ct),
                        in_axes=(res_axes, 0))(r, ct)

    out = linear_call(fun, fun_t, res, lin)
    return out, [0] * len(out)


def _jvp_linear_call(primals, tangents, *, callee, transpose_thunk, num_callee_consts, num_res):
    params = dict(callee=callee, transpose_thunk=transpose_thunk, num_callee_consts=num_callee_consts,
                  num_res=num_res)
    k = num_callee_consts + num_res
    res, lin = primals[:k], primals[k:]
    d_res, d_lin = tangents[:k], tangents[k:]
    out = _P.linear_call_p.bind(*primals, **params)
    d_lin = [_P.instantiate_zeros(t) for t in d_lin]
    d_out = _P.linear_call_p.bind(*res, *d_lin, **params)
    if not all(type(t) is _P.Zero for t in d_res):
        d_res = [_P.instantiate_zeros(t) for t in d_res]
        by_res = jax.jvp(lambda *r: core.jaxpr_as_fun(callee)(*r, *lin), tuple(res), tuple(d_res))[1]
        d_out = [a + b for a, b in zip(d_out, by_res)]
    return out, d_out


def _transpose_linear_call(cts, *args, num_callee_consts, num_res, **params):
    k = num_callee_consts + num_res
    known = [not _P.is_undefined_primal(a) for a in args[k:]]
    if not any(known):
        return _P.jax_transpose(cts, *args, num_callee_consts=num_callee_consts, num_res=num_res, **params)
    # A known linear input adds a constant to the output: it takes no cotangent.
    lin = [_P.UndefinedPrimal(_P.typeof(a)) if kn else a for a, kn in zip(args[k:], known)]
    out = _P.jax_transpose(cts, *args[:k], *lin, num_callee_consts=num_callee_consts, num_res=num_res,
                           **params)
    return list(out[:k]) + [None if kn else o for o, kn in zip(out[k:], known)]


if HAND_TRANSPOSE:
    if _P.linear_call_p not in _P.fancy_primitive_batchers:
        _P.primitive_batchers[_P.linear_call_p] = _batch_linear_call
    _P.primitive_jvps[_P.linear_call_p] = _jvp_linear_call
    _P.primitive_transposes[_P.linear_call_p] = _transpose_linear_call
