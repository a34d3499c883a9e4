"""fitting.fit routes per-vertex / per-texel free fields on meshes to the structured solver.

Independent references: the targets come from ``dl.shade_mesh``; the route's answer is compared
with ``fitting.fit_mesh_maps`` called directly and, on a tiny mesh, with the dense optimistix
path (``jacobian="dense"``); the loss is recomputed here from ``shade_mesh``'s image; that the
dense path is not taken is counted on ``make_problem`` (its entry point).
"""

from __future__ import annotations

import json
import warnings

import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from test_mesh_maps import camera, grid, icosphere, scene
from test_shadows import _sphere_on_plane

import difflight as dl
import fitting
import fitting._solve as solve_module


@pytest.fixture
def dense_calls(monkeypatch):
    """Counts calls of the dense path's entry point (``make_problem`` inside ``fit``)."""
    calls = []
    real = solve_module.make_problem

    def counting(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(solve_module, "make_problem", counting)
    return calls


def _sphere_problem(shading, subdivisions=2, h=40, w=48, seed=1):
    mesh = icosphere(subdivisions)
    cam = camera(h, w)
    frags = dl.rasterize(mesh, cam)
    kd = np.random.default_rng(seed).uniform(0.15, 0.85, (mesh.vertex_count, 3))
    target = dl.shade_mesh(scene(jnp.asarray(kd)), mesh, frags, cam, shading=shading)
    obs = fitting.MeshObservation(mesh, frags, cam, target, shading=shading)
    return mesh, frags, cam, kd, target, obs


def _kd(s):
    return s.material.kd


def _loss(fitted_scene, mesh, frags, cam, target, shading):
    """0.5 sum r^2 over the mask, r = shade_mesh - target (weight 1), in float64."""
    image = np.asarray(dl.shade_mesh(fitted_scene, mesh, frags, cam, shading=shading))
    mask = np.asarray(frags.mask)
    return 0.5 * float(np.sum((image - np.asarray(target))[mask] ** 2))


# --------------------------------------------------------------------------------------------
# (a) per-vertex kd: the route is taken, equals fit_mesh_maps, recovers kd
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shading", ["gouraud", "phong"])
def test_per_vertex_kd_is_routed_and_recovered(x64, shading, dense_calls):
    mesh, frags, cam, kd, target, obs = _sphere_problem(shading)
    V = mesh.vertex_count
    start = scene(jnp.full((V, 3), 0.5))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fitting.fit(start, obs, _kd)
    assert dense_calls == []  # the dense path was not entered
    assert result.structured is not None and result.solver == "lm (sparse, mesh maps)"
    assert isinstance(result, fitting.FitResult) and result.success, result.message
    assert result.result == optx.RESULTS.successful
    direct = fitting.fit_mesh_maps(start, mesh, obs, free=_kd)
    got = np.asarray(result.parameters)
    assert got.shape == (V, 3)
    np.testing.assert_allclose(got, np.asarray(direct.params[0]), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(result.scene.material.kd), got)
    np.testing.assert_array_equal(np.asarray(result.initial), np.full((V, 3), 0.5))
    held = np.asarray(result.structured.held["kd"])
    det = np.asarray(result.structured.determined["kd"])
    assert 0 < held.sum() < V and det.sum() >= 0.95 * (~held).sum()
    np.testing.assert_allclose(got[det], kd[det], atol=1e-5)
    np.testing.assert_array_equal(got[held], 0.5)
    # One summary line for the held vertices, not one warning per component.
    summary = [w for w in caught if issubclass(w.category, fitting.IdentifiabilityWarning)]
    assert len(summary) == len(result.warnings) == 1
    assert f"{int(held.sum())} of {V} vertices held" in result.warnings[0]
    assert result.names == ("material.kd",) and result.n_parameters == 3 * V
    assert result.n_residuals == 3 * int(np.asarray(frags.mask).sum())
    assert result.steps == result.structured.iterations == len(result.history.loss)
    # Standard errors: inf where the data say nothing (held) or only a combination, finite
    # where determined (their values against the dense path: the slow test below).
    stderr = np.asarray(result.stderr)
    assert np.all(np.isinf(stderr[held])) and np.all(np.isfinite(stderr[det]))
    assert np.isfinite(result.sigma) and 1 <= result.condition_number < np.inf
    assert result.constraints == ("in [0, 1] (projected bounds)",)
    assert "material.kd[" in result.report()
    report = result.to_json(scene(jnp.asarray(kd)))
    json.dumps(report)  # plain JSON types, NaN standard errors as strings
    assert report["solver"] == "lm (sparse, mesh maps)" and report["success"]


def test_loss_and_result_code_of_an_unconverged_route(x64, dense_calls):
    """Stopped after one iteration: not successful, fit's code for max steps, and the loss is
    0.5 sum r^2 of shade_mesh's image at the returned scene (half fit_mesh_maps' cost)."""
    shading = "phong"
    mesh, frags, cam, _, target, obs = _sphere_problem(shading)  # compiled by the test above
    start = scene(jnp.full((mesh.vertex_count, 3), 0.5))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)
        result = fitting.fit(start, obs, _kd, max_steps=1)
        with pytest.raises(fitting.FitError, match="did not converge within max_steps"):
            fitting.fit(start, obs, _kd, max_steps=1, throw=True)
    assert dense_calls == []
    assert not result.success and result.steps == 1
    assert result.result == optx.RESULTS.nonlinear_max_steps_reached
    assert "max_steps" in result.message
    want = _loss(result.scene, mesh, frags, cam, target, shading)
    assert want > 1e-8
    np.testing.assert_allclose(result.loss, want, rtol=1e-10)
    np.testing.assert_allclose(result.loss, 0.5 * float(result.structured.cost), rtol=1e-14)
    np.testing.assert_allclose(result.rmse, np.sqrt(2 * want / result.n_residuals), rtol=1e-10)
    seen = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)
        fitting.fit(start, obs, _kd, max_steps=2,
                    progress=lambda step, loss, seconds, done: seen.append((step, done)))
    assert seen[-1] == (2, True) and (1, False) in seen


