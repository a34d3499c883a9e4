"""fit_maps with a user-given visibility (shadows held fixed): the per-pixel maps fit, its
Jacobian, its conditioning and its input checks.

Independent references: the test suite's float64 NumPy renderer (``reference.shade_reference``,
which multiplies each light's diffuse and specular terms by its V) with central finite
differences for the per-pixel Jacobians and the conditioning, and the true maps of the
built-in problem (``fitting._maps_problem``)."""

from __future__ import annotations

import functools

import jax.numpy as jnp
import numpy as np
import pytest
import reference

from fitting import _maps, _maps_jacobian
from fitting._maps import fit_maps, render_images
from fitting._maps_problem import maps_test_problem

FREE = lambda s: (s.material.kd, s.material.ks, s.material.shininess)  # noqa: E731
FREE_LIGHTS = lambda s: (s.material.kd, s.material.ks, s.material.shininess,  # noqa: E731
                         s.lights[0].position)
SIZE, LIGHTS = 24, 6
ONE_LIGHT = (slice(20, 23), slice(16, 20))  # floor pixels only light 2 reaches
DARK = (slice(20, 23), slice(2, 5))  # floor pixels no light reaches


@functools.cache
def _problem(size=SIZE, lights=LIGHTS, light_offset=0.0):
    return maps_test_problem(size, size, lights, light_offset=light_offset, seed=3)


def _visibility(kind: str, n: int, h: int, w: int) -> np.ndarray:
    """(n, h, w) in [0, 1]. ``"hard"``: a cast shadow of light 0 over the lower left floor, a
    disk on the sphere in light 1's shadow, ONE_LIGHT lit by light 2 alone, DARK by none.
    ``"soft"``: smooth penumbra-like values in [0.35, 1], a different phase per light."""
    y, x = np.mgrid[0:h, 0:w]
    if kind == "soft":
        return np.stack([0.35 + 0.325 * (1 + np.sin(0.4 * x + 0.3 * y + j)) for j in range(n)])
    v = np.ones((n, h, w))
    v[0, 17:, :12] = 0
    v[1, (y - 11) ** 2 + (x - 12) ** 2 <= 9] = 0
    v[[j for j in range(n) if j != 2], ONE_LIGHT[0], ONE_LIGHT[1]] = 0
    v[:, DARK[0], DARK[1]] = 0
    return v


def _ref_images(prob, params, vis, positions=None):
    """(n, H, W, 3) float64 reference images, light j shaded alone with V = vis[j]."""
    kd, ks, ns = (np.asarray(p, np.float64) for p in params)
    light = prob.scene.lights[0]
    positions = np.asarray(light.position) if positions is None else positions
    g = {"normal": np.asarray(prob.gbuffer.normal), "position": np.asarray(prob.gbuffer.position),
         "mask": np.asarray(prob.gbuffer.mask)}
    out = []
    for j, p in enumerate(positions):
        scene = {"lights": [{"type": "point", "position": np.asarray(p, np.float64),
                             "ambient": np.asarray(light.ambient[j]),
                             "diffuse": np.asarray(light.diffuse[j]),
                             "specular": np.asarray(light.specular[j]),
                             "attenuation": np.asarray(light.attenuation[j])}],
                 "material": {"ka": float(prob.scene.material.ka), "kd": kd, "ks": ks,
                              "shininess": ns},
                 "global_ambient": np.asarray(prob.scene.global_ambient), "fog": None,
                 "specular": prob.scene.specular}
        out.append(reference.shade_reference(scene, g, visibility=[vis[j]]))
    return np.stack(out)


_CHANNELS = [(0, 0), (0, 1), (0, 2), (1, 0), (2, 0)]  # (leaf, channel) of kd, ks, shininess


def _ref_jacobian(prob, params, vis, positions=None, step=1e-6):
    """(n, H, W, 3, 5) per-pixel Jacobian with respect to kd, ks, shininess (central
    differences of the reference, every pixel at once: the pixels are independent)."""
    cols = []
    for leaf, c in _CHANNELS:
        h = step * np.maximum(np.abs(params[leaf][..., c]), 1e-2)
        up = [np.array(p, np.float64) for p in params]
        dn = [np.array(p, np.float64) for p in params]
        up[leaf][..., c] += h
        dn[leaf][..., c] -= h
        cols.append((_ref_images(prob, up, vis, positions)
                     - _ref_images(prob, dn, vis, positions))
                    / (2 * h)[None, ..., None])
    return np.stack(cols, axis=-1)


