"""Images, G-buffers and scene files: the only module of difflight that touches files.

Colour
    The maths is linear. 8/16-bit PNG and 8-bit JPEG files are taken as sRGB-encoded and decoded
    with the exact piecewise IEC 61966-2-1 transfer function (:func:`srgb_decode`, not a 2.2
    power); float TIFF, OpenEXR and ``.npy`` files are taken as linear. ``linear=`` overrides the
    guess (``True``: the integers are linear data such as an encoded normal map; ``False``: the
    floats are sRGB-encoded).

Output safety
    Every writer writes a temporary file beside the target (``.NAME.XXXX.EXT.part``), flushes it
    to disk and only then moves it into place, so an interrupted run never leaves a truncated
    file, and the old file stays intact if writing fails. Writers refuse to replace an existing
    file unless ``overwrite=True`` (the CLI's ``--overwrite``).

G-buffers
    :func:`read_gbuffer` reads a ``.npz``, a multi-channel OpenEXR following Blender's view-layer
    pass names (``ViewLayer.Normal.X`` ...), or a folder of per-channel images, and reports every
    problem in one :class:`GBufferFileError`. See :func:`read_gbuffer` for the conventions.

Scene files
    :func:`read_scene`, :func:`write_scene`, :func:`read_fit_spec`, :func:`scene_to_dict`,
    :func:`scene_from_dict` and :func:`parameter_getter` (JSON and TOML) live in
    ``difflight._scenefile``, re-exported here.
"""

from __future__ import annotations

import contextlib
import os
import re
import struct
import tempfile
import zlib
from pathlib import Path

import numpy as np

from ._gbuffer import GBuffer

__all__ = [
    "srgb_encode",
    "srgb_decode",
    "atomic_write",
    "read_image",
    "write_image",
    "write_png",
    "write_float_image",
    "write_exr",
    "read_exr_channels",
    "write_exr_channels",
    "read_gbuffer",
    "write_gbuffer",
    "ImageFileError",
    "GBufferFileError",
    "SceneFileError",
    "read_scene",
    "write_scene",
    "read_fit_spec",
    "scene_to_dict",
    "scene_from_dict",
    "parameter_getter",
]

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


class GBufferFileError(ValueError):
    """A G-buffer file is missing, unreadable or holds invalid arrays; the message lists why."""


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
# PNG (own encoder for 8/16 bit; own decoder for 16 bit, which Pillow truncates to 8 bit)
# --------------------------------------------------------------------------------------------

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # colour type -> samples per pixel


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return (struct.pack(">I", len(data)) + kind + data
            + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF))


def _png_encode(samples: np.ndarray, *, srgb: bool) -> bytes:
    """PNG bytes of (H, W, C) uint8/uint16 samples, C in 1..4; 'Up' filter on every row."""
    h, w, c = samples.shape
    colour_type = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    depth = 16 if samples.dtype == np.uint16 else 8
    raw = np.ascontiguousarray(samples.astype(">u2" if depth == 16 else np.uint8))
    rows = raw.view(np.uint8).reshape(h, -1)
    up = rows.copy()
    up[1:] -= rows[:-1]  # uint8 arithmetic wraps modulo 256, as PNG's filters do
    body = np.concatenate([np.full((h, 1), 2, np.uint8), up], axis=1).tobytes()
    ihdr = struct.pack(">IIBBBBB", w, h, depth, colour_type, 0, 0, 0)
    out = [_PNG_SIGNATURE, _png_chunk(b"IHDR", ihdr)]
    if srgb:
        out.append(_png_chunk(b"sRGB", b"\x00"))  # rendering intent: perceptual
    out += [_png_chunk(b"IDAT", zlib.compress(body, 6)), _png_chunk(b"IEND", b"")]
    return b"".join(out)