# --------------------------------------------------------------------------------------------
# (b) texels, (c) per-vertex kd with a light position
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shading", ["phong", pytest.param("gouraud", marks=pytest.mark.slow)])
def test_texture_texels_are_routed_and_recovered(x64, shading, dense_calls):
    mesh = grid(n=13 if shading == "gouraud" else 7, uv_extent=0.75)
    cam = dl.PerspectiveCamera(dl.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -3.5)), width=48,
                               height=48, fov_y=np.deg2rad(45.0))
    frags = dl.rasterize(mesh, cam)
    texels = np.random.default_rng(2).uniform(0.1, 0.9, (6, 6, 3))
    light = (0.5, 0.8, -1.0)
    target = dl.shade_mesh(scene(dl.Texture(texels, wrap="clamp"), position=light), mesh,
                           frags, cam, shading=shading)
    obs = fitting.MeshObservation(mesh, frags, cam, target, shading=shading)
    start = scene(dl.Texture(np.full((6, 6, 3), 0.5), wrap="clamp"), position=light)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)
        result = fitting.fit(start, obs, _kd)
    assert dense_calls == [] and result.structured is not None and result.success
    assert isinstance(result.parameters, dl.Texture) and result.parameters.wrap == "clamp"
    direct = fitting.fit_mesh_maps(start, mesh, obs, free=_kd)
    got = np.asarray(result.parameters.texels)
    np.testing.assert_allclose(got, np.asarray(direct.scene.material.kd.texels), atol=1e-12)
    held = np.asarray(result.structured.held["kd"])
    assert held[0].all() and held[:, -1].all() and not held[1:, :-1].any()  # uv <= 0.75
    np.testing.assert_allclose(got[~held], texels[~held], atol=1e-5)
    np.testing.assert_array_equal(got[held], 0.5)
    assert "texels held" in result.warnings[0]


