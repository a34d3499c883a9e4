"""Shading throughput: ``dl.shade`` against plain NumPy and a naive ``jax.jit``, in one process.

    .venv/bin/python benchmarks/shading.py            # full run (2-3 minutes on 2 cores)
    .venv/bin/python benchmarks/shading.py --quick    # tiny sizes, a few seconds (the test)

The workload (issue 5): a 1024 x 1024 G-buffer (a sphere in front of a wall, every pixel
lit), 4 point lights with attenuation, Blinn-Phong, per-pixel maps for ka, kd (the G-buffer
albedo), ks, shininess and emissive; float32 on the CPU. Measured:

1. forward, and forward plus the gradient with respect to every light and material parameter
   (maps included) of a weighted sum of the image, for the three implementations (the NumPy
   one has no gradient); the three images and the two sets of gradients must agree, or the
   script fails; the memory-traffic floor (bytes each pixel must move / measured copy
   bandwidth). ``dl.shade`` is jitted with ``dl.compiler_options()``, as the README says to;
   the naive jit is measured as a user writes it (default options) and, in a row of its own,
   with the same options, so that what the options alone buy shows;
2. compile time, forward and forward + gradient time against the number of lights (1, 4, 16,
   64);
3. the cost of each effect: diffuse only, + Blinn-Phong, + attenuation, + spot cone, + fog;
   and of shadows: the workload with a given per-light visibility (issue 19), timed in
   alternation with the workload without it;
4. peak RSS of forward plus backward at 1920 x 1080 with 16 lights (each in a subprocess, so
   peaks do not mix);
5. the same ``dl.shade`` timings with glibc's allocator told to keep freed memory (see the
   notes in the markdown output: fresh pages for every large buffer cost a page fault per
   4 KiB).

Every time is the median of several repeats after a warm-up call, with ``block_until_ready``;
compile time is measured apart (``jit(...).lower(...).compile()``). Results go to
``benchmarks/results/shading.json`` and ``shading.md`` (or ``--out DIR``), with the date, the
machine (cores, CPU model), the load average and the versions.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import _baselines  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import difflight as dl  # noqa: E402

EFFECTS = ("diffuse", "+specular", "+attenuation", "+spot", "+fog")
WORKLOAD = "+attenuation"  # the workload: Blinn-Phong + attenuation, point lights
MALLOC_ENV = {"MALLOC_MMAP_THRESHOLD_": str(2**30), "MALLOC_TRIM_THRESHOLD_": str(2**33)}


# --------------------------------------------------------------------------------------------
# workload
# --------------------------------------------------------------------------------------------


def make_inputs(height: int, width: int, n_lights: int, seed: int = 0) -> dict[str, np.ndarray]:
    """The workload as float32 NumPy arrays (see ``_baselines`` for the names and shapes).

    A pinhole camera at the origin looks down -z at a unit sphere at z = -4 in front of a wall
    at z = -8; the lights sit in front of both, so no light is behind any surface point.
    """
    rng = np.random.default_rng(seed)
    t = np.tan(np.deg2rad(40.0) / 2)
    xs = (2 * (np.arange(width) + 0.5) / width - 1) * t * width / height
    ys = (1 - 2 * (np.arange(height) + 0.5) / height) * t
    rays = np.stack(np.broadcast_arrays(xs[None, :], ys[:, None], -np.ones((1, 1))), axis=-1)
    rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
    center = np.array([0.0, 0.0, -4.0])
    b = rays @ center
    disc = b**2 - (center @ center - 1.0)
    t_sphere = np.where(disc > 0, b - np.sqrt(np.maximum(disc, 0)), np.inf)
    t_wall = -8.0 / rays[..., 2]
    hit_sphere = t_sphere < t_wall
    dist = np.where(hit_sphere, t_sphere, t_wall)[..., None]
    position = rays * dist
    normal = np.where(hit_sphere[..., None], position - center, [0.0, 0.0, 1.0])
    normal = normal * rng.uniform(0.5, 2.0, normal.shape[:-1] + (1,))  # not unit: shade normalises

    def field(lo, hi, c):
        return rng.uniform(lo, hi, (height, width, c))

    lights = rng.uniform([-3, -2, -2.5], [3, 3, 0.5], (n_lights, 3))
    out = {
        "normal": normal, "position": position, "albedo": field(0.1, 0.9, 3),
        "ka": field(0.05, 0.4, 3), "ks": field(0.1, 0.8, 3), "shininess": field(4.0, 64.0, 1),
        "emissive": field(0.0, 0.05, 3),
        "light_position": lights, "ambient": rng.uniform(0.0, 0.1, (n_lights, 3)),
        "diffuse": rng.uniform(0.3, 1.0, (n_lights, 3)),
        "specular": rng.uniform(0.3, 1.0, (n_lights, 3)),
        "attenuation": np.tile([1.0, 0.05, 0.02], (n_lights, 1)),
        "global_ambient": np.array([0.05, 0.05, 0.06]), "eye": np.zeros(3),
    }
    return {k: np.asarray(v, np.float32) for k, v in out.items()}


def dl_objects(x: dict, effects: str = WORKLOAD):
    """``(scene, gbuffer)`` for the cumulative effect level ``effects`` (one of ``EFFECTS``)."""
    level = EFFECTS.index(effects)
    a = {k: jnp.asarray(v) for k, v in x.items()}
    colours = dict(ambient=a["ambient"], diffuse=a["diffuse"],
                   specular=a["specular"] if level >= 1 else 0.0)
    att = a["attenuation"] if level >= 2 else None
    if level >= 3:
        axis = jnp.asarray([0.0, 0.0, -4.0]) - a["light_position"]
        light = dl.SpotLight(a["light_position"], axis, inner_angle=0.35, outer_angle=0.9,
                             falloff=1.5, attenuation=att, **colours)
    else:
        light = dl.PointLight(a["light_position"], attenuation=att, **colours)
    fog = dl.LinearFog(color=(0.6, 0.65, 0.7), near=4.0, far=12.0) if level >= 4 else None
    material = dl.Material(ka=a["ka"], kd=None, ks=a["ks"], shininess=a["shininess"],
                           emissive=a["emissive"])
    scene = dl.Scene([light], material, a["global_ambient"], fog=fog,
                     specular="blinn" if level >= 1 else None)
    gbuffer = dl.GBuffer(a["normal"], a["position"], albedo=a["albedo"])
    return scene, gbuffer


# --------------------------------------------------------------------------------------------
# the timed functions: forward, and value + gradient of a weighted sum of the image
# --------------------------------------------------------------------------------------------


def dl_functions():
    def forward(scene, gbuffer):
        return dl.shade(scene, gbuffer)

    def loss(params, geometry, weight):
        scene, albedo = params
        normal, position = geometry
        return jnp.sum(weight * dl.shade(scene, dl.GBuffer(normal, position, albedo=albedo)))

    # As the README tells users to jit code that calls dl.shade: with difflight's compile
    # options (512-bit vectors on CPU; dl.shade applies them itself when called eagerly).
    opts = dl.compiler_options()
    return (jax.jit(forward, compiler_options=opts),
            jax.jit(jax.value_and_grad(loss), compiler_options=opts))


def dl_args(x, weight, effects=WORKLOAD):
    scene, gbuffer = dl_objects(x, effects)
    return (scene, gbuffer), ((scene, gbuffer.albedo), (gbuffer.normal, gbuffer.position), weight)


DIFF_KEYS = ("albedo", "ka", "ks", "shininess", "emissive", "light_position", "ambient",
             "diffuse", "specular", "attenuation", "global_ambient")


def dl_visibility_functions():
    """``dl_functions`` with a fixed ``visibility`` (one (N, H, W) array) as a last argument."""
    def forward(scene, gbuffer, vis):
        return dl.shade(scene, gbuffer, visibility=(vis,))

    def loss(params, geometry, weight, vis):
        scene, albedo = params
        normal, position = geometry
        gb = dl.GBuffer(normal, position, albedo=albedo)
        return jnp.sum(weight * dl.shade(scene, gb, visibility=(vis,)))

    opts = dl.compiler_options()
    return (jax.jit(forward, compiler_options=opts),
            jax.jit(jax.value_and_grad(loss), compiler_options=opts))


def alternated(calls: dict, reps: int) -> dict:
    """Median times of several calls measured in turn (A, B, A, B, ...): on a shared machine
    the load then falls on all of them alike."""
    for call in calls.values():
        jax.block_until_ready(call())
    times = {k: [] for k in calls}
    for _ in range(reps):
        for k, call in calls.items():
            t = time.perf_counter()
            jax.block_until_ready(call())
            times[k].append(time.perf_counter() - t)
    return {k: summary(v) for k, v in times.items()}


def naive_functions(compiler_options=None):
    """The naive jit as a user writes it (default compile options), or with ``compiler_options``
    (the same as dl.shade's, to show what the options alone are worth)."""
    def loss(params, fixed, weight):
        return jnp.sum(weight * _baselines.broadcast_shade({**params, **fixed}))

    opts = compiler_options or {}
    return (jax.jit(_baselines.broadcast_shade, compiler_options=opts),
            jax.jit(jax.value_and_grad(loss), compiler_options=opts))


def naive_args(x, weight):
    a = {k: jnp.asarray(v) for k, v in x.items()}
    params = {k: a[k] for k in DIFF_KEYS}
    fixed = {k: a[k] for k in ("normal", "position", "eye")}
    return (a,), (params, fixed, weight)


def compiled(fn, args):
    """``(compiled executable, seconds to lower and compile)``."""
    t = time.perf_counter()
    exe = fn.lower(*args).compile()
    return exe, time.perf_counter() - t


def run_times(call, reps: int, warmup: int = 1) -> list[float]:
    for _ in range(warmup):
        jax.block_until_ready(call())
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        jax.block_until_ready(call())
        times.append(time.perf_counter() - t)
    return times


def summary(times: list[float]) -> dict:
    ms = np.asarray(times) * 1e3
    return {"median_ms": float(np.median(ms)), "min_ms": float(ms.min()),
            "max_ms": float(ms.max()), "repeats": len(ms)}


def measure(fn, args, reps):
    exe, seconds = compiled(fn, args)
    return exe, {"compile_s": seconds, **summary(run_times(lambda: exe(*args), reps))}


# --------------------------------------------------------------------------------------------
# agreement
# --------------------------------------------------------------------------------------------


def rel_err(a, b) -> float:
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-30))


