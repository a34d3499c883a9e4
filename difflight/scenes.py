"""Built-in procedural G-buffers and demo scenes (ray-cast analytically in view space)."""

from __future__ import annotations

import numpy as np

from ._fog import LinearFog
from ._gbuffer import GBuffer
from ._lights import DirectionalLight, PointLight, SpotLight
from ._material import Material
from ._scene import Scene

__all__ = ["camera_rays", "sphere_on_plane", "demo_scene"]


def camera_rays(height: int, width: int, fov_y: float = np.deg2rad(40.0)) -> np.ndarray:
    """Unit view-space ray directions (H, W, 3) of a pinhole camera at the origin,
    looking down -z."""
    if height < 1 or width < 1:
        raise ValueError(f"camera_rays: height and width must be >= 1, got {height}x{width}")
    t = np.tan(fov_y / 2)
    x = (2 * (np.arange(width) + 0.5) / width - 1) * t * width / height
    y = (1 - 2 * (np.arange(height) + 0.5) / height) * t
    d = np.stack(np.broadcast_arrays(x[None, :], y[:, None], -np.ones((1, 1))), axis=-1)
    return d / np.linalg.norm(d, axis=-1, keepdims=True)


def sphere_on_plane(
    height: int = 96,
    width: int = 128,
    *,
    center=(0.0, 0.0, -4.0),
    radius: float = 1.0,
    floor: float = -1.0,
    depth: float = 12.0,
    fov_y: float = np.deg2rad(40.0),
) -> GBuffer:
    """A sphere resting on a floor plane ``y = floor``, seen from the origin (view space).

    The floor is kept out to ``depth`` units from the eye; pixels that hit nothing are masked.
    Returns a :class:`GBuffer` with unit normals, positions and mask (no albedo).
    """
    rays = camera_rays(height, width, fov_y)
    c = np.asarray(center, np.float64)
    # Sphere: |t d - c|^2 = r^2  ->  t^2 - 2 t (d.c) + |c|^2 - r^2 = 0.
    b = rays @ c
    disc = b**2 - (c @ c - radius**2)
    t_sphere = np.where(disc >= 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
    t_sphere = np.where(t_sphere > 0, t_sphere, np.inf)
    # Floor: t d_y = floor.
    with np.errstate(divide="ignore", invalid="ignore"):
        t_floor = np.where(rays[..., 1] < 0, floor / rays[..., 1], np.inf)
    t_floor = np.where(t_floor * np.linalg.norm(rays, axis=-1) <= depth, t_floor, np.inf)
    t = np.minimum(t_sphere, t_floor)
    mask = np.isfinite(t)
    t_safe = np.where(mask, t, 0.0)
    position = rays * t_safe[..., None]
    on_sphere = (t_sphere <= t_floor) & mask
    normal = np.where(on_sphere[..., None], (position - c) / radius, np.array([0.0, 1.0, 0.0]))
    normal = np.where(mask[..., None], normal, 0.0)
    return GBuffer(normal=normal, position=position, mask=mask)


def demo_scene(specular: str | None = "blinn", fog: bool = False) -> Scene:
    """The demo scene: one point, one directional and one spot light on a Blinn-Phong material."""
    lights = [
        PointLight(position=(2.0, 2.5, -2.0), ambient=(0.02, 0.02, 0.02),
                   diffuse=(0.9, 0.8, 0.7), specular=(1.0, 1.0, 1.0),
                   attenuation=(1.0, 0.05, 0.02)),
        DirectionalLight(direction=(0.3, -1.0, -0.4), ambient=(0.01, 0.01, 0.01),
                         diffuse=(0.25, 0.3, 0.4), specular=(0.3, 0.3, 0.3)),
        SpotLight(position=(-2.0, 3.0, -3.0), direction=(0.5, -1.0, -0.3),
                  inner_angle=0.35, outer_angle=0.6, falloff=1.5,
                  ambient=(0.0, 0.0, 0.0), diffuse=(0.6, 0.7, 1.0), specular=(0.8, 0.8, 0.8),
                  attenuation=(1.0, 0.02, 0.01)),
    ]
    material = Material(ka=(0.3, 0.3, 0.3), kd=(0.7, 0.45, 0.3), ks=(0.5, 0.5, 0.5),
                        shininess=24.0, emissive=(0.01, 0.0, 0.0))
    fog_ = LinearFog(color=(0.6, 0.65, 0.7), near=4.0, far=14.0) if fog else None
    return Scene(lights=lights, material=material, global_ambient=(0.05, 0.05, 0.06),
                 fog=fog_, specular=specular)
