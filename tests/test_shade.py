"""Tests of ``difflight.shade`` against the spec (docs/API_SPEC.md and the CS300 lecture, IV-VI):

* the independent float64 NumPy reference on random scenes (float64 and float32);
* hand-computed values, one term at a time;
* gradients of every parameter leaf against central finite differences (float64);
* the structure of the traced program (absent effects trace nothing; no growth with N);
* argument validation.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from conftest import (
    all_eqns,
    all_primitives,
    enable_x64,
    scope_names,
    to_dl,
    to_dl_gbuffer,
    to_dl_scene,
)
from jax.flatten_util import ravel_pytree

import difflight as dl

# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def _shade_np(scene, gbuffer, eye=None):
    """dl.shade on reference dicts (converted in the current default dtype) -> numpy."""
    s, g = to_dl(scene, gbuffer)
    out = dl.shade(s, g) if eye is None else dl.shade(s, g, eye=jnp.asarray(eye, s_dtype(s)))
    return np.asarray(out)


def s_dtype(scene):
    return jax.tree_util.tree_leaves(scene)[0].dtype


def _flatten_pixels(tree, shape):
    """Reshape every array whose leading axes are the image ``shape`` to (H*W, ...): the same
    case as a mesh of V = H*W vertices."""
    if isinstance(tree, dict):
        return {k: _flatten_pixels(v, shape) for k, v in tree.items()}
    if isinstance(tree, list):
        return [_flatten_pixels(v, shape) for v in tree]
    if isinstance(tree, np.ndarray) and tree.shape[: len(shape)] == shape and tree.ndim >= 2:
        return tree.reshape((-1,) + tree.shape[len(shape):])
    return tree


def point(position, ambient=0.0, diffuse=1.0, specular=0.0, attenuation=None):
    return {"type": "point", "position": np.asarray(position, float), "ambient": ambient,
            "diffuse": diffuse, "specular": specular, "attenuation": attenuation}


def directional(direction, ambient=0.0, diffuse=1.0, specular=0.0):
    return {"type": "directional", "direction": np.asarray(direction, float),
            "ambient": ambient, "diffuse": diffuse, "specular": specular}


def spot(position, direction, inner, outer, falloff, ambient=0.0, diffuse=1.0, specular=0.0,
         attenuation=None):
    return {"type": "spot", "position": np.asarray(position, float),
            "direction": np.asarray(direction, float), "inner_angle": inner,
            "outer_angle": outer, "falloff": falloff, "ambient": ambient, "diffuse": diffuse,
            "specular": specular, "attenuation": attenuation}


def material(ka=0.0, kd=1.0, ks=0.0, shininess=1.0, emissive=0.0):
    return {"ka": ka, "kd": kd, "ks": ks, "shininess": shininess, "emissive": emissive}


def scene_dict(lights, mat=None, *, global_ambient=0.0, fog=None, specular=None):
    return {"lights": list(lights), "material": mat if mat is not None else material(),
            "global_ambient": global_ambient, "fog": fog, "specular": specular}


def gbuf(normal, position, albedo=None, mask=None):
    return {"normal": np.asarray(normal, float), "position": np.asarray(position, float),
            "albedo": None if albedo is None else np.asarray(albedo, float),
            "mask": None if mask is None else np.asarray(mask, bool)}


def check_hand(expected, scene, gbuffer, eye=None, rtol=1e-12, atol=1e-12):
    """Both the library (float64) and the reference give the hand-computed ``expected``."""
    expected = np.broadcast_to(np.asarray(expected, float), np.shape(gbuffer["position"]))
    kw = {} if eye is None else {"eye": eye}
    np.testing.assert_allclose(ref.shade_reference(scene, gbuffer, **kw), expected,
                               rtol=rtol, atol=atol, err_msg="reference")
    np.testing.assert_allclose(_shade_np(scene, gbuffer, eye), expected, rtol=rtol, atol=atol,
                               err_msg="difflight")


# --------------------------------------------------------------------------------------------
# 1. against the reference, random scenes
# --------------------------------------------------------------------------------------------

RANDOM_CASES = {
    "blinn-fog-maps": dict(seed=0, specular="blinn", fog=True, maps=True),
    "phong-nofog-albedo": dict(seed=1, specular="phong", fog=False, kd_in_gbuffer=True),
    "phong-fog-uniform-eye": dict(seed=2, specular="phong", fog=True, maps=False,
                                  attenuation="on", eye=(0.5, -0.3, 1.0)),
    "diffuse-only-fog": dict(seed=3, specular=None, fog=True, attenuation="off"),
    "blinn-16x12-albedo": dict(seed=4, specular="blinn", fog=True, kd_in_gbuffer=True,
                               shape=(16, 12), point=(3,), directional=(1, 2), spot=(3,)),
    # modules longer than one pass of the light loop, with and without a remainder pass
    "blinn-passes-and-remainder": dict(seed=5, specular="blinn", fog=False, attenuation="on",
                                       point=(9, 8), directional=(5,), spot=(6,)),
}


def _random(case):
    case = dict(case)
    seed = case.pop("seed")
    return ref.random_case(seed, **case), case.get("eye")


@pytest.mark.parametrize("name", list(RANDOM_CASES))
def test_matches_reference_float64(x64, name):
    (scene, gbuffer), eye = _random(RANDOM_CASES[name])
    expected = ref.shade_reference(scene, gbuffer, **({} if eye is None else {"eye": eye}))
    got = _shade_np(scene, gbuffer, eye)
    assert got.dtype == np.float64
    assert got.shape == expected.shape
    np.testing.assert_allclose(got, expected, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("name", list(RANDOM_CASES))
def test_matches_reference_float32(x32, name):
    (scene, gbuffer), eye = _random(RANDOM_CASES[name])
    # the reference sees exactly the float32-rounded inputs the library sees
    scene32, gbuffer32 = ref.as_float32(scene), ref.as_float32(gbuffer)
    eye32 = None if eye is None else ref.as_float32(np.asarray(eye, float))
    expected = ref.shade_reference(scene32, gbuffer32, **({} if eye is None else {"eye": eye32}))
    got = _shade_np(scene, gbuffer, eye)
    assert got.dtype == np.float32
    err = np.abs(got.astype(np.float64) - expected) / np.maximum(1.0, np.abs(expected))
    worst = np.unravel_index(err.argmax(), err.shape)
    assert err.max() <= 1e-4, f"max error {err.max():.3g} at {worst}"


def test_matches_reference_mesh_shaped(x64):
    """Leading shape (V,) (mesh vertices) rather than (H, W): same values, flattened."""
    scene, gbuffer = ref.random_case(5, (6, 7), specular="blinn", fog=True)
    expected = ref.shade_reference(scene, gbuffer).reshape(-1, 3)
    scene_v, gbuffer_v = _flatten_pixels(scene, (6, 7)), _flatten_pixels(gbuffer, (6, 7))
    assert gbuffer_v["normal"].shape == (42, 3) and scene_v["material"]["ks"].shape == (42, 1)
    np.testing.assert_allclose(ref.shade_reference(scene_v, gbuffer_v), expected, rtol=1e-14)
    np.testing.assert_allclose(_shade_np(scene_v, gbuffer_v), expected, rtol=1e-12, atol=1e-14)


def test_light_order_and_grouping_do_not_matter(x64):
    """N lights in one module == the same lights as N modules of one == reversed module order."""
    scene, gbuffer = ref.random_case(6, (6, 6), point=(3,), directional=(2,), spot=(2,),
                                     attenuation="on")
    split = dict(scene, lights=[one for light in scene["lights"] for one in
                                 ref.split_lights(light)])
    reverse = dict(scene, lights=scene["lights"][::-1])
    base = _shade_np(scene, gbuffer)
    np.testing.assert_allclose(_shade_np(split, gbuffer), base, rtol=1e-12)
    np.testing.assert_allclose(_shade_np(reverse, gbuffer), base, rtol=1e-12)


def test_random_cases_cover_every_regime():
    """The generator really produces lit, back-facing, in-, between- and out-of-cone pixels,
    clamped and unclamped attenuation and all three fog regions (else the tests above prove
    little)."""
    for case in RANDOM_CASES.values():
        (scene, gbuffer), eye = _random(case)
        cov = ref.coverage(scene, gbuffer, **({} if eye is None else {"eye": eye}))
        kinds = {info["type"] for info in cov["lights"]}
        assert kinds == {"point", "directional", "spot"}
        assert all(info["lit"] > 0 for info in cov["lights"])
        assert any(info["back"] > 0 for info in cov["lights"])
        for info in cov["lights"]:
            if info["type"] == "spot":
                assert min(info["inner"], info["between"], info["outer"]) > 0
        if case.get("attenuation", "mixed") != "off":
            assert any(info.get("clamped", 0) > 0 for info in cov["lights"])
            assert any(info.get("unclamped", 0) > 0 for info in cov["lights"])
        if case["fog"]:
            assert min(cov["fog"].values()) > 0
        assert not gbuffer["mask"].all()


# --------------------------------------------------------------------------------------------
# 2. hand-computed values, one term at a time (float64)
# --------------------------------------------------------------------------------------------

S3 = math.sqrt(3.0)


def test_diffuse_at_60_degrees(x64):
    # N = (0, 0, 1); L = (sin 60, 0, cos 60) = (sqrt(3)/2, 0, 1/2), so N.L = cos 60 = 1/2.
    # Directional light travels along -L; Id = 1; Kd = (1, 0.5, 0.25) -> (0.5, 0.25, 0.125).
    # The normal (0, 0, 3) and direction -2 L are not unit: shade normalises both.
    # A second light (Id = 0.7) comes from below: L' = (sqrt(3)/2, 0, -1/2).
    lights = [directional([-S3, 0.0, -1.0]), directional([-S3, 0.0, 1.0], diffuse=0.7)]
    mat = material(kd=np.array([1.0, 0.5, 0.25]))
    # pixel 0: N.L' = -1/2 -> max(., 0) = 0, so only 0.5 Kd; pixel 1 has normal -z:
    # N.L = -1/2 for the first light, N.L' = +1/2 for the second -> 0.7 * 0.5 Kd
    g = gbuf([[0, 0, 3.0], [0, 0, -0.5]], [[0, 0, -4.0], [1.0, 2.0, -5.0]])
    expected = [[0.5, 0.25, 0.125], [0.35, 0.175, 0.0875]]
    check_hand(expected, scene_dict(lights, mat), g)


def test_attenuation_clamp_and_value(x64):
    # Point light at (0, 0, -3), pixels at distance d = 2 below it, normals towards it: N.L = 1.
    # (c1, c2, c3) = (0.25, 0.25, 0):  0.25 + 0.25*2 = 0.75 <= 1  -> Att = min(1/0.75, 1) = 1
    # (c1, c2, c3) = (1, 0, 0):        1                           -> Att = 1
    # (c1, c2, c3) = (0.5, 0.5, 0.25): 0.5 + 1 + 0.25*4 = 2.5      -> Att = 0.4
    # Att scales the light's ambient too: Ia = 0.5, Ka = 0.2 -> 0.4*0.5*0.2 = 0.04; total 0.44.
    g = gbuf([[0, 0, 1.0]], [[0, 0, -5.0]])
    for att, expected in [((0.25, 0.25, 0.0), 1.0), ((1.0, 0.0, 0.0), 1.0),
                          ((0.5, 0.5, 0.25), 0.4)]:
        light = point([0, 0, -3.0], attenuation=np.array(att))
        check_hand(expected, scene_dict([light]), g)
    light = point([0, 0, -3.0], ambient=0.5, attenuation=np.array([0.5, 0.5, 0.25]))
    check_hand(0.44, scene_dict([light], material(ka=0.2)), g)
    # a directional light is never attenuated (and has no attenuation argument): 1 * 1 * 1 = 1
    check_hand(1.0, scene_dict([directional([0, 0, -1.0])]), g)


def test_attenuation_per_light_in_one_module(x64):
    # Two point lights in ONE module, each with its own (c1, c2, c3); pixel at the origin-facing
    # plane z = -5 with N = (0, 0, 1); light 0 at distance 2 straight above, light 1 at distance 4:
    # Att0 = 1/(0.5 + 0.5*2 + 0.25*4) = 0.4; Att1 = 1/(1 + 0 + 0.0625*16) = 0.5; both N.L = 1.
    light = point([[0, 0, -3.0], [0, 0, -1.0]], diffuse=np.array([[1.0] * 3, [2.0] * 3]),
                  attenuation=np.array([[0.5, 0.5, 0.25], [1.0, 0.0, 0.0625]]))
    check_hand(0.4 * 1.0 + 0.5 * 2.0, scene_dict([light]), gbuf([[0, 0, 1.0]], [[0, 0, -5.0]]))


def _spot_pixels(angles):
    # light at the origin, axis -z; pixel at angle a from the axis: p = 2 (tan a, 0, -1),
    # normal facing the light (N = -p/|p|), so N.L = 1 and the output is Id Kd Spot = Spot.
    p = np.array([[2 * math.tan(a), 0.0, -2.0] for a in angles])
    return gbuf(-p, p)


def test_spotlight_effect(x64):
    theta, phi = 0.3, 0.6
    mid = math.acos((math.cos(theta) + math.cos(phi)) / 2)  # midway in cos-space
    # a = 0 (inside): 1; a = Theta (inner edge): 1; a = Phi (outer edge): 0; a = 0.8: 0;
    # midway: ((cos a - cos Phi)/(cos Theta - cos Phi))^P = (1/2)^P
    g = _spot_pixels([0.0, theta, mid, phi, 0.8])
    for falloff in (1.0, 2.0, 3.0):
        light = spot([0, 0, 0.0], [0, 0, -3.0], theta, phi, falloff)
        check_hand(np.array([1.0, 1.0, 0.5**falloff, 0.0, 0.0])[:, None], scene_dict([light]), g,
                   atol=1e-12)
    # a = 0.45: (cos 0.45 - cos 0.6)/(cos 0.3 - cos 0.6), squared
    r = (math.cos(0.45) - math.cos(phi)) / (math.cos(theta) - math.cos(phi))
    light = spot([0, 0, 0.0], [0, 0, -1.0], theta, phi, 2.0)
    check_hand(r**2, scene_dict([light]), _spot_pixels([0.45]))


def test_spot_ambient_is_not_coned(x64):
    # The lecture: Att*Ia + Att*Spot*(Id + Is): the light's ambient is outside the cone factor.
    # Outside the cone (a = 0.8 > Phi): Ia Ka = 0.3 * 0.5 = 0.15; inside: 0.15 + 1.
    light = spot([0, 0, 0.0], [0, 0, -1.0], 0.3, 0.6, 2.0, ambient=0.3)
    check_hand(np.array([[0.15], [1.15]]), scene_dict([light], material(ka=0.5)),
               _spot_pixels([0.8, 0.1]))


def test_spot_hard_step_when_inner_equals_outer(x64):
    # Theta == Phi = 0.4: lit (1) iff cos a >= cos Phi; a = 0.3 -> 1, a = 0.5 -> 0.
    light = spot([0, 0, 0.0], [0, 0, -1.0], 0.4, 0.4, 2.0)
    check_hand(np.array([[1.0], [0.0]]), scene_dict([light]), _spot_pixels([0.3, 0.5]))


def test_spot_with_attenuation(x64):
    # on-axis pixel at distance 2: Spot = 1, Att = 1/(0.5 + 0.5*2 + 0.25*4) = 0.4
    light = spot([0, 0, 0.0], [0, 0, -1.0], 0.3, 0.6, 2.0, attenuation=np.array([0.5, 0.5, 0.25]))
    check_hand(0.4, scene_dict([light]), _spot_pixels([0.0]))


def test_fog(x64):
    # Local colour: emissive only, Ke = (1, 0.5, 0); fog colour (0.2, 0.4, 0.6), near 2, far 6.
    # |v| = 2 (near): S = (6-2)/4 = 1 -> local;  |v| = 6 (far): S = 0 -> fog colour;
    # |v| = 4 (midway, p = (0, 3.2, -2.4)): S = 1/2 -> (0.6, 0.45, 0.3);
    # |v| = 1 < near: S clipped to 1; |v| = 6.5 > far: S clipped to 0.
    ke, fc = np.array([1.0, 0.5, 0.0]), np.array([0.2, 0.4, 0.6])
    fog = {"color": fc, "near": 2.0, "far": 6.0}
    p = [[0, 0, -2.0], [0, 0, -6.0], [0, 3.2, -2.4], [0, 0, -1.0], [0, 0, -6.5]]
    g = gbuf(np.tile([0, 0, 1.0], (5, 1)), p)
    expected = [ke, fc, (ke + fc) / 2, ke, fc]
    check_hand(expected, scene_dict([], material(emissive=ke), fog=fog), g)
    # |v| is the distance to the eye: eye (1, 0, 0), p = (1, 0, -4) -> |v| = 4 -> S = 1/2
    check_hand((ke + fc) / 2, scene_dict([], material(emissive=ke), fog=fog),
               gbuf([[0, 0, 1.0]], [[1.0, 0, -4.0]]), eye=np.array([1.0, 0, 0]))


def test_fog_far_rounding_onto_near_is_a_step():
    # near = 4, far = 4 + 1e-9: valid (far > near as given), but float32 stores both as 4.0, so
    # the ramp has zero width and S is the documented step: 1 if |v| < far else 0.
    # |v| = 3 and 3.9995 -> local colour (Ke); |v| = 5 -> fog colour.
    ke, fc = np.array([1.0, 0.5, 0.0]), np.array([0.2, 0.4, 0.6])
    fog = dl.LinearFog(color=fc, near=4.0, far=4.0 + 1e-9)
    assert float(fog.far) == float(fog.near)  # the float32 rounding happened
    g = dl.GBuffer(np.tile([0, 0, 1.0], (3, 1)), [[0, 0, -3.0], [0, 0, -3.9995], [0, 0, -5.0]])
    lights = [dl.PointLight((0.0, 1.0, -3.0), 0.1, 1.0, 1.0, attenuation=(1.0, 0.1, 0.1))]
    dark = dl.Scene([], dl.Material(0.0, 0.0, 0.0, 1.0, emissive=ke), fog=fog)
    np.testing.assert_allclose(np.asarray(dl.shade(dark, g)), [ke, ke, fc], atol=1e-6)
    # values and gradients stay finite with lights on, on both sides of the step
    lit = dl.Scene(lights, dl.Material(0.2, 0.5, 0.5, 8.0, emissive=ke), fog=fog)
    grads = jax.grad(lambda s: jnp.sum(dl.shade(s, g) ** 2))(lit)
    for leaf in jax.tree.leaves(eqx.filter(grads, eqx.is_inexact_array)):
        assert bool(jnp.all(jnp.isfinite(leaf)))


def test_phong_vs_blinn(x64):
    # p = (0, 0, -2), N = (0, 0, 1), eye at the origin -> V = (0, 0, 1);
    # L = (sqrt(3)/2, 0, 1/2) (directional, 60 degrees from N), N.L = 1/2.
    # Phong: R = 2 (N.L) N - L = (-sqrt(3)/2, 0, 1/2); R.V = 1/2; ns = 4 -> 1/16.
    # Blinn: L + V = (sqrt(3)/2, 0, 3/2), |L + V| = sqrt(3); H = (1/2, 0, sqrt(3)/2);
    #        N.H = sqrt(3)/2; ns = 4 -> 9/16.
    # Kd = 0 and Is = Ks = 1, so the output is the specular factor alone.
    lights = [directional([-S3, 0.0, -1.0], diffuse=0.0, specular=1.0)]
    mat = material(kd=0.0, ks=1.0, shininess=4.0)
    g = gbuf([[0, 0, 1.0]], [[0, 0, -2.0]])
    check_hand(1 / 16, scene_dict(lights, mat, specular="phong"), g)
    check_hand(9 / 16, scene_dict(lights, mat, specular="blinn"), g)
    check_hand(0.0, scene_dict(lights, mat, specular=None), g)
    # Ks, Is colours and a per-pixel shininess map (V, 1): ns = 2 -> Blinn 3/4, Phong 1/4
    mat2 = material(kd=0.0, ks=np.array([1.0, 0.5, 0.25]), shininess=np.array([[4.0], [2.0]]))
    lights2 = [directional([-S3, 0.0, -1.0], diffuse=0.0, specular=np.array([2.0, 2.0, 4.0]))]
    g2 = gbuf([[0, 0, 1.0], [0, 0, 1.0]], [[0, 0, -2.0], [0.0, 0.0, -2.0]])
    is_ks = np.array([2.0, 1.0, 1.0])
    check_hand([is_ks * 9 / 16, is_ks * 3 / 4], scene_dict(lights2, mat2, specular="blinn"), g2)
    check_hand([is_ks / 16, is_ks / 4], scene_dict(lights2, mat2, specular="phong"), g2)


def test_specular_conventions(x64):
    # Phong with the eye placed along L: V = L = (sqrt(3)/2, 0, 1/2) (eye = p + 2 L),
    # R.V = (-sqrt(3)/2)(sqrt(3)/2) + (1/2)(1/2) = -1/2 -> max(., 0) = 0:
    #   ns = 4 -> 0;  ns = 0 -> 0^0 = 1 (the spec's convention, N.L > 0 here).
    lights = [directional([-S3, 0.0, -1.0], diffuse=0.0, specular=1.0)]
    g = gbuf([[0, 0, 1.0]], [[0, 0, -2.0]])
    eye = np.array([S3, 0.0, -1.0])
    check_hand(0.0, scene_dict(lights, material(kd=0.0, ks=1.0, shininess=4.0),
                               specular="phong"), g, eye=eye)
    check_hand(1.0, scene_dict(lights, material(kd=0.0, ks=1.0, shininess=0.0),
                               specular="phong"), g, eye=eye)
    # Blinn with the light below the surface: L = (sqrt(3)/2, 0, -1/2), V = (0, 0, 1):
    # H = normalize(sqrt(3)/2, 0, 1/2), N.H = 1/2 > 0, but N.L = -1/2 <= 0 -> spec = 0.
    below = [directional([-S3, 0.0, 1.0], diffuse=0.0, specular=1.0)]
    for ns in (4.0, 0.0):
        for model in ("blinn", "phong"):
            check_hand(0.0, scene_dict(below, material(kd=0.0, ks=1.0, shininess=ns),
                                       specular=model), g)


def test_masked_pixels(x64):
    # mask False -> 0 without fog, the fog colour with fog, whatever the pixel holds
    # (pixel 1 holds NaN, which is allowed outside the mask).
    lights = [point([0, 0, 0.0], ambient=0.2, specular=1.0), directional([0, 0, -1.0])]
    mat = material(ka=0.5, kd=0.5, ks=0.5, shininess=8.0, emissive=0.1)
    g = gbuf([[0, 0, 1.0], [np.nan, 0, 1.0], [0, 1.0, 1.0]],
             [[0, 0, -3.0], [0, np.nan, -3.0], [0.5, 0, -3.0]], mask=[False, False, True])
    sc = scene_dict(lights, mat, global_ambient=0.3, specular="blinn")
    lit = ref.shade_reference(sc, g)[2]
    assert lit.min() > 0.1
    check_hand([[0.0] * 3, [0.0] * 3, lit], sc, g)
    fc = np.array([0.2, 0.4, 0.6])
    fog_sc = dict(sc, fog={"color": fc, "near": 1.0, "far": 10.0})
    lit_fog = ref.shade_reference(fog_sc, g)[2]
    check_hand([fc, fc, lit_fog], fog_sc, g)


def test_zero_normal_gets_no_direct_light(x64):
    # N = 0: no diffuse and no specular ("zero normals shade as black (no direct light)");
    # what remains is Ke + Ga Ka + Att Ia Ka = 0.1 + 0.3*0.5 + 0.2*0.5 = 0.35.
    lights = [point([0, 0, 0.0], ambient=0.2, specular=1.0), directional([0, 0, -1.0])]
    mat = material(ka=0.5, kd=0.5, ks=0.5, shininess=8.0, emissive=0.1)
    g = gbuf([[0, 0, 0.0]], [[0, 0, -3.0]])
    for model in ("blinn", "phong", None):
        check_hand(0.35, scene_dict(lights, mat, global_ambient=0.3, specular=model), g)


def test_emissive_and_global_ambient_only(x64):
    # No lights: I = Ke + Ga Ka. Ke = (0.1, 0.2, 0.3), Ga = (0.5, 0.5, 1), Ka = (0.2, 0.4, 0.6)
    #   -> (0.1 + 0.1, 0.2 + 0.2, 0.3 + 0.6) = (0.2, 0.4, 0.9); pixel 1 has the Ka map (0, 1, 0.5)
    #   -> (0.1, 0.7, 0.8).
    ka = np.array([[0.2, 0.4, 0.6], [0.0, 1.0, 0.5]])
    mat = material(ka=ka, emissive=np.array([0.1, 0.2, 0.3]))
    g = gbuf([[0, 0, 1.0], [1.0, 0, 0]], [[0, 0, -3.0], [1.0, 1.0, -4.0]])
    check_hand([[0.2, 0.4, 0.9], [0.1, 0.7, 0.8]],
               scene_dict([], mat, global_ambient=np.array([0.5, 0.5, 1.0])), g)


def test_albedo_is_kd(x64):
    # Kd from the G-buffer albedo: N.L = 1 (light straight above), Id = 2 -> 2 * albedo
    g = gbuf([[0, 0, 1.0], [0, 0, 1.0]], [[0, 0, -3.0], [0, 0, -4.0]],
             albedo=[[0.1, 0.2, 0.3], [0.4, 0.5, 0.6]])
    check_hand(2 * g["albedo"], scene_dict([directional([0, 0, -1.0], diffuse=2.0)],
                                          material(kd=None)), g)


def test_nonfinite_mask_mode(x64):
    # nonfinite="mask": a NaN pixel inside the mask is treated as masked (0 without fog)
    sc = scene_dict([directional([0, 0, -1.0])], material(emissive=0.1))
    g = gbuf([[0, 0, 1.0], [0, 0, np.nan]], [[0, 0, -3.0], [0, 0, -3.0]], mask=[True, True])
    s, gb = to_dl(sc, g)
    out = np.asarray(dl.shade(s, gb, nonfinite="mask"))
    np.testing.assert_allclose(out, [[1.1] * 3, [0.0] * 3], rtol=1e-12)
    with pytest.raises(Exception):  # noqa: B017 - "raise" mode: any error type the library picks
        jax.block_until_ready(dl.shade(s, gb))


# --------------------------------------------------------------------------------------------
# 3. gradients against central finite differences (float64)
# --------------------------------------------------------------------------------------------

GRAD_CASES = {  # few light modules each: every module is one more scan to differentiate
    "blinn-fog-maps-att": dict(seed=10, specular="blinn", fog=True, maps=True, attenuation="on",
                               point=(2,), directional=(2,), spot=(2,)),
    "phong-fog-uniform-albedo-eye": dict(seed=11, specular="phong", fog=True, maps=False,
                                         kd_in_gbuffer=True, eye=(0.3, 0.2, 0.5),
                                         attenuation="off", point=(2,), directional=(1,),
                                         spot=(2,)),
    "blinn-passes-and-remainder": dict(seed=12, specular="blinn", fog=False, maps=True,
                                       attenuation="on", point=(9,), directional=(5,),
                                       spot=(6,)),
}
H_FD = 1e-6
RTOL_FD = 1e-6


def _loss_and_params(scene, gbuffer, eye, weight_seed):
    """A scalar loss sum(w * shade) as a function of the flat vector of every inexact leaf of
    (scene, gbuffer), and the named leaves."""
    s, g = to_dl(scene, gbuffer)
    params, static = eqx.partition((s, g), eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)
    w = jnp.asarray(np.random.default_rng(weight_seed).normal(size=gbuffer["position"].shape))
    eye = jnp.zeros(3) if eye is None else jnp.asarray(eye)

    @jax.jit
    def loss(x):
        s_, g_ = eqx.combine(unravel(x), static)
        return jnp.sum(w * dl.shade(s_, g_, eye=eye))

    return loss, flat, params, unravel


def _fd(loss, x, d, h=H_FD):
    return (float(loss(x + h * d)) - float(loss(x - h * d))) / (2 * h)


def _close(ad, fd, scale):
    return abs(ad - fd) <= RTOL_FD * abs(fd) + 1e-9 * scale


@pytest.mark.parametrize("name", list(GRAD_CASES))
@pytest.mark.slow
def test_grad_matches_finite_differences(x64, name):
    (scene, gbuffer), eye = _random(GRAD_CASES[name])
    loss, x, params, unravel = _loss_and_params(scene, gbuffer, eye, 99)
    grad = jax.grad(loss)(x)
    assert bool(jnp.all(jnp.isfinite(grad)))
    rng = np.random.default_rng(7)
    scale = 1.0 + abs(float(loss(x)))

    # all leaves at once
    d = jnp.asarray(rng.normal(size=x.shape))
    ad, fd = float(grad @ d), _fd(loss, x, d)
    assert _close(ad, fd, scale), f"all leaves: grad.d = {ad!r}, finite difference = {fd!r}"

    # leaf by leaf: every parameter leaf must have a nonzero, correct gradient
    leaves, treedef = jax.tree_util.tree_flatten_with_path(params)
    names = [jax.tree_util.keystr(path) for path, _ in leaves]
    expected_leaves = ["position", "direction", "ambient", "diffuse", "specular", "inner_angle",
                       "outer_angle", "falloff", "ka", "ks", "shininess", "emissive",
                       "global_ambient", "normal"]
    expected_leaves += ["albedo"] if gbuffer["albedo"] is not None else ["kd"]
    expected_leaves += ["color", "near", "far"] if scene["fog"] is not None else []
    expected_leaves += ["attenuation"] if GRAD_CASES[name]["attenuation"] != "off" else []
    for leaf_name in expected_leaves:
        assert any(leaf_name in n for n in names), f"no leaf named {leaf_name}: {names}"
    failures = []
    for i, (_, leaf) in enumerate(leaves):
        one = [jnp.zeros_like(v) for _, v in leaves]
        one[i] = jnp.asarray(rng.normal(size=leaf.shape))
        di, _ = ravel_pytree(jax.tree_util.tree_unflatten(treedef, one))
        ad, fd = float(grad @ di), _fd(loss, x, di)
        if abs(fd) < 1e-6 or not _close(ad, fd, scale):
            failures.append(f"{names[i]}: grad.d = {ad!r}, finite difference = {fd!r}")
    assert not failures, "\n".join(failures)


SINGULAR_LIGHTS = [  # two spots in ONE module: (Theta, Phi) = (0.4, 0.4) and (0.2, 0.5), P < 1
    spot([[0, 0, 0.0], [0, 0, 0.0]], [[0, 0, -1.0], [0, 0, -2.0]], np.array([0.4, 0.2]),
         np.array([0.4, 0.5]), np.array([2.0, 0.5]), ambient=0.1, specular=1.0,
         attenuation=np.array([[0.5, 0.1, 0.01], [1.0, 0.0, 0.0]])),
    directional([-S3, 0.0, -1.0], specular=1.0),
]


FOG_RAMP = {"color": np.array([0.1, 0.2, 0.3]), "near": 3.0, "far": 5.0}


@eqx.filter_jit
def _grad_sum_sq(scene_and_gbuffer):
    return eqx.filter_grad(lambda sg: jnp.sum(dl.shade(*sg) ** 2))(scene_and_gbuffer)


def _assert_finite_value_and_grads(lights, n, p, mask, shininess,
                                   combos=(("phong", None), ("blinn", FOG_RAMP))):
    mat = material(ka=0.2, kd=0.5, ks=0.5, shininess=np.asarray(shininess, float)[:, None])
    for model, fog in combos:
        sc = scene_dict(lights, mat, global_ambient=0.1, fog=fog, specular=model)
        s, gb = to_dl(sc, gbuf(n, p, mask=mask))
        out = dl.shade(s, gb)
        assert bool(jnp.all(jnp.isfinite(out))), (model, fog)
        grads = _grad_sum_sq((s, gb))
        leaves = jax.tree_util.tree_flatten_with_path(
            eqx.filter(grads, eqx.is_inexact_array))[0]
        bad = [jax.tree_util.keystr(path) for path, leaf in leaves
               if not bool(jnp.all(jnp.isfinite(leaf)))]
        assert not bad, (model, fog, bad)


@pytest.mark.slow
def test_grad_finite_at_singular_points(x64):
    """The spec's singular points: Theta == Phi (pixels 0 and 1 either side), the outer cone edge
    with falloff P < 1 (pixel 1), a zero normal (2), shininess 0 where max(R.V, 0) = 0 (3, Phong)
    or max(N.H, 0) = 0 (6, Blinn), a masked NaN pixel (4); and, beyond the spec's list, a pixel
    at the spot lights' position which is also the eye (7: |v| = 0, d = 0, L = V = 0): values
    and gradients with respect to every leaf are finite. (far == near: see
    test_fog_far_rounding_onto_near_is_a_step.)"""
    p = [[2 * math.tan(0.3), 0, -2.0], [2 * math.tan(0.5), 0, -2.0], [0, 0, -3.0],
         [-4.0, 0, -2.0], [np.nan, 0, -2.0], [0, 0, -4.0], [0, 0, 2.0], [0, 0, 0.0]]
    n = [[0, 0, 1.0], [0, 0, 1.0], [0, 0, 0.0], [0, 0, 1.0], [0, 0, np.nan], [0, 0, 1.0],
         [0, 0, 1.0], [0, 0, 1.0]]
    mask = [True, True, True, True, False, True, True, True]
    _assert_finite_value_and_grads(SINGULAR_LIGHTS, n, p, mask, [2, 3, 5, 0, 1, 4, 0, 4])


# --------------------------------------------------------------------------------------------
# 4. structure of the traced program
# --------------------------------------------------------------------------------------------


def _jaxpr(scene, gbuffer):
    return jax.make_jaxpr(lambda s, g: dl.shade(s, g))(scene, gbuffer)


@pytest.fixture
def small_gbuffer(random_gbuffer):
    return to_dl_gbuffer(random_gbuffer | {"albedo": None})


def _scene(lights, specular="blinn", fog=None):
    return to_dl_scene(scene_dict(lights, material(ka=0.1, kd=0.5, ks=0.5, shininess=8.0),
                                  global_ambient=0.1, fog=fog, specular=specular))


FOG = {"color": np.array([0.3, 0.3, 0.3]), "near": 3.0, "far": 6.0}


# A power x^ns is traced either as `pow` or as exp(ns * log(x)).
POWER_PRIMITIVES = {"pow", "exp", "log", "log1p", "expm1"}


def _has_power(prims):
    return "pow" in prims or {"exp", "log"} <= prims


def test_no_pow_without_specular(small_gbuffer):
    diffuse_only = _scene([directional([0, 0, -1.0])], specular=None)
    prims = all_primitives(_jaxpr(diffuse_only, small_gbuffer))
    assert not prims & POWER_PRIMITIVES, prims & POWER_PRIMITIVES
    for model in ("blinn", "phong"):
        shiny = _scene([directional([0, 0, -1.0])], specular=model)
        assert _has_power(all_primitives(_jaxpr(shiny, small_gbuffer))), model


def test_no_scalar_pow_in_any_program(small_gbuffer):
    """Every power (specular ``n_s``, spot falloff ``P``) is ``exp(p log x)``: XLA CPU compiles
    ``lax.pow`` to one scalar ``powf`` call per element (the spot forward pass at 1024 x 1024
    with 4 lights took 38 ms with it, 16 ms without). Value, forward mode and reverse mode."""
    lights = [spot([0, 0, 0.0], [0, 0, -1.0], 0.2, 0.4, 2.0),
              point([0, 0, 0.0], attenuation=np.array([1.0, 0.1, 0]))]
    for model in ("blinn", "phong"):
        scene = _scene(lights, model, FOG)
        params, static = eqx.partition(scene, eqx.is_inexact_array)

        def loss(p, static=static):
            return jnp.sum(dl.shade(eqx.combine(p, static), small_gbuffer))

        for jaxpr in (_jaxpr(scene, small_gbuffer), jax.make_jaxpr(jax.grad(loss))(params),
                      jax.make_jaxpr(lambda p: jax.jvp(loss, (p,), (p,)))(params)):
            prims = all_primitives(jaxpr)
            assert "pow" not in prims and {"exp", "log"} <= prims, model


def test_no_cos_without_spot_lights(small_gbuffer):
    base = [directional([0, 0, -1.0]), point([0, 0, 0.0], attenuation=np.array([1.0, 0.1, 0]))]
    for model in ("blinn", "phong", None):
        for fog in (None, FOG):
            prims = all_primitives(_jaxpr(_scene(base, model, fog), small_gbuffer))
            assert "cos" not in prims, (model, fog)
    with_spot = base + [spot([0, 0, 0.0], [0, 0, -1.0], 0.2, 0.4, 2.0)]
    assert "cos" in all_primitives(_jaxpr(_scene(with_spot), small_gbuffer))


def test_fog_scope_only_with_fog(small_gbuffer):
    lights = [directional([0, 0, -1.0]), spot([0, 0, 0.0], [0, 0, -1.0], 0.2, 0.4, 2.0)]
    assert "fog" not in scope_names(_jaxpr(_scene(lights), small_gbuffer))
    assert "fog" in scope_names(_jaxpr(_scene(lights, fog=FOG), small_gbuffer))


def test_attenuation_scope_only_with_attenuation(small_gbuffer):
    plain = [point([0, 0, 0.0]), spot([0, 0, 0.0], [0, 0, -1.0], 0.2, 0.4, 2.0),
             directional([0, 0, -1.0])]
    names = scope_names(_jaxpr(_scene(plain, fog=FOG), small_gbuffer))
    assert "attenuation" not in names
    assert "spotlight_effect" in names and "diffuse" in names and "ambient" in names
    att = np.array([1.0, 0.1, 0.01])
    for lights in ([point([0, 0, 0.0], attenuation=att)],
                   [spot([0, 0, 0.0], [0, 0, -1.0], 0.2, 0.4, 2.0, attenuation=att)]):
        assert "attenuation" in scope_names(_jaxpr(_scene(lights), small_gbuffer))


def test_specular_scopes_follow_the_model(small_gbuffer):
    lights = [point([0, 0, 0.0]), directional([0, 0, -1.0])]
    blinn = scope_names(_jaxpr(_scene(lights, "blinn"), small_gbuffer))
    phong = scope_names(_jaxpr(_scene(lights, "phong"), small_gbuffer))
    none = scope_names(_jaxpr(_scene(lights, None), small_gbuffer))
    assert "blinn_phong" in blinn and "phong" not in blinn
    assert "phong" in phong and "blinn_phong" not in phong
    assert not {"phong", "blinn_phong"} & none
    assert "spotlight_effect" not in blinn


def test_program_size_does_not_grow_with_light_count(small_gbuffer):
    rng = np.random.default_rng(0)

    def n_eqns(n):
        light = point(rng.normal(size=(n, 3)), ambient=rng.uniform(size=(n, 3)),
                      diffuse=rng.uniform(size=(n, 3)), specular=rng.uniform(size=(n, 3)),
                      attenuation=rng.uniform(0.5, 1.0, size=(n, 3)))
        sc = _scene([light], fog=FOG)
        assert sc.lights[0].count == n
        return len(all_eqns(_jaxpr(sc, small_gbuffer)))

    # one pass (N <= 4), whole passes, whole passes plus a remainder: three bounded programs
    assert n_eqns(1) == n_eqns(4)
    assert n_eqns(8) == n_eqns(64)
    assert n_eqns(5) == n_eqns(65)


def test_jaxpr_walker_recurses():
    """The walker sees inside jit, scan, cond and custom_jvp (else the tests above are vacuous)."""

    @jax.custom_jvp
    def f(x):
        with jax.named_scope("inner"):
            return jnp.sin(x)

    f.defjvp(lambda p, t: (f(p[0]), jnp.cos(p[0]) * t[0]))

    def g(x):
        y = jax.jit(lambda z: jnp.exp(z))(x)
        y = jax.lax.scan(lambda c, _: (c * 2.0 + f(c), None), y, None, length=3)[0]
        return jax.lax.cond(y > 0, lambda v: jnp.log(v), lambda v: jnp.tanh(v), y)

    jaxpr = jax.make_jaxpr(g)(1.0)
    assert {"exp", "sin", "log", "tanh"} <= all_primitives(jaxpr)
    assert "inner" in scope_names(jaxpr)


# --------------------------------------------------------------------------------------------
# 5. argument validation: ValueError/TypeError naming the argument
# --------------------------------------------------------------------------------------------

BAD = (ValueError, TypeError)


def _ok_parts():
    light = dl.PointLight(position=jnp.array([0.0, 0.0, 0.0]), ambient=0.1, diffuse=1.0,
                          specular=1.0)
    mat = dl.Material(ka=0.1, kd=0.5, ks=0.5, shininess=8.0)
    g = dl.GBuffer(normal=jnp.ones((4, 4, 3)), position=-jnp.ones((4, 4, 3)))
    return light, mat, g


def test_valid_parts_shade():
    light, mat, g = _ok_parts()
    assert dl.shade(dl.Scene([light], mat), g).shape == (4, 4, 3)


def test_gbuffer_shape_mismatch():
    _, mat, _ = _ok_parts()
    with pytest.raises(BAD, match=r"(?i)position|normal"):
        g = dl.GBuffer(normal=jnp.ones((4, 4, 3)), position=jnp.ones((4, 5, 3)))
        dl.shade(dl.Scene([], mat), g)
    with pytest.raises(BAD, match=r"(?i)normal"):
        g = dl.GBuffer(normal=jnp.ones((4, 4)), position=jnp.ones((4, 4, 3)))
        dl.shade(dl.Scene([], mat), g)
    with pytest.raises(BAD, match=r"(?i)mask"):
        g = dl.GBuffer(normal=jnp.ones((4, 4, 3)), position=jnp.ones((4, 4, 3)),
                       mask=jnp.ones((4, 5), bool))
        dl.shade(dl.Scene([], mat), g)
    with pytest.raises(BAD, match=r"(?i)albedo"):
        g = dl.GBuffer(normal=jnp.ones((4, 4, 3)), position=jnp.ones((4, 4, 3)),
                       albedo=jnp.ones((4, 3, 3)))
        dl.shade(dl.Scene([], dl.Material(ka=0.1, kd=None, ks=0.5, shininess=8.0)), g)


def test_negative_shininess():
    light, _, g = _ok_parts()
    with pytest.raises(BAD, match=r"(?i)shininess"):
        dl.shade(dl.Scene([light], dl.Material(ka=0.1, kd=0.5, ks=0.5, shininess=-1.0)), g)


def test_inner_angle_above_outer_angle():
    _, mat, g = _ok_parts()
    with pytest.raises(BAD, match=r"(?i)inner_angle|outer_angle"):
        light = dl.SpotLight(position=jnp.zeros(3), direction=jnp.array([0.0, 0.0, -1.0]),
                             inner_angle=0.5, outer_angle=0.3, falloff=1.0, ambient=0.0,
                             diffuse=1.0, specular=0.0)
        dl.shade(dl.Scene([light], mat), g)


def test_fog_far_equal_to_near():
    with pytest.raises(ValueError, match=r"LinearFog.far: must be > near"):
        dl.LinearFog(color=0.5, near=3.0, far=3.0)


def test_fog_far_below_near():
    light, mat, g = _ok_parts()
    with pytest.raises(BAD, match=r"(?i)far|near"):
        fog = dl.LinearFog(color=jnp.array([0.5, 0.5, 0.5]), near=5.0, far=2.0)
        dl.shade(dl.Scene([light], mat, fog=fog), g)


@pytest.mark.parametrize("position", [(1.0, 2.0), ((0.0, 0.0, 0.0, 1.0),), np.zeros((2, 2, 3))])
def test_wrong_light_position_shape(position):
    _, mat, g = _ok_parts()
    with pytest.raises(BAD, match=r"(?i)position"):
        light = dl.PointLight(position=jnp.asarray(position), ambient=0.1, diffuse=1.0,
                              specular=1.0)
        dl.shade(dl.Scene([light], mat), g)


def test_light_field_count_mismatch():
    # 2 positions but 3 diffuse colours: the fields disagree on N
    _, mat, g = _ok_parts()
    with pytest.raises(BAD, match=r"(?i)diffuse|position"):
        light = dl.PointLight(position=jnp.zeros((2, 3)), ambient=0.1,
                              diffuse=jnp.ones((3, 3)), specular=1.0)
        dl.shade(dl.Scene([light], mat), g)


def test_kd_twice_or_never():
    light, _, _ = _ok_parts()
    n, p = jnp.ones((4, 4, 3)), -jnp.ones((4, 4, 3))
    with_albedo = dl.GBuffer(normal=n, position=p, albedo=jnp.full((4, 4, 3), 0.5))
    without = dl.GBuffer(normal=n, position=p)
    with pytest.raises(ValueError, match=r"(?i)kd|albedo"):
        dl.shade(dl.Scene([light], dl.Material(ka=0.1, kd=0.5, ks=0.5, shininess=8.0)),
                 with_albedo)
    with pytest.raises(ValueError, match=r"(?i)kd|albedo"):
        dl.shade(dl.Scene([light], dl.Material(ka=0.1, kd=None, ks=0.5, shininess=8.0)),
                 without)
    # one source of truth is fine either way
    dl.shade(dl.Scene([light], dl.Material(ka=0.1, kd=None, ks=0.5, shininess=8.0)), with_albedo)


def test_unknown_specular_model():
    light, mat, _ = _ok_parts()
    with pytest.raises(BAD, match=r"(?i)specular"):
        dl.Scene([light], mat, specular="cook-torrance")


@pytest.mark.parametrize("bad", ["sun", None, 3.0])
def test_non_light_in_lights(bad):
    light, mat, _ = _ok_parts()
    with pytest.raises(BAD, match=r"(?i)lights"):
        dl.Scene([light, bad], mat)


def test_x64_fixture_restores():
    before = bool(jax.config.read("jax_enable_x64"))
    with enable_x64(not before):
        assert jnp.zeros(1).dtype == (jnp.float64 if not before else jnp.float32)
    assert bool(jax.config.read("jax_enable_x64")) == before


def test_gbuffer_from_numpy_compiles_nothing(caplog):
    """NumPy G-buffers reach JAX through device_put: no program is compiled per new shape (in
    jax 0.10 jnp.asarray of a NumPy array compiles one), and the dtype is the default float."""
    shape = (13, 29, 3)  # a shape no other test uses
    normal = np.random.default_rng(0).normal(size=shape)
    with jax.log_compiles(True), caplog.at_level("WARNING"):
        gb = dl.GBuffer(normal, normal + 1.0, albedo=np.full(shape, 0.5, np.float32))
    compiled = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
    assert not compiled, compiled
    assert gb.normal.dtype == jnp.result_type(float) and gb.albedo.dtype == np.float32


def test_lights_of_a_new_count_compile_nothing(caplog):
    """Fields given without the light axis are broadcast on the host (jnp.broadcast_to of a
    concrete array compiles a program per new light count in jax 0.10: ~66 ms a light)."""
    n = 23  # a light count no other test uses
    with jax.log_compiles(True), caplog.at_level("WARNING"):
        lights = [
            dl.PointLight(np.zeros((n, 3)), ambient=0.1, diffuse=(1.0, 0.9, 0.8), specular=0.5,
                          attenuation=(1.0, 0.1, 0.01)),
            dl.SpotLight(np.zeros((n, 3)), (0.0, 0.0, -1.0), inner_angle=0.2, outer_angle=0.4,
                         falloff=1.0, ambient=0.1, diffuse=1.0, specular=0.5),
            dl.DirectionalLight(np.ones((n, 3)), ambient=0.1, diffuse=1.0, specular=0.5),
        ]
    compiled = [r.getMessage() for r in caplog.records if "Compiling" in r.getMessage()]
    assert not compiled, compiled
    for light in lights:
        assert light.count == n
        np.testing.assert_array_equal(np.asarray(light.ambient), np.full((n, 3), 0.1, np.float32))
        assert light.ambient.dtype == jnp.result_type(float)
    np.testing.assert_array_equal(np.asarray(lights[0].diffuse)[5], np.float32([1.0, 0.9, 0.8]))
    np.testing.assert_array_equal(np.asarray(lights[0].attenuation)[n - 1],
                                  np.float32([1.0, 0.1, 0.01]))
