"""An independent float64 NumPy implementation of the whole lighting equation.

This module is the test-suite's second opinion on ``difflight.shade``. It follows the formulas of
``docs/API_SPEC.md`` (sections IV-VI of the CS300 lighting lecture) literally, in float64, and
shares no code with the library: it imports neither ``difflight`` nor ``jax``.

Scenes are plain dictionaries::

    scene = {
        "lights": [  # order kept; each light dict may hold N lights along a leading axis
            {"type": "point", "position": (N, 3), "ambient": c, "diffuse": c, "specular": c,
             "attenuation": (N, 3) | (3,) | None},
            {"type": "directional", "direction": (N, 3), "ambient": c, "diffuse": c, "specular": c},
            {"type": "spot", "position": (N, 3), "direction": (N, 3), "inner_angle": (N,),
             "outer_angle": (N,), "falloff": (N,), "ambient": c, "diffuse": c, "specular": c,
             "attenuation": ... | None},
        ],
        "material": {"ka": m, "kd": m | None, "ks": m, "shininess": s, "emissive": m},
        "global_ambient": scalar | (3,),
        "fog": {"color": (3,), "near": float, "far": float} | None,
        "specular": "blinn" | "phong" | None,
    }
    gbuffer = {"normal": (..., 3), "position": (..., 3), "albedo": (..., 3) | None,
               "mask": (...) bool | None}

where a colour ``c`` is a scalar, (3,) or (N, 3), a material field ``m`` broadcasts against (..., 3)
(scalar, (3,), (H, W, 1), (H, W, 3)) and the shininess ``s`` against (..., 1).

The module also holds a seeded random-scene generator (``random_case``) whose scenes exercise
every light type, several lights per type, attenuation on and off, fog on and off, both specular
models and per-pixel material maps, at generic points: every kink and jump of the equation
(N.L = 0, the cone edges, the attenuation clamp, the fog ramp ends) is kept at least ``margin``
away from every pixel, so that float32 rounding and finite-difference steps never cross one.
"""

from __future__ import annotations

import numpy as np

SPECULAR_MODELS = ("blinn", "phong", None)


# --------------------------------------------------------------------------------------------
# small helpers
# --------------------------------------------------------------------------------------------


def _f64(x):
    return np.asarray(x, dtype=np.float64)


def normalize(v):
    """v / |v| along the last axis; the zero vector maps to the zero vector."""
    v = _f64(v)
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    safe = np.where(n > 0, n, 1.0)
    return np.where(n > 0, v / safe, 0.0)


def dot(a, b):
    """Dot product over the last axis, keeping it: (..., 3), (..., 3) -> (..., 1)."""
    return np.sum(_f64(a) * _f64(b), axis=-1, keepdims=True)


def light_count(light):
    """Number of lights N held by a light dict (the longest leading axis among its fields)."""
    n = 1
    for key in ("position", "direction"):
        if key in light and np.ndim(light[key]) == 2:
            n = max(n, np.shape(light[key])[0])
    for key in ("ambient", "diffuse", "specular", "attenuation"):
        if light.get(key) is not None and np.ndim(light[key]) == 2:
            n = max(n, np.shape(light[key])[0])
    for key in ("inner_angle", "outer_angle", "falloff"):
        if key in light and np.ndim(light[key]) == 1:
            n = max(n, np.shape(light[key])[0])
    return n


def split_lights(light):
    """Yield one dict per light, with vectors (3,), colours (3,), angles scalar."""
    n = light_count(light)
    for i in range(n):
        one = {"type": light["type"]}
        for key in ("position", "direction"):
            if key in light:
                one[key] = np.broadcast_to(_f64(light[key]), (n, 3))[i]
        for key in ("ambient", "diffuse", "specular"):
            c = _f64(light[key])
            if c.ndim == 0:
                c = np.full(3, float(c))
            one[key] = np.broadcast_to(c, (n, 3))[i]
        if "attenuation" in light:
            att = light["attenuation"]
            one["attenuation"] = None if att is None else np.broadcast_to(_f64(att), (n, 3))[i]
        for key in ("inner_angle", "outer_angle", "falloff"):
            if key in light:
                one[key] = float(np.broadcast_to(_f64(light[key]), (n,))[i])
        yield one


