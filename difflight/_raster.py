"""Visibility (which face each pixel sees) and interpolation (a G-buffer from a mesh).

``rasterize`` casts one primary ray through every pixel centre (:class:`PerspectiveCamera`'s
convention) with Intel Embree (``embreex``), on the host: visibility is a discrete choice and
is not differentiated. It keeps only the face index; the barycentric coordinates are then
recomputed in float64 from the ray and the triangle, so their accuracy does not depend on
Embree's float32.

``interpolate`` and :func:`interpolate_attribute` recompute the barycentrics from the pixel's ray
in JAX (differentiable): for a ray ``t d`` from the eye and a triangle ``p0, p1, p2`` in view
space, ``b_k`` is proportional to the triple product ``d . (p_{k+1} x p_{k+2})``. With the
face fixed, a vertex that moves changes which point of the face the pixel sees (the point stays
on the pixel's ray): that is the derivative every function of the fragments has.
Perspective-correct by construction (no screen-space interpolation).
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int

from ._gbuffer import GBuffer
from ._mesh import Mesh, check_mesh
from ._perspective import PerspectiveCamera

__all__ = ["Fragments", "rasterize", "interpolate", "interpolate_attribute", "barycentrics"]

try:  # Embree through embreex: tens of millions of rays per second per core.
    from embreex import rtcore_scene as _embree_scene
    from embreex.mesh_construction import TriangleMesh as _EmbreeTriangles
except ImportError:  # pragma: no cover - exercised only without embreex
    _embree_scene = None


class Fragments(eqx.Module):
    """What :func:`rasterize` sees at each pixel.

    Attributes:
        face: (H, W) int32, the visible face, -1 where the ray hits nothing.
        barycentric: (H, W, 3) float, ``barycentric[i, j, k]`` is the weight of vertex
            ``mesh.faces[face[i, j], k]``; they sum to 1 (0 where ``face`` is -1).
        mask: (H, W) bool, ``face >= 0``.
        depth: (H, W) float, the view-space distance along -z (0 where nothing is hit).
    """

    face: Int[Array, "H W"]
    barycentric: Float[Array, "H W 3"]
    mask: Bool[Array, "H W"]
    depth: Float[Array, "H W"]

    @property
    def shape(self) -> tuple[int, int]:
        return tuple(self.face.shape)


def _check_camera(camera) -> PerspectiveCamera:
    if not isinstance(camera, PerspectiveCamera):
        raise TypeError(
            f"camera: expected a difflight.PerspectiveCamera, got {type(camera).__name__}")
    return camera


def _view_vertices_np(mesh: Mesh, camera: PerspectiveCamera) -> np.ndarray:
    m = np.asarray(camera.view.view_matrix, np.float64)
    return np.asarray(mesh.vertices, np.float64) @ m[:3, :3].T + m[:3, 3]


def _embree_faces(tri: np.ndarray, faces: np.ndarray, rays: np.ndarray) -> np.ndarray:
    scene = _embree_scene.EmbreeScene()
    _EmbreeTriangles(scene=scene, vertices=tri.astype(np.float32), indices=faces)
    origins = np.zeros_like(rays, dtype=np.float32)
    return np.asarray(scene.run(origins, rays.astype(np.float32)), np.int64)


def _numpy_faces(tri: np.ndarray, faces: np.ndarray, rays: np.ndarray,
                 chunk: int = 1 << 22) -> np.ndarray:
    """The slow reference: every ray against every face (O(rays x faces)), nearest hit."""
    p = tri[faces]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    num = np.einsum("fi,fi->f", p[:, 0], normal)
    best_t = np.full(len(rays), np.inf)
    best = np.full(len(rays), -1, np.int64)
    step = max(1, chunk // max(len(rays), 1))
    for s in range(0, len(faces), step):
        sl = slice(s, s + step)
        w = np.stack([np.einsum("ri,fi->rf", rays, np.cross(p[sl, (k + 1) % 3], p[sl, (k + 2) % 3]))
                      for k in range(3)])
        total = w.sum(0)
        with np.errstate(divide="ignore", invalid="ignore"):
            t = num[sl][None] / (rays @ normal[sl].T)
            inside = np.all(w * np.sign(total) >= 0, axis=0) & (total != 0) & (t > 0)
        t = np.where(inside, t, np.inf)
        k = np.argmin(t, axis=1)
        tk = t[np.arange(len(rays)), k]
        better = tk < best_t
        best_t[better], best[better] = tk[better], k[better] + s
    return best


def _host_barycentrics(tri: np.ndarray, faces: np.ndarray, face: np.ndarray,
                       rays: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Float64 barycentrics and depths of the hit pixels (rays (P, 3), face (P,)): the
    triple products of the module doc, from per-face tables gathered once per pixel."""
    p = tri[faces]
    cross = np.stack([np.cross(p[:, (k + 1) % 3], p[:, (k + 2) % 3]) for k in range(3)], 1)
    w = np.einsum("pi,pki->pk", rays, cross[face])
    b = w / w.sum(-1, keepdims=True)
    depth = -np.einsum("pk,pk->p", b, p[face, :, 2])
    return b, depth


