"""Reading and writing images and G-buffers (the only module of difflight that touches files).

Colour: 8/16-bit images are sRGB-encoded; the maths is linear. :func:`srgb_encode` and
:func:`srgb_decode` are the exact piecewise IEC 61966-2-1 transfer functions (not a 2.2 power).
Every writer writes to a temporary file beside the target and renames it into place, so an
interrupted run never leaves a truncated file, and refuses to overwrite unless told.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path

import numpy as np

from ._gbuffer import GBuffer

__all__ = [
    "srgb_encode",
    "srgb_decode",
    "atomic_write",
    "write_png",
    "write_float_image",
    "read_gbuffer",
    "GBufferFileError",
]

# IEC 61966-2-1 constants.
_SRGB_A = 0.055
_SRGB_GAMMA = 2.4
_SRGB_LINEAR_SLOPE = 12.92
_SRGB_LINEAR_CUTOFF = 0.0031308  # in linear units
_SRGB_ENCODED_CUTOFF = 0.04045  # in encoded units


class GBufferFileError(ValueError):
    """A G-buffer file is missing, unreadable or holds invalid arrays; the message lists why."""


def srgb_encode(linear) -> np.ndarray:
    """Linear [0, 1] to sRGB-encoded [0, 1] (values outside are clipped first)."""
    x = np.clip(np.asarray(linear, dtype=np.float64), 0.0, 1.0)
    lo = _SRGB_LINEAR_SLOPE * x
    hi = (1 + _SRGB_A) * np.power(x, 1 / _SRGB_GAMMA) - _SRGB_A
    return np.where(x <= _SRGB_LINEAR_CUTOFF, lo, hi)


def srgb_decode(encoded) -> np.ndarray:
    """sRGB-encoded [0, 1] to linear [0, 1]."""
    e = np.clip(np.asarray(encoded, dtype=np.float64), 0.0, 1.0)
    lo = e / _SRGB_LINEAR_SLOPE
    hi = np.power((e + _SRGB_A) / (1 + _SRGB_A), _SRGB_GAMMA)
    return np.where(e <= _SRGB_ENCODED_CUTOFF, lo, hi)


@contextlib.contextmanager
def atomic_write(path, *, overwrite: bool = False):
    """Yield a temporary path beside ``path``; rename it to ``path`` only if the block succeeds."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path}: exists; pass overwrite=True (--overwrite) to replace it")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.stem}.", suffix=path.suffix + ".part",
                               dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_png(path, linear, *, bits: int = 8, overwrite: bool = False) -> int:
    """Write linear RGB (H, W, 3) as an sRGB-encoded PNG. Returns the number of clipped values."""
    import imageio.v3 as iio

    if bits not in (8, 16):
        raise ValueError(f"write_png: bits must be 8 or 16, got {bits}")
    img = np.asarray(linear, dtype=np.float64)
    if not np.all(np.isfinite(img)):
        raise ValueError(f"write_png: image has {int((~np.isfinite(img)).sum())} NaN/Inf values")
    clipped = int(np.count_nonzero((img < 0) | (img > 1)))
    top = 2**bits - 1
    data = np.round(srgb_encode(img) * top).astype(np.uint8 if bits == 8 else np.uint16)
    with atomic_write(path, overwrite=overwrite) as tmp:
        iio.imwrite(tmp, data, extension=".png")
    return clipped


def write_float_image(path, linear, *, overwrite: bool = False) -> None:
    """Write a float32 linear image: ``.npy`` or ``.tif``/``.tiff`` (through tifffile)."""
    img = np.asarray(linear, dtype=np.float32)
    suffix = Path(path).suffix.lower()
    with atomic_write(path, overwrite=overwrite) as tmp:
        if suffix == ".npy":
            with open(tmp, "wb") as f:
                np.save(f, img)
        elif suffix in (".tif", ".tiff"):
            import tifffile

            tifffile.imwrite(tmp, img)
        else:
            raise ValueError(f"write_float_image: unsupported extension {suffix!r} (.npy, .tif)")


def read_gbuffer(path) -> GBuffer:
    """Read a ``.npz`` G-buffer with arrays ``normal``, ``position`` and optional ``albedo``, ``mask``.

    Every problem found is reported in one :class:`GBufferFileError`.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as f:
            arrays = {k: np.asarray(f[k]) for k in f.files}
    except FileNotFoundError as e:
        raise GBufferFileError(f"{path}: no such file") from e
    except Exception as e:
        raise GBufferFileError(f"{path}: not a readable .npz file ({e})") from e
    problems = []
    for name in ("normal", "position"):
        if name not in arrays:
            problems.append(f"missing array '{name}'")
    unknown = sorted(set(arrays) - {"normal", "position", "albedo", "mask"})
    if unknown:
        problems.append(f"unknown arrays {unknown}")
    shape = arrays["normal"].shape if "normal" in arrays else None
    for name in ("normal", "position", "albedo"):
        a = arrays.get(name)
        if a is None:
            continue
        if a.ndim < 1 or a.shape[-1] != 3:
            problems.append(f"'{name}' must have shape (..., 3), got {a.shape}")
        elif shape is not None and a.shape != shape:
            problems.append(f"'{name}' has shape {a.shape}, expected {shape} like 'normal'")
        elif not np.issubdtype(a.dtype, np.number):
            problems.append(f"'{name}' must be numeric, got dtype {a.dtype}")
    mask = arrays.get("mask")
    if mask is not None:
        mask = mask.astype(bool) if np.issubdtype(mask.dtype, np.number) else mask
        if shape is not None and mask.shape != shape[:-1]:
            problems.append(f"'mask' has shape {mask.shape}, expected {shape[:-1]}")
        elif not mask.any():
            problems.append("'mask' is empty (no pixel is set)")
    if not problems:
        inside = np.ones(shape[:-1], bool) if mask is None else mask
        for name in ("normal", "position", "albedo"):
            a = arrays.get(name)
            if a is not None:
                bad = int((~np.all(np.isfinite(a), axis=-1) & inside).sum())
                if bad:
                    problems.append(f"'{name}' has {bad} pixel(s) with NaN or Inf inside the mask")
    if problems:
        raise GBufferFileError(f"{path}: invalid G-buffer: " + "; ".join(problems))
    return GBuffer(
        normal=arrays["normal"].astype(np.float64),
        position=arrays["position"].astype(np.float64),
        albedo=None if "albedo" not in arrays else arrays["albedo"].astype(np.float64),
        mask=mask,
    )
