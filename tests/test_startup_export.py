"""Exported solver programs (fitting._solve._ExportedPrograms, difflight/_cache.py), through
fresh processes: a warm process traces none of them, every process computes the same numbers
as the plain jit path, and a corrupt, mismatched or unreadable entry only warns.

The cache folder is under ``tmp_path`` (never the user's ~/.cache). Traces are counted from
JAX's monitoring events (``/jax/core/compile/jaxpr_trace_duration``, per function name).
"""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import pytest

import difflight as dl
from difflight import _cache

ROOT = Path(__file__).resolve().parent.parent

SCRIPT = r"""
import collections, json, sys
from jax import monitoring

traces = collections.Counter()
def listen(event, duration, **kw):
    if event.endswith("jaxpr_trace_duration"):
        traces[kw.get("fun_name", "?")] += 1
monitoring.register_event_duration_secs_listener(listen)

import jax
import numpy as np
import difflight as dl
import fitting

dl.enable_compilation_cache()
if len(sys.argv) > 2 and sys.argv[2] == "unexportable":  # as if a program had a host callback
    from jax import export
    def refuse(*args, **kwargs):
        raise ValueError("cannot export")
    export.export = refuse
gbuffer = dl.scenes.sphere_on_plane(12, 16)
scene = dl.scenes.demo_scene()
image = np.asarray(dl.shade(scene, gbuffer, nonfinite="mask"))
guess = dl.Scene(scene.lights, dl.Material(0.3, (0.5, 0.5, 0.5), 0.3, 10.0), 0.05)
result = fitting.fit(guess, fitting.Observation(gbuffer, image),
                     free=lambda s: (s.material.kd, s.material.shininess), max_steps=8,
                     solver=sys.argv[1])
print(json.dumps({
    "traces": traces,
    "steps": result.steps,
    "kd": np.asarray(result.scene.material.kd).tobytes().hex(),
    "shininess": np.asarray(result.scene.material.shininess).tobytes().hex(),
    "stderr": [np.asarray(s).tobytes().hex() for s in jax.tree_util.tree_leaves(result.stderr)],
    "loss": result.loss,
    "history": result.history.loss.tolist(),
}))
"""

# The solver's programs as the jit path names them, and as the export path traces them.
SOLVER_PROGRAMS = {"_init", "_step", "_postprocess", "_jacobian_from_state", "init", "step",
                   "postprocess", "jacobian"}


def _run(cache, solver="lm", *extra) -> tuple[dict, str]:
    env = dict(os.environ, DIFFLIGHT_CACHE_DIR=str(cache), PYTHONPATH=str(ROOT),
               JAX_PLATFORMS="cpu")
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    proc = subprocess.run([sys.executable, "-c", SCRIPT, solver, *extra], env=env,
                          capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1]), proc.stderr


def _numbers(out: dict) -> dict:
    return {k: out[k] for k in ("steps", "kd", "shininess", "stderr", "loss", "history")}


def _traced_solver(out: dict) -> set:
    return SOLVER_PROGRAMS & set(out["traces"])


@pytest.mark.slow
def test_exported_programs_across_processes(tmp_path):
    """Off, cold, warm, corrupt, mismatched: one test, so that pytest-xdist does not run the
    processes twice."""
    folder = tmp_path / "difflight"
    exported = folder / "difflight-exported"
    off, _ = _run("off")
    cold, _ = _run(folder)
    warm, err_warm = _run(folder)
    # The cache off traces the solver's programs; a cold cache traces them to export them ...
    assert {"_init", "_step"} <= _traced_solver(off)
    assert {"init", "step", "postprocess", "jacobian"} <= _traced_solver(cold)
    assert len(list(exported.glob("*.bin"))) == 6  # and fit's start and finish programs
    # ... and a warm process traces none of them.
    assert _traced_solver(warm) == set(), warm["traces"]
    assert "exported program" not in err_warm
    # The same numbers, bit for bit, in all three.
    assert _numbers(off) == _numbers(cold) == _numbers(warm)

    # Corrupt entries: a warning, the programs traced again, the same numbers, entries rewritten.
    for entry in exported.glob("*.bin"):
        entry.write_bytes(entry.read_bytes()[:-100] + b"x" * 100)
    broken, err = _run(folder)
    assert "corrupt" in err and _traced_solver(broken)
    assert _numbers(broken) == _numbers(off)
    again, err = _run(folder)
    assert "exported program" not in err and _traced_solver(again) == set()
    assert _numbers(again) == _numbers(off)

    # An entry that is valid but not the program its key names (e.g. a hash collision, or a
    # file copied over another): its inputs do not fit, a warning, traced again, same numbers.
    entries = sorted(exported.glob("*.bin"), key=lambda p: p.stat().st_size)
    shutil.copyfile(entries[0], entries[-1])
    swapped, err = _run(folder)
    assert "do not fit" in err and _traced_solver(swapped)
    assert _numbers(swapped) == _numbers(off)


@pytest.mark.slow
def test_minimisers_keep_the_jit_path(tmp_path):
    """BFGS (not a Gauss-Newton solver) traces its programs as before, with the same numbers
    with and without the cache; only fit's start and finish programs are exported."""
    off, _ = _run("off", "bfgs")
    warm, _ = _run(tmp_path / "c", "bfgs")
    assert len(list((tmp_path / "c").glob("difflight-exported/*.bin"))) == 2
    assert {"_init", "_step"} <= _traced_solver(warm)
    assert _numbers(off) == _numbers(warm)


@pytest.mark.slow
def test_a_program_that_cannot_be_exported_keeps_the_jit_path(tmp_path):
    """If jax.export refuses (as for a program with a host callback), the fit runs the jit
    path, stores nothing and gives the numbers of the cache-off run."""
    off, _ = _run("off")
    refused, err = _run(tmp_path / "c", "lm", "unexportable")
    assert not list((tmp_path / "c").glob("difflight-exported/*.bin"))
    assert {"_init", "_step"} <= _traced_solver(refused)
    assert _numbers(refused) == _numbers(off)


@dataclasses.dataclass(frozen=True)
class _UserThing:
    scale: float = 2.0


class _UserModule(eqx.Module):
    x: float


def test_describe_refuses_what_a_key_cannot_cover():
    """Functions and classes from outside difflight, fitting and the JAX packages (a user's
    code, which the key's versions and source hash do not cover) make no key."""
    with pytest.raises(_cache.NotDescribable):
        _cache.describe(lambda x: x)
    with pytest.raises(_cache.NotDescribable):
        _cache.describe((1, _UserThing()))
    with pytest.raises(_cache.NotDescribable):
        _cache.describe(jax.tree_util.tree_structure(_UserModule(1.0)))
    # The library's own objects are described field by field, arrays by shape and dtype:
    light = dl.scenes.demo_scene().lights[0]
    text = _cache.describe(light)
    assert "difflight._lights.PointLight" in text and "A((1, 3)," in text, text[:200]
    assert _cache.describe(jnp.zeros((2, 3), jnp.float32)) != _cache.describe(
        jnp.zeros((2, 3), jnp.float16))
    assert _cache.describe({"jac": "bwd"}) != _cache.describe({"jac": "fwd"})


def test_no_key_without_the_persistent_cache():
    if _cache.active_cache_dir() is None:
        assert _cache.export_key("anything") is None
