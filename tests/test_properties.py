"""Property tests (hypothesis) of the forward model over random scenes with extreme ranges.

Every scene has the same structure (two attenuated point lights in one module, a directional
light, an attenuated spot light; fog on or off; Blinn-Phong or Phong) so that each structure
compiles once; hypothesis draws the VALUES, including the hard ones of issue 4: light distances
0 and 1e-6 .. 1e6 from a sample, intensities 0 and 1e-30 .. 1e6, shininess 0, 0.5, 1, 1e4,
zero-width cones and cones up to pi, falloff 0 / (0, 1) / > 1, attenuation coefficients 0 and
up to 1e30, fog ramps from 0 (a step) to 1e-9 and wider, zero normals, normals of length 0.5
and 2, a sample at the eye. Bulk geometry comes from a NumPy generator seeded by hypothesis.

Checked: values and gradients are finite; radiance >= 0; the output is affine (linear plus the
light-independent part) in the light intensities; lights add; a rigid motion of the whole
scene changes nothing (away from kinks); attenuation lies in [0, 1] (also spot and fog factors).

Profiles: ``ci`` (default: few examples, derandomised, fast) and ``thorough``
(``HYPOTHESIS_PROFILE=thorough pytest tests/test_properties.py``: many examples, random).
They are applied to these tests only (``@SETTINGS``), not loaded globally.
"""

from __future__ import annotations

import os

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from conftest import enable_x64, to_dl
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import difflight as dl
from difflight import _terms

settings.register_profile(
    "ci", max_examples=10, deadline=None, derandomize=True, print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                           HealthCheck.function_scoped_fixture])
settings.register_profile(
    "thorough", max_examples=400, deadline=None, print_blob=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                           HealthCheck.function_scoped_fixture])
PROFILE = os.environ.get("HYPOTHESIS_PROFILE", "ci")
SETTINGS = settings(settings.get_profile(PROFILE))
# Each (fog, specular) structure compiles its own value-and-gradient program (seconds each on a
# busy CPU): the ci profile ties fog to Blinn-Phong and no fog to Phong (2 structures, not 4).
TIE_FOG_TO_BLINN = PROFILE == "ci"

SAMPLES = 6


@pytest.fixture(params=["float32", "float32-x64", "float64"])
def dtype(request):
    """float32 with x64 off and on (the precision policy computes float32 data in float32
    either way), and float64."""
    with enable_x64(request.param != "float32"):
        yield jnp.dtype(request.param.split("-")[0])


# --------------------------------------------------------------------------------------------
# strategies
# --------------------------------------------------------------------------------------------


def _log10(lo, hi, zero=True):
    """0 (if ``zero``) or 10**e with e uniform-ish in [lo, hi] (hypothesis also tries the ends)."""
    s = st.floats(lo, hi).map(lambda e: float(10.0**e))
    return st.one_of(st.just(0.0), s) if zero else s


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


