"""Per-vertex and per-texel material fields on meshes: ``fit_mesh_maps``.

The problem
-----------
Mesh observations (:class:`fitting.MeshObservation`: a rasterized mesh, its camera, a target,
a shading model) and a scene whose material has per-vertex arrays ``(V, c)`` or
:class:`difflight.Texture` s ``(h, w, c)`` among its fields. ``free=`` (the equinox ``tree_at``
idiom, as for :func:`fitting.fit_maps`) selects which of them are unknowns, e.g.
``free=lambda s: (s.material.kd, s.material.shininess)``, plus optionally a few *globals*
(scalar or RGB material fields, light parameters: ``s.lights[0].position``). The cost is

    F = sum_o sum_{p, c} w_opc (I_opc(theta) - T_opc)^2

over the pixels of each observation's mask (weights as :class:`fitting.Observation` has them;
no 1/2, no prior). Bounds by field name, as in the maps fit: kd in [0, 1], shininess >= 1,
ks, ka, emissive and light colours >= 0, positions free.

Structure: J = S_out D S_in
---------------------------
Each observation shades N_s *samples*: its pixels (``"phong"``), the mesh's vertices
(``"gouraud"``) or its faces (``"flat"``). A field's value at a sample is a fixed sparse blend of
its unknowns (``S_in``: the 3 barycentric corners of the pixel's face, the vertex itself, the
face's 3 corners with weight 1/3, or the 4 bilinear texels at the sample's uv), each sample's
colour depends on its own values only (``D``: block diagonal, one 3 x K block per sample, K the
free channels), and each pixel is a fixed blend of sample colours (``S_out``: the identity, the
barycentric blend of the face's vertex colours, the face's colour). So

    J = diag(sqrt(w)) S_out D S_in,

a sparse matrix with ``3 n_o t K`` entries per pixel (n_o = 1 or 3 samples read, t = 1, 3 or 4
taps), and ``J^T J`` has the sparsity of the mesh's adjacency (vertices sharing a face; texels
sharing a footprint). ``D`` costs **K forward JVPs** of ``shade`` on the samples (the comb trick
of ``fit_maps``: the tangent "channel k at every sample" returns, at sample s, column k of its
block), so a Jacobian costs about K renders whatever V is; the dense Jacobian of
:func:`fitting.fit` costs one JVP per unknown (3 V for kd). Globals add G dense columns (one
JVP each).

The solver
----------
Levenberg-Marquardt in physical coordinates: ``(J^T J + lambda diag(J^T J)) dx = -J^T r``,
Nielsen's damping update, candidates projected onto the bounds (unknowns on a bound that the
gradient pushes outwards are held for that step: projected Newton), a step accepted when the
cost falls. The linear system is solved either

* ``linear_solver="direct"``: ``J`` assembled as a SciPy CSC matrix, ``J^T J`` formed and
  factorised (SuperLU) on the host; or
* ``linear_solver="cg"``: matrix-free in JAX, ``x -> J^T (J x)`` by two segment sums over the
  entries, conjugate gradients with the exact Jacobi preconditioner ``diag(J^T J)``.

Which is faster is measured in ``benchmarks/mesh_maps.py`` (README). The step tolerance is
fit_maps's: converged when every active unknown's proposed step satisfies
``|dx| <= atol + rtol |x|`` (default ``0.1 sqrt(eps)``), or when the predicted decrease is
below ``4 eps`` of the cost plus ``eps^2 sum w T^2`` (the rounding floor of the residuals).

Units no pixel sees
-------------------
An unknown whose Jacobian column is zero (``diag(J^T J) <= eps^2 max diag``) is **held at its
initial value** and left out of the linear system: a vertex behind the mesh or outside every
view, a texel no visible uv footprint reaches, or a seen vertex whose kd has no effect (no
light reaches it). :class:`MeshMapsResult` reports, per field and unit, ``observed`` (some
pixel with non-zero weight reads it, the structural statement), ``held`` (the solver did not
move it), ``column_norm`` (``sqrt(diag(J^T J))`` per channel at the solution: how much
radiance a unit change makes) and ``determined`` (its direction lies outside the null space of
the active Jacobian). A unit can be seen and still undetermined: on a 642-vertex icosphere at
88 x 72 pixels, 2 of the 192 fitted vertices are each read by one pixel only, with weight 0.15
to 0.2 beside two better-seen vertices; the data fix a combination, not each value, and the
solver returns one of the exact solutions (damped: near the start).
"""

