"""`difflight render --mesh ... --camera ...` and `difflight fit --target ...` (issue 18, CLI).

The references call the library directly (``dl.io.read_mesh``, ``dl.PerspectiveCamera`` built
here, ``dl.rasterize``, ``dl.shade_mesh``), never the CLI's own helpers; the CLI runs in-process
through ``main(argv)``.
"""

import json

import numpy as np
import pytest
import trimesh

import difflight as dl
from difflight import io
from difflight._cli import main

H, W = 48, 64
EYE, TARGET, FOV = (0.3, 0.8, 3.2), (0.0, 0.0, 0.0), 0.75
CAMERA = {"width": W, "height": H, "eye": list(EYE), "target": list(TARGET), "fov_y": FOV}


def _scene(kd=(0.6, 0.45, 0.3), ks=0.4, shininess=20.0, position=(1.5, 2.5, 2.0)):
    """World-space lights: a point light above right, a directional fill."""
    return dl.Scene(
        [dl.PointLight(position=position, ambient=0.02, diffuse=(0.9, 0.85, 0.8), specular=1.0),
         dl.DirectionalLight(direction=(0.4, -1.0, -0.5), ambient=0.0, diffuse=0.3,
                             specular=0.2)],
        dl.Material(ka=0.2, kd=kd, ks=ks, shininess=shininess), 0.04)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A sphere on a floor (so that shadows fall) as PLY, a bad mesh, a scene file."""
    d = tmp_path_factory.mktemp("mesh")
    sphere = trimesh.creation.icosphere(1, radius=0.6)
    sphere.apply_translation((0.0, 0.15, 0.0))
    floor = trimesh.Trimesh([[-2, -0.5, -2], [2, -0.5, -2], [2, -0.5, 2], [-2, -0.5, 2]],
                            [[0, 2, 1], [0, 3, 2]], process=False)
    trimesh.util.concatenate([sphere, floor]).export(d / "mesh.ply")
    (d / "bad.obj").write_text("this is not a mesh\n")
    io.write_scene(d / "s.toml", _scene())
    return d


def _camera(dtype=None):
    return dl.PerspectiveCamera(dl.look_at(np.asarray(EYE, dtype), np.asarray(TARGET, dtype)),
                                W, H, FOV)


def _reference(scene, path, camera, shading="phong", shadows=False):
    mesh = io.read_mesh(path)
    fragments = dl.rasterize(mesh, camera)
    # nonfinite="mask" as the CLI (no NaN here): the same compiled program, one compile
    return np.asarray(dl.shade_mesh(scene, mesh, fragments, camera, shading, shadows=shadows,
                                    nonfinite="mask"))


# ---------------------------------------------------------------------------------------------
# render
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shading, shadows", [("phong", False), ("gouraud", False),
                                              ("flat", False), ("phong", True),
                                              ("gouraud", True), ("flat", True)])
def test_render_mesh_equals_shade_mesh(files, tmp_path, shading, shadows):
    out = tmp_path / "r.npy"
    argv = ["render", "--scene", str(files / "s.toml"), "--mesh", str(files / "mesh.ply"),
            "--camera", json.dumps(CAMERA), "--shading", shading, "-o", str(out)]
    assert main(argv + (["--shadows"] if shadows else [])) == 0
    image = io.read_image(out)
    expect = _reference(_scene(), files / "mesh.ply", _camera(), shading, shadows)
    assert image.shape == (H, W, 3) and 0.3 < np.mean(expect > 0) < 1  # the mesh and background
    np.testing.assert_allclose(image, expect, rtol=0, atol=0)
    if shadows and shading == "phong":  # the floor under the sphere is darker without shadows
        # (gouraud and flat: the floor's few vertices and faces are all lit; the shadows of the
        # samples themselves are tested in tests/test_visibility.py)
        assert np.sum(expect < _reference(_scene(), files / "mesh.ply", _camera()) - 0.05) > 20


def test_render_png_and_exr_read_back(files, tmp_path):
    png, exr = tmp_path / "r.png", tmp_path / "r.exr"
    assert main(["render", "--scene", str(files / "s.toml"), "--mesh", str(files / "mesh.ply"),
                 "--camera", json.dumps(CAMERA), "--shading", "gouraud", "-o", str(png),
                 "--float-output", str(exr)]) == 0
    expect = _reference(_scene(), files / "mesh.ply", _camera(), "gouraud")
    np.testing.assert_allclose(io.read_image(exr), expect, rtol=0, atol=0)
    samples = np.asarray(io.read_image(png, linear=True)) * 255  # the 8-bit sRGB codes
    codes = np.round(io.srgb_encode(np.clip(expect, 0, 1)) * 255)
    assert np.max(np.abs(samples - codes)) <= 1


def _blender_matrix_world():
    """A Blender camera object's matrix_world: the inverse of look_at's view, times 2 (the
    object's scale, which the camera ignores)."""
    m = np.linalg.inv(np.asarray(dl.look_at(np.array(EYE), np.array(TARGET)).view_matrix,
                                 np.float64))
    m[:3, :3] *= 2.0
    return m


@pytest.mark.parametrize("form", ["scene file K", "camera file blender"])
def test_scene_file_names_mesh_and_camera(files, tmp_path, form):
    """A scene file's mesh (relative path) and camera; or a --camera file (Blender's lens)."""
    K = [[70.0, 0.0, 30.0], [0.0, 72.0, 25.0], [0.0, 0.0, 1.0]]
    text = (files / "s.toml").read_text()
    text = 'mesh = "../mesh/mesh.ply"\n' + text  # relative to the scene file's folder
    scene_dir = tmp_path / "scenes"
    scene_dir.mkdir()
    (tmp_path / "mesh").mkdir()
    (tmp_path / "mesh" / "mesh.ply").write_bytes((files / "mesh.ply").read_bytes())
    argv = ["render", "--scene", str(scene_dir / "s.toml"), "-o", str(tmp_path / "r.npy")]
    view = dl.look_at(np.array(EYE), np.array(TARGET))
    if form == "scene file K":
        text += "\n[camera]\n" + "\n".join(
            f"{k} = {json.dumps(v)}" for k, v in dict(width=W, height=H, eye=list(EYE),
                                                       target=list(TARGET), K=K).items()) + "\n"
        camera = dl.PerspectiveCamera.from_intrinsics(view, np.array(K), W, H)
    else:
        table = {"width": W, "height": H, "matrix_world": _blender_matrix_world().tolist(),
                 "lens": 35.0, "sensor_width": 32.0, "sensor_fit": "HORIZONTAL",
                 "shift_x": 0.05}
        (tmp_path / "cam.json").write_text(json.dumps({"camera": table}))
        argv += ["--camera", str(tmp_path / "cam.json")]
        camera = dl.PerspectiveCamera.from_blender(view, lens=35.0, sensor_width=32.0,
                                                   sensor_fit="HORIZONTAL", shift_x=0.05,
                                                   width=W, height=H)
    (scene_dir / "s.toml").write_text(text)
    assert main(argv) == 0
    expect = _reference(_scene(), files / "mesh.ply", camera)
    np.testing.assert_allclose(np.load(tmp_path / "r.npy"), expect, rtol=0, atol=2e-5)


def test_flags_override_the_scene_files_entries(files, tmp_path, capsys):
    """The file's shading and shadows are defaults; --shading and --no-shadows win; with
    --gbuffer the file's mesh and camera are left aside, with a note."""
    (tmp_path / "mesh.ply").write_bytes((files / "mesh.ply").read_bytes())
    io.write_scene(tmp_path / "s.toml", _scene(), camera=CAMERA,
                   mesh={"file": "mesh.ply", "shading": "phong", "shadows": True})
    run = lambda *a: main(["render", "--scene", str(tmp_path / "s.toml"), *a])  # noqa: E731
    assert run("-o", str(tmp_path / "a.npy")) == 0
    expect = _reference(_scene(), files / "mesh.ply", _camera(), "phong", shadows=True)
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), expect)
    assert run("--shading", "flat", "--no-shadows", "-o", str(tmp_path / "b.npy")) == 0
    expect = _reference(_scene(), files / "mesh.ply", _camera(), "flat")
    np.testing.assert_array_equal(np.load(tmp_path / "b.npy"), expect)
    assert run("--shading", "flat", "-o", str(tmp_path / "c.npy")) == 0  # the file's shadows
    expect = _reference(_scene(), files / "mesh.ply", _camera(), "flat", shadows=True)
    np.testing.assert_array_equal(np.load(tmp_path / "c.npy"), expect)
    g = tmp_path / "g.npz"
    np.savez(g, normal=np.tile([0.0, 0.0, 1.0], (6, 8, 1)),
             position=np.tile([0.0, 0.0, -3.0], (6, 8, 1)))
    assert run("--gbuffer", str(g), "-o", str(tmp_path / "d.npy")) == 0
    assert np.load(tmp_path / "d.npy").shape == (6, 8, 3)
    assert "note: --gbuffer: shades the G-buffer; " in capsys.readouterr().err


