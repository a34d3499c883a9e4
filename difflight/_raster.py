"""Visibility (which face each pixel sees) and interpolation (a G-buffer from a mesh).

``rasterize`` casts one primary ray through every pixel centre (:class:`PerspectiveCamera`'s
convention) with Intel Embree (``embreex``), on the host: visibility is a discrete choice and
is not differentiated. It keeps only the face index; the barycentric coordinates are then
recomputed in float64 from the ray and the triangle, so their accuracy does not depend on
Embree's float32. The Embree scene (the BVH) is built once per mesh, in world coordinates
translated so that the mesh's bounding box is centred on the origin (:func:`centred_vertices`,
the coordinates :mod:`difflight._visibility` traces its shadow rays in, so both share one BVH),
and kept while the mesh's vertex array lives (a few, up to 2M triangles in all); the rays go to
those coordinates instead, one ``run`` per band of rows, one band per core (Embree's loop
releases the GIL).

``interpolate`` and :func:`interpolate_attribute` recompute the barycentrics from the pixel's ray
in JAX (differentiable): for a ray ``t d`` from the eye and a triangle ``p0, p1, p2`` in view
space, ``b_k`` is proportional to the triple product ``d . (p_{k+1} x p_{k+2})``. With the
face fixed, a vertex that moves changes which point of the face the pixel sees (the point stays
on the pixel's ray): that is the derivative every function of the fragments has.
Perspective-correct by construction (no screen-space interpolation). A per-vertex value is not
blended from gathered corners: each face gets the (m, 3) map ``A`` with ``A d / (d . n)`` the
interpolated value (:func:`_interpolated_planes`), so a pixel reads 3m numbers of one
per-face table, by scalar gathers that XLA fuses into the arithmetic (:class:`_PixelFaces`).
"""

from __future__ import annotations

import os
import threading
import warnings
import weakref
from collections import OrderedDict
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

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
    from embreex import rtcore as _embree_device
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


def _view_points(points: np.ndarray, camera: PerspectiveCamera) -> np.ndarray:
    """World points (..., 3) in view space, float64, written out per coordinate, so that a
    point's view coordinates do not depend on which array it came in (a matrix product's
    blocking could change its roundings)."""
    m = np.asarray(camera.view.view_matrix, np.float64)
    p = np.asarray(points, np.float64)
    return np.stack([p[..., 0] * m[i, 0] + p[..., 1] * m[i, 1] + p[..., 2] * m[i, 2] + m[i, 3]
                     for i in range(3)], axis=-1)


def _view_vertices_np(mesh: Mesh, camera: PerspectiveCamera) -> np.ndarray:
    return _view_points(mesh.vertices, camera)


PER_PIXEL_PLANES = 1.0  # faces per pixel above which rasterize forms the planes per hit pixel
_DEVICE = None  # one Embree device for the process (creating one starts its thread pool)
_SCENES: OrderedDict = OrderedDict()  # id(vertices) -> (weakref, faces, _Bvh)
_CACHED_FACES = 2_000_000  # keep at most this many triangles' BVHs (the newest always stays)
_SCENES_LOCK = threading.Lock()


class _Bvh(NamedTuple):
    """A committed Embree scene of a mesh's triangles in the coordinates ``world - centre``
    (float32 ``vertices``, as Embree read them)."""

    scene: object
    centre: np.ndarray  # (3,) float64
    vertices: np.ndarray  # (V, 3) float32


def centred_vertices(vertices: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(centre, float32(vertices - centre))`` for world vertices (V, 3) (float64): the centre
    of their bounding box, so that float32 rounds every coordinate to within ``6e-8`` of the
    box's diagonal whatever the mesh's distance from the world origin. The coordinates every
    Embree query of difflight runs in (primary rays here, shadow rays in ``_visibility``)."""
    vertices = np.asarray(vertices, np.float64)
    centre = 0.5 * (vertices.min(0) + vertices.max(0))
    return centre, np.ascontiguousarray(vertices - centre, np.float32)


def build_bvh(centre: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> _Bvh:
    """Embree's scene of the centred float32 ``vertices`` and ``faces``, committed (the BVH
    built) now, before several threads share it. Costs ~0.6 us per triangle here: embreex
    copies the buffers element by element (0.47 us) before Embree's build."""
    global _DEVICE
    if _DEVICE is None:
        _DEVICE = _embree_device.EmbreeDevice()
    scene = _embree_scene.EmbreeScene(_DEVICE)
    _EmbreeTriangles(scene=scene, vertices=vertices,
                     indices=np.ascontiguousarray(faces, np.int32))
    scene.run(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32))
    return _Bvh(scene, centre, vertices)


