"""difflight.io: sRGB, image round trips, G-buffer files, validation messages, atomic writes.

Independent references: published sRGB values, Pillow/imageio/tifffile/OpenEXR used directly as
second readers and writers, and a naive per-byte PNG filter implementation written here.
"""

from __future__ import annotations

import ast
import os
import struct
import zlib
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import OpenEXR
import pytest
import tifffile

import difflight as dl
from difflight import _files, io

RNG = np.random.default_rng(7)


def _difflight_imports(module) -> set[str]:
    """The difflight modules that ``module``'s source imports anywhere (functions included)."""
    tree = ast.parse(Path(module.__file__).read_text(encoding="utf-8"))
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            found |= {node.module} if node.module else {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("difflight"):
            found.add(node.module.removeprefix("difflight").lstrip(".") or "difflight")
        elif isinstance(node, ast.Import):
            found |= {a.name.removeprefix("difflight.") for a in node.names
                      if a.name.startswith("difflight.")}
    return found


def test_file_modules_stand_in_layers():
    # _files <- _scenefile <- io: no module imports one above it, not even lazily.
    from difflight import _scenefile

    assert not {"io", "_scenefile"} & _difflight_imports(_files)
    assert "io" not in _difflight_imports(_scenefile)
    assert {"_files", "_scenefile"} <= _difflight_imports(io)
    assert io.read_scene is _scenefile.read_scene and io.atomic_write is _files.atomic_write


# --------------------------------------------------------------------------------------------
# sRGB
# --------------------------------------------------------------------------------------------


def test_srgb_published_constants():
    # IEC 61966-2-1: a = 0.055, gamma = 2.4, slope 12.92, cut-offs 0.0031308 / 0.04045.
    assert (_files._SRGB_A, _files._SRGB_GAMMA, _files._SRGB_LINEAR_SLOPE) == (0.055, 2.4, 12.92)
    assert (_files._SRGB_LINEAR_CUTOFF, _files._SRGB_ENCODED_CUTOFF) == (0.0031308, 0.04045)
    # Widely tabulated values: 8-bit 128 -> 0.2158605 linear; 18 % grey -> 0.4613561 encoded;
    # the linear segment's ends; the end points.
    np.testing.assert_allclose(io.srgb_decode(128 / 255), 0.21586050011389923, rtol=1e-12)
    np.testing.assert_allclose(io.srgb_encode(0.18), 0.46135612950044164, rtol=1e-12)
    np.testing.assert_allclose(io.srgb_encode(0.0031308), 0.040449936, rtol=1e-12)
    np.testing.assert_allclose(io.srgb_decode(0.04045), 0.04045 / 12.92, rtol=1e-12)
    assert io.srgb_encode(0.0) == 0.0 and io.srgb_encode(1.0) == pytest.approx(1.0, abs=1e-15)
    assert io.srgb_decode(1.0) == pytest.approx(1.0, abs=1e-15)
    # Not a 2.2 power: mid-grey differs from 0.5 ** 2.2 by more than 0.3 %.
    assert abs(io.srgb_decode(0.5) - 0.5**2.2) > 3e-3


def test_srgb_inverse_float64():
    x = np.concatenate([np.linspace(0, 1, 200001), np.linspace(0.0031, 0.0032, 2001),
                        np.linspace(0.0404, 0.0405, 2001)])
    assert x.dtype == np.float64
    np.testing.assert_allclose(io.srgb_decode(io.srgb_encode(x)), x, atol=1e-6, rtol=0)
    np.testing.assert_allclose(io.srgb_encode(io.srgb_decode(x)), x, atol=1e-6, rtol=0)
    assert np.all(np.diff(io.srgb_encode(np.linspace(0, 1, 10001))) > 0)


# --------------------------------------------------------------------------------------------
# PNG / JPEG
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("bits", [8, 16])
def test_png_round_trip_within_quantisation(tmp_path, bits):
    x = RNG.uniform(-0.2, 1.2, size=(9, 13, 3))
    path = tmp_path / f"a{bits}.png"
    clipped = io.write_png(path, x, bits=bits)
    assert clipped == int(np.count_nonzero(np.any((x < 0) | (x > 1), axis=-1)))
    y = io.read_image(path, dtype=np.float64)
    assert y.shape == x.shape and y.dtype == np.float64
    top = 2**bits - 1
    want = io.srgb_encode(np.clip(x, 0, 1))
    # in encoded units the error is at most half a quantisation step
    assert np.max(np.abs(io.srgb_encode(y) - want)) <= 0.5 / top + 1e-9
    # an independent reader gives the same integers (Pillow handles 8 bit correctly)
    if bits == 8:
        np.testing.assert_array_equal(iio.imread(path), np.round(want * 255).astype(np.uint8))


def _naive_png(samples: np.ndarray, filters) -> bytes:
    """A reference PNG encoder: per-byte loops, a given filter type per row (0-4)."""
    h, w, c = samples.shape
    depth = 16 if samples.dtype == np.uint16 else 8
    raw = samples.astype(">u2" if depth == 16 else np.uint8).tobytes()
    bpp = c * depth // 8
    stride = w * bpp
    out, prev = bytearray(), bytes(stride)
    for y in range(h):
        row = raw[y * stride:(y + 1) * stride]
        ft = filters[y % len(filters)]
        out.append(ft)
        for i in range(stride):
            a = row[i - bpp] if i >= bpp else 0
            b = prev[i]
            cc = prev[i - bpp] if i >= bpp else 0
            if ft == 0:
                pred = 0
            elif ft == 1:
                pred = a
            elif ft == 2:
                pred = b
            elif ft == 3:
                pred = (a + b) // 2
            else:
                p = a + b - cc
                pa, pb, pc = abs(p - a), abs(p - b), abs(p - cc)
                pred = a if pa <= pb and pa <= pc else (b if pb <= pc else cc)
            out.append((row[i] - pred) % 256)
        prev = row

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(
            ">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ctype = {1: 0, 2: 4, 3: 2, 4: 6}[c]
    ihdr = struct.pack(">IIBBBBB", w, h, depth, ctype, 0, 0, 0)
    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr)
            + chunk(b"IDAT", zlib.compress(bytes(out))) + chunk(b"IEND", b""))


