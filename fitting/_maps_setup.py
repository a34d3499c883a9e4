"""The maps fit's problem (see ``fitting/_maps.py`` for the method): the constraint of each field,
which leaves ``free`` selects and how they are laid out (per-pixel map channels, globals, the
probes that give the globals' Jacobian columns), the model (``render_images``, ``_Problem``:
planar residuals), the checks of the inputs, and ``_build_problem``, which turns the inputs of
``fit_maps`` into a ``_Problem`` and the initial values.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable
from typing import Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import difflight as dl

from ._params import path_name

__all__ = ["render_images"]

# ------------------------------------------------------------------------------------------------
# constraints by field name
# ------------------------------------------------------------------------------------------------

_UNIT_FIELDS = ("kd", "albedo")
_SHININESS_FIELDS = ("shininess",)
_POSITIVE_FIELDS = ("ks", "ka", "emissive", "ambient", "diffuse", "specular", "attenuation",
                    "falloff", "global_ambient")
# The lighting equation is affine in the material coefficients (fog included), not in shininess.
_LINEAR_FIELDS = ("kd", "albedo", "ks", "ka", "emissive")


def _constraint(field: str) -> str:
    if field in _UNIT_FIELDS:
        return "unit"
    if field in _SHININESS_FIELDS:
        return "shininess"
    if field in _POSITIVE_FIELDS:
        return "positive"
    return "free"


def _bounds(kind: str) -> tuple[float, float]:
    """(lower, upper) bound of a constraint kind; the iterates stay strictly inside."""
    return {"unit": (0.0, 1.0), "positive": (0.0, np.inf), "shininess": (1.0, np.inf),
            "free": (-np.inf, np.inf)}[kind]


def _interior(kind: str, theta: Array) -> Array:
    """Move initial values that sit on (or beyond) a bound just inside it."""
    lo, hi = _bounds(kind)
    margin = 1e-4
    if np.isfinite(lo):
        theta = jnp.maximum(theta, lo + margin * (1 if not np.isfinite(hi) else hi - lo))
    if np.isfinite(hi):
        theta = jnp.minimum(theta, hi - margin * (hi - lo))
    return theta


# ------------------------------------------------------------------------------------------------
# which leaves are free
# ------------------------------------------------------------------------------------------------


class _Leaf(NamedTuple):
    """Static description of one free leaf."""

    index: int  # position among the flattened leaves of the model (scene, gbuffer)
    name: str  # e.g. "scene.material.kd", for messages
    kind: str  # constraint
    shape: tuple[int, ...]
    is_map: bool
    offset: int  # first channel (maps) or first global index (globals)
    size: int  # channels (maps) or number of global unknowns
    image0: int  # per-light globals: the image of this module's first light; else -1
    linear: bool  # the image is affine in this field (material coefficients kd, ks, ka, ...)
    ns_dependent: bool  # its column depends on the shininess (ks)


class _Sentinel:
    def __init__(self, i: int):
        self.i = i


def sentinels(tree):
    """``tree`` with every leaf replaced by a marker of its index among the flattened leaves
    (what a ``free`` callable is called on to learn which leaves it selects)."""
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return jax.tree_util.tree_unflatten(treedef, [_Sentinel(i) for i in range(len(leaves))])


def picked_indices(picked, owner: str, not_a_field: str) -> list[int]:
    """The leaf indices that ``picked`` (what ``free`` returned on :func:`sentinels`) names, in
    order. Errors start with ``owner`` (e.g. ``"fit_maps: free"``); ``not_a_field`` is the
    message for something that is not a marker, with ``{kind}`` for its type's name."""
    picked = jax.tree_util.tree_leaves(picked, is_leaf=lambda x: x is None)
    if not picked:
        raise ValueError(f"{owner} selects nothing")
    out = []
    for p in picked:
        if not isinstance(p, _Sentinel):
            raise TypeError(not_a_field.format(kind=type(p).__name__))
        if p.i in out:
            raise ValueError(f"{owner} selects the same field twice")
        out.append(p.i)
    return out