def cached_bvh(mesh: Mesh) -> _Bvh | None:
    """The mesh's BVH if one was built for this very vertex array and faces, else None."""
    with _SCENES_LOCK:
        entry = _SCENES.get(id(mesh.vertices))
        if entry is not None and entry[0]() is mesh.vertices and entry[1] == mesh._faces:
            _SCENES.move_to_end(id(mesh.vertices))
            return entry[2]
    return None


def _embree_scene_of(mesh: Mesh) -> _Bvh:
    """The mesh's committed Embree scene (:class:`_Bvh`), built once per mesh: cached by the
    identity of ``mesh.vertices`` (JAX arrays are immutable, so the same array is the same
    geometry) and the faces' content; an entry dies with its vertex array. ``dl.visibility``
    reads the same cache (:func:`cached_bvh`), and a BVH it builds lands here too."""
    bvh = cached_bvh(mesh)
    if bvh is None:
        bvh = build_bvh(*centred_vertices(mesh.vertices), mesh.faces)
        remember_bvh(mesh, bvh)
    return bvh


def remember_bvh(mesh: Mesh, bvh: _Bvh) -> None:
    """Keep ``bvh`` as ``mesh``'s while its vertex array lives (at most ``_CACHED_FACES``
    triangles in all, the oldest forgotten first)."""
    key = id(mesh.vertices)
    try:  # the callback takes no lock: it may run inside a locked block (garbage collection)
        ref = weakref.ref(mesh.vertices, lambda _, key=key: _SCENES.pop(key, None))
    except TypeError:  # not weak-referenceable: do not cache
        return
    with _SCENES_LOCK:
        _SCENES[key] = (ref, mesh._faces, bvh)
        while (sum(e[1].array.shape[0] for e in list(_SCENES.values())) > _CACHED_FACES
               and len(_SCENES) > 1):
            _SCENES.popitem(last=False)


def _threads() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not Linux
        return max(1, os.cpu_count() or 1)


def _embree_rows(bvh: _Bvh, camera: PerspectiveCamera, x: np.ndarray, y: np.ndarray
                 ) -> np.ndarray:
    """Face index (rows, W) int32 (-1: no hit) for the pixel rows whose view-space ray planes
    are ``x`` (rows or 1, W) and ``y`` (rows, 1): one Embree ``run`` of float32 rays from the
    eye in the BVH's centred coordinates, directions ``R^T (x, y, -1)`` (``R`` the view's
    rotation)."""
    m = np.asarray(camera.view.view_matrix, np.float64)
    r = m[:3, :3].astype(np.float32)
    x = np.broadcast_to(np.asarray(x, np.float32), (y.shape[0], x.shape[-1]))
    d = x[..., None] * r[0]
    d += (np.asarray(y, np.float32) * r[1] - r[2])[:, None, :]
    eye = (-(m[:3, :3].T @ m[:3, 3]) - bvh.centre).astype(np.float32)
    # embreex reads the origins through a strided buffer: one broadcast row serves every ray.
    face = bvh.scene.run(np.broadcast_to(eye, (d.shape[0] * d.shape[1], 3)), d.reshape(-1, 3))
    return np.asarray(face, np.int32).reshape(d.shape[:2])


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
    return best.astype(np.int32)


