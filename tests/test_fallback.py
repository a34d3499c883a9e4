"""``DIFFLIGHT_NO_JAX_INTERNALS=1`` forces the fallbacks of difflight's two uses of ``jax._src``
(``_linear``: the custom transpose of shade's reverse mode; ``_compile``: the trace-state query
that decides where compile options apply), and the fallbacks compute the same images and
derivatives.

The variable is read at import, so the other setting runs in a subprocess (float64 in both), and
its values, gradients, forward-mode derivatives and batched gradients are compared with this
process's.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import reference as ref
from conftest import to_dl
from jax.flatten_util import ravel_pytree

import difflight as dl
from difflight import _compile, _linear

TESTS = Path(__file__).resolve().parent
ROOT = TESTS.parent
VARIABLE = "DIFFLIGHT_NO_JAX_INTERNALS"


def _outputs() -> dict[str, np.ndarray]:
    """Image, loss gradient, a JVP and a vmapped gradient of a small scene (two attenuated point
    lights, material maps; spot lights and fog would triple the compile time, and their
    derivatives without ``_linear`` are compared in tests/test_reverse.py)."""
    scene, gbuffer = ref.random_case(71, shape=(6, 9), specular="blinn", fog=False, maps=True,
                                     attenuation="on", point=(2,), directional=(), spot=())
    s, g = to_dl(scene, gbuffer)
    params, static = eqx.partition((s, g), eqx.is_inexact_array)
    flat, unravel = ravel_pytree(params)
    w = jnp.asarray(np.random.default_rng(71).normal(size=gbuffer["position"].shape))

    def loss(x):
        s_, g_ = eqx.combine(unravel(x), static)
        return jnp.sum(w * dl.shade(s_, g_))

    d = jnp.asarray(np.random.default_rng(72).normal(size=flat.shape))
    grad, jvp = jax.jit(lambda x: (jax.grad(loss)(x), jax.jvp(loss, (x,), (d,))[1]))(flat)
    xs = flat[None] * jnp.asarray([[1.0], [0.98]])
    return {
        "image": np.asarray(dl.shade(s, g)),  # at the top level: where compile options apply
        "grad": np.asarray(grad),
        "jvp": np.asarray(jvp),
        "vmap_grad": np.asarray(jax.jit(jax.vmap(jax.grad(loss)))(xs)),
    }


def _child(out: str) -> None:
    """Run in the subprocess: save :func:`_outputs` and the internals' state to ``out``."""
    np.savez(out, **_outputs())
    Path(out + ".json").write_text(json.dumps(
        {"linear": _linear.AVAILABLE, "trace_query": _compile._trace_state_clean is not None}))


def test_forced_fallback_gives_the_same_values_and_derivatives(x64, tmp_path):
    """This process with its setting of the variable against a subprocess with the other."""
    forced_here = _linear.FORCED_OFF
    if not forced_here and not _linear.AVAILABLE:
        pytest.skip("this JAX has no usable linear_call: both settings are the fallback")
    out = str(tmp_path / "child.npz")
    env = dict(os.environ, JAX_ENABLE_X64="1", **{VARIABLE: "0" if forced_here else "1"})
    code = (f"import sys; sys.path[:0] = [{str(TESTS)!r}, {str(ROOT)!r}]; "
            f"import test_fallback; test_fallback._child({out!r})")
    proc = subprocess.run([sys.executable, "-c", code], env=env, cwd=ROOT, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    state = json.loads(Path(out + ".json").read_text())
    # The variable did what it says, in the child, and the opposite of this process.
    assert state == {"linear": forced_here, "trace_query": forced_here}
    assert _linear.AVAILABLE is not forced_here
    assert (_compile._trace_state_clean is None) is forced_here

    here, there = _outputs(), dict(np.load(out))
    assert here.keys() == there.keys()
    for key in here:
        a, b = here[key], there[key]
        assert a.shape == b.shape and np.all(np.isfinite(a)), key
        scale = float(np.max(np.abs(a)))
        np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12 * scale, err_msg=key)