def all_single_lights(scene):
    for light in scene["lights"]:
        yield from split_lights(light)


def _as_rgb(x):
    x = _f64(x)
    return np.full(3, float(x)) if x.ndim == 0 else x


def _kd(scene, gbuffer):
    kd_mat = scene["material"].get("kd")
    albedo = gbuffer.get("albedo")
    if (kd_mat is None) == (albedo is None):
        raise ValueError("exactly one of material['kd'] and gbuffer['albedo'] must be given")
    return _f64(kd_mat) if kd_mat is not None else _f64(albedo)


# --------------------------------------------------------------------------------------------
# the terms, per single light, per pixel
# --------------------------------------------------------------------------------------------


def light_geometry(light, position):
    """(to_light L (..., 3), distance d (..., 1) or None) for one light at pixels ``position``."""
    if light["type"] == "directional":
        to_light = -normalize(light["direction"])
        return np.broadcast_to(to_light, position.shape), None
    offset = light["position"] - position
    return normalize(offset), np.linalg.norm(offset, axis=-1, keepdims=True)


def attenuation_factor(light, distance):
    """Att = min(1 / (c1 + c2 d + c3 d^2), 1); 1 for directional lights or attenuation None."""
    if light["type"] == "directional" or light.get("attenuation") is None:
        return np.ones_like(distance) if distance is not None else 1.0
    c1, c2, c3 = light["attenuation"]
    return np.minimum(1.0 / (c1 + c2 * distance + c3 * distance**2), 1.0)


def cos_alpha(light, position):
    """cos(a) = normalize(axis) . normalize(p - light_pos), (..., 1)."""
    return dot(normalize(light["direction"]), normalize(position - light["position"]))


def spotlight_factor(light, position):
    """1 inside the inner cone, 0 outside the outer cone and
    ((cos a - cos Phi) / (cos Theta - cos Phi))^P between; 1 for point and directional lights.
    Theta == Phi: lit iff cos a >= cos Phi."""
    if light["type"] != "spot":
        return 1.0
    ca = cos_alpha(light, position)
    cos_theta = np.cos(light["inner_angle"])
    cos_phi = np.cos(light["outer_angle"])
    inside = ca >= cos_theta
    outside = ca <= cos_phi
    between = ~inside & ~outside
    width = cos_theta - cos_phi if cos_theta != cos_phi else 1.0
    ratio = np.where(between, (ca - cos_phi) / width, 0.5)
    return np.where(inside, 1.0, np.where(outside, 0.0, np.power(ratio, light["falloff"])))


def specular_factor(model, normal, to_light, to_eye, shininess):
    """Phong max(R.V, 0)^ns, R = 2 (N.L) N - L; Blinn max(N.H, 0)^ns, H = normalize(L + V);
    0 where N.L <= 0; 0^0 = 1."""
    n_dot_l = dot(normal, to_light)
    if model is None:
        return np.zeros_like(n_dot_l)
    if model == "phong":
        reflected = 2.0 * n_dot_l * normal - to_light
        base = np.maximum(dot(reflected, to_eye), 0.0)
    elif model == "blinn":
        half_vector = normalize(to_light + to_eye)
        base = np.maximum(dot(normal, half_vector), 0.0)
    else:
        raise ValueError(f"unknown specular model {model!r}")
    return np.where(n_dot_l > 0, np.power(base, shininess), 0.0)


def fog_factor(fog, position, eye):
    """S = clip((far - |v|) / (far - near), 0, 1); far == near: S = 1 if |v| < far else 0."""
    dist = np.linalg.norm(position - eye, axis=-1, keepdims=True)
    near, far = float(fog["near"]), float(fog["far"])
    if far == near:
        return np.where(dist < far, 1.0, 0.0)
    return np.clip((far - dist) / (far - near), 0.0, 1.0)


# --------------------------------------------------------------------------------------------
# the whole equation
# --------------------------------------------------------------------------------------------