from __future__ import annotations

import functools
import time
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Literal

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

import difflight as dl

from ._errors import FitError
from ._mesh_maps_setup import (
    Field,
    ObsData,
    as_observations,
    bounds_of,
    check_targets,
    layout,
    observation_data,
    pattern,
    picked_leaves,
    reached_channels,
    values_at,
)

if TYPE_CHECKING:
    import scipy.sparse

__all__ = ["fit_mesh_maps", "MeshMapsResult", "MeshMapsRESULTS", "mesh_maps_jacobian"]

LINEAR_SOLVERS = ("direct", "cg")


# ------------------------------------------------------------------------------------------------
# the model
# ------------------------------------------------------------------------------------------------


class _Problem(eqx.Module):
    scene: dl.Scene
    fixed: tuple  # per field: its (units, c) values in the scene (initial values when free)
    data: tuple  # ObsData per observation
    fields: tuple = eqx.field(static=True)
    globals_: tuple = eqx.field(static=True)
    n_units: int = eqx.field(static=True)
    n_globals: int = eqx.field(static=True)

    def field_values(self, theta: Array) -> list[Array]:
        return [values_at(theta, f) if f.free else v
                for f, v in zip(self.fields, self.fixed, strict=True)]

    def with_globals(self, theta: Array) -> dl.Scene:
        if not self.globals_:
            return self.scene
        flat, treedef = jax.tree_util.tree_flatten(self.scene)
        for g in self.globals_:
            flat[g.index] = theta[g.offset:g.offset + g.size].reshape(g.shape).astype(
                flat[g.index].dtype)
        return jax.tree_util.tree_unflatten(treedef, flat)


def _at_samples(o: ObsData, values: Sequence[Array]) -> list[Array]:
    """Each field at the observation's samples: ``sum_t weight[s, t] theta[index[s, t]]``."""
    return [jnp.sum(w[..., None] * v[i], axis=-2) for v, (i, w) in zip(values, o.taps,
                                                                        strict=True)]


def _sample_colours(problem: _Problem, o: ObsData, scene: dl.Scene,
                    sampled: Sequence[Array]) -> Array:
    """(N_s, 3): ``shade`` of the samples with the fields' sampled values."""
    if problem.fields:
        scene = eqx.tree_at(lambda s: tuple(getattr(s.material, f.name) for f in problem.fields),
                            scene, tuple(sampled))
    if o.lights is not None:
        scene = eqx.tree_at(lambda s: s.lights, scene, tuple(scene.lights[i] for i in o.lights))
    return dl.shade(o.view.transform(scene), o.gbuffer, o.eye, visibility=o.visibility,
                    nonfinite="mask", validate=False)


def _background(scene: dl.Scene, dtype) -> Array:
    return (jnp.zeros((3,), dtype) if scene.fog is None
            else jnp.broadcast_to(jnp.asarray(scene.fog.color, dtype), (3,)))


def _pixel_residual(o: ObsData, colours: Array, scene: dl.Scene) -> Array:
    """(P, 3) ``sqrt(w) (S_out colours + background - target)``."""
    image = jnp.sum(o.out_weight[..., None] * colours[o.out_index], axis=-2)
    image = image + o.background_weight[:, None] * _background(scene, image.dtype)
    return o.scale * (image - o.target)


def _residual(problem: _Problem, theta: Array) -> Array:
    scene = problem.with_globals(theta)
    values = problem.field_values(theta)
    parts = [_pixel_residual(o, _sample_colours(problem, o, scene, _at_samples(o, values)),
                             scene).ravel() for o in problem.data]
    return jnp.concatenate(parts)


