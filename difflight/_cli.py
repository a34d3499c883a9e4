"""The ``difflight`` command: ``render`` (forward shading), ``demo`` and ``fit`` (recovery).

The command line is the application layer above both packages: ``render`` uses only
``difflight``; ``demo`` and ``fit`` import ``fitting`` when (and only when) they run. NumPy, JAX
and the rest are imported inside the commands, so ``difflight --help`` and bad arguments answer
without loading them.

Meshes: ``render --mesh FILE --camera CAM`` and ``fit SCENE --target IMAGE --mesh FILE
--camera CAM`` (a scene file's ``mesh`` and ``camera`` entries serve as defaults); ``CAM`` is a
``.json``/``.toml`` file holding the scene file's camera table (or a scene file with one), or the
table inline as a JSON object (an argument starting with ``{``).

Exit codes: 0 done (and, for ``demo``/``fit``, converged), 1 the fit did not converge (its
outputs are written all the same), 2 bad input or an error (one line on stderr, no traceback).
Compiled programs are kept in JAX's persistent compilation cache (difflight/_cache.py).
"""

from __future__ import annotations

import argparse
import os
import sys
import warnings
from pathlib import Path
from typing import Any, NamedTuple

__all__ = ["main", "build_parser"]

EXIT_CODES = ("exit status: 0 done (demo/fit: converged), 1 the fit did not converge (outputs "
              "are written all the same), 2 bad input or another error (one line on stderr)")
_IMAGE_OUT = {".png": "8-bit sRGB", ".exr": "float32 linear", ".tif": "float32 linear",
              ".tiff": "float32 linear", ".npy": "float32 linear"}
_FLOAT_OUT = (".npy", ".tif", ".tiff", ".exr")
_BYTES_PER_PIXEL = 160  # render's peak memory per pixel, measured at 2048 x 2048 (~0.9 GB)
# difflight.SHADING_MODELS, spelled out so that the parser imports nothing heavy (a test checks)
SHADING_MODELS = ("phong", "gouraud", "flat")
_SHADING_HELP = ("the shading model, where the lighting equation is evaluated on the mesh: "
                 "phong = Phong shading (normals and positions interpolated, the equation per "
                 "pixel), gouraud (the equation per vertex, colours interpolated), flat (one "
                 "colour per face). Not the specular model (the scene file's specular, render's "
                 "--specular: Phong or Blinn-Phong highlights). Default: the scene file's mesh "
                 "entry's, else phong")
_SHADOWS_HELP = ("cast shadows (Embree shadow rays to every light from where the equation is "
                 "evaluated: each pixel for phong, each vertex for gouraud, each face's centroid "
                 "for flat); --no-shadows overrides a scene file's shadows = true")
_CAMERA_HELP = ("the camera that sees the mesh: a .json/.toml file with the scene file's camera "
                "table (width, height; eye + target [+ up], view_matrix or matrix_world; fov_y "
                "in radians, K, or Blender's lens [+ sensor_width, ...]), or that table inline "
                "as JSON, e.g. '{\"width\": 64, \"height\": 48, \"eye\": [0, 0, 3], "
                "\"target\": [0, 0, 0], \"fov_y\": 0.7}'. Default: the scene file's camera")


class BadInput(ValueError):
    """A command-line error, printed as one line (exit status 2)."""


def _cache_parent() -> argparse.ArgumentParser:
    from ._cache import ENV_VAR

    p = argparse.ArgumentParser(add_help=False)
    g = p.add_argument_group("compilation cache")
    g.add_argument("--cache-dir", type=Path, default=None, metavar="DIR",
                   help=f"keep compiled programs in DIR (default: ${ENV_VAR}, else "
                   f"{_cache_location()})")
    g.add_argument("--no-cache", action="store_true",
                   help=f"compile from scratch, read and write no cache (or {ENV_VAR}=off)")
    return p


def _cache_location() -> str:
    from ._cache import cache_dir_from_env

    folder = cache_dir_from_env()
    return "off" if folder is None else str(folder)


