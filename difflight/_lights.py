"""Light sources: point, directional and spot lights.

One light module holds N lights of one type: every field has a leading light axis after
construction (a field given without it is broadcast), and shading reduces over that axis with a
``lax.scan``, so a scene traces each light *type* once however many lights it has.

A light's only job is geometric: :meth:`AbstractLight.incident` turns surface positions into the
unit vector towards the light ``L`` and, where the light type has them, the attenuation and the
spotlight effect. The terms of the equation (``_terms``) do the rest.
"""

from __future__ import annotations

import abc
from typing import NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _terms
from ._checks import Rule, as_float, broadcast_lights, check_rules
from ._numerics import dot, normalize_with_norm, safe_normalize

__all__ = ["AbstractLight", "PointLight", "DirectionalLight", "SpotLight", "Incident"]


class Incident(NamedTuple):
    """What one light delivers to a field of surface points (planar arrays).

    ``to_light`` (3, *b) is the unit vector L from the point to the light (0 where the point
    coincides with the light). ``attenuation`` and ``spot`` are (1, *b) factors, or ``None``
    where the light has no such effect (and nothing was traced for it).
    """

    to_light: Array
    attenuation: Array | None
    spot: Array | None


def _column(v: Array, batch_ndim: int) -> Array:
    """A (3,) vector or () scalar of one light, shaped to broadcast against planar (3, *b)."""
    return v.reshape(v.shape + (1,) * batch_ndim)


def _vectors(x, owner: str, name: str) -> Array:
    arr = as_float(x, f"{owner}.{name}")
    if arr.ndim not in (1, 2) or arr.shape[-1] != 3:
        raise ValueError(f"{owner}.{name}: expected shape (3,) or (N, 3), got {tuple(arr.shape)}")
    return arr


def _colours(owner: str, n: int, **colours) -> tuple[Array, ...]:
    return tuple(broadcast_lights(as_float(value, f"{owner}.{name}"), n, (3,), f"{owner}.{name}")
                 for name, value in colours.items())


def _attenuation(value, owner: str, n: int) -> Array | None:
    if value is None:
        return None
    return broadcast_lights(as_float(value, f"{owner}.attenuation"), n, (3,),
                            f"{owner}.attenuation")


def _rotate(vectors: Array, rotation: Array) -> Array:
    return vectors @ rotation.T


class AbstractLight(eqx.Module):
    """Interface of a light type. Every field carries a leading light axis of size ``count``.

    ``ambient``, ``diffuse`` and ``specular`` are the light's intensities ``I_a``, ``I_d``,
    ``I_s``: RGB, shape (N, 3), linear units.
    """

    ambient: eqx.AbstractVar[Float[Array, "n 3"]]
    diffuse: eqx.AbstractVar[Float[Array, "n 3"]]
    specular: eqx.AbstractVar[Float[Array, "n 3"]]

    def _rules(self) -> list[Rule]:
        """The value rules of this module's fields (checked at construction, by ``shade``
        outside ``jit`` and, through ``eqx.error_if``, inside it): intensities and attenuation
        coefficients finite and ``>= 0``, positions finite, directions finite and non-zero,
        spot angles ordered."""
        owner = type(self).__name__
        rules = []
        for name in ("position", "direction"):
            if hasattr(self, name):
                rules.append(Rule("finite", f"{owner}.{name}", getattr(self, name)))
        if hasattr(self, "direction"):
            rules.append(Rule("nonzero", f"{owner}.direction", self.direction))
        for name in ("ambient", "diffuse", "specular", "attenuation", "inner_angle",
                     "outer_angle", "falloff"):
            if getattr(self, name, None) is not None:
                rules.append(Rule("nonnegative", f"{owner}.{name}", getattr(self, name)))
        if hasattr(self, "inner_angle"):
            rules += [Rule("at_most", f"{owner}.inner_angle", self.inner_angle, self.outer_angle,
                           "outer_angle"),
                      Rule("at_most", f"{owner}.outer_angle", self.outer_angle, np.pi, "pi")]
        return rules

    @property
    def count(self) -> int:
        """Number of lights held by this module (the size of the leading light axis)."""
        return self.ambient.shape[0]

    @abc.abstractmethod
    def incident(self, position: Float[Array, "3 *b"]) -> Incident:
        """For ONE light (fields without the light axis) and planar positions (3, *b)."""

    @abc.abstractmethod
    def transformed(self, rotation: Array, translation: Array) -> AbstractLight:
        """The same lights after the rigid map ``x -> rotation @ x + translation``."""


