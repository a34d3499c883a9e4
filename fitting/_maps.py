"""Per-pixel material maps: recover kd, ks and shininess maps (and, optionally, the lights).

The problem
-----------
A fixed view (one G-buffer, sample shape (H, W)) is shaded under several lighting conditions
(``images="per_light"``: one image per light of the scene, the way photometric stereo captures
data; ``images="combined"``: one image with all the lights). The free parameters are selected
with ``free=`` in the equinox ``tree_at`` idiom, e.g.
``free=lambda s: (s.material.kd, s.material.ks, s.material.shininess, s.lights[0].position)``
(``lambda s, g: (g.albedo, ...)`` reaches the G-buffer's albedo). Each selected leaf is either

* a **per-pixel map**: shape ``(H, W, c)``, the G-buffer's sample shape plus one channel axis
  (kd (H, W, 3), ks (H, W, 1), shininess (H, W, 1): K = 5 unknowns per pixel), or
* a **global**: anything else (a light position (N, 3), a scalar ks, ...): G unknowns in all.

The cost is (sums over the pixels p in the mask, images n and colour channels; no 1/2)::

    F = sum_{n,p,c} (I_npc(theta) - T_npc)^2                        data
      + sum_k w_k sum_p (theta_pk - theta0_pk)^2                    prior (optional)
      + sum_k s_k sum_{edges pq} (theta_pk - theta_qk)^2            L2 smoothness, or
      + 2 sum_k s_k sum_{edges pq} (sqrt(d_pqk^2 + eps^2) - eps)    TV (Charbonnier) smoothness

where the edges join 4-neighbours inside the mask and d_pqk = theta_pk - theta_qk, physical
values. Constraints, by field name as in the global fit: kd (and albedo) in (0, 1), ks, ka,
emissive and light colours >= 0, shininess >= 1, positions and directions free.

Structure: 5 JVPs give every pixel's block
------------------------------------------
With the lights known, pixel p's residuals depend on pixel p's unknowns only: the Jacobian is
block diagonal, one (3 n_images) x K block per pixel. All blocks come from **K forward-mode
JVPs**: the tangent "channel k of every map at every pixel at once" returns, at pixel p,
column k of pixel p's block (one ``jax.linearize``, then the K tangents). The full Jacobian,
(3 n P) x (K P), is never formed; stored are the K columns of all blocks, (K, 3 n, H, W), and
the (K, K, H, W) normal matrices. Everything per pixel is *planar* (pixels on the last axes) and
the K x K algebra is unrolled over K (``_maps_linalg``), so each scalar operation is one
vectorised operation over all pixels; without smoothness only the pixels inside the mask are
solved for (as a (1, P) G-buffer).

A global that belongs to light j of a ``per_light`` problem (its position) only changes image j,
so the comb trick works along the light axis too: one JVP per coordinate (3 for the positions of
8 lights), and light j's column is image j of that JVP. Other globals take one JVP each.

The solver: a thin Levenberg-Marquardt layer beside optimistix
----------------------------------------------------------------
``optx.LevenbergMarquardt`` has ONE scalar trust region (one damping, one accept/reject decision)
for the whole problem, and reaches the Jacobian only through a lineax operator. For 43,000
independent pixel problems that means every pixel moves with the step size of the worst one: one
badly-behaved highlight pixel rejects the step of all the others (measured with one decision for
all pixels on the joint problem, 32 x 32, lights 0.3 off: steps were rejected until the damping
reached 2e3, after which the cost fell by 0.2% in 25 iterations). The layer here keeps
optimistix's algorithm (Gauss-Newton with Marquardt-scaled Levenberg-Marquardt damping, Nielsen's
damping update, Cauchy-style termination on the step size, ``throw=True`` raising on
non-convergence) and vectorises the *globalisation*:

* **per pixel** (no smoothness): every pixel has its own damping, gain ratio and accept/reject
  decision; a converged pixel stops moving. Each iteration linearises at the candidate point, so
  an accepted pixel's next block is already there (a block depends on its own pixel only).
* **steps in physical coordinates** with a fraction-to-the-boundary rule (each pixel's step is
  scaled so that no value moves more than 90% of the way to its bound). Gauss-Newton steps in the
  sigmoid/softplus coordinates of the global fit stall pixels at a saturated kd = 1: the linear
  model in u is poor there (measured: 115 of 22,188 constrained pixels at 256 x 256, errors up to
  75x; none with physical steps).
* **initialisation by variable projection**: the image is affine in (Ke, Ka, Kd, Ks) and only the
  Ks term depends on the shininess, so for each value of a fine shininess grid (32 values,
  1.19 apart, one render each) every pixel's coefficients are an exact linear least-squares
  solve; the best candidate per pixel, refined at the parabola vertices of the two lowest local
  minima, starts the iterations. The per-pixel problems are multimodal (narrow specular lobes):
  with a coarse grid (7 values, factor 2) 2 of 161 constrained pixels at 32 x 32 x 4 ended in
  spurious minima (costs 1e-7 to 1e-6 where the truth has 0), and 1 of 22,188 at 256 x 256 x 8
  (ks = 53 instead of 0.7); with the fine grid and the vertices none did.
* **globals by variable projection** (``_outer_iterate``): a Gauss-Newton step of the globals on
  the reduced (Schur-complement) system, formed from the *projected* global columns
  ``E_p = J_g,p - J_m,p A_p^-1 C_p`` (``S = sum E_p^T E_p``; the textbook ``B - C^T A^-1 C``
  cancels catastrophically in float32, where it made the light positions converge linearly), the
  maps warm-started by their linear response, then re-solved per pixel (after the per-pixel
  search again when the globals moved by more than 0.1%), and the globals accepted on the cost F
  of the pixels the data constrain. Convergence is quadratic in float64 (light positions to 1e-14
  from 0.3 units off in 12 steps at 32 x 32).
* **smoothness** couples neighbours and breaks the block structure. Its normal-matrix part
  ``D^T Omega D`` (D the forward differences, Omega the edge weights) is applied matrix-free and
  the damped system is solved with ``lineax.CG``, preconditioned by the exact inverse of its
  block-arrow part (the pixel blocks with the smoothness diagonal added, globals by Schur
  complement): block-Jacobi. Accept/reject is then one decision on F (monotone), after a first
  solve without smoothness. TV uses iteratively reweighted least squares (the Charbonnier term
  majorised by ``omega d^2``, ``omega = s / sqrt(d0^2 + eps^2)``): it converges slowly (hundreds
  of iterations at 32 x 32); L2 converges in tens.
* **termination** waits only for the pixels the data constrain at the current iterate (or that
  a prior / smoothness makes well posed): an unconstrained pixel crawls along its flat valley
  for ever and would hold every solve to ``max_steps``.

What the data constrain
-----------------------
Each pixel's Jacobian ``J_rel`` with respect to relative changes of its physical parameters (the
fitted blocks times ``max(|theta_pk|, 0.01)``; the globals held at their fitted values):
``sigma_min`` is its smallest singular value (inverse iteration on the 5 x 5 Gram matrix): the
smallest change, in radiance summed over all images, that a 100% change of any combination of
the pixel's parameters produces. ``condition`` is ``sigma_max / sigma_min``; ``lit_images`` the
number of images whose part of ``J_rel`` exceeds ``constrained_tol``. A pixel is ``constrained``
when ``sigma_min > constrained_tol`` and it is lit in at least 4 images (with shininess free): a
pixel lit in 3 has a square system for the 3 unknowns the colour channels share and can have
several exact solutions, which no local measure sees. A pixel no light reaches has ``J_rel = 0``
exactly, ``sigma_min = 0``; without smoothness or prior its values stay as given, with the L2
smoothness they become the mean of their neighbours (the discrete harmonic interpolation of the
lit surroundings), with a prior they become the prior.
"""

from __future__ import annotations

import dataclasses
import inspect
from collections.abc import Callable, Sequence
from typing import Any, Literal, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

import difflight as dl

from ._maps_linalg import (
    arrow_apply,
    arrow_factor,
    block_dot,
    block_gram,
    block_tdot,
    cholesky,
    cholesky_solve,
    extreme_eigenvalues,
    max0,
    min0,
    pcg,
    spd_matvec,
    sum0,
)

__all__ = ["fit_maps", "MapsResult", "MapsRESULTS", "map_conditioning", "MapConditioning",
           "render_images"]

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


def _limit_step(theta: Array, step: Array, lo: Array, hi: Array) -> Array:
    """Fraction-to-the-boundary rule: scale the step of each pixel (leading axis = channels) by
    one factor in (0, 1], so that no coordinate moves more than 90% of the way to its bound. The
    iterates stay strictly feasible and each pixel's step keeps its direction (so its predicted
    decrease stays positive). ``lo``/``hi`` broadcast against ``theta``."""
    room = jnp.where(step > 0, hi - theta, theta - lo)  # distance to the bound ahead
    need = jnp.abs(step)
    ratio = jnp.where(need > _TO_BOUNDARY * room,
                      _TO_BOUNDARY * room / jnp.where(need > 0, need, 1), 1)
    return step * min0(ratio)[None] if step.ndim > 1 else step * jnp.min(ratio, initial=1.0)


_TO_BOUNDARY = 0.9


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


def _path_name(path) -> str:
    out = []
    for key in path:
        if isinstance(key, jax.tree_util.SequenceKey):
            out.append(f"[{key.idx}]" if out else ("scene", "gbuffer")[key.idx])
        elif isinstance(key, jax.tree_util.GetAttrKey):
            out.append("." + key.name)
        else:
            out.append(f"[{key!r}]")
    return "".join(out)


