"""Meshes: rasterization against analytic ray casts, the three shading models against hand
values from the float64 reference, gradients against finite differences, mesh files, bad input.

Independent references: ``dl.scenes.camera_rays`` / ``sphere_on_plane`` (analytic ray casts),
Moller-Trumbore ray-triangle tests written here in NumPy, ``reference.shade_reference``."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference
import trimesh
from conftest import to_dl_scene

import difflight as dl
import difflight.io  # noqa: F401  (dl.io)

H, W = 24, 32
FOV = np.deg2rad(40.0)


# --------------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------------


def world_rays(camera):
    """World-space ray origins and unit directions (H*W, 3), from dl.scenes.camera_rays."""
    r = np.asarray(camera.view.rotation, np.float64)
    d = dl.scenes.camera_rays(camera.height, camera.width, FOV).reshape(-1, 3) @ r
    return np.asarray(camera.view.eye, np.float64), d


def moller_trumbore(origin, dirs, tri):
    """Nearest hit of each ray among triangles tri (F, 3, 3): face (-1 none), barycentric, t."""
    face = np.full(len(dirs), -1)
    bary = np.zeros((len(dirs), 3))
    best = np.full(len(dirs), np.inf)
    for f, (a, b, c) in enumerate(tri):
        e1, e2 = b - a, c - a
        p = np.cross(dirs, e2)
        det = p @ e1
        with np.errstate(divide="ignore", invalid="ignore"):
            s = origin - a
            u = (p @ s) / det
            q = np.cross(s, e1)
            v = (dirs @ q) / det
            t = (q @ e2) / det
        hit = (np.abs(det) > 1e-14) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t < best)
        face[hit], best[hit] = f, t[hit]
        bary[hit] = np.stack([1 - u - v, u, v], -1)[hit]
    return face, bary, best


def two_triangles():
    """A quad tilted away from the camera, split into two triangles with different normals."""
    v = np.array([[-1.2, -0.9, -3.0], [1.3, -1.0, -4.0], [1.1, 1.0, -4.5], [-1.0, 1.1, -3.2]])
    n = np.array([[0.1, 0.0, 1.0], [0.3, 0.1, 1.0], [0.0, 0.4, 1.0], [-0.2, 0.2, 1.0]])
    colors = np.array([[0.9, 0.2, 0.1], [0.2, 0.8, 0.3], [0.1, 0.3, 0.9], [0.7, 0.7, 0.2]])
    return v, np.array([[0, 1, 2], [0, 2, 3]]), n, colors


def ref_scene(kd=None):
    return {
        "lights": [
            {"type": "point", "position": np.array([[1.5, 2.0, 0.5]]), "ambient": 0.05,
             "diffuse": np.array([0.9, 0.8, 0.7]), "specular": 1.0,
             "attenuation": np.array([1.0, 0.05, 0.02])},
            {"type": "directional", "direction": np.array([[0.2, -0.5, -1.0]]),
             "ambient": 0.02, "diffuse": 0.3, "specular": 0.4},
        ],
        "material": {"ka": 0.3, "kd": kd, "ks": np.array([0.5, 0.4, 0.3]), "shininess": 12.0,
                     "emissive": 0.01},
        "global_ambient": 0.05,
        "fog": None,
        "specular": "blinn",
    }


def camera(eye=(0.3, 0.2, 0.5), target=(0.0, 0.0, -3.5), h=H, w=W):
    return dl.PerspectiveCamera(dl.look_at(eye, target), width=w, height=h, fov_y=FOV)


def icosphere(subdivisions, center=(0.0, 0.0, -4.0)):
    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return dl.Mesh(np.asarray(ico.vertices) + center, np.asarray(ico.faces))


# --------------------------------------------------------------------------------------------
# rasterization and interpolation
# --------------------------------------------------------------------------------------------


def test_rasterize_matches_moller_trumbore_and_numpy_backend(x64):
    v, f, n, _ = two_triangles()
    mesh, cam = dl.Mesh(v, f, normals=n), camera()
    frags = dl.rasterize(mesh, cam)
    origin, dirs = world_rays(cam)
    face, bary, _ = moller_trumbore(origin, dirs, v[f])
    got = np.asarray(frags.face).ravel()
    # Visibility agrees except possibly on the shared edge (either face is right there).
    edge = np.min(bary, axis=-1) < 1e-6
    assert np.all((got == face) | edge)
    assert 0.3 * H * W < np.count_nonzero(face >= 0) < H * W  # the quad fills part of the image
    hit = face >= 0
    np.testing.assert_allclose(np.asarray(frags.barycentric).reshape(-1, 3)[hit & ~edge],
                               bary[hit & ~edge], atol=1e-10)
    np.testing.assert_array_equal(np.asarray(frags.mask).ravel(), hit)
    slow = dl.rasterize(mesh, cam, backend="numpy")
    assert np.all((np.asarray(slow.face).ravel() == face) | edge)


def test_rasterize_planes_of_every_face_or_of_each_hit_pixel_agree(monkeypatch):
    """A mesh of more faces than pixels gets its barycentrics from the planes of the hit
    pixels' faces only (difflight/_raster.py): the same fragments, bit for bit, as from the
    planes of every face; and the pixels there do see the right place on the sphere."""
    from difflight import _raster

    mesh, cam = icosphere(4), camera()  # 5120 faces, H x W pixels
    assert mesh.face_count > H * W
    got = {}
    for ratio in (1e9, 0.0):  # every face's planes; each hit pixel's
        monkeypatch.setattr(_raster, "PER_PIXEL_PLANES", ratio)
        got[ratio] = dl.rasterize(mesh, cam)
        assert np.asarray(got[ratio].mask).any() and not np.asarray(got[ratio].mask).all()
    for name in ("face", "barycentric", "mask", "depth"):
        np.testing.assert_array_equal(np.asarray(getattr(got[0.0], name)),
                                      np.asarray(getattr(got[1e9], name)), err_msg=name)
    monkeypatch.setattr(_raster, "PER_PIXEL_PLANES", 1.0)  # the default takes this path
    frags = dl.rasterize(mesh, cam)
    np.testing.assert_array_equal(np.asarray(frags.barycentric),
                                  np.asarray(got[0.0].barycentric))
    m = np.asarray(frags.mask)
    p = np.asarray(dl.interpolate(mesh, frags, cam).position, np.float64)[m]
    centre = np.asarray(cam.view.point(jnp.asarray([0.0, 0.0, -4.0])), np.float64)
    r = np.linalg.norm(p - centre, axis=-1)  # on the icosphere: between its in- and circumradius
    assert np.all(r <= 1 + 1e-6) and np.all(r > 0.98)


def test_barycentrics_sum_to_one_and_positions_lie_on_the_mesh(x64):
    mesh, cam = icosphere(2), camera(eye=(0.4, 0.3, 0.0), target=(0.0, 0.0, -4.0))
    frags = dl.rasterize(mesh, cam)
    m = np.asarray(frags.mask)
    b = np.asarray(dl.barycentrics(mesh, frags, cam))
    np.testing.assert_allclose(b[m].sum(-1), 1.0, atol=1e-12)
    assert np.all(b[m] > -1e-9) and np.all(b[~m] == 0)
    np.testing.assert_allclose(b, np.asarray(frags.barycentric), atol=1e-12)
    # Each view-space position lies in the plane of its face and on the pixel's ray.
    gb = dl.interpolate(mesh, frags, cam)
    tri = np.asarray(cam.view.point(mesh.vertices))[mesh.faces[np.asarray(frags.face)[m]]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    p = np.asarray(gb.position)[m]
    np.testing.assert_allclose(np.einsum("pi,pi->p", p - tri[:, 0], normal), 0, atol=1e-12)
    ray = dl.scenes.camera_rays(H, W, FOV)[m]
    np.testing.assert_allclose(np.cross(p, ray), 0, atol=1e-12)


def test_icosphere_matches_the_analytic_sphere_within_tessellation_error(x64):
    mesh = icosphere(4)
    cam = camera(eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, -1.0))
    frags = dl.rasterize(mesh, cam)
    gb = dl.interpolate(mesh, frags, cam)
    ref = dl.scenes.sphere_on_plane(H, W, center=(0.0, 0.0, -4.0), floor=-100.0, fov_y=FOV)
    m_ref, m = np.asarray(ref.mask), np.asarray(frags.mask)
    assert np.count_nonzero(m_ref != m) <= 0.05 * np.count_nonzero(m_ref)  # silhouette only
    # Tessellation error: the faces' planes are at least d_min from the centre.
    p = np.asarray(mesh.vertices)[mesh.faces] - [0, 0, -4.0]
    d_min = np.min(np.abs(np.einsum("fi,fi->f", p.mean(1), np.cross(
        p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]))) / np.linalg.norm(np.cross(
            p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]), axis=-1))
    edge_angle = np.max(np.arccos(np.clip(np.einsum("fi,fi->f", p[:, 0], p[:, 1]), -1, 1)))
    ray = dl.scenes.camera_rays(H, W, FOV)
    facing = -np.einsum("hwi,hwi->hw", np.asarray(ref.normal), ray)
    both = m & m_ref & (facing > 0.5)
    err = np.linalg.norm(np.asarray(gb.position) - np.asarray(ref.position), axis=-1)[both]
    assert err.max() <= (1 - d_min) / 0.5
    assert err.max() > 0  # a polygon is not a sphere
    nerr = np.linalg.norm(np.asarray(gb.normal) - np.asarray(ref.normal), axis=-1)[both]
    assert nerr.max() <= edge_angle


def test_plane_at_an_angle_matches_ray_plane_intersection(x64):
    # A large tilted plane (two triangles), seen with an off-centre principal point.
    normal = np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])
    point = np.array([0.1, -0.2, -5.0])
    a = np.cross(normal, [0, 0, 1.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    v = point + 20 * np.array([-a - b, a - b, a + b, -a + b])
    mesh = dl.Mesh(v, [[0, 1, 2], [0, 2, 3]])
    view = dl.look_at((0.5, 0.3, 1.0), (0.0, -0.5, -5.0))
    K = np.array([[30.0, 0.0, 14.0], [0.0, 28.0, 13.5], [0.0, 0.0, 1.0]])
    cam = dl.PerspectiveCamera.from_intrinsics(view, K, W, H)
    gb = dl.interpolate(mesh, dl.rasterize(mesh, cam), cam)
    assert np.all(np.asarray(gb.mask))
    # Rays by hand: pixel centre (j + 0.5, i + 0.5), y down in pixels, up in view space.
    j, i = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    d = np.stack([(j - 14.0) / 30.0, -(i - 13.5) / 28.0, -np.ones_like(i)], -1)
    m = np.asarray(view.view_matrix)
    n_view, p_view = m[:3, :3] @ normal, m[:3, :3] @ point + m[:3, 3]
    t = (p_view @ n_view) / (d @ n_view)
    np.testing.assert_allclose(np.asarray(gb.position), d * t[..., None], atol=1e-5)
    np.testing.assert_allclose(np.asarray(gb.normal), np.broadcast_to(n_view, (H, W, 3)),
                               atol=1e-12)


def test_skewed_rotated_camera_matches_moller_trumbore_with_depth(x64):
    # A skewed K and a rotated, translated camera: Embree's world-space rays, the host
    # barycentrics and depths against Moller-Trumbore on rays made here from K by hand.
    mesh = icosphere(2, center=(0.3, -0.2, -4.0))
    view = dl.look_at((0.6, 0.5, -1.5), (0.2, -0.1, -4.0))
    K = np.array([[26.0, 4.0, 15.0], [0.0, 24.0, 12.5], [0.0, 0.0, 1.0]])
    cam = dl.PerspectiveCamera.from_intrinsics(view, K, W, H)
    frags = dl.rasterize(mesh, cam)
    j, i = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    yv = (i - 12.5) / 24.0
    d_view = np.stack([(j - 15.0 - 4.0 * yv) / 26.0, -yv, -np.ones_like(i)], -1).reshape(-1, 3)
    m = np.asarray(view.view_matrix, np.float64)
    eye = -m[:3, :3].T @ m[:3, 3]
    tri = np.asarray(mesh.vertices, np.float64)[mesh.faces]
    face, bary, t = moller_trumbore(eye, d_view @ m[:3, :3], tri)
    got = np.asarray(frags.face).ravel()
    edge = np.min(np.where(face[:, None] >= 0, bary, 1), axis=-1) < 1e-6
    assert np.count_nonzero(face >= 0) > 0.2 * H * W
    assert np.all((got == face) | edge)
    ok = (face >= 0) & ~edge
    np.testing.assert_allclose(np.asarray(frags.barycentric).reshape(-1, 3)[ok], bary[ok],
                               atol=1e-10)
    # Moller-Trumbore's t is along d_view, whose z is -1: the depth along -z.
    np.testing.assert_allclose(np.asarray(frags.depth).ravel()[ok], t[ok], rtol=1e-10)
    assert np.all(np.asarray(frags.depth).ravel()[face < 0] == 0)


def test_rasterize_reuses_the_scene_only_for_the_same_vertices(x64):
    cam = camera(eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, -1.0))
    mesh = icosphere(2)
    first = dl.rasterize(mesh, cam)
    again = dl.rasterize(mesh, cam)  # the cached Embree scene
    np.testing.assert_array_equal(np.asarray(again.face), np.asarray(first.face))
    # Same faces, new vertices (moved right): a new scene, not the cached one.
    moved = dl.Mesh(np.asarray(mesh.vertices) + [0.8, 0.0, 0.0], mesh.faces)
    frags = dl.rasterize(moved, cam)
    slow = dl.rasterize(moved, cam, backend="numpy")
    agree = np.asarray(frags.face) == np.asarray(slow.face)
    assert np.mean(agree) > 0.97  # shared edges may go either way
    assert np.any(np.asarray(frags.mask) != np.asarray(first.mask))
    # Same vertex array, other faces (the mesh's faces reversed): not the cached scene either.
    flipped = dl.Mesh(mesh.vertices, mesh.faces[::-1])
    f2 = np.asarray(dl.rasterize(flipped, cam).face)
    hit = f2 >= 0
    np.testing.assert_array_equal(hit, np.asarray(first.mask))
    assert np.mean((mesh.face_count - 1 - f2[hit]) == np.asarray(first.face)[hit]) > 0.97


def test_off_mask_and_degenerate_faces_interpolate_to_zero(x64):
    # A degenerate face (zero area) that the fragments nevertheless name, and pixels off the
    # mask: interpolation gives 0 there, finite, with finite gradients.
    v, f, n, colors = two_triangles()
    v = np.vstack([v, v[:1]])
    f = np.vstack([f, [[0, 4, 1]]])  # face 2: vertices 0 and 4 coincide
    mesh = dl.Mesh(v, f, normals=np.vstack([n, n[:1]]), colors=np.vstack([colors, colors[:1]]))
    cam = camera()
    frags = dl.rasterize(mesh, cam)
    forced = pointing_at(frags, 2)
    gb = dl.interpolate(mesh, forced, cam)
    m = np.asarray(forced.mask)
    assert m.any() and (~m).any()
    for x in (gb.position, gb.normal, gb.albedo, dl.barycentrics(mesh, forced, cam)):
        x = np.asarray(x)
        assert np.all(x[~m] == 0)
    assert np.all(np.asarray(gb.position)[forced_pixels(frags)] == 0)
    assert np.all(np.asarray(gb.position)[m & ~forced_pixels(frags)][:, 2] < 0)  # the others
    g = jax.grad(lambda vv: jnp.sum(dl.interpolate(dl.Mesh(vv, f), forced, cam).position))(
        jnp.asarray(v))
    assert np.all(np.isfinite(np.asarray(g)))


def pointing_at(frags, face):
    """The fragments with the first hit row's hit pixels pointing at ``face``."""
    return eqx.tree_at(lambda fr: fr.face, frags, jnp.where(forced_pixels(frags), face,
                                                             frags.face))


