"""``shade``: the lecture's whole lighting equation over a G-buffer, as one compiled program.

    I_final = S I_local + (1 - S) I_fog
    I_local = K_e + I_ga K_a
              + sum_i Att_i [ I_a,i K_a + Spot_i (I_d,i K_d max(N.L, 0) + I_s,i K_s spec_i) ]

Only the effects the scene's *structure* asks for are traced: no spot light, no cone; no
attenuation, no distance; ``specular=None``, no view vector and no power; ``fog=None``, no fog.

How it is laid out for speed (every choice measured by benchmarks/shading.py, XLA on CPU):

* The per-pixel maths is written on component planes (``_fast``): each vector is three
  ``(*b)``-shaped planes, never an array with a size-3 axis to reduce over.
* The forward pass evaluates every per-pixel quantity on the colour domain ``(3, *b)``: the
  G-buffer components are broadcast to three channels *before* any arithmetic. A per-pixel
  scalar (``N.L``, ``Att``, ``spec``) is then computed three times per pixel, but the whole
  light loop becomes one vectorised, fused pass. Computing it once on ``(*b)`` and
  broadcasting it to the three channels is slower: XLA CPU will not fuse an expensive op
  (``rsqrt``, ``exp``, ``divide``) into a consumer that reads each element three times, and
  writes it to memory instead; shared by three separate channel planes, it is outlined by the
  fusion emitter into a called function, which LLVM no longer vectorises.
* Derivatives (``jvp``, ``grad``, ``linearize``) come from the same equation evaluated once per
  pixel on ``(1, *b)`` (a custom JVP): there the ``(3, *b)`` layout would triple every
  residual and cotangent, and the backward pass measured 2.5 times slower.
* Forward and reverse mode differentiate that formulation differently (``_linear``): forward
  mode on the whole image (one fused pass), reverse mode tile by tile (``_tiled_vjp``, an
  explicit scan of per-tile VJPs): the backward pass of a whole image is some 190 separate
  loops, each writing a plane to memory; on tiles of ``_TILE`` samples those planes stay in
  cache (1.8 times faster at 1024 x 1024, and the peak memory of a gradient is bounded by the
  tile). Each tile's inputs reach it through the scan's carry (read through the loop index,
  every kernel of the tile stayed scalar code), each light module's lights are one array axis
  (``_stacked_light_group``), and three identities (``_rows``, ``_spread``,
  ``_dot_identity``) turn the reductions of the transpose into dots.
* The image is computed outside JAX's partial evaluation (``_image`` is zero with the
  derivatives; see its docstring): linearised, its light loop had its per-sample planes hoisted
  into memory, 30 times slower per pass.
* In the forward pass and in forward mode, the lights of one module go through a ``lax.scan``
  (the program does not grow with the light count; in reverse mode they are one ``vmap``ped
  axis), ``_LIGHTS_PER_PASS`` lights per iteration, with the per-light term checkpointed. The
  per-sample inputs enter each iteration through an ``optimization_barrier``: otherwise XLA
  hoists the loop-invariant normalisations out of the loop and writes them to memory as
  ``(3, *b)`` arrays, which made 16 lights cost 9 times 4 (benchmarks/shading.py).
"""

from __future__ import annotations

import functools
from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _checks, _fast, _linear, _terms
from ._checks import Rule, as_float, check_rules, is_concrete
from ._compile import top_level_jit
from ._gbuffer import GBuffer
from ._lights import AbstractLight, PointLight, SpotLight, _column
from ._scene import Scene

__all__ = ["shade", "check_scene", "precision"]

_BUFFERS = ("normal", "position", "albedo")

# Lights per iteration of the light loop: the loop body is traced once (the program does not
# grow with the light count), but XLA compiles this many copies of it back to back and fuses
# them into one pass over the pixels. One light per iteration re-reads every per-pixel input
# and the running sum once per light. Compile time grows with this number, not with N.
_LIGHTS_PER_PASS = 4

# Samples per tile of the reverse-mode pass (``_tiled_vjp``): a tile's intermediates stay in
# a core's cache. 8k to 32k measured the same at 1024 x 1024; 64k was 1.4 times slower.
_TILE = 16384

_MATERIAL = ("ka", "kd", "ks", "shininess", "emissive")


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