def dl_grads_by_name(grads) -> dict[str, np.ndarray]:
    scene, albedo = grads
    light, mat = scene.lights[0], scene.material
    return {"albedo": albedo, "ka": mat.ka, "ks": mat.ks, "shininess": mat.shininess,
            "emissive": mat.emissive, "light_position": light.position,
            "ambient": light.ambient, "diffuse": light.diffuse, "specular": light.specular,
            "attenuation": light.attenuation, "global_ambient": scene.global_ambient}


def agreement(images: dict, dl_grad, naive_grad, tol_image=1e-4, tol_grad=1e-3) -> dict:
    ref = np.asarray(images["numpy"], np.float64)
    scale = float(np.abs(ref).max())
    out = {"image_max_abs_diff_over_max": {
        k: float(np.abs(np.asarray(v, np.float64) - ref).max() / scale)
        for k, v in images.items() if k != "numpy"}}
    if dl_grad is not None:
        named = dl_grads_by_name(dl_grad)
        out["gradient_rel_err_dl_vs_naive"] = {k: rel_err(named[k], naive_grad[k])
                                               for k in DIFF_KEYS}
    bad = [f"image {k}: {v:.2e}" for k, v in out["image_max_abs_diff_over_max"].items()
           if not v <= tol_image]
    bad += [f"gradient {k}: {v:.2e}" for k, v in out.get("gradient_rel_err_dl_vs_naive",
                                                          {}).items() if not v <= tol_grad]
    out["tolerances"] = {"image": tol_image, "gradient": tol_grad}
    out["agree"] = not bad
    out["disagreements"] = bad
    return out


