"""Per-pixel material maps: ``fitting.fit_maps`` against an optax Adam loop, and the joint fit.

Run:  .venv/bin/python benchmarks/maps.py [--quick] [--size N] [--repeat N] [--out DIR]
Writes DIR/maps.json and DIR/maps.md (default DIR: benchmarks/results).

The problem (issue 8): ``fitting.maps_test_problem`` at 256 x 256 (``--quick``: 48 x 48), a
textured sphere on a plane under 8 point lights, one image per light, float32, noise-free.
Unknowns: kd (RGB), ks and shininess maps, 5 per pixel: 327,680 at 256 x 256 (the background
pixels, a third of them, are masked out and not counted below). Initial guess: constant maps
(kd 0.5, ks 0.3, shininess 15), lights known.

*Error* is the relative parameter error on the **constrained** pixels: those whose data pin the
parameters down at the truth (``fitting.map_conditioning`` at the true scene: sigma_min of the
pixel's Jacobian w.r.t. relative parameter changes above 1e-3, lit in at least 4 images), for
each map ``|| theta_fit - theta_true ||_2 / || theta_true ||_2`` over those pixels; the worst
of the three maps is reported, and beside it the largest relative error of any single value
(``max pointwise``). Unconstrained pixels (never lit, never in a highlight, lit in < 4 images)
are not identifiable and are excluded; the conditioning map flags them.

Rows:

* ``fit_maps``: the default solve (variable-projection grid initialisation over shininess, then
  per-pixel Levenberg-Marquardt, exact 5 x 5 blocks from 5 JVPs per iteration) to its own
  convergence test; and ``fit_maps to 1e-3``: the same solver stopped after the fewest
  iterations that reach error < 1e-3 (``max_steps`` is a traced argument: no recompilation).
* ``adam``: optax Adam over the same maps in the reparameterisation of the global fit
  (sigmoid / softplus / 1 + softplus), loss = mean squared residual, the loop a PyTorch3D or
  Mitsuba user writes; learning rate tuned by a short sweep; run for 10x the time fit_maps needs
  to reach 1e-3 (or until it reaches 1e-3 itself).
* ``adam from fit_maps' initialisation``: the same Adam loop started from fit_maps' own
  variable-projection initialisation instead of the constant maps, to separate the two
  ingredients (the global per-pixel search, and the second-order per-pixel steps).
* ``optimistix LM``: ``optx.LevenbergMarquardt`` over the same unknowns (the Adam rows'
  sigmoid / softplus / 1 + softplus parameters, all 5 H W of them) and the same masked
  residuals, its damped step solved matrix-free (the 327,680-column Jacobian is never formed:
  ``J v`` is a linearised JVP, ``J^T w`` its transpose) by ``lx.LSMR`` or by
  ``lx.Normal(lx.CG)`` (CG on ``J^T J + lam I``), 20 inner iterations per step; driven step
  by step (``solver.init`` / ``solver.step``) under the same 10x time budget as Adam, from
  the constant maps and from fit_maps' initialisation. Two things keep it from competing:
  one trust region for all pixels, and no preconditioner (optimistix 0.1.0's damped step calls
  ``lx.linear_solve`` without ``options``, so the per-pixel 5 x 5 blocks cannot precondition
  the Krylov solve). ``lx.Normal(lx.CG)`` also stops with "a linear solver returned
  non-finite output" once the damping ``lam`` falls below about ``200 eps n`` (``n`` unknowns;
  0.12 at 32 x 32, 0.49 at 64 x 64, 7.8 at 256 x 256 in float32): lineax's CG sets its step
  length to NaN whenever ``p^T A p <= 100 rcond r^T r`` with ``rcond = 2 eps n``, and
  ``p^T A p / p^T p`` reaches ``lam`` along the pixels' weakly determined directions. LSMR has
  no such test.
* ``joint``: fit_maps with the 8 light positions free as well (24 globals), started 0.3 view-
  space units off (each light moved in a random direction; about 7% of its distance to the
  object), with the light positions' largest error beside the maps'.

Wall times exclude compilation (reported separately: first call minus the median of the timed
calls) and are medians of ``--repeat`` runs; peak memory is the process's peak resident set
size (``getrusage``) after each phase, cumulative, in the order fit_maps, joint, adam,
optimistix. The
machine is a 2-core Xeon shared with other engineers: the load average is recorded.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import lineax as lx  # noqa: E402
import numpy as np  # noqa: E402
import optax  # noqa: E402
import optimistix as optx  # noqa: E402

from fitting import _maps  # noqa: E402
from fitting._maps import fit_maps, map_conditioning, render_images  # noqa: E402
from fitting._maps_problem import maps_test_problem  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
TARGET = 1e-3
FREE = lambda s: (s.material.kd, s.material.ks, s.material.shininess)  # noqa: E731
FREE_LIGHTS = lambda s: (s.material.kd, s.material.ks, s.material.shininess,  # noqa: E731
                         s.lights[0].position)


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def map_errors(params, truth, constrained) -> tuple[float, float]:
    """(worst map's relative 2-norm error, largest pointwise relative error) on ``constrained``."""
    norm, point = [], []
    for est, tru in zip(params, truth, strict=True):
        e, t = np.asarray(est, np.float64)[constrained], np.asarray(tru, np.float64)[constrained]
        norm.append(np.linalg.norm(e - t) / np.linalg.norm(t))
        point.append(np.max(np.abs(e - t) / np.abs(t)))
    return float(max(norm)), float(max(point))


def timed(fn, repeat: int):
    """(result of the last call, median wall time of ``repeat`` calls, first-call time)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return out, float(np.median(times)), first


def bench_fit_maps(prob, truth, constrained, repeat):
    fit = lambda steps: fit_maps(prob.initial, prob.gbuffer, prob.targets,  # noqa: E731
                                 free=FREE, max_steps=steps, throw=False)
    res, wall, first = timed(lambda: fit(100), repeat)
    err, point = map_errors(res.params, truth, constrained)
    row = dict(method="fit_maps", iterations=int(res.iterations), wall_s=wall,
               compile_s=max(first - wall, 0.0), error=err, max_pointwise=point,
               converged=bool(res.converged), peak_rss_mb=peak_rss_mb())
    # Fewest iterations that reach the target error (same compiled program: max_steps traced).
    target_row = None
    for steps in range(1, int(res.iterations) + 1):
        r = fit(steps)
        e, p = map_errors(r.params, truth, constrained)
        if e < TARGET:
            r, w, _ = timed(lambda steps=steps: fit(steps), repeat)
            target_row = dict(method=f"fit_maps to {TARGET:g}", iterations=steps, wall_s=w,
                              compile_s=0.0, error=e, max_pointwise=p, converged=False,
                              peak_rss_mb=peak_rss_mb())
            break
    return row, target_row


def bench_joint(prob, truth, constrained, repeat):
    true_pos = np.asarray(prob.scene.lights[0].position)
    fit = lambda: fit_maps(prob.initial, prob.gbuffer, prob.targets,  # noqa: E731
                           free=FREE_LIGHTS, max_steps=100, throw=False)
    res, wall, first = timed(fit, repeat)
    err, point = map_errors(res.params[:3], truth, constrained)
    pos = np.asarray(res.params[3])
    start = np.asarray(prob.initial.lights[0].position)
    return dict(method="joint (maps + 8 light positions)", iterations=int(res.iterations),
                global_iterations=int(res.global_iterations), wall_s=wall,
                compile_s=max(first - wall, 0.0), error=err, max_pointwise=point,
                light_error=float(np.abs(pos - true_pos).max()),
                light_error_start=float(np.abs(start - true_pos).max()),
                converged=bool(res.converged), peak_rss_mb=peak_rss_mb())


def _unconstrained(kind, x):
    x = np.asarray(x, np.float64)
    if kind == "unit":
        x = np.clip(x, 1e-6, 1 - 1e-6)
        return np.log(x) - np.log1p(-x)
    x = x - (1.0 if kind == "shininess" else 0.0)
    return x + np.log(-np.expm1(-x))  # softplus^-1


TRANSFORMS = (jax.nn.sigmoid, jax.nn.softplus, lambda u: 1 + jax.nn.softplus(u))


def _unconstrained_problem(prob, start=None):
    """What the Adam and optimistix baselines share: ``(u0, physical, residuals)``; ``u0``
    the start's maps in the unconstrained parameters, ``physical`` the map back (sigmoid /
    softplus / 1 + softplus), ``residuals(u)`` the masked ``render_images - targets``
    (N, H, W, 3)."""
    scene, gbuffer = (prob.initial if start is None else start), prob.gbuffer
    targets, valid = jnp.asarray(prob.targets), jnp.asarray(gbuffer.mask)
    kinds = ("unit", "positive", "shininess")
    u0 = tuple(jnp.asarray(_unconstrained(k, x), jnp.float32) for k, x in zip(
        kinds, FREE(scene), strict=True))

    def physical(u):
        return tuple(f(x) for f, x in zip(TRANSFORMS, u, strict=True))

    def residuals(u):
        s = eqx.tree_at(FREE, scene, physical(u))
        return jnp.where(valid[None, ..., None], render_images(s, gbuffer) - targets, 0)

    return u0, physical, residuals


def grid_start(prob):
    """fit_maps' initialisation alone (the per-pixel variable-projection search)."""
    free = FREE
    problem, tm, tg = _maps._build_problem(prob.initial, prob.gbuffer, prob.targets, free,
                                           "per_light")
    grid = jnp.asarray(2.0 ** np.arange(0.25, 8.01, 0.25), tm.dtype)
    tm = eqx.filter_jit(_maps._grid_init)(problem, tm, tg, grid)
    scene, _ = problem.with_physical(tm, tg)
    return scene


