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
           "describe", "export_key", "load_exported", "save_exported", "NotDescribable",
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


# ---------------------------------------------------------------------------------------------
# Exported programs: skip tracing and lowering on a warm run
# ---------------------------------------------------------------------------------------------
#
# JAX's persistent cache keeps what XLA compiled, keyed by the lowered program, so a warm
# process still traces and lowers every program to find its key. For programs whose inputs are
# a fixed *structure* (fitting's solver steps), ``jax.export`` can store the lowered program
# itself: a warm process deserializes it and hands it to XLA (whose executable then comes from
# the persistent cache), without tracing. The key must then name everything the program depends
# on: the structure and shapes of its inputs (:func:`describe`), the versions of the packages
# that write it, the source of difflight and fitting, and JAX's numerics settings. Anything it
# cannot describe (a user's class or function) means no export: the caller traces as before.

_EXPORT_FORMAT = b"difflight-exported-1"
_TRUSTED = ("difflight", "fitting", "optimistix", "lineax", "equinox", "jax", "jaxlib", "numpy",
            "builtins", "optax")


class NotDescribable(TypeError):
    """An input whose effect on a program a key cannot capture (e.g. a user's function)."""


def _trusted(module: str | None) -> bool:
    return bool(module) and module.split(".")[0] in _TRUSTED


def describe(x) -> str:
    """A text that determines the program a traced function makes from the static input ``x``
    (arrays replaced by their shape and dtype): classes and functions by module and qualified
    name (only from difflight, fitting and the JAX packages they use, whose code the key covers
    by version or source), fields of dataclasses (equinox modules) one by one, plain values by
    ``repr``. Raises :class:`NotDescribable` for anything else."""
    import dataclasses

    import jax
    import jax.tree_util as jtu
    import numpy as np

    if x is None or isinstance(x, bool | int | float | complex | str | bytes):
        return repr(x)
    if isinstance(x, jax.Array | np.ndarray | np.generic):
        weak = bool(getattr(x, "weak_type", False))
        return f"A({tuple(x.shape)},{np.dtype(x.dtype).str},{weak})"
    if isinstance(x, jax.ShapeDtypeStruct):
        return f"S({tuple(x.shape)},{np.dtype(x.dtype).str},{bool(x.weak_type)})"
    if isinstance(x, tuple | list):
        return f"{type(x).__name__}[" + ",".join(describe(v) for v in x) + "]"
    if isinstance(x, dict):
        return "dict{" + ",".join(f"{describe(k)}:{describe(v)}"
                                  for k, v in sorted(x.items(), key=lambda kv: repr(kv[0]))) + "}"
    if isinstance(x, frozenset | set):
        return "set{" + ",".join(sorted(describe(v) for v in x)) + "}"
    if isinstance(x, jtu.PyTreeDef):
        text = str(x)
        if " at 0x" in text:
            raise NotDescribable(f"a tree structure with an unnamed object: {text[:80]}")
        return f"T({text};{_node_types(x)})"
    if isinstance(x, type) or callable(x) and hasattr(x, "__qualname__") and not (
            dataclasses.is_dataclass(x)):
        module = getattr(x, "__module__", None)
        if not _trusted(module):
            raise NotDescribable(f"{module}.{getattr(x, '__qualname__', x)}")
        return f"F({module}.{x.__qualname__})"
    cls = type(x)
    if not _trusted(cls.__module__):
        raise NotDescribable(f"an instance of {cls.__module__}.{cls.__qualname__}")
    if dataclasses.is_dataclass(x):
        fields = ",".join(f"{f.name}={describe(getattr(x, f.name, None))}"
                          for f in dataclasses.fields(x))
        return f"D({cls.__module__}.{cls.__qualname__}:{fields})"
    if isinstance(x, jtu.GetAttrKey | jtu.SequenceKey | jtu.DictKey | jtu.FlattenedIndexKey):
        return repr(x)
    raise NotDescribable(f"an instance of {cls.__module__}.{cls.__qualname__}")