def forced_pixels(frags):
    m = np.asarray(frags.mask)
    row = np.nonzero(m.any(axis=1))[0][0]
    out = np.zeros_like(m)
    out[row] = m[row]
    return out


def test_camera_intrinsics_from_fov_and_blender(x64):
    view = dl.look_at((0, 0, 0.0), (0, 0, -1.0))
    cam = dl.PerspectiveCamera(view, width=W, height=H, fov_y=FOV)
    np.testing.assert_allclose(np.asarray(cam.rays()) / -np.asarray(cam.rays())[..., 2:],
                               dl.scenes.camera_rays(H, W, FOV)
                               / -dl.scenes.camera_rays(H, W, FOV)[..., 2:], atol=1e-12)
    # Blender: AUTO fit uses sensor_width on the larger side; shift in units of that side.
    b = dl.PerspectiveCamera.from_blender(view, lens=35.0, sensor_width=36.0, width=160,
                                          height=120, shift_x=0.1, shift_y=-0.05)
    np.testing.assert_allclose(np.asarray(b.K), [[160 * 35 / 36, 0, 80 - 16], [0, 160 * 35 / 36,
                                                 60 - 8], [0, 0, 1]], atol=1e-12)
    tall = dl.PerspectiveCamera.from_blender(view, lens=35.0, sensor_width=36.0, width=100,
                                             height=200)
    assert float(tall.K[0, 0]) == pytest.approx(200 * 35 / 36)
    vert = dl.PerspectiveCamera.from_blender(view, lens=50.0, sensor_height=24.0,
                                             sensor_fit="VERTICAL", width=160, height=120)
    assert float(vert.K[1, 1]) == pytest.approx(120 * 50 / 24)