def shade_reference(scene, gbuffer, eye=(0.0, 0.0, 0.0), visibility=None):
    """I_final = S I_local + (1 - S) I_fog, with
    I_local = Ke + Ga Ka
              + sum_i [Att_i Ia_i Ka + Att_i V_i Spot_i (Id_i Kd max(N.L, 0) + Is_i Ks spec_i)]
    and masked pixels set to 0 (or to the fog colour). ``visibility``: None (V = 1) or one
    (*b) array per single light, in the order of ``all_single_lights``. Returns float64
    (..., 3)."""
    eye = _f64(eye)
    with np.errstate(all="ignore"):  # masked pixels may hold NaN / Inf
        normal = normalize(gbuffer["normal"])
        position = _f64(gbuffer["position"])
        if normal.shape != position.shape or normal.shape[-1] != 3:
            raise ValueError(f"normal {normal.shape} and position {position.shape} differ")
        mat = scene["material"]
        ka = _f64(mat["ka"])
        kd = _kd(scene, gbuffer)
        ks = _f64(mat["ks"])
        ns = _f64(mat["shininess"])
        ke = _f64(mat.get("emissive", 0.0))
        model = scene.get("specular", "blinn")
        to_eye = normalize(eye - position)

        total = np.broadcast_to(ke + _as_rgb(scene["global_ambient"]) * ka, position.shape)
        total = np.array(total, dtype=np.float64)
        for k, light in enumerate(all_single_lights(scene)):
            vis = 1.0 if visibility is None else _f64(visibility[k])[..., None]
            to_light, distance = light_geometry(light, position)
            att = attenuation_factor(light, distance)
            spot = spotlight_factor(light, position)
            n_dot_l = dot(normal, to_light)
            diffuse = light["diffuse"] * kd * np.maximum(n_dot_l, 0.0)
            spec = light["specular"] * ks * specular_factor(model, normal, to_light, to_eye, ns)
            total = total + att * light["ambient"] * ka + att * vis * spot * (diffuse + spec)

        fog = scene.get("fog")
        if fog is not None:
            s = fog_factor(fog, position, eye)
            fog_color = _as_rgb(fog["color"])
            total = s * total + (1.0 - s) * fog_color
            background = np.broadcast_to(fog_color, position.shape)
        else:
            background = np.zeros(position.shape)
        mask = gbuffer.get("mask")
        if mask is not None:
            total = np.where(np.asarray(mask, dtype=bool)[..., None], total, background)
        return np.array(np.broadcast_to(total, position.shape), dtype=np.float64)


# --------------------------------------------------------------------------------------------
# distances to the kinks of the equation, per pixel
# --------------------------------------------------------------------------------------------


def kink_distance(scene, gbuffer, eye=(0.0, 0.0, 0.0)):
    """Per pixel (...,), the smallest distance of any quantity to a kink or jump of the equation:
    N.L to 0 (spec jumps there), R.V or N.H to 0, cos a to cos Theta / cos Phi, the attenuation
    denominator to 1, |v| to near / far."""
    eye = _f64(eye)
    normal = normalize(gbuffer["normal"])
    position = _f64(gbuffer["position"])
    to_eye = normalize(eye - position)
    model = scene.get("specular", "blinn")
    dists = []
    for light in all_single_lights(scene):
        to_light, distance = light_geometry(light, position)
        n_dot_l = dot(normal, to_light)
        dists.append(np.abs(n_dot_l))
        if model == "phong":
            reflected = 2.0 * n_dot_l * normal - to_light
            dists.append(np.abs(dot(reflected, to_eye)))
        elif model == "blinn":
            dists.append(np.abs(dot(normal, normalize(to_light + to_eye))))
        if light["type"] != "directional" and light.get("attenuation") is not None:
            c1, c2, c3 = light["attenuation"]
            dists.append(np.abs(c1 + c2 * distance + c3 * distance**2 - 1.0))
        if light["type"] == "spot":
            ca = cos_alpha(light, position)
            dists.append(np.abs(ca - np.cos(light["inner_angle"])))
            dists.append(np.abs(ca - np.cos(light["outer_angle"])))
    fog = scene.get("fog")
    if fog is not None:
        dist = np.linalg.norm(position - eye, axis=-1, keepdims=True)
        dists.append(np.abs(dist - fog["near"]))
        dists.append(np.abs(dist - fog["far"]))
    if not dists:
        return np.full(position.shape[:-1], np.inf)
    return np.min(np.concatenate(dists, axis=-1), axis=-1)


