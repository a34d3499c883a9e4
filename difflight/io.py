"""Images, G-buffers and scene files: the public face of every file difflight reads or writes.

Colour
    The maths is linear. 8/16-bit PNG and 8-bit JPEG files are taken as sRGB-encoded and decoded
    with the exact piecewise IEC 61966-2-1 transfer function (:func:`srgb_decode`, not a 2.2
    power); float TIFF, OpenEXR and ``.npy`` files are taken as linear. ``linear=`` overrides the
    guess (``True``: the integers are linear data such as an encoded normal map; ``False``: the
    floats are sRGB-encoded).

Precision (what each reader returns)
    8- and 16-bit integer images (PNG, JPEG, integer TIFF) and half or float32 OpenEXR/TIFF
    data come back as float32. ``.npy``/``.npz`` data keeps float64 (so does a float64 TIFF: no
    reader loses precision); float16 and every other number type (integers, booleans) are
    upcast to float32, exactly. NumPy stores bfloat16 as raw 2-byte records (``|V2``), which
    no reader can tell from other bytes: such arrays are an error asking for float32. Complex
    data is an error. ``read_image(dtype=...)`` overrides the policy. (A :class:`GBuffer` holds
    JAX arrays: float64 stays float64 only under ``jax_enable_x64``.)

Output safety
    Every writer writes a temporary file beside the target (``.NAME.XXXXXXXX.EXT.part``),
    flushes it to disk and only then moves it into place, so an interrupted run never leaves a
    truncated file, and the old file stays intact if writing fails. On an exception, Ctrl-C,
    SIGTERM or SIGHUP the temporary is removed (the signals then end the process as they would
    have); after SIGKILL, when nothing can run, the next write of the same target removes that
    target's temporaries untouched for 10 minutes. Errors name the target, not the temporary.
    Writers refuse to replace an existing file unless ``overwrite=True`` (the CLI's
    ``--overwrite``), and refuse what they could not read back: NaN/Inf, empty images, shapes
    other than (H, W, 3), values beyond float32's (or half's) range.

G-buffers
    :func:`read_gbuffer` reads a ``.npz``, a multi-channel OpenEXR following Blender's view-layer
    pass names (``ViewLayer.Normal.X`` ...), or a folder of per-channel images, and reports every
    problem in one :class:`GBufferFileError`. See :func:`read_gbuffer` for the conventions.

Scene files
    :func:`read_scene`, :func:`write_scene`, :func:`read_fit_spec`, :func:`scene_to_dict`,
    :func:`scene_from_dict` and :func:`parameter_getter` (JSON and TOML) live in
    ``difflight._scenefile``, re-exported here.

Layers
    sRGB, :func:`atomic_write` and the decoding of one image file live in ``difflight._files``
    (re-exported here), which imports neither this module nor ``_scenefile``; ``_scenefile``
    imports ``_files``; this module imports both. These three are the only modules of
    difflight that touch files.
"""

from __future__ import annotations

import json
import re
import warnings
from pathlib import Path
from typing import NamedTuple

import numpy as np

from ._camera import Camera
from ._files import (
    _EXR_EXT,
    _NPY_EXT,
    _PNG_EXT,
    _TIFF_EXT,
    ImageFileError,
    _dtype_problem,
    _png_encode,
    _policy_float,
    _read_raw,
    atomic_write,
    read_exr_channels,
    srgb_decode,
    srgb_encode,
)
from ._gbuffer import GBuffer
from ._scene import Scene
from ._scenefile import (
    SceneFileError,
    parameter_getter,
    read_fit_spec,
    read_scene,
    scene_from_dict,
    scene_to_dict,
    write_scene,
)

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
    "read_blender",
    "BlenderExport",
    "GBufferWarning",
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


class GBufferFileError(ValueError):
    """A G-buffer file is missing, unreadable or holds invalid arrays; the message lists why."""


# --------------------------------------------------------------------------------------------
# OpenEXR (the `OpenEXR` package, 3.x API: OpenEXR.File)
# --------------------------------------------------------------------------------------------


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
        data[name] = np.ascontiguousarray(
            _narrowed(a, np.float16 if half else np.float32, f"write_exr_channels: {name!r}"))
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


# --------------------------------------------------------------------------------------------
# Images
# --------------------------------------------------------------------------------------------


