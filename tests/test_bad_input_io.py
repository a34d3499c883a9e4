"""Issue 17's file items: bad or unusual input to difflight.io, one test (or more) per item.

Each test is named after the item it covers (item 3: the readers' precision policy; 7: empty
and 0-d arrays; 8: interrupted writes; 11: messages; 12: writers agree and round-trip;
13: NaN masks and complex normals). References are independent: NumPy, OpenEXR and tifffile
used directly, and a child Python process for the signal test.
"""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import jax
import numpy as np
import OpenEXR
import pytest
import tifffile

import difflight as dl
from difflight import _files, io

RNG = np.random.default_rng(17)


def _arrays(h=4, w=5):
    """A small valid G-buffer as float32 NumPy arrays (unit normals everywhere)."""
    g = dl.scenes.sphere_on_plane(h, w)
    normal = np.array(g.normal, np.float32)
    mask = np.array(g.mask)
    normal[~mask] = (0.0, 0.0, 1.0)
    return {"normal": normal, "position": np.array(g.position, np.float32),
            "albedo": RNG.uniform(size=normal.shape).astype(np.float32), "mask": mask}


def _parts(folder) -> list[str]:
    return sorted(n for n in os.listdir(folder) if n.endswith(".part"))


# --------------------------------------------------------------------------------------------
# Item 3: what each reader returns
# --------------------------------------------------------------------------------------------


def test_item03_reader_precision_policy(tmp_path):
    x = RNG.uniform(size=(3, 4, 3))
    io.write_png(tmp_path / "a8.png", x, bits=8)
    io.write_png(tmp_path / "a16.png", x, bits=16)
    io.write_exr(tmp_path / "h.exr", x, half=True)
    io.write_exr(tmp_path / "f.exr", x)
    tifffile.imwrite(tmp_path / "h.tif", x.astype(np.float16), photometric="rgb")
    for name in ("a8.png", "a16.png", "h.exr", "f.exr", "h.tif"):
        assert io.read_image(tmp_path / name).dtype == np.float32, name
    for stored, want in ((np.float16, np.float32), (np.float32, np.float32),
                         (np.float64, np.float64)):
        np.save(tmp_path / "a.npy", x.astype(stored))
        got = io.read_image(tmp_path / "a.npy")
        assert got.dtype == want, stored
        np.testing.assert_array_equal(got, x.astype(stored).astype(want))  # upcast is exact
    assert io.read_image(tmp_path / "a.npy", dtype=np.float32).dtype == np.float32  # override
    a = _arrays()
    for stored, want in ((np.float16, np.float32), (np.float64, np.float64),
                         (np.int16, np.float32)):
        np.savez(tmp_path / "g.npz", normal=a["normal"].astype(stored),
                 position=a["position"].astype(stored))
        with jax.enable_x64(True):  # where a GBuffer can hold float64 at all
            g = io.read_gbuffer(tmp_path / "g.npz", normal_tol=None)
        assert np.asarray(g.normal).dtype == want and np.asarray(g.position).dtype == want
        np.testing.assert_array_equal(np.asarray(g.position),
                                      a["position"].astype(stored).astype(want))
    np.savez(tmp_path / "g.npz", normal=a["normal"].astype(np.float16), position=a["position"])
    assert np.asarray(io.read_gbuffer(tmp_path / "g.npz").normal).dtype == np.float32


def test_item03_bfloat16_npz_is_a_clear_error(tmp_path):
    ml_dtypes = pytest.importorskip("ml_dtypes")
    a = _arrays()
    np.savez(tmp_path / "b.npz", normal=a["normal"].astype(ml_dtypes.bfloat16),
             position=a["position"])
    # NumPy stores bfloat16 as raw two-byte records ('|V2'): say so, and what to do
    with pytest.raises(io.GBufferFileError, match=r"b\.npz: .*'normal'.*bfloat16.*float32"):
        io.read_gbuffer(tmp_path / "b.npz")


