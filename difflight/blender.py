"""Blender to difflight: units, lights and the camera, as pure functions.

This module imports nothing but :mod:`math` (not NumPy, not JAX, not the rest of difflight),
so ``scripts/blender_export.py`` loads it by path inside Blender's own Python, and Blender is
never a dependency of difflight. Every function returns plain Python numbers, lists and dicts:
the lights come as entries of a difflight scene file (``lights = [...]``, see
``difflight._scenefile``).

The conversions were measured against Cycles (Blender 5.0, CPU, a Lambertian Diffuse BSDF,
no bounces, 0.01 px pixel filter; ``tests/test_blender.py`` renders them again):

* a point light of power ``P`` watts and radius 0 gives difflight
  ``diffuse = specular = P / (4 pi^2)`` times its colour, with attenuation ``(0, 0, 1)``
  (``1 / d^2``): radiant intensity ``P / (4 pi)`` per steradian, times the Lambertian
  ``1 / pi``;
* a sun of strength ``S`` (W/m^2) gives a directional light of ``S / pi``, travelling along
  the sun object's local -Z axis;
* a spot light of power ``P`` has the point light's intensity ``P / (4 pi^2)`` on its axis
  (the cone does not concentrate the power); its cone of full angle ``spot_size`` and
  ``spot_blend`` b fades with Cycles' smoothstep ``s(x) = 3x^2 - 2x^3`` of
  ``x = (cos a - cos Phi) / ((1 - cos Phi) b)``, Phi = spot_size / 2: so difflight's outer
  half-angle is Phi, its inner half-angle Theta has ``cos Theta = cos Phi + (1 - cos Phi) b``,
  and the lecture's power law ``x^P`` fits the smoothstep with :data:`SPOT_FALLOFF`
  (least squares over x in [0, 1]); the two differ by at most :data:`SPOT_FALLOFF_ERROR` of
  the light's on-axis intensity;
* colours are linear RGB, as Blender stores them (scene-referred, before any view
  transform).
"""

from __future__ import annotations

import math

__all__ = [
    "POINT_SCALE",
    "SUN_SCALE",
    "SPOT_FALLOFF",
    "SPOT_FALLOFF_ERROR",
    "point_light_from_blender",
    "sun_light_from_blender",
    "spot_light_from_blender",
    "spot_cones",
    "cycles_spot_factor",
    "power_law_fit",
    "view_matrix_from_blender",
    "camera_matrix",
]

POINT_SCALE = 1.0 / (4.0 * math.pi**2)  # difflight intensity per watt of a point or spot light
SUN_SCALE = 1.0 / math.pi  # difflight intensity per W/m^2 of sun strength


def _smoothstep(x: float) -> float:
    x = min(max(x, 0.0), 1.0)
    return x * x * (3.0 - 2.0 * x)


def power_law_fit(samples: int = 501) -> tuple[float, float]:
    """The exponent P whose ``x^P`` best fits the smoothstep on [0, 1] (least squares over
    ``samples`` evenly spaced x, by golden-section search), and the largest ``|x^P - s(x)|``."""
    xs = [i / (samples - 1) for i in range(samples)]
    target = [_smoothstep(x) for x in xs]

    def loss(p):
        return sum((x**p - t) ** 2 for x, t in zip(xs, target, strict=True))

    lo, hi = 1.0, 4.0
    g = (math.sqrt(5.0) - 1.0) / 2.0
    for _ in range(60):
        a, b = hi - g * (hi - lo), lo + g * (hi - lo)
        lo, hi = (lo, b) if loss(a) < loss(b) else (a, hi)
    p = (lo + hi) / 2.0
    return p, max(abs(x**p - t) for x, t in zip(xs, target, strict=True))


SPOT_FALLOFF, SPOT_FALLOFF_ERROR = power_law_fit()


def _vector(v, name: str, n: int = 3) -> list[float]:
    try:
        out = [float(x) for x in v]
    except TypeError:
        raise TypeError(f"{name}: expected {n} numbers, got {v!r}") from None
    if len(out) != n or not all(math.isfinite(x) for x in out):
        raise ValueError(f"{name}: expected {n} finite numbers, got {v!r}")
    return out