def _png_structure(data: bytes, path) -> tuple[dict, bytes]:
    """Check signature, chunk lengths, CRCs and IEND; return the IHDR fields and the IDAT bytes."""
    if data[:8] != _PNG_SIGNATURE:
        raise ImageFileError(f"{path}: not a PNG file (bad signature)")
    pos, idat, header, ended = 8, [], None, False
    while pos < len(data):
        if pos + 12 > len(data):
            break
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        kind = data[pos + 4:pos + 8]
        end = pos + 12 + length
        if end > len(data):
            break
        body = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[end - 4:end])
        if zlib.crc32(kind + body) & 0xFFFFFFFF != crc:
            raise ImageFileError(f"{path}: corrupt PNG (CRC mismatch in chunk {kind!r})")
        if kind == b"IHDR":
            w, h, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
            header = {"width": w, "height": h, "depth": depth, "colour_type": ctype,
                      "interlace": interlace}
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            ended = True
            break
        pos = end
    if not ended:
        raise ImageFileError(f"{path}: truncated PNG (file ends after {len(data)} bytes, "
                             "before the IEND chunk)")
    if header is None or header["colour_type"] not in _PNG_CHANNELS:
        raise ImageFileError(f"{path}: corrupt PNG (missing or invalid IHDR)")
    return header, b"".join(idat)


def _png_unfilter(filtered: np.ndarray, kinds: np.ndarray) -> np.ndarray:
    """Undo PNG row filters on (H, W, bpp) bytes, walking anti-diagonals (H + W - 1 steps).

    Pixel (y, x) depends on its left (a), upper (b) and upper-left (c) neighbours only, all on
    earlier anti-diagonals, so each diagonal is reconstructed in one vectorised step.
    """
    h, w, bpp = filtered.shape
    rec = np.zeros((h + 1, w + 1, bpp), np.int32)  # zero row/column: neighbours outside = 0
    f = filtered.astype(np.int32)
    for d in range(h + w - 1):
        ys = np.arange(max(0, d - w + 1), min(h - 1, d) + 1)
        xs = d - ys
        a, b, c = rec[ys + 1, xs], rec[ys, xs + 1], rec[ys, xs]
        t = kinds[ys][:, None]
        p = a + b - c
        pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
        paeth = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
        pred = np.select([t == 1, t == 2, t == 3, t == 4], [a, b, (a + b) >> 1, paeth], 0)
        rec[ys + 1, xs + 1] = (f[ys, xs] + pred) & 0xFF
    return rec[1:, 1:].astype(np.uint8)


def _png_decode16(header: dict, idat: bytes, path) -> np.ndarray:
    h, w, c = header["height"], header["width"], _PNG_CHANNELS[header["colour_type"]]
    if header["interlace"]:
        raise ImageFileError(f"{path}: interlaced 16-bit PNG is not supported; save it without "
                             "interlacing, or as a float TIFF/EXR")
    try:
        raw = zlib.decompress(idat)
    except zlib.error as e:
        raise ImageFileError(f"{path}: corrupt PNG image data ({e})") from e
    stride = w * c * 2
    if len(raw) != h * (stride + 1):
        raise ImageFileError(f"{path}: truncated PNG image data ({len(raw)} bytes, expected "
                             f"{h * (stride + 1)})")
    rows = np.frombuffer(raw, np.uint8).reshape(h, stride + 1)
    kinds = rows[:, 0]
    if np.any(kinds > 4):
        raise ImageFileError(f"{path}: corrupt PNG (row filter type {int(kinds.max())})")
    pixels = _png_unfilter(rows[:, 1:].reshape(h, w, 2 * c), kinds)
    return pixels.reshape(h, -1).view(">u2").reshape(h, w, c).astype(np.uint16)


def _read_png(path) -> tuple[np.ndarray, int]:
    """(H, W, C) integer samples and the bit depth (8 or 16)."""
    data = Path(path).read_bytes()
    header, idat = _png_structure(data, path)
    if header["depth"] == 16:
        return _png_decode16(header, idat, path), 16
    import io as _pyio

    from PIL import Image

    try:
        with Image.open(_pyio.BytesIO(data)) as im:
            im.load()
            if im.mode in ("P", "PA", "1", "L;4"):
                im = im.convert("RGBA" if "transparency" in im.info or im.mode == "PA"
                                else "RGB")
            arr = np.asarray(im)
    except Exception as e:  # Pillow raises OSError/SyntaxError/ValueError on bad data
        raise ImageFileError(f"{path}: cannot decode PNG ({e})") from e
    if arr.dtype != np.uint8:  # e.g. 16-bit grey via Pillow's "I;16"; not reached for depth 16
        raise ImageFileError(f"{path}: unsupported PNG sample type {arr.dtype}")
    return (arr[..., None] if arr.ndim == 2 else arr), 8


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


