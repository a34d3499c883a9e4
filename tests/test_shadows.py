"""Visibility in the equation (issue 19): ``dl.shade(scene, gbuffer, visibility=...)``.

``I_local = K_e + I_ga K_a + sum_i Att_i [I_a,i K_a + V_i Spot_i (I_d,i K_d max(N.L, 0) +
I_s,i K_s spec_i)]``: checked against the independent float64 reference (tests/reference.py),
against today's image (V = 1) and the image without a light's direct term (V = 0), for
gradients with V fixed (finite differences, forward against reverse mode, whole image against
small tiles), for bad input, and in the jaxpr (no visibility, nothing traced).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from conftest import enable_x64, scope_names, to_dl
from jax.flatten_util import ravel_pytree

import difflight as dl
from difflight import _passes

SHAPE = (6, 7)


def _case(seed=3, **kw):
    kw = {"point": (2,), "directional": (1,), "spot": (2,), **kw}
    return ref.random_case(seed, SHAPE, **kw)


def _random_visibility(rng, scene, soft=True):
    """One (N_i, *SHAPE) array per light module, and the same as one list per single light."""
    per_module = []
    for light in scene["lights"]:
        n = ref.light_count(light)
        v = rng.uniform(size=(n,) + SHAPE) if soft else (rng.uniform(size=(n,) + SHAPE) > 0.4)
        per_module.append(v.astype(np.float64))
    singles = [v for module in per_module for v in module]
    return per_module, singles


def _same_to_rounding(a, b):
    """Equal to the rounding of the computation itself. Not bit for bit: with visibility the
    program has one more factor per light, and XLA compiles it differently (fusion, fused
    multiply-adds, the vectorised exp/log of the powers): measured up to 9 float64 ulps on the
    spot lights' values, as far from today's image as today's image is from the float64
    reference (tests/test_shadows.py's case 4: 4.0e-15 against 7.5e-15). Under XLA's legacy
    loop emitters the two are equal bit for bit (the test after the next)."""
    a, b = np.asarray(a), np.asarray(b)
    eps = np.finfo(a.dtype).eps
    np.testing.assert_allclose(a, b, rtol=64 * eps, atol=64 * eps)


@pytest.mark.parametrize("specular", ["blinn", "phong"])
def test_soft_visibility_matches_float64_reference(specular):
    with enable_x64(True):
        scene, gbuffer = _case(specular=specular)
        per_module, singles = _random_visibility(np.random.default_rng(0), scene)
        s, g = to_dl(scene, gbuffer)
        out = dl.shade(s, g, visibility=tuple(jnp.asarray(v) for v in per_module))
        expected = ref.shade_reference(scene, gbuffer, visibility=singles)
        np.testing.assert_allclose(out, expected, rtol=1e-12, atol=1e-13)
        # and the factor matters: without it the image is another one
        assert np.max(np.abs(np.asarray(dl.shade(s, g)) - expected)) > 1e-3


def test_visibility_one_is_todays_image_and_zero_removes_the_direct_term():
    for x64 in (False, True):
        with enable_x64(x64):
            scene, gbuffer = _case(4)
            s, g = to_dl(scene, gbuffer)
            dtype = g.normal.dtype
            today = np.asarray(dl.shade(s, g))
            ones = tuple(jnp.ones((light.count,) + SHAPE, dtype) for light in s.lights)
            _same_to_rounding(dl.shade(s, g, visibility=ones), today)
            # V = 0 for every light of module 2 (a spot module): the scene without those
            # lights' diffuse and specular intensities (their ambient term stays).
            zero = list(ones)
            zero[2] = jnp.zeros_like(ones[2])
            spot = s.lights[2]
            dark = eqx.tree_at(lambda lt: (lt.diffuse, lt.specular), spot,
                               (jnp.zeros_like(spot.diffuse), jnp.zeros_like(spot.specular)))
            without = eqx.tree_at(lambda sc: sc.lights, s,
                                  tuple(dark if i == 2 else lt for i, lt in enumerate(s.lights)))
            _same_to_rounding(dl.shade(s, g, visibility=tuple(zero)), dl.shade(without, g))
            # and the module's light did light the image: V = 0 changed it
            assert np.max(np.abs(np.asarray(dl.shade(s, g, visibility=tuple(zero))) - today)) > 1e-3


_BITWISE_SCRIPT = """
import sys
sys.path.insert(0, sys.argv[1])
import numpy as np, jax.numpy as jnp
import reference as ref
from conftest import enable_x64, to_dl
import difflight as dl
bad = []
for shape in [(6, 7), (32, 32), (33, 31)]:
    for x64 in (False, True):
        with enable_x64(x64):
            for kw in (dict(point=(), directional=(), spot=(2,)),
                       dict(point=(2,), directional=(1,), spot=()),
                       dict(point=(2,), directional=(1,), spot=(2,))):
                for seed in range(2):
                    scene, gbuffer = ref.random_case(seed, shape, **kw)
                    s, g = to_dl(scene, gbuffer)
                    today = np.asarray(dl.shade(s, g))
                    for dtype in (bool, g.normal.dtype):
                        ones = tuple(jnp.ones((lt.count,) + shape, dtype) for lt in s.lights)
                        got = np.asarray(dl.shade(s, g, visibility=ones))
                        bad.append(int(np.sum(got != today)))
print("CASES", len(bad), "DIFFERING", sum(bad))
"""


@pytest.mark.slow
def test_visibility_one_is_todays_image_bit_for_bit_with_xlas_legacy_emitters():
    """V = 1 multiplies (or, for a bool V, selects) exactly: the images differ from today's
    only where XLA compiles the program with the extra input differently. Under XLA CPU's
    legacy loop emitters (``--xla_cpu_use_fusion_emitters=false``) both programs round alike
    and the images are equal bit for bit, float32 and float64, bool and float V, point,
    directional and spot lights (with the default emitters 1,746 of the 150,408 values, about
    1 %, differ in their last bits)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {**os.environ, "XLA_FLAGS": (os.environ.get("XLA_FLAGS", "")
                                       + " --xla_cpu_use_fusion_emitters=false").strip()}
    run = subprocess.run([sys.executable, "-c", _BITWISE_SCRIPT, str(Path(__file__).parent)],
                         env=env, capture_output=True, text=True, timeout=600)
    if "Unknown flag" in run.stderr and "use_fusion_emitters" in run.stderr:
        pytest.skip("this XLA has no --xla_cpu_use_fusion_emitters flag")
    assert run.returncode == 0, run.stderr[-2000:]
    line = [x for x in run.stdout.splitlines() if x.startswith("CASES")][-1]
    cases, differing = int(line.split()[1]), int(line.split()[3])
    assert cases == 72 and differing == 0, line


def test_a_module_can_opt_out():
    with enable_x64(True):
        scene, gbuffer = _case(5)
        s, g = to_dl(scene, gbuffer)
        per_module, singles = _random_visibility(np.random.default_rng(1), scene)
        per_module[0] = None  # module 0: no visibility factor (V = 1)
        n0 = ref.light_count(scene["lights"][0])
        singles = [np.ones(SHAPE)] * n0 + singles[n0:]
        out = dl.shade(s, g, visibility=tuple(None if v is None else jnp.asarray(v)
                                              for v in per_module))
        np.testing.assert_allclose(out, ref.shade_reference(scene, gbuffer, visibility=singles),
                                   rtol=1e-12, atol=1e-13)


def _loss_and_inputs(seed, small_tiles=False):
    scene, gbuffer = _case(seed, fog=True)
    s, g = to_dl(scene, gbuffer)
    per_module, _ = _random_visibility(np.random.default_rng(seed), scene)
    vis = tuple(jnp.asarray(v) for v in per_module)
    params, static = eqx.partition((s, g.normal, g.position), eqx.is_inexact_array)
    weight = jnp.asarray(np.random.default_rng(seed + 1).uniform(size=SHAPE + (3,)))

    def loss(p):
        sc, normal, position = eqx.combine(p, static)
        gb = dl.GBuffer(normal, position, albedo=g.albedo, mask=g.mask)
        return jnp.sum(weight * dl.shade(sc, gb, visibility=vis))

    return loss, params


@pytest.mark.slow
def test_gradients_with_visibility_fixed_match_finite_differences():
    with enable_x64(True):
        loss, params = _loss_and_inputs(7)
        flat, unravel = ravel_pytree(params)
        grad = jax.grad(lambda f: loss(unravel(f)))(flat)
        fwd = jax.jacfwd(lambda f: loss(unravel(f)))(flat)
        np.testing.assert_allclose(fwd, grad, rtol=1e-10, atol=1e-12)
        rng = np.random.default_rng(0)
        for _ in range(4):
            d = jnp.asarray(rng.normal(size=flat.shape))
            h = 1e-6
            fd = (loss(unravel(flat + h * d)) - loss(unravel(flat - h * d))) / (2 * h)
            np.testing.assert_allclose(float(grad @ d), float(fd), rtol=1e-6, atol=1e-8)


@pytest.mark.slow
def test_tiled_reverse_mode_carries_visibility(monkeypatch):
    """Tiles of 8 samples (the image has 42): the visibility planes are cut into tiles like the
    G-buffer; the gradient is that of the whole image in one tile."""
    with enable_x64(True):
        loss, params = _loss_and_inputs(8)
        whole = jax.grad(loss)(params)
        monkeypatch.setattr(_passes, "TILE", 8 * 16)  # tile_samples floors at TILE / 16
        tiled = jax.grad(loss)(params)
        for a, b in zip(jax.tree.leaves(whole), jax.tree.leaves(tiled), strict=True):
            np.testing.assert_allclose(a, b, rtol=1e-11, atol=1e-13)


def test_gradient_with_respect_to_visibility():
    """V is an input like any other: d I / d V_i is light i's direct term (user-given soft
    visibility can be fitted)."""
    with enable_x64(True):
        scene, gbuffer = _case(9)
        s, g = to_dl(scene, gbuffer)
        per_module, _ = _random_visibility(np.random.default_rng(2), scene)
        vis = tuple(jnp.asarray(v) for v in per_module)
        weight = jnp.asarray(np.random.default_rng(3).uniform(size=SHAPE + (3,)))

        def loss(v):
            return jnp.sum(weight * dl.shade(s, g, visibility=v))

        grads = jax.grad(loss)(vis)
        d = tuple(jnp.asarray(np.random.default_rng(4).normal(size=v.shape)) for v in vis)
        h = 1e-6
        plus = loss(tuple(v + h * e for v, e in zip(vis, d, strict=True)))
        minus = loss(tuple(v - h * e for v, e in zip(vis, d, strict=True)))
        directional = sum(float(jnp.sum(gv * e)) for gv, e in zip(grads, d, strict=True))
        np.testing.assert_allclose(directional, float(plus - minus) / (2 * h), rtol=1e-7)


def test_nothing_is_traced_without_visibility():
    scene, gbuffer = _case(3)
    s, g = to_dl(scene, gbuffer)
    ones = tuple(jnp.ones((light.count,) + SHAPE) for light in s.lights)
    assert "visibility" not in scope_names(jax.make_jaxpr(lambda s, g: dl.shade(s, g))(s, g))
    with_v = scope_names(jax.make_jaxpr(lambda s, g, v: dl.shade(s, g, visibility=v))(s, g, ones))
    assert "visibility" in with_v
    # every module opting out is the same as no visibility
    none = (None,) * len(s.lights)
    assert "visibility" not in scope_names(
        jax.make_jaxpr(lambda s, g: dl.shade(s, g, visibility=none))(s, g))


@pytest.mark.parametrize("bad, message", [
    (lambda v: v[:-1], "visibility: expected 3 entries"),
    (lambda v: (v[0][0],) + v[1:], "visibility[0]: expected shape (2, 6, 7)"),
    (lambda v: v[:2] + (v[2] * 1.5,), "visibility[2]: values must lie in [0, 1]; found 1.5"),
    (lambda v: (v[0] - 1.5,) + v[1:], "visibility[0]: values must lie in [0, 1]; found -0.5"),
    (lambda v: (v[0].at[0, 1, 2].set(jnp.nan),) + v[1:], "visibility[0]: values must lie in "
                                                          "[0, 1]; found NaN"),
    (lambda v: list(v)[:1] + ["x", v[2]], "visibility[1]"),
    (lambda v: v[0], "visibility: expected a tuple"),
])
def test_bad_visibility_is_a_clear_error(bad, message):
    scene, gbuffer = _case(3)
    s, g = to_dl(scene, gbuffer)
    ones = tuple(jnp.ones((light.count,) + SHAPE) for light in s.lights)
    with pytest.raises((ValueError, TypeError)) as err:
        dl.shade(s, g, visibility=bad(ones))
    assert message in str(err.value)


def test_nan_visibility_inside_jit_is_an_error_not_a_nan_image():
    scene, gbuffer = _case(3)
    s, g = to_dl(scene, gbuffer)
    ones = tuple(jnp.ones((light.count,) + SHAPE) for light in s.lights)
    bad = (ones[0].at[0, 0, 0].set(jnp.nan),) + ones[1:]
    g = dl.GBuffer(g.normal, g.position, albedo=g.albedo)  # every sample inside the mask
    with pytest.raises(Exception, match=r"visibility\[0\] has NaN or Inf"):
        jax.block_until_ready(jax.jit(lambda v: dl.shade(s, g, visibility=v))(bad))


# --------------------------------------------------------------------------------------------
# fitting with shadows
# --------------------------------------------------------------------------------------------


def _sphere_on_plane():
    import trimesh

    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.8)
    ball.apply_translation([0.0, 0.0, 0.8])
    n, half = 12, 3.0  # a plane of (2 n^2) triangles at z = 0
    g = np.linspace(-half, half, n + 1)
    x, y = np.meshgrid(g, g, indexing="ij")
    plane_v = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], -1)
    idx = np.arange((n + 1) ** 2).reshape(n + 1, n + 1)
    a, b = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    c, d = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    plane_f = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])
    vertices = np.concatenate([ball.vertices, plane_v])
    faces = np.concatenate([ball.faces, plane_f + len(ball.vertices)])
    normals = np.concatenate([ball.vertex_normals, np.tile([0.0, 0.0, 1.0], (len(plane_v), 1))])
    return dl.Mesh(vertices, faces, normals=normals)


