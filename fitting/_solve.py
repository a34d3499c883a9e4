"""``fit``: choose an optimistix solver, iterate it, and report what the data determine.

The solve drives the solver's public iterative interface (``init``, then ``step`` and
``terminate`` until done, then ``postprocess``), the same sequence ``optx.least_squares`` runs
inside one ``while_loop`` (``optimistix/_iterate.py``), but one jitted step per Python
iteration, so every step's loss and time can be recorded and shown. The compiled step is cached
by the problem's *structure*, so a second fit of the same kind compiles nothing.
"""

from __future__ import annotations

import dataclasses
import sys
import time
import warnings as _warnings
from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import lineax as lx
import numpy as np
import optimistix as optx

import difflight as dl

from . import _mesh_route, report
from ._errors import FitError
from ._params import _Cone, _Direction, _Elementwise, _FogRange, select_free
from ._problem import Problem, make_problem

__all__ = ["fit", "FitResult", "History", "FitError", "IdentifiabilityWarning", "make_solver",
           "SOLVERS"]

SOLVERS = ("lm", "gn", "dogleg", "bfgs", "adam")


class IdentifiabilityWarning(UserWarning):
    """Some free parameters are not determined by the data (only a combination of them is)."""


class StalledFitWarning(UserWarning):
    """A solve that optimistix calls successful stopped where it started or far from a
    minimum (see :func:`stall_message`)."""


def check_settings(**settings) -> None:
    """Solver settings: ``rtol``, ``atol`` (``None`` for the default, else finite and
    ``>= 0``) and ``learning_rate`` (finite and ``> 0``); a ``ValueError`` names the one that
    is not."""
    for name, value in settings.items():
        if value is None and name in ("rtol", "atol"):
            continue
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise TypeError(f"{name}: expected a number, got {value!r}") from None
        low_ok = v > 0 if name == "learning_rate" else v >= 0
        if not (np.isfinite(v) and low_ok):
            want = "> 0" if name == "learning_rate" else ">= 0"
            raise ValueError(f"{name}: expected a finite number {want}, got {value!r}")


# ---------------------------------------------------------------------------------------------
# Solvers
# ---------------------------------------------------------------------------------------------


def default_tolerance(dtype) -> float:
    """1e-8 in float64; 1e-5 in float32, where smaller tolerances are below what the iterates
    can resolve (eps = 1.2e-7), so the Cauchy test never passes and a solver runs to
    ``max_steps`` (measured for Gauss-Newton in benchmarks/solvers.py)."""
    return 1e-8 if jnp.dtype(dtype) == jnp.float64 else 1e-5


def make_solver(solver: str | Any, rtol: float, atol: float, *, learning_rate: float = 1e-2):
    """An optimistix solver from a name (``SOLVERS``) or an optimistix solver object.

    ``"lm"``, ``"gn"`` and ``"dogleg"`` solve their linear systems on the normal equations with
    a Cholesky factorisation (``lineax.Normal(lineax.Cholesky())``): with few parameters and many
    residuals ``J^T J`` is tiny, while the default ``lineax.QR`` factors the whole (m + n) x n
    damped Jacobian every step (about 4x slower per step at 128 x 128, benchmarks/solvers.py).
    Gauss-Newton and Dogleg have no damping: with a singular ``J^T J`` (parameters the data do
    not determine) their Cholesky step fails; use LM there.
    """
    if isinstance(solver, optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser):
        return solver
    if not isinstance(solver, str):
        raise TypeError(
            f"solver: expected one of {SOLVERS} or an optimistix solver, got "
            f"{type(solver).__name__}")
    normal = lx.Normal(lx.Cholesky())
    # As arrays, the tolerances are traced leaves of the solver: a new value reuses the compiled
    # solve (Python floats would be static, one compilation per value). device_put gives the
    # same (weakly typed) arrays as jnp.asarray without compiling a program for the transfer.
    rtol, atol = jax.device_put(rtol), jax.device_put(atol)
    if solver == "lm":
        return optx.LevenbergMarquardt(rtol, atol, linear_solver=normal)
    if solver == "gn":
        return optx.GaussNewton(rtol, atol, linear_solver=normal)
    if solver == "dogleg":
        return optx.Dogleg(rtol, atol, linear_solver=normal)
    if solver == "bfgs":
        return optx.BFGS(rtol, atol)
    if solver == "adam":
        import optax

        if not learning_rate > 0:
            raise ValueError(f"learning_rate: must be > 0, got {learning_rate!r}")
        return optx.OptaxMinimiser(optax.adam(learning_rate), rtol, atol)
    raise ValueError(f"solver: expected one of {SOLVERS} or an optimistix solver, got {solver!r}")


class _HalfSumSquares(eqx.Module):
    """The minimisers' objective ``0.5 * sum(r^2)`` (as ``optx.least_squares`` builds it)."""

    problem: Problem

    def __call__(self, u, args=None):
        r = self.problem.residual(u)
        return 0.5 * jnp.sum(r * r), None


# ---------------------------------------------------------------------------------------------
# The iteration
# ---------------------------------------------------------------------------------------------

_TAGS: frozenset = frozenset()


def _state_loss(fn, y, state):
    """``0.5 sum r^2`` at the solver's current accepted point, from its state when it has it."""
    f_info = getattr(state, "f_info", None)
    if isinstance(f_info, optx.FunctionInfo.ResidualJac | optx.FunctionInfo.Residual):
        return 0.5 * jnp.sum(f_info.residual**2)
    if isinstance(f_info, optx.FunctionInfo.Eval | optx.FunctionInfo.EvalGrad
                  | optx.FunctionInfo.EvalGradHessian | optx.FunctionInfo.EvalGradHessianInv):
        return f_info.f
    out, _ = fn(y, None)
    return 0.5 * jnp.sum(out**2) if out.ndim else out


@eqx.filter_jit
def _init(solver, fn, y, options, f_struct, aux_struct):
    state = solver.init(fn, y, None, options, f_struct, aux_struct, _TAGS)
    terminate, result = solver.terminate(fn, y, None, options, state, _TAGS)
    return state, terminate, result


@eqx.filter_jit
def _step(solver, fn, y, state, options):
    new_y, new_state, _ = solver.step(fn, y, None, options, state, _TAGS)
    terminate, result = solver.terminate(fn, new_y, None, options, new_state, _TAGS)
    finite = jnp.all(jnp.isfinite(new_y))
    result = optx.RESULTS.where(finite, result, optx.RESULTS.nonfinite)
    return new_y, new_state, terminate, result, _state_loss(fn, new_y, new_state)


@eqx.filter_jit
def _postprocess(solver, fn, y, state, options, result):
    y, _, _ = solver.postprocess(fn, y, None, None, options, state, _TAGS, result)
    return y