# --------------------------------------------------------------------------------------------
# random scenes
# --------------------------------------------------------------------------------------------


def _random_pixels(rng, shape, eye):
    """Positions in front of the eye (view-space z in -6..-3) and normals roughly facing it."""
    h, w = shape
    u, v = np.meshgrid(np.linspace(-1, 1, w), np.linspace(-1, 1, h))
    depth = rng.uniform(3.0, 6.0, size=shape)
    local = np.stack([0.35 * u * depth, 0.35 * v * depth, -depth], axis=-1)
    position = eye + local
    to_eye = normalize(-local)
    normal = normalize(to_eye + 0.6 * rng.normal(size=local.shape))
    normal = normal * rng.uniform(0.5, 2.0, size=shape + (1,))  # not unit: shade normalises
    return normal, position


def random_gbuffer(rng, shape=(8, 8), *, eye=(0.0, 0.0, 0.0), albedo=False, mask_fraction=0.15):
    """A random G-buffer dict: normals (not unit), positions in front of the eye, mask."""
    eye = _f64(eye)
    normal, position = _random_pixels(rng, shape, eye)
    mask = rng.uniform(size=shape) >= mask_fraction
    mask.flat[0] = True
    return {
        "normal": normal,
        "position": position,
        "albedo": rng.uniform(0.2, 0.9, size=shape + (3,)) if albedo else None,
        "mask": mask,
    }


def _colours(rng, n, lo, hi, form):
    if form == "scalar":
        return float(rng.uniform(lo, hi))
    if form == "rgb":
        return rng.uniform(lo, hi, size=3)
    return rng.uniform(lo, hi, size=(n, 3))


def _attenuation(rng, n):
    return np.stack(
        [rng.uniform(0.05, 0.5, n), rng.uniform(0.0, 0.2, n), rng.uniform(0.0, 0.05, n)], axis=-1
    )


def _random_lights(rng, gbuffer, eye, *, point, directional, spot, attenuation):
    """Lists of light dicts. ``point``/``directional``/``spot`` are tuples of module sizes (one
    dict per entry, N lights each). attenuation: "on", "off" or "mixed" (alternating by module)."""
    lights = []
    forms = ("full", "rgb", "scalar")

    def att_for(k, n):
        on = attenuation == "on" or (attenuation == "mixed" and k % 2 == 0)
        return _attenuation(rng, n) if on else None

    for k, n in enumerate(point):
        pos = np.empty((n, 3))
        for i in range(n):
            if (i + k) % 2 == 0:  # in front of the surfaces, near the camera
                pos[i] = [rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-2.0, 0.5)]
            else:  # behind the surfaces: lights many pixels from the back
                pos[i] = [rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-9.0, -7.0)]
        lights.append({
            "type": "point",
            "position": eye + pos,
            "ambient": _colours(rng, n, 0.0, 0.2, forms[k % 3]),
            "diffuse": _colours(rng, n, 0.3, 1.0, "full"),
            "specular": _colours(rng, n, 0.2, 1.0, forms[(k + 1) % 3]),
            "attenuation": att_for(k, n),
        })
    for k, n in enumerate(directional):
        d = np.empty((n, 3))
        for i in range(n):
            if i % 2 == 0:  # travelling into the scene, roughly along -z
                d[i] = [rng.uniform(-0.6, 0.6), rng.uniform(-0.6, 0.6), -1.0]
            else:  # anywhere: many pixels back-facing
                d[i] = normalize(rng.normal(size=3))
        d *= rng.uniform(0.5, 2.0, size=(n, 1))  # not unit: shade normalises
        lights.append({
            "type": "directional",
            "direction": d,
            "ambient": _colours(rng, n, 0.0, 0.2, forms[(k + 2) % 3]),
            "diffuse": _colours(rng, n, 0.3, 1.0, "full"),
            "specular": _colours(rng, n, 0.2, 1.0, "full"),
        })
    position = gbuffer["position"].reshape(-1, 3)[gbuffer["mask"].reshape(-1)]
    for k, n in enumerate(spot):
        pos = np.stack(
            [rng.uniform(-1.5, 1.5, n), rng.uniform(-1.5, 1.5, n), rng.uniform(-1.0, 0.5, n)], -1
        )
        target = position[rng.integers(0, len(position), n)]
        axis = (target - eye - pos) * rng.uniform(0.5, 2.0, size=(n, 1))
        inner = rng.uniform(0.1, 0.25, n)
        outer = inner + rng.uniform(0.1, 0.3, n)
        lights.append({
            "type": "spot",
            "position": eye + pos,
            "direction": axis,
            "inner_angle": inner,
            "outer_angle": outer,
            "falloff": rng.uniform(1.0, 3.0, n),
            "ambient": _colours(rng, n, 0.0, 0.2, forms[k % 3]),
            "diffuse": _colours(rng, n, 0.5, 1.5, "full"),
            "specular": _colours(rng, n, 0.2, 1.0, "full"),
            "attenuation": att_for(k, n),
        })
    return lights