def write_exr_channels(path, channels: dict, *, half: bool = False,
                       overwrite: bool = False) -> None:
    """Write ``{name: (H, W) array}`` as a single-part, ZIP-compressed scanline OpenEXR.

    Channels are stored as 32-bit float (``half=True``: 16-bit half). Names are written as
    given, e.g. ``"R"`` or Blender's ``"ViewLayer.Normal.X"``.
    """
    import OpenEXR

    if not channels:
        raise ValueError("write_exr_channels: channels: expected at least one channel")
    shape = None
    data = {}
    for name, arr in channels.items():
        a = np.asarray(arr)
        if a.ndim != 2:
            raise ValueError(
                f"write_exr_channels: channel {name!r}: expected (H, W), got {a.shape}")
        if shape is not None and a.shape != shape:
            raise ValueError(f"write_exr_channels: channel {name!r} has shape {a.shape}, "
                             f"expected {shape} like the others")
        shape = a.shape
        # A contiguous copy of each channel: OpenEXR.File writes strided views wrongly.
        data[name] = np.ascontiguousarray(a, dtype=np.float16 if half else np.float32)
    header = {"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage}
    with atomic_write(path, overwrite=overwrite) as tmp:
        OpenEXR.File(header, data).write(str(tmp))


def write_exr(path, image, *, alpha=None, half: bool = False, overwrite: bool = False) -> None:
    """Write a linear (H, W, 3) image (optionally with (H, W) ``alpha``) as OpenEXR R, G, B[, A]."""
    img = _as_image(image, "write_exr.image")
    chans = {"R": img[..., 0], "G": img[..., 1], "B": img[..., 2]}
    if alpha is not None:
        a = np.asarray(alpha, np.float64)
        if a.shape != img.shape[:2]:
            raise ValueError(f"write_exr.alpha: expected shape {img.shape[:2]}, got {a.shape}")
        chans["A"] = a
    write_exr_channels(path, chans, half=half, overwrite=overwrite)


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
# Images
# --------------------------------------------------------------------------------------------


def _as_image(image, name: str) -> np.ndarray:
    img = np.asarray(image, dtype=np.float64)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (H, W, 3), got {img.shape}")
    bad = int(np.count_nonzero(~np.isfinite(img)))
    if bad:
        raise ValueError(f"{name}: has {bad} NaN/Inf values")
    return img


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

        try:
            arr = np.asarray(iio.imread(path))
        except Exception as e:
            raise ImageFileError(f"{path}: cannot decode JPEG ({e})") from e
        arr = arr[..., None] if arr.ndim == 2 else arr
        return arr.astype(np.float64) / 255.0, True
    if suffix in _TIFF_EXT:
        import tifffile

        try:
            arr = np.asarray(tifffile.imread(path))
        except Exception as e:
            raise ImageFileError(f"{path}: cannot read TIFF ({e})") from e
        arr = arr[..., None] if arr.ndim == 2 else arr
        if np.issubdtype(arr.dtype, np.integer):
            return arr.astype(np.float64) / np.iinfo(arr.dtype).max, True
        return arr.astype(np.float64), False
    if suffix in _EXR_EXT:
        return _exr_rgba(path, layer).astype(np.float64), False
    if suffix in _NPY_EXT:
        try:
            arr = np.load(path, allow_pickle=False)
        except Exception as e:
            raise ImageFileError(f"{path}: cannot read .npy ({e})") from e
        arr = arr[..., None] if arr.ndim == 2 else arr
        if not np.issubdtype(arr.dtype, np.number):
            raise ImageFileError(f"{path}: expected numbers, got dtype {arr.dtype}")
        return arr.astype(np.float64), False
    raise ImageFileError(
        f"{path}: unsupported image type {suffix!r} (.png, .jpg, .tif, .exr, .npy)")


def read_image(path, *, linear: bool | None = None, alpha: bool = False,
               layer: str | None = None, dtype=np.float32):
    """Read an image as linear RGB, shape (H, W, 3).

    Args:
        path: ``.png`` (8 or 16 bit), ``.jpg``/``.jpeg`` (8 bit), ``.tif``/``.tiff`` (float or
            integer), ``.exr`` (OpenEXR, half or float) or ``.npy``.
        linear: whether the file's values are already linear. ``None`` (default) guesses from
            the format: integer PNG/JPEG/TIFF are sRGB-encoded and decoded with
            :func:`srgb_decode`; float TIFF, EXR and ``.npy`` are linear and returned as stored
            (HDR values above 1 kept). ``True``: integer samples are only scaled to [0, 1]
            (e.g. a normal map encoded as (n + 1) / 2). ``False``: decode from sRGB whatever
            the format.
        alpha: if True, return ``(rgb, alpha)`` with ``alpha`` (H, W) in [0, 1], or ``None`` if
            the file has none.
        layer: for a multi-layer EXR, the channel prefix, e.g. ``"ViewLayer.Combined"``.
        dtype: floating dtype of the result (float32 default).

    Grey images are repeated to three channels. Alpha is never sRGB-decoded (it is coverage) and
    colours are returned as stored: straight for PNG, premultiplied for EXR by that format's
    convention; difflight does not (un)premultiply. Use the alpha, e.g. ``alpha > 0.5``, as a
    mask or weight for fitting.
    """
    raw, display = _read_raw(path, layer=layer)
    c = raw.shape[-1]
    if raw.ndim != 3 or c not in (1, 2, 3, 4):
        raise ImageFileError(f"{path}: expected an image (H, W[, C]) with 1-4 channels, "
                             f"got shape {raw.shape}")
    colour = raw[..., :1].repeat(3, axis=-1) if c in (1, 2) else raw[..., :3]
    a = raw[..., -1] if c in (2, 4) else None
    if linear is False or (linear is None and display):
        colour = srgb_decode(colour)
    colour = colour.astype(dtype)
    if alpha:
        return colour, (None if a is None else a.astype(dtype))
    return colour


def write_png(path, linear, *, bits: int = 8, alpha=None, overwrite: bool = False) -> int:
    """Write linear RGB (H, W, 3) as an sRGB-encoded 8- or 16-bit PNG (with an sRGB chunk).

    Values outside [0, 1] are clipped; returns the number of clipped PIXELS (any channel out of
    range). ``alpha`` (H, W) in [0, 1], if given, is stored linearly as a fourth channel.
    NaN/Inf raise ``ValueError``.
    """
    if bits not in (8, 16):
        raise ValueError(f"write_png: bits must be 8 or 16, got {bits}")
    img = _as_image(linear, "write_png.linear")
    clipped = int(np.count_nonzero(np.any((img < 0) | (img > 1), axis=-1)))
    top = 2**bits - 1
    planes = srgb_encode(img)
    if alpha is not None:
        a = np.asarray(alpha, np.float64)
        if a.shape != img.shape[:2] or not np.all(np.isfinite(a)):
            raise ValueError(f"write_png.alpha: expected finite values of shape {img.shape[:2]}, "
                             f"got shape {a.shape}")
        planes = np.concatenate([planes, np.clip(a, 0, 1)[..., None]], axis=-1)
    data = np.round(planes * top).astype(np.uint8 if bits == 8 else np.uint16)
    encoded = _png_encode(data, srgb=True)
    with atomic_write(path, overwrite=overwrite) as tmp:
        tmp.write_bytes(encoded)
    return clipped


def _write_png_samples(path, samples: np.ndarray, *, overwrite: bool) -> None:
    """Integer samples (H, W, C) as they are (no colour encoding), e.g. masks, normal maps."""
    encoded = _png_encode(samples, srgb=False)
    with atomic_write(path, overwrite=overwrite) as tmp:
        tmp.write_bytes(encoded)


def write_float_image(path, linear, *, overwrite: bool = False) -> None:
    """Write a float32 linear (H, W, 3) image: ``.npy``, ``.tif``/``.tiff`` or ``.exr``."""
    suffix = Path(path).suffix.lower()
    if suffix in _EXR_EXT:
        return write_exr(path, linear, overwrite=overwrite)
    if suffix not in _NPY_EXT + _TIFF_EXT:
        raise ValueError(f"write_float_image: unsupported extension {suffix!r} (.npy, .tif, .exr)")
    img = np.asarray(linear, dtype=np.float32)
    with atomic_write(path, overwrite=overwrite) as tmp:
        if suffix in _NPY_EXT:
            with open(tmp, "wb") as f:
                np.save(f, img)
        else:
            import tifffile

            rgb = img.ndim == 3 and img.shape[-1] == 3
            tifffile.imwrite(tmp, img, photometric="rgb" if rgb else "minisblack")
    return None


def write_image(path, linear, *, bits: int = 8, overwrite: bool = False) -> int:
    """Write a linear (H, W, 3) image chosen by extension; returns the clipped-pixel count.

    ``.png``: sRGB-encoded ``bits``-bit PNG (values clipped to [0, 1]); ``.tif``/``.tiff``,
    ``.exr``, ``.npy``: float32 linear, nothing clipped (returns 0).
    """
    suffix = Path(path).suffix.lower()
    if suffix in _PNG_EXT:
        return write_png(path, linear, bits=bits, overwrite=overwrite)
    _as_image(linear, "write_image.linear")
    write_float_image(path, linear, overwrite=overwrite)
    return 0


# --------------------------------------------------------------------------------------------
# G-buffers
# --------------------------------------------------------------------------------------------

# Blender's pass names (source/blender/makesdna/DNA_scene_enums.h: RE_PASSNAME_*). Blender
# 2.8-4.x call the diffuse colour pass "DiffCol"; Blender 5 renamed it "Diffuse Color".
_BLENDER_PASSES = {
    "normal": (("Normal",), "XYZ"),
    "position": (("Position",), "XYZ"),
    "albedo": (("DiffCol", "Diffuse Color"), "RGB"),
}
_EXR_CHANNEL = re.compile(r"^(?:(?P<layer>.*)\.)?(?P<pass>[^.]+)\.(?P<chan>[^.]+)$")
_FOLDER_FILES = {
    "normal": (".exr", ".tif", ".tiff", ".npy", ".png"),
    "position": (".exr", ".tif", ".tiff", ".npy"),
    "albedo": (".exr", ".tif", ".tiff", ".npy", ".png", ".jpg", ".jpeg"),
    "mask": (".png", ".exr", ".tif", ".tiff", ".npy"),
}
_ALPHA_FULL = 0.999  # Combined.A at or above this is a fully covered pixel


def read_gbuffer(path, *, layer: str | None = None, normal_tol: float | None = 0.1) -> GBuffer:
    """Read a G-buffer from a ``.npz``, a Blender-style multi-channel ``.exr`` or a folder.

    Formats (chosen from the path):

    * ``.npz`` with arrays ``normal``, ``position`` (..., 3) and optional ``albedo`` (..., 3),
      ``mask`` (...) (booleans or numbers, non-zero = surface).
    * ``.exr``: channels named like Blender's multilayer EXR, ``<layer>.<pass>.<channel>``:
      ``Normal.X/Y/Z``, ``Position.X/Y/Z``, optional ``DiffCol.R/G/B`` (Blender 5:
      ``Diffuse Color.R/G/B``) as the albedo, and the mask from a one-channel ``Mask`` pass
      (non-zero = surface) or else from ``Combined.A`` (fully covered pixels,
      ``A >= 0.999``). The layer prefix (e.g. ``ViewLayer``) may be empty, as in files from
      the compositor's File Output node; with several layers pass ``layer=``.
    * a folder with ``normal.{exr,tif,npy,png}``, ``position.{exr,tif,npy}`` and optional
      ``albedo.{exr,tif,npy,png,jpg}``, ``mask.{png,exr,tif,npy}``. A PNG normal map stores
      ``(n + 1) / 2`` per channel (read linearly, no sRGB); a PNG/JPEG albedo is sRGB-decoded;
      a mask is its first channel > 0.5.

    Space: difflight shades in ONE space (view space by default). Blender's Normal and Position
    passes are in WORLD space; move them with ``dl.Camera(view_matrix).transform(gbuffer)`` (and
    the scene's lights with ``camera.transform(scene)``), or pass ``eye=camera.eye`` to shade.

    Validation: every problem found is listed in one :class:`GBufferFileError`: a missing
    channel, a shape mismatch, NaN/Inf inside the mask, normals whose length differs from 1 by
    more than ``normal_tol`` inside the mask (count and worst length; exact zero normals are
    allowed holes; ``None`` skips the check), negative albedo and an empty mask.

    Returns float32 arrays for EXR and folders, the stored float dtype for ``.npz``.
    """
    path = Path(path)
    if path.is_dir():
        arrays, where = _load_folder(path), f"{path}/"
    elif path.suffix.lower() == ".npz":
        arrays, where = _load_npz(path), str(path)
    elif path.suffix.lower() in _EXR_EXT:
        arrays, where = _load_exr(path, layer), str(path)
    elif not path.exists():
        raise GBufferFileError(f"{path}: no such file or folder")
    else:
        raise GBufferFileError(
            f"{path}: unsupported G-buffer type {path.suffix!r} (.npz, .exr or a folder)")
    return _validated_gbuffer(arrays, where, normal_tol)


def _load_npz(path: Path) -> dict:
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: np.asarray(f[k]) for k in f.files}
    except FileNotFoundError as e:
        raise GBufferFileError(f"{path}: no such file") from e
    except Exception as e:
        raise GBufferFileError(f"{path}: not a readable .npz file ({e})") from e
    problems = [f"missing array '{k}'" for k in ("normal", "position") if k not in arrays]
    unknown = sorted(set(arrays) - {"normal", "position", "albedo", "mask"})
    if unknown:
        problems.append(f"unknown arrays {unknown} (expected normal, position, albedo, mask)")
    arrays["_problems"] = problems
    return arrays