class PointLight(AbstractLight):
    """Point lights: light from ``position`` in all directions, attenuated with distance.

    Args:
        position: (3,) or (N, 3) light positions, in the shading space (view space by default).
        ambient, diffuse, specular: intensities ``I_a, I_d, I_s``: scalar, (3,) RGB or (N, 3).
        attenuation: ``(c1, c2, c3)`` (or (N, 3)) for ``Att = min(1 / (c1 + c2 d + c3 d^2), 1)``,
            all ``>= 0``; ``None`` means no attenuation at all (``Att = 1``, nothing traced).
    """

    position: Float[Array, "n 3"]
    ambient: Float[Array, "n 3"]
    diffuse: Float[Array, "n 3"]
    specular: Float[Array, "n 3"]
    attenuation: Float[Array, "n 3"] | None

    def __init__(self, position, ambient, diffuse, specular, attenuation=None):
        self.position = _vectors(position, "PointLight", "position").reshape(-1, 3)
        n = self.position.shape[0]
        self.ambient, self.diffuse, self.specular = _colours(
            "PointLight", n, ambient=ambient, diffuse=diffuse, specular=specular
        )
        self.attenuation = _attenuation(attenuation, "PointLight", n)
        check_rules(self._rules())

    def incident(self, position):
        offset = _column(self.position, position.ndim - 1) - position
        to_light, distance = normalize_with_norm(offset)
        att = None if self.attenuation is None else _terms.attenuation(distance, self.attenuation)
        return Incident(to_light, att, None)

    def transformed(self, rotation, translation):
        return eqx.tree_at(
            lambda x: x.position, self, _rotate(self.position, rotation) + translation
        )


class DirectionalLight(AbstractLight):
    """Directional lights (infinitely far, parallel rays, no attenuation).

    Args:
        direction: (3,) or (N, 3): the way the light TRAVELS (from the light towards the scene).
            The lecture's L (towards the light) is ``-direction / |direction|``. Need not be unit.
        ambient, diffuse, specular: intensities ``I_a, I_d, I_s``: scalar, (3,) RGB or (N, 3).
    """

    direction: Float[Array, "n 3"]
    ambient: Float[Array, "n 3"]
    diffuse: Float[Array, "n 3"]
    specular: Float[Array, "n 3"]

    def __init__(self, direction, ambient, diffuse, specular):
        self.direction = _vectors(direction, "DirectionalLight", "direction").reshape(-1, 3)
        n = self.direction.shape[0]
        self.ambient, self.diffuse, self.specular = _colours(
            "DirectionalLight", n, ambient=ambient, diffuse=diffuse, specular=specular
        )
        check_rules(self._rules())

    def incident(self, position):
        to_light = -safe_normalize(_column(self.direction, position.ndim - 1))
        return Incident(jnp.broadcast_to(to_light, position.shape), None, None)

    def transformed(self, rotation, translation):
        return eqx.tree_at(lambda x: x.direction, self, _rotate(self.direction, rotation))


class SpotLight(AbstractLight):
    """Spot lights: a point light restricted to a cone, with the lecture's falloff.

    Args:
        position: (3,) or (N, 3) light positions.
        direction: (3,) or (N, 3) cone axis, pointing AWAY from the light (where it shines).
        inner_angle: Theta, the HALF-angle of the fully lit inner cone, radians, from the axis.
        outer_angle: Phi, the HALF-angle of the outer cone, radians; ``0 <= Theta <= Phi <= pi``.
            (Direct3D 9's ``D3DLIGHT9`` states Theta and Phi as FULL cone angles: halve those.)
        falloff: P >= 0, the exponent of ``((cos a - cos Phi) / (cos Theta - cos Phi))^P``.
        ambient, diffuse, specular: intensities ``I_a, I_d, I_s``: scalar, (3,) RGB or (N, 3).
        attenuation: ``(c1, c2, c3)`` or ``None``, as for :class:`PointLight`.
    """

    position: Float[Array, "n 3"]
    direction: Float[Array, "n 3"]
    inner_angle: Float[Array, " n"]
    outer_angle: Float[Array, " n"]
    falloff: Float[Array, " n"]
    ambient: Float[Array, "n 3"]
    diffuse: Float[Array, "n 3"]
    specular: Float[Array, "n 3"]
    attenuation: Float[Array, "n 3"] | None

    def __init__(
        self,
        position,
        direction,
        inner_angle,
        outer_angle,
        falloff,
        ambient,
        diffuse,
        specular,
        attenuation=None,
    ):
        self.position = _vectors(position, "SpotLight", "position").reshape(-1, 3)
        n = self.position.shape[0]
        self.direction = broadcast_lights(
            _vectors(direction, "SpotLight", "direction"), n, (3,), "SpotLight.direction"
        )
        self.inner_angle, self.outer_angle, self.falloff = (
            broadcast_lights(as_float(value, f"SpotLight.{name}"), n, (), f"SpotLight.{name}")
            for name, value in (("inner_angle", inner_angle), ("outer_angle", outer_angle),
                                ("falloff", falloff)))
        self.ambient, self.diffuse, self.specular = _colours(
            "SpotLight", n, ambient=ambient, diffuse=diffuse, specular=specular
        )
        self.attenuation = _attenuation(attenuation, "SpotLight", n)
        check_rules(self._rules())

    def incident(self, position):
        nb = position.ndim - 1
        to_light, distance = normalize_with_norm(_column(self.position, nb) - position)
        att = None if self.attenuation is None else _terms.attenuation(distance, self.attenuation)
        axis = safe_normalize(_column(self.direction, nb))
        spot = _terms.spotlight_effect(
            -dot(axis, to_light), self.inner_angle, self.outer_angle, self.falloff
        )
        return Incident(to_light, att, spot)

    def transformed(self, rotation, translation):
        return eqx.tree_at(
            lambda x: (x.position, x.direction),
            self,
            (_rotate(self.position, rotation) + translation, _rotate(self.direction, rotation)),
        )