_RESULT_TREE = jtu.tree_structure(optx.RESULTS.successful)


def _avals(xs) -> tuple:
    """Shapes and dtypes (weak types aside) of arrays or abstract values."""
    return tuple((tuple(x.shape), np.dtype(x.dtype)) for x in xs)


def _result(value) -> Any:
    """An ``optx.RESULTS`` item from its code (the exported programs return the code), held on
    the host: comparing it (``result == optx.RESULTS.successful``) is a NumPy comparison, not
    an eager JAX op that would compile a program of its own."""
    return jtu.tree_unflatten(_RESULT_TREE, [np.asarray(value)])


class _JitPrograms:
    """The solve's programs, traced and compiled in this process (``eqx.filter_jit``)."""

    def __init__(self, solver, fn, y0, options):
        self.solver, self.fn, self.y0, self.options = solver, fn, y0, options

    def init(self):
        f_struct, aux_struct = jax.eval_shape(lambda: self.fn(self.y0, None))
        return _init(self.solver, self.fn, self.y0, self.options, f_struct, aux_struct)

    def step(self, y, state):
        return _step(self.solver, self.fn, y, state, self.options)

    def postprocess(self, y, state, result):
        return _postprocess(self.solver, self.fn, y, state, self.options, result)


class _FlatState:
    """A solver state as its array leaves, for the exported programs (a program loaded from
    disk has no Python structure for it); ``residual_and_jacobian()`` gives ``(r, J)`` at the
    accepted point, as :func:`_jacobian_from_state` does for a whole state."""

    def __init__(self, leaves, programs):
        self.leaves, self._programs = tuple(leaves), programs

    def residual_and_jacobian(self):
        return self._programs.run("jacobian", *self.leaves)


class _ExportedPrograms:
    """The Gauss-Newton family's programs (init, step, postprocess, ``(r, J)`` from the state)
    as ``jax.export`` programs on flat arrays, stored beside JAX's persistent cache
    (``difflight._cache``): a process that finds them under their key skips tracing and
    lowering; one that does not traces them once, as the jit path would, and stores them.
    Either way it runs the exported programs, so a warm and a cold process compute the same.

    The key is ``describe`` of the static inputs (solver, problem, options, the start's
    shape); :class:`difflight._cache.NotDescribable` from it means: use :class:`_JitPrograms`.
    """

    NAMES = ("init", "step", "postprocess", "jacobian")

    def __init__(self, solver, fn, y0, options):
        from difflight import _cache

        self._cache = _cache
        dyn, self._static = eqx.partition((solver, fn, options), eqx.is_array)
        self._base, self._base_tree = jtu.tree_flatten(dyn)
        self.y0 = y0
        parts = (_cache.describe(self._static), _cache.describe(self._base),
                 _cache.describe(y0))
        key = _cache.export_key(*parts)
        if key is None:
            raise _cache.NotDescribable("no persistent cache, or JAX settings that trace")
        self._keys = {name: _cache.export_key(name, key) for name in self.NAMES}
        self._calls: dict[str, Callable] = {}
        self._inputs, self._jit = (solver, fn, y0, options), None  # _jit: the fallback
        self._state_tree = None  # (dynamic treedef, static part): known once init is traced

    # -- tracing (only when a program is not on disk) -----------------------------------------

    def _unflatten(self, base):
        return eqx.combine(jtu.tree_unflatten(self._base_tree, list(base)), self._static)

    def _state(self, leaves):
        tree, static = self._state_tree
        return eqx.combine(jtu.tree_unflatten(tree, list(leaves)), static)

    def _flatten_state(self, state, record: bool):
        dyn, static = eqx.partition(state, eqx.is_array)
        leaves, tree = jtu.tree_flatten(dyn)
        if record:
            self._state_tree = (tree, static)
        elif tree != self._state_tree[0]:
            raise self._cache.NotDescribable("the solver state changed structure in a step")
        return leaves

    def _flat(self, name):
        nb = len(self._base)

        def init(*flat):
            solver, fn, options = self._unflatten(flat[:nb])
            y = flat[nb]
            f_struct, aux_struct = jax.eval_shape(lambda: fn(y, None))
            state, terminate, result = _init.__wrapped__(solver, fn, y, options, f_struct,
                                                         aux_struct)
            return (*self._flatten_state(state, True), terminate, result._value)

        def step(*flat):
            solver, fn, options = self._unflatten(flat[:nb])
            y, state = flat[nb], self._state(flat[nb + 1:])
            new_y, new_state, terminate, result, loss = _step.__wrapped__(solver, fn, y, state,
                                                                          options)
            return (new_y, *self._flatten_state(new_state, False), terminate, result._value,
                    loss)

        def postprocess(*flat):
            solver, fn, options = self._unflatten(flat[:nb])
            y, state = flat[nb], self._state(flat[nb + 1:-1])
            result = jtu.tree_unflatten(_RESULT_TREE, [flat[-1]])
            return _postprocess.__wrapped__(solver, fn, y, state, options, result)

        def jacobian(*flat):
            return _jacobian_from_state.__wrapped__(self._state(flat))

        return {"init": init, "step": step, "postprocess": postprocess,
                "jacobian": jacobian}[name]

    def _load(self, base_avals) -> bool:
        """All four programs from disk, if all are there and fit together (else none)."""
        loaded = {name: self._cache.load_exported(self._keys[name]) for name in self.NAMES}
        if any(e is None for e in loaded.values()):
            return False
        state = _avals(loaded["init"].out_avals[:-2])
        want = {"init": base_avals + _avals(loaded["init"].in_avals[len(base_avals):]),
                "step": base_avals + _avals(loaded["init"].in_avals[-1:]) + state,
                "postprocess": None, "jacobian": state}
        want["postprocess"] = want["step"] + _avals(loaded["init"].out_avals[-1:])
        for name, exported in loaded.items():
            if _avals(exported.in_avals) != want[name]:
                import warnings

                warnings.warn(f"exported program {self._keys[name]}: its inputs do not fit the "
                              "others'; tracing them instead", UserWarning, stacklevel=3)
                return False
        self._calls = {name: jax.jit(e.call) for name, e in loaded.items()}
        return True

    def _export_all(self, args) -> None:
        """Trace and export the four programs (init first: its trace gives the state's
        structure; the others from abstract inputs), store them, and use them."""
        from jax import export

        def spec(a):
            return jax.ShapeDtypeStruct(a.shape, a.dtype, weak_type=a.weak_type)

        init = export.export(jax.jit(self._flat("init")))(*args)
        state = [spec(a) for a in init.out_avals[:-2]]
        inputs = {"init": args, "step": (*args, *state),
                  "postprocess": (*args, *state, spec(init.out_avals[-1])), "jacobian": state}
        exported = {"init": init}
        for name in self.NAMES[1:]:
            exported[name] = export.export(jax.jit(self._flat(name)))(*inputs[name])
        for e in exported.values():
            e.serialize()  # (raises here, before anything is stored, if it cannot)
        for name, e in exported.items():
            self._cache.save_exported(self._keys[name], e)
        self._calls = {name: jax.jit(e.call) for name, e in exported.items()}

    def run(self, name, *args):
        return self._calls[name](*args)

    # -- the interface of _JitPrograms ---------------------------------------------------------

    def init(self):
        args = (*self._base, self.y0)
        if not self._calls and not self._load(_avals(self._base)):
            try:
                self._export_all(args)
            except Exception:  # noqa: BLE001 - not exportable (e.g. a host callback): jit
                self._jit = _JitPrograms(*self._inputs)
                return self._jit.init()
        *state, terminate, result = self.run("init", *args)
        return _FlatState(state, self), terminate, _result(result)

    def step(self, y, state):
        if self._jit is not None:
            return self._jit.step(y, state)
        new_y, *rest = self.run("step", *self._base, y, *state.leaves)
        *new_state, terminate, result, loss = rest
        return new_y, _FlatState(new_state, self), terminate, _result(result), loss

    def postprocess(self, y, state, result):
        if self._jit is not None:
            return self._jit.postprocess(y, state, result)
        return self.run("postprocess", *self._base, y, *state.leaves, result._value)


