"""fit_mesh_maps: per-vertex and per-texel material fields on meshes, with the sparse Jacobian.

Independent references: the targets come from ``dl.shade_mesh`` (not from the solver's own
model); the sparse Jacobian is checked against ``jax.jvp`` / ``jax.vjp`` of ``shade_mesh`` and
against central finite differences; which vertices and texels are observed is recomputed here
from the fragments (faces hit) and Texture.sample's own responses.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

import difflight as dl
import fitting

FOV = np.deg2rad(40.0)


def icosphere(subdivisions, center=(0.0, 0.0, -4.0)):
    ico = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    return dl.Mesh(np.asarray(ico.vertices) + center, np.asarray(ico.faces))


def camera(h, w, eye=(0.3, 0.5, 0.0), target=(0.0, 0.0, -4.0)):
    return dl.PerspectiveCamera(dl.look_at(eye, target), width=w, height=h, fov_y=FOV)


def grid(n=9, uv_extent=1.0):
    """A tilted n x n vertex plane in front of the camera, uv in [0, uv_extent]^2."""
    s = np.linspace(-1.0, 1.0, n)
    x, y = np.meshgrid(s, s)
    v = np.stack([x.ravel(), y.ravel(), -3.5 - 0.3 * x.ravel()], -1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), \
        idx[1:, :-1].ravel()
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])
    uv = (np.stack([x.ravel(), y.ravel()], -1) + 1) / 2 * uv_extent
    return dl.Mesh(v, faces, normals=np.tile([0.15, 0.0, 1.0], (n * n, 1)), uv=uv)


def scene(kd, ks=0.4, shininess=16.0, position=(1.5, 1.8, -1.5), **lights):
    light = dl.PointLight(position=jnp.asarray(position, float), ambient=0.05,
                          diffuse=(0.9, 0.85, 0.8), specular=1.0,
                          attenuation=(1.0, 0.02, 0.01))
    return dl.Scene([light], dl.Material(ka=0.2, kd=kd, ks=ks, shininess=shininess),
                    global_ambient=0.05)


def front_view(mesh, width, height):
    """A camera at the origin looking down -z at ``grid``'s plane (45 degrees), and the
    mesh's fragments through it."""
    cam = dl.PerspectiveCamera(dl.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -3.5)), width=width,
                               height=height, fov_y=np.deg2rad(45.0))
    return cam, dl.rasterize(mesh, cam)


def faces_seen(mesh, frags):
    """Vertices of the faces some pixel hits (the structural 'observed' set)."""
    hit = np.asarray(frags.face)[np.asarray(frags.mask)]
    seen = np.zeros(mesh.vertex_count, bool)
    seen[mesh.faces[hit].ravel()] = True
    return seen