def _load_exr(path: Path, layer: str | None) -> dict:
    try:
        chans = read_exr_channels(path)
    except ImageFileError as e:
        raise GBufferFileError(str(e)) from e
    passes: dict[str, dict[str, dict[str, np.ndarray]]] = {}  # layer -> pass -> chan -> array
    for name, arr in chans.items():
        m = _EXR_CHANNEL.match(name)
        if m:
            passes.setdefault(m["layer"] or "", {}).setdefault(m["pass"], {})[m["chan"]] = arr
    if layer is None:
        with_normal = [lay for lay, p in passes.items() if "Normal" in p]
        candidates = with_normal or list(passes)
        if len(candidates) > 1:
            raise GBufferFileError(
                f"{path}: several layers {sorted(candidates)}; pass layer='...' to choose one")
        layer = candidates[0] if candidates else ""
    elif layer not in passes:
        raise GBufferFileError(f"{path}: no layer {layer!r}; the file has {sorted(passes)}")
    found = passes.get(layer, {})
    label = f"layer {layer!r}" if layer else "the file"
    arrays: dict = {"_problems": []}
    for key, (names, chan_ids) in _BLENDER_PASSES.items():
        name = next((n for n in names if n in found), None)
        if name is None:
            if key != "albedo":
                arrays["_problems"].append(
                    f"missing {names[0]} pass (channels {names[0]}.{'/'.join(chan_ids)}) in "
                    f"{label}; found passes {sorted(found)}")
            continue
        missing = [c for c in chan_ids if c not in found[name]]
        if missing:
            arrays["_problems"].append(f"pass {name} lacks channel(s) {missing}")
            continue
        arrays[key] = np.stack([found[name][c] for c in chan_ids], axis=-1)
    if "Mask" in found:
        if len(found["Mask"]) != 1:
            arrays["_problems"].append(
                f"pass Mask must have one channel, got {sorted(found['Mask'])}")
        else:
            arrays["mask"] = next(iter(found["Mask"].values())) != 0
    elif "A" in found.get("Combined", {}):
        arrays["mask"] = found["Combined"]["A"] >= _ALPHA_FULL
    return arrays