def test_builtin_lights_ride_with_the_camera(files, tmp_path):
    """No --scene: the built-in lights are given in the camera's view space."""
    out = tmp_path / "r.npy"
    assert main(["render", "--mesh", str(files / "mesh.ply"), "--camera", json.dumps(CAMERA),
                 "-o", str(out)]) == 0
    camera = _camera()
    to_world = dl.Camera(np.linalg.inv(np.asarray(camera.view.view_matrix, np.float64)))
    expect = _reference(to_world.transform(dl.scenes.demo_scene()), files / "mesh.ply", camera)
    np.testing.assert_allclose(np.load(out), expect, rtol=0, atol=2e-5)


# ---------------------------------------------------------------------------------------------
# scene files: the camera and mesh entries round-trip
# ---------------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".toml", ".json"])
def test_camera_and_mesh_entries_round_trip(tmp_path, suffix):
    from difflight import _scenefile

    camera = dl.PerspectiveCamera.from_blender(
        dl.look_at(np.array(EYE), np.array(TARGET)), lens=35.0, shift_y=-0.1, width=W, height=H)
    path = tmp_path / f"a{suffix}"
    mesh = {"file": "m.ply", "shading": "flat"}
    io.write_scene(path, _scene(), camera=camera, mesh=mesh)
    data = _scenefile._load(path)
    back = _scenefile.camera_from_dict(data["camera"])
    assert np.asarray(back.K).tobytes() == np.asarray(camera.K).tobytes()
    assert (np.asarray(back.view.view_matrix).tobytes()
            == np.asarray(camera.view.view_matrix).tobytes())
    assert (back.width, back.height) == (W, H)
    spec = _scenefile.mesh_spec_from_dict(data["mesh"], base_dir=tmp_path)
    assert spec == {"file": tmp_path / "m.ply", "shading": "flat", "shadows": None}
    io.read_scene(path)  # the library's reader accepts (and checks) both entries
    table = dict(CAMERA, up=[0.0, 0.0, 1.0])  # a table as a user writes it stays so
    io.write_scene(path, _scene(), camera=table, mesh="m.ply", overwrite=True)
    data = _scenefile._load(path)
    assert data["camera"] == table and data["mesh"] == "m.ply"


