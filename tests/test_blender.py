"""Renders in, with defaults (issue 20).

Part 1 needs no Blender: synthetic EXRs, written with OpenEXR, that mimic what Cycles writes
(a ray-cast scene super-sampled per pixel: the Normal and Diffuse Color passes averaged over a
pixel's samples, Position and Depth one sample, the background with a zero normal, position 0
and depth 1e10), in the view layer's naming and the File Output node's, with a transparent and
an opaque film.
"""

from __future__ import annotations

import warnings

import numpy as np
import OpenEXR
import pytest

from difflight import io

_BACKGROUND_DEPTH = 1e10  # what Blender writes where a ray hits nothing


# --------------------------------------------------------------------------------------------
# A tiny ray caster: a sphere in front of a wall that covers the left part of the image
# --------------------------------------------------------------------------------------------


def _cast(x, y):
    """Orthographic rays along -z through (x, y): surface id (0 none, 1 wall, 2 sphere),
    normal, position, depth and albedo per ray, all float64."""
    x, y = np.broadcast_arrays(x, y)
    centre, radius = np.array([9.3, 6.1]), 4.2
    d2 = (x - centre[0]) ** 2 + (y - centre[1]) ** 2
    on_sphere = d2 < radius**2
    on_wall = ~on_sphere & (x < 12.6)
    sid = np.where(on_sphere, 2, np.where(on_wall, 1, 0))
    z_sphere = 10.0 + np.sqrt(np.maximum(radius**2 - d2, 0.0))
    z = np.where(on_sphere, z_sphere, 0.0)
    normal = np.zeros(x.shape + (3,))
    normal[on_sphere] = np.stack([x - centre[0], y - centre[1], z_sphere - 10.0], -1)[on_sphere]
    normal[on_sphere] /= radius
    normal[on_wall] = (0.0, 0.0, 1.0)
    position = np.where(sid[..., None] > 0, np.stack([x, y, z], -1), 0.0)
    depth = np.where(sid > 0, 30.0 - z, _BACKGROUND_DEPTH)
    albedo = np.zeros(x.shape + (3,))
    albedo[on_sphere], albedo[on_wall] = (0.8, 0.3, 0.2), (0.2, 0.5, 0.7)
    return sid, normal, position, depth, albedo


def _render(h=12, w=16, samples=4):
    """The passes of a ``samples`` x ``samples`` super-sampled render, and the pixels whose
    samples all hit one surface and agree (the mask read_gbuffer should find)."""
    offsets = (np.arange(samples) + 0.5) / samples
    yy, xx = np.mgrid[0:h, 0:w]
    sx = xx[..., None, None] + offsets[None, None, None, :]
    sy = yy[..., None, None] + offsets[None, None, :, None]
    sid, normal, position, depth, albedo = _cast(sx, sy)
    flat = (h, w, samples * samples)
    sid = sid.reshape(flat)
    centre = (samples // 2) * samples + samples // 2  # the one sample Position and Depth keep
    passes = {
        "normal": normal.reshape(flat + (3,)).mean(axis=2),
        "position": position.reshape(flat + (3,))[:, :, centre],
        "depth": depth.reshape(flat)[:, :, centre],
        "albedo": albedo.reshape(flat + (3,)).mean(axis=2),
        "alpha": (sid > 0).mean(axis=2),
    }
    whole = np.all(sid == sid[..., :1], axis=-1) & (sid[..., 0] > 0)
    # ... and whose samples agree: at a grazing silhouette a curved surface turns so fast that
    # one pixel's normals spread by tens of degrees (their mean is shorter than 0.99)
    agree = np.linalg.norm(passes["normal"], axis=-1) >= 0.99
    return passes, whole & agree


def _channels(passes, naming="view layer", film="transparent", coverage=None):
    """EXR channels for ``passes`` named as Blender writes them: the view layer's
    ``ViewLayer.<pass>.<chan>`` with Combined, or a File Output node's ``<input>.<chan>`` with
    Image (and an Alpha, Mask or no coverage input)."""
    alpha = passes["alpha"] if film == "transparent" else np.ones_like(passes["alpha"])
    colour = passes["albedo"] * 0.5  # any radiance
    if naming == "view layer":
        pre, combined, diffuse, depth = "ViewLayer.", "Combined", "Diffuse Color", "Depth.Z"
    else:
        pre, combined, diffuse, depth = "", "Image", "Diffuse Color", "Depth.V"
    chans = {}
    for i, c in enumerate("XYZ"):
        chans[f"{pre}Normal.{c}"] = passes["normal"][..., i]
        chans[f"{pre}Position.{c}"] = passes["position"][..., i]
    for i, c in enumerate("RGB"):
        chans[f"{pre}{diffuse}.{c}"] = passes["albedo"][..., i]
        chans[f"{pre}{combined}.{c}"] = colour[..., i]
    chans[f"{pre}{combined}.A"] = alpha
    chans[pre + depth] = passes["depth"]
    if coverage == "none":
        del chans[f"{pre}{combined}.A"]
    elif coverage is not None:  # a File Output node's one-channel Alpha or Mask input
        chans[f"{coverage}.V"] = alpha
    return chans


def _write(path, chans):
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {k: np.ascontiguousarray(v, np.float32) for k, v in chans.items()}
                 ).write(str(path))
    return path