def _programs(solver, fn, y0, options):
    """:class:`_ExportedPrograms` where they apply (a Gauss-Newton-family solver, the persistent
    cache on, inputs a key can describe), else :class:`_JitPrograms`."""
    from difflight import _cache

    if isinstance(solver, optx.AbstractGaussNewton) and _cache.active_cache_dir() is not None:
        try:
            return _ExportedPrograms(solver, fn, y0, options)
        except _cache.NotDescribable:
            pass
    return _JitPrograms(solver, fn, y0, options)


class _CompileClock:
    """Seconds JAX spends tracing, lowering and compiling while the block runs.

    Listens to ``jax.monitoring``'s compile events and takes the union of their time spans:
    JAX reports only top-level traces, but an eager constant folded while a program is lowered
    is compiled inside that span, so durations alone would count it twice.
    """

    EVENTS = frozenset({
        "/jax/core/compile/jaxpr_trace_duration",
        "/jax/core/compile/jaxpr_to_mlir_module_duration",
        "/jax/core/compile/backend_compile_duration",
    })

    def __init__(self):
        self.spans: list[tuple[float, float]] = []

    def _listen(self, event, start, end, **kwargs):
        if event in self.EVENTS:
            self.spans.append((start, end))

    @property
    def total(self) -> float:
        total, reach = 0.0, -np.inf
        for start, end in sorted(self.spans):
            if end > reach:
                total += end - max(start, reach)
                reach = end
        return total

    def __enter__(self):
        jax.monitoring.register_event_time_span_listener(self._listen)
        return self

    def __exit__(self, *exc):
        jax.monitoring.unregister_event_time_span_listener(self._listen)


def _progress_printer(progress) -> Callable | None:
    if progress is False or progress is None:
        return None
    if callable(progress):
        return progress
    last = [-1.0]

    def show(step, loss, seconds, done):
        if done or step <= 1 or seconds - last[0] >= 0.25:
            last[0] = seconds
            print(f"  step {step:4d}   loss {loss:.6e}   {seconds:8.3f} s", file=sys.stderr,
                  flush=True)

    return show


@dataclasses.dataclass(frozen=True)
class History:
    """Per step: ``loss`` (``0.5 sum r^2`` at the accepted point after the step; index 0 is
    the start) and ``time`` (seconds since the start of the solve, compile time excluded)."""

    loss: np.ndarray
    time: np.ndarray

    @property
    def step_time(self) -> np.ndarray:
        """Seconds each step took (compile time excluded)."""
        return np.diff(self.time, prepend=0.0)


def iterate(solver, fn, y0, *, max_steps: int, options: dict | None = None, progress=None,
            observer: Callable | None = None):
    """Run ``solver`` on ``fn`` from ``y0`` step by step.

    ``progress`` is as for :func:`fit`; ``observer(step, y, loss, seconds)`` is called after
    every step with the (device) iterate, e.g. to record the path (benchmarks/solvers.py).

    Returns ``(y, state, result, steps, history, wall_time, compile_time)``; ``wall_time``
    excludes the compile time measured by ``jax.monitoring``. With the persistent compilation
    cache on and a Gauss-Newton-family solver the programs are exported ones
    (:class:`_ExportedPrograms`) and ``state`` is only the state's array leaves
    (:class:`_FlatState`).
    """
    options = {} if options is None else dict(options)
    show = _progress_printer(progress)
    programs = _programs(solver, fn, y0, options)
    losses, times = [], []
    with _CompileClock() as clock:
        t0 = time.perf_counter()
        state, terminate, result = programs.init()
        y, steps = y0, 0
        while (not bool(terminate) and bool(result == optx.RESULTS.successful)
               and steps < max_steps):
            y, state, terminate, result, loss = programs.step(y, state)
            steps += 1
            now = time.perf_counter() - t0 - clock.total
            losses.append(float(loss))
            times.append(now)
            if show is not None:
                show(steps, losses[-1], now, bool(terminate))
            if observer is not None:
                observer(steps, y, losses[-1], now)
        if bool(result == optx.RESULTS.successful) and not bool(terminate):
            result = optx.RESULTS.nonlinear_max_steps_reached
        y = programs.postprocess(y, state, result)
        jax.block_until_ready(y)
        wall = time.perf_counter() - t0 - clock.total
    history = History(loss=np.asarray(losses), time=np.asarray(times))
    return y, state, result, steps, history, wall, clock.total


# ---------------------------------------------------------------------------------------------
# What the data determine: standard errors and identifiability
# ---------------------------------------------------------------------------------------------


def _natural_flat(problem, v):
    return jnp.concatenate([jnp.ravel(x) for x in problem.natural(v)])


@eqx.filter_jit
def _linearisation(problem: Problem, u):
    return problem.raw_residual(u), problem.jacobian(u)


@eqx.filter_jit
def _jacobian_from_state(state):
    """``(r, J)`` at the accepted point of a Gauss-Newton-family state (no new Jacobian)."""
    return state.f_info.residual, state.f_info.jac.as_matrix()


@eqx.filter_jit
def _finish(problem: Problem, u):
    """The fitted scene, the free leaves, ``G = dx/du`` and ``x`` (natural, flat)."""
    g = jax.jacfwd(_natural_flat, argnums=1)(problem, u)
    return problem.scene(u), problem.natural(u), g, _natural_flat(problem, u)