# --------------------------------------------------------------------------------------------
# the three shading models against hand values
# --------------------------------------------------------------------------------------------


def unit(x):
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def ref_shade(scene, normal, position, albedo, eye):
    return reference.shade_reference(scene, {"normal": normal, "position": position,
                                             "albedo": albedo}, eye=eye)


def test_three_models_against_hand_values_on_two_triangles(x64):
    v, f, n, colors = two_triangles()
    mesh, cam = dl.Mesh(v, f, normals=n, colors=colors), camera()
    ref = ref_scene()
    scene = to_dl_scene(ref)
    frags = dl.rasterize(mesh, cam)
    origin, dirs = world_rays(cam)
    face, bary, _ = moller_trumbore(origin, dirs, v[f])
    ok = (face >= 0) & (np.min(bary, -1) > 1e-6)  # off the shared edge
    eye = origin
    corners = f[face[ok]]
    images = {s: np.asarray(dl.shade_mesh(scene, mesh, frags, cam, shading=s)).reshape(-1, 3)
              for s in dl.SHADING_MODELS}
    # Phong shading: the equation at the interpolated position and normal.
    w = bary[ok][..., None]
    phong = ref_shade(ref, np.sum(w * n[corners], 1), np.sum(w * v[corners], 1),
                      np.sum(w * colors[corners], 1), eye)
    np.testing.assert_allclose(images["phong"][ok], phong, rtol=1e-10, atol=1e-12)
    # Gouraud: the equation at the vertices, colours interpolated.
    at_vertices = ref_shade(ref, n, v, colors, eye)
    np.testing.assert_allclose(images["gouraud"][ok], np.sum(w * at_vertices[corners], 1),
                               rtol=1e-10, atol=1e-12)
    # Flat: the equation at each face's centroid with its (outward) geometric normal.
    p = v[f]
    geometric = unit(np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0]))
    at_faces = ref_shade(ref, geometric, p.mean(1), colors[f].mean(1), eye)
    np.testing.assert_allclose(images["flat"][ok], at_faces[face[ok]], rtol=1e-10, atol=1e-12)
    for k in range(2):  # one colour per face
        assert np.ptp(images["flat"][face == k], axis=0).max() == 0
    assert np.ptp(images["phong"][face == 0], axis=0).max() > 1e-3
    for s in dl.SHADING_MODELS:  # nothing hit: black
        assert np.all(images[s][face < 0] == 0)
    # The models differ where they should.
    assert np.abs(images["phong"][ok] - images["gouraud"][ok]).max() > 1e-3