@pytest.mark.parametrize("channels", [1, 2, 3, 4])
def test_png16_decoder_all_filter_types(tmp_path, channels):
    # random rows, and rows of bytes 0..4, where Paeth's tie between b and c matters
    small = RNG.integers(0, 5, size=(8, 7, channels, 2))
    samples = np.concatenate([RNG.integers(0, 65536, size=(6, 7, channels)),
                              small[..., 0] * 256 + small[..., 1]]).astype(np.uint16)
    path = tmp_path / "f.png"
    path.write_bytes(_naive_png(samples, filters=[0, 1, 2, 3, 4, 4, 3, 1]))
    rgb, alpha = io.read_image(path, linear=True, alpha=True, dtype=np.float64)
    colour = samples[..., :3] if channels >= 3 else np.repeat(samples[..., :1], 3, axis=-1)
    np.testing.assert_array_equal(rgb, colour / 65535.0)
    if channels in (2, 4):
        np.testing.assert_array_equal(alpha, samples[..., -1] / 65535.0)
    else:
        assert alpha is None


@pytest.mark.parametrize("channels", [1, 3, 4])
def test_png16_is_not_truncated_to_8_bits(tmp_path, channels):
    # Samples that differ only in their low byte: an 8-bit reader or writer merges them.
    high = RNG.integers(0, 256, size=(5, 6, channels))
    samples = (high * 256 + RNG.integers(1, 256, size=high.shape)).astype(np.uint16)
    path = tmp_path / "w.png"
    path.write_bytes(_naive_png(samples, filters=[0]))
    back = io.read_image(path, linear=True, alpha=True, dtype=np.float64)
    planes = np.concatenate([back[0], back[1][..., None]], -1) if channels == 4 else back[0]
    np.testing.assert_array_equal(planes * 65535.0, np.broadcast_to(samples, planes.shape))
    # the writer: IHDR says 16 bits and the samples read back are not 8-bit values widened
    x = RNG.uniform(size=(9, 11, 3))
    io.write_png(tmp_path / "x.png", x, bits=16)
    data = (tmp_path / "x.png").read_bytes()
    assert data[24] == 16  # IHDR bit depth (signature 8, length 4, type 4, width 4, height 4)
    assert list(_png_chunk_offsets(data)) == [b"IHDR", b"sRGB", b"IDAT", b"IEND"]
    got = io.read_image(tmp_path / "x.png", linear=True, dtype=np.float64) * 65535.0
    want = np.round(io.srgb_encode(x) * 65535.0)
    np.testing.assert_array_equal(got, want)
    assert np.count_nonzero(want % 257) > want.size // 2