def _ref_conditioning(prob, vis):
    """sigma_min of the relative Jacobian and the lit-image count, at the truth (as
    MapsResult defines them), from the reference."""
    truth = [np.asarray(x, np.float64) for x in FREE(prob.scene)]
    scale = np.stack([np.maximum(np.abs(truth[leaf][..., c]), 1e-2) for leaf, c in _CHANNELS],
                     -1)
    jac = _ref_jacobian(prob, truth, vis) * scale[None, :, :, None, :]
    return reference.pixel_conditioning(jac, prob.gbuffer.mask)


def _relative_errors(params, truth):
    return np.max(np.concatenate([np.abs(np.asarray(a) - np.asarray(b)) / np.abs(np.asarray(b))
                                  for a, b in zip(params, truth, strict=True)], -1), -1)


# ------------------------------------------------------------------------------------------
# the fits
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["hard", "soft"])
def test_maps_recovered_with_visibility_and_biased_without(x64, kind):
    """Targets rendered with a given visibility: fit_maps with it recovers every pixel the
    data constrain to 1e-5 (the tolerance it reaches without shadows, tests/test_maps.py);
    the conditioning counts only the images whose light reaches the pixel. Where one light
    alone reaches a pixel (ONE_LIGHT) its one image cannot separate kd, ks and shininess: not
    constrained (the image and kd's differences between channels are recovered, nothing
    else); where none does (DARK) nothing is learnt (sigma_min = 0) and the start is kept.
    The same fit without the visibility is pulled off on the shadowed pixels."""
    prob = _problem()
    n, (h, w) = LIGHTS, prob.gbuffer.shape
    vis = _visibility(kind, n, h, w)
    visibility = (jnp.asarray(vis),)
    targets = render_images(prob.scene, prob.gbuffer, visibility=visibility)
    np.testing.assert_allclose(targets, _ref_images(prob, FREE(prob.scene), vis), rtol=1e-12,
                               atol=1e-14)
    sigma_ref, lit_ref = _ref_conditioning(prob, vis)
    constrained = (sigma_ref > 1e-3) & (lit_ref >= 4)
    res = fit_maps(prob.initial, prob.gbuffer, targets, free=FREE, visibility=visibility)
    assert bool(res.converged)
    err = _relative_errors(res.params, FREE(prob.scene))
    valid = np.asarray(prob.gbuffer.mask)
    shadowed = valid & np.any(vis < 1, axis=0)
    assert (constrained & shadowed).sum() > 20  # shadowed pixels that the data still pin down
    assert err[constrained].max() < 1e-5
    clear = np.abs(np.log(np.maximum(sigma_ref, 1e-30) / 1e-3)) > 0.1
    np.testing.assert_array_equal(np.asarray(res.constrained)[clear], constrained[clear])
    np.testing.assert_array_equal(np.asarray(res.lit_images)[clear], lit_ref[clear])
    np.testing.assert_array_equal(np.asarray(res.visibility[0]), vis)
    if kind == "hard":
        one, dark = (np.zeros((h, w), bool) for _ in range(2))
        one[ONE_LIGHT], dark[DARK] = True, True
        assert np.all(lit_ref[one] == 1) and np.all(np.asarray(res.lit_images)[one] == 1)
        assert not np.any(np.asarray(res.constrained)[one | dark])
        # What one image of a grey light recovers: the image itself, and the differences of
        # kd between the colour channels (I_c = a kd_c + b with the offset b = ambient +
        # specular shared by the channels and a = Att I_d N.L known); not kd, ks, shininess.
        fitted = render_images(res.scene, res.gbuffer, visibility=res.visibility)
        np.testing.assert_allclose(np.asarray(fitted[2])[one], np.asarray(targets[2])[one],
                                   rtol=0, atol=1e-10)
        kd, kd_true = np.asarray(res.params[0])[one], np.asarray(prob.scene.material.kd)[one]
        np.testing.assert_allclose(np.diff(kd, axis=-1), np.diff(kd_true, axis=-1), rtol=0,
                                   atol=1e-8)
        assert err[one].min() > 0.1
        assert np.all(np.asarray(res.sigma_min)[dark] == 0)
        for fitted, start in zip(res.params, FREE(prob.initial), strict=True):
            np.testing.assert_array_equal(np.asarray(fitted)[dark], np.asarray(start)[dark])
    plain = fit_maps(prob.initial, prob.gbuffer, targets, free=FREE, throw=False)
    biased = _relative_errors(plain.params, FREE(prob.scene))
    assert np.median(biased[constrained & shadowed]) > 1e-2
    assert float(plain.data_cost) > 1e4 * float(res.data_cost)