@eqx.filter_jit
def _start(problem: Problem):
    return problem.u0()


_PROBLEM_PROGRAMS: dict[str, Callable] = {}


def _problem_program(name: str, body: Callable, problem: Problem, *arrays):
    """``body(problem, *arrays)`` (a tuple of arrays) as an exported program stored beside the
    persistent cache (as :class:`_ExportedPrograms` does for the solver), or ``None`` where
    that does not apply (cache off, a problem a key cannot describe): then the caller jits."""
    from difflight import _cache

    if _cache.active_cache_dir() is None:
        return None
    dyn, static = eqx.partition(problem, eqx.is_array)
    leaves, tree = jtu.tree_flatten(dyn)
    try:
        key = _cache.export_key(name, _cache.describe(static), _cache.describe(leaves),
                                _cache.describe(list(arrays)))
    except _cache.NotDescribable:
        return None
    if key is None:
        return None
    args = (*leaves, *arrays)
    if key in _PROBLEM_PROGRAMS and _PROBLEM_PROGRAMS[key] is None:
        return None  # could not be exported in this process
    call = _PROBLEM_PROGRAMS.get(key)
    if call is None:
        from jax import export

        exported = _cache.load_exported(key)
        if exported is not None and _avals(exported.in_avals) != _avals(args):
            _warnings.warn(f"exported program {key}: its inputs do not fit; tracing it instead",
                           UserWarning, stacklevel=3)
            exported = None
        if exported is None:
            def flat(*xs):
                p = eqx.combine(jtu.tree_unflatten(tree, list(xs[:len(leaves)])), static)
                return tuple(body(p, *xs[len(leaves):]))

            try:
                exported = export.export(jax.jit(flat))(*args)
                exported.serialize()
            except Exception:  # noqa: BLE001 - not exportable (e.g. a host callback): jit
                _PROBLEM_PROGRAMS[key] = None
                return None
            _cache.save_exported(key, exported)
        call = _PROBLEM_PROGRAMS[key] = jax.jit(exported.call)
    return call(*args)


def _start_body(problem: Problem):
    return (problem.u0(),)


def _finish_body(problem: Problem, u):
    g = jax.jacfwd(_natural_flat, argnums=1)(problem, u)
    return (*problem.natural(u), g, _natural_flat(problem, u))


def _start_any(problem: Problem):
    """:func:`_start`, from an exported program where one applies (no tracing when stored)."""
    out = _problem_program("start", _start_body, problem)
    return _start(problem) if out is None else out[0]


def _finish_any(problem: Problem, u):
    """:func:`_finish`, from an exported program where one applies; the scene is assembled on
    the host from the free leaves' natural values (``Problem._scene_from``)."""
    out = _problem_program("finish", _finish_body, problem, u)
    if out is None:
        return _finish(problem, u)
    *natural, g, x = out
    return problem._scene_from(natural), list(natural), g, x


def _residual_and_jacobian(problem: Problem, u, state=None):
    """``(r, J)`` at ``u``, read from the solver state when it holds them (saves compiling a
    second Jacobian program), else computed."""
    if isinstance(state, _FlatState):
        return state.residual_and_jacobian()
    f_info = getattr(state, "f_info", None)
    if isinstance(f_info, optx.FunctionInfo.ResidualJac):
        return _jacobian_from_state(state)
    return _linearisation(problem, u)


def _labels(problem: Problem) -> tuple[list[str], list[str], list[int | None]]:
    """Per unconstrained coordinate: its leaf name, element label, and natural flat index
    (``None`` for coordinates of coupled maps, which have no one natural entry)."""
    offsets, start = {}, 0
    for k, leaf in enumerate(problem.leaves):
        offsets[k] = start
        start += int(np.prod(leaf.shape, dtype=int))
    names, elems, nat = [], [], []
    for block in problem.blocks:
        if isinstance(block, _Elementwise):
            leaf = problem.leaves[block.members[0]]
            for i in range(block.size):
                names.append(leaf.name)
                elems.append(_element(leaf.shape, i))
                nat.append(offsets[block.members[0]] + i)
        elif isinstance(block, _Direction):
            leaf = problem.leaves[block.members[0]]
            for i in range(block.size):
                names.append(leaf.name)
                elems.append(f"[{i // 2}]" if block.count > 1 else "")
                nat.append(None)
        elif isinstance(block, _Cone | _FogRange):
            for k in block.members:
                leaf = problem.leaves[k]
                n = int(np.prod(leaf.shape, dtype=int))
                for i in range(n):
                    names.append(leaf.name)
                    elems.append(_element(leaf.shape, i))
                    nat.append(None)
        else:  # pragma: no cover
            raise TypeError(type(block))
    return names, elems, nat


def _element(shape: tuple[int, ...], flat: int) -> str:
    if not shape:
        return ""
    return "[" + ",".join(str(int(i)) for i in np.unravel_index(flat, shape)) + "]"


def _components(weights: np.ndarray, threshold: float) -> list[list[int]]:
    """Connected components of the graph ``i ~ j  iff |weights[i, j]| > threshold``."""
    n = weights.shape[0]
    seen, out = set(), []
    for i in range(n):
        if i in seen or abs(weights[i, i]) <= threshold:
            continue
        comp, todo = [], [i]
        seen.add(i)
        while todo:
            a = todo.pop()
            comp.append(a)
            for b in np.nonzero(np.abs(weights[a]) > threshold)[0]:
                if int(b) not in seen:
                    seen.add(int(b))
                    todo.append(int(b))
        out.append(sorted(comp))
    return out


def _join(names: list[str]) -> str:
    return names[0] if len(names) == 1 else ", ".join(names[:-1]) + " and " + names[-1]


