"""What accuracy costs in time: fitting knobs against the parameter error they reach.

    .venv/bin/python benchmarks/accuracy_vs_time.py            # full run
    .venv/bin/python benchmarks/accuracy_vs_time.py --quick    # a tiny version (the test)

The full run took 334 s on 2 shared Xeon cores at load average 2.3-3.5 (most of it compiling:
every solver, precision, pyramid level and pixel count is a new program), and 647 s when
other jobs held the load at 6-10; ``--quick`` about 30 s.

Problems (synthetic: the truth is rendered, every free component is moved 20-30 % off, and the
fit starts there; 96 x 128 pixels, ``--quick`` 32 x 42 and the spot problem only):

* ``demo``: ``difflight demo``'s problem (``fitting._demo.demo_problem``): a point, a directional
  and a spot light, 11 fields = 23 scalars (material, light geometry, spot cone);
* ``spot``: one spot light with attenuation over the sphere and floor; its position, direction,
  inner and outer angle, falloff, diffuse and specular RGB (14 scalars): the cone edge is the
  only place the angles show;
* ``fog``: one point light and linear fog; fog colour, near and far, ``kd``, ``ks``,
  shininess and the light's position (15 scalars).

The per-pixel maps problem is not included: ``fitting.fit_maps`` is not part of the public
``fitting`` API yet (the script includes nothing it cannot call publicly).

Knobs, varied one at a time around the default (Levenberg-Marquardt, rtol = atol = 1e-6,
float32, the full image, every pixel, Blinn-Phong), plus combinations a user would try
(``configurations``): solver (LM, GN, Dogleg, BFGS, Adam with learning rate 3e-2, the best
of benchmarks/solvers.py's sweep), tolerance (1e-2, 1e-4, 1e-6, 1e-8), precision (float32,
float64 by switching ``jax_enable_x64`` before the problem is built), resolution (full; the
pyramid 1/4 -> 1/2 -> full, ``fitting.fit_pyramid``; a fixed 1/4, with ``"nearest"`` or
``"mean"`` downsampling), pixel subsampling (100 %, 25 %, 5 %, ``fitting.subsample``) and the
specular model (Blinn-Phong, Phong: the target is rendered and fitted with it).

Per configuration: a warm-up call (``max_steps=1``) compiles every program the solve uses
(``compile_s``: the seconds ``fitting.fit`` measured compiling); then the solve runs
``--repeat`` times warm (fewer once the repeats add up to 3 s) and the fastest is kept. Recorded:
``wall_s`` (``FitResult.wall_time``: the solver's steps, compile excluded; for pyramids and
subsampling the sum over levels plus the downsampling / subsampling), ``call_s`` (the whole
warm call, with problem set-up and standard errors), steps, the largest relative parameter
error against the truth (``fitting.report.max_error``), and the image RMSE of the fitted scene
against the target over every valid pixel at full resolution.

Tolerances are passed as arrays (``fitting.make_solver(name, jnp.asarray(tol), ...)``), so one
compiled solver serves every tolerance; the arithmetic is the same as with Python floats.

Outputs (``--out``, default benchmarks/results/): ``accuracy_vs_time.json``, ``.md`` (for each
target error, the fastest configuration that reaches it; then every run) and ``.png`` (error
against seconds, one marker per configuration, the Pareto front drawn).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import datetime
import json
import math
import os
import sys
import time
import warnings
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from shading import machine  # noqa: E402

import difflight as dl  # noqa: E402
import fitting  # noqa: E402
from fitting._demo import demo_problem  # noqa: E402  (the builder benchmarks/solvers.py uses)
from fitting._schedule import fit_pyramid  # noqa: E402
from fitting.report import max_error  # noqa: E402

TARGETS = (1e-2, 1e-4, 1e-6, 1e-10)
ADAM_LR = 3e-2

# ---------------------------------------------------------------------------------------------
# problems: each builder returns (truth, start, gbuffer, free) in the current default float
# ---------------------------------------------------------------------------------------------


def _perturbed(truth: dl.Scene, free, seed: int, ok=lambda values: True) -> dl.Scene:
    """``truth`` with every component of ``free(truth)`` times ``1 +- U(0.2, 0.3)`` (the sign
    drawn per component), redrawn until ``ok(values)``."""
    rng = np.random.default_rng(seed)
    values = [np.asarray(v, np.float64) for v in free(truth)]
    for _ in range(100):
        new = [v * (1 + rng.choice([-1.0, 1.0], v.shape) * rng.uniform(0.2, 0.3, v.shape))
               for v in values]
        if ok(new):
            break
    else:  # pragma: no cover
        raise RuntimeError("no admissible perturbation in 100 draws")
    dtype = jnp.result_type(float)
    return eqx.tree_at(free, truth, tuple(jnp.asarray(v, dtype) for v in new))


def spot_problem(size: int, seed: int = 0):
    """One spot light with attenuation; 14 free scalars (module docstring)."""
    light = dl.SpotLight(position=(-1.5, 3.0, -2.5), direction=(0.4, -0.8, -0.4),
                         inner_angle=0.3, outer_angle=0.5, falloff=2.0, ambient=0.02,
                         diffuse=(0.9, 0.85, 0.8), specular=(0.8, 0.8, 0.8),
                         attenuation=(1.0, 0.05, 0.02))
    material = dl.Material(ka=0.3, kd=(0.7, 0.45, 0.3), ks=0.5, shininess=24.0)
    truth = dl.Scene([light], material, global_ambient=0.05)

    def free(s):
        sp = s.lights[0]
        return (sp.position, sp.direction, sp.inner_angle, sp.outer_angle, sp.falloff,
                sp.diffuse, sp.specular)

    ordered = lambda v: 0 < v[2] < v[3] < math.pi / 2  # noqa: E731
    gbuffer = dl.scenes.sphere_on_plane(size, size * 4 // 3)
    return truth, _perturbed(truth, free, seed, ordered), gbuffer, free


def fog_problem(size: int, seed: int = 0):
    """One point light and linear fog; 15 free scalars (module docstring)."""
    light = dl.PointLight(position=(2.0, 2.5, -2.0), ambient=0.02, diffuse=(0.9, 0.8, 0.7),
                          specular=1.0, attenuation=(1.0, 0.05, 0.02))
    material = dl.Material(ka=0.3, kd=(0.7, 0.45, 0.3), ks=(0.5, 0.5, 0.5), shininess=24.0)
    fog = dl.LinearFog(color=(0.6, 0.65, 0.7), near=4.0, far=14.0)
    truth = dl.Scene([light], material, global_ambient=0.05, fog=fog)

    def free(s):
        return (s.fog.color, s.fog.near, s.fog.far, s.material.kd, s.material.ks,
                s.material.shininess, s.lights[0].position)

    ordered = lambda v: v[1] < v[2]  # noqa: E731
    gbuffer = dl.scenes.sphere_on_plane(size, size * 4 // 3)
    return truth, _perturbed(truth, free, seed, ordered), gbuffer, free


def _demo(size: int, seed: int = 0):
    return demo_problem(size, seed, dtype=jnp.result_type(float))


PROBLEMS = {"demo": _demo, "spot": spot_problem, "fog": fog_problem}
DESCRIPTIONS = {
    "demo": "point + directional + spot light, 23 scalars (material, light geometry, cone)",
    "spot": "one spot light: position, direction, cone angles, falloff, diffuse, specular "
            "(14 scalars)",
    "fog": "point light + linear fog: fog colour, near, far, kd, ks, shininess, light "
           "position (15 scalars)",
}


def with_specular(scene: dl.Scene, model: str) -> dl.Scene:
    """The same scene with another specular model (a static field)."""
    return dl.Scene(scene.lights, scene.material, scene.global_ambient, scene.fog,
                    specular=model)


# ---------------------------------------------------------------------------------------------
# configurations
# ---------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class Config:
    label: str
    group: str  # which knob it varies (for the plot's colours)
    solver: str = "lm"
    tol: float = 1e-6
    precision: str = "float32"
    resolution: str = "full"  # "full", "pyramid" (1/4 -> 1/2 -> full) or "1/4"
    method: str = "nearest"  # downsampling (fitting.downsample)
    fraction: float = 1.0  # pixel subsampling
    specular: str = "blinn"

    @property
    def levels(self) -> tuple[int, ...]:
        return {"full": (1,), "pyramid": (4, 2, 1), "1/4": (4,)}[self.resolution]


def configurations(quick: bool) -> list[Config]:
    """The default, each knob alone, and a few combinations (module docstring)."""
    c = Config
    if quick:
        return [c("LM (default)", "default"), c("GN", "solver", solver="gn"),
                c("tol 1e-2", "tolerance", tol=1e-2), c("float64", "precision",
                                                        precision="float64"),
                c("pyramid", "resolution", resolution="pyramid"),
                c("25% px", "pixels", fraction=0.25)]
    return [
        c("LM (default)", "default"),
        c("GN", "solver", solver="gn"),
        c("Dogleg", "solver", solver="dogleg"),
        c("BFGS", "solver", solver="bfgs"),
        c("Adam", "solver", solver="adam"),
        c("tol 1e-2", "tolerance", tol=1e-2),
        c("tol 1e-4", "tolerance", tol=1e-4),
        c("tol 1e-8", "tolerance", tol=1e-8),
        c("float64", "precision", precision="float64"),
        c("pyramid", "resolution", resolution="pyramid"),
        c("1/4", "resolution", resolution="1/4"),
        c("pyramid (mean)", "resolution", resolution="pyramid", method="mean"),
        c("1/4 (mean)", "resolution", resolution="1/4", method="mean"),
        c("25% px", "pixels", fraction=0.25),
        c("5% px", "pixels", fraction=0.05),
        c("Phong", "specular", specular="phong"),
        # combinations
        c("f64 tol 1e-2", "combination", precision="float64", tol=1e-2),
        c("f64 tol 1e-4", "combination", precision="float64", tol=1e-4),
        c("f64 tol 1e-8", "combination", precision="float64", tol=1e-8),
        c("f64 pyramid tol 1e-8", "combination", precision="float64", tol=1e-8,
          resolution="pyramid"),
        c("f64 25% px tol 1e-8", "combination", precision="float64", tol=1e-8, fraction=0.25),
        c("Dogleg f64 tol 1e-8", "combination", solver="dogleg", precision="float64", tol=1e-8),
        c("pyramid 25% px", "combination", resolution="pyramid", fraction=0.25),
        c("1/4 tol 1e-2", "combination", resolution="1/4", tol=1e-2),
    ]


@contextlib.contextmanager
def precision(name: str):
    """``jax_enable_x64`` on for ``"float64"`` while the block runs (arrays made inside it get
    the precision), restored afterwards."""
    old = bool(jax.config.read("jax_enable_x64"))
    jax.config.update("jax_enable_x64", name == "float64")
    try:
        yield
    finally:
        jax.config.update("jax_enable_x64", old)


# ---------------------------------------------------------------------------------------------
# running one configuration
# ---------------------------------------------------------------------------------------------


def _max_steps(solver: str, quick: bool) -> int:
    if solver == "adam":
        return 300 if quick else 2000
    if solver == "bfgs":
        return 500 if quick else 2000
    return 256


def run(problem: str, cfg: Config, size: int, repeat: int, quick: bool) -> dict:
    """One configuration on one problem; see the module docstring for what is measured.
    Must be called inside ``precision(cfg.precision)``."""
    truth, start, gbuffer, free = PROBLEMS[problem](size)
    if cfg.specular != "blinn":
        truth, start = with_specular(truth, cfg.specular), with_specular(start, cfg.specular)
    target = dl.shade(truth, gbuffer)
    obs = fitting.Observation(gbuffer, target)
    dtype = jnp.result_type(float)
    tol = jnp.asarray(cfg.tol, dtype)
    solver = fitting.make_solver(cfg.solver, tol, tol, learning_rate=ADAM_LR)
    simple = cfg.resolution == "full" and cfg.fraction == 1.0

    def call(max_steps):
        kw = dict(solver=solver, max_steps=max_steps)
        if simple:
            return fitting.fit(start, obs, free, **kw)
        return fit_pyramid(start, obs, free, levels=cfg.levels, method=cfg.method,
                           pixel_fraction=cfg.fraction, seed=0, **kw)

    max_steps = _max_steps(cfg.solver, quick)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # identifiability warnings of failed solves
        t0 = time.perf_counter()
        warm = call(1)
        first_call = time.perf_counter() - t0
        runs = []
        for _ in range(max(repeat, 1)):
            t0 = time.perf_counter()
            result = call(max_steps)
            runs.append((result.wall_time, time.perf_counter() - t0, result))
            if sum(r[0] for r in runs) > 3.0:  # slow solves: fewer repeats
                break
    wall, call_s, result = min(runs, key=lambda r: r[0])
    fitted = np.asarray(dl.shade(result.scene, gbuffer), np.float64)
    valid = np.asarray(obs.scale)[..., 0] > 0
    diff = (fitted - np.asarray(target, np.float64))[valid]
    err = max_error(result, truth)
    return {
        "problem": problem, "label": cfg.label, "group": cfg.group, "solver": cfg.solver,
        "tol": cfg.tol, "precision": cfg.precision, "resolution": cfg.resolution,
        "downsample": cfg.method if cfg.resolution != "full" else None,
        "pixel_fraction": cfg.fraction, "specular": cfg.specular,
        "max_steps": max_steps, "learning_rate": ADAM_LR if cfg.solver == "adam" else None,
        "steps": int(result.steps), "wall_s": float(wall),
        "wall_s_runs": [float(r[0]) for r in runs], "call_s": float(call_s),
        "compile_s": float(warm.compile_time), "first_call_s": float(first_call),
        "max_rel_error": float(err) if math.isfinite(err) else None,
        "image_rmse": float(np.sqrt(np.mean(diff**2))), "fit_rmse": float(result.rmse),
        "n_residuals": int(result.n_residuals),
        "converged": bool(result.result == optx.RESULTS.successful),
        "message": result.message.split("\n")[0],
    }


# ---------------------------------------------------------------------------------------------
# analysis and output
# ---------------------------------------------------------------------------------------------


def _error(row) -> float:
    return math.inf if row["max_rel_error"] is None else row["max_rel_error"]


def pareto(rows: list[dict]) -> list[dict]:
    """The configurations no other beats in both time and error, fastest first."""
    front, best = [], math.inf
    for row in sorted(rows, key=lambda r: (r["wall_s"], _error(r))):
        if _error(row) < best:
            front.append(row)
            best = _error(row)
    return front


def fastest(rows: list[dict], target: float) -> dict | None:
    ok = [r for r in rows if _error(r) <= target]
    return min(ok, key=lambda r: r["wall_s"]) if ok else None


def summary(runs: list[dict], problems: list[str]) -> dict:
    return {f"{t:g}": {p: (None if (r := fastest([x for x in runs if x["problem"] == p], t))
                           is None else {"label": r["label"], "wall_s": r["wall_s"],
                                         "max_rel_error": r["max_rel_error"]})
                       for p in problems} for t in TARGETS}


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.3g}" if 1e-3 <= abs(v) < 1e4 or v == 0 else f"{v:.1e}"
    return str(v)


def markdown(out: dict) -> str:
    meta, runs, problems = out["meta"], out["runs"], list(out["problems"])
    la = meta["load_average_start"]
    lines = [
        f"# Accuracy against time ({meta['date']}; {meta['cpu_model']}, {meta['cores']} cores "
        f"shared with other jobs, load average {la[0]:.1f} at the start and "
        f"{meta['load_average_end'][0]:.1f} at the end; jax {meta['jax']}, CPU"
        f"{', quick' if meta['quick'] else ''})", "",
        f"Fastest configuration that reaches each largest relative parameter error "
        f"({meta['height']} x {meta['width']} pixels; solve seconds, compile excluded, best of "
        f"{meta['repeat']} warm runs; default: LM, rtol = atol = 1e-6, float32, full image, all "
        "pixels, Blinn-Phong):", "",
        "| target error | " + " | ".join(problems) + " |",
        "|---|" + "---|" * len(problems),
    ]
    for t, cells in out["summary"].items():
        row = [f"{float(t):.0e}"]
        for p in problems:
            c = cells[p]
            row.append("not reached" if c is None else f"{c['label']}: {c['wall_s']:.3g} s")
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "![accuracy against time](accuracy_vs_time.png)", ""]
    for p in problems:
        lines += [f"## {p}: {out['problems'][p]['description']}", "",
                  "| configuration | solve [s] | steps | compile [s] | max rel. error | "
                  "image RMSE | converged |", "|---|---|---|---|---|---|---|"]
        for r in (r for r in runs if r["problem"] == p):
            cells = [r["label"]] + [_fmt(r[c]) for c in
                                    ("wall_s", "steps", "compile_s", "max_rel_error",
                                     "image_rmse", "converged")]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    lines += [
        "*solve*: `FitResult.wall_time` (solver steps; pyramids and subsampling include their "
        "levels and the downsampling); *compile*: seconds compiling in the first call; "
        "*max rel. error*: `fitting.report.max_error` against the truth; *image RMSE*: fitted "
        "against target over every valid pixel at full resolution; *converged*: the solver's "
        "own test passed (optimistix `RESULTS.successful`), whatever the error. Adam: learning "
        f"rate {ADAM_LR}, at most {_max_steps('adam', meta['quick'])} steps; BFGS at most "
        f"{_max_steps('bfgs', meta['quick'])}; the others 256. The machine is shared: "
        "timings carry the noise of the other jobs (the JSON keeps every repeat).", ""]
    return "\n".join(lines)


COLOURS = {"default": "k", "solver": "C0", "tolerance": "C1", "precision": "C2",
           "resolution": "C3", "pixels": "C4", "specular": "C5", "combination": "C7"}


def _place_labels(ax, points, labels, fontsize=6):
    """Annotate ``points`` (data coordinates) with ``labels``, each at the first of a few
    offsets whose box (estimated from the text length) overlaps no label placed before."""
    fig = ax.figure
    fig.canvas.draw()
    to_px = ax.transData.transform
    placed: list[tuple[float, float, float, float]] = []
    char_w, height = 0.6 * fontsize, 1.1 * fontsize  # points ~ pixels at dpi 72
    scale = fig.dpi / 72
    offsets = [(4, 2), (4, -9), (-4, 2), (-4, -9), (4, 9), (4, -16), (-4, 9), (-4, -16),
               (4, 16), (4, -23)]
    order = sorted(range(len(points)), key=lambda k: points[k][0])
    for k in order:
        x, y = to_px(points[k])
        w = len(labels[k]) * char_w * scale
        h = height * scale
        choice = offsets[0]
        for dx, dy in offsets:
            x0 = x + dx * scale - (w if dx < 0 else 0)
            y0 = y + dy * scale
            box = (x0, y0, x0 + w, y0 + h)
            if not any(box[0] < b[2] and b[0] < box[2] and box[1] < b[3] and b[1] < box[3]
                       for b in placed):
                choice = (dx, dy)
                break
        dx, dy = choice
        x0 = x + dx * scale - (w if dx < 0 else 0)
        placed.append((x0, y + dy * scale, x0 + w, y + dy * scale + h))
        ax.annotate(labels[k], points[k], fontsize=fontsize, xytext=(dx, dy),
                    textcoords="offset points", ha="right" if dx < 0 else "left",
                    color="0.25")


def plot(out: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
    from matplotlib.ticker import NullFormatter

    problems = list(out["problems"])
    fig, axes = plt.subplots(1, len(problems), figsize=(6.0 * len(problems), 6.0),
                             squeeze=False)
    floor, failed = 1e-16, 10.0  # errors below the floor are drawn on it; no error: at 10
    for ax, p in zip(axes[0], problems, strict=True):
        rows = [r for r in out["runs"] if r["problem"] == p]
        shown = lambda r: failed if not math.isfinite(_error(r)) else max(_error(r), floor)  # noqa: E731
        points = [(r["wall_s"], shown(r)) for r in rows]
        for r, (x, y) in zip(rows, points, strict=True):
            ax.scatter(x, y, s=26, color=COLOURS[r["group"]],
                       marker="o" if r["converged"] else "x", zorder=3)
        front = pareto(rows)
        xs = [r["wall_s"] for r in front]
        ys = [shown(r) for r in front]
        ax.step(xs + [max(r["wall_s"] for r in rows) * 1.5], ys + [ys[-1]], where="post",
                color="k", lw=0.8, ls="--", zorder=2)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_ylim(floor / 3, 30)
        ax.xaxis.set_minor_formatter(NullFormatter())
        ax.set_xlabel("solve time [s] (warm, compile excluded)")
        ax.set_ylabel("largest relative parameter error (vs truth)")
        ax.set_title(f"{p}: {out['problems'][p]['n_parameters']} parameters", fontsize=10)
        ax.grid(True, which="major", alpha=0.3)
        _place_labels(ax, points, [r["label"] for r in rows])
    handles = [plt.Line2D([], [], ls="", marker="o", color=c, label=g)
               for g, c in COLOURS.items()]
    handles += [plt.Line2D([], [], ls="", marker="x", color="k", label="not converged"),
                plt.Line2D([], [], ls="--", color="k", lw=0.8, label="Pareto front")]
    fig.legend(handles=handles, fontsize=8, loc="lower center", ncol=len(handles),
               frameon=False)
    meta = out["meta"]
    fig.suptitle(f"Accuracy against time: {meta['height']} x {meta['width']} pixels, "
                 f"{meta['cores']} CPU cores shared (load {meta['load_average_start'][0]:.1f})"
                 f"; one marker per configuration", fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
    fig.savefig(path, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true",
                   help="32 x 42 pixels, the spot problem, 6 configurations, one repeat")
    p.add_argument("--problems", default=None,
                   help="comma-separated subset of demo, spot, fog (default: all; quick: spot)")
    p.add_argument("--size", type=int, default=None, help="image height (default 96; quick 32)")
    p.add_argument("--repeat", type=int, default=None, help="warm repeats (default 3; quick 1)")
    p.add_argument("--out", type=Path, default=HERE / "results", help="output folder")
    a = p.parse_args(argv)
    size = a.size or (32 if a.quick else 96)
    repeat = a.repeat or (1 if a.quick else 3)
    problems = (a.problems or ("spot" if a.quick else "demo,spot,fog")).split(",")
    for name in problems:
        if name not in PROBLEMS:
            p.error(f"--problems: unknown problem {name!r} (expected {', '.join(PROBLEMS)})")
    started = time.time()
    info = machine()
    meta = {"date": datetime.datetime.now().isoformat(timespec="seconds"),
            "cpu_model": info["cpu_model"], "cores": info["cores"],
            "load_average_start": info["load_average_start"],
            "shared_machine": "the CPU cores are shared with other engineers' jobs; the load "
                              "average says how busy they were",
            "python": info["python"], "jax": info["jax"], "equinox": info["equinox"],
            "optimistix": optx.__version__, "numpy": info["numpy"], "device": info["device"],
            "quick": a.quick, "height": size, "width": size * 4 // 3, "repeat": repeat,
            "targets": list(TARGETS), "adam_learning_rate": ADAM_LR,
            "default": dataclasses.asdict(Config("default", "default")),
            "per_pixel_maps_problem": "skipped: fitting.fit_maps is not in fitting's public API"}
    print(f"{meta['cpu_model']}, {meta['cores']} cores, load {meta['load_average_start'][0]:.1f};"
          f" {size} x {size * 4 // 3}; problems {problems}", flush=True)
    out = {"meta": meta, "problems": {}, "runs": []}
    configs = configurations(a.quick)
    for name in problems:
        with precision("float32"):
            truth, start, gbuffer, free = PROBLEMS[name](size)
            probe = fitting.make_problem(start, (gbuffer, dl.shade(truth, gbuffer)), free)
        out["problems"][name] = {"description": DESCRIPTIONS[name],
                                 "n_parameters": probe.size,
                                 "valid_pixels": probe.residual_count // 3}
        # float32 first, then float64 (jax_enable_x64 switched around those runs only)
        for cfg in sorted(configs, key=lambda c: c.precision != "float32"):
            with precision(cfg.precision):
                row = run(name, cfg, size, repeat, a.quick)
            out["runs"].append(row)
            print(f"[{name}] {cfg.label:22s} {row['wall_s']:8.3f} s  {row['steps']:5d} steps  "
                  f"error {_fmt(row['max_rel_error']):>8s}  compile {row['compile_s']:.1f} s",
                  flush=True)
    order = {c.label: k for k, c in enumerate(configs)}
    out["runs"].sort(key=lambda r: (problems.index(r["problem"]), order[r["label"]]))
    out["summary"] = summary(out["runs"], problems)
    out["pareto"] = {p: [r["label"] for r in pareto([x for x in out["runs"]
                                                     if x["problem"] == p])]
                     for p in problems}
    meta["load_average_end"] = list(os.getloadavg())
    meta["total_s"] = time.time() - started
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "accuracy_vs_time.json").write_text(json.dumps(out, indent=2) + "\n")
    md = markdown(out)
    (a.out / "accuracy_vs_time.md").write_text(md)
    plot(out, a.out / "accuracy_vs_time.png")
    print(md)
    print(f"total {meta['total_s']:.0f} s; wrote accuracy_vs_time.json, .md, .png to {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