# ---------------------------------------------------------------------------------------------
# fit
# ---------------------------------------------------------------------------------------------

TRUTH = dict(kd=(0.6, 0.45, 0.3), ks=0.4, shininess=20.0, position=(1.5, 2.5, 2.0))
FREE = ["material.kd", "material.ks", "material.shininess", "lights[0].position"]


def _fit_and_check(files, tmp_path, shading, shadows=False):
    from difflight import _scenefile

    with _x64():
        camera = _camera(np.float64)
        truth = _scene(**TRUTH)
        target = _reference(truth, files / "mesh.ply", camera, shading, shadows)
    assert target.dtype == np.float64
    np.save(tmp_path / "t.npy", target)
    start = _scene(kd=(0.5, 0.5, 0.5), ks=0.3, shininess=14.0, position=(1.0, 2.0, 2.6))
    io.write_scene(tmp_path / "s.toml", start, fit={"free": FREE})
    (tmp_path / "cam.json").write_text(json.dumps(CAMERA))
    out = tmp_path / "o"
    argv = ["fit", str(tmp_path / "s.toml"), "--target", str(tmp_path / "t.npy"),
            "--mesh", str(files / "mesh.ply"), "--camera", str(tmp_path / "cam.json"),
            "--shading", shading, "--float64", "--quiet", "-o", str(out)]
    assert main(argv + (["--shadows"] if shadows else [])) == 0
    with _x64():
        fitted = io.read_scene(out / "fitted.toml")
        for got, want in ((fitted.material.kd, TRUTH["kd"]), (fitted.material.ks, TRUTH["ks"]),
                          (fitted.material.shininess, TRUTH["shininess"]),
                          (fitted.lights[0].position[0], TRUTH["position"])):
            np.testing.assert_allclose(np.asarray(got), np.broadcast_to(want, np.shape(got)),
                                       rtol=1e-5)
        # the fitted file names the mesh (relative to it), its shading and the camera
        data = _scenefile._load(out / "fitted.toml")
        assert data["camera"] == CAMERA
        assert (out / data["mesh"]["file"]).resolve() == (files / "mesh.ply").resolve()
        assert data["mesh"].get("shadows", False) == shadows
    # ... so `difflight render` of it redraws fitted.png
    assert main(["render", "--scene", str(out / "fitted.toml"), "-o", str(tmp_path / "r.npy")]
                ) == 0
    again = np.load(tmp_path / "r.npy")
    np.testing.assert_allclose(again, target, rtol=0, atol=1e-5)
    png = np.asarray(io.read_image(out / "fitted.png", linear=True)) * 255
    assert np.max(np.abs(png - np.round(io.srgb_encode(np.clip(again, 0, 1)) * 255))) <= 1
    report = json.loads((out / "report.json").read_text())
    assert report["inputs"]["shading"] == shading and report["inputs"]["cameras"] == [CAMERA]
    assert report["inputs"]["shadows"] == shadows


