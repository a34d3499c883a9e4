"""``fit_batch``: B independent fits of one structure as one compiled, sharded program.

For problems ``b = 1..B`` that share a structure (the same light modules, material fields, fog,
free leaves, constraints and observation layout; different values, images and masks), each is
the fit of :func:`fitting.fit`,

    u_b* = argmin_u  0.5 * ||r_b(u)||^2,      r_b as in ``fitting._problem``,

solved independently: no parameter, step size or stopping decision is shared. The B
:class:`fitting.Problem` pytrees are built by :func:`fitting.make_problem`, checked to share a
structure, and their array leaves stacked on a leading batch axis. One jitted program then runs
``jax.vmap`` of ``optimistix.least_squares`` (or ``optimistix.minimise`` for BFGS / Adam, on
``0.5 sum r^2``) with ``throw=False`` over that axis, and in the same program evaluates, at each
solution, the loss, the fitted scene, ``G = dx/du`` and the R factor of ``J = QR`` for the
standard errors.

**Compaction.** ``make_problem`` shades only the samples inside an observation's mask, so two
problems with different masks have observations of different lengths ``P_b``. Those are padded
to ``max_b P_b`` with copies of a real sample whose residual weight is exactly 0 (scale 0): the
padded residual entries and Jacobian rows are exact zeros, so the loss, ``J^T J`` and the
standard errors are those of the unpadded problem (up to the order of floating-point sums).

**The vmapped loop.** optimistix iterates with ``equinox.internal.while_loop(kind="lax")``,
whose rewrite (``equinox/internal/_loop/common.py``) makes the loop run while *any* lane is
still active (``unvmap_any`` of the per-lane condition) and, in the body, selects the new
carry only where the lane's own condition held: a lane that has terminated keeps its iterate,
its state, its step count and its result code while the others go on. Every lane therefore
takes exactly the steps its separate fit takes (``tests/test_batch.py`` checks this against
:func:`fitting.fit`: equal steps, parameters to 1e-10 in float64). The finished lanes are still
computed (and discarded) until the slowest lane is done: a batch costs about ``B x`` the
slowest problem's steps.

**Failures stay in their lane.** ``throw=False``: a failed solve returns its result code
instead of raising, and no operation mixes lanes (each lane's linear solves, reductions and
tests are its own), so a NaN in one lane cannot reach another. A lane whose final iterate is
not finite is reset to its start ``u0`` and reported as ``RESULTS.nonfinite``; a lane whose
loss or Jacobian is not finite there (an overflowing weight) gets ``loss = inf``, NaN standard
errors and a message. ``converged`` (``result == successful``) and ``finite`` flag them.
Degenerate but finite problems (a light exactly on the surface, an observation of weight 0)
simply return what their separate fit returns.

**Devices.** The batch axis is sharded over every device of ``mesh`` (default
:func:`batch_mesh`: a 1-D mesh over ``jax.devices()``, axis ``"batch"``; a mesh with several
axes shards the batch over all of them). The stacked problem is placed with
``jax.make_array_from_callback`` on ``NamedSharding(mesh, PartitionSpec(axes))``, and the jitted
program, whose every operation is per lane, is partitioned by XLA along that axis: each device
holds and computes only its own ``B / D`` problems. The one communication is the loop
condition, a boolean all-reduce per iteration (is any lane still active?), so the devices step
in lock-step until the slowest problem of the whole batch is done. (``jax.shard_map``, which
would let each device stop on its own, fails inside lineax in this JAX version: structures
carry the manual mesh, lineax issue #185.) A batch that is not a multiple of the device count
is padded by repeating problem 0, and unpadded. The outputs are gathered to the host
(``multihost_utils.process_allgather`` where they span several processes); the per-problem
analysis (:func:`fitting.analyse`, an SVD of the n x n R factor) runs there.

**Several hosts.** The same script runs on every process of a multi-host job::

    import jax
    jax.distributed.initialize()   # first; on CPU hosts also set
    # jax.config.update("jax_cpu_collectives_implementation", "gloo") before it
    import difflight as dl, fitting
    scenes, observations = load(...)   # the same B problems, in the same order, everywhere
    result = fitting.fit_batch(scenes, observations, free)   # mesh: all devices of all hosts
    if jax.process_index() == 0:
        print(result.summary())

``jax.devices()`` then lists the devices of every process, so the default mesh spans all hosts;
``make_array_from_callback`` asks each process only for the slices its own devices hold; the
solve communicates only its per-iteration boolean; the results are all-gathered so that every
process returns the same :class:`BatchResult`. Every process builds all B problems on its
host (cheap next to the solve). On a cluster without auto-detection, pass the coordinator:
``jax.distributed.initialize("host0:1234", num_processes=N, process_id=i)``.

Tested here (CPU only, one machine): one process with 4 CPU devices, and two processes of 2 CPU
devices each joined by ``jax.distributed.initialize`` over gloo, both against separate fits
(``tests/test_batch.py``). By construction only: several physical machines, GPUs (NCCL
collectives), their networks and schedulers.
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
import warnings as _warnings
from collections.abc import Callable, Sequence
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import lineax as lx
import numpy as np
import optimistix as optx
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

import difflight as dl

from ._params import select_free
from ._problem import Observation, Problem, make_problem
from ._solve import (
    FitResult,
    History,
    IdentifiabilityWarning,
    _CompileClock,
    _finish,
    _HalfSumSquares,
    _solver_name,
    analyse,
    check_settings,
    default_tolerance,
    make_solver,
)

__all__ = ["fit_batch", "BatchResult", "batch_mesh", "BATCH_AXIS"]

BATCH_AXIS = "batch"


# ---------------------------------------------------------------------------------------------
# Building and stacking the problems
# ---------------------------------------------------------------------------------------------


def _has_maps(scene: dl.Scene) -> bool:
    """Per-sample material maps: then ``make_problem`` does not compact (nothing to pad)."""
    mat = scene.material
    return any(x is not None and jnp.ndim(x) >= 2
               for x in (mat.ka, mat.kd, mat.ks, mat.shininess, mat.emissive))


_GB_FIELDS = ("normal", "position", "albedo", "mask")


def _pad_observation(obs: Observation, length: int, donor: Observation) -> Observation:
    """``obs`` (flat, ``(P, ...)`` leaves) padded to ``length`` samples of weight 0.

    The padding repeats the last real sample (or, when ``P = 0``, the first sample of
    ``donor``) so that shading and its derivatives there are as finite as at a real sample;
    ``scale = 0`` (and ``target = 0``) makes their residuals and Jacobian rows exact zeros."""
    count = obs.target.shape[0]
    extra = length - count
    if extra == 0:
        return obs

    def grow(mine, theirs, zero=False):
        mine = np.asarray(mine)
        fill = mine[-1:] if count else np.asarray(theirs)[:1]
        rows = np.repeat(fill, extra, axis=0).astype(mine.dtype)
        return jnp.asarray(np.concatenate([mine, np.zeros_like(rows) if zero else rows]))

    gb = obs.gbuffer
    names = tuple(f for f in _GB_FIELDS if getattr(gb, f) is not None)
    grown = tuple(grow(getattr(gb, f), getattr(donor.gbuffer, f)) for f in names)
    gb = eqx.tree_at(lambda g: tuple(getattr(g, f) for f in names), gb, grown)
    return eqx.tree_at(lambda o: (o.gbuffer, o.target, o.scale), obs,
                       (gb, grow(obs.target, donor.target, zero=True),
                        grow(obs.scale, donor.scale, zero=True)))


def _pad_compacted(problems: list[Problem], scenes: list[dl.Scene]) -> list[Problem]:
    """Pad each observation slot to the longest compacted observation of the batch."""
    if not problems or any(_has_maps(s) for s in scenes):
        return problems
    counts = {len(p.observations) for p in problems}
    if len(counts) != 1:
        return problems  # the structure check names the mismatch
    out = list(problems)
    for k in range(counts.pop()):
        slot = [p.observations[k] for p in problems]
        if any(o.target.ndim != 2 for o in slot) or len(
                {tuple(getattr(o.gbuffer, f) is None for f in _GB_FIELDS) for o in slot}) != 1:
            continue  # not compacted, or G-buffer fields differ: the structure check says so
        lengths = [o.target.shape[0] for o in slot]
        longest = max(lengths)
        if min(lengths) == longest:
            continue
        donor = next(o for o in slot if o.target.shape[0])
        for b, o in enumerate(slot):
            if lengths[b] != longest:
                obs = list(out[b].observations)
                obs[k] = _pad_observation(o, longest, donor)
                out[b] = eqx.tree_at(lambda p: p.observations, out[b], tuple(obs))
    return out


def _check_stackable(problems: Sequence[Problem]) -> tuple[list, Any]:
    """The problems' array parts and their shared static part; ValueError naming problem
    ``b`` and the first difference otherwise."""
    parts = [eqx.partition(p, eqx.is_array) for p in problems]
    dyn0, static0 = parts[0]
    flat0, tree0 = jtu.tree_flatten_with_path(dyn0)
    for b, (dyn, static) in enumerate(parts[1:], start=1):
        p0, pb = problems[0], problems[b]
        if p0.treedef != pb.treedef:
            raise ValueError(
                f"scenes[{b}]: its structure differs from scenes[0] (light modules and their "
                "light counts, material fields given or None, fog, specular model); a batch "
                "shares one structure")
        if p0.leaves != pb.leaves:
            raise ValueError(
                f"scenes[{b}]: the free leaves differ from problem 0's ("
                f"{[leaf.name for leaf in pb.leaves]} with shapes "
                f"{[leaf.shape for leaf in pb.leaves]} against "
                f"{[leaf.name for leaf in p0.leaves]}, {[leaf.shape for leaf in p0.leaves]})")
        if len(p0.observations) != len(pb.observations):
            raise ValueError(
                f"observations[{b}]: {len(pb.observations)} observation(s), problem 0 has "
                f"{len(p0.observations)}")
        if jtu.tree_structure(dyn) != tree0 or eqx.tree_equal(static, static0) is not True:
            raise ValueError(
                f"observations[{b}]: its structure differs from problem 0's (which lights each "
                "observation uses, G-buffer fields given or None, or the constraints)")
        for (path, a), x in zip(flat0, jtu.tree_leaves(dyn), strict=True):
            if a.shape != x.shape or a.dtype != x.dtype:
                raise ValueError(
                    f"observations[{b}]: {jtu.keystr(path)} has shape {x.shape} {x.dtype}, "
                    f"problem 0 has {a.shape} {a.dtype} (G-buffers of one batch share a shape "
                    "unless they are compacted)")
    return [d for d, _ in parts], static0


def batch_mesh(devices: Sequence | None = None) -> Mesh:
    """A 1-D mesh with axis ``"batch"`` over ``devices`` (default ``jax.devices()``: every
    device of every process)."""
    devices = jax.devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices, dtype=object), (BATCH_AXIS,))


def _put(host: np.ndarray, sharding: NamedSharding) -> jax.Array:
    """A global array from a host array every process holds; each process uploads only the
    slices of its own devices."""
    return jax.make_array_from_callback(host.shape, sharding, lambda index: host[index])


def _to_host(x) -> np.ndarray:
    if isinstance(x, jax.Array) and not x.is_fully_addressable:
        return np.asarray(multihost_utils.process_allgather(x, tiled=True))
    return np.asarray(x)


# ---------------------------------------------------------------------------------------------
# The compiled program
# ---------------------------------------------------------------------------------------------


def _solve_one(problem: Problem, solver, max_steps: int, options: dict, least_squares: bool):
    """One lane: the optimistix solve and everything the host needs afterwards."""
    u0 = problem.u0()
    if least_squares:
        sol = optx.least_squares(problem, solver, u0, options=options, has_aux=True,
                                 max_steps=max_steps, throw=False)
    else:
        sol = optx.minimise(_HalfSumSquares(problem), solver, u0, options=options,
                            has_aux=True, max_steps=max_steps, throw=False)
    finite_u = jnp.all(jnp.isfinite(sol.value))
    u = jnp.where(finite_u, sol.value, u0)
    result = optx.RESULTS.where(finite_u, sol.result, optx.RESULTS.nonfinite)
    jac, r = problem.jacobian_and_residual(u)
    rss = jnp.sum(r * r)
    finite = finite_u & jnp.isfinite(rss) & jnp.all(jnp.isfinite(jac))
    scene, natural, g, x = _finish(problem, u)
    return {"u": u, "u0": u0, "result": result, "steps": sol.stats["num_steps"],
            "rss": jnp.where(jnp.isnan(rss), jnp.inf, rss), "jac": jac, "finite": finite,
            "scene": scene, "natural": natural, "g": g, "x": x}


def _r_factors(jac, sharding):
    """``R`` of ``J = QR`` for each lane (``(B, m, n) -> (B, n, n)``), one lane at a time on
    each device.

    The analysis needs ``J`` only through its column norms and the SVD of ``J D^-1``; both are
    those of ``R`` (``Q`` has orthonormal columns): n x n instead of m x n to send to the host.
    Not a batched QR: with several CPU devices, two devices' batched LAPACK QRs (which split
    their batch over the shared intra-op thread pool and wait for it) deadlocked
    (benchmarks/batch.py, 2 devices, B = 64). ``shard_map`` keeps the loop over each device's
    own lanes."""
    def local(j):
        return jax.lax.map(lambda a: jnp.linalg.qr(a, mode="r"), j)

    return jax.shard_map(local, mesh=sharding.mesh, in_specs=sharding.spec,
                         out_specs=sharding.spec)(jac)


@eqx.filter_jit
def _program(dynamic, static, solver, max_steps, options, least_squares, sharding):
    """``vmap`` of :func:`_solve_one` over the batch axis of ``dynamic`` (sharded on
    ``sharding``), then the R factors; the outputs keep the batch sharding."""
    problems = eqx.combine(dynamic, static)
    out = jax.vmap(lambda p: _solve_one(p, solver, max_steps, options, least_squares))(problems)
    out = jax.lax.with_sharding_constraint(out, sharding)
    out["r_factor"] = _r_factors(out.pop("jac"), sharding)
    return out


# ---------------------------------------------------------------------------------------------
# The result
# ---------------------------------------------------------------------------------------------


class _Linearised(eqx.Module):
    """Stands in for a solver state holding ``(r, J)``: what :func:`fitting.analyse` reads
    (a pytree, so that its jitted reader compiles once per shape)."""

    f_info: optx.FunctionInfo.ResidualJac

    def __init__(self, residual, jac):
        self.f_info = optx.FunctionInfo.ResidualJac(jnp.asarray(residual),
                                                    lx.MatrixLinearOperator(jnp.asarray(jac)))


@dataclasses.dataclass(frozen=True)
class BatchResult:
    """What :func:`fit_batch` returns: per-problem arrays with a leading batch axis ``B``.

    Attributes:
        scenes: the B fitted :class:`difflight.Scene` objects (a tuple).
        parameters, initial, stderr: with the structure of ``free(scene)``, each leaf of shape
            ``(B, *leaf.shape)`` (NumPy): fitted values, start values, standard errors (``inf``
            where the data do not determine a parameter, NaN where the analysis could not run).
        names, constraints: the free leaves' paths and constraints (shared by the batch).
        converged: ``(B,)`` bool, ``result == RESULTS.successful``.
        results: the B ``optimistix.RESULTS`` items; ``messages``: their texts.
        steps: ``(B,)`` solver steps of each problem (its own count, not the batch's).
        loss: ``(B,)`` final ``0.5 * sum r^2`` (``inf`` where it overflowed or was NaN);
            ``rmse``, ``sigma``, ``condition_number``: ``(B,)``, as in :class:`FitResult`.
        finite: ``(B,)`` bool, False where the solve produced non-finite values (the outputs
            of that problem are then those at its start, and ``converged`` is False).
        n_residuals: ``(B,)`` residuals inside the masks; ``n_parameters``: n (shared).
        warnings: per problem, its identifiability messages (a tuple of tuples).
        wall_time: seconds of the batch (placing, solving, gathering, analysing), compile
            time excluded; ``compile_time``: seconds of tracing and compiling in this call.
        solver: the solver's name. ``devices``: the number of devices the batch ran on;
            ``padding``: problems added to make B a multiple of it (dropped from the results).
        arrays: the program's outputs as global ``jax.Array`` of length ``B + padding``,
            sharded over the mesh's batch axis (``"u"``, ``"steps"``, ``"rss"``, ...): to
            inspect their ``.sharding``.
        mesh: the ``jax.sharding.Mesh`` used.
    """

    scenes: tuple[dl.Scene, ...]
    parameters: Any
    initial: Any
    stderr: Any
    names: tuple[str, ...]
    constraints: tuple[str, ...]
    converged: np.ndarray
    results: tuple
    messages: tuple[str, ...]
    steps: np.ndarray
    loss: np.ndarray
    rmse: np.ndarray
    sigma: np.ndarray
    condition_number: np.ndarray
    finite: np.ndarray
    n_residuals: np.ndarray
    n_parameters: int
    warnings: tuple[tuple[str, ...], ...]
    wall_time: float
    compile_time: float
    solver: str
    devices: int
    padding: int
    arrays: dict = dataclasses.field(repr=False)
    mesh: Any = dataclasses.field(repr=False)
    leaf_index: tuple[int, ...] = ()

    def __len__(self) -> int:
        return len(self.scenes)

    @property
    def n_converged(self) -> int:
        return int(np.count_nonzero(self.converged))

    @property
    def worst(self) -> int:
        """Index of the problem with the largest final loss."""
        return int(np.argmax(self.loss))

    @property
    def fits_per_second(self) -> float:
        return len(self) / self.wall_time if self.wall_time > 0 else math.inf

    def __getitem__(self, b: int) -> FitResult:
        """Problem ``b`` as a :class:`FitResult` (its ``report()`` and ``to_json()`` work);
        its ``wall_time`` and ``compile_time`` are the whole batch's, and its ``history``
        is empty (a batched solve records no per-step losses)."""
        if not isinstance(b, int | np.integer):
            raise TypeError(f"index: expected an int, got {type(b).__name__}")
        count = len(self)
        if not -count <= b < count:
            raise IndexError(f"index: {b} out of range for a batch of {count}")
        b = int(b) % count
        pick = lambda tree: jtu.tree_map(lambda x: x[b], tree)
        return FitResult(
            scene=self.scenes[b], parameters=pick(self.parameters),
            initial=pick(self.initial), stderr=pick(self.stderr), names=self.names,
            constraints=self.constraints, result=self.results[b], steps=int(self.steps[b]),
            loss=float(self.loss[b]), rmse=float(self.rmse[b]), sigma=float(self.sigma[b]),
            n_residuals=int(self.n_residuals[b]), n_parameters=self.n_parameters,
            wall_time=self.wall_time, compile_time=self.compile_time,
            history=History(loss=np.zeros(0), time=np.zeros(0)), warnings=self.warnings[b],
            condition_number=float(self.condition_number[b]), solver=self.solver,
            leaf_index=self.leaf_index,
            stalled=(self.messages[b] if bool(self.results[b] == optx.RESULTS.successful)
                     and not self.converged[b] else None))

    def summary(self) -> str:
        """One line: how many converged, the worst final loss, the steps, the times."""
        count = len(self)
        worst = self.worst
        line = (f"{self.solver} batch: {self.n_converged}/{count} converged; worst final loss "
                f"{self.loss[worst]:.3e} (problem {worst}); steps {int(self.steps.min())}-"
                f"{int(self.steps.max())}; {self.wall_time:.3f} s (+ {self.compile_time:.2f} s "
                f"compile), {self.fits_per_second:.1f} fits/s on {self.devices} device(s)")
        if self.padding:
            line += f" (+{self.padding} padding problem(s))"
        failed = np.nonzero(~self.converged)[0]
        if failed.size:
            shown = ", ".join(f"{int(i)} ({self.messages[i].splitlines()[0] or 'ok'})"
                              for i in failed[:5])
            more = f" and {failed.size - 5} more" if failed.size > 5 else ""
            line += f"\nnot converged: {shown}{more}"
        flagged = [b for b, w in enumerate(self.warnings) if w]
        if flagged:
            line += (f"\nidentifiability warnings in {len(flagged)} problem(s): "
                     f"{flagged[:10]}{' ...' if len(flagged) > 10 else ''}")
        return line

    def __str__(self) -> str:
        return self.summary()

    def report(self) -> str:
        """The summary and one line per problem (converged, steps, loss, RMSE)."""
        lines = [self.summary(), "", "problem  converged  steps  loss        RMSE"]
        for b in range(len(self)):
            lines.append(f"{b:7d}  {'yes' if self.converged[b] else 'NO':>9}  "
                         f"{int(self.steps[b]):5d}  {self.loss[b]:.3e}  {self.rmse[b]:.3e}")
        return "\n".join(lines)

    def to_json(self) -> dict:
        """The summary numbers and, per problem, :func:`fitting.report.to_json`."""
        from .report import _clean, to_json

        return _clean({
            "solver": self.solver, "problems": len(self), "converged": self.n_converged,
            "worst_loss": float(self.loss[self.worst]), "worst_problem": self.worst,
            "wall_time": self.wall_time, "compile_time": self.compile_time,
            "devices": self.devices, "padding": self.padding,
            "fits": [to_json(self[b]) for b in range(len(self))],
        })


# ---------------------------------------------------------------------------------------------
# fit_batch
# ---------------------------------------------------------------------------------------------


def _as_list(value, name: str, count: int | None) -> list:
    if isinstance(value, str) or not isinstance(value, Sequence):
        raise TypeError(f"{name}: expected a sequence (one entry per problem), got "
                        f"{type(value).__name__}")
    value = list(value)
    if not value:
        raise ValueError(f"{name}: the batch is empty")
    if count is not None and len(value) != count:
        raise ValueError(f"{name}: expected {count} entries (one per observation entry), got "
                         f"{len(value)}")
    return value


def fit_batch(
    scenes,
    observations,
    free: Callable,
    *,
    solver: str | Any = "lm",
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 256,
    mesh: Mesh | None = None,
    constraints=None,
    options: dict | None = None,
    learning_rate: float = 1e-2,
    identifiability_rtol: float | None = None,
    jacobian: str = "grouped",
    progress: bool | Callable = False,
) -> BatchResult:
    """Fit B independent problems of one structure in one compiled, sharded program.

    Problem ``b`` is ``fitting.fit(scenes[b], observations[b], free, ...)``: the same
    minimisation of ``0.5 * ||r_b(u)||^2``, the same solver and tolerances, the same steps
    (module docstring: a vmapped ``optimistix`` solve, each lane stopping on its own).

    Args:
        scenes: a sequence of B initial :class:`difflight.Scene` objects of one structure
            (same light modules and counts, material fields, fog, specular model; any values),
            or one scene, the start of every problem.
        observations: a sequence of B entries, each what :func:`fitting.fit` accepts for one
            problem: an :class:`Observation`, a ``(gbuffer, target)`` pair, or a sequence of
            them (several images of one problem). Entry ``b`` belongs to ``scenes[b]``. All
            problems have the same number of observations, with the same ``lights``; their
            G-buffers may differ in mask (compacted observations are padded) but otherwise
            share a shape. (Sequences, not pre-stacked pytrees: each problem is validated and
            compacted on its own, then stacked.)
        free: the leaves to fit, as for :func:`fitting.fit`, the same for every problem.
        solver, rtol, atol, max_steps, constraints, options, learning_rate,
            identifiability_rtol, jacobian: as for :func:`fitting.fit`.
        mesh: a ``jax.sharding.Mesh``; the batch axis is sharded over all its axes. Default
            :func:`batch_mesh` over ``jax.devices()`` (every device of every process).
        progress: ``True`` prints one line to stderr when the batch starts and the summary
            when it ends (a vmapped solve has no per-step losses to show); a callable is
            called once at the end as ``progress(max_steps_taken, worst_loss, seconds, True)``.

    Returns:
        A :class:`BatchResult`: per-problem arrays of shape ``(B, ...)``, the fitted scenes,
        ``summary()``, ``report()``, and ``result[b]`` as a :class:`FitResult`.
    """
    if not isinstance(max_steps, int) or isinstance(max_steps, bool) or max_steps < 0:
        raise ValueError(f"max_steps: expected an int >= 0, got {max_steps!r}")
    if mesh is not None and not isinstance(mesh, Mesh):
        raise TypeError(f"mesh: expected a jax.sharding.Mesh or None, got {type(mesh).__name__}")
    obs_list = _as_list(observations, "observations", None)
    count = len(obs_list)
    if isinstance(scenes, dl.Scene):
        scene_list = [scenes] * count
    else:
        scene_list = _as_list(scenes, "scenes", count)
    show = None if progress is False or progress is None else progress
    check_settings(rtol=rtol, atol=atol, learning_rate=learning_rate)
    problems, rejected = _set_up(scene_list, obs_list, free, constraints, jacobian)
    if rejected:
        first = next(iter(rejected.values()))
        _warnings.warn(f"fit_batch: problem(s) {sorted(rejected)[:10]} could not be set up and "
                       f"are not solved (the others are), e.g. {first}", UserWarning,
                       stacklevel=2)
    problems = _pad_compacted(problems, scene_list)
    dynamic, static = _check_stackable(problems)
    mesh = batch_mesh() if mesh is None else mesh
    devices = int(mesh.devices.size)
    padding = -count % devices
    sharding = NamedSharding(mesh, PartitionSpec(tuple(mesh.axis_names)))

    first = problems[0]
    dtype = jnp.result_type(first.scene_leaves[first.leaves[0].index])
    tol = default_tolerance(dtype)
    rtol = tol if rtol is None else float(rtol)
    atol = tol if atol is None else float(atol)
    solver_obj = make_solver(solver, rtol, atol, learning_rate=learning_rate)
    least_squares = isinstance(solver_obj, optx.AbstractLeastSquaresSolver)
    name = _solver_name(solver, solver_obj)
    if show is True:
        print(f"fit_batch: {count} {name} fits on {devices} device(s) "
              f"({mesh.devices.flat[0].platform}), {padding} padding", file=sys.stderr,
              flush=True)

    with _CompileClock() as clock:
        t0 = time.perf_counter()
        lanes = dynamic + [dynamic[0]] * padding
        stacked = jtu.tree_map(lambda *xs: _put(np.stack([np.asarray(x) for x in xs]), sharding),
                               *lanes)
        arrays = _program(stacked, static, solver_obj, max_steps,
                          {} if options is None else dict(options), least_squares, sharding)
        arrays = jax.block_until_ready(arrays)
        host = jtu.tree_map(lambda x: _to_host(x)[:count], arrays)
        out = _analyse_all(problems, host, identifiability_rtol)
        wall = time.perf_counter() - t0 - clock.total

    _, template, _, _ = select_free(scene_list[0], free)
    restructure = lambda vals: jtu.tree_map(lambda k: vals[k], template)
    leaves = first.leaves
    initial = [np.stack([np.asarray(p.scene_leaves[leaf.index]) for p in problems])
               for leaf in leaves]
    sizes = [int(np.prod(leaf.shape, dtype=int)) for leaf in leaves]
    splits = np.split(out["stderr"], np.cumsum(sizes)[:-1], axis=1)
    stderr = [s.reshape((count,) + leaf.shape) for s, leaf in zip(splits, leaves, strict=True)]
    words = [""] * len(leaves)
    for block in first.blocks:
        for k in block.members:
            words[k] = block.describe()
    results = tuple(jtu.tree_map(lambda v, b=b: np.asarray(v[b]), host["result"])
                    for b in range(count))
    scenes_out = tuple(jtu.tree_map(lambda v, b=b: jnp.asarray(v[b]), host["scene"])
                       for b in range(count))
    rss = np.asarray(host["rss"], np.float64)
    m = out["m"]
    messages = [optx.RESULTS[r] for r in results]
    if rejected:
        # Lanes whose problem could not be set up ran a stand-in: report them as given.
        host["finite"] = np.array(host["finite"], bool)
        host["natural"] = [np.array(v) for v in host["natural"]]
        rss, m = rss.copy(), np.asarray(m).copy()
        scenes_out = list(scenes_out)
        for b, why in rejected.items():
            host["finite"][b], rss[b], m[b] = False, np.inf, 0
            scenes_out[b], messages[b] = scene_list[b], why
            out["warnings"] = out["warnings"][:b] + ((why,),) + out["warnings"][b + 1:]
            out["sigma"][b] = out["cond"][b] = np.nan
            _, _, leaves_b, _ = select_free(scene_list[b], free)
            for k, leaf in enumerate(leaves):
                initial[k][b] = host["natural"][k][b] = np.asarray(leaves_b[leaf.index])
                stderr[k][b] = np.nan
        scenes_out = tuple(scenes_out)
    result = BatchResult(
        scenes=scenes_out,
        parameters=restructure([np.asarray(v) for v in host["natural"]]),
        initial=restructure(initial),
        stderr=restructure(stderr),
        names=tuple(leaf.name for leaf in leaves),
        constraints=tuple(words),
        converged=np.array([bool(r == optx.RESULTS.successful) and b not in rejected
                            for b, r in enumerate(results)]),
        results=results,
        messages=tuple(messages),
        steps=np.asarray(host["steps"]).astype(int),
        loss=0.5 * rss,
        rmse=np.sqrt(rss / np.maximum(m, 1)),
        sigma=out["sigma"],
        condition_number=out["cond"],
        finite=np.asarray(host["finite"], bool),
        n_residuals=m,
        n_parameters=first.size,
        warnings=out["warnings"],
        wall_time=wall,
        compile_time=clock.total,
        solver=name,
        devices=devices,
        padding=padding,
        arrays=arrays,
        mesh=mesh,
        leaf_index=tuple(leaf.index for leaf in leaves),
    )
    flagged = [b for b, w in enumerate(result.warnings) if w]
    if flagged:
        _warnings.warn(
            f"fit_batch: problem(s) {flagged[:10]}{' ...' if len(flagged) > 10 else ''} have "
            f"warnings, e.g. problem {flagged[0]}: {result.warnings[flagged[0]][0]} (all in "
            "BatchResult.warnings)", IdentifiabilityWarning, stacklevel=2)
    if show is True:
        print(result.summary(), file=sys.stderr, flush=True)
    elif show is not None:
        show(int(result.steps.max()), float(result.loss[result.worst]), wall, True)
    return result


def _set_up(scene_list, obs_list, free, constraints, jacobian):
    """One :class:`Problem` per lane. A lane whose problem cannot be set up (an empty mask, a
    NaN target, an invalid scene) does not stop the others: it gets a stand-in (the first good
    lane's problem) and its message in ``rejected``; with no good lane, the first error is
    raised."""
    problems, rejected, first_error = [], {}, None
    for b, (scene, obs) in enumerate(zip(scene_list, obs_list, strict=True)):
        try:
            problems.append(make_problem(scene, obs, free, constraints=constraints,
                                         jacobian=jacobian))
        except (TypeError, ValueError) as err:
            rejected[b] = f"problem {b} (scenes[{b}], observations[{b}]) was not solved: {err}"
            first_error = first_error or (err, rejected[b])
            problems.append(None)
    good = [p for p in problems if p is not None]
    if not good:
        err, text = first_error
        raise type(err)(text) from err
    return [good[0] if p is None else p for p in problems], rejected


def _analyse_all(problems, host, identifiability_rtol) -> dict:
    """:func:`fitting.analyse` per problem from the gathered ``(sqrt(rss), R, G, x)``."""
    count = len(problems)
    stderrs, warns, sigmas, conds, ms = [], [], [], [], []
    for b, problem in enumerate(problems):
        m = problem.residual_count
        ms.append(m)
        n_nat = host["x"].shape[1]
        if not host["finite"][b]:
            stderrs.append(np.full(n_nat, np.nan))
            warns.append(("the solve produced non-finite values (NaN or inf): outputs are at "
                          "the start, no standard errors",))
            sigmas.append(np.nan)
            conds.append(np.nan)
            continue
        state = _Linearised(np.sqrt(host["rss"][b:b + 1]), host["r_factor"][b])
        finish = (None, None, host["g"][b], host["x"][b])
        with _warnings.catch_warnings():
            _warnings.simplefilter("ignore", IdentifiabilityWarning)
            se, msgs, cond, sigma, _, _ = analyse(
                problem, host["u"][b], rtol=identifiability_rtol, state=state, finish=finish)
        stderrs.append(se)
        warns.append(msgs)
        sigmas.append(sigma)
        conds.append(cond)
    return {"stderr": np.stack(stderrs) if count else np.zeros((0, 0)),
            "warnings": tuple(warns), "sigma": np.asarray(sigmas, np.float64),
            "cond": np.asarray(conds, np.float64), "m": np.asarray(ms, int)}