def _is_map(x: Array | None) -> bool:
    """A per-sample material field ``(..., c)``; scalars and RGB triples are not."""
    return x is not None and x.ndim >= 2


def _check_map(x: Array | None, name: str, batch: tuple[int, ...]) -> None:
    if not _is_map(x):
        return
    try:
        ok = np.broadcast_shapes(tuple(x.shape[:-1]), batch) == batch
    except ValueError:
        ok = False
    if not ok:
        raise ValueError(
            f"{name}: map of shape {tuple(x.shape)} does not broadcast against the G-buffer's "
            f"sample shape {batch}")


class _Pixels(eqx.Module):
    """What the equation reads per sample, on the evaluation domain ``(c, *b)``.

    ``normal`` (unit or 0), ``position``, ``to_eye`` (unit or 0; ``None`` without specular and
    fog) and ``eye_distance`` are plane-vectors / planes; ``ka, kd, ks, shininess, emissive``
    broadcast against ``(3, *b)``.
    """

    normal: _fast.Vec
    position: _fast.Vec
    to_eye: _fast.Vec | None
    eye_distance: Array | None
    ka: Array
    kd: Array
    ks: Array
    shininess: Array
    emissive: Array


class _Samples(eqx.Module):
    """The G-buffer and material as planes and planar arrays, before any arithmetic.

    ``normal`` and ``position``: plane-vectors ``(*b)`` (0 at invalid samples); ``ka, kd, ks,
    shininess, emissive``: planar ``(c, ..., *b)`` or scalars (``kd`` 0 at invalid samples).
    Built once, outside the light loop; ``_pixels`` finishes the job inside it.
    """

    normal: _fast.Vec
    position: _fast.Vec
    eye: Array
    ka: Array
    kd: Array
    ks: Array
    shininess: Array
    emissive: Array


def _samples(scene: Scene, gbuffer: GBuffer, eye: Array, valid: Array) -> _Samples:
    nb = len(gbuffer.shape)

    def components(x):
        # Masked samples never reach the maths: no NaN can leak into values or gradients.
        return tuple(jnp.where(valid, x[..., i], 0) for i in range(3))

    mat = scene.material
    if gbuffer.albedo is not None:
        kd = jnp.where(valid, _planar(gbuffer.albedo, nb), 0)
    else:
        kd = _planar(mat.kd, nb)
    ka, ks, shininess, emissive = (
        _planar(x, nb) for x in (mat.ka, mat.ks, mat.shininess, mat.emissive))
    return _Samples(components(gbuffer.normal), components(gbuffer.position), eye,
                    ka, kd, ks, shininess, emissive)


def _pixels(samples: _Samples, channels: int, with_eye: bool) -> _Pixels:
    """The per-sample inputs of the equation on ``(channels, *b)``.

    Cheap (broadcasts and two normalisations), so it is called inside the light loop's body:
    XLA fuses it into the body's one pass instead of writing ``(3, *b)`` copies of the G-buffer
    to memory for every iteration to read back.
    """
    domain = (channels,) + samples.normal[0].shape
    normal, _ = _fast.unit_and_norm(tuple(_expand(c, domain) for c in samples.normal))
    position = tuple(_expand(c, domain) for c in samples.position)
    to_eye = eye_distance = None
    if with_eye:
        to_eye, eye_distance = _fast.unit_and_norm(
            tuple(samples.eye[i] - position[i] for i in range(3)))
    ka, ks, shininess, emissive = (
        _expand(x, domain) for x in (samples.ka, samples.ks, samples.shininess, samples.emissive))
    return _Pixels(normal, position, to_eye, eye_distance, ka, samples.kd, ks, shininess,
                   emissive)