def analyse(problem: Problem, u, *, rtol: float | None = None, state=None, finish=None):
    """Standard errors in natural parameters and identifiability at ``u``.

    With ``J = dr/du`` (m x n), column norms ``D`` and the SVD ``J D^-1 = U S V^T``:

    - ``sigma^2 = sum r^2 / (m - n)`` (m counts only residuals inside the masks);
    - ``Cov(u) = sigma^2 (J^T J)^-1 = sigma^2 D^-1 V S^-2 V^T D^-1`` and, by the delta method,
      ``Cov(x) = G Cov(u) G^T`` with ``G = dx/du``: the Gauss-Newton covariance in the natural
      parameters (for a bijective map it equals ``sigma^2 (J_x^T J_x)^-1``);
    - singular values ``S_k < rtol * S_max`` (default ``rtol = sqrt(eps)``) are null directions:
      the data do not determine the parameters with weight in them. Those parameters get an
      infinite standard error, and one warning per group names them, e.g. ``material.kd and
      lights[0].diffuse are not jointly identifiable ...: only their product is constrained``.
      Column scaling makes the test blind to units: it is the analysis of ``J_x`` for
      elementwise constraints, whatever their scale.

    ``state``: the final solver state, whose residual and Jacobian are reused when it has them;
    ``finish``: the output of ``_finish(problem, u)`` when already computed.
    Returns ``(stderr_flat (natural), warnings, condition_number, sigma, rss, reachable)``;
    ``reachable`` is the ``sum r^2`` that one Gauss-Newton step from ``u`` predicts, ``r``'s
    part outside the span of the live singular directions (``rss`` itself at a stationary
    point).
    """
    r, jac = (np.asarray(a, np.float64) for a in _residual_and_jacobian(problem, u, state))
    _, _, g, x = _finish(problem, u) if finish is None else finish
    g, x = np.asarray(g, np.float64), np.asarray(x, np.float64)
    dtype = jnp.result_type(u)
    eps = float(jnp.finfo(dtype).eps)
    rtol = float(np.sqrt(eps)) if rtol is None else float(rtol)
    m, n = problem.residual_count, problem.size
    rss = float(np.sum(r * r))
    msgs: list[str] = []
    names, elems, nat = _labels(problem)
    d = np.linalg.norm(jac, axis=0)
    dead = d <= 0
    for i in np.nonzero(dead)[0]:
        msgs.append(f"{names[i]}{elems[i]} has no effect on the residual (zero Jacobian column): "
                    "the data say nothing about it")
    d_safe = np.where(dead, 1.0, d)
    left, s, vt = np.linalg.svd(jac / d_safe, full_matrices=False)
    v = vt.T
    smax = s[0] if s.size and s[0] > 0 else 1.0
    null = s < rtol * smax
    cond = float(smax / s[-1]) if s.size and s[-1] > 0 else float("inf")
    # Coordinates with weight in the null space (basis-independent: the projector's diagonal).
    proj = v[:, null] @ v[:, null].T
    involved = (np.diag(proj) > 0.01) | dead
    live = proj.copy()  # parameters without any effect were reported above
    live[dead, :] = 0
    live[:, dead] = 0
    msgs += _null_messages(live, names, elems, nat, g, x, d_safe, s, null, smax)
    if m <= n:
        sigma2 = float("nan")
        msgs.append(f"only {m} residuals for {n} parameters: no standard errors")
    else:
        sigma2 = rss / (m - n)
    b = g @ (v / d_safe[:, None])  # natural x singular directions
    keep = ~null
    var = sigma2 * np.sum((b[:, keep] / s[keep]) ** 2, axis=1)
    depends = (np.abs(g[:, involved]).sum(axis=1) > 0) if involved.any() else np.zeros(len(x), bool)
    var = np.where(depends, np.inf, var)
    for msg in msgs:
        _warnings.warn(msg, IdentifiabilityWarning, stacklevel=3)
    reachable = rss  # unknown from a compressed (R factor) state: assume stationary
    if left.shape[0] == r.shape[0]:
        along = left[:, keep].T @ r
        reachable = max(rss - float(along @ along), 0.0)
    return np.sqrt(var), tuple(msgs), cond, float(np.sqrt(sigma2)), rss, reachable


def stall_message(u0, u, steps: int, rss: float, reachable: float, rtol: float,
                  atol: float) -> str | None:
    """Why a solve that optimistix calls successful is not a solution, or ``None``.

    Only when one Gauss-Newton step from the final point (``reachable``, from
    :func:`analyse`) would lower the loss ``0.5 sum r^2`` by more than the solver's own
    tolerance ``atol + rtol * loss`` (a fit at its noise floor is never flagged), two signs of a
    solve that stopped where it started or far from a stationary point: no parameter moved in
    ``steps >= 1`` steps; or that step predicts less than half the final ``sum r^2``. At a
    minimum the prediction equals ``rss``.
    """
    if not 0.5 * (rss - reachable) > atol + rtol * 0.5 * rss:
        return None
    if steps >= 1 and np.array_equal(np.asarray(u0), np.asarray(u)):
        return (f"no parameter moved in {steps} step(s), and the loss {0.5 * rss:.3g} is not "
                f"a minimum (one Gauss-Newton step predicts {0.5 * reachable:.3g}): the start "
                "is probably where the image does not depend on the free parameters (a light "
                "far away, a zero intensity); start closer or free fewer parameters")
    if reachable < 0.5 * rss:
        return (f"the solver stopped at loss {0.5 * rss:.3g}, but one Gauss-Newton step from "
                f"there predicts {0.5 * reachable:.3g}: not a minimum; try tighter rtol/atol, "
                "more steps or another start")
    return None


def _null_messages(proj, names, elems, nat, g, x, d, s, null, smax):
    """One message per group of leaves tied together by the null space."""
    if not null.any():
        return []
    cond = float(smax / max(float(s[null].min()), np.finfo(np.float64).tiny))
    groups: dict[tuple[str, ...], list] = {}
    for comp in _components(proj, 1e-3):
        leaves = tuple(dict.fromkeys(names[i] for i in comp))
        kind = _relation(comp, proj, nat, g, x, d)
        groups.setdefault(leaves, []).append((kind, "".join(elems[i] for i in comp[:1])))
    out = []
    for leaves, items in groups.items():
        kinds = {k for k, _ in items}
        if len(leaves) == 1:
            head = f"{leaves[0]} is not identifiable (condition number {cond:.1e})"
        else:
            head = (f"{_join(list(leaves))} are not jointly identifiable (condition number "
                    f"{cond:.1e})")
        if kinds == {"product"}:
            tail = "only their product is constrained"
        elif kinds == {"sum"}:
            tail = "only their sum is constrained"
        else:
            tail = "only a combination of them is constrained by the data"
        count = f"; {len(items)} null directions" if len(items) > 1 else ""
        out.append(f"{head}{count}: {tail}")
    return out


def _relation(comp, proj, nat, g, x, d) -> str:
    """``"product"``, ``"sum"`` or ``"other"`` for a 1-D null direction over two entries."""
    if len(comp) != 2 or any(nat[i] is None for i in comp):
        return "other"
    sub = proj[np.ix_(comp, comp)]
    w, vec = np.linalg.eigh(sub)
    direction = np.zeros(proj.shape[0])
    direction[comp] = vec[:, -1] / d[comp]
    dx = g @ direction
    a, b = (dx[nat[i]] for i in comp)
    xa, xb = (x[nat[i]] for i in comp)
    if abs(xa) > 0 and abs(xb) > 0:
        ra, rb = a / xa, b / xb
        if abs(ra + rb) <= 0.05 * max(abs(ra), abs(rb)):
            return "product"
    if abs(a + b) <= 0.05 * max(abs(a), abs(b)):
        return "sum"
    return "other"