@pytest.mark.slow
def test_maps_and_lights_recovered_with_visibility(x64):
    """The joint fit (light positions free, the Schur step) with a hard visibility."""
    prob = _problem(light_offset=0.2)
    n, (h, w) = LIGHTS, prob.gbuffer.shape
    vis = _visibility("hard", n, h, w)
    visibility = (jnp.asarray(vis),)
    targets = render_images(prob.scene, prob.gbuffer, visibility=visibility)
    res = fit_maps(prob.initial, prob.gbuffer, targets, free=FREE_LIGHTS, visibility=visibility)
    assert bool(res.converged) and int(res.global_iterations) > 0
    np.testing.assert_allclose(np.asarray(res.params[3]),
                               np.asarray(prob.scene.lights[0].position), rtol=0, atol=1e-7)
    sigma_ref, lit_ref = _ref_conditioning(prob, vis)
    constrained = (sigma_ref > 1e-3) & (lit_ref >= 4)
    assert _relative_errors(res.params[:3], FREE(prob.scene))[constrained].max() < 1e-5


# ------------------------------------------------------------------------------------------
# the Jacobian with V fixed
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_jacobian_with_visibility_matches_finite_differences(x64):
    """The comb JVPs' per-pixel blocks (kd, ks, shininess) and the light-position probes of a
    problem with a soft visibility (hard zeros in places) against central differences of the
    reference renderer with the same V held fixed."""
    prob = maps_test_problem(6, 6, 3, light_offset=0.3, seed=1)
    (h, w), n = prob.gbuffer.shape, 3
    vis = _visibility("soft", n, h, w)
    vis[0, :, :2] = 0.0
    visibility = (jnp.asarray(vis),)
    problem, tm, tg = _maps._build_problem(prob.initial, prob.gbuffer, prob.targets,
                                           FREE_LIGHTS, "per_light", visibility=visibility)
    r, jm, jp = _maps_jacobian._linearize(problem, tm, tg)
    start = [np.asarray(x, np.float64) for x in FREE(prob.initial)]
    positions = np.asarray(prob.initial.lights[0].position, np.float64)
    valid = np.asarray(prob.gbuffer.mask)
    want = np.where(valid[None, ..., None], _ref_images(prob, start, vis, positions), 0)
    np.testing.assert_allclose(np.asarray(r), np.moveaxis(want - np.asarray(prob.targets), -1,
                                                          1).reshape(3 * n, h, w),
                               rtol=1e-12, atol=1e-14)
    fd = np.where(valid[None, ..., None, None], _ref_jacobian(prob, start, vis, positions), 0)
    got = np.moveaxis(np.asarray(jm), 0, -1).reshape(n, 3, h, w, 5).transpose(0, 2, 3, 1, 4)
    np.testing.assert_allclose(got, fd, rtol=1e-6, atol=1e-9)
    assert np.abs(got[0][:, :2]).max() == 0  # V = 0: light 0 tells nothing there
    for t in range(3):  # probe t: coordinate t of every light; image j answers light j's
        step = 1e-6
        up, dn = positions.copy(), positions.copy()
        up[:, t] += step
        dn[:, t] -= step
        d = (_ref_images(prob, start, vis, up) - _ref_images(prob, start, vis, dn)) / (2 * step)
        d = np.moveaxis(np.where(valid[None, ..., None], d, 0), -1, 1).reshape(3 * n, h, w)
        np.testing.assert_allclose(np.asarray(jp[t]), d, rtol=1e-6, atol=1e-9)


# ------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bad, error, match", [
    (lambda v: v[0], TypeError, r"fit_maps: visibility: expected a tuple"),
    (lambda v: (v[0][:2],), ValueError,
     r"fit_maps: visibility\[0\]: expected shape \(3, 6, 6\) \(light module 0 has 3 lights\)"),
    (lambda v: (v[0] * 2,), ValueError, r"fit_maps: visibility\[0\]: values must lie in \[0, 1\]"),
    (lambda v: (v[0].at[1, 2, 3].set(jnp.nan),), ValueError,
     r"fit_maps: visibility\[0\]: values must lie in \[0, 1\]; found NaN"),
    (lambda v: (v[0], v[0]), ValueError, r"fit_maps: visibility: expected 1 entries"),
])
def test_bad_visibility_is_a_clear_error(x64, bad, error, match):
    prob = maps_test_problem(6, 6, 3, seed=1)
    good = (jnp.asarray(_visibility("soft", 3, 6, 6)),)
    with pytest.raises(error, match=match):
        fit_maps(prob.initial, prob.gbuffer, prob.targets, free=FREE, visibility=bad(good))
    with pytest.raises(error, match=match.replace("fit_maps", "map_conditioning")):
        _maps.map_conditioning(prob.scene, prob.gbuffer, free=FREE, visibility=bad(good))
