"""Shadows: the per-light visibility ``V_i`` of each rasterized sample, by shadow rays.

``visibility`` casts one ray from every sample of :func:`difflight.rasterize`'s fragments (the
surface point :func:`difflight.interpolate` gives: the point of the visible face on the pixel's
ray) towards every light of the scene and asks Intel Embree (``embreex``, occlusion queries)
whether any triangle of the mesh lies on the way. ``visibility(..., shading="gouraud" |
"flat")`` and :func:`visibility_at` cast the same rays from other samples, the points where
:func:`difflight.shade_mesh` evaluates the equation: the vertices (offset along the vertex
normal) and the face centroids (offset along the oriented geometric normal); all three share
one loop (``_trace``: chunks, threads, the cached Embree scene, epsilon and culling).
``V = 1``: the light reaches the sample; ``V = 0``: something blocks it. Like ``rasterize``
this is a discrete function of the geometry and the light positions, computed on the host and
not differentiated (a gradient taken with ``V`` held fixed ignores the shadow boundaries).

Conventions
    Everything is traced in the **world space** the mesh and ``scene.lights`` are given in (the
    same points, lights and triangles ``shade_mesh`` moves to view space: a rigid map changes no
    occlusion). Before the float32 conversion Embree needs, the coordinates are translated so
    that the mesh's bounding box is centred on the origin: float32 then rounds every coordinate
    to within ``6e-8`` of the box's diagonal, whatever the scene's distance from the world
    origin.

    Ray origin: the sample point ``p`` moved by ``epsilon`` along the unit *geometric* normal
    of its face (the triangle's plane, not the interpolated shading normal), towards the side
    of the plane the light is on: ``o = p + epsilon sign(n_g . L) n_g``. So the ray starts off
    its own face and leaves it; without the offset, float32 rounding puts about half of the
    origins just behind their face, which then "shadows" itself (shadow acne: 49-53 % of the
    lit samples of an icosphere under a point light, measured with ``epsilon=0``). The default
    ``epsilon`` is ``1e-4`` of the mesh's bounding-box diagonal: about 1,700 times the float32
    rounding of the centred coordinates above (and of Embree's own float32 hit distances), and
    about a tenth of a pixel's footprint when the mesh spans 1,000 pixels, so the contact
    shadows it can miss (occluders closer than ``epsilon`` to the surface) are below what the
    image resolves.

    Point and spot lights: the ray runs to the light, with maximum distance ``|P - o| -
    epsilon`` (geometry within ``epsilon`` of the light does not block it). Directional lights:
    towards ``-direction``, to infinity.

Samples that are not traced (their value is fixed without a ray):
    * masked pixels (no surface): ``V = 1``;
    * samples whose interpolated normal faces away from the light, ``N . L < -1e-6`` (with
      ``cull=True``, the default): ``V = 0``, the surface shadows itself. The equation's
      diffuse term ``max(N.L, 0)`` and specular term (0 where ``N.L <= 0``) are zero there
      whatever ``V`` is, so this changes no image shaded with :func:`difflight.interpolate`'s
      normals, and saves up to half of the rays on closed meshes (the margin ``1e-6`` leaves
      the samples whose ``N.L`` the shader's float32 might round above 0 traced);
    * spot lights: samples outside the outer cone, ``cos a < cos Phi - 1e-6`` with ``a`` the
      angle between the cone's axis and the ray from the light: ``V = 0`` (the spotlight
      effect is 0 there, so ``V Spot = 0`` either way; the margin again leaves the boundary
      traced);
    * a sample at the light's position (``|P - p| = 0``): ``V = 1``.

Backends: ``"embree"`` (Intel Embree's ``rtcOccluded1`` per ray through ``embreex``; each
chunk of 16,384 samples makes and traces its rays light by light, the chunks in one thread per
core, since NumPy and embreex release the GIL), ``"numpy"`` (every ray against every face,
chunked: O(rays x faces), for tiny meshes, checks, and machines without embreex) and
``"auto"`` (Embree when installed, otherwise NumPy with a warning), as for
:func:`difflight.rasterize`. Embree's robust mode
(``RTC_SCENE_FLAG_ROBUST``, embreex's default) is kept: without it rays may slip through the
shared edge of two triangles (light leaking into a shadow); its occlusion queries measured 1.2-1.7
times faster without it (side by side, 1M rays, benchmarks/shadows.py's scene at 512 x 512).
The last mesh's per-face tables are kept for the next call with the same mesh; its BVH is
:func:`difflight.rasterize`'s (one per mesh, in the same centred coordinates,
``_raster.centred_vertices``), built by whichever of the two needs it first.

:func:`check_visibility` validates a user-given visibility (one array per light module) for
:func:`difflight.shade`.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import NamedTuple

import jax
import numpy as np
from jaxtyping import Array, Float

from ._checks import is_concrete
from ._lights import DirectionalLight, PointLight, SpotLight
from ._mesh import Mesh, check_mesh
from ._perspective import PerspectiveCamera
from ._raster import (
    Fragments,
    _check_camera,
    _check_fragments,
    _embree_scene,
    build_bvh,
    cached_bvh,
    centred_vertices,
    remember_bvh,
    resolve_backend,
)
from ._scene import Scene
from ._shade import check_visibility as check_visibility

__all__ = ["visibility", "visibility_at", "face_samples", "check_visibility", "default_epsilon",
           "BACKENDS"]


BACKENDS = ("auto", "embree", "numpy")

EPSILON_FRACTION = 1e-4  # the default epsilon, as a fraction of the bounding-box diagonal
FACING_MARGIN = 1e-6  # N.L below -FACING_MARGIN: facing away, not traced (module doc)
CONE_MARGIN = 1e-6  # cos a below cos Phi - CONE_MARGIN: outside the spot's cone, not traced


# --------------------------------------------------------------------------------------------
# input checks
# --------------------------------------------------------------------------------------------


def default_epsilon(mesh: Mesh) -> float:
    """``1e-4`` times the diagonal of the mesh's axis-aligned bounding box (module doc)."""
    v = np.asarray(mesh.vertices, np.float64)
    return EPSILON_FRACTION * float(np.linalg.norm(v.max(0) - v.min(0)))