def _read_quietly(path, **kw):
    """read_gbuffer, and the GBufferWarnings it gave."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        g = io.read_gbuffer(path, **kw)
    return g, [w for w in caught if issubclass(w.category, io.GBufferWarning)]


# --------------------------------------------------------------------------------------------
# Part 1: read_gbuffer on real-looking renders, defaults only
# --------------------------------------------------------------------------------------------


CASES = [("view layer", "transparent", None), ("view layer", "opaque", None),
         ("file output", "transparent", None), ("file output", "opaque", None),
         ("file output", "transparent", "Alpha"), ("file output", "opaque", "Mask"),
         ("file output", "transparent", "none")]


@pytest.mark.parametrize(("naming", "film", "coverage"), CASES)
def test_mask_is_exactly_the_pixels_one_surface_covers(tmp_path, naming, film, coverage):
    passes, whole = _render()
    path = _write(tmp_path / "r.exr", _channels(passes, naming, film, coverage))
    g, caught = _read_quietly(path)
    mask = np.asarray(g.mask)
    np.testing.assert_array_equal(mask, whole)
    # partly covered pixels and those mixing the sphere with the wall are all out
    mixed_surfaces = (passes["alpha"] == 1) & ~whole
    assert mixed_surfaces.sum() > 5 and ((passes["alpha"] > 0) & (passes["alpha"] < 1)).any()
    # the pixels dropped for their mixed normals are counted in one warning
    covered = passes["alpha"] >= 0.999 if film == "transparent" and coverage != "none" else True
    candidates = covered & np.any(passes["normal"] != 0, -1) & (passes["depth"] < 1e9)
    dropped = candidates & ~whole
    assert len(caught) == 1
    assert f"dropped {int(dropped.sum())} pixel(s) from the mask" in str(caught[0].message)
    # inside the mask, normals are unit (renormalised where curvature shortened them)
    n = np.asarray(g.normal, np.float64)[mask]
    np.testing.assert_allclose(np.linalg.norm(n, axis=-1), 1.0, atol=1e-6)
    np.testing.assert_allclose(np.asarray(g.position)[mask], passes["position"][mask],
                               rtol=1e-6)
    np.testing.assert_allclose(np.asarray(g.albedo)[mask], passes["albedo"][mask], rtol=1e-6)


def test_opaque_and_transparent_film_give_one_gbuffer(tmp_path):
    passes, _ = _render()
    a, _ = _read_quietly(_write(tmp_path / "t.exr", _channels(passes, film="transparent")))
    b, _ = _read_quietly(_write(tmp_path / "o.exr", _channels(passes, film="opaque")))
    for k in ("normal", "position", "albedo", "mask"):
        np.testing.assert_array_equal(np.asarray(getattr(a, k)), np.asarray(getattr(b, k)), k)


def test_no_surface_never_in_the_mask(tmp_path):
    """Background pixels: a zero normal, or a depth that is infinite or Blender's 1e10, even
    with a coverage of 1 and a normal that looks fine."""
    passes, whole = _render(samples=1)
    chans = _channels(passes, film="opaque")
    depth = chans["ViewLayer.Depth.Z"].copy()
    depth[whole.nonzero()[0][0], whole.nonzero()[1][0]] = np.inf
    depth[whole.nonzero()[0][-1], whole.nonzero()[1][-1]] = 2e10
    chans["ViewLayer.Depth.Z"] = depth
    g, caught = _read_quietly(_write(tmp_path / "d.exr", chans))
    want = whole & (depth < 1e9)
    assert want.sum() == whole.sum() - 2
    np.testing.assert_array_equal(np.asarray(g.mask), want)
    assert not caught  # one sample per pixel: nothing mixed


def test_strict_mode_names_the_pixels_and_how_to_proceed(tmp_path):
    passes, whole = _render()
    path = _write(tmp_path / "r.exr", _channels(passes))
    length = np.linalg.norm(passes["normal"], axis=-1)
    off = (passes["alpha"] >= 0.999) & (np.abs(length - 1) > 0.1)
    first = tuple(int(i) for i in np.argwhere(off)[0])
    with pytest.raises(io.GBufferFileError) as err:
        io.read_gbuffer(path, strict=True)
    msg = str(err.value)
    assert f"'normal' has {int(off.sum())} pixel(s) inside the mask whose length is off 1 " \
           "by more than 0.1" in msg
    assert f"at (row, column) {first}" in msg
    assert "strict=False" in msg and "normal_tol=None" in msg and "0.01 px" in msg
    # normal_tol=None keeps every covered pixel, mixed or not, as stored
    g = io.read_gbuffer(path, strict=True, normal_tol=None)
    covered = (passes["alpha"] >= 0.999) & (length > 0)
    np.testing.assert_array_equal(np.asarray(g.mask), covered)
    np.testing.assert_array_equal(np.asarray(g.normal), passes["normal"].astype(np.float32))


def test_a_looser_tolerance_keeps_more(tmp_path):
    passes, whole = _render()
    path = _write(tmp_path / "r.exr", _channels(passes))
    g, _ = _read_quietly(path, normal_tol=0.5)
    length = np.linalg.norm(passes["normal"], axis=-1)
    want = (passes["alpha"] >= 0.999) & (length > 0) & (np.abs(length - 1) <= 0.5)
    np.testing.assert_array_equal(np.asarray(g.mask), want)
    assert want.sum() > whole.sum()


@pytest.mark.parametrize("bad", [-0.1, float("nan"), "loose", True])
def test_bad_normal_tol_is_named(tmp_path, bad):
    passes, _ = _render(samples=1)
    path = _write(tmp_path / "r.exr", _channels(passes))
    with pytest.raises(ValueError, match=r"read_gbuffer\.normal_tol"):
        io.read_gbuffer(path, normal_tol=bad)
    with pytest.raises(TypeError, match=r"read_gbuffer\.strict"):
        io.read_gbuffer(path, strict="yes")
