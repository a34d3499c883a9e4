"""``benchmarks/shading.py --quick`` runs, writes its two result files, and they parse.

No timing is asserted (the machine is shared); the script itself fails (non-zero exit) when the
three implementations disagree, which this test then reports.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import difflight as dl

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "shading.py"


@pytest.mark.slow
def test_shading_benchmark_quick(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((tmp_path / "shading.json").read_text())
    table = (tmp_path / "shading.md").read_text()

    assert results["quick"] is True
    assert results["agreement"]["agree"], results["agreement"]["disagreements"]
    impl = results["implementations"]
    # the naive jit also runs with dl.shade's compile options where there are any
    tuned = {"naive_jit_tuned"} if dl.compiler_options() else set()
    assert set(impl) == {"numpy", "naive_jit", "dl.shade"} | tuned
    assert set(results["agreement"]["image_max_abs_diff_over_max"]) == (
        {"naive_jit", "dl.shade"} | tuned)
    for name in ("naive_jit", "dl.shade", *tuned):
        for key in ("forward", "forward_backward"):
            entry = impl[name][key]
            assert entry["median_ms"] > 0 and entry["compile_s"] > 0 and entry["repeats"] >= 3
    assert impl["numpy"]["forward"]["median_ms"] > 0
    grads = results["agreement"]["gradient_rel_err_dl_vs_naive"]
    assert len(grads) == 11 and all(v <= 1e-3 for v in grads.values())
    assert [s["lights"] for s in results["compile_vs_lights"]] == [1, 2]
    assert [e["effects"] for e in results["effects"]] == [
        "diffuse", "+specular", "+attenuation", "+spot", "+fog"]
    rss = results["peak_rss"]["dl"]
    assert "error" not in rss and rss["peak_rss_mb"] >= rss["rss_before_mb"] > 0
    machine = results["machine"]
    assert machine["cores"] >= 1 and machine["cpu_model"] and machine["jax"]

    # the markdown table has one row per implementation plus the floor
    assert "| `dl.shade` (jit with `dl.compiler_options()`) |" in table
    assert "| plain NumPy |" in table
    assert "memory-traffic floor" in table and machine["cpu_model"] in table


def test_hand_vjp_probe_quick(tmp_path):
    """benchmarks/hand_vjp.py: the hand-derived backward agrees with jax.grad of dl.shade."""
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, str(SCRIPT.with_name("hand_vjp.py")), "--quick",
                           "--out", str(tmp_path)], capture_output=True, text=True, timeout=600,
                          env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    result = json.loads((tmp_path / "hand_vjp.json").read_text())
    for key in ("hand_backward", "tiled_hand_backward", "fused_backward"):
        errors = result[key]["gradient_rel_err"]
        assert len(errors) == 9 and all(v < 1e-3 for v in errors.values()), (key, errors)
    for key in ("hand_backward", "tiled_hand_backward", "fused_backward", "dl_value_and_grad"):
        assert result[key]["median_ms"] > 0 and result[key]["kernels"] > 0