@st.composite
def scenes(draw, *, moderate=False, fog=None, specular=None, tie=False):
    """A (scene dict, gbuffer dict) pair in the format of ``tests/reference.py``, plus fog near
    and far kept apart (LinearFog rejects far == near, which the shade maths allows).

    ``moderate`` keeps away from the extremes that float32 rounding of a rotated scene cannot
    follow (lights within 1e-2 of a sample, ramps narrower than 0.1, exponents above 100)."""
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    eye = np.zeros(3)
    pos = rng.uniform([-2.0, -2.0, -6.0], [2.0, 2.0, -1.0], (SAMPLES, 3))
    nrm = _unit(_unit(eye - pos) + 0.8 * rng.normal(size=(SAMPLES, 3)))
    lengths = [0.5, 1.0, 2.0] if moderate else [0.0, 0.5, 1.0, 2.0]
    nrm = nrm * np.array(draw(st.lists(st.sampled_from(lengths), min_size=SAMPLES,
                                       max_size=SAMPLES)))[:, None]
    if not moderate:
        # sample 0 at a drawn scale 1e-20 .. 3 from the eye (V and |v| of tiny vectors), and
        # perhaps sample 1 exactly at the eye (V = 0, |v| = 0)
        pos[0] = draw(_log10(-20, 0.5, zero=False)) * _unit(rng.normal(size=3))
        if draw(st.booleans()):
            pos[1] = eye

    def intensity():
        mag = draw(_log10(-3, 3, zero=False) if moderate else _log10(-30, 6))
        return mag * rng.uniform(0.5, 1.0, 3)

    def near_sample():
        # a light at distance 0 or 1e-20 .. 1e6 from a sample (sample 0, the tiny-scale one,
        # half the time, so that tiny offsets survive rounding)
        dist = draw(st.floats(-2, 2).map(lambda e: 10.0**e) if moderate else _log10(-20, 6))
        anchor = 0 if (not moderate and draw(st.booleans())) else rng.integers(SAMPLES)
        return pos[anchor] + dist * _unit(rng.normal(size=3))

    def attenuation():
        # up to 3e38 (float32's max is 3.4e38): c3 d^2 overflows float32 for d > 1
        hi = 3 if moderate else 38.5
        return np.minimum([draw(_log10(-6, hi)) for _ in range(3)], 3e38)

    def colours():
        return {"ambient": intensity(), "diffuse": intensity(), "specular": intensity()}

    point = {"type": "point", "position": np.stack([near_sample(), near_sample()]),
             "attenuation": np.stack([attenuation(), attenuation()])}
    point.update({k: np.stack([v, intensity()]) for k, v in colours().items()})
    directional = {"type": "directional", "direction": _unit(rng.normal(size=(1, 3))),
                   **{k: v[None] for k, v in colours().items()}}
    inner = draw(st.floats(0.0, np.pi))
    outer = min(np.pi, inner + draw(st.one_of(st.just(0.0), st.floats(0.0, 1.5))))
    spot_pos = near_sample()
    target = pos[rng.integers(SAMPLES)]
    axis = target - spot_pos if np.linalg.norm(target - spot_pos) > 0 else rng.normal(size=3)
    spot = {"type": "spot", "position": spot_pos[None], "direction": axis[None],
            "inner_angle": np.array([inner]), "outer_angle": np.array([outer]),
            "falloff": np.array([draw(st.one_of(st.just(0.0), st.floats(0.0, 1.0),
                                                st.floats(1.0, 10.0)))]),
            "attenuation": attenuation()[None], **{k: v[None] for k, v in colours().items()}}
    ns_choices = [0.5, 1.0, 8.0, 100.0] if moderate else [0.0, 0.5, 1.0, 1e4]
    shininess = draw(st.one_of(st.sampled_from(ns_choices), st.floats(0.0, 100.0)))
    scene = {
        "lights": [point, directional, spot],
        "material": {"ka": rng.uniform(0, 1, 3), "kd": rng.uniform(0, 1, 3),
                     "ks": rng.uniform(0, 1, 3), "shininess": shininess,
                     "emissive": rng.uniform(0, 0.2, 3)},
        "global_ambient": rng.uniform(0, 0.5, 3),
        "fog": None,
        "specular": draw(st.sampled_from(["blinn", "phong"])) if specular is None else specular,
    }
    if tie:
        fog = scene["specular"] == "blinn"
    if (draw(st.booleans()) if fog is None else fog):
        near = draw(st.floats(0.0, 6.0))
        width = draw(st.floats(-1, 1).map(lambda e: 10.0**e) if moderate else _log10(-9, 1))
        scene["fog"] = {"color": rng.uniform(0, 1, 3), "near": near, "far": near + width}
    gbuffer = {"normal": nrm, "position": pos, "albedo": None,
               "mask": rng.uniform(size=SAMPLES) > 0.15}
    return scene, gbuffer


def build(scene, gbuffer, dtype):
    """dl objects in ``dtype``; fog set afterwards (far == near is allowed)."""
    fog = scene["fog"]
    s, g = to_dl(dict(scene, fog=None), gbuffer, dtype)
    if fog is not None:
        dt = s.global_ambient.dtype
        f = dl.LinearFog(jnp.asarray(fog["color"], dt), 0.0, 1.0)
        f = eqx.tree_at(lambda f: (f.near, f.far), f, (jnp.asarray(fog["near"], dt),
                                                       jnp.asarray(fog["far"], dt)))
        s = dl.Scene(s.lights, s.material, s.global_ambient, fog=f, specular=s.specular)
    return s, g


