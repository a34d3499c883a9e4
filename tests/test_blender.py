"""Renders in, with defaults (issue 20).

Part 1 needs no Blender: synthetic EXRs, written with OpenEXR, that mimic what Cycles writes
(a ray-cast scene super-sampled per pixel: the Normal and Diffuse Color passes averaged over a
pixel's samples, Position and Depth one sample, the background with a zero normal, position 0
and depth 1e10), in the view layer's naming and the File Output node's, with a transparent and
an opaque film.
"""

from __future__ import annotations

import json
import os
import subprocess
import warnings
from pathlib import Path

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import OpenEXR
import pytest

import difflight as dl
import fitting
from difflight import blender, io

_BACKGROUND_DEPTH = 1e10  # what Blender writes where a ray hits nothing


# --------------------------------------------------------------------------------------------
# A tiny ray caster: a sphere in front of a wall that covers the left part of the image
# --------------------------------------------------------------------------------------------


def _cast(x, y):
    """Orthographic rays along -z through (x, y): surface id (0 none, 1 wall, 2 sphere),
    normal, position, depth and albedo per ray, all float64."""
    x, y = np.broadcast_arrays(x, y)
    centre, radius = np.array([9.3, 6.1]), 4.2
    d2 = (x - centre[0]) ** 2 + (y - centre[1]) ** 2
    on_sphere = d2 < radius**2
    on_wall = ~on_sphere & (x < 12.6)
    sid = np.where(on_sphere, 2, np.where(on_wall, 1, 0))
    z_sphere = 10.0 + np.sqrt(np.maximum(radius**2 - d2, 0.0))
    z = np.where(on_sphere, z_sphere, 0.0)
    normal = np.zeros(x.shape + (3,))
    normal[on_sphere] = np.stack([x - centre[0], y - centre[1], z_sphere - 10.0], -1)[on_sphere]
    normal[on_sphere] /= radius
    normal[on_wall] = (0.0, 0.0, 1.0)
    position = np.where(sid[..., None] > 0, np.stack([x, y, z], -1), 0.0)
    depth = np.where(sid > 0, 30.0 - z, _BACKGROUND_DEPTH)
    albedo = np.zeros(x.shape + (3,))
    albedo[on_sphere], albedo[on_wall] = (0.8, 0.3, 0.2), (0.2, 0.5, 0.7)
    return sid, normal, position, depth, albedo


def _render(h=12, w=16, samples=4):
    """The passes of a ``samples`` x ``samples`` super-sampled render, and the pixels whose
    samples all hit one surface and agree (the mask read_gbuffer should find)."""
    offsets = (np.arange(samples) + 0.5) / samples
    yy, xx = np.mgrid[0:h, 0:w]
    sx = xx[..., None, None] + offsets[None, None, None, :]
    sy = yy[..., None, None] + offsets[None, None, :, None]
    sid, normal, position, depth, albedo = _cast(sx, sy)
    flat = (h, w, samples * samples)
    sid = sid.reshape(flat)
    centre = (samples // 2) * samples + samples // 2  # the one sample Position and Depth keep
    passes = {
        "normal": normal.reshape(flat + (3,)).mean(axis=2),
        "position": position.reshape(flat + (3,))[:, :, centre],
        "depth": depth.reshape(flat)[:, :, centre],
        "albedo": albedo.reshape(flat + (3,)).mean(axis=2),
        "alpha": (sid > 0).mean(axis=2),
    }
    whole = np.all(sid == sid[..., :1], axis=-1) & (sid[..., 0] > 0)
    # ... and whose samples agree: at a grazing silhouette a curved surface turns so fast that
    # one pixel's normals spread by tens of degrees (their mean is shorter than 0.99)
    agree = np.linalg.norm(passes["normal"], axis=-1) >= 0.99
    return passes, whole & agree


def _channels(passes, naming="view layer", film="transparent", coverage=None):
    """EXR channels for ``passes`` named as Blender writes them: the view layer's
    ``ViewLayer.<pass>.<chan>`` with Combined, or a File Output node's ``<input>.<chan>`` with
    Image (and an Alpha, Mask or no coverage input)."""
    alpha = passes["alpha"] if film == "transparent" else np.ones_like(passes["alpha"])
    colour = passes["albedo"] * 0.5  # any radiance
    if naming == "view layer":
        pre, combined, diffuse, depth = "ViewLayer.", "Combined", "Diffuse Color", "Depth.Z"
    else:
        pre, combined, diffuse, depth = "", "Image", "Diffuse Color", "Depth.V"
    chans = {}
    for i, c in enumerate("XYZ"):
        chans[f"{pre}Normal.{c}"] = passes["normal"][..., i]
        chans[f"{pre}Position.{c}"] = passes["position"][..., i]
    for i, c in enumerate("RGB"):
        chans[f"{pre}{diffuse}.{c}"] = passes["albedo"][..., i]
        chans[f"{pre}{combined}.{c}"] = colour[..., i]
    chans[f"{pre}{combined}.A"] = alpha
    chans[pre + depth] = passes["depth"]
    if coverage == "none":
        del chans[f"{pre}{combined}.A"]
    elif coverage is not None:  # a File Output node's one-channel Alpha or Mask input
        chans[f"{coverage}.V"] = alpha
    return chans


def _write(path, chans):
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {k: np.ascontiguousarray(v, np.float32) for k, v in chans.items()}
                 ).write(str(path))
    return path