def _face_planes(tri: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Per face, planar (10, F) float64, view space: ``n = e1 x e2`` (rows 0-2), ``c1 = e2 x p0``
    (rows 3-5), ``c2 = p0 x e1`` (rows 6-8) and ``det = p0 . n`` (row 9), with ``e1 = p1 - p0``,
    ``e2 = p2 - p0`` (:class:`_PixelFaces` gives the formulas). Planar, so that each per-pixel
    gather reads one small contiguous row."""
    return _corner_planes(tri[faces])


def _corner_planes(p: np.ndarray) -> np.ndarray:
    """:func:`_face_planes` of the triangles whose view-space corners are ``p`` (F, 3, 3)."""
    p0, e1, e2 = p[:, 0], p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    out = np.empty((10, len(p)))
    out[0:3] = np.cross(e1, e2).T
    out[3:6] = np.cross(e2, p0).T
    out[6:9] = np.cross(p0, e1).T
    out[9] = np.einsum("fi,if->f", p0, out[0:3])
    return out


def _host_barycentrics(planes: np.ndarray, face: np.ndarray, x: np.ndarray, y: np.ndarray,
                       bary: np.ndarray, depth: np.ndarray) -> None:
    """Float64 barycentrics and depths of the pixels ``face`` (rows, W) with ray planes ``x``,
    ``y`` (the ray ``d = (x, y, -1)``), written into ``bary`` (rows, W, 3) and ``depth``
    (rows, W) (0 where ``face`` is -1): ``b1 = d . c1 / d . n``, ``b2 = d . c2 / d . n``,
    ``b0 = 1 - b1 - b2``; the hit is ``t d`` with ``t = det / d . n``, and the depth along -z is
    ``t``."""
    hit = face >= 0
    index = np.where(hit, face, 0)

    def dot(i):  # d . (rows 3i .. 3i+2 of the face's planes)
        return (x * np.take(planes[3 * i], index) + y * np.take(planes[3 * i + 1], index)
                - np.take(planes[3 * i + 2], index))

    total = dot(0)
    ok = hit & (total != 0)
    inv = np.divide(1.0, total, out=np.zeros_like(total), where=ok)
    b1, b2 = dot(1) * inv, dot(2) * inv
    bary[..., 0] = np.where(ok, 1 - b1 - b2, 0)
    bary[..., 1] = b1
    bary[..., 2] = b2
    depth[...] = np.take(planes[9], index) * inv


def resolve_backend(backend: str, owner: str, fallback: str, embree: bool) -> str:
    """``"embree"`` or ``"numpy"`` for a ``backend=`` argument of ``owner`` (``"auto"``: Embree
    when ``embree`` says embreex is importable, else NumPy with a warning naming ``fallback``,
    what the NumPy path is); errors name ``owner.backend``."""
    if backend not in ("auto", "embree", "numpy"):
        raise ValueError(f"{owner}.backend: expected 'auto', 'embree' or 'numpy', got "
                         f"{backend!r}")
    if backend == "auto":
        backend = "embree" if embree else "numpy"
        if backend == "numpy":
            warnings.warn(f"{owner}: embreex is not installed (pip install embreex); using the "
                          f"pure-NumPy {fallback} and very slow", stacklevel=3)
    if backend == "embree" and not embree:
        raise ValueError(f"{owner}.backend: 'embree' needs the embreex package "
                         "(pip install embreex)")
    return backend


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
    backend = resolve_backend(backend, "rasterize", "ray caster, which is O(pixels x faces)",
                              _embree_scene is not None)
    h, w = camera.shape
    x, y = (np.asarray(r, np.float64) for r in camera.ray_planes())  # (1 or H, W), (H, 1)
    # The face planes that the barycentrics read: of every face, or, for a mesh of more faces
    # than the image has pixels, of each hit pixel's face (the same numbers, from
    # _view_points and _corner_planes; O(min(F, pixels)) work: 0.8-2.1 s a call for all
    # 1.3M faces of an icosphere against 1024 x 1024 pixels, most of a cached call).
    per_pixel = backend == "embree" and len(mesh.faces) > PER_PIXEL_PLANES * h * w
    if per_pixel:
        world = np.asarray(mesh.vertices, np.float64)
    else:
        tri = _view_vertices_np(mesh, camera)
        planes = _face_planes(tri, mesh.faces)
    dtype = jnp.result_type(mesh.vertices.dtype)

    def xs(rows: slice) -> np.ndarray:
        return x[rows] if x.shape[0] > 1 else x

    face = np.empty((h, w), np.int32)
    bary = np.empty((h, w, 3), dtype)
    depth = np.empty((h, w), dtype)
    if backend == "embree":
        bvh = _embree_scene_of(mesh)

        def find(rows):
            return _embree_rows(bvh, camera, xs(rows), y[rows])
    else:
        def find(rows):
            xr, yr = np.broadcast_arrays(xs(rows), y[rows])
            rays = np.stack([xr, yr, -np.ones_like(xr)], -1).reshape(-1, 3)
            return _numpy_faces(tri, mesh.faces, rays).reshape(xr.shape)

    def band(rows: slice) -> None:  # Embree's loop and NumPy's kernels release the GIL
        face[rows] = find(rows)
        if not per_pixel:
            _host_barycentrics(planes, face[rows], xs(rows), y[rows], bary[rows], depth[rows])
            return
        seen = face[rows]
        hit = seen >= 0
        local = np.full(seen.shape, -1, np.int64)
        local[hit] = np.arange(np.count_nonzero(hit))
        own = _corner_planes(_view_points(world[mesh.faces[seen[hit]]], camera))
        own = np.concatenate([own, np.zeros((10, 1))], axis=1)  # a column for a band of misses
        _host_barycentrics(own, local, xs(rows), y[rows], bary[rows], depth[rows])

    n = min(_threads() if backend == "embree" else 1, h)
    bands = [slice(i * h // n, (i + 1) * h // n) for i in range(n)]
    if n == 1:
        band(bands[0])
    else:
        with ThreadPoolExecutor(n) as pool:
            list(pool.map(band, bands))
    return Fragments(face=jax.device_put(face), barycentric=jax.device_put(bary),
                     mask=jax.device_put(face >= 0), depth=jax.device_put(depth))


def _check_fragments(fragments, camera: PerspectiveCamera) -> Fragments:
    if not isinstance(fragments, Fragments):
        raise TypeError(
            f"fragments: expected difflight.Fragments (from dl.rasterize), got "
            f"{type(fragments).__name__}")
    if fragments.shape != camera.shape:
        raise ValueError(f"fragments: shape {fragments.shape} does not match the camera's "
                         f"(height, width) {camera.shape}")
    return fragments


class _PixelFaces(eqx.Module):
    """Each pixel's face and ray, ready to interpolate per-vertex values (module doc).

    For the face ``p0, p1, p2`` (view space) with ``e1 = p1 - p0``, ``e2 = p2 - p0``:
    ``n = e1 x e2``, ``c1 = e2 x p0``, ``c2 = p0 x e1`` and ``c0 = n - c1 - c2``
    (``c_k = p_{k+1} x p_{k+2}``, formed from the edges so that float32 keeps them accurate to
    ``eps |p| / |e|`` rather than ``eps (|p| / |e|)^2``), and ``det = p0 . n``. For the ray
    ``d = (x, y, -1)``: ``b_k = (d . c_k) / (d . n)``; the seen point is ``d det / (d . n)``.

    Per-pixel tables (:func:`_table`) are divided by ``|n|`` (ratios do not change); with that
    division last, XLA CPU materialised the tables in the measured Phong program instead of
    recomputing a face's entry at every pixel that reads it (docs/DESIGN.md "Meshes"). They
    have a row F more, the *null face*: pixels off the mask read it, and so do faces with
    ``n = 0`` (degenerate). There every table is 0 except
    ``n_ray`` (the normal the ray is dotted with), ``(0, 0, -1)``, so ``d . n_ray = 1``:
    everything interpolated there is 0, with a zero derivative, and without a select per pixel
    (XLA duplicates the gathers that feed selects). A real face that a pixel's ray meets
    edge-on (``d . n = 0`` exactly, possible only with fragments of another mesh) gives Inf,
    which ``shade`` reports.
    """

    index: Int[Array, "H W"]  # the face, F (the null face) off the mask
    x: Float[Array, "H W"]
    y: Float[Array, "H 1"]
    inv: Float[Array, "H W"]  # 1 / (d . n_ray)
    n: Float[Array, "F 3"]
    c1: Float[Array, "F 3"]
    c2: Float[Array, "F 3"]
    det: Float[Array, " F"]
    real: Bool[Array, " F"]  # n != 0
    scale: Float[Array, " F"]  # |n| (1 where n = 0)


def _gather(table: Array, index: Array) -> list[Array]:
    """Per-face rows ``table`` (F + 1, m) at the pixels' faces, as m planes (H, W). One scalar
    gather per column: XLA CPU fuses those into the arithmetic that reads them, where a gather
    of whole rows is a separate loop writing (H, W, m) floats (measured 2-4 times slower)."""
    return [_take(col, index) for col in table.T]


def _take(col: Array, index: Array) -> Array:
    """``col[index]`` for (F + 1,) ``col``; ``index`` is in [0, F] (:func:`_pixel_faces`)."""
    return col.at[index].get(mode="promise_in_bounds")


def _ray_dot(pf: _PixelFaces, g: list[Array]) -> Array:
    """``d . v`` for gathered vectors ``v`` = planes ``g`` (3) and the pixel rays ``(x, y, -1)``."""
    return pf.x * g[0] + pf.y * g[1] - g[2]


def _table(pf: _PixelFaces, raw: Array, null=0) -> Array:
    """A per-pixel table (F + 1, m) from per-face values ``raw`` (F, ...): divided by ``|n|``,
    0 on degenerate faces, the null face's row ``null`` appended (class doc)."""
    raw = raw.reshape(raw.shape[0], -1)
    scaled = jnp.where(pf.real[:, None], raw, 0) / pf.scale[:, None]  # the division comes last
    row = jnp.broadcast_to(jnp.asarray(null, raw.dtype), (1, raw.shape[1]))
    return jnp.concatenate([scaled, row], axis=0)


def _pixel_faces(p: Float[Array, "V 3"], faces: np.ndarray, fragments: Fragments,
                 camera: PerspectiveCamera) -> _PixelFaces:
    """The face terms of the view-space vertices ``p`` and the pixels' rays (class doc)."""
    q = p[jnp.asarray(faces)]
    p0, e1, e2 = q[:, 0], q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]
    n = jnp.cross(e1, e2)
    sq = jnp.sum(n * n, -1)
    real = sq > 0
    count = len(faces)
    index = jnp.where(fragments.mask, jnp.clip(fragments.face, 0, count - 1), count)
    x, y = (r.astype(p.dtype) for r in camera.ray_planes())
    pf = _PixelFaces(index=index, x=jnp.broadcast_to(x, index.shape), y=y, inv=x, n=n,
                     c1=jnp.cross(e2, p0), c2=jnp.cross(p0, e1), det=jnp.sum(p0 * n, -1),
                     real=real, scale=jnp.sqrt(jnp.where(real, sq, 1)))
    up = jnp.asarray([0, 0, -1], n.dtype)  # n_ray on degenerate faces (scale 1) and the null face
    n_ray = jnp.concatenate([jnp.where(real[:, None], n, up) / pf.scale[:, None], up[None]])
    return eqx.tree_at(lambda f: f.inv, pf, 1 / _ray_dot(pf, _gather(n_ray, index)))


