"""The inverse problem as a residual: observations, the free parameters, and ``r(u)``.

For observations ``o = 1..K`` (a G-buffer, a target image, a mask, a weight, which of the
scene's lights are on) the residual is the concatenation over ``o`` of

    r_o(u) = sqrt(w_o) * m_o * (shade(scene_o(x(u)), gbuffer_o, eye_o) - target_o)

flattened over pixels and channels; ``x(u)`` are the natural values of the free leaves (see
``_params``), ``scene_o`` is the scene with only the light modules ``lights_o`` switched on,
``m_o`` is 1 inside the mask and 0 outside (masked pixels are exact zeros of ``r``).

The Jacobian ``J = dr/du`` (m x n, with n the few free scalars and m the many residuals) is
built in forward mode and handed to the solvers as a dense matrix: the residual carries a
``custom_jvp`` whose rule evaluates ``r`` and ``J`` (:meth:`Problem.jacobian`: one forward pass
per *group* of parameters, so that a tangent only travels the part of the shading graph its
parameters reach) and returns ``J @ du``. Every consumer (``jax.linearize`` in the
Gauss-Newton family, ``jax.grad`` in BFGS / Adam, lineax materialising the operator) reuses
that one matrix. On the 128 x 128, 18-parameter benchmark a Jacobian cost 2.5 ms this way
against 16 ms for ``jax.jacfwd`` of the residual (benchmarks/solvers.py).
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np
from jaxtyping import Array, Float

import difflight as dl

from ._params import FreeLeaf, _Block, build_blocks, resolve_constraints, select_free

__all__ = ["Observation", "Problem", "make_problem"]


class Observation(eqx.Module):
    """One image to fit: what the renderer saw (a G-buffer) and what the camera recorded.

    Args:
        gbuffer: a :class:`difflight.GBuffer` of sample shape ``(H, W)`` (or any ``(...)``).
        target: ``(H, W, 3)`` linear RGB image to match.
        mask: optional ``(H, W)`` booleans: which pixels count. Default: the G-buffer's mask
            (pixels with a surface), or every pixel when it has none. Pass an all-True mask to
            fit the background too (it shades to 0, or to the fog colour).
        weight: ``w >= 0``, a scalar, an ``(H, W)`` map or an ``(H, W, 3)`` map; the residual
            is multiplied by ``sqrt(w)`` (so ``w = 1 / sigma^2`` for pixel noise ``sigma``).
        lights: ``None`` (every light module of the scene lights this observation) or a tuple
            of indices into ``scene.lights``: the modules switched on for this image. The scene
            given to :func:`fitting.fit` holds the lights of *all* observations.
        eye: ``(3,)`` eye position in the shading space (the origin for view space).
        visibility: shadows, as :func:`difflight.shade` takes them (one ``(N_i, *b)`` array
            or ``None`` per light module of the scene this observation is shaded with, i.e.
            of ``Observation.lights``' subset), held fixed during the solve; ``None``: no
            shadows. :func:`fitting.fit` with ``shadows=`` recomputes it between solves.
    """

    gbuffer: dl.GBuffer
    target: Float[Array, "*b 3"]
    scale: Float[Array, "*b 3"]  # sqrt(w) * mask, broadcast to the image
    eye: Float[Array, "3"]
    lights: tuple[int, ...] | None = eqx.field(static=True)
    visibility: tuple | None = None

    def __init__(self, gbuffer, target, *, mask=None, weight=1.0, lights=None, eye=(0.0, 0.0, 0.0),
                 visibility=None):
        if not isinstance(gbuffer, dl.GBuffer):
            raise TypeError(
                f"Observation.gbuffer: expected a difflight.GBuffer, got {type(gbuffer).__name__}")
        batch = gbuffer.shape
        target = np.asarray(target)
        if not np.issubdtype(target.dtype, np.number):
            raise TypeError(f"Observation.target: expected numbers, got dtype {target.dtype}")
        if not np.issubdtype(target.dtype, np.floating):
            raise TypeError(
                f"Observation.target: expected linear radiance as floats, got dtype "
                f"{target.dtype}: an 8- or 16-bit image is sRGB-encoded; read it with "
                "difflight.io.read_image (which decodes sRGB to linear), or convert it "
                "yourself (e.g. image / 255 if it is already linear)")
        if target.shape != batch + (3,):
            raise ValueError(
                f"Observation.target: expected shape {batch + (3,)} to match the G-buffer, got "
                f"{target.shape}")
        if mask is None:
            valid = np.ones(batch, bool) if gbuffer.mask is None else np.asarray(gbuffer.mask)
        else:
            valid = np.asarray(mask)
            if valid.dtype != np.bool_:
                raise TypeError(f"Observation.mask: expected booleans, got dtype {valid.dtype}")
            if valid.shape != batch:
                raise ValueError(f"Observation.mask: expected shape {batch}, got {valid.shape}")
        w = np.asarray(weight, dtype=np.float64)
        try:
            w = np.broadcast_to(w[..., None] if w.shape == batch else w, batch + (3,))
        except ValueError as err:
            raise ValueError(
                f"Observation.weight: expected a scalar, {batch} or {batch + (3,)}, got shape "
                f"{np.shape(weight)}") from err
        if not np.all(np.isfinite(w)) or np.any(w < 0):
            raise ValueError("Observation.weight: must be finite and >= 0")
        bad = ~np.all(np.isfinite(target), axis=-1) & valid
        if np.any(bad):
            raise ValueError(
                f"Observation.target: {int(bad.sum())} pixel(s) with NaN or Inf inside the mask")
        for name in ("normal", "position", "albedo"):
            buf = getattr(gbuffer, name)
            if buf is not None:
                nbad = int((~np.all(np.isfinite(np.asarray(buf)), axis=-1) & valid).sum())
                if nbad:
                    raise ValueError(
                        f"Observation.gbuffer: {name} has {nbad} pixel(s) with NaN or Inf inside "
                        "the mask")
        if not np.any(valid):
            raise ValueError("Observation.mask: no pixel is selected")
        if lights is not None:
            if isinstance(lights, int) or not isinstance(lights, Sequence):
                raise TypeError(
                    "Observation.lights: expected None or a tuple of light indices, got "
                    f"{lights!r}")
            lights = tuple(int(i) for i in lights)
            if len(set(lights)) != len(lights):
                raise ValueError(f"Observation.lights: repeated index in {lights}")
        eye_arr = np.asarray(eye, dtype=np.float64)
        if eye_arr.shape != (3,) or not np.all(np.isfinite(eye_arr)):
            raise ValueError(f"Observation.eye: expected 3 finite numbers, got {eye!r}")
        dtype = jnp.result_type(float)  # the default float: float64 under jax_enable_x64
        self.gbuffer = gbuffer
        self.target = jnp.asarray(np.where(valid[..., None], target, 0), dtype)
        self.scale = jnp.asarray(np.sqrt(w) * valid[..., None], dtype)
        self.eye = jnp.asarray(eye_arr, dtype)
        self.lights = lights
        if visibility is not None:
            if not isinstance(visibility, tuple | list):
                raise TypeError("Observation.visibility: expected a tuple with one array (or "
                                f"None) per light module, got {type(visibility).__name__}")
            visibility = tuple(None if v is None else jax.device_put(np.asarray(v))
                               for v in visibility)
            for i, v in enumerate(visibility):
                if v is not None and tuple(v.shape[1:]) != batch:
                    raise ValueError(f"Observation.visibility[{i}]: expected shape (N, *{batch})"
                                     f" (one plane per light of the module), got {v.shape}")
        self.visibility = visibility

    def render(self, scene: dl.Scene) -> Array:
        """The image this observation predicts for ``scene`` (subclasses, e.g.
        :class:`fitting.MeshObservation`, shade otherwise)."""
        return dl.shade(scene, self.gbuffer, self.eye, visibility=self.visibility,
                        nonfinite="mask", validate=False)

    @property
    def count(self) -> int:
        """Number of residual entries that carry information (masked, non-zero weight)."""
        return int(np.count_nonzero(np.asarray(self.scale)))

    def compacted(self, buckets: bool = True) -> Observation:
        """The same observation over only the samples that carry information, as a flat
        ``(P,)`` G-buffer: shading skips the masked pixels instead of multiplying them by 0.
        (Only valid for scenes without per-pixel material maps.)

        With ``buckets`` the ``P`` samples are padded to :func:`bucket_size` ``(P)`` by
        repeating the last one with ``scale = 0`` and ``target = 0``: their residuals and
        Jacobian rows are exact zeros (the repeated sample shades as finitely as a real one),
        and masks whose counts share a bucket share one compiled solver."""
        keep = np.nonzero(np.any(np.asarray(self.scale) != 0, axis=-1).ravel())[0]
        index = padded_index(keep) if buckets else keep
        gb = self.gbuffer

        def take(x, zero_padding=False):
            # On the host, and device_put rather than jnp.asarray: in jax 0.10 both an eager
            # gather and jnp.asarray of a NumPy array compile a program for each new shape.
            if x is None:
                return None
            a = np.asarray(x).reshape((-1,) + x.shape[gb.normal.ndim - 1:])[index]
            if zero_padding:
                a[keep.size:] = 0
            return jax.device_put(a)

        compact = dl.GBuffer(normal=take(gb.normal), position=take(gb.position),
                             albedo=take(gb.albedo), mask=take(gb.mask))
        out = eqx.tree_at(lambda o: (o.gbuffer, o.target, o.scale), self,
                          (compact, take(self.target, True), take(self.scale, True)),
                          is_leaf=lambda x: x is None)
        if self.visibility is None:
            return out
        # (N, *b) -> (N, P): the light axis stays first, the samples are taken like the rest.
        visibility = tuple(None if v is None else jax.device_put(
            np.asarray(v).reshape(v.shape[0], -1)[:, index]) for v in self.visibility)
        return eqx.tree_at(lambda o: o.visibility, out, visibility, is_leaf=lambda x: x is None)


def bucket_size(count: int) -> int:
    """The padded length of ``count`` compacted samples: the smallest ``m * 2**k >= count``
    with ``8 <= m <= 16`` (eight sizes per octave, at most 1/8 = 12.5 % padding); counts up
    to 16 stay as they are. E.g. 7246 -> 7680 = 15 * 512, 7245..7680 -> 7680."""
    count = int(count)
    if count <= 16:
        return count
    k = count.bit_length() - 4
    return -(-count // (1 << k)) << k  # ceil(count / 2**k) * 2**k


def padded_index(keep: np.ndarray) -> np.ndarray:
    """``keep`` (sample indices) extended to :func:`bucket_size` entries by repeating its last
    index (an empty ``keep`` stays empty)."""
    extra = bucket_size(keep.size) - keep.size
    if extra == 0 or keep.size == 0:
        return keep
    return np.concatenate([keep, np.full(extra, keep[-1], keep.dtype)])


def _as_observations(observations) -> tuple[Observation, ...]:
    if isinstance(observations, Observation):
        return (observations,)
    if isinstance(observations, tuple) and len(observations) == 2 and isinstance(
            observations[0], dl.GBuffer):
        return (Observation(*observations),)
    if not isinstance(observations, Sequence) or isinstance(observations, str):
        raise TypeError(
            "observations: expected an Observation, a (gbuffer, target) pair, or a sequence of "
            f"them, got {type(observations).__name__}")
    out = []
    for i, o in enumerate(observations):
        if isinstance(o, Observation):
            out.append(o)
        elif isinstance(o, tuple) and len(o) == 2 and isinstance(o[0], dl.GBuffer):
            out.append(Observation(*o))
        else:
            raise TypeError(
                f"observations[{i}]: expected an Observation or a (gbuffer, target) pair, got "
                f"{type(o).__name__}")
    if not out:
        raise ValueError("observations: at least one observation is needed")
    return tuple(out)


class Problem(eqx.Module):
    """A fitting problem: ``residual(u)``, the start ``u0``, and the maps back to a scene.

    Build one with :func:`make_problem`. It is a pytree (its arrays are the scene's fixed values,
    the observations and the constraint constants), so one compiled solver serves every problem
    of the same structure: same free fields, shapes and dtypes, same observation layout.
    Calling ``problem(u, args)`` returns ``(residual, None)``, the form optimistix expects.
    """

    scene_leaves: tuple
    treedef: jtu.PyTreeDef = eqx.field(static=True)
    free_index: tuple[int, ...] = eqx.field(static=True)
    blocks: tuple[_Block, ...]
    observations: tuple[Observation, ...]
    jacobian_mode: str = eqx.field(static=True)
    leaves: tuple[FreeLeaf, ...] = eqx.field(static=True)
    jacobian_groups: tuple[tuple[int, ...], ...] = eqx.field(static=True)

    @property
    def size(self) -> int:
        """n, the number of unconstrained scalars."""
        return sum(b.size for b in self.blocks)

    @property
    def residual_count(self) -> int:
        """m, the number of residual entries that carry information."""
        return sum(o.count for o in self.observations)

    def segments(self, u: Float[Array, " n"]) -> list[Array]:
        """``u`` split into the blocks' segments (one per constraint block)."""
        out, start = [], 0
        for block in self.blocks:
            out.append(u[start:start + block.size])
            start += block.size
        return out

    def _natural_from_segments(self, segments: Sequence[Array]) -> list[Array]:
        values: list = [None] * len(self.leaves)
        for block, seg in zip(self.blocks, segments, strict=True):
            for k, v in zip(block.members, block.forward(seg), strict=True):
                values[k] = jnp.reshape(v, self.leaves[k].shape).astype(seg.dtype)
        return values

    def natural(self, u: Float[Array, " n"]) -> list[Array]:
        """The natural (constrained) value of every free leaf, in the order of ``leaves``."""
        return self._natural_from_segments(self.segments(u))

    def unconstrained(self, values: Sequence[Array]) -> Float[Array, " n"]:
        """Inverse of :meth:`natural`: ``u`` from the free leaves' natural values."""
        parts = [b.inverse([values[k] for k in b.members]) for b in self.blocks]
        return jnp.concatenate([jnp.ravel(p) for p in parts])

    def _scene_from(self, values: Sequence[Array]) -> dl.Scene:
        leaves = list(self.scene_leaves)
        for leaf, value in zip(self.leaves, values, strict=True):
            leaves[leaf.index] = value
        return jtu.tree_unflatten(self.treedef, leaves)

    def scene(self, u: Float[Array, " n"]) -> dl.Scene:
        """The scene with the free leaves set from ``u``."""
        return self._scene_from(self.natural(u))

    def u0(self) -> Float[Array, " n"]:
        """The unconstrained start: the inverse map of the scene's current values."""
        return self.unconstrained([self.scene_leaves[leaf.index] for leaf in self.leaves])

    def _residual_from_segments(self, segments: Sequence[Array]) -> Float[Array, " m"]:
        scene = self._scene_from(self._natural_from_segments(segments))
        parts = [(o.scale * (o.render(_lit(scene, o.lights)) - o.target)).ravel()
                 for o in self.observations]
        return jnp.concatenate(parts) if len(parts) > 1 else parts[0]

    def raw_residual(self, u: Float[Array, " n"]) -> Float[Array, " m"]:
        """``r(u)`` without the Jacobian rule (plain JAX differentiation)."""
        return self._residual_from_segments(self.segments(u))

    def residual(self, u: Float[Array, " n"]) -> Float[Array, " m"]:
        """``r(u)``; unless ``jacobian="autodiff"``, its derivatives come from one dense
        forward-mode Jacobian per evaluation point (module doc)."""
        if self.jacobian_mode == "autodiff":
            return self.raw_residual(u)
        return _dense_residual(self, u)

    def jacobian(self, u: Float[Array, " n"]) -> Float[Array, "m n"]:
        """``J = dr/du`` (m x n) in forward mode, one pass per group of ``jacobian_groups``.

        Each pass pushes forward only its group's tangents (the other segments are constants,
        so JAX propagates no tangent along the paths they alone reach): an intensity's tangent
        costs a few multiply-adds, a light position's runs through that light's geometry only.
        One ``jax.jacfwd`` over all of ``u`` instead carries every tangent through every
        operation; grouping was 3-6x faster on the benchmarks (benchmarks/solvers.py).
        """
        return self.jacobian_and_residual(u)[0]

    def jacobian_and_residual(self, u: Float[Array, " n"]) -> tuple[Array, Array]:
        """``(J, r)`` together (the residual is the first pass's primal output)."""
        segs = self.segments(u)
        columns: list = [None] * len(segs)
        residual = None
        groups = ((tuple(range(len(segs))),) if self.jacobian_mode == "dense"
                  else self.jacobian_groups)
        for group in groups:
            def partial(own, group=group):
                full = list(segs)
                for b, seg in zip(group, own, strict=True):
                    full[b] = seg
                r = self._residual_from_segments(full)
                return r, r

            jac, r = jax.jacfwd(partial, has_aux=True)([segs[b] for b in group])
            residual = r if residual is None else residual
            for b, col in zip(group, jac, strict=True):
                columns[b] = col
        return jnp.concatenate(columns, axis=1), residual

    def __call__(self, u, args=None):
        return self.residual(u), None


def _lit(scene: dl.Scene, lights: tuple[int, ...] | None) -> dl.Scene:
    if lights is None:
        return scene
    return eqx.tree_at(lambda s: s.lights, scene, tuple(scene.lights[i] for i in lights))


@jax.custom_jvp
def _dense_residual(problem: Problem, u: Array) -> Array:
    return problem.raw_residual(u)


def _is_zero(t) -> bool:
    return isinstance(t, jax.custom_derivatives.SymbolicZero)


def _dense_residual_jvp(primals, tangents):
    problem, u = primals
    d_problem, du = tangents
    if _is_zero(du):
        r = problem.raw_residual(u)
        dr = jnp.zeros_like(r)
    else:
        jac, r = problem.jacobian_and_residual(u)
        dr = jac @ du
    if not all(_is_zero(t) for t in jtu.tree_leaves(d_problem, is_leaf=_is_zero)):
        # Someone differentiates with respect to the data (targets, fixed values): exact, slow.
        d_problem = jtu.tree_map(lambda t, p: jnp.zeros_like(p) if _is_zero(t) else t,
                                 d_problem, problem, is_leaf=_is_zero)
        dr = dr + jax.jvp(lambda p: p.raw_residual(u), (problem,), (d_problem,))[1]
    return r, dr


_dense_residual.defjvp(_dense_residual_jvp, symbolic_zeros=True)


def make_problem(scene: dl.Scene, observations, free, *, constraints=None,
                 jacobian: str = "grouped", compact: bool = True,
                 buckets: bool = False) -> Problem:
    """Resolve ``free``, the constraints and the observations into a :class:`Problem`.

    Args:
        scene: the initial :class:`difflight.Scene`, holding the lights of all observations.
        observations: an :class:`Observation`, a ``(gbuffer, target)`` pair, or a sequence.
        free: ``lambda s: (s.material.kd, s.lights[0].position, ...)``: the leaves to fit.
        constraints: overrides of the default constraints (``fitting._params`` docstring),
            ``{key: constraint}`` with key a field name (``"kd"``), a path
            (``"lights[0].diffuse"``) or a function (``lambda s: s.material.kd``) and the
            constraint a name (``"none"``, ``"positive"``, ``"at_least_one"``,
            ``"unit_interval"``, ``"unit_vector"``, ``"cone"``, ``"fog_range"``) or a
            :class:`fitting.AbstractConstraint` (``Positive(lower)``, ``Interval(lo, hi)``).
        jacobian: how derivatives of the residual are formed. ``"grouped"`` (default): the
            dense forward-mode Jacobian, one pass per parameter group (module doc);
            ``"dense"``: the same from one ``jax.jacfwd`` over all parameters; ``"autodiff"``:
            no rule, JAX differentiates the renderer wherever a solver asks (for very many
            free parameters, where an m x n matrix would not fit); ``"auto"``: ``"dense"`` when
            the compacted residual count times the parameter count is at most
            :data:`AUTO_DENSE_MAX`, else ``"grouped"`` (see there: fewer seconds of tracing
            per new process against more per step).
        compact: shade only the samples inside the masks (a flat G-buffer of the valid pixels;
            about 1/3 fewer samples on the built-in scene). Ignored, with the same result, when
            the material has per-pixel maps.
        buckets: pad each compacted observation to :func:`bucket_size` samples of weight 0
            (at most 12.5 % more): a new mask with a count in the same bucket reuses the
            compiled solver. The solution is the same (zero rows add nothing to ``J^T J`` or
            ``r^T r``) up to the order of the floating-point sums.
            Off by default: in float32 the padding changes the order of the Jacobian's sums,
            and near float32 resolution the solver's path with it (benchmarks/solvers.py's
            demo problem: 22 LM steps with the padding, 12 without, same final error).
    """
    if not isinstance(scene, dl.Scene):
        raise TypeError(f"scene: expected a difflight.Scene, got {type(scene).__name__}")
    if jacobian not in ("grouped", "dense", "autodiff", "auto"):
        raise ValueError(
            f"jacobian: expected 'grouped', 'dense', 'autodiff' or 'auto', got {jacobian!r}")
    # A MeshObservation keeps its mesh for fit's routing only: the residual never reads it, and
    # its static faces would make the problem's programs indescribable to the export cache.
    obs = tuple(eqx.tree_at(lambda o: o.mesh, o, None) if getattr(o, "mesh", None) is not None
                else o for o in _as_observations(observations))
    for i, o in enumerate(obs):
        if o.lights is not None:
            bad = [j for j in o.lights if not 0 <= j < len(scene.lights)]
            if bad:
                raise ValueError(
                    f"observations[{i}].lights: indices {bad} out of range for a scene with "
                    f"{len(scene.lights)} light module(s)")
        if (scene.material.kd is None) == (o.gbuffer.albedo is None):
            raise ValueError(
                f"observations[{i}].gbuffer: K_d must come from exactly one of material.kd and "
                "gbuffer.albedo")
        if o.visibility is not None:
            try:
                dl.check_visibility(o.visibility, _lit(scene, o.lights), o.gbuffer.shape)
            except (TypeError, ValueError) as err:
                raise type(err)(f"observations[{i}].{err}") from None
    dl.check_scene(scene)
    leaves, _, scene_leaves, treedef = select_free(scene, free)
    cons = resolve_constraints(scene, leaves, constraints)
    with_path, _ = jtu.tree_flatten_with_path(scene)
    with_index = {tuple(p): i for i, (p, _) in enumerate(with_path)}
    blocks = build_blocks(leaves, cons, scene_leaves, with_index)
    # Blocks may reorder leaves (a cone takes inner before outer): keep the block order for u.
    dtypes = {jnp.result_type(scene_leaves[leaf.index]) for leaf in leaves}
    if len(dtypes) > 1:
        raise TypeError(f"free: the free leaves mix dtypes {sorted(map(str, dtypes))}")
    dtype = dtypes.pop()
    mat = scene.material
    has_maps = any(x is not None and jnp.ndim(x) >= 2
                   for x in (mat.ka, mat.kd, mat.ks, mat.shininess, mat.emissive))
    if compact and not has_maps:
        obs = tuple(o.compacted(buckets) for o in obs)
    obs = tuple(jtu.tree_map(lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating)
                             else x, o) for o in obs)
    if jacobian == "auto":
        entries = sum(int(np.prod(o.target.shape)) for o in obs) * sum(b.size for b in blocks)
        jacobian = "dense" if entries <= AUTO_DENSE_MAX else "grouped"
    return Problem(scene_leaves=tuple(scene_leaves), treedef=treedef,
                   free_index=tuple(leaf.index for leaf in leaves), blocks=blocks,
                   observations=obs, jacobian_mode=jacobian, leaves=tuple(leaves),
                   jacobian_groups=_jacobian_groups(blocks, leaves))


