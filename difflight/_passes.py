"""How ``shade`` evaluates the equation fast (private): the execution strategy, apart from the
equation itself (``_terms``) and from which terms a scene asks for (``_shade._evaluate``).

Every choice here was measured on benchmarks/shading.py (XLA on CPU); docs/DESIGN.md tells why.

* **Layout.** The G-buffer and material become component planes and planar arrays once
  (:func:`samples`); each pass of the light loop finishes them itself (:func:`pixels`), on its
  evaluation domain: ``(3, *b)`` for the value (every per-sample scalar computed per channel,
  so the whole light loop is one vectorised fusion), ``(1, *b)`` for the derivatives (a
  ``(3, *b)`` layout would triple every residual and cotangent: the backward pass measured
  2.5 times slower). The three evaluations are the :data:`VALUE`, :data:`TANGENT` and
  :data:`COTANGENT` :class:`Pass`.
* **Light passes.** In the value and the tangent passes the lights of one module go through a
  ``lax.scan`` (the program does not grow with the light count), ``LIGHTS_PER_PASS`` lights
  per iteration, the per-light term checkpointed; the per-sample inputs enter each iteration
  through an ``optimization_barrier`` (otherwise XLA hoists the loop-invariant normalisations
  out of the loop into ``(3, *b)`` arrays in memory: 16 lights cost 9 times 4).
* **Custom transpose.** :func:`with_derivatives` gives the image its derivatives through
  ``_linear.linear``: forward mode evaluates the tangent pass on the whole image (one fused
  pass); reverse mode runs :func:`tiled_vjp`, an explicit scan of per-tile VJPs of the cotangent
  pass (``TILE`` samples; the backward pass's ~190 loops then work on planes that stay in
  cache: 1.8 times faster at 1024 x 1024, and a gradient's peak memory is bounded by the tile).
  There the lights of a module are one array axis (:func:`stacked_light_sum`) and three
  identities (``_rows``, ``_spread``, ``_dot_identity``) turn the reductions of the transpose
  into dots.
* The value itself never meets JAX's partial evaluation: ``shade`` adds the zero image of
  :func:`with_derivatives` to a value computed from ``stop_gradient``-ed inputs (linearised, the
  light loop had its per-sample planes hoisted into memory, 30 times slower per pass).

The compile options (``_compile``) and the linear call (``_linear``) are tools of their own.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from . import _linear, _terms
from ._gbuffer import GBuffer
from ._lights import AbstractLight, PointLight, SpotLight, _column
from ._numerics import Vec, unit_and_norm
from ._scene import Scene

__all__ = ["Pass", "VALUE", "TANGENT", "COTANGENT", "samples", "pixels", "light_sum",
           "scene_wide", "to_channels", "tiled_vjp", "with_derivatives", "is_map", "MATERIAL",
           "BUFFERS", "LIGHTS_PER_PASS", "TILE", "tile_samples"]

BUFFERS = ("normal", "position", "albedo")
MATERIAL = ("ka", "kd", "ks", "shininess", "emissive")


class Pass(NamedTuple):
    """An evaluation of the equation: per-sample geometry on ``(channels, *b)``; with
    ``stacked``, each light module's lights on an array axis (reverse mode, one tile)."""

    channels: int
    stacked: bool


VALUE = Pass(3, False)
"""The image: the colour domain, lights in a scan, the running sum channel-last."""
TANGENT = Pass(1, False)
"""Forward-mode derivatives on the whole image: one channel, lights in a scan."""
COTANGENT = Pass(1, True)
"""Reverse-mode derivatives, one tile at a time: one channel, lights on an array axis."""

# Lights per iteration of the light loop: the loop body is traced once (the program does not
# grow with the light count), but XLA compiles this many copies of it back to back and fuses
# them into one pass over the pixels. One light per iteration re-reads every per-pixel input
# and the running sum once per light. Compile time grows with this number, not with N.
LIGHTS_PER_PASS = 4

# Samples per tile of the reverse-mode pass (:func:`tiled_vjp`): a tile's intermediates stay in
# a core's cache. 8k to 32k measured the same at 1024 x 1024; 64k was 1.4 times slower.
TILE = 16384