def _select(free: Callable, scene: dl.Scene, gbuffer: dl.GBuffer) -> list[int]:
    """Indices (into the flattened (scene, gbuffer)) of the leaves that ``free`` picks."""
    if not callable(free):
        raise TypeError(f"fit_maps: free must be a callable such as "
                        f"`lambda s: (s.material.kd, s.material.ks)`, got {type(free).__name__}")
    leaves, treedef = jax.tree_util.tree_flatten((scene, gbuffer))
    sentinels = [_Sentinel(i) for i in range(len(leaves))]
    s_scene, s_gbuffer = jax.tree_util.tree_unflatten(treedef, sentinels)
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
    picked = jax.tree_util.tree_leaves(picked, is_leaf=lambda x: x is None)
    if not picked:
        raise ValueError("fit_maps: free selects nothing")
    out = []
    for p in picked:
        if not isinstance(p, _Sentinel):
            raise TypeError(
                "fit_maps: free must return array fields of the scene (or of the G-buffer when it "
                f"takes two arguments), got {type(p).__name__}; a field that is None (e.g. "
                "material.kd when the G-buffer holds the albedo) cannot be freed")
        if p.i in out:
            raise ValueError("fit_maps: free selects the same field twice")
        out.append(p.i)
    return out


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
        name = _path_name(path)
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
    scene: dl.Scene, gbuffer: dl.GBuffer, images: Literal["per_light", "combined"] = "per_light"
) -> Float[Array, "n *b 3"]:
    """The images the maps fit compares with its targets.

    ``images="per_light"``: one image per light of the scene (the lights of all modules in order),
    each shaded with that light alone plus the light-independent terms (emissive, global
    ambient): shape ``(N_lights, *b, 3)``. ``images="combined"``: ``shade(scene, gbuffer)[None]``.
    """
    if images == "combined":
        return dl.shade(scene, gbuffer)[None]
    out = []
    for module in scene.lights:

        def one(light):
            light = jax.tree_util.tree_map(lambda x: x[None], light)
            return dl.shade(eqx.tree_at(lambda s: s.lights, scene, (light,)), gbuffer)

        out.append(jax.vmap(one)(module))
    return jnp.concatenate(out)


class _Problem(eqx.Module):
    """Everything the jitted solver needs. Residuals are *planar*: (R, H, W) with R = 3 n_images
    (row 3 i + c is colour channel c of image i), so every per-pixel reduction is over leading
    axes and the pixels stay the fast, vectorised ones."""

    model: tuple  # (scene, gbuffer)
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
            model=jax.tree_util.tree_unflatten(treedef, flat), targets=self.targets,
            target_energy=self.target_energy, valid=self.valid, prior_m=self.prior_m,
            prior_wm=self.prior_wm, prior_g=jnp.zeros((0,), dt), prior_wg=jnp.zeros((0,), dt),
            smooth_w=self.smooth_w, tv_eps=self.tv_eps, leaves=maps_only,
            n_channels=self.n_channels, n_globals=0, images=self.images,
            smooth_kind=self.smooth_kind, has_prior=self.has_prior,
            probes=(), probe_of=(), row_mask=())

    def residual(self, theta_m: Array, theta_g: Array) -> Array:
        """(R, H, W) masked residuals ``I(theta) - T``."""
        scene, gbuffer = self.with_physical(theta_m, theta_g)
        image = _planar(render_images(scene, gbuffer, self.images))
        return jnp.where(self.valid[None], image - self.targets, 0)


def _planar(images: Array) -> Array:
    """(n, H, W, 3) -> (3 n, H, W)."""
    n, h, w, c = images.shape
    return jnp.moveaxis(images, -1, 1).reshape(n * c, h, w)


# ------------------------------------------------------------------------------------------------
# Jacobians
# ------------------------------------------------------------------------------------------------


def _comb(k: int, shape: tuple[int, ...], dtype, scale: Array | None = None) -> Array:
    """(K, K, *shape): tangent k is 1 (or ``scale[k]``) in channel k at every pixel."""
    eye = jnp.eye(k, dtype=dtype).reshape((k, k) + (1,) * len(shape))
    t = jnp.broadcast_to(eye, (k, k) + shape)
    return t if scale is None else t * scale[None]


def _push(lin: Callable, tangents: Array) -> Array:
    """``stack([lin(t) for t in tangents])``: one JVP per tangent, unrolled. (``vmap(lin)``
    computes the same thing; on the CPU backend it is about 5x slower here, measured at
    256 x 256 x 8 images, because the batched transposes of the planar layout do not fuse.)"""
    return jnp.stack([lin(t) for t in tangents])


def _linearize(problem: _Problem, tm: Array, tg: Array):
    """Residuals (R, H, W), map Jacobian columns (K, R, H, W), global probes (Q, R, H, W)."""
    k = problem.n_channels
    r, lin = jax.linearize(lambda x: problem.residual(x, tg), tm)
    jm = _push(lin, _comb(k, tm.shape[1:], tm.dtype))
    if problem.n_globals == 0:
        return r, jm, None
    _, lin_g = jax.linearize(lambda y: problem.residual(tm, y), tg)
    probes = jnp.asarray(np.array(problem.probes), tg.dtype)
    if len(problem.probes) <= 16:
        jp = _push(lin_g, probes)
    else:  # many shared globals: a compiled loop, 8 JVPs at a time
        jp = jax.lax.map(lin_g, probes, batch_size=8)
    return r, jm, jp


class _GlobalBlocks(NamedTuple):
    c: Array  # (K, G, H, W)
    b: Array  # (G, G)
    grad: Array  # (G,)


def _global_blocks(problem: _Problem, jm: Array, jp: Array, r: Array) -> _GlobalBlocks:
    """C_p = J_m,p^T J_g,p (K, G, H, W), B = J_g^T J_g (G, G), J_g^T r (G,).

    Column j of J_g is probe ``probe_of[j]`` on the residual rows ``row_mask[j]`` (static), so
    C is a sum over those rows only: 3 rows for a light's own coordinate, all rows for a shared
    global. Nothing of size G x R x P is formed.
    """
    mask = np.array(problem.row_mask, bool)
    probe_of = problem.probe_of
    cols = []
    for j, q in enumerate(probe_of):
        rows = np.flatnonzero(mask[j])
        acc = jm[:, rows[0]] * jp[q, rows[0]][None]
        for i in rows[1:]:
            acc = acc + jm[:, i] * jp[q, i][None]
        cols.append(acc)
    c = jnp.stack(cols, axis=1)
    maskf = jnp.asarray(mask, jp.dtype)
    idx = jnp.asarray(np.array(probe_of, int))
    b_q = jnp.einsum("qrhw,prhw->qpr", jp, jp)
    b = jnp.sum(b_q[idx][:, idx] * maskf[:, None, :] * maskf[None, :, :], axis=-1)
    g_q = jnp.einsum("qrhw,rhw->qr", jp, r)
    grad = jnp.sum(g_q[idx] * maskf, axis=-1)
    return _GlobalBlocks(c, b, grad)


def _global_apply(problem: _Problem, jp: Array, dg: Array) -> Array:
    """J_g dg as planar residuals (R, H, W)."""
    mask = jnp.asarray(np.array(problem.row_mask), jp.dtype)
    idx = jnp.asarray(np.array(problem.probe_of, int))
    coef = jnp.zeros((jp.shape[0], mask.shape[1]), jp.dtype).at[idx].add(mask * dg[:, None])
    return sum0(jp * coef[:, :, None, None])


# ------------------------------------------------------------------------------------------------
# smoothness: forward differences between valid 4-neighbours
# ------------------------------------------------------------------------------------------------


def _diff(v: Array) -> tuple[Array, Array]:
    return v[..., :, 1:] - v[..., :, :-1], v[..., 1:, :] - v[..., :-1, :]


def _pads(x: Array):
    nb = x.ndim - 2
    padw = lambda lo, hi: [(0, 0)] * nb + [(0, 0), (lo, hi)]  # noqa: E731
    padh = lambda lo, hi: [(0, 0)] * nb + [(lo, hi), (0, 0)]  # noqa: E731
    return padw, padh


def _diff_t(ex: Array, ey: Array) -> Array:
    """Adjoint of :func:`_diff`."""
    padw, padh = _pads(ex)
    return (jnp.pad(ex, padw(1, 0)) - jnp.pad(ex, padw(0, 1))
            + jnp.pad(ey, padh(1, 0)) - jnp.pad(ey, padh(0, 1)))


def _degree(ox: Array, oy: Array) -> Array:
    """Sum of the weights of the edges at each pixel (the diagonal of D^T Omega D)."""
    padw, padh = _pads(ox)
    return (jnp.pad(ox, padw(1, 0)) + jnp.pad(ox, padw(0, 1))
            + jnp.pad(oy, padh(1, 0)) + jnp.pad(oy, padh(0, 1)))


def _edge_masks(valid: Array) -> tuple[Array, Array]:
    return valid[:, 1:] & valid[:, :-1], valid[1:, :] & valid[:-1, :]


