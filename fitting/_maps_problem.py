"""The built-in test problem of the maps fit: a textured sphere on a plane under N point lights.

Built from difflight's public API only (``dl.scenes.sphere_on_plane``, ``dl.Material`` with
(H, W, c) maps, ``dl.PointLight``, ``dl.shade``).
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import difflight as dl

from ._maps_setup import render_images

__all__ = ["MapsTestProblem", "maps_test_problem", "procedural_maps", "light_positions"]

_KD_PALETTE = np.array([[0.80, 0.25, 0.20], [0.20, 0.60, 0.30], [0.25, 0.35, 0.80],
                        [0.75, 0.70, 0.30]])
_KS_LEVELS = np.array([0.15, 0.40, 0.70])
_SHININESS_LEVELS = np.array([6.0, 12.0, 24.0, 40.0])
_CENTER = np.array([0.0, 0.0, -4.0])


class MapsTestProblem(NamedTuple):
    """What :func:`maps_test_problem` returns.

    Attributes:
        scene: the true scene: material maps kd (H, W, 3), ks (H, W, 1), shininess (H, W, 1),
            ``ka = 0.1``, one :class:`difflight.PointLight` module holding the N lights.
        gbuffer: the sphere-on-plane G-buffer, sample shape (H, W), background masked.
        targets: (N, H, W, 3) one image per light (``render_images(scene, gbuffer)``), plus
            Gaussian noise of standard deviation ``noise``.
        initial: the starting scene: constant maps (kd 0.5, ks 0.3, shininess 15) and the light
            positions moved by ``light_offset`` (view-space units) in seeded random directions.
    """

    scene: dl.Scene
    gbuffer: dl.GBuffer
    targets: Float[Array, "n h w 3"]
    initial: dl.Scene


def procedural_maps(position: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The procedural maps at view-space surface points ``position`` (..., 3).

    * kd: stripes 0.5 units wide across ``0.8 x + 0.6 z``, four RGB colours;
    * ks: 3-D checker patches of 2/3 units, levels 0.15 / 0.4 / 0.7;
    * shininess: patches of about one unit, levels 6 / 12 / 24 / 40.

    Returns ``(kd (..., 3), ks (..., 1), shininess (..., 1))`` as float64 NumPy arrays.
    """
    p = np.asarray(position, np.float64)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    stripe = np.floor(2.0 * (0.8 * x + 0.6 * z)).astype(int) % 4
    checker = (np.floor(1.5 * x) + np.floor(1.5 * y) + np.floor(1.5 * z)).astype(int) % 3
    patch = (np.floor(x) + 2 * np.floor(0.7 * z) + np.floor(1.3 * y)).astype(int) % 4
    return _KD_PALETTE[stripe], _KS_LEVELS[checker][..., None], _SHININESS_LEVELS[patch][..., None]


def light_positions(n_lights: int) -> np.ndarray:
    """(N, 3) light positions 4 units from the sphere's centre, in front of and above it.

    Azimuths spread evenly over -60..60 degrees about the direction towards the camera,
    elevations alternating 20 and 50 degrees above the horizon (so every light is above the floor).
    """
    if n_lights < 1:
        raise ValueError(f"light_positions: n_lights must be >= 1, got {n_lights}")
    azimuth = np.deg2rad(np.linspace(-60.0, 60.0, n_lights) if n_lights > 1 else np.zeros(1))
    elevation = np.deg2rad(np.where(np.arange(n_lights) % 2 == 0, 20.0, 50.0))
    direction = np.stack([np.cos(elevation) * np.sin(azimuth), np.sin(elevation),
                          np.cos(elevation) * np.cos(azimuth)], axis=-1)
    return _CENTER + 4.0 * direction


def maps_test_problem(
    height: int = 64,
    width: int = 64,
    n_lights: int = 8,
    *,
    light_offset: float = 0.0,
    noise: float = 0.0,
    seed: int = 0,
    specular: str = "blinn",
) -> MapsTestProblem:
    """A sphere and a plane with textured maps (stripes of kd, patches of ks and shininess),
    under ``n_lights`` point lights placed around the object (see :func:`light_positions`),
    one image per light.

    The lights are white (``I_d = I_s = 1``, ``I_a = 0.02``) with attenuation
    ``(1, 0, 0.02)``; the global ambient is 0.02. All lights are above the floor, so the lower cap
    of the sphere (normals pointing down, visible from the camera) is never lit: those pixels are
    what the conditioning map must flag. Arrays use the default float dtype (float64 under
    ``jax_enable_x64``).

    Args:
        height, width: image size in pixels.
        n_lights: number of lights = number of images.
        light_offset: distance by which the initial light positions are moved from the truth.
        noise: standard deviation of the Gaussian noise added to the targets.
        seed: seed of the noise and of the light offsets.
        specular: ``"blinn"`` or ``"phong"``.
    """
    gbuffer = dl.scenes.sphere_on_plane(height, width)
    dtype = jnp.result_type(float)
    kd, ks, shininess = procedural_maps(np.asarray(gbuffer.position))
    truth_lights = light_positions(n_lights)
    colours = dict(ambient=0.02, diffuse=1.0, specular=1.0, attenuation=(1.0, 0.0, 0.02))

    def scene_with(kd_, ks_, ns_, positions):
        material = dl.Material(ka=0.1, kd=jnp.asarray(kd_, dtype), ks=jnp.asarray(ks_, dtype),
                               shininess=jnp.asarray(ns_, dtype))
        light = dl.PointLight(position=jnp.asarray(positions, dtype), **colours)
        return dl.Scene([light], material, global_ambient=0.02, specular=specular)

    scene = scene_with(kd, ks, shininess, truth_lights)
    rng = np.random.default_rng(seed)
    targets = render_images(scene, gbuffer)
    if noise:
        targets = targets + jnp.asarray(noise * rng.standard_normal(targets.shape), dtype)
    direction = rng.standard_normal((n_lights, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    shape = gbuffer.shape
    initial = scene_with(np.full(shape + (3,), 0.5), np.full(shape + (1,), 0.3),
                         np.full(shape + (1,), 15.0), truth_lights + light_offset * direction)
    return MapsTestProblem(scene, gbuffer, targets, initial)