def _local_blocks(problem: _Problem, o: ObsData, scene: dl.Scene, sampled: list[Array]
                  ) -> list[list[Array]]:
    """D: for each free field and channel, the (N_s, 3) derivative of every sample's colour
    with respect to that channel of its own value (one JVP with the comb tangent)."""
    free = [i for i, f in enumerate(problem.fields) if f.free]

    def colours(free_values):
        full = list(sampled)
        for i, v in zip(free, free_values, strict=True):
            full[i] = v
        return _sample_colours(problem, o, scene, full)

    primal = tuple(sampled[i] for i in free)
    _, lin = jax.linearize(colours, primal)
    out = []
    for i, f in zip(free, (problem.fields[i] for i in free), strict=True):
        per_channel = []
        for ch in range(f.channels):
            tangent = tuple(jnp.zeros_like(p) for p in primal)
            k = free.index(i)
            tangent = tangent[:k] + (tangent[k].at[:, ch].set(1),) + tangent[k + 1:]
            per_channel.append(lin(tangent))
        out.append(per_channel)
    return out


@eqx.filter_jit
def _linearize(problem: _Problem, theta: Array) -> tuple[Array, Array]:
    """The residual (M,) and the values of the sparse Jacobian's entries, in
    :func:`_mesh_maps_setup.pattern`'s order (per observation, free field, channel; then the
    dense global columns)."""
    scene = problem.with_globals(theta)
    values = problem.field_values(theta)
    residuals, entries = [], []
    for o in problem.data:
        sampled = _at_samples(o, values)
        residuals.append(_pixel_residual(o, _sample_colours(problem, o, scene, sampled),
                                         scene).ravel())
        blocks = _local_blocks(problem, o, scene, sampled)
        free_taps = [t for f, t in zip(problem.fields, o.taps, strict=True) if f.free]
        free_fields = [f for f in problem.fields if f.free]
        for f, per_channel, (_, weight) in zip(free_fields, blocks, free_taps, strict=True):
            tw = weight[o.out_index]  # (P, n_o, t)
            for ch, d in enumerate(per_channel):
                reach = reached_channels(f, ch)
                ds = jnp.moveaxis(d[o.out_index], -1, 1)[:, reach]  # (P, 1 or 3, n_o)
                v = (o.scale[:, reach, None, None] * o.out_weight[:, None, :, None]
                     * ds[..., None] * tw[:, None])
                entries.append(v.ravel())
    r = jnp.concatenate(residuals)
    if problem.n_globals:
        n = problem.n_units

        def of_globals(tg):
            return _residual(problem, jnp.concatenate([theta[:n], tg]))

        _, lin = jax.linearize(of_globals, theta[n:])
        eye = jnp.eye(problem.n_globals, dtype=theta.dtype)
        entries.extend(lin(e) for e in eye)
    return r, jnp.concatenate(entries)


_residual_jit = eqx.filter_jit(_residual)


# ------------------------------------------------------------------------------------------------
# linear algebra: the damped normal equations on the active unknowns
# ------------------------------------------------------------------------------------------------


def _segment(values, ids, n):
    return jax.ops.segment_sum(values, ids, num_segments=n, indices_are_sorted=False)


@jax.jit
def _gradient_and_diagonal(vals, rows, cols, r, diag_like):
    n = diag_like.shape[0]
    return _segment(vals * r[rows], cols, n), _segment(vals * vals, cols, n)


@functools.partial(jax.jit, static_argnames=("m", "max_steps"))
def _cg_solve(vals, rows, cols, grad, diag, active, lam, rtol, *, m, max_steps):
    """``(J^T J + lam diag) dx = -grad`` on the active unknowns, matrix-free: ``J x`` and
    ``J^T y`` are segment sums over the entries; CG preconditioned by ``(1 + lam) diag``."""
    n = diag.shape[0]
    act = active.astype(vals.dtype)
    d = jnp.where(active, diag, 1.0)

    def normal(x):
        x = x * act
        jx = _segment(vals * x[cols], rows, m)
        return act * (_segment(vals * jx[rows], cols, n) + lam * d * x)

    x, _ = jax.scipy.sparse.linalg.cg(normal, -grad * act, tol=rtol, maxiter=max_steps,
                                      M=lambda v: v / ((1 + lam) * d))
    return x * act


