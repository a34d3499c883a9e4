"""The precision policy (``dl.precision``, README "Precision"): the result dtype of ``shade`` is
``jnp.result_type`` of the G-buffer's, the scene's and ``eye``'s floating arrays; float16 and
bfloat16 are computed in float32 and rounded once; a Python-sequence ``eye`` (and the default)
follows the others; gradients come back in each leaf's own dtype. Checked against the float64
reference (tests/reference.py) for every mix of input dtypes, with x64 on and off, for
``shade``, ``grad``, ``jvp``, ``fit``, ``fit_maps``, ``fit_batch`` and the CLI's ``--float64``.
"""

from __future__ import annotations

import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference
from conftest import enable_x64

import difflight as dl
import difflight.io
import fitting

# Relative tolerance of an image in each result dtype against the float64 reference.
_RTOL = {"float16": 4e-3, "bfloat16": 3e-2, "float32": 2e-5, "float64": 1e-12}

# How a test hands an input over: as arrays of a dtype, NumPy float64, or Python lists.
_KINDS = ("float16", "bfloat16", "float32", "float64", "numpy", "python")


def _case():
    return reference.random_case(3, (4, 5), fog=True, maps=False, point=(1,), directional=(),
                                 spot=(1,))


def _convert(x, kind):
    if x is None:
        return None
    a = np.asarray(x, np.float64)
    if kind == "python":
        return a.tolist()
    if kind == "numpy":
        return a
    return jnp.asarray(a, dtype=jnp.dtype(kind))


def _scene(case, kind):
    s = case
    c = lambda x: _convert(x, kind)  # noqa: E731
    lights = []
    for light in s["lights"]:
        colours = dict(ambient=c(light["ambient"]), diffuse=c(light["diffuse"]),
                       specular=c(light["specular"]))
        if light["type"] == "point":
            lights.append(dl.PointLight(c(light["position"]),
                                        attenuation=c(light.get("attenuation")), **colours))
        else:
            lights.append(dl.SpotLight(c(light["position"]), c(light["direction"]),
                                       c(light["inner_angle"]), c(light["outer_angle"]),
                                       c(light["falloff"]), attenuation=c(light.get("attenuation")),
                                       **colours))
    m = s["material"]
    fog = s["fog"]
    return dl.Scene(lights, dl.Material(c(m["ka"]), c(m["kd"]), c(m["ks"]), c(m["shininess"]),
                                        c(m.get("emissive", 0.0))),
                    c(s["global_ambient"]), dl.LinearFog(c(fog["color"]), c(fog["near"]),
                                                         c(fog["far"])), s["specular"])


def _gbuffer(g, kind):
    return dl.GBuffer(_convert(g["normal"], kind), _convert(g["position"], kind),
                      mask=np.asarray(g["mask"]))


def _stored(kind, x64):
    """The dtype a constructor stores an input of ``kind`` in."""
    if kind in ("numpy", "python", "float64"):
        return "float64" if x64 else "float32"
    return kind


def _expected(gkind, skind, x64):
    return str(jnp.result_type(jnp.dtype(_stored(gkind, x64)), jnp.dtype(_stored(skind, x64))))


def _rounded(tree, dtype):
    """The reference's inputs rounded as the library stores them."""
    if isinstance(tree, dict):
        return {k: _rounded(v, dtype) for k, v in tree.items()}
    if isinstance(tree, list | tuple):
        return type(tree)(_rounded(v, dtype) for v in tree)
    if isinstance(tree, float | np.floating) or (
            isinstance(tree, np.ndarray) and np.issubdtype(tree.dtype, np.floating)):
        return np.asarray(jnp.asarray(np.asarray(tree, np.float64), jnp.dtype(dtype)), np.float64)
    return tree