def test_gouraud_equals_phong_at_the_vertices(x64):
    # A fan of 4 triangles whose centre vertex lies on the ray of pixel (9, 13).
    cam = camera(eye=(0.0, 0.0, 0.0), target=(0.0, 0.0, -1.0))
    ray = np.asarray(cam.rays())[9, 13]
    centre = 3.7 * ray
    ring = centre + np.array([[-1.0, -0.8, -0.3], [1.1, -0.9, 0.2], [0.9, 1.0, -0.4],
                              [-1.0, 1.2, 0.1]])
    v = np.vstack([centre, ring])
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    n = unit(np.array([[0.2, 0.3, 1.0], [0, 0, 1.0], [0.3, 0, 1], [0, 0.3, 1], [-0.3, 0, 1]]))
    mesh = dl.Mesh(v, f, normals=n, colors=np.full((5, 3), 0.6))
    scene = to_dl_scene(ref_scene())
    frags = dl.rasterize(mesh, cam)
    assert bool(frags.mask[9, 13])
    phong = dl.shade_mesh(scene, mesh, frags, cam, shading="phong")[9, 13]
    gouraud = dl.shade_mesh(scene, mesh, frags, cam, shading="gouraud")[9, 13]
    np.testing.assert_allclose(np.asarray(gouraud), np.asarray(phong), rtol=1e-9)
    other = dl.shade_mesh(scene, mesh, frags, cam, shading="gouraud")[12, 17]
    assert np.abs(np.asarray(other - dl.shade_mesh(scene, mesh, frags, cam)[12, 17])).max() > 0