@functools.partial(jax.jit, static_argnames=("m",))
def _apply(vals, rows, cols, x, *, m):
    """``J x`` (m,)."""
    return _segment(vals * x[cols], rows, m)


class _Direct:
    """The normal matrix of the current linearisation, assembled once per linearisation
    (SciPy CSC), solved with SuperLU for each damping."""

    def __init__(self, vals, rows, cols, m, n, active):
        import scipy.sparse  # here, not at import: `import fitting` stays ~0.1 s quicker

        self.index = np.flatnonzero(active)
        j = scipy.sparse.csc_matrix((vals, (rows, cols)), shape=(m, n))[:, self.index]
        self.normal = (j.T @ j).tocsc()
        self.diag = self.normal.diagonal()

    def solve(self, grad, lam, n):
        import scipy.sparse.linalg

        a = self.normal + scipy.sparse.diags(lam * self.diag, format="csc")
        dx = np.zeros(n)
        dx[self.index] = scipy.sparse.linalg.splu(a).solve(-np.asarray(grad)[self.index])
        return dx


def _null_overlap(vals, rows, cols, m, n, active) -> np.ndarray:
    """(n,) ``|P_null e_i|``: how much of unknown i's direction lies in the null space of the
    Jacobian's active columns (dense eigendecomposition of ``J^T J`` in float64; eigenvalues
    below ``10 n eps lambda_max`` count as zero). 0: determined; 1: free along a null
    direction by itself; in between: only a combination with other unknowns is determined."""
    import scipy.sparse

    index = np.flatnonzero(active)
    j = scipy.sparse.csc_matrix((np.asarray(vals, np.float64), (rows, cols)), shape=(m, n))
    a = (j[:, index].T @ j[:, index]).toarray()
    ev, vec = np.linalg.eigh(a)
    null = ev <= 10 * len(index) * np.finfo(np.float64).eps * max(ev.max(initial=0.0), 0.0)
    out = np.zeros(n)
    out[index] = np.sqrt(np.sum(vec[:, null] ** 2, axis=1))
    return out


# ------------------------------------------------------------------------------------------------
# the result
# ------------------------------------------------------------------------------------------------


class MeshMapsRESULTS(eqx.Enumeration):
    """How a :func:`fit_mesh_maps` solve ended (``MeshMapsResult.result``)."""

    successful = ""
    max_steps_reached = (
        "fit_mesh_maps: the solve did not converge within max_steps; raise max_steps or pass "
        "throw=False to get the last iterate (see MeshMapsResult.converged)")
    stalled = (
        "fit_mesh_maps: the solve stalled: the Levenberg-Marquardt damping reached its cap "
        "(1e12) with no step accepted while the steps were not small; the last accepted "
        "iterate is not a converged solution")
    linear_solve_failed = (
        "fit_mesh_maps: the linear solve of a step gave non-finite values; the last accepted "
        "iterate is returned (pass throw=False to get it)")