def rasterize(mesh: Mesh, camera: PerspectiveCamera, *, backend: str = "auto") -> Fragments:
    """For every pixel, the visible face, its barycentric coordinates and the mask.

    One primary ray per pixel centre (:mod:`difflight._perspective` gives the convention) from
    the eye; the nearest hit in front of the eye wins; both sides of a triangle are hit (no back
    face culling); there is no near or far plane. Not differentiable (visibility is discrete):
    differentiate :func:`interpolate` / :func:`difflight.shade_mesh` with the fragments fixed.

    Args:
        mesh: a :class:`Mesh` in world coordinates (concrete arrays: this runs on the host).
        camera: a :class:`PerspectiveCamera`.
        backend: ``"embree"`` (Intel Embree via ``embreex``), ``"numpy"`` (a slow pure-NumPy
            ray-triangle test against every face, for tiny meshes and checks), or ``"auto"``
            (Embree when installed; otherwise NumPy with a warning).
    """
    check_mesh(mesh)
    _check_camera(camera)
    if backend not in ("auto", "embree", "numpy"):
        raise ValueError(f"rasterize.backend: expected 'auto', 'embree' or 'numpy', got "
                         f"{backend!r}")
    if backend == "auto":
        backend = "embree" if _embree_scene is not None else "numpy"
        if backend == "numpy":
            warnings.warn("rasterize: embreex is not installed (pip install embreex); using the "
                          "pure-NumPy ray caster, which is O(pixels x faces) and very slow",
                          stacklevel=2)
    if backend == "embree" and _embree_scene is None:
        raise ValueError("rasterize.backend: 'embree' needs the embreex package "
                         "(pip install embreex)")
    tri = _view_vertices_np(mesh, camera)
    rays = np.asarray(camera.rays(), np.float64).reshape(-1, 3)
    find = _embree_faces if backend == "embree" else _numpy_faces
    face = find(tri, mesh.faces, rays)
    hit = face >= 0
    bary = np.zeros((len(rays), 3))
    depth = np.zeros(len(rays))
    bary[hit], depth[hit] = _host_barycentrics(tri, mesh.faces, face[hit], rays[hit])
    dtype = jnp.result_type(mesh.vertices.dtype)
    h, w = camera.shape
    return Fragments(face=jax.device_put(face.astype(np.int32).reshape(h, w)),
                     barycentric=jax.device_put(bary.reshape(h, w, 3).astype(dtype)),
                     mask=jax.device_put(hit.reshape(h, w)),
                     depth=jax.device_put(depth.reshape(h, w).astype(dtype)))


def _check_fragments(fragments, camera: PerspectiveCamera) -> Fragments:
    if not isinstance(fragments, Fragments):
        raise TypeError(
            f"fragments: expected difflight.Fragments (from dl.rasterize), got "
            f"{type(fragments).__name__}")
    if fragments.shape != camera.shape:
        raise ValueError(f"fragments: shape {fragments.shape} does not match the camera's "
                         f"(height, width) {camera.shape}")
    return fragments


def _corners(mesh: Mesh, fragments: Fragments) -> Int[Array, "H W 3"]:
    """Vertex indices (H, W, 3) of each pixel's face (face 0's where nothing is hit)."""
    return jnp.asarray(mesh.faces)[jnp.maximum(fragments.face, 0)]


def _face_table(mesh: Mesh, fragments: Fragments, values: Array) -> Array:
    """Per-vertex ``values`` (V, ...) as each pixel's three corners (H, W, 3, ...): one gather
    of a per-face table (F, 3, ...) by the face index."""
    table = values[jnp.asarray(mesh.faces)]
    return jnp.take(table, fragments.face, axis=0, mode="clip")  # -1 reads face 0