def test_per_vertex_material_and_texture(x64):
    v, f, n, colors = two_triangles()
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    mesh, cam = dl.Mesh(v, f, normals=n, uv=uv), camera()
    frags = dl.rasterize(mesh, cam)
    texels = np.random.default_rng(0).uniform(0.1, 0.9, (5, 7, 3))
    ref = ref_scene()
    scene = to_dl_scene(dict(ref, material=dict(ref["material"], kd=0.5)))
    textured = eqx_set_kd(scene, dl.Texture(texels, wrap="clamp"))
    # Phong shading with a texture = the per-pixel equation with kd bilinearly sampled by hand.
    origin, dirs = world_rays(cam)
    face, bary, _ = moller_trumbore(origin, dirs, v[f])
    ok = (face >= 0) & (np.min(bary, -1) > 1e-6)
    w = bary[ok][..., None]
    corners = f[face[ok]]
    puv = np.sum(w * uv[corners], 1)
    kd = bilinear_clamp(texels, puv)
    want = ref_shade(dict(ref, material=dict(ref["material"], kd=None)),
                     np.sum(w * n[corners], 1), np.sum(w * v[corners], 1), kd, origin)
    got = np.asarray(dl.shade_mesh(textured, mesh, frags, cam)).reshape(-1, 3)[ok]
    np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12)
    # Per-vertex kd (V, 3) is the same as vertex colours.
    per_vertex = eqx_set_kd(scene, jnp.asarray(colors))
    coloured = dl.Mesh(v, f, normals=n, colors=colors)
    for s in dl.SHADING_MODELS:
        np.testing.assert_allclose(
            np.asarray(dl.shade_mesh(per_vertex, mesh, frags, cam, shading=s)),
            np.asarray(dl.shade_mesh(to_dl_scene(ref), coloured, frags, cam, shading=s)),
            rtol=1e-12, atol=1e-14)


