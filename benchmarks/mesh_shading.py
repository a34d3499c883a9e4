"""Flat, Gouraud and Phong shading: what accuracy costs in time, against the mesh's density.

    .venv/bin/python benchmarks/mesh_shading.py            # default: 512 x 512, 6 densities
    .venv/bin/python benchmarks/mesh_shading.py --full     # also 1024 x 1024 and 2 more densities
    .venv/bin/python benchmarks/mesh_shading.py --quick    # 128 x 128, 3 densities (a smoke run)

A unit sphere 4 units in front of the camera (the analytic reference: ``dl.scenes.sphere_on_plane``
with the floor out of sight, exact positions and normals per pixel, shaded by ``dl.shade``),
tessellated as icospheres of 80 to 81,920 triangles (``--full``: up to 1.3M). For each density
and shading model: rasterization time (``dl.rasterize``, Embree), shading time forward and
forward + gradient (with respect to the material and the lights; compiled, best of a few runs),
and the image error against the reference over the pixels either image covers (the silhouette
included): RMSE and the mean of the worst 1 % of pixels (highlights are there). The lighting is
the demo scene (a point, a directional and a spot light, Blinn-Phong, shininess 24).

Separately, at 1024 x 1024: rasterizing an 81,920-triangle and (``--full``) a 1.3M-triangle
icosphere, and ``shade_mesh(..., "phong")`` against ``shade`` on the same, already interpolated
G-buffer (forward).

Outputs (``--out``, default benchmarks/results/): ``mesh_shading.json``, ``.md`` (for each target
error, the fastest model and density reaching it; then every run) and ``.png`` (error against
forward shading time, one curve per model).
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import sys
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import trimesh

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from shading import machine  # noqa: E402

import difflight as dl  # noqa: E402

CENTER = (0.0, 0.0, -4.0)
FOV = np.deg2rad(40.0)


def best_time(fn, repeat: int, budget: float = 3.0) -> float:
    """The fastest of ``repeat`` calls (fewer once they add up to ``budget`` seconds)."""
    times, spent = [], 0.0
    for _ in range(repeat):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
        spent += times[-1]
        if spent > budget:
            break
    return min(times)


def icosphere(subdivisions: int) -> dl.Mesh:
    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return dl.Mesh(np.asarray(ico.vertices) + CENTER, np.asarray(ico.faces))


def camera(size: int) -> dl.PerspectiveCamera:
    return dl.PerspectiveCamera(dl.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -1.0)), width=size,
                                height=size, fov_y=FOV)


def reference(scene: dl.Scene, size: int) -> np.ndarray:
    gb = dl.scenes.sphere_on_plane(size, size, center=CENTER, floor=-1e3, fov_y=FOV)
    return np.asarray(dl.shade(scene, gb)), np.asarray(gb.mask)


def errors(image: np.ndarray, ref: np.ndarray, covered: np.ndarray) -> tuple[float, float]:
    e = np.linalg.norm(image - ref, axis=-1)[covered] / np.sqrt(3)
    worst = np.sort(e)[-max(1, e.size // 100):]
    return float(np.sqrt(np.mean(e**2))), float(np.mean(worst))


def run_case(scene, mesh, cam, shading, ref, ref_mask, repeat):
    t_raster = best_time(lambda: dl.rasterize(mesh, cam).face, repeat)
    frags = dl.rasterize(mesh, cam)
    # Mesh and fragments are arguments, not closed-over constants (XLA would constant-fold the
    # gathers of constant indices at compile time, seconds per program).
    fwd = eqx.filter_jit(lambda s, m, f: dl.shade_mesh(s, m, f, cam, shading=shading),
                         compiler_options=dl.compiler_options())
    grad = eqx.filter_jit(eqx.filter_grad(
        lambda s, m, f: jnp.sum(dl.shade_mesh(s, m, f, cam, shading=shading))),
        compiler_options=dl.compiler_options())
    t = time.perf_counter()
    image = np.asarray(fwd(scene, mesh, frags))
    compile_fwd = time.perf_counter() - t
    t_fwd = best_time(lambda: fwd(scene, mesh, frags), repeat)
    jax.block_until_ready(grad(scene, mesh, frags))
    t_grad = best_time(lambda: grad(scene, mesh, frags), repeat)
    rmse, worst = errors(image, ref, ref_mask | np.asarray(frags.mask))
    return dict(shading=shading, triangles=mesh.face_count, vertices=mesh.vertex_count,
                size=cam.width, raster_s=t_raster, forward_s=t_fwd, gradient_s=t_grad,
                first_call_s=compile_fwd, rmse=rmse, worst1pct=worst)


def phong_overhead(scene, mesh, size, repeat):
    """shade_mesh(phong) against shade on the same interpolated G-buffer, forward."""
    cam = camera(size)
    t = time.perf_counter()
    frags = dl.rasterize(mesh, cam)
    t_raster_first = time.perf_counter() - t
    t_raster = best_time(lambda: dl.rasterize(mesh, cam).face, repeat)
    gb = jax.block_until_ready(dl.interpolate(mesh, frags, cam))
    view_scene = cam.view.transform(scene)
    jax.block_until_ready(dl.shade(view_scene, gb))
    t_shade = best_time(lambda: dl.shade(view_scene, gb), repeat)
    jax.block_until_ready(dl.shade_mesh(scene, mesh, frags, cam))
    t_mesh = best_time(lambda: dl.shade_mesh(scene, mesh, frags, cam), repeat)
    return dict(size=size, triangles=mesh.face_count, raster_first_s=t_raster_first,
                raster_s=t_raster, shade_s=t_shade, shade_mesh_phong_s=t_mesh,
                ratio=t_mesh / t_shade)


def pareto_table(runs, targets=(3e-2, 1e-2, 3e-3, 1e-3, 3e-4)) -> list[str]:
    lines = ["| target RMSE | size | fastest (forward) | triangles | forward ms | RMSE |",
             "|---|---|---|---|---|---|"]
    for size in sorted({r["size"] for r in runs}):
        for target in targets:
            ok = [r for r in runs if r["size"] == size and r["rmse"] <= target]
            if not ok:
                lines.append(f"| {target:g} | {size} | none reaches it | | | |")
                continue
            r = min(ok, key=lambda r: r["forward_s"])
            lines.append(f"| {target:g} | {size} | {r['shading']} | {r['triangles']} | "
                         f"{1e3 * r['forward_s']:.2f} | {r['rmse']:.2e} |")
    return lines


def write_outputs(out: Path, meta, runs, overhead) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "mesh_shading.json").write_text(json.dumps(
        {"meta": meta, "runs": runs, "phong_overhead": overhead}, indent=1))
    la = meta["load_average_start"]
    md = [f"# Mesh shading: accuracy against time ({meta['date']})", "",
          f"`{meta['command']}` on {meta['cpu_model']}, {meta['cores']} cores shared with "
          f"other jobs (load average {la[0]:.1f} at the start, "
          f"{meta['load_average_end'][0]:.1f} at the end); jax {meta['jax']}, CPU. "
          f"Whole run {meta['wall_s']:.0f} s.", "",
          "Error: per-pixel RGB distance / sqrt(3) against the analytic sphere shaded per "
          "pixel, over the pixels either image covers.", "", "## Fastest model per target error",
          ""]
    md += pareto_table(runs)
    md += ["", "## Rasterization and the cost of Phong shading at 1024 x 1024", "",
           "| triangles | rasterize ms (first call) | rasterize ms | shade ms | "
           "shade_mesh phong ms | ratio |", "|---|---|---|---|---|---|"]
    for o in overhead:
        md.append(f"| {o['triangles']} | {1e3 * o['raster_first_s']:.0f} | "
                  f"{1e3 * o['raster_s']:.0f} | {1e3 * o['shade_s']:.1f} | "
                  f"{1e3 * o['shade_mesh_phong_s']:.1f} | {o['ratio']:.2f} |")
    md += ["", "## Every run", "", "| size | shading | triangles | rasterize ms | forward ms | "
           "forward + gradient ms | RMSE | worst 1 % |", "|---|---|---|---|---|---|---|---|"]
    for r in runs:
        md.append(f"| {r['size']} | {r['shading']} | {r['triangles']} | "
                  f"{1e3 * r['raster_s']:.1f} | {1e3 * r['forward_s']:.2f} | "
                  f"{1e3 * r['gradient_s']:.1f} | {r['rmse']:.2e} | {r['worst1pct']:.2e} |")
    (out / "mesh_shading.md").write_text("\n".join(md) + "\n")
    plot(out / "mesh_shading.png", runs)


def plot(path: Path, runs) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sizes = sorted({r["size"] for r in runs})
    fig, axes = plt.subplots(1, len(sizes), figsize=(5.5 * len(sizes), 4.2), squeeze=False)
    for ax, size in zip(axes[0], sizes, strict=True):
        for shading, marker in zip(dl.SHADING_MODELS, "osd", strict=True):
            rs = sorted((r for r in runs if r["size"] == size and r["shading"] == shading),
                        key=lambda r: r["triangles"])
            ax.loglog([1e3 * r["forward_s"] for r in rs], [r["rmse"] for r in rs],
                      marker=marker, label=shading)
            for r in rs:
                ax.annotate(f"{r['triangles']}", (1e3 * r["forward_s"], r["rmse"]),
                            fontsize=6, alpha=0.7)
        ax.set_xlabel("forward shading time (ms)")
        ax.set_ylabel("RMSE against the analytic sphere")
        ax.set_title(f"{size} x {size}; labels: triangles")
        ax.legend()
        ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true")
    p.add_argument("--full", action="store_true")
    p.add_argument("--repeat", type=int, default=5)
    p.add_argument("--out", type=Path, default=HERE / "results")
    args = p.parse_args(argv)
    if args.quick:
        sizes, levels, overhead_levels = (128,), (1, 3, 5), (4,)
    elif args.full:
        sizes, levels, overhead_levels = (512, 1024), range(1, 9), (6, 8)
    else:
        sizes, levels, overhead_levels = (512,), range(1, 7), (6,)
    meta = machine()
    meta.update(date=datetime.date.today().isoformat(),
                command="python benchmarks/mesh_shading.py" + (" --quick" if args.quick else "")
                + (" --full" if args.full else ""))
    start = time.perf_counter()
    scene = dl.scenes.demo_scene()
    runs = []
    for size in sizes:
        cam = camera(size)
        view_scene = cam.view.transform(scene)
        ref, ref_mask = reference(view_scene, size)
        for level in levels:
            mesh = icosphere(level)
            for shading in dl.SHADING_MODELS:
                r = run_case(scene, mesh, cam, shading, ref, ref_mask, args.repeat)
                runs.append(r)
                print(f"{size} {shading:8s} {r['triangles']:8d} tris: raster "
                      f"{1e3 * r['raster_s']:7.1f} ms, forward {1e3 * r['forward_s']:7.2f} ms, "
                      f"grad {1e3 * r['gradient_s']:7.1f} ms, RMSE {r['rmse']:.2e}", flush=True)
    overhead = []
    for level in overhead_levels:
        o = phong_overhead(scene, icosphere(level), 1024, args.repeat)
        overhead.append(o)
        print(f"1024^2, {o['triangles']} tris: rasterize {1e3 * o['raster_s']:.0f} ms; shade "
              f"{1e3 * o['shade_s']:.1f} ms, shade_mesh phong {1e3 * o['shade_mesh_phong_s']:.1f}"
              f" ms ({o['ratio']:.2f}x)", flush=True)
    meta.update(wall_s=time.perf_counter() - start, load_average_end=list(os.getloadavg()))
    write_outputs(args.out, meta, runs, overhead)
    print(f"wrote {args.out}/mesh_shading.{{json,md,png}} in {meta['wall_s']:.0f} s")


if __name__ == "__main__":
    main()