# --------------------------------------------------------------------------------------------
# Item 7: empty and 0-d arrays
# --------------------------------------------------------------------------------------------


def test_item07_empty_npz_gbuffer_names_the_file(tmp_path):
    np.savez(tmp_path / "z.npz", normal=np.zeros((4, 0, 3)), position=np.zeros((4, 0, 3)))
    with pytest.raises(io.GBufferFileError, match=r"z\.npz: .*'normal' is empty.*\(4, 0, 3\)"):
        io.read_gbuffer(tmp_path / "z.npz")


def test_item07_zero_d_image_names_the_file(tmp_path):
    np.save(tmp_path / "s.npy", np.array(3.0))
    with pytest.raises(io.ImageFileError, match=r"s\.npy: expected an image .* got shape \(\)"):
        io.read_image(tmp_path / "s.npy")
    folder = tmp_path / "f"
    folder.mkdir()
    np.save(folder / "normal.npy", np.array(1.0))
    np.save(folder / "position.npy", np.zeros((2, 2, 3)))
    with pytest.raises(io.GBufferFileError, match=r"normal\.npy: expected an image"):
        io.read_gbuffer(folder)


# --------------------------------------------------------------------------------------------
# Item 8: interrupted writes
# --------------------------------------------------------------------------------------------

_CHILD = textwrap.dedent("""
    import sys, time
    from difflight import io
    with io.atomic_write(sys.argv[1]) as tmp:
        tmp.write_bytes(b"partial")
        print("writing", flush=True)
        time.sleep(60)
""")