def _check_epsilon(epsilon, mesh: Mesh) -> float:
    if epsilon is None:
        return default_epsilon(mesh)
    if isinstance(epsilon, bool) or not isinstance(epsilon, int | float | np.integer |
                                                   np.floating | np.ndarray | jax.Array):
        raise TypeError(f"visibility.epsilon: expected a number >= 0 (or None), got "
                        f"{type(epsilon).__name__}")
    if not is_concrete(epsilon):
        raise TypeError("visibility.epsilon: expected a concrete number (visibility runs on the "
                        "host, outside jit), got a traced value")
    arr = np.asarray(epsilon)
    if arr.ndim != 0 or not (np.issubdtype(arr.dtype, np.floating)
                             or np.issubdtype(arr.dtype, np.integer)):
        raise TypeError(f"visibility.epsilon: expected a real scalar, got an array of shape "
                        f"{arr.shape} and dtype {arr.dtype}")
    value = float(arr)
    if not np.isfinite(value) or value < 0:
        raise ValueError(f"visibility.epsilon: expected a finite number >= 0, got {value!r}")
    return value


def _host(x, name: str) -> np.ndarray:
    if not is_concrete(x):
        raise TypeError(f"{name}: visibility runs on the host (outside jit, grad and vmap) and "
                        "needs concrete values, got a traced array")
    return np.asarray(x, np.float64)


# --------------------------------------------------------------------------------------------
# the samples
# --------------------------------------------------------------------------------------------


