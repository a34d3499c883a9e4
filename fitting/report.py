"""Reports of a fit: a printed table and a JSON-serialisable dict.

Parameter errors (when the true scene is known) are relative, entry by entry:

    error_j = |fitted_j - true_j| / |true_j|,   or  / max_k |true_k|  (k over the leaf)
                                                 where |true_j| < 1e-3 max_k |true_k|

so that a component that is truly (almost) zero, such as one coordinate of a direction, is
measured against the size of its vector rather than against itself. Directions are compared
as unit vectors (a fitted direction is unit length; the true one need not be).
"""

from __future__ import annotations

import math
from typing import Any

import jax.tree_util as jtu
import numpy as np

# A fitting.FitResult (or anything with its attributes). This module stands below _solve,
# which imports it; it imports nothing of the fitting package.
FitResult = Any

__all__ = ["rows", "table", "to_json", "parameter_errors", "max_error", "failure_text"]


def _leaf_values(result: FitResult, truth) -> list[np.ndarray | None]:
    if truth is None:
        return [None] * len(result.names)
    want = jtu.tree_structure(result.scene)
    if jtu.tree_structure(truth) != want:
        raise ValueError("truth: must be a scene with the same structure as the fitted scene "
                         "(same lights, material fields, fog)")
    leaves = jtu.tree_leaves(truth)
    out = []
    for idx, constraint in zip(result.leaf_index, result.constraints, strict=True):
        v = np.asarray(leaves[idx], np.float64)
        if constraint.startswith("unit vector"):
            v = v / np.linalg.norm(v, axis=-1, keepdims=True)
        out.append(v)
    return out


def _relative(fitted: np.ndarray, true: np.ndarray) -> np.ndarray:
    scale = float(np.max(np.abs(true))) if true.size else 0.0
    denom = np.where(np.abs(true) >= 1e-3 * scale, np.abs(true), scale)
    diff = np.abs(fitted - true)
    return np.where(denom > 0, diff / np.where(denom > 0, denom, 1.0), diff)


def _per_leaf(result: FitResult):
    return ([np.asarray(x, np.float64) for x in jtu.tree_leaves(result.parameters)],
            [np.asarray(x, np.float64) for x in jtu.tree_leaves(result.initial)],
            [np.asarray(x, np.float64) for x in jtu.tree_leaves(result.stderr)])


def parameter_errors(result: FitResult, truth) -> dict[str, float]:
    """The largest relative error (module docstring) of each free leaf, by name."""
    fitted, _, _ = _per_leaf(result)
    return {name: float(np.max(_relative(f, t)))
            for name, f, t in zip(result.names, fitted, _leaf_values(result, truth), strict=True)}


def max_error(result: FitResult, truth) -> float:
    """The largest relative parameter error over all free leaves."""
    return max(parameter_errors(result, truth).values())


def _element(shape, flat) -> str:
    if not shape:
        return ""
    return "[" + ",".join(str(int(i)) for i in np.unravel_index(flat, shape)) + "]"


def rows(result: FitResult, truth=None) -> list[dict]:
    """One dict per scalar of the free leaves: name, true, initial, fitted, stderr, error."""
    fitted, initial, stderr = _per_leaf(result)
    out = []
    for name, f, i, s, t in zip(result.names, fitted, initial, stderr,
                                _leaf_values(result, truth), strict=True):
        err = None if t is None else _relative(f, t)
        for j in range(f.size):
            row = {"name": name + _element(f.shape, j), "initial": float(i.ravel()[j]),
                   "fitted": float(f.ravel()[j]), "stderr": float(s.ravel()[j])}
            if t is not None:
                row["true"] = float(t.ravel()[j])
                row["error"] = float(err.ravel()[j])
            out.append(row)
    return out


def _fmt(x) -> str:
    return f"{x:.6g}" if math.isfinite(x) else str(x)