def _read_quietly(path, **kw):
    """read_gbuffer, and the GBufferWarnings it gave."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = io.read_gbuffer(path, **kw)
    return g, [w for w in caught if issubclass(w.category, io.GBufferWarning)]


# --------------------------------------------------------------------------------------------
# Part 1: read_gbuffer on real-looking renders, defaults only
# --------------------------------------------------------------------------------------------


CASES = [("view layer", "transparent", None), ("view layer", "opaque", None),
         ("file output", "transparent", None), ("file output", "opaque", None),
         ("file output", "transparent", "Alpha"), ("file output", "opaque", "Mask"),
         ("file output", "transparent", "none")]


@pytest.mark.parametrize(("naming", "film", "coverage"), CASES)
def test_mask_is_exactly_the_pixels_one_surface_covers(tmp_path, naming, film, coverage):
    passes, whole = _render()
    path = _write(tmp_path / "r.exr", _channels(passes, naming, film, coverage))
    g, caught = _read_quietly(path)
    mask = np.asarray(g.mask)
    np.testing.assert_array_equal(mask, whole)
    # partly covered pixels and those mixing the sphere with the wall are all out
    mixed_surfaces = (passes["alpha"] == 1) & ~whole
    assert mixed_surfaces.sum() > 5 and ((passes["alpha"] > 0) & (passes["alpha"] < 1)).any()
    # the pixels dropped for their mixed normals are counted in one warning
    covered = passes["alpha"] >= 0.999 if film == "transparent" and coverage != "none" else True
    candidates = covered & np.any(passes["normal"] != 0, -1) & (passes["depth"] < 1e9)
    dropped = candidates & ~whole
    assert len(caught) == 1
    assert f"dropped {int(dropped.sum())} pixel(s) from the mask" in str(caught[0].message)
    # inside the mask, normals are unit (renormalised where curvature shortened them)
    n = np.asarray(g.normal, np.float64)[mask]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(g.position)[mask], passes["position"][mask],
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g.albedo)[mask], passes["albedo"][mask], rtol=1e-6)


def test_opaque_and_transparent_film_give_one_gbuffer(tmp_path):
    passes, _ = _render()
    a, _ = _read_quietly(_write(tmp_path / "t.exr", _channels(passes, film="transparent")))
    b, _ = _read_quietly(_write(tmp_path / "o.exr", _channels(passes, film="opaque")))
    for k in ("normal", "position", "albedo", "mask"):
        np.testing.assert_array_equal(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)), k)


def test_no_surface_never_in_the_mask(tmp_path):
    """Background pixels: a zero normal, or a depth that is infinite or Blender's 1e10, even
    with a coverage of 1 and a normal that looks fine."""
    passes, whole = _render(samples=1)
    chans = _channels(passes, film="opaque")
    depth = chans["ViewLayer.Depth.Z"].copy()
    depth[whole.nonzero()[0][0], whole.nonzero()[1][0]] = np.inf
    depth[whole.nonzero()[0][-1], whole.nonzero()[1][-1]] = 2e10
    chans["ViewLayer.Depth.Z"] = depth
    g, caught = _read_quietly(_write(tmp_path / "d.exr", chans))
    want = whole & (depth < 1e9)
    assert want.sum() == whole.sum() - 2
    np.testing.assert_array_equal(np.asarray(g.mask), want)
    assert not caught  # one sample per pixel: nothing mixed


def test_strict_mode_names_the_pixels_and_how_to_proceed(tmp_path):
    passes, whole = _render()
    path = _write(tmp_path / "r.exr", _channels(passes))
    length = np.linalg.norm(passes["normal"], axis=-1)
    off = (passes["alpha"] >= 0.999) & (np.abs(length - 1) > 0.1)
    first = tuple(int(i) for i in np.argwhere(off)[0])
    with pytest.raises(io.GBufferFileError) as err:
        io.read_gbuffer(path, strict=True)
    msg = str(err.value)
    assert f"'normal' has {int(off.sum())} pixel(s) inside the mask whose length is off 1 " \
           "by more than 0.1" in msg
    assert f"at (row, column) {first}" in msg
    assert "strict=False" in msg and "normal_tol=None" in msg and "0.01 px" in msg
    # normal_tol=None keeps every covered pixel, mixed or not, as stored
    g = io.read_gbuffer(path, strict=True, normal_tol=None)
    covered = (passes["alpha"] >= 0.999) & (length > 0)
    np.testing.assert_array_equal(np.asarray(g.mask), covered)
    np.testing.assert_array_equal(np.asarray(g.normal), passes["normal"].astype(np.float32))


def test_a_looser_tolerance_keeps_more(tmp_path):
    passes, whole = _render()
    path = _write(tmp_path / "r.exr", _channels(passes))
    g, _ = _read_quietly(path, normal_tol=0.5)
    length = np.linalg.norm(passes["normal"], axis=-1)
    want = (passes["alpha"] >= 0.999) & (length > 0) & (np.abs(length - 1) <= 0.5)
    np.testing.assert_array_equal(np.asarray(g.mask), want)
    assert want.sum() > whole.sum()


@pytest.mark.parametrize("bad", [-0.1, float("nan"), "loose", True])
def test_bad_normal_tol_is_named(tmp_path, bad):
    passes, _ = _render(samples=1)
    path = _write(tmp_path / "r.exr", _channels(passes))
    with pytest.raises(ValueError, match=r"read_gbuffer\.normal_tol"):
        io.read_gbuffer(path, normal_tol=bad)
    with pytest.raises(TypeError, match=r"read_gbuffer\.strict"):
        io.read_gbuffer(path, strict="yes")


# --------------------------------------------------------------------------------------------
# Part 2: real Blender (Cycles on the CPU) through the bpy module, in its own Python
# --------------------------------------------------------------------------------------------
# DIFFLIGHT_BPY_PYTHON names a Python that can `import bpy` (.ci/bpy-tests makes one). Each
# scene is rendered once (64 x 48 pixels, 16 samples) by a subprocess that builds it and runs
# scripts/blender_export.py on it.

ROOT = Path(__file__).resolve().parents[1]
EXPORT = ROOT / "scripts" / "blender_export.py"
P, COLOUR, KD = 300.0, (1.0, 0.9, 0.7), (0.8, 0.6, 0.4)  # watts, light colour, diffuse colour

_BUILD = r'''
import json, runpy, sys
import bpy

spec = json.loads(sys.argv[sys.argv.index("--") + 1])
bpy.ops.wm.read_factory_settings(use_empty=True)
sc = bpy.context.scene
sc.render.resolution_x, sc.render.resolution_y = 64, 48
sc.render.resolution_percentage = 100
sc.cycles.samples = 16


def diffuse(name, colour):
    m = bpy.data.materials.new(name)
    m.use_nodes = True
    nodes = m.node_tree.nodes
    nodes.clear()
    out = nodes.new("ShaderNodeOutputMaterial")
    bsdf = nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = list(colour) + [1.0]
    bsdf.inputs["Roughness"].default_value = 0.0  # Lambert
    m.node_tree.links.new(bsdf.outputs["BSDF"], out.inputs["Surface"])
    return m


for i, o in enumerate(spec["objects"]):
    if o["kind"] == "sphere":
        bpy.ops.mesh.primitive_uv_sphere_add(radius=o["radius"], location=o["location"],
                                             segments=48, ring_count=24)
        bpy.ops.object.shade_smooth()
    else:
        bpy.ops.mesh.primitive_plane_add(size=o["size"])
    obj = bpy.context.active_object
    obj.data.materials.append(diffuse(f"m{i}", o["colour"]))
    # Occluders only where the render asks for them (difflight's shadows: dl.visibility).
    obj.visible_shadow = bool(spec.get("shadows", False))
cam = bpy.data.objects.new("Camera", bpy.data.cameras.new("Camera"))
sc.collection.objects.link(cam)
sc.camera = cam
cam.location, cam.rotation_euler = (0.0, -6.0, 4.0), (0.9, 0.0, 0.0)
for key, value in spec.get("camera", {}).items():
    setattr(cam.data, key, value)
for i, spec_light in enumerate(spec["lights"]):
    light = bpy.data.lights.new(f"L{i}", spec_light["type"])
    light.energy, light.color = spec_light["energy"], spec_light["color"]
    if light.type in ("POINT", "SPOT"):
        light.shadow_soft_size = 0.0
        if hasattr(light, "use_soft_falloff"):
            light.use_soft_falloff = False
    if light.type == "SPOT":
        light.spot_size, light.spot_blend = spec_light["spot_size"], spec_light["spot_blend"]
    if light.type == "SUN":
        light.angle = 0.0
    obj = bpy.data.objects.new(f"L{i}", light)
    sc.collection.objects.link(obj)
    obj.location, obj.rotation_euler = spec_light["location"], spec_light["rotation"]
world = bpy.data.worlds.new("World")
world.use_nodes = True
world.node_tree.nodes["Background"].inputs["Strength"].default_value = 0.0
sc.world = world
if spec.get("file_output"):  # also write a File Output node's multilayer EXR
    for name in ("use_pass_normal", "use_pass_position", "use_pass_diffuse_color", "use_pass_z"):
        setattr(sc.view_layers[0], name, True)
    tree = bpy.data.node_groups.new("Compositing", "CompositorNodeTree")
    sc.compositing_node_group = tree
    layers = tree.nodes.new("CompositorNodeRLayers")
    node = tree.nodes.new("CompositorNodeOutputFile")
    node.format.media_type = "MULTI_LAYER_IMAGE"
    node.format.color_depth = "32"
    node.directory, node.file_name = spec["file_output"], "gbuffer"
    for name, kind in (("Image", "RGBA"), ("Alpha", "FLOAT"), ("Normal", "VECTOR"),
                       ("Position", "VECTOR"), ("Diffuse Color", "RGBA"), ("Depth", "FLOAT")):
        node.file_output_items.new(kind, name)
        tree.links.new(layers.outputs[name], node.inputs[name])
sys.argv = ["blender_export.py", "--"] + spec["args"]
runpy.run_path(spec["script"], run_name="__main__")
'''


def _bpy_python() -> str:
    exe = os.environ.get("DIFFLIGHT_BPY_PYTHON")
    if not exe:
        pytest.skip("real-Blender tests need DIFFLIGHT_BPY_PYTHON, a Python with the bpy "
                    "module (pip install bpy in its own venv; .ci/bpy-tests does it)")
    try:
        probe = subprocess.run([exe, "-c", "import bpy; print(bpy.app.version_string)"],
                               capture_output=True, text=True, timeout=120)
    except OSError as e:
        pytest.skip(f"DIFFLIGHT_BPY_PYTHON={exe}: cannot run it ({e})")
    if probe.returncode != 0:
        pytest.skip(f"DIFFLIGHT_BPY_PYTHON={exe}: cannot import bpy "
                    f"({probe.stderr.strip().splitlines()[-1:]})")
    return exe


def _scene_spec(light, *, objects=None, **extra):
    objects = objects or [{"kind": "plane", "size": 5.0, "colour": KD},
                          {"kind": "sphere", "radius": 0.9, "location": [0.4, 0.6, 1.0],
                           "colour": KD}]
    return {"objects": objects, "lights": [light], **extra}


POINT = {"type": "POINT", "energy": P, "color": COLOUR, "location": [1.5, -1.0, 3.0],
         "rotation": [0.0, 0.0, 0.0]}
SIDE = {"type": "POINT", "energy": P, "color": COLOUR, "location": [3.0, 0.6, 2.5],
        "rotation": [0.0, 0.0, 0.0]}  # the sphere's shadow falls beside it, in view
SUN = {"type": "SUN", "energy": 3.0, "color": COLOUR, "location": [0.0, 0.0, 5.0],
       "rotation": [0.5, 0.3, 0.0]}
SPOT = {"type": "SPOT", "energy": P, "color": [1.0, 1.0, 1.0], "location": [0.0, 0.3, 2.5],
        "rotation": [0.2, 0.0, 0.0], "spot_size": 1.6, "spot_blend": 0.6}
RENDERS = {
    "point": (_scene_spec(POINT, file_output=True), []),
    "point_opaque": (_scene_spec(POINT), ["--opaque"]),
    "point_wide": (_scene_spec(POINT), ["--filter-width", "1.5"]),
    "point_wide_opaque": (_scene_spec(POINT), ["--filter-width", "1.5", "--opaque"]),
    "sun": (_scene_spec(SUN, camera={"shift_x": 0.08, "shift_y": -0.05, "lens": 40.0,
                                     "sensor_fit": "VERTICAL", "sensor_height": 20.0}), []),
    "spot": (_scene_spec(SPOT, objects=[{"kind": "plane", "size": 9.0, "colour": KD}]), []),
    "shadow": (_scene_spec(SIDE, shadows=True), []),
}


@pytest.fixture(scope="module")
def renders(tmp_path_factory):
    """name -> export folder, each rendered once by real Blender."""
    exe = _bpy_python()
    base = tmp_path_factory.mktemp("blender")
    (base / "build.py").write_text(_BUILD)
    out = {}
    for name, (spec, args) in RENDERS.items():
        folder = base / name
        spec = dict(spec, script=str(EXPORT), args=[str(folder)] + args)
        if spec.get("file_output"):
            spec["file_output"] = str(folder / "file_output")
        done = subprocess.run([exe, str(base / "build.py"), "--", json.dumps(spec)],
                              capture_output=True, text=True, timeout=600)
        assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
        out[name] = folder
    return out


def _read(folder, **kw):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", io.GBufferWarning)
        return io.read_blender(folder, **kw)


def _relative_errors(b, scene=None):
    """|shade - render| / render over the lit mask pixels."""
    img = np.asarray(dl.shade(b.scene if scene is None else scene, b.gbuffer), np.float64)
    lit = np.asarray(b.gbuffer.mask) & (b.target.max(-1) > 1e-3)
    return (np.abs(img - b.target) / np.maximum(b.target, 1e-6))[lit]


def test_bpy_export_writes_every_file(renders):
    folder = renders["point"]
    for name in ("render.exr", "camera.json", "scene.json", "blender.json", "preview.png"):
        assert (folder / name).is_file(), name
    info = json.loads((folder / "blender.json").read_text())
    assert info["render"]["view_transform"] == "Standard" and info["warnings"] == []
    assert (folder / "meshes.glb").read_bytes()[:4] == b"glTF"
    assert io.read_image(folder / "preview.png").shape == (48, 64, 3)


def test_bpy_masks_with_defaults_view_layer_and_file_output(renders):
    """Both namings, both films, both filter widths load with the defaults; the opaque film's
    mask is the transparent one's; the File Output node's file is the view layer's."""
    g = {}
    for name in ("point", "point_opaque", "point_wide", "point_wide_opaque"):
        g[name] = _read_quietly(renders[name] / "render.exr")[0]
    g["file output"] = _read_quietly(renders["point"] / "file_output" / "gbuffer.exr")[0]
    for a, b in (("point", "point_opaque"), ("point_wide", "point_wide_opaque"),
                 ("point", "file output")):
        np.testing.assert_array_equal(np.asarray(g[a].mask), np.asarray(g[b].mask), a + b)
        np.testing.assert_allclose(np.asarray(g[a].normal), np.asarray(g[b].normal),
                                   atol=3e-7, err_msg=a + b)  # the compositor: 1 ulp
    # the wide filter: the mask is the fully covered pixels whose normals agree
    chans = io.read_exr_channels(renders["point_wide"] / "render.exr")
    alpha = chans["ViewLayer.Combined.A"]
    normal = np.stack([chans[f"ViewLayer.Normal.{c}"] for c in "XYZ"], -1)
    length = np.linalg.norm(normal, axis=-1)
    want = (alpha >= 0.999) & (np.abs(length - 1) <= 0.01)
    np.testing.assert_array_equal(np.asarray(g["point_wide"].mask), want)
    assert ((alpha > 0) & (alpha < 0.999)).sum() > 50  # the wide filter did blend the edges