def test_item08_sigterm_leaves_no_temporary(tmp_path):
    target = tmp_path / "out.png"
    root = Path(__file__).resolve().parents[1]
    child = subprocess.Popen([sys.executable, "-c", _CHILD, str(target)], cwd=root,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline() == "writing\n"
        assert len(_parts(tmp_path)) == 1  # the temporary exists while writing
        child.send_signal(signal.SIGTERM)
        rc = child.wait(timeout=30)
    finally:
        child.kill()
        child.stdout.close()
    assert rc == -signal.SIGTERM  # still dies of SIGTERM, as without difflight's handler
    assert os.listdir(tmp_path) == []  # neither the temporary nor a partial target


def test_item08_stale_temporaries_of_the_target_are_removed(tmp_path):
    # SIGKILL leaves a temporary that nothing could remove: the next write of the same
    # target removes those older than _files.STALE_TEMPORARY_S; a recent one may be a live
    # writer's, and other targets' temporaries are not this write's business.
    stale = tmp_path / ".out.k1ll3d_x.png.part"
    fresh = tmp_path / ".out.abcdefgh.png.part"
    other = tmp_path / ".outer.k1ll3d_x.png.part"
    for p in (stale, fresh, other):
        p.write_bytes(b"partial")
    old = time.time() - _files.STALE_TEMPORARY_S - 60
    for p in (stale, other):
        os.utime(p, (old, old))
    io.write_png(tmp_path / "out.png", np.zeros((2, 2, 3)))
    assert sorted(os.listdir(tmp_path)) == sorted([".out.abcdefgh.png.part",
                                                   ".outer.k1ll3d_x.png.part", "out.png"])


# --------------------------------------------------------------------------------------------
# Item 11: messages that name the right thing
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("keep", [0.2, 0.5, 0.9, 0.97])
def test_item11_truncated_exr_says_truncated(tmp_path, keep):
    io.write_gbuffer(tmp_path / "g.exr", dl.GBuffer(**_arrays(8, 9)))
    data = (tmp_path / "g.exr").read_bytes()
    (tmp_path / "t.exr").write_bytes(data[:int(len(data) * keep)])
    with pytest.raises(io.GBufferFileError) as err:
        io.read_gbuffer(tmp_path / "t.exr")
    msg = str(err.value)
    assert "t.exr: cannot read OpenEXR file: truncated or corrupt" in msg, msg
    assert "found passes" not in msg
    with pytest.raises(io.ImageFileError, match="truncated or corrupt"):
        io.read_exr_channels(tmp_path / "t.exr")


def test_item11_duplicate_json_key_names_its_path(tmp_path):
    material = '"material": {"ka": 0, "kd": 0.5, "ks": 0.5, "shininess": 9}'
    light = '{"type": "point", "position": [0, 0, 0], "ambient": 0, "diffuse": 1, "specular": 1'
    cases = {
        r"material\.ks": '{"material": {"ka": 0, "kd": 0.5, "ks": 0.5, "shininess": 9, "ks": 1}}',
        r"lights\[1\]\.diffuse": f'{{{material}, "lights": [{light}}}, {light}, "diffuse": 2}}]}}',
        "material": f'{{{material}, {material}}}',
    }
    for keypath, text in cases.items():
        json.loads(text)  # valid JSON (the last duplicate wins)
        (tmp_path / "s.json").write_text(text)
        with pytest.raises(io.SceneFileError, match=rf"s\.json: {keypath}: duplicate key"):
            io.read_scene(tmp_path / "s.json")


def test_item11_wrong_shape_map_names_the_file(tmp_path):
    np.save(tmp_path / "ka.npy", np.ones((4, 5, 7)))
    scene = {"material": {"ka": {"file": "ka.npy"}, "kd": 0.5, "ks": 0.5, "shininess": 9.0}}
    (tmp_path / "s.json").write_text(json.dumps(scene))
    with pytest.raises(io.SceneFileError,
                       match=r"s\.json: material\.ka: .*\(4, 5, 7\).*ka\.npy"):
        io.read_scene(tmp_path / "s.json")


def test_item11_unwritable_target_is_named_not_its_temporary(tmp_path, monkeypatch):
    target = tmp_path / "out.png"

    def refused(*, prefix, suffix, dir):
        name = os.path.join(dir, f"{prefix}abcdefgh{suffix}")
        raise PermissionError(errno.EACCES, "Permission denied", name)

    monkeypatch.setattr(tempfile, "mkstemp", refused)
    with pytest.raises(PermissionError) as err:
        io.write_png(target, np.zeros((2, 2, 3)))
    assert str(target) in str(err.value) and ".part" not in str(err.value)
    monkeypatch.undo()

    real = type(target).write_bytes

    def disk_full(self, data):
        real(self, data[:3])
        raise OSError(errno.ENOSPC, "No space left on device", str(self))

    monkeypatch.setattr(type(target), "write_bytes", disk_full)
    with pytest.raises(OSError) as err:
        io.write_png(target, np.zeros((2, 2, 3)))
    assert err.value.errno == errno.ENOSPC
    assert str(target) in str(err.value) and ".part" not in str(err.value)
    monkeypatch.undo()
    assert os.listdir(tmp_path) == []


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0,
                    reason="needs POSIX permissions that bind (root ignores them)")
