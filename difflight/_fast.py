"""The per-pixel core of ``shade`` on *component planes* (private).

``_numerics`` and ``_terms`` state the maths on planar arrays ``(3, *b)``; this module computes
the same quantities with every vector held as three separate planes ``(x, y, z)`` of any one
shape (``_shade`` uses ``(3, *b)`` or ``(1, *b)``, see its docstring). The numbers are the same;
what differs is what XLA on CPU makes of them:

* no vector is an array with a size-3 axis to slice and reduce; the normalisation of a vector
  is three products by one ``rsqrt``, and that ``rsqrt`` has a single user (a ``where``), which
  XLA fuses; with several users XLA writes it to memory instead;
* ``jnp.power`` with a per-pixel exponent compiles, on CPU, to one scalar ``powf`` call per
  element, while ``exp`` and ``log`` are vectorised polynomials: ``x^p = exp(p log x)`` is about
  six times faster (benchmarks/shading.py).

Scalar terms that need no vector maths (``lambert``, ``attenuation``, ``spotlight_effect``,
``fog_factor``, ``ambient``) are reused from ``_terms`` as they are, the spot falloff with
``fast_pow`` for its power (with ``jnp.power``, the spot forward pass at 1024 x 1024 took 38 ms
instead of 16). The vector parts follow the
conventions of ``_numerics`` exactly: a vector whose squared norm is below the dtype's smallest
normal number is the zero vector (unit vector 0, gradient 0), with the JVP of
``_numerics.normalize_with_norm``; the specular terms follow ``_terms.phong`` and
``_terms.blinn_phong`` (cosine clamped to [0, 1], 0 where ``N.L <= 0``, ``0^0 = 1``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array

from . import _terms
from ._lights import AbstractLight, DirectionalLight, PointLight, SpotLight
from ._numerics import clamp01

__all__ = ["Vec", "vec", "unit_and_norm", "dot3", "fast_pow", "light_terms", "LightTerms"]

Vec = tuple[Array, Array, Array]
"""A field of 3-vectors as three planes ``(x, y, z)``, each ``(*b)`` (or broadcastable)."""


def _tiny(x: Array) -> float:
    return float(jnp.finfo(jnp.result_type(x)).tiny)


def vec(planar: Array) -> Vec:
    """Planes of a planar ``(3, *b)`` array (or of a ``(3,)`` vector: three scalars)."""
    return planar[0], planar[1], planar[2]


def dot3(a: Vec, b: Vec) -> Array:
    """``a . b`` of two plane-vectors: one plane."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _unit_and_norm(v: Vec):
    sq = dot3(v, v)
    ok = sq > _tiny(sq)
    # 1/|v|, 0 for the zero vector. The rsqrt has exactly one user (the where): XLA CPU will
    # not fuse an expensive op with several users into one big fusion, and would write it to
    # memory instead.
    inv = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, sq, 1)), 0)
    unit = tuple(c * inv for c in v)
    norm = sq * inv
    return unit, norm, inv, ok


@jax.custom_jvp
def unit_and_norm(v: Vec) -> tuple[Vec, Array]:
    """``(v / |v|, |v|)`` of a plane-vector, with one ``rsqrt``.

    As ``_numerics.normalize_with_norm``: below the smallest normal squared norm the vector is
    zero (unit 0, norm 0, gradient 0); elsewhere ``du = (dv - u (u . dv)) / |v|``,
    ``dn = u . dv``, written out so that no ``|v|^-3`` can overflow.
    """
    unit, norm, _, _ = _unit_and_norm(v)
    return unit, norm


@unit_and_norm.defjvp
def _unit_and_norm_jvp(primals, tangents):
    (v,), (dv,) = primals, tangents
    unit, norm, inv, ok = _unit_and_norm(v)
    radial = dot3(unit, dv)  # 0 where ok is False: unit is 0 there
    dunit = tuple(jnp.where(ok, (d - u * radial) * inv, 0) for d, u in zip(dv, unit, strict=True))
    return (unit, norm), (dunit, radial)


@jax.custom_jvp
def fast_pow(x: Array, p: Array) -> Array:
    """``x ** p`` for ``x >= 0``, ``p >= 0`` as ``exp(p log x)``: vectorised on CPU.

    Same conventions as ``_numerics.safe_pow``: ``x`` below the smallest normal number counts
    as 0, where the value is ``0`` for ``p > 0`` and ``1`` for ``p == 0`` and both partial
    derivatives are 0. Elsewhere ``d/dx = p x^p / x`` (finite: ``x >= tiny``; exactly 0 where
    ``x^p`` underflows) and ``d/dp = x^p log x``. In float32 the relative error is at most
    about ``|p log x| * 2^-23`` (below 1e-5 wherever the result is a normal number).
    """
    ok = x > _tiny(x)
    y = jnp.exp(p * jnp.log(jnp.where(ok, x, 1)))
    return jnp.where(ok, y, jnp.where(p == 0, 1, 0).astype(y.dtype))


@fast_pow.defjvp
def _fast_pow_jvp(primals, tangents):
    x, p = primals
    dx, dp = tangents
    ok = x > _tiny(x)
    xs = jnp.where(ok, x, 1)
    log_x = jnp.log(xs)
    y_ok = jnp.exp(p * log_x)
    y = jnp.where(ok, y_ok, jnp.where(p == 0, 1, 0).astype(y_ok.dtype))
    dy_dx = jnp.where(ok, p * y_ok / xs, 0)
    dy_dp = jnp.where(ok, y_ok * log_x, 0)
    return y, dy_dx * dx + dy_dp * dp