def bilinear_clamp(texels, uv):
    h, w = texels.shape[:2]
    x = np.clip(uv[:, 0] * w - 0.5, 0, w - 1)
    y = np.clip((1 - uv[:, 1]) * h - 0.5, 0, h - 1)
    x0, y0 = np.minimum(np.floor(x).astype(int), w - 2), np.minimum(np.floor(y).astype(int), h - 2)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    t = texels
    return ((1 - fy) * ((1 - fx) * t[y0, x0] + fx * t[y0, x0 + 1])
            + fy * ((1 - fx) * t[y0 + 1, x0] + fx * t[y0 + 1, x0 + 1]))


def test_texture_wrap_modes(x64):
    t = dl.Texture(np.arange(12.0).reshape(3, 4, 1), wrap="repeat")
    # Texel (row 0, col 0) has its centre at u = 1/8, v = 1 - 1/6; uv + 1 wraps to it.
    np.testing.assert_allclose(np.asarray(t.sample(np.array([[0.125, 5 / 6], [1.125, 11 / 6]]))),
                               [[0.0], [0.0]], atol=1e-12)
    # Half-way across the left edge: repeat blends columns 3 and 0, clamp keeps column 0.
    np.testing.assert_allclose(np.asarray(t.sample(np.array([[0.0, 5 / 6]]))), [[1.5]])
    c = dl.Texture(np.arange(12.0).reshape(3, 4, 1), wrap="clamp")
    np.testing.assert_allclose(np.asarray(c.sample(np.array([[0.0, 5 / 6]]))), [[0.0]])


def eqx_set_kd(scene, kd):
    m = scene.material
    return dl.Scene(scene.lights, dl.Material(ka=m.ka, kd=kd, ks=m.ks, shininess=m.shininess,
                                              emissive=m.emissive),
                    global_ambient=scene.global_ambient, fog=scene.fog, specular=scene.specular)


# --------------------------------------------------------------------------------------------
# gradients against finite differences (visibility fixed)
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shading", dl.SHADING_MODELS)
def test_gradients_match_finite_differences(x64, shading):
    v, f, n, colors = two_triangles()
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    cam = camera(h=12, w=16)
    mesh = dl.Mesh(v, f, normals=n, uv=uv, colors=colors)
    frags = dl.rasterize(mesh, cam)
    rng = np.random.default_rng(1)
    texels = rng.uniform(0.2, 0.8, (4, 4, 3))
    base = to_dl_scene(ref_scene())
    weights = jnp.asarray(rng.normal(size=(12, 16, 3)))

    params = dict(vertices=mesh.vertices, normals=mesh.normals, colors=mesh.colors,
                  texels=jnp.asarray(texels), ks=base.material.ks,
                  shininess=base.material.shininess,
                  light=base.lights[0].position)

    def loss(p):
        m = dl.Mesh(p["vertices"], f, normals=p["normals"], uv=uv, colors=p["colors"])
        mat = dl.Material(ka=base.material.ka, kd=None, ks=p["ks"], shininess=p["shininess"],
                          emissive=dl.Texture(0.1 * p["texels"]))
        light = dl.PointLight(position=p["light"], ambient=base.lights[0].ambient,
                              diffuse=base.lights[0].diffuse, specular=base.lights[0].specular,
                              attenuation=base.lights[0].attenuation)
        scene = dl.Scene([light, base.lights[1]], mat, global_ambient=base.global_ambient)
        return jnp.sum(weights * dl.shade_mesh(scene, m, frags, cam, shading=shading))

    grad = jax.jit(jax.grad(loss))(params)
    loss = jax.jit(loss)
    for key, value in params.items():
        direction = jnp.asarray(rng.normal(size=np.shape(value)))
        eps = 1e-6
        up = loss(dict(params, **{key: value + eps * direction}))
        down = loss(dict(params, **{key: value - eps * direction}))
        fd = (up - down) / (2 * eps)
        analytic = jnp.sum(grad[key] * direction)
        assert abs(float(analytic) - float(fd)) <= 1e-6 * max(1.0, abs(float(fd))), key
        if not (shading == "flat" and key == "normals"):  # flat: they only orient the face
            assert abs(float(fd)) > 1e-6, key  # the test can fail: each input matters


# --------------------------------------------------------------------------------------------
# files
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb"])
def test_mesh_files_round_trip(tmp_path, x64, suffix):
    v, f, n, colors = two_triangles()
    q = np.round(colors * 255) / 255
    mesh = dl.Mesh(v, f, normals=unit(n), colors=q)
    path = tmp_path / f"quad{suffix}"
    dl.io.write_mesh(path, mesh)
    back = dl.io.read_mesh(path)
    np.testing.assert_allclose(np.asarray(back.vertices), v, atol=1e-6)  # float32 in files
    np.testing.assert_array_equal(back.faces, f)
    np.testing.assert_allclose(np.asarray(back.normals), unit(n), atol=1e-6)
    np.testing.assert_allclose(np.asarray(back.colors), q, atol=1e-6)
    with pytest.raises(FileExistsError):
        dl.io.write_mesh(path, mesh)