# ---------------------------------------------------------------------------------------------
# fit
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class FitResult:
    """What :func:`fit` returns.

    Attributes:
        scene: the fitted :class:`difflight.Scene`.
        parameters, initial, stderr: the fitted values, the starting values and the standard
            errors of the free leaves, each with the structure of ``free(scene)``. Standard
            errors are ``inf`` for parameters the data do not determine (see ``warnings``).
        names: the free leaves' paths (``"lights[0].position"``), in the order of ``free``.
        constraints: each free leaf's constraint, in words.
        result: the ``optimistix.RESULTS`` code; ``success`` says whether it is ``successful``.
        steps: solver steps taken (optimistix counts rejected trust-region steps too).
        loss: final ``0.5 * sum r^2``; ``rmse``: ``sqrt(sum r^2 / m)``; ``sigma``: the noise
            estimate ``sqrt(sum r^2 / (m - n))``; ``n_residuals`` (m, inside the masks) and
            ``n_parameters`` (n, unconstrained scalars).
        wall_time: seconds of the solve, compile time excluded; ``compile_time``: seconds spent
            tracing and compiling during this call (0 when a same-structure fit ran before).
        history: loss and time per step (:class:`History`).
        warnings: identifiability messages (also issued as :class:`IdentifiabilityWarning`).
        condition_number: of the column-scaled Jacobian at the solution.
        solver: the solver's name.
        stalled: ``None``, or why a solve optimistix calls successful is not a solution (see
            :func:`stall_message`; also issued as :class:`StalledFitWarning`); ``success`` is
            False then.
        shadow_rounds: with ``fit(..., shadows=mesh)``, the number of samples (pixels;
            vertices for Gouraud, faces for flat observations) whose visibility (any light)
            changed after each solve; the last is 0 when the shadows settled.
            ``steps``, ``wall_time`` and ``compile_time`` are summed over the solves.
        structured: ``None``, or, when ``fit`` routed per-vertex / per-texel fields to the
            structured solver (see :func:`fit`), the full :class:`fitting.MeshMapsResult`
            (``observed``, ``held``, ``column_norm``, ``determined`` per unit). Then
            ``solver`` is ``"lm (sparse, mesh maps)"``, ``steps`` its iterations;
            ``stderr``, ``sigma``, ``condition_number`` and ``structured.determined`` come
            from one eigendecomposition of the column-scaled active ``J^T J`` (held units:
            ``inf`` stderr and no degree of freedom, ``sigma = sqrt(sum r^2 / (m -
            n_fitted))``; see ``fitting._mesh_route.standard_errors``), NaN (and
            ``determined=None``) above 1,000 fitted unknowns;
            ``warnings`` is one line per field with held or undetermined units, and
            ``history.time`` includes the host work of each iteration (the sparse
            factorisation).
    """

    scene: dl.Scene
    parameters: Any
    initial: Any
    stderr: Any
    names: tuple[str, ...]
    constraints: tuple[str, ...]
    result: Any
    steps: int
    loss: float
    rmse: float
    sigma: float
    n_residuals: int
    n_parameters: int
    wall_time: float
    compile_time: float
    history: History
    warnings: tuple[str, ...]
    condition_number: float
    solver: str
    leaf_index: tuple[int, ...] = ()
    stalled: str | None = None
    shadow_rounds: tuple[int, ...] = ()
    structured: Any = None  # fitting.MeshMapsResult | None (see the docstring)

    @property
    def success(self) -> bool:
        """The solve succeeded (optimistix's ``successful``) and did not stall."""
        return bool(self.result == optx.RESULTS.successful) and self.stalled is None

    @property
    def message(self) -> str:
        if self.structured is not None and not self.structured.converged:
            return self.structured.message
        if self.stalled is not None and bool(self.result == optx.RESULTS.successful):
            return f"stalled: {self.stalled}"
        return optx.RESULTS[self.result]

    def report(self, truth: dl.Scene | None = None) -> str:
        """A printed table: see :func:`fitting.report.table`."""
        return report.table(self, truth)

    def to_json(self, truth: dl.Scene | None = None) -> dict:
        """A JSON-serialisable dict: see :func:`fitting.report.to_json`."""
        return report.to_json(self, truth)


def _fit_with_shadows(scene, observations, free, mesh, max_rounds, **options) -> FitResult:
    """``fit`` with the shadows of ``mesh`` recomputed between solves (see ``fit``)."""
    from ._mesh_fit import MeshObservation
    from ._problem import _as_observations, _lit

    if not isinstance(mesh, dl.Mesh):
        raise TypeError(f"shadows: expected the difflight.Mesh that casts them, got "
                        f"{type(mesh).__name__}")
    if not isinstance(max_rounds, int) or max_rounds < 1:
        raise ValueError(f"max_shadow_rounds: expected an int >= 1, got {max_rounds!r}")
    obs = _as_observations(observations)
    for i, o in enumerate(obs):
        if not isinstance(o, MeshObservation):
            raise TypeError(f"observations[{i}]: shadows= needs MeshObservations (the shadow "
                            "rays start at its pixels, vertices or faces)")

    def visibilities(s):
        return [dl.visibility(mesh, _lit(s, o.lights), o.fragments, o.camera, shading=o.shading)
                for o in obs]

    def changed(a, b) -> int:
        """Samples (pixels, vertices or faces) where any light's visibility differs, over all
        observations."""
        count = 0
        for u, v in zip(a, b, strict=True):
            diff = [np.any(np.asarray(x) != np.asarray(y), axis=0)
                    for x, y in zip(u, v, strict=True)]
            count += int(np.count_nonzero(np.any(np.stack(diff), axis=0))) if diff else 0
        return count

    vis, current, rounds, results = visibilities(scene), scene, [], []
    for _ in range(max_rounds):
        shadowed = [eqx.tree_at(lambda o: o.visibility, o, tuple(v), is_leaf=lambda x: x is None)
                    for o, v in zip(obs, vis, strict=True)]
        result = fit(current, shadowed, free, **options)
        results.append(result)
        current = result.scene
        new = visibilities(current)
        rounds.append(changed(vis, new))
        vis = new
        if rounds[-1] == 0:
            break
    else:
        _warnings.warn(f"fit: the shadows still changed after {max_rounds} solves "
                       f"(pixels changed per solve: {rounds})", StalledFitWarning, stacklevel=3)
    return dataclasses.replace(
        result, shadow_rounds=tuple(rounds), steps=sum(r.steps for r in results),
        wall_time=sum(r.wall_time for r in results),
        compile_time=sum(r.compile_time for r in results))


