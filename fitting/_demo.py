"""``difflight demo``: render the built-in scene, perturb it, fit it back, write what happened.

The scene is :func:`difflight.scenes.demo_scene` (a point, a directional and a spot light on a
Blinn-Phong material) over :func:`difflight.scenes.sphere_on_plane`. Eleven of its fields (23
scalars) are perturbed, every component by 20 to 30 % up or down, and recovered with
Levenberg-Marquardt in float32 from the rendered target:

    material.ka, material.kd, material.ks, material.shininess,
    lights[0].position (point), lights[1].direction (directional),
    lights[2].position, .direction, .inner_angle, .outer_angle, .falloff (spot)

The light intensities stay fixed: with ``kd`` and ``ks`` free they could only be recovered up to
their products (the fit would say so, see ``fitting.fit``'s identifiability warnings).

Outputs in the folder: ``figure.png`` (target, initial and fitted images side by side with the
residual and its colour bar, labelled), the raw images ``target.png``, ``initial.png``,
``fitted.png`` (sRGB, one pixel per pixel), ``convergence.png`` (loss against step and against
seconds) and ``report.json``; a table of true, initial and recovered values is printed.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.tree_util as jtu
import numpy as np

import difflight as dl
from difflight import io
from difflight._cache import compiling_line

from . import report as _report
from ._solve import fit

__all__ = ["run_demo", "demo_problem", "DEMO_FREE", "OUTPUTS", "FIGURE_TITLES", "figure"]

OUTPUTS = ("figure.png", "target.png", "initial.png", "fitted.png", "convergence.png",
           "report.json")
FIGURE_TITLES = ("target", "initial (20-30 % off)", "fitted", "residual: fitted - target")


def DEMO_FREE(s):  # noqa: N802 - a constant-like selector
    """The demo's free fields (see the module docstring)."""
    spot = s.lights[2]
    return (s.material.ka, s.material.kd, s.material.ks, s.material.shininess,
            s.lights[0].position, s.lights[1].direction,
            spot.position, spot.direction, spot.inner_angle, spot.outer_angle, spot.falloff)


def _cast(tree, dtype):
    return jtu.tree_map(
        lambda x: x.astype(dtype) if hasattr(x, "dtype") and jnp.issubdtype(x.dtype, jnp.floating)
        else x, tree)


def _perturb(values, rng, low=0.2, high=0.3):
    """Every component times ``1 +- U(low, high)``, the sign drawn per component."""
    out = []
    for v in values:
        v = np.asarray(v, np.float64)
        factor = 1 + rng.choice([-1.0, 1.0], v.shape) * rng.uniform(low, high, v.shape)
        out.append(v * factor)
    return out