def _weights_of(pf: _PixelFaces) -> Float[Array, "H W 3"]:
    """Barycentrics (H, W, 3); 0 off the mask."""
    return jnp.stack([_ray_dot(pf, _gather(_table(pf, c), pf.index)) * pf.inv
                      for c in (pf.n - pf.c1 - pf.c2, pf.c1, pf.c2)], axis=-1)


def _interpolated_planes(pf: _PixelFaces, values: Array, faces: np.ndarray) -> list[Array]:
    """``sum_k b_k values[faces[face, k]]`` for per-vertex ``values`` (V, m), as m planes
    (H, W), 0 off the mask, without the barycentrics: per face the (m, 3) map
    ``A = a0 n^T + (a1 - a0) c1^T + (a2 - a0) c2^T`` (``a_k`` the corners' values; formed from
    differences so that float32 does not cancel ``a n^T``), and the value at a pixel is
    ``A d / (d . n)``: 3m scalar gathers per pixel."""
    a = values[jnp.asarray(faces)]  # (F, 3, m)
    a0 = a[:, 0]
    raw = (a0[:, :, None] * pf.n[:, None, :] + (a[:, 1] - a0)[:, :, None] * pf.c1[:, None, :]
           + (a[:, 2] - a0)[:, :, None] * pf.c2[:, None, :])  # (F, m, 3)
    g = _gather(_table(pf, raw), pf.index)
    return [_ray_dot(pf, g[3 * i:3 * i + 3]) * pf.inv for i in range(values.shape[-1])]