#: ``jacobian="auto"`` uses one forward pass (``"dense"``) up to this many Jacobian entries
#: (residuals x parameters), else one per parameter group (``"grouped"``). Tracing each group's
#: pass is paid once per process and structure (the persistent cache keeps compiled programs,
#: not traces); each pass carries only its group's tangents at run time. Measured on the
#: 96 x 128 demo (23 040 x 23 = 5.3e5 entries, 5 groups, 12 steps, warm cache, load 6-9):
#: the first fit's call 4.1-7.8 s dense against 6.4-13.4 s grouped, its solve 0.2 s longer.
#: At 4x the demo's entries the extra solve time is about a third of the tracing saved.
AUTO_DENSE_MAX = 1 << 21


# Fields that enter the image only as factors of the final sums: their tangents are cheap.
_LINEAR_FIELDS = frozenset({"ambient", "diffuse", "specular", "global_ambient", "emissive",
                            "ka", "kd", "ks", "color"})


def _jacobian_groups(blocks, leaves) -> tuple[tuple[int, ...], ...]:
    """Blocks grouped for :meth:`Problem.jacobian`: all linear factors (intensities and
    material coefficients) together, the geometry of each light module together (position,
    direction, cone, falloff, attenuation), and everything else (shininess, fog distances)."""
    groups: dict = {}
    for b, block in enumerate(blocks):
        leaf = leaves[block.members[0]]
        head = leaf.path[0] if leaf.path else None
        if leaf.field in _LINEAR_FIELDS:
            key = ("linear",)
        elif isinstance(head, jtu.GetAttrKey) and head.name == "lights" and len(leaf.path) > 1:
            key = ("light", leaf.path[1])
        else:
            key = ("other",)
        groups.setdefault(key, []).append(b)
    return tuple(tuple(g) for g in groups.values())