def _smooth_cost_and_weights(problem: _Problem, theta: Array):
    """(cost S(theta) (scalar), edge weights (omega_x, omega_y) of the quadratic model)."""
    vx, vy = _edge_masks(problem.valid)
    dx, dy = _diff(theta)
    w = problem.smooth_w[:, None, None]
    if problem.smooth_kind == "l2":
        ox, oy = w * vx, w * vy
        cost = jnp.sum(ox * dx**2) + jnp.sum(oy * dy**2)
        return cost, (ox, oy)
    eps = problem.tv_eps
    rx, ry = jnp.sqrt(dx**2 + eps**2), jnp.sqrt(dy**2 + eps**2)
    cost = 2 * (jnp.sum(w * vx * (rx - eps)) + jnp.sum(w * vy * (ry - eps)))
    return cost, (w * vx / rx, w * vy / ry)


def _smooth_cost(problem: _Problem, theta: Array) -> Array:
    if problem.smooth_kind is None:
        return jnp.zeros((), theta.dtype)
    return _smooth_cost_and_weights(problem, theta)[0]


# ------------------------------------------------------------------------------------------------
# one Levenberg-Marquardt iteration
# ------------------------------------------------------------------------------------------------


class _State(NamedTuple):
    tm: Array  # (K, H, W) accepted maps, physical values, strictly inside their bounds
    tg: Array  # (G,) accepted globals
    r: Array  # (R, H, W) residuals at (tm, tg)
    jm: Array  # (K, R, H, W) d r / d theta_m at (tm, tg)
    jp: Array | None  # (Q, R, H, W) global probes
    cost: Array  # (H, W) per-pixel data + prior cost
    cost_total: Array  # () F
    lam: Array  # (H, W) damping (equal everywhere for coupled problems)
    nu: Array  # (H, W)
    tm_c: Array  # the proposed candidate, evaluated at the top of the next iteration
    tg_c: Array
    pred_p: Array  # (H, W) predicted decrease of the per-pixel cost for the candidate
    pred: Array  # () predicted decrease of F
    done: Array  # (H, W) bool: pixel converged (or not in the mask)
    counts: Array  # (H, W) bool: pixel must converge for the solve to stop (see _iterate)
    stalled: Array  # (H, W) bool: stopped by the damping cap while its step was not small
    failed: Array  # () bool: the linear solve of the coupled step failed (see _solve_step)
    finished: Array  # () bool
    step: Array  # () int: evaluations so far (the first is the initial point)


class _Options(NamedTuple):
    """Numbers are arrays (no recompilation when they change); ``cg_max_steps`` is static."""

    rtol: Array
    atol: Array
    max_steps: Array
    cg_max_steps: int
    cg_rtol: Array
    lam0: Array
    grid: Array | None  # shininess values tried by the initialisation
    constrained_tol: Array
    inner_steps: Array  # joint fit: maps iterations per global step


_LAM_MIN, _LAM_MAX = 1e-12, 1e12


def _pixel_cost(problem: _Problem, r: Array, theta: Array) -> Array:
    cost = sum0(r**2)
    if problem.has_prior:
        cost = cost + sum0(problem.prior_wm[:, None, None] * (theta - problem.prior_m) ** 2)
    return cost


def _global_prior_cost(problem: _Problem, theta_g: Array) -> Array:
    if not problem.has_prior or problem.n_globals == 0:
        return jnp.zeros((), theta_g.dtype)
    return jnp.sum(problem.prior_wg * (theta_g - problem.prior_g) ** 2)


def _total_cost(problem: _Problem, cost_p: Array, theta_m: Array, theta_g: Array) -> Array:
    return (jnp.sum(jnp.where(problem.valid, cost_p, 0)) + _smooth_cost(problem, theta_m)
            + _global_prior_cost(problem, theta_g))


def _init_state(problem: _Problem, tm: Array, tg: Array, opts: _Options,
                lam: Array | None = None) -> _State:
    """The state before the first evaluation: the initial point is the pending candidate."""
    k, r_rows = problem.n_channels, problem.targets.shape[0]
    shape, dt = tm.shape[1:], tm.dtype
    q = len(problem.probes)
    inf = jnp.full(shape, jnp.inf, dt)
    return _State(
        tm=tm, tg=tg, r=jnp.zeros((r_rows,) + shape, dt), jm=jnp.zeros((k, r_rows) + shape, dt),
        jp=jnp.zeros((q, r_rows) + shape, dt) if problem.n_globals else None,
        cost=inf, cost_total=jnp.asarray(jnp.inf, dt),
        lam=jnp.full(shape, opts.lam0, dt) if lam is None else lam, nu=jnp.full(shape, 2.0, dt),
        tm_c=tm, tg_c=tg, pred_p=inf, pred=jnp.asarray(jnp.inf, dt),
        done=~problem.valid, counts=problem.valid, stalled=jnp.zeros(shape, bool),
        failed=jnp.array(False), finished=jnp.array(False), step=jnp.array(0),
    )


def _data_blocks(problem: _Problem, st) -> tuple[Array, Array, Array]:
    """Per-pixel ``A_p = J_p^T J_p`` (K, K, H, W), gradient ``J_p^T r_p`` (K, H, W) and the
    separable diagonal the prior adds (K, H, W), with the prior's gradient included."""
    a = block_gram(st.jm, st.jm)
    grad = block_tdot(st.jm, st.r)
    diag_extra = jnp.zeros_like(grad)  # separable part added to the blocks' diagonal (prior)
    if problem.has_prior:
        wp = problem.prior_wm[:, None, None]
        diag_extra = diag_extra + wp
        grad = grad + wp * (st.tm - problem.prior_m)
    return a, grad, diag_extra


def _marquardt_scale(problem: _Problem, d_scale: Array) -> Array:
    """``D^-1/2`` of the Marquardt scaling ``D = d_scale`` (K, H, W), each channel's entries
    floored at ``eps`` times that channel's largest one in the mask."""
    dt = d_scale.dtype
    tau = jnp.finfo(dt).eps * jnp.maximum(
        jnp.max(jnp.where(problem.valid, d_scale, 0), axis=(1, 2)), jnp.finfo(dt).tiny)
    return jax.lax.rsqrt(jnp.maximum(d_scale, tau[:, None, None]))


def _solve_step(problem: _Problem, st: _State, opts: _Options, lam_g: Array | None = None):
    """The damped Gauss-Newton step (dm (K, H, W), dg (G,)) and its predicted cost decrease.

    Returns ``(dm, dg, pred_p (H, W), pred (), gram (K, K, H, W), solve_failed ())``;
    ``solve_failed`` (coupled problems only) says that the step is not finite or that the CG
    solve broke down before its first step, so that the step carries no information.

    Normal equations ``(M + lam D) d = -grad`` with Marquardt scaling ``D = diag(M)``, solved in
    the scaled variables ``x = D^(1/2) d``: ``(D^-1/2 M D^-1/2 + lam I) x = -D^-1/2 grad``. The
    step is then cut by the fraction-to-the-boundary rule and the predicted decrease is that of
    the cut step. ``lam_g`` is the damping of the global block (globals only).
    """
    k, g = problem.n_channels, problem.n_globals
    dt = st.tm.dtype
    eps = jnp.finfo(dt).eps
    theta = st.tm
    a, grad, diag_extra = _data_blocks(problem, st)
    smooth = problem.smooth_kind is not None
    if smooth:
        _, (ox, oy) = _smooth_cost_and_weights(problem, theta)
        dx, dy = _diff(theta)
        grad = grad + _diff_t(ox * dx, oy * dy)
        diag_smooth = _degree(ox, oy)
    else:
        diag_smooth = jnp.zeros_like(grad)
    diag_a = jnp.stack([a[i, i] for i in range(k)]) + diag_extra
    s = _marquardt_scale(problem, diag_a + diag_smooth)
    eye = jnp.eye(k, dtype=dt)[:, :, None, None]
    a_hat = (s[:, None] * s[None, :]) * a + eye * (diag_extra * s**2 + st.lam)[None]
    rhs_m = -s * grad

    if g:
        blocks = _global_blocks(problem, st.jm, st.jp, st.r)
        bmat, grad_g = blocks.b, blocks.grad
        if problem.has_prior:
            bmat = bmat + jnp.diag(problem.prior_wg)
            grad_g = grad_g + problem.prior_wg * (st.tg - problem.prior_g)
        dg_scale = jnp.diagonal(bmat)
        tau_g = eps * jnp.maximum(jnp.max(dg_scale), jnp.finfo(dt).tiny)
        s_g = jax.lax.rsqrt(jnp.maximum(dg_scale, tau_g))
        c_hat = s[:, None] * blocks.c * s_g[None, :, None, None]
        b_hat = s_g[:, None] * bmat * s_g[None, :] + lam_g * jnp.eye(g, dtype=dt)
        rhs_g = -s_g * grad_g
    else:
        c_hat = b_hat = rhs_g = None

    # The block-arrow part (blocks + smoothness diagonal): the exact solver without smoothness,
    # the (block-Jacobi + Schur) preconditioner with it.
    arrow = arrow_factor(a_hat + eye * (diag_smooth * s**2)[None], c_hat, b_hat)
    if not smooth:
        xm, xg = arrow_apply(arrow, rhs_m, rhs_g)
        solve_failed = jnp.array(False)  # per pixel: a non-finite step is rejected per pixel
    else:
        def matvec(x):
            xm_, xg_ = x if g else (x, None)
            ex, ey = _diff(s * xm_)
            ym = spd_matvec(a_hat, xm_) + s * _diff_t(ox * ex, oy * ey)
            if not g:
                return ym
            ym = ym + jnp.tensordot(xg_, c_hat, axes=((0,), (1,)))
            yg = jnp.tensordot(c_hat, xm_, axes=((0, 2, 3), (0, 1, 2))) + b_hat @ xg_
            return ym, yg

        def precond(x):
            return arrow_apply(arrow, *x) if g else arrow_apply(arrow, x, None)[0]

        rhs = (rhs_m, rhs_g) if g else rhs_m
        # Our own PCG, not lineax.CG: lineax's breakdown test scales with the number of
        # unknowns and fires on this well-posed system in float32 from about 64 x 64 on (see
        # _maps_linalg.pcg). A breakdown before the first step (non-finite inputs) leaves the
        # step 0: the solve has failed, and the caller must not read the zero step as converged.
        sol = pcg(matvec, precond, rhs, rtol=opts.cg_rtol, max_steps=opts.cg_max_steps)
        xm, xg = sol.x if g else (sol.x, None)
        solve_failed = sol.breakdown & (sol.steps <= 1)

    lo, hi = problem.bounds_m(dt)
    dm = _limit_step(theta, s * xm, lo, hi)
    if problem.separable:
        dm = jnp.where(st.done[None], 0, dm)
    if g:
        lo_g, hi_g = problem.bounds_g(dt)
        dg = _limit_step(st.tg, s_g * xg, lo_g, hi_g)
    else:
        dg = jnp.zeros((0,), dt)

    # Predicted decrease of the model of F, per pixel (data + prior) and in total.
    jd = block_dot(st.jm, dm)
    if g:
        jd = jd + _global_apply(problem, st.jp, dg)
    pred_p = -sum0((2 * st.r + jd) * jd)
    if problem.has_prior:
        pred_p = pred_p - sum0(problem.prior_wm[:, None, None]
                               * (2 * (theta - problem.prior_m) + dm) * dm)
    pred_p = jnp.where(problem.valid, pred_p, 0)
    pred = jnp.sum(pred_p)
    if smooth:
        ex, ey = _diff(dm)
        pred = pred - jnp.sum(ox * (2 * dx + ex) * ex) - jnp.sum(oy * (2 * dy + ey) * ey)
    if g and problem.has_prior:
        pred = pred - jnp.sum(problem.prior_wg * (2 * (st.tg - problem.prior_g) + dg) * dg)
    solve_failed = solve_failed | ~jnp.all(jnp.isfinite(dm)) | ~jnp.all(jnp.isfinite(dg))
    if problem.separable:
        solve_failed = jnp.array(False)
    return dm, dg, pred_p, pred, a, solve_failed


