"""The surface material of the lecture's model."""

from __future__ import annotations

import equinox as eqx
from jaxtyping import Array, Float

from ._checks import Rule, as_float, check_last_axis, check_rules
from ._mesh import Texture

__all__ = ["Material"]


class Material(eqx.Module):
    """Material coefficients ``K_a, K_d, K_s, n_s`` and the emitted intensity ``K_e``.

    Every field broadcasts against the image's ``(..., 3)`` the NumPy way: a scalar, an RGB
    triple ``(3,)``, or a per-pixel map ``(H, W, 1)`` / ``(H, W, 3)``. ``shininess`` (the
    lecture's ``n_s``) is a scalar or an ``(H, W, 1)`` map. All values are ``>= 0``.

    ``kd`` may be ``None``: then the G-buffer's ``albedo`` is ``K_d``. Exactly one of the two must
    be given, so each coefficient has one source of truth (:func:`difflight.shade` raises
    otherwise).

    On a mesh (:func:`difflight.shade_mesh` only) a field may also be a per-vertex array
    ``(V, c)`` or a :class:`difflight.Texture` (3 channels, 1 for ``shininess``).
    """

    ka: Float[Array, "*#b c"] | Float[Array, ""]
    kd: Float[Array, "*#b c"] | Float[Array, ""] | None
    ks: Float[Array, "*#b c"] | Float[Array, ""]
    shininess: Float[Array, "*#b 1"] | Float[Array, ""]
    emissive: Float[Array, "*#b c"] | Float[Array, ""]

    def __init__(self, ka, kd, ks, shininess, emissive=0.0):
        values = {}
        for name, value in (("ka", ka), ("kd", kd), ("ks", ks), ("emissive", emissive)):
            if value is None and name == "kd":
                values[name] = None
                continue
            if isinstance(value, Texture):
                values[name] = _texture(value, f"Material.{name}", 3)
                continue
            arr = as_float(value, f"Material.{name}")
            check_last_axis(arr, f"Material.{name}", (1, 3),
                            "a scalar, an RGB triple (3,) or a map (..., 1) / (..., 3)")
            values[name] = arr
        if isinstance(shininess, Texture):
            ns = _texture(shininess, "Material.shininess", 1)
        else:
            ns = as_float(shininess, "Material.shininess")
            check_last_axis(ns, "Material.shininess", (1,), "a scalar or a map (..., 1)")
        self.ka, self.kd, self.ks, self.emissive = (
            values["ka"], values["kd"], values["ks"], values["emissive"])
        self.shininess = ns
        check_rules(self._rules())

    def _rules(self) -> list[Rule]:
        """Every coefficient, maps and textures included, is finite and ``>= 0``."""
        rules = []
        for name in ("ka", "kd", "ks", "emissive", "shininess"):
            value = getattr(self, name)
            if isinstance(value, Texture):
                rules.append(Rule("nonnegative", f"Material.{name}.texels", value.texels))
            elif value is not None:
                rules.append(Rule("nonnegative", f"Material.{name}", value))
        return rules


def _texture(texture: Texture, name: str, channels: int) -> Texture:
    if texture.channels not in (1, channels):
        raise ValueError(f"{name}: expected a texture of {channels} channel(s), got "
                         f"{texture.channels}")
    return texture