def _planar(x: Array, batch_ndim: int) -> Array:
    """Public ``(..., c)`` (NumPy-broadcastable against ``(*b, 3)``) to planar ``(c, ..., *b)``,
    which broadcasts against the colour domain ``(3, *b)``. Scalars stay scalars."""
    if x.ndim == 0:
        return x
    x = jnp.moveaxis(x, -1, 0)
    return x.reshape((x.shape[0],) + (1,) * (batch_ndim - (x.ndim - 1)) + x.shape[1:])


def _expand(x: Array, domain: tuple[int, ...]) -> Array:
    """A per-sample plane (``(*b)`` or ``(1, *b)``) broadcast to ``domain`` (``(3, *b)`` or
    ``(1, *b)``); anything else (a scalar, an RGB colour, a ``(3, *b)`` map) unchanged, to
    broadcast where it is used."""
    if x.shape in (domain[1:], (1,) + domain[1:]):
        return jnp.broadcast_to(x.reshape(domain[1:]), domain)
    return x


# Three identities for the reverse-mode formulation that change only how XLA compiles its
# transpose. Reverse mode transposes every linear op; a broadcast becomes a reduction, and XLA
# CPU runs a reduction over a small axis (the lights, the colour channels) or over a tile's
# samples as a separate, slow library call (1.1 ms per 16384-sample tile for the sum over 4
# lights), and fuses the computation of a map's cotangent into the in-place write of it into
# the stacked output (strided, unvectorised: ~400 us per tile and map). A dot is neither: its
# operands are materialised and it runs at memory speed.


@jax.custom_jvp
def _dot_identity(x: Array) -> Array:
    """``x``; the tangent is ``dx @ eye(c)`` (so the cotangent is materialised by a dot)."""
    return x


@_dot_identity.defjvp
def _dot_identity_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return x, jnp.tensordot(dx, jnp.eye(dx.shape[-1], dtype=dx.dtype), axes=1)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _rows(x: Array, n: int) -> Array:
    """``x`` repeated along a new leading axis of ``n`` (one row per light); the tangent is
    ``ones(n, 1) @ dx``, so the cotangent (a sum over the lights) is a dot."""
    return jnp.broadcast_to(x, (n,) + x.shape)


@_rows.defjvp
def _rows_jvp(n, primals, tangents):
    (x,), (dx,) = primals, tangents
    return _rows(x, n), jnp.tensordot(jnp.ones((n, 1), dx.dtype), dx[None], axes=1)


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _spread(x: Array, plane: tuple[int, ...]) -> Array:
    """A light field ``x`` broadcast over the sample plane (``x.shape + plane``); the tangent is
    ``dx @ ones(1, prod(plane))``, so the cotangent (a sum over the samples) is a dot."""
    return jnp.broadcast_to(x.reshape(x.shape + (1,) * len(plane)), x.shape + plane)


@_spread.defjvp
def _spread_jvp(plane, primals, tangents):
    (x,), (dx,) = primals, tangents
    ones = jnp.ones((1, int(np.prod(plane))), dx.dtype)
    return _spread(x, plane), jnp.tensordot(dx[..., None], ones, axes=1).reshape(x.shape + plane)

def is_map(x: Array | None) -> bool:
    """A per-sample material field ``(..., c)``; scalars and RGB triples are not."""
    return x is not None and x.ndim >= 2


class Pixels(eqx.Module):
    """What the equation reads per sample, on the evaluation domain ``(c, *b)``.

    ``normal`` (unit or 0), ``position``, ``to_eye`` (unit or 0; ``None`` without specular and
    fog) and ``eye_distance`` are plane-vectors / planes; ``ka, kd, ks, shininess, emissive``
    broadcast against ``(3, *b)``.
    """

    normal: Vec
    position: Vec
    to_eye: Vec | None
    eye_distance: Array | None
    ka: Array
    kd: Array
    ks: Array
    shininess: Array
    emissive: Array


class Samples(eqx.Module):
    """The G-buffer and material as planes and planar arrays, before any arithmetic.

    ``normal`` and ``position``: plane-vectors ``(*b)`` (0 at invalid samples); ``ka, kd, ks,
    shininess, emissive``: planar ``(c, ..., *b)`` or scalars (``kd`` 0 at invalid samples).
    Built once, outside the light loop; :func:`pixels` finishes the job inside it.
    """

    normal: Vec
    position: Vec
    eye: Array
    ka: Array
    kd: Array
    ks: Array
    shininess: Array
    emissive: Array