def bench_adam(prob, truth, constrained, budget_s, sweep, sweep_steps, chunk, start=None,
               label="adam"):
    """optax Adam on sigmoid/softplus parameters; returns (row, sweep table)."""
    u0, physical, residuals = _unconstrained_problem(prob, start)
    n_res = float(np.sum(np.asarray(prob.gbuffer.mask)) * np.shape(prob.targets)[0] * 3)

    def loss(u):
        return jnp.sum(residuals(u) ** 2) / n_res

    def make(lr):
        opt = optax.adam(lr)

        @jax.jit
        def run(u, state):
            def body(_, c):
                u, state = c
                g = jax.grad(loss)(u)
                upd, state = opt.update(g, state, u)
                return optax.apply_updates(u, upd), state
            return jax.lax.fori_loop(0, chunk, body, (u, state))

        return opt, run

    table = []
    best = None
    for lr in sweep:
        opt, run = make(lr)
        u, state = u0, opt.init(u0)
        for _ in range(max(sweep_steps // chunk, 1)):
            u, state = run(u, state)
        e, _ = map_errors(physical(u), truth, constrained)
        table.append(dict(lr=lr, steps=sweep_steps, error=e))
        if np.isfinite(e) and (best is None or e < best[1]):
            best = (lr, e)
    lr = best[0]
    opt, run = make(lr)
    u, state = u0, opt.init(u0)
    jax.block_until_ready(run(u, state))  # compile
    steps, elapsed, t_target = 0, 0.0, None
    while elapsed < budget_s:
        t0 = time.perf_counter()
        u, state = jax.block_until_ready(run(u, state))
        elapsed += time.perf_counter() - t0
        steps += chunk
        e, p = map_errors(physical(u), truth, constrained)
        if e < TARGET:
            t_target = elapsed
            break
    e, p = map_errors(physical(u), truth, constrained)
    row = dict(method=f"{label} (lr {lr:g})", iterations=steps, wall_s=elapsed, compile_s=None,
               error=e, max_pointwise=p, converged=t_target is not None,
               time_to_target_s=t_target, peak_rss_mb=peak_rss_mb())
    return row, table


def optx_solver(linear: str, cg_steps: int):
    """optimistix LM with a matrix-free lineax solver for the damped step (never a matrix).

    The step solves ``[J; sqrt(lam) I] d = [r; 0]`` in the least-squares sense, ``J`` the
    Jacobian as a linearised JVP (optimistix's ``jac="fwd"``: ``J v`` a JVP, ``J^T w`` its
    transpose), ``cg_steps`` iterations per step, no tolerance (``rtol = atol = 0``: a
    truncated inner solve that lineax then reports as successful, so the LM never stops on
    it). ``linear``: ``"normal_cg"``: ``lx.Normal(lx.CG(...))``, CG on
    ``(J^T J + lam I) d = J^T r``; ``"lsmr"``: ``lx.LSMR`` on the stacked system, condition
    limit off (a finite ``conlim`` ends the whole LM solve once the damped system's condition
    estimate exceeds it).
    """
    if linear == "normal_cg":
        inner = lx.Normal(lx.CG(rtol=0.0, atol=0.0, max_steps=cg_steps))
    elif linear == "lsmr":
        inner = lx.LSMR(rtol=0.0, atol=0.0, max_steps=cg_steps, conlim=float("inf"))
    else:
        raise ValueError(f"linear must be 'normal_cg' or 'lsmr', got {linear!r}")
    return optx.LevenbergMarquardt(rtol=1e-8, atol=1e-10, linear_solver=inner)


def bench_optx(prob, truth, constrained, budget_s, linear="lsmr", cg_steps=20, chunk=5,
               start=None, label="optimistix LM"):
    """optimistix's LM over the Adam baseline's unknowns and residuals, under a time budget.

    Unknowns: the same sigmoid / softplus / 1 + softplus parameters as :func:`bench_adam`
    (all ``5 H W`` of them, one pytree of three (H, W, c) arrays); residuals the masked
    ``render_images(scene) - targets`` of shape (N, H, W, 3), whose 0.5 * sum of squares
    optimistix minimises (Adam's loss times ``n_res / 2``: the same minimiser). The solver is
    driven step by step (``solver.init`` / ``solver.step``, ``chunk`` steps per jitted call,
    the trust-region state carried across calls) so it can be stopped on the same wall-time
    budget as Adam; every LM step (accepted or not) counts as an iteration. Returns the row.
    """
    u0, physical, residuals = _unconstrained_problem(prob, start)

    def fn(u, args):
        return residuals(u), None

    solver = optx_solver(linear, cg_steps)
    tags = frozenset()
    f_struct, aux_struct = jax.eval_shape(lambda: fn(u0, None))
    state0 = solver.init(fn, u0, None, {}, f_struct, aux_struct, tags)
    dyn0, static = eqx.partition(state0, eqx.is_array)

    @eqx.filter_jit
    def run(u, dyn, done):
        def body(_, c):
            u, dyn, done = c
            state = eqx.combine(static, dyn)
            new_u, new_state, _ = solver.step(fn, u, None, {}, state, tags)
            stop, result = solver.terminate(fn, new_u, None, {}, new_state, tags)
            new_dyn, _ = eqx.partition(new_state, eqx.is_array)
            keep = lambda a, b: jax.tree_util.tree_map(  # noqa: E731
                lambda x, y: jnp.where(done, x, y), a, b)
            # optimistix's own loop ends on termination or on any non-successful result
            # (e.g. the linear solver's non-finite output); so does this one.
            stop = stop | (result != optx.RESULTS.successful)
            return keep(u, new_u), keep(dyn, new_dyn), done | stop
        return jax.lax.fori_loop(0, chunk, body, (u, dyn, done))

    jax.block_until_ready(run(u0, dyn0, jnp.asarray(False)))  # compile
    u, dyn, done = u0, dyn0, jnp.asarray(False)
    steps, elapsed, t_target = 0, 0.0, None
    while elapsed < budget_s and not bool(done):
        t0 = time.perf_counter()
        u, dyn, done = jax.block_until_ready(run(u, dyn, done))
        elapsed += time.perf_counter() - t0
        steps += chunk
        e, _ = map_errors(physical(u), truth, constrained)
        if e < TARGET:
            t_target = elapsed
            break
    state = eqx.combine(static, dyn)
    finite = all(bool(jnp.all(jnp.isfinite(x))) for x in u)
    e, p = map_errors(physical(u), truth, constrained) if finite else (float("nan"),) * 2
    what = {"lsmr": "lx.LSMR", "normal_cg": "lx.Normal(lx.CG)"}[linear]
    return dict(method=f"{label} ({what}, {cg_steps} inner steps)", iterations=int(state.num_steps),
                accepted=int(state.num_accepted_steps), wall_s=elapsed, compile_s=None,
                error=e, max_pointwise=p, converged=t_target is not None,
                time_to_target_s=t_target, damping=float(1 / state.search_state.step_size),
                result=optx.RESULTS[state.result].split("\n")[0], stopped=bool(done),
                peak_rss_mb=peak_rss_mb())


def summary(adam, t_ref) -> str:
    if adam["time_to_target_s"] is not None:
        return (f"{adam['method']} reached {TARGET:g} after {adam['time_to_target_s']:.2f} s: "
                f"fit_maps is {adam['time_to_target_s'] / t_ref:.1f}x faster to that error.")
    if adam.get("stopped"):
        return (f"{adam['method']} stopped after {adam['iterations']} steps "
                f"({adam['accepted']} accepted, {adam['wall_s']:.2f} s) at error "
                f"{adam['error']:.2e}: {adam['result'] or 'converged by its own test'}.")
    if "accepted" in adam:
        extra = (f" ({adam['accepted']} accepted; final damping {adam['damping']:.2g})")
    else:
        extra = ""
    return (f"{adam['method']} did not reach {TARGET:g} in 10x fit_maps' time to it "
            f"({10 * t_ref:.2f} s): error {adam['error']:.2e} after {adam['iterations']} steps"
            f"{extra}, "
            "so fit_maps is more than 10x faster to that error.")


def markdown(meta, rows, sweep, speedup) -> str:
    head = (f"# Per-pixel material maps ({meta['date']}, {meta['cpus']} CPUs shared, load "
            f"{meta['load']}, jax {meta['jax']}, float32)\n\n"
            f"{meta['size']} x {meta['size']} maps, {meta['lights']} images (one per light), "
            f"{meta['unknowns']:,} unknowns ({meta['valid']:,} pixels in the mask, "
            f"{meta['constrained']:,} constrained); noise-free.\n\n")
    cols = "| method | iterations | wall [s] | compile [s] | error | max pointwise | " \
           "light error | peak RSS [MB] |\n|---|---|---|---|---|---|---|---|\n"
    lines = []
    for r in rows:
        it = str(r["iterations"])
        if r.get("global_iterations") is not None:
            it += f" ({r['global_iterations']} global)"
        comp = "-" if r.get("compile_s") is None else f"{r['compile_s']:.1f}"
        light = "-" if "light_error" not in r else \
            f"{r['light_error']:.1e} (from {r['light_error_start']:.2f})"
        lines.append(f"| {r['method']} | {it} | {r['wall_s']:.2f} | {comp} | {r['error']:.1e} "
                     f"| {r['max_pointwise']:.1e} | {light} | {r['peak_rss_mb']:.0f} |")
    notes = ("\n\n*error*: worst map's relative 2-norm error over the constrained pixels; "
             "*max pointwise*: largest relative error of one value there; *iterations*: LM "
             "iterations of the maps (Adam: steps); peak RSS is cumulative over the run, in "
             f"table order (fit_maps first; {meta['rss_setup_mb']} MB before the first fit: "
             "JAX, the problem and its conditioning map). Wall times are medians of "
             f"{meta['repeat']} runs on a machine shared with other engineers.\n\n"
             f"Adam learning-rate sweep ({sweep[0]['steps']} steps each): " +
             ", ".join(f"lr {t['lr']:g}: {t['error']:.2e}" for t in sweep) + ".\n\n" +
             speedup + "\n")
    return head + cols + "\n".join(lines) + notes


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="48 x 48, short Adam run (a test)")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--size", type=int, default=None, help="maps size (default 256, quick 48)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_x64", False)
    size = args.size or (48 if args.quick else 256)
    repeat = 1 if args.quick else args.repeat

    prob = maps_test_problem(size, size, 8, seed=0)  # lights known
    prob_joint = maps_test_problem(size, size, 8, light_offset=0.3, seed=0)  # lights 0.3 off
    truth = FREE(prob.scene)
    cond = map_conditioning(prob.scene, prob.gbuffer, free=FREE)
    constrained = np.asarray(cond.constrained)
    valid = np.asarray(prob.gbuffer.mask)

    rss_setup = peak_rss_mb()  # jax, the problem, map_conditioning: before any fit
    lm, lm_target = bench_fit_maps(prob, truth, constrained, repeat)
    joint = bench_joint(prob_joint, truth, constrained, max(repeat - 1, 1))
    t_ref = lm_target["wall_s"] if lm_target else lm["wall_s"]
    sweep = (3e-3, 1e-2, 3e-2, 1e-1)
    adam, table = bench_adam(prob, truth, constrained, budget_s=10 * t_ref, sweep=sweep,
                             sweep_steps=40 if args.quick else 200, chunk=20)
    adam_grid, table_grid = bench_adam(prob, truth, constrained, budget_s=10 * t_ref,
                                       sweep=sweep, sweep_steps=40 if args.quick else 200,
                                       chunk=20, start=grid_start(prob),
                                       label="adam from fit_maps' initialisation")
    grid = grid_start(prob)
    optx_rows = [
        bench_optx(prob, truth, constrained, 10 * t_ref, linear="lsmr"),
        bench_optx(prob, truth, constrained, 10 * t_ref, linear="lsmr", start=grid,
                   label="optimistix LM from fit_maps' initialisation"),
        bench_optx(prob, truth, constrained, 10 * t_ref, linear="normal_cg", start=grid,
                   label="optimistix LM from fit_maps' initialisation"),
    ]
    rows = [r for r in (lm, lm_target, joint, adam, adam_grid, *optx_rows) if r is not None]
    speedup = " ".join(summary(r, t_ref) for r in (adam, adam_grid, *optx_rows))
    meta = dict(date=datetime.datetime.now().isoformat(timespec="seconds"),
                cpus=os.cpu_count(), load=round(os.getloadavg()[0], 1), jax=jax.__version__,
                python=platform.python_version(), size=size, lights=8,
                unknowns=5 * size * size, valid=int(valid.sum()),
                constrained=int(constrained.sum()), repeat=repeat, quick=args.quick,
                target=TARGET, rss_setup_mb=round(rss_setup))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "maps.json").write_text(json.dumps(
        dict(meta=meta, rows=rows, adam_sweep=table, adam_grid_sweep=table_grid,
             summary=speedup), indent=2))
    md = markdown(meta, rows, table, speedup)
    (args.out / "maps.md").write_text(md)
    print(md)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
