"""Shadow rays (``dl.visibility``) and the validation of user-given visibility.

Independent references: the pixels' world rays from ``dl.scenes.camera_rays`` (analytic),
their intersection with the plane and the shadow of a triangle projected from the light
(central or parallel projection) computed here in float64; the analytic sphere normal; and
the two backends (Embree's float32 BVH traversal against a NumPy test of every face)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
import trimesh

import difflight as dl
from difflight import _visibility
from difflight._visibility import check_visibility

H, W = 96, 128
FOV = np.deg2rad(50.0)
OCCLUDER = np.array([[-0.5, -0.4, 1.0], [0.6, -0.3, 1.0], [0.0, 0.7, 1.0]])
LIGHT = np.array([0.2, 0.1, 3.0])
MATERIAL = dl.Material(ka=0.1, kd=0.7, ks=0.3, shininess=20.0)


# --------------------------------------------------------------------------------------------
# the plane and its occluder
# --------------------------------------------------------------------------------------------


def plane_and_occluder() -> dl.Mesh:
    """The square [-2, 2]^2 at z = 0 (faces 0, 1) and the triangle OCCLUDER at z = 1 (face 2),
    all facing +z."""
    v = np.concatenate([[[-2, -2, 0], [2, -2, 0], [2, 2, 0], [-2, 2, 0.0]], OCCLUDER])
    return dl.Mesh(v, [[0, 1, 2], [0, 2, 3], [4, 5, 6]])


def camera() -> dl.PerspectiveCamera:
    return dl.PerspectiveCamera(dl.look_at((0.3, -2.5, 4.0), (0.0, 0.2, 0.0)), width=W,
                                height=H, fov_y=FOV)


def plane_points(cam) -> np.ndarray:
    """The world point (H, W, 3) where each pixel's ray meets z = 0 (float64)."""
    eye = np.asarray(cam.view.eye, np.float64)
    d = dl.scenes.camera_rays(H, W, FOV) @ np.asarray(cam.view.rotation, np.float64)
    return eye + (-eye[2] / d[..., 2])[..., None] * d


def outline_band(mesh) -> float:
    """How far from the projected outline a sample may be misjudged, on the occluder's plane.

    The samples are the pixel centres' exact surface points, so a classification can only be
    wrong through the ray's start ``epsilon`` off the surface (and float32, ~1e-7 here): from
    the moved origin the occluder's outline projects up to ``epsilon (1 + |P - p|_xy / Pz)``
    (< 2 epsilon here) away. 4 epsilon, 2.3e-3 scene units, is 1/15 of the median pixel
    footprint (0.02-0.1 units projected onto the occluder's plane, median 0.034): much tighter
    than "one pixel"; about 12 of the ~5,000 plane pixels fall in it."""
    return 4 * _visibility.default_epsilon(mesh)