def _select(free: Callable, scene: dl.Scene, gbuffer: dl.GBuffer) -> list[int]:
    """Indices (into the flattened (scene, gbuffer)) of the leaves that ``free`` picks."""
    if not callable(free):
        raise TypeError(f"fit_maps: free must be a callable such as "
                        f"`lambda s: (s.material.kd, s.material.ks)`, got {type(free).__name__}")
    s_scene, s_gbuffer = sentinels((scene, gbuffer))
    try:
        n_args = len([p for p in inspect.signature(free).parameters.values()
                      if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)])
    except (TypeError, ValueError):  # pragma: no cover - builtins
        n_args = 1
    try:
        picked = free(s_scene, s_gbuffer) if n_args >= 2 else free(s_scene)
    except (TypeError, AttributeError, IndexError, ValueError) as e:
        raise TypeError(
            "fit_maps: free must only select fields, e.g. `lambda s: (s.material.kd, "
            f"s.lights[0].position)`; calling it on the scene failed: {e}") from e
    return picked_indices(
        picked, "fit_maps: free",
        "fit_maps: free must return array fields of the scene (or of the G-buffer when it "
        "takes two arguments), got {kind}; a field that is None (e.g. material.kd when the "
        "G-buffer holds the albedo) cannot be freed")


def _layout(indices, scene, gbuffer, images) -> tuple[tuple[_Leaf, ...], int, int]:
    """Describe the free leaves; returns (leaves, K map channels, G globals)."""
    batch = gbuffer.shape
    with_path, _ = jax.tree_util.tree_flatten_with_path((scene, gbuffer))
    counts = [m.count for m in scene.lights]
    image0s = np.concatenate([[0], np.cumsum(counts)]).astype(int)
    out = []
    k = g = 0
    for i in indices:
        path, leaf = with_path[i]
        name = path_name(path, roots=("scene", "gbuffer"))
        field = path[-1].name if isinstance(path[-1], jax.tree_util.GetAttrKey) else ""
        if not jnp.issubdtype(leaf.dtype, jnp.floating):
            raise TypeError(f"fit_maps: free selects {name}, which is not a float array")
        shape = tuple(leaf.shape)
        is_map = len(shape) == len(batch) + 1 and shape[:-1] == batch
        image0 = -1
        if not is_map and images == "per_light" and len(path) >= 4 and path[0].idx == 0 and \
                isinstance(path[1], jax.tree_util.GetAttrKey) and path[1].name == "lights":
            m = path[2].idx
            if len(shape) >= 1 and shape[0] == counts[m]:
                image0 = int(image0s[m])
        size = shape[-1] if is_map else int(np.prod(shape, dtype=int))
        out.append(_Leaf(i, name, _constraint(field), shape, is_map, k if is_map else g, size,
                         image0, field in _LINEAR_FIELDS, field == "ks"))
        if is_map:
            k += size
        else:
            g += size
    if k == 0:
        raise ValueError(
            "fit_maps: free selects no per-pixel map (a field of shape "
            f"{batch + ('c',)}); for global parameters only use fitting.fit")
    return tuple(out), k, g


def _global_probes(leaves, n_images: int, g: int):
    """Tangent directions for the globals and how each global's column is read off them.

    Returns ``probes`` (Q, G), ``probe_of`` (G,) int and ``image_mask`` (G, n_images): the
    Jacobian column of global j is ``probe_output[probe_of[j]] * image_mask[j]`` (over images).
    """
    probes, probe_of, image_mask = [], np.zeros(g, int), np.zeros((g, n_images))
    for leaf in leaves:
        if leaf.is_map:
            continue
        idx = leaf.offset + np.arange(leaf.size)
        if leaf.image0 >= 0:  # per-light: comb over the light axis
            n_lights = leaf.shape[0]
            per_light = leaf.size // n_lights
            local = idx.reshape(n_lights, per_light)
            for t in range(per_light):
                row = np.zeros(g)
                row[local[:, t]] = 1.0
                probe_of[local[:, t]] = len(probes)
                image_mask[local[:, t], leaf.image0 + np.arange(n_lights)] = 1.0
                probes.append(row)
        else:
            for j in idx:
                row = np.zeros(g)
                row[j] = 1.0
                probe_of[j] = len(probes)
                image_mask[j] = 1.0
                probes.append(row)
    return np.array(probes).reshape(len(probes), g), probe_of, image_mask


