"""Execute every notebook (outputs discarded) and save each one's README figure to docs/figures/;
also run ``difflight demo`` and keep its figure as docs/figures/demo_figure.png.

    .venv/bin/python notebooks/make_figures.py
"""

import os
import shutil
import sys
import tempfile
from pathlib import Path

import nbformat
from nbclient import NotebookClient

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    os.environ["DIFFLIGHT_NB_FIGURES"] = str(ROOT / "docs" / "figures")
    os.environ.setdefault("MPLBACKEND", "Agg")
    for path in sorted((ROOT / "notebooks").glob("*.ipynb")):
        nb = nbformat.read(path, as_version=4)
        NotebookClient(nb, timeout=900, kernel_name="python3",
                       resources={"metadata": {"path": str(path.parent)}}).execute()
        print(f"executed {path.name}")
    from difflight._cli import main as difflight

    with tempfile.TemporaryDirectory() as tmp:
        if difflight(["demo", "-o", tmp]) != 0:
            return 1
        shutil.copyfile(Path(tmp) / "figure.png", ROOT / "docs" / "figures" / "demo_figure.png")
    print("saved docs/figures/demo_figure.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())