def segment_distance(q: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """2-D distance (...) from points q (..., 2) to the segment a b."""
    ab = b - a
    t = np.clip(np.einsum("...i,i->...", q - a, ab) / (ab @ ab), 0, 1)
    return np.linalg.norm(q - (a + t[..., None] * ab), axis=-1)


def shadow_of_occluder(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For points q (..., 2) on the occluder's plane: inside the triangle, and the distance to
    its outline."""
    t = OCCLUDER[:, :2]
    signs = []
    for k in range(3):
        e, r = t[(k + 1) % 3] - t[k], q - t[k]
        signs.append(e[0] * r[..., 1] - e[1] * r[..., 0])
    inside = np.all(np.stack(signs) > 0, axis=0)
    outline = np.min([segment_distance(q, t[k], t[(k + 1) % 3]) for k in range(3)], axis=0)
    return inside, outline


def expected_plane_shadow(p, towards_light: np.ndarray | None, light: np.ndarray | None,
                          band: float):
    """Shadowed (H, W), and the pixels (H, W) within ``band`` of the outline, for plane points
    p: central projection from ``light`` onto the occluder's plane z = 1, or parallel along the
    unit ``towards_light``."""
    if light is not None:
        q = p + (light - p) / light[2]
    else:
        q = p + towards_light / towards_light[2]
    inside, outline = shadow_of_occluder(q[..., :2])
    return inside, outline <= band


def check_against_projection(v: np.ndarray, frags, expected, band) -> None:
    face = np.asarray(frags.face)
    plane = np.isin(face, [0, 1])
    judged = plane & ~band
    assert np.all(v[judged & expected] == 0), "lit where the triangle's shadow falls"
    assert np.all(v[judged & ~expected] == 1), "shadowed outside the triangle's shadow"
    # the test has teeth: a real shadow, a real lit area, a thin band
    assert (judged & expected).sum() > 100 and (judged & ~expected).sum() > 3000
    assert band[plane].mean() < 0.01
    assert np.all(v[face == 2] == 1)  # the occluder's top sees the light
    assert np.all(v[face < 0] == 1)  # masked pixels: 1


@pytest.fixture(scope="module")
def plane_scene():
    mesh, cam = plane_and_occluder(), camera()
    frags = dl.rasterize(mesh, cam)
    assert 0.5 < np.asarray(frags.mask).mean() < 1  # the plane, and sky above it
    return mesh, cam, frags, plane_points(cam)


def test_point_light_shadow_is_the_central_projection(plane_scene):
    mesh, cam, frags, p = plane_scene
    scene = dl.Scene([dl.PointLight(LIGHT, 0.0, 1.0, 1.0)], MATERIAL)
    (v,) = dl.visibility(mesh, scene, frags, cam)
    assert v.shape == (1, H, W)
    expected, band = expected_plane_shadow(p, None, LIGHT, outline_band(mesh))
    check_against_projection(np.asarray(v[0]), frags, expected, band)


def test_directional_light_shadow_is_the_parallel_projection(plane_scene):
    mesh, cam, frags, p = plane_scene
    direction = np.array([0.35, -0.25, -1.0])
    scene = dl.Scene([dl.DirectionalLight(direction, 0.0, 1.0, 1.0)], MATERIAL)
    (v,) = dl.visibility(mesh, scene, frags, cam)
    towards = -direction / np.linalg.norm(direction)
    expected, band = expected_plane_shadow(p, towards, None, outline_band(mesh))
    check_against_projection(np.asarray(v[0]), frags, expected, band)


def test_spot_light_traces_only_its_cone(plane_scene, monkeypatch):
    mesh, cam, frags, p = plane_scene
    axis = np.array([0.6, 0.5, 0.0]) - LIGHT
    outer = 0.42
    scene = dl.Scene([dl.SpotLight(LIGHT, axis, 0.3, outer, 2.0, 0.0, 1.0, 1.0)], MATERIAL)
    traced = []
    real = _visibility._embree_tracer

    def counting(geometry, mesh):
        occluded = real(geometry, mesh)

        def run(origin, direction, far):
            traced.append(int((far >= 0).sum()))  # not traced: far = -1
            return occluded(origin, direction, far)

        return run

    monkeypatch.setattr(_visibility, "_embree_tracer", counting)
    (v,) = dl.visibility(mesh, scene, frags, cam, backend="embree")
    v = np.asarray(v[0])
    face = np.asarray(frags.face)
    plane = np.isin(face, [0, 1])
    unit = axis / np.linalg.norm(axis)
    to_p = p - LIGHT
    cos_a = (to_p @ unit) / np.linalg.norm(to_p, axis=-1)
    margin = 1e-4
    outside = plane & (cos_a < np.cos(outer) - margin)
    inside = plane & (cos_a > np.cos(outer) + margin)
    assert outside.sum() > 1000 and inside.sum() > 1000
    assert np.all(v[outside] == 0)  # the documented value outside the cone
    expected, band = expected_plane_shadow(p, None, LIGHT, outline_band(mesh))
    judged = inside & ~band
    assert np.all(v[judged] == np.where(expected[judged], 0, 1))
    assert (judged & expected).sum() > 100  # the cone holds part of the shadow
    # rays only inside the cone (every sample faces the light): count them, with the samples'
    # points from dl.interpolate (view space, moved back to the world)
    mask = np.asarray(frags.mask)
    world = np.asarray(dl.interpolate(mesh, frags, cam).position, np.float64)[mask]
    world = (world - np.asarray(cam.view.translation)) @ np.asarray(cam.view.rotation)
    to_s = world - LIGHT
    cos_s = (to_s @ unit) / np.linalg.norm(to_s, axis=-1)
    lo, hi = ((cos_s >= np.cos(outer) + m).sum() for m in (margin, -margin))
    assert lo <= sum(traced) <= hi < mask.sum()


# --------------------------------------------------------------------------------------------
# acne, the backends, the output
# --------------------------------------------------------------------------------------------


def sphere(subdivisions: int = 3) -> dl.Mesh:
    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return dl.Mesh(np.asarray(ico.vertices), np.asarray(ico.faces))


def sphere_points(mesh, frags, cam) -> np.ndarray:
    """World points (H, W, 3) of the rasterized samples, from fragments and mesh (float64)."""
    v = np.asarray(mesh.vertices, np.float64)[mesh.faces[np.maximum(np.asarray(frags.face), 0)]]
    return np.einsum("hwk,hwki->hwi", np.asarray(frags.barycentric, np.float64), v)


@pytest.mark.parametrize("light", ["point", "directional"])
def test_no_acne_on_a_lone_sphere(light):
    mesh = sphere(3)
    cam = dl.PerspectiveCamera(dl.look_at((0.8, -3.0, 1.5), (0.0, 0.0, 0.0)), width=80,
                               height=64, fov_y=np.deg2rad(45.0))
    frags = dl.rasterize(mesh, cam)
    p = sphere_points(mesh, frags, cam)
    mask = np.asarray(frags.mask)
    normal = p / np.where(mask, np.linalg.norm(p, axis=-1), 1)[..., None]  # the sphere's
    if light == "point":
        position = np.array([2.0, -1.0, 3.0])
        lamp = dl.PointLight(position, 0.0, 1.0, 1.0)
        to_light = position - p
        to_light /= np.linalg.norm(to_light, axis=-1, keepdims=True)
    else:
        direction = np.array([-1.0, 0.3, -0.4])  # from the side: both halves in view
        lamp = dl.DirectionalLight(direction, 0.0, 1.0, 1.0)
        to_light = np.broadcast_to(-direction / np.linalg.norm(direction), p.shape)
    scene = dl.Scene([lamp], MATERIAL)
    n_dot_l = np.einsum("hwi,hwi->hw", normal, to_light)
    lit, dark = mask & (n_dot_l > 0.1), mask & (n_dot_l < -0.1)
    assert lit.sum() > 500 and dark.sum() > 80
    for cull in (True, False):
        (v,) = dl.visibility(mesh, scene, frags, cam, cull=cull)
        v = np.asarray(v[0])
        assert np.all(v[lit] == 1), f"acne: {(v[lit] == 0).sum()} lit samples in shadow"
        # facing away: culled (V = 0, documented), or traced through the sphere itself
        assert np.all(v[dark] == 0)
    # without the offset the same samples do shadow themselves (what epsilon is for)
    (v0,) = dl.visibility(mesh, scene, frags, cam, epsilon=0.0)
    assert (np.asarray(v0[0])[lit] == 0).sum() > 10


def sphere_on_plane_mesh(subdivisions: int = 2) -> dl.Mesh:
    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    plane = np.array([[-4, -4, -1], [4, -4, -1], [4, 4, -1], [-4, 4, -1.0]])
    v = np.concatenate([ico.vertices, plane])
    f = np.concatenate([ico.faces, np.array([[0, 1, 2], [0, 2, 3]]) + len(ico.vertices)])
    return dl.Mesh(v, f)


def busy_scene() -> dl.Scene:
    return dl.Scene([dl.PointLight([[2.0, 1.0, 4.0], [-2.0, 0.0, 3.0]], 0.0, 1.0, 1.0),
                     dl.DirectionalLight([0.3, 0.2, -1.0], 0.0, 1.0, 1.0),
                     dl.SpotLight([0.0, -1.0, 4.0], [0.0, 0.3, -1.0], 0.2, 0.45, 1.0, 0.0, 1.0,
                                  1.0)], MATERIAL)


def test_rasterize_and_visibility_share_one_bvh(monkeypatch):
    """One Embree BVH per mesh, whichever of rasterize and visibility comes first, in the same
    centred coordinates, so the shadows do not depend on which built it."""
    from difflight import _raster

    builds = []
    real = _raster.build_bvh

    def counting(*args):
        builds.append(1)
        return real(*args)

    monkeypatch.setattr(_raster, "build_bvh", counting)
    monkeypatch.setattr(_visibility, "build_bvh", counting)
    cam = camera()
    scene = dl.Scene([dl.PointLight(LIGHT, 0.0, 1.0, 1.0)], MATERIAL)
    verts = np.asarray(plane_and_occluder().vertices)
    faces = plane_and_occluder().faces
    # rasterize first: visibility reuses its BVH
    mesh = dl.Mesh(verts, faces)
    frags = dl.rasterize(mesh, cam)
    assert len(builds) == 1
    _visibility._LAST.clear()  # the per-face tables too, as for a new mesh
    (after_raster,) = dl.visibility(mesh, scene, frags, cam, backend="embree")
    assert len(builds) == 1
    # visibility first (a new mesh object, same numbers): rasterize reuses the BVH it built
    mesh2 = dl.Mesh(verts, faces)
    _visibility._LAST.clear()
    (alone,) = dl.visibility(mesh2, scene, frags, cam, backend="embree")
    assert len(builds) == 2
    frags2 = dl.rasterize(mesh2, cam)
    assert len(builds) == 2
    np.testing.assert_array_equal(np.asarray(alone), np.asarray(after_raster))
    np.testing.assert_array_equal(np.asarray(frags2.face), np.asarray(frags.face))
    assert 0 < np.mean(np.asarray(alone)) < 1  # a shadow is there


def test_far_from_the_origin_rasterizes_and_shadows_as_at_the_origin(x64):
    """Embree's float32 sees the mesh's coordinates relative to its bounding box's centre: a
    scene moved 1e5 units away gives the same faces and shadows as at the origin (in world
    float32 the coordinates would round to 8e-3 there, a tenth of the occluder)."""
    offset = np.array([1e5, -2e5, 5e4])
    mesh = plane_and_occluder()
    cam = camera()
    scene = dl.Scene([dl.PointLight(LIGHT, 0.0, 1.0, 1.0)], MATERIAL)
    far_mesh = dl.Mesh(np.asarray(mesh.vertices) + offset, mesh.faces)
    far_cam = dl.PerspectiveCamera(dl.look_at(np.asarray(cam.view.eye) + offset,
                                              np.array([0.0, 0.2, 0.0]) + offset),
                                   width=W, height=H, fov_y=FOV)
    far_scene = dl.Scene([dl.PointLight(LIGHT + offset, 0.0, 1.0, 1.0)], MATERIAL)
    near_f, far_f = dl.rasterize(mesh, cam), dl.rasterize(far_mesh, far_cam)
    face, far_face = np.asarray(near_f.face), np.asarray(far_f.face)
    assert np.mean(face == far_face) > 0.9995  # 0.998 with a BVH in world float32
    (v,) = dl.visibility(mesh, scene, near_f, cam, backend="embree")
    (far_v,) = dl.visibility(far_mesh, far_scene, far_f, far_cam, backend="embree")
    same = face == far_face
    assert np.mean(np.asarray(v)[0][same] == np.asarray(far_v)[0][same]) > 0.999
    assert 0 < np.mean(np.asarray(v)) < 1


def test_embree_and_numpy_backends_agree():
    mesh = sphere_on_plane_mesh(2)
    cam = dl.PerspectiveCamera(dl.look_at((0.0, -5.0, 3.0), (0.0, 0.0, -0.5)), width=64,
                               height=48, fov_y=np.deg2rad(50.0))
    frags = dl.rasterize(mesh, cam)
    scene = busy_scene()
    for cull in (True, False):
        a = dl.visibility(mesh, scene, frags, cam, backend="embree", cull=cull)
        b = dl.visibility(mesh, scene, frags, cam, backend="numpy", cull=cull)
        for x, y in zip(a, b, strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
        shadowed = np.asarray(a[0])[:, np.asarray(frags.mask)]
        assert 0.05 < (shadowed == 0).mean() < 0.95  # shadows to agree on


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_one_array_per_light_module(dtype):  # bool whatever the mesh's dtype
    from conftest import enable_x64

    with enable_x64(dtype == "float64"):
        mesh = sphere_on_plane_mesh(1)
        cam = dl.PerspectiveCamera(dl.look_at((0.0, -5.0, 3.0), (0.0, 0.0, -0.5)), width=20,
                                   height=16, fov_y=np.deg2rad(50.0))
        frags = dl.rasterize(mesh, cam)
        scene = dl.Scene([dl.PointLight([[2.0, 1.0, 4.0], [-2.0, 0.0, 3.0], [0, 0, 5.0]], 0.0,
                                        1.0, 1.0),
                          dl.DirectionalLight([0.3, 0.2, -1.0], 0.0, 1.0, 1.0)], MATERIAL)
        out = dl.visibility(mesh, scene, frags, cam)
        assert isinstance(out, tuple) and len(out) == 2
        assert [x.shape for x in out] == [(3, 16, 20), (1, 16, 20)]
        assert all(isinstance(x, jax.Array) and x.dtype == bool for x in out)
        # the output is what check_visibility accepts for this scene
        check_visibility(out, scene, (16, 20))


def test_rays_start_at_the_points_interpolate_gives(plane_scene):
    """The traced samples are dl.interpolate's surface points (view space, moved back to the
    world) and normals, to float32 precision."""
    mesh, cam, frags, _ = plane_scene
    v = _visibility
    geometry = v._geometry(np.asarray(mesh.vertices, np.float64), mesh.faces,
                           np.asarray(mesh.normals, np.float64))
    eye = np.asarray(cam.view.eye, np.float64) - geometry.centre
    plane = geometry.tables.offset - geometry.tables.normal64 @ eye
    face = np.asarray(frags.face).reshape(-1)
    px = np.flatnonzero(face >= 0)
    rotation = np.asarray(cam.view.rotation, np.float64)
    s = v._samples(geometry.tables, plane, eye, face[px],
                   rotation.T @ v._pixel_rays(np.asarray(cam.K, np.float64), W, px),
                   np.asarray(frags.barycentric).reshape(-1, 3)[px])
    gb = dl.interpolate(mesh, frags, cam)
    world = (np.asarray(gb.position, np.float64).reshape(-1, 3)[px]
             - np.asarray(cam.view.translation)) @ rotation
    np.testing.assert_allclose(s.point.T + geometry.centre, world, atol=2e-6)
    normal = np.asarray(gb.normal, np.float64).reshape(-1, 3)[px] @ rotation
    np.testing.assert_allclose(s.shading.T, normal, atol=2e-6)


def test_default_epsilon_is_a_fraction_of_the_diagonal():
    mesh = plane_and_occluder()  # box (-2, -2, 0) .. (2, 2, 1)
    assert _visibility.default_epsilon(mesh) == pytest.approx(1e-4 * np.sqrt(33))


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("epsilon, error, match", [
    (-1e-3, ValueError, r"visibility\.epsilon: expected a finite number >= 0, got -0\.001"),
    (float("nan"), ValueError, r"visibility\.epsilon: .*nan"),
    (float("inf"), ValueError, r"visibility\.epsilon: .*inf"),
    ("small", TypeError, r"visibility\.epsilon: expected a number"),
    (True, TypeError, r"visibility\.epsilon: expected a number"),
    (np.array([1e-3, 2e-3]), TypeError, r"visibility\.epsilon: expected a real scalar"),
])
def test_bad_epsilon(plane_scene, epsilon, error, match):
    mesh, cam, frags, _ = plane_scene
    scene = dl.Scene([dl.PointLight(LIGHT, 0.0, 1.0, 1.0)], MATERIAL)
    with pytest.raises(error, match=match):
        dl.visibility(mesh, scene, frags, cam, epsilon=epsilon)


def test_bad_arguments(plane_scene):
    mesh, cam, frags, _ = plane_scene
    scene = dl.Scene([dl.PointLight(LIGHT, 0.0, 1.0, 1.0)], MATERIAL)
    with pytest.raises(ValueError, match=r"visibility\.backend: expected 'auto', 'embree' or "):
        dl.visibility(mesh, scene, frags, cam, backend="optix")
    with pytest.raises(TypeError, match=r"visibility\.scene: expected a difflight\.Scene"):
        dl.visibility(mesh, scene.lights, frags, cam)
    with pytest.raises(TypeError, match=r"mesh: expected a difflight\.Mesh"):
        dl.visibility(frags, scene, frags, cam)
    with pytest.raises(TypeError, match=r"visibility\.cull: expected True or False"):
        dl.visibility(mesh, scene, frags, cam, cull=1)
    one = dl.Mesh(np.asarray(mesh.vertices)[:3], [[0, 1, 2]])
    with pytest.raises(ValueError, match=r"fragments: face index 2 is out of range for the "
                                         r"mesh's 1 faces"):
        dl.visibility(one, scene, frags, cam)
    small = dl.PerspectiveCamera(cam.view, width=8, height=8, fov_y=FOV)
    with pytest.raises(ValueError, match=r"fragments: shape \(96, 128\) does not match"):
        dl.visibility(mesh, scene, frags, small)


def test_numpy_fallback_without_embreex(plane_scene, monkeypatch):
    mesh, cam, frags, _ = plane_scene
    scene = dl.Scene([dl.PointLight(LIGHT, 0.0, 1.0, 1.0)], MATERIAL)
    reference = dl.visibility(mesh, scene, frags, cam, backend="embree")
    monkeypatch.setattr(_visibility, "_embree_scene", None)
    with pytest.raises(ValueError, match=r"visibility\.backend: 'embree' needs the embreex "):
        dl.visibility(mesh, scene, frags, cam, backend="embree")
    with pytest.warns(UserWarning, match=r"visibility: embreex is not installed"):
        fallback = dl.visibility(mesh, scene, frags, cam)
    np.testing.assert_array_equal(np.asarray(fallback[0]), np.asarray(reference[0]))


def two_module_scene() -> dl.Scene:
    return dl.Scene([dl.DirectionalLight([0.0, 0.0, -1.0], 0.0, 1.0, 1.0),
                     dl.PointLight([[0.0, 0.0, 3.0], [1.0, 0.0, 3.0]], 0.0, 1.0, 1.0)],
                    MATERIAL)


def test_check_visibility_accepts_and_converts():
    scene = two_module_scene()
    soft = np.linspace(0, 1, 2 * 4 * 5).reshape(2, 4, 5)
    out = check_visibility([np.ones((1, 4, 5), bool), soft], scene, (4, 5))
    assert isinstance(out, tuple) and all(isinstance(x, jax.Array) for x in out)
    assert out[0].dtype == bool and float(out[0].sum()) == 20  # cast where shade reads it
    np.testing.assert_array_equal(np.asarray(out[1]), np.asarray(jnp.asarray(soft)))
    assert check_visibility((None, soft), scene, (4, 5))[0] is None  # a module opts out

    @jax.jit
    def traced(v0, v1):  # inside jit: shapes only (values unknown)
        return check_visibility((v0, v1), scene, (4, 5))[1]

    assert traced(jnp.ones((1, 4, 5)), jnp.full((2, 4, 5), 2.0)).shape == (2, 4, 5)
    with pytest.raises(ValueError, match=r"visibility\[1\]: expected shape \(2, 4, 5\)"):
        jax.jit(lambda v: check_visibility((v, v), scene, (4, 5)))(jnp.ones((1, 4, 5)))


@pytest.mark.parametrize("visibility, error, match", [
    (np.ones((3, 4, 5)), TypeError, r"visibility: expected a tuple with one array per light "
     r"module \(2 in scene\.lights\), got ndarray"),
    ((np.ones((1, 4, 5)),), ValueError,
     r"visibility: expected 2 entries \(one per light module of scene\.lights\), got 1"),
    ((np.ones((1, 4, 5)), np.ones((4, 5))), ValueError,
     r"visibility\[1\]: expected shape \(2, 4, 5\) \(light module 1 has 2 lights\), got "
     r"\(4, 5\)"),
    ((np.ones((2, 4, 5)), np.ones((2, 4, 5))), ValueError,
     r"visibility\[0\]: expected shape \(1, 4, 5\) \(light module 0 has 1 light\), got"),
    ((np.full((1, 4, 5), np.nan), np.ones((2, 4, 5))), ValueError,
     r"visibility\[0\]: values must lie in \[0, 1\]; found NaN \(20 value\(s\), the first at "
     r"index \(0, 0, 0\)\)"),
    ((np.ones((1, 4, 5)), np.full((2, 4, 5), -0.5)), ValueError,
     r"visibility\[1\]: values must lie in \[0, 1\]; found -0\.5"),
    ((np.ones((1, 4, 5)), np.ones((2, 4, 5)) * 1.5), ValueError,
     r"visibility\[1\]: values must lie in \[0, 1\]; found 1\.5"),
    ((np.ones((1, 4, 5)), np.full((2, 4, 5), np.inf)), ValueError,
     r"visibility\[1\]: values must lie in \[0, 1\]; found inf"),
    ((np.ones((1, 4, 5), int), np.ones((2, 4, 5))), TypeError,
     r"visibility\[0\]: expected real floating values \(or bool\) in \[0, 1\], got int64"),
    ((np.ones((1, 4, 5), complex), np.ones((2, 4, 5))), TypeError,
     r"visibility\[0\]: expected real floating values \(or bool\) in \[0, 1\], got complex"),
    ((np.ones((1, 4, 5)), "shadow"), TypeError, r"visibility\[1\]: expected real floating"),
    ((np.ones((1, 4, 5)), [[object()]]), TypeError, r"visibility\[1\]: expected real floating"),
])
def test_check_visibility_bad_input(visibility, error, match):
    with pytest.raises(error, match=match):
        check_visibility(visibility, two_module_scene(), (4, 5))


# --------------------------------------------------------------------------------------------
# Gouraud and flat shadows: visibility at the vertices and at the face centroids
# --------------------------------------------------------------------------------------------

GRID = 40  # plane cells per side: 0.1 units, 1,681 vertices, 3,200 faces
DIRECTION = np.array([0.35, -0.25, -1.0])


def grid_plane_and_occluder() -> dl.Mesh:
    """The square [-2, 2]^2 at z = 0 as a GRID x GRID grid of triangles, and the triangle
    OCCLUDER at z = 1 (the last face, the last 3 vertices); every normal +z."""
    g = np.linspace(-2.0, 2.0, GRID + 1)
    x, y = np.meshgrid(g, g, indexing="ij")
    v = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], -1)
    idx = np.arange((GRID + 1) ** 2).reshape(GRID + 1, GRID + 1)
    a, b, c, d = (idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(),
                  idx[:-1, 1:].ravel())
    f = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])
    vertices = np.concatenate([v, OCCLUDER])
    faces = np.concatenate([f, [[len(v), len(v) + 1, len(v) + 2]]])
    return dl.Mesh(vertices, faces, normals=np.tile([0.0, 0.0, 1.0], (len(vertices), 1)))


def _light(kind: str):
    """(the light, ``towards_light`` for a directional light, the position for a point)."""
    if kind == "point":
        return dl.PointLight(LIGHT, 0.0, 1.0, 1.0), None, LIGHT
    towards = -DIRECTION / np.linalg.norm(DIRECTION)
    return dl.DirectionalLight(DIRECTION, 0.0, 1.0, 1.0), towards, None


def _hand_samples(mesh, shading):
    """The samples by hand (float64): the vertices, or the mean of each face's corners."""
    v = np.asarray(mesh.vertices, np.float64)
    return v if shading == "gouraud" else v[mesh.faces].mean(axis=1)


@pytest.mark.parametrize("shading", ["gouraud", "flat"])
@pytest.mark.parametrize("kind", ["point", "directional"])
def test_gouraud_and_flat_shadows_are_the_projection_at_their_samples(shading, kind):
    """V at the vertices (Gouraud) / face centroids (flat) of a dense plane under an occluding
    triangle: 0 exactly where the triangle's central (point light) or parallel (directional)
    projection covers the sample, judged by hand, away from a 4 epsilon band around the
    outline; 1 on the occluder itself."""
    mesh = grid_plane_and_occluder()
    light, towards, position = _light(kind)
    scene = dl.Scene([light], MATERIAL)
    (v,) = dl.visibility(mesh, scene, shading=shading)
    count = mesh.vertex_count if shading == "gouraud" else mesh.face_count
    assert v.shape == (1, count) and v.dtype == bool
    v = np.asarray(v[0])
    samples = _hand_samples(mesh, shading)
    occluder = (np.arange(count) >= count - 3) if shading == "gouraud" else (
        np.arange(count) == count - 1)
    expected, band = expected_plane_shadow(samples[~occluder], towards, position,
                                           outline_band(mesh))
    plane = v[~occluder]
    assert np.all(plane[expected & ~band] == 0), "lit where the triangle's shadow falls"
    assert np.all(plane[~expected & ~band] == 1), "shadowed outside the triangle's shadow"
    assert (expected & ~band).sum() > 30 and (~expected & ~band).sum() > 1000
    assert band.sum() <= 10
    assert np.all(v[occluder] == 1)
    # the same rays as from the pixels: the two backends agree, samples by hand agree
    np.testing.assert_array_equal(
        np.asarray(dl.visibility(mesh, scene, shading=shading, backend="numpy")[0][0]), v)
    normals = np.tile([0.0, 0.0, 1.0], (count, 1))
    np.testing.assert_array_equal(np.asarray(dl.visibility_at(mesh, scene, samples,
                                                              normals)[0][0]), v)


def _world_gbuffer(points, normals, mask=None):
    g = {"normal": normals, "position": points}
    if mask is not None:
        g["mask"] = mask
    return g


@pytest.mark.slow
@pytest.mark.parametrize("shading", ["gouraud", "flat"])
def test_shade_mesh_shadows_are_the_sample_equation_with_v_by_hand(shading):
    """shade_mesh(..., shadows=True) for Gouraud / flat: the float64 reference equation at the
    vertices / centroids (world space, eye at the camera) with V applied there (the analytic
    projection's V outside the outline band, checked above), then blended with the
    barycentrics (Gouraud) or taken per face (flat)."""
    from conftest import enable_x64, to_dl_scene

    with enable_x64(True):
        mesh = grid_plane_and_occluder()
        cam = camera()
        frags = dl.rasterize(mesh, cam)
        ref_scene = {"lights": [{"type": "point", "position": LIGHT, "ambient": 0.05,
                                 "diffuse": np.array([0.9, 0.8, 0.7]), "specular": 0.6,
                                 "attenuation": np.array([1.0, 0.0, 0.05])}],
                     "material": {"ka": 0.2, "kd": np.array([0.7, 0.5, 0.3]), "ks": 0.4,
                                  "shininess": 12.0},
                     "global_ambient": 0.03, "fog": None, "specular": "blinn"}
        scene = to_dl_scene(ref_scene)
        image = np.asarray(dl.shade_mesh(scene, mesh, frags, cam, shading=shading,
                                         shadows=True))
        (v,) = dl.visibility(mesh, scene, frags, cam, shading=shading)
        samples = _hand_samples(mesh, shading)
        count = len(samples)
        expected, band = expected_plane_shadow(samples, None, LIGHT, outline_band(mesh))
        plane = np.arange(count) < count - (3 if shading == "gouraud" else 1)
        judged = plane & ~band
        np.testing.assert_array_equal(np.asarray(v[0])[judged], ~expected[judged])
        normals = np.tile([0.0, 0.0, 1.0], (count, 1))
        colours = ref.shade_reference(ref_scene, _world_gbuffer(samples, normals),
                                      eye=np.asarray(cam.view.eye, np.float64),
                                      visibility=[np.asarray(v[0], np.float64)])
        face = np.asarray(frags.face)
        mask = np.asarray(frags.mask)
        if shading == "gouraud":
            w = np.asarray(dl.barycentrics(mesh, frags, cam), np.float64)
            want = np.einsum("hwk,hwkc->hwc", w, colours[mesh.faces[np.maximum(face, 0)]])
        else:
            want = colours[np.maximum(face, 0)]
        want = np.where(mask[..., None], want, 0)
        np.testing.assert_allclose(image, want, rtol=1e-12, atol=1e-13)
        # the shadow is in the image: without it the shadowed samples are brighter
        plain = np.asarray(dl.shade_mesh(scene, mesh, frags, cam, shading=shading))
        assert (plain - image).max() > 0.3
        # a given visibility of the samples' shape is the same image
        given = np.asarray(dl.shade_mesh(scene, mesh, frags, cam, shading=shading,
                                         visibility=(np.asarray(v),)))
        np.testing.assert_array_equal(given, image)


@pytest.mark.slow
def test_gouraud_shadow_is_blurred_across_faces():
    """A Gouraud shadow edge is a ramp over the faces it crosses (the vertex visibility is
    interpolated like the colours): pixels strictly between lit and shadowed vertex values
    exist; a flat one has one value per face, none between."""
    mesh = grid_plane_and_occluder()
    cam = camera()
    frags = dl.rasterize(mesh, cam)
    scene = dl.Scene([dl.PointLight(LIGHT, 0.0, 1.0, 0.0)], dl.Material(ka=0.0, kd=1.0, ks=0.0,
                                                                          shininess=1.0))
    face = np.asarray(frags.face)
    plane = np.isin(face, np.arange(mesh.face_count - 1))
    for shading in ("gouraud", "flat"):
        lit = np.asarray(dl.shade_mesh(scene, mesh, frags, cam, shading=shading))[..., 0]
        shadowed = np.asarray(dl.shade_mesh(scene, mesh, frags, cam, shading=shading,
                                            shadows=True))[..., 0]
        ratio = shadowed[plane] / lit[plane]
        between = ((ratio > 1e-3) & (ratio < 1 - 1e-3)).sum()
        if shading == "gouraud":
            assert between > 50
        else:
            assert between == 0 and (ratio < 1e-3).sum() > 100


def test_bad_sample_visibility():
    mesh = grid_plane_and_occluder()
    cam = camera()
    frags = dl.rasterize(mesh, cam)
    scene = dl.Scene([dl.PointLight(LIGHT, 0.0, 1.0, 1.0)], MATERIAL)
    with pytest.raises(ValueError, match=r"visibility\.shading: expected one of"):
        dl.visibility(mesh, scene, frags, cam, shading="smooth")
    with pytest.raises(ValueError, match=r"visibility_at\.normals: expected the points' shape"):
        dl.visibility_at(mesh, scene, np.zeros((4, 3)), np.zeros((5, 3)))
    with pytest.raises(ValueError, match=r"visibility_at\.points: NaN or Inf in 1 sample"):
        dl.visibility_at(mesh, scene, [[0.0, 0.0, np.nan]], [[0.0, 0.0, 1.0]])
    pixels = dl.visibility(mesh, scene, frags, cam)
    with pytest.raises(ValueError, match=r"shade_mesh\.visibility\[0\]: expected shape "
                                         r"\(1, 1684\).*one value per vertex"):
        dl.shade_mesh(scene, mesh, frags, cam, shading="gouraud", visibility=pixels)
    with pytest.raises(ValueError, match=r"shade_mesh\.visibility\[0\]: .*\[0, 1\]"):
        dl.shade_mesh(scene, mesh, frags, cam, shading="flat",
                      visibility=(np.full((1, mesh.face_count), 2.0),))