# ------------------------------------------------------------------------------------------------
# the model
# ------------------------------------------------------------------------------------------------


def render_images(
    scene: dl.Scene, gbuffer: dl.GBuffer, images: Literal["per_light", "combined"] = "per_light",
    visibility: tuple | None = None,
) -> Float[Array, "n *b 3"]:
    """The images the maps fit compares with its targets.

    ``images="per_light"``: one image per light of the scene (the lights of all modules in order),
    each shaded with that light alone plus the light-independent terms (emissive, global
    ambient): shape ``(N_lights, *b, 3)``. ``images="combined"``: ``shade(scene, gbuffer)[None]``.

    ``visibility``: shadows, as :func:`difflight.shade` takes them (one ``(N_i, *b)`` array or
    ``None`` per light module; ``V_i`` multiplies light i's diffuse and specular terms, its
    ambient term stays unshadowed); per light, image ``j`` of module ``m`` is shaded with
    ``visibility[m][j]``. ``None``: no shadows.
    """
    if images == "combined":
        return dl.shade(scene, gbuffer, visibility=visibility)[None]
    out = []
    for m, module in enumerate(scene.lights):
        v_m = None if visibility is None else visibility[m]

        def one(light, v):
            light = jax.tree_util.tree_map(lambda x: x[None], light)
            return dl.shade(eqx.tree_at(lambda s: s.lights, scene, (light,)), gbuffer,
                            visibility=None if v is None else (v[None],))

        out.append(jax.vmap(one)(module, v_m))
    return jnp.concatenate(out)