def _random_material(rng, shape, *, maps, kd_in_gbuffer):
    if maps:
        mat = {
            "ka": rng.uniform(0.0, 0.5, size=shape + (3,)),
            "kd": rng.uniform(0.2, 0.9, size=shape + (3,)),
            "ks": rng.uniform(0.1, 0.6, size=shape + (1,)),
            "shininess": rng.uniform(2.0, 40.0, size=shape + (1,)),
            "emissive": rng.uniform(0.0, 0.1, size=shape + (3,)),
        }
    else:
        mat = {
            "ka": rng.uniform(0.0, 0.5, size=3),
            "kd": float(rng.uniform(0.2, 0.9)),
            "ks": rng.uniform(0.1, 0.6, size=3),
            "shininess": float(rng.uniform(2.0, 40.0)),
            "emissive": rng.uniform(0.0, 0.1, size=3),
        }
    if kd_in_gbuffer:
        mat["kd"] = None
    return mat


def coverage(scene, gbuffer, eye=(0.0, 0.0, 0.0)):
    """Counts over unmasked pixels of the regimes each light and the fog put them in."""
    eye = _f64(eye)
    mask = gbuffer["mask"]
    normal = normalize(gbuffer["normal"])[mask]
    position = _f64(gbuffer["position"])[mask]
    out = {"lights": []}
    for light in all_single_lights(scene):
        to_light, distance = light_geometry(light, position)
        n_dot_l = dot(normal, to_light)[..., 0]
        info = {"type": light["type"], "lit": int(np.sum(n_dot_l > 0)),
                "back": int(np.sum(n_dot_l < 0))}
        if light["type"] != "directional" and light.get("attenuation") is not None:
            c1, c2, c3 = light["attenuation"]
            den = (c1 + c2 * distance + c3 * distance**2)[..., 0]
            info["clamped"] = int(np.sum(den < 1.0))
            info["unclamped"] = int(np.sum(den > 1.0))
        if light["type"] == "spot":
            ca = cos_alpha(light, position)[..., 0]
            ct, cp = np.cos(light["inner_angle"]), np.cos(light["outer_angle"])
            info["inner"] = int(np.sum(ca > ct))
            info["between"] = int(np.sum((ca < ct) & (ca > cp) & (n_dot_l > 0)))
            info["outer"] = int(np.sum(ca < cp))
        out["lights"].append(info)
    fog = scene.get("fog")
    if fog is not None:
        dist = np.linalg.norm(position - eye, axis=-1)
        out["fog"] = {"near_side": int(np.sum(dist < fog["near"])),
                      "ramp": int(np.sum((dist > fog["near"]) & (dist < fog["far"]))),
                      "far_side": int(np.sum(dist > fog["far"]))}
    return out


def _covered(cov):
    back = clamped = attenuated = 0
    for info in cov["lights"]:
        back += info["back"] > 0
        clamped += info.get("clamped", 0) > 0
        attenuated += "clamped" in info
        if info["lit"] == 0:
            return False
        if "unclamped" in info and info["unclamped"] == 0:
            return False
        if info["type"] == "spot" and min(info["inner"], info["between"], info["outer"]) == 0:
            return False
    if cov["lights"] and back == 0:
        return False
    if attenuated and clamped == 0:
        return False
    if "fog" in cov and min(cov["fog"].values()) == 0:
        return False
    return True


