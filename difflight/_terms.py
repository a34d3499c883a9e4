"""One function per term of the lighting equation.

The terms know nothing of light types: the lights turn a surface point into a unit ``to_light``
vector, a distance and an intensity; these functions do the rest. Arrays are planar (see
``_numerics``): per-pixel scalars have shape ``(1, *batch)``, colours ``(3, *batch)`` or anything
that broadcasts against it. Each term runs inside a ``jax.named_scope`` of its own name, so a
profile (and a jaxpr's ``name_stack``) reads like the equation.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._numerics import clamp01, dot, positive_part, reflect, safe_normalize, safe_pow

__all__ = [
    "ambient",
    "lambert",
    "phong",
    "blinn_phong",
    "attenuation",
    "spotlight_effect",
    "fog_factor",
    "apply_fog",
]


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

    All vectors are unit (or zero) and point away from the surface.
    """
    with jax.named_scope("phong"):
        r_dot_v = dot(reflect(to_light, normal, n_dot_l), to_eye)
        spec = safe_pow(positive_part(r_dot_v), shininess)
        return jnp.where(n_dot_l > 0, spec, 0)


def blinn_phong(
    normal: Float[Array, "3 *b"],
    to_light: Float[Array, "3 *b"],
    to_eye: Float[Array, "3 *b"],
    n_dot_l: Float[Array, "1 *b"],
    shininess: Array,
) -> Float[Array, "1 *b"]:
    """Blinn-Phong specular factor ``max(N.H, 0)^ns`` with ``H = (L + V) / |L + V|``.

    0 where ``N.L <= 0``. Where ``L == -V`` the half vector is the zero vector, so ``N.H = 0``.
    """
    with jax.named_scope("blinn_phong"):
        half_vector = safe_normalize(to_light + to_eye)
        spec = safe_pow(positive_part(dot(normal, half_vector)), shininess)
        return jnp.where(n_dot_l > 0, spec, 0)


def attenuation(distance: Float[Array, "1 *b"], coefficients: Float[Array, "3"]) -> Array:
    """Light-source attenuation ``Att = min(1 / (c1 + c2 d + c3 d^2), 1)``.

    ``coefficients = (c1, c2, c3) >= 0``. Where the denominator is ``<= 1`` (including the
    all-zero coefficients and ``d == 0`` with ``c1 == 0``, where the naive formula divides by
    zero) the value is exactly 1 and its gradient 0 (the clamped side of the kink).
    """
    with jax.named_scope("attenuation"):
        c1, c2, c3 = coefficients[0], coefficients[1], coefficients[2]
        q = c1 + distance * (c2 + c3 * distance)
        unclamped = q > 1
        return jnp.where(unclamped, 1 / jnp.where(unclamped, q, 1), 1)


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
    zero gradient, instead of the naive ``0 / 0``.
    """
    with jax.named_scope("spotlight_effect"):
        cos_inner = jnp.cos(inner_angle)
        cos_outer = jnp.cos(outer_angle)
        width = cos_inner - cos_outer
        has_width = width > 0
        t = jnp.where(
            has_width,
            (cos_alpha - cos_outer) / jnp.where(has_width, width, 1),
            jnp.where(cos_alpha >= cos_outer, 1, 0).astype(cos_alpha.dtype),
        )
        band = safe_pow(clamp01(t), falloff)
        return jnp.where(t >= 1, 1, jnp.where(t > 0, band, 0))


def fog_factor(eye_distance: Float[Array, "1 *b"], near: Array, far: Array) -> Float[Array, "1 *b"]:
    """Linear depth cue ``S = clip((far - |v|) / (far - near), 0, 1)``.

    ``S = 1`` (no fog) at and before ``near`` and ``S = 0`` (all fog) at and beyond ``far``,
    gradient 0 at both ties. If ``far == near`` (also after rounding to float32) S is a step:
    1 where ``|v| < far``, else 0.
    """
    with jax.named_scope("fog"):
        width = far - near
        has_width = width > 0
        s = jnp.where(
            has_width,
            (far - eye_distance) / jnp.where(has_width, width, 1),
            jnp.where(eye_distance < far, 1, 0).astype(eye_distance.dtype),
        )
        return clamp01(s)


def apply_fog(s: Array, local: Array, fog_color: Array) -> Array:
    """Atmospheric blend ``I_final = S I_local + (1 - S) I_fog``."""
    with jax.named_scope("fog"):
        return s * local + (1 - s) * fog_color