def _scale_intensities(scene: dl.Scene, factor) -> dl.Scene:
    def scale(light):
        return eqx.tree_at(lambda x: (x.ambient, x.diffuse, x.specular), light,
                           (light.ambient * factor, light.diffuse * factor,
                            light.specular * factor))
    return dl.Scene(tuple(scale(light) for light in scene.lights), scene.material,
                    scene.global_ambient,
                    fog=scene.fog, specular=scene.specular)


def _with_lights(scene: dl.Scene, lights) -> dl.Scene:
    return dl.Scene(tuple(lights), scene.material, scene.global_ambient, fog=scene.fog,
                    specular=scene.specular)


@eqx.filter_jit
def _value_and_grads(scene, normal, position, eye, mask):
    """The image and the gradients of a weighted sum of it w.r.t. scene, normal, position, eye."""
    def loss(scene, normal, position, eye):
        image = dl.shade(scene, dl.GBuffer(normal, position, mask=mask), eye)
        w = jnp.asarray([1.0, 0.7, 1.3], image.dtype)
        return jnp.sum(w * image), image

    (_, image), grads = jax.value_and_grad(loss, argnums=(0, 1, 2, 3), has_aux=True)(
        scene, normal, position, eye)
    return image, grads


_shade = eqx.filter_jit(dl.shade)


def _eye(dtype=None):
    return jnp.zeros(3, dtype or jnp.result_type(float))


# --------------------------------------------------------------------------------------------
# properties
# --------------------------------------------------------------------------------------------


@SETTINGS
@given(case=scenes(tie=TIE_FOG_TO_BLINN))
@pytest.mark.slow
def test_values_and_gradients_are_finite(dtype, case):
    scene, gbuffer = build(*case, dtype)
    image, grads = _value_and_grads(scene, gbuffer.normal, gbuffer.position, _eye(dtype),
                                    gbuffer.mask)
    assert image.dtype == dtype
    assert bool(jnp.all(jnp.isfinite(image)))
    leaves, _ = jax.tree_util.tree_flatten_with_path(grads)
    bad = [jax.tree_util.keystr(p) for p, g in leaves if not bool(jnp.all(jnp.isfinite(g)))]
    assert not bad, f"non-finite gradients: {bad}"


@SETTINGS
@given(case=scenes())
@pytest.mark.slow
def test_radiance_is_nonnegative(dtype, case):
    # every intensity, coefficient and the fog colour are >= 0, so every term is >= 0
    scene, gbuffer = build(*case, dtype)
    image = np.asarray(_shade(scene, gbuffer))
    assert np.all(image >= 0), image.min()


@SETTINGS
@given(case=scenes(), other=scenes(), a=st.floats(0.0, 3.0), b=st.floats(0.0, 3.0))
def test_linear_in_light_intensities(dtype, case, other, a, b):
    # f(a I1 + b I2) = a f(I1) + b f(I2) + (1 - a - b) f(0): every light term is linear in its
    # intensities; emissive, global ambient and the fog blend are affine and shared.
    scene_dict, gbuffer_dict = case
    other_dict = dict(scene_dict, lights=[dict(light) for light in scene_dict["lights"]])
    for mine, theirs in zip(other_dict["lights"], other[0]["lights"], strict=True):
        for k in ("ambient", "diffuse", "specular"):
            mine[k] = theirs[k]
    s1, g = build(scene_dict, gbuffer_dict, dtype)
    s2, _ = build(other_dict, gbuffer_dict, dtype)

    def mix(x, y):
        return jax.tree_util.tree_map(lambda p, q: p * a + q * b, x, y)

    lights = tuple(eqx.tree_at(lambda x: (x.ambient, x.diffuse, x.specular), l1,
                               (mix(l1.ambient, l2.ambient), mix(l1.diffuse, l2.diffuse),
                                mix(l1.specular, l2.specular)))
                   for l1, l2 in zip(s1.lights, s2.lights, strict=True))
    f_mix = np.asarray(_shade(_with_lights(s1, lights), g), np.float64)
    f1 = np.asarray(_shade(s1, g), np.float64)
    f2 = np.asarray(_shade(s2, g), np.float64)
    f0 = np.asarray(_shade(_scale_intensities(s1, 0.0), g), np.float64)
    rhs = a * f1 + b * f2 + (1 - a - b) * f0
    scale = np.abs(a * f1) + np.abs(b * f2) + np.abs((1 - a - b) * f0) + np.abs(f_mix)
    eps = 3e-6 if dtype == jnp.float32 else 1e-13
    assert np.all(np.abs(f_mix - rhs) <= eps * scale + 1e-30), np.max(np.abs(f_mix - rhs))
    # ... and the affine part is the light-independent image: zero intensities == no lights
    f_none = np.asarray(_shade(_with_lights(s1, ()), g), np.float64)
    np.testing.assert_allclose(f0, f_none, rtol=eps, atol=1e-30)