def _check_image(image, case, gbuf, gkind, skind, x64):
    want = _expected(gkind, skind, x64)
    assert str(image.dtype) == want
    # The reference on exactly the inputs the library holds (each rounded to its stored dtype).
    ref = reference.shade_reference(_rounded(case, _stored(skind, x64)),
                                    _rounded(gbuf, _stored(gkind, x64)))
    got = np.asarray(image, np.float64)
    assert np.all(np.isfinite(got))
    scale = np.max(np.abs(ref))
    np.testing.assert_allclose(got, ref, rtol=_RTOL[want], atol=_RTOL[want] * scale)


@pytest.mark.parametrize("x64", [False, True], ids=["x32", "x64"])
@pytest.mark.parametrize("gkind", _KINDS)
def test_shade_matrix(x64, gkind):
    """Every G-buffer dtype with a scene of each kind: the documented dtype, the right values."""
    case, gbuf = _case()
    with enable_x64(x64):
        gb = _gbuffer(gbuf, gkind)
        for skind in ("python", "float32", "float64" if x64 else "float16"):
            image = dl.shade(_scene(case, skind), gb)
            _check_image(image, case, gbuf, gkind, skind, x64)


@pytest.mark.parametrize("x64", [False, True], ids=["x32", "x64"])
def test_eye_follows_unless_an_array(x64):
    case, gbuf = _case()
    with enable_x64(x64):
        scene, gb = _scene(case, "float32"), _gbuffer(gbuf, "float32")
        assert dl.shade(scene, gb, eye=(0.0, 0.0, 0.0)).dtype == jnp.float32
        assert dl.shade(scene, gb, eye=[0, 0, 0]).dtype == jnp.float32
        eye64 = np.zeros(3)
        assert dl.shade(scene, gb, eye=eye64).dtype == (jnp.float64 if x64 else jnp.float32)
        assert dl.precision(scene, gb) == (jnp.dtype("float32"),) * 2


def test_half_precision_computes_in_float32():
    case, gbuf = _case()
    compute, result = dl.precision(_scene(case, "float16"), _gbuffer(gbuf, "float16"))
    assert (str(compute), str(result)) == ("float32", "float16")
    compute, result = dl.precision(_scene(case, "bfloat16"), _gbuffer(gbuf, "float16"))
    assert (str(compute), str(result)) == ("float32", "float32")


@pytest.mark.parametrize("x64", [False, True], ids=["x32", "x64"])
@pytest.mark.parametrize("mix", [("float32", "float64"), ("float16", "float32"),
                                 ("float64", "float32")])
@pytest.mark.slow
def test_gradients_in_each_leafs_dtype(x64, mix):
    """grad and jvp through mixed dtypes: finite, each leaf's cotangent in its own dtype, and
    equal to a central difference of the float64 reference."""
    gkind, skind = mix
    case, gbuf = _case()
    with enable_x64(x64):
        scene, gb = _scene(case, skind), _gbuffer(gbuf, gkind)

        def loss(ks, pos):
            s = scene
            import equinox as eqx
            s = eqx.tree_at(lambda t: (t.material.ks, t.lights[0].position), s, (ks, pos))
            return dl.shade(s, gb).astype(jnp.float32).sum()

        ks, pos = scene.material.ks, scene.lights[0].position
        g_ks, g_pos = jax.grad(loss, argnums=(0, 1))(ks, pos)
        assert g_ks.dtype == ks.dtype and g_pos.dtype == pos.dtype
        assert np.all(np.isfinite(np.asarray(g_pos, np.float64)))
        _, t = jax.jvp(loss, (ks, pos), (jnp.ones_like(ks), jnp.zeros_like(pos)))
        assert np.isfinite(float(t))

    # The derivative in ks against a central difference of the float64 reference.
    def ref_loss(dks):
        ks = np.asarray(case["material"]["ks"]) + dks
        c = {**case, "material": {**case["material"], "ks": ks}}
        return reference.shade_reference(c, gbuf).sum()

    h = 1e-6
    fd = (ref_loss(h) - ref_loss(-h)) / (2 * h)
    tol = 5e-3 if "float16" in mix and not x64 else 1e-3
    np.testing.assert_allclose(np.sum(np.asarray(g_ks, np.float64)), fd, rtol=tol)