def test_png8_alpha_is_not_srgb_decoded(tmp_path):
    rgba = RNG.integers(0, 256, size=(5, 6, 4)).astype(np.uint8)
    path = tmp_path / "rgba.png"
    iio.imwrite(path, rgba)  # Pillow as an independent writer
    rgb, alpha = io.read_image(path, alpha=True, dtype=np.float64)
    np.testing.assert_allclose(rgb, io.srgb_decode(rgba[..., :3] / 255.0), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(alpha, rgba[..., 3] / 255.0)
    assert io.read_image(path).shape == (5, 6, 3)


def test_png_linear_option_and_grey(tmp_path):
    grey = RNG.integers(0, 256, size=(4, 5)).astype(np.uint8)
    path = tmp_path / "g.png"
    iio.imwrite(path, grey)
    lin = io.read_image(path, linear=True, dtype=np.float64)
    np.testing.assert_array_equal(lin, np.repeat(grey[..., None] / 255.0, 3, axis=-1))
    dec = io.read_image(path, dtype=np.float64)
    np.testing.assert_allclose(dec, io.srgb_decode(lin), atol=1e-15)


def test_jpeg_8bit_decoded_from_srgb(tmp_path):
    enc = np.zeros((32, 16, 3), np.uint8)  # two flat halves aligned to JPEG's 16-pixel MCUs
    enc[:16] = (200, 120, 40)
    enc[16:] = (30, 90, 160)
    path = tmp_path / "p.jpg"
    iio.imwrite(path, enc, quality=100)
    y = io.read_image(path, dtype=np.float64)
    away = np.r_[0:12, 20:32]  # chroma upsampling blurs the rows next to the edge
    assert np.max(np.abs(io.srgb_encode(y) - enc / 255.0)[away]) < 3 / 255
    assert np.max(np.abs(y - enc / 255.0)[away]) > 0.1  # decoded, not just scaled


@pytest.mark.parametrize("bits", [8, 16])
def test_truncated_png_is_reported(tmp_path, bits):
    path = tmp_path / "t.png"
    io.write_png(path, RNG.uniform(size=(20, 20, 3)), bits=bits)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(io.ImageFileError, match=r"t\.png: truncated PNG"):
        io.read_image(path)


def _png_chunk_offsets(data: bytes) -> dict:
    """{chunk type: (offset of its data, length)} of a PNG, read with struct (independently)."""
    out, pos = {}, 8
    while pos < len(data):
        (length,) = struct.unpack(">I", data[pos:pos + 4])
        out.setdefault(data[pos + 4:pos + 8], (pos + 8, length))
        pos += 12 + length
    return out


@pytest.mark.parametrize("where, message", [("crc", "IDAT: CRC error"), ("data", "corrupt PNG"),
                                            ("type", "corrupt PNG")])
def test_corrupt_png_is_reported(tmp_path, where, message):
    path = tmp_path / "c.png"
    io.write_png(path, RNG.uniform(size=(4, 4, 3)))
    data = bytearray(path.read_bytes())
    start, length = _png_chunk_offsets(bytes(data))[b"IDAT"]
    data[{"crc": start + length, "data": start + length // 2, "type": start - 2}[where]] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(io.ImageFileError, match=rf"c\.png: .*{message}"):
        io.read_image(path)


def test_missing_and_unsupported_images(tmp_path):
    with pytest.raises(io.ImageFileError, match="no such file"):
        io.read_image(tmp_path / "nope.png")
    (tmp_path / "x.bmp").write_bytes(b"BM")
    with pytest.raises(io.ImageFileError, match="unsupported image type '.bmp'"):
        io.read_image(tmp_path / "x.bmp")


def test_write_png_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="bits must be 8 or 16"):
        io.write_png(tmp_path / "a.png", np.zeros((2, 2, 3)), bits=12)
    with pytest.raises(ValueError, match=r"write_png.linear: expected shape \(H, W, 3\)"):
        io.write_png(tmp_path / "a.png", np.zeros((2, 2)))
    bad = np.zeros((2, 2, 3))
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="1 NaN/Inf"):
        io.write_png(tmp_path / "a.png", bad)
    assert not any(tmp_path.iterdir())


# --------------------------------------------------------------------------------------------
# Float TIFF / EXR
# --------------------------------------------------------------------------------------------


def test_tiff_float32_exact(tmp_path):
    x = RNG.normal(size=(6, 7, 3)).astype(np.float32) * 10  # HDR and negative values kept
    path = tmp_path / "a.tif"
    io.write_float_image(path, x)
    np.testing.assert_array_equal(tifffile.imread(path), x)  # independent reader
    y = io.read_image(path)
    assert y.dtype == np.float32
    np.testing.assert_array_equal(y, x)


def test_exr_float32_exact_and_half(tmp_path):
    x = (RNG.normal(size=(6, 7, 3)) * 10).astype(np.float32)
    path = tmp_path / "a.exr"
    io.write_exr(path, x, alpha=np.full((6, 7), 0.5))
    np.testing.assert_array_equal(io.read_image(path), x)
    rgb, alpha = io.read_image(path, alpha=True)
    np.testing.assert_array_equal(alpha, np.full((6, 7), 0.5, np.float32))
    # an independent reader: OpenEXR itself
    chans = OpenEXR.File(str(path), separate_channels=True).channels()
    for i, c in enumerate("RGB"):
        np.testing.assert_array_equal(chans[c].pixels, x[..., i])
    io.write_exr(tmp_path / "h.exr", x, half=True)
    np.testing.assert_array_equal(io.read_image(tmp_path / "h.exr"),
                                  x.astype(np.float16).astype(np.float32))


def test_exr_read_from_independent_writer_and_layers(tmp_path):
    x = RNG.uniform(size=(3, 4, 3)).astype(np.float32)
    path = tmp_path / "l.exr"
    chans = {f"ViewLayer.Combined.{c}": np.ascontiguousarray(x[..., i])
             for i, c in enumerate("RGB")}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 chans).write(str(path))
    with pytest.raises(io.ImageFileError, match="layer="):
        io.read_image(path)
    np.testing.assert_array_equal(io.read_image(path, layer="ViewLayer.Combined"), x)