def _pixel_centre_hits(b):
    """Independently of the passes: which pixel centres' rays hit the plane (|x|, |y| <= 2.5,
    z = 0) or the sphere, from the camera's intrinsics and view matrix, and which are too close
    to an edge to call (within 0.02 of the sphere radius, or 0.01 px of the plane's edge)."""
    k = np.asarray(blender.camera_matrix(b.intrinsics))
    view = np.asarray(b.camera.view_matrix, np.float64)
    rot, eye = view[:3, :3], -view[:3, :3].T @ view[:3, 3]
    h, w = b.target.shape[:2]
    v, u = np.mgrid[0:h, 0:w] + 0.5
    d_cam = np.stack([(u - k[0, 2]) / k[0, 0], -(v - k[1, 2]) / k[1, 1], -np.ones_like(u)], -1)
    d = d_cam @ rot  # R^T d, world
    t = -eye[2] / d[..., 2]
    hit = eye + t[..., None] * d
    on_plane = (t > 0) & (np.abs(hit[..., :2]).max(-1) <= 2.5)
    du = np.abs(np.abs(hit[..., :2]).max(-1) - 2.5) * k[0, 0] / t / np.linalg.norm(d, axis=-1)
    centre, radius = np.array([0.4, 0.6, 1.0]), 0.9
    dn = d / np.linalg.norm(d, axis=-1, keepdims=True)
    along = (centre - eye) @ dn.reshape(-1, 3).T
    closest = np.linalg.norm(eye + along.reshape(h, w)[..., None] * dn - centre, axis=-1)
    on_sphere = closest < radius
    unsure = (np.abs(closest - radius) < 0.02 * radius) | (du < 0.01)
    return on_plane | on_sphere, unsure


