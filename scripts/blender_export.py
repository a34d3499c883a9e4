"""Export a Blender scene for difflight. Runs INSIDE Blender (its own Python, with ``bpy``).

    blender -b scene.blend -P scripts/blender_export.py -- OUT/ [options]

or, with the ``bpy`` module (``pip install bpy``, in its own environment)::

    import bpy, runpy, sys
    bpy.ops.wm.open_mainfile(filepath="scene.blend")
    sys.argv = ["blender_export.py", "--", "OUT/"]
    runpy.run_path("scripts/blender_export.py", run_name="__main__")

It renders the active camera with Cycles and writes into OUT/:

* ``render.exr``: multilayer 32-bit float EXR, linear, with the view layer's passes Combined
  (transparent film: its alpha is the coverage), Normal, Position, Diffuse Color and Depth;
* ``camera.json``: ``view_matrix`` (world to view, the inverse of the camera's rigid
  ``matrix_world``), ``matrix_world`` and ``intrinsics`` (lens, sensor width/height, sensor
  fit, shift, resolution after the percentage, pixel aspect, clip range, type);
* ``scene.json``: a difflight scene file (world space) with the lights converted by
  ``difflight/blender.py`` and the material: ``kd`` the meshes' diffuse colour when they share
  one (a Diffuse BSDF's Color or a Principled BSDF's Base Color), else ``"albedo"`` (the
  Diffuse Color pass); ``ks = 0``, no specular model, no ambient;
* ``blender.json``: what the conversion read (light powers, colours, sizes, materials, world
  colour, render settings) and its warnings (area lights, sphere-light radii, textures ...);
* ``meshes.glb``: the visible meshes, in Blender's world coordinates (Z up: exported with
  ``export_yup=False``), if the glTF exporter is available;
* ``preview.png``: the Combined pass through the Standard view transform (sRGB), for a look.

Render settings for a direct-light fit are applied unless told otherwise (the .blend file is
not saved): a transparent film, the pixel filter ``--filter-width`` (0.01 px: Blender's default
1.5 px averages normals and colours across edges but keeps one sample of position), no light
bounces (``--bounces``, 0: difflight models direct light), no denoising (it would blur the
target), light threshold 0, and the view transform Standard (Blender 4 and 5 default to AgX,
which tone-maps 8-bit outputs: a default PNG is not sRGB-encoded radiance). ``--samples N``
overrides the scene's sample count; ``--no-render`` writes everything but the images.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import math
import sys
from pathlib import Path

import bpy

PASSES = ("use_pass_normal", "use_pass_position", "use_pass_diffuse_color", "use_pass_z")


def _conversions():
    """difflight/blender.py, loaded by path: it needs only ``math``, not difflight's JAX."""
    path = Path(__file__).resolve().parents[1] / "difflight" / "blender.py"
    if not path.is_file():
        raise SystemExit(f"blender_export.py: cannot find {path} (run the script from a "
                         "difflight checkout: it uses difflight/blender.py)")
    spec = importlib.util.spec_from_file_location("difflight_blender", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _arguments(argv: list[str]) -> argparse.Namespace:
    argv = argv[argv.index("--") + 1:] if "--" in argv else []
    p = argparse.ArgumentParser(prog="blender_export.py", description=__doc__.split("\n")[0])
    p.add_argument("out", help="output folder (created)")
    p.add_argument("--filter-width", type=float, default=0.01,
                   help="pixel filter width in pixels (default 0.01)")
    p.add_argument("--bounces", type=int, default=0, help="Cycles max bounces (default 0)")
    p.add_argument("--samples", type=int, default=None, help="Cycles samples (default: scene's)")
    p.add_argument("--opaque", action="store_true", help="keep an opaque film")
    p.add_argument("--no-render", action="store_true", help="skip render.exr and preview.png")
    return p.parse_args(argv)


def _vec(v) -> list[float]:
    return [float(x) for x in v]


def _matrix(m) -> list[list[float]]:
    return [[float(x) for x in row] for row in m]


def configure_render(scene, args) -> None:
    """Cycles on the CPU, the passes, the film, the filter, bounces, EXR output, Standard."""
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    if args.samples is not None:
        scene.cycles.samples = args.samples
    scene.cycles.filter_width = args.filter_width
    scene.cycles.max_bounces = args.bounces
    scene.cycles.use_denoising = False
    scene.cycles.light_sampling_threshold = 0.0
    scene.render.film_transparent = not args.opaque
    for layer in scene.view_layers:
        for name in PASSES:
            setattr(layer, name, True)
    settings = scene.render.image_settings
    if hasattr(settings, "media_type"):  # Blender 5: multilayer is a media type
        settings.media_type = "MULTI_LAYER_IMAGE"
    settings.file_format = "OPEN_EXR_MULTILAYER"
    settings.color_depth = "32"
    settings.exr_codec = "ZIP"
    scene.view_settings.view_transform = "Standard"
    scene.view_settings.look = "None"
    scene.view_settings.exposure = 0.0
    scene.view_settings.gamma = 1.0


def camera_data(scene, conv) -> dict:
    """The active camera's view matrix and intrinsics."""
    cam = scene.camera
    if cam is None:
        raise SystemExit("blender_export.py: the scene has no active camera")
    d, r = cam.data, scene.render
    scale = r.resolution_percentage / 100.0
    mw = _matrix(cam.matrix_world)
    return {
        "name": cam.name,
        "view_matrix": conv.view_matrix_from_blender(mw),
        "matrix_world": mw,
        "intrinsics": {
            "type": d.type, "lens": float(d.lens), "sensor_width": float(d.sensor_width),
            "sensor_height": float(d.sensor_height), "sensor_fit": d.sensor_fit,
            "shift_x": float(d.shift_x), "shift_y": float(d.shift_y),
            "resolution": [round(r.resolution_x * scale), round(r.resolution_y * scale)],
            "pixel_aspect": [float(r.pixel_aspect_x), float(r.pixel_aspect_y)],
            "clip_start": float(d.clip_start), "clip_end": float(d.clip_end),
            "ortho_scale": float(d.ortho_scale),
        },
    }


def _visible(obj, scene) -> bool:
    return not obj.hide_render and obj.name in scene.objects


def _light_entry(obj, conv, warnings: list) -> tuple[dict, dict | None]:
    """(raw Blender values, difflight scene-file light or None) of one light object."""
    light = obj.data
    exposure = 2.0 ** float(getattr(light, "exposure", 0.0))
    power = float(light.energy) * exposure
    color = _vec(light.color)
    location = _vec(obj.matrix_world.translation)
    axis = obj.matrix_world.to_3x3() @ _axis()
    direction = _vec(axis.normalized())
    raw = {"name": obj.name, "type": light.type, "energy": float(light.energy),
           "exposure": float(getattr(light, "exposure", 0.0)), "color": color,
           "location": location, "direction": direction}
    if getattr(light, "use_nodes", False):
        warnings.append(f"light {obj.name}: its node tree is not read (only power and colour)")
    if light.type in ("POINT", "SPOT"):
        raw["radius"] = float(light.shadow_soft_size)
        if raw["radius"] > 0:
            warnings.append(f"light {obj.name}: radius {raw['radius']} > 0 (a sphere light); "
                            "difflight treats it as a point at its centre")
    if light.type == "POINT":
        return raw, conv.point_light_from_blender(power, location, color)
    if light.type == "SUN":
        raw["angle"] = float(light.angle)
        return raw, conv.sun_light_from_blender(power, direction, color)
    if light.type == "SPOT":
        raw["spot_size"], raw["spot_blend"] = float(light.spot_size), float(light.spot_blend)
        return raw, conv.spot_light_from_blender(power, location, direction, light.spot_size,
                                                 light.spot_blend, color)
    warnings.append(f"light {obj.name}: {light.type} lights have no difflight equivalent; "
                    "skipped")
    return raw, None


def _axis():
    from mathutils import Vector

    return Vector((0.0, 0.0, -1.0))  # lights shine along their local -Z


def _surface_colour(material) -> tuple[list[float] | None, str]:
    """The diffuse colour of a material's surface shader (unlinked socket), and how found."""
    if material is None:
        return [0.8, 0.8, 0.8], "no material (Blender's default grey)"
    tree = material.node_tree if getattr(material, "use_nodes", True) else None
    if tree is None:
        return _vec(material.diffuse_color)[:3], "viewport colour (no nodes)"
    for node in tree.nodes:
        if node.type != "OUTPUT_MATERIAL" or not node.inputs["Surface"].is_linked:
            continue
        shader = node.inputs["Surface"].links[0].from_node
        socket = {"BSDF_DIFFUSE": "Color", "BSDF_PRINCIPLED": "Base Color"}.get(shader.type)
        if socket is None:
            return None, f"shader {shader.type} is not a Diffuse or Principled BSDF"
        if shader.inputs[socket].is_linked:
            return None, f"{shader.type} {socket} is textured"
        return _vec(shader.inputs[socket].default_value)[:3], shader.type
    return None, "no linked Material Output"


def materials_data(scene, warnings: list) -> tuple[list[dict], object]:
    """Each visible mesh's materials, and the scene file's kd: the shared colour or "albedo"."""
    out, colours = [], set()
    for obj in scene.objects:
        if obj.type != "MESH" or not _visible(obj, scene):
            continue
        slots = [s.material for s in obj.material_slots] or [None]
        for mat in slots:
            colour, how = _surface_colour(mat)
            out.append({"object": obj.name, "material": getattr(mat, "name", None),
                        "color": colour, "from": how})
            if colour is None:
                warnings.append(f"object {obj.name}: {how}; kd comes from the Diffuse Color pass")
                colours.add(None)
            else:
                colours.add(tuple(colour))
            if how == "BSDF_PRINCIPLED":
                warnings.append(f"object {obj.name}: a Principled BSDF's specular layer is not "
                                "Lambertian; use a Diffuse BSDF (or Specular IOR Level 0)")
    kd = list(next(iter(colours))) if len(colours) == 1 and None not in colours else "albedo"
    return out, kd


def world_data(scene, warnings: list) -> dict:
    world = scene.world
    colour, strength = [0.0, 0.0, 0.0], 0.0
    if world is not None and world.node_tree is not None:
        bg = next((n for n in world.node_tree.nodes if n.type == "BACKGROUND"), None)
        if bg is not None:
            colour = _vec(bg.inputs["Color"].default_value)[:3]
            strength = float(bg.inputs["Strength"].default_value)
    elif world is not None:
        colour, strength = _vec(world.color), 1.0
    if strength * max(colour) > 0:
        warnings.append(f"world: colour {colour} x {strength} lights the scene; difflight's "
                        "fit models direct light only (set the world strength to 0)")
    return {"color": colour, "strength": strength}


def export_meshes(path: Path, warnings: list) -> bool:
    try:
        bpy.ops.export_scene.gltf(filepath=str(path), export_format="GLB", export_yup=False,
                                  use_visible=True, export_cameras=False, export_lights=False)
    except Exception as e:  # no glTF add-on in this build, or an exporter error
        warnings.append(f"meshes.glb not written: {e}")
        return False
    return path.is_file()


def export(out, args=None) -> dict:
    """Render and write everything into ``out`` (see the module docstring)."""
    args = args or _arguments(["--", str(out)])
    conv = _conversions()
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scene = bpy.context.scene
    warnings: list[str] = []
    configure_render(scene, args)
    bpy.context.view_layer.update()  # matrix_world of objects made by a script
    camera = camera_data(scene, conv)
    lights_raw, lights = [], []
    for obj in scene.objects:
        if obj.type == "LIGHT" and _visible(obj, scene):
            raw, light = _light_entry(obj, conv, warnings)
            lights_raw.append(raw)
            if light is not None:
                lights.append(light)
    materials, kd = materials_data(scene, warnings)
    world = world_data(scene, warnings)
    difflight_scene = {"version": 1, "specular": "none", "global_ambient": 0.0,
                       "material": {"ka": 0.0, "kd": kd, "ks": 0.0, "shininess": 1.0},
                       "lights": lights}
    _write_json(out / "camera.json", camera)
    _write_json(out / "scene.json", difflight_scene)
    glb = export_meshes(out / "meshes.glb", warnings)
    if not args.no_render:
        scene.render.filepath = str(out / "render.exr")
        bpy.ops.render.render(write_still=True)
        _write_preview(scene, out / "preview.png")
    info = {"blender": bpy.app.version_string, "lights": lights_raw, "materials": materials,
            "world": world, "meshes_glb": glb, "warnings": warnings,
            "render": {"samples": int(scene.cycles.samples),
                       "filter_width": float(scene.cycles.filter_width),
                       "max_bounces": int(scene.cycles.max_bounces),
                       "film_transparent": bool(scene.render.film_transparent),
                       "view_transform": scene.view_settings.view_transform}}
    _write_json(out / "blender.json", info)
    for w in warnings:
        print(f"blender_export.py: warning: {w}", file=sys.stderr)
    return info


def _write_preview(scene, path: Path) -> None:
    """The Combined pass as an 8-bit sRGB PNG, through the Standard view transform."""
    image = bpy.data.images["Render Result"]
    settings = scene.render.image_settings
    saved = (getattr(settings, "media_type", None), settings.file_format, settings.color_depth)
    if saved[0] is not None:
        settings.media_type = "IMAGE"
    settings.file_format, settings.color_depth = "PNG", "8"
    image.save_render(str(path), scene=scene)
    if saved[0] is not None:
        settings.media_type = saved[0]
    settings.file_format, settings.color_depth = saved[1], saved[2]


def _write_json(path: Path, data) -> None:
    tmp = path.with_name(f".{path.name}.part")
    tmp.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
    tmp.replace(path)


if __name__ == "__main__":
    a = _arguments(sys.argv)
    if not math.isfinite(a.filter_width) or a.filter_width <= 0:
        raise SystemExit(f"--filter-width: expected a number > 0, got {a.filter_width}")
    export(a.out, a)
