"""``shade_mesh``: the lecture's three ways of spreading the lighting equation over a mesh.

Flat, Gouraud and Phong *shading* say **where** the equation is evaluated (per face, per vertex,
per pixel); the Phong / Blinn-Phong *specular model* (``Scene.specular``) says **which** highlight
term the equation has. The two are independent: ``shading="gouraud"`` with
``specular="phong"`` is the fixed-function OpenGL pipeline with Phong highlights at the vertices.

Every variant calls :func:`difflight.shade` on a G-buffer in view space (the lights are moved
there with the camera): Phong shading on the interpolated (H, W) G-buffer, Gouraud on a (V,)
G-buffer of the vertices, flat on an (F,) G-buffer of the face centroids. So Gouraud and flat
cost what ``shade`` costs on V or F samples, plus a gather per pixel.

Shadows (``shadows=True`` or ``visibility=``) belong where the equation runs: per pixel for
Phong, per vertex for Gouraud (blended across each face like the colours, so a shadow edge is
blurred over the faces it crosses, as Gouraud blurs highlights), per face for flat
(:func:`difflight.visibility`'s ``shading=``).
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from ._checks import is_concrete
from ._compile import top_level_jit
from ._gbuffer import GBuffer
from ._mesh import Mesh, Texture, check_mesh
from ._perspective import PerspectiveCamera
from ._raster import (
    Fragments,
    _check_camera,
    _check_fragments,
    _gather,
    _gbuffer,
    _interpolated,
    _pixel_faces,
    _table,
)
from ._scene import Scene
from ._shade import check_scene, check_visibility, shade
from ._visibility import visibility as trace_visibility

__all__ = ["shade_mesh", "SHADING_MODELS", "vertex_gbuffer", "face_gbuffer"]

SHADING_MODELS = ("phong", "gouraud", "flat")
SAMPLE_NAMES = {"phong": "pixel", "gouraud": "vertex", "flat": "face"}

_FIELDS = ("ka", "kd", "ks", "shininess", "emissive")


def _per_vertex(x, mesh: Mesh) -> bool:
    return isinstance(x, jnp.ndarray) and x.ndim == 2 and x.shape[0] == mesh.vertex_count


def _resolved_material(scene: Scene, mesh: Mesh, at_vertices, at_uv, shading: str) -> Scene:
    """The scene with each per-vertex field ``(V, c)`` mapped by ``at_vertices`` and each
    :class:`Texture` sampled at ``at_uv()`` (the uv where the equation is evaluated)."""
    mat = scene.material
    names, values = [], []
    uv = None
    for name in _FIELDS:
        x = getattr(mat, name)
        if isinstance(x, Texture):
            if mesh.uv is None:
                raise ValueError(f"Material.{name}: a Texture needs texture coordinates, but "
                                 "the mesh has no uv")
            uv = at_uv() if uv is None else uv
            names.append(name)
            values.append(x.sample(uv))
        elif _per_vertex(x, mesh):
            names.append(name)
            values.append(at_vertices(x))
        elif x is not None and x.ndim >= 2 and shading != "phong":
            raise ValueError(
                f"Material.{name}: a map of shape {tuple(x.shape)} is per pixel; "
                f"shading={shading!r} needs per-vertex ({mesh.vertex_count}, c) arrays, "
                "textures, scalars or RGB triples")
    if not names:
        return scene
    return eqx.tree_at(lambda s: tuple(getattr(s.material, n) for n in names), scene,
                       tuple(values))


def vertex_gbuffer(mesh: Mesh, camera: PerspectiveCamera) -> GBuffer:
    """The (V,) G-buffer of the mesh's vertices in view space (Gouraud shading's samples)."""
    return GBuffer(normal=camera.view.vector(mesh.normals),
                   position=camera.view.point(mesh.vertices), albedo=mesh.colors)


def _face_mean(x: Array, mesh: Mesh) -> Array:
    return jnp.mean(x[jnp.asarray(mesh.faces)], axis=1)


def face_gbuffer(mesh: Mesh, camera: PerspectiveCamera) -> GBuffer:
    """The (F,) G-buffer of the face centroids in view space (flat shading's samples): the
    geometric normal ``(p1 - p0) x (p2 - p0)``, flipped where it points away from the sum of
    the face's vertex normals; the albedo is the mean of the vertex colours."""
    p = camera.view.point(mesh.vertices)[jnp.asarray(mesh.faces)]
    geometric = jnp.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    smooth = jnp.sum(camera.view.vector(mesh.normals)[jnp.asarray(mesh.faces)], axis=1)
    flip = jnp.sum(geometric * smooth, -1, keepdims=True) < 0
    normal = jnp.where(flip, -geometric, geometric)
    albedo = None if mesh.colors is None else _face_mean(mesh.colors, mesh)
    return GBuffer(normal=normal, position=jnp.mean(p, axis=1), albedo=albedo)


def _background(scene: Scene, like: Array) -> Array:
    """What ``shade`` gives a masked sample: 0, or the fog colour."""
    if scene.fog is None:
        return jnp.zeros((), like.dtype)
    return jnp.broadcast_to(jnp.asarray(scene.fog.color, like.dtype), (3,))


def shade_mesh(
    scene: Scene,
    mesh: Mesh,
    fragments: Fragments,
    camera: PerspectiveCamera,
    shading: Literal["phong", "gouraud", "flat"] = "phong",
    *,
    shadows: bool = False,
    visibility: tuple | None = None,
    nonfinite: Literal["raise", "mask"] = "raise",
) -> Float[Array, "H W 3"]:
    """Shade a rasterized mesh with the lecture's lighting equation, one of three ways.

    Args:
        scene: lights (world space, like the mesh), material, fog and the *specular model*.
            Material fields may be what :func:`difflight.shade` takes (scalars, RGB triples;
            (H, W, c) maps for ``"phong"`` only), per-vertex arrays ``(V, c)`` (interpolated
            like colours), or :class:`difflight.Texture` s sampled at the mesh's uv.
            ``K_d`` comes from ``material.kd`` or, when that is ``None``, the mesh's colours.
        mesh: the :class:`Mesh` (world space).
        fragments: :func:`difflight.rasterize` of the mesh through ``camera`` (visibility is
            fixed; everything else is differentiated).
        camera: the :class:`PerspectiveCamera`; mesh and lights are moved to its view space.
        shading: the *shading model* (not ``Scene.specular``, the specular model):

            * ``"phong"`` (Phong shading): normals and positions interpolated per pixel, the
              equation per pixel (``shade`` on :func:`difflight.interpolate`'s G-buffer;
              textures sampled at the pixel's uv).
            * ``"gouraud"``: the equation at each vertex (its position and normal; textures at
              its uv), the colours interpolated with the barycentrics.
            * ``"flat"``: one colour per face, the equation at the face's centroid with its
              geometric normal, oriented like its vertex normals (per-vertex fields and uv
              averaged over the face's corners).
        shadows: cast shadows: ``visibility = difflight.visibility(mesh, scene, fragments,
            camera, shading=shading)`` (Embree shadow rays to every light; not differentiated,
            so gradients ignore shadow boundaries), from where the equation is evaluated:
            every pixel (``"phong"``), every vertex, offset along its normal (``"gouraud"``),
            every face centroid, offset along its geometric normal (``"flat"``). Gouraud's
            shadows are interpolated across the faces with the colours, so a shadow edge is
            blurred over the faces it crosses (as Gouraud blurs highlights); flat's are one
            value per face.
        visibility: a given visibility instead (as :func:`difflight.shade` takes it: one
            array or ``None`` per light module, of shape ``(N_i, H, W)`` for ``"phong"``,
            ``(N_i, V)`` for ``"gouraud"`` (per vertex), ``(N_i, F)`` for ``"flat"`` (per
            face)).
        nonfinite: passed to :func:`difflight.shade`.

    Returns:
        (H, W, 3) linear RGB; pixels that see no face are 0 (the fog colour with fog).
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"shade_mesh.scene: expected a Scene, got {type(scene).__name__}")
    check_mesh(mesh)
    _check_fragments(fragments, _check_camera(camera))
    if shading not in SHADING_MODELS:
        raise ValueError(
            f"shade_mesh.shading: expected one of {SHADING_MODELS} (the shading model; the "
            f"specular model is Scene.specular), got {shading!r}")
    if scene.material.kd is None and mesh.colors is None:
        raise ValueError("Material.kd: K_d must come from material.kd or mesh.colors; neither "
                         "was given")
    if scene.material.kd is not None and mesh.colors is not None:
        raise ValueError("Material.kd: K_d must come from exactly one place, material.kd or "
                         "mesh.colors; both were given (set material.kd=None to use the colours)")
    if not isinstance(shadows, bool):
        raise TypeError(f"shade_mesh.shadows: expected True or False, got {shadows!r}")
    if shadows and visibility is not None:
        raise ValueError("shade_mesh: pass shadows=True or a visibility, not both")
    if shadows:
        visibility = trace_visibility(mesh, scene, fragments, camera, shading=shading)
    elif visibility is not None:  # its values too, on the host where concrete
        samples = {"phong": fragments.shape, "gouraud": (mesh.vertex_count,),
                   "flat": (mesh.face_count,)}[shading]
        try:
            visibility = check_visibility(visibility, scene, samples)
        except (TypeError, ValueError) as err:
            raise type(err)(f"shade_mesh.{err} (shading={shading!r}: one value per "
                            f"{SAMPLE_NAMES[shading]})") from None
    # Concrete values are checked here, on the host, as shade checks them; the program then
    # needs no check of its own, and with nonfinite="mask" it has no host callback, so JAX's
    # persistent compilation cache keeps it (the CLI's second render --mesh compiles nothing).
    validate = not all(is_concrete(x) for x in jax.tree.leaves((scene, mesh, camera)))
    if not validate:
        check_scene(scene)
    try:
        return _shade_mesh(scene, mesh, fragments, camera, shading, nonfinite, visibility,
                           validate)
    except eqx.EquinoxRuntimeError as err:
        raise ValueError("shade_mesh: NaN or Inf in the mesh's view (vertices, normals or "
                         "colours); pass nonfinite='mask' to treat such samples as masked"
                         ) from err


def _shade_mesh_impl(scene: Scene, mesh: Mesh, fragments: Fragments, camera: PerspectiveCamera,
                     shading: str, nonfinite: str, visibility=None, validate: bool = True
                     ) -> Array:
    view_scene = camera.view.transform(scene)
    pf = _pixel_faces(camera.view.point(mesh.vertices), mesh.faces, fragments, camera)
    if shading == "flat":
        lit = _resolved_material(view_scene, mesh, lambda x: _face_mean(x, mesh),
                                 lambda: _face_mean(mesh.uv, mesh), shading)
        colours = shade(lit, face_gbuffer(mesh, camera), visibility=visibility,
                        nonfinite=nonfinite, validate=validate)
        # Times |n|, then _table's division by |n|: one rounding; without it XLA fused the
        # face lighting into the per-pixel gather (468 ms instead of 2 ms, 320 faces, 512^2).
        table = _table(pf, colours * pf.scale[:, None])
        image = jnp.stack(_gather(table, pf.index), axis=-1)
        return jnp.where(fragments.mask[..., None], image, _background(scene, image))

    def at_pixels(x):
        return _interpolated(pf, x, mesh.faces)

    if shading == "phong":
        lit = _resolved_material(view_scene, mesh, at_pixels, lambda: at_pixels(mesh.uv), shading)
        return shade(lit, _gbuffer(mesh, pf, camera, fragments.mask), visibility=visibility,
                     nonfinite=nonfinite, validate=validate)
    lit = _resolved_material(view_scene, mesh, lambda x: x, lambda: mesh.uv, shading)
    image = at_pixels(shade(lit, vertex_gbuffer(mesh, camera), visibility=visibility,
                            nonfinite=nonfinite, validate=validate))
    return jnp.where(fragments.mask[..., None], image, _background(scene, image))


_shade_mesh = top_level_jit(_shade_mesh_impl)