def _x64():
    import jax

    return jax.enable_x64(True)


@pytest.mark.slow  # 10-17 s each (one solver compile per model), 30 s at load 8
@pytest.mark.parametrize("shading, shadows", [("phong", False), ("gouraud", False),
                                              ("flat", False), ("phong", True)])
def test_fit_recovers_material_and_light(files, tmp_path, shading, shadows):
    _fit_and_check(files, tmp_path, shading, shadows)


@pytest.mark.slow  # 10 s at load 6 (a single view: 13 s alone, 6 s of CPU)
def test_fit_one_coefficient_float32(files, tmp_path):
    """K_s alone, float32 target and solve, two views (two cameras, --camera once per
    --target), the scene file's mesh, the default shading."""
    second = dict(CAMERA, eye=[-1.5, 1.0, 2.5])
    targets = []
    for i, table in enumerate((CAMERA, second)):
        camera = dl.PerspectiveCamera(dl.look_at(np.array(table["eye"]), np.array(TARGET)),
                                      W, H, FOV)
        targets.append(tmp_path / f"t{i}.npy")
        np.save(targets[-1], _reference(_scene(ks=0.4), files / "mesh.ply", camera))
    (tmp_path / "m.ply").write_bytes((files / "mesh.ply").read_bytes())
    io.write_scene(tmp_path / "s.json", _scene(ks=0.2), fit={"free": ["material.ks"]},
                   mesh="m.ply")  # the scene file's mesh, no --mesh
    out = tmp_path / "o"
    assert main(["fit", str(tmp_path / "s.json"),
                 "--target", str(targets[0]), "--camera", json.dumps(CAMERA),
                 "--target", str(targets[1]), "--camera", json.dumps(second),
                 "--quiet", "-o", str(out)]) == 0
    fitted = io.read_scene(out / "fitted.json")
    np.testing.assert_allclose(np.asarray(fitted.material.ks), 0.4, rtol=1e-4)
    assert (out / "fitted_0.png").exists() and (out / "fitted_1.png").exists()
    data = json.loads((out / "fitted.json").read_text())
    assert "camera" not in data and data["mesh"] == {"file": "../m.ply", "shading": "phong"}


# ---------------------------------------------------------------------------------------------
# bad input: exit status 2, one line on stderr naming the argument or field, nothing written
# ---------------------------------------------------------------------------------------------

_ZERO_FOV = json.dumps(dict(CAMERA, fov_y=0.0))