def test_bpy_mask_is_exactly_the_covered_pixels(renders):
    b = _read(renders["point"])
    want, unsure = _pixel_centre_hits(b)
    mask = np.asarray(b.gbuffer.mask)
    assert unsure.sum() < 40 and (~want).sum() > 200  # background in view
    np.testing.assert_array_equal(mask[~unsure], want[~unsure])


def test_bpy_camera_projects_positions_onto_their_pixels(renders):
    """camera_matrix and the view matrix put each pixel's Position back on its pixel centre
    (a camera with shift, a vertical sensor fit and another lens)."""
    for name in ("point", "sun"):
        b = _read(renders[name])
        k = np.asarray(blender.camera_matrix(b.intrinsics))
        p = np.asarray(b.gbuffer.position, np.float64)  # view space
        uvw = np.stack([p[..., 0], -p[..., 1], -p[..., 2]], -1) @ k.T
        uv = uvw[..., :2] / uvw[..., 2:]
        h, w = p.shape[:2]
        v, u = np.mgrid[0:h, 0:w] + 0.5
        m = np.asarray(b.gbuffer.mask)
        err = np.hypot(uv[..., 0] - u, uv[..., 1] - v)[m]
        assert err.max() < 0.05, (name, err.max())


def test_bpy_point_light_conversion(renders):
    """Point light of P W, radius 0: difflight diffuse = P / (4 pi^2), attenuation 1/d^2."""
    b = _read(renders["point"])
    light = b.scene.lights[0]
    np.testing.assert_allclose(np.asarray(light.diffuse)[0], np.array(COLOUR) * P /
                               (4 * np.pi**2), rtol=1e-6)
    rel = _relative_errors(b)
    assert rel.size > 1500
    assert np.median(rel) < 2e-5 and np.quantile(rel, 0.99) < 1e-3, (np.median(rel), rel.max())


