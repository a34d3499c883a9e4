"""``shade``: the lecture's whole lighting equation over a G-buffer, as one compiled program.

    I_final = S I_local + (1 - S) I_fog
    I_local = K_e + I_ga K_a + sum_i Att_i [ I_a,i K_a + Spot_i (I_d,i K_d max(N.L, 0) + I_s,i K_s spec_i) ]

Only the effects the scene's *structure* asks for are traced: no spot light, no cone; no
attenuation, no distance; ``specular=None``, no view vector and no power; ``fog=None``, no fog.
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _terms
from ._checks import as_float, is_concrete
from ._gbuffer import GBuffer
from ._lights import AbstractLight, _column
from ._numerics import dot, safe_norm, safe_normalize
from ._scene import Scene

__all__ = ["shade"]

_SPECULAR = {"blinn": _terms.blinn_phong, "phong": _terms.phong}
_BUFFERS = ("normal", "position", "albedo")


def _planar(x: Array, batch_ndim: int) -> Array:
    """Public ``(..., c)`` (NumPy-broadcastable against ``(*b, 3)``) to planar ``(c, ..., *b)``."""
    if x.ndim == 0:
        return x
    x = jnp.moveaxis(x, -1, 0)
    return x.reshape((x.shape[0],) + (1,) * (batch_ndim - (x.ndim - 1)) + x.shape[1:])


def _check_map(x: Array | None, name: str, batch: tuple[int, ...]) -> None:
    if x is None or x.ndim <= 1:
        return
    try:
        ok = np.broadcast_shapes(tuple(x.shape[:-1]), batch) == batch
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(
            f"{name}: map of shape {tuple(x.shape)} does not broadcast against the G-buffer's "
            f"sample shape {batch}")


def _light_group(
    light: AbstractLight,
    normal: Array,
    position: Array,
    to_eye: Array | None,
    ka: Array,
    kd: Array,
    ks: Array,
    shininess: Array,
    specular: str | None,
) -> Array:
    """Sum of one light module's lights, reduced by a ``scan`` over the light axis."""
    nb = position.ndim - 1

    def one_light(total, lt):
        inc = lt.incident(position)
        n_dot_l = dot(normal, inc.to_light)
        direct = _column(lt.diffuse, nb) * kd * _terms.lambert(n_dot_l)
        if specular is not None:
            spec = _SPECULAR[specular](normal, inc.to_light, to_eye, n_dot_l, shininess)
            direct = direct + _column(lt.specular, nb) * ks * spec
        if inc.spot is not None:
            direct = inc.spot * direct
        contribution = _terms.ambient(_column(lt.ambient, nb), ka) + direct
        if inc.attenuation is not None:
            contribution = inc.attenuation * contribution
        return total + contribution, None

    total0 = jnp.zeros((3,) + position.shape[1:], position.dtype)
    total, _ = jax.lax.scan(one_light, total0, light)
    return total


@eqx.filter_jit
def _shade(scene: Scene, gbuffer: GBuffer, eye: Array, nonfinite: str) -> Array:
    batch = gbuffer.shape
    nb = len(batch)
    normal = _planar(gbuffer.normal, nb)
    position = _planar(gbuffer.position, nb)
    albedo = None if gbuffer.albedo is None else _planar(gbuffer.albedo, nb)
    valid = jnp.ones((1,) + batch, bool) if gbuffer.mask is None else gbuffer.mask[None]

    buffers = [b for b in (normal, position, albedo) if b is not None]
    finite = [jnp.all(jnp.isfinite(b), axis=0, keepdims=True) for b in buffers]
    if nonfinite == "mask":
        for f in finite:
            valid = valid & f
    else:
        bad = jnp.stack([jnp.any(valid & ~f) for f in finite])
        msgs = [f"shade: gbuffer.{n} has NaN or Inf inside the mask; pass nonfinite='mask' to "
                "treat such pixels as masked" for n in _BUFFERS[: len(buffers)]]
        normal = eqx.branched_error_if(normal, jnp.any(bad), jnp.argmax(bad), msgs)
    # Masked samples never reach the maths: no NaN can leak into values or gradients.
    normal = jnp.where(valid, normal, 0)
    position = jnp.where(valid, position, 0)

    mat = scene.material
    ka = _planar(mat.ka, nb)
    kd = jnp.where(valid, albedo, 0) if albedo is not None else _planar(mat.kd, nb)
    ks = _planar(mat.ks, nb)
    shininess = _planar(mat.shininess, nb)
    eye_col = _column(eye, nb)

    normal = safe_normalize(normal)
    to_eye = None if scene.specular is None else safe_normalize(eye_col - position)
    with jax.named_scope("emissive"):
        local = _planar(mat.emissive, nb) + _terms.ambient(_column(scene.global_ambient, nb), ka)
    for light in scene.lights:
        local = local + _light_group(
            light, normal, position, to_eye, ka, kd, ks, shininess, scene.specular)
    local = jnp.broadcast_to(local, (3,) + batch)

    if scene.fog is None:
        image = jnp.where(valid, local, 0)
    else:
        fog_color = _column(jnp.broadcast_to(scene.fog.color, (3,)), nb)
        s = _terms.fog_factor(safe_norm(eye_col - position), scene.fog.near, scene.fog.far)
        image = jnp.where(valid, _terms.apply_fog(s, local, fog_color), fog_color)
    return jnp.moveaxis(image, 0, -1)