def _sphere_on_plane_view(width, height):
    """The sphere on the plane, the camera that sees both from the front-left above, and its
    fragments."""
    mesh = _sphere_on_plane()
    camera = dl.PerspectiveCamera(dl.look_at((0.0, -6.0, 4.5), (0.0, 0.0, 0.3)), width=width,
                                  height=height, fov_y=0.75)
    return mesh, camera, dl.rasterize(mesh, camera)


def _lit_scene(position, diffuse):
    light = dl.PointLight(position, ambient=0.02, diffuse=diffuse, specular=0.3,
                          attenuation=(1.0, 0.0, 0.04))
    return dl.Scene([light], dl.Material(ka=0.3, kd=0.7, ks=0.2, shininess=12.0),
                    global_ambient=0.05, specular="blinn")


@pytest.mark.slow
def test_fit_with_shadows_recomputed_recovers_the_light_and_its_shadow():
    """A sphere on a plane, its shadow in the target: the light's intensity and position free,
    the visibility recomputed between solves (fitting.fit(..., shadows=mesh)). Both are
    recovered to 1e-5 and the final shadow is the true one, pixel for pixel."""
    import fitting

    with enable_x64(True):
        mesh, camera, frags = _sphere_on_plane_view(64, 48)
        truth = _lit_scene([1.6, 0.9, 3.2], [0.9, 0.8, 0.7])
        true_v = dl.visibility(mesh, truth, frags, camera)
        assert 0.05 < 1 - float(np.mean(np.asarray(true_v[0])[:, np.asarray(frags.mask)])) < 0.5
        target = dl.shade_mesh(truth, mesh, frags, camera, visibility=true_v)
        obs = fitting.MeshObservation(mesh, frags, camera, target)
        start = _lit_scene([1.3, 1.2, 3.5], [0.6, 0.6, 0.6])
        free = lambda s: (s.lights[0].diffuse, s.lights[0].position)  # noqa: E731
        result = fitting.fit(start, obs, free, shadows=mesh)
        assert result.success, result.message
        assert result.shadow_rounds[-1] == 0 and len(result.shadow_rounds) >= 2
        assert result.shadow_rounds[0] > 0  # the start's shadow was elsewhere
        got = result.scene.lights[0]
        np.testing.assert_allclose(got.position[0], [1.6, 0.9, 3.2], rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.diffuse[0], [0.9, 0.8, 0.7], rtol=0, atol=1e-5)
        final_v = dl.visibility(mesh, result.scene, frags, camera)
        np.testing.assert_array_equal(np.asarray(final_v[0]), np.asarray(true_v[0]))
        # Without shadows the same fit is pulled off by the shadowed pixels.
        plain = fitting.fit(start, obs, free)
        off = np.asarray(plain.scene.lights[0].position[0]) - [1.6, 0.9, 3.2]
        assert np.max(np.abs(off)) > 1e-3


