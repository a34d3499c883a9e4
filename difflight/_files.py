"""File primitives below :mod:`difflight.io` and :mod:`difflight._scenefile`: sRGB, atomic
writes and the decoding of one image file into raw samples.

Both ``io`` (images, G-buffers) and ``_scenefile`` (scene files and their material maps) import
this module, which imports neither, so the three stand in layers: ``_files`` <- ``_scenefile``
<- ``io``. The public names here are re-exported by ``difflight.io``.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import stat
import tempfile
import threading
import time
import zlib
from pathlib import Path

import numpy as np

# IEC 61966-2-1 (sRGB) constants.
_SRGB_A = 0.055
_SRGB_GAMMA = 2.4
_SRGB_LINEAR_SLOPE = 12.92
_SRGB_LINEAR_CUTOFF = 0.0031308  # in linear units
_SRGB_ENCODED_CUTOFF = 0.04045  # in encoded units

_PNG_EXT = (".png",)
_JPEG_EXT = (".jpg", ".jpeg")
_TIFF_EXT = (".tif", ".tiff")
_EXR_EXT = (".exr",)
_NPY_EXT = (".npy",)


class ImageFileError(ValueError):
    """An image file is missing, truncated, unreadable or of an unsupported kind."""


# --------------------------------------------------------------------------------------------
# sRGB
# --------------------------------------------------------------------------------------------


def srgb_encode(linear) -> np.ndarray:
    """Linear to sRGB-encoded, float64, values clipped to [0, 1] first.

    ``e = 12.92 x`` for ``x <= 0.0031308``, else ``e = 1.055 x^(1/2.4) - 0.055``.
    """
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    lo = _SRGB_LINEAR_SLOPE * x
    hi = (1 + _SRGB_A) * np.power(x, 1 / _SRGB_GAMMA) - _SRGB_A
    return np.where(x <= _SRGB_LINEAR_CUTOFF, lo, hi)


def srgb_decode(encoded) -> np.ndarray:
    """sRGB-encoded to linear, float64, values clipped to [0, 1] first.

    ``x = e / 12.92`` for ``e <= 0.04045``, else ``x = ((e + 0.055) / 1.055)^2.4``.
    """
    e = np.clip(np.asarray(encoded, dtype=np.float64), 0.0, 1.0)
    lo = e / _SRGB_LINEAR_SLOPE
    hi = np.power((e + _SRGB_A) / (1 + _SRGB_A), _SRGB_GAMMA)
    return np.where(e <= _SRGB_ENCODED_CUTOFF, lo, hi)


# --------------------------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------------------------


STALE_TEMPORARY_S = 600.0  # a temporary of the target untouched this long is a killed writer's
_TERMINATING = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP") if hasattr(signal, n))


@contextlib.contextmanager
def atomic_write(path, *, overwrite: bool = False):
    """Yield a temporary path beside ``path``; move it to ``path`` only if the block succeeds.

    The temporary file (``.NAME.XXXXXXXX.EXT.part``) is fsynced before the move. Without
    ``overwrite`` the move is a hard link (which fails if ``path`` appeared meanwhile) where the
    file system allows, so an existing file is never replaced. On any exception, and on SIGTERM
    or SIGHUP (see :func:`_signals_unwind`), the temporary file is removed and ``path`` is left
    as it was. Nothing can run on SIGKILL: the next write of the same target removes that
    target's temporaries untouched for :data:`STALE_TEMPORARY_S` seconds. Errors of the file
    system name ``path``, not the temporary.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists; pass overwrite=True (--overwrite) to replace it")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory")
    path.parent.mkdir(parents=True, exist_ok=True)
    _remove_stale_temporaries(path)
    with _signals_unwind():
        try:
            fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix + ".part",
                                       dir=path.parent)
        except OSError as e:
            _raise_naming(e, e.filename, path)
        os.close(fd)
        try:
            try:
                yield Path(tmp)
                _move_into_place(tmp, path, overwrite)
            except OSError as e:
                _raise_naming(e, tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)