def _reduced_step(problem: _Problem, st: _State, w: Array, lam_g: Array, opts: _Options):
    """The joint Gauss-Newton step of the globals by variable projection, for block-diagonal
    maps (no smoothness): returns (dm, dg, pred) like :func:`_solve_step`.

    The reduced (Schur) system ``S dg = -g_red`` is formed from the *projected* global columns
    ``E_p = J_g,p - J_m,p A_p^-1 C_p`` (each pixel's part of the global columns that its own
    parameters cannot explain): ``S = sum_p E_p^T E_p`` and ``g_red = sum_p E_p^T r~_p`` with
    ``r~_p = r_p - J_m,p A_p^-1 J_m,p^T r_p``. Algebraically this is ``B - C^T A^-1 C``, but the
    subtraction of two large sums loses the small difference in float32 (the light positions
    then converge linearly, by a factor of about 2 per step, measured at 128 x 128); the
    projected form has only per-pixel cancellation, like QR against the normal equations.
    ``w`` selects the pixels that drive the globals; ``A_p`` carries a tiny damping
    ``10 sqrt(eps)`` (Marquardt-scaled) so that rank-deficient pixels stay solvable.
    """
    k, g = problem.n_channels, problem.n_globals
    dt = st.tm.dtype
    eps = jnp.finfo(dt).eps
    theta = st.tm
    a, grad, diag_extra = _data_blocks(problem, st)
    s = _marquardt_scale(problem, jnp.stack([a[i, i] for i in range(k)]) + diag_extra)
    eye = jnp.eye(k, dtype=dt)[:, :, None, None]
    lam_p = 10 * jnp.sqrt(eps)
    factor = cholesky((s[:, None] * s[None, :]) * a + eye * (diag_extra * s**2 + lam_p)[None])
    blocks = _global_blocks(problem, st.jm, st.jp, st.r)
    ainv_c = s[:, None] * cholesky_solve(factor, s[:, None] * blocks.c)  # (K, G, H, W)
    ainv_g = s * cholesky_solve(factor, s * grad)  # (K, H, W)
    mask = np.array(problem.row_mask, bool)
    wf = w.astype(dt)
    cols = []
    for j, q in enumerate(problem.probe_of):
        e = jnp.where(jnp.asarray(mask[j])[:, None, None], st.jp[q], 0) - block_dot(
            st.jm, ainv_c[:, j])
        cols.append(e * wf)
    e = jnp.stack(cols)  # (G, R, H, W): projected global columns
    r_proj = (st.r - block_dot(st.jm, ainv_g)) * wf
    e2 = e.reshape(g, -1)
    smat = e2 @ e2.T
    g_red = e2 @ r_proj.reshape(-1)
    if problem.has_prior:
        smat = smat + jnp.diag(problem.prior_wg)
        g_red = g_red + problem.prior_wg * (st.tg - problem.prior_g)
    dg_scale = jnp.maximum(jnp.diagonal(smat), eps * jnp.maximum(jnp.max(jnp.diagonal(smat)),
                                                                   jnp.finfo(dt).tiny))
    s_g = jax.lax.rsqrt(dg_scale)
    m_hat = s_g[:, None] * smat * s_g[None, :] + lam_g * jnp.eye(g, dtype=dt)
    dg = -s_g * jax.scipy.linalg.cho_solve((jnp.linalg.cholesky(m_hat), True), s_g * g_red)
    lo_g, hi_g = problem.bounds_g(dt)
    dg = _limit_step(st.tg, dg, lo_g, hi_g)
    dm = -(ainv_g + jnp.tensordot(dg, ainv_c, axes=((0,), (1,))))  # the maps' response
    lo, hi = problem.bounds_m(dt)
    dm = _limit_step(theta, dm, lo, hi)
    jd = block_dot(st.jm, dm) + _global_apply(problem, st.jp, dg)
    pred_p = -sum0((2 * st.r + jd) * jd)
    if problem.has_prior:
        pred_p = pred_p - sum0(problem.prior_wm[:, None, None]
                               * (2 * (theta - problem.prior_m) + dm) * dm)
    pred = jnp.sum(jnp.where(w, pred_p, 0))
    if problem.has_prior:
        pred = pred - jnp.sum(problem.prior_wg * (2 * (st.tg - problem.prior_g) + dg) * dg)
    return dm, dg, pred


def _nielsen(lam, nu, accept, rho):
    """Nielsen's damping update: shrink by max(1/3, 1 - (2 rho - 1)^3) on success, else grow."""
    shrink = jnp.maximum(1 / 3, 1 - (2 * rho - 1) ** 3)
    lam = jnp.where(accept, lam * shrink, lam * nu)
    nu = jnp.where(accept, 2.0, 2 * nu)
    lam_min = jnp.maximum(_LAM_MIN, 10 * jnp.finfo(lam.dtype).eps)
    return jnp.clip(lam, lam_min, _LAM_MAX), jnp.minimum(nu, 2.0**30)