def test_per_vertex_kd_with_a_light_position(x64, dense_calls):
    mesh, frags, cam, kd, _, _ = _sphere_problem("phong")
    V = mesh.vertex_count
    truth = scene(jnp.asarray(kd), position=(1.2, 1.6, -1.8))
    target = dl.shade_mesh(truth, mesh, frags, cam)
    obs = fitting.MeshObservation(mesh, frags, cam, target)
    start = scene(jnp.full((V, 3), 0.5), position=(1.0, 1.3, -1.5))
    free = lambda s: (s.material.kd, s.lights[0].position)  # noqa: E731
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)
        result = fitting.fit(start, obs, free)
    assert dense_calls == [] and result.structured is not None and result.success
    got_kd, got_position = (np.asarray(p) for p in result.parameters)
    direct = fitting.fit_mesh_maps(start, mesh, obs, free=free)
    for a, b in zip((got_kd, got_position), direct.params, strict=True):
        np.testing.assert_allclose(a, np.asarray(b), atol=1e-12)
    np.testing.assert_allclose(got_position.ravel(), [1.2, 1.6, -1.8], atol=1e-5)
    det = np.asarray(result.structured.determined["kd"])
    np.testing.assert_allclose(got_kd[det], kd[det], atol=1e-5)
    assert result.names == ("material.kd", "lights[0].position")
    assert result.n_parameters == 3 * V + 3
    assert result.constraints[1] == "unconstrained"
    np.testing.assert_allclose(np.asarray(result.initial[1]).ravel(), [1.0, 1.3, -1.5])


# --------------------------------------------------------------------------------------------
# (d) arguments the structured solver cannot honour; shadows; what is not routed
# --------------------------------------------------------------------------------------------


def test_unsupported_arguments_are_refused_by_name(x64, dense_calls):
    mesh, _, _, _, _, obs = _sphere_problem("gouraud", subdivisions=1, h=16, w=20)
    start = scene(jnp.full((mesh.vertex_count, 3), 0.5))
    cases = [
        (dict(solver="gn"), r"^solver: .*material.kd.*no 'gn' solver.*jacobian='dense'"),
        (dict(solver=optx.LevenbergMarquardt(1e-8, 1e-8)),
         r"^solver: .*no 'LevenbergMarquardt' solver"),
        (dict(constraints={"kd": "unit_interval"}), r"^constraints: .*kd in \[0, 1\]"),
        (dict(options={"jac": "bwd"}), r"^options: .*no optimistix solver options"),
        (dict(identifiability_rtol=1e-6), r"^identifiability_rtol: .*determined"),
    ]
    for kwargs, match in cases:
        with pytest.raises(ValueError, match=match):
            fitting.fit(start, obs, _kd, **kwargs)
    with pytest.raises(ValueError, match=r"max_steps: expected an integer >= 1"):
        fitting.fit(start, obs, _kd, max_steps=0)
    with pytest.raises(ValueError, match=r"^jacobian: expected"):  # not routed around
        fitting.fit(start, obs, _kd, jacobian="sparse")
    assert len(dense_calls) == 1  # only the bad jacobian reached make_problem


def test_not_routed_without_a_per_unit_field_or_with_two_meshes(x64, dense_calls):
    mesh, frags, cam, _, _, obs = _sphere_problem("gouraud", subdivisions=1, h=16, w=20)
    start = scene(jnp.asarray([0.4, 0.5, 0.6]))
    target = dl.shade_mesh(scene(jnp.asarray([0.6, 0.5, 0.4])), mesh, frags, cam,
                           shading="gouraud")
    plain = fitting.MeshObservation(mesh, frags, cam, target, shading="gouraud")
    result = fitting.fit(start, plain, _kd)  # an RGB kd: the dense path, as before
    assert len(dense_calls) == 1 and result.structured is None and result.solver == "lm"
    np.testing.assert_allclose(np.asarray(result.parameters), [0.6, 0.5, 0.4], atol=1e-6)
    # Per-vertex kd, but observations of two meshes (same topology, other vertices), or a
    # G-buffer observation beside a mesh one: not one mesh, so not routed.
    from fitting import _mesh_route

    other = icosphere(1, center=(0.0, 0.2, -4.0))
    obs2 = fitting.MeshObservation(other, dl.rasterize(other, cam), cam,
                                   np.zeros((16, 20, 3)), shading="gouraud")
    per_vertex = scene(jnp.full((mesh.vertex_count, 3), 0.5))
    assert _mesh_route.route_mesh(per_vertex, [obs, obs2], _kd) == (None, ())
    assert _mesh_route.route_mesh(per_vertex, [obs, obs], _kd) == (mesh, ("kd",))
    gbuffer_obs = fitting.Observation(obs.gbuffer, np.zeros((mesh.vertex_count, 3)))
    assert _mesh_route.route_mesh(per_vertex, [obs, gbuffer_obs], _kd) == (None, ())


