"""Issue 17's items on the forward model and the fitting, each by number (the io items are in
tests/test_bad_input_io.py, the CLI's in tests/test_cli.py; the dtype matrix in
tests/test_precision.py). Each test failed before its fix."""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import enable_x64

import difflight as dl
import difflight.io
import fitting

_LIGHT = dict(ambient=0.02, diffuse=0.9, specular=1.0, attenuation=(1.0, 0.05, 0.02))


def _scene(position=(2.0, 2.5, -2.0), kd=(0.6, 0.4, 0.3)):
    return dl.Scene([dl.PointLight(position=position, **_LIGHT)],
                    dl.Material(0.3, kd, 0.5, 20.0), 0.05)


@pytest.fixture(scope="module")
def gbuffer():
    return dl.scenes.sphere_on_plane(12, 16)


def test_item01_x64_with_float32_gbuffer_and_default_eye(gbuffer):
    with enable_x64(True):
        g32 = dl.GBuffer(np.asarray(gbuffer.normal, np.float32),
                         np.asarray(gbuffer.position, np.float32), mask=gbuffer.mask)
        image = dl.shade(_scene(), g32)  # raised "scan body ... carry ... equal types" before
        assert image.dtype == jnp.float64
        s32 = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), _scene())
        assert dl.shade(s32, g32).dtype == jnp.float32
        assert dl.shade(s32, g32, eye=(0.0, 0.0, 0.0)).dtype == jnp.float32


def test_item02_a_fit_never_writes_what_read_scene_refuses(gbuffer, tmp_path):
    """An all-zero target pulled kd to -0.05 with the old unconstrained default."""
    target = np.zeros(gbuffer.shape + (3,), np.float32)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        result = fitting.fit(_scene(kd=(0.5, 0.5, 0.5)), fitting.Observation(gbuffer, target),
                             free=lambda s: (s.material.kd, s.material.ka), max_steps=40)
    assert np.all(np.asarray(result.scene.material.kd) >= 0)
    assert np.all(np.asarray(result.scene.material.ka) >= 0)
    path = tmp_path / "fitted.toml"
    dl.io.write_scene(path, result.scene)
    again = dl.io.read_scene(path)
    np.testing.assert_array_equal(np.asarray(again.material.kd),
                                  np.asarray(result.scene.material.kd))


@pytest.mark.parametrize("half", [jnp.float16, jnp.bfloat16], ids=["float16", "bfloat16"])
def test_item03_half_precision_gbuffers(gbuffer, half):
    g = dl.GBuffer(jnp.asarray(gbuffer.normal, half), jnp.asarray(gbuffer.position, half),
                   mask=gbuffer.mask)
    s = jax.tree.map(lambda x: jnp.asarray(x, half), _scene())
    image = dl.shade(s, g)
    assert image.dtype == half
    full = dl.shade(_scene(), dl.GBuffer(jnp.asarray(g.normal, jnp.float32),
                                         jnp.asarray(g.position, jnp.float32), mask=g.mask))
    rtol = 1e-2 if half == jnp.float16 else 5e-2
    np.testing.assert_allclose(np.asarray(image, np.float32), np.asarray(full), rtol=rtol,
                               atol=rtol * float(np.max(full)))


@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_item04_nonfinite_eye(gbuffer, bad):
    with pytest.raises(ValueError, match=r"shade\.eye: expected finite values"):
        dl.shade(_scene(), gbuffer, eye=(0.0, bad, 0.0))
    with pytest.raises(eqx.EquinoxRuntimeError, match=r"shade\.eye: expected finite"):
        eqx.filter_jit(lambda e: dl.shade(_scene(), gbuffer, e))(jnp.array([0.0, bad, 0.0]))


@pytest.mark.parametrize(("where", "value", "message"), [
    (lambda s: s.material.ks, np.nan, r"Material\.ks: expected finite values"),
    (lambda s: s.material.shininess, -5.0, r"Material\.shininess: must be >= 0, got minimum -5"),
    (lambda s: s.lights[0].diffuse, -1.0, r"lights\[0\]\.diffuse: must be >= 0"),
    (lambda s: s.global_ambient, np.inf, r"Scene\.global_ambient: expected finite"),
])
def test_item05_values_checked_where_used(gbuffer, where, value, message):
    bad = eqx.tree_at(where, _scene(), jnp.full_like(where(_scene()), value))
    with pytest.raises(ValueError, match=message):
        dl.shade(bad, gbuffer)
    with pytest.raises(ValueError, match=message):
        dl.check_scene(bad)
    with pytest.raises(ValueError, match=message):
        fitting.fit(bad, fitting.Observation(gbuffer, np.zeros(gbuffer.shape + (3,))),
                    free=lambda s: s.material.kd)


def test_item05_nan_inside_jit(gbuffer):
    def f(ks):
        return dl.shade(eqx.tree_at(lambda s: s.material.ks, _scene(), ks), gbuffer).sum()

    with pytest.raises(eqx.EquinoxRuntimeError, match=r"Material\.ks: expected finite"):
        eqx.filter_jit(f)(jnp.asarray(np.nan, jnp.float32))
    # Signs are not checked inside transformations (finite differences step across 0) ...
    assert np.isfinite(float(eqx.filter_jit(f)(jnp.asarray(-1e-3, jnp.float32))))
    # ... and validate=False checks nothing.
    g = lambda ks: dl.shade(eqx.tree_at(lambda s: s.material.ks, _scene(), ks), gbuffer,  # noqa: E731
                            validate=False).sum()
    assert np.isnan(float(eqx.filter_jit(g)(jnp.asarray(np.nan, jnp.float32))))


