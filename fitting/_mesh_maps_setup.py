"""The mesh-maps fit's problem (see ``fitting/_mesh_maps.py`` for the method): which scene
fields ``free`` selects (per-vertex arrays, texels, globals), the fixed sparse operators of each
observation (``S_in``: unknowns -> shading samples, ``S_out``: sample colours -> pixels), the
structural pattern of the Jacobian, and the checks of the inputs.

Conventions: a *unit* is one vertex of a per-vertex field ``(V, c)`` or one texel of a
:class:`difflight.Texture` ``(h, w, c)`` (flat index ``i * w + j``, row ``i`` from the top, as
the texture stores it). The unknown vector ``x`` holds every free field's values, field after
field, unit-major (``x[offset + unit * c + channel]``), then the G global scalars.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

import difflight as dl

from ._maps_setup import picked_indices, sentinels
from ._mesh_fit import MeshObservation
from ._params import path_name

_MATERIAL_FIELDS = ("ka", "kd", "ks", "shininess", "emissive")
_UNIT = ("kd",)
_POSITIVE = ("ks", "ka", "emissive", "ambient", "diffuse", "specular", "attenuation",
             "falloff", "global_ambient")


def bounds_of(field: str) -> tuple[float, float]:
    """(lower, upper) physical bounds by field name, as the maps fit has them: kd in [0, 1],
    shininess >= 1, coefficients and light colours >= 0, everything else free."""
    if field in _UNIT:
        return 0.0, 1.0
    if field == "shininess":
        return 1.0, np.inf
    if field in _POSITIVE:
        return 0.0, np.inf
    return -np.inf, np.inf


# ------------------------------------------------------------------------------------------------
# the free fields
# ------------------------------------------------------------------------------------------------


class Field(NamedTuple):
    """One per-unit material field (free or fixed) of the scene."""

    name: str  # material attribute, e.g. "kd"
    texture: bool  # a dl.Texture (units: texels) or a per-vertex array (units: vertices)
    shape: tuple[int, ...]  # (V, c) or (h, w, c)
    wrap: str  # the texture's wrap mode ("" for per-vertex)
    free: bool
    offset: int  # first entry of x (free fields), -1 for fixed ones

    @property
    def channels(self) -> int:
        return self.shape[-1]

    @property
    def units(self) -> int:
        return int(np.prod(self.shape[:-1]))

    @property
    def size(self) -> int:
        return self.units * self.channels


class Global(NamedTuple):
    """One free leaf of the scene that is not a per-unit field (a light position, a scalar
    ks, ...): ``size`` scalars of x from ``offset``."""

    index: int  # among the scene's flattened leaves
    name: str
    shape: tuple[int, ...]
    offset: int
    size: int
    field: str  # the attribute name (for the bounds)


def picked_leaves(free: Callable, scene: dl.Scene) -> list[int]:
    """Indices (into the scene's flattened leaves) of the leaves ``free`` selects."""
    if not callable(free):
        raise TypeError("fit_mesh_maps.free: expected a callable such as `lambda s: "
                        f"s.material.kd`, got {type(free).__name__}")
    try:
        picked = free(sentinels(scene))
    except (TypeError, AttributeError, IndexError, ValueError) as e:
        raise TypeError("fit_mesh_maps.free: it must only select fields, e.g. `lambda s: "
                        f"(s.material.kd, s.lights[0].position)`; calling it failed: {e}") from e
    # A Texture selected as a whole stands for its texels (its leaves).
    return picked_indices(
        picked, "fit_mesh_maps.free:",
        "fit_mesh_maps.free: expected array fields of the scene, got {kind} (a field that is "
        "None, e.g. material.kd when the mesh's colours are K_d, cannot be freed: set "
        "material.kd to a (V, 3) array instead)")


def _material_leaves(with_path) -> dict[str, int]:
    """Material field name -> index (among the scene's flattened leaves) of its array, or of
    its texels for a texture."""
    index_of = {}
    for i, (path, _) in enumerate(with_path):
        names = [k.name for k in path if isinstance(k, jax.tree_util.GetAttrKey)]
        if len(names) >= 2 and names[0] == "material" and names[1] in _MATERIAL_FIELDS:
            index_of[names[1]] = i
    return index_of


def per_unit_fields(free: Callable, scene: dl.Scene, mesh: dl.Mesh) -> tuple[str, ...]:
    """The material fields that ``free`` selects and that are per-unit on ``mesh``: a
    :class:`difflight.Texture` or a per-vertex array ``(V, c)`` with V the mesh's vertex count
    (what :func:`layout` fits as units). ``()`` when there are none, or when ``free`` does not
    select fields at all (the caller's own checks report that)."""
    try:
        picked = set(picked_leaves(free, scene))
    except (TypeError, ValueError):
        return ()
    index_of = _material_leaves(jax.tree_util.tree_flatten_with_path(scene)[0])
    out = []
    for name in _MATERIAL_FIELDS:
        value = getattr(scene.material, name)
        per_unit = isinstance(value, dl.Texture) or (
            value is not None and jnp.ndim(value) == 2
            and jnp.shape(value)[0] == mesh.vertex_count)
        if per_unit and index_of.get(name) in picked:
            out.append(name)
    return tuple(out)


def layout(free: Callable, scene: dl.Scene, mesh: dl.Mesh
           ) -> tuple[tuple[Field, ...], tuple[Global, ...], int, int]:
    """The scene's per-unit material fields (free and fixed) and the free globals; returns
    ``(fields, globals, N, G)`` with N the per-unit unknowns and G the global ones."""
    picked = picked_leaves(free, scene)
    with_path, _ = jax.tree_util.tree_flatten_with_path(scene)
    index_of = _material_leaves(with_path)
    fields, n = [], 0
    for name in _MATERIAL_FIELDS:
        value = getattr(scene.material, name)
        is_free = index_of.get(name) in picked
        if isinstance(value, dl.Texture):
            if mesh.uv is None:
                raise ValueError(f"fit_mesh_maps.scene: Material.{name} is a dl.Texture, but "
                                 "the mesh has no uv (texture coordinates) to sample it at")
            shape, wrap, texture = tuple(value.texels.shape), value.wrap, True
        elif value is not None and value.ndim == 2 and value.shape[0] == mesh.vertex_count:
            shape, wrap, texture = tuple(value.shape), "", False
        elif value is not None and value.ndim >= 2:
            raise ValueError(
                f"fit_mesh_maps.scene: Material.{name} has shape {tuple(value.shape)}; a "
                f"material map on a mesh must be per-vertex ({mesh.vertex_count}, c) (one row "
                "per vertex of the mesh) or a dl.Texture")
        else:
            continue
        fields.append(Field(name, texture, shape, wrap, is_free, n if is_free else -1))
        n += fields[-1].size if is_free else 0
    if not any(f.free for f in fields):
        raise ValueError(
            "fit_mesh_maps.free: selects no per-vertex material array (V, c) and no "
            "dl.Texture's texels; for scalar and RGB materials and lights use fitting.fit")
    field_leaves = {index_of[f.name] for f in fields}
    globals_, g = [], 0
    for i in picked:
        if i in field_leaves:
            continue
        path, leaf = with_path[i]
        if not jnp.issubdtype(leaf.dtype, jnp.floating):
            raise TypeError(f"fit_mesh_maps.free: scene.{path_name(path)} is not a float array")
        attr = [k.name for k in path if isinstance(k, jax.tree_util.GetAttrKey)]
        size = int(np.prod(leaf.shape, dtype=int))
        globals_.append(Global(i, "scene." + path_name(path), tuple(leaf.shape), n + g, size,
                               attr[-1] if attr else ""))
        g += size
    return tuple(fields), tuple(globals_), n, g


def leaf_columns(free: Callable, scene: dl.Scene, mesh: dl.Mesh) -> dict[int, tuple[int, int]]:
    """Where each free leaf's values sit among the unknowns: scene leaf index ->
    ``(offset, size)`` (a field's (units, c) values unit-major, a texture's under its texels'
    leaf; a global's raveled in C order), as :func:`layout` lays them out."""
    fields, globals_, _, _ = layout(free, scene, mesh)
    index_of = _material_leaves(jax.tree_util.tree_flatten_with_path(scene)[0])
    out = {index_of[f.name]: (f.offset, f.size) for f in fields if f.free}
    out.update({g.index: (g.offset, g.size) for g in globals_})
    return out


# ------------------------------------------------------------------------------------------------
# the fixed sparse operators
# ------------------------------------------------------------------------------------------------


def bilinear_taps(uv: np.ndarray, h: int, w: int, wrap: str) -> tuple[np.ndarray, np.ndarray]:
    """The 4 texels (flat indices ``i * w + j``) and weights that ``Texture.sample`` blends at
    each uv (..., 2): ``(index (..., 4), weight (..., 4))``, the same formula (OpenGL's texel
    centres, bilinear, repeat or clamp), so that ``sample(uv) = sum_t weight_t texels[index_t]``.
    """
    uv = np.asarray(uv, np.float64)
    x = uv[..., 0] * w - 0.5
    y = (1 - uv[..., 1]) * h - 0.5
    x0, y0 = np.floor(x), np.floor(y)
    fx, fy = x - x0, y - y0
    x0, y0 = x0.astype(np.int64), y0.astype(np.int64)

    def wrapped(i, size):
        return np.mod(i, size) if wrap == "repeat" else np.clip(i, 0, size - 1)

    xs, ys = (wrapped(x0, w), wrapped(x0 + 1, w)), (wrapped(y0, h), wrapped(y0 + 1, h))
    index = np.stack([ys[0] * w + xs[0], ys[0] * w + xs[1], ys[1] * w + xs[0],
                      ys[1] * w + xs[1]], -1)
    weight = np.stack([(1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy], -1)
    return index.astype(np.int32), weight


class ObsData(eqx.Module):
    """One observation as the solver sees it: its N_s shading samples (pixels for
    ``"phong"``, vertices for ``"gouraud"``, faces for ``"flat"``), the P pixels that carry
    information, and the two fixed sparse maps.

    * ``taps[f]`` = ``(index (N_s, t), weight (N_s, t))``: field f at sample s is
      ``sum_t weight[s, t] theta_f[index[s, t]]`` (S_in; t = 3 barycentric corners, 1 vertex,
      3 corners of weight 1/3, or 4 bilinear texels);
    * ``out_index``, ``out_weight`` (P, n_o): pixel p's colour is
      ``sum_j out_weight[p, j] colour[out_index[p, j]] + background_weight[p] * background``
      (S_out; the identity for ``"phong"``, the barycentric blend for ``"gouraud"``, the
      face's colour for ``"flat"``).
    """

    gbuffer: dl.GBuffer  # (N_s,) view space
    eye: Array
    view: dl.Camera
    visibility: tuple | None
    taps: tuple
    out_index: Int[Array, "P n"]
    out_weight: Float[Array, "P n"]
    background_weight: Float[Array, " P"]
    scale: Float[Array, "P 3"]
    target: Float[Array, "P 3"]
    lights: tuple[int, ...] | None = eqx.field(static=True)
    shading: str = eqx.field(static=True)

    @property
    def samples(self) -> int:
        return int(self.gbuffer.normal.shape[0])


def _check_observation(i: int, obs, mesh: dl.Mesh) -> None:
    where = f"fit_mesh_maps.observations[{i}]"
    if not isinstance(obs, MeshObservation):
        raise TypeError(f"{where}: expected a fitting.MeshObservation, got "
                        f"{type(obs).__name__}")
    face = np.asarray(obs.fragments.face)
    if face.max(initial=-1) >= mesh.face_count:
        raise ValueError(f"{where}: its fragments index face {int(face.max())}, but the mesh "
                         f"has {mesh.face_count} faces (was it built for another mesh?)")
    want = {"gouraud": (mesh.vertex_count,), "flat": (mesh.face_count,)}.get(obs.shading)
    if want is not None and tuple(obs.gbuffer.shape) != want:
        raise ValueError(f"{where}: its {obs.shading} samples have shape "
                         f"{tuple(obs.gbuffer.shape)}, the mesh needs {want} (was it built for "
                         "another mesh?)")


def _vertex_taps(fields, shading, mesh, corners, bary, uv_samples, dtype):
    taps = []
    for f in fields:
        if f.texture:
            index, weight = bilinear_taps(uv_samples, f.shape[0], f.shape[1], f.wrap)
        elif shading == "phong":
            index, weight = corners, bary
        elif shading == "gouraud":
            index = np.arange(mesh.vertex_count, dtype=np.int32)[:, None]
            weight = np.ones((mesh.vertex_count, 1))
        else:
            index, weight = mesh.faces, np.full(mesh.faces.shape, 1.0 / 3.0)
        taps.append((jax.device_put(np.asarray(index, np.int32)),
                     jax.device_put(np.asarray(weight, dtype))))
    return tuple(taps)


def observation_data(i: int, obs: MeshObservation, mesh: dl.Mesh, fields, dtype) -> ObsData:
    """The observation's samples, pixels and S_in / S_out (see :class:`ObsData`)."""
    _check_observation(i, obs, mesh)
    keep = np.nonzero(np.any(np.asarray(obs.scale) != 0, axis=-1).ravel())[0]
    c = obs.compacted(buckets=False)
    faces = mesh.faces
    uv = None if mesh.uv is None else np.asarray(mesh.uv, np.float64)
    if obs.shading == "phong":
        face = np.maximum(np.asarray(obs.fragments.face), 0).reshape(-1)[keep]
        corners = faces[face]
        bary = np.asarray(dl.barycentrics(mesh, obs.fragments, obs.camera),
                          np.float64).reshape(-1, 3)[keep]
        uv_samples = None if uv is None else np.einsum("pk,pkc->pc", bary, uv[corners])
        gbuffer, visibility = c.gbuffer, c.visibility
        out_index = np.arange(keep.size, dtype=np.int32)[:, None]
        out_weight = np.ones((keep.size, 1))
        background = np.zeros(keep.size)
    else:
        corners = bary = None
        uv_samples = None if uv is None else (uv if obs.shading == "gouraud"
                                              else uv[faces].mean(axis=1))
        gbuffer, visibility = obs.gbuffer, obs.visibility  # (N_i, V) / (N_i, F): per sample
        out_index, out_weight = np.asarray(c.corners), np.asarray(c.weights, np.float64)
        background = 1.0 - np.asarray(c.hit, np.float64)
    return ObsData(
        gbuffer=gbuffer, eye=obs.eye, view=obs.view, visibility=visibility,
        taps=_vertex_taps(fields, obs.shading, mesh, corners, bary, uv_samples, dtype),
        out_index=jax.device_put(out_index.astype(np.int32)),
        out_weight=jax.device_put(out_weight.astype(dtype)),
        background_weight=jax.device_put(background.astype(dtype)),
        scale=jnp.asarray(c.scale, dtype), target=jnp.asarray(c.target, dtype),
        lights=obs.lights, shading=obs.shading)


def as_observations(observations) -> list:
    if isinstance(observations, MeshObservation):
        return [observations]
    if isinstance(observations, Sequence) and not isinstance(observations, str) and \
            len(observations) > 0:
        return list(observations)
    raise TypeError("fit_mesh_maps.observations: expected a fitting.MeshObservation or a "
                    f"non-empty sequence of them, got {type(observations).__name__}")


# ------------------------------------------------------------------------------------------------
# the Jacobian's pattern
# ------------------------------------------------------------------------------------------------


def reached_channels(f: Field, channel: int) -> slice:
    """The colour channels that channel ``channel`` of field f can change: the lighting
    equation is per colour channel (every convention, fog included), so channel k of a
    3-channel field reaches colour channel k only, a 1-channel field (shininess, a grey ks)
    all three. (The Jacobian tests check J against autodiff, which would see any mixing.)"""
    return slice(channel, channel + 1) if f.channels == 3 else slice(0, 3)


class Pattern(NamedTuple):
    """Rows and columns of the sparse Jacobian's entries, in the order ``jacobian_values``
    produces them (host arrays, fixed for the whole solve), and each entry's structural
    weight (``scale * out_weight * tap weight``: nonzero where the pixel reads the unit)."""

    rows: np.ndarray
    cols: np.ndarray
    structural: np.ndarray


def pattern(data: Sequence[ObsData], fields, n_units: int, n_globals: int) -> Pattern:
    """For observation o, free field f, channel ch: the entries ``(p, c, j, t)`` of
    ``scale[p, c] out_weight[p, j] D_k[out_index[p, j], c] weight_f[out_index[p, j], t]`` at
    row ``offset_o + 3 p + c`` and column ``offset_f + index_f[out_index[p, j], t] * c_f + ch``;
    then the G dense global columns (every row)."""
    rows, cols, structural = [], [], []
    row0 = 0
    for o in data:
        p_count = o.scale.shape[0]
        s = np.asarray(o.out_index)
        a = np.asarray(o.out_weight)
        sc = np.asarray(o.scale)
        r = row0 + 3 * np.arange(p_count)[:, None] + np.arange(3)[None, :]  # (P, 3)
        for f, (index, weight) in zip(fields, o.taps, strict=True):
            if not f.free:
                continue
            ti, tw = np.asarray(index)[s], np.asarray(weight)[s]  # (P, n_o, t)
            sw = sc[:, :, None, None] * (a[:, None, :, None] * tw[:, None])  # (P, 3, n_o, t)
            for ch in range(f.channels):
                reach = reached_channels(f, ch)
                col = f.offset + ti * f.channels + ch
                rr, cc = np.broadcast_arrays(r[:, reach, None, None], col[:, None])
                rows.append(rr.ravel())
                cols.append(cc.ravel())
                structural.append(sw[:, reach].ravel())
        row0 += 3 * p_count
    for j in range(n_globals):
        rows.append(np.arange(row0))
        cols.append(np.full(row0, n_units + j))
        structural.append(np.ones(row0))
    return Pattern(np.concatenate(rows).astype(np.int32), np.concatenate(cols).astype(np.int32),
                   np.concatenate(structural))


def check_targets(data: Sequence[ObsData]) -> None:
    for i, o in enumerate(data):
        if o.scale.shape[0] == 0:
            raise ValueError(f"fit_mesh_maps.observations[{i}]: no pixel carries information "
                             "(mask or weight all zero)")


def values_at(theta: Float[Array, " n"], f: Field) -> Array:
    """Field f's (units, c) values out of the unknown vector."""
    return theta[f.offset:f.offset + f.size].reshape(f.units, f.channels)