@SETTINGS
@given(case=scenes())
@pytest.mark.slow
def test_light_contributions_add(dtype, case):
    # f(A + B) = f(A) + f(B) - f(no lights): shading with lights A and B equals A plus B minus
    # the doubly counted light-independent part (emissive + global ambient, and the fog blend).
    scene, g = build(*case, dtype)
    point, directional, spot = scene.lights
    first, second = (point, spot), (directional,)
    both = np.asarray(_shade(scene, g), np.float64)
    f_a = np.asarray(_shade(_with_lights(scene, first), g), np.float64)
    f_b = np.asarray(_shade(_with_lights(scene, second), g), np.float64)
    f_0 = np.asarray(_shade(_with_lights(scene, ()), g), np.float64)
    eps = 3e-6 if dtype == jnp.float32 else 1e-13
    scale = f_a + f_b + f_0 + both
    assert np.all(np.abs(both - (f_a + f_b - f_0)) <= eps * scale + 1e-30)
    # without fog, f(no lights) is exactly Ke + Ga Ka inside the mask and 0 outside
    if scene.fog is None:
        mat = case[0]["material"]
        expected = (mat["emissive"] + case[0]["global_ambient"] * mat["ka"]) * case[1]["mask"][
            :, None]
        np.testing.assert_allclose(f_0, expected, rtol=eps * 10, atol=1e-7)


def _random_rotation(rng):
    q = _unit(rng.normal(size=4))
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


@pytest.mark.parametrize("precision", ["float64-extreme", "float32-moderate"])
@SETTINGS
@given(data=st.data(), seed=st.integers(0, 2**32 - 1))
@pytest.mark.slow
def test_rigid_motion_changes_nothing(precision, data, seed):
    # Move scene, G-buffer and eye by x -> R x + t (dl.Camera) and shade again. Samples within
    # ``margin`` of a kink or jump (reference.kink_distance: N.L, N.H / R.V, the cone edges, the
    # attenuation clamp, the fog ends), at the eye, or at a light are excluded: rounding of the
    # moved coordinates may put them on the other side.
    is64 = precision.startswith("float64")
    with enable_x64(is64):
        scene_dict, gbuffer_dict = data.draw(scenes(moderate=not is64))
        rng = np.random.default_rng(seed)
        view = np.eye(4)
        view[:3, :3] = _random_rotation(rng)
        view[:3, 3] = rng.uniform(-3, 3, 3)
        camera = dl.Camera(jnp.asarray(view, jnp.result_type(float)))
        scene, g = build(scene_dict, gbuffer_dict, jnp.result_type(float))
        before = np.asarray(_shade(scene, g, _eye()), np.float64)
        after = np.asarray(_shade(camera.transform(scene), camera.transform(g),
                                  camera.point(_eye())), np.float64)
    margin = 1e-9 if is64 else 3e-3
    pos = gbuffer_dict["position"]
    far_from_lights = np.ones(SAMPLES, bool)
    for light in ref.all_single_lights(scene_dict):
        if light["type"] != "directional":
            far_from_lights &= np.linalg.norm(pos - light["position"], axis=-1) > margin
    fog = scene_dict["fog"]
    if fog is not None and fog["far"] - fog["near"] < margin:
        fog = None if is64 else fog
    keep = ((ref.kink_distance(scene_dict, gbuffer_dict) > margin)
            & (np.linalg.norm(pos, axis=-1) > margin) & far_from_lights)
    if fog is not None and is64:
        # a ramp of width w multiplies the rounding of |v| by 1/w
        width = max(scene_dict["fog"]["far"] - scene_dict["fog"]["near"], 1e-300)
        rtol = 1e-9 + 1e-14 / width
    else:
        rtol = 1e-9 if is64 else 2e-3
    ns = float(scene_dict["material"]["shininess"])
    rtol *= max(1.0, ns)  # x^ns multiplies the relative rounding of x by ns
    diff = np.abs(after - before)[keep]
    assert np.all(diff <= rtol * (np.abs(before[keep]) + 1e-30) + 1e-30), diff.max()