class MeshMapsResult(eqx.Module):
    """The result of :func:`fit_mesh_maps`.

    Attributes:
        scene: the scene with the fitted values in the free fields (a free texture keeps its
            wrap mode, with fitted texels).
        params: the fitted free leaves, physical values, in the order ``free`` returned them
            (a texture's texels ``(h, w, c)``, a per-vertex array ``(V, c)``, globals as shaped).
        observed: per free per-unit field name, ``(V,)`` or ``(h, w)`` bool: some pixel with
            non-zero weight reads the unit (through its face's corners, or a bilinear tap).
        held: the same shapes: the unit's Jacobian columns were zero at the final iterate
            (unobserved, or observed but without effect, e.g. kd where no light reaches), so the
            solver held it at its initial value.
        column_norm: per field ``(V, c)`` or ``(h, w, c)``: ``sqrt(diag(J^T J))`` at the
            solution, the radiance (weighted, summed over pixels) that a unit change of that
            channel makes.
        determined: per field ``(V,)`` or ``(h, w)`` bool, or ``None`` when not computed
            (``identifiability``): the unit moved (not held) and every channel's direction
            lies outside the null space of the Jacobian to 1e-6 (``|P_null e| <= 1e-6``). A
            seen unit that is *not* determined is fixed by the data only in combination with
            its neighbours (e.g. two vertices read by the same single pixel): its fitted value
            is one of many that reproduce the images.
        cost, data_cost: the final cost F (no prior, so the two are equal; as ``MapsResult``).
        iterations: Levenberg-Marquardt iterations (linearisations accepted or rejected).
        converged, result, message: as :class:`fitting.MapsResult`.
        linear_solver: ``"direct"`` or ``"cg"``.
        seconds: wall-clock time of the solve (after the inputs were prepared).
    """

    scene: dl.Scene
    params: tuple
    observed: dict
    held: dict
    column_norm: dict
    determined: dict | None
    cost: Float[Array, ""]
    data_cost: Float[Array, ""]
    iterations: int
    converged: bool
    result: MeshMapsRESULTS
    linear_solver: str = eqx.field(static=True)
    seconds: float = eqx.field(static=True)

    @property
    def message(self) -> str:
        """Why the solve ended, in words ("" when it converged)."""
        return MeshMapsRESULTS[self.result]

    def report(self) -> str:
        """A few lines: the outcome, the cost, and per field how many units were observed and
        how many were held at their initial values."""
        lines = [f"fit_mesh_maps ({self.linear_solver}): "
                 + ("converged" if self.converged else f"NOT converged: {self.message}")
                 + f" in {self.iterations} iterations, {self.seconds:.3g} s; "
                 f"cost {float(self.cost):.6g}"]
        for name, seen in self.observed.items():
            seen, held = np.asarray(seen), np.asarray(self.held[name])
            kind = "texels" if seen.ndim == 2 else "vertices"
            line = (f"  material.{name}: {seen.size} {kind}, {int(seen.sum())} observed, "
                    f"{int(held.sum())} held at their initial values "
                    f"({int((held & ~seen).sum())} unobserved, {int((held & seen).sum())} "
                    "observed but without effect)")
            if self.determined is not None:
                moved = int((~held).sum())
                det = int(np.asarray(self.determined[name]).sum())
                line += f"; of the {moved} fitted, {det} determined, {moved - det} only in " \
                        "combination with others"
            lines.append(line)
        return "\n".join(lines)


# ------------------------------------------------------------------------------------------------
# building the problem
# ------------------------------------------------------------------------------------------------


def _field_array(scene: dl.Scene, f: Field) -> Array:
    x = getattr(scene.material, f.name)
    x = x.texels if f.texture else x
    return x.reshape(f.units, f.channels)


