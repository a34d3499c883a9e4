"""Atmospheric attenuation (depth cueing)."""

from __future__ import annotations

import equinox as eqx
import numpy as np
from jaxtyping import Array, Float

from ._checks import Rule, as_float, check_last_axis, check_rules, is_concrete

__all__ = ["LinearFog"]


class LinearFog(eqx.Module):
    """Linear fog ``I_final = S I_local + (1 - S) I_fog``.

    ``S = clip((far - |v|) / (far - near), 0, 1)``, with ``|v|`` the distance from the eye.

    Args:
        color: ``I_fog``, scalar or RGB (3,), linear.
        near: distance from the eye (``|v|``, same units as positions) where fog starts.
        far: distance where the fog is complete; must be ``> near``.
    """

    color: Float[Array, "3"] | Float[Array, ""]
    near: Float[Array, ""]
    far: Float[Array, ""]

    def __init__(self, color, near, far):
        self.color = as_float(color, "LinearFog.color")
        if self.color.ndim > 1:
            raise ValueError(f"LinearFog.color: expected a scalar or (3,), got {self.color.shape}")
        check_last_axis(self.color, "LinearFog.color", (3,), "a scalar or an RGB triple (3,)")
        self.near = as_float(near, "LinearFog.near")
        self.far = as_float(far, "LinearFog.far")
        for name, v in (("near", self.near), ("far", self.far)):
            if v.ndim != 0:
                raise ValueError(f"LinearFog.{name}: expected a scalar, got shape {v.shape}")
        check_rules(self._rules()[:3])  # finite first; the order is checked as given below
        # Compared as given (float64), before rounding: near and far 1e-9 apart are valid even
        # though float32 stores them equal (shade then treats the ramp as a step).
        if is_concrete(near) and is_concrete(far) and is_concrete(self.near):
            n64, f64 = np.float64(np.asarray(near)), np.float64(np.asarray(far))
            if not f64 > n64:
                raise ValueError(f"LinearFog.far: must be > near, got near={float(n64)!r}, "
                                 f"far={float(f64)!r}")

    def _rules(self) -> list[Rule]:
        """The colour is finite and ``>= 0``, near and far finite, ``near <= far`` as stored
        (the constructor also requires ``far > near`` as given, before rounding)."""
        return [Rule("nonnegative", "LinearFog.color", self.color),
                Rule("finite", "LinearFog.near", self.near),
                Rule("finite", "LinearFog.far", self.far),
                Rule("at_most", "LinearFog.near", self.near, self.far, "far")]
