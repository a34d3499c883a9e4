"""The fitting package's exception, below every solver module (``_solve`` and
``_mesh_maps`` both raise it; ``_solve`` routes to ``_mesh_maps``, so it cannot live in either
without an import cycle)."""

from __future__ import annotations

__all__ = ["FitError"]


class FitError(RuntimeError):
    """A solve that did not succeed, raised when ``fit(..., throw=True)``."""
