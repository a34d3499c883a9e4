"""Per-vertex kd on a mesh: ``fitting.fit_mesh_maps`` (sparse J, direct or CG) against the dense
``fitting.fit``.

Run:  .venv/bin/python benchmarks/mesh_maps.py [--quick] [--dense-max V] [--out DIR]
Writes DIR/mesh_maps.json and DIR/mesh_maps.md (default DIR: benchmarks/results).

The problem: an icosphere (subdivision 2, 3, 4, 5: V = 162, 642, 2562, 10242 vertices) seen
from one camera at an image size that gives each visible face a few pixels (64^2, 96^2, 192^2,
384^2), one point light, per-vertex kd drawn uniformly in [0.15, 0.85], everything else known,
float64, noise-free targets from ``dl.shade_mesh``; start kd = 0.5 everywhere. Shading models
"gouraud" and "phong". Unknowns: 3 V (the unseen half of the sphere included: fit_mesh_maps
holds those, the dense fit's LM damps them).

*Error*: the largest |kd_fit - kd_true| over the vertices fit_mesh_maps moved (observed, with
an effect on the image), and the count of those with error > 1e-5 (the vertices seen by one
pixel beside better-seen ones are not determined by the data: see ``MeshMapsResult.
determined``). The dense fit is scored on the same vertices.

``fit (routed)``: ``fitting.fit(start, obs, free)``, which hands per-vertex fields on meshes to
``fit_mesh_maps`` (``"direct"``) and returns a ``FitResult``: its overhead over the direct call.

The dense row is ``fitting.fit(..., jacobian="dense")`` (the dense optimistix path, forced).
It can take per-vertex kd only with ``shading="gouraud"`` (its MeshObservation
shades a (V,) G-buffer, where a (V, 3) kd is a map of the samples); with "phong" the pixel
G-buffer cannot take a (V, 3) array, so there is no dense row. Its Jacobian is m x 3V, one JVP
per unknown: at V = 162 (486 unknowns, m = 7,485) it takes about 35 s; at V = 642 (1,926
unknowns, m = 17,145) a run was stopped after 20 minutes without finishing its first call,
4.2 GB resident; so the default ``--dense-max`` is 162.

Times: wall seconds of the whole call; ``first`` includes compilation, ``second`` is a second
identical call (compiled programs cached). The machine is a 2-core Xeon shared with other
engineers (load average recorded).
"""

from __future__ import annotations

import argparse
import functools
import json
import os
import platform
import time
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import trimesh  # noqa: E402

import difflight as dl  # noqa: E402
import fitting  # noqa: E402

SIZES = ((2, 64), (3, 96), (4, 192), (5, 384))


def problem(subdivisions: int, pixels: int, shading: str, seed: int = 0):
    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    mesh = dl.Mesh(np.asarray(ico.vertices) + (0.0, 0.0, -4.0), np.asarray(ico.faces))
    cam = dl.PerspectiveCamera(dl.look_at((0.3, 0.5, 0.0), (0.0, 0.0, -4.0)), width=pixels,
                               height=pixels, fov_y=np.deg2rad(32.0))
    frags = dl.rasterize(mesh, cam)
    kd = np.random.default_rng(seed).uniform(0.15, 0.85, (mesh.vertex_count, 3))

    def scene(kd):
        light = dl.PointLight(position=jnp.array([1.0, 1.5, -1.0]), ambient=0.05,
                              diffuse=(0.9, 0.85, 0.8), specular=1.0)
        return dl.Scene([light], dl.Material(ka=0.2, kd=jnp.asarray(kd), ks=0.4,
                                             shininess=16.0), global_ambient=0.05)

    target = dl.shade_mesh(scene(kd), mesh, frags, cam, shading=shading)
    obs = fitting.MeshObservation(mesh, frags, cam, target, shading=shading)
    return mesh, obs, scene, kd, int(np.count_nonzero(np.asarray(frags.mask)))