def _solver_name(solver, obj) -> str:
    return solver if isinstance(solver, str) else type(obj).__name__


def _assemble(start: dl.Scene, free: Callable, fitted_scene: dl.Scene, leaves, *, fitted,
              initial, stderr, constraints, rss: float, m: int, n: int, sigma: float,
              **rest) -> FitResult:
    """A :class:`FitResult` from per-leaf lists (in the order of ``leaves``, the
    :class:`fitting._params.FreeLeaf` s of ``select_free(start, free)``): ``fitted``,
    ``initial`` and ``stderr`` are given the structure of ``free(start)``; ``loss = rss / 2``,
    ``rmse = sqrt(rss / m)``. ``rest``: the other fields, as they are."""
    _, template, _, _ = select_free(start, free)
    restructure = lambda vals: jtu.tree_map(lambda k: vals[k], template)  # noqa: E731
    return FitResult(
        scene=fitted_scene,
        parameters=restructure(fitted),
        initial=restructure(initial),
        stderr=restructure(stderr),
        names=tuple(leaf.name for leaf in leaves),
        constraints=tuple(constraints),
        loss=0.5 * rss,
        rmse=float(np.sqrt(rss / max(m, 1))),
        sigma=sigma,
        n_residuals=m,
        n_parameters=n,
        leaf_index=tuple(leaf.index for leaf in leaves),
        **rest,
    )


def _fit_structured(scene, observations, free, mesh, *, rtol, atol, max_steps, throw,
                    progress) -> FitResult:
    """``fit`` by :func:`fitting.fit_mesh_maps` (see ``fitting/_mesh_route.py``)."""
    from ._problem import _as_observations

    leaves, _, scene_leaves, _ = select_free(scene, free)
    show = _progress_printer(progress)
    losses, times = [], []
    with _CompileClock() as clock:
        t0 = time.perf_counter()

        def record(iteration, cost):
            now = time.perf_counter() - t0 - clock.total
            losses.append(0.5 * float(cost))
            times.append(now)
            if show is not None:
                show(iteration, losses[-1], now, False)

        structured = _mesh_route.solve(scene, mesh, observations, free, rtol=rtol, atol=atol,
                                       max_steps=max_steps, throw=throw, callback=record)
        wall = time.perf_counter() - t0 - clock.total
    if show is not None:
        show(int(structured.iterations), 0.5 * float(structured.cost), wall, True)
    m = sum(o.count for o in _as_observations(observations))
    n = sum(int(np.prod(leaf.shape, dtype=int)) for leaf in leaves)
    errors = _mesh_route.standard_errors(structured, mesh, observations, free, leaves=leaves,
                                         m=m)
    structured = eqx.tree_at(lambda r: r.determined, structured, errors.determined,
                             is_leaf=lambda x: x is None)
    msgs = _mesh_route.held_summary(structured)
    for msg in msgs:
        _warnings.warn(msg, IdentifiabilityWarning, stacklevel=3)
    fitted_leaves = jtu.tree_leaves(structured.scene)
    return _assemble(
        scene, free, structured.scene, leaves,
        fitted=[jnp.asarray(fitted_leaves[leaf.index]) for leaf in leaves],
        initial=[jnp.asarray(scene_leaves[leaf.index]) for leaf in leaves],
        stderr=[errors.stderr[leaf.index] for leaf in leaves],
        constraints=[_mesh_route.constraint_words(leaf.field) for leaf in leaves],
        rss=float(structured.cost), m=m, n=n, sigma=errors.sigma,
        result=_mesh_route.result_code(structured), steps=int(structured.iterations),
        wall_time=wall, compile_time=clock.total,
        history=History(loss=np.asarray(losses), time=np.asarray(times)), warnings=msgs,
        condition_number=errors.condition_number, solver=_mesh_route.SOLVER_NAME,
        structured=structured)


