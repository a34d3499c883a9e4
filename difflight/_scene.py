"""The scene: lights, material, global ambient, fog and the choice of specular model."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import equinox as eqx
from jaxtyping import Array, Float

from ._checks import Rule, as_float, check_last_axis, check_rules
from ._fog import LinearFog
from ._lights import AbstractLight
from ._material import Material

__all__ = ["Scene", "SPECULAR_MODELS"]

SPECULAR_MODELS = ("blinn", "phong", None)


class Scene(eqx.Module):
    """Everything but the geometry. Its *structure* decides what is simulated.

    Args:
        lights: a sequence of light modules (:class:`PointLight`, :class:`DirectionalLight`,
            :class:`SpotLight`), each holding one or more lights of its type. Stored as a tuple
            in the given order. Stack lights of one type into one module: each module is one
            ``scan`` in the compiled program, however many lights it holds.
        material: the :class:`Material`.
        global_ambient: ``I_globalAmbient``, scalar or RGB (3,).
        fog: a :class:`LinearFog`, or ``None`` for no fog (nothing traced).
        specular: ``"blinn"`` (Blinn-Phong, ``max(N.H, 0)^ns``), ``"phong"`` (``max(R.V, 0)^ns``)
            or ``None`` for no specular term at all (nothing traced, not even ``V``).
    """

    lights: tuple[AbstractLight, ...]
    material: Material
    global_ambient: Float[Array, "3"] | Float[Array, ""]
    fog: LinearFog | None
    specular: Literal["blinn", "phong"] | None = eqx.field(static=True)

    def __init__(self, lights, material, global_ambient=0.0, fog=None, specular="blinn"):
        if isinstance(lights, AbstractLight) or not isinstance(lights, Sequence):
            raise TypeError(
                "Scene.lights: expected a sequence of lights, e.g. [PointLight(...)], "
                f"got {type(lights).__name__}")
        for i, light in enumerate(lights):
            if not isinstance(light, AbstractLight):
                raise TypeError(
                    f"Scene.lights[{i}]: expected a PointLight, DirectionalLight or SpotLight, "
                    f"got {type(light).__name__}")
        if not isinstance(material, Material):
            raise TypeError(f"Scene.material: expected a Material, got {type(material).__name__}")
        if fog is not None and not isinstance(fog, LinearFog):
            raise TypeError(f"Scene.fog: expected a LinearFog or None, got {type(fog).__name__}")
        if specular not in SPECULAR_MODELS:
            raise ValueError(
                f"Scene.specular: expected one of {SPECULAR_MODELS}, got {specular!r}")
        ga = as_float(global_ambient, "Scene.global_ambient")
        if ga.ndim > 1:
            raise ValueError(f"Scene.global_ambient: expected a scalar or (3,), got {ga.shape}")
        check_last_axis(ga, "Scene.global_ambient", (3,), "a scalar or an RGB triple (3,)")
        self.lights = tuple(lights)
        self.material = material
        self.global_ambient = ga
        self.fog = fog
        self.specular = specular
        check_rules(self._own_rules())

    def _own_rules(self) -> list[Rule]:
        return [Rule("nonnegative", "Scene.global_ambient", self.global_ambient)]

    def _rules(self) -> list[Rule]:
        """Every value rule of the scene: its own and its lights', material's and fog's."""
        rules = self._own_rules()
        for i, light in enumerate(self.lights):
            owner = type(light).__name__
            rules += [r._replace(name=r.name.replace(owner, f"Scene.lights[{i}]", 1))
                      for r in light._rules()]
        rules += self.material._rules()
        if self.fog is not None:
            rules += self.fog._rules()
        return rules