def _interpolated(pf: _PixelFaces, values: Array, faces: np.ndarray) -> Array:
    """:func:`_interpolated_planes` stacked: (H, W, m)."""
    return jnp.stack(_interpolated_planes(pf, values, faces), axis=-1)


def barycentrics(mesh: Mesh, fragments: Fragments, camera: PerspectiveCamera
                 ) -> Float[Array, "H W 3"]:
    """The barycentric coordinates of each pixel's ray on its face (fixed by ``fragments``),
    recomputed from the mesh and camera: differentiable in both (module doc). 0 off the mask.
    At the rasterized mesh they equal ``fragments.barycentric``."""
    check_mesh(mesh)
    _check_fragments(fragments, _check_camera(camera))
    return _weights_of(_pixel_faces(camera.view.point(mesh.vertices), mesh.faces, fragments,
                                    camera))


def interpolate_attribute(mesh: Mesh, fragments: Fragments, camera: PerspectiveCamera,
                          values: Float[Array, "V c"]) -> Float[Array, "H W c"]:
    """Any per-vertex array (V, c) interpolated to the pixels (H, W, c) with the barycentrics;
    0 off the mask. Differentiable in ``values``, the mesh and the camera."""
    values = jnp.asarray(values)
    if values.ndim != 2 or values.shape[0] != mesh.vertex_count:
        raise ValueError(f"values: expected shape ({mesh.vertex_count}, c) (one row per "
                         f"vertex), got {tuple(values.shape)}")
    check_mesh(mesh)
    _check_fragments(fragments, _check_camera(camera))
    pf = _pixel_faces(camera.view.point(mesh.vertices), mesh.faces, fragments, camera)
    return _interpolated(pf, values, mesh.faces)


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
    pf = _pixel_faces(camera.view.point(mesh.vertices), mesh.faces, fragments, camera)
    return _gbuffer(mesh, pf, camera, fragments.mask)


