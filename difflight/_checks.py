"""Input conversion and validation shared by the modules (private).

Structure (shapes, types) is checked always; values (finiteness, signs, order) are checked only
when the array is concrete, because under ``jit``/``grad`` the values are not known yet. Every
message names the argument, what was expected and what came.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


def is_concrete(x: Any) -> bool:
    """True if ``x`` holds actual numbers (not a tracer inside jit/grad/vmap)."""
    return not isinstance(x, jax.core.Tracer)


def as_float(x: Any, name: str) -> jax.Array:
    """Convert to a floating JAX array; integers and Python numbers get the default float dtype."""
    if x is None:
        raise TypeError(f"{name}: expected an array or number, got None")
    # NumPy data goes through ``jax.device_put``: the same dtype and weak type as
    # ``jnp.asarray``, but in jax 0.10 ``jnp.asarray`` compiles a small program for every new
    # shape of NumPy input (10-30 ms each), ``device_put`` none.
    if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jnp.floating):
        return x
    if isinstance(x, np.ndarray) and np.issubdtype(x.dtype, np.floating):
        return jax.device_put(x)
    try:
        arr = np.asarray(x)
    except Exception as e:  # pragma: no cover - exotic inputs
        raise TypeError(f"{name}: expected an array or number, got {type(x).__name__}") from e
    if arr.dtype == object or not (
        np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.bool_)
    ):
        raise TypeError(f"{name}: expected numbers, got an array of dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.floating):
        return jax.device_put(arr)
    return jax.device_put(arr.astype(jnp.result_type(float)))


def check_finite(x: jax.Array, name: str) -> None:
    if is_concrete(x):
        bad = int(np.size(x) - np.count_nonzero(np.isfinite(np.asarray(x))))
        if bad:
            raise ValueError(f"{name}: expected finite values, got {bad} NaN or Inf entries")


def check_nonnegative(x: jax.Array, name: str) -> None:
    check_finite(x, name)
    if is_concrete(x):
        a = np.asarray(x)
        if np.any(a < 0):
            raise ValueError(f"{name}: must be >= 0, got minimum {a.min()!r}")


def check_last_axis(x: jax.Array, name: str, sizes: tuple[int, ...], what: str) -> None:
    """Scalars pass; otherwise the trailing axis must have one of ``sizes``."""
    if x.ndim > 0 and x.shape[-1] not in sizes:
        raise ValueError(f"{name}: expected {what}, got shape {tuple(x.shape)}")


def broadcast_lights(x: jax.Array, n: int, tail: tuple[int, ...], name: str) -> jax.Array:
    """Give ``x`` the leading light axis: shapes ``tail`` or ``(n, *tail)``; scalars broadcast."""
    if x.ndim == 0 or x.shape == tail:
        if is_concrete(x):
            # On the host, then one transfer: in jax 0.10 ``jnp.broadcast_to`` of a concrete
            # array compiles a small program for every new light count (~13 ms per field).
            return jax.device_put(np.broadcast_to(np.asarray(x), (n, *tail)))
        return jnp.broadcast_to(x, (n, *tail))
    if x.shape == (n, *tail):
        return x
    want = f"a scalar or shape {(n, *tail)}" + (f" or {tail}" if tail else "")
    raise ValueError(f"{name}: expected {want} for {n} light(s), got shape {tuple(x.shape)}")