@pytest.mark.parametrize("suffix", [".obj", ".glb"])
def test_textured_mesh_round_trip_shades_with_the_texture(tmp_path, x64, suffix):
    v, f, n, _ = two_triangles()
    uv = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    texels = dl.io.srgb_decode(np.random.default_rng(2).integers(0, 256, (4, 6, 3)) / 255)
    mesh = dl.Mesh(v, f, normals=unit(n), uv=uv)
    path = tmp_path / f"quad{suffix}"
    dl.io.write_mesh(path, mesh, texture=dl.Texture(texels))
    back, texture = dl.io.read_mesh(path, with_texture=True)
    np.testing.assert_allclose(np.asarray(back.uv), uv, atol=1e-6)
    np.testing.assert_allclose(np.asarray(texture.texels), texels, atol=1e-9)
    cam = camera()
    frags = dl.rasterize(back, cam)
    ref = ref_scene()
    scene = eqx_set_kd(to_dl_scene(dict(ref, material=dict(ref["material"], kd=0.5))), texture)
    flat = eqx_set_kd(scene, 0.5)
    img, plain = (np.asarray(dl.shade_mesh(s, back, frags, cam)) for s in (scene, flat))
    m = np.asarray(frags.mask)
    # The texture shows: neighbouring texels differ, so the image differs from a plain kd.
    assert np.abs(img - plain)[m].max() > 0.05


def test_stl_is_read_with_merged_vertices(tmp_path, x64):
    ico = trimesh.creation.icosphere(subdivisions=1)
    path = tmp_path / "ico.stl"
    path.write_bytes(ico.export(file_type="stl"))
    mesh = dl.io.read_mesh(path)
    assert mesh.vertex_count == len(ico.vertices) and mesh.face_count == len(ico.faces)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(mesh.normals), axis=-1), 1, atol=1e-6)


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------


def test_bad_meshes_and_cameras_raise_naming_the_argument(tmp_path):
    v, f, _, _ = two_triangles()
    with pytest.raises(ValueError, match=r"Mesh\.faces.*out of range"):
        dl.Mesh(v, [[0, 1, 4]])
    with pytest.raises(ValueError, match=r"Mesh\.faces.*\(F, 3\)"):
        dl.Mesh(v, [[0, 1, 2, 3]])
    with pytest.raises(ValueError, match=r"Mesh\.vertices.*empty"):
        dl.Mesh(np.zeros((0, 3)), np.zeros((0, 3), int))
    with pytest.raises(ValueError, match=r"Mesh\.faces.*empty"):
        dl.Mesh(v, np.zeros((0, 3), int))
    with pytest.raises(ValueError, match=r"Mesh\.vertices.*NaN"):
        dl.Mesh(np.where(np.arange(12).reshape(4, 3) == 5, np.nan, v), f)
    with pytest.raises(ValueError, match=r"Mesh\.colors"):
        dl.Mesh(v, f, colors=np.zeros((3, 3)))
    assert dl.Mesh(np.vstack([v, v[:1]]), np.vstack([f, [[0, 4, 1]]])).degenerate_count == 1
    view = dl.look_at((0, 0, 0.0), (0, 0, -1.0))
    with pytest.raises(ValueError, match=r"fov_y"):
        dl.PerspectiveCamera(view, width=W, height=H, fov_y=0.0)
    with pytest.raises(ValueError, match=r"PerspectiveCamera\.K"):
        dl.PerspectiveCamera.from_intrinsics(view, np.diag([0.0, 10.0, 1.0]), W, H)
    with pytest.raises(ValueError, match=r"from_blender\.lens"):
        dl.PerspectiveCamera.from_blender(view, lens=0.0, width=W, height=H)
    with pytest.raises(ValueError, match=r"width"):
        dl.PerspectiveCamera(view, width=0, height=H, fov_y=FOV)
    mesh = dl.Mesh(v, f)
    cam = dl.PerspectiveCamera(view, width=W, height=H, fov_y=FOV)
    frags = dl.rasterize(mesh, cam)
    scene = dl.scenes.demo_scene()
    with pytest.raises(ValueError, match=r"shade_mesh\.shading.*Scene\.specular"):
        dl.shade_mesh(scene, mesh, frags, cam, shading="blinn")
    with pytest.raises(ValueError, match=r"fragments"):
        dl.shade_mesh(scene, mesh, frags, dl.PerspectiveCamera(view, W, H + 1, fov_y=FOV))
    with pytest.raises(ValueError, match=r"Material\.kd.*neither"):
        dl.shade_mesh(eqx_set_kd(scene, None), mesh, frags, cam)
    with pytest.raises(ValueError, match=r"Material\.kd.*no uv"):
        dl.shade_mesh(eqx_set_kd(scene, dl.Texture(np.ones((2, 2, 3)))), mesh, frags, cam)
    with pytest.raises(TypeError, match=r"dl\.Texture.*shade_mesh"):
        dl.shade(eqx_set_kd(scene, dl.Texture(np.ones((2, 2, 3)))), dl.scenes.sphere_on_plane(4, 4))


