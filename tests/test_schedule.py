"""fitting._schedule: downsampling, pixel subsampling and the coarse-to-fine pyramid.

The downsampled observations are checked against independent slicing and explicit loops over
blocks; the fits against the known truth of float64 synthetic problems.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

import difflight as dl
import fitting
from fitting._schedule import PyramidResult, downsample, fit_pyramid, subsample
from fitting.report import max_error


def _scene():
    return dl.Scene([dl.PointLight((2.0, 2.5, -1.5), 0.05, (0.9, 0.8, 0.7), 0.6,
                                   attenuation=(1.0, 0.05, 0.02))],
                    dl.Material(0.3, (0.7, 0.45, 0.3), 0.5, 20.0), global_ambient=0.05)


def _free(s):
    return (s.lights[0].position, s.material.kd)


def _problem(height=24, width=32):
    """(truth, start, gbuffer, target) in the current default precision."""
    truth = _scene()
    position, kd = _free(truth)
    start = eqx.tree_at(_free, truth, (position * jnp.asarray([1.25, 0.8, 0.75]),
                                       kd * jnp.asarray([0.8, 1.2, 1.3])))
    gbuffer = dl.scenes.sphere_on_plane(height, width)
    return truth, start, gbuffer, dl.shade(truth, gbuffer)


# ---------------------------------------------------------------------------------------------
# downsample
# ---------------------------------------------------------------------------------------------


def test_nearest_is_the_strided_image():
    truth, _, gb, target = _problem(24, 30)
    for f in (2, 3, 4):
        c = downsample(fitting.Observation(gb, target), f, method="nearest")
        h, w = 24 // f, 30 // f
        sl = (slice(f // 2, f // 2 + h * f, f), slice(f // 2, f // 2 + w * f, f))
        mask = np.asarray(gb.mask)[sl]
        assert c.gbuffer.shape == (h, w)
        np.testing.assert_array_equal(np.asarray(c.gbuffer.mask), mask)
        np.testing.assert_array_equal(np.asarray(c.gbuffer.normal), np.asarray(gb.normal)[sl])
        want = np.where(mask[..., None], np.asarray(target)[sl], 0.0)
        np.testing.assert_array_equal(np.asarray(c.target), want)
        # the same equation on fewer pixels: the truth reproduces the coarse target exactly
        np.testing.assert_allclose(np.asarray(dl.shade(truth, c.gbuffer))[mask], want[mask],
                                   rtol=1e-6, atol=1e-7)


def test_mean_block_averages(x64):
    rng = np.random.default_rng(3)
    h, w, f = 4, 7, 2  # the last column is dropped
    normal = rng.normal(size=(h, w, 3))
    position = rng.normal(size=(h, w, 3))
    albedo = rng.uniform(size=(h, w, 3))
    mask = np.ones((h, w), bool)
    mask[0, 1] = False  # removes the coarse pixel (0, 0)
    target = rng.uniform(size=(h, w, 3))
    weight = rng.uniform(0.5, 2.0, size=(h, w))
    obs = fitting.Observation(dl.GBuffer(normal, position, albedo, mask), target, weight=weight)
    c = downsample(obs, f)
    assert c.gbuffer.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            rows, cols = slice(f * i, f * i + f), slice(f * j, f * j + f)
            valid = bool(mask[rows, cols].all())
            assert bool(c.gbuffer.mask[i, j]) == valid
            if not valid:
                assert np.all(np.asarray(c.target)[i, j] == 0)
                assert np.all(np.asarray(c.scale)[i, j] == 0)
                continue
            n = normal[rows, cols].reshape(-1, 3).mean(0)
            np.testing.assert_allclose(c.gbuffer.normal[i, j], n / np.linalg.norm(n),
                                       rtol=1e-12)
            np.testing.assert_allclose(c.gbuffer.position[i, j],
                                       position[rows, cols].reshape(-1, 3).mean(0), rtol=1e-12)
            np.testing.assert_allclose(c.gbuffer.albedo[i, j],
                                       albedo[rows, cols].reshape(-1, 3).mean(0), rtol=1e-12)
            np.testing.assert_allclose(c.target[i, j], target[rows, cols].reshape(-1, 3).mean(0),
                                       rtol=1e-12)
            np.testing.assert_allclose(np.asarray(c.scale)[i, j],
                                       np.sqrt(weight[rows, cols].mean()), rtol=1e-12)


def test_downsample_keeps_containers_lights_and_eye():
    _, _, gb, target = _problem(16, 16)
    a = fitting.Observation(gb, target, lights=(0,), eye=(0.0, 0.1, 0.0))
    one = downsample(a, 2)
    assert isinstance(one, fitting.Observation) and one.lights == (0,)
    np.testing.assert_allclose(np.asarray(one.eye), [0.0, 0.1, 0.0], atol=1e-7)
    assert isinstance(downsample((gb, target), 2), fitting.Observation)
    two = downsample([a, (gb, target)], 2)
    assert isinstance(two, tuple) and len(two) == 2 and two[1].lights is None


# ---------------------------------------------------------------------------------------------
# subsample
# ---------------------------------------------------------------------------------------------


def test_subsample_keeps_the_fraction_of_the_masked_pixels():
    _, _, gb, target = _problem(24, 32)
    obs = fitting.Observation(gb, target, weight=2.0)
    valid = np.asarray(gb.mask)
    n = int(valid.sum())
    for fraction in (*np.linspace(0.01, 0.99, 13), 0.25, 0.05, 1e-6):
        s = subsample(obs, fraction, seed=1)
        kept = np.asarray(s.scale)[..., 0] > 0
        assert kept.sum() == max(1, round(fraction * n))
        assert not np.any(kept & ~valid)  # only pixels that were inside the mask
        np.testing.assert_allclose(np.asarray(s.scale)[kept], np.sqrt(2.0), rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(s.target)[kept], np.asarray(target)[kept])
        assert s.count == 3 * kept.sum()
    same = np.asarray(subsample(obs, 0.25, seed=1).scale) > 0
    other = np.asarray(subsample(obs, 0.25, seed=2).scale) > 0
    np.testing.assert_array_equal(same, np.asarray(subsample(obs, 0.25, seed=1).scale) > 0)
    assert np.any(same != other)
    assert subsample(obs, 1.0).count == obs.count
    both = subsample([obs, obs], 0.25, seed=0)
    assert isinstance(both, tuple) and both[0].count == both[1].count
    assert np.any(np.asarray(both[0].scale) != np.asarray(both[1].scale))  # one stream


# ---------------------------------------------------------------------------------------------
# fits recover the truth (float64)
# ---------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_pyramid_recovers_the_truth(x64):
    truth, start, gb, target = _problem()
    obs = fitting.Observation(gb, target)
    result = fit_pyramid(start, obs, _free, levels=(4, 2, 1), rtol=1e-10, atol=1e-10)
    assert isinstance(result, PyramidResult) and result.success
    assert max_error(result, truth) < 1e-8
    assert result.factors == (4, 2, 1) and len(result.levels) == 3
    counts = [level.n_residuals for level in result.levels]
    assert counts[2] == obs.count and counts[0] < counts[1] < counts[2]
    assert counts[1] <= obs.count / 4 + 3 * 32
    assert result.steps == sum(level.steps for level in result.levels)
    assert result.history.loss.shape == (result.steps,)
    assert np.all(np.diff(result.history.time) >= 0)
    assert result.wall_time >= sum(level.wall_time for level in result.levels)
    # each level starts where the coarser one stopped
    for coarse, fine in zip(result.levels, result.levels[1:], strict=False):
        for a, b in zip(coarse.parameters, fine.initial, strict=True):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # the initial values are the first level's start, not a later warm start
    np.testing.assert_allclose(result.initial[0], start.lights[0].position, rtol=1e-12)
    assert not np.allclose(result.initial[0], truth.lights[0].position)


def test_fixed_coarse_level_nearest_is_exact_mean_is_biased(x64):
    truth, start, gb, target = _problem()
    obs = fitting.Observation(gb, target)
    nearest = fit_pyramid(start, obs, _free, levels=(2,), method="nearest", rtol=1e-10,
                          atol=1e-10)
    assert max_error(nearest, truth) < 1e-8
    mean = fit_pyramid(start, obs, _free, levels=(2,), method="mean", rtol=1e-10, atol=1e-10)
    assert 1e-6 < max_error(mean, truth) < 0.1  # shading is nonlinear in the geometry
    # the full-resolution level removes the bias
    refined = fit_pyramid(start, obs, _free, levels=(2, 1), method="mean", rtol=1e-10,
                          atol=1e-10)
    assert max_error(refined, truth) < 1e-8


def test_subsampled_fit_recovers_the_truth(x64):
    truth, start, gb, target = _problem()
    obs = subsample(fitting.Observation(gb, target), 0.25, seed=0)
    result = fitting.fit(start, obs, _free, rtol=1e-10, atol=1e-10)
    assert result.success and max_error(result, truth) < 1e-8
    again = fit_pyramid(start, (gb, target), _free, levels=(1,), pixel_fraction=0.25, seed=0,
                        rtol=1e-10, atol=1e-10)
    assert again.n_residuals == obs.count
    assert max_error(again, truth) < 1e-8


# ---------------------------------------------------------------------------------------------
# bad arguments
# ---------------------------------------------------------------------------------------------


def test_bad_arguments_name_themselves():
    _, start, gb, target = _problem(16, 16)
    obs = fitting.Observation(gb, target)
    for bad in (0, -0.5, 1.5, float("nan")):
        with pytest.raises(ValueError, match="fraction"):
            subsample(obs, bad)
    with pytest.raises(TypeError, match="fraction"):
        subsample(obs, "0.5")
    with pytest.raises(TypeError, match="seed"):
        subsample(obs, 0.5, seed=1.5)
    for bad in (0, 2.5, True, -2):
        with pytest.raises(ValueError, match="factor"):
            downsample(obs, bad)
    with pytest.raises(ValueError, match="factor"):
        downsample(obs, 17)
    with pytest.raises(ValueError, match="method"):
        downsample(obs, 2, method="bilinear")
    flat = dl.GBuffer(np.tile([0.0, 0.0, 1.0], (8, 1)), np.tile([0.0, 0.0, -2.0], (8, 1)))
    with pytest.raises(ValueError, match=r"observations\[0\]"):
        downsample((flat, np.ones((8, 3))), 2)
    with pytest.raises(TypeError, match="observations"):
        subsample("image.png", 0.5)
    for bad in ((), (1, 2), (2, 2), (0,), 4, (2.0, 1)):
        with pytest.raises(ValueError, match="levels"):
            fit_pyramid(start, obs, _free, levels=bad)
    with pytest.raises(ValueError, match="pixel_fraction"):
        fit_pyramid(start, obs, _free, pixel_fraction=2.0)
    with pytest.raises(ValueError, match="method"):
        fit_pyramid(start, obs, _free, method="area")
    maps = eqx.tree_at(lambda s: s.material.ks, start, jnp.full((16, 16), 0.5))
    with pytest.raises(ValueError, match="scene"):
        fit_pyramid(maps, obs, _free, levels=(2, 1))
