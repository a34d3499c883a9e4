"""Tests of the per-pixel material-maps fit (fitting._maps, issue 8).

Small problems (32 x 32, 4 images) in float64 through the x64 fixture (conftest.py). The
references are independent of the library: the true maps of the built-in problem, the test
suite's NumPy renderer (``reference.shade_reference``) with finite differences for the
per-pixel Jacobians, a dense ``jax.jacfwd`` Jacobian for the block structure, NumPy dense
solves for the linear algebra, and ``scipy.optimize.least_squares`` per pixel for the noisy case.
"""

from __future__ import annotations

import functools
import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference
import scipy.optimize

from fitting import _maps, _maps_jacobian, _maps_linalg
from fitting._maps import fit_maps, map_conditioning, render_images
from fitting._maps_problem import maps_test_problem

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
FREE = lambda s: (s.material.kd, s.material.ks, s.material.shininess)  # noqa: E731
FREE_LIGHTS = lambda s: (s.material.kd, s.material.ks, s.material.shininess,  # noqa: E731
                         s.lights[0].position)


@functools.cache
def _problem(size=32, lights=4, light_offset=0.0, noise=0.0):
    """The built-in problem (cached: only call it with float64 on, as all tests here do)."""
    return maps_test_problem(size, size, lights, light_offset=light_offset, noise=noise, seed=3)


# ------------------------------------------------------------------------------------------
# independent references
# ------------------------------------------------------------------------------------------


def _ref_scene(prob, kd, ks, ns, position):
    """The reference renderer's dict for one light at ``position``."""
    light = prob.scene.lights[0]
    return {
        "lights": [{"type": "point", "position": np.asarray(position, np.float64),
                    "ambient": np.asarray(light.ambient[0]), "diffuse":
                    np.asarray(light.diffuse[0]), "specular": np.asarray(light.specular[0]),
                    "attenuation": np.asarray(light.attenuation[0])}],
        "material": {"ka": float(prob.scene.material.ka), "kd": kd, "ks": ks, "shininess": ns},
        "global_ambient": np.asarray(prob.scene.global_ambient),
        "fog": None, "specular": prob.scene.specular,
    }


def _ref_gbuffer(prob, index=None):
    g = {"normal": np.asarray(prob.gbuffer.normal), "position": np.asarray(prob.gbuffer.position),
         "mask": np.asarray(prob.gbuffer.mask)}
    if index is not None:
        g = {k: v[index][None] for k, v in g.items()}
    return g


def _ref_images(prob, params, gbuffer=None, positions=None):
    """(n, ..., 3) images of the reference renderer, one per light."""
    kd, ks, ns = params
    gbuffer = _ref_gbuffer(prob) if gbuffer is None else gbuffer
    positions = np.asarray(prob.scene.lights[0].position) if positions is None else positions
    return np.stack([reference.shade_reference(_ref_scene(prob, kd, ks, ns, p), gbuffer)
                     for p in positions])


def _ref_conditioning(prob):
    """Per-pixel sigma_min of the relative Jacobian and lit-image count at the truth, from
    central finite differences of the reference renderer (one perturbation per channel, at all
    pixels at once: the pixels are independent)."""
    truth = [np.asarray(x, np.float64) for x in FREE(prob.scene)]
    chans = [(0, 0), (0, 1), (0, 2), (1, 0), (2, 0)]
    cols = []
    for leaf, c in chans:
        scale = np.maximum(np.abs(truth[leaf][..., c]), 1e-2)
        h = 1e-6 * scale
        up = [t.copy() for t in truth]
        dn = [t.copy() for t in truth]
        up[leaf][..., c] += h
        dn[leaf][..., c] -= h
        d = (_ref_images(prob, up) - _ref_images(prob, dn)) / (2 * h)[None, ..., None]
        cols.append(d * scale[None, ..., None])  # relative-change sensitivity
    jac = np.stack(cols, axis=-1)  # (n, H, W, 3, 5)
    return reference.pixel_conditioning(jac, prob.gbuffer.mask)


