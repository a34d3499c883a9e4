"""Solvers side by side: time to recover the parameters, for difflight's fitting and for scipy.

Run:  .venv/bin/python benchmarks/solvers.py [--quick]
Writes benchmarks/results/solvers.json and benchmarks/results/solvers.md.

Two problems, float32, CPU:

* ``goal`` (the issue's performance goal): a 128 x 128 sphere on a plane, two point lights in one
  module, 18 free parameters (each light's position, diffuse and specular RGB), started 25 % off.
* ``demo``: ``difflight demo``'s problem at its default size (96 x 128, point + directional +
  spot light, 11 fields = 23 scalars, 20-30 % off).

Solvers: ``fitting.fit``'s LM (default), GN, Dogleg, BFGS and Adam (best of a few learning
rates), and ``scipy.optimize.least_squares(method="lm")`` (MINPACK) on the *same* residual in
natural parameters, with the residual and its forward-mode Jacobian (``jax.jacfwd``) jitted:
the issue's baseline. Per solver: steps (optimistix counts rejected trust-region steps; for
scipy, residual / Jacobian evaluations), wall time with compile time excluded (warm: best of
``--repeat`` runs), compile time (first run), final largest relative parameter error, and the
time at which that error first fell below 1e-6 (``t(1e-6)``; for scipy: the first residual
evaluation at such a point, which flatters scipy slightly).

What mattered (the ``ablation`` table, LM on the goal problem, each row adds one change to the
one above; wall seconds, compile excluded, 2-core Xeon, measured 2026-12-12 under load ~4):

1. optimistix's default ``LevenbergMarquardt``: ``lineax.QR`` of the (m + n) x n damped
   Jacobian, built column by column from ``jax.linearize``; float32 tolerances 1e-8: 5.5 s;
2. ``lineax.Normal(lineax.Cholesky())``, i.e. solve ``(J^T J + lambda I) dx = -J^T r`` (n x n)
   instead of QR-factoring the tall matrix: 1.4 s (4x);
3. a dense Jacobian from one ``jax.jacfwd`` (a ``custom_jvp`` on the residual returns
   ``J @ du``): no gain (1.8 s): every tangent still travels the whole shading graph;
4. the same Jacobian from one forward pass per parameter *group* (intensities and material
   coefficients; each light module's geometry; the rest), so a tangent only travels the part
   of the graph its parameters reach: 0.52 s (2.7x; the Jacobian itself went from 16 ms to
   2.5 ms, about the cost of one residual);
5. shading only the pixels inside the mask (a flat G-buffer of the valid samples): 0.21 s;
6. float32 tolerances of 1e-5 instead of 1e-8 (1e-8 is below float32 resolution: the Cauchy
   test passes only after a run of rejected steps, and never for Gauss-Newton): 8 steps instead
   of 24, 0.057 s. With QR instead of Cholesky at this point: 0.21 s.

Against the issue's goal (goal problem, 128 x 128, float32): LM 0.048 s to 1.3e-7, scipy's lm
with a jitted ``jax.jacfwd`` Jacobian 0.27 s to 4.1e-7 (5.6x), scipy with fitting's grouped
Jacobian 0.12 s (2.6x); Adam's best of three learning rates stopped at 1.3e-3 after 5.3 s
(110x). On the demo problem scipy, which works in the natural parameters without the
reparameterisations, does not converge (error 4), nor do GN and BFGS; LM and Dogleg do.

The measured numbers are in results/solvers.md; the docstring of ``fitting._solve.make_solver``
and ``fitting._problem`` summarise them.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

import difflight as dl
import fitting
from fitting._demo import demo_problem

RESULTS = Path(__file__).resolve().parent / "results"
THRESHOLD = 1e-6


# ---------------------------------------------------------------------------------------------
# problems
# ---------------------------------------------------------------------------------------------


def goal_problem(size: int = 128, seed: int = 0):
    """The issue's problem: (truth, start, gbuffer, free)."""
    gbuffer = dl.scenes.sphere_on_plane(size, size)
    lights = dl.PointLight(
        position=np.array([[2.0, 2.5, -2.0], [-2.5, 1.5, -1.5]]), ambient=0.02,
        diffuse=np.array([[0.9, 0.8, 0.7], [0.4, 0.5, 0.8]]),
        specular=np.array([[1.0, 0.9, 0.8], [0.6, 0.7, 0.9]]))
    material = dl.Material(ka=0.2, kd=(0.7, 0.5, 0.3), ks=0.5, shininess=20.0)
    truth = dl.Scene([lights], material, global_ambient=0.05)

    def free(s):
        return (s.lights[0].position, s.lights[0].diffuse, s.lights[0].specular)

    rng = np.random.default_rng(seed)
    start = eqx.tree_at(free, truth, tuple(
        v * (1 + 0.25 * rng.choice([-1.0, 1.0], v.shape)) for v in free(truth)))
    return truth, start, gbuffer, free


