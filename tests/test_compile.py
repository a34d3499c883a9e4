"""``difflight.compiler_options`` and the jit that applies them at the top level only.

The options change how XLA vectorises, not what it computes: images and gradients compiled with
them (and with them on a CPU limited to AVX2, as a machine without AVX-512 would be) agree with
the default compilation to float32 rounding. ``shade`` uses them only where JAX allows compile
options (outside every transformation) and works unchanged inside ``jit``, ``grad``, ``vmap``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from conftest import to_dl
from jax.flatten_util import ravel_pytree

import difflight as dl
from difflight import _compile


def _loss_and_params():
    scene, gbuffer = ref.random_case(41, shape=(24, 40), specular="blinn", fog=False, maps=True,
                                     attenuation="on", point=(3,), directional=(), spot=(1,))
    s, g = to_dl(scene, gbuffer, jnp.float32)
    params, static = eqx.partition((s, g), eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)
    w = jnp.asarray(np.random.default_rng(41).uniform(size=gbuffer["position"].shape),
                    jnp.float32)

    def loss(x):
        s_, g_ = eqx.combine(unravel(x), static)
        return jnp.sum(w * dl.shade(s_, g_))

    return loss, flat


def test_compiler_options_is_a_fresh_dict_accepted_by_jit():
    opts = dl.compiler_options()
    assert isinstance(opts, dict)
    opts["mutated"] = True
    assert "mutated" not in dl.compiler_options()
    # whatever it returns compiles (an unknown option would raise here)
    jax.jit(lambda x: jnp.exp(x), compiler_options=dl.compiler_options())(jnp.ones(4))


@pytest.mark.slow
def test_options_change_speed_not_results():
    if not dl.compiler_options():
        pytest.skip("this XLA does not know the preferred options")
    loss, x = _loss_and_params()
    plain = jax.jit(jax.value_and_grad(loss))(x)
    assert bool(jnp.isfinite(plain[0])) and bool(jnp.all(jnp.isfinite(plain[1])))
    scale = float(jnp.max(jnp.abs(plain[1])))
    # natively, and limited to AVX2 as on a machine without 512-bit registers
    extras = [{}] + ([{"xla_cpu_max_isa": "AVX2"}] if jax.default_backend() == "cpu" else [])
    for extra in extras:
        tuned = jax.jit(jax.value_and_grad(loss),
                        compiler_options={**dl.compiler_options(), **extra})(x)
        np.testing.assert_allclose(float(tuned[0]), float(plain[0]), rtol=1e-5)
        np.testing.assert_allclose(np.asarray(tuned[1]), np.asarray(plain[1]), rtol=1e-4,
                                   atol=1e-5 * scale)


@pytest.mark.skipif(_compile.FORCED_OFF, reason="DIFFLIGHT_NO_JAX_INTERNALS=1 turns the query off")
def test_under_transformation_sees_jit_grad_and_vmap():
    assert not _compile._under_transformation()
    seen = []

    def probe(x):
        seen.append(_compile._under_transformation())
        return x * 2.0

    x = jnp.ones(3)
    jax.jit(probe)(x)
    jax.grad(lambda v: probe(v).sum())(x)
    jax.vmap(probe)(jnp.ones((2, 3)))
    assert seen == [True, True, True]


@pytest.mark.skipif(_compile.FORCED_OFF, reason="DIFFLIGHT_NO_JAX_INTERNALS=1 turns the query off")
def test_top_level_jit_tunes_only_outside_transformations(monkeypatch):
    """Compiled with the options when called at the top level; inside ``jit``, ``grad`` and
    ``vmap`` the same function runs without them (JAX rejects options on a nested jit)."""
    made = []
    real = eqx.filter_jit

    def spy(fun, **kwargs):
        made.append(kwargs)
        return real(fun, **kwargs)

    monkeypatch.setattr(_compile.eqx, "filter_jit", spy)
    monkeypatch.setattr(_compile, "compiler_options",
                        lambda: {"xla_cpu_prefer_vector_width": 512})
    f = _compile.top_level_jit(lambda x: jnp.sin(x) * 2.0)
    x = jnp.linspace(0.0, 1.0, 5)
    want = np.sin(np.linspace(0.0, 1.0, 5)) * 2.0
    assert made == [{}]  # the plain jit, built eagerly
    np.testing.assert_allclose(np.asarray(jax.jit(lambda v: f(v))(x)), want, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.grad(lambda v: f(v).sum())(x)),
                               2.0 * np.cos(np.linspace(0.0, 1.0, 5)), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.vmap(f)(x[:, None]))[:, 0], want, rtol=1e-6)
    assert made == [{}]  # nested calls never built the tuned jit
    np.testing.assert_allclose(np.asarray(f(x)), want, rtol=1e-6)
    assert made == [{}, {"compiler_options": {"xla_cpu_prefer_vector_width": 512}}]
    f(x)
    assert len(made) == 2  # built once


def test_shade_at_top_level_matches_shade_inside_jit():
    scene, gbuffer = ref.random_case(42, shape=(16, 20), specular="phong", fog=False,
                                     maps=True, attenuation="on", point=(2,), directional=(1,),
                                     spot=(1,))
    s, g = to_dl(scene, gbuffer, jnp.float32)
    eager = dl.shade(s, g)
    inside = jax.jit(dl.shade)(s, g)
    np.testing.assert_allclose(np.asarray(eager), np.asarray(inside), rtol=1e-5, atol=1e-6)


def test_top_level_jit_falls_back_when_filter_jit_rejects_the_options(monkeypatch):
    """``compiler_options`` reaches ``jax.jit`` through an undocumented pass-through of
    ``equinox.filter_jit``; should equinox ever reject it, the plain jit runs instead."""
    real = eqx.filter_jit

    def strict(fun, **kwargs):
        if kwargs:
            raise TypeError("unexpected keyword argument 'compiler_options'")
        return real(fun)

    monkeypatch.setattr(_compile.eqx, "filter_jit", strict)
    monkeypatch.setattr(_compile, "compiler_options",
                        lambda: {"xla_cpu_prefer_vector_width": 512})
    f = _compile.top_level_jit(lambda x: x * 3.0)
    np.testing.assert_allclose(np.asarray(f(jnp.arange(3.0))), [0.0, 3.0, 6.0])