def test_write_image_dispatch(tmp_path):
    x = RNG.uniform(size=(3, 4, 3)).astype(np.float32)
    for ext in ("npy", "tif", "exr"):
        assert io.write_image(tmp_path / f"a.{ext}", x) == 0
        np.testing.assert_array_equal(io.read_image(tmp_path / f"a.{ext}"), x)
    assert io.write_image(tmp_path / "a.png", x * 2) == int(np.any(x * 2 > 1, axis=-1).sum())


# --------------------------------------------------------------------------------------------
# Atomic writes
# --------------------------------------------------------------------------------------------


def _assert_only(folder, names):
    assert sorted(os.listdir(folder)) == sorted(names), "a temporary or partial file remains"


@pytest.mark.parametrize("error", [OSError("disk full"), KeyboardInterrupt()])
def test_png_failure_mid_write_keeps_old_file(tmp_path, monkeypatch, error):
    path = tmp_path / "out.png"
    io.write_png(path, np.full((4, 4, 3), 0.25))
    old = path.read_bytes()
    real = type(path).write_bytes

    def half_then_fail(self, data):
        real(self, data[: len(data) // 2])
        raise error

    monkeypatch.setattr(type(path), "write_bytes", half_then_fail)
    with pytest.raises(type(error)):
        io.write_png(path, np.full((4, 4, 3), 0.75), overwrite=True)
    monkeypatch.undo()
    assert path.read_bytes() == old
    _assert_only(tmp_path, ["out.png"])


def test_tiff_and_exr_failure_mid_write(tmp_path, monkeypatch):
    x = np.ones((3, 3, 3), np.float32)
    io.write_float_image(tmp_path / "a.tif", x)
    io.write_exr(tmp_path / "a.exr", x)
    old = {n: (tmp_path / n).read_bytes() for n in ("a.tif", "a.exr")}

    def partial_tiff(path, data, **kw):
        with open(path, "wb") as f:
            f.write(b"II*\x00partial")
        raise OSError("interrupted")

    class PartialExr:
        def __init__(self, *a, **k):
            pass

        def write(self, path):
            with open(path, "wb") as f:
                f.write(b"v/1\x01partial")
            raise RuntimeError("interrupted")

    monkeypatch.setattr(tifffile, "imwrite", partial_tiff)
    monkeypatch.setattr(OpenEXR, "File", PartialExr)
    with pytest.raises(OSError, match="interrupted"):
        io.write_float_image(tmp_path / "a.tif", 2 * x, overwrite=True)
    with pytest.raises(RuntimeError, match="interrupted"):
        io.write_exr(tmp_path / "a.exr", 2 * x, overwrite=True)
    with pytest.raises(OSError):
        io.write_float_image(tmp_path / "new.tif", x)
    monkeypatch.undo()
    for n, data in old.items():
        assert (tmp_path / n).read_bytes() == data
    _assert_only(tmp_path, ["a.tif", "a.exr"])


def test_no_overwrite_without_permission(tmp_path):
    path = tmp_path / "a.png"
    io.write_png(path, np.zeros((2, 2, 3)))
    old = path.read_bytes()
    with pytest.raises(FileExistsError, match="overwrite"):
        io.write_png(path, np.ones((2, 2, 3)))
    assert path.read_bytes() == old
    io.write_png(path, np.ones((2, 2, 3)), overwrite=True)
    assert path.read_bytes() != old
    _assert_only(tmp_path, ["a.png"])


def test_written_files_get_ordinary_permissions(tmp_path):
    umask = os.umask(0o022)
    try:
        io.write_png(tmp_path / "a.png", np.zeros((2, 2, 3)))
        assert (tmp_path / "a.png").stat().st_mode & 0o777 == 0o644  # not mkstemp's 0600
        os.chmod(tmp_path / "a.png", 0o640)
        io.write_png(tmp_path / "a.png", np.ones((2, 2, 3)), overwrite=True)
        assert (tmp_path / "a.png").stat().st_mode & 0o777 == 0o640  # replaced file's mode kept
    finally:
        os.umask(umask)


# --------------------------------------------------------------------------------------------
# G-buffers
# --------------------------------------------------------------------------------------------


def _gbuffer(h=6, w=8, albedo=True, mask=True):
    g = dl.scenes.sphere_on_plane(h, w)
    normal = np.array(g.normal, np.float32)
    position = np.array(g.position, np.float32)
    m = np.array(g.mask)
    normal[~m] = (0.0, 0.0, 1.0)  # keep normals unit everywhere for the mask-less variants
    alb = RNG.uniform(size=normal.shape).astype(np.float32) if albedo else None
    return dict(normal=normal, position=position, albedo=alb, mask=m if mask else None)


def _assert_same_gbuffer(g, arrays):
    for k in ("normal", "position", "albedo", "mask"):
        got, want = getattr(g, k), arrays[k]
        if want is None:
            assert got is None, k
        else:
            np.testing.assert_array_equal(np.asarray(got), want, err_msg=k)


def _write_blender_exr(path, arrays, layer="ViewLayer", diffuse="DiffCol", extra=None):
    """What Blender's multilayer EXR looks like, written with OpenEXR directly."""
    pre = f"{layer}." if layer else ""
    chans = {}
    for key, pas, ids in (("normal", "Normal", "XYZ"), ("position", "Position", "XYZ"),
                          ("albedo", diffuse, "RGB")):
        if arrays.get(key) is not None:
            for i, c in enumerate(ids):
                chans[f"{pre}{pas}.{c}"] = np.ascontiguousarray(arrays[key][..., i], np.float32)
    h, w = arrays["normal"].shape[:2]
    for c in "RGBA":
        chans[f"{pre}Combined.{c}"] = np.ones((h, w), np.float32)
    chans[f"{pre}Depth.Z"] = np.ones((h, w), np.float32)
    chans.update(extra or {})
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 chans).write(str(path))


@pytest.mark.parametrize("diffuse", ["DiffCol", "Diffuse Color"])
def test_blender_exr_reads_directly(tmp_path, diffuse):
    a = _gbuffer(mask=False)
    path = tmp_path / "blender.exr"
    _write_blender_exr(path, a, diffuse=diffuse)
    g = io.read_gbuffer(path)
    h, w = a["normal"].shape[:2]
    _assert_same_gbuffer(g, {**a, "mask": np.ones((h, w), bool)})  # Combined.A = 1: all covered


def test_blender_exr_mask_from_combined_alpha_and_compositor_names(tmp_path):
    a = _gbuffer(mask=False, albedo=False)
    alpha = np.ones(a["normal"].shape[:2], np.float32)
    alpha[0, :3] = (0.0, 0.5, 0.9995)
    path = tmp_path / "c.exr"
    _write_blender_exr(path, a, layer="", extra={"Combined.A": alpha})
    g = io.read_gbuffer(path)
    _assert_same_gbuffer(g, {**a, "mask": alpha >= 0.999})


def test_gbuffer_exr_round_trip_and_channel_names(tmp_path):
    a = _gbuffer()
    path = tmp_path / "g.exr"
    io.write_gbuffer(path, dl.GBuffer(**a))
    names = set(OpenEXR.File(str(path), separate_channels=True).channels())
    assert {"ViewLayer.Normal.X", "ViewLayer.Normal.Y", "ViewLayer.Normal.Z",
            "ViewLayer.Position.X", "ViewLayer.DiffCol.R", "ViewLayer.Mask.V"} <= names
    _assert_same_gbuffer(io.read_gbuffer(path), a)
    b = _gbuffer(albedo=False, mask=False)
    io.write_gbuffer(tmp_path / "h.exr", dl.GBuffer(**b), layer="")
    _assert_same_gbuffer(io.read_gbuffer(tmp_path / "h.exr"), b)


def test_gbuffer_npz_and_folder_round_trip(tmp_path):
    a = _gbuffer()
    io.write_gbuffer(tmp_path / "g.npz", dl.GBuffer(**a))
    _assert_same_gbuffer(io.read_gbuffer(tmp_path / "g.npz"), a)
    io.write_gbuffer(tmp_path / "folder", dl.GBuffer(**a))
    assert sorted(os.listdir(tmp_path / "folder")) == ["albedo.exr", "mask.png", "normal.exr",
                                                       "position.exr"]
    _assert_same_gbuffer(io.read_gbuffer(tmp_path / "folder"), a)
    with pytest.raises(FileExistsError):
        io.write_gbuffer(tmp_path / "folder", dl.GBuffer(**a))


def test_gbuffer_folder_png_normals_and_albedo(tmp_path):
    a = _gbuffer()
    folder = tmp_path / "f"
    folder.mkdir()
    n8 = np.round((a["normal"] + 1) / 2 * 255).astype(np.uint8)  # (n + 1) / 2 encoding
    iio.imwrite(folder / "normal.png", n8)
    alb8 = np.round(io.srgb_encode(a["albedo"]) * 255).astype(np.uint8)
    iio.imwrite(folder / "albedo.png", alb8)
    iio.imwrite(folder / "mask.png", a["mask"].astype(np.uint8) * 255)
    io.write_float_image(folder / "position.tif", a["position"])
    g = io.read_gbuffer(folder)
    np.testing.assert_allclose(np.asarray(g.normal), n8 / 255.0 * 2 - 1, atol=1e-6)
    assert np.max(np.abs(np.asarray(g.normal) - a["normal"])) <= 1 / 255 + 1e-6
    np.testing.assert_allclose(np.asarray(g.albedo), io.srgb_decode(alb8 / 255.0), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(g.position), a["position"])
    np.testing.assert_array_equal(np.asarray(g.mask), a["mask"])


def test_exr_missing_normal(tmp_path):
    a = _gbuffer()
    path = tmp_path / "m.exr"
    chans = {f"ViewLayer.Position.{c}": np.ascontiguousarray(a["position"][..., i])
             for i, c in enumerate("XYZ")}
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 chans).write(str(path))
    with pytest.raises(io.GBufferFileError,
                       match=r"m\.exr: invalid G-buffer: missing Normal pass \(channels "
                             r"Normal\.X/Y/Z\) in layer 'ViewLayer'; found passes \['Position'\]"):
        io.read_gbuffer(path)


