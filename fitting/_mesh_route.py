"""``fitting.fit``'s route to the structured solver: per-vertex and per-texel fields on meshes.

When every observation is a :class:`fitting.MeshObservation` of one mesh and ``free`` selects
at least one per-unit material field (a per-vertex array ``(V, c)`` or a
:class:`difflight.Texture`), :func:`fitting.fit` hands the solve to
:func:`fitting.fit_mesh_maps`: its Jacobian ``sqrt(w) S_out D S_in`` is sparse (each pixel reads
3 vertices or 4 texels) and costs K forward passes (K free channels) however many vertices there
are, where the dense optimistix path costs one pass per unknown (3 V for kd) and holds an
m x 3V matrix. This module decides whether to route, checks which of ``fit``'s arguments the
structured solver can honour, and translates its :class:`fitting.MeshMapsResult` into the
pieces of a :class:`fitting.FitResult` (which ``fitting._solve`` assembles).

The cost is the same in both: ``fit``'s loss ``0.5 sum r^2`` with ``r = sqrt(w) m (I - T)``
is half of ``fit_mesh_maps``' ``cost = sum w (I - T)^2`` over the masks.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import optimistix as optx

import difflight as dl

from ._mesh_fit import MeshObservation
from ._mesh_maps import MeshMapsResult, MeshMapsRESULTS, fit_mesh_maps, mesh_maps_jacobian
from ._mesh_maps_setup import bounds_of, layout, leaf_columns, per_unit_fields
from ._problem import _as_observations

__all__ = ["route_mesh", "check_arguments", "solve", "result_code", "constraint_words",
           "held_summary", "standard_errors", "SOLVER_NAME", "COVARIANCE_MAX"]

SOLVER_NAME = "lm (sparse, mesh maps)"

#: Standard errors (and ``determined``) are computed up to this many fitted (not held)
#: unknowns: a dense eigendecomposition of the active ``J^T J``, O(n^3); above it they are NaN
#: (``determined=None``; ``fit_mesh_maps(..., identifiability=True)`` computes it at any size).
#: Measured on the 2-core AMD EPYC under load 2.5 (``numpy.linalg.eigh``): n = 678 in 0.19 s,
#: 1,000 in 1.5 s, 2,400 in 10 s, against 0.1-0.2 s for the whole solve at V = 2,562.
COVARIANCE_MAX = 1000

#: How each ``MeshMapsRESULTS`` reads as an ``optimistix.RESULTS`` code: ``successful`` only
#: when the solve converged. ``stalled`` (the damping reached its cap with no step accepted)
#: has no optimistix counterpart; ``nonlinear_divergence`` is the nearest failure code, and
#: ``FitResult.message`` gives the structured solver's own words.
_CODES = (
    (MeshMapsRESULTS.successful, optx.RESULTS.successful),
    (MeshMapsRESULTS.max_steps_reached, optx.RESULTS.nonlinear_max_steps_reached),
    (MeshMapsRESULTS.stalled, optx.RESULTS.nonlinear_divergence),
    (MeshMapsRESULTS.linear_solve_failed, optx.RESULTS.nonfinite),
)


def _same_mesh(a: dl.Mesh, b: dl.Mesh) -> bool:
    """The same topology, vertices and uv (what the structured solver reads of a mesh)."""
    if a is b:
        return True
    if not np.array_equal(a.faces, b.faces):
        return False
    if not np.array_equal(np.asarray(a.vertices), np.asarray(b.vertices)):
        return False
    if (a.uv is None) != (b.uv is None):
        return False
    return a.uv is None or np.array_equal(np.asarray(a.uv), np.asarray(b.uv))


def route_mesh(scene, observations, free: Callable) -> tuple[dl.Mesh | None, tuple[str, ...]]:
    """``(mesh, fields)`` when ``fit`` should route to :func:`fitting.fit_mesh_maps`: every
    observation a :class:`MeshObservation` of one mesh (the same object, or equal faces,
    vertices and uv), and ``free`` selecting the per-unit material ``fields`` (e.g.
    ``("kd",)``). Otherwise ``(None, ())``, also for input the dense path will reject with its
    own error message."""
    if not isinstance(scene, dl.Scene):
        return None, ()
    try:
        obs = _as_observations(observations)
    except (TypeError, ValueError):
        return None, ()
    if not all(isinstance(o, MeshObservation) and o.mesh is not None for o in obs):
        return None, ()
    mesh = obs[0].mesh
    if not all(_same_mesh(mesh, o.mesh) for o in obs[1:]):
        return None, ()
    fields = per_unit_fields(free, scene, mesh)
    return (mesh, fields) if fields else (None, ())


def check_arguments(fields: tuple[str, ...], *, solver, constraints, options,
                    identifiability_rtol) -> None:
    """Refuse, naming the argument, what the structured solver cannot honour (each message
    points to ``jacobian="dense"``, which keeps the dense optimistix path)."""
    what = " and ".join(f"material.{f}" for f in fields)
    head = (f"fitting.fit: {what} (per-vertex / per-texel) is fitted by the structured "
            "Levenberg-Marquardt of fitting.fit_mesh_maps (sparse Jacobian)")
    dense = ("; pass jacobian='dense' for the dense optimistix path (an m x n Jacobian with a "
             "column per unknown; per-vertex arrays with shading='gouraud' only)")
    if not (isinstance(solver, str) and solver == "lm"):
        name = solver if isinstance(solver, str) else type(solver).__name__
        raise ValueError(f"solver: {head}, which has no {name!r} solver; pass solver='lm'"
                         + dense)
    if constraints:
        raise ValueError(f"constraints: {head}, which bounds each field by its name (kd in "
                         "[0, 1], shininess >= 1, coefficients and light colours >= 0, the rest "
                         "free) and takes no other constraints" + dense)
    if options:
        raise ValueError(f"options: {head}, which takes no optimistix solver options" + dense)
    if identifiability_rtol is not None:
        raise ValueError(f"identifiability_rtol: {head}, which reports identifiability per "
                         "unit with its own threshold (MeshMapsResult.determined, "
                         "FitResult.structured)" + dense)


def solve(scene, mesh: dl.Mesh, observations, free: Callable, *, rtol, atol, max_steps: int,
          throw: bool, callback: Callable[[int, float], None] | None) -> MeshMapsResult:
    """:func:`fitting.fit_mesh_maps` with ``fit``'s settings: ``rtol`` / ``atol`` are its step
    tolerances (``None``: its default ``0.1 sqrt(eps)``), ``max_steps`` its iterations,
    ``throw`` as given (``fit``'s default ``False``), the direct (SuperLU) linear solver;
    ``determined`` is left to :func:`standard_errors` (one eigendecomposition for both)."""
    return fit_mesh_maps(scene, mesh, observations, free=free, rtol=rtol, atol=atol,
                         max_steps=max_steps, throw=throw, callback=callback,
                         identifiability=False)  # standard_errors decomposes J^T J once


def result_code(structured: MeshMapsResult):
    """The ``optimistix.RESULTS`` code of a structured solve (see ``_CODES``)."""
    for key, code in _CODES:
        if bool(structured.result == key):
            return code
    raise AssertionError(f"unknown MeshMapsRESULTS {structured.result!r}")  # pragma: no cover


def constraint_words(field: str) -> str:
    """The bounds the structured solver keeps a leaf in (projected Levenberg-Marquardt steps),
    in words, by the leaf's field name."""
    lo, hi = bounds_of(field)
    if np.isfinite(lo) and np.isfinite(hi):
        return f"in [{lo:g}, {hi:g}] (projected bounds)"
    if np.isfinite(lo):
        return f">= {lo:g} (projected bounds)"
    return "unconstrained"


def held_summary(structured: MeshMapsResult) -> tuple[str, ...]:
    """One line per free per-unit field that has units held at their initial values or fitted
    but not determined (``()`` when every unit is fitted and determined): the counts, not one
    message per component."""
    out = []
    for name, seen in structured.observed.items():
        seen = np.asarray(seen)
        held = np.asarray(structured.held[name])
        kind = "texels" if seen.ndim == 2 else "vertices"
        undetermined = 0
        if structured.determined is not None:
            undetermined = int(np.count_nonzero(~held & ~np.asarray(structured.determined[name])))
        if not held.any() and not undetermined:
            continue
        line = (f"material.{name}: {int(held.sum())} of {held.size} {kind} held at their "
                f"initial values ({int((held & ~seen).sum())} seen by no pixel, "
                f"{int((held & seen).sum())} seen but without effect on the image)")
        if undetermined:
            line += (f"; {undetermined} of the {int((~held).sum())} fitted are determined only "
                     "in combination with others")
        out.append(line + " (FitResult.structured: observed, held, determined)")
    return tuple(out)


class Errors(NamedTuple):
    """What :func:`standard_errors` returns: ``stderr`` per free leaf (scene leaf index ->
    array of the leaf's shape), the ``condition_number`` of the column-scaled Jacobian's
    active columns, ``sigma``, the number of fitted unknowns ``active``, and ``determined``
    (per free per-unit field, as ``MeshMapsResult.determined``; ``None`` when not computed)."""

    stderr: dict
    condition_number: float
    sigma: float
    active: int
    determined: dict | None


def _fitted_count(structured: MeshMapsResult, leaves) -> int:
    """Unknowns the solver did not hold: every free scalar less the held units' channels."""
    count = sum(int(np.prod(leaf.shape, dtype=int)) for leaf in leaves)
    for name, held in structured.held.items():
        channels = np.shape(structured.column_norm[name])[-1]
        count -= int(np.count_nonzero(np.asarray(held))) * channels
    return count


def standard_errors(structured: MeshMapsResult, mesh: dl.Mesh, observations, free: Callable,
                    *, leaves, m: int) -> Errors:
    """Gauss-Newton standard errors and identifiability at the fitted scene, from the
    structured solver's sparse Jacobian (physical units: the solver has no
    reparameterisation), in one dense eigendecomposition.

    With ``J_a`` the active columns (``diag(J^T J) > eps^2 max``: the unknowns the solver did
    not hold), column norms ``D`` and ``(J_a D^-1)^T (J_a D^-1) = V Lambda V^T``: null
    directions are eigenvalues ``<= 10 n_a eps lambda_max`` (``fit_mesh_maps``' rule, here on
    the column-scaled matrix, so that a light position and a kd are compared in the same
    units); an unknown is *determined* when ``|P_null e_i| <= 1e-6``; ``sigma^2 = sum r^2 /
    (m - n_a)`` (held unknowns are not fitted: no degree of freedom); ``Var(x_i) = sigma^2
    sum_k V_ik^2 / (D_i^2 lambda_k)`` over the other eigenvalues, ``inf`` for unknowns that
    are held or not determined. The condition number is ``sqrt(lambda_max / lambda_min)``.
    Above :data:`COVARIANCE_MAX` fitted unknowns nothing is relinearised or decomposed:
    NaN standard errors and condition number, ``determined=None``.
    """
    rss = float(structured.cost)
    n_fit = _fitted_count(structured, leaves)
    if n_fit > COVARIANCE_MAX:
        sigma = float(np.sqrt(rss / (m - n_fit))) if m > n_fit else float("nan")
        return Errors({leaf.index: np.full(leaf.shape, np.nan) for leaf in leaves},
                      float("nan"), sigma, n_fit, None)
    scene = structured.scene
    r, jac = mesh_maps_jacobian(scene, mesh, observations, free=free)
    eps = float(np.finfo(r.dtype).eps)
    r = np.asarray(r, np.float64)
    jac = jac.tocsc().astype(np.float64)
    d2 = np.asarray(jac.multiply(jac).sum(axis=0)).ravel()
    active = d2 > eps**2 * max(float(d2.max(initial=0.0)), np.finfo(np.float64).tiny)
    n_a = int(active.sum())
    sigma = float(np.sqrt(float(r @ r) / (m - n_a))) if m > n_a else float("nan")
    d = np.sqrt(d2[active])
    ja = jac[:, np.flatnonzero(active)]
    ev, vec = np.linalg.eigh((ja.T @ ja).toarray() / np.outer(d, d))
    lam_max = max(float(ev[-1]) if ev.size else 0.0, 0.0)
    null = ev <= 10 * n_a * eps * lam_max
    cond = float(np.sqrt(lam_max / ev[0])) if ev.size and ev[0] > 0 else float("inf")
    determined = np.zeros(jac.shape[1], bool)
    determined[active] = np.sqrt(np.sum(vec[:, null] ** 2, axis=1)) <= 1e-6
    var = sigma**2 * np.sum((vec[:, ~null] / d[:, None]) ** 2 / ev[~null], axis=1)
    flat = np.full(jac.shape[1], np.inf)
    flat[active] = np.where(determined[active], np.sqrt(var), np.inf)
    columns = leaf_columns(free, scene, mesh)
    stderr = {}
    for leaf in leaves:
        offset, size = columns[leaf.index]
        stderr[leaf.index] = flat[offset:offset + size].reshape(leaf.shape)
    per_field = {}
    for f in layout(free, scene, mesh)[0]:
        if f.free:
            block = determined[f.offset:f.offset + f.size].reshape(f.shape)
            per_field[f.name] = np.all(block, axis=-1)
    return Errors(stderr, cond, sigma, n_a, per_field)