# --------------------------------------------------------------------------------------------
# memory floor, machine
# --------------------------------------------------------------------------------------------


def copy_bandwidth(nbytes: int, reps: int) -> float:
    """Bytes per second moved (read + written) by ``np.copyto`` into a warm buffer (best of)."""
    src = np.ones(nbytes // 4, np.float32)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    best = min(run_times(lambda: np.copyto(dst, src), reps, warmup=0))
    return 2 * nbytes / best


def floor(pixels: int, bandwidth: float) -> dict:
    """What every pixel must move at least (float32): read normal, position, albedo, ka, ks,
    emissive (3 each) and shininess (1), write the image (3): 88 B forward. The backward reads
    the inputs and the image cotangent again and writes the five map gradients (13 floats):
    88 + 88 + 52 = 228 B for forward plus gradient."""
    fwd, fwd_bwd = 88, 228
    return {"bytes_per_pixel_forward": fwd, "bytes_per_pixel_forward_backward": fwd_bwd,
            "copy_bandwidth_GBps": bandwidth / 1e9,
            "forward_ms": fwd * pixels / bandwidth * 1e3,
            "forward_backward_ms": fwd_bwd * pixels / bandwidth * 1e3}


def machine() -> dict:
    model = platform.processor()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import equinox

    return {"cpu_model": model, "cores": os.cpu_count(), "platform": platform.platform(),
            "python": platform.python_version(), "jax": jax.__version__,
            "jaxlib": jax.lib.__version__ if hasattr(jax.lib, "__version__") else None,
            "numpy": np.__version__, "equinox": equinox.__version__,
            "difflight": dl.__version__, "device": str(jax.devices()[0]),
            "load_average_start": list(os.getloadavg())}


# --------------------------------------------------------------------------------------------
# subprocess modes: peak RSS, and timings with another allocator setting
# --------------------------------------------------------------------------------------------


def rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def child_rss(impl: str, height: int, width: int, n_lights: int) -> dict:
    """In a child process: peak RSS of one forward + backward (compile included)."""
    x = make_inputs(height, width, n_lights)
    weight = jnp.asarray(np.random.default_rng(1).uniform(0, 1, (height, width, 3)), jnp.float32)
    if impl == "dl":
        _, fb = dl_functions()
        _, args = dl_args(x, weight)
    else:
        _, fb = naive_functions()
        _, args = naive_args(x, weight)
    before = rss_mb()
    exe, _ = compiled(fb, args)
    jax.block_until_ready(exe(*args))
    mem = exe.memory_analysis()
    return {"impl": impl, "height": height, "width": width, "lights": n_lights,
            "rss_before_mb": before, "peak_rss_mb": rss_mb(),
            "xla_temp_mb": mem.temp_size_in_bytes / 2**20}


def child_times(height: int, width: int, n_lights: int, reps: int) -> dict:
    x = make_inputs(height, width, n_lights)
    weight = jnp.asarray(np.random.default_rng(1).uniform(0, 1, (height, width, 3)), jnp.float32)
    fwd, fb = dl_functions()
    f_args, fb_args = dl_args(x, weight)
    return {"forward": measure(fwd, f_args, reps)[1],
            "forward_backward": measure(fb, fb_args, max(3, reps // 2))[1]}


def child_sweep(height: int, width: int, n_lights: int, reps: int) -> dict:
    """In a child process (a fresh heap, like a user's): compile times, forward time and
    forward + gradient time for ``n_lights`` lights."""
    sweep_weight = jnp.ones((height, width, 3), jnp.float32)
    xn = make_inputs(height, width, n_lights, seed=2)
    f_args, fb_args = dl_args(xn, sweep_weight)
    df, dfb = dl_functions()
    exe, c_fwd = compiled(df, f_args)
    fwd_run = summary(run_times(lambda: exe(*f_args), reps))
    fb_exe, c_fb = compiled(dfb, fb_args)
    fb_run = summary(run_times(lambda: fb_exe(*fb_args), max(3, reps // 2)))
    nf, _ = naive_functions()
    _, c_naive = compiled(nf, naive_args(xn, sweep_weight)[0])
    return {"lights": n_lights, "height": height, "width": width,
            "dl_compile_forward_s": c_fwd, "dl_compile_forward_backward_s": c_fb,
            "naive_compile_forward_s": c_naive, "dl_forward": fwd_run,
            "dl_forward_backward": fb_run}


def run_child(args: list[str], env_extra: dict | None = None, timeout: float = 300) -> dict:
    env = dict(os.environ, **(env_extra or {}))
    proc = subprocess.run([sys.executable, str(Path(__file__).resolve()), *args],
                          capture_output=True, text=True, env=env, timeout=timeout)
    if proc.returncode != 0:
        return {"error": proc.stderr.strip().splitlines()[-1:] or [f"exit {proc.returncode}"]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


# --------------------------------------------------------------------------------------------
# the run
# --------------------------------------------------------------------------------------------


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--quick", action="store_true", help="tiny sizes, a few seconds")
    p.add_argument("--out", type=Path, default=HERE / "results", help="output directory")
    p.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    a = p.parse_args(argv)
    if a.child:
        kind, *rest = a.child
        if kind == "rss":
            result = child_rss(rest[0], *map(int, rest[1:4]))
        elif kind == "sweep":
            result = child_sweep(*map(int, rest[:4]))
        else:
            result = child_times(*map(int, rest[:4]))
        print(json.dumps(result))
        return 0

    if a.quick:
        size, n_lights, reps, light_counts, sweep_size = (48, 64), 4, 3, (1, 2), (16, 16)
        rss_size, rss_lights = (32, 48), 2
    else:
        size, n_lights, reps, light_counts = (1024, 1024), 4, 9, (1, 4, 16, 64)
        sweep_size = (512, 512)  # not the main size: no compiled executable is reused
        rss_size, rss_lights = (1080, 1920), 16
    height, width = size
    info = machine()
    print(f"{info['cpu_model']}, {info['cores']} cores, jax {info['jax']}, "
          f"load average {info['load_average_start'][0]:.1f}", flush=True)
    x = make_inputs(height, width, n_lights)
    weight = jnp.asarray(np.random.default_rng(1).uniform(0, 1, (height, width, 3)), jnp.float32)
    results: dict = {"date": datetime.datetime.now().isoformat(timespec="seconds"),
                     "machine": info, "quick": a.quick,
                     "workload": {"height": height, "width": width, "lights": n_lights,
                                  "light_type": "point", "specular": "blinn",
                                  "attenuation": True, "maps": ["ka", "kd (albedo)", "ks",
                                                                "shininess", "emissive"],
                                  "dtype": "float32"}}

    # 1. the three implementations -----------------------------------------------------------
    impl = {}
    np_times = run_times(lambda: _baselines.numpy_shade(x), max(3, reps // 3))
    impl["numpy"] = {"forward": summary(np_times)}
    images = {"numpy": _baselines.numpy_shade(x)}
    nf, nfb = naive_functions()
    n_fargs, n_fbargs = naive_args(x, weight)
    exe, impl_fwd = measure(nf, n_fargs, reps)
    images["naive_jit"] = exe(*n_fargs)
    exe_fb, impl_fb = measure(nfb, n_fbargs, max(3, reps // 2))
    naive_grad = exe_fb(*n_fbargs)[1]
    impl["naive_jit"] = {"forward": impl_fwd, "forward_backward": impl_fb}
    if dl.compiler_options():
        nf, nfb = naive_functions(dl.compiler_options())
        exe, impl_fwd = measure(nf, n_fargs, reps)
        images["naive_jit_tuned"] = exe(*n_fargs)
        impl_fb = measure(nfb, n_fbargs, max(3, reps // 2))[1]
        impl["naive_jit_tuned"] = {"forward": impl_fwd, "forward_backward": impl_fb,
                                   "compiler_options": dl.compiler_options()}
    df, dfb = dl_functions()
    d_fargs, d_fbargs = dl_args(x, weight)
    exe, impl_fwd = measure(df, d_fargs, reps)
    images["dl.shade"] = exe(*d_fargs)
    exe_fb, impl_fb = measure(dfb, d_fbargs, max(3, reps // 2))
    dl_grad = exe_fb(*d_fbargs)[1]
    impl["dl.shade"] = {"forward": impl_fwd, "forward_backward": impl_fb}
    results["implementations"] = impl
    results["agreement"] = agreement(images, dl_grad, naive_grad)
    results["floor"] = floor(height * width, copy_bandwidth(64 * 2**20 if not a.quick
                                                            else 2**20, reps))
    ours = impl["dl.shade"]
    results["ratios"] = {
        "numpy_over_dl_forward": impl["numpy"]["forward"]["median_ms"]
        / ours["forward"]["median_ms"],
        "naive_over_dl_forward": impl["naive_jit"]["forward"]["median_ms"]
        / ours["forward"]["median_ms"],
        "naive_over_dl_forward_backward": impl["naive_jit"]["forward_backward"]["median_ms"]
        / ours["forward_backward"]["median_ms"],
        "dl_over_floor_forward": ours["forward"]["median_ms"]
        / results["floor"]["forward_ms"],
        "dl_over_floor_forward_backward": ours["forward_backward"]["median_ms"]
        / results["floor"]["forward_backward_ms"],
    }
    print(json.dumps({"implementations": impl, "ratios": results["ratios"]}, indent=1),
          flush=True)

    # 2. compile time against the number of lights (each count in a fresh child process) -----
    sweep = []
    for n in light_counts:
        entry = run_child(["--child", "sweep", str(sweep_size[0]), str(sweep_size[1]), str(n),
                           str(max(5, reps))])
        if "error" in entry:
            raise RuntimeError(f"light sweep, {n} lights: {entry['error']}")
        sweep.append(entry)
        print(f"lights {n}: compile fwd {entry['dl_compile_forward_s']:.2f} s, fwd+bwd "
              f"{entry['dl_compile_forward_backward_s']:.2f} s, "
              f"forward {entry['dl_forward']['median_ms']:.1f} ms, forward + gradient "
              f"{entry['dl_forward_backward']['median_ms']:.1f} ms", flush=True)
    results["compile_vs_lights"] = sweep

    # 3. the cost of each effect --------------------------------------------------------------
    effects = []
    for level in EFFECTS:
        f_args, fb_args = dl_args(x, weight, level)
        df, dfb = dl_functions()
        _, t_f = measure(df, f_args, reps)
        entry = {"effects": level, "forward": t_f}
        if not a.quick or level == WORKLOAD:  # --quick: one gradient compile, not five
            entry["forward_backward"] = measure(dfb, fb_args, max(3, reps // 3))[1]
        effects.append(entry)
        print(f"{level:>13}: forward {t_f['median_ms']:.1f} ms, fwd+bwd "
              f"{entry.get('forward_backward', {}).get('median_ms', float('nan')):.1f} ms",
              flush=True)
    results["effects"] = effects

    # 3b. shadows: the same workload with a given visibility, alternated with it without ----
    # One (N, H, W) array in three dtypes: bool (dl.visibility's hard shadows, 1 byte per light
    # and sample), float16 and float32 (soft shadows, 2 and 4 bytes): the pass is bound by
    # memory traffic, so each byte it reads more shows.
    soft = np.random.default_rng(2).uniform(size=(n_lights, height, width))
    vis = {"bool": jnp.asarray(soft > 0.3), "float16": jnp.asarray(soft, jnp.float16),
           "float32": jnp.asarray(soft, jnp.float32)}
    f_args, fb_args = dl_args(x, weight)
    df, dfb = dl_functions()
    vf, vfb = dl_visibility_functions()
    fwd = {"none": compiled(df, f_args)[0]}
    fwb = {"none": compiled(dfb, fb_args)[0]}
    for k, v in vis.items():
        fwd[k] = compiled(vf, f_args + (v,))[0]
        fwb[k] = compiled(vfb, fb_args + (v,))[0]
    shadow = {"forward": alternated(
        {k: (lambda e=e, k=k: e(*f_args, *((vis[k],) if k in vis else ())))
         for k, e in fwd.items()}, reps)}
    shadow["forward_backward"] = alternated(
        {k: (lambda e=e, k=k: e(*fb_args, *((vis[k],) if k in vis else ())))
         for k, e in fwb.items()}, max(3, reps // 2))
    shadow["ratios"] = {kind: {k: shadow[kind][k]["median_ms"] / shadow[kind]["none"]["median_ms"]
                               for k in vis} for kind in ("forward", "forward_backward")}
    results["visibility"] = shadow
    print("visibility (ratio to none): " + "; ".join(
        f"{kind}: " + ", ".join(f"{k} x{r:.2f}" for k, r in rs.items())
        for kind, rs in shadow["ratios"].items()), flush=True)

    # 4. peak RSS, each in its own process -----------------------------------------------------
    rss = {}
    for which in ("dl",) if a.quick else ("dl", "naive"):
        rss[which] = run_child(["--child", "rss", which, str(rss_size[0]), str(rss_size[1]),
                                str(rss_lights)], timeout=600)
        print(f"peak RSS {which}: {rss[which]}", flush=True)
    results["peak_rss"] = rss

    # 5. the allocator setting ---------------------------------------------------------------
    if not a.quick:
        results["malloc_tuned"] = {"env": MALLOC_ENV, "dl.shade": run_child(
            ["--child", "times", str(height), str(width), str(n_lights), str(reps)],
            MALLOC_ENV)}
        print(f"with {MALLOC_ENV}: {results['malloc_tuned']['dl.shade']}", flush=True)

    results["machine"]["load_average_end"] = list(os.getloadavg())
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "shading.json").write_text(json.dumps(results, indent=1) + "\n")
    (a.out / "shading.md").write_text(markdown(results))
    print(markdown(results))
    if not results["agreement"]["agree"]:
        print("DISAGREEMENT: " + "; ".join(results["agreement"]["disagreements"]),
              file=sys.stderr)
        return 1
    return 0


def markdown(r: dict) -> str:
    m, w, impl = r["machine"], r["workload"], r["implementations"]
    fl, ours = r["floor"], impl["dl.shade"]

    def cell(entry, key):
        return f"{entry[key]['median_ms']:.1f}" if key in entry else "-"

    def ratio(entry, key):
        if key not in entry:
            return "-"
        return f"{entry[key]['median_ms'] / ours[key]['median_ms']:.1f}x"

    lines = [
        f"Shading throughput, {w['height']} x {w['width']}, {w['lights']} point lights, "
        "Blinn-Phong, attenuation, per-pixel ka/kd/ks/shininess/emissive maps, float32 "
        f"({r['date']}; {m['cpu_model']}, {m['cores']} cores, shared with other jobs: load "
        f"average {m['load_average_start'][0]:.1f} at the start; jax {m['jax']}, numpy "
        f"{m['numpy']}). Medians of repeated runs after a warm-up; compile time apart.",
        "",
        "| implementation | forward (ms) | forward + gradient (ms) | compile fwd / fwd+grad (s) "
        "| dl.shade is faster by (fwd / fwd+grad) |",
        "|---|---|---|---|---|",
    ]
    names = {"numpy": "plain NumPy", "naive_jit": "naive broadcast `jax.jit`",
             "naive_jit_tuned": "naive broadcast `jax.jit`, `dl.compiler_options()`",
             "dl.shade": "`dl.shade` (jit with `dl.compiler_options()`)"}
    for key, entry in impl.items():
        comp = " / ".join(f"{entry[k]['compile_s']:.1f}" for k in ("forward", "forward_backward")
                          if k in entry and "compile_s" in entry[k]) or "-"
        speed = "-" if key == "dl.shade" else \
            f"{ratio(entry, 'forward')} / {ratio(entry, 'forward_backward')}"
        lines.append(f"| {names[key]} | {cell(entry, 'forward')} | "
                     f"{cell(entry, 'forward_backward')} | {comp} | {speed} |")
    lines.append(f"| memory-traffic floor ({fl['bytes_per_pixel_forward']} / "
                 f"{fl['bytes_per_pixel_forward_backward']} B per pixel at "
                 f"{fl['copy_bandwidth_GBps']:.0f} GB/s) | {fl['forward_ms']:.1f} | "
                 f"{fl['forward_backward_ms']:.1f} | - | dl.shade is "
                 f"{r['ratios']['dl_over_floor_forward']:.0f}x / "
                 f"{r['ratios']['dl_over_floor_forward_backward']:.0f}x the floor |")
    ag = r["agreement"]
    worst_img = max(ag["image_max_abs_diff_over_max"].values())
    worst_grad = max(ag.get("gradient_rel_err_dl_vs_naive", {"-": 0.0}).values())
    lines += ["", f"Agreement: images within {worst_img:.1e} of the NumPy image (max abs "
              f"difference / max value); gradients of dl.shade within {worst_grad:.1e} "
              "(relative 2-norm) of the naive jit's, for all 11 parameter groups.", ""]
    mt = r.get("malloc_tuned", {}).get("dl.shade", {})
    if "forward" in mt:
        lines += [f"With `MALLOC_MMAP_THRESHOLD_={MALLOC_ENV['MALLOC_MMAP_THRESHOLD_']} "
                  f"MALLOC_TRIM_THRESHOLD_={MALLOC_ENV['MALLOC_TRIM_THRESHOLD_']}` in the "
                  f"environment, dl.shade takes {mt['forward']['median_ms']:.1f} ms forward "
                  f"and {mt['forward_backward']['median_ms']:.1f} ms forward + gradient "
                  "(glibc then reuses freed memory instead of returning it to the kernel, so "
                  "XLA's fresh output and temporary buffers stop costing a page fault per "
                  "4 KiB).", ""]
    sw = r["compile_vs_lights"][0]
    lines += [f"Compile time against the number of lights ({sw['height']} x {sw['width']}, "
              "each count in a fresh process; the light loop is traced once):", "",
              "| lights | dl.shade compile fwd (s) | dl.shade compile fwd+grad (s) "
              "| naive jit compile fwd (s) | dl.shade forward (ms) "
              "| dl.shade forward + gradient (ms) |", "|---|---|---|---|---|---|"]
    for s in r["compile_vs_lights"]:
        lines.append(f"| {s['lights']} | {s['dl_compile_forward_s']:.2f} | "
                     f"{s['dl_compile_forward_backward_s']:.2f} | "
                     f"{s['naive_compile_forward_s']:.2f} | {s['dl_forward']['median_ms']:.1f} | "
                     f"{s['dl_forward_backward']['median_ms']:.1f} |")
    lines += ["", "The cost of each effect (cumulative; \"+spot\" turns the point lights into "
              "spot lights):", "", "| effects | forward (ms) | forward + gradient (ms) |",
              "|---|---|---|"]
    for e in r["effects"]:
        lines.append(f"| {e['effects']} | {e['forward']['median_ms']:.1f} | "
                     f"{cell(e, 'forward_backward')} |")
    if "visibility" in r:
        v = r["visibility"]
        kinds = list(v["ratios"]["forward"])
        lines += ["", "Shadows: the workload with a given visibility (`visibility=`, one (N, H, W) "
                  "array of the dtype named), timed in alternation with the same workload "
                  "without it (ms; the ratio to *none* in brackets):", "",
                  "| | none | " + " | ".join(kinds) + " |", "|---" * (len(kinds) + 2) + "|"]
        for kind, label in (("forward", "forward"), ("forward_backward", "forward + gradient")):
            lines.append(f"| {label} | {v[kind]['none']['median_ms']:.1f} | " + " | ".join(
                f"{v[kind][k]['median_ms']:.1f} ({v['ratios'][kind][k]:.2f}x)" for k in kinds)
                + " |")
    lines += ["", "Peak RSS of one forward + backward (compile included), each in a fresh "
              "process:", "", "| implementation | size | lights | peak RSS (MB) | RSS before "
              "(MB) | XLA temp (MB) |", "|---|---|---|---|---|---|"]
    for key, v in r["peak_rss"].items():
        if "error" in v:
            lines.append(f"| {key} | - | - | failed: {v['error']} | - | - |")
        else:
            lines.append(f"| {key} | {v['width']} x {v['height']} | {v['lights']} | "
                         f"{v['peak_rss_mb']:.0f} | {v['rss_before_mb']:.0f} | "
                         f"{v['xla_temp_mb']:.0f} |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