def test_fit_with_shadows_bad_input():
    import fitting

    mesh, camera, frags = _sphere_on_plane_view(16, 12)
    scene = _lit_scene([1.6, 0.9, 3.2], 0.8)
    target = dl.shade_mesh(scene, mesh, frags, camera)
    free = lambda s: s.lights[0].diffuse  # noqa: E731
    with pytest.raises(TypeError, match="shadows: expected the difflight.Mesh"):
        fitting.fit(scene, fitting.MeshObservation(mesh, frags, camera, target), free,
                    shadows="mesh")
    gb = dl.interpolate(mesh, frags, camera)
    with pytest.raises(TypeError, match=r"observations\[0\]: shadows= needs MeshObservations"):
        fitting.fit(scene, fitting.Observation(gb, target), free, shadows=mesh)
    with pytest.raises(ValueError, match=r"MeshObservation.visibility\[0\]: expected shape "
                                         r"\(N, \d+\) for shading='flat' \(one value per light "
                                         "and face"):
        fitting.MeshObservation(mesh, frags, camera, target, shading="flat",
                                visibility=dl.visibility(mesh, scene, frags, camera))
    with pytest.raises(ValueError, match=r"observations\[0\]\.visibility\[0\]: expected shape"):
        fitting.fit(scene, fitting.MeshObservation(
            mesh, frags, camera, target, visibility=(np.ones((2, 12, 16)),)), free)