def _iterate(problem: _Problem, st: _State, opts: _Options) -> _State:
    """One iteration of the maps solver (no globals; see :func:`_outer_iterate` for those).

    Evaluate the pending candidate (residuals and Jacobian, in one linearisation), accept or
    reject it (per pixel when the pixels are independent, as a whole when smoothness couples
    them), update the damping, and propose the next step. The first call evaluates the initial
    point and accepts it."""
    first = st.step == 0
    r_c, jm_c, _ = _linearize(problem, st.tm_c, st.tg_c)
    cost_c = _pixel_cost(problem, r_c, st.tm_c)

    if problem.separable:
        actual = st.cost - cost_c
        ok = st.pred_p > 0
        rho = jnp.where(ok, actual / jnp.where(ok, st.pred_p, 1), 0)
        accept = first | (ok & (rho > 0) & ~st.done)
        lam, nu = _nielsen(st.lam, st.nu, accept, rho)
        keep = first | st.done
        lam, nu = jnp.where(keep, st.lam, lam), jnp.where(keep, st.nu, nu)
        tm = jnp.where(accept[None], st.tm_c, st.tm)
        r = jnp.where(accept[None], r_c, st.r)
        jm = jnp.where(accept[None, None], jm_c, st.jm)
        cost = jnp.where(accept, cost_c, st.cost)
        cost_total = jnp.sum(jnp.where(problem.valid, cost, 0))
    else:
        total_c = _total_cost(problem, cost_c, st.tm_c, st.tg_c)
        actual = st.cost_total - total_c
        ok = st.pred > 0
        rho = jnp.where(ok, actual / jnp.where(ok, st.pred, 1), 0)
        accept = first | (ok & (rho > 0) & jnp.isfinite(total_c))
        lam, nu = _nielsen(st.lam, st.nu, accept, rho)
        lam, nu = jnp.where(first, st.lam, lam), jnp.where(first, st.nu, nu)
        sel = lambda new, old: jnp.where(accept, new, old)  # noqa: E731
        tm, r, jm = sel(st.tm_c, st.tm), sel(r_c, st.r), sel(jm_c, st.jm)
        cost = sel(cost_c, st.cost)
        cost_total = sel(total_c, st.cost_total)
    st = st._replace(tm=tm, r=r, jm=jm, cost=cost, cost_total=cost_total, lam=lam, nu=nu)

    dm, _, pred_p, pred, gram, solve_failed = _solve_step(problem, st, opts)
    # Converged: the proposed step is small in every channel (Cauchy-style, as optimistix), or
    # nothing is left that float arithmetic can resolve (predicted decrease below 4 eps of the
    # cost).
    eps = jnp.finfo(tm.dtype).eps
    small = ((max0(jnp.abs(dm) - opts.rtol * jnp.abs(tm)) <= opts.atol)
             | ((pred_p >= 0) & (pred_p <= 4 * eps * cost)) | ~problem.valid)
    # Which pixels must converge before the solve stops: those that are well posed now, i.e.
    # sigma_min of J_rel (with the prior's and, diagonally, the smoothness's contributions)
    # >= constrained_tol. An unconstrained pixel can crawl for ever along its flat valley.
    scale = jnp.maximum(jnp.abs(tm), 1e-2)
    reg = jnp.zeros_like(tm)
    if problem.has_prior:
        reg = reg + problem.prior_wm[:, None, None]
    if problem.smooth_kind is not None:
        vx, vy = _edge_masks(problem.valid)
        reg = reg + problem.smooth_w[:, None, None] * _degree(vx.astype(tm.dtype),
                                                             vy.astype(tm.dtype))[None]
    eye = jnp.eye(problem.n_channels, dtype=tm.dtype)[:, :, None, None]
    well_posed = gram * scale[:, None] * scale[None, :] + eye * (reg * scale**2)[None]
    ev_min, _ = extreme_eigenvalues(well_posed, iters=8)
    counts = problem.valid & (ev_min >= opts.constrained_tol**2)
    # A pixel (or, coupled, the whole problem) whose damping reached its cap without a small
    # step has *stalled*: no step was accepted however short, e.g. because every step was
    # non-finite. That ends its iterations, but it has not converged (MapsRESULTS.stalled).
    if problem.separable:
        # Done pixels are frozen (their next steps are 0); unconstrained pixels keep iterating
        # while the loop runs, but do not hold it up.
        capped = ~st.done & (lam >= _LAM_MAX) & ~small
        done = st.done | small | capped
        stalled = st.stalled | capped
        failed = st.failed
        finished = jnp.all(done | ~counts)
    else:
        no_gain = (pred >= 0) & (pred <= 4 * eps * cost_total)
        converged = jnp.all(small | ~counts) | no_gain
        capped = (lam.reshape(-1)[0] >= _LAM_MAX) & ~converged
        done = small | no_gain
        stalled = capped & ~small
        failed = solve_failed  # stop at once: more damping does not mend a non-finite solve
        finished = converged | capped | failed
    return st._replace(tm_c=tm + dm, pred_p=pred_p, pred=pred, done=done, counts=counts,
                       stalled=stalled, failed=failed, finished=finished, step=st.step + 1)


def _run_maps(problem: _Problem, tm0: Array, lam0: Array | None, max_steps: Array,
              opts: _Options) -> _State:
    """The maps solver (no globals) from ``tm0``, for at most ``max_steps`` steps."""
    st = _init_state(problem, tm0, jnp.zeros((0,), tm0.dtype), opts, lam0)
    return jax.lax.while_loop(lambda s: (s.step <= max_steps) & ~s.finished,
                              lambda s: _iterate(problem, s, opts), st)


class _Outer(NamedTuple):
    """State of the joint fit: the globals' Levenberg-Marquardt around inner map solves."""

    inner: _State  # the accepted inner solve (maps at the accepted globals)
    tg: Array  # (G,) accepted globals
    jp: Array  # (Q, R, H, W) global probes at the accepted point
    lam_g: Array
    nu_g: Array
    polish: Array  # () bool: the globals have converged; one last maps solve to follow
    stalled: Array  # () bool: the globals' damping reached its cap without a small step
    failed: Array  # () bool: a step of the globals was not finite
    finished: Array
    step: Array  # outer steps so far (the first is the initial inner solve)
    inner_steps: Array  # inner iterations, summed


def _global_probes_at(problem: _Problem, tm: Array, tg: Array) -> Array:
    _, lin_g = jax.linearize(lambda y: problem.residual(tm, y), tg)
    probes = jnp.asarray(np.array(problem.probes), tg.dtype)
    if len(problem.probes) <= 16:
        return _push(lin_g, probes)
    return jax.lax.map(lin_g, probes, batch_size=8)


def _outer_iterate(problem: _Problem, ost: _Outer, opts: _Options) -> _Outer:
    """One step of the joint fit (variable projection with a Schur-complement step).

    The joint damped Gauss-Newton step (maps and globals, Schur complement) proposes new globals
    and, through the maps' coupling blocks, a warm start for the maps; then the maps are solved
    for again at the new globals (the per-pixel solver, at most ``inner_steps`` iterations, after
    the per-pixel global search of :func:`_grid_init` when the globals moved by more than 0.1%),
    and the globals are accepted if the cost F after that inner solve is lower. Each pixel keeps
    its own damping; the globals have their own. The first call runs the inner solve at the
    initial globals; once the globals have converged, a last call polishes the maps (up to
    ``max_steps`` iterations) at the final globals.
    """
    first, polish = ost.step == 0, ost.polish
    inner = ost.inner
    # The maps' blocks in the Schur complement model their response to the globals (variable
    # projection); they get a small fixed damping, not the inner solve's (which may be large
    # where a pixel stalled), so that the reduced model is the Gauss-Newton one.
    lam_p = jnp.full_like(inner.lam, 10 * jnp.sqrt(jnp.finfo(inner.lam.dtype).eps))
    # The globals are driven by the pixels the data constrain (inner.counts; all pixels when
    # smoothness or a prior is on): a pixel with a flat valley absorbs any change of the
    # globals along it and only adds noise to the comparison of reduced costs.
    w = inner.counts
    if problem.smooth_kind is None:
        view = inner._replace(tg=ost.tg, jp=ost.jp)
        dm, dg, pred = _reduced_step(problem, view, w, ost.lam_g, opts)
        bad = jnp.array(False)
    else:  # coupled maps: the arrow system with CG (see _solve_step)
        view = inner._replace(tg=ost.tg, jp=ost.jp * w[None, None], lam=lam_p,
                              done=jnp.zeros_like(inner.done))
        dm, dg, pred_p, pred, _, bad = _solve_step(problem, view, opts, lam_g=ost.lam_g)
        pred = pred - jnp.sum(jnp.where(problem.valid & ~w, pred_p, 0))
    still = first | polish
    bad = ~still & (bad | ~jnp.all(jnp.isfinite(dg)))
    dm, dg = jnp.where(still, 0, dm), jnp.where(still, 0, dg)
    tg_c = ost.tg + dg
    n_inner = jnp.where(polish, opts.max_steps, opts.inner_steps)
    frozen = problem.freeze_globals(tg_c)
    start = inner.tm + dm
    if opts.grid is not None:
        # The per-pixel problems are multimodal (specular lobes): at new globals a pixel's best
        # basin can change, and a warm start alone keeps it in the old one. So a step that
        # moves the globals re-runs the per-pixel global search (its candidates include the
        # warm start).
        moved = jnp.max(jnp.abs(dg) / (jnp.abs(ost.tg) + 1), initial=0.0) > 1e-3
        start = jax.lax.cond(
            first | moved | polish,
            lambda: jnp.where(problem.valid[None],
                              _grid_init(frozen, start, tg_c[:0], opts.grid), start),
            lambda: start)
    cand = _run_maps(frozen, start, None, n_inner, opts)  # fresh damping: no stale lam_p

    def reduced(st):  # F over the driving pixels
        if problem.smooth_kind is not None:
            return st.cost_total
        return jnp.sum(jnp.where(w, st.cost, 0))

    total_c = reduced(cand) + _global_prior_cost(problem, tg_c)
    total = reduced(inner) + _global_prior_cost(problem, ost.tg)
    ok = pred > 0
    rho = jnp.where(ok, (total - total_c) / jnp.where(ok, pred, 1), 0)
    accept = still | (ok & (total_c < total) & jnp.isfinite(total_c))
    lam_g, nu_g = _nielsen(ost.lam_g, ost.nu_g, accept, rho)
    lam_g, nu_g = jnp.where(still, ost.lam_g, lam_g), jnp.where(still, ost.nu_g, nu_g)
    inner = jax.tree_util.tree_map(lambda a, b: jnp.where(accept, a, b), cand, inner)
    tg = jnp.where(accept, tg_c, ost.tg)
    jp = jax.lax.cond(accept & ~polish, lambda: _global_probes_at(problem, cand.tm, tg_c),
                      lambda: ost.jp)
    # The globals' Gauss-Newton steps converge quadratically, so their tolerance is tighter
    # than the maps' (each costs one more inner solve, and every pixel depends on them).
    small_g = jnp.max(jnp.abs(dg) - 1e-2 * opts.rtol * jnp.abs(ost.tg),
                      initial=0.0) <= 1e-2 * opts.atol
    eps = jnp.finfo(tg.dtype).eps
    settled = small_g | ((pred >= 0) & (pred <= 4 * eps * total))
    stalled = ~first & ~settled & (lam_g >= _LAM_MAX)  # see _iterate; not converged
    converged_g = ~first & (settled | stalled | bad)
    return _Outer(inner=inner, tg=tg, jp=jp, lam_g=lam_g, nu_g=nu_g,
                  polish=~polish & converged_g, stalled=jnp.where(polish, ost.stalled, stalled),
                  failed=ost.failed | bad, finished=polish, step=ost.step + 1,
                  inner_steps=ost.inner_steps + cand.step - 1)