@SETTINGS
@given(d=st.one_of(st.just(0.0), _log10(-6, 7)),
       c=st.lists(st.one_of(st.just(0.0), _log10(-8, 38)), min_size=3, max_size=3))
def test_attenuation_at_most_one(dtype, d, c):
    # 0 <= min(1 / (c1 + c2 d + c3 d^2), 1) <= 1, with finite gradients, even where the
    # denominator is 0 or overflows.
    c = np.minimum(np.asarray(c), float(np.finfo(dtype).max))
    dist, coeffs = jnp.asarray([[d]], dtype), jnp.asarray(c, dtype)
    att, grads = _attenuation_and_grads(dist, coeffs)
    assert 0.0 <= float(att[0, 0]) <= 1.0
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in grads)
    q = c[0] + d * c[1] + d * d * c[2]  # float64 reference
    np.testing.assert_allclose(float(att[0, 0]), min(1.0, 1.0 / q) if q > 0 else 1.0,
                               rtol=1e-5 if dtype == jnp.float32 else 1e-12,
                               atol=10 * float(np.finfo(dtype).tiny))


_attenuation_and_grads = jax.jit(lambda d, c: (
    _terms.attenuation(d, c), jax.grad(lambda d, c: jnp.sum(_terms.attenuation(d, c)),
                                       argnums=(0, 1))(d, c)))


@SETTINGS
@given(case=scenes(fog=False))
def test_attenuation_never_brightens(dtype, case):
    # Att <= 1 multiplies non-negative contributions: removing attenuation can only brighten.
    scene_dict, gbuffer_dict = case
    plain = dict(scene_dict, lights=[
        dict(light, attenuation=None) if "attenuation" in light else light
        for light in scene_dict["lights"]])
    s, g = build(scene_dict, gbuffer_dict, dtype)
    s_plain, _ = build(plain, gbuffer_dict, dtype)
    with_att = np.asarray(_shade(s, g), np.float64)
    without = np.asarray(_shade(s_plain, g), np.float64)
    eps = 1e-6 if dtype == jnp.float32 else 1e-14
    assert np.all(with_att <= without * (1 + eps) + 1e-30)


@SETTINGS
@given(cos_alpha=st.floats(-1.0, 1.0), inner=st.floats(0.0, np.pi),
       extra=st.one_of(st.just(0.0), st.floats(0.0, np.pi)),
       falloff=st.one_of(st.just(0.0), st.floats(0.0, 1.0), st.floats(1.0, 50.0)),
       distance=st.floats(0.0, 20.0), near=st.floats(0.0, 10.0),
       width=st.one_of(st.just(0.0), _log10(-12, 1)))
def test_spot_and_fog_factors_in_unit_interval(dtype, cos_alpha, inner, extra, falloff,
                                               distance, near, width):
    outer = min(np.pi, inner + extra)
    spot, fog, grads = _factors_and_grads(*(jnp.asarray(x, dtype) for x in (
        cos_alpha, inner, outer, falloff, distance, near, near + width)))
    assert 0.0 <= float(spot) <= 1.0 and 0.0 <= float(fog) <= 1.0
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in grads)


@jax.jit
def _factors_and_grads(cos_alpha, inner, outer, falloff, distance, near, far):
    def both(*a):
        ca, i, o, p, d, n, f = a
        return (_terms.spotlight_effect(ca[None], i, o, p)[0]
                + _terms.fog_factor(d[None], n, f)[0])
    args = (cos_alpha, inner, outer, falloff, distance, near, far)
    grads = jax.grad(both, argnums=tuple(range(7)))(*args)
    return (_terms.spotlight_effect(cos_alpha[None], inner, outer, falloff)[0],
            _terms.fog_factor(distance[None], near, far)[0], grads)
