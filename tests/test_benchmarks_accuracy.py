"""``benchmarks/accuracy_vs_time.py --quick`` runs and writes its three outputs, which parse.

No timing is asserted (the machine is shared). The checks are on structure and on the
analysis: the summary table must name, for each target, the fastest run that reaches it,
recomputed here from the runs; the Pareto front must be non-dominated.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "benchmarks" / "accuracy_vs_time.py"


@pytest.mark.slow
def test_accuracy_benchmark_quick(tmp_path):
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    proc = subprocess.run([sys.executable, str(SCRIPT), "--quick", "--out", str(tmp_path)],
                          capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads((tmp_path / "accuracy_vs_time.json").read_text())
    table = (tmp_path / "accuracy_vs_time.md").read_text()
    png = (tmp_path / "accuracy_vs_time.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000

    meta = out["meta"]
    assert meta["quick"] is True and meta["cores"] >= 1 and meta["cpu_model"]
    assert len(meta["load_average_start"]) == 3 and len(meta["load_average_end"]) == 3
    runs = out["runs"]
    assert {r["problem"] for r in runs} == set(out["problems"]) == {"spot"}
    labels = [r["label"] for r in runs]
    assert len(labels) == len(set(labels))
    assert {r["precision"] for r in runs} == {"float32", "float64"}
    assert {r["resolution"] for r in runs} >= {"full", "pyramid"}
    assert {r["pixel_fraction"] for r in runs} >= {1.0, 0.25}
    for r in runs:
        assert r["wall_s"] > 0 and r["steps"] >= 1 and r["compile_s"] >= 0
        assert r["max_rel_error"] is None or r["max_rel_error"] >= 0
        assert r["image_rmse"] >= 0 and isinstance(r["converged"], bool)
    default = next(r for r in runs if r["label"] == "LM (default)")
    assert default["converged"] and default["max_rel_error"] < 1e-3  # LM recovers the spot
    f64 = next(r for r in runs if r["label"] == "float64")
    assert f64["max_rel_error"] < default["max_rel_error"]  # float64 gets further than float32

    # the summary: the fastest run reaching each target, recomputed independently
    for target, cells in out["summary"].items():
        ok = [r for r in runs if r["max_rel_error"] is not None
              and r["max_rel_error"] <= float(target)]
        cell = cells["spot"]
        if not ok:
            assert cell is None
            continue
        best = min(ok, key=lambda r: r["wall_s"])
        assert cell["label"] == best["label"] and cell["wall_s"] == best["wall_s"]
        assert f"{best['label']}: {best['wall_s']:.3g} s" in table
    # the Pareto front: fastest first, each strictly more accurate, none dominated by a run
    front = [next(r for r in runs if r["label"] == lab) for lab in out["pareto"]["spot"]]
    err = lambda r: math.inf if r["max_rel_error"] is None else r["max_rel_error"]  # noqa: E731
    assert front[0]["wall_s"] == min(r["wall_s"] for r in runs if math.isfinite(err(r)))
    for a, b in zip(front, front[1:], strict=False):
        assert a["wall_s"] <= b["wall_s"] and err(b) < err(a)
    for f in front:
        assert not any(r["wall_s"] < f["wall_s"] and err(r) <= err(f) for r in runs)
    assert "| target error | spot |" in table and meta["cpu_model"] in table
