"""The ``difflight`` command: ``render`` (forward shading), ``demo`` and ``fit`` (recovery).

The command line is the application layer above both packages: ``render`` uses only
``difflight``; ``demo`` and ``fit`` import ``fitting`` when (and only when) they run.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

__all__ = ["main", "build_parser"]


def _add_render(sub) -> None:
    p = sub.add_parser(
        "render",
        help="shade a built-in scene or a G-buffer file and write an sRGB PNG",
        description="Shade the built-in sphere-on-a-plane scene (one point, one directional and "
        "one spot light) or a G-buffer .npz file, and write an 8-bit sRGB PNG.",
    )
    p.add_argument("--gbuffer", type=Path, default=None,
                   help="G-buffer: .npz (arrays normal, position (H, W, 3), optional albedo, "
                   "mask), "
                   "a Blender-style multilayer .exr, or a folder (normal.exr, position.exr, "
                   "albedo.png, mask.png); view space, eye at the origin. Default: built-in scene")
    p.add_argument("--scene", type=Path, default=None,
                   help="scene file (.json/.toml); --specular/--fog apply only to the built-in "
                   "scene")
    p.add_argument("--width", type=int, default=256, help="built-in scene width in pixels (256)")
    p.add_argument("--height", type=int, default=192, help="built-in scene height in pixels (192)")
    p.add_argument("--specular", choices=["blinn", "phong", "none"], default="blinn",
                   help="specular model (blinn)")
    p.add_argument("--fog", action="store_true", help="add linear fog to the built-in scene")
    p.add_argument("--output", "-o", type=Path, default=Path("render.png"),
                   help="output image (render.png): .png is 8-bit sRGB; .exr/.tif/.npy float")
    p.add_argument("--float-output", type=Path, default=None,
                   help="also write the linear float32 image (.npy or .tif)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")
    p.set_defaults(func=_render)


def _render(args) -> int:
    import numpy as np

    import difflight as dl
    from difflight import io

    for out in [args.output] + ([args.float_output] if args.float_output else []):
        if out.exists() and not args.overwrite:
            raise FileExistsError(f"{out}: exists; pass --overwrite to replace it")
    if args.width < 1 or args.height < 1:
        raise ValueError(f"--width/--height: must be >= 1, got {args.width}x{args.height}")
    specular = None if args.specular == "none" else args.specular
    if args.scene is not None:
        scene = io.read_scene(args.scene)
    else:
        scene = dl.scenes.demo_scene(specular=specular, fog=args.fog)
    if args.gbuffer is None:
        gbuffer = dl.scenes.sphere_on_plane(args.height, args.width)
    else:
        gbuffer = io.read_gbuffer(args.gbuffer)
        if gbuffer.albedo is not None and args.scene is None:
            scene = _scene_without_kd(scene)  # the built-in scene's kd yields to the albedo
    image = np.asarray(dl.shade(scene, gbuffer))
    if args.output.suffix.lower() == ".png":
        clipped = io.write_png(args.output, image, overwrite=args.overwrite)
        detail = f", {clipped} clipped pixels"
    else:
        io.write_image(args.output, image, overwrite=args.overwrite)
        detail = ""
    print(f"wrote {args.output} ({image.shape[1]}x{image.shape[0]}{detail})")
    if args.float_output:
        io.write_float_image(args.float_output, image, overwrite=args.overwrite)
        print(f"wrote {args.float_output}")
    return 0


def _scene_without_kd(scene):
    import equinox as eqx

    return eqx.tree_at(lambda s: s.material.kd, scene, None, is_leaf=lambda x: x is None)


def _add_fitting_commands(sub) -> None:
    p = sub.add_parser(
        "demo",
        help="render a built-in scene, perturb it, fit it back; write images, a plot and a report",
        description="The main job: render the built-in scene, perturb its parameters, recover "
        "them with Levenberg-Marquardt, and write target/initial/fitted PNGs, a convergence plot "
        "and a JSON report.",
    )
    p.add_argument("--output", "-o", type=Path, default=Path("difflight-demo"),
                   help="output folder (./difflight-demo)")
    p.add_argument("--size", type=int, default=96, help="image height in pixels (96)")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbation (0)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")
    p.set_defaults(func=_demo)

    f = sub.add_parser(
        "fit",
        help="fit a scene file's free parameters to target images",
        description="Fit the parameters listed under `free` in a scene file (JSON/TOML; optional "
        "[constraints] {min, max}) to one or more target images, each with its G-buffer. Writes "
        "the fitted scene file, the fitted image(s) and report.json to the output folder.",
    )
    f.add_argument("scene", type=Path, help="scene file (.json or .toml): the initial guess")
    f.add_argument("--observation", nargs=2, action="append", metavar=("GBUFFER", "TARGET"),
                   type=Path, required=True,
                   help="a G-buffer file (.npz, .exr, or folder) and its target image (sRGB "
                   ".png/.jpg decoded to linear; float .exr/.tif/.npy linear); repeat for "
                   "several views or lighting conditions")
    f.add_argument("--lights", action="append", default=None, metavar="I,J",
                   help="light modules (indices into the scene's lights) on in each "
                   "observation, e.g. 0,2; once per --observation, in order (default: all)")
    f.add_argument("--mask", action="append", type=Path, default=None, metavar="IMAGE",
                   help="mask image per observation (white = fit); the G-buffer's mask and a "
                   "target's alpha apply anyway")
    f.add_argument("--free", action="append", default=None, metavar="PATH",
                   help="parameter to fit, e.g. material.kd or lights[0].position (repeat); "
                   "replaces the file's free list")
    f.add_argument("--solver", choices=["lm", "gn", "dogleg", "bfgs", "adam"], default="lm",
                   help="solver (lm: Levenberg-Marquardt)")
    f.add_argument("--max-steps", type=int, default=256, help="most solver steps (256)")
    f.add_argument("--rtol", type=float, default=None, help="relative tolerance")
    f.add_argument("--atol", type=float, default=None, help="absolute tolerance")
    f.add_argument("--float64", action="store_true", help="solve in float64")
    f.add_argument("--quiet", action="store_true", help="no per-step progress display")
    f.add_argument("--output", "-o", type=Path, default=Path("difflight-fit"),
                   help="output folder (./difflight-fit)")
    f.add_argument("--overwrite", action="store_true", help="replace existing output files")
    f.set_defaults(func=_fit)


def _fit(args) -> int:
    try:
        from fitting._fitcli import run_fit
    except ImportError as err:  # pragma: no cover - fitting is part of the same distribution
        raise ValueError(f"the fitting package is not available ({err})") from err
    return run_fit(args.scene, args.observation, output=args.output, lights=args.lights,
                   masks=args.mask, free=args.free, solver=args.solver,
                   max_steps=args.max_steps, rtol=args.rtol, atol=args.atol,
                   float64=args.float64, progress=not args.quiet, overwrite=args.overwrite)


def _demo(args) -> int:
    try:
        from fitting._demo import run_demo
    except ImportError:  # the fitting issue has not landed the demo yet: render only
        return _demo_render_only(args)
    return run_demo(output=args.output, size=args.size, seed=args.seed, overwrite=args.overwrite)


def _demo_render_only(args) -> int:
    import difflight as dl
    from difflight import io

    args.output.mkdir(parents=True, exist_ok=True)
    h = args.size
    image = dl.shade(dl.scenes.demo_scene(), dl.scenes.sphere_on_plane(h, h * 4 // 3))
    out = args.output / "target.png"
    io.write_png(out, image, overwrite=args.overwrite)
    print(f"wrote {out} (fitting not available yet: render only)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="difflight",
        description="Differentiable real-time lighting: forward shading and parameter fitting.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_render(sub)
    _add_fitting_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, TypeError, OSError) as err:
        print(f"difflight {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