@pytest.mark.parametrize(
    "argv, message",
    [
        (["render", "--mesh", "{d}/none.ply", "--camera", json.dumps(CAMERA)],
         "--mesh: {d}/none.ply: no such file"),
        (["render", "--mesh", "{d}/bad.obj", "--camera", json.dumps(CAMERA)],
         "--mesh: {d}/bad.obj: holds no triangles"),
        (["render", "--mesh", "{d}/s.toml", "--camera", json.dumps(CAMERA)],
         "--mesh: {d}/s.toml: read_mesh supports .obj"),
        (["render", "--mesh", "{d}/mesh.ply"], "--camera: a mesh needs a camera"),
        (["render", "--mesh", "{d}/mesh.ply", "--camera", _ZERO_FOV],
         "--camera: fov_y: expected an angle in (0, pi) radians, got 0.0"),
        (["render", "--mesh", "{d}/mesh.ply", "--camera",
          json.dumps({k: v for k, v in CAMERA.items() if k != "fov_y"})],
         "--camera: give the projection as one of: fov_y"),
        (["render", "--mesh", "{d}/mesh.ply", "--camera",
          json.dumps(dict(CAMERA, fov_y=0.5, K=[[60, 0, 32], [0, 60, 24], [0, 0, 1]]))],
         "--camera: give the projection as one of: fov_y (vertical field of view, radians), K "
         "(3x3 intrinsics, pixels), lens (Blender's, mm, with optional sensor_width, "
         "sensor_height, sensor_fit, shift_x, shift_y); got fov_y and K"),
        (["render", "--mesh", "{d}/mesh.ply", "--camera",
          json.dumps({**{k: v for k, v in CAMERA.items() if k != "fov_y"},
                      "K": [[0, 0, 32], [0, 0, 24], [0, 0, 1]]})],
         "--camera: K: focal lengths K[0, 0] and K[1, 1] must be > 0 (a zero field of view"),
        (["render", "--mesh", "{d}/mesh.ply", "--camera", "{d}/cam.txt"],
         "--camera: {d}/cam.txt: expected a .json or .toml camera file"),
        (["render", "--mesh", "{d}/mesh.ply", "--camera", '{"width": 64'],
         "--camera: invalid inline JSON"),
        (["render", "--mesh", "{d}/mesh.ply", "--gbuffer", "{d}/g.npz",
          "--camera", json.dumps(CAMERA)], "--mesh: a mesh option, not together with --gbuffer"),
        (["render", "--camera", json.dumps(CAMERA)], "--camera: needs a mesh"),
        (["render", "--mesh", "{d}/mesh.ply", "--camera", json.dumps(CAMERA), "--width", "8"],
         "--width/--height: the camera gives a mesh's image size"),
        (["fit", "{d}/s.toml", "--target", "{d}/t.npy", "--observation", "{d}/g.npz",
          "{d}/t.npy", "--mesh", "{d}/mesh.ply"], "--target: a fit takes G-buffer observations"),
        (["fit", "{d}/s.toml", "--target", "{d}/t.npy"], "--target: needs a mesh"),
        (["fit", "{d}/s.toml", "--target", "{d}/t.npy", "--mesh", "{d}/mesh.ply", "--camera",
          json.dumps(dict(CAMERA, width=32))], "t.npy: image is 64x48, its camera"),
        (["fit", "{d}/s.toml", "--target", "{d}/t.npy", "--mesh", "{d}/mesh.ply", "--camera",
          json.dumps(CAMERA), "--camera", json.dumps(CAMERA), "--camera", json.dumps(CAMERA)],
         "--camera: given 3 times for 1 target(s)"),
        (["fit", "{d}/s.toml", "--target", "{d}/t.npy", "--mesh", "{d}/mesh.ply", "--camera",
          _ZERO_FOV], "--camera: fov_y: expected an angle in (0, pi)"),
        (["fit", "{d}/s.toml", "--target", "{d}/t.npy", "--mesh", "{d}/mesh.ply", "--camera",
          json.dumps(dict(CAMERA, target=[0.6, 1.6, 6.4]))],  # looking away
         "--camera: the mesh {d}/mesh.ply covers no pixel of the camera of {d}/t.npy"),
        (["fit", "{d}/s.toml", "--observation", "{d}/g.npz", "{d}/t.npy", "--shading", "flat"],
         "--shading: a mesh option, not together with --observation"),
    ],
)
def test_bad_mesh_input_is_one_line_and_exit_2(files, tmp_path, capsys, argv, message):
    d = tmp_path
    for name in ("mesh.ply", "bad.obj"):
        (d / name).write_bytes((files / name).read_bytes())
    io.write_scene(d / "s.toml", _scene(), fit={"free": ["material.ks"]})
    np.save(d / "t.npy", np.zeros((H, W, 3), np.float32))
    np.savez(d / "g.npz", normal=np.tile([0.0, 0.0, 1.0], (H, W, 1)),
             position=np.tile([0.0, 0.0, -3.0], (H, W, 1)))
    argv = [a.replace("{d}", str(d)) for a in argv] + ["-o", str(d / ("o.png" if argv[0] == "render"
                                                             else "o"))]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message.replace("{d}", str(d)) in err
    assert err.count("\n") == 1 and err.startswith("difflight ")
    assert not (d / "o.png").exists() and not (d / "o").exists()


