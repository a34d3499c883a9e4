"""One function per term of the lighting equation.

The terms know nothing of light types: the lights turn a surface point into a unit ``to_light``
vector, a distance and an intensity; these functions do the rest. Arrays are planar (see
``_numerics``): per-pixel scalars have shape ``(1, *batch)``, colours ``(3, *batch)`` or anything
that broadcasts against it. Each term runs inside a ``jax.named_scope`` of its own name, so a
profile (and a jaxpr's ``name_stack``) reads like the equation.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._numerics import clamp01, dot, positive_part, reflect, safe_normalize, safe_pow

__all__ = [
    "ambient",
    "lambert",
    "phong",
    "blinn_phong",
    "attenuation",
    "spotlight_effect",
    "spot_cone",
    "fog_factor",
    "apply_fog",
]


def _min_width(width: Array) -> float:
    """Ramps narrower than this are steps: ``1 / width^2`` must not overflow (sqrt of tiny)."""
    return float(np.sqrt(np.finfo(jnp.result_type(width)).tiny))


def ambient(intensity: Array, ka: Array) -> Array:
    """Ambient term ``I_ambient = I_a K_a`` (also used for the global ambient ``I_ga K_a``)."""
    with jax.named_scope("ambient"):
        return intensity * ka


def lambert(n_dot_l: Float[Array, "1 *b"]) -> Float[Array, "1 *b"]:
    """Lambert's cosine ``max(N.L, 0)`` of the diffuse term ``I_d K_d max(N.L, 0)``.

    Gradient convention: 0 at the grazing tie ``N.L == 0`` and for back-facing lights.
    """
    with jax.named_scope("diffuse"):
        return positive_part(n_dot_l)


def phong(
    normal: Float[Array, "3 *b"],
    to_light: Float[Array, "3 *b"],
    to_eye: Float[Array, "3 *b"],
    n_dot_l: Float[Array, "1 *b"],
    shininess: Array,
) -> Float[Array, "1 *b"]:
    """Phong specular factor ``max(R.V, 0)^ns`` with ``R = 2 (N.L) N - L``; 0 where ``N.L <= 0``.

    All vectors are unit (or zero) and point away from the surface. ``R.V`` is clamped to
    ``[0, 1]`` (a cosine that rounds above 1 cannot overflow a huge ``ns``); gradient 0 at both
    ties. ``0^0 = 1``, and the gradient of ``x^ns`` at ``x == 0`` is 0 (see ``safe_pow``).
    """
    with jax.named_scope("phong"):
        r_dot_v = dot(reflect(to_light, normal, n_dot_l), to_eye)
        spec = safe_pow(clamp01(r_dot_v), shininess)
        return jnp.where(n_dot_l > 0, spec, 0)


def blinn_phong(
    normal: Float[Array, "3 *b"],
    to_light: Float[Array, "3 *b"],
    to_eye: Float[Array, "3 *b"],
    n_dot_l: Float[Array, "1 *b"],
    shininess: Array,
) -> Float[Array, "1 *b"]:
    """Blinn-Phong specular factor ``max(N.H, 0)^ns`` with ``H = (L + V) / |L + V|``.

    0 where ``N.L <= 0``. Where ``L == -V`` the half vector is the zero vector, so ``N.H = 0``
    (and its gradient through ``H`` is 0). ``N.H`` is clamped to ``[0, 1]`` as in :func:`phong`.
    """
    with jax.named_scope("blinn_phong"):
        half_vector = safe_normalize(to_light + to_eye)
        spec = safe_pow(clamp01(dot(normal, half_vector)), shininess)
        return jnp.where(n_dot_l > 0, spec, 0)


def attenuation(distance: Float[Array, "1 *b"], coefficients: Float[Array, "3"]) -> Array:
    """Light-source attenuation ``Att = min(1 / (c1 + c2 d + c3 d^2), 1)``.

    ``coefficients = (c1, c2, c3) >= 0``. Where the denominator is ``<= 1`` (including the
    all-zero coefficients and ``d == 0`` with ``c1 == 0``, where the naive formula divides by
    zero) the value is exactly 1 and its gradient 0 (the clamped side of the kink). Where the
    denominator overflows (``c3 d^2 > 3.4e38`` in float32) the value is 0 with gradient 0 (the
    honest ones underflow anyway): the denominator is then recomputed at ``d = 0`` so that the
    backward pass never multiplies a zero cotangent by an infinite ``c2 + c3 d``.
    """
    with jax.named_scope("attenuation"):
        c1, c2, c3 = coefficients[0], coefficients[1], coefficients[2]
        finite = jnp.isfinite(c1 + distance * (c2 + c3 * distance))
        distance = jnp.where(finite, distance, 0)
        q = c1 + distance * (c2 + c3 * distance)
        unclamped = q > 1
        att = jnp.where(unclamped, 1 / jnp.where(unclamped, q, 1), 1)
        return jnp.where(finite, att, 0)


def spotlight_effect(
    cos_alpha: Float[Array, "1 *b"],
    inner_angle: Array,
    outer_angle: Array,
    falloff: Array,
) -> Float[Array, "1 *b"]:
    """Spotlight effect ``((cos a - cos Phi) / (cos Theta - cos Phi))^P``, clamped to [0, 1].

    ``cos_alpha`` is the cosine between the cone axis and the unit vector from the light to the
    point; ``inner_angle`` (Theta) and ``outer_angle`` (Phi) are half-angles in radians. The value
    is 1 inside the inner cone (``cos a >= cos Theta``, gradient 0), 0 on and outside the outer
    cone (``cos a <= cos Phi``, gradient 0), and the lecture's power law between. When
    ``Theta == Phi`` the cone is a hard step: 1 where ``cos a >= cos Phi`` and 0 elsewhere, with
    zero gradient, instead of the naive ``0 / 0``. On the outer edge the value is 0 whatever
    the falloff (the edge rule wins over ``0^0 = 1``); with ``P == 0`` the band is all 1.
    The ratio is only formed strictly inside the band ``0 < cos a - cos Phi < cos Theta -
    cos Phi`` (double ``where``), so a clamped sample never meets the division or its derivative;
    as for fog, ``cos Theta - cos Phi`` below ``sqrt(tiny)`` counts as zero width.
    """
    with jax.named_scope("spotlight_effect"):
        return spot_cone(cos_alpha, jnp.cos(inner_angle), jnp.cos(outer_angle), falloff)


def spot_cone(
    cos_alpha: Float[Array, "1 *b"],
    cos_inner: Array,
    cos_outer: Array,
    falloff: Array,
    *,
    power: Callable[[Array, Array], Array] = safe_pow,
) -> Float[Array, "1 *b"]:
    """:func:`spotlight_effect` from the cosines of the half-angles, ``cos Theta`` and
    ``cos Phi`` (same conventions). ``power`` computes ``x^P`` with ``safe_pow``'s conventions
    (``_fast`` passes its ``fast_pow``, the same function in ``exp``/``log`` form)."""
    with jax.named_scope("spotlight_effect"):
        width = cos_inner - cos_outer
        above = cos_alpha - cos_outer
        wide = width > _min_width(width)
        band = wide & (above > 0) & (above < width)
        t = above / jnp.where(band, width, 1)
        value = power(jnp.where(band, t, 1), falloff)
        lit = jnp.where(wide, above >= width, above >= 0)
        return jnp.where(band, value, lit.astype(value.dtype))


def fog_factor(eye_distance: Float[Array, "1 *b"], near: Array, far: Array) -> Float[Array, "1 *b"]:
    """Linear depth cue ``S = clip((far - |v|) / (far - near), 0, 1)``.

    ``S = 1`` (no fog) at and before ``near`` and ``S = 0`` (all fog) at and beyond ``far``,
    gradient 0 at both ties. If ``far == near`` (also after rounding to float32) S is a step:
    1 where ``|v| < far``, else 0. The ratio is only formed strictly inside the ramp (double
    ``where``), so a clamped sample never meets ``1 / (far - near)^2`` in the backward pass
    (which overflowed, times a zero cotangent, to NaN for narrow ramps in float32); a ramp
    narrower than ``sqrt(tiny)`` (1.1e-19 in float32, 1.5e-154 in float64) counts as a step,
    so that the derivative ``-S / (far - near)`` of a sample on the ramp stays finite too.
    """
    with jax.named_scope("fog"):
        width = far - near
        ahead = far - eye_distance
        wide = width > _min_width(width)
        ramp = wide & (ahead > 0) & (ahead < width)
        s = ahead / jnp.where(ramp, width, 1)
        clear = jnp.where(wide, ahead >= width, ahead > 0)
        return jnp.where(ramp, s, clear.astype(s.dtype))


def apply_fog(s: Array, local: Array, fog_color: Array) -> Array:
    """Atmospheric blend ``I_final = S I_local + (1 - S) I_fog``."""
    with jax.named_scope("fog"):
        return s * local + (1 - s) * fog_color
