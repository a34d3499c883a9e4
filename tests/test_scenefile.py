"""Scene files (JSON/TOML): exact round trips, hand-written files, key-path errors, fit specs.

References: scenes built directly with the constructors, the standard library's json/tomllib as
parsers, and tomli-w (when installed) as an independent TOML writer.
"""

from __future__ import annotations

import json
import os
import tomllib

import equinox as eqx
import jax
import numpy as np
import pytest
from conftest import enable_x64

import difflight as dl
from difflight import io
from difflight._scenefile import _dump_toml, fit_spec_from_dict, parameter_getter


def _rich_scene(maps: bool = True) -> dl.Scene:
    rng = np.random.default_rng(3)
    lights = [
        dl.PointLight(position=[[1.0, 2.0, 3.0], [-1.0, 0.5, -2.0]], ambient=0.1,
                      diffuse=[[0.9, 0.8, 0.7], [0.2, 0.3, 0.4]], specular=(1.0, 0.5, 0.25),
                      attenuation=[[1.0, 0.1, 0.01], [1.0, 0.0, 0.2]]),
        dl.PointLight(position=(0.1, 0.2, 0.3), ambient=0.0, diffuse=0.7, specular=0.3),
        dl.DirectionalLight(direction=[[0.0, -1.0, 0.0], [0.3, -0.2, -1.0], [1e-8, -3.0, 0.5]],
                            ambient=[0.01, 0.02, 0.03], diffuse=0.1, specular=-0.0),
        dl.SpotLight(position=[[0.0, 3.0, 0.0], [1.0, 1.0, 1.0]], direction=(0.0, -1.0, 0.0),
                     inner_angle=[0.2, 0.4], outer_angle=[0.5, 0.4], falloff=2.0,
                     ambient=0.0, diffuse=[0.6, 0.7, 1.0], specular=0.8,
                     attenuation=(1.0, 0.02, 0.01)),
        dl.SpotLight(position=(0.0, 1.0, 0.0), direction=(0.1, -1.0, 0.2), inner_angle=0.0,
                     outer_angle=np.pi, falloff=0.0, ambient=1 / 3, diffuse=0.1, specular=0.2),
    ]
    h, w = 4, 5
    material = dl.Material(
        ka=0.1,
        kd=rng.uniform(size=(h, w, 3)) if maps else (0.7, 0.45, 0.3),
        ks=[0.5],
        shininess=rng.uniform(1, 64, size=(h, w, 1)) if maps else 24.0,
        emissive=(0.01, 0.0, 0.0),
    )
    return dl.Scene(lights=lights, material=material, global_ambient=(0.05, 0.05, 0.06),
                    fog=dl.LinearFog(color=0.5, near=2.0, far=9.5), specular="phong")


def _variants():
    base = _rich_scene(maps=False)
    no_fog = eqx.tree_at(lambda s: s.fog, base, None, is_leaf=lambda x: x is None)
    kd_none = eqx.tree_at(lambda s: s.material.kd, base, None, is_leaf=lambda x: x is None)
    return {
        "rich": _rich_scene(),
        "no_fog_blinn": dl.Scene(base.lights, base.material, 0.2, None, "blinn"),
        "no_specular": dl.Scene(base.lights[:1], base.material, 0.0, base.fog, None),
        "no_lights": dl.Scene([], base.material),
        "kd_from_albedo": dl.Scene(kd_none.lights, kd_none.material, 0.1, no_fog.fog),
        "demo": dl.scenes.demo_scene(fog=True),
        **_convention_variants(base),
    }


def _convention_variants(base):
    """Issue 23: convention, viewer, two-sided with a back material, the three fogs and their
    distances, light ranges."""
    gl_spot = dl.SpotLight(position=(0.0, 1.0, 0.0), direction=(0.1, -1.0, 0.2),
                           inner_angle=0.0, outer_angle=[0.5], falloff=12.5, ambient=0.1,
                           diffuse=0.3, specular=0.2, range=7.5)
    ranged = dl.PointLight(position=[[1.0, 2.0, 3.0], [-1.0, 0.5, -2.0]], ambient=0.1,
                           diffuse=0.5, specular=0.5, attenuation=(1.0, 0.1, 0.0),
                           range=[4.0, 9.25])
    back = dl.Material(ka=0.2, kd=(0.1, 0.6, 0.3), ks=0.25, shininess=7.0, emissive=0.01)
    return {
        "opengl_two_sided_exp": dl.Scene(
            [gl_spot, ranged], base.material, 0.1, dl.ExpFog(0.4, 0.05, distance="depth"),
            "blinn", convention="opengl", local_viewer=False, two_sided=True,
            back_material=back),
        "d3d9_exp2": dl.Scene([ranged, base.lights[3]], base.material, 0.0,
                              dl.Exp2Fog((0.3, 0.2, 0.1), 0.125), "phong", convention="d3d9"),
        "two_sided_front_for_both_linear_depth": dl.Scene(
            base.lights, base.material, 0.0, dl.LinearFog(0.5, 2.0, 9.5, distance="depth"),
            two_sided=True),
    }


