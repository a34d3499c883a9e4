"""L2 smoothness of fit_maps in float32 at sizes where lineax's CG broke down, the plain-JAX PCG
that replaced it, and the reporting of stalled / failed solves (fitting._maps, issue: smoothness
had no effect at 128 x 128 float32 and the solve reported converged=True).

References are independent of the solver: the neighbours' mean of the fitted values (the L2
optimum of a pixel without data), the true maps, and float64 dense/banded NumPy/SciPy solves.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from fitting import _maps_linalg, _maps_smooth, _maps_step
from fitting._maps import MapsRESULTS, fit_maps
from fitting._maps_problem import maps_test_problem

FREE = lambda s: (s.material.kd, s.material.ks, s.material.shininess)  # noqa: E731
WEIGHTS = (1e-6, 1e-6, 1e-9)  # kd, ks, shininess


@pytest.fixture
def fresh_jit():
    """Tests that monkeypatch solver internals must not reuse (or leave) compiled solves."""
    jax.clear_caches()
    yield
    jax.clear_caches()


def _never_lit(prob):
    n = np.asarray(prob.gbuffer.normal, np.float64)
    p = np.asarray(prob.gbuffer.position, np.float64)
    ndl = np.stack([np.sum(n * (lp - p), axis=-1)
                    for lp in np.asarray(prob.scene.lights[0].position, np.float64)])
    return np.asarray(prob.gbuffer.mask) & np.all(ndl <= 0, axis=0)


def _deviation_from_neighbour_mean(values, unlit, valid):
    """max over never-lit pixels and channels of |v - mean(valid 4-neighbours)| / |mean|."""
    h, w = valid.shape
    worst = 0.0
    for value in values:
        v = np.asarray(value, np.float64)
        for i, j in np.argwhere(unlit):
            nbrs = [v[a, b] for a, b in ((i, j + 1), (i, j - 1), (i + 1, j), (i - 1, j))
                    if 0 <= a < h and 0 <= b < w and valid[a, b]]
            mean = np.mean(nbrs, axis=0)
            worst = max(worst, float(np.max(np.abs(v[i, j] - mean) / np.abs(mean))))
    return worst


# ------------------------------------------------------------------------------------------
# the PCG
# ------------------------------------------------------------------------------------------


def test_pcg_survives_where_lineax_cg_broke_down():
    """float32, n = 100,000 unknowns, a 1-D Laplacian plus a small shift with the Jacobi
    preconditioner: p^T A p / p^T M p is about 1 < 200 eps n = 2.4, the regime in which
    lineax.CG (0.1.1) returns NaN at its first step. Reference: float64 banded solve."""
    n = 100_000
    rng = np.random.default_rng(0)
    shift = 1e-2
    b = rng.standard_normal(n)
    band = np.zeros((3, n))
    band[0, 1:] = -1.0
    band[1] = 2.0 + shift
    band[2, :-1] = -1.0
    ref = scipy.linalg.solve_banded((1, 1), band, b)

    def matvec(x):
        return (2.0 + shift) * x - jnp.pad(x[1:], (0, 1)) - jnp.pad(x[:-1], (1, 0))

    out = jax.jit(lambda v: _maps_linalg.pcg(matvec, lambda r: r / (2.0 + shift), v,
                                             rtol=jnp.float32(1e-5), max_steps=400))(
        jnp.asarray(b, jnp.float32))
    assert not bool(out.breakdown)
    x = np.asarray(out.x, np.float64)
    assert np.all(np.isfinite(x))
    assert np.max(np.abs(x - ref)) < 1e-3 * np.max(np.abs(ref))


def test_pcg_pytree_matches_dense_solve_and_scales(x64):
    """A (maps, globals) pytree system, block-Jacobi preconditioned, against numpy.linalg.solve;
    a right-hand side scaled by 1e-30 gives the solution scaled by 1e-30 (no underflow)."""
    rng = np.random.default_rng(1)
    k, h, w, g = 2, 3, 4, 2
    n = k * h * w + g
    q = rng.standard_normal((n, n))
    a = q @ q.T + n * np.eye(n)
    b = rng.standard_normal(n)
    split = lambda v: (jnp.asarray(v[:-g].reshape(k, h, w)), jnp.asarray(v[-g:]))  # noqa: E731
    join = lambda t: jnp.concatenate([t[0].reshape(-1), t[1]])  # noqa: E731
    matvec = lambda t: split(jnp.asarray(a) @ join(t))  # noqa: E731
    precond = lambda t: split(join(t) / jnp.asarray(np.diag(a)))  # noqa: E731
    ref = np.linalg.solve(a, b)
    for scale in (1.0, 1e-30):
        out = _maps_linalg.pcg(matvec, precond, split(b * scale), rtol=jnp.asarray(1e-12),
                               max_steps=200)
        assert bool(out.converged) and not bool(out.breakdown)
        np.testing.assert_allclose(np.asarray(join(out.x)) / scale, ref, rtol=1e-8, atol=1e-10)
    zero = _maps_linalg.pcg(matvec, precond, split(np.zeros(n)), rtol=jnp.asarray(1e-6),
                            max_steps=10)
    assert bool(zero.converged) and np.all(np.asarray(join(zero.x)) == 0)


# ------------------------------------------------------------------------------------------
# the regression: L2 smoothness in float32 where lineax's CG broke down
# ------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_l2_smoothness_fills_never_lit_pixels_in_float32_at_96(x32):
    """96 x 96 x 8 float32 is the smallest of the sizes tried (64, 80, 96, 112, 128) at which the
    smoothness used to have no effect at all (10 iterations, every CG solve NaN, params equal
    to the fit without smoothness, converged=True); at 80 every solve after the first few was
    NaN and it ended at max_steps, at 64 3 of 72 solves were NaN. Now the never-lit pixels take
    their neighbours' mean (to float32's resolution of the cost F: the last change of a
    never-lit pixel that F can see is ~4 eps F) and the lit ones still follow their data."""
    prob = maps_test_problem(96, 96, 8, seed=3)
    unlit = _never_lit(prob)
    valid = np.asarray(prob.gbuffer.mask)
    assert unlit.sum() >= 20
    # a random start, so that the never-lit pixels do not start harmonic
    rng = np.random.default_rng(5)
    maps = [jnp.asarray(rng.uniform(lo, hi, np.shape(x)), jnp.float32) for x, (lo, hi) in
            zip(FREE(prob.initial), ((0.2, 0.8), (0.1, 0.6), (5.0, 40.0)), strict=True)]
    initial = eqx.tree_at(FREE, prob.initial, tuple(maps))
    start = _deviation_from_neighbour_mean(maps, unlit, valid)
    res = fit_maps(initial, prob.gbuffer, prob.targets, free=FREE, smoothness=WEIGHTS,
                   max_steps=300)
    assert res.params[0].dtype == jnp.float32
    assert bool(res.converged) and res.result == MapsRESULTS.successful and res.message == ""
    assert int(res.iterations) > 10
    dev = _deviation_from_neighbour_mean(res.params, unlit, valid)
    assert start > 0.3  # the start is far from harmonic, so the check below means something
    assert dev < 3e-3, dev
    truth = [np.asarray(t, np.float64) for t in FREE(prob.scene)]
    err = np.max(np.concatenate([np.abs(np.asarray(a, np.float64) - t) / np.abs(t)
                                 for a, t in zip(res.params, truth, strict=True)], -1), -1)
    lit = valid & (np.asarray(res.lit_images) >= 4) & np.asarray(res.constrained)
    assert np.median(err[lit]) < 1e-2


# ------------------------------------------------------------------------------------------
# stalled and failed solves are not "converged"
# ------------------------------------------------------------------------------------------


def _small():
    return maps_test_problem(20, 20, 4, seed=3)


@pytest.mark.slow
def test_nonfinite_separable_steps_stall_not_converge(x32, fresh_jit, monkeypatch):
    """Every per-pixel step NaN (the arrow solve patched): all steps are rejected, the damping
    runs to its cap; that used to count as converged."""
    real = _maps_step.arrow_apply
    monkeypatch.setattr(_maps_step, "arrow_apply", lambda f, rp, rg: jax.tree_util.tree_map(
        lambda v: v * jnp.nan, real(f, rp, rg)))
    prob = _small()
    res = fit_maps(prob.initial, prob.gbuffer, prob.targets, free=FREE, init="given",
                   max_steps=100, throw=False)
    assert not bool(res.converged)
    assert res.result == MapsRESULTS.stalled and "stalled" in res.message
    assert int(res.n_unconverged) > 0
    assert int(res.iterations) < 100  # stopped by the cap, not by max_steps
    for fitted, start in zip(res.params, FREE(prob.initial), strict=True):  # nothing accepted
        np.testing.assert_allclose(np.asarray(fitted), np.asarray(start), rtol=1e-3)
    with pytest.raises(Exception, match="stalled"):
        jax.block_until_ready(fit_maps(prob.initial, prob.gbuffer, prob.targets, free=FREE,
                                       init="given", max_steps=100).params)


@pytest.mark.slow
def test_nonfinite_coupled_solve_fails_not_converges(x32, fresh_jit, monkeypatch):
    """The smoothness-coupled CG solve returning NaN (the bug's symptom, forced): the solve
    stops at once with linear_solve_failed, converged=False, and throw=True names the cause."""
    real = _maps_smooth.pcg
    monkeypatch.setattr(_maps_smooth, "pcg", lambda *a, **k: real(*a, **k)._replace(
        x=jax.tree_util.tree_map(lambda v: v * jnp.nan, real(*a, **k).x)))
    prob = _small()
    kw = dict(free=FREE, smoothness=WEIGHTS, max_steps=100)
    res = fit_maps(prob.initial, prob.gbuffer, prob.targets, throw=False, **kw)
    assert not bool(res.converged)
    assert res.result == MapsRESULTS.linear_solve_failed and "linear solve" in res.message
    assert np.all(np.isfinite(np.asarray(res.params[0])))
    with pytest.raises(Exception, match="linear solve"):
        jax.block_until_ready(fit_maps(prob.initial, prob.gbuffer, prob.targets, **kw).params)