_TABLE = "[camera]\nwidth = 64\nheight = 48\neye = [0, 0, 3]\n"


@pytest.mark.parametrize(
    "mesh, camera, message",
    [
        ('mesh = "none.ply"', _TABLE + "target = [0, 0, 0]\nfov_y = 0.5\n",
         "s.toml: mesh.file: {d}/none.ply: no such file"),
        ('mesh = "mesh.ply"', "", "--camera: a mesh needs a camera: give --camera"),
        ('mesh = { file = "mesh.ply", shading = "blinn" }', "",
         "s.toml: mesh.shading: expected \"phong\", \"gouraud\" or \"flat\" (the shading model"),
        ('mesh = "mesh.ply"', _TABLE + "target = [0, 0, 0]\nfov_y = 0\n",
         "s.toml: camera.fov_y: expected an angle in (0, pi)"),
        ('mesh = "mesh.ply"', _TABLE + "fov_y = 0.5\n", "s.toml: camera.target: missing"),
        ('mesh = "mesh.ply"', _TABLE + "target = [0, 0, 0]\nfov_y = 0.5\nfocal = 3\n",
         "s.toml: camera.focal: unknown key"),
    ],
)
def test_bad_scene_file_entries_name_the_field(files, tmp_path, capsys, mesh, camera, message):
    (tmp_path / "mesh.ply").write_bytes((files / "mesh.ply").read_bytes())
    text = (files / "s.toml").read_text()  # top-level keys first, then the tables
    (tmp_path / "s.toml").write_text(mesh + "\n" + text + "\n" + camera)
    assert main(["render", "--scene", str(tmp_path / "s.toml"), "-o",
                 str(tmp_path / "o.png")]) == 2
    err = capsys.readouterr().err
    assert message.replace("{d}", str(tmp_path)) in err and err.count("\n") == 1
    assert not (tmp_path / "o.png").exists()


def test_bad_shading_name_is_refused_by_the_parser(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["render", "--mesh", "m.ply", "--shading", "blinn"])
    assert exit_.value.code == 2
    assert "argument --shading: invalid choice: 'blinn'" in capsys.readouterr().err


def test_kd_from_one_place(files, tmp_path, capsys):
    """A mesh with vertex colours and a scene file with kd: which K_d is meant? An error."""
    mesh = trimesh.load(files / "mesh.ply", process=False)
    mesh.visual.vertex_colors = np.tile([200, 100, 50, 255], (len(mesh.vertices), 1))
    mesh.export(tmp_path / "c.ply")
    assert main(["render", "--scene", str(files / "s.toml"), "--mesh", str(tmp_path / "c.ply"),
                 "--camera", json.dumps(CAMERA), "-o", str(tmp_path / "o.png")]) == 2
    assert "material.kd: the mesh" in capsys.readouterr().err


def test_help_names_the_shading_model_apart_from_the_specular_model():
    from difflight import _cli

    assert _cli.SHADING_MODELS == dl.SHADING_MODELS
    parser = _cli.build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for command in ("render", "fit"):
        text = " ".join(sub.choices[command].format_help().split())
        for option in ("--mesh", "--camera", "--shading", "--shadows"):
            assert option in text
        assert "Not the specular model (the scene file's specular, render's --specular" in text
        assert "Phong shading (normals and positions interpolated" in text
