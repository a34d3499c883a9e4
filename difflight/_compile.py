"""XLA compile options for programs that call ``shade``, and the jit that applies them.

On CPU, XLA asks LLVM for 256-bit vectors by default, even on machines with AVX-512.
``xla_cpu_prefer_vector_width=512`` lets it use the whole register: measured with
benchmarks/shading.py's workload on a 2-core AVX-512 Xeon, 1.2 to 1.6 times faster forward and
1.0 to 1.25 times faster forward + gradient (no change in the fits, whose time goes elsewhere).
It is a preference, not a requirement: where the CPU has no 512-bit registers LLVM keeps the
widest it has (tests/test_compile.py compiles with ``xla_cpu_max_isa=AVX2`` as well), and the
numbers are the same up to the order of floating-point additions.

JAX accepts compile options only on the outermost ``jax.jit``. ``shade`` therefore applies them
itself only when it is called outside any transformation (``jit``, ``grad``, ``vmap``); a user
who wraps ``shade`` in their own ``jax.jit`` passes ``compiler_options=compiler_options()``
there.

Whether a trace is active is asked of ``jax._src`` (JAX has no public way); where that is
missing, or where the environment variable ``DIFFLIGHT_NO_JAX_INTERNALS=1`` was set before
difflight was imported (:data:`FORCED_OFF`; it also switches off ``difflight/_linear.py``), every
call counts as inside a transformation and ``top_level_jit`` is the plain ``filter_jit``.
"""

from __future__ import annotations

import functools
import os
from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp

__all__ = ["FORCED_OFF", "compiler_options", "top_level_jit"]

# Read once, at import (see the module docstring); "", "0" or unset leave the internals on.
FORCED_OFF = os.environ.get("DIFFLIGHT_NO_JAX_INTERNALS", "") not in ("", "0")

_PREFERRED = {"xla_cpu_prefer_vector_width": 512}


@functools.cache
def _accepted() -> tuple[tuple[str, object], ...]:
    """The preferred options if this jax/XLA knows them (one tiny compile, once), else none."""
    try:
        jax.jit(lambda x: x + 1, compiler_options=dict(_PREFERRED)).lower(
            jax.ShapeDtypeStruct((), jnp.float32)).compile()  # (no eager zeros to transfer)
    except Exception:  # an older XLA without the option, or a backend that rejects it
        return ()
    return tuple(_PREFERRED.items())


def compiler_options() -> dict[str, object]:
    """XLA options for a top-level ``jax.jit`` of code that calls :func:`difflight.shade`.

    ``jax.jit(loss, compiler_options=difflight.compiler_options())``: on CPU, prefer 512-bit
    vectors (a no-op where the CPU has none; see ``difflight/_compile.py`` for the measured
    effect). Empty if this version of XLA does not know the option. A new dict each call.
    """
    return dict(_accepted())


try:  # jax._src: JAX has no public way to ask whether a trace (jit, grad, vmap) is active
    from jax._src.core import trace_state_clean as _trace_state_clean
except ImportError:  # then shade never uses the options (tests/test_compile.py fails loudly)
    _trace_state_clean = None
if FORCED_OFF:  # the same fallback, on purpose
    _trace_state_clean = None


def _under_transformation() -> bool:
    """True inside ``jit``/``grad``/``vmap``/... tracing (or when that cannot be told)."""
    return _trace_state_clean is None or not _trace_state_clean()


def top_level_jit(fun: Callable) -> Callable:
    """``equinox.filter_jit(fun)``, compiled with :func:`compiler_options` when called outside
    every JAX transformation (where JAX allows compile options) and without them inside one
    (where the enclosing program is compiled with its own options)."""
    plain = eqx.filter_jit(fun)
    tuned = None

    @functools.wraps(fun)
    def call(*args, **kwargs):
        nonlocal tuned
        if _under_transformation():
            return plain(*args, **kwargs)
        if tuned is None:
            options = compiler_options()
            tuned = plain
            if options:
                try:  # an undocumented pass-through of filter_jit to jax.jit
                    tuned = eqx.filter_jit(fun, compiler_options=options)
                except TypeError:
                    pass
        return tuned(*args, **kwargs)

    return call