def table(result: FitResult, truth=None) -> str:
    """A fixed-width table of the parameters and a summary of the solve."""
    rs = rows(result, truth)
    cols = ["parameter"] + (["true"] if truth is not None else []) + ["initial", "fitted",
                                                                       "std. error"]
    if truth is not None:
        cols.append("rel. error")
    body = []
    for r in rs:
        line = [r["name"]] + ([_fmt(r["true"])] if truth is not None else [])
        line += [_fmt(r["initial"]), _fmt(r["fitted"]),
                 _fmt(r["stderr"]) if result.success else "-"]
        if truth is not None:
            line.append(f"{r['error']:.1e}")
        body.append(line)
    widths = [max(len(c), *(len(b[k]) for b in body)) if body else len(c)
              for k, c in enumerate(cols)]
    fmt_line = lambda cells: "  ".join(  # noqa: E731
        c.ljust(w) if k == 0 else c.rjust(w)
        for k, (c, w) in enumerate(zip(cells, widths, strict=True)))
    lines = [fmt_line(cols), "  ".join("-" * w for w in widths)] + [fmt_line(b) for b in body]
    status = "converged" if result.success else "NOT converged"
    lines.append("")
    lines.append(
        f"{result.solver}: {status} after {result.steps} steps, {result.wall_time:.3f} s "
        f"(+ {result.compile_time:.2f} s compile); loss {result.loss:.3e}, RMSE "
        f"{result.rmse:.3e}, {result.n_parameters} parameters, {result.n_residuals} residuals, "
        f"condition number {result.condition_number:.2e}")
    if truth is not None and rs:
        lines.append(f"largest relative parameter error: {max(r['error'] for r in rs):.2e}")
    if not result.success:
        lines.append(failure_text(result))
    for w in result.warnings:
        lines.append(f"WARNING: {w}")
    return "\n".join(lines)


_ADVICE = ("try a start closer to the answer, fewer free parameters, or Levenberg-Marquardt "
           "(solver \"lm\")")


def failure_text(result: FitResult) -> str:
    """Plain words for a fit that did not converge: what happened and what to try."""
    import optimistix as optx

    code = result.result
    if getattr(result, "stalled", None):
        what = f"the solve stalled: {result.stalled}"
    elif code == optx.RESULTS.nonlinear_max_steps_reached or code == optx.RESULTS.max_steps_reached:
        what = (f"the solver used all {result.steps} allowed steps without meeting its "
                "tolerance; allow more steps (max_steps, --max-steps), or " + _ADVICE)
    elif code == optx.RESULTS.nonlinear_divergence:
        what = "the solver diverged (the loss grew); " + _ADVICE
    elif code == optx.RESULTS.nonfinite or code == optx.RESULTS.nonfinite_input:
        what = ("NaN or Inf appeared during the solve; check the target and G-buffer for "
                "non-finite values, or " + _ADVICE)
    else:
        what = (f"the solver stopped early (optimistix: {result.message.strip()}); " + _ADVICE)
    return (f"NOT converged: {what}. The fitted values are where it stopped; standard errors "
            "are only meaningful at a converged point and are not shown.")


def _clean(x):
    """JSON-safe: non-finite floats become the strings "inf", "-inf", "nan"."""
    if isinstance(x, float) and not math.isfinite(x):
        return "nan" if math.isnan(x) else ("inf" if x > 0 else "-inf")
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    return x


def to_json(result: FitResult, truth=None) -> dict:
    """Everything of :func:`table` as plain JSON types (non-finite numbers as strings)."""
    fitted, initial, stderr = _per_leaf(result)
    truths = _leaf_values(result, truth)
    params = []
    for name, cons, f, i, s, t in zip(result.names, result.constraints, fitted, initial, stderr,
                                      truths, strict=True):
        entry = {"name": name, "shape": list(f.shape), "constraint": cons,
                 "initial": i.tolist(), "fitted": f.tolist(), "stderr": s.tolist()}
        if t is not None:
            entry["true"] = t.tolist()
            entry["error"] = _relative(f, t).tolist()
            entry["max_error"] = float(np.max(_relative(f, t)))
        params.append(entry)
    out = {
        "solver": result.solver,
        "success": result.success,
        "result": result.message,
        "steps": result.steps,
        "loss": result.loss,
        "rmse": result.rmse,
        "sigma": result.sigma,
        "n_parameters": result.n_parameters,
        "n_residuals": result.n_residuals,
        "wall_time": result.wall_time,
        "compile_time": result.compile_time,
        "condition_number": result.condition_number,
        "warnings": list(result.warnings),
        "history": {"loss": result.history.loss.tolist(), "time": result.history.time.tolist()},
        "parameters": params,
    }
    if truth is not None and params:
        out["max_error"] = max(p["max_error"] for p in params)
    return _clean(out)
