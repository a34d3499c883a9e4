"""File primitives below :mod:`difflight.io` and :mod:`difflight._scenefile`: sRGB, atomic
writes and the decoding of one image file into raw samples.

Both ``io`` (images, G-buffers) and ``_scenefile`` (scene files and their material maps) import
this module, which imports neither, so the three stand in layers: ``_files`` <- ``_scenefile``
<- ``io``. The public names here are re-exported by ``difflight.io``.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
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


@contextlib.contextmanager
def atomic_write(path, *, overwrite: bool = False):
    """Yield a temporary path beside ``path``; move it to ``path`` only if the block succeeds.

    The temporary file is fsynced before the move. Without ``overwrite`` the move is a hard link
    (which fails if ``path`` appeared meanwhile) where the file system allows, so an existing
    file is never replaced. On any exception the temporary file is removed and ``path`` is left
    as it was.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists; pass overwrite=True (--overwrite) to replace it")
    if path.is_dir():
        raise IsADirectoryError(f"{path}: is a directory")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix + ".part",
                               dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.chmod(tmp, _new_file_mode(path))  # mkstemp makes 0600; give the usual permissions
        if overwrite:
            os.replace(tmp, path)
        else:
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise FileExistsError(
                    f"{path}: exists; pass overwrite=True (--overwrite) to replace it") from None
            except OSError:  # no hard links here (e.g. some network file systems)
                if path.exists():
                    raise FileExistsError(
                        f"{path}: exists; pass overwrite=True (--overwrite) to replace it"
                    ) from None
                os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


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
    try:
        f = OpenEXR.File(str(path), separate_channels=True)
        out = {}
        for i in range(len(f.parts)):
            for name, ch in f.channels(i).items():
                out[name] = np.asarray(ch.pixels).astype(np.float32)
    except ImageFileError:
        raise
    except Exception as e:  # OpenEXR raises RuntimeError on truncated or foreign files
        raise ImageFileError(f"{path}: cannot read OpenEXR file ({e})") from e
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
    """(H, W, C) float64 samples scaled to [0, 1] for integer files, and whether it is an
    integer (display-referred) format. No colour decoding."""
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
        return arr.astype(np.float64), False
    if suffix in _EXR_EXT:
        return _exr_rgba(path, layer).astype(np.float64), False
    if suffix in _NPY_EXT:
        arr = _decoded(path, ".npy", lambda p: np.load(p, allow_pickle=False))
        if not np.issubdtype(arr.dtype, np.number):
            raise ImageFileError(f"{path}: expected numbers, got dtype {arr.dtype}")
        return arr.astype(np.float64), False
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
