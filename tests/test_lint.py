"""The code base passes ruff (configured in pyproject.toml)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


def test_ruff_clean():
    ruff = shutil.which("ruff") or str(Path(sys.executable).parent / "ruff")
    if not Path(ruff).exists():
        pytest.fail("ruff is not installed: it is part of the test extras")
    out = subprocess.run([ruff, "check", "difflight", "fitting", "tests", "benchmarks", "scripts"],
                         cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def _in_string(line: str, col: int) -> bool:
    """Whether 0-based column ``col`` of ``line`` lies inside a quoted string (a jaxtyping shape
    such as ``Float[Array, "3 *b"]``)."""
    before = line[:col]
    return before.count('"') % 2 == 1 or before.count("'") % 2 == 1


def test_no_undefined_names():
    """pyproject ignores F821 because jaxtyping shape strings ("3 *b") read as undefined
    names; every F821 outside such a string is a real undefined name."""
    import json

    ruff = shutil.which("ruff") or str(Path(sys.executable).parent / "ruff")
    out = subprocess.run([ruff, "check", "--select", "F821", "--output-format", "json",
                          "--exit-zero", "difflight", "fitting", "tests", "benchmarks", "scripts"],
                         cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    real = []
    for hit in json.loads(out.stdout):
        path, row, col = Path(hit["filename"]), hit["location"]["row"], hit["location"]["column"]
        line = path.read_text().splitlines()[row - 1]
        if not _in_string(line, col - 1):
            real.append(f"{path.relative_to(ROOT)}:{row}:{col}: {hit['message']}")
    assert not real, "\n".join(real)