def samples(scene: Scene, gbuffer: GBuffer, eye: Array, valid: Array) -> Samples:
    """The per-sample inputs as planes; masked samples are 0 before any arithmetic, so no NaN
    can leak from them into values or gradients."""
    nb = len(gbuffer.shape)

    def components(x):
        return tuple(jnp.where(valid, x[..., i], 0) for i in range(3))

    mat = scene.material
    if gbuffer.albedo is not None:
        kd = jnp.where(valid, _planar(gbuffer.albedo, nb), 0)
    else:
        kd = _planar(mat.kd, nb)
    ka, ks, shininess, emissive = (
        _planar(x, nb) for x in (mat.ka, mat.ks, mat.shininess, mat.emissive))
    return Samples(components(gbuffer.normal), components(gbuffer.position), eye,
                   ka, kd, ks, shininess, emissive)


def pixels(samples: Samples, channels: int, with_eye: bool) -> Pixels:
    """The per-sample inputs of the equation on ``(channels, *b)``: unit normals, and the unit
    vector to the eye and its distance where specular or fog need them.

    Cheap (broadcasts and two normalisations), so it is called inside the light loop's body:
    XLA fuses it into the body's one pass instead of writing ``(3, *b)`` copies of the G-buffer
    to memory for every iteration to read back.
    """
    domain = (channels,) + samples.normal[0].shape
    normal, _ = unit_and_norm(tuple(_expand(c, domain) for c in samples.normal))
    position = tuple(_expand(c, domain) for c in samples.position)
    to_eye = eye_distance = None
    if with_eye:
        to_eye, eye_distance = unit_and_norm(
            tuple(samples.eye[i] - position[i] for i in range(3)))
    ka, ks, shininess, emissive = (
        _expand(x, domain) for x in (samples.ka, samples.ks, samples.shininess, samples.emissive))
    return Pixels(normal, position, to_eye, eye_distance, ka, samples.kd, ks, shininess,
                  emissive)


def light_sum(light: AbstractLight, samples: Samples, mode: Pass, specular: str | None,
              with_eye: bool, visibility: Array | None = None) -> Array:
    """``_terms.reflected`` summed over one light module's lights, ``(3, *b)``, as ``mode``
    evaluates it: a scan over light passes (:func:`_light_loop`) or the lights on an array
    axis (:func:`_stacked_lights`). ``visibility``: ``(N, *b)`` or ``None``."""
    if mode.stacked:
        return _stacked_lights(light, samples, specular, with_eye, visibility)
    return _light_loop(light, samples, mode.channels, specular, with_eye, visibility)


def scene_wide(x: Array, batch: tuple[int, ...], mode: Pass) -> Array:
    """A scene-wide parameter (the fog's colour, near, far) where the samples read it: a
    column that broadcasts against ``(3, *b)``; in the cotangent pass spread over the samples
    (``_spread``), so that its cotangent is a dot, not a reduction over the tile."""
    if mode.stacked:
        return _spread(x, batch)
    return x if x.ndim == 0 else _column(x, len(batch))


def to_channels(s: Array, batch: tuple[int, ...], mode: Pass) -> Array:
    """A per-sample factor (the fog's ``S``) where the three channels read it; in the cotangent
    pass through ``_rows``, so that the sum over the channels of its transpose is a dot (as a
    reduction it was 350 us per 16384-sample tile)."""
    return _rows(s.reshape(batch), 3) if mode.stacked else s