def _flat_truth(problem: fitting.Problem, truth) -> np.ndarray:
    leaves = jax.tree_util.tree_leaves(truth)
    out = []
    for leaf in problem.leaves:
        v = np.asarray(leaves[leaf.index], np.float64)
        if leaf.field == "direction":
            v = v / np.linalg.norm(v, axis=-1, keepdims=True)
        out.append(v.ravel())
    return np.concatenate(out)


def _max_rel(x: np.ndarray, want: np.ndarray) -> float:
    return float(np.max(np.abs(x - want) / np.maximum(np.abs(want), 1e-3 * np.max(np.abs(want)))))


def _unit_directions(problem: fitting.Problem, x: np.ndarray) -> np.ndarray:
    """Natural flat values with direction leaves normalised (scipy fits raw 3-vectors)."""
    out, start = [], 0
    for leaf in problem.leaves:
        n = int(np.prod(leaf.shape, dtype=int))
        v = np.asarray(x[start:start + n], np.float64)
        if leaf.field == "direction":
            v3 = v.reshape(-1, 3)
            v = (v3 / np.linalg.norm(v3, axis=-1, keepdims=True)).ravel()
        out.append(v)
        start += n
    return np.concatenate(out)


# ---------------------------------------------------------------------------------------------
# runners
# ---------------------------------------------------------------------------------------------


class HalfSumSquares(eqx.Module):
    """The minimisers' objective 0.5 * sum r^2 (what fitting.fit gives BFGS and Adam)."""

    problem: fitting.Problem

    def __call__(self, u, args=None):
        r = self.problem.residual(u)
        return 0.5 * jnp.sum(r * r), None


def run_fitting(problem, solver, want, *, repeat: int, max_steps: int):
    """Solve with ``fitting.iterate`` (what ``fitting.fit`` runs); warm timings."""
    natural = eqx.filter_jit(lambda p, u: jnp.concatenate([jnp.ravel(v) for v in p.natural(u)]))
    fn = problem if isinstance(solver, optx.AbstractLeastSquaresSolver) else \
        HalfSumSquares(problem)
    u0 = problem.u0()
    runs = []
    for _ in range(repeat + 1):
        path = []
        y, _, result, steps, history, wall, compile_time = fitting.iterate(
            solver, fn, u0, max_steps=max_steps,
            observer=lambda k, y, loss, t, path=path: path.append((t, y)))
        runs.append((wall, compile_time, y, result, steps, path))
    compile_time = runs[0][1]
    wall, _, y, result, steps, path = min(runs[1:] or runs, key=lambda r: r[0])
    errors = [(t, _max_rel(np.asarray(natural(problem, yy), np.float64), want)) for t, yy in path]
    reached = next((t for t, e in errors if e <= THRESHOLD), None)
    final = _max_rel(np.asarray(natural(problem, y), np.float64), want)
    r = np.asarray(problem.raw_residual(y), np.float64)
    return {"steps": steps, "wall_s": wall, "compile_s": compile_time, "max_rel_error": final,
            "t_to_1e-6_s": reached, "rmse": float(np.sqrt(np.sum(r * r) / problem.residual_count)),
            "converged": bool(result == optx.RESULTS.successful)}


