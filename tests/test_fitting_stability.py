"""Fitting stays stable at degenerate starts, on clipped and holed targets, and when rank-deficient.

A fit must never produce NaN: it converges, or it returns a clear optimistix result code with
finite parameters (issue 4, "Fitting stays stable too").
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest

import difflight as dl
import fitting

H, W = 12, 16


def _gbuffer():
    return dl.scenes.sphere_on_plane(H, W)


def _scene(*, shininess=20.0, kd=(0.6, 0.4, 0.3), spot_inner=0.3, spot_outer=0.5,
           point_position=(1.5, 2.0, -2.0)):
    lights = [
        dl.PointLight(point_position, 0.05, (0.9, 0.8, 0.7), 0.8, attenuation=(1.0, 0.05, 0.02)),
        dl.SpotLight((-1.0, 2.5, -3.0), (0.3, -1.0, -0.3), spot_inner, spot_outer, 2.0,
                     0.0, 0.7, 0.5, attenuation=(1.0, 0.0, 0.02)),
    ]
    mat = dl.Material(ka=0.2, kd=kd, ks=0.4, shininess=shininess)
    return dl.Scene(lights, mat, global_ambient=0.05, specular="blinn")


def _finite_tree(tree) -> bool:
    leaves = jax.tree.leaves(eqx.filter(tree, eqx.is_inexact_array))
    return all(bool(jnp.all(jnp.isfinite(x))) for x in leaves)


def _assert_stable(result):
    assert _finite_tree(result.scene), "NaN/Inf in the fitted scene"
    assert np.isfinite(result.loss)
    assert result.result in (optx.RESULTS.successful, optx.RESULTS.max_steps_reached,
                             optx.RESULTS.nonlinear_divergence) or not result.success


def _surface_point(gbuffer):
    m = np.asarray(gbuffer.mask)
    i, j = np.argwhere(m)[len(np.argwhere(m)) // 2]
    return tuple(float(v) for v in np.asarray(gbuffer.position)[i, j])


@pytest.mark.parametrize("case", ["shininess_at_bound", "light_on_surface", "zero_width_cone",
                                  "kd_zero"])
def test_degenerate_start_gives_no_nan(x64, case):
    gb = _gbuffer()
    target = dl.shade(_scene(), gb)
    constraints = None
    if case == "shininess_at_bound":
        # shininess = 1 is the boundary of the default constraint (>= 1): the default refuses
        # the start clearly (next test); without the constraint the solve is plain.
        start, free = _scene(shininess=1.0), lambda s: (s.material.shininess, s.material.ks)
        constraints = {"material.shininess": "none"}
    elif case == "light_on_surface":
        start = _scene(point_position=_surface_point(gb))
        free = lambda s: s.lights[0].position
    elif case == "zero_width_cone":
        start = _scene(spot_inner=0.4, spot_outer=0.4)
        free = lambda s: (s.lights[1].inner_angle, s.lights[1].outer_angle)
        constraints = {"lights[1].inner_angle": "none", "lights[1].outer_angle": "none"}
    else:
        # kd = 0 is the boundary of the default constraint (>= 0): refused clearly (next
        # test); without the constraint the solve is plain.
        start, free = _scene(kd=(0.0, 0.0, 0.0)), lambda s: s.material.kd
        constraints = {"material.kd": "none"}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", fitting.IdentifiabilityWarning)
        result = fitting.fit(start, fitting.Observation(gb, target), free, max_steps=60,
                             constraints=constraints)
    _assert_stable(result)
    if case in ("shininess_at_bound", "kd_zero", "light_on_surface"):
        # Smooth and not at a kink: LM gets back to the truth.
        assert result.success
        assert result.rmse < 1e-6


@pytest.mark.parametrize(
    "kwargs, free, match",
    [
        (dict(shininess=1.0), lambda s: s.material.shininess, "material.shininess"),
        (dict(spot_inner=0.4, spot_outer=0.4),
         lambda s: (s.lights[1].inner_angle, s.lights[1].outer_angle), "inner_angle"),
        (dict(kd=(0.0, 0.0, 0.0)), lambda s: s.material.kd, "material.kd"),
    ],
)
def test_start_on_a_constraint_boundary_is_refused_clearly(x64, kwargs, free, match):
    gb = _gbuffer()
    target = dl.shade(_scene(), gb)
    with pytest.raises(ValueError, match=match):
        fitting.fit(_scene(**kwargs), fitting.Observation(gb, target), free)


def test_clipped_and_holed_target_gives_no_nan(x64):
    gb = _gbuffer()
    truth = _scene()
    target = np.array(jnp.clip(dl.shade(truth, gb) * 3.0, 0.0, 1.0))  # saturated highlights
    holes = np.asarray(gb.mask).copy()
    holes[::3, ::4] = False
    target[~holes] = np.nan  # holes in the target must not matter where masked
    gb_holed = dl.GBuffer(np.where(holes[..., None], gb.normal, np.nan),
                          np.where(holes[..., None], gb.position, np.nan), mask=holes)
    start = _scene(kd=(0.5, 0.5, 0.5))
    result = fitting.fit(start, fitting.Observation(gb_holed, jnp.asarray(target), mask=holes),
                         lambda s: (s.material.kd, s.material.ks), max_steps=60)
    _assert_stable(result)
    assert np.all(np.isfinite(np.asarray(result.stderr[0])))


def test_rank_deficient_fit_returns_finite_parameters_and_says_so(x64):
    gb = _gbuffer()
    truth = dl.Scene([dl.DirectionalLight((0.2, -1.0, -0.5), 0.0, (0.8, 0.8, 0.8), 0.0)],
                     dl.Material(0.0, (0.5, 0.4, 0.3), 0.0, 10.0), specular=None)
    target = dl.shade(truth, gb)
    start = dl.Scene([dl.DirectionalLight((0.2, -1.0, -0.5), 0.0, (0.6, 0.6, 0.6), 0.0)],
                     dl.Material(0.0, (0.6, 0.5, 0.4), 0.0, 10.0), specular=None)
    with pytest.warns(fitting.IdentifiabilityWarning):
        result = fitting.fit(start, fitting.Observation(gb, target),
                             lambda s: (s.material.kd, s.lights[0].diffuse), max_steps=60)
    _assert_stable(result)
    assert result.warnings and any("kd" in w and "diffuse" in w for w in result.warnings)
    # The product Id * Kd, which the data do determine, is recovered.
    fitted = np.asarray(result.scene.material.kd) * np.asarray(result.scene.lights[0].diffuse)[0]
    np.testing.assert_allclose(fitted, np.array([0.5, 0.4, 0.3]) * 0.8, rtol=1e-6)
