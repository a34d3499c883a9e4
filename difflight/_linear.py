"""A linear map whose transpose is a different program (private).

``linear(fun, transpose, residuals, tangents)`` evaluates ``fun(residuals, tangents)``, a
function linear in ``tangents``; when JAX transposes it (reverse mode) it calls
``transpose(residuals, cotangents)`` instead of transposing ``fun`` equation by equation. This
is ``jax.custom_derivatives.linear_call``, which has no batching rule in JAX (``jacfwd``,
``vmap`` of ``grad`` and ``fit_batch`` all batch it), so this module registers one: the callee
and the transpose are batched like any other jaxpr, every linear input and every output made
batched, so the two stay transposes of each other under ``vmap``.

The rule uses JAX internals (``jax._src``). :data:`AVAILABLE` is False when they are not as
this module expects (another JAX version); callers then fall back to plain differentiation,
which is correct, only slower. Setting the environment variable ``DIFFLIGHT_NO_JAX_INTERNALS=1``
before difflight is imported forces that fallback (``AVAILABLE = False``, no rule registered), as
``difflight/_compile.py`` does for its own use of internals. CI runs the quick test tier once
more that way (``.ci/run``): a JAX release that breaks the internals must make difflight
slower, never wrong.

JAX's JVP rule for ``linear_call`` asserts that the residuals carry no tangent, which is what
second derivatives need (``jax.hessian`` of a loss through ``shade`` differentiates the
transposed call with respect to its residuals, the primal point). The rule is therefore
extended here: where residual tangents are nonzero, the tangent is the custom call on the
linear tangents plus the plain JVP of the callee's jaxpr with respect to the residuals;
elsewhere JAX's own rule runs unchanged.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import jax

# Read once, at import (see the module docstring); "", "0" or unset leave the internals on.
FORCED_OFF = os.environ.get("DIFFLIGHT_NO_JAX_INTERNALS", "") not in ("", "0")

try:  # pragma: no cover - which branch runs depends on the installed JAX
    from jax._src import core as _core
    from jax._src.custom_derivatives import linear_call as _linear_call
    from jax._src.custom_derivatives import linear_call_p as _linear_call_p
    from jax._src.interpreters import ad as _ad
    from jax._src.interpreters import batching as _batching

    _batching.fancy_primitive_batchers  # noqa: B018 (checks that the registry exists)
    _batching.batch_jaxpr  # noqa: B018
    _JAX_JVP = _ad.primitive_jvps[_linear_call_p]
    _ad.Zero, _ad.instantiate_zeros, _core.eval_jaxpr  # noqa: B018 (checks they exist)
    AVAILABLE = not FORCED_OFF
except (ImportError, AttributeError):  # pragma: no cover
    AVAILABLE = False

__all__ = ["AVAILABLE", "FORCED_OFF", "linear"]


def linear(fun: Callable, transpose: Callable, residuals: Any, tangents: Any) -> Any:
    """``fun(residuals, tangents)``, transposed by ``transpose(residuals, cotangents)``.

    Neither function may close over traced values: pass them in ``residuals``.
    """
    if not AVAILABLE:  # pragma: no cover
        raise RuntimeError("difflight._linear: this JAX has no usable linear_call")
    return _linear_call(fun, transpose, residuals, tangents)


def _broadcast(x, size):
    return jax.numpy.broadcast_to(x[None], (size,) + x.shape)


def _batch_rule(axis_data, args, dims, *, callee, transpose_thunk, num_callee_consts, num_res):
    size = axis_data.size
    split = num_callee_consts + num_res
    params = dict(callee=callee, transpose_thunk=transpose_thunk,
                  num_callee_consts=num_callee_consts, num_res=num_res)
    if all(d is None for d in dims):
        outs = _linear_call_p.bind(*args, **params)
        return outs, [None] * len(outs)
    # An unbatched operand has batch dimension None (``batching.not_mapped``).
    args = [x if d is None else jax.numpy.moveaxis(x, d, 0)
            for x, d in zip(args, dims, strict=True)]
    batched = [d is not None for d in dims]
    # Every linear input batched: the transpose then returns batched cotangents for all of
    # them, which is what the batched transpose of a batched linear map must return.
    args = args[:split] + [x if b else _broadcast(x, size)
                           for x, b in zip(args[split:], batched[split:], strict=True)]
    in_batched = batched[:split] + [True] * (len(args) - split)
    callee_b, _ = _batching.batch_jaxpr(callee, axis_data, in_batched, instantiate=True)
    res_batched = batched[num_callee_consts:split]
    n_out = len(callee.out_avals)
    cache = []

    def batched_transpose():
        if not cache:
            t_jaxpr, t_consts = transpose_thunk()
            t_in = [False] * len(t_consts) + res_batched + [True] * n_out
            t_b, _ = _batching.batch_jaxpr(t_jaxpr, axis_data, t_in, instantiate=True)
            cache.append((t_b, t_consts))
        return cache[0]

    outs = _linear_call_p.bind(*args, callee=callee_b, transpose_thunk=batched_transpose,
                               num_callee_consts=num_callee_consts, num_res=num_res)
    return outs, [0] * len(outs)


def _jvp_rule(primals, tangents, *, callee, transpose_thunk, num_callee_consts, num_res):
    split = num_callee_consts + num_res
    fixed = tangents[:split]
    if all(type(t) is _ad.Zero for t in fixed):
        return _JAX_JVP(primals, tangents, callee=callee, transpose_thunk=transpose_thunk,
                        num_callee_consts=num_callee_consts, num_res=num_res)
    params = dict(callee=callee, transpose_thunk=transpose_thunk,
                  num_callee_consts=num_callee_consts, num_res=num_res)
    out = _linear_call_p.bind(*primals, **params)
    linear_part = _linear_call_p.bind(
        *primals[:split], *(_ad.instantiate_zeros(t) for t in tangents[split:]), **params)
    linear = primals[split:]

    def through_fixed(*fixed_values):
        return _core.eval_jaxpr(callee.jaxpr, callee.consts, *fixed_values, *linear)

    _, fixed_part = jax.jvp(through_fixed, tuple(primals[:split]),
                            tuple(_ad.instantiate_zeros(t) for t in fixed))
    return out, [a + b for a, b in zip(linear_part, fixed_part, strict=True)]


if AVAILABLE:
    _batching.fancy_primitive_batchers.setdefault(_linear_call_p, _batch_rule)
    if _ad.primitive_jvps[_linear_call_p] is _JAX_JVP:
        _ad.primitive_jvps[_linear_call_p] = _jvp_rule
