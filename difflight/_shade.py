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
  mode on the whole image (one fused pass), reverse mode tile by tile (``_tiled_evaluate``):
  the backward pass of a whole image is some 190 separate loops, each writing a plane to
  memory; on tiles of ``_TILE`` samples those planes stay in cache (1.8 times faster at
  1024 x 1024, and the peak memory of a gradient is bounded by the tile). Two identities
  (``_broadcast3``, ``_dot_identity``) then steer how XLA compiles the transpose (1.7 times).
* Lights of one module go through a ``lax.scan`` (the program does not grow with the light
  count), ``_LIGHTS_PER_PASS`` lights per iteration, with the per-light term checkpointed. The
  per-sample inputs enter each iteration through an ``optimization_barrier``: otherwise XLA
  hoists the loop-invariant normalisations out of the loop and writes them to memory as
  ``(3, *b)`` arrays, which made 16 lights cost 9 times 4 (benchmarks/shading.py).
"""

from __future__ import annotations

from typing import Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from . import _fast, _linear, _terms
from ._checks import as_float, is_concrete
from ._gbuffer import GBuffer
from ._lights import AbstractLight, _column
from ._scene import Scene

__all__ = ["shade"]

_BUFFERS = ("normal", "position", "albedo")

# Lights per iteration of the light loop: the loop body is traced once (the program does not
# grow with the light count), but XLA compiles this many copies of it back to back and fuses
# them into one pass over the pixels. One light per iteration re-reads every per-pixel input
# and the running sum once per light. Compile time grows with this number, not with N.
_LIGHTS_PER_PASS = 4

# Samples per tile of the reverse-mode pass (``_tiled_evaluate``): a tile's intermediates stay
# in a core's cache. 8k to 32k measured the same at 1024 x 1024; 64k was 1.4 times slower.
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


# Two identities for the derivative formulation that change only how XLA compiles its
# transpose. Reverse mode transposes every linear op; a broadcast becomes a reduction, and
# XLA CPU runs a reduction over a size-3 axis as a separate library call (~150 us per
# 16384-sample tile, 3 per light), and fuses the computation of a map's cotangent into the
# in-place write of it into the stacked output (strided, unvectorised: ~400 us per tile and
# map). A dot is neither: its operands are materialised and it runs at memory speed. Measured
# on benchmarks/shading.py's workload: forward + gradient 272 -> ~190 ms.


@jax.custom_jvp
def _broadcast3(x: Array) -> Array:
    """A ``(1, *b)`` plane broadcast to ``(3, *b)``; the tangent is ``ones(3, 1) @ dx``."""
    return jnp.broadcast_to(x, (3,) + x.shape[1:])


@_broadcast3.defjvp
def _broadcast3_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return _broadcast3(x), jnp.tensordot(jnp.ones((3, 1), dx.dtype), dx, axes=1)


def _to_channels(x: Array | None) -> Array | None:
    """A per-sample factor ``(1, *b)`` on the colour domain (see ``_broadcast3``)."""
    if x is None or x.ndim == 0 or x.shape[0] != 1:
        return x
    return _broadcast3(x)


@jax.custom_jvp
def _dot_identity(x: Array) -> Array:
    """``x``; the tangent is ``dx @ eye(c)`` (so the cotangent is materialised by a dot)."""
    return x


@_dot_identity.defjvp
def _dot_identity_jvp(primals, tangents):
    (x,), (dx,) = primals, tangents
    return x, jnp.tensordot(dx, jnp.eye(dx.shape[-1], dtype=dx.dtype), axes=1)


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

    The per-light term is ``jax.checkpoint``-ed: a backward pass recomputes it light by light
    instead of saving ``N`` copies of every per-pixel intermediate. The running sum stays
    outside (it is linear: nothing of it needs saving).
    """
    shape = (3,) + samples.normal[0].shape
    nb = len(shape) - 1

    def contribution(lt, samples):
        px = _pixels(samples, channels, with_eye)
        f = _fast.light_terms(lt, px.normal, px.position, px.to_eye, px.shininess, specular)
        if channels == 1:
            f = f._replace(**{k: _to_channels(v) for k, v in f._asdict().items()})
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