def select_kd(s):
    return s.material.kd


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return out, time.perf_counter() - t


def score(kd_fit, kd_true, moved):
    err = np.abs(np.asarray(kd_fit) - kd_true).max(axis=-1)[moved]
    return float(err.max()), int(np.count_nonzero(err > 1e-5))


def fit_row(method, call, quiet, *, shading, V, px, hit, kd, moved) -> dict:
    """Time a ``fitting.fit`` call twice (warnings of class ``quiet`` silenced) and score it."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", quiet)
        res, first = timed(call)
        res, second = timed(call)
    err, bad = score(res.scene.material.kd, kd, moved)
    row = dict(shading=shading, V=V, pixels=px, hit=hit, method=method, first=first,
               second=second, error=err, over_1e5=bad, fitted=int(moved.sum()),
               iterations=int(res.steps), converged=bool(res.success))
    print(row, flush=True)
    return row


def run(sizes, dense_max: int):
    rows = []
    for shading in ("gouraud", "phong"):
        for sub, px in sizes:
            mesh, obs, scene, kd, hit = problem(sub, px, shading)
            V = mesh.vertex_count
            start = scene(np.full((V, 3), 0.5))
            moved = None
            for solver in ("direct", "cg"):
                call = functools.partial(fitting.fit_mesh_maps, start, mesh, obs,
                                         free=select_kd, linear_solver=solver,
                                         identifiability=False)
                res, first = timed(call)
                res, second = timed(call)
                moved = ~np.asarray(res.held["kd"])
                err, bad = score(res.params[0], kd, moved)
                rows.append(dict(shading=shading, V=V, pixels=px, hit=hit, method=solver,
                                 first=first, second=second, error=err, over_1e5=bad,
                                 fitted=int(moved.sum()), iterations=int(res.iterations),
                                 converged=bool(res.converged)))
                print(rows[-1], flush=True)
            common = dict(shading=shading, V=V, px=px, hit=hit, kd=kd, moved=moved)
            # fitting.fit routes this problem to fit_mesh_maps ("direct"): the cost of the route.
            rows.append(fit_row("fit (routed)", functools.partial(
                fitting.fit, start, obs, free=select_kd), fitting.IdentifiabilityWarning,
                **common))
            if shading == "gouraud" and V <= dense_max:  # one "zero Jacobian column" per unseen kd
                rows.append(fit_row("dense fit", functools.partial(
                    fitting.fit, start, obs, free=select_kd, throw=False, jacobian="dense"),
                    Warning, **common))
    return rows


def markdown(rows, meta) -> str:
    out = [f"Machine: {meta['machine']}; load average {meta['load']}; command: "
           f"`{meta['command']}`", "",
           "| shading | V | image | method | first call (s) | second call (s) | max kd error "
           "| fitted vertices with error > 1e-5 | iterations |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['shading']} | {r['V']} | {r['pixels']}^2 | {r['method']} | "
                   f"{r['first']:.2f} | {r['second']:.2f} | {r['error']:.1e} | "
                   f"{r['over_1e5']} of {r['fitted']} | {r['iterations']} |")
    return "\n".join(out) + "\n"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="only the two smallest meshes")
    ap.add_argument("--dense-max", type=int, default=162,
                    help="largest V for the dense fitting.fit row")
    ap.add_argument("--out", default=str(Path(__file__).parent / "results"))
    args = ap.parse_args()
    sizes = SIZES[:2] if args.quick else SIZES
    rows = run(sizes, args.dense_max)
    meta = dict(machine=f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, "
                        f"JAX {jax.__version__} CPU",
                load=" ".join(f"{x:.2f}" for x in os.getloadavg()),
                command="python benchmarks/mesh_maps.py" + (" --quick" if args.quick else ""))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "mesh_maps.json").write_text(json.dumps(dict(meta=meta, rows=rows), indent=1))
    (out / "mesh_maps.md").write_text(markdown(rows, meta))
    print(markdown(rows, meta))


if __name__ == "__main__":
    main()