def _as_image(image, name: str) -> np.ndarray:
    """``image`` as float64 (H, W, 3), H and W > 0, finite; else ValueError naming ``name``."""
    img = np.asarray(image)
    if np.iscomplexobj(img):
        raise ValueError(f"{name}: must be real numbers, got dtype {img.dtype}")
    img = img.astype(np.float64)
    if img.ndim != 3 or img.shape[-1] != 3:
        raise ValueError(f"{name}: expected shape (H, W, 3), got {img.shape}")
    if img.size == 0:
        raise ValueError(f"{name}: empty image, shape {img.shape}")
    bad = int(np.count_nonzero(~np.isfinite(img)))
    if bad:
        raise ValueError(f"{name}: has {bad} NaN/Inf values")
    return img


def _narrowed(a, dtype, name: str) -> np.ndarray:
    """``a`` cast to the float ``dtype``; ValueError if a finite value overflows to Inf."""
    a = np.asarray(a)
    with np.errstate(over="ignore"):
        out = a.astype(dtype)
    over = int(np.count_nonzero(np.isfinite(a) & ~np.isfinite(out)))
    if over:
        raise ValueError(f"{name}: {over} value(s) beyond the range of {np.dtype(dtype).name} "
                         f"(max {np.finfo(dtype).max:.6g})")
    return out