def _light_group(light: AbstractLight, samples: _Samples, channels: int, specular: str | None,
                 with_eye: bool) -> Array:
    """Sum over one light module's lights, ``(3, *b)``.

    ``N <= _LIGHTS_PER_PASS``: one unrolled pass. Otherwise a ``scan`` over passes of
    ``k = _LIGHTS_PER_PASS`` lights (unrolled inside a pass), then one more unrolled pass over
    the ``N mod k`` remaining lights. Each pass
    builds its :class:`_Pixels` from ``samples`` itself (see ``_pixels``); ``samples`` rides in
    the carry behind an ``optimization_barrier`` so XLA cannot hoist that work out of the loop.

    Used by the forward pass and forward mode; reverse mode uses ``_stacked_light_group``, and
    only the fallback without ``_linear`` transposes this loop. For that backward pass the
    per-light term is ``jax.checkpoint``-ed (recomputed light by light instead of saving ``N``
    copies of every per-pixel intermediate); the running sum is linear and stays outside.
    """
    shape = (3,) + samples.normal[0].shape
    nb = len(shape) - 1

    def contribution(lt, samples):
        px = _pixels(samples, channels, with_eye)
        f = _fast.light_terms(lt, px.normal, px.position, px.to_eye, px.shininess, specular)
        with jax.named_scope("diffuse"):
            direct = _column(lt.diffuse, nb) * px.kd * f.lambert
        if f.spec is not None:
            direct = direct + _column(lt.specular, nb) * px.ks * f.spec
        if f.spot is not None:
            direct = f.spot * direct
        term = _terms.ambient(_column(lt.ambient, nb), px.ka) + direct
        if f.attenuation is not None:
            term = f.attenuation * term
        return jnp.broadcast_to(term, shape)

    contribution = jax.checkpoint(contribution, prevent_cse=False)

    def one_light(carry, lt):
        # The running sum is channel-last, (*b, 3): the pixel loop XLA emits then runs over
        # the channels innermost, and LLVM computes what the three channels share (every
        # per-pixel factor) once per pixel. Channel-first, each channel recomputes it and the
        # two threads split the 3 channels 2:1 (measured 2.5x slower per pass).
        total, smp = carry
        return (total + to_total(contribution(lt, smp)), smp), None

    # Channel-last only for the forward pass (channels=3); the derivative formulation keeps
    # the planar layout its cotangents are computed in.
    last = channels == 3
    to_total = (lambda t: jnp.moveaxis(t, 0, -1)) if last else (lambda t: t)
    from_total = (lambda t: jnp.moveaxis(t, -1, 0)) if last else (lambda t: t)
    zero = jnp.zeros(shape[1:] + shape[:1] if last else shape, samples.normal[0].dtype)
    if light.count <= _LIGHTS_PER_PASS:
        # One pass, no loop: nothing to hoist, and XLA fuses the input slicing in as well.
        total, _ = jax.lax.scan(one_light, (zero, samples), light, unroll=True)[0]
        return from_total(total)

    def one_pass(carry, _):
        # This pass's lights ride in the carry, sliced by the previous iteration (sliced
        # here, the dynamic slices would fuse into the pixel loop).
        total, smp, lts, i = carry
        smp, lts = jax.lax.optimization_barrier((smp, lts))
        (total, smp), _ = jax.lax.scan(one_light, (total, smp), lts, unroll=True)
        nxt = jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, i + 1, keepdims=False), head)
        return (total, smp, nxt, i + 1), None

    k = _LIGHTS_PER_PASS
    full = (light.count // k) * k
    carry = (zero, samples)
    if full:
        passes = full // k
        head = jax.tree.map(lambda a: a[:full].reshape((passes, k) + a.shape[1:]), light)
        first = jax.tree.map(lambda a: jax.lax.dynamic_index_in_dim(a, 0, keepdims=False), head)
        total, smp, _, _ = jax.lax.scan(one_pass, (zero, samples, first, 0), length=passes)[0]
        carry = (total, smp)
    if full < light.count:
        tail = jax.tree.map(lambda a: a[full:], light)
        carry, _ = jax.lax.scan(one_light, carry, tail, unroll=True)
    return from_total(carry[0])


def _stacked_light_group(light: AbstractLight, samples: _Samples, specular: str | None,
                         with_eye: bool) -> Array:
    """``_light_group`` for reverse mode (``channels=1``): the module's lights on an array axis.

    One light's factors (``Att``, ``Spot``, ``lambert``, ``spec``) are ``vmap``ped over all the
    module's lights, ``(N, 1, *b)`` planes, and mixed into the colour domain by contractions
    over the light axis, ``Kd * einsum("lc,l...", I_d, Att Spot lambert)`` and so on. The
    backward pass then has ``(N, T)`` kernels (N times fewer than one light at a time) and no
    loop over the lights: transposed, such a loop reads its saved values through the loop
    index inside every kernel, which LLVM leaves scalar (16 lights: 2.2 s against 0.5 s at
    1024 x 1024). ``_tile_samples`` shrinks the tiles as N grows. The per-sample inputs reach
    the lights through ``_rows``; the light positions, attenuation coefficients, spot falloffs
    and spot cones (``_fast.Cone``: axis and cosines, computed per light first) reach the
    samples through ``_spread``: both broadcasts transpose to dots.
    """
    plane = samples.normal[0].shape
    px = _pixels(samples, 1, with_eye)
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
            cone = jax.tree.map(spread, _fast.spot_cone(lts))
        lts = eqx.tree_at(lambda lt: [getattr(lt, f) for f in fields], lts,
                          [spread(getattr(lts, f)) for f in fields])

    def rows(v):
        return None if v is None else tuple(_rows(c, n) for c in v)

    shin = px.shininess
    shin_axis = None if shin.ndim == 0 else 0
    f = jax.vmap(lambda lt, nrm, pos, eye, shin, cone: _fast.light_terms(
        lt, nrm, pos, eye, shin, specular, cone), in_axes=(0, 0, 0, 0, shin_axis, 0))(
        lts, rows(px.normal), rows(px.position), rows(px.to_eye),
        shin if shin_axis is None else _rows(shin, n), cone)
    mix = functools.partial(jnp.einsum, "lc,l...->c...")
    geometric = f.lambert if f.spot is None else f.spot * f.lambert
    with jax.named_scope("diffuse"):
        direct = px.kd * mix(lts.diffuse, _attenuated(f, geometric)[:, 0])
    if f.spec is not None:
        glossy = f.spec if f.spot is None else f.spot * f.spec
        direct = direct + px.ks * mix(lts.specular, _attenuated(f, glossy)[:, 0])
    if f.attenuation is None:
        ambient = jnp.sum(lts.ambient, 0).reshape((3,) + (1,) * len(plane))
    else:
        ambient = mix(lts.ambient, f.attenuation[:, 0])
    return jnp.broadcast_to(_terms.ambient(ambient, px.ka) + direct, (3,) + plane)


def _attenuated(f: _fast.LightTerms, x: Array) -> Array:
    return x if f.attenuation is None else f.attenuation * x


def _evaluate(scene: Scene, gbuffer: GBuffer, eye: Array, valid: Array, channels: int,
              stacked: bool = False) -> Array:
    """The whole equation, ``(3, *b)`` planar; the per-sample geometry on ``(channels, *b)``.

    ``channels=3`` is the fast forward pass, ``channels=1`` the formulation derivatives are
    taken of (module docstring); with ``stacked`` (reverse mode) the lights of a pass are on
    an array axis (``_stacked_light_group``). ``valid`` (``(*b)`` bool) marks the samples to
    shade.
    """
    batch = gbuffer.shape
    nb = len(batch)
    with_eye = scene.specular is not None or scene.fog is not None
    samples = _samples(scene, gbuffer, eye, valid)
    px = _pixels(samples, channels, with_eye)
    global_ambient = jnp.broadcast_to(scene.global_ambient, (3,))
    with jax.named_scope("emissive"):
        local = px.emissive + _terms.ambient(_column(global_ambient, nb), px.ka)
    for light in scene.lights:
        if stacked:
            local = local + _stacked_light_group(light, samples, scene.specular, with_eye)
        else:
            local = local + _light_group(light, samples, channels, scene.specular, with_eye)
    local = jnp.broadcast_to(local, (3,) + batch)

    if scene.fog is None:
        return jnp.where(valid, local, 0)
    fog_color = jnp.broadcast_to(scene.fog.color, (3,))
    near, far = scene.fog.near, scene.fog.far
    if stacked:
        # As for the lights: the fog's parameters reach the samples through _spread, and S the
        # three channels through _rows, so that their cotangents are dots, not reductions
        # over the tile or over the channels (the latter was 350 us per 16384-sample tile).
        fog_color, near, far = (_spread(x, batch) for x in (fog_color, near, far))
    else:
        fog_color = _column(fog_color, nb)
    s = _terms.fog_factor(px.eye_distance, near, far)
    if stacked:
        s = _rows(s.reshape(batch), 3)
    return jnp.where(valid, _terms.apply_fog(s, local, fog_color), fog_color)


def _unbroadcast(ct: Array, shape: tuple[int, ...]) -> Array:
    """The cotangent of ``broadcast_to(x, ct.shape)`` for ``x`` of ``shape``."""
    lead = ct.ndim - len(shape)
    axes = tuple(range(lead)) + tuple(
        lead + i for i, n in enumerate(shape) if n == 1 and ct.shape[lead + i] != 1)
    return jnp.sum(ct, axes, keepdims=True).reshape(shape) if axes else ct


def _tile_samples(scene: Scene) -> int:
    """Samples per reverse-mode tile: ``_TILE`` up to ``_LIGHTS_PER_PASS`` lights in the largest
    module, fewer beyond, so that a tile's ``(N, T)`` planes stay about as large (with 16 and
    64 lights, a floor of ``_TILE / 16`` and of ``_TILE / 4`` samples measured the same)."""
    most = max([_LIGHTS_PER_PASS] + [light.count for light in scene.lights])
    return max(_TILE // 16, _TILE * _LIGHTS_PER_PASS // most)


def _tiled_vjp(treedef, res: list, diff: list[int], ct: Array) -> list[Array]:
    """Cotangents of the ``diff`` leaves of ``_evaluate(*unflatten(res), 1)`` for the output
    cotangent ``ct`` (``(3, *b)``), computed ``_tile_samples(scene)`` samples at a time.

    An explicit scan over the tiles: each iteration takes the VJP of one tile's equation (its
    forward quantities recomputed there, its intermediates ``(N, T)`` planes that stay in
    cache), emits the cotangents of the tile's per-sample inputs and adds those of the shared
    parameters (lights, scalars) to the carry. Every per-sample array (G-buffer, ``valid``,
    material maps) is flattened, padded with masked samples to whole tiles and cut into tiles.

    Each iteration's inputs ride in the carry, sliced by the iteration before: read through the
    loop index instead, every kernel of the tile loads the index inside its innermost loop and
    LLVM leaves the loop scalar (measured on benchmarks/shading.py's workload: 2x).
    """
    scene, gbuffer, eye, valid = treedef.unflatten(list(res))
    batch = gbuffer.shape
    samples = int(np.prod(batch))
    tile = _tile_samples(scene)
    if samples <= tile:
        _, pullback = jax.vjp(
            lambda *d: _evaluate(*_with(treedef, res, diff, d), 1, True), *[res[i] for i in diff])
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
    per_sample = [getattr(mat, n) for n in _MATERIAL if _is_map(getattr(scene.material, n))]
    per_sample += [getattr(where[1], n) for n in _BUFFERS if getattr(gbuffer, n) is not None]
    per_sample.append(where[3])
    stacked = [cut(res[i][..., None] if i == where[3] else res[i]) for i in per_sample]
    ct_tiles = jnp.moveaxis(
        jnp.pad(ct.reshape(3, samples), [(0, 0), (0, pad)]).reshape(3, tiles, tile), 1, 0)
    stacked.append(ct_tiles)
    tile_diff = [i for i in diff if i in per_sample]
    shared_diff = [i for i in diff if i not in per_sample]

    def take(k):
        k = jnp.minimum(k, tiles - 1)
        return [jax.lax.dynamic_index_in_dim(a, k, keepdims=False) for a in stacked]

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
            sc, gb, e, ok = treedef.unflatten(full)
            return _evaluate(sc, gb, e, ok, 1, True)

        _, pullback = jax.vjp(one_tile, [leaves[i] for i in tile_diff],
                              [leaves[i] for i in shared_diff])
        t_ct, s_ct = pullback(tile_ct)
        acc = [a + b for a, b in zip(acc, s_ct, strict=True)]
        return (acc, take(k + 1), k + 1), t_ct

    zeros = [jnp.zeros_like(res[i]) for i in shared_diff]
    (shared_cts, _, _), tile_cts = jax.lax.scan(body, (zeros, take(0), 0), length=tiles)
    out = dict(zip(shared_diff, shared_cts, strict=True))
    for i, t in zip(tile_diff, tile_cts, strict=True):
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


def _zeros(scene: Scene, gbuffer: GBuffer, eye: Array, valid: Array) -> Array:
    """A ``(3, *b)`` zero image of the dtype the equation computes in, which depends (through
    a ``where`` that is never taken) on one element of every input: under ``vmap`` it is then
    batched whenever the derivatives are, as JAX requires of a custom JVP's outputs."""
    leaves = [x for x in jax.tree.leaves((scene, gbuffer, eye, valid)) if eqx.is_array(x)]
    dtype = jnp.result_type(*[x for x in leaves if eqx.is_inexact_array(x)])
    zero = jnp.zeros((), dtype)
    for x in leaves:
        if x.size:
            zero = jnp.where(False, x.reshape(-1)[0].astype(dtype), zero)
    return jnp.broadcast_to(zero, (3,) + gbuffer.shape)


@eqx.filter_custom_jvp
def _image(scene: Scene, gbuffer: GBuffer, eye: Array, valid: Array) -> Array:
    """Zero, with the derivatives of the equation: ``shade`` adds it to the image computed
    from ``stop_gradient``-ed inputs, so that the image's own computation never meets JAX's
    partial evaluation. Returned by this rule, it was linearised: ``jax.linearize`` / ``grad``
    hoisted the loop-invariant per-sample planes of the light loop out of the scan into
    ``(3, *b)`` arrays in memory, and at 16 lights one pass of the loop took 400 ms instead of
    13 ms (1024 x 1024)."""
    return _zeros(scene, gbuffer, eye, valid)


@_image.def_jvp
def _image_jvp(primals, tangents):
    """Forward mode: the JVP of ``_evaluate(..., 1)`` on the whole image (one fused pass).
    Reverse mode: its transpose is the tile-by-tile VJP of the same equation (``_tiled_vjp``),
    through ``_linear.linear``; JAX would otherwise transpose the whole-image JVP."""
    # The primal output comes from _image itself, not from zeros computed here: a second
    # derivative differentiates this rule, and must meet _image's derivative again.
    primal_out = _image(*primals)
    if not _linear.AVAILABLE:
        _, tangent = eqx.filter_jvp(lambda *a: _evaluate(*a, 1), primals, tuple(tangents))
        return primal_out, tangent
    leaves, treedef = jax.tree.flatten(primals)
    t_leaves = treedef.flatten_up_to(tuple(tangents))
    diff = [i for i, t in enumerate(t_leaves) if t is not None]
    if not diff:
        return primal_out, jnp.zeros_like(primal_out)

    def jvp(res, lin):
        tang = _with(treedef, [None] * len(res), diff, lin)
        return eqx.filter_jvp(lambda *a: _evaluate(*a, 1), treedef.unflatten(list(res)),
                              tuple(tang))[1]

    def vjp(res, ct):
        return tuple(_tiled_vjp(treedef, list(res), diff, ct))

    tangent = _linear.linear(jvp, vjp, tuple(leaves), tuple(t_leaves[i] for i in diff))
    return primal_out, tangent


def precision(*trees) -> tuple[jnp.dtype, jnp.dtype]:
    """``(compute, result)`` dtypes of ``shade`` for these inputs: ``result`` is
    ``jnp.result_type`` of their floating leaves (a weakly typed leaf, such as a Python scalar,
    follows the others); ``compute`` is ``result``, except float32 for float16 and bfloat16
    (their 10 and 7 mantissa bits are too few for the equation's ``rsqrt``, ``exp(p log x)`` and
    sums of lights, and the result is rounded once, at the end)."""
    leaves = [x for x in jax.tree.leaves(trees) if eqx.is_inexact_array(x)]
    result = jnp.dtype(jnp.result_type(*leaves)) if leaves else jnp.dtype(jnp.result_type(float))
    if not jnp.issubdtype(result, jnp.floating):
        raise TypeError(f"shade: expected real floating inputs, got dtype {result}")
    compute = jnp.dtype(jnp.float32) if jnp.finfo(result).bits < 32 else result
    return compute, result


def _cast(tree, dtype):
    return jax.tree.map(lambda x: x.astype(dtype) if eqx.is_inexact_array(x) else x, tree)


def _value_flags(scene: Scene, eye: Array) -> tuple[list[Array], list[str]]:
    """Traced flags and messages for ``eqx.branched_error_if``: every field but the per-sample
    maps (a pass over the image each; checked at construction and, outside transformations,
    by ``shade``) and ``eye`` must be finite. Signs and orderings are checked on concrete
    values only: inside a transformation, finite differences, line searches and solvers
    evaluate the equation just outside its physical range, where it is still finite."""
    fields = {r.name: r.x for r in scene._rules()
              if r.kind in ("finite", "nonnegative") and not _is_map(r.x)}
    rules = [Rule("finite", n, x) for n, x in fields.items()] + [Rule("finite", "shade.eye", eye)]
    msgs = [r.message() if r.name.startswith("shade.") else f"shade: {r.message()}"
            for r in rules]
    return [_checks.violated(r) for r in rules], msgs


@top_level_jit
def _shade(scene: Scene, gbuffer: GBuffer, eye: Array | None, eye_weak: bool, nonfinite: str,
           validate: bool) -> Array:
    compute, result = precision(scene, gbuffer, None if eye_weak else eye)
    scene, gbuffer = _cast((scene, gbuffer), compute)
    eye = jnp.zeros(3, compute) if eye is None else eye.astype(compute)
    flags, msgs = _value_flags(scene, eye) if validate else ([], [])
    batch = gbuffer.shape
    valid = jnp.ones(batch, bool) if gbuffer.mask is None else gbuffer.mask
    buffers = [b for b in (gbuffer.normal, gbuffer.position, gbuffer.albedo) if b is not None]
    finite = [jnp.all(jnp.isfinite(b), axis=-1) for b in buffers]
    if nonfinite == "mask":
        for f in finite:
            valid = valid & f
    else:
        flags += [jnp.any(valid & ~f) for f in finite]
        msgs += [f"shade: gbuffer.{n} has NaN or Inf inside the mask; pass nonfinite='mask' "
                 "to treat such samples as masked" for n in _BUFFERS[: len(buffers)]]
    if flags:
        # Checked on the global ambient, which every image depends on (the check cannot be
        # dead code) and which is small (the conditional it becomes copies three numbers,
        # not a whole buffer, and fuses nothing away).
        bad = jnp.stack(flags)
        checked = eqx.branched_error_if(scene.global_ambient, jnp.any(bad), jnp.argmax(bad),
                                        msgs)
        scene = eqx.tree_at(lambda s: s.global_ambient, scene, checked)
    args = (scene, gbuffer, eye, valid)
    # The value from the fast forward pass, the derivatives from _image (see its docstring).
    value = _evaluate(*jax.tree.map(jax.lax.stop_gradient, args), 3)
    return jnp.moveaxis(value + _image(*args), 0, -1).astype(result)


def shade(
    scene: Scene,
    gbuffer: GBuffer,
    eye: Float[Array, "3"] | None = None,
    *,
    nonfinite: Literal["raise", "mask"] = "raise",
    validate: bool = True,
) -> Float[Array, "*b 3"]:
    """Shade a G-buffer with the lecture's lighting equation.

    Args:
        scene: the lights, material, global ambient, fog and specular model.
        gbuffer: normals, positions, optional albedo (= ``K_d``) and mask, (..., 3) each.
        eye: (3,) eye position in the same space as the scene and G-buffer. The default
            (``None``) is the origin, right for view space (use :class:`Camera` to get there
            from world space). A NumPy or JAX array takes part in the precision (below); a
            Python sequence follows the other inputs.
        nonfinite: what to do with NaN/Inf in the G-buffer inside the mask: ``"raise"`` (an
            error naming the buffer and, outside ``jit``, the number of bad samples) or
            ``"mask"`` (treat those samples as masked out). Either way no NaN reaches the
            image or a gradient.
        validate: check the scene's values where they are used. Outside every
            transformation: the rules its constructors apply (finite, intensities and
            coefficients ``>= 0``, spot angles ordered, fog ``near <= far``; maps included)
            and a finite ``eye``, as a ``ValueError`` naming the field. Inside
            ``jit``/``grad``/``vmap``: every field but the per-sample maps, and ``eye``, must
            be finite (``eqx.error_if``); signs and orderings are not checked there, since
            finite differences and solvers step just outside the physical range. ``fitting``
            passes ``False`` (its trial points are its own business; it checks its start).

    Returns:
        (..., 3) linear RGB radiance. Masked samples are 0, or the fog colour when there is fog.

    Precision (:func:`precision`): the result's dtype is ``jnp.result_type`` of the G-buffer's,
    the scene's and ``eye``'s floating arrays; everything, internal constants included, is
    computed in it, except that float16 and bfloat16 are computed in float32 and rounded once
    at the end. Mixed inputs are cast inside the compiled program (a float32 G-buffer with a
    float64 scene under ``jax_enable_x64`` computes in float64); gradients come back in each
    leaf's own dtype.

    Everything is traced through ``equinox.filter_jit``: the scene's structure (light types and
    counts of modules, fog or not, specular model, attenuation or not) selects the program; its
    array leaves are the differentiable inputs. Called outside any transformation, that program
    is compiled with :func:`difflight.compiler_options`; inside your own ``jax.jit``, pass
    ``compiler_options=difflight.compiler_options()`` to it for the same code.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"shade: scene must be a Scene, got {type(scene).__name__}")
    if not isinstance(gbuffer, GBuffer):
        raise TypeError(f"shade: gbuffer must be a GBuffer, got {type(gbuffer).__name__}")
    if nonfinite not in ("raise", "mask"):
        raise ValueError(f"shade: nonfinite must be 'raise' or 'mask', got {nonfinite!r}")
    eye_weak = eye is not None and not isinstance(eye, jax.Array | np.ndarray)
    if eye is not None:
        eye = as_float(eye, "shade.eye")
        if eye.shape != (3,):
            raise ValueError(f"shade.eye: expected shape (3,), got {tuple(eye.shape)}")
    mat = scene.material
    if (mat.kd is None) == (gbuffer.albedo is None):
        raise ValueError(
            "Material.kd: K_d must come from exactly one place, material.kd or gbuffer.albedo; "
            + ("both were given" if mat.kd is not None else "neither was given"))
    batch = gbuffer.shape
    for name in _MATERIAL:
        _check_map(getattr(mat, name), f"Material.{name}", batch)
    if validate:
        check_scene(scene)
        if eye is not None:
            check_rules([Rule("finite", "shade.eye", eye)])
        # Checked on the host, concrete values need no check in the program: a program
        # without a host callback is also one JAX's persistent compilation cache keeps.
        validate = not all(is_concrete(x) for x in jax.tree.leaves((scene, eye)))
    try:
        return _shade(scene, gbuffer, eye, eye_weak, nonfinite, validate)
    except eqx.EquinoxRuntimeError as err:
        counts = _nonfinite_counts(gbuffer)
        if counts is None or not any(counts.values()):
            raise
        detail = ", ".join(f"gbuffer.{k}: {v} sample(s)" for k, v in counts.items() if v)
        raise ValueError(
            f"shade: NaN or Inf inside the mask ({detail}); pass nonfinite='mask' to treat "
            "such samples as masked") from err


def check_scene(scene: Scene) -> None:
    """Raise ``ValueError`` naming the field if a concrete value of ``scene`` breaks the rules
    its constructors apply (``eqx.tree_at`` can set any value; ``shade`` and ``fitting.fit``
    call this on what they are given). Traced values are skipped (``shade`` checks those inside
    the program)."""
    if not isinstance(scene, Scene):
        raise TypeError(f"check_scene: expected a Scene, got {type(scene).__name__}")
    check_rules(scene._rules())


def _nonfinite_counts(gbuffer: GBuffer) -> dict[str, int] | None:
    """Bad-sample counts per buffer, when the G-buffer is concrete (outside jit)."""
    leaves = [getattr(gbuffer, n) for n in _BUFFERS]
    if not all(x is None or is_concrete(x) for x in leaves + [gbuffer.mask]):
        return None
    mask = None if gbuffer.mask is None else np.asarray(gbuffer.mask)
    counts = {}
    for name, x in zip(_BUFFERS, leaves, strict=True):
        if x is None:
            continue
        bad = ~np.all(np.isfinite(np.asarray(x)), axis=-1)
        if mask is not None:
            bad &= mask
        counts[name] = int(bad.sum())
    return counts