def test_shade_mesh_checks_concrete_values_on_the_host_so_its_program_has_no_callback():
    """Concrete scenes and visibilities are checked before the program (errors naming the
    field), which then has no host callback, the kind JAX's persistent compilation cache
    refuses; traced ones keep the in-program check."""
    from difflight import _shade_mesh

    mesh, cam = icosphere(1), camera()
    frags, scene = dl.rasterize(mesh, cam), dl.scenes.demo_scene()

    def jaxpr(validate):
        return str(jax.make_jaxpr(lambda s, m: _shade_mesh._shade_mesh_impl(
            s, m, frags, cam, "phong", "mask", None, validate))(scene, mesh))

    assert "callback" not in jaxpr(False) and "callback" in jaxpr(True)
    bad = eqx.tree_at(lambda s: s.lights[0].diffuse, scene, -scene.lights[0].diffuse)
    with pytest.raises(ValueError, match=r"diffuse"):
        dl.shade_mesh(bad, mesh, frags, cam, nonfinite="mask")
    vis = [np.ones((light.count,) + frags.shape) for light in scene.lights]
    vis[1][0, 2, 3] = np.nan
    with pytest.raises(ValueError, match=r"visibility\[1\].*NaN"):
        dl.shade_mesh(scene, mesh, frags, cam, visibility=tuple(vis))
    vis[1][0, 2, 3] = 1.5
    with pytest.raises(ValueError, match=r"visibility\[1\].*1\.5"):
        dl.shade_mesh(scene, mesh, frags, cam, visibility=tuple(vis))


def test_bad_mesh_files_raise_naming_the_file(tmp_path):
    garbage = tmp_path / "garbage.glb"
    garbage.write_bytes(b"this is not a mesh")
    with pytest.raises(dl.io.MeshFileError, match="garbage.glb"):
        dl.io.read_mesh(garbage)
    text = tmp_path / "notes.obj"
    text.write_text("hello, world\n")
    with pytest.raises(dl.io.MeshFileError, match="notes.obj.*no triangles"):
        dl.io.read_mesh(text)
    lines = tmp_path / "line.obj"
    lines.write_text("v 0 0 0\nv 1 0 0\nl 1 2\n")
    with pytest.raises(dl.io.MeshFileError, match="line.obj.*no triangles"):
        dl.io.read_mesh(lines)
    with pytest.raises(dl.io.MeshFileError, match=r"\.xyz"):
        dl.io.read_mesh(tmp_path / "points.xyz")
    with pytest.raises(FileNotFoundError):
        dl.io.read_mesh(tmp_path / "missing.obj")


# --------------------------------------------------------------------------------------------
# fitting on meshes
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("shading", dl.SHADING_MODELS)
def test_fit_on_a_mesh_recovers_material_and_light(x64, shading):
    import fitting

    mesh = icosphere(2)
    cam = camera(eye=(0.3, 0.5, 0.0), target=(0.0, 0.0, -4.0), h=20, w=24)
    frags = dl.rasterize(mesh, cam)

    def scene(kd, ks, shininess, position):
        light = dl.PointLight(position=position, ambient=0.05, diffuse=(0.9, 0.85, 0.8),
                              specular=1.0, attenuation=(1.0, 0.02, 0.01))
        return dl.Scene([light], dl.Material(ka=0.2, kd=kd, ks=ks, shininess=shininess),
                        global_ambient=0.05)

    true = scene(jnp.array([0.7, 0.4, 0.3]), jnp.array([0.5, 0.5, 0.5]), jnp.array(18.0),
                 jnp.array([1.5, 1.8, -1.5]))
    target = dl.shade_mesh(true, mesh, frags, cam, shading=shading)
    obs = fitting.MeshObservation(mesh, frags, cam, target, shading=shading)
    start = scene(jnp.array([0.5, 0.5, 0.5]), jnp.array([0.3, 0.3, 0.3]), jnp.array(10.0),
                  jnp.array([1.0, 1.2, -1.0]))
    np.testing.assert_allclose(np.asarray(obs.render(start)),  # the observation's own model
                               np.asarray(dl.shade_mesh(start, mesh, frags, cam, shading=shading)),
                               rtol=1e-12, atol=1e-14)
    result = fitting.fit(start, obs, free=lambda s: (s.material.kd, s.material.ks,
                                                     s.material.shininess, s.lights[0].position))
    got = result.scene
    for a, b in ((got.material.kd, true.material.kd), (got.material.ks, true.material.ks),
                 (got.material.shininess, true.material.shininess),
                 (got.lights[0].position, true.lights[0].position)):
        np.testing.assert_allclose(np.asarray(a).ravel(), np.asarray(b).ravel(), atol=1e-5)