class _Problem(eqx.Module):
    """Everything the jitted solver needs. Residuals are *planar*: (R, H, W) with R = 3 n_images
    (row 3 i + c is colour channel c of image i), so every per-pixel reduction is over leading
    axes and the pixels stay the fast, vectorised ones."""

    model: tuple  # (scene, gbuffer)
    visibility: tuple | None  # one (N_i, H, W) array or None per light module; None: no shadows
    targets: Array  # (R, H, W)
    target_energy: Array  # (H, W) sum of squared targets per pixel
    valid: Array  # (H, W) bool
    prior_m: Array  # (K, H, W) physical prior values of the maps
    prior_wm: Array  # (K,) weights
    prior_g: Array  # (G,)
    prior_wg: Array  # (G,)
    smooth_w: Array  # (K,)
    tv_eps: Array
    leaves: tuple = eqx.field(static=True)
    n_channels: int = eqx.field(static=True)
    n_globals: int = eqx.field(static=True)
    images: str = eqx.field(static=True)
    smooth_kind: str | None = eqx.field(static=True)
    has_prior: bool = eqx.field(static=True)
    probes: tuple = eqx.field(static=True)  # (Q, G) nested tuples
    probe_of: tuple = eqx.field(static=True)  # (G,)
    row_mask: tuple = eqx.field(static=True)  # (G, R): residual rows global j can change

    @property
    def separable(self) -> bool:
        return self.n_globals == 0 and self.smooth_kind is None

    def kinds_m(self) -> list[str]:
        return [leaf.kind for leaf in self.leaves if leaf.is_map for _ in range(leaf.size)]

    def kinds_g(self) -> list[str]:
        return [leaf.kind for leaf in self.leaves if not leaf.is_map for _ in range(leaf.size)]

    def bounds_m(self, dtype) -> tuple[Array, Array]:
        """(lo, hi), each (K, 1, 1)."""
        lo, hi = zip(*[_bounds(k) for k in self.kinds_m()], strict=True)
        return (jnp.asarray(lo, dtype)[:, None, None], jnp.asarray(hi, dtype)[:, None, None])

    def bounds_g(self, dtype) -> tuple[Array, Array]:
        if self.n_globals == 0:
            return jnp.zeros((0,), dtype), jnp.zeros((0,), dtype)
        lo, hi = zip(*[_bounds(k) for k in self.kinds_g()], strict=True)
        return jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)

    def with_physical(self, theta_m: Array, theta_g: Array) -> tuple:
        """The model (scene, gbuffer) with the free leaves replaced by physical values."""
        flat, treedef = jax.tree_util.tree_flatten(self.model)
        flat = list(flat)
        for leaf in self.leaves:
            if leaf.is_map:
                value = jnp.moveaxis(theta_m[leaf.offset:leaf.offset + leaf.size], 0, -1)
            else:
                value = theta_g[leaf.offset:leaf.offset + leaf.size].reshape(leaf.shape)
            flat[leaf.index] = value
        return jax.tree_util.tree_unflatten(treedef, flat)

    def freeze_globals(self, theta_g: Array) -> _Problem:
        """The same problem with the globals fixed at ``theta_g`` (baked into the model): the
        maps-only problem that the inner, per-pixel solves of the joint fit work on."""
        maps_only = tuple(leaf for leaf in self.leaves if leaf.is_map)
        model = self.with_physical(jnp.zeros((self.n_channels, 1, 1), theta_g.dtype), theta_g)
        flat, treedef = jax.tree_util.tree_flatten(model)
        orig = jax.tree_util.tree_leaves(self.model)
        for leaf in maps_only:  # keep the map leaves' original values (they are replaced anyway)
            flat[leaf.index] = orig[leaf.index]
        dt = theta_g.dtype
        return _Problem(
            model=jax.tree_util.tree_unflatten(treedef, flat), visibility=self.visibility,
            targets=self.targets,
            target_energy=self.target_energy, valid=self.valid, prior_m=self.prior_m,
            prior_wm=self.prior_wm, prior_g=jnp.zeros((0,), dt), prior_wg=jnp.zeros((0,), dt),
            smooth_w=self.smooth_w, tv_eps=self.tv_eps, leaves=maps_only,
            n_channels=self.n_channels, n_globals=0, images=self.images,
            smooth_kind=self.smooth_kind, has_prior=self.has_prior,
            probes=(), probe_of=(), row_mask=())

    def residual(self, theta_m: Array, theta_g: Array) -> Array:
        """(R, H, W) masked residuals ``I(theta) - T``."""
        scene, gbuffer = self.with_physical(theta_m, theta_g)
        image = _planar(render_images(scene, gbuffer, self.images, self.visibility))
        return jnp.where(self.valid[None], image - self.targets, 0)


def _planar(images: Array) -> Array:
    """(n, H, W, 3) -> (3 n, H, W)."""
    n, h, w, c = images.shape
    return jnp.moveaxis(images, -1, 1).reshape(n * c, h, w)


# ------------------------------------------------------------------------------------------------
# checking the inputs
# ------------------------------------------------------------------------------------------------


def _per_leaf(value, n: int, name: str) -> list:
    if isinstance(value, (list, tuple)):
        if len(value) != n:
            raise ValueError(f"fit_maps: {name} must be a number or one entry per free field "
                             f"({n}), got {len(value)} entries")
        return list(value)
    return [value] * n