def _grid_init(problem: _Problem, tm: Array, tg: Array, grid: Array | None) -> Array:
    """Per-pixel initialisation by variable projection over a fine shininess grid.

    The lighting equation is affine in the material coefficients ``Ke, Ka, Kd, Ks`` (fog
    included), and ``n_s`` enters only through the ``Ks`` term (see docs/API_SPEC.md). So for a
    fixed shininess the best coefficients of every pixel solve a small linear least-squares
    problem exactly, and the columns of that problem cost one render each: the image with one
    free coefficient field set to 1 minus the image with all of them at 0 (a 3-channel field
    gives one column per colour channel, the rows of that colour). The Kd / Ka / Ke columns are
    rendered once; per shininess value only the Ks column (or, with Ks fixed, the base image) is
    rendered again: one render per grid value, no JVP.

    Candidates: the given values as they are, the given values with their coefficients
    re-solved, each value of ``grid`` (applied to every free
    shininess map), and the vertices of the parabolas (in log shininess) through the two lowest
    local minima of the sampled cost and their neighbours. For each, the coefficients are solved
    for, clipped into [0.02, 0.98] (unit) or [0.001, 1] (positive: the usual range; the
    iterations may leave it), and the candidate with the
    lowest per-pixel cost (data + prior, evaluated exactly through the affine model) is kept.
    Channels that are neither coefficients nor shininess keep their initial values.
    """
    kinds = problem.kinds_m()
    lin_leaves = [leaf for leaf in problem.leaves if leaf.is_map and leaf.linear]
    if not lin_leaves:
        return tm
    lin = [c for leaf in lin_leaves for c in range(leaf.offset, leaf.offset + leaf.size)]
    shin = [c for leaf in problem.leaves if leaf.is_map and leaf.kind == "shininess"
            for c in range(leaf.offset, leaf.offset + leaf.size)]
    lin_idx, shin_idx = np.array(lin), np.array(shin, int)
    dt = tm.dtype
    n_rows = problem.targets.shape[0]
    colour = [jnp.asarray((np.arange(n_rows) % 3 == c)[:, None, None], dt) for c in range(3)]
    lo = jnp.array([0.02 if kinds[c] == "unit" else 1e-3 for c in lin], dt)[:, None, None]
    hi = jnp.array([0.98 if kinds[c] == "unit" else 1.0 for c in lin], dt)[:, None, None]
    eye = jnp.eye(len(lin), dtype=dt)[:, :, None, None]
    eps = jnp.finfo(dt).eps
    ks_free = any(leaf.ns_dependent for leaf in lin_leaves)

    def render(values: Array, ns) -> Array:
        th = tm.at[lin_idx].set(values)
        if shin:
            th = th.at[shin_idx].set(jnp.broadcast_to(ns, th[shin_idx].shape))
        return problem.residual(th, tg)

    def columns(leaf_list, ns, base) -> list[Array]:
        cols = []
        for leaf in leaf_list:
            pos = lin.index(leaf.offset)
            values = jnp.zeros((len(lin),) + tm.shape[1:], dt).at[pos:pos + leaf.size].set(1)
            diff = render(values, ns) - base
            cols += [diff] if leaf.size == 1 else [diff * colour[c] for c in range(leaf.size)]
        return cols

    zeros = jnp.zeros((len(lin),) + tm.shape[1:], dt)
    ns0 = tm[shin_idx] if shin else None
    base0 = render(zeros, ns0)
    ind_cols = columns([leaf for leaf in lin_leaves if not leaf.ns_dependent], ns0, base0)

    # channel order of ind_cols + dep_cols, to put the columns back in lin order
    order = [c for leaf in lin_leaves if not leaf.ns_dependent
             for c in range(leaf.offset, leaf.offset + leaf.size)]
    order += [c for leaf in lin_leaves if leaf.ns_dependent
              for c in range(leaf.offset, leaf.offset + leaf.size)]
    order = [lin.index(c) for c in order]

    nl = len(lin)
    dep = [order.index(c) for c in range(nl)]  # position of lin channel c in ind_cols + dep_cols
    n_ind = len(ind_cols)
    # The Gram entries among the shininess-independent columns do not change with ns.
    gram_ind = {(i, j): sum0(ind_cols[i] * ind_cols[j]) for i in range(n_ind)
                for j in range(i, n_ind)}
    rhs_ind = [-sum0(col * base0) for col in ind_cols]

    def candidate(ns):
        """Best clipped coefficients and their exact cost for the shininess map ``ns``."""
        base = base0 if ks_free or not shin else render(zeros, ns)
        cols = ind_cols + columns([leaf for leaf in lin_leaves if leaf.ns_dependent], ns, base)
        entry = {}
        for i in range(len(cols)):
            for j in range(i, len(cols)):
                entry[i, j] = gram_ind[i, j] if j < n_ind else sum0(cols[i] * cols[j])
        rhs = [rhs_ind[i] if (i < n_ind and base is base0) else -sum0(cols[i] * base)
               for i in range(len(cols))]
        a = jnp.stack([jnp.stack([entry[min(dep[c], dep[d]), max(dep[c], dep[d])]
                                  for d in range(nl)]) for c in range(nl)])
        b = jnp.stack([rhs[dep[c]] for c in range(nl)])
        if problem.has_prior:
            wp = problem.prior_wm[lin_idx][:, None, None]
            a = a + eye * wp
            b = b + wp * problem.prior_m[lin_idx]
        diag = jnp.stack([a[i, i] for i in range(nl)])
        ridge = eps * jnp.maximum(max0(diag), 1.0)
        values = cholesky_solve(cholesky(a + eye * ridge[None, None]), b)
        values = jnp.clip(values, lo, hi)
        th = tm.at[lin_idx].set(values)
        if shin:
            th = th.at[shin_idx].set(jnp.broadcast_to(ns, th[shin_idx].shape))
        r = base
        for c in range(nl):  # exact: the image is affine in the coefficients
            r = r + cols[dep[c]] * values[c]
        return th, _pixel_cost(problem, r, th)

    if not shin or grid is None or grid.shape[0] < 3:
        return candidate(ns0)[0]
    n = grid.shape[0]
    x = jnp.broadcast_to(jnp.log(grid)[:, None, None], (n,) + tm.shape[1:])

    def vertex(costs, rank):
        """Vertex (log ns) of the parabola through the rank-th lowest local minimum of the
        sampled cost and its neighbours. A narrow true valley can sit between two grid values
        with a higher sampled cost than a broad spurious minimum; its vertex does not."""
        inf = jnp.asarray(jnp.inf, costs.dtype)
        left = jnp.concatenate([jnp.full_like(costs[:1], inf), costs[:-1]])
        right = jnp.concatenate([costs[1:], jnp.full_like(costs[:1], inf)])
        ranked = jnp.argsort(jnp.where((costs <= left) & (costs <= right), costs, inf), axis=0)
        i = jnp.clip(jnp.take(ranked, rank, axis=0), 1, n - 2)  # a minimum at an end: neighbours
        pick = lambda a, j: jnp.take_along_axis(a, j[None], axis=0)[0]  # noqa: E731
        (x0, x1, x2), (c0, c1, c2) = ([pick(a, i + d) for d in (-1, 0, 1)] for a in (x, costs))
        num = (x1 - x0) ** 2 * (c1 - c2) - (x1 - x2) ** 2 * (c1 - c0)
        den = (x1 - x0) * (c1 - c2) - (x1 - x2) * (c1 - c0)
        ok = (den != 0) & jnp.isfinite(num) & jnp.isfinite(den)
        return jnp.where(ok, jnp.clip(x1 - 0.5 * num / jnp.where(ok, den, 1), x0, x2), x1)

    # One scan over n grid values, then the 2 refined vertices, then the given values: the
    # candidate is traced once (compile time).
    def body(carry, i):
        best, best_cost, costs = carry
        shape = ns0.shape  # (number of shininess channels, H, W)
        ns = jax.lax.cond(
            i < n,
            lambda: jnp.broadcast_to(grid[jnp.minimum(i, n - 1)], shape),
            lambda: jax.lax.cond(i < n + 2,
                                 lambda: jnp.broadcast_to(jnp.exp(vertex(costs, i - n)), shape),
                                 lambda: ns0))
        th, cost = candidate(ns)
        slot = jnp.minimum(i, n - 1)
        costs = jax.lax.dynamic_update_index_in_dim(
            costs, jnp.where(i < n, cost, costs[slot]), slot, 0)
        # A candidate must beat the incumbent by more than rounding: a pixel no light reaches
        # has the same cost for every candidate (its columns are 0), and a 1-ulp difference
        # between two compiled renders must not replace its given values (measured: the cost
        # of the given values 1e-40 against an exact 0, which moved kd from 0.5 to 0.02).
        better = cost < best_cost - margin
        best = jnp.where(better[None], th, best)
        return (best, jnp.where(better, cost, best_cost), costs), None

    given_cost = _pixel_cost(problem, problem.residual(tm, tg), tm)  # the start itself
    margin = 16 * eps * (given_cost + eps * problem.target_energy)
    init = (tm, given_cost, jnp.full((n,) + tm.shape[1:], jnp.inf, dt))
    (best, _, _), _ = jax.lax.scan(body, init, jnp.arange(n + 3))
    return best