def _build(scene, mesh, observations, free):
    if not isinstance(scene, dl.Scene):
        raise TypeError(f"fit_mesh_maps.scene: expected a difflight.Scene, got "
                        f"{type(scene).__name__}")
    if not isinstance(mesh, dl.Mesh):
        raise TypeError(f"fit_mesh_maps.mesh: expected a difflight.Mesh, got "
                        f"{type(mesh).__name__}")
    obs = as_observations(observations)
    fields, globals_, n_units, n_globals = layout(free, scene, mesh)
    for i, o in enumerate(obs):
        if o.lights is not None and any(not 0 <= j < len(scene.lights) for j in o.lights):
            raise ValueError(f"fit_mesh_maps.observations[{i}].lights: {o.lights} indexes "
                             f"beyond the scene's {len(scene.lights)} light modules")
    flat = jax.tree_util.tree_leaves(scene)
    dtype = jnp.result_type(*[_field_array(scene, f) for f in fields if f.free],
                            *[flat[g.index] for g in globals_])
    data = tuple(observation_data(i, o, mesh, fields, dtype) for i, o in enumerate(obs))
    check_targets(data)
    fixed = tuple(_field_array(scene, f).astype(dtype) for f in fields)
    problem = _Problem(scene=scene, fixed=fixed, data=data, fields=fields, globals_=globals_,
                       n_units=n_units, n_globals=n_globals)
    theta0 = jnp.concatenate(
        [fixed[i].ravel() for i, f in enumerate(fields) if f.free]
        + [flat[g.index].astype(dtype).ravel() for g in globals_])
    lo = np.concatenate([np.full(f.size, bounds_of(f.name)[0]) for f in fields if f.free]
                        + [np.full(g.size, bounds_of(g.field)[0]) for g in globals_])
    hi = np.concatenate([np.full(f.size, bounds_of(f.name)[1]) for f in fields if f.free]
                        + [np.full(g.size, bounds_of(g.field)[1]) for g in globals_])
    return problem, theta0, lo, hi, pattern(data, fields, n_units, n_globals)


def _unpack(problem: _Problem, theta: Array, free: Callable) -> tuple[dl.Scene, tuple]:
    scene = problem.with_globals(theta)
    for f in problem.fields:
        if not f.free:
            continue
        value = values_at(theta, f).reshape(f.shape)
        if f.texture:
            value = dl.Texture(value, wrap=f.wrap)
        scene = eqx.tree_at(lambda s, name=f.name: getattr(s.material, name), scene, value)
    leaves_new = jax.tree_util.tree_leaves(scene)
    return scene, tuple(leaves_new[i] for i in picked_leaves(free, problem.scene))


def _per_unit(problem: _Problem, column_values: np.ndarray, reduce) -> dict:
    out = {}
    for f in problem.fields:
        if f.free:
            block = column_values[f.offset:f.offset + f.size].reshape(f.shape)
            out[f.name] = block if reduce is None else reduce(block, axis=-1)
    return out


def mesh_maps_jacobian(scene: dl.Scene, mesh: dl.Mesh, observations, *, free: Callable
                       ) -> tuple[Float[Array, " m"], scipy.sparse.csr_matrix]:
    """The residual ``r`` (m,) and the sparse Jacobian ``J`` (m x n, SciPy CSR) that
    :func:`fit_mesh_maps` uses at the scene's current values (unknowns laid out field after
    field, unit-major, then the globals; residual rows: observation after observation, its
    informative pixels in raster order, 3 channels each). For tests and diagnostics."""
    import scipy.sparse

    problem, theta, _, _, pat = _build(scene, mesh, observations, free)
    r, vals = _linearize(problem, theta)
    n = problem.n_units + problem.n_globals
    j = scipy.sparse.csr_matrix((np.asarray(vals), (pat.rows, pat.cols)), shape=(r.shape[0], n))
    return r, j


def _report(callback, iteration: int, cost: float) -> None:
    if callback is not None:
        callback(iteration, cost)


# ------------------------------------------------------------------------------------------------
# the public entry point
# ------------------------------------------------------------------------------------------------