def _move_into_place(tmp: str, path: Path, overwrite: bool) -> None:
    """fsync ``tmp``, give it the usual permissions and move it to ``path`` (see atomic_write)."""
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    os.chmod(tmp, _new_file_mode(path))  # mkstemp makes 0600; give the usual permissions
    if overwrite:
        os.replace(tmp, path)
        return
    try:
        os.link(tmp, path)
    except FileExistsError:
        raise FileExistsError(
            f"{path}: exists; pass overwrite=True (--overwrite) to replace it") from None
    except OSError:  # no hard links here (e.g. some network file systems)
        if path.exists():
            raise FileExistsError(
                f"{path}: exists; pass overwrite=True (--overwrite) to replace it") from None
        os.replace(tmp, path)


def _raise_naming(err: OSError, tmp, path: Path):
    """Re-raise ``err``; as the same kind of error naming ``path`` if it named the temporary."""
    if err.errno is None or err.filename is None or str(err.filename) != str(tmp):
        raise err
    raise type(err)(err.errno, err.strerror, str(path)).with_traceback(err.__traceback__) \
        from None


def _remove_stale_temporaries(path: Path) -> None:
    """Remove ``path``'s temporaries (``.NAME.XXXXXXXX.EXT.part``) older than STALE_TEMPORARY_S.

    Only that target's: other targets' temporaries, and recent ones (a live writer's), stay.
    """
    name = re.compile(re.escape(f".{path.stem}.") + r"[a-z0-9_]+"
                      + re.escape(f"{path.suffix}.part"))
    cutoff = time.time() - STALE_TEMPORARY_S
    with os.scandir(path.parent) as entries:
        for entry in entries:
            if not name.fullmatch(entry.name):
                continue
            with contextlib.suppress(OSError):  # gone meanwhile, or not ours to remove
                st = entry.stat(follow_symlinks=False)
                if stat.S_ISREG(st.st_mode) and st.st_mtime < cutoff:
                    os.unlink(entry.path)


class _Terminated(BaseException):
    """A terminating signal arrived inside :func:`_signals_unwind` (``args[0]``: its number)."""


def _raise_terminated(signum, frame):
    raise _Terminated(signum)


@contextlib.contextmanager
def _signals_unwind():
    """While the block runs, SIGTERM and SIGHUP unwind it (``finally`` clauses run), then kill
    the process with the same signal, as if it had arrived unhandled.

    Only signals left at their default action, and only in the main thread (where Python runs
    signal handlers), are taken; a program's own handlers are left alone. Nested blocks leave
    the signal to the outermost.
    """
    taken = {}
    if threading.current_thread() is threading.main_thread():
        for sig in _TERMINATING:
            if signal.getsignal(sig) is signal.SIG_DFL:
                taken[sig] = signal.signal(sig, _raise_terminated)
    try:
        yield
    except _Terminated as t:
        if not taken:  # an outer block took the signal: let it unwind further
            raise
        signum = t.args[0]
    else:
        signum = None
    finally:
        for sig, old in taken.items():
            signal.signal(sig, old)
    if signum is not None:
        os.kill(os.getpid(), signum)  # now at its default action: the process ends here
        raise SystemExit(128 + signum)  # (only if the signal is blocked in this thread)


def _new_file_mode(path: Path) -> int:
    """The replaced file's mode, or what ``open()`` would give a new file (0666 less umask)."""
    try:
        return path.stat().st_mode & 0o7777
    except FileNotFoundError:
        umask = os.umask(0)
        os.umask(umask)
        return 0o666 & ~umask


# --------------------------------------------------------------------------------------------
# PNG (imagecodecs, i.e. libpng: exact 8- and 16-bit samples; Pillow truncates 16-bit RGB)
# --------------------------------------------------------------------------------------------

