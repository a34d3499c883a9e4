"""Scene files: a :class:`~difflight.Scene` as JSON or TOML, and the parameters a fit may free.

The schema (version 1) mirrors the constructors, so every field round-trips exactly::

    version = 1                      # optional on reading
    specular = "blinn"               # "blinn" | "phong" | "none" (JSON: also null); default "blinn"
    global_ambient = [0.05, 0.05, 0.06]   # scalar or RGB; default 0
    free = ["material.kd", "lights[0].position"]       # optional: parameters to fit

    [material]                       # required
    ka = 0.3                         # scalar, RGB [r, g, b], or a map: { file = "ka.npy" }
    kd = [0.7, 0.45, 0.3]            # ... or "albedo": K_d comes from the G-buffer's albedo
    ks = 0.5
    shininess = 24.0                 # scalar or a (H, W, 1) map
    emissive = 0.0                   # optional, default 0

    convention = "lecture"           # optional: "lecture" | "opengl" | "d3d9"
    local_viewer = true              # optional, default true
    two_sided = false                # optional, default false
    # [back_material]                # optional, only with two_sided: like [material], no maps

    [fog]                            # optional; absent = no fog
    type = "linear"                  # optional: "linear" (near, far) | "exp" | "exp2" (density)
    color = [0.6, 0.65, 0.7]
    near = 4.0
    far = 14.0
    distance = "radial"              # optional: "radial" | "depth"

    [[lights]]                       # any number, order kept (TOML: `lights = []` for none)
    type = "point"                   # "point" | "directional" | "spot"
    position = [2.0, 2.5, -2.0]      # (3,) for one light, [[...], [...]] for N lights
    ambient = 0.02                   # colours: scalar, RGB, or one RGB per light
    diffuse = [0.9, 0.8, 0.7]
    specular = 1.0
    attenuation = [1.0, 0.05, 0.02]  # optional (c1, c2, c3); absent = no attenuation
    range = 20.0                     # optional (point, spot): no light beyond; absent = infinite

    [constraints]                    # optional bounds for free parameters
    "material.kd" = { min = 0.0, max = 1.0 }

    mesh = "bunny.ply"               # optional: a mesh file (path relative to this file), or
    # mesh = { file = "bunny.ply", shading = "gouraud", shadows = false }
    #   shading: the *shading model*, where the equation is evaluated: "phong" (Phong shading,
    #   per pixel), "gouraud" (per vertex), "flat" (per face); not the specular model above.
    #   shadows: cast shadows (Embree shadow rays from the pixels, vertices or face centroids
    #   the equation is evaluated at). Defaults "phong", false.

    [camera]                         # optional: the pinhole camera that sees the mesh
    width = 64                       # required: the image size in pixels
    height = 48
    eye = [0.0, 0.5, 3.0]            # the view: eye and target (optional up, default [0, 1, 0]),
    target = [0.0, 0.0, 0.0]         # or view_matrix (4x4, world to view), or matrix_world
    up = [0.0, 1.0, 0.0]             # (4x4, a Blender camera object's)
    fov_y = 0.7                      # the projection: fov_y (vertical, radians, in (0, pi)), or
    # K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]]    (OpenCV's intrinsics, pixels), or Blender's
    # lens = 50.0 (mm) with optional sensor_width, sensor_height (mm), sensor_fit, shift_x, shift_y

Mesh and camera are world space, like the lights (:func:`difflight.shade_mesh`); the scene
ignores them: :func:`camera_from_dict` and :func:`mesh_spec_from_dict` read them (the
``difflight`` command does), :func:`read_scene` only validates them, and :func:`write_scene`
writes them when given.

Directional lights have ``direction`` (the way the light travels) instead of ``position``; spot
lights have ``position``, ``direction`` (cone axis, away from the light), ``inner_angle``,
``outer_angle`` (half-angles, radians) and ``falloff`` (one value, or one per light).

Per-pixel material maps (arrays of two or more dimensions) are stored in files referenced by a
path relative to the scene file: ``.npy`` (exact; :func:`write_scene` writes these), float
``.tif``/``.exr`` (linear) or ``.png``/``.jpg`` (sRGB-decoded; colour coefficients only).
:func:`scene_to_dict` alone inlines them as nested lists.

Numbers are written with the shortest decimal that reproduces the array's dtype exactly
(float32 ``0.1`` is written ``0.1``), and read back in the default float dtype (float32; float64
under ``jax_enable_x64``), so a written scene reads back bit for bit: same light types in the
same order, same shapes (the leading light axis included), same ``None`` fields. (A float32 leaf
written from a float64 session comes back float64; ``.npy`` maps keep their dtype.)

Errors name the key path: ``lights[1].inner_angle: must be <= outer_angle, ...``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from ._camera import Camera, look_at
from ._files import _read_raw, atomic_write, srgb_decode
from ._fog import FOG_DISTANCES, Exp2Fog, ExpFog, LinearFog
from ._lights import AbstractLight, DirectionalLight, PointLight, SpotLight
from ._material import Material
from ._perspective import SENSOR_FITS, PerspectiveCamera
from ._scene import Scene
from ._shade_mesh import SHADING_MODELS
from .blender import view_matrix_from_blender

__all__ = [
    "SceneFileError",
    "read_scene",
    "write_scene",
    "read_fit_spec",
    "scene_to_dict",
    "scene_from_dict",
    "fit_spec_from_dict",
    "parameter_getter",
    "camera_from_dict",
    "camera_to_dict",
    "mesh_spec_from_dict",
    "SCHEMA_VERSION",
]

SCHEMA_VERSION = 1

_TOP_KEYS = ("version", "specular", "global_ambient", "material", "lights", "fog", "free",
             "constraints", "convention", "local_viewer", "two_sided", "back_material", "mesh",
             "camera")
_MATERIAL_KEYS = ("ka", "kd", "ks", "shininess", "emissive")
# fog type -> (class, its number keys)
_FOGS = {"linear": (LinearFog, ("color", "near", "far")),
         "exp": (ExpFog, ("color", "density")),
         "exp2": (Exp2Fog, ("color", "density"))}
_FOG_NAMES = {cls: name for name, (cls, _) in _FOGS.items()}
_FOG_FIELDS = ("color", "near", "far", "density")
# type name -> (class, required keys in constructor order, optional keys)
_LIGHTS = {
    "point": (PointLight, ("position", "ambient", "diffuse", "specular"),
              ("attenuation", "range")),
    "directional": (DirectionalLight, ("direction", "ambient", "diffuse", "specular"), ()),
    "spot": (SpotLight, ("position", "direction", "inner_angle", "outer_angle", "falloff",
                         "ambient", "diffuse", "specular"), ("attenuation", "range")),
}
_LIGHT_NAMES = {cls: name for name, (cls, _, _) in _LIGHTS.items()}
_VECTOR_FIELDS = ("position", "direction", "attenuation")  # never compacted to a scalar
_CONSTRAINT_KEYS = ("min", "max")
_MAP_SUFFIXES = (".npy", ".tif", ".tiff", ".exr", ".png", ".jpg", ".jpeg")
_LIBRARY_PREFIX = re.compile(
    r"^(?:PointLight|DirectionalLight|SpotLight|Material|LinearFog|ExpFog|Exp2Fog|Scene)"
    r"\.(\w+): (.*)$", re.S)


class SceneFileError(ValueError):
    """A scene file (or dict) is unreadable or invalid; the message names the key path."""


def _fail(source: str | None, keypath: str, msg: str):
    where = f"{source}: " if source else ""
    raise SceneFileError(f"{where}{keypath}: {msg}" if keypath else f"{where}{msg}")


def _library_error(source, keypath: str, err: Exception, files: dict | None = None):
    """Re-raise a constructor's error with its ``Class.field:`` prefix replaced by the key path
    (and, for a field read from a map file, ``files[field]``, the file's name)."""
    m = _LIBRARY_PREFIX.match(str(err))
    if m:
        note = f" (map file {files[m[1]]})" if files and m[1] in files else ""
        _fail(source, f"{keypath}.{m[1]}" if keypath else m[1], m[2] + note)
    _fail(source, keypath, str(err))


# --------------------------------------------------------------------------------------------
# dict -> Scene
# --------------------------------------------------------------------------------------------


def _table(value, source, keypath: str, allowed) -> dict:
    if not isinstance(value, dict):
        _fail(source, keypath, f"expected a table/object, got {_kind(value)}")
    for key in value:
        if key not in allowed:
            _fail(source, f"{keypath}.{key}" if keypath else key,
                  f"unknown key (expected one of: {', '.join(allowed)})")
    return value


def _kind(value) -> str:
    if value is None:
        return "null"
    return {bool: "a boolean", str: "a string", dict: "a table", list: "a list"}.get(
        type(value), type(value).__name__)


def _check_numbers(value, source, keypath):
    if isinstance(value, bool) or not isinstance(value, (int, float, list)):
        _fail(source, keypath, f"expected a number or a list of numbers, got {_kind(value)}")
    if isinstance(value, list):
        for i, v in enumerate(value):
            _check_numbers(v, source, f"{keypath}[{i}]")


def _numbers(value, source, keypath: str) -> np.ndarray:
    """A number or (nested, rectangular) list of numbers (or a NumPy array) as float64."""
    if isinstance(value, (np.ndarray, np.floating, np.integer)):
        if not (np.issubdtype(value.dtype, np.floating) or np.issubdtype(value.dtype, np.integer)):
            _fail(source, keypath, f"expected numbers, got an array of dtype {value.dtype}")
        return np.asarray(value, dtype=np.float64)
    _check_numbers(value, source, keypath)
    try:
        return np.array(value, dtype=np.float64)
    except OverflowError:
        _fail(source, keypath, "number too large for a float")
    except ValueError:
        _fail(source, keypath, "ragged nested list (every row must have the same length)")


def _material_value(value, source, keypath: str, base_dir: Path | None, *, colour: bool):
    if isinstance(value, str):
        albedo = ", or \"albedo\"" if keypath == "material.kd" else ""
        _fail(source, keypath, f"expected a number, a list, a map {{file = \"...\"}}{albedo}; "
                               f"got the string {value!r}")
    if isinstance(value, dict):
        _table(value, source, keypath, ("file",))
        if not isinstance(value.get("file"), str):
            _fail(source, f"{keypath}.file", "expected a path string")
        return _load_map(value["file"], source, f"{keypath}.file", base_dir, colour=colour)
    return _numbers(value, source, keypath)


def _load_map(name: str, source, keypath: str, base_dir: Path | None, *, colour: bool):
    path = Path(name)
    if not path.is_absolute() and base_dir is not None:
        path = base_dir / path
    suffix = path.suffix.lower()
    if suffix not in _MAP_SUFFIXES:
        _fail(source, keypath, f"unsupported map file type {suffix!r} ({', '.join(_MAP_SUFFIXES)})")
    if not colour and suffix in (".png", ".jpg", ".jpeg", ".exr"):
        _fail(source, keypath, "a shininess map must be a one-channel .npy or .tif file")
    try:
        raw, display = _read_raw(path)
    except ValueError as e:
        _fail(source, keypath, str(e))
    if suffix != ".npy" and raw.ndim == 3 and raw.shape[-1] in (2, 4):
        raw = raw[..., :-1]  # drop alpha
    return srgb_decode(raw) if display else raw


def scene_from_dict(data: dict, *, base_dir=None, source: str | None = None) -> Scene:
    """Build a :class:`Scene` from the schema's dict (see the module docstring).

    ``base_dir`` resolves relative map-file paths; ``source`` prefixes error messages. The
    ``free`` and ``constraints`` keys are allowed and ignored here (see
    :func:`fit_spec_from_dict`).
    """
    base_dir = None if base_dir is None else Path(base_dir)
    _table(data, source, "", _TOP_KEYS)
    version = data.get("version", SCHEMA_VERSION)
    if isinstance(version, bool) or version != SCHEMA_VERSION:
        _fail(source, "version", f"unsupported schema version {version!r} (expected "
                                 f"{SCHEMA_VERSION})")

    specular = data.get("specular", "blinn")
    if specular is None or specular == "none":
        specular = None
    elif specular not in ("blinn", "phong"):
        _fail(source, "specular", f"expected \"blinn\", \"phong\" or \"none\", got {specular!r}")

    if "material" not in data:
        _fail(source, "material", "missing (ka, kd, ks, shininess are required)")
    material = _material_from_dict(data["material"], source, "material", base_dir)
    back_material = None
    if data.get("back_material") is not None:
        back_material = _material_from_dict(data["back_material"], source, "back_material",
                                            base_dir)
    options = {}
    convention = data.get("convention", "lecture")
    if convention not in ("lecture", "opengl", "d3d9"):
        _fail(source, "convention", "expected \"lecture\", \"opengl\" or \"d3d9\", got "
                                    f"{convention!r}")
    for key, default in (("local_viewer", True), ("two_sided", False)):
        options[key] = data.get(key, default)
        if not isinstance(options[key], bool):
            _fail(source, key, f"expected true or false, got {_kind(options[key])}")

    lights_data = data.get("lights", [])
    if not isinstance(lights_data, list):
        _fail(source, "lights", f"expected a list of light tables, got {_kind(lights_data)}")
    lights = [_light_from_dict(ld, source, f"lights[{i}]") for i, ld in enumerate(lights_data)]

    fog = data.get("fog")
    if fog is not None:
        fog = _fog_from_dict(fog, source)

    ga = _numbers(data.get("global_ambient", 0.0), source, "global_ambient")
    try:
        return Scene(lights=lights, material=material, global_ambient=ga, fog=fog,
                     specular=specular, convention=convention, back_material=back_material,
                     **options)
    except (ValueError, TypeError) as e:
        _library_error(source, "", e)


def _material_from_dict(mat, source, keypath: str, base_dir) -> Material:
    mat = _table(mat, source, keypath, _MATERIAL_KEYS)
    values, files = {}, {}
    for key in _MATERIAL_KEYS:
        kp = f"{keypath}.{key}"
        if key not in mat:
            if key == "emissive":
                values[key] = 0.0
                continue
            hint = " (give a value, or \"albedo\" to take K_d from the G-buffer)" if key == "kd" \
                else ""
            _fail(source, kp, "missing" + hint)
        v = mat[key]
        if key == "kd" and (v is None or v == "albedo"):
            values[key] = None
        else:
            values[key] = _material_value(v, source, kp, base_dir, colour=key != "shininess")
            if isinstance(v, dict):
                files[key] = v["file"]
    try:
        return Material(**values)
    except (ValueError, TypeError) as e:
        _library_error(source, keypath, e, files)


def _fog_from_dict(fog, source):
    kind = fog.get("type", "linear") if isinstance(fog, dict) else None
    if kind not in _FOGS:
        _fail(source, "fog.type", f"expected \"linear\", \"exp\" or \"exp2\", got {kind!r}")
    cls, keys = _FOGS[kind]
    _table(fog, source, "fog", ("type", "distance") + keys)
    for key in keys:
        if key not in fog:
            _fail(source, f"fog.{key}", f"missing (required for {kind} fog)")
    distance = fog.get("distance", "radial")
    if distance not in FOG_DISTANCES:
        _fail(source, "fog.distance", f"expected \"radial\" or \"depth\", got {distance!r}")
    try:
        return cls(**{k: _numbers(fog[k], source, f"fog.{k}") for k in keys}, distance=distance)
    except (ValueError, TypeError) as e:
        _library_error(source, "fog", e)


def _light_from_dict(ld, source, keypath: str) -> AbstractLight:
    if not isinstance(ld, dict):
        _fail(source, keypath, f"expected a light table, got {_kind(ld)}")
    if "type" not in ld:
        _fail(source, f"{keypath}.type", "missing (\"point\", \"directional\" or \"spot\")")
    kind = ld["type"]
    if kind not in _LIGHTS:
        _fail(source, f"{keypath}.type", f"unknown light type {kind!r} (expected \"point\", "
                                         "\"directional\" or \"spot\")")
    cls, required, optional = _LIGHTS[kind]
    _table(ld, source, keypath, ("type",) + required + optional)
    kwargs = {}
    for key in required:
        if key not in ld:
            _fail(source, f"{keypath}.{key}", f"missing (required for a {kind} light)")
        kwargs[key] = _numbers(ld[key], source, f"{keypath}.{key}")
    for key in optional:
        if ld.get(key) is not None:
            kwargs[key] = _numbers(ld[key], source, f"{keypath}.{key}")
    try:
        return cls(**kwargs)
    except (ValueError, TypeError) as e:
        _library_error(source, keypath, e)


# --------------------------------------------------------------------------------------------
# Mesh and camera entries (world space; not part of the Scene)
# --------------------------------------------------------------------------------------------

_MESH_KEYS = ("file", "shading", "shadows")
_CAMERA_VIEWS = ("eye", "view_matrix", "matrix_world")
_BLENDER_KEYS = ("lens", "sensor_width", "sensor_height", "sensor_fit", "shift_x", "shift_y")
_CAMERA_KEYS = ("width", "height", "eye", "target", "up", "view_matrix", "matrix_world",
                "fov_y", "K") + _BLENDER_KEYS
_CAMERA_PREFIX = re.compile(r"^(?:PerspectiveCamera|from_blender|look_at|Camera)\.(\w+): (.*)$",
                            re.S)


def _join(keypath: str, key: str) -> str:
    return f"{keypath}.{key}" if keypath else key


def mesh_spec_from_dict(value, *, base_dir=None, source: str | None = None,
                        keypath: str = "mesh") -> dict:
    """A scene file's ``mesh`` entry: ``{"file": Path, "shading": str | None, "shadows": bool |
    None}`` (``None``: not given; the defaults are ``"phong"`` and no shadows).

    ``value`` is a path string or a table ``{file, shading, shadows}``; a relative ``file`` is
    resolved against ``base_dir`` (the scene file's folder). The file itself is not read here
    (:func:`difflight.io.read_mesh` does).
    """
    if isinstance(value, str):
        value = {"file": value}
    if not isinstance(value, dict):
        _fail(source, keypath, f"expected a mesh file path or a table {{file, shading, "
                               f"shadows}}, got {_kind(value)}")
    _table(value, source, keypath, _MESH_KEYS)
    name = value.get("file")
    if not isinstance(name, str) or not name:
        _fail(source, _join(keypath, "file"), "expected a mesh file path (.obj, .ply, .stl, "
                                              f".glb, .gltf), got {_kind(name)}")
    path = Path(name)
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    shading = value.get("shading")
    if shading is not None and shading not in SHADING_MODELS:
        _fail(source, _join(keypath, "shading"),
              f"expected \"phong\", \"gouraud\" or \"flat\" (the shading model: where the "
              f"equation is evaluated; the specular model is the top-level specular), got "
              f"{shading!r}")
    shadows = value.get("shadows")
    if shadows is not None and not isinstance(shadows, bool):
        _fail(source, _join(keypath, "shadows"), f"expected true or false, got {_kind(shadows)}")
    return {"file": path, "shading": shading, "shadows": shadows}


def _pixels(data: dict, key: str, source, keypath: str) -> int:
    if key not in data:
        _fail(source, _join(keypath, key), "missing (the image size in pixels)")
    v = data[key]
    if isinstance(v, bool) or not isinstance(v, int) or v < 1:
        _fail(source, _join(keypath, key), f"expected an integer >= 1 (pixels), got {v!r}")
    return v


def _camera_view(data: dict, source, keypath: str) -> Camera:
    given = [k for k in _CAMERA_VIEWS if k in data]
    if len(given) != 1:
        _fail(source, keypath, "give the view as one of: eye and target (optional up), "
              "view_matrix (4x4, world to view), matrix_world (4x4, a Blender camera "
              f"object's); got {' and '.join(given) if given else 'none'}")
    for key in ("target", "up"):
        if key in data and given != ["eye"]:
            _fail(source, _join(keypath, key), "only with eye")
    if given == ["eye"]:
        if "target" not in data:
            _fail(source, _join(keypath, "target"), "missing (the point the eye looks at)")
        args = [_numbers(data[k], source, _join(keypath, k)) for k in ("eye", "target")]
        up = _numbers(data.get("up", [0.0, 1.0, 0.0]), source, _join(keypath, "up"))
        return look_at(*args, up)
    key = given[0]
    m = _numbers(data[key], source, _join(keypath, key))
    if m.shape != (4, 4):
        _fail(source, _join(keypath, key), f"expected a 4x4 matrix, got shape {m.shape}")
    if key == "matrix_world":
        try:
            m = np.array(view_matrix_from_blender(m.tolist()))
        except ValueError as e:
            _fail(source, _join(keypath, key), str(e).split(": ", 1)[-1])
    return Camera(m)


def _projection(data: dict, source, keypath: str) -> str:
    given = [k for k in ("fov_y", "K", "lens") if k in data]
    if len(given) != 1:
        _fail(source, keypath, "give the projection as one of: fov_y (vertical field of view, "
              "radians), K (3x3 intrinsics, pixels), lens (Blender's, mm, with optional "
              f"sensor_width, sensor_height, sensor_fit, shift_x, shift_y); got "
              f"{' and '.join(given) if given else 'none'}")
    if given != ["lens"]:
        for key in _BLENDER_KEYS[1:]:
            if key in data:
                _fail(source, _join(keypath, key), "only with lens (Blender's camera)")
    return given[0]


def camera_from_dict(data, *, source: str | None = None,
                     keypath: str = "camera") -> PerspectiveCamera:
    """A :class:`PerspectiveCamera` from a scene file's ``camera`` table (module docstring).

    ``width`` and ``height`` (pixels) are required; the view is ``eye`` + ``target`` (+ ``up``,
    :func:`difflight.look_at`), ``view_matrix`` (world to view) or ``matrix_world`` (a Blender
    camera object's, :func:`difflight.blender.view_matrix_from_blender`); the projection is
    ``fov_y`` (radians), ``K`` (:meth:`PerspectiveCamera.from_intrinsics`) or ``lens`` and the
    other Blender settings (:meth:`PerspectiveCamera.from_blender`). Errors name the key path
    (``camera.fov_y: expected an angle in (0, pi) radians, got 0.0``).
    """
    _table(data, source, keypath, _CAMERA_KEYS)
    width, height = (_pixels(data, k, source, keypath) for k in ("width", "height"))
    projection = _projection(data, source, keypath)
    try:
        view = _camera_view(data, source, keypath)
        if projection == "fov_y":
            return PerspectiveCamera(view, width, height,
                                     _numbers(data["fov_y"], source, _join(keypath, "fov_y")))
        if projection == "K":
            return PerspectiveCamera.from_intrinsics(
                view, _numbers(data["K"], source, _join(keypath, "K")), width, height)
        fit = data.get("sensor_fit", "AUTO")
        if fit not in SENSOR_FITS:
            _fail(source, _join(keypath, "sensor_fit"), f"expected one of {SENSOR_FITS}, got "
                                                        f"{fit!r}")
        numbers = {k: _numbers(data[k], source, _join(keypath, k))
                   for k in _BLENDER_KEYS if k in data and k != "sensor_fit"}
        for k, v in numbers.items():
            if v.ndim != 0:
                _fail(source, _join(keypath, k), f"expected a number, got shape {v.shape}")
        numbers = {k: float(v) for k, v in numbers.items()}
        return PerspectiveCamera.from_blender(view, width=width, height=height, sensor_fit=fit,
                                              **numbers)
    except SceneFileError:
        raise
    except (ValueError, TypeError) as e:
        m = _CAMERA_PREFIX.match(str(e))
        if m:
            _fail(source, _join(keypath, m[1]), m[2])
        _fail(source, keypath, str(e))


def camera_to_dict(camera) -> dict:
    """A ``camera`` table of ``camera`` (a :class:`PerspectiveCamera`, written as its
    ``view_matrix`` and ``K``, exactly), or of a table as :func:`camera_from_dict` takes it
    (validated, written with its own keys: a user's ``eye``/``fov_y`` stay readable)."""
    if isinstance(camera, PerspectiveCamera):
        return {"width": camera.width, "height": camera.height,
                "view_matrix": _exact(np.asarray(camera.view.view_matrix)),
                "K": _exact(np.asarray(camera.K))}
    if not isinstance(camera, dict):
        raise TypeError(f"camera_to_dict.camera: expected a PerspectiveCamera or a camera "
                        f"table, got {type(camera).__name__}")
    camera_from_dict(camera, source="camera_to_dict", keypath="camera")
    return {k: v if isinstance(v, (str, int)) else _exact(_numbers(v, None, k))
            for k, v in camera.items()}


def _mesh_to_dict(mesh) -> str | dict:
    """A ``mesh`` entry: a path (str / Path, written as given) or ``{file, shading, shadows}``
    (``None`` values dropped; only ``file`` left: written as the bare path)."""
    if isinstance(mesh, (str, Path)):
        mesh = {"file": mesh}
    if not isinstance(mesh, dict):
        raise TypeError(f"write_scene.mesh: expected a path or a table {{file, shading, "
                        f"shadows}}, got {type(mesh).__name__}")
    out = {k: (str(v) if k == "file" else v) for k, v in mesh.items() if v is not None}
    mesh_spec_from_dict(out, source="write_scene", keypath="mesh")
    return out["file"] if list(out) == ["file"] else out


# --------------------------------------------------------------------------------------------
# Scene -> dict
# --------------------------------------------------------------------------------------------


def _exact(a: np.ndarray):
    """Nested Python floats whose shortest decimal reproduces ``a``'s dtype exactly."""
    a = np.asarray(a)
    if a.dtype == np.float64:
        out = a.astype(np.float64)
    elif np.issubdtype(a.dtype, np.floating):  # float32/16: shortest repr of that dtype
        out = np.array([float(str(x)) for x in a.ravel()], np.float64).reshape(a.shape)
    else:
        out = a.astype(np.float64)
    return out.tolist()


def _all_same(a: np.ndarray) -> bool:
    """Every element bit-identical to the first (so -0.0 and 0.0 differ)."""
    a = np.ascontiguousarray(a)
    bits = a.view(f"u{a.itemsize}")
    return bool(np.all(bits == bits.reshape(-1)[0]))


def _compact(a: np.ndarray, field: str, count_field: str):
    """A light field (N, ...) written as compactly as the constructor's broadcasting allows.

    The field that sets the light count N is written (3,) for one light, else (N, 3). Others
    are written as a scalar if all values agree (colours and spot scalars only), as one row if
    all lights agree, else in full; the constructors broadcast them back to the same array.
    """
    a = np.asarray(a)
    if a.size == 0 or (field == count_field and a.shape[0] > 1):
        return _exact(a)
    if field not in _VECTOR_FIELDS and _all_same(a):
        return _exact(a.reshape(-1)[0])
    bits = np.ascontiguousarray(a).view(f"u{a.itemsize}")
    if np.all(bits == bits[:1]):
        return _exact(a[0])
    return _exact(a)


def _material_to_dict(material: Material, map_writer) -> dict:
    mat = {}
    for key in _MATERIAL_KEYS:
        v = getattr(material, key)
        if v is None:
            mat[key] = "albedo"
        elif np.ndim(v) >= 2 and map_writer is not None:
            mat[key] = {"file": str(map_writer(key, np.asarray(v)))}
        else:
            mat[key] = _exact(v)
    return mat


def _fog_to_dict(fog) -> dict:
    kind = _FOG_NAMES[type(fog)]
    out = {} if kind == "linear" else {"type": kind}
    out.update({k: _exact(getattr(fog, k)) for k in _FOGS[kind][1]})
    if fog.distance != "radial":
        out["distance"] = fog.distance
    return out


def scene_to_dict(scene: Scene, *, fit: dict | None = None, map_writer=None, camera=None,
                  mesh=None) -> dict:
    """The schema's dict of ``scene`` (JSON/TOML-ready: numbers, lists, strings, dicts).

    Per-pixel material maps (ndim >= 2) are inlined as nested lists, unless ``map_writer`` is
    given: then ``map_writer(field, array)`` must store the array and return the path string
    written as ``{"file": path}``. ``fit`` (``{"free": [...], "constraints": {...}}``, as from
    :func:`read_fit_spec`) adds those keys; ``camera`` (:func:`camera_to_dict`) and ``mesh``
    (a path, written as given, or ``{file, shading, shadows}``) add theirs.
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"scene_to_dict.scene: expected a Scene, got {type(scene).__name__}")
    out: dict = {"version": SCHEMA_VERSION,
                 "specular": "none" if scene.specular is None else scene.specular,
                 "global_ambient": _exact(scene.global_ambient)}
    if scene.convention != "lecture":
        out["convention"] = scene.convention
    if not scene.local_viewer:
        out["local_viewer"] = False
    if scene.two_sided:
        out["two_sided"] = True
    out["material"] = _material_to_dict(scene.material, map_writer)
    if scene.back_material is not None:
        out["back_material"] = _material_to_dict(scene.back_material, None)
    lights = []
    for light in scene.lights:
        kind = _LIGHT_NAMES.get(type(light))
        if kind is None:
            raise TypeError(f"scene_to_dict: light of type {type(light).__name__} has no "
                            "scene-file form")
        _, required, optional = _LIGHTS[kind]
        ld = {"type": kind}
        for key in required + optional:
            v = getattr(light, key)
            if v is not None:
                ld[key] = _compact(v, key, required[0])
        lights.append(ld)
    out["lights"] = lights
    if scene.fog is not None:
        out["fog"] = _fog_to_dict(scene.fog)
    if fit is not None:
        spec = fit_spec_from_dict(fit, scene)
        if spec["free"]:
            out["free"] = list(spec["free"])
        if spec["constraints"]:
            out["constraints"] = {p: {k: (b.tolist() if isinstance(b, np.ndarray) else b)
                                      for k, b in c.items()}
                                  for p, c in spec["constraints"].items()}
    if mesh is not None:
        out["mesh"] = _mesh_to_dict(mesh)
    if camera is not None:
        out["camera"] = camera_to_dict(camera)
    return out


# --------------------------------------------------------------------------------------------
# Free parameters
# --------------------------------------------------------------------------------------------

_PATH = re.compile(r"^(?:lights\[(?P<index>\d+)\]\.(?P<lfield>\w+)|material\.(?P<mfield>\w+)|"
                   r"fog\.(?P<ffield>\w+)|(?P<top>global_ambient))$")


def parameter_getter(path: str, scene: Scene | None = None):
    """A function ``scene -> array`` for a parameter path, usable with ``eqx.tree_at``.

    Paths: ``global_ambient``, ``material.<ka|kd|ks|shininess|emissive>``,
    ``fog.<color|near|far|density>``, ``lights[<i>].<field>``. With ``scene`` given, the path
    is checked against it (index in range, field exists for that light type, value not
    ``None``).
    """
    m = _PATH.match(path) if isinstance(path, str) else None
    if m is None:
        raise ValueError(f"{path!r}: not a parameter path (e.g. 'material.kd', "
                         "'lights[0].position', 'fog.near', 'global_ambient')")
    if m["top"]:
        getter = lambda s: s.global_ambient
    elif m["mfield"]:
        field = m["mfield"]
        if field not in _MATERIAL_KEYS:
            raise ValueError(f"{path}: unknown material field (expected one of: "
                             f"{', '.join(_MATERIAL_KEYS)})")
        getter = lambda s: getattr(s.material, field)
    elif m["ffield"]:
        field = m["ffield"]
        if field not in _FOG_FIELDS:
            raise ValueError(f"{path}: unknown fog field (expected one of: "
                             f"{', '.join(_FOG_FIELDS)})")
        getter = lambda s: getattr(s.fog, field)
    else:
        index, field = int(m["index"]), m["lfield"]
        all_fields = {f for _, req, opt in _LIGHTS.values() for f in req + opt}
        if field not in all_fields:
            raise ValueError(f"{path}: unknown light field (expected one of: "
                             f"{', '.join(sorted(all_fields))})")
        getter = lambda s: getattr(s.lights[index], field)
    if scene is not None:
        if m["ffield"] and scene.fog is None:
            raise ValueError(f"{path}: the scene has no fog")
        if m["ffield"] and not hasattr(scene.fog, m["ffield"]):
            raise ValueError(f"{path}: the scene's {type(scene.fog).__name__} has no "
                             f"{m['ffield']}")
        if m["index"] is not None:
            index, field = int(m["index"]), m["lfield"]
            if index >= len(scene.lights):
                raise ValueError(f"{path}: the scene has {len(scene.lights)} light(s)")
            light = scene.lights[index]
            kind = _LIGHT_NAMES.get(type(light), type(light).__name__)
            _, req, opt = _LIGHTS.get(kind, (None, (), ()))
            if field not in req + opt:
                raise ValueError(f"{path}: a {kind} light has no {field}")
        if getter(scene) is None:
            raise ValueError(f"{path}: is None in this scene (absent effect or K_d from the "
                             "G-buffer), so it cannot be fitted")
    return getter


def fit_spec_from_dict(data: dict, scene: Scene, *, source: str | None = None) -> dict:
    """Validate ``{"free": [paths], "constraints": {path: {"min": .., "max": ..}}}`` against
    ``scene``; return it normalised (``min``/``max`` as floats or float arrays)."""
    free = data.get("free", [])
    if not isinstance(free, list) or not all(isinstance(p, str) for p in free):
        _fail(source, "free", "expected a list of parameter paths such as \"material.kd\"")
    for i, p in enumerate(free):
        try:
            parameter_getter(p, scene)
        except ValueError as e:
            _fail(source, f"free[{i}]", str(e))
        if p in free[:i]:
            _fail(source, f"free[{i}]", f"{p!r} is listed twice")
    constraints = data.get("constraints", {})
    if not isinstance(constraints, dict):
        _fail(source, "constraints", f"expected a table of path = {{min, max}}, got "
                                     f"{_kind(constraints)}")
    out = {}
    for p, c in constraints.items():
        kp = f"constraints.{p}"
        if p not in free:
            _fail(source, kp, "constrains a parameter that is not in free")
        _table(c, source, kp, _CONSTRAINT_KEYS)
        bounds = {}
        for k in _CONSTRAINT_KEYS:
            if k in c:
                b = _numbers(c[k], source, f"{kp}.{k}")
                if not np.all(np.isfinite(b)):
                    _fail(source, f"{kp}.{k}", "must be finite")
                shape = np.shape(parameter_getter(p)(scene))
                try:
                    np.broadcast_to(b, shape)
                except ValueError:
                    _fail(source, f"{kp}.{k}", f"shape {b.shape} does not broadcast to the "
                                               f"parameter's shape {shape}")
                bounds[k] = float(b) if b.ndim == 0 else b
        if "min" in bounds and "max" in bounds and np.any(
                np.asarray(bounds["min"]) > np.asarray(bounds["max"])):
            _fail(source, f"{kp}.min", "must be <= max")
        out[p] = bounds
    return {"free": list(free), "constraints": out}


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


def _load(path: Path) -> dict:
    suffix = path.suffix.lower()
    if suffix not in (".json", ".toml"):
        raise SceneFileError(f"{path}: unsupported scene file type {suffix!r} (.json or .toml)")
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SceneFileError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SceneFileError(f"{path}: cannot read ({e})") from e
    if suffix == ".json":
        objects: list[_JsonObject] = []  # those with a repeated key

        def hook(pairs):
            obj = _JsonObject.of(pairs)
            if obj.duplicate is not None:
                objects.append(obj)
            return obj

        try:
            data = json.loads(text, object_pairs_hook=hook)
        except json.JSONDecodeError as e:
            raise SceneFileError(f"{path}: invalid JSON at line {e.lineno}, column {e.colno}: "
                                 f"{e.msg}") from None
        if objects:  # walk the parsed file (maybe large inline maps) only then
            raise SceneFileError(f"{path}: {_duplicate_key(data, '')}: duplicate key")
    else:
        tomllib = _tomllib()
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise SceneFileError(f"{path}: invalid TOML: {e}") from None
    if not isinstance(data, dict):
        raise SceneFileError(f"{path}: expected a table/object at the top, got {_kind(data)}")
    return data


class _JsonObject(dict):
    """A JSON object that remembers its first repeated key (``duplicate``), so that the key's
    path can be reported once the whole file is parsed (the parser's hook sees no path)."""

    duplicate: str | None = None

    @classmethod
    def of(cls, pairs):
        obj = cls(pairs)
        if len(obj) < len(pairs):
            keys = [k for k, _ in pairs]
            obj.duplicate = next(k for i, k in enumerate(keys) if k in keys[:i])
        return obj


def _duplicate_key(value, keypath: str) -> str | None:
    """The key path of the first repeated key in parsed JSON (outer objects first), or None."""
    if isinstance(value, _JsonObject):
        if value.duplicate is not None:
            return f"{keypath}.{value.duplicate}" if keypath else value.duplicate
        items = ((f"{keypath}.{k}" if keypath else k, v) for k, v in value.items())
    elif isinstance(value, list):
        items = ((f"{keypath}[{i}]", v) for i, v in enumerate(value))
    else:
        return None
    return next((d for kp, v in items if (d := _duplicate_key(v, kp))), None)


def _tomllib():
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        try:
            import tomli as tomllib
        except ModuleNotFoundError:
            raise SceneFileError("reading TOML needs Python >= 3.11 (tomllib) or the tomli "
                                 "package") from None
    return tomllib


def read_scene(path) -> Scene:
    """Read a ``.json`` or ``.toml`` scene file (schema in this module's docstring).

    The fit section (``free``, ``constraints``) is validated too; read it with
    :func:`read_fit_spec`. So are the ``mesh`` and ``camera`` entries (the mesh file is not
    read); read them with :func:`mesh_spec_from_dict` and :func:`camera_from_dict`.
    """
    path = Path(path)
    data = _load(path)
    scene = scene_from_dict(data, base_dir=path.parent, source=str(path))
    fit_spec_from_dict(data, scene, source=str(path))
    if "mesh" in data:
        mesh_spec_from_dict(data["mesh"], base_dir=path.parent, source=str(path))
    if "camera" in data:
        camera_from_dict(data["camera"], source=str(path))
    return scene


def read_fit_spec(path) -> dict:
    """The fit section of a scene file: ``{"free": [paths], "constraints": {path: bounds}}``.

    ``free`` keeps the file's order; ``constraints`` maps a free path to ``{"min": b, "max": b}``
    (either optional; ``b`` a float or an array that broadcasts to the parameter). Paths are
    checked against the file's scene; use :func:`parameter_getter` to reach them. A file
    without a ``free`` key gives ``{"free": [], "constraints": {}}``.
    """
    path = Path(path)
    data = _load(path)
    scene = scene_from_dict(data, base_dir=path.parent, source=str(path))
    return fit_spec_from_dict(data, scene, source=str(path))


def write_scene(path, scene: Scene, *, fit: dict | None = None, camera=None, mesh=None,
                overwrite: bool = False) -> None:
    """Write ``scene`` (and optionally ``fit``, ``camera``, ``mesh``: see :func:`scene_to_dict`)
    as ``.json`` or ``.toml``; atomic. A relative ``mesh`` path is relative to ``path``'s folder.

    Per-pixel material maps are written beside it as ``<stem>.<field>.npy`` and referenced by
    relative path. Refuses to replace any existing file unless ``overwrite``.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".json", ".toml"):
        raise ValueError(f"write_scene.path: expected a .json or .toml file, got {suffix!r}")
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists; pass overwrite=True (--overwrite) to replace it")
    maps = {}

    def map_writer(field, array):
        name = f"{path.stem}.{field}.npy"
        maps[path.parent / name] = array
        return name

    data = scene_to_dict(scene, fit=fit, map_writer=map_writer, camera=camera, mesh=mesh)
    if not overwrite:
        for target in maps:
            if target.exists():
                raise FileExistsError(f"{target}: exists; pass overwrite=True (--overwrite) to "
                                      "replace it")
    text = _dump_json(data) if suffix == ".json" else _dump_toml(data)
    for target, array in maps.items():
        with atomic_write(target, overwrite=overwrite) as tmp:
            with open(tmp, "wb") as f:
                np.save(f, array)
    with atomic_write(path, overwrite=overwrite) as tmp:
        tmp.write_text(text, encoding="utf-8")


# --------------------------------------------------------------------------------------------
# Emitters (JSON with one-line number lists; a small TOML writer for this schema)
# --------------------------------------------------------------------------------------------


def _is_numeric_list(v) -> bool:
    return isinstance(v, list) and all(
        isinstance(x, (int, float)) and not isinstance(x, bool) or _is_numeric_list(x) for x in v)


def _dump_json(data, indent: int = 0) -> str:
    pad = "  " * (indent + 1)
    if isinstance(data, dict):
        if not data:
            return "{}"
        items = [f"{pad}{json.dumps(k)}: {_dump_json(v, indent + 1)}" for k, v in data.items()]
        return "{\n" + ",\n".join(items) + "\n" + "  " * indent + "}"
    if isinstance(data, list) and data and not _is_numeric_list(data) \
            and not all(isinstance(x, str) for x in data):
        items = [pad + _dump_json(v, indent + 1) for v in data]
        return "[\n" + ",\n".join(items) + "\n" + "  " * indent + "]"
    return json.dumps(data, allow_nan=False)


_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.match(k) else _toml_str(k)


def _toml_str(s: str) -> str:
    return json.dumps(s, ensure_ascii=False).replace("\x7f", "\\u007f")


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        if isinstance(v, float) and not np.isfinite(v):
            raise ValueError(f"cannot write non-finite number {v!r}")
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _inline(v) -> bool:
    """Values written on one line: scalars, lists without tables, and small flat tables."""
    if isinstance(v, dict):
        return len(v) <= 2 and all(_inline(x) and not isinstance(x, dict) for x in v.values())
    if isinstance(v, list):
        return all(not isinstance(x, dict) for x in v) or not v
    return True


def _dump_toml(data: dict, prefix: str = "") -> str:
    """Key/values first, then tables and arrays of tables in the dict's order (valid TOML)."""
    lines, blocks = [], []
    for k, v in data.items():
        name = prefix + _toml_key(k)
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            blocks += [f"\n[[{name}]]\n" + _dump_toml(item, name + ".") for item in v]
        elif isinstance(v, dict) and not _inline(v):
            blocks.append(f"\n[{name}]\n" + _dump_toml(v, name + "."))
        else:
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    return "\n".join(lines) + ("\n" if lines else "") + "".join(blocks)