def fit_mesh_maps(
    scene: dl.Scene,
    mesh: dl.Mesh,
    observations,
    *,
    free: Callable,
    linear_solver: Literal["direct", "cg"] = "direct",
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 50,
    cg_max_steps: int = 500,
    cg_rtol: float = 1e-8,
    identifiability: bool | None = None,
    throw: bool = True,
    callback: Callable[[int, float], None] | None = None,
) -> MeshMapsResult:
    """Fit per-vertex and per-texel material fields (and optionally a few globals) on a mesh.

    Minimises the cost F of the module docstring (``fitting/_mesh_maps.py``) by
    Levenberg-Marquardt with the sparse Jacobian ``J = diag(sqrt(w)) S_out D S_in`` (K JVPs per
    iteration, never a dense m x 3V matrix).

    Args:
        scene: the scene; its free fields hold the initial guess. Per-unit material fields are
            per-vertex arrays ``(V, c)`` (c = 3, or 1 for shininess) or :class:`difflight.Texture`
            s (the mesh needs uv); other material fields and the lights are as for ``shade``.
        mesh: the :class:`difflight.Mesh` every observation was rasterized from.
        observations: one :class:`fitting.MeshObservation` or a sequence (views, lighting
            conditions via ``MeshObservation.lights``); any mix of ``"phong"``, ``"gouraud"``
            and ``"flat"``.
        free: ``lambda s: (...)`` selecting the free leaves: per-vertex arrays or textures
            (``s.material.kd`` for either; ``s.material.kd.texels`` also works), and optionally
            globals (``s.lights[0].position``, a scalar ``s.material.ks``, ...), each a dense
            Jacobian column.
        linear_solver: ``"direct"`` (SciPy sparse LU of ``J^T J``, host) or ``"cg"``
            (matrix-free Jacobi-preconditioned CG in JAX).
        rtol, atol: step tolerances (default ``0.1 sqrt(eps)``: 1.5e-9 in float64).
        max_steps: maximum Levenberg-Marquardt iterations.
        cg_max_steps, cg_rtol: the CG solve (``linear_solver="cg"``).
        identifiability: compute ``MeshMapsResult.determined`` (a dense eigendecomposition of
            the active ``J^T J``, O(n^3)); ``None`` (default): when at most 3000 unknowns
            are active.
        throw: raise :class:`fitting.FitError` when the solve did not converge; with
            ``throw=False`` the last accepted iterate comes back with ``converged=False``.
        callback: called as ``callback(iteration, cost)`` after every iteration (accepted or
            rejected), with the cost F of the current accepted iterate (``fitting.fit`` records
            its history and progress with it).

    Returns:
        A :class:`MeshMapsResult` (units that no pixel constrains are held and reported).

    Raises:
        ValueError / TypeError naming the argument: a free material map that is neither
        per-vertex nor a texture, a texture on a mesh without uv, an observation built for
        another mesh, ``free`` selecting nothing per-unit, an unknown ``linear_solver``.
    """
    if linear_solver not in LINEAR_SOLVERS:
        raise ValueError(f"fit_mesh_maps.linear_solver: expected one of {LINEAR_SOLVERS}, got "
                         f"{linear_solver!r}")
    if not isinstance(max_steps, (int, np.integer)) or max_steps < 1:
        raise ValueError(f"fit_mesh_maps.max_steps: expected an integer >= 1, got "
                         f"{max_steps!r}")
    problem, theta, lo, hi, pat = _build(scene, mesh, observations, free)
    start = time.perf_counter()
    dtype = theta.dtype
    eps = float(np.finfo(dtype).eps)
    tol = 0.1 * np.sqrt(eps)
    rtol = tol if rtol is None else float(rtol)
    atol = tol if atol is None else float(atol)
    n = problem.n_units + problem.n_globals
    rows, cols = jnp.asarray(pat.rows), jnp.asarray(pat.cols)
    lo_j, hi_j = jnp.asarray(lo, dtype), jnp.asarray(hi, dtype)

    r, vals = _linearize(problem, theta)
    m = int(r.shape[0])
    cost = float(jnp.sum(r**2))
    lam, nu = 1e-3, 2.0
    # What float arithmetic can resolve: residuals round at about eps |target|, so a predicted
    # decrease below eps^2 sum(w T^2) is noise.
    floor = eps**2 * sum(float(jnp.sum((o.scale * o.target) ** 2)) for o in problem.data)
    result = MeshMapsRESULTS.max_steps_reached
    steps = 0
    relinearised = True
    while steps < max_steps:
        steps += 1
        if relinearised:
            grad, diag = _gradient_and_diagonal(vals, rows, cols, r, theta)
            diag_np = np.asarray(diag)
            active = diag_np > eps**2 * max(float(diag_np.max(initial=0.0)), np.finfo(dtype).tiny)
            # Projected Newton: an unknown on its bound whose gradient pushes it outwards is
            # held for this linearisation. Clipping it after the solve instead left the others'
            # steps computed for a move it does not make: linear convergence (factor 1/2 for a
            # pair of undetermined vertices, 25 iterations at V = 10,242 instead of 6).
            theta_np, grad_np = np.asarray(theta), np.asarray(grad)
            active &= ~(((theta_np <= lo) & (grad_np > 0)) | ((theta_np >= hi) & (grad_np < 0)))
            direct = (_Direct(np.asarray(vals), pat.rows, pat.cols, m, n, active)
                      if linear_solver == "direct" else None)
            relinearised = False
        if linear_solver == "direct":
            dx = jnp.asarray(direct.solve(grad, lam, n), dtype)
        else:
            dx = _cg_solve(vals, rows, cols, grad, diag, jnp.asarray(active),
                           jnp.asarray(lam, dtype), jnp.asarray(cg_rtol, dtype), m=m,
                           max_steps=int(cg_max_steps))
        if not bool(jnp.all(jnp.isfinite(dx))):
            result = MeshMapsRESULTS.linear_solve_failed
            _report(callback, steps, cost)
            break
        cand = jnp.clip(theta + dx, lo_j, hi_j)
        step = cand - theta
        small = bool(jnp.all(jnp.abs(step) <= atol + rtol * jnp.abs(theta)))
        jstep = _apply(vals, rows, cols, step, m=m)
        predicted = cost - float(jnp.sum((r + jstep) ** 2))
        if small or predicted <= 4 * eps * cost + floor:
            result = MeshMapsRESULTS.successful
            if small and predicted > 0:  # take the last (tiny) step when it helps
                r_c = _residual_jit(problem, cand)
                cost_c = float(jnp.sum(r_c**2))
                if cost_c < cost:
                    theta, r, cost = cand, r_c, cost_c
                    r, vals = _linearize(problem, theta)
            _report(callback, steps, cost)
            break
        r_c = _residual_jit(problem, cand)
        cost_c = float(jnp.sum(r_c**2))
        if np.isfinite(cost_c) and cost_c < cost:
            rho = (cost - cost_c) / max(predicted, np.finfo(dtype).tiny)
            theta, cost = cand, cost_c
            r, vals = _linearize(problem, theta)
            relinearised = True
            lam *= max(1 / 3, 1 - (2 * rho - 1) ** 3)
            nu = 2.0
        else:
            lam *= nu
            nu *= 2
            if lam > 1e12:
                result = MeshMapsRESULTS.stalled
                _report(callback, steps, cost)
                break
        _report(callback, steps, cost)
    seconds = time.perf_counter() - start
    converged = result is MeshMapsRESULTS.successful
    if throw and not converged:
        raise FitError(MeshMapsRESULTS[result])
    _, diag = _gradient_and_diagonal(vals, rows, cols, r, theta)
    diag_np = np.asarray(diag)
    held = diag_np <= eps**2 * max(float(diag_np.max(initial=0.0)), np.finfo(dtype).tiny)
    observed_cols = np.zeros(n)
    np.add.at(observed_cols, pat.cols, np.abs(pat.structural))
    determined = None
    if identifiability or (identifiability is None and np.count_nonzero(~held) <= 3000):
        overlap = _null_overlap(vals, pat.rows, pat.cols, m, n, ~held)
        determined = _per_unit(problem, ~held & (overlap <= 1e-6), np.all)
    new_scene, params = _unpack(problem, theta, free)
    cost_arr = jnp.asarray(cost, dtype)
    return MeshMapsResult(
        scene=new_scene, params=params,
        observed=_per_unit(problem, observed_cols > 0, np.any),
        held=_per_unit(problem, held, np.all),
        column_norm=_per_unit(problem, np.sqrt(diag_np), None), determined=determined,
        cost=cost_arr, data_cost=cost_arr, iterations=steps, converged=converged,
        result=result, linear_solver=linear_solver, seconds=seconds)
