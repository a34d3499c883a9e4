"""The persistent compilation cache (difflight/_cache.py), through fresh processes.

Each test runs a small shade-and-fit script in new Python processes, with the cache folder under
``tmp_path`` (never the user's ~/.cache), and reads JAX's own cache statistics (its monitoring
events ``/jax/compilation_cache/compile_requests_use_cache`` and ``.../cache_hits``).
"""

import json
import os
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

import difflight as dl
import fitting

ROOT = Path(__file__).resolve().parent.parent

SCRIPT = r"""
import collections, json, sys
from jax import monitoring

events = collections.Counter()
monitoring.register_event_listener(lambda name, **kw: events.update([name]))

import numpy as np
import difflight as dl
import fitting

folder = dl.enable_compilation_cache()
gbuffer = dl.scenes.sphere_on_plane(12, 16)
scene = dl.scenes.demo_scene()
image = np.asarray(dl.shade(scene, gbuffer, nonfinite="mask"))
guess = dl.Scene(scene.lights, dl.Material(0.3, (0.5, 0.5, 0.5), 0.3, 10.0), 0.05)
result = fitting.fit(guess, fitting.Observation(gbuffer, image),
                     free=lambda s: (s.material.kd,), max_steps=8)
print(json.dumps({
    "folder": None if folder is None else str(folder),
    "requests": events["/jax/compilation_cache/compile_requests_use_cache"],
    "hits": events["/jax/compilation_cache/cache_hits"],
    "image": image.tobytes().hex(),
    "kd": np.asarray(result.scene.material.kd).tobytes().hex(),
}))
"""


def _run(cache) -> tuple[dict, str]:
    """Run SCRIPT in a fresh process with DIFFLIGHT_CACHE_DIR=cache; (its JSON, its stderr)."""
    env = dict(os.environ, DIFFLIGHT_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT),
               JAX_PLATFORMS="cpu")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True,
                          text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


@pytest.mark.slow
def test_cache_across_processes(tmp_path):
    """Off, cold, warm, then every entry corrupted: one test, so that pytest-xdist does not run
    the processes twice. (JAX's cache keys include the folder's path: entries do not move.)"""
    folder = tmp_path / "difflight"
    off, _ = _run("off")
    cold, _ = _run(folder)
    warm, _ = _run(folder)
    assert off["folder"] is None and off["hits"] == 0
    assert cold["folder"] == str(folder) and cold["requests"] > 5
    assert cold["hits"] < cold["requests"] // 2 and any(folder.iterdir())
    # Every program the second process needs comes from the cache (it needs fewer: the eager
    # constants made while tracing the solver programs that the first process exported) ...
    assert 0 < warm["requests"] <= cold["requests"] and warm["hits"] == warm["requests"]
    # ... and the numbers are the same, bit for bit, with and without it.
    for key in ("image", "kd"):
        assert off[key] == cold[key] == warm[key], key
    # Corrupt entries: a warning from JAX, a recompile, the same numbers.
    for entry in folder.iterdir():
        if entry.is_file():
            entry.write_bytes(b"not an executable" * 3)
    broken, err = _run(folder)
    assert "Error reading persistent compilation cache entry" in err
    assert broken["hits"] == 0
    for key in ("image", "kd"):
        assert broken[key] == off[key], key