def _light_loop(light: AbstractLight, samples: Samples, channels: int, specular: str | None,
                with_eye: bool, visibility: Array | None) -> Array:
    """Sum over one light module's lights, ``(3, *b)``, for the value and tangent passes.

    ``N <= LIGHTS_PER_PASS``: one unrolled pass. Otherwise a ``scan`` over passes of
    ``k = LIGHTS_PER_PASS`` lights (unrolled inside a pass), then one more unrolled pass over
    the ``N mod k`` remaining lights. Each pass builds its :class:`Pixels` from ``samples``
    itself (see :func:`pixels`); ``samples`` rides in the carry behind an
    ``optimization_barrier`` so XLA cannot hoist that work out of the loop.

    Only the fallback without ``_linear`` transposes this loop. For that backward pass the
    per-light term is ``jax.checkpoint``-ed (recomputed light by light instead of saving ``N``
    copies of every per-sample intermediate); the running sum is linear and stays outside.
    A light's visibility plane travels with the light (the scan's ``xs`` are ``(light, V)``).
    """
    shape = (3,) + samples.normal[0].shape
    nb = len(shape) - 1

    def weigh(intensity, x):
        column = _column(intensity, nb)
        return column if x is None else column * x

    def contribution(group, samples):
        lt, v = group
        px = pixels(samples, channels, with_eye)
        f = _terms.light_terms(lt, px.normal, px.position, px.to_eye, px.shininess, specular)
        if v is not None and v.dtype != jnp.bool_:
            v = v.astype(samples.normal[0].dtype)
        return jnp.broadcast_to(_terms.reflected(f, lt, px.ka, px.kd, px.ks, weigh, v), shape)

    contribution = jax.checkpoint(contribution, prevent_cse=False)

    def one_light(carry, lt):
        # The running sum is channel-last, (*b, 3): the pixel loop XLA emits then runs over
        # the channels innermost, and LLVM computes what the three channels share (every
        # per-pixel factor) once per pixel. Channel-first, each channel recomputes it and the
        # two threads split the 3 channels 2:1 (measured 2.5x slower per pass).
        total, smp = carry
        return (total + to_total(contribution(lt, smp)), smp), None

    # Channel-last only for the value pass (channels=3); the derivative formulation keeps
    # the planar layout its cotangents are computed in.
    last = channels == 3
    to_total = (lambda t: jnp.moveaxis(t, 0, -1)) if last else (lambda t: t)
    from_total = (lambda t: jnp.moveaxis(t, -1, 0)) if last else (lambda t: t)
    zero = jnp.zeros(shape[1:] + shape[:1] if last else shape, samples.normal[0].dtype)
    lights = (light, visibility)
    if light.count <= LIGHTS_PER_PASS:
        # One pass, no loop: nothing to hoist, and XLA fuses the input slicing in as well.
        total, _ = jax.lax.scan(one_light, (zero, samples), lights, unroll=True)[0]
        return from_total(total)

    def one_pass(carry, _):
        # This pass's lights ride in the carry, sliced by the previous iteration (sliced
        # here, the dynamic slices would fuse into the pixel loop).
        total, smp, lts, i = carry
        smp, lts = jax.lax.optimization_barrier((smp, lts))
        (total, smp), _ = jax.lax.scan(one_light, (total, smp), lts, unroll=True)
        nxt = jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, i + 1, keepdims=False), head)
        return (total, smp, nxt, i + 1), None

    k = LIGHTS_PER_PASS
    full = (light.count // k) * k
    carry = (zero, samples)
    if full:
        passes = full // k
        head = jax.tree.map(lambda a: a[:full].reshape((passes, k) + a.shape[1:]), lights)
        first = jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, 0, keepdims=False), head)
        total, smp, _, _ = jax.lax.scan(one_pass, (zero, samples, first, 0), length=passes)[0]
        carry = (total, smp)
    if full < light.count:
        tail = jax.tree.map(lambda a: a[full:], lights)
        carry, _ = jax.lax.scan(one_light, carry, tail, unroll=True)
    return from_total(carry[0])