def _gbuffer(mesh: Mesh, pf: _PixelFaces, camera: PerspectiveCamera, mask: Array) -> GBuffer:
    """The view-space G-buffer: 13 scalar gathers per pixel (9 more with colours)."""
    normal = _unit_planes(_interpolated_planes(pf, camera.view.vector(mesh.normals), mesh.faces))
    albedo = (None if mesh.colors is None
              else _interpolated(pf, mesh.colors.astype(pf.n.dtype), mesh.faces))
    return GBuffer(normal=jnp.stack(normal, -1), position=_positions(pf), albedo=albedo,
                   mask=mask)


def _positions(pf: _PixelFaces) -> Float[Array, "H W 3"]:
    """The seen point ``d det / (d . n)`` (H, W, 3), exactly on each pixel's ray; 0 off the mask."""
    t = _take(_table(pf, pf.det)[:, 0], pf.index) * pf.inv
    return jnp.stack([pf.x * t, pf.y * t, -t], axis=-1)


def _unit_planes(v: list[Array]) -> list[Array]:
    """Unit vectors from 3 planes (H, W), elementwise (no reduction over an interleaved axis,
    no select): ``v / max(|v|, sqrt(tiny))``, so 0 stays 0."""
    sq = v[0] * v[0] + v[1] * v[1] + v[2] * v[2]
    r = jax.lax.rsqrt(jnp.maximum(sq, jnp.finfo(sq.dtype).tiny))
    return [c * r for c in v]