def _scalar(v, name: str, low: float = 0.0, high: float = math.inf) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) and not hasattr(v, "__float__"):
        raise TypeError(f"{name}: expected a number, got {v!r}")
    x = float(v)
    if not (low <= x <= high) or not math.isfinite(x):
        raise ValueError(f"{name}: expected a finite number in [{low}, {high}], got {v!r}")
    return x


def _intensity(scale: float, color, name: str) -> list[float]:
    rgb = _vector(color, name)
    if min(rgb) < 0:
        raise ValueError(f"{name}: colours must be >= 0, got {color!r}")
    return [scale * c for c in rgb]


def point_light_from_blender(power, location, color=(1.0, 1.0, 1.0)) -> dict:
    """A Blender point light (``power`` W, radius 0, at ``location``, linear RGB ``color``)
    as a difflight scene-file light: ``diffuse = specular = P / (4 pi^2) * color``,
    attenuation ``(0, 0, 1)``, no ambient."""
    i = _intensity(_scalar(power, "point_light_from_blender.power") * POINT_SCALE, color,
                   "point_light_from_blender.color")
    return {"type": "point", "position": _vector(location, "point_light_from_blender.location"),
            "ambient": 0.0, "diffuse": i, "specular": list(i), "attenuation": [0.0, 0.0, 1.0]}


def sun_light_from_blender(strength, direction, color=(1.0, 1.0, 1.0)) -> dict:
    """A Blender sun (``strength`` W/m^2, shining along ``direction``, its object's local -Z,
    linear RGB ``color``) as a difflight directional light of ``S / pi * color``."""
    i = _intensity(_scalar(strength, "sun_light_from_blender.strength") * SUN_SCALE, color,
                   "sun_light_from_blender.color")
    d = _vector(direction, "sun_light_from_blender.direction")
    if not any(d):
        raise ValueError("sun_light_from_blender.direction: must not be zero")
    return {"type": "directional", "direction": d, "ambient": 0.0, "diffuse": i,
            "specular": list(i)}


def spot_cones(spot_size, spot_blend) -> tuple[float, float]:
    """Blender's ``spot_size`` (full cone angle, radians) and ``spot_blend`` (0-1) as
    difflight's ``(inner_angle, outer_angle)`` half-angles (see the module docstring)."""
    size = _scalar(spot_size, "spot_cones.spot_size", 0.0, math.pi)
    blend = _scalar(spot_blend, "spot_cones.spot_blend", 0.0, 1.0)
    outer = size / 2.0
    cos_inner = math.cos(outer) + (1.0 - math.cos(outer)) * blend
    return math.acos(min(cos_inner, 1.0)), outer


def cycles_spot_factor(cos_angle: float, spot_size, spot_blend) -> float:
    """Cycles' spot cone factor at ``cos_angle`` from the axis: 0 outside the cone, the
    smoothstep across the blend, 1 inside (what :func:`spot_cones` and :data:`SPOT_FALLOFF`
    approximate)."""
    cos_outer = math.cos(spot_size / 2.0)
    width = (1.0 - cos_outer) * spot_blend
    if cos_angle <= cos_outer:
        return 0.0
    return 1.0 if width == 0 else _smoothstep((cos_angle - cos_outer) / width)


def spot_light_from_blender(power, location, direction, spot_size, spot_blend,
                            color=(1.0, 1.0, 1.0)) -> dict:
    """A Blender spot light (``power`` W, radius 0, cone ``spot_size`` radians full angle,
    ``spot_blend``, pointing along ``direction``, its object's local -Z) as a difflight spot
    light: the point light's intensity, half-angles from :func:`spot_cones` and
    ``falloff = SPOT_FALLOFF`` (with ``spot_blend = 0`` the cone is hard and falloff 0)."""
    i = _intensity(_scalar(power, "spot_light_from_blender.power") * POINT_SCALE, color,
                   "spot_light_from_blender.color")
    inner, outer = spot_cones(spot_size, spot_blend)
    d = _vector(direction, "spot_light_from_blender.direction")
    if not any(d):
        raise ValueError("spot_light_from_blender.direction: must not be zero")
    return {"type": "spot", "position": _vector(location, "spot_light_from_blender.location"),
            "direction": d, "inner_angle": inner, "outer_angle": outer,
            "falloff": SPOT_FALLOFF if spot_blend > 0 else 0.0, "ambient": 0.0,
            "diffuse": i, "specular": list(i), "attenuation": [0.0, 0.0, 1.0]}


