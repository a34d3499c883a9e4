"""The `difflight render` command and the layering of the packages."""

import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest

from difflight._cli import main


def test_render_builtin_scene_writes_png(tmp_path):
    out = tmp_path / "r.png"
    flt = tmp_path / "r.npy"
    assert main(["render", "--width", "40", "--height", "30", "-o", str(out),
                 "--float-output", str(flt)]) == 0
    img = iio.imread(out)
    assert img.shape == (30, 40, 3) and img.dtype == np.uint8
    lin = np.load(flt)
    assert lin.shape == (30, 40, 3) and np.all(np.isfinite(lin))
    # The PNG is the sRGB encoding of the float image (not a 2.2 power, not linear).
    from difflight.io import srgb_encode

    expect = np.round(srgb_encode(lin) * 255)
    assert np.max(np.abs(img.astype(float) - expect)) <= 1


def test_render_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "r.png"
    out.write_bytes(b"old")
    assert main(["render", "--width", "8", "--height", "6", "-o", str(out)]) != 0
    assert out.read_bytes() == b"old"
    assert "--overwrite" in capsys.readouterr().err


def _gbuffer_npz(path, **overrides):
    h, w = 6, 8
    arrays = {
        "normal": np.tile([0.0, 0.0, 1.0], (h, w, 1)),
        "position": np.tile([0.0, 0.0, -3.0], (h, w, 1)) + np.random.default_rng(0).normal(
            0, 0.1, (h, w, 3)),
    }
    arrays.update(overrides)
    arrays = {k: v for k, v in arrays.items() if v is not None}
    np.savez(path, **arrays)
    return path


def test_render_gbuffer_file(tmp_path):
    gb = _gbuffer_npz(tmp_path / "g.npz", mask=np.ones((6, 8), bool))
    out = tmp_path / "o.png"
    assert main(["render", "--gbuffer", str(gb), "-o", str(out)]) == 0
    assert iio.imread(out).shape == (6, 8, 3)


@pytest.mark.parametrize(
    "overrides, message",
    [
        ({"normal": None}, "missing array 'normal'"),
        ({"position": np.zeros((6, 7, 3))}, "'position' has shape (6, 7, 3)"),
        ({"position": np.full((6, 8, 3), np.nan)}, "'position' has 48 pixel(s) with NaN"),
    ],
)
def test_render_bad_gbuffer_exits_nonzero_and_writes_nothing(tmp_path, capsys, overrides,
                                                             message):
    gb = _gbuffer_npz(tmp_path / "g.npz", **overrides)
    out = tmp_path / "o.png"
    assert main(["render", "--gbuffer", str(gb), "-o", str(out)]) != 0
    assert message in capsys.readouterr().err
    assert not out.exists()
    assert not any(p.name.endswith(".part") for p in tmp_path.iterdir())


def test_help_documents_every_option():
    out = subprocess.run([sys.executable, "-m", "difflight._cli", "render", "--help"],
                         capture_output=True, text=True, check=True).stdout
    for option in ("--gbuffer", "--width", "--height", "--specular", "--fog", "--output",
                   "--float-output", "--overwrite"):
        assert option in out


def test_difflight_does_not_import_fitting():
    code = "import sys, difflight; assert 'fitting' not in sys.modules, sorted(sys.modules)"
    subprocess.run([sys.executable, "-c", code], check=True)