class _Light(NamedTuple):
    """One light in the centred world coordinates: ``position`` (3,) (None: directional),
    ``to_light`` (3,) the unit vector towards a directional light, and a spot's unit ``axis``
    (3,) and ``cos_outer`` (else None)."""

    position: np.ndarray | None
    to_light: np.ndarray | None
    axis: np.ndarray | None
    cos_outer: float | None


def _unit_rows(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def _lights(scene: Scene, centre: np.ndarray) -> list[list[_Light]]:
    """The lights of each module of ``scene.lights``, on the host."""
    out = []
    for i, light in enumerate(scene.lights):
        name = f"scene.lights[{i}]"
        if isinstance(light, DirectionalLight):
            d = _unit_rows(_host(light.direction, f"{name}.direction"))
            out.append([_Light(None, -row, None, None) for row in d])
            continue
        if not isinstance(light, PointLight | SpotLight):
            raise TypeError(f"{name}: visibility knows PointLight, DirectionalLight and "
                            f"SpotLight, got {type(light).__name__}")
        positions = _host(light.position, f"{name}.position") - centre
        if isinstance(light, SpotLight):
            axes = _unit_rows(_host(light.direction, f"{name}.direction"))
            cos_outer = np.cos(_host(light.outer_angle, f"{name}.outer_angle"))
            out.append([_Light(p, None, a, float(c))
                        for p, a, c in zip(positions, axes, cos_outer, strict=True)])
        else:
            out.append([_Light(p, None, None, None) for p in positions])
    return out


class _Faces(NamedTuple):
    """Per-face tables in centred world coordinates, planar (components first, faces last):
    the unit geometric normal ``n`` as (F, 3) float64 and (3, F) float32, the plane's offset
    ``n . a`` (F,) (float64; ``a`` the first corner) and the corners' vertex normals (9, F)
    (corner-major, float32)."""

    normal64: np.ndarray
    normal: np.ndarray
    offset: np.ndarray
    corners: np.ndarray


def _face_tables(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> _Faces:
    p = vertices[faces]
    n = _unit_rows(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]))
    corners = normals[faces].reshape(len(faces), 9)
    return _Faces(n, np.ascontiguousarray(n.T, np.float32), np.einsum("fi,fi->f", n, p[:, 0]),
                  np.ascontiguousarray(corners.T, np.float32))


class _Samples(NamedTuple):
    """Samples (S,) in centred world coordinates, planar (3, S) float32 (the rays' precision;
    the point is computed in float64 first): the point, the unit geometric normal of its face
    and the unit interpolated (shading) normal.

    Planar, because NumPy's loops over a trailing axis of 3 cost ~10x more per element."""

    point: np.ndarray
    geometric: np.ndarray
    shading: np.ndarray