def read_image(path, *, linear: bool | None = None, alpha: bool = False,
               layer: str | None = None, dtype=None):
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
        dtype: floating dtype of the result; ``None`` (default): the module's precision policy
            (float32, or float64 for float64 ``.npy``/TIFF data).

    Grey images are repeated to three channels. Alpha is never sRGB-decoded (it is coverage) and
    colours are returned as stored: straight for PNG, premultiplied for EXR by that format's
    convention; difflight does not (un)premultiply. Use the alpha, e.g. ``alpha > 0.5``, as a
    mask or weight for fitting.
    """
    raw, display = _read_raw(path, layer=layer)
    if raw.ndim != 3 or raw.shape[-1] not in (1, 2, 3, 4) or raw.size == 0:
        raise ImageFileError(f"{path}: expected an image (H, W[, C]) with 1-4 channels and "
                             f"H, W > 0, got shape {raw.shape}")
    c = raw.shape[-1]
    dtype = (np.float32 if display else raw.dtype) if dtype is None else dtype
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
    if suffix not in _NPY_EXT + _TIFF_EXT + _EXR_EXT:
        raise ValueError(f"write_float_image: unsupported extension {suffix!r} (.npy, .tif, .exr)")
    img = _narrowed(_as_image(linear, "write_float_image.linear"), np.float32,
                    "write_float_image.linear")
    if suffix in _EXR_EXT:
        return write_exr(path, img, overwrite=overwrite)
    with atomic_write(path, overwrite=overwrite) as tmp:
        if suffix in _NPY_EXT:
            with open(tmp, "wb") as f:
                np.save(f, img)
        else:
            import tifffile

            tifffile.imwrite(tmp, img, photometric="rgb")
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
_ALPHA_FULL = 0.999  # coverage at or above this is a fully covered pixel
# Where a render says how much of a pixel a surface covers, in the order looked for: a
# one-channel Mask or Alpha pass (a File Output node's inputs), the view layer's Combined.A,
# the File Output node's Image.A.
_COVERAGE = (("Mask", None), ("Alpha", None), ("Combined", "A"), ("Image", "A"))
_DEPTH_PASS = "Depth"  # the view layer's Depth.Z, a File Output node's Depth.V
_NO_SURFACE_DEPTH = 1e9  # Blender writes depth 1e10 where a ray hits nothing (film background)
_UNIT = 1e-6  # normals this close to unit length are float rounding, kept as stored
_STRICT_TOL, _RENDER_TOL = 0.1, 0.01  # the default normal_tol, strict and not
_SHOWN_PIXELS = 8  # pixel coordinates named in an error


class GBufferWarning(UserWarning):
    """:func:`read_gbuffer` dropped pixels from the mask (their passes disagree)."""


def read_gbuffer(path, *, layer: str | None = None, normal_tol: float | None | str = "auto",
                 strict: bool | None = None) -> GBuffer:
    """Read a G-buffer from a ``.npz``, a Blender-style multi-channel ``.exr`` or a folder.

    Formats (chosen from the path):

    * ``.npz`` with arrays ``normal``, ``position`` (..., 3) and optional ``albedo`` (..., 3),
      ``mask`` (...) (booleans or numbers, non-zero = surface).
    * ``.exr``: a render, with channels named like Blender's multilayer EXR,
      ``<layer>.<pass>.<channel>``: ``Normal.X/Y/Z``, ``Position.X/Y/Z``, optional
      ``DiffCol.R/G/B`` (Blender 5: ``Diffuse Color.R/G/B``) as the albedo. The layer prefix
      (e.g. ``ViewLayer``) may be empty, as in files from the compositor's File Output node;
      with several layers pass ``layer=``. The mask holds the pixels a surface covers fully
      (coverage ``>= 0.999``), the coverage taken from a one-channel ``Mask`` or ``Alpha`` pass,
      else ``Combined.A`` (view layer) or ``Image.A`` (File Output node); and never a pixel
      with no surface: a zero normal, or a ``Depth`` that is infinite or ``>= 1e9`` (Blender's
      1e10 for the film background), so an opaque film (alpha 1 everywhere) or a file with no
      coverage at all still masks the background out. Where every pixel is a surface and the
      file has no coverage, the mask is ``None``.
    * a folder with ``normal.{exr,tif,npy,png}``, ``position.{exr,tif,npy}`` and optional
      ``albedo.{exr,tif,npy,png,jpg}``, ``mask.{png,exr,tif,npy}``. A PNG normal map stores
      ``(n + 1) / 2`` per channel (read linearly, no sRGB); a PNG/JPEG albedo is sRGB-decoded;
      a mask is its first channel > 0.5.

    Space: difflight shades in ONE space (view space by default). Blender's Normal and Position
    passes are in WORLD space; move them with ``dl.Camera(view_matrix).transform(gbuffer)`` (and
    the scene's lights with ``camera.transform(scene)``), or use :func:`read_blender`.

    Mixed pixels: a renderer averages the Normal (and Diffuse Color) pass over a pixel's samples
    but keeps one sample of Position and Depth, so a pixel at a silhouette, whose samples hit
    two surfaces or a surface and the background, has a normal shorter than 1 and a position
    that belongs to one of them. Inside the mask, a normal whose length is off 1 by more than
    ``normal_tol`` marks such a pixel:

    * ``strict=False`` (the default for ``.exr``, a render): those pixels leave the mask, with
      their count in a :class:`GBufferWarning`, and the other normals in the mask are
      renormalised (those within 1e-6 of unit length are kept as stored);
    * ``strict=True`` (the default for ``.npz`` and folders, difflight's own arrays, where such
      a normal is a bug): they are an error naming the pixels.

    ``normal_tol="auto"`` is 0.01 when not strict (it catches a pixel that a surface covers to
    99 %, whose normal averages in the background's zero normal) and 0.1 when strict; ``None``
    skips the check (nothing dropped, nothing renormalised). Exact zero normals in a ``.npz``
    or folder mask are allowed holes.

    Validation: every problem found is listed in one :class:`GBufferFileError`: a missing
    channel, a shape mismatch, an empty image, complex or non-numeric data, NaN/Inf inside the
    mask or in a float mask itself, off-length normals (strict mode), negative albedo and an
    empty mask.

    Arrays follow the module's precision policy: float32, or float64 where a ``.npz`` or
    ``.npy`` file stores float64.
    """
    path = Path(path)
    render = path.suffix.lower() in _EXR_EXT and not path.is_dir()
    strict = (not render) if strict is None else strict
    if not isinstance(strict, bool):
        raise TypeError(f"read_gbuffer.strict: expected True, False or None, got {strict!r}")
    tol = _normal_tol(normal_tol, strict)
    if path.is_dir():
        arrays, where = _load_folder(path), f"{path}/"
    elif path.suffix.lower() == ".npz":
        arrays, where = _load_npz(path), str(path)
    elif render:
        arrays, where = _load_exr(path, layer), str(path)
    elif not path.exists():
        raise GBufferFileError(f"{path}: no such file or folder")
    else:
        raise GBufferFileError(
            f"{path}: unsupported G-buffer type {path.suffix!r} (.npz, .exr or a folder)")
    return _validated_gbuffer(arrays, where, tol, strict)


def _normal_tol(normal_tol, strict: bool) -> float | None:
    """The tolerance ``normal_tol`` stands for; ValueError naming it if it is not one."""
    if isinstance(normal_tol, str) and normal_tol == "auto":
        return _STRICT_TOL if strict else _RENDER_TOL
    if normal_tol is None:
        return None
    if isinstance(normal_tol, bool) or not isinstance(normal_tol, (int, float, np.floating)) \
            or not 0 <= normal_tol < np.inf:
        raise ValueError(f"read_gbuffer.normal_tol: expected 'auto', None or a finite number "
                         f">= 0, got {normal_tol!r}")
    return float(normal_tol)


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


def _exr_passes(path: Path, layer: str | None) -> tuple[dict, str]:
    """The passes ``{pass: {channel: (H, W)}}`` of one layer of a multilayer EXR, and a label
    for messages; a file with several layers needs ``layer``."""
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
    return passes.get(layer, {}), (f"layer {layer!r}" if layer else "the file")


def _load_exr(path: Path, layer: str | None) -> dict:
    found, label = _exr_passes(path, layer)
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
    coverage = _coverage(found, arrays["_problems"])
    if "normal" in arrays:
        surface = _has_surface(arrays["normal"], found)
        if coverage is None and surface.all():
            return arrays  # no coverage, nothing but surface: no mask
        full = True if coverage is None else coverage >= _ALPHA_FULL
        if coverage is None or coverage.shape == surface.shape:
            arrays["mask"] = full & surface
    return arrays


def _coverage(found: dict, problems: list) -> np.ndarray | None:
    """The render's coverage (H, W) (see :data:`_COVERAGE`), or None; a NaN/Inf in it is a
    problem (a pixel whose coverage is unknown is neither in nor out)."""
    for pass_name, chan in _COVERAGE:
        chans = found.get(pass_name, {})
        if chan is None and chans:
            if len(chans) != 1:
                problems.append(f"pass {pass_name} must have one channel, got {sorted(chans)}")
                return None
            values = next(iter(chans.values()))
        elif chan is not None and chan in chans:
            values = chans[chan]
        else:
            continue
        bad = int(np.count_nonzero(~np.isfinite(values)))
        if bad:
            problems.append(f"'mask' has {bad} NaN/Inf value(s) (pass {pass_name})")
        return values
    return None


def _has_surface(normal: np.ndarray, found: dict) -> np.ndarray:
    """Pixels where a ray hit something: a non-zero normal and, where the file has a depth
    pass, a finite depth below Blender's background value."""
    surface = np.any(normal != 0, axis=-1)
    depth_chans = found.get(_DEPTH_PASS, {})
    if len(depth_chans) == 1:
        depth = next(iter(depth_chans.values()))
        if depth.shape == surface.shape:
            with np.errstate(invalid="ignore"):
                surface &= np.isfinite(depth) & (np.abs(depth) < _NO_SURFACE_DEPTH)
    return surface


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
            bad = int(np.count_nonzero(~np.isfinite(raw[..., 0])))
            if bad:
                arrays["_problems"].append(f"{f.name}: {bad} NaN/Inf value(s) in the mask")
            arrays[key] = raw[..., 0] > 0.5
        elif key == "normal" and display:
            arrays[key] = (2.0 * raw[..., :3] - 1.0).astype(np.float32)  # (n + 1) / 2 encoding
        elif key == "albedo" and display:
            arrays[key] = srgb_decode(raw[..., :3]).astype(np.float32)
        else:
            arrays[key] = raw[..., :3]  # float, in the reader's precision policy
    return arrays


def _validated_gbuffer(arrays: dict, where: str, normal_tol: float | None,
                       strict: bool = True) -> GBuffer:
    problems = list(arrays.pop("_problems", []))  # the loader reports missing arrays
    first = "normal" if "normal" in arrays else "position"
    shape = arrays[first].shape if first in arrays else None
    if shape is not None and 0 in shape:
        problems.append(f"'{first}' is empty (shape {shape}): no pixel to shade")
    for name in ("normal", "position", "albedo", "mask"):
        dtype_problem = None if name not in arrays else _dtype_problem(arrays[name].dtype)
        if dtype_problem:
            problems.append(f"'{name}' {dtype_problem}")
            del arrays[name]
    ok = {}
    for name in ("normal", "position", "albedo"):
        a = arrays.get(name)
        if a is None:
            continue
        if a.ndim < 1 or a.shape[-1] != 3:
            problems.append(f"'{name}' must have shape (..., 3), got {a.shape}")
        elif a.shape != shape:
            problems.append(f"'{name}' has shape {a.shape}, expected {shape} like '{first}'")
        else:
            ok[name] = _policy_float(a)
    mask = arrays.get("mask")
    if mask is not None:
        mask = np.asarray(mask)
        bad = int(np.count_nonzero(~np.isfinite(mask))) if mask.dtype != np.bool_ else 0
        if bad:
            problems.append(f"'mask' has {bad} NaN/Inf value(s)")
        mask = np.nan_to_num(mask) != 0 if mask.dtype != np.bool_ else mask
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
            ok["normal"], mask = _checked_normals(ok["normal"], mask, inside, normal_tol,
                                                  strict, where, problems)
        if "albedo" in ok:
            neg = np.any(ok["albedo"] < 0, axis=-1) & inside
            if neg.any():
                problems.append(f"'albedo' has {int(neg.sum())} pixel(s) with negative values")
    if problems:
        raise GBufferFileError(f"{where}: invalid G-buffer: " + "; ".join(problems))
    return GBuffer(normal=ok["normal"], position=ok["position"], albedo=ok.get("albedo"),
                   mask=mask)


def _checked_normals(normal, mask, inside, tol: float, strict: bool, where: str,
                     problems: list):
    """The normal-length check of :func:`read_gbuffer`: strict, off-length normals inside the
    mask are a problem; otherwise they leave the mask (with a warning) and the rest of the mask
    is renormalised. Returns ``(normal, mask)``."""
    off = _off_length(normal, inside, tol)
    if strict:
        if off is not None:
            problems.append(_off_length_problem(normal, off, tol))
        return normal, mask
    if off is not None:
        mask = inside & ~off
        _warn_dropped(where, normal, off, tol)
        if not mask.any():
            problems.append(f"'mask' is empty once the {int(off.sum())} mixed pixel(s) are "
                            "dropped; pass normal_tol=None to keep them")
    return _renormalised(normal, inside if mask is None else mask), mask


def _lengths(normal: np.ndarray) -> np.ndarray:
    with np.errstate(invalid="ignore", over="ignore"):
        return np.linalg.norm(normal.astype(np.float64), axis=-1)


def _off_length(normal: np.ndarray, inside: np.ndarray, tol: float) -> np.ndarray | None:
    """Pixels inside the mask whose non-zero, finite normal is off unit length by more than
    ``tol`` (mixed samples), or None if there is none."""
    length = _lengths(normal)
    off = inside & np.isfinite(length) & (length != 0) & (np.abs(length - 1) > tol)
    return off if off.any() else None


def _pixel_list(off: np.ndarray) -> str:
    """The first few (row, column) indices of ``off``, for a message."""
    idx = [tuple(int(i) for i in ij) for ij in np.argwhere(off)]
    shown = ", ".join(str(ij) for ij in idx[:_SHOWN_PIXELS])
    return shown + (f" and {len(idx) - _SHOWN_PIXELS} more" if len(idx) > _SHOWN_PIXELS else "")


def _off_length_problem(normal: np.ndarray, off: np.ndarray, tol: float) -> str:
    length = _lengths(normal)
    worst = length[off][np.argmax(np.abs(length[off] - 1))]
    return (f"'normal' has {int(off.sum())} pixel(s) inside the mask whose length is off 1 by "
            f"more than {tol} (worst {worst:.4g}) at (row, column) {_pixel_list(off)}: mixed "
            "samples at silhouettes (render with a 0.01 px pixel filter) or a broken pass; "
            "pass strict=False to drop them from the mask, or normal_tol=None to keep them")


def _warn_dropped(where: str, normal: np.ndarray, off: np.ndarray, tol: float) -> None:
    length = _lengths(normal)[off]
    warnings.warn(
        f"{where}: dropped {int(off.sum())} pixel(s) from the mask whose passes disagree "
        f"(normal length off 1 by more than {tol}, from {length.min():.4g} to "
        f"{length.max():.4g}: samples of several surfaces, or of a surface and the background, "
        f"averaged in one pixel) at (row, column) {_pixel_list(off)}; a 0.01 px pixel filter "
        "avoids most of them; strict=True makes this an error", GBufferWarning, stacklevel=5)


def _renormalised(normal: np.ndarray, where: np.ndarray) -> np.ndarray:
    """``normal`` with the vectors at ``where`` scaled to unit length, except zero ones and
    those already within :data:`_UNIT` of it (float rounding: kept bit for bit)."""
    length = _lengths(normal)
    fix = where & np.isfinite(length) & (length != 0) & (np.abs(length - 1) > _UNIT)
    if not fix.any():
        return normal
    out = normal.copy()
    out[fix] = (normal[fix] / length[fix][:, None]).astype(normal.dtype)
    return out


class BlenderExport(NamedTuple):
    """What :func:`read_blender` returns: everything in VIEW space, ready for ``fitting.fit``.

    ``gbuffer``: the :class:`GBuffer` (normals, positions, albedo, mask); ``target``: the
    rendered Combined pass (H, W, 3), linear; ``scene``: the lights and material of
    ``scene.json``; ``camera``: the :class:`~difflight.Camera` that moved them;
    ``intrinsics``: the camera's lens, sensor, fit, shift and resolution (``camera.json``; see
    :func:`difflight.blender.camera_matrix`); ``info``: ``blender.json`` (what the export read,
    and its warnings).
    """

    gbuffer: GBuffer
    target: np.ndarray
    scene: Scene
    camera: Camera
    intrinsics: dict
    info: dict


def read_blender(folder, *, layer: str | None = None, normal_tol: float | None | str = "auto",
                 strict: bool | None = None) -> BlenderExport:
    """Read the folder written by ``scripts/blender_export.py`` (run inside Blender).

    ``render.exr`` is read with :func:`read_gbuffer` (``layer``, ``normal_tol`` and ``strict``
    as there) and its Combined RGB (a File Output node's Image) is the target; ``camera.json``
    gives the view matrix, ``scene.json`` the difflight scene (world space in the file), and
    both the G-buffer and the scene are moved to view space. The G-buffer keeps the Diffuse
    Color pass as its albedo only where the scene's ``kd`` is ``"albedo"`` (the meshes' colours
    differ); otherwise ``kd`` is their shared colour and the albedo is dropped. In view space
    ``shade``'s default eye at the origin is right::

        b = dl.io.read_blender("OUT/")
        result = fitting.fit(b.scene, (b.gbuffer, b.target), free=lambda s: s.lights[0].diffuse)
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise FileNotFoundError(f"read_blender: {folder}: no such folder (write it with "
                                "scripts/blender_export.py)")
    missing = [n for n in ("render.exr", "camera.json", "scene.json")
               if not (folder / n).is_file()]
    if missing:
        raise FileNotFoundError(f"read_blender: {folder}: missing {', '.join(missing)} (write "
                                "them with scripts/blender_export.py)")
    cam_data = _read_json(folder / "camera.json")
    try:
        camera = Camera(np.asarray(cam_data["view_matrix"], np.float64))
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"{folder / 'camera.json'}: view_matrix: {e}") from e
    exr = folder / "render.exr"
    gbuffer = read_gbuffer(exr, layer=layer, normal_tol=normal_tol, strict=strict)
    found, label = _exr_passes(exr, layer)
    colour = found.get("Combined") or found.get("Image") or {}
    if not all(c in colour for c in "RGB"):
        raise GBufferFileError(f"{exr}: no Combined (or Image) pass with R, G, B in {label}")
    target = np.stack([colour[c] for c in "RGB"], axis=-1)
    scene = read_scene(folder / "scene.json")
    if scene.material.kd is not None:  # one source of truth for K_d: the scene file's colour
        gbuffer = GBuffer(gbuffer.normal, gbuffer.position, None, gbuffer.mask)
    info_path = folder / "blender.json"
    info = _read_json(info_path) if info_path.is_file() else {}
    return BlenderExport(camera.transform(gbuffer), target, camera.transform(scene), camera,
                         dict(cam_data.get("intrinsics", {})), info)


def _read_json(path: Path):
    try:
        return json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable JSON file ({e})") from e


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


# Mesh files (re-exported; defined in ._meshio, through trimesh).
__all__ += ["read_mesh", "write_mesh", "MeshFileError"]
from ._meshio import MeshFileError, read_mesh, write_mesh  # noqa: E402