def test_bpy_sun_conversion(renders):
    """Sun of strength S: a directional light of S / pi, along the sun's local -Z."""
    b = _read(renders["sun"])
    rel = _relative_errors(b)
    assert rel.size > 1500
    assert np.median(rel) < 2e-5 and np.quantile(rel, 0.99) < 1e-3, (np.median(rel), rel.max())


def test_bpy_spot_conversion(renders):
    """Spot light: the point light's intensity on the axis; Cycles' cone is the smoothstep of
    difflight/blender.py (checked pixel by pixel), which the power-law falloff approximates to
    SPOT_FALLOFF_ERROR."""
    b = _read(renders["spot"])
    spot = b.scene.lights[0]
    point = dl.PointLight(spot.position, 0.0, spot.diffuse, spot.specular, spot.attenuation)
    as_point = np.asarray(dl.shade(dl.Scene([point], b.scene.material, specular=None),
                                   b.gbuffer), np.float64)[..., 0]
    m = np.asarray(b.gbuffer.mask) & (as_point > 1e-3)
    ratio = b.target[..., 0][m] / as_point[m]
    v = np.asarray(b.gbuffer.position, np.float64)[m] - np.asarray(spot.position)[0]
    axis = np.asarray(spot.direction, np.float64)[0]
    cos_a = v @ axis / np.linalg.norm(v, axis=-1) / np.linalg.norm(axis)
    raw = b.info["lights"][0]
    model = np.array([blender.cycles_spot_factor(c, raw["spot_size"], raw["spot_blend"])
                      for c in cos_a])
    band = (model > 0) & (model < 1)
    assert band.sum() > 300 and (model == 1).sum() > 50 and (model == 0).sum() > 50
    err = np.abs(model - ratio)
    assert np.quantile(err, 0.99) < 5e-4 and np.median(err) < 1e-4, (np.median(err), err.max())
    # difflight's own cone (power law): exact inside and outside, within the fit's bound across
    img = np.asarray(dl.shade(b.scene, b.gbuffer), np.float64)[..., 0][m]
    gap = np.abs(img - b.target[..., 0][m]) / as_point[m]
    assert np.median(gap[~band]) < 1e-4
    assert gap[band].max() <= blender.SPOT_FALLOFF_ERROR + 0.01