def _dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-sample dot products of planar vectors (3, S)."""
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _unit_planes(v: np.ndarray) -> np.ndarray:
    n = np.sqrt(_dot(v, v))
    return v / np.where(n > 0, n, 1)


def _pixel_rays(camera_k: np.ndarray, width: int, pixel: np.ndarray) -> np.ndarray:
    """View-space rays (3, S) through the centres of the flattened pixels ``pixel`` (S,),
    :class:`difflight.PerspectiveCamera`'s convention: ``((x - cx - s yc) / fx, -yc, -1)``
    with ``yc = (y - cy) / fy``, ``(x, y) = (j + 0.5, i + 0.5)``."""
    (fx, skew, cx), (_, fy, cy) = camera_k[0], camera_k[1]
    yc = ((pixel // width) + 0.5 - cy) / fy
    xc = ((pixel % width) + 0.5 - cx - skew * yc) / fx
    return np.stack([xc, -yc, -np.ones_like(xc)])


def _samples(tables: _Faces, plane: np.ndarray, eye: np.ndarray, face: np.ndarray,
             rays: np.ndarray, barycentric: np.ndarray) -> _Samples:
    """The point of each pixel's face on the pixel's (world, (3, S)) ray ``eye + t ray``, the
    ray-plane intersection ``t = n . (a - eye) / n . ray`` in float64 (the point
    :func:`difflight.interpolate` gives; ``plane`` (F,) holds ``n . (a - eye)``), and its
    normals: the face's geometric one and the vertex normals blended with the fragments'
    barycentrics (S, 3) (``interpolate``'s)."""
    n = np.take(tables.normal, face, axis=1)
    t = np.take(plane, face) / _dot(n, rays)
    point = (eye[:, None] + t * rays).astype(np.float32)
    c = np.take(tables.corners, face, axis=1)
    b = np.ascontiguousarray(barycentric.T, np.float32)
    shading = _unit_planes(b[0] * c[0:3] + b[1] * c[3:6] + b[2] * c[6:9])
    return _Samples(point, n, shading)


# --------------------------------------------------------------------------------------------
# shadow rays per light
# --------------------------------------------------------------------------------------------


class _Rays(NamedTuple):
    """One light's shadow rays from S samples, one per sample (rows, as embreex reads them):
    which are traced (S,) bool and the value of the others (S,) float32; float32 origins
    (S, 3), unit directions (S, 3) or (1, 3) (one for all: a directional light) and maximum
    distances (S,), -1 where not traced (``tnear = 0 > tfar``: Embree skips the ray, which is
    cheaper than compressing every array to the traced rays)."""

    traced: np.ndarray
    fixed: np.ndarray
    origin: np.ndarray
    direction: np.ndarray
    far: np.ndarray


def _rows(v: np.ndarray) -> np.ndarray:
    """Planar (3, R) as contiguous rows (R, 3)."""
    return np.stack([v[0], v[1], v[2]], axis=1)


def _light_rays(s: _Samples, light: _Light, epsilon: float, cull: bool) -> _Rays:
    """The shadow rays of one light from the samples (module doc: the offset, the maximum
    distance and the samples that are not traced)."""
    count = s.point.shape[1]
    fixed = np.zeros(count, np.float32)
    eps = np.float32(epsilon)
    if light.position is None:
        to_light = light.to_light.astype(np.float32)
        towards, length = to_light[:, None], np.float32(1)
    else:  # towards the light, not normalised: |towards| is the distance
        position = light.position.astype(np.float32)[:, None]
        towards = position - s.point
        length = np.sqrt(_dot(towards, towards))
    traced = (_dot(s.shading, towards) >= -FACING_MARGIN * length if cull
              else np.ones(count, bool))
    if light.axis is not None:  # cos a = axis . (p - P) / |p - P| >= cos Phi - margin
        axis = light.axis.astype(np.float32)
        traced &= -_dot(axis, towards) >= (light.cos_outer - CONE_MARGIN) * length
    if light.position is not None:
        at_light = length == 0
        fixed[at_light] = 1.0
        traced &= ~at_light
    side = np.where(_dot(s.geometric, towards) < 0, -eps, eps)
    origin = s.point + side * s.geometric
    if light.position is None:
        direction = to_light[None]
        far = np.where(traced, np.float32(np.inf), np.float32(-1))
    else:  # the light seen from the moved origin
        direction = position - origin
        far = np.sqrt(_dot(direction, direction))
        direction /= np.where(far > 0, far, 1)
        direction = _rows(direction)
        far = np.where(traced, np.maximum(far - eps, 0), np.float32(-1))
    return _Rays(traced, fixed, _rows(origin), direction, far)


# --------------------------------------------------------------------------------------------
# the backends: a function of float32 rays (origin, direction, far) -> occluded (R,) bool,
# against the float32 triangles
# --------------------------------------------------------------------------------------------


class _Geometry:
    """What a mesh's shadow rays need besides the lights and samples, kept for the next call
    with the same mesh (a fit that moves lights traces one mesh again and again): the centre
    of its bounding box, its centred float32 vertices, the per-face tables and, once the
    Embree backend has asked for it, the committed Embree scene (building the BVH of 100k
    triangles costs about as much as tracing 1M rays)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray):
        self.key = (vertices.copy(), faces.copy(), normals.copy())
        self.centre, self.vertices = centred_vertices(vertices)
        self.faces = np.ascontiguousarray(faces, np.int32)
        self.tables = _face_tables(vertices - self.centre, faces, normals)
        self._embree = None

    def matches(self, vertices, faces, normals) -> bool:
        return all(a.shape == b.shape and np.array_equal(a, b)
                   for a, b in zip(self.key, (vertices, faces, normals), strict=True))

    def embree(self, mesh: Mesh):
        """The committed Embree scene: the one :func:`difflight.rasterize` built for this
        ``mesh`` (the same centred float32 triangles, ``_raster.centred_vertices``) when it has
        one, else built here and left in rasterize's cache too. Committed before use, so the
        queries can run in threads (embreex releases the GIL while tracing)."""
        if self._embree is None:
            bvh = cached_bvh(mesh)
            if bvh is None or not np.array_equal(bvh.vertices, self.vertices):
                bvh = build_bvh(self.centre, self.vertices, self.faces)
                remember_bvh(mesh, bvh)
            self._embree = bvh.scene
        return self._embree


_LAST: list[_Geometry] = []  # the last mesh's geometry (one entry)
_LAST_LOCK = threading.Lock()


def _geometry(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray) -> _Geometry:
    with _LAST_LOCK:
        if not (_LAST and _LAST[0].matches(vertices, faces, normals)):
            _LAST[:] = [_Geometry(vertices, faces, normals)]
        return _LAST[0]


def _embree_tracer(geometry: _Geometry, mesh: Mesh):
    with _LAST_LOCK:
        scene = geometry.embree(mesh)

    def occluded(origin, direction, far):
        if len(origin) == 0:
            return np.zeros(0, bool)
        # embreex: 0 where occluded (or not traced: far = -1), -1 where not occluded
        return scene.run(origin, direction, dists=far, query="OCCLUDED") == 0

    return occluded


def _numpy_tracer(geometry: _Geometry, chunk: int = 1 << 20):
    """The slow reference: every ray against every face, in float64 on the float32 inputs;
    a hit at ``0 <= t <= far`` occludes, edges and corners count. Each face's plane
    ``n . x = n . a`` and its dual edge vectors ``m1 = (e2 x n) / |n|^2``, ``m2 = (n x e1) /
    |n|^2`` (so ``x - a = u e1 + v e2`` has ``u = m1 . (x - a)``, ``v = m2 . (x - a)``) turn
    the test into matrix products of the rays (r, 3) with the faces' vectors (3, F)."""
    p = geometry.vertices.astype(np.float64)[geometry.faces]
    a, e1, e2 = p[:, 0], p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]
    n = np.cross(e1, e2)
    nn = np.einsum("fi,fi->f", n, n)
    keep = nn > 0  # degenerate faces are hit by no ray
    a, e1, e2, n, nn = a[keep], e1[keep], e2[keep], n[keep], nn[keep]
    m1 = np.cross(e2, n) / nn[:, None]
    m2 = np.cross(n, e1) / nn[:, None]
    na, m1a, m2a = (np.einsum("fi,fi->f", m, a) for m in (n, m1, m2))
    step = max(1, chunk // max(len(a), 1))

    def occluded(origin, direction, far):
        out = np.zeros(len(origin), bool)
        live = np.flatnonzero(far >= 0)  # the others are not traced
        direction = np.broadcast_to(direction, origin.shape)
        o, d, far = (x[live].astype(np.float64) for x in (origin, direction, far))
        hits = np.zeros(len(o), bool)
        for s in range(0, len(o), step):
            os_, ds = o[s:s + step], d[s:s + step]
            with np.errstate(divide="ignore", invalid="ignore"):
                t = (na - os_ @ n.T) / (ds @ n.T)  # (r, F); inf or NaN parallel to the plane
                u = os_ @ m1.T + t * (ds @ m1.T) - m1a
                v = os_ @ m2.T + t * (ds @ m2.T) - m2a
                hit = ((t >= 0) & (t <= far[s:s + step, None]) & (u >= 0) & (v >= 0)
                       & (u + v <= 1))
            hits[s:s + step] = hit.any(axis=1)
        out[live] = hits
        return out

    return occluded


# --------------------------------------------------------------------------------------------
# the public functions
# --------------------------------------------------------------------------------------------

CHUNK = 1 << 14  # samples per work item: its planes (64 KiB each) stay in the CPU's cache


def _trace(mesh: Mesh, geometry: _Geometry, lights: list[_Light], count: int, samples,
           epsilon: float, cull: bool, backend: str) -> np.ndarray:
    """The one ray-casting loop: ``V`` (L, count) bool of ``count`` samples for the flattened
    ``lights``; ``samples(start, stop)`` gives the :class:`_Samples` of samples
    ``start:stop``. Chunks of :data:`CHUNK` samples, with Embree in one thread per core."""
    v = np.ones((len(lights), count), bool)
    if not lights or not count:
        return v
    tracer = _embree_tracer(geometry, mesh) if backend == "embree" else _numpy_tracer(geometry)

    def work(start: int) -> None:
        stop = min(start + CHUNK, count)
        s = samples(start, stop)
        for k, light in enumerate(lights):
            r = _light_rays(s, light, epsilon, cull)
            v[k, start:stop] = np.where(r.traced, ~tracer(r.origin, r.direction, r.far), r.fixed)

    starts = range(0, count, CHUNK)
    # Threads for Embree; the NumPy backend's matrix products are threaded by BLAS already.
    threads = min(len(starts), os.cpu_count() or 1) if backend == "embree" else 1
    if threads > 1:
        with ThreadPoolExecutor(threads) as pool:
            list(pool.map(work, starts))
    else:
        for start in starts:
            work(start)
    return v


def _per_module(v: np.ndarray, lights: list[list[_Light]], shape: tuple[int, ...]
                ) -> tuple[Array, ...]:
    """(L, S) -> one (N_i, *shape) array per light module."""
    out, k = [], 0
    for module in lights:
        out.append(jax.device_put(v[k:k + len(module)].reshape((len(module),) + shape)))
        k += len(module)
    return tuple(out)


def _check_common(mesh: Mesh, scene: Scene, cull, backend: str, caller: str) -> str:
    """The checks every entry point shares (called by the entry point itself, so that the
    fallback warning points at its caller); returns the resolved backend."""
    check_mesh(mesh)
    if not isinstance(scene, Scene):
        raise TypeError(f"{caller}.scene: expected a difflight.Scene, got "
                        f"{type(scene).__name__}")
    if not isinstance(cull, bool):
        raise TypeError(f"{caller}.cull: expected True or False, got {type(cull).__name__}")
    return resolve_backend(backend, caller, "shadow rays, which are O(rays x faces)",
                           _embree_scene is not None)


def _setup(mesh: Mesh, scene: Scene, epsilon):
    """The mesh's (cached) geometry, the lights per module and epsilon."""
    epsilon = _check_epsilon(epsilon, mesh)
    geometry = _geometry(_host(mesh.vertices, "mesh.vertices"), mesh.faces,
                         _host(mesh.normals, "mesh.normals"))
    return geometry, _lights(scene, geometry.centre), epsilon


def face_samples(mesh: Mesh) -> tuple[np.ndarray, np.ndarray]:
    """Flat shading's samples in world space, float64: the face centroids (F, 3) and the unit
    geometric normals (F, 3), ``(p1 - p0) x (p2 - p0)`` flipped where it points away from the
    sum of the face's vertex normals (as :func:`difflight.face_gbuffer` orients them)."""
    check_mesh(mesh)
    v = _host(mesh.vertices, "mesh.vertices")
    p = v[mesh.faces]
    n = _unit_rows(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]))
    smooth = _host(mesh.normals, "mesh.normals")[mesh.faces].sum(axis=1)
    n = np.where((np.einsum("fi,fi->f", n, smooth) < 0)[:, None], -n, n)
    return p.mean(axis=1), n


