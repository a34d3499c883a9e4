"""Safe numerical primitives: finite values AND finite gradients everywhere.

Internally difflight stores vectors *planar*: the component axis comes first, so a field of
vectors over an (H, W) image is an array of shape (3, H, W) and a per-pixel scalar is (1, H, W).
Dot products are then three fused multiply-adds over contiguous planes, which XLA vectorises far
better than a reduction over a trailing axis of size 3 (measured: see benchmarks/shading.py).

Every function here is safe at the singular point of its naive version, by the "double where"
pattern: the unsafe operation only ever sees a harmless stand-in value where the result is
replaced, so neither the value nor the gradient of the discarded branch can be NaN or Inf.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = [
    "dot",
    "positive_part",
    "clamp01",
    "safe_sqrt",
    "safe_norm",
    "safe_normalize",
    "normalize_with_norm",
    "safe_pow",
    "reflect",
]


def _tiny(x: Array) -> float:
    return float(jnp.finfo(jnp.result_type(x)).tiny)


def dot(a: Float[Array, "3 *b"], b: Float[Array, "3 *b"]) -> Float[Array, "1 *b"]:
    """Dot product of planar vectors over the leading component axis; keeps a leading axis of 1."""
    return a[0:1] * b[0:1] + a[1:2] * b[1:2] + a[2:3] * b[2:3]


def positive_part(x: Array) -> Array:
    """``max(x, 0)`` with gradient 0 at the tie ``x == 0`` (like ``jax.nn.relu``).

    ``jnp.maximum(x, 0)`` splits the gradient 0.5/0.5 at the tie; here the clamped side wins, so a
    grazing light (N.L == 0) contributes exactly nothing, value and gradient.
    """
    return jnp.where(x > 0, x, jnp.zeros_like(x))


def clamp01(x: Array) -> Array:
    """``clip(x, 0, 1)`` with gradient 0 at both ties (the clamped side wins)."""
    return jnp.where(x >= 1, jnp.ones_like(x), positive_part(x))


def safe_sqrt(x: Array) -> Array:
    """``sqrt(x)`` for ``x >= 0``; at ``x <= 0`` the value is 0 and the gradient is 0 (not Inf)."""
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1)), 0)


def _unit_and_norm(v: Array) -> tuple[Array, Array, Array, Array]:
    """``(unit, norm, 1 / norm, ok)``; ``ok`` is False where ``v`` is treated as zero."""
    sq = dot(v, v)
    ok = sq > _tiny(sq)
    inv = jax.lax.rsqrt(jnp.where(ok, sq, 1))
    unit = jnp.where(ok, v * inv, 0)
    norm = jnp.where(ok, sq * inv, 0)
    return unit, norm, inv, ok


@jax.custom_jvp
def normalize_with_norm(
    v: Float[Array, "3 *b"],
) -> tuple[Float[Array, "3 *b"], Float[Array, "1 *b"]]:
    """``(u, n) = (v / |v|, |v|)`` of planar vectors, with one ``rsqrt``.

    A vector whose squared norm is below the dtype's smallest normal number (``|v| < 1.1e-19``
    in float32, ``< 1.5e-154`` in float64) is treated as the zero vector: its unit vector is 0
    (not NaN) and both outputs have gradient 0 there. Elsewhere the derivatives are the honest
    ones, ``du = (dv - u (u . dv)) / |v|`` and ``dn = u . dv``, written out (custom JVP) so that
    no intermediate overflows: differentiating ``v * rsqrt(v . v)`` directly needs
    ``|v|^-3``, which is Inf in float32 below ``|v| ~ 1.4e-13`` and turned the gradient of a
    light 1e-13 away from the surface into NaN. Correct for ``|v|`` up to ``sqrt(max)``
    (1.8e19 in float32): beyond that ``v . v`` overflows and the vector reads as zero.
    """
    unit, norm, _, _ = _unit_and_norm(v)
    return unit, norm


@normalize_with_norm.defjvp
def _normalize_with_norm_jvp(primals, tangents):
    (v,), (dv,) = primals, tangents
    unit, norm, inv, ok = _unit_and_norm(v)
    radial = dot(unit, dv)  # 0 where ok is False, since unit is 0 there
    dunit = jnp.where(ok, (dv - unit * radial) * inv, 0)
    return (unit, norm), (dunit, radial)


def safe_normalize(v: Float[Array, "3 *b"]) -> Float[Array, "3 *b"]:
    """``v / |v|`` of planar vectors; the zero vector maps to the zero vector, gradient 0.

    See :func:`normalize_with_norm` for the threshold and the derivative.
    """
    return normalize_with_norm(v)[0]


def safe_norm(v: Float[Array, "3 *b"]) -> Float[Array, "1 *b"]:
    """``|v|`` of planar vectors, 0 with gradient 0 at the zero vector (``d|v| = u . dv``).

    Same zero threshold as :func:`normalize_with_norm`.
    """
    return normalize_with_norm(v)[1]


def reflect(to_light: Float[Array, "3 *b"], normal: Float[Array, "3 *b"], n_dot_l: Array) -> Array:
    """Mirror direction ``R = 2 (N.L) N - L`` of the unit ``to_light`` about the unit ``normal``."""
    return 2 * n_dot_l * normal - to_light


@jax.custom_jvp
def safe_pow(x: Array, p: Array) -> Array:
    """``x ** p`` for ``x >= 0`` and ``p >= 0``, finite in value and gradient everywhere.

    Conventions at ``x == 0`` (and for ``x`` below the smallest normal number, treated as 0):
    the value is ``0`` for ``p > 0`` and ``1`` for ``p == 0`` (``0 ** 0 = 1``); both partial
    derivatives are 0 there. (The honest one-sided derivative in ``x`` is infinite for
    ``0 < p < 1``; every caller feeds ``safe_pow`` the output of a clamp, where 0 is a kink whose
    subgradient we take from the clamped side.) Away from 0, ``d/dx = p x^(p-1)`` is computed as
    such rather than as ``y * p / x``, so a huge exponent whose power underflows (``0.5 ** 1e4``
    in float32) has derivative exactly 0, never ``0 * Inf``.
    """
    ok = x > _tiny(x)
    y = jnp.power(jnp.where(ok, x, 1), p)
    return jnp.where(ok, y, jnp.where(p == 0, 1, 0).astype(y.dtype))


@safe_pow.defjvp
def _safe_pow_jvp(primals, tangents):
    x, p = primals
    dx, dp = tangents
    y = safe_pow(x, p)
    ok = x > _tiny(x)
    xs = jnp.where(ok, x, 1)
    dy_dx = jnp.where(ok, p * jnp.power(xs, p - 1), 0)
    dy_dp = jnp.where(ok, y * jnp.log(xs), 0)
    return y, dy_dx * dx + dy_dp * dp