def _never_lit(prob):
    """Pixels in the mask with N.L <= 0 for every light (NumPy, from the G-buffer)."""
    n = np.asarray(prob.gbuffer.normal)
    p = np.asarray(prob.gbuffer.position)
    ndl = np.stack([np.sum(n * (lp - p), axis=-1) for lp in np.asarray(
        prob.scene.lights[0].position)])
    return np.asarray(prob.gbuffer.mask) & np.all(ndl <= 0, axis=0)


def _relative_errors(params, truth):
    return np.max(np.concatenate([np.abs(np.asarray(a) - np.asarray(b)) / np.abs(np.asarray(b))
                                  for a, b in zip(params, truth, strict=True)], -1), -1)


# ------------------------------------------------------------------------------------------
# structure and linear algebra
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_block_jacobian_and_global_blocks_match_dense_jacobian(x64):
    """The K comb JVPs give exactly each pixel's block (and zeros elsewhere), and the
    probe-based global couplings C, B, J_g^T r and J_g dg match a dense jax.jacfwd."""
    prob = maps_test_problem(6, 6, 3, light_offset=0.3, seed=1)
    problem, tm, tg = _maps._build_problem(prob.initial, prob.gbuffer, prob.targets,
                                           FREE_LIGHTS, "per_light")
    r, jm, jp = _maps_jacobian._linearize(problem, tm, tg)
    k, h, w = tm.shape
    g = tg.shape[0]
    assert g == 9 and len(problem.probes) == 3  # one probe per coordinate, not per light

    def flat(x):
        return problem.residual(x[:k * h * w].reshape(k, h, w), x[k * h * w:]).reshape(-1)

    dense = np.asarray(jax.jacfwd(flat)(jnp.concatenate([tm.reshape(-1), tg])))
    rows = r.shape[0]
    jm_dense = dense[:, :k * h * w].reshape(rows, h, w, k, h, w)
    expected = np.zeros_like(jm_dense)
    for kk in range(k):
        for i in range(h):
            for j in range(w):
                expected[:, i, j, kk, i, j] = np.asarray(jm)[kk, :, i, j]
    np.testing.assert_allclose(jm_dense, expected, rtol=0, atol=1e-12)

    jg = dense[:, k * h * w:].reshape(rows, h, w, g)
    blocks = _maps_jacobian._global_blocks(problem, jm, jp, r)
    np.testing.assert_allclose(blocks.c, np.einsum("krhw,rhwg->kghw", np.asarray(jm), jg),
                               rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(blocks.b, np.einsum("rhwg,rhwj->gj", jg, jg), rtol=1e-10)
    np.testing.assert_allclose(blocks.grad, np.einsum("rhwg,rhw->g", jg, np.asarray(r)),
                               rtol=1e-10, atol=1e-13)
    dg = np.random.default_rng(0).standard_normal(g)
    np.testing.assert_allclose(_maps_jacobian._global_apply(problem, jp, jnp.asarray(dg)),
                               np.einsum("rhwg,g->rhw", jg, dg), rtol=1e-10, atol=1e-13)


def test_arrow_solve_matches_dense_solve(x64):
    """Schur-complement solve of the block-arrow system against numpy.linalg.solve."""
    rng = np.random.default_rng(0)
    k, g, h, w = 5, 4, 3, 2
    x = rng.standard_normal((h, w, 9, k))
    a = np.einsum("hwrk,hwrl->klhw", x, x) + 0.1 * np.eye(k)[:, :, None, None]
    c = rng.standard_normal((k, g, h, w))
    b = 50.0 * np.eye(g) + 0.1 * rng.standard_normal((g, g))
    b = b @ b.T
    rhs_p, rhs_g = rng.standard_normal((k, h, w)), rng.standard_normal(g)
    xp, xg = _maps_linalg.arrow_solve(*(jnp.asarray(v) for v in (a, c, b, rhs_p, rhs_g)))
    n = k * h * w
    dense = np.zeros((n + g, n + g))
    for i in range(h):
        for j in range(w):
            idx = [kk * h * w + i * w + j for kk in range(k)]
            dense[np.ix_(idx, idx)] = a[:, :, i, j]
            dense[np.ix_(idx, range(n, n + g))] = c[:, :, i, j]
    dense[n:, :n] = dense[:n, n:].T
    dense[n:, n:] = b
    ref = np.linalg.solve(dense, np.concatenate([rhs_p.reshape(-1), rhs_g]))
    np.testing.assert_allclose(np.asarray(xp).reshape(-1), ref[:n], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(xg, ref[n:], rtol=1e-10, atol=1e-12)


def test_extreme_eigenvalues_match_numpy(x64):
    rng = np.random.default_rng(1)
    x = rng.standard_normal((4, 3, 12, 5)) * np.array([1, 1, 1e-2, 1, 3])
    a = np.einsum("hwrk,hwrl->hwkl", x, x)
    a[0, 0] = 0.0  # a pixel nothing reaches
    lo, hi = _maps_linalg.extreme_eigenvalues(jnp.asarray(np.moveaxis(a, (2, 3), (0, 1))))
    ev = np.linalg.eigvalsh(a)
    np.testing.assert_allclose(lo, ev[..., 0], rtol=1e-6, atol=1e-14)
    np.testing.assert_allclose(hi, ev[..., -1], rtol=1e-6)


# ------------------------------------------------------------------------------------------
# the must-show fits
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_maps_recovered_to_1e_5_in_float64(x64):
    prob = _problem()
    sigma_ref, lit_ref = _ref_conditioning(prob)
    constrained = (sigma_ref > 1e-3) & (lit_ref >= 4)
    assert constrained.sum() > 100
    res = fit_maps(prob.initial, prob.gbuffer, prob.targets, free=FREE)
    assert bool(res.converged)
    err = _relative_errors(res.params, FREE(prob.scene))
    assert err[constrained].max() < 1e-5
    # The reported conditioning agrees with the finite-difference reference (away from the
    # threshold, where the two estimates may round to different sides).
    sigma = np.asarray(res.sigma_min)
    ok = np.asarray(prob.gbuffer.mask) & (sigma_ref > 1e-2)
    np.testing.assert_allclose(sigma[ok], sigma_ref[ok], rtol=1e-3)
    clear = np.abs(np.log(np.maximum(sigma_ref, 1e-30) / 1e-3)) > 0.1
    np.testing.assert_array_equal(np.asarray(res.constrained)[clear], constrained[clear])
    np.testing.assert_array_equal(np.asarray(res.lit_images)[clear], lit_ref[clear])


@pytest.mark.slow
def test_never_lit_pixels_flagged_and_smoothness_fills_them(x64):
    prob = _problem()
    unlit = _never_lit(prob)
    assert 3 <= unlit.sum() < 50
    res = fit_maps(prob.initial, prob.gbuffer, prob.targets, free=FREE)
    assert np.all(np.asarray(res.sigma_min)[unlit] == 0)
    assert not np.any(np.asarray(res.constrained)[unlit])
    assert np.all(np.asarray(res.lit_images)[unlit] == 0)
    for fitted, start in zip(res.params, FREE(prob.initial), strict=True):  # untouched
        np.testing.assert_array_equal(np.asarray(fitted)[unlit], np.asarray(start)[unlit])

    weights = (1e-6, 1e-6, 1e-9)  # kd, ks, shininess (shininess differences are ~30x larger)
    smooth = fit_maps(prob.initial, prob.gbuffer, prob.targets, free=FREE, smoothness=weights,
                      max_steps=600)
    assert bool(smooth.converged)
    assert not np.any(np.asarray(smooth.constrained)[unlit])
    valid = np.asarray(prob.gbuffer.mask)
    h, w = valid.shape
    for value in smooth.params:
        v = np.asarray(value)
        for i, j in np.argwhere(unlit):
            nbrs = [v[a, b] for a, b in ((i, j + 1), (i, j - 1), (i + 1, j), (i - 1, j))
                    if 0 <= a < h and 0 <= b < w and valid[a, b]]
            # the L2 smoothness optimum of a pixel without data: the mean of its neighbours
            np.testing.assert_allclose(v[i, j], np.mean(nbrs, axis=0), rtol=1e-7)
    # ... and the lit, constrained pixels still follow their data
    sigma_ref, lit_ref = _ref_conditioning(prob)
    constrained = (sigma_ref > 1e-3) & (lit_ref >= 4)
    err = _relative_errors(smooth.params, FREE(prob.scene))
    assert np.median(err[constrained]) < 1e-2


@pytest.mark.slow
def test_prior_and_tv_options(x64):
    """A prior pulls pixels without data exactly to the prior and leaves the others to their
    data; TV smoothness lowers the total cost F with every iteration (it converges slowly:
    see the module docstring)."""
    prob = _problem()
    unlit = _never_lit(prob)
    prior = (np.full(prob.gbuffer.shape + (3,), 0.33), None, None)
    res = fit_maps(prob.initial, prob.gbuffer, prob.targets, free=FREE, prior=prior,
                   prior_weight=(1e-6, 0.0, 0.0))
    np.testing.assert_allclose(np.asarray(res.params[0])[unlit], 0.33, rtol=1e-9)
    constrained = np.asarray(res.constrained)
    err = _relative_errors(res.params, FREE(prob.scene))
    assert np.median(err[constrained]) < 1e-4

    def tv(steps):
        return float(fit_maps(prob.initial, prob.gbuffer, prob.targets, free=FREE,
                              smoothness=(1e-4, 0, 0), smoothness_kind="tv", max_steps=steps,
                              throw=False, init="given").cost)

    costs = [tv(n) for n in (1, 10, 40)]
    assert costs[0] > costs[1] > costs[2]


@pytest.mark.slow
def test_joint_maps_and_lights_recovered(x64):
    prob = _problem(light_offset=0.2)
    true_pos = np.asarray(prob.scene.lights[0].position)
    start_err = np.abs(np.asarray(prob.initial.lights[0].position) - true_pos).max()
    assert start_err > 0.1
    res = fit_maps(prob.initial, prob.gbuffer, prob.targets, free=FREE_LIGHTS)
    assert bool(res.converged) and int(res.global_iterations) > 0
    np.testing.assert_allclose(np.asarray(res.params[3]), true_pos, rtol=0, atol=1e-7)
    sigma_ref, lit_ref = _ref_conditioning(prob)
    constrained = (sigma_ref > 1e-3) & (lit_ref >= 4)
    err = _relative_errors(res.params[:3], FREE(prob.scene))
    assert err[constrained].max() < 1e-5
    # the fitted scene's lights are the fitted positions
    np.testing.assert_array_equal(np.asarray(res.scene.lights[0].position),
                                  np.asarray(res.params[3]))


@pytest.mark.slow
def test_noisy_fit_no_worse_than_per_pixel_least_squares(x64):
    """With noise, every pixel's fit is the float64 least-squares optimum of its own data:
    compared with scipy.optimize.least_squares per pixel (bounded, started at the truth),
    on the reference renderer, for a spread of constrained pixels."""
    prob = _problem(noise=0.01)
    sigma_ref, lit_ref = _ref_conditioning(_problem())
    constrained = (sigma_ref > 1e-2) & (lit_ref >= 4)
    res = fit_maps(prob.initial, prob.gbuffer, prob.targets, free=FREE)
    fitted = [np.asarray(p) for p in res.params]
    truth = [np.asarray(p) for p in FREE(prob.scene)]
    targets = np.asarray(prob.targets)
    pixels = np.argwhere(constrained)
    pixels = pixels[np.linspace(0, len(pixels) - 1, 8).astype(int)]
    for i, j in pixels:
        g = _ref_gbuffer(prob, (i, j))

        def residual(x, g=g, i=i, j=j):
            img = _ref_images(prob, (x[None, :3], x[None, 3:4], x[None, 4:5]), gbuffer=g)
            return (img[:, 0] - targets[:, i, j]).reshape(-1)

        x_true = np.concatenate([t[i, j] for t in truth])
        opt = scipy.optimize.least_squares(residual, x_true, bounds=(
            [0, 0, 0, 0, 1], [1, 1, 1, np.inf, np.inf]), method="trf", xtol=1e-15, ftol=1e-15,
            gtol=1e-15, x_scale=np.maximum(np.abs(x_true), 0.1))
        x_ours = np.concatenate([f[i, j] for f in fitted])
        ours = np.sum(residual(x_ours) ** 2)
        best = np.sum(opt.fun**2)
        assert ours <= best * (1 + 1e-9) + 1e-15, (i, j, ours, best)
        np.testing.assert_allclose(x_ours, opt.x, rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_free_albedo_from_the_gbuffer(x64):
    """free=lambda s, g: (g.albedo, ...) fits the G-buffer's albedo instead of material.kd."""
    import difflight as dl

    prob = _problem()
    kd = np.asarray(prob.scene.material.kd)
    gb = dl.GBuffer(prob.gbuffer.normal, prob.gbuffer.position, albedo=np.full(kd.shape, 0.5),
                    mask=prob.gbuffer.mask)
    mat = prob.initial.material
    scene = dl.Scene(prob.initial.lights, dl.Material(mat.ka, None, mat.ks, mat.shininess),
                     prob.initial.global_ambient)
    res = fit_maps(scene, gb, prob.targets,
                   free=lambda s, g: (g.albedo, s.material.ks, s.material.shininess))
    assert res.scene.material.kd is None
    sigma_ref, lit_ref = _ref_conditioning(prob)
    constrained = (sigma_ref > 1e-3) & (lit_ref >= 4)
    err = np.abs(np.asarray(res.gbuffer.albedo) - kd) / kd
    assert err.max(-1)[constrained].max() < 1e-5


def test_render_images_per_light_matches_reference(x64):
    prob = _problem()
    images = np.asarray(render_images(prob.scene, prob.gbuffer))
    ref = _ref_images(prob, [np.asarray(x) for x in FREE(prob.scene)])
    np.testing.assert_allclose(images, ref, rtol=1e-10, atol=1e-12)
    assert images.shape == (4, 32, 32, 3)


@pytest.mark.slow
def test_combined_image_kd_only(x64):
    """images="combined": one image with all lights; kd alone (ks, shininess known) is then a
    linear, exactly determined problem at every lit pixel, and is recovered there."""
    import equinox as eqx

    import difflight as dl

    prob = _problem()
    truth = prob.scene
    target = dl.shade(truth, prob.gbuffer)
    np.testing.assert_array_equal(render_images(truth, prob.gbuffer, "combined")[0], target)
    start = eqx.tree_at(lambda s: s.material.kd, truth, jnp.full(target.shape, 0.5))
    res = fit_maps(start, prob.gbuffer, target, free=lambda s: s.material.kd, images="combined")
    lit = np.asarray(prob.gbuffer.mask) & ~_never_lit(prob)
    kd = np.asarray(truth.material.kd)
    np.testing.assert_allclose(np.asarray(res.params[0])[lit], kd[lit], rtol=1e-9)
    assert not np.any(np.asarray(res.constrained)[_never_lit(prob)])


# ------------------------------------------------------------------------------------------
# bad input
# ------------------------------------------------------------------------------------------


def test_bad_input_is_rejected(x64):
    prob = _problem()
    s, g, t = prob.initial, prob.gbuffer, prob.targets
    with pytest.raises(TypeError, match="scene"):
        fit_maps("scene", g, t, free=FREE)
    with pytest.raises(TypeError, match="gbuffer"):
        fit_maps(s, "gbuffer", t, free=FREE)
    with pytest.raises(ValueError, match="targets"):
        fit_maps(s, g, t[:3], free=FREE)
    with pytest.raises(ValueError, match="targets"):
        fit_maps(s, g, np.where(np.ones_like(t, bool), np.nan, t), free=FREE)
    with pytest.raises(ValueError, match="images"):
        fit_maps(s, g, t, free=FREE, images="all")
    with pytest.raises(ValueError, match="per-pixel map"):
        fit_maps(s, g, t, free=lambda s: s.lights[0].position)
    with pytest.raises(TypeError, match="free"):
        fit_maps(s, g, t, free="kd")
    with pytest.raises(TypeError, match="free"):
        fit_maps(s, g, t, free=lambda s: s.material.kd * 2)
    with pytest.raises(ValueError, match="twice"):
        fit_maps(s, g, t, free=lambda s: (s.material.kd, s.material.kd))
    with pytest.raises(ValueError, match="smoothness_kind"):
        fit_maps(s, g, t, free=FREE, smoothness=1.0, smoothness_kind="l1")
    with pytest.raises(ValueError, match="smoothness"):
        fit_maps(s, g, t, free=FREE, smoothness=-1.0)
    with pytest.raises(ValueError, match="prior_weight"):
        fit_maps(s, g, t, free=FREE, prior_weight=(1.0, 2.0))
    with pytest.raises(ValueError, match="max_steps"):
        fit_maps(s, g, t, free=FREE, max_steps=0)
    with pytest.raises(ValueError, match="shininess_grid"):
        fit_maps(s, g, t, free=FREE, shininess_grid=(0.5, 2.0))
    with pytest.raises(TypeError, match="scene"):
        map_conditioning(None, g, free=FREE)


@pytest.mark.slow
def test_throw_on_max_steps(x64):
    prob = _problem()
    with pytest.raises(Exception, match="max_steps"):
        jax.block_until_ready(fit_maps(prob.initial, prob.gbuffer, prob.targets, free=FREE,
                                       max_steps=1, init="given").params)
    res = fit_maps(prob.initial, prob.gbuffer, prob.targets, free=FREE, max_steps=1,
                   init="given", throw=False)
    assert not bool(res.converged) and int(res.n_unconverged) > 0


# ------------------------------------------------------------------------------------------
# the benchmark script
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_benchmark_quick(tmp_path):
    """benchmarks/maps.py --quick runs and its numbers say what the full run claims."""
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, "benchmarks", "maps.py"), "--quick", "--out",
         str(tmp_path)], capture_output=True, text=True, timeout=900, cwd=ROOT,
        env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert out.returncode == 0, out.stderr[-3000:]
    data = json.loads((tmp_path / "maps.json").read_text())
    rows = {r["method"].split(" (")[0]: r for r in data["rows"]}
    assert rows["fit_maps"]["error"] < 1e-3 and rows["fit_maps"]["converged"]
    assert rows["fit_maps to 0.001"]["error"] < 1e-3
    joint = rows["joint"]
    assert joint["error"] < 1e-3 and joint["light_error"] < 1e-4 < joint["light_error_start"]
    assert rows["adam"]["error"] > rows["fit_maps"]["error"]
    # optimistix LM rows: the constant-maps start and both linear solvers from fit_maps' start.
    optx_rows = [r for r in data["rows"] if r["method"].startswith("optimistix LM")]
    assert len(optx_rows) == 3
    assert {"lx.LSMR" in r["method"] for r in optx_rows} == {True, False}
    for r in optx_rows:
        assert r["iterations"] >= r["accepted"] >= 1
        assert np.isfinite(r["error"]) and r["error"] > rows["fit_maps"]["error"]
        # the time budget: 10x fit_maps' time to the target, unless it stopped or got there
        budget = 10 * rows["fit_maps to 0.001"]["wall_s"]
        assert r["stopped"] or r["converged"] or r["wall_s"] >= budget
        if "lx.LSMR" in r["method"]:
            assert r["result"] == "", r["result"]  # LSMR never reports a failed step
    assert (tmp_path / "maps.md").read_text().startswith("# Per-pixel material maps")