def demo_problem(size: int = 96, seed: int = 0, dtype=jnp.float32):
    """``(truth, start, gbuffer, free)`` of the demo at image height ``size`` (width 4/3 of it).

    The start perturbs every component of the free fields by 20-30 % (redrawn until the spot
    cone stays ordered, ``inner < outer < pi/2``).
    """
    if not isinstance(size, int) or size < 8:
        raise ValueError(f"size: expected an integer >= 8, got {size!r}")
    truth = _cast(dl.scenes.demo_scene(), dtype)
    gbuffer = _cast(dl.scenes.sphere_on_plane(size, size * 4 // 3), dtype)
    rng = np.random.default_rng(seed)
    values = DEMO_FREE(truth)
    for _ in range(100):
        new = _perturb(values, rng)
        inner, outer = new[8], new[9]
        if np.all((0 < inner) & (inner < outer) & (outer < math.pi / 2)):
            break
    else:  # pragma: no cover - a 20-30 % perturbation of (0.35, 0.6) is ordered most draws
        raise RuntimeError("could not draw an ordered spot cone")
    # device_put of host arrays cast by NumPy: the same values as jnp.asarray(x, dtype), without
    # compiling a conversion program per shape.
    start = eqx.tree_at(DEMO_FREE, truth, tuple(jax.device_put(np.asarray(x, jnp.dtype(dtype)))
                                               for x in new))
    return truth, start, gbuffer, DEMO_FREE


def _pyplot():
    """matplotlib's pyplot on the file-only Agg backend (imported only when a plot is made)."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path, *, overwrite: bool, dpi: int = 110) -> None:
    with io.atomic_write(path, overwrite=overwrite) as tmp:
        fig.savefig(tmp, format="png", dpi=dpi)
    _pyplot().close(fig)


def figure(images, mask):
    """One labelled figure: target, initial, fitted (sRGB) and the residual with a colour bar.

    ``images`` are the three linear (H, W, 3) images. The residual is the RGB mean of
    ``fitted - target`` in linear radiance inside ``mask`` (grey outside), on a symmetric
    scale set by its largest value. Returns the matplotlib figure (Agg backend).
    """
    plt = _pyplot()
    target, initial, fitted = (np.asarray(x, np.float64) for x in images)
    residual = np.where(np.asarray(mask), (fitted - target).mean(-1), np.nan)
    lim = float(np.nanmax(np.abs(residual))) if np.any(np.isfinite(residual)) else 0.0
    lim = lim if lim > 0 else 1e-12
    h, w = target.shape[:2]
    fig, axes = plt.subplots(1, 4, figsize=(13, 2.7 * h / w + 1.0), constrained_layout=True)
    for ax, img, title in zip(axes, (target, initial, fitted), FIGURE_TITLES, strict=False):
        ax.imshow(io.srgb_encode(np.clip(img, 0.0, 1.0)), interpolation="nearest")
        ax.set_title(title)
    cmap = plt.get_cmap("RdBu_r").with_extremes(bad="0.8")
    im = axes[3].imshow(residual, cmap=cmap, vmin=-lim, vmax=lim, interpolation="nearest")
    axes[3].set_title(FIGURE_TITLES[3])
    fig.colorbar(im, ax=axes[3], label="linear radiance (RGB mean)")
    for ax in axes:
        ax.set_xlabel("x [pixels]")
    axes[0].set_ylabel("y [pixels]")
    return fig


def _plot(path: Path, history, *, overwrite: bool) -> None:
    plt = _pyplot()
    loss = np.maximum(history.loss, np.finfo(np.float64).tiny)
    steps = np.arange(1, loss.size + 1)
    fig, (a, b) = plt.subplots(1, 2, figsize=(9, 3.4), constrained_layout=True)
    a.semilogy(steps, loss, "o-", ms=3)
    a.set_xlabel("solver step")
    a.set_ylabel("loss  0.5 * sum r^2")
    a.set_title("Levenberg-Marquardt: loss per step")
    b.semilogy(history.time, loss, "o-", ms=3, color="C1")
    b.set_xlabel("wall time [s] (compile excluded)")
    b.set_ylabel("loss  0.5 * sum r^2")
    b.set_title("loss against time")
    for ax in (a, b):
        ax.grid(True, which="both", alpha=0.3)
    _save(fig, path, overwrite=overwrite)


def run_demo(output="difflight-demo", size: int = 96, seed: int = 0,
             overwrite: bool = False) -> int:
    """Run the demo into the folder ``output``; returns 0 if the fit converged, else 1."""
    out = Path(output)
    existing = [out / name for name in OUTPUTS if (out / name).exists()]
    if existing and not overwrite:
        raise FileExistsError(
            f"{existing[0]}: exists; pass --overwrite to replace the demo's outputs in {out}")
    t_start = time.perf_counter()
    truth, start, gbuffer, free = demo_problem(size, seed)
    h, w = gbuffer.shape
    print(f"difflight demo: {w}x{h} sphere on a plane, point + directional + spot light, "
          f"Blinn-Phong; fitting {len(DEMO_FREE(truth))} fields from 20-30 % off (float32, "
          "Levenberg-Marquardt)")
    print(compiling_line(), flush=True)
    # The built-in G-buffer is finite, so nonfinite="mask" changes no value; unlike the
    # default it compiles without a host callback, which JAX's persistent cache can store.
    target = dl.shade(truth, gbuffer, nonfinite="mask")
    initial_image = dl.shade(start, gbuffer, nonfinite="mask")
    # "auto": one forward pass for the Jacobian at this size, so one pass to trace per process.
    result = fit(start, (gbuffer, target), free, solver="lm", progress=True, jacobian="auto")
    fitted_image = dl.shade(result.scene, gbuffer, nonfinite="mask")
    out.mkdir(parents=True, exist_ok=True)
    images = (target, initial_image, fitted_image)
    for name, image in zip(("target.png", "initial.png", "fitted.png"), images, strict=True):
        io.write_png(out / name, np.asarray(image), overwrite=overwrite)
    _save(figure(images, gbuffer.mask), out / "figure.png", overwrite=overwrite)
    _plot(out / "convergence.png", result.history, overwrite=overwrite)
    data = result.to_json(truth)
    data["demo"] = {"width": w, "height": h, "seed": seed, "dtype": "float32",
                    "image_max_abs_error": float(np.max(np.abs(  # on the host, same value
                        np.asarray(fitted_image) - np.asarray(target)))),
                    "total_seconds": time.perf_counter() - t_start}
    with io.atomic_write(out / "report.json", overwrite=overwrite) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")
    print()
    print(_report.table(result, truth))
    print(f"\nwrote {', '.join(OUTPUTS)} to {out}/ in {time.perf_counter() - t_start:.1f} s")
    return 0 if result.success else 1
