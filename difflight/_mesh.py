"""Triangle meshes and textures: the geometry a user starts from before there is a G-buffer.

A :class:`Mesh` is an equinox pytree: its float arrays (vertices, normals, uv, colours) are
differentiable leaves; its faces are static data (the topology selects the compiled program, as
a scene's structure does). A :class:`Texture` is an image sampled bilinearly at uv coordinates,
differentiable in its texels; a material field may be one (see :func:`difflight.shade_mesh`).
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from ._checks import as_float, check_finite

__all__ = ["Mesh", "Texture", "vertex_normals"]

WRAP_MODES = ("repeat", "clamp")


class _Faces:
    """A read-only (F, 3) int32 array that can be a static pytree field: hashable by content
    (hash computed once), equal when the arrays are equal."""

    __slots__ = ("array", "_hash")

    def __init__(self, array: np.ndarray):
        self.array = np.ascontiguousarray(array, np.int32)
        self.array.setflags(write=False)
        self._hash = hash((self.array.shape, self.array.tobytes()))

    def __hash__(self) -> int:
        return self._hash

    def __eq__(self, other) -> bool:
        return (isinstance(other, _Faces) and self._hash == other._hash
                and np.array_equal(self.array, other.array))

    def __repr__(self) -> str:
        return f"faces(shape={self.array.shape})"


def _check_faces(faces, vertex_count: int) -> np.ndarray:
    arr = np.asarray(faces)
    if arr.dtype == object or not (np.issubdtype(arr.dtype, np.integer) or arr.size == 0):
        raise TypeError(f"Mesh.faces: expected integer vertex indices, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(
            f"Mesh.faces: expected triangles of shape (F, 3), got {arr.shape}"
            + (" (triangulate polygons first; dl.io.read_mesh does)" if arr.ndim == 2 else ""))
    if arr.shape[0] == 0:
        raise ValueError("Mesh.faces: the mesh has no faces (an empty mesh)")
    bad = (arr < 0) | (arr >= vertex_count)
    if np.any(bad):
        rows = np.nonzero(np.any(bad, axis=1))[0]
        raise ValueError(
            f"Mesh.faces: {rows.size} face(s) index vertices out of range [0, {vertex_count}) "
            f"(first: face {rows[0]} = {arr[rows[0]].tolist()})")
    return arr.astype(np.int32)


def vertex_normals(vertices: Float[Array, "V 3"], faces: np.ndarray) -> Float[Array, "V 3"]:
    """Smooth unit vertex normals, **area-weighted**: each vertex gets the sum of the
    un-normalised cross products ``(p1 - p0) x (p2 - p0)`` (twice the area times the unit
    normal) of its faces, then normalised. The faces' winding (counter-clockwise seen from
    outside) orients them. Vertices of no face, or whose faces cancel, get 0. Differentiable."""
    faces = np.asarray(faces)
    p = vertices[faces]
    cross = jnp.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    acc = jnp.zeros_like(vertices)
    for k in range(3):
        acc = acc.at[faces[:, k]].add(cross)
    norm = jnp.linalg.norm(acc, axis=-1, keepdims=True)
    return jnp.where(norm > 0, acc / jnp.where(norm > 0, norm, 1), 0)


class Mesh(eqx.Module):
    """A triangle mesh in world coordinates.

    Args:
        vertices: (V, 3) positions.
        faces: (F, 3) integer vertex indices, counter-clockwise seen from the front. Static
            (not a differentiable leaf).
        normals: optional (V, 3) vertex normals (need not be unit: they are normalised where
            interpolated). Default: smooth area-weighted normals (:func:`vertex_normals`).
        uv: optional (V, 2) texture coordinates, origin at the texture's *lower-left* corner
            (u right, v up: the OBJ and OpenGL convention; glTF's upper-left origin is flipped
            by the loader).
        colors: optional (V, 3) linear-RGB vertex colours; they are ``K_d`` (the G-buffer's
            albedo) where the material's ``kd`` is ``None``.

    Raises ValueError naming the argument for an empty mesh, faces out of range or not
    triangles, NaN/Inf, and shape mismatches. Degenerate (zero-area) triangles are allowed
    (no ray hits them) and counted in :attr:`degenerate_count`.
    """

    vertices: Float[Array, "V 3"]
    normals: Float[Array, "V 3"]
    uv: Float[Array, "V 2"] | None
    colors: Float[Array, "V 3"] | None
    _faces: _Faces = eqx.field(static=True)

    def __init__(self, vertices, faces, normals=None, uv=None, colors=None):
        v = as_float(vertices, "Mesh.vertices")
        if v.ndim != 2 or v.shape[1] != 3:
            raise ValueError(f"Mesh.vertices: expected shape (V, 3), got {tuple(v.shape)}")
        if v.shape[0] == 0:
            raise ValueError("Mesh.vertices: the mesh has no vertices (an empty mesh)")
        check_finite(v, "Mesh.vertices")
        f = _check_faces(faces, v.shape[0])
        self.vertices = v
        self._faces = _Faces(f)
        self.normals = (vertex_normals(v, f) if normals is None
                        else _per_vertex(normals, "Mesh.normals", v, 3))
        self.uv = None if uv is None else _per_vertex(uv, "Mesh.uv", v, 2)
        self.colors = None if colors is None else _per_vertex(colors, "Mesh.colors", v, 3)

    @property
    def faces(self) -> np.ndarray:
        """(F, 3) int32 vertex indices (read-only NumPy array)."""
        return self._faces.array

    @property
    def vertex_count(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def face_count(self) -> int:
        return int(self.faces.shape[0])

    @property
    def degenerate_count(self) -> int:
        """Number of zero-area triangles (repeated vertices or collinear corners)."""
        p = np.asarray(self.vertices, np.float64)[self.faces]
        cross = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
        scale = np.max(np.abs(p)) if p.size else 1.0
        return int(np.sum(np.linalg.norm(cross, axis=-1) <= 1e-12 * max(scale, 1e-30) ** 2))


def _per_vertex(x, name: str, vertices: Array, width: int) -> Array:
    arr = as_float(x, name)
    want = (vertices.shape[0], width)
    if tuple(arr.shape) != want:
        raise ValueError(f"{name}: expected shape {want} (one row per vertex), got "
                         f"{tuple(arr.shape)}")
    check_finite(arr, name)
    return arr


class Texture(eqx.Module):
    """An image sampled bilinearly at uv coordinates; differentiable in ``texels`` and ``uv``.

    Args:
        texels: (h, w, c) values, row 0 at the *top* of the image (as image files store it);
            ``c`` is 3 for a colour field, 1 for ``shininess``. Linear values (decode sRGB
            first: :func:`difflight.io.read_image` does).
        wrap: what uv outside [0, 1] reads. ``"repeat"`` (default; glTF's REPEAT): the texture
            tiles, and bilinear filtering wraps across the edges; ``"clamp"`` (CLAMP_TO_EDGE):
            the edge texels extend outwards.

    Sampling convention (OpenGL's): uv ``(0, 0)`` is the lower-left corner of the image and
    ``(1, 1)`` the upper-right; texel ``(i, j)`` (row, column) has its centre at
    ``u = (j + 0.5) / w``, ``v = 1 - (i + 0.5) / h``. A sample reads the 4 texels around it.
    """

    texels: Float[Array, "h w c"]
    wrap: Literal["repeat", "clamp"] = eqx.field(static=True)

    def __init__(self, texels, wrap: str = "repeat"):
        t = as_float(texels, "Texture.texels")
        if t.ndim == 2:
            t = t[..., None]
        if t.ndim != 3 or t.shape[0] < 1 or t.shape[1] < 1 or t.shape[2] not in (1, 3):
            raise ValueError(
                f"Texture.texels: expected shape (h, w, 3) or (h, w, 1), got {tuple(t.shape)}")
        check_finite(t, "Texture.texels")
        if wrap not in WRAP_MODES:
            raise ValueError(f"Texture.wrap: expected one of {WRAP_MODES}, got {wrap!r}")
        self.texels = t
        self.wrap = wrap

    @property
    def channels(self) -> int:
        return int(self.texels.shape[-1])

    @property
    def ndim(self):
        # dl.shade reads ``.ndim`` of every material field first: say what to do instead.
        raise TypeError(
            "Material field is a dl.Texture: only dl.shade_mesh samples textures; for "
            "dl.shade, sample it first (texture.sample(uv)) and pass the map")

    def sample(self, uv: Float[Array, "*b 2"]) -> Float[Array, "*b c"]:
        """Bilinear samples (..., c) at uv (..., 2); see the class docstring for conventions."""
        uv = jnp.asarray(uv)
        h, w = self.texels.shape[:2]
        x = uv[..., 0] * w - 0.5
        y = (1 - uv[..., 1]) * h - 0.5
        x0, y0 = jnp.floor(x), jnp.floor(y)
        fx, fy = (x - x0)[..., None], (y - y0)[..., None]
        x0, y0 = x0.astype(jnp.int32), y0.astype(jnp.int32)

        def index(i, n):
            return jnp.mod(i, n) if self.wrap == "repeat" else jnp.clip(i, 0, n - 1)

        xs, ys = (index(x0, w), index(x0 + 1, w)), (index(y0, h), index(y0 + 1, h))
        t = self.texels
        top = t[ys[0], xs[0]] * (1 - fx) + t[ys[0], xs[1]] * fx
        bottom = t[ys[1], xs[0]] * (1 - fx) + t[ys[1], xs[1]] * fx
        return top * (1 - fy) + bottom * fy


def check_mesh(mesh) -> Mesh:
    """``mesh`` if it is a :class:`Mesh`, else a TypeError naming the argument."""
    if not isinstance(mesh, Mesh):
        raise TypeError(f"mesh: expected a difflight.Mesh, got {type(mesh).__name__}")
    return mesh