# --------------------------------------------------------------------------------------------
# recovery
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("linear_solver", ["direct", "cg"])
@pytest.mark.parametrize("shading", ["phong", "gouraud"])
def test_recovers_per_vertex_kd_on_an_icosphere(x64, shading, linear_solver):
    mesh = icosphere(3)  # 642 vertices
    cam = camera(72, 88)
    frags = dl.rasterize(mesh, cam)
    rng = np.random.default_rng(1)
    kd_true = rng.uniform(0.15, 0.85, (mesh.vertex_count, 3))
    target = dl.shade_mesh(scene(jnp.asarray(kd_true)), mesh, frags, cam, shading=shading)
    obs = fitting.MeshObservation(mesh, frags, cam, target, shading=shading)
    kd0 = np.full((mesh.vertex_count, 3), 0.5)
    result = fitting.fit_mesh_maps(scene(jnp.asarray(kd0)), mesh, obs,
                                   free=lambda s: s.material.kd, linear_solver=linear_solver)
    assert result.converged
    got = np.asarray(result.params[0])
    seen = faces_seen(mesh, frags)
    np.testing.assert_array_equal(np.asarray(result.observed["kd"]), seen)
    held = np.asarray(result.held["kd"])
    assert np.all(held[~seen])  # vertices no pixel reads are held ...
    np.testing.assert_array_equal(got[held], kd0[held])  # ... at their initial values exactly
    # Held although observed: only where kd has no effect on the image (no light reaches the
    # pixels that read it): shade_mesh's derivative along all those vertices' kd is 0.
    assert np.count_nonzero(~held) > 0.6 * seen.sum()
    tangent = jnp.asarray(np.where((held & seen)[:, None], 1.0, 0.0) * np.ones((1, 3)))
    _, d_image = jax.jvp(lambda k: dl.shade_mesh(scene(k), mesh, frags, cam, shading=shading),
                         (jnp.asarray(kd_true),), (tangent,))
    assert np.abs(np.asarray(d_image)).max() == 0
    # Of the fitted vertices, the determined ones (outside J's null space) are recovered; a
    # few seen at the rim by a single pixel beside better-seen ones are not determined.
    det = np.asarray(result.determined["kd"])
    assert not np.any(det & held) and np.count_nonzero(det) >= 0.95 * np.count_nonzero(~held)
    np.testing.assert_allclose(got[det], kd_true[det], atol=1e-5)
    assert "unobserved" in result.report() and "determined" in result.report()
    # The fitted scene reproduces the target through shade_mesh itself.
    np.testing.assert_allclose(np.asarray(dl.shade_mesh(result.scene, mesh, frags, cam,
                                                        shading=shading)),
                               np.asarray(target), atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("shading", ["phong", "gouraud"])
def test_recovers_texture_kd_and_holds_unseen_texels(x64, shading):
    # uv covers only [0, 0.75]^2 of a 6 x 6 texture: the last row/column of texels (upper
    # and right edges) is read by no pixel (clamp: no wrap-around).
    mesh = grid(n=13 if shading == "gouraud" else 7, uv_extent=0.75)
    cam, frags = front_view(mesh, 64, 64)
    rng = np.random.default_rng(2)
    texels = rng.uniform(0.1, 0.9, (6, 6, 3))
    truth = scene(dl.Texture(texels, wrap="clamp"), position=(0.5, 0.8, -1.0))
    target = dl.shade_mesh(truth, mesh, frags, cam, shading=shading)
    obs = fitting.MeshObservation(mesh, frags, cam, target, shading=shading)
    start = np.full((6, 6, 3), 0.5)
    result = fitting.fit_mesh_maps(scene(dl.Texture(start, wrap="clamp"),
                                         position=(0.5, 0.8, -1.0)),
                                   mesh, obs, free=lambda s: s.material.kd)
    got = np.asarray(result.scene.material.kd.texels)
    assert result.scene.material.kd.wrap == "clamp"
    # Which texels any sample reads: perturb one texel and see whether the image changes.
    seen = np.zeros((6, 6), bool)
    base = np.asarray(dl.shade_mesh(truth, mesh, frags, cam, shading=shading))
    for i in range(6):
        for j in range(6):
            bumped = texels.copy()
            bumped[i, j] += 0.1
            img = dl.shade_mesh(scene(dl.Texture(bumped, wrap="clamp"),
                                      position=(0.5, 0.8, -1.0)), mesh, frags, cam,
                                shading=shading)
            seen[i, j] = np.abs(np.asarray(img) - base).max() > 0
    np.testing.assert_array_equal(np.asarray(result.observed["kd"]), seen)
    assert not seen[0].any() and not seen[:, -1].any() and seen[1:, :-1].all()
    np.testing.assert_array_equal(got[~seen], start[~seen])
    np.testing.assert_allclose(got[seen], texels[seen], atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize("shading", ["phong", "gouraud"])
def test_recovers_per_vertex_kd_ks_and_shininess_from_five_lights(x64, shading):
    """Photometric-stereo style: one observation per light (``MeshObservation.lights``), the
    5 lights over different parts of a plane so every vertex has a highlight somewhere."""
    mesh = grid(n=7)
    cam, frags = front_view(mesh, 64, 64)
    V = mesh.vertex_count
    rng = np.random.default_rng(5)
    kd, ks = rng.uniform(0.2, 0.8, (V, 3)), rng.uniform(0.2, 0.6, (V, 1))
    shininess = rng.uniform(3.0, 6.0, (V, 1))
    spots = [(-0.6, -0.6), (0.6, -0.6), (-0.6, 0.6), (0.6, 0.6), (0.0, 0.0)]

    def make(kd, ks, shininess):
        lights = [dl.PointLight(position=jnp.array([[x, y, -2.0]]), ambient=0.0, diffuse=0.8,
                                specular=1.0) for x, y in spots]
        return dl.Scene(lights, dl.Material(ka=0.1, kd=jnp.asarray(kd), ks=jnp.asarray(ks),
                                            shininess=jnp.asarray(shininess)),
                        global_ambient=0.05)

    truth = make(kd, ks, shininess)
    obs = []
    for i in range(len(spots)):
        alone = dl.Scene([truth.lights[i]], truth.material, global_ambient=0.05)
        obs.append(fitting.MeshObservation(
            mesh, frags, cam, dl.shade_mesh(alone, mesh, frags, cam, shading=shading),
            shading=shading, lights=(i,)))
    start = make(np.full((V, 3), 0.5), np.full((V, 1), 0.3), np.full((V, 1), 4.5))
    result = fitting.fit_mesh_maps(start, mesh, obs, free=lambda s: (
        s.material.kd, s.material.ks, s.material.shininess))
    for name in ("kd", "ks", "shininess"):
        assert np.all(np.asarray(result.determined[name]))
    for got, want in zip(result.params, (kd, ks, shininess), strict=True):
        np.testing.assert_allclose(np.asarray(got), want, atol=1e-5)


@pytest.mark.slow
def test_per_vertex_kd_jointly_with_globals(x64):
    """Per-vertex kd with a scalar ks, the shininess and the light position free (globals:
    dense columns beside the sparse ones), from two views of the sphere."""
    mesh = icosphere(2)
    frags_cams = []
    for eye in ((0.3, 0.5, 0.0), (-1.5, 0.2, -1.0)):
        cam = camera(56, 64, eye=eye)
        frags_cams.append((dl.rasterize(mesh, cam), cam))
    rng = np.random.default_rng(3)
    kd_true = rng.uniform(0.2, 0.8, (mesh.vertex_count, 3))
    truth = scene(jnp.asarray(kd_true), ks=jnp.asarray(0.5), shininess=jnp.asarray(20.0),
                  position=(1.2, 1.6, -1.8))
    obs = [fitting.MeshObservation(mesh, f, c, dl.shade_mesh(truth, mesh, f, c), shading="phong")
           for f, c in frags_cams]
    start = scene(jnp.full((mesh.vertex_count, 3), 0.5), ks=jnp.asarray(0.3),
                  shininess=jnp.asarray(14.0), position=(1.0, 1.3, -1.5))
    result = fitting.fit_mesh_maps(
        start, mesh, obs, free=lambda s: (s.material.kd, s.material.ks, s.material.shininess,
                                          s.lights[0].position))
    kd, ks, shininess, position = (np.asarray(p) for p in result.params)
    held = np.asarray(result.held["kd"])
    np.testing.assert_allclose(kd[~held], kd_true[~held], atol=1e-5)
    np.testing.assert_allclose([ks, shininess], [0.5, 20.0], atol=1e-5)
    np.testing.assert_allclose(position.ravel(), [1.2, 1.6, -1.8], atol=1e-5)


# --------------------------------------------------------------------------------------------
# the Jacobian the solver uses
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("shading", dl.SHADING_MODELS)
def test_sparse_jacobian_matches_autodiff_and_finite_differences(x64, shading):
    """J x and J^T y of the solver's sparse J (per-vertex kd, ks and shininess, texture ka... a
    texture emissive, and a light position) against jax.jvp / jax.vjp of shade_mesh and
    central differences."""
    mesh = grid(n=5)
    cam, frags = front_view(mesh, 20, 18)
    V = mesh.vertex_count
    rng = np.random.default_rng(4)
    kd = rng.uniform(0.2, 0.8, (V, 3))
    ks = rng.uniform(0.2, 0.6, (V, 1))
    sh = rng.uniform(8.0, 30.0, (V, 1))
    em = rng.uniform(0.0, 0.1, (3, 4, 3))
    pos = np.array([[0.6, 0.9, -1.0]])

    def make(kd, ks, sh, em, pos):
        light = dl.PointLight(position=pos, ambient=0.05, diffuse=(0.9, 0.85, 0.8),
                              specular=1.0)
        return dl.Scene([light], dl.Material(ka=0.2, kd=kd, ks=ks, shininess=sh,
                                             emissive=dl.Texture(em)), global_ambient=0.05)

    weight = rng.uniform(0.5, 2.0, (18, 20))
    mask = np.asarray(frags.mask).copy()
    mask[3, :] = False
    target = rng.uniform(0, 1, (18, 20, 3))
    obs = fitting.MeshObservation(mesh, frags, cam, target, shading=shading, mask=mask,
                                  weight=weight)
    free = lambda s: (s.material.kd, s.material.ks, s.material.shininess,  # noqa: E731
                      s.material.emissive, s.lights[0].position)
    r, jac = fitting.mesh_maps_jacobian(make(kd, ks, sh, em, pos), mesh, obs, free=free)
    sizes = [kd.size, ks.size, sh.size, em.size, pos.size]
    assert jac.shape == (3 * mask.sum(), sum(sizes))

    def residual(x):
        parts = np.split(np.arange(sum(sizes)), np.cumsum(sizes)[:-1])
        kd_, ks_, sh_, em_, pos_ = (x[p].reshape(a.shape) for p, a in
                                    zip(parts, (kd, ks, sh, em, pos), strict=True))
        image = dl.shade_mesh(make(kd_, ks_, sh_, em_, pos_), mesh, frags, cam, shading=shading)
        return (jnp.sqrt(weight)[..., None] * (image - target))[mask].ravel()

    x0 = jnp.concatenate([jnp.ravel(a) for a in (kd, ks, sh, em, pos)])
    np.testing.assert_allclose(np.asarray(r), np.asarray(residual(x0)), atol=1e-12)
    dx = jnp.asarray(rng.normal(size=x0.shape))
    _, jvp = jax.jvp(residual, (x0,), (dx,))
    np.testing.assert_allclose(jac @ np.asarray(dx), np.asarray(jvp), rtol=1e-9, atol=1e-12)
    h = 1e-6
    fd = (residual(x0 + h * dx) - residual(x0 - h * dx)) / (2 * h)
    np.testing.assert_allclose(jac @ np.asarray(dx), np.asarray(fd), rtol=1e-6, atol=1e-7)
    y = jnp.asarray(rng.normal(size=r.shape))
    (vjp,) = jax.vjp(residual, x0)[1](y)
    np.testing.assert_allclose(jac.T @ np.asarray(y), np.asarray(vjp), rtol=1e-9, atol=1e-12)
    # Structure: a pixel's row reads n_o samples (1, or Gouraud's 3 vertices), each sample
    # t_f taps of field f (phong: 3 corners; gouraud: the vertex; flat: the face's 3 corners;
    # the texture: 4 texels), for a 3-channel field only its channel of the pixel's colour
    # (kd, the emissive texture), a 1-channel field all three (ks, shininess); plus the 3
    # position columns.
    n_o, t = {"phong": (1, 3), "gouraud": (3, 1), "flat": (1, 3)}[shading]
    per_row = np.diff(jac.indptr)
    assert per_row.max() <= n_o * (t * (1 + 1 + 1) + 4) + 3


# --------------------------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------------------------


def _small():
    mesh = icosphere(1)
    cam = camera(16, 20)
    frags = dl.rasterize(mesh, cam)
    kd = jnp.full((mesh.vertex_count, 3), 0.5)
    obs = fitting.MeshObservation(mesh, frags, cam, np.zeros((16, 20, 3)), shading="gouraud")
    return mesh, cam, frags, kd, obs


def test_bad_input_names_the_argument():
    mesh, cam, frags, kd, obs = _small()
    V = mesh.vertex_count
    fit = fitting.fit_mesh_maps
    with pytest.raises(ValueError, match=r"Material.kd has shape \(41, 3\).*per-vertex \(42, c\)"):
        fit(scene(jnp.full((V - 1, 3), 0.5)), mesh, obs, free=lambda s: s.material.kd)
    with pytest.raises(ValueError, match="free: selects no per-vertex"):
        fit(scene(jnp.full((3,), 0.5)), mesh, obs, free=lambda s: s.material.kd)
    with pytest.raises(ValueError, match="Material.kd is a dl.Texture, but the mesh has no uv"):
        fit(scene(dl.Texture(np.full((4, 4, 3), 0.5))), mesh, obs, free=lambda s: s.material.kd)
    other = icosphere(2)
    with pytest.raises(ValueError, match=r"observations\[0\]: its gouraud samples have shape"):
        fit(scene(jnp.full((other.vertex_count, 3), 0.5)), other, obs,
            free=lambda s: s.material.kd)
    with pytest.raises(TypeError, match=r"observations: expected a fitting.MeshObservation"):
        fit(scene(kd), mesh, [], free=lambda s: s.material.kd)
    with pytest.raises(TypeError, match=r"observations\[0\]: expected a fitting.MeshObservation"):
        fit(scene(kd), mesh, [fitting.Observation(obs.gbuffer, np.zeros((mesh.vertex_count, 3)))],
            free=lambda s: s.material.kd)
    with pytest.raises(TypeError, match="fit_mesh_maps.mesh: expected a difflight.Mesh"):
        fit(scene(kd), obs, obs, free=lambda s: s.material.kd)
    with pytest.raises(ValueError, match="linear_solver: expected one of"):
        fit(scene(kd), mesh, obs, free=lambda s: s.material.kd, linear_solver="qr")
    with pytest.raises(TypeError, match="free: expected array fields"):
        fit(scene(kd), mesh, obs, free=lambda s: "kd")


@pytest.mark.parametrize("shading", ["phong", "gouraud"])
def test_float32_recovers_per_vertex_kd_to_float32_accuracy(x32, shading):
    """The library default precision: the solve runs in float32 (its tolerances follow the
    dtype) and recovers the determined vertices to float32's accuracy on the image."""
    mesh = icosphere(2)  # 162 vertices
    assert mesh.vertices.dtype == jnp.float32
    cam = camera(56, 64)
    frags = dl.rasterize(mesh, cam)
    rng = np.random.default_rng(5)
    kd_true = rng.uniform(0.15, 0.85, (mesh.vertex_count, 3)).astype(np.float32)
    target = dl.shade_mesh(scene(jnp.asarray(kd_true)), mesh, frags, cam, shading=shading)
    obs = fitting.MeshObservation(mesh, frags, cam, target, shading=shading)
    result = fitting.fit_mesh_maps(scene(jnp.full((mesh.vertex_count, 3), 0.5, jnp.float32)),
                                   mesh, obs, free=lambda s: s.material.kd)
    assert result.converged
    got = np.asarray(result.params[0])
    assert got.dtype == np.float32
    det = np.asarray(result.determined["kd"])
    held = np.asarray(result.held["kd"])
    np.testing.assert_array_equal(det, ~held)  # every vertex it moved is determined ...
    assert det.sum() > 0.6 * faces_seen(mesh, frags).sum()  # ... most of the seen ones
    # measured 5e-5 (phong) and 4e-5 (gouraud): float32 image rounding (6e-8) times the
    # conditioning of per-vertex kd seen through a few pixels each
    np.testing.assert_allclose(got[det], kd_true[det], atol=2e-4)
    image = dl.shade_mesh(result.scene, mesh, frags, cam, shading=shading)
    np.testing.assert_allclose(np.asarray(image), np.asarray(target), atol=2e-5)