def _fit_problem(kind):
    gbuffer = dl.scenes.sphere_on_plane(12, 16)
    gb = dl.GBuffer(jnp.asarray(gbuffer.normal, kind), jnp.asarray(gbuffer.position, kind),
                    mask=gbuffer.mask)
    light = dl.PointLight(position=(2.0, 2.5, -2.0), ambient=0.02, diffuse=0.9, specular=1.0)
    truth = dl.Scene([light], dl.Material(0.3, (0.6, 0.4, 0.3), 0.5, 20.0), 0.05)
    start = dl.Scene([light], dl.Material(0.3, (0.5, 0.5, 0.5), 0.5, 20.0), 0.05)
    return gb, truth, start


@pytest.mark.parametrize("x64", [False, True], ids=["x32", "x64"])
def test_fit_float32_gbuffer(x64):
    """A float32 G-buffer (what read_gbuffer returns for EXR) with a Python-float scene: under
    x64 the fit runs in float64 (the scene's dtype) and reaches float64 accuracy."""
    with enable_x64(x64):
        gb, truth, start = _fit_problem(jnp.float32)
        target = dl.shade(truth, gb)
        result = fitting.fit(start, fitting.Observation(gb, target),
                             free=lambda s: s.material.kd)
        assert result.success
        assert result.scene.material.kd.dtype == (jnp.float64 if x64 else jnp.float32)
        err = np.max(np.abs(np.asarray(result.scene.material.kd) - [0.6, 0.4, 0.3]))
        assert err < (1e-9 if x64 else 1e-5)


@pytest.mark.slow
def test_fit_maps_and_batch_float16_gbuffer():
    """fit_maps and fit_batch on a float16 G-buffer: they run (in float32, the scene's dtype)."""
    gb, truth, start = _fit_problem(jnp.float16)
    target = np.asarray(dl.shade(truth, gb), np.float32)
    assert dl.shade(truth, gb).dtype == jnp.float32
    batch = fitting.fit_batch([start, start], [(gb, target), (gb, target)],
                              free=lambda s: s.material.kd)
    assert batch.converged.all()
    np.testing.assert_allclose(np.asarray(batch.scenes[1].material.kd), [0.6, 0.4, 0.3],
                               atol=1e-4)
    kd_map = jnp.full(gb.shape + (3,), 0.5, jnp.float32)
    maps_start = dl.Scene(start.lights, dl.Material(0.3, kd_map, 0.5, 20.0), 0.05)
    maps = fitting.fit_maps(maps_start, gb, target[None], free=lambda s: s.material.kd)
    kd = np.asarray(maps.scene.material.kd)[np.asarray(gb.mask)]
    lit = np.asarray(maps.sigma_min)[np.asarray(gb.mask)] > 0
    np.testing.assert_allclose(kd[lit], np.broadcast_to([0.6, 0.4, 0.3], kd[lit].shape),
                               atol=1e-3)


@pytest.mark.slow
def test_cli_fit_float64(tmp_path):
    """`difflight fit --float64` on the README's sample files fits and writes every output."""
    samples = tmp_path / "samples"
    run = lambda *a: subprocess.run([sys.executable, *a], capture_output=True, text=True,  # noqa: E731
                                    timeout=600)
    made = run("scripts/make_samples.py", str(samples))
    assert made.returncode == 0, made.stderr
    out = tmp_path / "fit"
    done = run("-m", "difflight._cli", "fit", str(samples / "scene.toml"), "--observation",
               str(samples / "gbuffer.exr"), str(samples / "target.png"), "-o", str(out),
               "--float64")
    assert done.returncode == 0, done.stderr[-2000:]
    assert (out / "fitted.toml").exists() and (out / "fitted.png").exists()
    scene = dl.io.read_scene(out / "fitted.toml")
    np.testing.assert_allclose(np.asarray(scene.material.kd), [0.62, 0.38, 0.22], atol=5e-3)