def test_item11_read_only_folder_is_named(tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        with pytest.raises(PermissionError, match=r"ro/out\.png") as err:
            io.write_png(folder / "out.png", np.zeros((2, 2, 3)))
        assert ".part" not in str(err.value)
    finally:
        folder.chmod(0o700)


# --------------------------------------------------------------------------------------------
# Item 12: the writers agree, and difflight reads back what it writes
# --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("suffix", [".npy", ".tif", ".exr"])
def test_item12_write_float_image_checks_like_write_png(tmp_path, suffix):
    bad = np.zeros((2, 3, 3))
    bad[1, 1, 2] = np.nan
    with pytest.raises(ValueError, match=r"write_float_image\.linear: has 1 NaN/Inf"):
        io.write_float_image(tmp_path / f"a{suffix}", bad)
    with pytest.raises(ValueError, match=r"write_float_image\.linear: expected shape \(H, W, 3\)"):
        io.write_float_image(tmp_path / f"a{suffix}", np.zeros((2, 3)))
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("write", [
    lambda p, x: io.write_exr(p / "e.exr", x), lambda p, x: io.write_png(p / "e.png", x),
    lambda p, x: io.write_float_image(p / "e.npy", x),
    lambda p, x: io.write_float_image(p / "e.tif", x)])
def test_item12_empty_image_is_a_value_error(tmp_path, write):
    with pytest.raises(ValueError, match=r"\.(image|linear): empty image, shape \(0, 4, 3\)"):
        write(tmp_path, np.zeros((0, 4, 3)))
    assert os.listdir(tmp_path) == []


def _image(h=3, w=4):
    return RNG.uniform(-0.1, 1.2, size=(h, w, 3))


def _png_back(x, bits):
    return io.srgb_decode(np.round(io.srgb_encode(x) * (2**bits - 1)) / (2**bits - 1))


_IMAGE_WRITERS = {
    # name: (write(path, x), file name, what read_image must return (float64 reference))
    "write_png 8": (lambda p, x: io.write_png(p, x), "a.png", lambda x: _png_back(x, 8)),
    "write_png 16": (lambda p, x: io.write_png(p, x, bits=16), "a.png",
                     lambda x: _png_back(x, 16)),
    "write_image png": (lambda p, x: io.write_image(p, x), "a.png", lambda x: _png_back(x, 8)),
    "write_image npy": (lambda p, x: io.write_image(p, x), "a.npy",
                        lambda x: x.astype(np.float32)),
    "write_float_image npy": (lambda p, x: io.write_float_image(p, x), "a.npy",
                              lambda x: x.astype(np.float32)),
    "write_float_image tif": (lambda p, x: io.write_float_image(p, x), "a.tif",
                              lambda x: x.astype(np.float32)),
    "write_float_image exr": (lambda p, x: io.write_float_image(p, x), "a.exr",
                              lambda x: x.astype(np.float32)),
    "write_exr half": (lambda p, x: io.write_exr(p, x, half=True), "a.exr",
                       lambda x: x.astype(np.float16)),
}


@pytest.mark.parametrize("name", list(_IMAGE_WRITERS))
def test_item12_image_writers_round_trip(tmp_path, name):
    write, file, expect = _IMAGE_WRITERS[name]
    x = _image()
    write(tmp_path / file, x)
    got = io.read_image(tmp_path / file, dtype=np.float64)
    want = expect(x).astype(np.float64)
    tol = 1e-12 if file.endswith(".png") else 0.0  # PNG: the sRGB decode in float64
    np.testing.assert_allclose(got, want, rtol=0, atol=tol)


def test_item12_alpha_and_channel_writers_round_trip(tmp_path):
    x, a = np.clip(_image(), 0, 1), RNG.uniform(size=(3, 4))
    io.write_png(tmp_path / "a.png", x, bits=16, alpha=a)
    rgb, alpha = io.read_image(tmp_path / "a.png", alpha=True, dtype=np.float64)
    np.testing.assert_allclose(rgb, _png_back(x, 16), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(alpha, np.round(a * 65535) / 65535)
    io.write_exr(tmp_path / "a.exr", x, alpha=a)
    rgb, alpha = io.read_image(tmp_path / "a.exr", alpha=True)
    np.testing.assert_array_equal(rgb, x.astype(np.float32))
    np.testing.assert_array_equal(alpha, a.astype(np.float32))
    chans = {"ViewLayer.Depth.Z": a, "Y": 2 * a}
    io.write_exr_channels(tmp_path / "c.exr", chans)
    back = io.read_exr_channels(tmp_path / "c.exr")
    assert sorted(back) == sorted(chans)
    for k, v in chans.items():
        np.testing.assert_array_equal(back[k], v.astype(np.float32))


@pytest.mark.parametrize("where", ["g.npz", "g.exr", "folder"])
def test_item12_gbuffer_writer_round_trips(tmp_path, where):
    a = _arrays()
    io.write_gbuffer(tmp_path / where, dl.GBuffer(**a))
    g = io.read_gbuffer(tmp_path / where)
    for k, v in a.items():
        np.testing.assert_array_equal(np.asarray(getattr(g, k)), v, err_msg=k)


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_item12_scene_writer_round_trips(tmp_path, suffix):
    ka = RNG.uniform(size=(4, 5, 3)).astype(np.float32)
    scene = dl.Scene(lights=[dl.PointLight(position=(1.0, 2.0, -3.0), ambient=0.1,
                                           diffuse=(0.9, 0.8, 0.7), specular=0.5)],
                     material=dl.Material(ka=ka, kd=0.5, ks=0.25, shininess=12.0))
    io.write_scene(tmp_path / f"s{suffix}", scene)
    back = io.read_scene(tmp_path / f"s{suffix}")
    np.testing.assert_array_equal(np.asarray(back.material.ka), ka)
    np.testing.assert_array_equal(np.asarray(back.lights[0].diffuse),
                                  np.asarray(scene.lights[0].diffuse))


# --------------------------------------------------------------------------------------------
# Item 13: NaN in a float mask; complex normals
# --------------------------------------------------------------------------------------------


def test_item13_nan_in_float_mask_is_an_error_naming_the_mask(tmp_path):
    a = _arrays()
    m = a["mask"].astype(np.float32)
    m[0, 0] = np.nan
    np.savez(tmp_path / "m.npz", normal=a["normal"], position=a["position"], mask=m)
    with pytest.raises(io.GBufferFileError, match=r"m\.npz: .*'mask' has 1 NaN/Inf value"):
        io.read_gbuffer(tmp_path / "m.npz")
    chans = {f"Normal.{c}": a["normal"][..., i] for i, c in enumerate("XYZ")}
    chans |= {f"Position.{c}": a["position"][..., i] for i, c in enumerate("XYZ")}
    chans["Mask.V"] = m
    OpenEXR.File({"compression": OpenEXR.ZIP_COMPRESSION, "type": OpenEXR.scanlineimage},
                 {k: np.ascontiguousarray(v) for k, v in chans.items()}).write(
        str(tmp_path / "m.exr"))
    with pytest.raises(io.GBufferFileError, match=r"m\.exr: .*'mask' has 1 NaN/Inf value"):
        io.read_gbuffer(tmp_path / "m.exr")
    folder = tmp_path / "f"
    folder.mkdir()
    np.save(folder / "normal.npy", a["normal"])
    np.save(folder / "position.npy", a["position"])
    np.save(folder / "mask.npy", m)
    with pytest.raises(io.GBufferFileError, match=r"mask\.npy: 1 NaN/Inf value"):
        io.read_gbuffer(folder)


def test_item13_complex_normals_are_refused_naming_the_buffer(tmp_path):
    a = _arrays()
    np.savez(tmp_path / "c.npz", normal=a["normal"] + 0j, position=a["position"])
    with pytest.raises(io.GBufferFileError, match=r"c\.npz: .*'normal' must be real numbers, "
                                                  r"got dtype complex64"):
        io.read_gbuffer(tmp_path / "c.npz")
    np.save(tmp_path / "c.npy", a["normal"] + 0j)
    with pytest.raises(io.ImageFileError, match=r"c\.npy: must be real numbers, got dtype "
                                                r"complex64"):
        io.read_image(tmp_path / "c.npy")
    folder = tmp_path / "f"
    folder.mkdir()
    np.save(folder / "normal.npy", a["normal"] + 0j)
    np.save(folder / "position.npy", a["position"])
    with pytest.raises(io.GBufferFileError, match=r"normal\.npy: must be real numbers"):
        io.read_gbuffer(folder)