@eqx.filter_jit
def _solve(problem: _Problem, tm0: Array, tg0: Array, opts: _Options, throw: bool):
    if opts.grid is not None and problem.n_globals == 0:  # (with globals: in every step)
        tm0 = jnp.where(problem.valid[None], _grid_init(problem, tm0, tg0, opts.grid), tm0)
    if problem.smooth_kind is not None:
        # Smoothness couples the pixels, and the coupled solver accepts or rejects a step for
        # all pixels at once: from a poor start one bad pixel stalls everyone. So first solve
        # the separable problem (per-pixel acceptance), then add the smoothness.
        sep = dataclasses.replace(problem.freeze_globals(tg0) if problem.n_globals else problem,
                                  smooth_kind=None)
        tm0 = _run_maps(sep, tm0, None, opts.max_steps, opts).tm
    if problem.n_globals == 0:
        st = _run_maps(problem, tm0, None, opts.max_steps, opts)
        tg, finished, steps, outer_steps = tg0, st.finished, st.step - 1, jnp.array(0)
        stalled_g = failed_g = jnp.array(False)
    else:
        dt = tm0.dtype
        inner0 = _init_state(problem.freeze_globals(tg0), tm0, tg0[:0], opts)
        ost = _Outer(inner=inner0, tg=tg0,
                     jp=jnp.zeros((len(problem.probes),) + problem.targets.shape, dt),
                     lam_g=opts.lam0, nu_g=jnp.asarray(2.0, dt), polish=jnp.array(False),
                     stalled=jnp.array(False), failed=jnp.array(False),
                     finished=jnp.array(False), step=jnp.array(0), inner_steps=jnp.array(0))
        ost = jax.lax.while_loop(lambda o: (o.step <= opts.max_steps + 1) & ~o.finished,
                                 lambda o: _outer_iterate(problem, o, opts), ost)
        st, tg = ost.inner, ost.tg
        finished = ost.finished & st.finished
        steps, outer_steps = ost.inner_steps, ost.step - 2
        stalled_g, failed_g = ost.stalled, ost.failed
    unconverged = st.counts & (~st.done | st.stalled | st.failed)
    result = MapsRESULTS.where(
        st.failed | failed_g, MapsRESULTS.linear_solve_failed,
        MapsRESULTS.where(jnp.any(st.counts & st.stalled) | stalled_g, MapsRESULTS.stalled,
                          MapsRESULTS.where(finished, MapsRESULTS.successful,
                                            MapsRESULTS.max_steps_reached)))
    if throw:
        st = st._replace(tm=result.error_if(st.tm, result != MapsRESULTS.successful))
    cond = _conditioning_from(problem, st.tm, st.jm, opts.constrained_tol)
    cost = st.cost_total + _global_prior_cost(problem, tg)
    return st, tg, cond, jnp.sum(st.r**2), cost, result, unconverged, steps, outer_steps


def _conditioning_from(problem: _Problem, theta: Array, jm: Array, tol: float):
    """Per-pixel (sigma_min, condition, lit_images) of ``J_rel = J diag(max(|theta|, 0.01))``."""
    scale = jnp.maximum(jnp.abs(theta), 1e-2)
    j = jm * scale[:, None]
    ev_min, ev_max = extreme_eigenvalues(block_gram(j, j))
    sigma_min, sigma_max = jnp.sqrt(ev_min), jnp.sqrt(ev_max)
    sigma_min = jnp.where(problem.valid, sigma_min, 0)
    ok = sigma_min > 0
    condition = jnp.where(ok, sigma_max / jnp.where(ok, sigma_min, 1), jnp.inf)
    sq = sum0(j**2)  # (R, H, W)
    n_images = sq.shape[0] // 3
    per_image = jnp.sqrt(jnp.stack([sq[3 * i] + sq[3 * i + 1] + sq[3 * i + 2]
                                    for i in range(n_images)]))
    lit = jnp.where(problem.valid, sum0((per_image > tol).astype(jnp.int32)), 0)
    return sigma_min, condition, lit


@eqx.filter_jit
def _conditioning(problem: _Problem, tm: Array, tg: Array, tol: float):
    _, lin = jax.linearize(lambda x: problem.residual(x, tg), tm)
    jm = _push(lin, _comb(problem.n_channels, tm.shape[1:], tm.dtype))
    return _conditioning_from(problem, tm, jm, tol)


def _default_min_lit(problem: _Problem) -> int:
    return 4 if any(leaf.is_map and leaf.kind == "shininess" for leaf in problem.leaves) else 1


# ------------------------------------------------------------------------------------------------
# the public entry point
# ------------------------------------------------------------------------------------------------


class MapsRESULTS(eqx.Enumeration):
    """How a :func:`fit_maps` solve ended (``MapsResult.result``; its text is ``message``)."""

    successful = ""
    max_steps_reached = (
        "fit_maps: the solve did not converge within max_steps; raise max_steps or pass "
        "throw=False to get the last iterate (see MapsResult.converged)")
    stalled = (
        "fit_maps: the solve stalled: the Levenberg-Marquardt damping reached its cap (1e12) "
        "with no step accepted, while the steps of pixels the data constrain (or of the "
        "globals) were not small; the last accepted iterate is not a converged solution "
        "(see MapsResult.n_unconverged)")
    linear_solve_failed = (
        "fit_maps: the linear solve of a step failed (non-finite values, or the CG solve of the "
        "smoothness-coupled step broke down before its first step); the last accepted iterate "
        "is returned (pass throw=False to get it)")


class MapsResult(eqx.Module):
    """The result of :func:`fit_maps`.

    Attributes:
        scene: the scene with the fitted values in the free fields.
        gbuffer: the G-buffer (with the fitted albedo, if it was free).
        params: the fitted free fields, physical values, in the order ``free`` returned them.
        sigma_min: (H, W) smallest singular value of each pixel's Jacobian with respect to
            relative changes of its parameters (radiance units; 0 outside the mask and where no
            light reaches the pixel). See the module docstring.
        condition: (H, W) ``sigma_max / sigma_min`` of the same Jacobian (inf where
            ``sigma_min == 0``).
        lit_images: (H, W) int, the number of images in which the pixel's radiance responds to
            its parameters (``|J_rel|`` of that image above ``constrained_tol``).
        constrained: (H, W) bool, ``sigma_min > constrained_tol`` and
            ``lit_images >= min_lit_images``: the data pin the pixel down.
        cost: the final value of the whole cost F (data + prior + smoothness).
        data_cost: the final sum of squared residuals over all images.
        iterations: Levenberg-Marquardt iterations of the maps (summed over the inner solves of
            a joint fit).
        global_iterations: steps of the globals (joint fit; 0 otherwise).
        converged: whether every pixel that the data constrain (at the final iterate; every pixel
            when a prior or smoothness is on), and the globals, met a convergence criterion;
            ``result == MapsRESULTS.successful``.
        n_unconverged: number of such pixels that did not (a stalled pixel counts).
        result: a :class:`MapsRESULTS` item: ``successful``, ``max_steps_reached``,
            ``stalled`` (damping at its cap without an accepted step) or
            ``linear_solve_failed``; ``message`` is its text.
    """

    scene: dl.Scene
    gbuffer: dl.GBuffer
    params: tuple
    sigma_min: Float[Array, "h w"]
    condition: Float[Array, "h w"]
    lit_images: Array
    constrained: Bool[Array, "h w"]
    cost: Float[Array, ""]
    data_cost: Float[Array, ""]
    iterations: Array
    global_iterations: Array
    converged: Array
    n_unconverged: Array
    result: MapsRESULTS

    @property
    def message(self) -> str:
        """Why the solve ended, in words ("" when it converged)."""
        return MapsRESULTS[self.result]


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


class MapConditioning(NamedTuple):
    """Per-pixel identifiability, all (H, W): see the module docstring and :class:`MapsResult`."""

    sigma_min: Float[Array, "h w"]
    condition: Float[Array, "h w"]
    lit_images: Array
    constrained: Bool[Array, "h w"]


def _constrained(valid, sigma_min, lit, tol, min_lit):
    return valid & (sigma_min > tol) & (lit >= min_lit)


def map_conditioning(
    scene: dl.Scene,
    gbuffer: dl.GBuffer,
    *,
    free: Callable,
    images: Literal["per_light", "combined"] = "per_light",
    constrained_tol: float = 1e-3,
    min_lit_images: int | None = None,
) -> MapConditioning:
    """How well the images of ``scene`` would pin down each pixel's free map values.

    The same per-pixel ``sigma_min`` / ``condition`` / ``constrained`` maps that
    :func:`fit_maps` returns, evaluated at the scene's current values (for example at the truth,
    to design an experiment: which pixels will a given set of lights constrain?). Global fields
    selected by ``free`` are held fixed.
    """
    _, valid = _check_inputs("map_conditioning", scene, gbuffer, None, images)
    n = sum(m.count for m in scene.lights) if images == "per_light" else 1
    dummy = jnp.zeros((n,) + gbuffer.shape + (3,), jnp.result_type(float))
    problem, tm, tg = _build_problem(scene, gbuffer, dummy, free, images)
    sigma_min, condition, lit = _conditioning(problem, tm, tg,
                                              jnp.asarray(constrained_tol, tm.dtype))
    min_lit = _default_min_lit(problem) if min_lit_images is None else int(min_lit_images)
    return MapConditioning(sigma_min, condition, lit,
                        _constrained(valid, sigma_min, lit, constrained_tol, min_lit))



def _build_problem(scene, gbuffer, targets, free, images, prior=None, prior_weight=0.0,
                   smoothness=0.0, smoothness_kind="l2", tv_eps=1e-2):
    """The static description and the initial values (tm0 (K, H, W), tg0 (G,))."""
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
        model=(scene, gbuffer), targets=_planar(targets),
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