def view_matrix_from_blender(matrix_world) -> list[list[float]]:
    """The 4x4 view matrix (world to view: x right, y up, looking down -z, as Blender's camera
    and OpenGL) of a camera whose object has ``matrix_world`` (4x4, rows): the inverse of its
    rigid part (any object scale is dropped, as it does not change what the camera sees)."""
    m = [_vector(row, "view_matrix_from_blender.matrix_world", 4) for row in matrix_world]
    if len(m) != 4:
        raise ValueError("view_matrix_from_blender.matrix_world: expected 4 rows")
    cols = [[m[r][c] for r in range(3)] for c in range(3)]
    norms = [math.sqrt(sum(x * x for x in col)) for col in cols]
    if min(norms) == 0:
        raise ValueError("view_matrix_from_blender.matrix_world: singular rotation block")
    rot = [[cols[c][r] / norms[c] for c in range(3)] for r in range(3)]  # R (world <- camera)
    t = [m[r][3] for r in range(3)]
    rt = [[rot[c][r] for c in range(3)] for r in range(3)]  # R^T
    tt = [-sum(rt[r][k] * t[k] for k in range(3)) for r in range(3)]
    return [rt[0] + [tt[0]], rt[1] + [tt[1]], rt[2] + [tt[2]], [0.0, 0.0, 0.0, 1.0]]


def camera_matrix(intrinsics: dict) -> list[list[float]]:
    """The 3x3 pinhole matrix K of a perspective Blender camera: pixel ``(u, v) ~ K (x, -y,
    -z)`` for a view-space point (x, y, z), u right and v DOWN from the image's top-left
    corner (pixel centres at +0.5), as Blender renders it.

    ``intrinsics``: ``lens`` (mm), ``sensor_width``, ``sensor_height`` (mm), ``sensor_fit``
    (``"AUTO"``: the width spans the larger side; ``"HORIZONTAL"``, ``"VERTICAL"``),
    ``shift_x``, ``shift_y`` (fractions of the fitted side), ``resolution``
    ``[width, height]`` in pixels (after the percentage) and ``pixel_aspect`` ``[x, y]`` (as
    written by ``scripts/blender_export.py``).
    """
    if intrinsics.get("type", "PERSP") != "PERSP":
        raise ValueError(f"camera_matrix.intrinsics: a perspective camera only, got type "
                         f"{intrinsics.get('type')!r}")
    w, h = _vector(intrinsics["resolution"], "camera_matrix.resolution", 2)
    ax, ay = _vector(intrinsics.get("pixel_aspect", (1.0, 1.0)), "camera_matrix.pixel_aspect", 2)
    fit = intrinsics.get("sensor_fit", "AUTO")
    if fit == "AUTO":  # sensor_width spans the larger side
        sensor, view = float(intrinsics["sensor_width"]), max(w * ax, h * ay)
    elif fit == "HORIZONTAL":
        sensor, view = float(intrinsics["sensor_width"]), w * ax
    elif fit == "VERTICAL":
        sensor, view = float(intrinsics["sensor_height"]), h * ay
    else:
        raise ValueError(f"camera_matrix.sensor_fit: expected AUTO, HORIZONTAL or VERTICAL, "
                         f"got {fit!r}")
    f = float(intrinsics["lens"]) / sensor * view  # in aspect-corrected pixels
    # a shift moves the view (right, up), so the image centre's ray moves left and down
    cx = w / 2.0 - float(intrinsics.get("shift_x", 0.0)) * view / ax
    cy = h / 2.0 + float(intrinsics.get("shift_y", 0.0)) * view / ay
    return [[f / ax, 0.0, cx], [0.0, f / ay, cy], [0.0, 0.0, 1.0]]