def test_bpy_fit_recovers_intensity_and_colour(renders):
    """Fit the light's intensity (colour known), then the diffuse colour (light known): both
    match the values set in Blender to 1e-4."""
    b = _read(renders["point"])
    want_i = np.array(COLOUR) * P / (4 * np.pi**2)
    start = eqx.tree_at(lambda s: s.lights[0].diffuse, b.scene, b.scene.lights[0].diffuse * 0.6)
    r = fitting.fit(start, (b.gbuffer, b.target), free=lambda s: s.lights[0].diffuse)
    np.testing.assert_allclose(np.asarray(r.scene.lights[0].diffuse)[0], want_i, rtol=1e-4)
    start = eqx.tree_at(lambda s: s.material.kd, b.scene, jnp.asarray([0.5, 0.5, 0.5]))
    r = fitting.fit(start, (b.gbuffer, b.target), free=lambda s: s.material.kd)
    np.testing.assert_allclose(np.asarray(r.scene.material.kd), KD, rtol=1e-4)


def _mesh_view(folder, b):
    """The export's meshes.glb (world space) rasterized through the camera of camera.json."""
    mesh = dl.io.read_mesh(folder / "meshes.glb")
    w, h = b.intrinsics["resolution"]
    camera = dl.PerspectiveCamera.from_intrinsics(b.camera, blender.camera_matrix(b.intrinsics),
                                                  int(w), int(h))
    return mesh, camera, dl.rasterize(mesh, camera)