def _load_folder(path: Path) -> dict:
    arrays: dict = {"_problems": []}
    for key, suffixes in _FOLDER_FILES.items():
        files = [path / (key + s) for s in suffixes if (path / (key + s)).is_file()]
        if len(files) > 1:
            arrays["_problems"].append(f"several {key} files {[f.name for f in files]}; keep one")
            continue
        if not files:
            if key in ("normal", "position"):
                arrays["_problems"].append(
                    f"missing {key} file ({', '.join(key + s for s in suffixes)})")
            continue
        f = files[0]
        try:
            raw, display = _read_raw(f)
        except ImageFileError as e:
            arrays["_problems"].append(str(e))
            continue
        if raw.ndim != 3:
            arrays["_problems"].append(f"{f.name}: expected an image (H, W[, C]), got {raw.shape}")
            continue
        if key == "mask":
            arrays[key] = raw[..., 0] > 0.5
        elif key == "normal" and display:
            arrays[key] = (2.0 * raw[..., :3] - 1.0).astype(np.float32)  # (n + 1) / 2 encoding
        elif key == "albedo" and display:
            arrays[key] = srgb_decode(raw[..., :3]).astype(np.float32)
        else:
            arrays[key] = raw[..., :3].astype(np.float32)
    return arrays


def _validated_gbuffer(arrays: dict, where: str, normal_tol: float | None) -> GBuffer:
    problems = list(arrays.pop("_problems", []))  # the loader reports missing arrays
    shape = arrays["normal"].shape if "normal" in arrays else None
    if shape is None and "position" in arrays:
        shape = arrays["position"].shape
    ok = {}
    for name in ("normal", "position", "albedo"):
        a = arrays.get(name)
        if a is None:
            continue
        if not (np.issubdtype(a.dtype, np.number) or a.dtype == np.bool_):
            problems.append(f"'{name}' must be numeric, got dtype {a.dtype}")
        elif a.ndim < 1 or a.shape[-1] != 3:
            problems.append(f"'{name}' must have shape (..., 3), got {a.shape}")
        elif a.shape != shape:
            problems.append(f"'{name}' has shape {a.shape}, expected {shape} like 'normal'")
        else:
            ok[name] = a if np.issubdtype(a.dtype, np.floating) else a.astype(np.float64)
    mask = arrays.get("mask")
    if mask is not None:
        mask = np.asarray(mask)
        mask = mask != 0 if mask.dtype != np.bool_ else mask
        if shape is not None and mask.shape != shape[:-1]:
            problems.append(f"'mask' has shape {mask.shape}, expected {shape[:-1]}")
            mask = None
        elif not mask.any():
            problems.append("'mask' is empty (no pixel is set)")
    if shape is not None:
        inside = np.ones(shape[:-1], bool) if mask is None else mask
        for name, a in ok.items():
            bad = ~np.all(np.isfinite(a), axis=-1) & inside
            if bad.any():
                problems.append(f"'{name}' has {int(bad.sum())} pixel(s) with NaN or Inf inside "
                                "the mask")
        if "normal" in ok and normal_tol is not None:
            with np.errstate(invalid="ignore", over="ignore"):
                length = np.linalg.norm(ok["normal"].astype(np.float64), axis=-1)
            off = inside & np.isfinite(length) & (length != 0) & (np.abs(length - 1) > normal_tol)
            if off.any():
                worst = length[off][np.argmax(np.abs(length[off] - 1))]
                problems.append(
                    f"'normal' has {int(off.sum())} pixel(s) inside the mask whose length is "
                    f"off 1 by more than {normal_tol} (worst {worst:.4g}); fix the pass, mask "
                    "those pixels, or pass normal_tol=None")
        if "albedo" in ok:
            neg = np.any(ok["albedo"] < 0, axis=-1) & inside
            if neg.any():
                problems.append(f"'albedo' has {int(neg.sum())} pixel(s) with negative values")
    if problems:
        raise GBufferFileError(f"{where}: invalid G-buffer: " + "; ".join(problems))
    return GBuffer(normal=ok["normal"], position=ok["position"], albedo=ok.get("albedo"),
                   mask=mask)