def _stacked_lights(light: AbstractLight, samples: Samples, specular: str | None,
                    with_eye: bool, visibility: Array | None) -> Array:
    """:func:`_light_loop` for the cotangent pass (``channels=1``): the lights on an array axis.

    One light's factors (``Att``, ``Spot``, ``lambert``, ``spec``) are ``vmap``ped over all the
    module's lights, ``(N, 1, *b)`` planes, and ``_terms.reflected`` mixes them into the colour
    domain by contractions over the light axis (``einsum("lc,l...", I_d, Att Spot lambert)``
    and so on). The backward pass then has ``(N, T)`` kernels (N times fewer than one light at
    a time) and no loop over the lights: transposed, such a loop reads its saved values through
    the loop index inside every kernel, which LLVM leaves scalar (16 lights: 2.2 s against
    0.5 s at 1024 x 1024). :func:`tile_samples` shrinks the tiles as N grows. The per-sample
    inputs reach the lights through ``_rows``; the light positions, attenuation coefficients,
    spot falloffs and spot cones (``SpotLight.cone``: axis and cosines, computed per light
    first) reach the samples through ``_spread``: both broadcasts transpose to dots.
    """
    plane = samples.normal[0].shape
    px = pixels(samples, 1, with_eye)
    n = light.count
    lts = light
    cone = None
    if isinstance(lts, PointLight | SpotLight):
        spread = functools.partial(_spread, plane=(1,) + plane)
        fields = [f for f in ("position", "attenuation", "falloff")
                  if getattr(lts, f, None) is not None]
        if isinstance(lts, SpotLight):
            # The cone's axis and cosines per light, then spread like the other fields: taken
            # inside the vmap, their cotangents were sums over the samples (a slow reduction
            # per light field, 220 us per tile each).
            cone = jax.tree.map(spread, lts.cone())
        lts = eqx.tree_at(lambda lt: [getattr(lt, f) for f in fields], lts,
                          [spread(getattr(lts, f)) for f in fields])

    def rows(v):
        return None if v is None else tuple(_rows(c, n) for c in v)

    shin = px.shininess
    shin_axis = None if shin.ndim == 0 else 0
    f = jax.vmap(lambda lt, nrm, pos, eye, shin, cone: _terms.light_terms(
        lt, nrm, pos, eye, shin, specular, cone), in_axes=(0, 0, 0, 0, shin_axis, 0))(
        lts, rows(px.normal), rows(px.position), rows(px.to_eye),
        shin if shin_axis is None else _rows(shin, n), cone)

    def weigh(intensity, x):
        if x is None:
            return jnp.sum(intensity, 0).reshape((3,) + (1,) * len(plane))
        return jnp.einsum("lc,l...->c...", intensity, x[:, 0])

    v = None if visibility is None else (
        visibility.astype(samples.normal[0].dtype).reshape((n, 1) + plane))
    return jnp.broadcast_to(_terms.reflected(f, lts, px.ka, px.kd, px.ks, weigh, v),
                            (3,) + plane)

def _unbroadcast(ct: Array, shape: tuple[int, ...]) -> Array:
    """The cotangent of ``broadcast_to(x, ct.shape)`` for ``x`` of ``shape``."""
    lead = ct.ndim - len(shape)
    axes = tuple(range(lead)) + tuple(
        lead + i for i, n in enumerate(shape) if n == 1 and ct.shape[lead + i] != 1)
    return jnp.sum(ct, axes, keepdims=True).reshape(shape) if axes else ct


