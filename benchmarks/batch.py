"""Throughput of many small fits: ``fitting.fit_batch`` against a Python loop of ``fitting.fit``.

Run:  .venv/bin/python benchmarks/batch.py [--quick] [--out DIR]
Writes DIR/batch.json and DIR/batch.md (default DIR: benchmarks/results).

The problem (float32, the library default; LM with its default tolerances): B = 64 captures of
one object, a 64 x 64 sphere on a plane, each lit and coloured differently. Per capture the
true scene is the demo scene with its material ``kd``, its point light's position and diffuse
colour and its spot light's diffuse colour drawn at random; the target is that scene's image
plus Gaussian noise (sigma 0.005); the start is 20 % off in every free component. 12 free
scalars (``material.kd``, ``lights[0].position``, ``lights[0].diffuse``, ``lights[2].diffuse``).
All captures share one G-buffer, so the loop of ``fit`` compiles once (with different masks
each distinct mask size would compile again; ``fit_batch`` pads them into one program).

Each configuration runs in its own subprocess with
``XLA_FLAGS=--xla_force_host_platform_device_count=D`` for D = 1, 2 (CPU "devices" share the
machine's cores). ``--quick`` (the test suite's smoke run: B = 4, 16 x 16, one point light, 9
free scalars) runs both in one 2-device process, the 1-device batch on a mesh of one of its
devices. Per configuration, after one warm-up call of each (compilation, reported
separately): the batch, ``fitting.fit_batch(scenes, observations, free)``, best of ``--repeat``
calls, timed end to end (building the problems, placing them, the solve, gathering, the
standard errors); the loop, ``[fitting.fit(s, o, free) for ...]``, timed end to end, best of
``min(--repeat, 2)``. A loop uses one device whatever D is. Reported: fits per second, the
ratio of the two, the solve part alone (``BatchResult.wall_time``; the sum of
``FitResult.wall_time``), and the largest parameter difference between the two (the same LM
iteration; in float32 the two programs' rounding differs, and near the optimum a step is
accepted or rejected on it, so their step counts and last digits may differ).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


def problems(count: int, size: int, seed: int = 0, scene: str = "demo"):
    """``(scenes, observations, free)``: ``count`` captures of one object (module docstring).
    ``scene="point"`` (``--quick``): one point light instead of the demo scene's three lights,
    and 9 free scalars (a smaller program: quicker to compile)."""
    import equinox as eqx
    import jax.numpy as jnp
    import numpy as np

    import difflight as dl
    import fitting

    if scene == "demo":
        base = dl.scenes.demo_scene()

        def free(s):
            return (s.material.kd, s.lights[0].position, s.lights[0].diffuse,
                    s.lights[2].diffuse)
    else:
        base = dl.Scene([dl.PointLight(position=(2.0, 2.5, -2.0), ambient=0.02,
                                       diffuse=(0.9, 0.8, 0.7), specular=0.5)],
                        dl.Material(ka=0.3, kd=(0.7, 0.45, 0.3), ks=0.4, shininess=16.0),
                        global_ambient=0.05)

        def free(s):
            return (s.material.kd, s.lights[0].position, s.lights[0].specular)

    gbuffer = dl.scenes.sphere_on_plane(size, size)
    rng = np.random.default_rng(seed)
    scenes, observations = [], []
    for _ in range(count):
        values = [jnp.asarray(rng.uniform(0.2, 0.8, 3)),
                  jnp.asarray(base.lights[0].position * rng.uniform(0.8, 1.2, (1, 3)))]
        values += [jnp.asarray(rng.uniform(0.5, 1.0, (1, 3))) for _ in free(base)[2:]]
        truth = eqx.tree_at(free, base, tuple(values))
        image = np.asarray(dl.shade(truth, gbuffer))
        target = image + rng.normal(0.0, 0.005, image.shape)
        start = eqx.tree_at(free, truth, tuple(
            v * (1 + 0.2 * rng.choice([-1.0, 1.0], np.shape(v))) for v in free(truth)))
        scenes.append(start)
        observations.append(fitting.Observation(gbuffer, target))
    return scenes, observations, free


def worker(count: int, size: int, repeat: int, meshes: list[int], scene: str) -> list[dict]:
    """The configurations of this process: the batch on a mesh of the first ``d`` devices for
    each ``d`` in ``meshes``, and the loop once (its device count is fixed by XLA_FLAGS)."""
    import warnings

    import jax
    import jax.tree_util as jtu
    import numpy as np

    import fitting

    scenes, observations, free = problems(count, size, scene=scene)
    warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)

    t = time.perf_counter()
    first = fitting.fit(scenes[0], observations[0], free)
    loop_first = time.perf_counter() - t
    loop_runs = []
    for _ in range(min(repeat, 2)):
        t = time.perf_counter()
        singles = [fitting.fit(s, o, free) for s, o in zip(scenes, observations, strict=True)]
        loop_runs.append((time.perf_counter() - t, singles))
    loop_wall, singles = min(loop_runs, key=lambda r: r[0])
    loop = {
        "wall_s": loop_wall,
        "solve_s": float(sum(r.wall_time for r in singles)),
        "first_call_s": loop_first,
        "compile_s": first.compile_time,
        "fits_per_s": count / loop_wall,
        "converged": sum(r.success for r in singles),
        "steps_min": min(r.steps for r in singles),
        "steps_max": max(r.steps for r in singles),
    }

    out = []
    for devices in meshes:
        mesh = fitting.batch_mesh(jax.devices()[:devices])
        t = time.perf_counter()
        fitting.fit_batch(scenes, observations, free, mesh=mesh)
        batch_first = time.perf_counter() - t
        runs = []
        for _ in range(repeat):
            t = time.perf_counter()
            result = fitting.fit_batch(scenes, observations, free, mesh=mesh)
            runs.append((time.perf_counter() - t, result))
        batch_wall, batch = min(runs, key=lambda r: r[0])
        diff = 0.0
        for b, single in enumerate(singles):
            for got, want in zip(jtu.tree_leaves(batch.parameters),
                                 jtu.tree_leaves(single.parameters), strict=True):
                diff = max(diff, float(np.max(np.abs(np.asarray(got)[b] - np.asarray(want)))))
        out.append({
            "devices": devices,
            "process_devices": jax.device_count(),
            "platform": jax.devices()[0].platform,
            "device_kind": jax.devices()[0].device_kind,
            "problems": count,
            "size": size,
            "scene": scene,
            "dtype": str(np.asarray(jtu.tree_leaves(singles[0].parameters)[0]).dtype),
            "n_parameters": batch.n_parameters,
            "batch": {
                "wall_s": batch_wall,
                "solve_s": batch.wall_time,
                "first_call_s": batch_first,
                "compile_s": first_compile(batch_first, batch_wall),
                "fits_per_s": count / batch_wall,
                "converged": batch.n_converged,
                "steps_min": int(batch.steps.min()),
                "steps_max": int(batch.steps.max()),
                "padding": batch.padding,
                "summary": batch.summary(),
            },
            "loop": loop,
            "ratio": loop_wall / batch_wall,
            "max_parameter_difference": diff,
            "steps_equal": bool(all(int(batch.steps[b]) == r.steps
                                    for b, r in enumerate(singles))),
        })
    return out


def first_compile(first_call: float, warm: float) -> float:
    """Compile time of the first call, as first call minus a warm call."""
    return max(first_call - warm, 0.0)


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:  # pragma: no cover
        pass
    return platform.processor() or "unknown"


def run_worker(process_devices: int, meshes: list[int], args) -> list[dict]:
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS=f"--xla_force_host_platform_device_count={process_devices}")
    cmd = [sys.executable, __file__, "--worker", "--count", str(args.count), "--size",
           str(args.size), "--repeat", str(args.repeat), "--scene", args.scene, "--devices",
           *map(str, meshes)]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=3000)
    if proc.returncode != 0:
        raise RuntimeError(f"worker with {process_devices} device(s) failed:\n"
                           f"{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def markdown(out: dict) -> str:
    meta = out["meta"]
    lines = [
        f"# Batch benchmark ({meta['date']}, {meta['cpus']} CPUs: {meta['cpu']}, load "
        f"{meta['load_before']:.1f} before / {meta['load_after']:.1f} after, jax "
        f"{meta['jax']}, {out['configs'][0]['dtype']})",
        "",
        f"B = {out['configs'][0]['problems']} LM fits of {out['configs'][0]['size']} x "
        f"{out['configs'][0]['size']} images ({out['configs'][0]['scene']} scene), "
        f"{out['configs'][0]['n_parameters']} parameters each"
        + (" (--quick)" if out["quick"] else "") + ".",
        "",
        "| CPU devices | batch [fits/s] | loop [fits/s] | ratio | batch wall [s] (solve) | "
        "loop wall [s] (solve) | compile batch / loop [s] | steps | converged | max param. "
        "diff |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c in out["configs"]:
        b, lp = c["batch"], c["loop"]
        lines.append(
            f"| {c['devices']} | {b['fits_per_s']:.1f} | {lp['fits_per_s']:.1f} | "
            f"{c['ratio']:.1f}x | {b['wall_s']:.3f} ({b['solve_s']:.3f}) | {lp['wall_s']:.3f} "
            f"({lp['solve_s']:.3f}) | {b['compile_s']:.1f} / {lp['compile_s']:.1f} | "
            f"{b['steps_min']}-{b['steps_max']} | {b['converged']}/{c['problems']} batch, "
            f"{lp['converged']}/{c['problems']} loop | {c['max_parameter_difference']:.1e} |")
    lines += [
        "",
        "*ratio*: loop wall / batch wall, both end to end (problem building, solve, standard "
        "errors), compile excluded (warm calls); *(solve)*: without building the problems: "
        "`BatchResult.wall_time` (placing, solve, gathering, standard errors) and the sum of "
        "`FitResult.wall_time` (the solves); *compile*: first call "
        "minus a warm one (batch), `FitResult.compile_time` of the first fit (loop); *steps*: "
        "per problem, min-max (the batch runs until its slowest problem is done); *max param. "
        "diff*: largest |batch - loop| over all fitted parameters. The loop runs on one device "
        "whatever the device count.",
        "",
        "The CPU cores are shared with other engineers' jobs (load above), and the CPU "
        "\"devices\" of `--xla_force_host_platform_device_count` share those same cores: the "
        "2-device row shows the partitioning works, not a speed-up that separate hardware "
        "would give. No GPU was lent to this session, so there is no GPU row.",
    ]
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="B = 4 fits of 16 x 16 images of a one-light scene, both device "
                             "counts in one 2-device process")
    parser.add_argument("--out", type=Path, default=RESULTS)
    parser.add_argument("--count", type=int, default=None)
    parser.add_argument("--size", type=int, default=None)
    parser.add_argument("--repeat", type=int, default=None)
    parser.add_argument("--scene", choices=("demo", "point"), default=None)
    parser.add_argument("--devices", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.count = args.count or (4 if args.quick else 64)
    args.size = args.size or (16 if args.quick else 64)
    args.repeat = args.repeat or (1 if args.quick else 3)
    args.scene = args.scene or ("point" if args.quick else "demo")
    if args.worker:
        print(json.dumps(worker(args.count, args.size, args.repeat, args.devices, args.scene)))
        return 0

    import jax

    load_before = os.getloadavg()[0]
    if args.quick:  # one process: the compile of the loop and the start-up once
        configs = run_worker(max(args.devices), args.devices, args)
    else:  # a process per device count: each measured on a machine of that many devices
        configs = [c for d in args.devices for c in run_worker(d, [d], args)]
    out = {
        "quick": args.quick,
        "meta": {"date": datetime.datetime.now().isoformat(timespec="seconds"),
                 "cpus": os.cpu_count(), "cpu": _cpu_model(), "jax": jax.__version__,
                 "python": platform.python_version(), "load_before": load_before,
                 "load_after": os.getloadavg()[0],
                 "note": "CPU cores shared with other engineers' jobs; CPU devices share them"},
        "configs": configs,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "batch.json").write_text(json.dumps(out, indent=2) + "\n")
    (args.out / "batch.md").write_text(markdown(out))
    print(markdown(out))
    bad = [c["devices"] for c in configs if c["max_parameter_difference"] > 1e-3]
    if bad:
        print(f"batch and loop disagree on {bad} device(s)", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