def run_scipy(problem_natural, want, x0, *, repeat: int, grouped: bool = False):
    """scipy.optimize.least_squares(method="lm") with a jitted JAX residual and Jacobian:
    ``jax.jacfwd`` (the issue's baseline) or, with ``grouped``, fitting's grouped Jacobian."""
    from scipy.optimize import least_squares

    res = jax.jit(lambda x: problem_natural.raw_residual(x))
    if grouped:
        jac = jax.jit(lambda x: problem_natural.jacobian(x))
    else:
        jac = jax.jit(jax.jacfwd(lambda x: problem_natural.raw_residual(x)))
    dtype = x0.dtype
    t = time.perf_counter()
    jax.block_until_ready((res(jnp.asarray(x0)), jac(jnp.asarray(x0))))
    compile_time = time.perf_counter() - t
    best = None
    for _ in range(repeat):
        calls = []
        t0 = time.perf_counter()

        def f(x, calls=calls, t0=t0):
            out = np.asarray(res(jnp.asarray(x, dtype)), np.float64)
            calls.append((time.perf_counter() - t0, np.array(x)))
            return out

        sol = least_squares(f, np.asarray(x0, np.float64),
                            jac=lambda x: np.asarray(jac(jnp.asarray(x, dtype)), np.float64),
                            method="lm")
        wall = time.perf_counter() - t0
        if best is None or wall < best[0]:
            best = (wall, sol, calls)
    wall, sol, calls = best
    err = lambda x: _max_rel(_unit_directions(problem_natural, x), want)  # noqa: E731
    reached = next((t for t, x in calls if err(x) <= THRESHOLD), None)
    return {"steps": f"{sol.nfev} f + {sol.njev} J", "wall_s": wall,
            "compile_s": compile_time, "max_rel_error": err(sol.x),
            "t_to_1e-6_s": reached,
            "rmse": float(np.sqrt(np.sum(sol.fun**2) / problem_natural.residual_count)),
            "converged": bool(sol.success)}


def _make(truth_start_gb_free, *, compact=True, jacobian="grouped", constraints=None):
    truth, start, gbuffer, free = truth_start_gb_free
    target = dl.shade(truth, gbuffer)
    return fitting.make_problem(start, (gbuffer, target), free, compact=compact,
                                jacobian=jacobian, constraints=constraints)


def bench_problem(name, spec, args):
    truth = spec[0]
    problem = _make(spec)
    want = _flat_truth(problem, truth)
    tol = fitting.default_tolerance(jnp.float32)
    rows = {}
    for solver in [s for s in ("lm", "gn", "dogleg", "bfgs") if s in args.solvers]:
        print(f"[{name}] {solver} ...", flush=True)
        rows[solver] = run_fitting(problem, fitting.make_solver(solver, tol, tol), want,
                                   repeat=args.repeat, max_steps=args.bfgs_steps)
    adam_best = None
    for lr in args.adam_lr if "adam" in args.solvers else []:
        print(f"[{name}] adam lr={lr} ...", flush=True)
        row = run_fitting(problem, fitting.make_solver("adam", tol, tol, learning_rate=lr), want,
                          repeat=0, max_steps=args.adam_steps)
        row["learning_rate"] = lr
        if adam_best is None or row["max_rel_error"] < adam_best["max_rel_error"]:
            adam_best = row
    if adam_best is not None:
        rows["adam"] = adam_best
    if "scipy" not in args.solvers:
        return rows
    print(f"[{name}] scipy lm ...", flush=True)
    # scipy works in the natural parameters themselves (every constraint "none").
    natural = _make(spec, constraints={leaf.field: "none" for leaf in problem.leaves})
    x0 = jnp.concatenate([jnp.ravel(natural.scene_leaves[leaf.index]) for leaf in natural.leaves])
    rows["scipy lm"] = run_scipy(natural, want, x0, repeat=args.repeat)
    rows["scipy lm, grouped J"] = run_scipy(natural, want, x0, repeat=args.repeat, grouped=True)
    return rows


def ablation(spec, args):
    truth = spec[0]
    lm8 = lambda: fitting.make_solver("lm", 1e-8, 1e-8)  # noqa: E731
    configs = [
        ("optx default LM (QR, linearize), tol 1e-8",
         dict(compact=False, jacobian="autodiff"), lambda: optx.LevenbergMarquardt(1e-8, 1e-8)),
        ("+ Normal(Cholesky)", dict(compact=False, jacobian="autodiff"), lm8),
        ("+ dense Jacobian, one jacfwd", dict(compact=False, jacobian="dense"), lm8),
        ("+ dense Jacobian, grouped passes", dict(compact=False, jacobian="grouped"), lm8),
        ("+ shade only masked pixels", dict(compact=True, jacobian="grouped"), lm8),
        ("+ float32 tolerance 1e-5 (= fitting default)", dict(compact=True, jacobian="grouped"),
         lambda: fitting.make_solver("lm", 1e-5, 1e-5)),
        ("(default but QR instead of Cholesky)", dict(compact=True, jacobian="grouped"),
         lambda: optx.LevenbergMarquardt(1e-5, 1e-5)),
    ]
    rows = {}
    for label, kw, solver in configs:
        print(f"[ablation] {label} ...", flush=True)
        problem = _make(spec, **kw)
        rows[label] = run_fitting(problem, solver(), _flat_truth(problem, truth),
                                  repeat=args.repeat, max_steps=256)
    return rows