def _weight(value, name: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as e:
        raise TypeError(f"fit_maps: {name} must be a number, got {type(value).__name__}") from e
    if not np.isfinite(v) or v < 0:
        raise ValueError(f"fit_maps: {name} must be finite and >= 0, got {v}")
    return v


def _check_inputs(caller, scene, gbuffer, targets, images):
    """Validate the common inputs; returns (targets (n, H, W, 3), valid (H, W))."""
    if not isinstance(scene, dl.Scene):
        raise TypeError(f"{caller}: scene must be a difflight Scene, got {type(scene).__name__}")
    if not isinstance(gbuffer, dl.GBuffer):
        raise TypeError(
            f"{caller}: gbuffer must be a difflight GBuffer, got {type(gbuffer).__name__}")
    if images not in ("per_light", "combined"):
        raise ValueError(f"{caller}: images must be 'per_light' or 'combined', got {images!r}")
    if len(gbuffer.shape) != 2:
        raise ValueError(f"{caller}: gbuffer must have sample shape (H, W), got {gbuffer.shape}")
    h, w = gbuffer.shape
    n_images = sum(m.count for m in scene.lights) if images == "per_light" else 1
    if targets is None:
        return None, (jnp.ones((h, w), bool) if gbuffer.mask is None else gbuffer.mask)
    targets = jnp.asarray(targets)
    if images == "combined" and targets.ndim == 3:
        targets = targets[None]
    if targets.shape != (n_images, h, w, 3):
        raise ValueError(f"{caller}: targets must have shape {(n_images, h, w, 3)} "
                         f"(images={images!r}), got {tuple(targets.shape)}")
    if not jnp.issubdtype(targets.dtype, jnp.floating):
        raise TypeError(f"{caller}: targets must be floating point, got {targets.dtype}")
    valid = jnp.ones((h, w), bool) if gbuffer.mask is None else gbuffer.mask
    if not bool(jnp.all(jnp.where(valid[None, ..., None], jnp.isfinite(targets), True))):
        raise ValueError(f"{caller}: targets must be finite inside the G-buffer's mask")
    return targets, valid


def _check_visibility(caller: str, visibility, scene: dl.Scene, batch: tuple[int, ...]):
    """A user-given visibility for the maps fit, checked as :func:`difflight.check_visibility`
    checks it (a tuple with one ``(N_i, H, W)`` array or ``None`` per light module, bool or
    floating, finite, in [0, 1]), the error prefixed with ``caller``. Returns the entries as JAX
    arrays, or ``None`` when there are none (no shadows)."""
    if visibility is None:
        return None
    try:
        checked = dl.check_visibility(visibility, scene, batch)
    except (TypeError, ValueError) as err:
        raise type(err)(f"{caller}: {err}") from None
    return None if all(v is None for v in checked) else checked


# ------------------------------------------------------------------------------------------------
# the problem from the inputs
# ------------------------------------------------------------------------------------------------


def _build_problem(scene, gbuffer, targets, free, images, prior=None, prior_weight=0.0,
                   smoothness=0.0, smoothness_kind="l2", tv_eps=1e-2, visibility=None):
    """The static description and the initial values (tm0 (K, H, W), tg0 (G,)); ``visibility``
    as :func:`_check_visibility` returns it."""
    h, w = gbuffer.shape
    n_images = targets.shape[0]
    valid = jnp.ones((h, w), bool) if gbuffer.mask is None else gbuffer.mask
    indices = _select(free, scene, gbuffer)
    leaves, k, g = _layout(indices, scene, gbuffer, images)
    flat = jax.tree_util.tree_leaves((scene, gbuffer))
    dtype = jnp.result_type(*[flat[leaf.index] for leaf in leaves])
    targets = targets.astype(dtype)
    n_free = len(leaves)
    map_leaves = [leaf for leaf in leaves if leaf.is_map]

    # Initial values, moved strictly inside their bounds.
    tm0 = jnp.concatenate([
        _interior(leaf.kind, jnp.moveaxis(flat[leaf.index].astype(dtype), -1, 0))
        for leaf in map_leaves])
    tg0 = jnp.concatenate([
        _interior(leaf.kind, flat[leaf.index].astype(dtype).reshape(-1))
        for leaf in leaves if not leaf.is_map] or [jnp.zeros((0,), dtype)])

    # Prior.
    weights = [_weight(v, "prior_weight") for v in _per_leaf(prior_weight, n_free, "prior_weight")]
    if prior is not None and not isinstance(prior, (list, tuple)):
        raise TypeError("fit_maps: prior must be a tuple with one entry per free field, got "
                        f"{type(prior).__name__}")
    values = [None] * n_free if prior is None else _per_leaf(prior, n_free, "prior")
    prior_m = jnp.zeros((k, h, w), dtype)
    prior_wm = np.zeros(k)
    prior_g = jnp.zeros((g,), dtype)
    prior_wg = np.zeros(g)
    for leaf, value, wt in zip(leaves, values, weights, strict=True):
        if value is None or wt == 0:
            continue
        try:
            v = jnp.broadcast_to(jnp.asarray(value, dtype), leaf.shape)
        except ValueError as e:
            raise ValueError(f"fit_maps: prior for {leaf.name} must broadcast to {leaf.shape}, "
                             f"got shape {np.shape(value)}") from e
        sl = slice(leaf.offset, leaf.offset + leaf.size)
        if leaf.is_map:
            prior_m = prior_m.at[sl].set(jnp.moveaxis(v, -1, 0))
            prior_wm[sl] = wt
        else:
            prior_g = prior_g.at[sl].set(v.reshape(-1))
            prior_wg[sl] = wt
    has_prior = bool(prior_wm.any() or prior_wg.any())

    # Smoothness.
    s_weights = [_weight(v, "smoothness") for v in _per_leaf(smoothness, len(map_leaves),
                                                             "smoothness")]
    smooth_w = np.concatenate([[wt] * leaf.size
                               for leaf, wt in zip(map_leaves, s_weights, strict=True)])
    smooth_kind = smoothness_kind if smooth_w.any() else None

    probes, probe_of, image_mask = _global_probes(leaves, n_images, g)
    problem = _Problem(
        model=(scene, gbuffer), visibility=visibility, targets=_planar(targets),
        target_energy=jnp.sum(targets**2, axis=(0, 3)), valid=valid,
        prior_m=prior_m, prior_wm=jnp.asarray(prior_wm, dtype),
        prior_g=prior_g, prior_wg=jnp.asarray(prior_wg, dtype),
        smooth_w=jnp.asarray(smooth_w, dtype), tv_eps=jnp.asarray(tv_eps, dtype),
        leaves=leaves, n_channels=k, n_globals=g, images=images, smooth_kind=smooth_kind,
        has_prior=has_prior,
        probes=tuple(map(tuple, probes.tolist())), probe_of=tuple(probe_of.tolist()),
        row_mask=tuple(map(tuple, np.repeat(image_mask, 3, axis=1).tolist())),
    )
    return problem, tm0, tg0


def _compacted(model, targets, prior, shape, index, visibility=None):
    """(model, targets, prior, visibility) restricted to the pixels ``index`` (flat indices into
    ``shape``), as a sample shape (1, P): every leaf whose leading axes are ``shape`` is
    gathered, and each visibility (N_i, H, W) becomes (N_i, 1, P) (the same pixels)."""
    def take(x):
        if x is None or not hasattr(x, "shape") or tuple(np.shape(x)[:2]) != tuple(shape):
            return x
        x = jnp.asarray(x)
        return x.reshape((-1,) + x.shape[2:])[index][None]

    model = jax.tree_util.tree_map(take, model)
    targets = jnp.moveaxis(take(jnp.moveaxis(targets, 0, 2)), 2, 0)  # (n, 1, P, 3)
    if prior is not None and isinstance(prior, (list, tuple)):
        prior = type(prior)(take(v) if v is not None and np.ndim(v) >= 2 else v for v in prior)
    if visibility is not None:
        visibility = tuple(None if v is None else v.reshape(v.shape[0], -1)[:, index][:, None]
                           for v in visibility)
    return model, targets, prior, visibility
