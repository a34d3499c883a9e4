"""``difflight fit``: fit a scene file's free parameters to target images.

Inputs: a scene file (JSON or TOML, read by :func:`difflight.io.read_scene`; its ``free`` list
names the parameters to fit and its ``[constraints]`` table optional ``{min, max}`` bounds), and
one or more observations, each a G-buffer file (:func:`difflight.io.read_gbuffer`) and a target
image (:func:`difflight.io.read_image`: sRGB PNG/JPEG decoded to linear, float TIFF/EXR/NPY
taken as linear), optionally lit by a subset of the scene's light modules. Or, with a mesh
(``--target IMAGE``, ``--mesh``, ``--camera``, ``--shading``, ``--shadows``), each observation
is a target image of the mesh through a camera (:class:`fitting.MeshObservation`; the scene's
lights in the mesh's world space); the fitted scene file then names the mesh (relative to the
output folder), its shading, and the camera when every target shares one.

Outputs in the folder ``--output``: ``fitted<suffix>`` (the fitted scene, same format as the
input, with its ``free`` list), ``fitted.png`` (``fitted_<i>.png`` for several observations) and
``report.json``; the parameter table is printed.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import equinox as eqx
import jax
import numpy as np

import difflight as dl
from difflight import io
from difflight._cache import compiling_line

from . import report as _report
from ._mesh_fit import MeshObservation
from ._params import from_bounds
from ._problem import Observation
from ._solve import fit

__all__ = ["run_fit"]


def _scalar_bound(value, path: str, key: str):
    if value is None:
        return None
    arr = np.asarray(value, np.float64)
    if arr.size > 1 and not np.all(arr == arr.ravel()[0]):
        raise ValueError(f"constraints.{path}.{key}: per-component bounds are not supported; "
                         "give one number")
    return float(arr.ravel()[0])


def _parse_lights(text: str | None, count: int):
    if text is None or text == "all":
        return None
    try:
        out = tuple(int(t) for t in text.split(",") if t.strip() != "")
    except ValueError as err:
        raise ValueError(f"--lights: expected comma-separated light indices or 'all', got "
                         f"{text!r}") from err
    if not out:
        raise ValueError("--lights: no light index given")
    bad = [i for i in out if not 0 <= i < count]
    if bad:
        raise ValueError(f"--lights: indices {bad} out of range for {count} light module(s)")
    return out


def run_fit(scene_path, observations, *, output, lights=None, masks=None, free=None,
            solver: str = "lm", max_steps: int = 256, rtol=None, atol=None,
            float64: bool = False, progress: bool = True, overwrite: bool = False,
            scene=None, spec=None, mesh=None) -> int:
    """The ``difflight fit`` command (see the module docstring); returns 0 when converged.

    ``observations``: ``(gbuffer, target)`` path pairs, or, with ``mesh``, target image paths.
    ``scene`` and ``spec`` (the scene and its fit section, already read) skip reading the file
    again; the CLI passes them with ``--free`` applied to ``spec``. ``mesh``: the CLI's
    ``MeshSetup`` (``mesh``, ``path``, ``cameras`` and ``camera_tables`` one per target,
    ``shading``, ``shadows``), read in the solve's precision.
    """
    with jax.enable_x64(bool(float64)):
        return _run(Path(scene_path), observations, output=Path(output), lights=lights,
                    masks=masks, free=free, solver=solver, max_steps=max_steps, rtol=rtol,
                    atol=atol, progress=progress, overwrite=overwrite, scene=scene, spec=spec,
                    setup=mesh)


def _read_target(path):
    """``(target, alpha)`` of a target image, any reader failure as a ValueError naming it."""
    try:
        target, alpha = io.read_image(path, alpha=True)
    except (IndexError, KeyError, RuntimeError) as err:  # e.g. a 0-d .npy
        raise ValueError(f"{path}: cannot read as a target image (H, W[, C]): {err}") from err
    if target.size == 0:
        raise ValueError(f"{path}: target image has no pixels (shape {target.shape})")
    return target, alpha


def _read_mask(path, shape):
    m = io.read_image(path, linear=True)
    if m.shape[:-1] != shape:
        raise ValueError(f"{path}: mask is {m.shape[1]}x{m.shape[0]}, expected "
                         f"{shape[1]}x{shape[0]}")
    return m[..., 0] > 0.5


def _mesh_observations(setup, targets, masks, lights, count: int) -> list:
    """One :class:`MeshObservation` per target image: the mesh through its camera."""
    obs = []
    for i, target_path in enumerate(targets):
        camera = setup.cameras[i]
        target, alpha = _read_target(target_path)
        if target.shape[:-1] != camera.shape:
            raise ValueError(f"{target_path}: image is {target.shape[1]}x{target.shape[0]}, "
                             f"its camera (--camera) is {camera.width}x{camera.height}")
        fragments = dl.rasterize(setup.mesh, camera)
        mask = np.asarray(fragments.mask)
        if not mask.any():
            raise ValueError(f"--camera: the mesh {setup.path} covers no pixel of the camera of "
                             f"{target_path}; check the camera's view")
        if alpha is not None:
            mask = mask & (np.asarray(alpha) > 0.5)
        if masks and masks[i] is not None:
            mask = mask & _read_mask(masks[i], camera.shape)
        obs.append(MeshObservation(setup.mesh, fragments, camera, target,
                                   shading=setup.shading, mask=mask,
                                   lights=_parse_lights(lights[i] if lights else None, count)))
    return obs


def _gbuffer_observations(observations, masks, lights, count: int) -> list:
    obs = []
    for i, (gb_path, target_path) in enumerate(observations):
        gbuffer = io.read_gbuffer(gb_path)
        target, alpha = _read_target(target_path)
        if target.shape[:-1] != gbuffer.shape:
            raise ValueError(f"{target_path}: image is {target.shape[1]}x{target.shape[0]}, "
                             f"its G-buffer {gb_path} is {gbuffer.shape[1]}x{gbuffer.shape[0]}")
        mask = np.ones(gbuffer.shape, bool) if gbuffer.mask is None else np.asarray(gbuffer.mask)
        if alpha is not None:
            mask = mask & (np.asarray(alpha) > 0.5)
        if masks and masks[i] is not None:
            mask = mask & _read_mask(masks[i], gbuffer.shape)
        light_ids = _parse_lights(lights[i] if lights else None, count)
        obs.append(Observation(gbuffer, target, mask=mask, lights=light_ids))
    return obs


def _mesh_entry(setup, output: Path) -> dict:
    """The fitted scene file's ``mesh`` entry: the file relative to ``output`` (where the
    fitted file goes; absolute if there is no relative path, e.g. another drive)."""
    try:
        name = os.path.relpath(setup.path.absolute(), output.absolute())
    except ValueError:
        name = str(setup.path.absolute())
    return {"file": Path(name).as_posix(), "shading": setup.shading,
            "shadows": True if setup.shadows else None}


def _run(scene_path, observations, *, output, lights, masks, free, solver, max_steps, rtol,
         atol, progress, overwrite, scene, spec, setup=None) -> int:
    flag = "--observation" if setup is None else "--target"
    if not observations:
        raise ValueError("--observation: give at least one GBUFFER TARGET pair" if setup is None
                         else "--target: give at least one target image")
    for name, extra in (("--lights", lights), ("--mask", masks)):
        if extra and len(extra) != len(observations):
            raise ValueError(f"{name}: given {len(extra)} time(s) for {len(observations)} "
                             f"observation(s); give it once per {flag} or not at all")
    suffix = scene_path.suffix.lower()
    outputs = [output / f"fitted{suffix}", output / "report.json"]
    outputs += ([output / "fitted.png"] if len(observations) == 1 else
                [output / f"fitted_{i}.png" for i in range(len(observations))])
    existing = [p for p in outputs if p.exists()]
    if existing and not overwrite:
        raise FileExistsError(f"{existing[0]}: exists; pass --overwrite to replace it")

    if scene is None:
        scene = io.read_scene(scene_path)
        spec = io.read_fit_spec(scene_path)
    paths = list(free) if free else list(spec["free"])
    if not paths:
        raise ValueError(f"{scene_path}: lists no free parameters; add free = [\"material.kd\", "
                         "...] to the file or pass --free")
    getters = [io.parameter_getter(p, scene) for p in paths]
    constraints = {}
    for p, bounds in spec["constraints"].items():
        if p in paths:
            constraints[p] = from_bounds(_scalar_bound(bounds.get("min"), p, "min"),
                                         _scalar_bound(bounds.get("max"), p, "max"))

    if setup is None:
        obs = _gbuffer_observations(observations, masks, lights, len(scene.lights))
    else:
        obs = _mesh_observations(setup, observations, masks, lights, len(scene.lights))

    def free_fn(s):
        return tuple(g(s) for g in getters)

    of_mesh = "" if setup is None else (
        f" of {setup.path.name} ({setup.shading} shading{', shadows' if setup.shadows else ''})")
    print(f"difflight fit: {len(paths)} parameter field(s) of {scene_path} from "
          f"{len(obs)} image(s){of_mesh}, solver {solver}")
    print(compiling_line(), flush=True)
    result = fit(scene, obs, free_fn, solver=solver, max_steps=max_steps, rtol=rtol,
                 atol=atol, constraints=constraints, progress=progress,
                 jacobian="auto",  # one Jacobian pass to trace on small problems
                 shadows=setup.mesh if setup is not None and setup.shadows else None)
    output.mkdir(parents=True, exist_ok=True)
    fit_section = {"free": paths, "constraints": spec["constraints"]}
    extra = {}
    if setup is not None:
        extra["mesh"] = _mesh_entry(setup, output)
        tables = setup.camera_tables
        if all(t is tables[0] or t == tables[0] for t in tables):
            extra["camera"] = tables[0]  # several cameras: none (a scene file holds one)
    io.write_scene(output / f"fitted{suffix}", result.scene, fit=fit_section, overwrite=overwrite,
                   **extra)
    for i, o in enumerate(obs):
        lit = result.scene if o.lights is None else eqx.tree_at(
            lambda s: s.lights, result.scene, tuple(result.scene.lights[j] for j in o.lights))
        if setup is None:
            image = np.asarray(dl.shade(lit, o.gbuffer, o.eye, nonfinite="mask"))  # cacheable
        else:  # the forward render of the fitted scene, what `difflight render` gives
            image = np.asarray(dl.shade_mesh(lit, setup.mesh, o.fragments, o.camera,
                                             setup.shading, shadows=setup.shadows,
                                             nonfinite="mask"))
        name = "fitted.png" if len(obs) == 1 else f"fitted_{i}.png"
        io.write_png(output / name, image, overwrite=overwrite)
    data = result.to_json()
    if setup is None:
        data["inputs"] = {"scene": str(scene_path),
                          "observations": [[str(g), str(t)] for g, t in observations]}
    else:
        data["inputs"] = {"scene": str(scene_path), "mesh": str(setup.path),
                          "shading": setup.shading, "shadows": setup.shadows,
                          "targets": [str(t) for t in observations],
                          "cameras": list(setup.camera_tables)}
    with io.atomic_write(output / "report.json", overwrite=overwrite) as tmp:
        tmp.write_text(json.dumps(data, indent=2) + "\n")
    print()
    print(_report.table(result))
    print(f"\nwrote {', '.join(p.name for p in outputs)} to {output}/")
    return 0 if result.success else 1
