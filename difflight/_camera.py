"""World space to view space: the lecture's OpenGL pitfall made explicit.

OpenGL stores light positions and directions in view space, transformed by the model-view
matrix current when they were set. difflight shades in whatever single space its inputs share;
:class:`Camera` moves lights and G-buffers given in world space into view space (eye at the
origin, looking down -z, y up), where ``shade``'s default ``eye=(0, 0, 0)`` is right.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import as_float, as_matrix, is_concrete
from ._gbuffer import GBuffer
from ._lights import AbstractLight
from ._scene import Scene

__all__ = ["Camera", "look_at"]


class Camera(eqx.Module):
    """A rigid world-to-view transform ``x_view = R x_world + t`` (a 4x4 view matrix).

    Args:
        view_matrix: (4, 4) with an orthonormal rotation block and last row (0, 0, 0, 1), as
            built by :func:`look_at` or ``gluLookAt``. Non-rigid matrices are rejected: they
            would change the distances that attenuation and fog depend on.
    """

    view_matrix: Float[Array, "4 4"]

    def __init__(self, view_matrix):
        m = as_matrix(view_matrix, "Camera.view_matrix", (4, 4))
        if is_concrete(m):
            a = np.asarray(m, np.float64)
            tol = 1e-5 if m.dtype == jnp.float32 else 1e-10
            if not np.allclose(a[3], [0, 0, 0, 1], atol=tol):
                raise ValueError(f"Camera.view_matrix: last row must be (0, 0, 0, 1), got {a[3]}")
            r = a[:3, :3]
            if not np.allclose(r @ r.T, np.eye(3), atol=tol) or np.linalg.det(r) < 0:
                raise ValueError(
                    "Camera.view_matrix: the 3x3 block must be a rotation (rigid view)")
        self.view_matrix = m

    @property
    def rotation(self) -> Array:
        return self.view_matrix[:3, :3]

    @property
    def translation(self) -> Array:
        return self.view_matrix[:3, 3]

    @property
    def eye(self) -> Float[Array, "3"]:
        """The eye position in world space, ``-R^T t``."""
        return -self.rotation.T @ self.translation

    def point(self, x: Float[Array, "*b 3"]) -> Float[Array, "*b 3"]:
        """World-space points (..., 3) to view space."""
        return jnp.asarray(x) @ self.rotation.T + self.translation

    def vector(self, v: Float[Array, "*b 3"]) -> Float[Array, "*b 3"]:
        """World-space directions or normals (..., 3) to view space (rotation only)."""
        return jnp.asarray(v) @ self.rotation.T

    def transform(self, obj):
        """Move a light, a :class:`Scene` (its lights) or a :class:`GBuffer` to view space."""
        if isinstance(obj, AbstractLight):
            return obj.transformed(self.rotation, self.translation)
        if isinstance(obj, Scene):
            lights = tuple(self.transform(light) for light in obj.lights)
            return eqx.tree_at(lambda s: s.lights, obj, lights)
        if isinstance(obj, GBuffer):
            return eqx.tree_at(
                lambda g: (g.normal, g.position), obj,
                (self.vector(obj.normal), self.point(obj.position)))
        raise TypeError(
            f"Camera.transform: expected a light, Scene or GBuffer, got {type(obj).__name__}")


def look_at(eye, target, up=(0.0, 1.0, 0.0)) -> Camera:
    """The view of an eye at ``eye`` looking at ``target`` with ``up`` roughly up (gluLookAt)."""
    eye_, target_, up_ = (as_float(v, f"look_at.{n}") for v, n in
                          ((eye, "eye"), (target, "target"), (up, "up")))
    for v, n in ((eye_, "eye"), (target_, "target"), (up_, "up")):
        if v.shape != (3,):
            raise ValueError(f"look_at.{n}: expected shape (3,), got {tuple(v.shape)}")
    forward = target_ - eye_
    if is_concrete(forward) and not np.linalg.norm(np.asarray(forward)) > 0:
        raise ValueError("look_at.target: must differ from eye")
    forward = forward / jnp.linalg.norm(forward)
    side = jnp.cross(forward, up_)
    if is_concrete(side) and not np.linalg.norm(np.asarray(side)) > 1e-12:
        raise ValueError("look_at.up: must not be parallel to the viewing direction")
    side = side / jnp.linalg.norm(side)
    true_up = jnp.cross(side, forward)
    rotation = jnp.stack([side, true_up, -forward])
    view = jnp.eye(4, dtype=rotation.dtype).at[:3, :3].set(rotation).at[:3, 3].set(-rotation @ eye_)
    return Camera(view)