# ---------------------------------------------------------------------------------------------
# output
# ---------------------------------------------------------------------------------------------


def _cell(v):
    if v is None:
        return "never"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.1e}"
    return str(v)


def markdown(title, rows) -> str:
    cols = ["steps", "wall_s", "compile_s", "t_to_1e-6_s", "max_rel_error", "rmse", "converged"]
    head = ("| solver | steps | wall [s] | compile [s] | t(1e-6) [s] | max rel. error | "
            "image RMSE | converged |")
    lines = [f"### {title}", "", head, "|" + "---|" * (len(cols) + 1)]
    for name, row in rows.items():
        label = name + (f" (lr {row['learning_rate']})" if "learning_rate" in row else "")
        lines.append("| " + " | ".join([label] + [_cell(row[c]) for c in cols]) + " |")
    lines += ["", "*converged*: the solver's own termination test passed (optimistix "
              "`RESULTS.successful`, scipy `success`), whatever the error; *steps*: optimistix "
              "counts rejected trust-region steps too; *t(1e-6)*: first time the largest relative "
              "parameter error was below 1e-6 (never: not within the run)."]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="64 x 64 goal problem, demo at 48, one repeat, one Adam rate, 500 steps")
    p.add_argument("--no-ablation", action="store_true", help="skip the LM ablation")
    p.add_argument("--problems", default="goal,demo", help="comma-separated: goal, demo")
    p.add_argument("--solvers", default="lm,gn,dogleg,bfgs,adam,scipy",
                   help="comma-separated subset of lm, gn, dogleg, bfgs, adam, scipy")
    args = p.parse_args(argv)
    args.solvers = args.solvers.split(",")
    args.repeat = 1 if args.quick else 3
    args.adam_lr = [1e-2] if args.quick else [3e-3, 1e-2, 3e-2]
    args.adam_steps = 500 if args.quick else 2000
    args.bfgs_steps = 2000
    size, demo_size = (64, 48) if args.quick else (128, 96)
    started = time.time()
    meta = {
        "date": datetime.datetime.now().isoformat(timespec="seconds"),
        "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
        "loadavg_at_start": os.getloadavg(), "python": sys.version.split()[0],
        "jax": jax.__version__, "optimistix": optx.__version__, "dtype": "float32",
        "quick": args.quick, "goal_size": size, "demo_size": demo_size,
        "threshold": THRESHOLD, "repeat": args.repeat,
    }
    out = {"meta": meta}
    problems = args.problems.split(",")
    if "goal" in problems:
        out["goal"] = bench_problem("goal", goal_problem(size), args)
    if "demo" in problems:
        out["demo"] = bench_problem("demo", demo_problem(demo_size), args)
    if not args.no_ablation:
        out["ablation"] = ablation(goal_problem(size), args)
    meta["total_s"] = time.time() - started
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "solvers.json").write_text(json.dumps(out, indent=2) + "\n")
    md = [f"# Solver benchmark ({meta['date']}, {meta['cpus']} CPUs, load "
          f"{meta['loadavg_at_start'][0]:.1f}, "
          f"jax {meta['jax']}, float32{', quick' if args.quick else ''})", ""]
    if "goal" in out:
        md.append(markdown(f"goal: {size} x {size} sphere, 2 point lights, 18 parameters",
                           out["goal"]))
    if "demo" in out:
        md.append(markdown(f"demo: {demo_size} x {demo_size * 4 // 3}, 3 lights, 23 parameters",
                           out["demo"]))
    if "ablation" in out:
        md.append(markdown("ablation: Levenberg-Marquardt on the goal problem", out["ablation"]))
    g = out.get("goal", {})
    if {"lm", "scipy lm", "adam"} <= set(g):
        lm, sp, adam = g["lm"], g["scipy lm"], g["adam"]
        md.append(f"LM vs scipy lm (goal): {sp['wall_s'] / lm['wall_s']:.2f}x faster in wall "
                  f"time; vs Adam: {adam['wall_s'] / lm['wall_s']:.0f}x faster (Adam's best "
                  f"error {adam['max_rel_error']:.1e} after {adam['steps']} steps).\n")
    (RESULTS / "solvers.md").write_text("\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