def _evaluate(scene: Scene, gbuffer: GBuffer, eye: Array, valid: Array, channels: int) -> Array:
    """The whole equation, ``(3, *b)`` planar; the per-sample geometry on ``(channels, *b)``.

    ``channels=3`` is the fast forward pass, ``channels=1`` the formulation derivatives are
    taken of (module docstring). ``valid`` (``(*b)`` bool) marks the samples to shade.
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
        local = local + _light_group(light, samples, channels, scene.specular, with_eye)
    local = jnp.broadcast_to(local, (3,) + batch)

    if scene.fog is None:
        return jnp.where(valid, local, 0)
    fog_color = _column(jnp.broadcast_to(scene.fog.color, (3,)), nb)
    s = _terms.fog_factor(px.eye_distance, scene.fog.near, scene.fog.far)
    return jnp.where(valid, _terms.apply_fog(s, local, fog_color), fog_color)


def _tiled_evaluate(scene: Scene, gbuffer: GBuffer, eye: Array, valid: Array) -> Array:
    """``_evaluate(..., 1)``, ``_TILE`` samples at a time (a ``lax.map`` over tiles).

    What reverse mode differentiates. Every per-sample array (G-buffer, ``valid``, material
    maps) is flattened, padded with masked samples to whole tiles and cut into tiles; scalars
    and RGB triples are shared by all tiles. Each tile is ``jax.checkpoint``-ed, so the
    backward pass recomputes a tile's forward quantities from its inputs instead of saving
    them: every intermediate of a tile's backward pass is a ``(_TILE,)`` plane that stays in
    cache (on the whole image each was a round trip to memory), and the scan's transpose sums
    the cotangents of the shared parameters tile by tile.
    """
    batch = gbuffer.shape
    samples = int(np.prod(batch))
    if samples <= _TILE:
        return _evaluate(scene, gbuffer, eye, valid, 1)
    tiles = -(-samples // _TILE)
    pad = tiles * _TILE - samples

    def cut(x: Array) -> Array:
        trailing = x.shape[len(batch):] if x.ndim > len(batch) else x.shape[-1:]
        flat = jnp.broadcast_to(x, batch + trailing).reshape((samples,) + trailing)
        if pad:
            flat = jnp.pad(flat, [(0, pad)] + [(0, 0)] * len(trailing))
        return flat.reshape((tiles, _TILE) + trailing)

    mat = scene.material
    names = [n for n in _MATERIAL if _is_map(getattr(mat, n))]
    buffers = [n for n in _BUFFERS if getattr(gbuffer, n) is not None]
    xs = ([cut(getattr(mat, n)) for n in names], [cut(getattr(gbuffer, n)) for n in buffers],
          cut(valid[..., None]))

    @jax.checkpoint
    def one_tile(x):
        maps, bufs, ok = x
        maps = [_dot_identity(m) for m in maps]
        bufs = [_dot_identity(b) for b in bufs]
        sc = eqx.tree_at(lambda s: [getattr(s.material, n) for n in names], scene, maps)
        gb = eqx.tree_at(lambda g: [getattr(g, n) for n in buffers], gbuffer, bufs)
        gb = eqx.tree_at(lambda g: g.mask, gb, None, is_leaf=lambda v: v is None)
        return _evaluate(sc, gb, eye, ok[:, 0], 1)

    out = jax.lax.map(one_tile, xs)  # (tiles, 3, _TILE)
    out = jnp.moveaxis(out, 1, 0).reshape(3, tiles * _TILE)[:, :samples]
    return out.reshape((3,) + batch)


@eqx.filter_custom_jvp
def _image(scene: Scene, gbuffer: GBuffer, eye: Array, valid: Array) -> Array:
    """``_evaluate`` with the fast forward pass and the derivatives of the 1-channel one."""
    return _evaluate(scene, gbuffer, eye, valid, 3)


@_image.def_jvp
def _image_jvp(primals, tangents):
    """Forward mode: the JVP of ``_evaluate(..., 1)`` on the whole image (one fused pass).
    Reverse mode: its transpose is the VJP of the tiled formulation (``_tiled_evaluate``),
    through ``_linear.linear``; JAX would otherwise transpose the whole-image JVP."""
    primal_out = _evaluate(*primals, 3)
    if not _linear.AVAILABLE:
        _, tangent = eqx.filter_jvp(lambda *a: _evaluate(*a, 1), primals, tuple(tangents))
        return primal_out, tangent
    leaves, treedef = jax.tree.flatten(primals)
    t_leaves = treedef.flatten_up_to(tuple(tangents))
    diff = [i for i, t in enumerate(t_leaves) if t is not None]
    if not diff:
        return primal_out, jnp.zeros_like(primal_out)

    def rebuild(res, values):
        full = list(res)
        for i, v in zip(diff, values, strict=True):
            full[i] = v
        return treedef.unflatten(full)

    def jvp(res, lin):
        tang = rebuild([None] * len(res), lin)
        return eqx.filter_jvp(lambda *a: _evaluate(*a, 1), treedef.unflatten(list(res)),
                              tuple(tang))[1]

    def vjp(res, ct):
        _, pullback = jax.vjp(lambda *d: _tiled_evaluate(*rebuild(res, d)),
                              *[res[i] for i in diff])
        return tuple(pullback(ct))

    tangent = _linear.linear(jvp, vjp, tuple(leaves), tuple(t_leaves[i] for i in diff))
    return primal_out, tangent


@eqx.filter_jit
def _shade(scene: Scene, gbuffer: GBuffer, eye: Array, nonfinite: str) -> Array:
    batch = gbuffer.shape
    valid = jnp.ones(batch, bool) if gbuffer.mask is None else gbuffer.mask
    buffers = [b for b in (gbuffer.normal, gbuffer.position, gbuffer.albedo) if b is not None]
    finite = [jnp.all(jnp.isfinite(b), axis=-1) for b in buffers]
    if nonfinite == "mask":
        for f in finite:
            valid = valid & f
    else:
        bad = jnp.stack([jnp.any(valid & ~f) for f in finite])
        msgs = [f"shade: gbuffer.{n} has NaN or Inf inside the mask; pass nonfinite='mask' to "
                "treat such samples as masked" for n in _BUFFERS[: len(buffers)]]
        # Checked on the global ambient, which every image depends on (the check cannot be
        # dead code) and which is small (the conditional it becomes copies three numbers,
        # not a whole buffer, and fuses nothing away).
        checked = eqx.branched_error_if(
            scene.global_ambient, jnp.any(bad), jnp.argmax(bad), msgs)
        scene = eqx.tree_at(lambda s: s.global_ambient, scene, checked)
    return jnp.moveaxis(_image(scene, gbuffer, eye, valid), 0, -1)


def shade(
    scene: Scene,
    gbuffer: GBuffer,
    eye: Float[Array, "3"] = (0.0, 0.0, 0.0),
    *,
    nonfinite: Literal["raise", "mask"] = "raise",
) -> Float[Array, "*b 3"]:
    """Shade a G-buffer with the lecture's lighting equation.

    Args:
        scene: the lights, material, global ambient, fog and specular model.
        gbuffer: normals, positions, optional albedo (= ``K_d``) and mask, (..., 3) each.
        eye: (3,) eye position in the same space as the scene and G-buffer. The default, the
            origin, is right for view space (use :class:`Camera` to get there from world space).
        nonfinite: what to do with NaN/Inf in the G-buffer inside the mask: ``"raise"`` (an
            error naming the buffer and, outside ``jit``, the number of bad samples) or
            ``"mask"`` (treat those samples as masked out). Either way no NaN reaches the
            image or a gradient.

    Returns:
        (..., 3) linear RGB radiance. Masked samples are 0, or the fog colour when there is fog.

    Everything is traced through ``equinox.filter_jit``: the scene's structure (light types and
    counts of modules, fog or not, specular model, attenuation or not) selects the program; its
    array leaves are the differentiable inputs.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"shade: scene must be a Scene, got {type(scene).__name__}")
    if not isinstance(gbuffer, GBuffer):
        raise TypeError(f"shade: gbuffer must be a GBuffer, got {type(gbuffer).__name__}")
    if nonfinite not in ("raise", "mask"):
        raise ValueError(f"shade: nonfinite must be 'raise' or 'mask', got {nonfinite!r}")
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
    try:
        return _shade(scene, gbuffer, eye, nonfinite)
    except eqx.EquinoxRuntimeError as err:
        counts = _nonfinite_counts(gbuffer)
        if counts is None:
            raise
        detail = ", ".join(f"gbuffer.{k}: {v} sample(s)" for k, v in counts.items() if v)
        raise ValueError(
            f"shade: NaN or Inf inside the mask ({detail}); pass nonfinite='mask' to treat "
            "such samples as masked") from err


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
