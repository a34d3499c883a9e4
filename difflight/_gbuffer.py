"""G-buffers: what a rasteriser leaves per pixel (or per vertex) for deferred shading."""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from ._checks import as_float

__all__ = ["GBuffer"]


class GBuffer(eqx.Module):
    """Per-sample surface attributes, all in the shading space (view space by default).

    Args:
        normal: (..., 3) surface normals. Need not be unit length: :func:`difflight.shade`
            normalises them (a zero normal, e.g. a hole, receives no direct light).
        position: (..., 3) surface positions.
        albedo: optional (..., 3) per-sample diffuse coefficient ``K_d``. When given, the
            material's ``kd`` must be ``None`` (one source of truth per coefficient).
        mask: optional (...) booleans, True where there is a surface. Masked-out samples shade
            to 0, or to the fog colour when the scene has fog; their values are never read.

    Any leading shape works: (H, W) for an image, (V,) for mesh vertices.
    Finiteness is checked by :func:`difflight.shade` (see its ``nonfinite`` argument).
    """

    normal: Float[Array, "*b 3"]
    position: Float[Array, "*b 3"]
    albedo: Float[Array, "*b 3"] | None
    mask: Bool[Array, "*b"] | None

    def __init__(self, normal, position, albedo=None, mask=None):
        self.normal = as_float(normal, "GBuffer.normal")
        self.position = as_float(position, "GBuffer.position")
        if self.normal.ndim < 1 or self.normal.shape[-1] != 3:
            raise ValueError(
                f"GBuffer.normal: expected shape (..., 3), got {tuple(self.normal.shape)}")
        if self.position.shape != self.normal.shape:
            raise ValueError(
                f"GBuffer.position: expected shape {tuple(self.normal.shape)} like normal, "
                f"got {tuple(self.position.shape)}")
        if albedo is None:
            self.albedo = None
        else:
            self.albedo = as_float(albedo, "GBuffer.albedo")
            if self.albedo.shape != self.normal.shape:
                raise ValueError(
                    f"GBuffer.albedo: expected shape {tuple(self.normal.shape)} like normal, "
                    f"got {tuple(self.albedo.shape)}")
        if mask is None:
            self.mask = None
        else:
            self.mask = jnp.asarray(mask)
            if self.mask.dtype != jnp.bool_:
                raise TypeError(f"GBuffer.mask: expected booleans, got dtype {self.mask.dtype}")
            if self.mask.shape != self.normal.shape[:-1]:
                raise ValueError(
                    f"GBuffer.mask: expected shape {tuple(self.normal.shape[:-1])}, "
                    f"got {tuple(self.mask.shape)}")

    @property
    def shape(self) -> tuple[int, ...]:
        """The sample shape (the leading axes), e.g. (H, W)."""
        return tuple(self.normal.shape[:-1])