def assert_same_scene(a: dl.Scene, b: dl.Scene):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    assert ta == tb  # same light types, order, None-ness, static specular model
    assert a.specular == b.specular
    assert (a.convention, a.local_viewer, a.two_sided) == (b.convention, b.local_viewer,
                                                           b.two_sided)
    assert type(a.fog) is type(b.fog) and getattr(a.fog, "distance", None) == getattr(
        b.fog, "distance", None)
    for x, y in zip(la, lb, strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype
        # bit-exact, so -0.0 and 0.0 differ
        np.testing.assert_array_equal(x.view(f"u{x.itemsize}"), y.view(f"u{y.itemsize}"))


@pytest.mark.parametrize("precision", ["x32", "x64"])
@pytest.mark.parametrize("ext", ["json", "toml"])
@pytest.mark.parametrize("name", list(_variants()))
def test_file_round_trip_is_exact(tmp_path, ext, name, precision):
    with enable_x64(precision == "x64"):
        scene = _variants()[name]
        path = tmp_path / f"scene.{ext}"
        io.write_scene(path, scene)
        assert_same_scene(io.read_scene(path), scene)


def test_maps_are_written_beside_as_npy(tmp_path):
    scene = _rich_scene()
    io.write_scene(tmp_path / "s.toml", scene)
    assert sorted(os.listdir(tmp_path)) == ["s.kd.npy", "s.shininess.npy", "s.toml"]
    data = tomllib.loads((tmp_path / "s.toml").read_text())
    assert data["material"]["kd"] == {"file": "s.kd.npy"}
    np.testing.assert_array_equal(np.load(tmp_path / "s.kd.npy"), np.asarray(scene.material.kd))
    # relative paths resolve against the scene file, not the working directory
    other = tmp_path / "elsewhere"
    other.mkdir()
    cwd = os.getcwd()
    try:
        os.chdir(other)
        assert_same_scene(io.read_scene(tmp_path / "s.toml"), scene)
    finally:
        os.chdir(cwd)


def test_dict_round_trip_inlines_maps():
    scene = _rich_scene()
    d = json.loads(json.dumps(io.scene_to_dict(scene)))
    assert np.asarray(d["material"]["kd"]).shape == (4, 5, 3)
    assert_same_scene(io.scene_from_dict(d), scene)


def test_shortest_decimals_and_compact_lights():
    d = io.scene_to_dict(dl.scenes.demo_scene())
    assert d["lights"][0]["ambient"] == 0.02  # float32 0.02 written as 0.02, grey as a scalar
    assert d["lights"][0]["position"] == [2.0, 2.5, -2.0]  # one light: no light axis
    assert d["specular"] == "blinn" and "fog" not in d


def test_toml_emitter_agrees_with_tomli_w():
    tomli_w = pytest.importorskip("tomli_w")
    d = io.scene_to_dict(_rich_scene(), fit={"free": ["material.kd", "lights[3].inner_angle"],
                                             "constraints": {"material.kd": {"min": 0, "max": 1}}})
    assert tomllib.loads(_dump_toml(d)) == tomllib.loads(tomli_w.dumps(d))


HAND_WRITTEN = """
specular = "blinn"
global_ambient = [0.05, 0.05, 0.06]
free = ["material.kd", "material.ks", "material.shininess", "lights[0].position"]

[material]
ka = 0.3
kd = [0.7, 0.45, 0.3]
ks = 0.5
shininess = 24

[[lights]]
type = "point"
position = [2.0, 2.5, -2.0]
ambient = 0.02
diffuse = [0.9, 0.8, 0.7]
specular = 1.0
attenuation = [1.0, 0.05, 0.02]

[[lights]]
type = "spot"
position = [[-2.0, 3.0, -3.0], [2.0, 3.0, -3.0]]
direction = [0.5, -1.0, -0.3]
inner_angle = [0.35, 0.2]
outer_angle = 0.6
falloff = 1.5
ambient = 0
diffuse = [0.6, 0.7, 1.0]
specular = 0.8

[fog]
color = [0.6, 0.65, 0.7]
near = 4.0
far = 14.0

[constraints]
"material.shininess" = { min = 1.0, max = 200.0 }
"material.kd" = { min = 0.0, max = [1.0, 1.0, 1.0] }
"""


def test_hand_written_toml_equals_constructors(tmp_path):
    path = tmp_path / "hand.toml"
    path.write_text(HAND_WRITTEN)
    want = dl.Scene(
        lights=[
            dl.PointLight(position=(2.0, 2.5, -2.0), ambient=0.02, diffuse=(0.9, 0.8, 0.7),
                          specular=1.0, attenuation=(1.0, 0.05, 0.02)),
            dl.SpotLight(position=[[-2.0, 3.0, -3.0], [2.0, 3.0, -3.0]],
                         direction=(0.5, -1.0, -0.3), inner_angle=[0.35, 0.2], outer_angle=0.6,
                         falloff=1.5, ambient=0.0, diffuse=(0.6, 0.7, 1.0), specular=0.8),
        ],
        material=dl.Material(ka=0.3, kd=(0.7, 0.45, 0.3), ks=0.5, shininess=24.0),
        global_ambient=(0.05, 0.05, 0.06),
        fog=dl.LinearFog(color=(0.6, 0.65, 0.7), near=4.0, far=14.0),
        specular="blinn",
    )
    assert_same_scene(io.read_scene(path), want)
    spec = io.read_fit_spec(path)
    assert spec["free"] == ["material.kd", "material.ks", "material.shininess",
                            "lights[0].position"]
    assert spec["constraints"]["material.shininess"] == {"min": 1.0, "max": 200.0}
    np.testing.assert_array_equal(spec["constraints"]["material.kd"]["max"], [1.0, 1.0, 1.0])
    # the written form of the same scene and fit reads back to the same spec
    io.write_scene(tmp_path / "again.json", want, fit=spec)
    again = io.read_fit_spec(tmp_path / "again.json")
    assert again["free"] == spec["free"]
    assert again["constraints"]["material.shininess"] == spec["constraints"]["material.shininess"]


def test_json_null_forms(tmp_path):
    d = io.scene_to_dict(dl.scenes.demo_scene())
    d["specular"] = None
    d["fog"] = None
    d["material"]["kd"] = None
    d["lights"][0]["attenuation"] = None
    s = io.scene_from_dict(d)
    assert s.specular is None and s.fog is None and s.material.kd is None
    assert s.lights[0].attenuation is None


def test_parameter_getter_works_with_tree_at():
    scene = dl.scenes.demo_scene()
    get = parameter_getter("lights[2].inner_angle", scene)
    new = eqx.tree_at(get, scene, np.array([0.1], np.float32))
    assert float(new.lights[2].inner_angle[0]) == pytest.approx(0.1)
    np.testing.assert_array_equal(parameter_getter("material.kd")(scene), scene.material.kd)


def test_material_map_from_png_is_srgb_decoded(tmp_path):
    enc = np.random.default_rng(1).integers(0, 256, size=(3, 4, 3)).astype(np.uint8)
    import imageio.v3 as iio

    iio.imwrite(tmp_path / "kd.png", enc)
    d = io.scene_to_dict(dl.scenes.demo_scene())
    d["material"]["kd"] = {"file": "kd.png"}
    (tmp_path / "s.json").write_text(json.dumps(d))
    s = io.read_scene(tmp_path / "s.json")
    np.testing.assert_allclose(np.asarray(s.material.kd), io.srgb_decode(enc / 255.0), atol=1e-6)


# --------------------------------------------------------------------------------------------
# Errors name the key path
# --------------------------------------------------------------------------------------------


def _bad(tmp_path, mutate, ext="json"):
    d = io.scene_to_dict(dl.scenes.demo_scene(fog=True))
    mutate(d)
    path = tmp_path / f"bad.{ext}"
    if ext == "json":
        path.write_text(json.dumps(d))
    else:
        path.write_text(_dump_toml(d))
    return path


@pytest.mark.parametrize("ext", ["json", "toml"])
def test_unknown_light_type(tmp_path, ext):
    path = _bad(tmp_path, lambda d: d["lights"][1].update(type="area"), ext)
    with pytest.raises(io.SceneFileError,
                       match=r"bad\.\w+: lights\[1\]\.type: unknown light type 'area' \(expected "
                             r"\"point\", \"directional\" or \"spot\"\)"):
        io.read_scene(path)


@pytest.mark.parametrize("ext", ["json", "toml"])
def test_negative_shininess(tmp_path, ext):
    path = _bad(tmp_path, lambda d: d["material"].update(shininess=-2.0), ext)
    with pytest.raises(io.SceneFileError, match=r"material\.shininess: must be >= 0, got minimum"):
        io.read_scene(path)


@pytest.mark.parametrize("mutate, pattern", [
    (lambda d: d["lights"][2].update(inner_angle=0.9),
     r"lights\[2\]\.inner_angle: must be <= outer_angle"),
    (lambda d: d["lights"][0].update(colour=1.0),
     r"lights\[0\]\.colour: unknown key \(expected one of: type, position, ambient"),
    (lambda d: d.update(eye=[0, 0, 0]), r"eye: unknown key"),  # camera is a key (issue 18)
    (lambda d: d.update(camera=[0, 0, 0]), r"camera: expected a table/object, got a list"),
    (lambda d: d["material"].pop("kd"), r"material\.kd: missing \(give a value, or \"albedo\""),
    (lambda d: d["lights"][1].pop("direction"),
     r"lights\[1\]\.direction: missing \(required for a directional light\)"),
    (lambda d: d["lights"][0].update(position=[1.0, "2", 3.0]),
     r"lights\[0\]\.position\[1\]: expected a number or a list of numbers, got a string"),
    (lambda d: d["material"].update(ks=True), r"material\.ks: expected a number .* got a boolean"),
    (lambda d: d["material"].update(kd="kd.npy"),
     r"material\.kd: expected a number, a list, a map \{file = \"...\"\}, or \"albedo\"; got "
     r"the string 'kd.npy'"),
    (lambda d: d["material"].update(ka=10**400), r"material\.ka: number too large"),
    (lambda d: d["lights"][0].update(position=[[1.0, 2.0, 3.0], [1.0, 2.0]]),
     r"lights\[0\]\.position: ragged nested list"),
    (lambda d: d["lights"][0].update(position=[1.0, 2.0]),
     r"lights\[0\]\.position: expected shape \(3,\) or \(N, 3\), got \(2,\)"),
    (lambda d: d["lights"][0].update(attenuation=[1.0, -0.1, 0.0]),
     r"lights\[0\]\.attenuation: must be >= 0"),
    (lambda d: d["fog"].update(far=1.0), r"fog\.far: must be > near"),
    (lambda d: d.update(specular="cook-torrance"),
     r"specular: expected \"blinn\", \"phong\" or \"none\", got 'cook-torrance'"),
    (lambda d: d.update(version=2), r"version: unsupported schema version 2"),
    (lambda d: d.update(lights={"type": "point"}), r"lights: expected a list of light tables"),
    (lambda d: d["material"].update(kd={"file": "missing.npy"}),
     r"material\.kd\.file: .*missing\.npy: no such file"),
    (lambda d: d.update(free=["lights[7].position"]),
     r"free\[0\]: lights\[7\]\.position: the scene has 3 light\(s\)"),
    (lambda d: d.update(free=["lights[1].position"]),
     r"free\[0\]: lights\[1\]\.position: a directional light has no position"),
    (lambda d: d.update(free=["material.colour"]), r"free\[0\]: material\.colour: unknown"),
    (lambda d: d.update(free=["material.kd", "material.kd"]), r"free\[1\]: .* listed twice"),
    (lambda d: d.update(free=["material.kd"], constraints={"material.ks": {"min": 0}}),
     r"constraints\.material\.ks: constrains a parameter that is not in free"),
    (lambda d: d.update(free=["material.kd"], constraints={"material.kd": {"min": 1, "max": 0}}),
     r"constraints\.material\.kd\.min: must be <= max"),
    (lambda d: d.update(free=["material.kd"], constraints={"material.kd": {"lo": 1}}),
     r"constraints\.material\.kd\.lo: unknown key \(expected one of: min, max\)"),
    (lambda d: d.update(free=["material.kd"], constraints={"material.kd": {"max": [1, 2]}}),
     r"constraints\.material\.kd\.max: shape \(2,\) does not broadcast"),
])
def test_bad_values_name_the_key_path(tmp_path, mutate, pattern):
    path = _bad(tmp_path, mutate)
    with pytest.raises(io.SceneFileError, match=pattern):
        io.read_scene(path)


def test_kd_none_cannot_be_free(tmp_path):
    def mutate(d):
        d["material"]["kd"] = "albedo"
        d["free"] = ["material.kd"]

    with pytest.raises(io.SceneFileError, match=r"free\[0\]: material\.kd: is None"):
        io.read_fit_spec(_bad(tmp_path, mutate, "toml"))


def test_syntax_errors_and_file_types(tmp_path):
    (tmp_path / "a.toml").write_text("[material\nka = 1")
    with pytest.raises(io.SceneFileError, match=r"a\.toml: invalid TOML"):
        io.read_scene(tmp_path / "a.toml")
    (tmp_path / "a.json").write_text('{"material": {"ka": 1,}}')
    with pytest.raises(io.SceneFileError, match=r"a\.json: invalid JSON at line 1"):
        io.read_scene(tmp_path / "a.json")
    (tmp_path / "d.json").write_text('{"specular": "blinn", "specular": "phong"}')
    with pytest.raises(io.SceneFileError, match=r"specular: duplicate key"):
        io.read_scene(tmp_path / "d.json")
    with pytest.raises(io.SceneFileError, match=r"unsupported scene file type '.yaml'"):
        io.read_scene(tmp_path / "a.yaml")
    with pytest.raises(io.SceneFileError, match="no such file"):
        io.read_scene(tmp_path / "none.toml")
    with pytest.raises(TypeError, match="expected a Scene"):
        io.scene_to_dict({"lights": []})


def test_fit_spec_from_dict_normalises():
    scene = dl.scenes.demo_scene()
    spec = fit_spec_from_dict({"free": ["global_ambient"],
                               "constraints": {"global_ambient": {"max": 1}}}, scene)
    assert spec == {"free": ["global_ambient"], "constraints": {"global_ambient": {"max": 1.0}}}
    assert io.scene_to_dict(scene, fit={"free": []}).get("free") is None


# --------------------------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------------------------


def test_scene_write_failure_keeps_old_file(tmp_path, monkeypatch):
    path = tmp_path / "s.toml"
    io.write_scene(path, dl.scenes.demo_scene())
    old = path.read_text()
    real = type(path).write_text

    def half_then_fail(self, text, **kw):
        real(self, text[: len(text) // 2], **kw)
        raise OSError("disk full")

    monkeypatch.setattr(type(path), "write_text", half_then_fail)
    with pytest.raises(OSError, match="disk full"):
        io.write_scene(path, dl.scenes.demo_scene(fog=True), overwrite=True)
    monkeypatch.undo()
    assert path.read_text() == old
    assert os.listdir(tmp_path) == ["s.toml"]
    with pytest.raises(FileExistsError, match="overwrite"):
        io.write_scene(path, dl.scenes.demo_scene(fog=True))
    with pytest.raises(ValueError, match=r"write_scene\.path: expected a \.json or \.toml"):
        io.write_scene(tmp_path / "s.yaml", dl.scenes.demo_scene())


@pytest.mark.parametrize(("patch", "message"), [
    ({"convention": "vulkan"}, "convention: expected"),
    ({"local_viewer": "no"}, "local_viewer: expected true or false"),
    ({"fog": {"type": "exp", "color": 0.5}}, "fog.density: missing"),
    ({"fog": {"type": "fog", "color": 0.5}}, "fog.type: expected"),
    ({"fog": {"type": "exp2", "color": 0.5, "density": -1.0}}, "fog.density: must be >= 0"),
    ({"fog": {"color": 0.5, "near": 1.0, "far": 2.0, "distance": "z"}}, "fog.distance"),
    ({"back_material": {"ka": 0.1, "kd": 0.5, "ks": 0.1, "shininess": 2.0}},
     "back_material: only with two_sided"),
    ({"convention": "opengl", "lights": [{"type": "spot", "position": [0, 0, 0],
      "direction": [0, 0, -1], "inner_angle": 0.1, "outer_angle": 0.5, "falloff": 1.0,
      "ambient": 0, "diffuse": 1, "specular": 0}]}, "inner_angle"),
    ({"lights": [{"type": "point", "position": [0, 0, 0], "ambient": 0, "diffuse": 1,
                  "specular": 0, "range": -2.0}]}, r"lights\[0\]\.range: must be >= 0"),
])
def test_convention_keys_errors_name_the_key(patch, message):
    data = {"material": {"ka": 0.1, "kd": 0.5, "ks": 0.1, "shininess": 2.0}} | patch
    with pytest.raises(dl.io.SceneFileError, match=message):
        dl.io.scene_from_dict(data)


def test_fog_density_is_a_parameter_path():
    scene = dl.Scene([], dl.Material(0.1, 0.5, 0.1, 2.0), fog=dl.ExpFog(0.5, 0.2))
    assert float(parameter_getter("fog.density", scene)(scene)) == np.float32(0.2)
    with pytest.raises(ValueError, match="the scene.s ExpFog has no near"):
        parameter_getter("fog.near", scene)