def random_case(
    seed_or_rng,
    shape=(8, 8),
    *,
    specular="blinn",
    fog=True,
    attenuation="mixed",
    maps=True,
    kd_in_gbuffer=False,
    point=(2, 1),
    directional=(2,),
    spot=(2, 1),
    eye=(0.0, 0.0, 0.0),
    margin=2e-3,
    max_tries=200,
):
    """A random (scene, gbuffer) pair of dicts at a generic point.

    Every light module of ``point``/``directional``/``spot`` (tuples of module sizes) lights some
    unmasked pixel; some pixel-light pairs are back-facing; every spot light has pixels inside its
    inner cone, between the cones (and front-facing) and outside its outer cone; every attenuated
    light has unclamped pixels and some attenuated light clamps somewhere; fog has pixels before
    ``near``, on the ramp and beyond ``far``. No unmasked pixel is within ``margin`` of a kink
    (see ``kink_distance``).
    """
    rng = seed_or_rng if isinstance(seed_or_rng, np.random.Generator) else np.random.default_rng(
        seed_or_rng
    )
    if specular not in SPECULAR_MODELS:
        raise ValueError(f"unknown specular model {specular!r}")
    eye = _f64(eye)
    for _ in range(max_tries):
        gbuffer = random_gbuffer(rng, shape, eye=eye, albedo=kd_in_gbuffer)
        lights = _random_lights(
            rng, gbuffer, eye, point=point, directional=directional, spot=spot,
            attenuation=attenuation,
        )
        scene = {
            "lights": lights,
            "material": _random_material(rng, shape, maps=maps, kd_in_gbuffer=kd_in_gbuffer),
            "global_ambient": rng.uniform(0.0, 0.2, size=3),
            "fog": None,
            "specular": specular,
        }
        if fog:
            near = rng.uniform(3.4, 4.4)
            scene["fog"] = {"color": rng.uniform(0.3, 0.8, size=3), "near": near,
                            "far": near + rng.uniform(1.5, 2.5)}
        # move pixels off the kinks: resample the offending ones (normal and position together)
        for _ in range(100):
            bad = (kink_distance(scene, gbuffer, eye) < margin) & gbuffer["mask"]
            if not bad.any():
                break
            normal, position = _random_pixels(rng, shape, eye)
            gbuffer["normal"] = np.where(bad[..., None], normal, gbuffer["normal"])
            gbuffer["position"] = np.where(bad[..., None], position, gbuffer["position"])
        else:
            continue
        if _covered(coverage(scene, gbuffer, eye)):
            return scene, gbuffer
    raise RuntimeError("could not generate a covered random scene; loosen the options")


def as_float32(tree):
    """The same dict tree with every float array rounded to float32 (then held as float64), so the
    reference can be evaluated on exactly the inputs a float32 library run sees."""
    if isinstance(tree, dict):
        return {k: as_float32(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return type(tree)(as_float32(v) for v in tree)
    if isinstance(tree, (float, np.floating)) or (
        isinstance(tree, np.ndarray) and np.issubdtype(tree.dtype, np.floating)
    ):
        return np.asarray(tree, dtype=np.float32).astype(np.float64)
    return tree


def pixel_conditioning(jac, mask):
    """Per pixel of a per-pixel fit (``fit_maps``): the smallest singular value of its
    relative-Jacobian block and the number of images that see it lit. ``jac`` (n_images, H, W,
    3, k): the images' derivatives along the pixel's k scaled channels; ``mask`` (H, W).
    Returns ``(sigma_min, lit)`` (H, W), 0 off the mask."""
    h, w = jac.shape[1:3]
    blocks = jac.transpose(1, 2, 0, 3, 4).reshape(h, w, -1, jac.shape[-1])
    sigma = np.linalg.svd(blocks, compute_uv=False)[..., -1]
    lit = (np.linalg.norm(jac, axis=(3, 4)) > 1e-3).sum(axis=0)
    valid = np.asarray(mask)
    return np.where(valid, sigma, 0.0), np.where(valid, lit, 0)