def test_mismatched_sizes_between_normal_and_position(tmp_path):
    folder = tmp_path / "f"
    io.write_float_image(folder / "normal.exr", np.tile([0.0, 0.0, 1.0], (4, 5, 1)))
    io.write_float_image(folder / "position.exr", np.zeros((4, 6, 3)))
    with pytest.raises(io.GBufferFileError,
                       match=r"'position' has shape \(4, 6, 3\), expected \(4, 5, 3\) "
                             r"like 'normal'"):
        io.read_gbuffer(folder)


@pytest.mark.parametrize("ext", ["exr", "npz"])
def test_nan_in_position(tmp_path, ext):
    a = _gbuffer()
    a["position"][1, 2, 0] = np.nan
    a["position"][0, 0, 1] = np.inf
    a["mask"][0, 0] = False  # outside the mask: not counted
    io.write_gbuffer(tmp_path / f"n.{ext}", dl.GBuffer(**a))
    with pytest.raises(io.GBufferFileError,
                       match=r"'position' has 1 pixel\(s\) with NaN or Inf inside the mask"):
        io.read_gbuffer(tmp_path / f"n.{ext}")


def test_every_problem_in_one_error(tmp_path):
    a = _gbuffer()
    a["normal"][0, 0] *= 0.5  # |n| = 0.5
    a["normal"][0, 1] *= 1.3  # |n| = 1.3
    a["normal"][0, 2] = 0.0  # zero normal: an allowed hole, not reported
    a["mask"][0, :3] = True
    a["position"][2, 2] = np.nan
    a["albedo"][3, 3, 1] = -0.5
    np.savez(tmp_path / "bad.npz", **{k: v for k, v in a.items() if v is not None},
             extra=np.zeros(3))
    with pytest.raises(io.GBufferFileError) as err:
        io.read_gbuffer(tmp_path / "bad.npz")
    msg = str(err.value)
    assert "unknown arrays ['extra']" in msg
    assert "'position' has 1 pixel(s) with NaN" in msg
    assert "'normal' has 2 pixel(s) inside the mask whose length is off 1 by more than 0.1 " \
           "(worst 0.5)" in msg
    assert "'albedo' has 1 pixel(s) with negative values" in msg
    # the unit-length check can be turned off
    np.savez(tmp_path / "ok.npz", normal=a["normal"], position=np.zeros_like(a["position"]))
    io.read_gbuffer(tmp_path / "ok.npz", normal_tol=None)