def write_gbuffer(path, gbuffer: GBuffer, *, layer: str = "ViewLayer",
                  overwrite: bool = False) -> None:
    """Write a :class:`GBuffer` that :func:`read_gbuffer` reads back identically.

    ``.npz``: arrays as stored. ``.exr``: float32 Blender-style channels
    ``<layer>.Normal.X/Y/Z``, ``<layer>.Position.X/Y/Z``, ``<layer>.DiffCol.R/G/B`` and the mask
    as ``<layer>.Mask.V`` (1 = surface); ``layer=""`` writes ``Normal.X`` etc. Any other path is
    a folder: ``normal.exr``, ``position.exr``, ``albedo.exr`` (float, exact) and ``mask.png``.
    Image G-buffers only for ``.exr`` and folders: shape (H, W, 3).
    """
    if not isinstance(gbuffer, GBuffer):
        raise TypeError(f"write_gbuffer.gbuffer: expected a GBuffer, got {type(gbuffer).__name__}")
    path = Path(path)
    fields = {"normal": gbuffer.normal, "position": gbuffer.position, "albedo": gbuffer.albedo,
              "mask": gbuffer.mask}
    arrays = {k: np.asarray(v) for k, v in fields.items() if v is not None}
    if path.suffix.lower() == ".npz":
        with atomic_write(path, overwrite=overwrite) as tmp:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, **arrays)
        return
    if arrays["normal"].ndim != 3:
        raise ValueError(f"write_gbuffer.gbuffer: .exr and folders hold images (H, W, 3), got "
                         f"normal of shape {arrays['normal'].shape}; use .npz")
    if path.suffix.lower() in _EXR_EXT:
        prefix = f"{layer}." if layer else ""
        chans = {}
        for key, (names, ids) in _BLENDER_PASSES.items():
            if key in arrays:
                for i, c in enumerate(ids):
                    chans[f"{prefix}{names[0]}.{c}"] = arrays[key][..., i]
        if "mask" in arrays:
            chans[f"{prefix}Mask.V"] = arrays["mask"].astype(np.float32)
        write_exr_channels(path, chans, overwrite=overwrite)
        return
    targets = {k: path / (k + (".png" if k == "mask" else ".exr")) for k in arrays}
    if not overwrite:
        existing = [str(t) for t in targets.values() if t.exists()]
        if existing:
            raise FileExistsError(f"{existing[0]}: exists; pass overwrite=True (--overwrite) to "
                                  "replace it")
    for key, target in targets.items():
        if key == "mask":
            _write_png_samples(target, (arrays[key] * 255).astype(np.uint8)[..., None],
                               overwrite=overwrite)
        else:
            a = arrays[key]
            write_exr_channels(target, {c: a[..., i] for i, c in enumerate("RGB")},
                               overwrite=overwrite)


# Scene files (re-exported; defined in ._scenefile, which imports this module lazily).
from ._scenefile import (  # noqa: E402
    SceneFileError,
    parameter_getter,
    read_fit_spec,
    read_scene,
    scene_from_dict,
    scene_to_dict,
    write_scene,
)

# Mesh files (re-exported; defined in ._meshio, through trimesh).
__all__ += ["read_mesh", "write_mesh", "MeshFileError"]
from ._meshio import MeshFileError, read_mesh, write_mesh  # noqa: E402