def tile_samples(scene: Scene) -> int:
    """Samples per reverse-mode tile: ``TILE`` up to ``LIGHTS_PER_PASS`` lights in the largest
    module, fewer beyond, so that a tile's ``(N, T)`` planes stay about as large (with 16 and
    64 lights, a floor of ``TILE / 16`` and of ``TILE / 4`` samples measured the same)."""
    most = max([LIGHTS_PER_PASS] + [light.count for light in scene.lights])
    return max(TILE // 16, TILE * LIGHTS_PER_PASS // most)


Evaluate = Callable[..., Array]
"""The equation as ``shade`` states it: ``(scene, gbuffer, eye, valid, visibility, mode) ->
(3, *b)``; ``visibility`` is ``None`` or one ``(N_i, *b)`` array (or ``None``) per light
module."""


def tiled_vjp(evaluate: Evaluate, treedef, res: list, diff: list[int],
              ct: Array) -> list[Array]:
    """Cotangents of the ``diff`` leaves of ``evaluate(*unflatten(res), COTANGENT)`` for the
    output cotangent ``ct`` (``(3, *b)``), computed ``tile_samples(scene)`` samples at a time.

    An explicit scan over the tiles: each iteration takes the VJP of one tile's equation (its
    forward quantities recomputed there, its intermediates ``(N, T)`` planes that stay in
    cache), emits the cotangents of the tile's per-sample inputs and adds those of the shared
    parameters (lights, scalars) to the carry. Every per-sample array (G-buffer, ``valid``,
    material maps, visibility) is flattened, padded with masked samples to whole tiles and cut
    into tiles (visibility stays light-major: ``(N, tiles, T)``, tile k is ``[:, k]``).

    Each iteration's inputs ride in the carry, sliced by the iteration before: read through the
    loop index instead, every kernel of the tile loads the index inside its innermost loop and
    LLVM leaves the loop scalar (measured on benchmarks/shading.py's workload: 2x).
    """
    scene, gbuffer, eye, valid, _ = treedef.unflatten(list(res))
    batch = gbuffer.shape
    samples = int(np.prod(batch))
    tile = tile_samples(scene)
    if samples <= tile:
        _, pullback = jax.vjp(
            lambda *d: evaluate(*_with(treedef, res, diff, d), COTANGENT), *[res[i] for i in diff])
        return list(pullback(ct))
    tiles = -(-samples // tile)
    pad = tiles * tile - samples

    def cut(x: Array) -> Array:
        trailing = x.shape[len(batch):] if x.ndim > len(batch) else x.shape[-1:]
        flat = jnp.broadcast_to(x, batch + trailing).reshape((samples,) + trailing)
        if pad:
            flat = jnp.pad(flat, [(0, pad)] + [(0, 0)] * len(trailing))
        return flat.reshape((tiles, tile) + trailing)

    # Which leaves are per-sample: their positions in ``res``.
    where = treedef.unflatten(list(range(len(res))))
    mat = where[0].material
    per_sample = [getattr(mat, n) for n in MATERIAL if is_map(getattr(scene.material, n))]
    per_sample += [getattr(where[1], n) for n in BUFFERS if getattr(gbuffer, n) is not None]
    per_sample.append(where[3])
    light_major = [i for i in (where[4] or ()) if i is not None]
    per_sample += light_major

    def cut_light_major(x: Array) -> Array:
        flat = x.reshape(x.shape[0], samples)
        if pad:
            flat = jnp.pad(flat, [(0, 0), (0, pad)])
        return flat.reshape(x.shape[0], tiles, tile)

    stacked = [cut_light_major(res[i]) if i in light_major else
               cut(res[i][..., None] if i == where[3] else res[i]) for i in per_sample]
    axes = [1 if i in light_major else 0 for i in per_sample] + [0]
    ct_tiles = jnp.moveaxis(
        jnp.pad(ct.reshape(3, samples), [(0, 0), (0, pad)]).reshape(3, tiles, tile), 1, 0)
    stacked.append(ct_tiles)
    tile_diff = [i for i in diff if i in per_sample]
    shared_diff = [i for i in diff if i not in per_sample]

    def take(k):
        k = jnp.minimum(k, tiles - 1)
        return [jax.lax.dynamic_index_in_dim(a, k, axis, keepdims=False)
                for a, axis in zip(stacked, axes, strict=True)]

    def body(carry, _):
        acc, cur, k = carry
        leaves = list(res)
        for i, x in zip(per_sample, cur[:-1], strict=True):
            leaves[i] = x[:, 0] if i == where[3] else x
        tile_ct = cur[-1]

        def one_tile(tile_d, shared_d):
            full = list(leaves)
            for i, v in zip(tile_diff, tile_d, strict=True):
                full[i] = _dot_identity(v)
            for i, v in zip(shared_diff, shared_d, strict=True):
                full[i] = v
            return evaluate(*treedef.unflatten(full), COTANGENT)

        _, pullback = jax.vjp(one_tile, [leaves[i] for i in tile_diff],
                              [leaves[i] for i in shared_diff])
        t_ct, s_ct = pullback(tile_ct)
        acc = [a + b for a, b in zip(acc, s_ct, strict=True)]
        return (acc, take(k + 1), k + 1), t_ct

    zeros = [jnp.zeros_like(res[i]) for i in shared_diff]
    (shared_cts, _, _), tile_cts = jax.lax.scan(body, (zeros, take(0), 0), length=tiles)
    out = dict(zip(shared_diff, shared_cts, strict=True))
    for i, t in zip(tile_diff, tile_cts, strict=True):
        if i in light_major:  # (tiles, N, T) -> (N, *b)
            full = jnp.moveaxis(t, 1, 0).reshape(t.shape[1], tiles * tile)[:, :samples]
            out[i] = full.reshape(res[i].shape)
            continue
        full = t.reshape((tiles * tile,) + t.shape[2:])[:samples]
        full = full.reshape(batch + t.shape[2:])
        out[i] = _unbroadcast(full, res[i].shape)
    return [out[i] for i in diff]


def _with(treedef, res: list, diff: list[int], values) -> tuple:
    """The primals ``unflatten(res)`` with the ``diff`` leaves replaced by ``values``."""
    full = list(res)
    for i, v in zip(diff, values, strict=True):
        full[i] = v
    return treedef.unflatten(full)


def _zeros(scene: Scene, gbuffer: GBuffer, eye: Array, valid: Array, visibility) -> Array:
    """A ``(3, *b)`` zero image of the dtype the equation computes in, which depends (through
    a ``where`` that is never taken) on one element of every input: under ``vmap`` it is then
    batched whenever the derivatives are, as JAX requires of a custom JVP's outputs."""
    leaves = [x for x in jax.tree.leaves((scene, gbuffer, eye, valid, visibility))
              if eqx.is_array(x)]
    dtype = jnp.result_type(*[x for x in leaves if eqx.is_inexact_array(x)])
    zero = jnp.zeros((), dtype)
    for x in leaves:
        if x.size:
            zero = jnp.where(False, x.reshape(-1)[0].astype(dtype), zero)
    return jnp.broadcast_to(zero, (3,) + gbuffer.shape)


def with_derivatives(evaluate: Evaluate):
    """``image(scene, gbuffer, eye, valid, visibility)``: zero, with the derivatives of
    ``evaluate``.

    ``shade`` adds it to the value computed from ``stop_gradient``-ed inputs (``VALUE``), so
    that the value's own computation never meets JAX's partial evaluation. Returned by the rule
    below, it was linearised: ``jax.linearize`` / ``grad`` hoisted the loop-invariant per-sample
    planes of the light loop out of the scan into ``(3, *b)`` arrays in memory, and at 16
    lights one pass of the loop took 400 ms instead of 13 ms (1024 x 1024).

    Forward mode: the JVP of the ``TANGENT`` pass on the whole image (one fused pass). Reverse
    mode: its transpose is the tile-by-tile VJP of the ``COTANGENT`` pass (:func:`tiled_vjp`),
    through ``_linear.linear``; JAX would otherwise transpose the whole-image JVP. Without
    ``_linear`` (``_linear.AVAILABLE`` False) JAX transposes the ``TANGENT`` pass itself.
    """

    def tangent_pass(*args):
        return evaluate(*args, TANGENT)

    @eqx.filter_custom_jvp
    def image(scene: Scene, gbuffer: GBuffer, eye: Array, valid: Array, visibility) -> Array:
        return _zeros(scene, gbuffer, eye, valid, visibility)

    @image.def_jvp
    def image_jvp(primals, tangents):
        # The primal output comes from image itself, not from zeros computed here: a second
        # derivative differentiates this rule, and must meet image's derivative again.
        primal_out = image(*primals)
        if not _linear.AVAILABLE:
            _, tangent = eqx.filter_jvp(tangent_pass, primals, tuple(tangents))
            return primal_out, tangent
        leaves, treedef = jax.tree.flatten(primals)
        t_leaves = treedef.flatten_up_to(tuple(tangents))
        diff = [i for i, t in enumerate(t_leaves) if t is not None]
        if not diff:
            return primal_out, jnp.zeros_like(primal_out)

        def jvp(res, lin):
            tang = _with(treedef, [None] * len(res), diff, lin)
            return eqx.filter_jvp(tangent_pass, treedef.unflatten(list(res)), tuple(tang))[1]

        def vjp(res, ct):
            return tuple(tiled_vjp(evaluate, treedef, list(res), diff, ct))

        tangent = _linear.linear(jvp, vjp, tuple(leaves), tuple(t_leaves[i] for i in diff))
        return primal_out, tangent

    return image