def _add_render(sub, parents) -> None:
    p = sub.add_parser(
        "render", parents=parents,
        help="shade the built-in scene, a G-buffer file or a mesh; write an image",
        description="Shade the built-in sphere-on-a-plane scene (one point, one directional and "
        "one spot light), or a G-buffer file (.npz, multilayer .exr, or a folder), or a mesh "
        "file seen through a camera, with the built-in lights or a scene file, and write the "
        "image: .png 8-bit sRGB, or .exr/.tif/.npy float32 linear. A mesh, its camera and the "
        "scene file's lights are in world space; without --scene the built-in lights are in the "
        "camera's view space (they move with it).",
        epilog=EXIT_CODES,
    )
    p.add_argument("--gbuffer", type=Path, default=None,
                   help="G-buffer: .npz (arrays normal, position (H, W, 3), optional albedo, "
                   "mask), a Blender-style multilayer .exr, or a folder (normal.exr, "
                   "position.exr, albedo.png, mask.png); view space, eye at the origin. "
                   "Default: the built-in scene's")
    p.add_argument("--scene", type=Path, default=None,
                   help="scene file (.json/.toml) instead of the built-in lights and material; "
                   "its fitting settings (free, constraints) are ignored")
    p.add_argument("--mesh", type=Path, default=None,
                   help="mesh file (.obj, .ply, .stl, .glb, .gltf; world space) to rasterize "
                   "and shade instead of a G-buffer. Default: the scene file's mesh entry")
    p.add_argument("--camera", default=None, metavar="CAM", help=_CAMERA_HELP)
    p.add_argument("--shading", choices=SHADING_MODELS, default=None, help=_SHADING_HELP)
    p.add_argument("--shadows", action=argparse.BooleanOptionalAction, default=None,
                   help=_SHADOWS_HELP)
    p.add_argument("--width", type=int, default=None,
                   help="built-in scene width in pixels (256; a mesh's camera gives its own)")
    p.add_argument("--height", type=int, default=None,
                   help="built-in scene height in pixels (192)")
    p.add_argument("--specular", choices=["blinn", "phong", "none"], default=None,
                   help="specular model (default: the scene's; blinn for the built-in scene)")
    p.add_argument("--fog", action="store_true",
                   help="add the built-in linear fog (to a --scene without fog, too)")
    p.add_argument("--output", "-o", type=Path, default=Path("render.png"),
                   help="output image (render.png): .png 8-bit sRGB; .exr, .tif, .npy float32 "
                   "linear")
    p.add_argument("--float-output", type=Path, default=None,
                   help="also write the linear float32 image (.npy, .tif or .exr)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")
    p.set_defaults(func=_render)


def _check_render_args(args) -> None:
    outs = [("--output", args.output, tuple(_IMAGE_OUT))]
    if args.float_output is not None:
        outs.append(("--float-output", args.float_output, _FLOAT_OUT))
    for flag, out, allowed in outs:
        if out.suffix.lower() not in allowed:
            raise BadInput(f"{flag}: unsupported image type {out.suffix or '(none)'!r} for "
                           f"{out} (use {', '.join(allowed)})")
        if out.exists() and not args.overwrite:
            raise FileExistsError(f"{out}: exists; pass --overwrite to replace it")
    if args.gbuffer is None and args.mesh is None:
        width = 256 if args.width is None else args.width
        height = 192 if args.height is None else args.height
        if width < 1 or height < 1:
            raise BadInput(f"--width/--height: must be >= 1, got {width}x{height}")
        _check_memory(height, width)