def fit(
    scene: dl.Scene,
    observations,
    free: Callable,
    *,
    solver: str | Any = "lm",
    rtol: float | None = None,
    atol: float | None = None,
    max_steps: int = 256,
    throw: bool = False,
    constraints=None,
    progress: bool | Callable = False,
    options: dict | None = None,
    learning_rate: float = 1e-2,
    identifiability_rtol: float | None = None,
    jacobian: str = "grouped",
    shadows: dl.Mesh | None = None,
    max_shadow_rounds: int = 8,
    buckets: bool = False,
) -> FitResult:
    """Fit the free parameters of ``scene`` to one or more observed images.

    Minimises ``0.5 * ||r(u)||^2`` over the unconstrained parameters ``u`` of the free leaves,
    with ``r`` the masked, weighted residuals of all observations (``fitting._problem``):

        r_o = sqrt(w_o) * m_o * (shade(scene_o, gbuffer_o, eye_o) - target_o)

    **Per-vertex and per-texel fields** (the structured route, ``fitting/_mesh_route.py``):
    when every observation is a :class:`fitting.MeshObservation` of one mesh and ``free``
    selects a per-vertex material array ``(V, c)`` or a :class:`difflight.Texture`, the solve
    is :func:`fitting.fit_mesh_maps`' (Levenberg-Marquardt on the sparse Jacobian: each pixel
    reads 3 vertices or 4 texels), not a dense m x n Jacobian with a column per unknown; other
    free leaves (scalar or RGB materials, light parameters) come along as its globals. The
    result is a :class:`FitResult` as always, with ``structured`` holding the
    :class:`fitting.MeshMapsResult` (see :class:`FitResult` for what differs: ``stderr``
    from the sparse Jacobian, NaN above 1,000 fitted unknowns; one warning line per field
    for the units held at their initial values). The arguments map as follows:

    * ``max_steps``: its iterations (at least 1); ``rtol``, ``atol``: its step tolerances
      (default ``0.1 sqrt(eps)``); ``throw``: as given; ``progress``: per iteration.
    * ``shadows=mesh``: supported: each round's solve is routed, with the visibility of the
      round held fixed (pixels, vertices or faces, as ``MeshObservation`` holds it).
    * ``buckets`` and ``learning_rate`` have no effect there (no optimistix program to reuse;
      no Adam).
    * ``solver`` other than ``"lm"``, ``constraints``, ``options`` and
      ``identifiability_rtol``: refused (``ValueError`` naming the argument): the structured
      solver bounds the fields by name (kd in [0, 1], shininess >= 1, coefficients and light
      colours >= 0) and has no other solvers or settings; a silent fall back to the dense
      path would be a different, far slower solve (51 s against 0.03 s at V = 162).
    * ``jacobian="dense"`` or ``"autodiff"``: the dense optimistix path, as asked (an explicit
      choice; the default ``"grouped"`` and ``"auto"`` route). It can only take per-vertex
      arrays with ``"gouraud"`` observations.

    Args:
        scene: the initial guess, a :class:`difflight.Scene` holding the lights of every
            observation (an observation lights its subset ``Observation.lights``).
        observations: an :class:`Observation`, a ``(gbuffer, target)`` pair, or a sequence.
        free: the leaves to fit, ``lambda s: (s.material.kd, s.lights[0].position)``.
        solver: ``"lm"`` (Levenberg-Marquardt, default), ``"gn"`` (Gauss-Newton),
            ``"dogleg"``, ``"bfgs"``, ``"adam"`` (``optax.adam(learning_rate)``), or any
            optimistix least-squares solver or minimiser object.
        rtol, atol: optimistix's Cauchy termination tolerances on the step and the residual;
            default 1e-8 in float64 and 1e-5 in float32 (:func:`default_tolerance`).
        max_steps: the most solver steps. ``throw``: raise :class:`FitError` when the solve
            does not succeed (default: return the result with its ``result`` code).
        constraints: per-leaf overrides of the default reparameterisations (see
            :func:`fitting.make_problem`, and the table in ``fitting._params``).
        progress: print step, loss and time to stderr while solving (or a callable
            ``(step, loss, seconds, done) -> None``).
        options: passed to the solver (e.g. ``{"jac": "bwd"}`` for the Gauss-Newton family).
        learning_rate: Adam's learning rate (in unconstrained units).
        identifiability_rtol: singular values of the column-scaled Jacobian below this times
            the largest are null directions (default ``sqrt(eps)``).
        jacobian: ``"grouped"`` (default) builds the Jacobian once per step in forward mode,
            one pass per parameter group, and every solver reuses it; ``"dense"`` does it in
            one ``jax.jacfwd``; ``"autodiff"`` lets optimistix differentiate the renderer
            (see :func:`fitting.make_problem`); ``"auto"`` takes ``"dense"`` for small
            problems, where tracing one pass per group costs more than it saves (the
            ``difflight`` command's choice; ``fitting._problem.AUTO_DENSE_MAX``). With free
            per-vertex or per-texel fields on meshes, ``"grouped"`` and ``"auto"`` take the
            structured route (above), ``"dense"`` and ``"autodiff"`` the dense path.
        shadows: the :class:`difflight.Mesh` that casts the shadows (every observation a
            :class:`fitting.MeshObservation` of it): the visibility is computed with
            :func:`difflight.visibility` (at the pixels, vertices or face centroids of each
            observation's shading model) for the start, held fixed during a solve (it is
            discrete: the gradient ignores shadow boundaries), recomputed for the solved scene,
            and the fit repeated from there until no sample's visibility changes, at most
            ``max_shadow_rounds`` solves (a :class:`StalledFitWarning` if they still change).
            ``FitResult.shadow_rounds`` reports the changed samples per solve.
        buckets: pad the compacted observations to a few bucket sizes with weight 0 (see
            :func:`fitting.make_problem`), so that a new mask whose pixel count shares a
            bucket reuses the compiled solver (no compile at all in the same process).

    Returns:
        A :class:`FitResult`.
    """
    if shadows is not None:
        return _fit_with_shadows(
            scene, observations, free, shadows, max_shadow_rounds, solver=solver, rtol=rtol,
            atol=atol, max_steps=max_steps, throw=throw, constraints=constraints,
            progress=progress, options=options, learning_rate=learning_rate,
            identifiability_rtol=identifiability_rtol, jacobian=jacobian, buckets=buckets)
    if not isinstance(max_steps, int) or max_steps < 0:
        raise ValueError(f"max_steps: expected an int >= 0, got {max_steps!r}")
    check_settings(rtol=rtol, atol=atol, learning_rate=learning_rate)
    if jacobian in ("grouped", "auto"):
        mesh, fields = _mesh_route.route_mesh(scene, observations, free)
        if mesh is not None:
            _mesh_route.check_arguments(fields, solver=solver, constraints=constraints,
                                        options=options,
                                        identifiability_rtol=identifiability_rtol)
            return _fit_structured(scene, observations, free, mesh, rtol=rtol, atol=atol,
                                   max_steps=max_steps, throw=throw, progress=progress)
    problem = make_problem(scene, observations, free, constraints=constraints,
                           jacobian=jacobian, buckets=buckets)
    u0 = _start_any(problem)
    tol = default_tolerance(u0.dtype)
    rtol = tol if rtol is None else float(rtol)
    atol = tol if atol is None else float(atol)
    solver_obj = make_solver(solver, rtol, atol, learning_rate=learning_rate)
    least_squares = isinstance(solver_obj, optx.AbstractLeastSquaresSolver)
    fn = problem if least_squares else _HalfSumSquares(problem)
    u, state, result, steps, history, wall, compile_time = iterate(
        solver_obj, fn, u0, max_steps=max_steps, options=options, progress=progress)
    name = _solver_name(solver, solver_obj)
    if throw and not bool(result == optx.RESULTS.successful):
        raise FitError(f"fit: the {name} solve did not succeed after {steps} steps: "
                       f"{optx.RESULTS[result]} (pass throw=False to get the result anyway)")
    finish = _finish_any(problem, u)
    fitted_scene, fitted, _, _ = finish
    stderr_flat, msgs, cond, sigma, rss, reachable = analyse(
        problem, u, rtol=identifiability_rtol, state=state if steps else None, finish=finish)
    stalled = None
    if bool(result == optx.RESULTS.successful):
        stalled = stall_message(u0, u, steps, rss, reachable, rtol, atol)
        if stalled is not None:
            _warnings.warn(f"fit: {stalled}", StalledFitWarning, stacklevel=2)
            if throw:
                raise FitError(f"fit: the {name} solve stalled after {steps} steps: {stalled}")
    initial = [jnp.asarray(problem.scene_leaves[leaf.index]) for leaf in problem.leaves]
    sizes = [int(np.prod(leaf.shape, dtype=int)) for leaf in problem.leaves]
    splits = np.split(stderr_flat, np.cumsum(sizes)[:-1])
    stderr = [s.reshape(leaf.shape) for s, leaf in zip(splits, problem.leaves, strict=True)]
    constraint_words = [""] * len(problem.leaves)
    for block in problem.blocks:
        for k in block.members:
            constraint_words[k] = block.describe()
    return _assemble(
        scene, free, fitted_scene, problem.leaves, fitted=fitted, initial=initial,
        stderr=stderr, constraints=constraint_words, rss=rss, m=problem.residual_count,
        n=problem.size, sigma=sigma, result=result, steps=steps, wall_time=wall,
        compile_time=compile_time, history=history, warnings=msgs, condition_number=cond,
        solver=name, stalled=stalled)