def _weights(fragments: Fragments, camera: PerspectiveCamera, p: Array) -> Array:
    """Barycentrics (H, W, 3) of the pixels' rays on their faces' corners p (H, W, 3, 3)."""
    x, y = (r.astype(p.dtype) for r in camera.ray_planes())

    def along_ray(v):  # ray . v for v (H, W, 3), the ray (x, y, -1)
        return x * v[..., 0] + y * v[..., 1] - v[..., 2]

    w = jnp.stack([along_ray(jnp.cross(p[..., (k + 1) % 3, :], p[..., (k + 2) % 3, :]))
                   for k in range(3)], axis=-1)
    total = jnp.sum(w, -1, keepdims=True)
    ok = fragments.mask[..., None] & (total != 0)
    return jnp.where(ok, w / jnp.where(ok, total, 1), 0)


def barycentrics(mesh: Mesh, fragments: Fragments, camera: PerspectiveCamera
                 ) -> Float[Array, "H W 3"]:
    """The barycentric coordinates of each pixel's ray on its face (fixed by ``fragments``),
    recomputed from the mesh and camera: differentiable in both (module doc). 0 off the mask.
    At the rasterized mesh they equal ``fragments.barycentric``."""
    check_mesh(mesh)
    _check_fragments(fragments, _check_camera(camera))
    p = _face_table(mesh, fragments, camera.view.point(mesh.vertices))
    return _weights(fragments, camera, p)


def _blend(values: Array, corners: Array, weights: Array) -> Array:
    """``sum_k weights[..., k] values[corners[..., k]]``: (..., c)."""
    # A broadcast multiply and a sum: an einsum here becomes a batched dot, slow on XLA CPU.
    return jnp.sum(weights[..., None] * values[corners], axis=-2)


def interpolate_attribute(mesh: Mesh, fragments: Fragments, camera: PerspectiveCamera,
                          values: Float[Array, "V c"]) -> Float[Array, "H W c"]:
    """Any per-vertex array (V, c) interpolated to the pixels (H, W, c) with the barycentrics;
    0 off the mask. Differentiable in ``values``, the mesh and the camera."""
    values = jnp.asarray(values)
    if values.ndim != 2 or values.shape[0] != mesh.vertex_count:
        raise ValueError(f"values: expected shape ({mesh.vertex_count}, c) (one row per "
                         f"vertex), got {tuple(values.shape)}")
    b = barycentrics(mesh, fragments, camera)
    return _blend(values, _corners(mesh, fragments), b)


def interpolate(mesh: Mesh, fragments: Fragments, camera: PerspectiveCamera) -> GBuffer:
    """The mesh seen through ``camera`` as a :class:`GBuffer` in **view space**.

    Positions: the point of the visible face on each pixel's ray (exact, perspective-correct);
    normals: the vertex normals (rotated to view space) interpolated with the barycentrics and
    normalised (Phong shading's normals); albedo: the vertex colours where the mesh has them;
    mask: ``fragments.mask``. Lights must be moved to view space too (``camera.view.transform``;
    :func:`difflight.shade_mesh` does it). For uv or any other per-vertex array use
    :func:`interpolate_attribute`. Differentiable in the mesh's arrays with the faces fixed.
    """
    check_mesh(mesh)
    _check_fragments(fragments, _check_camera(camera))
    return _gbuffer(mesh, fragments, camera)


def _gbuffer(mesh: Mesh, fragments: Fragments, camera: PerspectiveCamera) -> GBuffer:
    """The view-space G-buffer from one gather of a per-face table of positions, normals (and
    colours)."""
    parts = [camera.view.point(mesh.vertices), camera.view.vector(mesh.normals)]
    if mesh.colors is not None:
        parts.append(mesh.colors.astype(parts[0].dtype))
    table = _face_table(mesh, fragments, jnp.concatenate(parts, axis=-1))  # (H, W, 3, 6 or 9)
    p = table[..., :3]
    b = _weights(fragments, camera, p)[..., None]
    position = jnp.sum(b * p, -2)
    normal = _unit(jnp.sum(b * table[..., 3:6], -2))
    albedo = None if mesh.colors is None else jnp.sum(b * table[..., 6:], -2)
    return GBuffer(normal=normal, position=position, albedo=albedo, mask=fragments.mask)


def _unit(v: Array) -> Array:
    """Unit vectors; 0 stays 0 (with a zero derivative, not NaN)."""
    sq = jnp.sum(v * v, -1, keepdims=True)
    ok = sq > 0
    return jnp.where(ok, v * jax.lax.rsqrt(jnp.where(ok, sq, 1)), 0)