def _available_bytes() -> int | None:
    """Memory available to this process (Linux: MemAvailable), else physical memory, or None."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def _check_memory(height: int, width: int, flag: str = "--width/--height") -> None:
    need = height * width * _BYTES_PER_PIXEL
    have = _available_bytes()
    if have is not None and need > have:
        raise BadInput(f"{flag}: a {width}x{height} render would need about "
                       f"{need / 1e9:.3g} GB of memory, {have / 1e9:.3g} GB are available")


def _read_scene(path: Path, *, free=None, data: dict | None = None) -> tuple:
    """``(scene, fit_spec)`` of a scene file; the fit section is checked only when it is used.

    ``free=None`` ignores the file's fit section (rendering); a list replaces the file's
    ``free`` and drops its constraints on parameters no longer free (with a note on stderr).
    ``data``: the file's parsed contents, if read already.
    """
    from . import _scenefile

    data = _scenefile._load(path) if data is None else data
    scene = _scenefile.scene_from_dict(data, base_dir=path.parent, source=str(path))
    if free is None:
        return scene, None
    if free is not True:
        data = dict(data, free=list(free))
        constraints = data.get("constraints", {})
        if isinstance(constraints, dict):
            dropped = [p for p in constraints if p not in free]
            if dropped:
                print(f"note: --free replaces {path}'s free list; its constraints on "
                      f"{', '.join(dropped)} no longer apply", file=sys.stderr)
            data["constraints"] = {p: c for p, c in constraints.items() if p in free}
    return scene, _scenefile.fit_spec_from_dict(data, scene, source=str(path))


class MeshSetup(NamedTuple):
    """A mesh to shade and the cameras that see it (one per view), from flags or a scene file.

    ``path`` is the mesh file; ``camera_tables`` the camera tables as given (written back into
    a fitted scene file); ``shading`` the shading model and ``shadows`` whether shadows are cast.
    """

    mesh: Any
    path: Path
    cameras: list
    camera_tables: list
    shading: str
    shadows: bool


def _camera_from_arg(text: str) -> tuple:
    """``(camera, table)`` of a ``--camera`` value: inline JSON (starting with ``{``) or a
    .json/.toml file holding a camera table (at the top, or as a scene file's ``camera``)."""
    import json

    from . import _scenefile

    if text.lstrip().startswith("{"):
        try:
            table = json.loads(text)
        except json.JSONDecodeError as err:
            raise BadInput(f"--camera: invalid inline JSON at column {err.colno}: "
                           f"{err.msg}") from None
        source, keypath = "--camera", ""
    else:
        path = Path(text)
        if path.suffix.lower() not in (".json", ".toml"):
            raise BadInput(f"--camera: {text}: expected a .json or .toml camera file, or an "
                           "inline JSON object {...}")
        try:
            data = _scenefile._load(path)
        except _scenefile.SceneFileError as err:
            raise BadInput(f"--camera: {err}") from None
        table, keypath = (data["camera"], "camera") if "camera" in data else (data, "")
        source = f"--camera: {path}"
    return _scenefile.camera_from_dict(table, source=source, keypath=keypath), table


def _read_mesh(path: Path, where: str):
    from . import io

    try:
        return io.read_mesh(path)
    except (OSError, ValueError) as err:
        raise BadInput(f"{where}: {err}") from None


def _mesh_setup(args, scene_path: Path | None, data: dict | None, *, gbuffer_flag: str | None,
                views: int, need: str | None = None) -> MeshSetup | None:
    """The mesh, cameras, shading and shadows of a command, or None (no mesh: G-buffer input
    or the built-in scene). Flags win over the scene file's ``mesh`` and ``camera`` entries.

    ``gbuffer_flag``: the G-buffer option the command was given (mesh flags are then refused
    and the file's mesh ignored, with a note); ``views``: how many cameras are needed (one
    ``--camera`` serves all); ``need``: the flag that needs a mesh (an error without one).
    """
    from . import _scenefile

    file_mesh = file_camera = None
    if data is not None:
        if "mesh" in data:
            file_mesh = _scenefile.mesh_spec_from_dict(data["mesh"], base_dir=scene_path.parent,
                                                       source=str(scene_path))
        if "camera" in data:
            file_camera = (_scenefile.camera_from_dict(data["camera"], source=str(scene_path)),
                           data["camera"])
    cameras = args.camera if isinstance(args.camera, list) else (
        None if args.camera is None else [args.camera])
    flags = [f for f, v in (("--mesh", args.mesh), ("--camera", cameras),
                            ("--shading", args.shading), ("--shadows", args.shadows))
             if v is not None]
    if gbuffer_flag is not None:
        if flags:
            raise BadInput(f"{flags[0]}: a mesh option, not together with {gbuffer_flag} (a "
                           "G-buffer is rasterized already, in its camera's view space): give "
                           "a mesh or a G-buffer")
        if file_mesh is not None or file_camera is not None:
            print(f"note: {gbuffer_flag}: shades the G-buffer; {scene_path}'s mesh and camera "
                  "are not used", file=sys.stderr)
        return None
    if args.mesh is None and file_mesh is None:
        if need is not None or flags:
            raise BadInput(f"{need or flags[0]}: needs a mesh: give --mesh FILE or a mesh "
                           "entry in the scene file")
        return None
    if args.mesh is not None:
        path, mesh_where = args.mesh, "--mesh"
    else:
        path, mesh_where = file_mesh["file"], f"{scene_path}: mesh.file"
    if cameras:
        if len(cameras) not in (1, views):
            raise BadInput(f"--camera: given {len(cameras)} times for {views} target(s); give "
                           "it once (for every target) or once per --target")
        pairs = [_camera_from_arg(c) for c in cameras]
    elif file_camera is not None:
        pairs = [file_camera]
    else:
        raise BadInput("--camera: a mesh needs a camera: give --camera (a .json/.toml file or "
                       "an inline JSON object) or a camera table in the scene file")
    pairs = pairs * views if len(pairs) == 1 else pairs
    shading = args.shading or (file_mesh or {}).get("shading") or "phong"
    shadows = args.shadows if args.shadows is not None else bool(
        (file_mesh or {}).get("shadows"))
    for camera, _ in pairs:
        _check_memory(camera.height, camera.width, "--camera")
    mesh = _read_mesh(path, mesh_where)
    return MeshSetup(mesh, Path(path), [c for c, _ in pairs], [t for _, t in pairs], shading,
                     shadows)


def _check_kd(scene, setup: MeshSetup, scene_path: Path | None) -> None:
    """K_d from exactly one place: the scene's material.kd or the mesh's vertex colours."""
    where = f"{scene_path}: material.kd" if scene_path is not None else "material.kd"
    if scene.material.kd is not None and setup.mesh.colors is not None:
        raise BadInput(f"{where}: the mesh {setup.path} has vertex colours too; write "
                       "kd = \"albedo\" in the scene file to shade with the colours, or drop "
                       "them from the mesh")
    if scene.material.kd is None and setup.mesh.colors is None:
        raise BadInput(f"{where}: \"albedo\" takes K_d from the mesh's vertex colours, but "
                       f"{setup.path} has none; give kd a value")


def _lights_to_world(scene, view):
    """The scene with its lights, given in the view space of ``view``, moved to world space."""
    import numpy as np

    import difflight as dl

    m = np.asarray(view.view_matrix, np.float64)
    inverse = np.eye(4)
    inverse[:3, :3] = m[:3, :3].T
    inverse[:3, 3] = -m[:3, :3].T @ m[:3, 3]
    return dl.Camera(inverse).transform(scene)


def _shade_setup(scene, setup: MeshSetup):
    """``dl.shade_mesh`` of the setup's mesh through its (first) camera, as NumPy (H, W, 3)."""
    import numpy as np

    import difflight as dl

    camera = setup.cameras[0]
    fragments = dl.rasterize(setup.mesh, camera)
    if not np.any(np.asarray(fragments.mask)):
        print(f"note: --camera: the mesh {setup.path} covers no pixel (the image is background); "
              "check the camera's view", file=sys.stderr)
    # the mesh refused NaN/Inf at construction: "mask" changes no value (and is cacheable)
    return np.asarray(dl.shade_mesh(scene, setup.mesh, fragments, camera, setup.shading,
                                    shadows=setup.shadows, nonfinite="mask"))


def _render_inputs(args):
    """``(scene, gbuffer, setup)``: a G-buffer (``setup`` None) or a mesh (``gbuffer`` None)."""
    import difflight as dl
    from difflight import _scenefile, io

    data = None if args.scene is None else _scenefile._load(args.scene)
    setup = _mesh_setup(args, args.scene, data, views=1,
                        gbuffer_flag=None if args.gbuffer is None else "--gbuffer")
    if setup is not None and (args.width is not None or args.height is not None):
        raise BadInput("--width/--height: the camera gives a mesh's image size (its width and "
                       "height)")
    if args.scene is not None:
        scene, _ = _read_scene(args.scene, data=data)
        if args.specular is not None or args.fog:
            scene = _override(scene, args.specular, args.fog)
    else:
        scene = dl.scenes.demo_scene(specular=_specular(args.specular or "blinn"), fog=args.fog)
    if setup is not None:
        if args.scene is None:
            scene = _lights_to_world(scene, setup.cameras[0].view)
            if setup.mesh.colors is not None:
                scene = _scene_without_kd(scene)  # the built-in kd yields to the colours
        _check_kd(scene, setup, args.scene)
        return scene, None, setup
    if args.gbuffer is None:
        height = 192 if args.height is None else args.height
        width = 256 if args.width is None else args.width
        return scene, dl.scenes.sphere_on_plane(height, width), None
    gbuffer = io.read_gbuffer(args.gbuffer)
    shape = tuple(gbuffer.shape)
    if len(shape) != 2 and args.output.suffix.lower() != ".npy":
        raise BadInput(f"--gbuffer: {args.gbuffer} has shape {shape}; an image needs (H, W) "
                       "samples (write a .npy for other shapes)")
    if 0 in shape:
        raise BadInput(f"--gbuffer: {args.gbuffer} has no samples (shape {shape})")
    if gbuffer.albedo is not None and args.scene is None:
        scene = _scene_without_kd(scene)  # the built-in scene's kd yields to the albedo
    return scene, gbuffer, None


def _specular(name: str):
    return None if name == "none" else name


def _override(scene, specular: str | None, fog: bool):
    import difflight as dl

    new_fog = scene.fog
    if fog and scene.fog is None:
        new_fog = dl.scenes.demo_scene(fog=True).fog
    elif fog:
        print("note: --fog: the scene file has fog already; kept it", file=sys.stderr)
    spec = scene.specular if specular is None else _specular(specular)
    return dl.Scene(scene.lights, scene.material, scene.global_ambient, new_fog, spec,
                    convention=scene.convention, local_viewer=scene.local_viewer,
                    two_sided=scene.two_sided, back_material=scene.back_material)


def _render(args) -> int:
    import numpy as np

    import difflight as dl
    from difflight import io

    _check_render_args(args)
    scene, gbuffer, setup = _render_inputs(args)
    if setup is not None:
        image = _shade_setup(scene, setup)
    else:
        # read_gbuffer has refused NaN/Inf inside the mask, so "mask" changes no value; unlike
        # "raise" it compiles without a host callback, which JAX's persistent cache can store.
        image = np.asarray(dl.shade(scene, gbuffer, nonfinite="mask"))
    suffix = args.output.suffix.lower()
    detail = ""
    if suffix == ".png":
        clipped = io.write_png(args.output, image, overwrite=args.overwrite)
        detail = f", {clipped} clipped pixels"
    elif suffix == ".npy":
        io.write_float_image(args.output, image, overwrite=args.overwrite)
    else:
        io.write_image(args.output, image, overwrite=args.overwrite)
    size = "x".join(str(n) for n in image.shape[1::-1]) if image.ndim == 3 else str(image.shape)
    if setup is not None:
        detail += f"; {setup.path.name}, {setup.shading} shading" + (
            ", shadows" if setup.shadows else "")
    print(f"wrote {args.output} ({size}{detail})")
    if args.float_output:
        io.write_float_image(args.float_output, image, overwrite=args.overwrite)
        print(f"wrote {args.float_output}")
    return 0


def _scene_without_kd(scene):
    import equinox as eqx

    return eqx.tree_at(lambda s: s.material.kd, scene, None, is_leaf=lambda x: x is None)


def _add_fitting_commands(sub, parents) -> None:
    p = sub.add_parser(
        "demo", parents=parents,
        help="render a built-in scene, perturb it, fit it back; write images, a plot and a report",
        description="The main job: render the built-in scene, perturb its parameters, recover "
        "them with Levenberg-Marquardt, and write figure.png (target, initial, fitted, "
        "residual), the raw target/initial/fitted PNGs, a convergence plot and a JSON report.",
        epilog=EXIT_CODES,
    )
    p.add_argument("--output", "-o", type=Path, default=Path("difflight-demo"),
                   help="output folder (./difflight-demo)")
    p.add_argument("--size", type=int, default=96, help="image height in pixels, >= 8 (96)")
    p.add_argument("--seed", type=int, default=0, help="seed of the perturbation (0)")
    p.add_argument("--overwrite", action="store_true", help="replace existing output files")
    p.set_defaults(func=_demo)

    f = sub.add_parser(
        "fit", parents=parents,
        help="fit a scene file's free parameters to target images",
        description="Fit the parameters listed under `free` in a scene file (JSON/TOML; optional "
        "[constraints] {min, max}) to one or more target images, each with its G-buffer "
        "(--observation) or each an image of a mesh through a camera (--target; lights in the "
        "mesh's world space). Writes the fitted scene file, the fitted image(s) and report.json "
        "to the output folder.",
        epilog=EXIT_CODES,
    )
    f.add_argument("scene", type=Path, help="scene file (.json or .toml): the initial guess")
    f.add_argument("--observation", nargs=2, action="append", metavar=("GBUFFER", "TARGET"),
                   type=Path, default=None,
                   help="a G-buffer file (.npz, .exr, or folder) and its target image (sRGB "
                   ".png/.jpg decoded to linear; float .exr/.tif/.npy linear); repeat for "
                   "several views or lighting conditions")
    f.add_argument("--target", action="append", type=Path, default=None, metavar="IMAGE",
                   help="a target image of the mesh (--mesh, or the scene file's) seen through "
                   "the camera (--camera, or the scene file's); repeat for several views or "
                   "lighting conditions. Not together with --observation")
    f.add_argument("--mesh", type=Path, default=None,
                   help="mesh file (.obj, .ply, .stl, .glb, .gltf; world space) of the --target "
                   "images. Default: the scene file's mesh entry")
    f.add_argument("--camera", action="append", default=None, metavar="CAM",
                   help=_CAMERA_HELP.replace("Default:", "Once for every --target or once per "
                                             "--target, in order. Default:"))
    f.add_argument("--shading", choices=SHADING_MODELS, default=None, help=_SHADING_HELP)
    f.add_argument("--shadows", action=argparse.BooleanOptionalAction, default=None,
                   help=_SHADOWS_HELP + "; the visibility is recomputed as the lights move")
    f.add_argument("--lights", action="append", default=None, metavar="I,J",
                   help="light modules (indices into the scene's lights) on in each "
                   "observation, e.g. 0,2; once per --observation (or --target), in order "
                   "(default: all)")
    f.add_argument("--mask", action="append", type=Path, default=None, metavar="IMAGE",
                   help="mask image per observation (white = fit); the G-buffer's mask (a "
                   "mesh's: the pixels that see it) and a target's alpha apply anyway")
    f.add_argument("--free", action="append", default=None, metavar="PATH",
                   help="parameter to fit, e.g. material.kd or lights[0].position (repeat); "
                   "replaces the file's free list (and drops its constraints on the others)")
    f.add_argument("--solver", choices=["lm", "gn", "dogleg", "bfgs", "adam"], default="lm",
                   help="solver (lm: Levenberg-Marquardt)")
    f.add_argument("--max-steps", type=int, default=256, help="most solver steps (256)")
    f.add_argument("--rtol", type=float, default=None,
                   help="relative tolerance (default 1e-5 in float32, 1e-8 with --float64)")
    f.add_argument("--atol", type=float, default=None,
                   help="absolute tolerance (default 1e-5 in float32, 1e-8 with --float64)")
    f.add_argument("--float64", action="store_true", help="solve in float64")
    f.add_argument("--quiet", action="store_true", help="no per-step progress display")
    f.add_argument("--output", "-o", type=Path, default=Path("difflight-fit"),
                   help="output folder (./difflight-fit)")
    f.add_argument("--overwrite", action="store_true", help="replace existing output files")
    f.set_defaults(func=_fit)


def _fit(args) -> int:
    from fitting._fitcli import run_fit

    if args.max_steps < 1:
        raise BadInput(f"--max-steps: must be >= 1, got {args.max_steps}")
    for flag, value in (("--rtol", args.rtol), ("--atol", args.atol)):
        if value is not None and not (value >= 0 and value < float("inf")):
            raise BadInput(f"{flag}: must be a finite number >= 0, got {value}")
    if args.observation and args.target:
        raise BadInput("--target: a fit takes G-buffer observations (--observation) or mesh "
                       "observations (--target), not both: a mesh's lights are in its world "
                       "space, a G-buffer's in its view space")
    if not args.observation and not args.target:
        raise BadInput("--observation/--target: give at least one observation: --observation "
                       "GBUFFER TARGET, or --target IMAGE of a mesh seen through a camera")
    import jax

    from . import _scenefile

    with jax.enable_x64(bool(args.float64)):  # the scene's leaves in the solve's precision
        data = _scenefile._load(args.scene)
        scene, spec = _read_scene(args.scene, free=True if args.free is None else args.free,
                                  data=data)
        setup = _mesh_setup(args, args.scene, data, views=len(args.target or ()),
                            gbuffer_flag="--observation" if args.observation else None,
                            need="--target")
    if setup is not None:
        _check_kd(scene, setup, args.scene)
    return run_fit(args.scene, args.observation or args.target, output=args.output,
                   lights=args.lights, masks=args.mask, free=args.free, solver=args.solver,
                   max_steps=args.max_steps, rtol=args.rtol, atol=args.atol,
                   float64=args.float64, progress=not args.quiet, overwrite=args.overwrite,
                   scene=scene, spec=spec, mesh=setup)


def _demo(args) -> int:
    from fitting._demo import run_demo

    if args.size < 8:
        raise BadInput(f"--size: must be >= 8 (pixels of image height), got {args.size}")
    return run_demo(output=args.output, size=args.size, seed=args.seed, overwrite=args.overwrite)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of the ``difflight`` command (no heavy imports)."""
    from . import __version__
    from ._cache import ENV_VAR

    parser = argparse.ArgumentParser(
        prog="difflight",
        description="Differentiable real-time lighting: forward shading and parameter fitting. "
        "`difflight COMMAND --help` documents each command.",
        epilog=f"compiled programs are cached in {_cache_location()} (move it with --cache-dir "
        f"or {ENV_VAR}=DIR; turn it off with --no-cache or {ENV_VAR}=off); {EXIT_CODES}",
    )
    parser.add_argument("--version", action="version", version=f"difflight {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    parents = [_cache_parent()]
    _add_render(sub, parents)
    _add_fitting_commands(sub, parents)
    return parser


def _setup_cache(args) -> None:
    """Turn JAX's persistent compilation cache on (default) or off for this process."""
    if args.no_cache:
        import jax

        jax.config.update("jax_enable_compilation_cache", False)
        return
    from ._cache import enable_compilation_cache

    enable_compilation_cache(args.cache_dir)


def _show_warning(prefix: str):
    """A ``warnings.showwarning`` that prints one line: ``difflight CMD: warning: ...``."""
    def show(message, category, filename, lineno, file=None, line=None):
        text = str(message).strip().replace("\n", " ")
        if "persistent compilation cache" in text:
            text += f" (recompiled; delete {_cache_location()} to clear the cache)"
        print(f"{prefix}: warning: {text}", file=sys.stderr if file is None else file)
    return show


def _error_text(err: BaseException) -> str | None:
    """The one-line message of an error that is bad input or a resource limit, else None."""
    if isinstance(err, (ValueError, TypeError, OSError)):
        return str(err)
    if isinstance(err, MemoryError):
        return f"out of memory ({err}); try a smaller image"
    if type(err).__name__ in ("XlaRuntimeError", "JaxRuntimeError") and (
            "RESOURCE_EXHAUSTED" in str(err)):
        return "out of memory in XLA; try a smaller image"
    return None


def main(argv: list[str] | None = None) -> int:
    """Run the ``difflight`` command; returns the exit status (see :data:`EXIT_CODES`)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    prefix = f"difflight {args.command}"
    with warnings.catch_warnings():
        warnings.showwarning = _show_warning(prefix)
        try:
            _setup_cache(args)
            return int(args.func(args) or 0)
        except KeyboardInterrupt:
            print(f"{prefix}: interrupted", file=sys.stderr)
            return 130
        except Exception as err:  # noqa: BLE001 - translated below or re-raised
            text = _error_text(err)
            if text is None:
                raise
            print(f"{prefix}: error: {text}", file=sys.stderr)
            return 2


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
