"""A linear map with a hand-written transpose, under jit, grad, jvp and vmap.

Derivative rules here are ``jax.custom_jvp`` so that forward mode (``jacfwd``, which
optimistix's Levenberg–Marquardt uses) works. Reverse mode then transposes the rule's tangent
code, and for element code that transpose is slow on XLA:CPU (:mod:`clothjax.forces_vjp`).
:func:`linear` lets a rule give its tangent as a linear map *and* that map's transpose:
forward mode evaluates the map, reverse mode the transpose. It is
``jax.custom_derivatives.linear_call``, to which this module adds the batching rule that
JAX 0.10.2 lacks (so ``vmap`` of a gradient works): a batched call is a ``linear_call`` of
the vmapped map and the vmapped transpose. It also extends JAX's derivative rule, which
requires the residuals to be constants, to residuals that carry tangents (second derivatives
such as ``jacfwd(jacfwd(...))`` or ``grad`` of a ``jvp``):

    d[T(r) l] = T(r) dl + (∂/∂r [T(r) l]) dr,

the second term by autodiff of the map itself; and JAX's transpose rule, which requires every
linear input to be an unknown, to linear inputs that are known constants (zero tangents there).

These rules are registered on JAX's own ``linear_call`` primitive through ``jax._src``, which is
why ``pyproject.toml`` pins jax to 0.10.2; ``tests/test_forces_vjp.py`` exercises each of them.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax._src.custom_derivatives import linear_call_p
from jax.custom_derivatives import SymbolicZero, linear_call
from jax.extend import core
from jax._src import core as jax_core
from jax._src.interpreters import ad, batching


def is_symbolic_zero(t) -> bool:
    """Whether a tangent given to a ``symbolic_zeros=True`` derivative rule is a symbolic zero."""
    return isinstance(t, SymbolicZero)


def linear(fun, fun_transpose, residuals, linear_args):
    """``fun(residuals, linear_args)``, linear in ``linear_args``, whose transpose with respect
    to them is ``fun_transpose(residuals, cotangents)`` (``jax.custom_derivatives.linear_call``)."""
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


if linear_call_p not in batching.fancy_primitive_batchers:
    batching.primitive_batchers[linear_call_p] = _batch_linear_call


def _jvp_linear_call(primals, tangents, *, callee, transpose_thunk, num_callee_consts, num_res):
    params = dict(callee=callee, transpose_thunk=transpose_thunk, num_callee_consts=num_callee_consts,
                  num_res=num_res)
    k = num_callee_consts + num_res
    res, lin = primals[:k], primals[k:]
    d_res, d_lin = tangents[:k], tangents[k:]
    out = linear_call_p.bind(*primals, **params)
    d_lin = [ad.instantiate_zeros(t) for t in d_lin]
    d_out = linear_call_p.bind(*res, *d_lin, **params)
    if not all(type(t) is ad.Zero for t in d_res):
        d_res = [ad.instantiate_zeros(t) for t in d_res]
        by_res = jax.jvp(lambda *r: core.jaxpr_as_fun(callee)(*r, *lin), tuple(res), tuple(d_res))[1]
        d_out = [a + b for a, b in zip(d_out, by_res)]
    return out, d_out


ad.primitive_jvps[linear_call_p] = _jvp_linear_call
_jax_transpose = ad.primitive_transposes[linear_call_p]


def _transpose_linear_call(cts, *args, num_callee_consts, num_res, **params):
    k = num_callee_consts + num_res
    known = [not ad.is_undefined_primal(a) for a in args[k:]]
    if not any(known):
        return _jax_transpose(cts, *args, num_callee_consts=num_callee_consts, num_res=num_res, **params)
    # A known linear input adds a constant to the output: it takes no cotangent.
    lin = [ad.UndefinedPrimal(jax_core.typeof(a)) if kn else a for a, kn in zip(args[k:], known)]
    out = _jax_transpose(cts, *args[:k], *lin, num_callee_consts=num_callee_consts, num_res=num_res, **params)
    return list(out[:k]) + [None if kn else o for o, kn in zip(out[k:], known)]


ad.primitive_transposes[linear_call_p] = _transpose_linear_call