def test_fit_and_fit_batch_with_a_given_visibility():
    """Observation(visibility=): the target was rendered with it, so kd is recovered exactly
    only when the fit shades with it too; fit_batch takes such observations as they are."""
    import fitting

    with enable_x64(True):
        scene, gbuffer = ref.random_case(3, SHAPE, point=(2,), directional=(1,), spot=(),
                                         fog=False, maps=False)
        s, g = to_dl(scene, gbuffer)
        rng = np.random.default_rng(0)
        vis = tuple(jnp.asarray(rng.uniform(size=(light.count,) + SHAPE)) for light in s.lights)
        target = dl.shade(s, g, visibility=vis)
        start = eqx.tree_at(lambda sc: sc.material.kd, s, s.material.kd * 0.7)
        free = lambda sc: sc.material.kd  # noqa: E731
        shadowed = fitting.Observation(g, target, visibility=vis)
        result = fitting.fit(start, shadowed, free)
        np.testing.assert_allclose(result.scene.material.kd, s.material.kd, rtol=1e-9)
        unshadowed = fitting.fit(start, fitting.Observation(g, target), free)
        assert np.max(np.abs(np.asarray(unshadowed.scene.material.kd - s.material.kd))) > 1e-3
        batch = fitting.fit_batch([start, start], [[shadowed], [shadowed]], free)
        for r in batch:
            np.testing.assert_allclose(r.scene.material.kd, s.material.kd, rtol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("shading", ["gouraud", "flat"])
def test_mesh_observation_with_vertex_and_face_visibility(shading):
    """MeshObservation(shading="gouraud" | "flat", visibility=) shades with the per-vertex /
    per-face visibility: its render equals shade_mesh's with shadows, and a fit of the light's
    intensity to that image recovers it exactly only with the visibility."""
    import fitting

    with enable_x64(True):
        mesh, camera, frags = _sphere_on_plane_view(48, 36)
        truth = _lit_scene([1.6, 0.9, 3.2], [0.9, 0.8, 0.7])
        vis = dl.visibility(mesh, truth, frags, camera, shading=shading)
        count = mesh.vertex_count if shading == "gouraud" else mesh.face_count
        assert vis[0].shape == (1, count) and 0.02 < 1 - float(np.mean(vis[0])) < 0.6
        target = dl.shade_mesh(truth, mesh, frags, camera, shading=shading, shadows=True)
        obs = fitting.MeshObservation(mesh, frags, camera, target, shading=shading,
                                      visibility=vis)
        np.testing.assert_allclose(obs.render(truth), target, rtol=1e-12, atol=1e-14)
        start = _lit_scene([1.6, 0.9, 3.2], [0.6, 0.6, 0.6])
        free = lambda s: s.lights[0].diffuse  # noqa: E731
        result = fitting.fit(start, obs, free)
        np.testing.assert_allclose(result.scene.lights[0].diffuse[0], [0.9, 0.8, 0.7],
                                   rtol=0, atol=1e-9)
        plain = fitting.fit(start, fitting.MeshObservation(mesh, frags, camera, target,
                                                           shading=shading), free)
        assert np.max(np.abs(np.asarray(plain.scene.lights[0].diffuse[0]) - [0.9, 0.8, 0.7])
                      ) > 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("shading", ["gouraud", "flat"])
def test_fit_with_shadows_recomputed_for_gouraud_and_flat(shading):
    """fitting.fit(..., shadows=mesh) with a Gouraud / flat observation recomputes the vertex /
    face visibility between solves: the light's intensity and position are recovered and the
    final visibility is the true one, sample for sample."""
    import fitting

    with enable_x64(True):
        mesh, camera, frags = _sphere_on_plane_view(64, 48)
        truth = _lit_scene([1.6, 0.9, 3.2], [0.9, 0.8, 0.7])
        true_v = dl.visibility(mesh, truth, frags, camera, shading=shading)
        target = dl.shade_mesh(truth, mesh, frags, camera, shading=shading, shadows=True)
        obs = fitting.MeshObservation(mesh, frags, camera, target, shading=shading)
        start = _lit_scene([1.45, 1.05, 3.35], [0.6, 0.6, 0.6])
        free = lambda s: (s.lights[0].diffuse, s.lights[0].position)  # noqa: E731
        result = fitting.fit(start, obs, free, shadows=mesh)
        assert result.success, result.message
        assert result.shadow_rounds[-1] == 0 and result.shadow_rounds[0] > 0
        got = result.scene.lights[0]
        np.testing.assert_allclose(got.position[0], [1.6, 0.9, 3.2], rtol=0, atol=1e-5)
        np.testing.assert_allclose(got.diffuse[0], [0.9, 0.8, 0.7], rtol=0, atol=1e-5)
        final_v = dl.visibility(mesh, result.scene, frags, camera, shading=shading)
        np.testing.assert_array_equal(np.asarray(final_v[0]), np.asarray(true_v[0]))


@pytest.mark.slow
def test_downsample_and_subsample_carry_the_visibility():
    """fitting.downsample averages a given visibility over the blocks ("mean") or picks it with
    the pixels ("nearest"); subsample keeps it: the coarse observation renders with it, and a
    fit of kd on subsampled pixels recovers kd exactly only because V came along."""
    import fitting

    with enable_x64(True):
        scene, gbuffer = ref.random_case(5, SHAPE, point=(2,), directional=(), spot=(),
                                         fog=False, maps=False)
        s, g = to_dl(scene, gbuffer)
        rng = np.random.default_rng(1)
        vis = (rng.uniform(size=(2,) + SHAPE) > 0.4).astype(np.float64)
        target = dl.shade(s, g, visibility=(jnp.asarray(vis),))
        obs = fitting.Observation(g, target, visibility=(vis,))
        h, w = SHAPE[0] // 2, SHAPE[1] // 2
        blocks = vis[:, :2 * h, :2 * w].reshape(2, h, 2, w, 2).mean(axis=(2, 4))
        coarse = fitting.downsample(obs, 2)
        np.testing.assert_allclose(coarse.visibility[0], blocks, rtol=0, atol=1e-15)
        assert 0 < np.mean((blocks > 0) & (blocks < 1))  # soft where a block is half lit
        nearest = fitting.downsample(obs, 2, method="nearest")
        np.testing.assert_array_equal(nearest.visibility[0], vis[:, 1::2, 1::2][:, :h, :w])
        np.testing.assert_allclose(nearest.render(s), dl.shade(
            s, nearest.gbuffer, visibility=(jnp.asarray(vis[:, 1::2, 1::2][:, :h, :w]),)),
            rtol=0, atol=0)
        few = fitting.subsample(obs, 0.5, seed=2)
        np.testing.assert_array_equal(few.visibility[0], vis)
        start = eqx.tree_at(lambda sc: sc.material.kd, s, s.material.kd * 0.7)
        result = fitting.fit(start, few, lambda sc: sc.material.kd)
        np.testing.assert_allclose(result.scene.material.kd, s.material.kd, rtol=1e-9)
