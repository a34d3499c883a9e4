"""JAX's persistent compilation cache, pointed at difflight's cache folder.

Every new process (the CLI, a notebook kernel, a ``fit_batch`` worker) compiles ``shade`` and
the fitting solvers again: seconds of XLA work for milliseconds of shading. JAX can keep the
compiled executables on disk and load them in the next process;
:func:`enable_compilation_cache` switches that on for the calling process. The ``difflight``
command does it by default.

Where (first that applies): the ``path`` argument; the environment variable
``DIFFLIGHT_CACHE_DIR`` (``off``, ``0``, ``none`` or an empty value disable the cache); the
platform's user cache folder: ``$XDG_CACHE_HOME/difflight``, else ``~/.cache/difflight`` on
Linux, ``~/Library/Caches/difflight`` on macOS, ``%LOCALAPPDATA%\\difflight\\Cache`` on Windows.

The cache never changes a result: an entry is the executable XLA compiled for the same program,
options and JAX version (JAX's cache key covers all three). A folder that cannot be created or
written disables the cache with a warning; an unreadable entry is recompiled with a warning from
JAX. Only point it at a folder no one else can write to: JAX runs what it loads from there.
"""

from __future__ import annotations

import os
import sys
import tempfile
import warnings
from pathlib import Path

__all__ = ["enable_compilation_cache", "default_cache_dir", "cache_dir_from_env", "ENV_VAR",
           "active_cache_dir", "compiling_line"]

ENV_VAR = "DIFFLIGHT_CACHE_DIR"
_OFF = {"", "off", "0", "none", "false", "no"}


def default_cache_dir() -> Path:
    """The platform's user cache folder for difflight (not created; see the module doc)."""
    if sys.platform == "win32":
        base = os.environ.get("LOCALAPPDATA") or str(Path.home() / "AppData" / "Local")
        return Path(base) / "difflight" / "Cache"
    if sys.platform == "darwin":
        return Path.home() / "Library" / "Caches" / "difflight"
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if os.path.isabs(xdg) else Path.home() / ".cache"  # XDG: relative ignored
    return base / "difflight"


def cache_dir_from_env() -> Path | None:
    """``$DIFFLIGHT_CACHE_DIR`` if set (``None`` when it says off), else the default folder."""
    value = os.environ.get(ENV_VAR)
    if value is None:
        return default_cache_dir()
    if value.strip().lower() in _OFF:
        return None
    return Path(value).expanduser()


def _writable(path: Path) -> str | None:
    """``None`` if ``path`` is (made) a folder this process can write to, else the reason."""
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".probe-"):
            pass
    except OSError as err:
        return err.strerror or type(err).__name__
    return None


def enable_compilation_cache(path: str | os.PathLike | None = None) -> Path | None:
    """Keep compiled programs on disk, so the next process loads them instead of compiling.

    Sets JAX's ``jax_compilation_cache_dir`` to ``path`` (default: ``$DIFFLIGHT_CACHE_DIR``,
    else the platform's user cache folder, see the module doc) and caches every program, however
    small or quick to compile (``jax_persistent_cache_min_compile_time_secs = 0``,
    ``jax_persistent_cache_min_entry_size_bytes = -1``). Takes effect for programs compiled
    after the call, also when JAX has compiled before it.

    Returns the folder in use, or ``None`` when the cache is off: ``DIFFLIGHT_CACHE_DIR=off``
    with no ``path``, or a folder that cannot be created or written (a ``UserWarning`` says
    why; nothing fails). Results are the same with and without the cache.
    """
    folder = cache_dir_from_env() if path is None else Path(path).expanduser()
    if folder is None:
        return None
    reason = _writable(folder)
    if reason is not None:
        warnings.warn(f"compilation cache off: cannot write to {folder} ({reason}); programs "
                      f"are compiled from scratch (set {ENV_VAR} to another folder, or to off)",
                      UserWarning, stacklevel=2)
        return None
    import jax
    from jax.experimental.compilation_cache import compilation_cache as _jax_cache

    jax.config.update("jax_enable_compilation_cache", True)
    jax.config.update("jax_compilation_cache_dir", str(folder))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", -1)
    _jax_cache.reset_cache()  # JAX opens its cache once, at the first compile: reopen it here
    return folder


def active_cache_dir() -> str | None:
    """The folder JAX's persistent cache uses in this process, or ``None`` when it is off."""
    import jax

    if not jax.config.jax_enable_compilation_cache:
        return None
    return jax.config.jax_compilation_cache_dir or None


def compiling_line() -> str:
    """The line the commands print before their first compile (so a pause is explained)."""
    folder = active_cache_dir()
    where = (f"a few seconds the first time; cached in {folder}" if folder
             else "a few seconds; compilation cache off")
    return f"compiling ({where})..."