def _check_points(points, normals) -> tuple[np.ndarray, np.ndarray]:
    p = _host(points, "visibility_at.points")
    n = _host(normals, "visibility_at.normals")
    if p.ndim < 1 or p.shape[-1] != 3:
        raise ValueError(f"visibility_at.points: expected shape (..., 3), got {p.shape}")
    if n.shape != p.shape:
        raise ValueError(f"visibility_at.normals: expected the points' shape {p.shape}, got "
                         f"{n.shape}")
    for name, a in (("points", p), ("normals", n)):
        if not np.all(np.isfinite(a)):
            bad = int((~np.isfinite(a)).any(-1).sum())
            raise ValueError(f"visibility_at.{name}: NaN or Inf in {bad} sample(s)")
    return p, n


def visibility_at(mesh: Mesh, scene: Scene, points: Float[Array, "*s 3"],
                  normals: Float[Array, "*s 3"], *, epsilon: float | None = None,
                  backend: str = "auto", cull: bool = True) -> tuple[Array, ...]:
    """Per-light visibility ``V`` of arbitrary samples on (or near) the mesh, by shadow rays.

    The same rays as :func:`visibility` (module doc), from given points with given normals, in
    the world space of the mesh and ``scene.lights``: each ray starts at
    ``p + epsilon sign(n . L) n`` (``n`` the unit normal given with the point, which here is both
    the offset's direction and the normal the culling tests, ``N . L < -1e-6``: ``V = 0``; a
    zero normal gets no offset and is traced). Gouraud shading's samples are the vertices with
    their normals (``mesh.vertices, mesh.normals``), flat shading's the face centroids with their
    oriented geometric normals (:func:`face_samples`).

    Args:
        mesh: the occluders (concrete, world space).
        scene: its ``lights`` are traced.
        points, normals: (..., 3) world-space sample points and their normals (any length;
            normalised here), concrete and finite.
        epsilon, backend, cull: as for :func:`visibility`.

    Returns:
        One bool array per light module, shape (N_i, ...) (the points' leading shape).
    """
    backend = _check_common(mesh, scene, cull, backend, "visibility_at")
    geometry, lights, epsilon = _setup(mesh, scene, epsilon)
    p, n = _check_points(points, normals)
    shape = p.shape[:-1]
    point = np.ascontiguousarray((p.reshape(-1, 3) - geometry.centre).T, np.float32)
    normal = _unit_planes(np.ascontiguousarray(n.reshape(-1, 3).T, np.float32))

    def samples(start: int, stop: int) -> _Samples:
        nrm = normal[:, start:stop]
        return _Samples(point[:, start:stop], nrm, nrm)

    flat = [light for module in lights for light in module]
    return _per_module(_trace(mesh, geometry, flat, point.shape[1], samples, epsilon, cull,
                              backend),
                       lights, shape)