def test_item06_a_fit_that_never_moved_is_not_a_success(gbuffer):
    target = dl.shade(_scene(), gbuffer)
    start = _scene(position=(1e8, 1e8, 1e8), kd=(0.5, 0.5, 0.5))
    with pytest.warns(fitting.StalledFitWarning, match="no parameter moved"):
        result = fitting.fit(start, fitting.Observation(gbuffer, target),
                             free=lambda s: (s.lights[0].position, s.material.kd))
    assert not result.success
    assert result.stalled is not None and "stalled" in result.message
    with pytest.raises(fitting.FitError, match="stalled"), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        fitting.fit(start, fitting.Observation(gbuffer, target),
                    free=lambda s: (s.lights[0].position, s.material.kd), throw=True)
    # A converged fit is not flagged.
    good = fitting.fit(_scene(kd=(0.5, 0.5, 0.5)), fitting.Observation(gbuffer, target),
                       free=lambda s: s.material.kd)
    assert good.success and good.stalled is None


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"rtol": float("nan")}, r"rtol: expected a finite number >= 0"),
    ({"rtol": -1.0}, r"rtol: expected a finite number >= 0"),
    ({"atol": float("inf")}, r"atol: expected a finite number >= 0"),
    ({"learning_rate": float("inf"), "solver": "adam"}, r"learning_rate: expected a finite"),
    ({"learning_rate": 0.0, "solver": "adam"}, r"learning_rate: expected a finite number > 0"),
])
def test_item09_solver_settings_validated(gbuffer, kwargs, message):
    obs = fitting.Observation(gbuffer, dl.shade(_scene(), gbuffer))
    with pytest.raises(ValueError, match=message):
        fitting.fit(_scene(), obs, free=lambda s: s.material.kd, **kwargs)
    with pytest.raises(ValueError, match=message):
        fitting.fit_batch([_scene()], [obs], free=lambda s: s.material.kd, **kwargs)


def test_item10_fit_batch_lane_isolation(gbuffer):
    target = np.asarray(dl.shade(_scene(), gbuffer))
    nan_target = target.copy()
    nan_target[np.asarray(gbuffer.mask)] = np.nan
    empty = dl.GBuffer(gbuffer.normal, gbuffer.position,
                       mask=np.zeros(gbuffer.shape, bool))
    start = _scene(kd=(0.5, 0.5, 0.5))
    result = fitting.fit_batch([start] * 4, [(gbuffer, target), (empty, target),
                                             (gbuffer, nan_target), (gbuffer, target)],
                               free=lambda s: s.material.kd)
    assert list(result.converged) == [True, False, False, True]
    assert "no pixel is selected" in result.messages[1]
    assert "NaN or Inf" in result.messages[2]
    for b in (0, 3):
        np.testing.assert_allclose(np.asarray(result.scenes[b].material.kd), [0.6, 0.4, 0.3],
                                   atol=1e-4)
    np.testing.assert_array_equal(result.parameters[1], [0.5, 0.5, 0.5])  # left at the start
    assert not result[1].success
    with pytest.raises(ValueError, match="no pixel is selected"):
        fitting.fit_batch([start], [(empty, target)], free=lambda s: s.material.kd)


@pytest.mark.parametrize(("make", "message"), [
    (lambda: dl.PointLight((0, 0, 0), ambient=-0.1, diffuse=1, specular=1),
     r"PointLight\.ambient: must be >= 0"),
    (lambda: dl.DirectionalLight((0, 0, -1), 0, diffuse=(1, -1, 1), specular=1),
     r"DirectionalLight\.diffuse: must be >= 0"),
    (lambda: dl.Scene([], dl.Material(0, 0.5, 0, 1), global_ambient=-0.2),
     r"Scene\.global_ambient: must be >= 0"),
    (lambda: dl.LinearFog(-0.5, 1.0, 2.0), r"LinearFog\.color: must be >= 0"),
])
def test_item13_negative_radiance_refused(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def test_item13_complex_normals_refused():
    with pytest.raises(TypeError, match=r"GBuffer\.normal: expected real numbers"):
        dl.GBuffer(np.ones((2, 3), complex), np.zeros((2, 3)))


def test_messages_print_plain_numbers():
    """Issue 22 item 9: no ``np.float32(-3.0)`` or ``[0.8999999761581421]`` in messages."""
    with pytest.raises(ValueError) as err:
        dl.Material(0.1, jnp.asarray(-3.0, jnp.float32), 0.1, 1.0)
    assert "np." not in str(err.value) and "-3" in str(err.value)
    with pytest.raises(ValueError) as err:
        dl.SpotLight((0, 0, 0), (0, 0, -1), 0.9, 0.5, 1.0, 0, 1, 1)
    assert "0.9," not in str(err.value) and "[0.9]" in str(err.value)


def test_integer_target_points_to_read_image(gbuffer):
    """Issue 22 item 1: an 8-bit target taken as linear radiance fitted kd = (217, 171, 122)."""
    target = np.zeros(gbuffer.shape + (3,), np.uint8)
    with pytest.raises(TypeError, match=r"Observation\.target: .*difflight\.io\.read_image"):
        fitting.Observation(gbuffer, target)
