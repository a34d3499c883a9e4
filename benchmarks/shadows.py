"""Shadow rays: ``dl.visibility`` for 1024 x 1024 samples and 4 point lights, ~100k triangles.

    .venv/bin/python benchmarks/shadows.py            # 1024 x 1024, 7 runs per case
    .venv/bin/python benchmarks/shadows.py --quick    # 256 x 256, 3 runs (a smoke run)

The mesh: a unit icosphere of 81,920 triangles (6 subdivisions) resting on a 100 x 100 grid
plane (20,000 triangles), 101,920 in all; the camera sees the plane (and the sphere) in every
pixel, so every one of the 1024 x 1024 samples casts a ray to each of the 4 point lights above
(minus those culled: facing away from the light, not traced, ``V = 0``).

Cases, each the median of ``--repeat`` calls (after one warm-up call):
  * ``visibility``: what a repeated call costs (a fit that moves lights between rounds): the
    mesh's Embree BVH and per-face tables are reused from the previous call (same mesh);
  * ``new mesh, rasterized first``: the per-face tables emptied before each call, the BVH
    kept: a new mesh that ``dl.rasterize`` has just seen (the fragments come from it), whose
    BVH ``dl.visibility`` shares (same centred coordinates);
  * ``visibility, fresh BVH``: both caches emptied before each call (a new mesh every call,
    fragments from elsewhere);
  * ``cull=False``: every sample traced to every light;
and the CPU time of the phases of one call, each run alone in one thread (the call runs the ray
generation and the tracing of its 16,384-sample chunks in one thread per core): BVH build,
samples (surface points and normals), ray generation, Embree occlusion queries.

Outputs (``--out``, default benchmarks/results/): ``shadows.json`` and ``shadows.md``.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from shading import machine  # noqa: E402

import difflight as dl  # noqa: E402
from difflight import _raster, _visibility  # noqa: E402

TARGET_S = 0.5  # issue 19: at most 0.5 s on the 2-core CPU
LIGHTS = [[2.0, 1.0, 4.0], [-2.5, 0.5, 3.0], [0.5, 3.0, 3.5], [1.0, -2.0, 5.0]]


def grid_plane(n: int, half: float, z: float) -> tuple[np.ndarray, np.ndarray]:
    """A square [-half, half]^2 at height z as an n x n grid of quads (2 n^2 triangles, +z)."""
    g = np.linspace(-half, half, n + 1)
    x, y = np.meshgrid(g, g)
    v = np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], -1)
    i = (np.arange(n)[:, None] * (n + 1) + np.arange(n)[None]).ravel()
    f = np.concatenate([np.stack([i, i + 1, i + n + 2], -1), np.stack([i, i + n + 2, i + n + 1],
                                                                     -1)])
    return v, f


def sphere_on_plane() -> dl.Mesh:
    ico = trimesh.creation.icosphere(subdivisions=6, radius=1.0)
    pv, pf = grid_plane(100, 8.0, -1.0)
    return dl.Mesh(np.concatenate([ico.vertices, pv]),
                   np.concatenate([ico.faces, pf + len(ico.vertices)]))


def camera(size: int) -> dl.PerspectiveCamera:
    return dl.PerspectiveCamera(dl.look_at((0.0, -3.5, 3.0), (0.0, 0.0, -1.0)), width=size,
                                height=size, fov_y=np.deg2rad(50.0))


def median_time(fn, repeat: int, before=None) -> tuple[float, list[float], float]:
    """Median wall-clock seconds, every run's, and the median CPU seconds of the process (all
    its threads): on a machine shared with other jobs the wall clock grows with their load,
    the CPU time much less."""
    times, cpu = [], []
    for _ in range(repeat):
        if before is not None:
            before()
        t, c = time.perf_counter(), time.process_time()
        fn()
        times.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return statistics.median(times), times, statistics.median(cpu)


def clear_tables() -> None:
    """Forget the last mesh's per-face tables (its BVH stays in rasterize's cache)."""
    _visibility._LAST.clear()


def clear_bvh() -> None:
    """Forget the last mesh (its BVH and per-face tables): the next call starts afresh."""
    _visibility._LAST.clear()
    _raster._SCENES.clear()


def phases(mesh, scene, frags, cam) -> dict:
    """The CPU seconds of each phase of one call, run alone in one thread (the internals of
    dl.visibility; Embree builds the BVH in its own threads, counted too)."""
    v = _visibility
    out = {}
    clear_bvh()
    t = time.process_time()
    geometry = v._geometry(np.asarray(mesh.vertices, np.float64), mesh.faces,
                           np.asarray(mesh.normals, np.float64))
    out["face_tables_s"] = time.process_time() - t
    t = time.process_time()
    tracer = v._embree_tracer(geometry, mesh)
    out["bvh_build_s"] = time.process_time() - t
    lights = [light for module in v._lights(scene, geometry.centre) for light in module]
    eye = np.asarray(cam.view.eye, np.float64) - geometry.centre
    plane = geometry.tables.offset - geometry.tables.normal64 @ eye
    k, rot = np.asarray(cam.K, np.float64), np.asarray(cam.view.rotation, np.float64)
    face = np.asarray(frags.face).reshape(-1)
    bary = np.asarray(frags.barycentric).reshape(-1, 3)
    pixel = np.flatnonzero(face >= 0)
    epsilon = v.default_epsilon(mesh)
    out.update(samples_s=0.0, rays_s=0.0, embree_s=0.0, rays=0)
    for start in range(0, len(pixel), v.CHUNK):
        px = pixel[start:start + v.CHUNK]
        t = time.process_time()
        s = v._samples(geometry.tables, plane, eye, face[px],
                       rot.T @ v._pixel_rays(k, cam.width, px), bary[px])
        out["samples_s"] += time.process_time() - t
        for light in lights:
            t = time.process_time()
            r = v._light_rays(s, light, epsilon, True)
            out["rays_s"] += time.process_time() - t
            t = time.process_time()
            tracer(r.origin, r.direction, r.far)
            out["embree_s"] += time.process_time() - t
            out["rays"] += int(r.traced.sum())
    out["embree_mrays_per_s_one_thread"] = out["rays"] / out["embree_s"] / 1e6
    return out


def write_outputs(out: Path, meta: dict, result: dict) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "shadows.json").write_text(json.dumps({"meta": meta, **result}, indent=1))
    la, le = meta["load_average_start"], meta["load_average_end"]
    c, p = result["cases"], result["phases"]
    n = result["samples"]
    md = [f"# Shadow rays ({meta['date']})", "",
          f"`{meta['command']}` on {meta['cpu_model']}, {meta['cores']} cores shared with other "
          f"jobs (load average {la[0]:.1f} at the start, {le[0]:.1f} at the end); embreex "
          f"{meta['embreex']}, numpy {meta['numpy']}. Whole run {meta['wall_s']:.0f} s.", "",
          f"{result['size']} x {result['size']} samples ({n} with a surface), "
          f"{result['lights']} point lights, {result['triangles']} triangles (icosphere on a "
          f"grid plane). Medians of {result['repeat']} calls; target {TARGET_S} s.", "",
          "Wall clock (what a user waits) and the CPU time of all the process's threads "
          "(medians). A call runs its chunks in one thread per core: on an idle 2-core machine "
          "its wall clock would lie between half its CPU time (perfect scaling) and its CPU "
          "time; under the other jobs' load it is more (the load averages above).", "",
          "| case | rays traced | median wall s | median CPU s | all runs (wall) s |",
          "|---|---|---|---|---|"]
    for name, case in c.items():
        runs = ", ".join(f"{x:.3f}" for x in case["runs_s"])
        md.append(f"| {name} | {case['rays']} | {case['median_s']:.3f} | {case['cpu_s']:.3f} "
                  f"| {runs} |")
    md += ["", "CPU seconds of the phases of one call, each run alone in one thread (the call "
           "runs the chunks in one thread per core; Embree builds its BVH in threads of its "
           "own):", "",
           "| phase | CPU s |", "|---|---|",
           f"| per-face tables (and the checks of the cached mesh) | "
           f"{p['face_tables_s']:.3f} |",
           f"| Embree BVH build | {p['bvh_build_s']:.3f} |",
           f"| samples (points, normals) | {p['samples_s']:.3f} |",
           f"| ray generation ({result['lights']} lights) | {p['rays_s']:.3f} |",
           f"| Embree occlusion queries ({p['rays']} rays, "
           f"{p['embree_mrays_per_s_one_thread']:.1f} M rays/s) | {p['embree_s']:.3f} |"]
    (out / "shadows.md").write_text("\n".join(md) + "\n")


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--repeat", type=int, default=None)
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    size = 256 if args.quick else 1024
    repeat = args.repeat or (3 if args.quick else 7)
    import embreex

    meta = machine()
    meta.update(date=datetime.date.today().isoformat(),
                command="python benchmarks/shadows.py" + (" --quick" if args.quick else ""),
                embreex=getattr(embreex, "__version__", "?"))
    start = time.perf_counter()
    mesh, cam = sphere_on_plane(), camera(size)
    scene = dl.Scene([dl.PointLight(LIGHTS, 0.0, 1.0, 1.0)],
                     dl.Material(ka=0.1, kd=0.7, ks=0.3, shininess=20.0))
    frags = dl.rasterize(mesh, cam)
    samples = int(np.asarray(frags.mask).sum())
    print(f"{mesh.face_count} triangles, {samples} of {size * size} samples with a surface")
    t = time.perf_counter()
    clear_bvh()
    v = dl.visibility(mesh, scene, frags, cam)
    first = time.perf_counter() - t
    lit = float(np.asarray(v[0])[:, np.asarray(frags.mask)].mean())
    culled_rays = phases(mesh, scene, frags, cam)["rays"]
    cases = {}
    for name, kwargs, before, rays in (
            ("visibility (BVH reused)", {}, None, culled_rays),
            ("new mesh, rasterized first (BVH shared)", {}, clear_tables, culled_rays),
            ("visibility, fresh BVH", {}, clear_bvh, culled_rays),
            ("cull=False (BVH reused)", {"cull": False}, None, samples * len(LIGHTS))):
        dl.visibility(mesh, scene, frags, cam, **kwargs)  # warm-up (and the BVH, if reused)
        med, runs, cpu = median_time(
            lambda kw=kwargs: dl.visibility(mesh, scene, frags, cam, **kw), repeat, before)
        cases[name] = {"median_s": med, "runs_s": runs, "cpu_s": cpu, "rays": rays}
        print(f"{name}: median {med:.3f} s, CPU {cpu:.3f} s ({rays} rays; runs "
              f"{[round(x, 3) for x in runs]})", flush=True)
    ph = phases(mesh, scene, frags, cam)
    print("phases (one thread each):", {k: round(x, 3) for k, x in ph.items()})
    meta.update(wall_s=time.perf_counter() - start, load_average_end=list(os.getloadavg()))
    result = {"size": size, "samples": samples, "lights": len(LIGHTS),
              "triangles": mesh.face_count, "repeat": repeat, "first_call_s": first,
              "lit_fraction": lit, "cases": cases, "phases": ph, "target_s": TARGET_S}
    write_outputs(args.out, meta, result)
    print(f"wrote {args.out}/shadows.{{json,md}} in {meta['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