SAMPLES = {"phong": "pixels", "gouraud": "vertices", "flat": "face centroids"}


def visibility(mesh: Mesh, scene: Scene, fragments: Fragments | None = None,
               camera: PerspectiveCamera | None = None, *, shading: str = "phong",
               epsilon: float | None = None, backend: str = "auto", cull: bool = True
               ) -> tuple[Float[Array, "n *s"], ...]:
    """Per-light visibility ``V`` of each sample of a shading model, by shadow rays (module doc).

    Args:
        mesh: the :class:`Mesh` in world coordinates (concrete: this runs on the host); it is
            both what the fragments see and what casts the shadows.
        scene: its ``lights`` (world space, like the mesh) are traced; nothing else is read.
        fragments: :func:`difflight.rasterize` of ``mesh`` through ``camera`` (``"phong"``;
            unused otherwise).
        camera: the :class:`PerspectiveCamera` of the fragments (their pixels' rays;
            ``"phong"``; unused otherwise).
        shading: where :func:`difflight.shade_mesh` evaluates the equation, so where its
            visibility belongs: ``"phong"``: the rasterized pixels (the point of the visible
            face on the pixel's ray, offset along the face's geometric normal); ``"gouraud"``:
            the vertices (offset along the vertex normal: :func:`visibility_at` of
            ``mesh.vertices, mesh.normals``); ``"flat"``: the face centroids with their
            oriented geometric normals (:func:`face_samples`). Gouraud's shadows are then
            interpolated across the faces like its colours: blurred over a face, as Gouraud
            blurs highlights (a shadow edge inside a face is a ramp between its vertices).
        epsilon: the ray origins' offset along the normal, in world units, finite and
            ``>= 0``; ``None``: ``1e-4`` of the mesh's bounding-box diagonal
            (:func:`default_epsilon`; the module doc says why).
        backend: ``"embree"``, ``"numpy"`` or ``"auto"`` (module doc).
        cull: skip the samples whose (interpolated, vertex or face) normal faces away from the
            light (``V = 0`` there; the image does not change, module doc); ``False`` traces
            them.

    Returns:
        One array per light module of ``scene.lights``, shape (N_i, H, W) (``"phong"``),
        (N_i, V) (``"gouraud"``) or (N_i, F) (``"flat"``) with ``N_i`` the module's light
        count, bool: True where the light reaches the sample, and on masked pixels. Not
        differentiable (discrete). ``dl.shade(..., visibility=)`` reads a bool visibility at
        one byte per light and sample and applies it as a select (a float32 one moves four
        and is multiplied: measured 1.25 against 1.04 times the forward pass without shadows
        at 1024 x 1024, 4 lights; benchmarks/shading.py).

    The samples are processed in chunks of 16,384, with the Embree backend in threads, one per
    core (NumPy and Embree both release the GIL); each chunk makes and traces the rays of every
    light.
    """
    if shading not in SAMPLES:
        raise ValueError(f"visibility.shading: expected one of {tuple(SAMPLES)} (shade_mesh's "
                         f"shading models), got {shading!r}")
    if shading != "phong":
        backend = _check_common(mesh, scene, cull, backend, "visibility")
        points, normals = ((mesh.vertices, mesh.normals) if shading == "gouraud"
                           else face_samples(mesh))
        return visibility_at(mesh, scene, points, normals, epsilon=epsilon, backend=backend,
                             cull=cull)
    check_mesh(mesh)
    _check_fragments(fragments, _check_camera(camera))
    backend = _check_common(mesh, scene, cull, backend, "visibility")
    geometry, lights, epsilon = _setup(mesh, scene, epsilon)
    flat = [light for module in lights for light in module]
    h, w = fragments.shape
    v = np.ones((len(flat), h * w), bool)
    face = np.asarray(fragments.face).reshape(-1)
    pixel = np.flatnonzero(face >= 0)
    if len(pixel) and face.max() >= mesh.face_count:
        raise ValueError(f"fragments: face index {int(face.max())} is out of range for the mesh's "
                         f"{mesh.face_count} faces (fragments must come from dl.rasterize of this "
                         "mesh)")
    if flat and len(pixel):
        eye = _host(camera.view.eye, "camera.view") - geometry.centre
        plane = geometry.tables.offset - geometry.tables.normal64 @ eye
        camera_k = _host(camera.K, "camera.K")
        rotation = _host(camera.view.rotation, "camera.view")
        barycentric = np.asarray(fragments.barycentric).reshape(-1, 3)

        def samples(start: int, stop: int) -> _Samples:
            px = pixel[start:stop]
            return _samples(geometry.tables, plane, eye, face[px],
                            rotation.T @ _pixel_rays(camera_k, w, px), barycentric[px])

        v[:, pixel] = _trace(mesh, geometry, flat, len(pixel), samples, epsilon, cull, backend)
    return _per_module(v, lights, (h, w))