_PNG_IHDR_END = 33  # signature (8 bytes) + IHDR chunk (4 length + 4 type + 13 data + 4 CRC)
_PNG_IEND = b"IEND\xaeB`\x82"  # the closing chunk's type and CRC: every complete PNG has it
_PNG_SRGB_CHUNK = (b"\x00\x00\x00\x01sRGB\x00"  # rendering intent 0: perceptual
                   + zlib.crc32(b"sRGB\x00").to_bytes(4, "big"))


def _png_encode(samples: np.ndarray, *, srgb: bool) -> bytes:
    """PNG bytes of (H, W, C) uint8/uint16 samples, C in 1..4, with an sRGB chunk if ``srgb``.

    libpng writes IHDR first, so the constant sRGB chunk goes right after it, before IDAT as
    the PNG specification requires.
    """
    import imagecodecs

    # A fresh C-order copy: imagecodecs refuses the zero strides NumPy gives size-1 axes.
    data = bytes(imagecodecs.png_encode(np.array(samples, order="C", copy=True)))
    if not srgb:
        return data
    return data[:_PNG_IHDR_END] + _PNG_SRGB_CHUNK + data[_PNG_IHDR_END:]


def _read_png(path) -> tuple[np.ndarray, int]:
    """(H, W, C) integer samples and the bit depth (8 or 16).

    Palette images come back as RGB(A), grey images of 1, 2 or 4 bits as 8-bit grey.
    """
    import imagecodecs

    data = Path(path).read_bytes()
    if not imagecodecs.png_check(data):
        raise ImageFileError(f"{path}: not a PNG file (bad signature)")
    if data.rfind(_PNG_IEND) < 0:
        raise ImageFileError(f"{path}: truncated PNG (file ends after {len(data)} bytes, "
                             "before the IEND chunk)")
    try:
        arr = np.asarray(imagecodecs.png_decode(data))
    except UnicodeDecodeError as e:  # libpng's message quoted a garbled chunk name
        raise ImageFileError(f"{path}: corrupt PNG (invalid chunk)") from e
    except Exception as e:  # imagecodecs.PngError: CRC error, bad zlib data, ...
        raise ImageFileError(f"{path}: corrupt PNG ({e})") from e
    if arr.dtype not in (np.uint8, np.uint16):
        raise ImageFileError(f"{path}: unsupported PNG sample type {arr.dtype}")
    return (arr[..., None] if arr.ndim == 2 else arr), 8 * arr.dtype.itemsize


# --------------------------------------------------------------------------------------------
# OpenEXR (the `OpenEXR` package, 3.x API: OpenEXR.File)
# --------------------------------------------------------------------------------------------


def read_exr_channels(path) -> dict[str, np.ndarray]:
    """Every channel of an OpenEXR file (all parts), as ``{name: (H, W) float32}``.

    Half channels are widened to float32 exactly; UINT channels are converted to float32.
    """
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise ImageFileError(f"{path}: no such file")
    unreadable = f"{path}: cannot read OpenEXR file: truncated or corrupt"
    try:
        head = OpenEXR.File(str(path), header_only=True)
        listed = [{c.name for c in head.header(i)["channels"]} for i in range(len(head.parts))]
        f = OpenEXR.File(str(path), separate_channels=True)
        # On unreadable pixels OpenEXR warns on stderr and returns fewer parts or channels.
        got = [set(f.channels(i)) for i in range(len(f.parts))]
        if got != listed:
            raise ImageFileError(f"{unreadable} (the pixels of {sum(map(len, listed))} "
                                 "channel(s) in its header could not all be read)")
        out = {}
        for i in range(len(f.parts)):
            for name, ch in f.channels(i).items():
                out[name] = np.asarray(ch.pixels).astype(np.float32)
    except ImageFileError:
        raise
    except Exception as e:  # OpenEXR raises RuntimeError on truncated or foreign files
        raise ImageFileError(f"{unreadable} ({e})") from e
    return out