def shade(
    scene: Scene,
    gbuffer: GBuffer,
    eye: Float[Array, "3"] = (0.0, 0.0, 0.0),
    *,
    nonfinite: Literal["raise", "mask"] = "raise",
) -> Float[Array, "*b 3"]:
    """Shade a G-buffer with the lecture's lighting equation.

    Args:
        scene: the lights, material, global ambient, fog and specular model.
        gbuffer: normals, positions, optional albedo (= ``K_d``) and mask, (..., 3) each.
        eye: (3,) eye position in the same space as the scene and G-buffer. The default, the
            origin, is right for view space (use :class:`Camera` to get there from world space).
        nonfinite: what to do with NaN/Inf in the G-buffer inside the mask: ``"raise"`` (an
            error naming the buffer and, outside ``jit``, the number of bad samples) or
            ``"mask"`` (treat those samples as masked out). Either way no NaN reaches the
            image or a gradient.

    Returns:
        (..., 3) linear RGB radiance. Masked samples are 0, or the fog colour when there is fog.

    Everything is traced through ``equinox.filter_jit``: the scene's structure (light types and
    counts of modules, fog or not, specular model, attenuation or not) selects the program; its
    array leaves are the differentiable inputs.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"shade: scene must be a Scene, got {type(scene).__name__}")
    if not isinstance(gbuffer, GBuffer):
        raise TypeError(f"shade: gbuffer must be a GBuffer, got {type(gbuffer).__name__}")
    if nonfinite not in ("raise", "mask"):
        raise ValueError(f"shade: nonfinite must be 'raise' or 'mask', got {nonfinite!r}")
    eye = as_float(eye, "shade.eye")
    if eye.shape != (3,):
        raise ValueError(f"shade.eye: expected shape (3,), got {tuple(eye.shape)}")
    mat = scene.material
    if (mat.kd is None) == (gbuffer.albedo is None):
        raise ValueError(
            "Material.kd: K_d must come from exactly one place, material.kd or gbuffer.albedo; "
            + ("both were given" if mat.kd is not None else "neither was given"))
    batch = gbuffer.shape
    for name in ("ka", "kd", "ks", "shininess", "emissive"):
        _check_map(getattr(mat, name), f"Material.{name}", batch)
    try:
        return _shade(scene, gbuffer, eye, nonfinite)
    except eqx.EquinoxRuntimeError as err:
        counts = _nonfinite_counts(gbuffer)
        if counts is None:
            raise
        detail = ", ".join(f"gbuffer.{k}: {v} sample(s)" for k, v in counts.items() if v)
        raise ValueError(
            f"shade: NaN or Inf inside the mask ({detail}); pass nonfinite='mask' to treat "
            "such samples as masked") from err


def _nonfinite_counts(gbuffer: GBuffer) -> dict[str, int] | None:
    """Bad-sample counts per buffer, when the G-buffer is concrete (outside jit)."""
    leaves = [getattr(gbuffer, n) for n in _BUFFERS]
    if not all(x is None or is_concrete(x) for x in leaves + [gbuffer.mask]):
        return None
    mask = None if gbuffer.mask is None else np.asarray(gbuffer.mask)
    counts = {}
    for name, x in zip(_BUFFERS, leaves):
        if x is None:
            continue
        bad = ~np.all(np.isfinite(np.asarray(x)), axis=-1)
        if mask is not None:
            bad &= mask
        counts[name] = int(bad.sum())
    return counts