def _cosine_parts(n: Vec, v: Vec):
    sq = dot3(v, v)
    ok = sq > _tiny(sq)
    inv = jnp.where(ok, jax.lax.rsqrt(jnp.where(ok, sq, 1)), 0)
    return dot3(n, v) * inv, inv


@jax.custom_jvp
def cosine_to(n: Vec, v: Vec) -> Array:
    """``n . (v / |v|)``: ``n`` against the direction of ``v`` (0 where ``v`` is the zero
    vector, below the smallest normal squared norm, with gradient 0 there).

    The same number as ``dot3(n, unit_and_norm(v)[0])`` without forming the unit vector; the
    JVP is that of the unit vector, ``d = dn . u + (n . dv - c (u . dv)) / |v|`` with
    ``c = n . u``, so no power of ``1 / |v|`` above the first appears.
    """
    return _cosine_parts(n, v)[0]


@cosine_to.defjvp
def _cosine_to_jvp(primals, tangents):
    (n, v), (dn, dv) = primals, tangents
    c, inv = _cosine_parts(n, v)
    u = tuple(x * inv for x in v)
    return c, dot3(dn, u) + (dot3(n, dv) - c * dot3(u, dv)) * inv


def _specular(model: str, normal: Vec, to_light: Vec, to_eye: Vec, n_dot_l: Array,
              shininess: Array) -> Array:
    """``_terms.blinn_phong`` / ``_terms.phong`` on plane-vectors (same conventions)."""
    if model == "blinn":
        with jax.named_scope("blinn_phong"):
            # N.H with H = (L + V) / |L + V|, 0 where L = -V.
            cosine = cosine_to(normal, tuple(a + b for a, b in zip(to_light, to_eye, strict=True)))
            spec = fast_pow(clamp01(cosine), shininess)
            return jnp.where(n_dot_l > 0, spec, 0)
    with jax.named_scope("phong"):
        reflected = tuple(2 * n_dot_l * n - a for n, a in zip(normal, to_light, strict=True))
        spec = fast_pow(clamp01(dot3(reflected, to_eye)), shininess)
        return jnp.where(n_dot_l > 0, spec, 0)


class LightTerms(NamedTuple):
    """What one light delivers to each pixel, as ``(*b)`` planes (``None``: effect absent).

    ``I = Att (I_a K_a + Spot (I_d K_d lambert + I_s K_s spec))`` per channel.
    """

    attenuation: Array | None
    spot: Array | None
    lambert: Array
    spec: Array | None


class Cone(NamedTuple):
    """A spot light's cone as the per-pixel maths reads it: the unit axis (a plane-vector) and
    the cosines of the half-angles Theta and Phi (each a scalar or a plane)."""

    axis: Vec
    cos_inner: Array
    cos_outer: Array


def spot_cone(light: SpotLight) -> Cone:
    """The :class:`Cone` of a spot light's fields (any leading shape: one light or a module)."""
    axis, _ = unit_and_norm(tuple(light.direction[..., i] for i in range(3)))
    return Cone(axis, jnp.cos(light.inner_angle), jnp.cos(light.outer_angle))


def _incident(light: AbstractLight, position: Vec, cone: Cone | None = None
              ) -> tuple[Vec, Array | None, Array | None]:
    """``(L, Att, Spot)`` for ONE light (fields without the light axis), as planes."""
    if isinstance(light, DirectionalLight):
        (dx, dy, dz), _ = unit_and_norm(tuple(light.direction[i] for i in range(3)))
        shape = jnp.broadcast_shapes(*(c.shape for c in position))
        return tuple(jnp.broadcast_to(-c, shape) for c in (dx, dy, dz)), None, None
    if not isinstance(light, PointLight | SpotLight):
        # Another light type: its own planar ``incident``, split into planes.
        inc = light.incident(jnp.stack(jnp.broadcast_arrays(*position)))
        squeeze = (lambda x: None if x is None else x[0])
        return vec(inc.to_light), squeeze(inc.attenuation), squeeze(inc.spot)
    to_light, distance = unit_and_norm(tuple(light.position[i] - position[i] for i in range(3)))
    att = None
    if light.attenuation is not None:
        att = _terms.attenuation(distance, light.attenuation)
    spot = None
    if isinstance(light, SpotLight):
        if cone is None:
            cone = spot_cone(light)
        cos_alpha = -dot3(cone.axis, to_light)
        spot = _terms.spot_cone(cos_alpha, cone.cos_inner, cone.cos_outer, light.falloff,
                                power=fast_pow)
    return to_light, att, spot


def light_terms(light: AbstractLight, normal: Vec, position: Vec, to_eye: Vec | None,
                shininess: Array, specular: str | None, cone: Cone | None = None) -> LightTerms:
    """The per-pixel factors of ONE light (its fields without the light axis).

    Args:
        light: one light (a light module indexed along its light axis).
        normal: unit normals (0 for a zero normal), planes ``(*b)``.
        position: surface positions, planes.
        to_eye: unit vectors towards the eye, planes; ``None`` when ``specular`` is ``None``.
        shininess: ``n_s``, a plane or a scalar.
        specular: ``"blinn"``, ``"phong"`` or ``None``.
        cone: a spot light's :class:`Cone`, when the caller has it already (``None``: from
            the light's fields).
    """
    to_light, att, spot = _incident(light, position, cone)
    n_dot_l = dot3(normal, to_light)
    lambert = _terms.lambert(n_dot_l)
    spec = None
    if specular is not None:
        spec = _specular(specular, normal, to_light, to_eye, n_dot_l, shininess)
    return LightTerms(att, spot, lambert, spec)
