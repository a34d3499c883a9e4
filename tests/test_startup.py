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

import pytest

import difflight as dl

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
    # Every program the second process needs comes from the cache ...
    assert warm["requests"] == cold["requests"] and warm["hits"] == warm["requests"]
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
