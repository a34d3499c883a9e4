"""Input conversion and validation shared by the modules (private).

Structure (shapes, types) is checked always; values (finiteness, signs, order) are checked only
when the array is concrete, because under ``jit``/``grad`` the values are not known yet. Every
message names the argument, what was expected and what came.
"""

from __future__ import annotations

import weakref
from typing import Any, NamedTuple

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
    if np.iscomplexobj(x):
        raise TypeError(f"{name}: expected real numbers, got complex values")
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


def as_matrix(x: Any, name: str, shape: tuple[int, ...]) -> jax.Array:
    """``as_float`` of a matrix of exactly ``shape`` with finite entries (when concrete)."""
    m = as_float(x, name)
    if m.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(m.shape)}")
    check_finite(m, name)
    return m


def check_finite(x: jax.Array, name: str) -> None:
    """Raise ``ValueError`` naming ``name`` if a concrete ``x`` holds NaN or Inf."""
    check_rules([Rule("finite", name, x)])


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


# --------------------------------------------------------------------------------------------
# Value rules: stated once per module, checked at construction, at use, and inside jit
# --------------------------------------------------------------------------------------------


class Rule(NamedTuple):
    """One value rule on a named array: ``kind`` is ``"finite"``, ``"nonnegative"``,
    ``"nonzero"`` (no zero row of a (..., 3) array) or ``"at_most"`` (``x <= bound``
    elementwise; ``bound`` an array, named ``bound_name`` in the message, or a number).

    The modules state their rules once (``_rules()``); :func:`check_rules` applies them to
    concrete values (constructors, ``shade`` and ``fit`` outside ``jit``) and
    :func:`violated` turns them into one traced flag per rule for ``eqx.error_if`` inside it.
    """

    kind: str
    name: str
    x: Any
    bound: Any = None
    bound_name: str | None = None

    def message(self, detail: str = "") -> str:
        what = {
            "finite": "expected finite values",
            "nonnegative": "must be >= 0 and finite",
            "nonzero": "must be non-zero vectors",
            "at_most": f"must be <= {self.bound_name or self.bound}",
        }[self.kind]
        return f"{self.name}: {what}" + (f", got {detail}" if detail else "")


def _plain(values: np.ndarray) -> str:
    """Numbers as a reader writes them: ``-3`` or ``[0.9, 0.5]``, not ``np.float32(-3.0)``."""
    flat = np.asarray(values, np.float64).reshape(-1)
    text = [f"{v:.6g}" for v in flat[:6]]
    if flat.size == 1 and np.ndim(values) == 0:
        return text[0]
    return "[" + ", ".join(text) + (", ..." if flat.size > 6 else "") + "]"


def _host_problem(rule: Rule) -> str | None:
    a = np.asarray(rule.x)
    finite = np.isfinite(a)
    if rule.kind in ("finite", "nonnegative") and not finite.all():
        bad = a.size - int(finite.sum())
        return Rule("finite", rule.name, a).message(f"{bad} NaN or Inf entries")
    if rule.kind == "nonnegative" and np.any(a < 0):
        return f"{rule.name}: must be >= 0, got minimum {_plain(a.min())}"
    if rule.kind == "nonzero" and np.any(np.sum(np.square(a.astype(np.float64)), -1) == 0):
        return rule.message("a zero vector")
    if rule.kind == "at_most":
        if not isinstance(rule.bound, jax.Array | np.ndarray):
            # A Python number compares in the array's own precision (NumPy's weak scalars):
            # pi stored in float32 is not above pi.
            return rule.message(_plain(a)) if np.any(a > rule.bound) else None
        b = np.broadcast_to(np.asarray(rule.bound), a.shape)
        if np.any(a > b):
            return (f"{rule.name}: must be <= {rule.bound_name}, got {rule.name.split('.')[-1]} "
                    f"{_plain(a)} and {rule.bound_name} {_plain(b)}")
    return None


# JAX arrays that passed a one-array rule, by (id, kind), so that ``shade`` does not read a
# megapixel map back to the host on every call (26 ms for benchmarks/shading.py's five maps,
# more than the forward pass). JAX arrays are immutable; an entry dies with its array.
_PASSED: dict[tuple[int, str], weakref.ref] = {}


def _known_good(rule: Rule) -> bool:
    ref = _PASSED.get((id(rule.x), rule.kind))
    return ref is not None and ref() is rule.x


def _remember(rule: Rule) -> None:
    if rule.kind == "at_most" or not isinstance(rule.x, jax.Array):
        return  # two-array rules are on a few numbers; NumPy arrays can change
    key = (id(rule.x), rule.kind)
    _PASSED[key] = weakref.ref(rule.x, lambda _, key=key: _PASSED.pop(key, None))


def check_rules(rules: list[Rule]) -> None:
    """Raise ``ValueError`` for the first rule broken by concrete values (traced ones are skipped;
    an array that passed the same rule before is not read again)."""
    for rule in rules:
        arrays = [rule.x] + ([rule.bound] if isinstance(rule.bound, jax.Array) else [])
        if all(is_concrete(x) for x in arrays) and not _known_good(rule):
            problem = _host_problem(rule)
            if problem:
                raise ValueError(problem)
            _remember(rule)


def violated(rule: Rule) -> jax.Array:
    """A traced boolean: True where ``rule`` is broken (for ``eqx.error_if`` inside jit)."""
    x = rule.x
    if rule.kind == "finite":
        return ~jnp.all(jnp.isfinite(x))
    if rule.kind == "nonnegative":
        return ~jnp.all(jnp.isfinite(x) & (x >= 0))
    if rule.kind == "nonzero":
        return jnp.any(jnp.sum(x * x, -1) == 0)
    return jnp.any(x > rule.bound)