@pytest.mark.slow
def test_shadows_are_recomputed_between_routed_solves(x64, dense_calls):
    """shadows=mesh with per-vertex kd on a Gouraud sphere on a plane: every round is routed
    and the per-vertex visibility is honoured: a seen vertex in the shadow has a kd without
    effect (the ambient term reads ka), so it is held, where a solver that ignored the
    visibility would fit it to the dark pixels; the lit vertices' kd is recovered."""
    mesh = _sphere_on_plane()
    cam = dl.PerspectiveCamera(dl.look_at((0.0, -6.0, 4.5), (0.0, 0.0, 0.3)), width=64,
                               height=48, fov_y=0.75)
    frags = dl.rasterize(mesh, cam)
    V = mesh.vertex_count
    kd = np.random.default_rng(4).uniform(0.2, 0.8, (V, 3))

    def lit(kd):
        light = dl.PointLight([1.6, 0.9, 3.2], ambient=0.02, diffuse=[0.9, 0.8, 0.7],
                              specular=0.3, attenuation=(1.0, 0.0, 0.04))
        return dl.Scene([light], dl.Material(ka=0.3, kd=jnp.asarray(kd), ks=0.2,
                                             shininess=12.0), global_ambient=0.05)

    truth = lit(kd)
    vis = dl.visibility(mesh, truth, frags, cam, shading="gouraud")
    shadowed = ~np.asarray(vis[0][0], bool)
    assert shadowed.sum() > 10
    target = dl.shade_mesh(truth, mesh, frags, cam, shading="gouraud", shadows=True)
    obs = fitting.MeshObservation(mesh, frags, cam, target, shading="gouraud")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)
        result = fitting.fit(lit(np.full((V, 3), 0.5)), obs, _kd, shadows=mesh)
    assert dense_calls == [] and result.structured is not None and result.success
    assert result.shadow_rounds[-1] == 0
    got = np.asarray(result.parameters)
    seen = np.asarray(result.structured.observed["kd"])
    held = np.asarray(result.structured.held["kd"])
    assert (seen & shadowed).sum() > 5 and held[seen & shadowed].all()
    np.testing.assert_array_equal(got[held], 0.5)
    det = np.asarray(result.structured.determined["kd"])
    assert det.sum() > 0.5 * (seen & ~shadowed).sum()
    np.testing.assert_allclose(got[det], kd[det], atol=1e-5)


# --------------------------------------------------------------------------------------------
# (e) jacobian="dense" keeps the dense path, with the same answer
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_jacobian_dense_forces_the_dense_path(x64, dense_calls):
    """jacobian="dense" (and "autodiff") take the dense optimistix path, as asked; on a tiny
    Gouraud mesh it agrees with the route, standard errors included."""
    mesh, _, _, kd, _, obs = _sphere_problem("gouraud", subdivisions=1, h=16, w=20)
    start = scene(jnp.full((mesh.vertex_count, 3), 0.5))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)
        dense = fitting.fit(start, obs, _kd, jacobian="dense")
        assert len(dense_calls) == 1 and dense.structured is None and dense.solver == "lm"
        routed = fitting.fit(start, obs, _kd)
        assert len(dense_calls) == 1 and routed.structured is not None
        autodiff = fitting.fit(start, obs, _kd, jacobian="autodiff", max_steps=1)
    assert len(dense_calls) == 2 and autodiff.structured is None and autodiff.solver == "lm"
    assert dense.success and routed.success
    # One warning per unseen component on the dense path, one line on the route.
    held = np.asarray(routed.structured.held["kd"])
    assert len(dense.warnings) >= 3 * int(held.sum()) and len(routed.warnings) == 1
    np.testing.assert_allclose(np.asarray(dense.parameters), np.asarray(routed.parameters),
                               atol=1e-7)
    np.testing.assert_allclose(np.asarray(dense.parameters)[~held], kd[~held], atol=1e-5)
    # Standard errors per unit noise, sqrt(diag (J^T J)^+): the dense path's (optimistix's
    # Jacobian in unconstrained coordinates, mapped back by the delta method) against the
    # route's (the sparse Jacobian in kd itself); inf on the same components.
    a = np.asarray(dense.stderr) / dense.sigma
    b = np.asarray(routed.stderr) / routed.sigma
    np.testing.assert_array_equal(np.isinf(a), np.isinf(b))
    finite = np.isfinite(a)
    assert finite.sum() >= 3 * 0.9 * (~held).sum()
    np.testing.assert_allclose(b[finite], a[finite], rtol=1e-4)