def _exr_rgba(path, layer: str | None) -> np.ndarray:
    chans = read_exr_channels(path)
    prefix = f"{layer}." if layer else ""
    names = [prefix + c for c in "RGB"]
    if all(n in chans for n in names):
        planes = [chans[n] for n in names]
    elif prefix + "Y" in chans:  # luminance-only file
        planes = [chans[prefix + "Y"]] * 3
    else:
        raise ImageFileError(
            f"{path}: no {'/'.join(names)} channels in this OpenEXR file; it has "
            f"{sorted(chans)} (pass layer='...' for a multi-layer file, e.g. "
            "layer='ViewLayer.Combined')")
    if prefix + "A" in chans:
        planes.append(chans[prefix + "A"])
    return np.stack(planes, axis=-1)


# --------------------------------------------------------------------------------------------
# Any image file -> raw samples
# --------------------------------------------------------------------------------------------


def _read_raw(path, *, layer: str | None = None) -> tuple[np.ndarray, bool]:
    """(H, W, C) samples and whether the format is an integer (display-referred) one. No colour
    decoding. Integer samples come scaled to [0, 1] in float64 (for an exact decode; callers
    return float32); float samples in :func:`_policy_float`'s dtype."""
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise ImageFileError(f"{path}: no such file")
    if suffix in _PNG_EXT:
        arr, depth = _read_png(path)
        return arr.astype(np.float64) / (2**depth - 1), True
    if suffix in _JPEG_EXT:
        import imageio.v3 as iio

        return _decoded(path, "JPEG", iio.imread) / 255.0, True
    if suffix in _TIFF_EXT:
        import tifffile

        arr = _decoded(path, "TIFF", tifffile.imread)
        if np.issubdtype(arr.dtype, np.integer):
            return arr.astype(np.float64) / np.iinfo(arr.dtype).max, True
        return _policy_float(arr), False
    if suffix in _EXR_EXT:
        return _exr_rgba(path, layer), False
    if suffix in _NPY_EXT:
        arr = _decoded(path, ".npy", lambda p: np.load(p, allow_pickle=False))
        problem = _dtype_problem(arr.dtype)
        if problem:
            raise ImageFileError(f"{path}: {problem}")
        return _policy_float(arr), False
    raise ImageFileError(
        f"{path}: unsupported image type {suffix!r} (.png, .jpg, .tif, .exr, .npy)")


def _decoded(path: Path, kind: str, read) -> np.ndarray:
    """``read(path)`` as an array with a channel axis (grey (H, W) -> (H, W, 1)); a reader's
    failure becomes an :class:`ImageFileError` naming the file."""
    try:
        arr = np.asarray(read(path))
    except Exception as e:  # each library raises its own kinds on foreign or truncated data
        raise ImageFileError(f"{path}: cannot read {kind} ({e})") from e
    return arr[..., None] if arr.ndim == 2 else arr


# --------------------------------------------------------------------------------------------
# The precision policy of the readers (see difflight.io)
# --------------------------------------------------------------------------------------------


def _policy_float(arr: np.ndarray) -> np.ndarray:
    """Stored numbers as the readers return them: float64 (or wider) as float64; float16,
    bfloat16, float32, integers and booleans as float32."""
    wide = np.issubdtype(arr.dtype, np.floating) and arr.dtype.itemsize >= 8
    return arr.astype(np.float64 if wide else np.float32, copy=False)


def _dtype_problem(dtype: np.dtype) -> str | None:
    """Why an array of ``dtype`` cannot be image or G-buffer data, or None if it can."""
    if dtype == np.dtype("V2"):
        return ("is stored as raw 2-byte records (|V2), which is how NumPy saves bfloat16; "
                "convert it to float32 before saving")
    if np.issubdtype(dtype, np.complexfloating):
        return f"must be real numbers, got dtype {dtype}"
    if not (np.issubdtype(dtype, np.number) or dtype == np.bool_):
        return f"must be numbers, got dtype {dtype}"
    return None
