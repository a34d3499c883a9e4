"""Two reference implementations of the shading workload, written without ``difflight``.

Both compute, per pixel, for point lights with attenuation and a Blinn-Phong highlight,

    I = Ke + Ga Ka + sum_i Att_i [ Ia_i Ka + Id_i Kd max(N.L_i, 0) + Is_i Ks spec_i ]
    Att_i = min(1 / (c1 + c2 d_i + c3 d_i^2), 1),   spec_i = max(N.H_i, 0)^ns if N.L_i > 0 else 0
    L_i = (p_i - x) / d_i,  V = (eye - x) / |eye - x|,  H_i = (L_i + V) / |L_i + V|,

the way users write it today, so that ``benchmarks/shading.py`` can put ``dl.shade`` beside
them in one run. They share no code with the library.

* :func:`numpy_shade` is plain NumPy on ``(H, W, 3)`` arrays, one light at a time.
* :func:`broadcast_shade` is the PyTorch3D-style expression (``pytorch3d.renderer.lighting``
  writes its lights the same way): every light broadcast on a leading axis, ``(N, H, W, 3)``
  intermediates, normalisation by ``x / |x|`` over the trailing size-3 axis, ``power`` for the
  highlight. ``jax.jit`` of it is "the naive jit" of the benchmark.

Inputs (all float32, ``H x W`` image, ``N`` lights): ``normal, position, albedo (= Kd), ka, ks,
emissive`` ``(H, W, 3)``; ``shininess`` ``(H, W, 1)``; ``light_position, ambient, diffuse,
specular, attenuation`` ``(N, 3)``; ``global_ambient`` ``(3,)``; ``eye`` ``(3,)``.
Normals need not be unit; nothing here is guarded against zero vectors (the workload has none).
"""

from __future__ import annotations

import numpy as np

MAPS = ("normal", "position", "albedo", "ka", "ks", "shininess", "emissive")
LIGHTS = ("light_position", "ambient", "diffuse", "specular", "attenuation")


def _unit_np(v: np.ndarray) -> np.ndarray:
    return v / np.sqrt(np.sum(v * v, axis=-1, keepdims=True))


def numpy_shade(inputs: dict[str, np.ndarray]) -> np.ndarray:
    """Plain NumPy, float32, one light per loop iteration. Returns ``(H, W, 3)``."""
    n = _unit_np(inputs["normal"])
    x = inputs["position"]
    v = _unit_np(inputs["eye"] - x)
    ka, kd, ks, ns = inputs["ka"], inputs["albedo"], inputs["ks"], inputs["shininess"]
    out = inputs["emissive"] + inputs["global_ambient"] * ka
    for i in range(inputs["light_position"].shape[0]):
        to_light = inputs["light_position"][i] - x
        d = np.sqrt(np.sum(to_light * to_light, axis=-1, keepdims=True))
        l_unit = to_light / d
        c1, c2, c3 = inputs["attenuation"][i]
        att = np.minimum(1.0 / (c1 + c2 * d + c3 * d * d), 1.0)
        n_dot_l = np.sum(n * l_unit, axis=-1, keepdims=True)
        h = _unit_np(l_unit + v)
        n_dot_h = np.maximum(np.sum(n * h, axis=-1, keepdims=True), 0.0)
        spec = np.where(n_dot_l > 0, n_dot_h ** ns, 0.0)
        out = out + att * (inputs["ambient"][i] * ka
                           + inputs["diffuse"][i] * kd * np.maximum(n_dot_l, 0.0)
                           + inputs["specular"][i] * ks * spec)
    return out.astype(np.float32)


def broadcast_shade(inputs):
    """The broadcast expression in ``jax.numpy`` (lights on a leading axis). ``(H, W, 3)``.

    Written to be wrapped in ``jax.jit`` as it stands; differentiable with ``jax.grad``.
    """
    import jax.numpy as jnp

    def unit(v):
        return v / jnp.linalg.norm(v, axis=-1, keepdims=True)

    n = unit(inputs["normal"])[None]                      # (1, H, W, 3)
    x = inputs["position"][None]
    v = unit(inputs["eye"] - x)
    lp = inputs["light_position"][:, None, None, :]       # (N, 1, 1, 3)
    to_light = lp - x                                     # (N, H, W, 3)
    d = jnp.linalg.norm(to_light, axis=-1, keepdims=True)
    l_unit = to_light / d
    c = inputs["attenuation"][:, None, None, :]
    att = jnp.minimum(1.0 / (c[..., 0:1] + c[..., 1:2] * d + c[..., 2:3] * d * d), 1.0)
    n_dot_l = jnp.sum(n * l_unit, axis=-1, keepdims=True)
    h = unit(l_unit + v)
    n_dot_h = jnp.maximum(jnp.sum(n * h, axis=-1, keepdims=True), 0.0)
    spec = jnp.where(n_dot_l > 0, jnp.power(n_dot_h, inputs["shininess"][None]), 0.0)
    colour = lambda k: inputs[k][:, None, None, :]        # noqa: E731
    ka, kd, ks = inputs["ka"], inputs["albedo"], inputs["ks"]
    per_light = att * (colour("ambient") * ka + colour("diffuse") * kd * jnp.maximum(n_dot_l, 0.0)
                       + colour("specular") * ks * spec)
    return inputs["emissive"] + inputs["global_ambient"] * ka + jnp.sum(per_light, axis=0)