def fit_maps(
    scene: dl.Scene,
    gbuffer: dl.GBuffer,
    targets: Float[Array, "n h w 3"],
    *,
    free: Callable,
    images: Literal["per_light", "combined"] = "per_light",
    prior: Sequence[Any] | None = None,
    prior_weight: float | Sequence[float] = 0.0,
    smoothness: float | Sequence[float] = 0.0,
    smoothness_kind: Literal["l2", "tv"] = "l2",
    tv_eps: float = 1e-2,
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 100,
    inner_steps: int = 5,
    cg_max_steps: int = 50,
    cg_rtol: float = 1e-4,
    constrained_tol: float = 1e-3,
    min_lit_images: int | None = None,
    init: Literal["grid", "given"] = "grid",
    shininess_grid: Sequence[float] = tuple(2.0 ** np.arange(0.25, 8.01, 0.25)),
    throw: bool = True,
) -> MapsResult:
    """Fit per-pixel material maps (and optionally global parameters) to several images.

    Minimises the cost F of the module docstring by a Levenberg-Marquardt method that exploits the
    per-pixel block structure (K JVPs per iteration for the maps, exact Schur complement for the
    globals, CG with a block-Jacobi preconditioner when smoothness couples the pixels).

    Args:
        scene: the scene; its free fields hold the initial guess (maps of shape (H, W, c)).
        gbuffer: the G-buffer, sample shape (H, W); its mask selects the pixels that count.
        targets: ``(n_images, H, W, 3)`` linear RGB images. With ``images="per_light"`` image i
            is lit by light i of the scene alone (the lights of all light modules, in order);
            with ``images="combined"`` there is one image (shape (H, W, 3) or (1, H, W, 3)).
        free: ``lambda s: (...)`` selecting the free fields of the scene, or
            ``lambda s, g: (...)`` to also reach the G-buffer (``g.albedo``). A field of shape
            (H, W, c) is a per-pixel map; any other field is a global unknown.
        images: ``"per_light"`` or ``"combined"``.
        prior: optional prior values, one per free field (None to skip a field), physical units,
            broadcastable to the field's shape. Adds ``prior_weight * (theta - prior)^2``.
        prior_weight: one weight for all fields or one per free field (>= 0).
        smoothness: weight(s) ``s_k`` of the smoothness term, per free *map* field or one for all
            (>= 0; 0 turns it off). Note the scale: shininess differences are in shininess units.
        smoothness_kind: ``"l2"`` (squared gradient) or ``"tv"`` (Charbonnier total variation).
        tv_eps: the Charbonnier ``eps`` of the TV term (physical units).
        rtol, atol: step tolerances: a pixel has converged when its proposed step satisfies
            ``|d theta_k| <= atol + rtol |theta_k|`` in every channel k (or when the predicted
            decrease is below 4 eps of its cost). Default ``0.1 sqrt(eps)`` of the dtype
            (3.5e-5 in float32, 1.5e-9 in float64).
        max_steps: maximum number of iterations (of the maps; with globals, of the globals, and
            of the first maps solve).
        inner_steps: with globals: maps iterations after each step of the globals.
        cg_max_steps, cg_rtol: the inner CG solve (smoothness only).
        constrained_tol: threshold on ``sigma_min`` for the ``constrained`` map.
        min_lit_images: the fewest lit images for ``constrained``; default 4 when a shininess map
            is free, else 1. ``sigma_min`` is a *local* measure: it cannot see a second, isolated
            exact solution. With shininess free, a pixel lit in only 3 images has 3 equations
            for the 3 unknowns the colour channels share (a brightness of kd, ks, shininess), a
            square nonlinear system that can have several exact roots (we find such pixels in
            the test problem: another (kd, ks, shininess) reproduces the data to 1e-30).
        init: ``"grid"`` (default): before the iterations, every pixel's material coefficients
            (kd, ks, ka, emissive maps) are solved for exactly, by linear least squares, with the
            given shininess and with each value of ``shininess_grid``, and the best candidate of
            each pixel is kept (variable projection; the given values are one of the candidates,
            so this never starts worse). This avoids the local minima of the specular lobe (a
            pixel drifting to shininess 1 and kd 1, where ``ks (N.H)`` mimics diffuse light).
            ``"given"``: start from the scene's values as they are.
        shininess_grid: the shininess values tried by ``init="grid"``.
        throw: raise if the solve has not converged within ``max_steps``, stalled, or a linear
            solve failed (as optimistix does; the error names the cause, see
            :class:`MapsRESULTS`); with ``throw=False`` the last iterate is returned with
            ``converged=False`` and ``result`` / ``message`` saying why.

    Returns:
        A :class:`MapsResult`.
    """
    if smoothness_kind not in ("l2", "tv"):
        raise ValueError(
            f"fit_maps: smoothness_kind must be 'l2' or 'tv', got {smoothness_kind!r}")
    if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"fit_maps: max_steps must be an integer >= 1, got {max_steps!r}")
    if init not in ("grid", "given"):
        raise ValueError(f"fit_maps: init must be 'grid' or 'given', got {init!r}")
    if init == "grid" and (len(shininess_grid) == 0
                           or not all(np.isfinite(v) and v >= 1 for v in shininess_grid)):
        raise ValueError("fit_maps: shininess_grid must be a non-empty sequence of values >= 1, "
                         f"got {shininess_grid!r}")
    targets, valid = _check_inputs("fit_maps", scene, gbuffer, targets, images)
    smooth_on = any(_weight(v, "smoothness") > 0 for v in (
        smoothness if isinstance(smoothness, (list, tuple)) else [smoothness]))
    # Without smoothness the pixels are independent: solve only those inside the mask, as a
    # (1, P_valid) G-buffer (a third fewer pixels to shade on the test problem), and scatter the
    # results back.
    compact = None if smooth_on else np.flatnonzero(np.asarray(valid))
    model = (scene, gbuffer)
    if compact is not None:
        model, targets, prior = _compacted(model, targets, prior, gbuffer.shape, compact)
    problem, tm0, tg0 = _build_problem(*model, targets, free, images, prior, prior_weight,
                                       smoothness, smoothness_kind, tv_eps)
    dtype = tm0.dtype
    default_tol = 0.1 * float(np.sqrt(np.finfo(dtype).eps))
    num = lambda v: jnp.asarray(v, dtype)  # noqa: E731
    opts = _Options(
        rtol=num(default_tol if rtol is None else rtol),
        atol=num(default_tol if atol is None else atol),
        max_steps=jnp.asarray(int(max_steps)), cg_max_steps=int(cg_max_steps),
        cg_rtol=num(cg_rtol), lam0=num(1e-3),
        grid=None if init == "given" else num(np.asarray(shininess_grid, float)),
        constrained_tol=num(constrained_tol), inner_steps=jnp.asarray(int(inner_steps)),
    )
    st, tg, (sigma_min, condition, lit), data_cost, cost, result, unconverged, steps, outer = (
        _solve(problem, tm0, tg0, opts, throw))
    min_lit = _default_min_lit(problem) if min_lit_images is None else int(min_lit_images)
    fitted = jax.tree_util.tree_leaves(problem.with_physical(st.tm, tg))
    flat, treedef = jax.tree_util.tree_flatten((scene, gbuffer))
    for leaf in problem.leaves:
        value = fitted[leaf.index]
        if compact is not None and leaf.is_map:
            full = flat[leaf.index]
            value = full.reshape((-1,) + full.shape[2:]).at[compact].set(
                value[0].astype(full.dtype)).reshape(full.shape)
        flat[leaf.index] = value
    new_scene, new_gbuffer = jax.tree_util.tree_unflatten(treedef, flat)
    if compact is not None:
        sigma_min, condition, lit = (
            jnp.full(valid.shape, fill, x.dtype).reshape(-1).at[compact].set(x[0]).reshape(
                valid.shape) for x, fill in ((sigma_min, 0), (condition, jnp.inf), (lit, 0)))
        unconverged = jnp.zeros(valid.shape, bool).reshape(-1).at[compact].set(
            unconverged[0]).reshape(valid.shape)
    params = tuple(flat[leaf.index] for leaf in problem.leaves)
    return MapsResult(
        scene=new_scene, gbuffer=new_gbuffer, params=params,
        sigma_min=sigma_min, condition=condition, lit_images=lit,
        constrained=_constrained(valid, sigma_min, lit, constrained_tol, min_lit),
        cost=cost, data_cost=data_cost, iterations=steps, global_iterations=outer,
        converged=result == MapsRESULTS.successful, n_unconverged=jnp.sum(unconverged),
        result=result,
    )


def _compacted(model, targets, prior, shape, index):
    """(model, targets, prior) restricted to the pixels ``index`` (flat indices into ``shape``),
    as a sample shape (1, P): every leaf whose leading axes are ``shape`` is gathered."""
    def take(x):
        if x is None or not hasattr(x, "shape") or tuple(np.shape(x)[:2]) != tuple(shape):
            return x
        x = jnp.asarray(x)
        return x.reshape((-1,) + x.shape[2:])[index][None]

    model = jax.tree_util.tree_map(take, model)
    targets = jnp.moveaxis(take(jnp.moveaxis(targets, 0, 2)), 2, 0)  # (n, 1, P, 3)
    if prior is not None and isinstance(prior, (list, tuple)):
        prior = type(prior)(take(v) if v is not None and np.ndim(v) >= 2 else v for v in prior)
    return model, targets, prior