def test_empty_mask_and_missing_files(tmp_path):
    a = _gbuffer()
    np.savez(tmp_path / "e.npz", normal=a["normal"], position=a["position"],
             mask=np.zeros(a["mask"].shape, bool))
    with pytest.raises(io.GBufferFileError, match=r"'mask' is empty"):
        io.read_gbuffer(tmp_path / "e.npz")
    (tmp_path / "empty").mkdir()
    with pytest.raises(io.GBufferFileError) as err:
        io.read_gbuffer(tmp_path / "empty")
    assert "missing normal file" in str(err.value) and "missing position file" in str(err.value)
    with pytest.raises(io.GBufferFileError, match="no such file"):
        io.read_gbuffer(tmp_path / "nothing.exr")
    (tmp_path / "t.exr").write_bytes(b"v/1\x01 not really")
    with pytest.raises(io.GBufferFileError, match="cannot read OpenEXR"):
        io.read_gbuffer(tmp_path / "t.exr")


def test_several_layers_need_a_choice(tmp_path):
    a = _gbuffer(albedo=False, mask=False)
    pre = {}
    for lay in ("Front", "Back"):
        for key, pas in (("normal", "Normal"), ("position", "Position")):
            for i, c in enumerate("XYZ"):
                pre[f"{lay}.{pas}.{c}"] = np.ascontiguousarray(a[key][..., i])
    path = tmp_path / "two.exr"
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 pre).write(str(path))
    with pytest.raises(io.GBufferFileError, match=r"several layers \['Back', 'Front'\]"):
        io.read_gbuffer(path)
    _assert_same_gbuffer(io.read_gbuffer(path, layer="Back"), a)


def test_world_space_gbuffer_to_view_space(tmp_path):
    """Blender's passes are world space: Camera.transform moves them into view space."""
    a = _gbuffer(albedo=False)
    cam = dl.look_at(eye=(1.0, 2.0, 3.0), target=(0.0, 0.0, -4.0), up=(0.0, 1.0, 0.0))
    m = np.asarray(cam.view_matrix, np.float64)
    r, t = m[:3, :3], m[:3, 3]
    world = {"normal": (a["normal"] @ r).astype(np.float32),  # R^T n, rows: n @ R
             "position": ((a["position"] - t) @ r).astype(np.float32),
             "albedo": None, "mask": a["mask"]}
    io.write_gbuffer(tmp_path / "w.exr", dl.GBuffer(**world))
    g = cam.transform(io.read_gbuffer(tmp_path / "w.exr"))
    np.testing.assert_allclose(np.asarray(g.normal), a["normal"], atol=2e-6)
    np.testing.assert_allclose(np.asarray(g.position), a["position"], atol=1e-5)