def test_unwritable_folder_warns_and_disables(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("a file where the cache folder's parent should be")
    with pytest.warns(UserWarning, match="compilation cache off: cannot write to"):
        assert dl.enable_compilation_cache(blocker / "cache") is None


def test_cache_folder_from_environment(monkeypatch, tmp_path):
    from difflight import _cache

    monkeypatch.setenv("DIFFLIGHT_CACHE_DIR", str(tmp_path / "c"))
    assert _cache.cache_dir_from_env() == tmp_path / "c"
    monkeypatch.setenv("DIFFLIGHT_CACHE_DIR", "OFF")
    assert _cache.cache_dir_from_env() is None
    monkeypatch.delenv("DIFFLIGHT_CACHE_DIR")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    if sys.platform.startswith("linux"):
        assert _cache.cache_dir_from_env() == tmp_path / "xdg" / "difflight"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/path")  # the XDG spec: ignore relative
    if sys.platform.startswith("linux"):
        assert _cache.cache_dir_from_env() == Path.home() / ".cache" / "difflight"


# ---------------------------------------------------------------------------------------------
# Bucketed masked-pixel counts (fitting._problem.bucket_size): fewer programs, same fits
# ---------------------------------------------------------------------------------------------


def test_bucket_sizes_cover_every_count_with_little_padding():
    from fitting._problem import bucket_size, padded_index

    sizes = [bucket_size(n) for n in range(1, 1 << 15)]
    assert all(n <= s <= n + n / 8 for n, s in zip(range(1, 1 << 15), sizes, strict=True))
    assert len(set(sizes[16:])) <= 8 * 15  # eight sizes per octave above 16
    assert all(bucket_size(s) == s for s in set(sizes))  # a bucket size is its own bucket
    keep = np.array([3, 5, 9] + list(range(20, 40)))
    index = padded_index(keep)
    assert index.size == bucket_size(keep.size)
    np.testing.assert_array_equal(index[:keep.size], keep)
    assert set(index[keep.size:]) == {keep[-1]}


def _bucket_problem(mask_drop: int = 0):
    """A float64 problem on the 24 x 32 built-in scene, with noise, and ``mask_drop`` masked
    pixels fewer than the G-buffer's mask."""
    truth = dl.scenes.demo_scene()
    gb = dl.scenes.sphere_on_plane(24, 32)
    rng = np.random.default_rng(3)
    target = np.asarray(dl.shade(truth, gb, nonfinite="mask"))
    target = target + 0.01 * rng.standard_normal(target.shape)
    mask = np.asarray(gb.mask).copy()
    for idx in np.argwhere(mask)[:mask_drop]:
        mask[tuple(idx)] = False
    start = dl.Scene(truth.lights, dl.Material(0.2, (0.5, 0.5, 0.5), 0.3, 12.0),
                     truth.global_ambient)
    free = lambda s: (s.material.kd, s.material.ks, s.material.shininess,  # noqa: E731
                      s.lights[0].position)
    return start, fitting.Observation(gb, target, mask=mask), free


def test_padding_rows_are_exact_zeros(x64):
    """The padded problem's residual and Jacobian are the unpadded ones followed by zeros."""
    import equinox as eqx

    start, obs, free = _bucket_problem()
    plain = fitting.make_problem(start, obs, free, buckets=False)
    padded = fitting.make_problem(start, obs, free, buckets=True)
    n = plain.observations[0].target.shape[0]
    assert padded.observations[0].target.shape[0] == fitting._problem.bucket_size(n) > n
    assert padded.residual_count == plain.residual_count == obs.count
    u = plain.u0() + 0.05
    lin = eqx.filter_jit(lambda p, u: p.jacobian_and_residual(u))
    (jac, r), (jac_p, r_p) = ([np.asarray(a) for a in lin(p, u)] for p in (plain, padded))
    assert np.all(r_p[r.size:] == 0) and np.all(jac_p[r.size:] == 0)
    np.testing.assert_allclose(r_p[:r.size], r, rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(jac_p[:r.size], jac, rtol=1e-12, atol=1e-14)


@pytest.mark.slow
def test_bucketed_fit_equals_unpadded_fit(x64):
    """The same fit with and without the padding: equal to 1e-12 (relative) in every fitted
    value, standard error and the loss; the same number of steps."""
    start, obs, free = _bucket_problem()
    padded = fitting.fit(start, obs, free, buckets=True)
    plain = fitting.fit(start, obs, free, buckets=False)
    assert padded.success and plain.success and padded.steps == plain.steps
    np.testing.assert_allclose(padded.loss, plain.loss, rtol=1e-12)
    for a, b in zip(jax.tree.leaves((plain.parameters, plain.stderr)),
                    jax.tree.leaves((padded.parameters, padded.stderr)), strict=True):
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-12)
    assert padded.n_residuals == plain.n_residuals and padded.sigma == pytest.approx(
        plain.sigma, rel=1e-12)


@pytest.mark.slow
def test_new_mask_in_the_same_bucket_compiles_nothing():
    """In one process: a fit, then a fit with a mask a few pixels smaller (same bucket),
    another target and another tolerance: XLA compiles nothing the second time (JAX's
    ``backend_compile`` events), and nothing is traced again but the eager result code."""
    from jax import monitoring

    from fitting._problem import bucket_size

    start, obs, free = _bucket_problem()
    small_start, small, _ = _bucket_problem(mask_drop=3)
    assert small.count < obs.count
    assert bucket_size(small.count // 3) == bucket_size(obs.count // 3)
    fitting.fit(start, obs, free, max_steps=4, buckets=True)
    compiles = []
    listen = lambda event, start, end, **kw: compiles.append(event)  # noqa: E731
    monitoring.register_event_time_span_listener(listen)
    try:
        again = fitting.fit(small_start, fitting.Observation(
            small.gbuffer, 0.9 * np.asarray(obs.target),
            mask=np.asarray(small.scale)[..., 0] > 0),
            free, max_steps=4, rtol=1e-6, buckets=True)
    finally:
        monitoring.unregister_event_time_span_listener(listen)
    assert again.steps >= 1
    assert compiles.count("/jax/core/compile/backend_compile_duration") == 0, compiles


# ---------------------------------------------------------------------------------------------
# jacobian="auto" (the CLI's choice): one forward pass to trace on small problems
# ---------------------------------------------------------------------------------------------


def test_auto_jacobian_is_dense_for_small_and_grouped_for_large_problems(monkeypatch):
    from fitting import _problem

    start, obs, free = _bucket_problem()
    small = fitting.make_problem(start, obs, free, jacobian="auto")
    entries = small.observations[0].target.size * small.size
    assert small.jacobian_mode == "dense" and entries <= _problem.AUTO_DENSE_MAX
    monkeypatch.setattr(_problem, "AUTO_DENSE_MAX", entries - 1)
    assert fitting.make_problem(start, obs, free, jacobian="auto").jacobian_mode == "grouped"
    with pytest.raises(ValueError, match="jacobian: expected"):
        fitting.make_problem(start, obs, free, jacobian="fastest")


def test_dense_and_grouped_jacobians_agree(x64):
    """The one-pass Jacobian that "auto" picks is the grouped one, to rounding."""
    import equinox as eqx

    start, obs, free = _bucket_problem()
    lin = eqx.filter_jit(lambda p, u: p.jacobian_and_residual(u))
    grouped = fitting.make_problem(start, obs, free)
    dense = fitting.make_problem(start, obs, free, jacobian="auto")
    assert len(grouped.jacobian_groups) > 1 and dense.jacobian_mode == "dense"
    u = grouped.u0() + 0.05
    (jg, rg), (jd, rd) = ([np.asarray(a) for a in lin(p, u)] for p in (grouped, dense))
    np.testing.assert_array_equal(rd, rg)
    np.testing.assert_allclose(jd, jg, rtol=1e-12, atol=1e-12 * np.abs(jg).max())
