"""The lecture's lighting equation, per sample: one function per term, and the sum over lights.

    I_final = S I_local + (1 - S) I_fog
    I_local = K_e + I_ga K_a
              + sum_i Att_i [ I_a,i K_a + Spot_i (I_d,i K_d max(N.L, 0) + I_s,i K_s spec_i) ]

This module is the equation's only statement: ``shade`` evaluates exactly these functions,
whatever the execution strategy (``_passes``: the colour domain for the value, one channel for
the derivatives, lights on an array axis for reverse mode, tiles). The terms know nothing of light
types: a light turns surface positions into the unit vector towards it, and where it has them
the attenuation and spotlight effect (``AbstractLight.incident``); these functions do the rest.

Vectors are plane-vectors (``_numerics.Vec``: three planes); per-sample scalars are planes of any
shape (``(*b)``, ``(1, *b)``, ``(3, *b)``); colours ``(3, *b)`` or anything that broadcasts
against it. Each term runs inside a ``jax.named_scope`` of its own name, so a profile (and a
jaxpr's ``name_stack``) reads like the equation.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._numerics import Vec, clamp01, cosine_to, dot, positive_part, reflect, safe_pow

__all__ = [
    "ambient",
    "lambert",
    "phong",
    "blinn_phong",
    "specular_factor",
    "attenuation",
    "spotlight_effect",
    "spot_cone",
    "fog_factor",
    "apply_fog",
    "LightTerms",
    "light_terms",
    "reflected",
    "CONVENTIONS",
    "Convention",
    "as_convention",
    "gl_spot",
    "light_range",
    "viewer_direction",
    "exp_fog_factor",
    "exp2_fog_factor",
    "clamp_colour",
]


def _min_width(width: Array) -> float:
    """Ramps narrower than this are steps: ``1 / width^2`` must not overflow (sqrt of tiny)."""
    return float(np.sqrt(np.finfo(jnp.result_type(width)).tiny))


def ambient(intensity: Array, ka: Array) -> Array:
    """Ambient term ``I_ambient = I_a K_a`` (also used for the global ambient ``I_ga K_a``)."""
    with jax.named_scope("ambient"):
        return intensity * ka


def lambert(n_dot_l: Array) -> Array:
    """Lambert's cosine ``max(N.L, 0)`` of the diffuse term ``I_d K_d max(N.L, 0)``.

    Gradient convention: 0 at the grazing tie ``N.L == 0`` and for back-facing lights.
    """
    with jax.named_scope("diffuse"):
        return positive_part(n_dot_l)


def phong(normal: Vec, to_light: Vec, to_eye: Vec, n_dot_l: Array, shininess: Array,
          gate: bool = True) -> Array:
    """Phong specular factor ``max(R.V, 0)^ns`` with ``R = 2 (N.L) N - L``; 0 where ``N.L <= 0``.

    (``gate=False``: no such gate.) All vectors are unit (or zero) and point away from the
    surface. ``R.V`` is clamped to
    ``[0, 1]`` (a cosine that rounds above 1 cannot overflow a huge ``ns``); gradient 0 at both
    ties. ``0^0 = 1``, and the gradient of ``x^ns`` at ``x == 0`` is 0 (see ``safe_pow``).
    """
    with jax.named_scope("phong"):
        spec = safe_pow(clamp01(dot(reflect(to_light, normal, n_dot_l), to_eye)), shininess)
        return jnp.where(n_dot_l > 0, spec, 0) if gate else spec


def blinn_phong(normal: Vec, to_light: Vec, to_eye: Vec, n_dot_l: Array,
                shininess: Array, gate: bool = True) -> Array:
    """Blinn-Phong specular factor ``max(N.H, 0)^ns`` with ``H = (L + V) / |L + V|``.

    0 where ``N.L <= 0`` (with ``gate``; Direct3D 9's formula has no gate: ``gate=False``).
    Where ``L == -V`` the half vector is the zero vector, so ``N.H = 0``
    (and its gradient through ``H`` is 0); ``N.H`` is formed without the unit ``H``
    (``_numerics.cosine_to``). ``N.H`` is clamped to ``[0, 1]`` as in :func:`phong`.
    """
    with jax.named_scope("blinn_phong"):
        cosine = cosine_to(normal, tuple(a + b for a, b in zip(to_light, to_eye, strict=True)))
        spec = safe_pow(clamp01(cosine), shininess)
        return jnp.where(n_dot_l > 0, spec, 0) if gate else spec


def specular_factor(model: str, normal: Vec, to_light: Vec, to_eye: Vec, n_dot_l: Array,
                    shininess: Array, gate: bool = True) -> Array:
    """``spec_i`` of the scene's specular model: ``"blinn"`` (:func:`blinn_phong`) or
    ``"phong"`` (:func:`phong`); ``gate``: 0 where ``N.L <= 0``."""
    term = blinn_phong if model == "blinn" else phong
    return term(normal, to_light, to_eye, n_dot_l, shininess, gate)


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


def gl_attenuation(distance: Float[Array, "1 *b"], coefficients: Float[Array, "3"]) -> Array:
    """Unclamped attenuation ``Att = 1 / (c1 + c2 d + c3 d^2)`` of OpenGL 2.1 (section 2.14.1,
    ``att_i``) and Direct3D 9 ("Attenuation and Spotlight Factor (Direct3D 9)", ``Atten``):
    above 1 where the denominator is below 1. Where the denominator is 0 (``c1 == 0`` at the
    light's own position, or all three coefficients 0), which those documents leave undefined,
    the value is 0 with gradient 0; where it overflows, 0 as in :func:`attenuation`."""
    with jax.named_scope("attenuation"):
        c1, c2, c3 = coefficients[0], coefficients[1], coefficients[2]
        finite = jnp.isfinite(c1 + distance * (c2 + c3 * distance))
        distance = jnp.where(finite, distance, 0)
        q = c1 + distance * (c2 + c3 * distance)
        ok = finite & (q > 0)
        return jnp.where(ok, 1 / jnp.where(ok, q, 1), 0)


def light_range(distance: Float[Array, "1 *b"], att: Array | None, range_: Array) -> Array:
    """Direct3D 9's ``D3DLIGHT9.Range``: no light beyond it, ``Att = 0`` where ``d > range``
    (gradient 0 in ``range``: a step); ``att`` (``None``: 1) unchanged within it."""
    with jax.named_scope("attenuation"):
        inside = distance <= range_
        if att is None:
            return inside.astype(distance.dtype)
        return jnp.where(inside, att, 0)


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
) -> Float[Array, "1 *b"]:
    """:func:`spotlight_effect` from the cosines of the half-angles, ``cos Theta`` and
    ``cos Phi`` (same conventions; spot lights compute the cosines once per light)."""
    with jax.named_scope("spotlight_effect"):
        width = cos_inner - cos_outer
        above = cos_alpha - cos_outer
        wide = width > _min_width(width)
        band = wide & (above > 0) & (above < width)
        t = above / jnp.where(band, width, 1)
        value = safe_pow(jnp.where(band, t, 1), falloff)
        lit = jnp.where(wide, above >= width, above >= 0)
        return jnp.where(band, value, lit.astype(value.dtype))


def gl_spot(cos_alpha: Float[Array, "1 *b"], cos_cutoff: Array, exponent: Array,
            no_cone: Array) -> Float[Array, "1 *b"]:
    """OpenGL's spotlight effect (OpenGL 2.1, section 2.14.1, ``spot_i``)::

        max(-L.S, 0)^e   where max(-L.S, 0) >= cos(GL_SPOT_CUTOFF),
        0                outside the cutoff,
        1                for GL_SPOT_CUTOFF = 180 degrees (``no_cone``), whatever the exponent.

    ``cos_alpha`` is ``-L.S`` (the cosine between the axis and the ray from the light);
    ``exponent`` is ``GL_SPOT_EXPONENT`` (0 to 128). The cutoff test is ``>=`` as the
    specification writes it (Mesa measured strict ``>``: they differ only on the cone's
    surface, a set of measure zero); gradient 0 in the cutoff (a step) and ``0^0 = 1``,
    gradient 0 at ``c == 0`` (``safe_pow``).
    """
    with jax.named_scope("spotlight_effect"):
        c = positive_part(cos_alpha)
        inside = c >= cos_cutoff
        value = safe_pow(jnp.where(inside, c, 1), exponent)
        return jnp.where(no_cone, jnp.ones_like(value), jnp.where(inside, value, 0))


def exp_fog_factor(z: Float[Array, "1 *b"], density: Array) -> Float[Array, "1 *b"]:
    """``GL_EXP`` fog (OpenGL 2.1, 3.10, eq. 3.18; Direct3D 9 ``D3DFOG_EXP``):
    ``S = exp(-density z)``, in ``(0, 1]`` for ``density, z >= 0`` (clamped to [0, 1] as the
    specification says, for ``density`` stepped below 0 by a solver)."""
    with jax.named_scope("fog"):
        return clamp01(jnp.exp(-density * z))


def exp2_fog_factor(z: Float[Array, "1 *b"], density: Array) -> Float[Array, "1 *b"]:
    """``GL_EXP2`` fog (OpenGL 2.1, 3.10, eq. 3.19; Direct3D 9 ``D3DFOG_EXP2``):
    ``S = exp(-(density z)^2)``, in ``(0, 1]``."""
    with jax.named_scope("fog"):
        return jnp.exp(-jnp.square(density * z))


def clamp_colour(colour: Array) -> Array:
    """Each colour component clamped to ``[0, 1]`` (OpenGL 2.1, 2.14.6 "Clamping or Masking";
    Direct3D 9 clamps its diffuse and specular vertex colours, each, "to be from 0 to 255");
    gradient 0 on the clamped side and at both ties (``clamp01``)."""
    with jax.named_scope("clamp_colour"):
        return clamp01(colour)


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


class LightTerms(NamedTuple):
    """One light's per-sample factors (``None``: the effect is absent and nothing was traced):
    ``Att``, ``Spot``, ``max(N.L, 0)`` and ``spec``; each a plane (or, with the lights on an
    array axis, one plane per light). ``attenuation`` is the factor of every term of the light
    (its ambient included), ``spot`` that of the diffuse and specular terms only: under OpenGL
    and Direct3D 9 :func:`light_terms` folds the spot into ``attenuation``."""

    attenuation: Array | None
    spot: Array | None
    lambert: Array
    spec: Array | None


CONVENTIONS = ("lecture", "opengl", "d3d9")


class Convention(NamedTuple):
    """The static choices of a scene that the per-light terms read (hashable, so that the
    scene's structure, not its values, selects the program).

    ``name``: ``"lecture"`` (the CS300 lecture: attenuation clamped to 1, the inner/outer spot
    ramp, the light's ambient scaled by ``Att`` only, the ``N.L > 0`` specular gate),
    ``"opengl"`` (OpenGL 2.1, 2.14.1: attenuation not clamped, ``GL_SPOT_CUTOFF`` /
    ``GL_SPOT_EXPONENT`` (:func:`gl_spot`), ``Att Spot`` scales the light's ambient too, the
    gate) or ``"d3d9"`` ("Mathematics of Lighting (Direct3D 9)": attenuation not clamped, the
    ramp spot, ``Atten Spot`` scales the ambient too, NO gate). ``specular``: the scene's model
    (``None``: no specular term). ``local_viewer``: ``V`` towards the eye (True) or the view
    direction ``(0, 0, 1)`` of view space (``GL_LIGHT_MODEL_LOCAL_VIEWER`` /
    ``D3DRS_LOCALVIEWER`` FALSE).
    """

    name: str = "lecture"
    specular: str | None = "blinn"
    local_viewer: bool = True

    @property
    def clamped_attenuation(self) -> bool:
        """``min(Att, 1)`` (the lecture) or ``Att`` unclamped (OpenGL, Direct3D 9)."""
        return self.name == "lecture"

    @property
    def spot_scales_ambient(self) -> bool:
        """``Att Spot`` multiplies the light's ambient term too (OpenGL, Direct3D 9)."""
        return self.name != "lecture"

    @property
    def specular_gate(self) -> bool:
        """No specular where ``N.L <= 0`` (the lecture, OpenGL); Direct3D 9 has no gate."""
        return self.name != "d3d9"

    @property
    def cutoff_spot(self) -> bool:
        """OpenGL's cutoff-and-exponent spot (:func:`gl_spot`) instead of the ramp."""
        return self.name == "opengl"


def as_convention(specular: str | None | Convention) -> Convention:
    """A :class:`Convention`; a specular model alone (``"blinn"``, ``"phong"``, ``None``) means
    the lecture's with a local viewer."""
    return specular if isinstance(specular, Convention) else Convention(specular=specular)


def viewer_direction(like: Array) -> Vec:
    """The infinite viewer's ``V = (0, 0, 1)`` (view space: the eye looks down ``-z``), as
    planes shaped like ``like``."""
    zero = jnp.zeros_like(like)
    return zero, zero, jnp.ones_like(like)


def light_terms(light, normal: Vec, position: Vec, to_eye: Vec | None, shininess: Array,
                specular: str | None | Convention, cone=None) -> LightTerms:
    """The per-sample factors of ONE light (an ``AbstractLight`` without its light axis).

    Args:
        light: one light; its ``incident(position, cone)`` gives ``L``, ``Att`` and ``Spot``.
        normal: unit normals (0 for a zero normal).
        position: surface positions.
        to_eye: unit vectors towards the eye; ``None`` when there is no specular term or the
            viewer is infinite.
        shininess: ``n_s``, a plane or a scalar.
        specular: ``"blinn"``, ``"phong"`` or ``None`` (no specular term, nothing traced), the
            lecture's convention; or a :class:`Convention`. Where the convention's spot scales
            the light's ambient term too (OpenGL, Direct3D 9) the spot is folded into the
            attenuation (``LightTerms(Att Spot, None, ...)``), so that :func:`reflected`
            multiplies every term of the light by it.
        cone: a spot light's ``Cone`` when the caller has it already (``None``: from the
            light's fields).
    """
    conv = as_convention(specular)
    if conv.name == "lecture":
        incident = light.incident(position, cone)
    else:
        incident = light.incident(position, cone, conv)
    n_dot_l = dot(normal, incident.to_light)
    spec = None
    if conv.specular is not None:
        eye = to_eye if conv.local_viewer else viewer_direction(n_dot_l)
        spec = specular_factor(conv.specular, normal, incident.to_light, eye, n_dot_l,
                               shininess, conv.specular_gate)
    att, spot = incident.attenuation, incident.spot
    if conv.spot_scales_ambient and spot is not None:
        att, spot = (spot if att is None else att * spot), None
    return LightTerms(att, spot, lambert(n_dot_l), spec)


def reflected(f: LightTerms, light, ka: Array, kd: Array, ks: Array,
              weigh: Callable[[Array, Array | None], Array],
              visibility: Array | None = None) -> Array:
    """The light sum of ``I_local``, over the lights whose factors are ``f``:

        sum_i Att_i [I_a,i K_a + V_i Spot_i (I_d,i K_d max(N.L, 0) + I_s,i K_s spec_i)]
          = K_a sum_i I_a,i Att_i + K_d sum_i I_d,i Att_i Spot_i V_i max(N.L, 0)
            + K_s sum_i I_s,i Att_i Spot_i V_i spec_i

    ``weigh(I, x)`` is ``sum_i I_i x_i`` for the lights' RGB intensities ``I`` (``light.ambient``,
    ``.diffuse``, ``.specular``) and a per-light factor ``x`` (``None``: 1): for one light, the
    intensity as a colour column times ``x``; for the lights of a module on an array axis, a
    contraction over that axis, so that no (lights, 3, samples) array is formed.

    ``visibility`` is ``V_i`` in [0, 1] per light and sample (``None``: no shadows, nothing
    traced): the fraction of the light that reaches the sample. It shadows the direct terms
    only; the light's ambient term stays unshadowed, as in the fixed-function pipelines.
    """
    shadowing = f.spot if f.attenuation is None else (
        f.attenuation if f.spot is None else f.attenuation * f.spot)
    if visibility is not None:
        with jax.named_scope("visibility"):
            if visibility.dtype == jnp.bool_:  # a select, not a convert and a multiply
                shadowing = (visibility.astype(f.lambert.dtype) if shadowing is None
                             else jnp.where(visibility, shadowing, jnp.zeros((), shadowing.dtype)))
            else:
                shadowing = visibility if shadowing is None else shadowing * visibility
    with jax.named_scope("diffuse"):
        geometric = f.lambert if shadowing is None else shadowing * f.lambert
        out = kd * weigh(light.diffuse, geometric)
    if f.spec is not None:
        glossy = f.spec if shadowing is None else shadowing * f.spec
        out = out + ks * weigh(light.specular, glossy)
    return ambient(weigh(light.ambient, f.attenuation), ka) + out