def _node_types(tree) -> str:
    """The classes of a tree structure's nodes, by module (``str`` of a tree names only the
    class), each checked to come from a package the key covers."""
    data = tree.node_data()
    head = ""
    if data is not None:
        typ = data[0]
        if not _trusted(typ.__module__):
            raise NotDescribable(f"a tree node of {typ.__module__}.{typ.__qualname__}")
        head = f"{typ.__module__}.{typ.__qualname__}"
    return head + "(" + ",".join(_node_types(c) for c in tree.children()) + ")"


_SOURCE_HASH: list[str] = []


def _source_hash() -> str:
    """sha256 of the source files of difflight and fitting (an edited checkout gets new keys)."""
    if not _SOURCE_HASH:
        import hashlib

        digest = hashlib.sha256()
        here = Path(__file__).resolve().parent
        for package in (here, here.parent / "fitting"):
            for path in sorted(package.glob("*.py")):
                digest.update(path.name.encode() + b"\0" + path.read_bytes() + b"\0")
        _SOURCE_HASH.append(digest.hexdigest())
    return _SOURCE_HASH[0]


def export_key(*parts: str) -> str | None:
    """The file name of an exported program for ``parts`` (from :func:`describe`), or ``None``
    when JAX's settings make a stored program unsafe (jit off, NaN checks, a non-CPU/GPU
    default device) or the persistent cache is off."""
    import hashlib
    import importlib.util
    from importlib import metadata

    import jax

    if active_cache_dir() is None or importlib.util.find_spec("flatbuffers") is None:
        return None  # (jax.export serializes with flatbuffers, a dependency of difflight)
    cfg = jax.config
    if cfg.jax_disable_jit or cfg.jax_debug_nans or cfg.jax_debug_infs or cfg.jax_enable_checks:
        return None
    versions = []
    for name in ("jax", "jaxlib", "equinox", "optimistix", "lineax"):
        try:
            versions.append(f"{name}={metadata.version(name)}")
        except metadata.PackageNotFoundError:
            versions.append(f"{name}=?")
    settings = [f"{k}={getattr(cfg, k, None)!r}" for k in (
        "jax_enable_x64", "jax_default_matmul_precision", "jax_numpy_rank_promotion",
        "jax_numpy_dtype_promotion", "jax_default_prng_impl", "jax_threefry_partitionable")]
    digest = hashlib.sha256(_EXPORT_FORMAT)
    for part in (sys.version, *versions, _source_hash(), *settings, jax.default_backend(),
                 *parts):
        digest.update(part.encode() + b"\0")
    return digest.hexdigest()


def _export_path(key: str) -> Path:
    return Path(active_cache_dir()) / "difflight-exported" / f"{key}.bin"


def load_exported(key: str):
    """The ``jax.export.Exported`` stored under ``key``, or ``None`` (none stored, or a corrupt
    or unreadable entry: a ``UserWarning`` says so and the caller traces instead)."""
    import hashlib

    from jax import export

    path = _export_path(key)
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as err:
        warnings.warn(f"exported program {path}: cannot read ({err.strerror}); tracing it "
                      "instead", UserWarning, stacklevel=2)
        return None
    head, _, payload = blob.partition(b"\n")
    try:
        fmt, checksum = head.split(b" ")
        if fmt != _EXPORT_FORMAT or hashlib.sha256(payload).hexdigest().encode() != checksum:
            raise ValueError("wrong format or checksum")
        return export.deserialize(bytearray(payload))
    except Exception as err:  # noqa: BLE001 - any failure is a corrupt entry
        warnings.warn(f"exported program {path}: corrupt ({err}); tracing it instead (the "
                      "entry is rewritten)", UserWarning, stacklevel=2)
        return None


def save_exported(key: str, exported) -> None:
    """Store ``exported`` under ``key`` (atomically; a folder that cannot be written only
    warns)."""
    import hashlib

    path = _export_path(key)
    payload = bytes(exported.serialize())
    blob = _EXPORT_FORMAT + b" " + hashlib.sha256(payload).hexdigest().encode() + b"\n" + payload
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path.parent, prefix=".tmp-", delete=False) as tmp:
            tmp.write(blob)
        os.replace(tmp.name, path)
    except OSError as err:
        warnings.warn(f"exported program {path}: cannot write ({err.strerror}); the next process "
                      "traces it again", UserWarning, stacklevel=2)