def test_bpy_meshes_glb_lines_up_with_blenders_camera_and_passes(renders):
    """meshes.glb read as it is (Z up, world space) and rasterized through camera.json's
    camera covers Blender's mask, and its view-space positions are Blender's Position pass."""
    b = _read(renders["point"])
    mesh, camera, frags = _mesh_view(renders["point"], b)
    want, unsure = _pixel_centre_hits(b)
    mask = np.asarray(frags.mask)
    np.testing.assert_array_equal(mask[~unsure], want[~unsure])
    both = mask & np.asarray(b.gbuffer.mask)
    p = np.asarray(dl.interpolate(mesh, frags, camera).position, np.float64)[both]
    assert both.sum() > 1500
    # Cycles writes Position at the pixel centre (measured: 7e-7 median, 3.6e-6 at most, in
    # scene units ~5 away; float32 is 5e-7 there)
    err = np.linalg.norm(p - np.asarray(b.gbuffer.position, np.float64)[both], axis=-1)
    assert np.median(err) < 1e-5 and err.max() < 1e-4, (np.median(err), err.max())


def test_bpy_cast_shadow_from_visibility_and_fit_with_it(renders):
    """Issue 19's case: Cycles renders the sphere's cast shadow on the plane. dl.visibility on
    meshes.glb puts V = 0 where Cycles has no direct light; with V held fixed a fit of the
    light's intensity recovers Blender's to 1e-4 over every pixel (shadowed ones included),
    where without V it is pulled off. Pixels next to a shadow edge (V differs within their
    3 x 3 neighbourhood: the pixel filter blends lit and shadowed samples there) are left out."""
    folder = renders["shadow"]
    b = _read(folder)
    mesh, camera, frags = _mesh_view(folder, b)
    (v,) = dl.visibility(mesh, io.read_scene(folder / "scene.json"), frags, camera)
    v = np.asarray(v)[0]
    pad = np.pad(v, 1, mode="edge")
    window = np.stack([pad[i:i + v.shape[0], j:j + v.shape[1]] for i in range(3)
                       for j in range(3)])
    interior = window.all(0) | ~window.any(0)
    mask = np.asarray(b.gbuffer.mask) & np.asarray(frags.mask) & interior
    lit = np.asarray(dl.shade(b.scene, b.gbuffer), np.float64).max(-1)
    shadowed = mask & ~v & (lit > 1e-2)  # the light would reach these, but the sphere is in the way
    assert shadowed.sum() > 100, shadowed.sum()
    # Cycles' direct light is 0 exactly where difflight's shadow rays are blocked
    assert np.max(b.target[shadowed]) < 1e-6 * np.max(b.target)
    shaded = np.asarray(dl.shade(b.scene, b.gbuffer, visibility=(v[None],)), np.float64)
    rel = (np.abs(shaded - b.target) / np.maximum(b.target, 1e-6))[mask & v & (b.target.max(-1)
                                                                              > 1e-3)]
    assert np.median(rel) < 2e-5 and np.quantile(rel, 0.99) < 1e-3, (np.median(rel), rel.max())

    want = np.array(COLOUR) * P / (4 * np.pi**2)
    start = eqx.tree_at(lambda s: s.lights[0].diffuse, b.scene, b.scene.lights[0].diffuse * 0.6)
    gbuffer = dl.GBuffer(b.gbuffer.normal, b.gbuffer.position, b.gbuffer.albedo,
                         jnp.asarray(mask))
    got = {}
    for name, vis in (("with", (jnp.asarray(v[None]),)), ("without", None)):
        r = fitting.fit(start, fitting.Observation(gbuffer, b.target, visibility=vis),
                        free=lambda s: s.lights[0].diffuse)
        got[name] = np.asarray(r.scene.lights[0].diffuse)[0]
    np.testing.assert_allclose(got["with"], want, rtol=1e-4)  # measured: 1.9e-5
    assert np.max(np.abs(got["without"] / want - 1)) > 1e-2, got["without"] / want  # 4.9 %
