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


def test_fitting_imports_scipy_sparse_only_when_a_mesh_maps_solve_needs_it():
    code = ("import sys, fitting; assert 'scipy.sparse' not in sys.modules, "
            "[m for m in sys.modules if m.startswith('scipy')]")
    subprocess.run([sys.executable, "-c", code], check=True)


# ---------------------------------------------------------------------------------------------
# Bad input: exit status 2 and one line on stderr, never a traceback (issues 17.7, 22.9)
# ---------------------------------------------------------------------------------------------


def _scene_file(path, **fit):
    import difflight as dl
    from difflight import io

    io.write_scene(path, dl.scenes.demo_scene(), fit=fit or None)
    return path


@pytest.mark.parametrize(
    "make, argv, message",
    [
        (lambda d: np.save(d / "t.npy", np.float32(1.0)),
         ["fit", "{d}/s.toml", "--observation", "{d}/g.npz", "{d}/t.npy", "-o", "{d}/o"],
         "t.npy: expected an image"),
        (lambda d: np.savez(d / "e.npz", normal=np.zeros((4, 0, 3)), position=np.zeros((4, 0, 3))),
         ["render", "--gbuffer", "{d}/e.npz", "-o", "{d}/o.png"], "is empty"),
        (lambda d: np.savez(d / "e.npz", normal=np.zeros((0, 0, 3)), position=np.zeros((0, 0, 3))),
         ["render", "--gbuffer", "{d}/e.npz", "-o", "{d}/o.exr"], "is empty"),
        (None, ["render", "--width", "100000", "--height", "100000", "-o", "{d}/o.png"],
         "a 100000x100000 render would need about 1.6e+03 GB"),
        (None, ["render", "-o", "{d}/o.jpg"], "--output: unsupported image type '.jpg'"),
        (None, ["render", "--float-output", "{d}/o.png", "-o", "{d}/p.png"],
         "--float-output: unsupported image type '.png'"),
        (None, ["demo", "--size", "4", "-o", "{d}/o"], "--size: must be >= 8"),
        (None, ["fit", "{d}/s.toml", "--observation", "{d}/g.npz", "{d}/t.npy", "--rtol", "nan"],
         "--rtol: must be a finite number >= 0"),
    ],
)
def test_bad_input_is_one_line_and_exit_2(tmp_path, capsys, make, argv, message):
    _scene_file(tmp_path / "s.toml", free=["material.kd"])
    _gbuffer_npz(tmp_path / "g.npz")
    if make is not None:
        make(tmp_path)
    assert main([a.format(d=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1 and err.startswith("difflight ")
    assert not (tmp_path / "o.png").exists() and not (tmp_path / "o.exr").exists()


def test_subprocess_help_version_and_no_traceback(tmp_path):
    import os
    from pathlib import Path

    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parent.parent))
    run = lambda *a: subprocess.run([sys.executable, "-m", "difflight", *a],  # noqa: E731
                                    capture_output=True, text=True, cwd=tmp_path, env=env)
    help_ = run("--help")
    assert help_.returncode == 0
    text = " ".join(help_.stdout.split())
    assert "compiled programs are cached in" in text and "DIFFLIGHT_CACHE_DIR" in text
    assert "exit status: 0" in text and "1 the fit did not converge" in text and "2 bad" in text
    from difflight import __version__

    assert run("--version").stdout.strip() == f"difflight {__version__}"
    bad = run("render", "--width", "100000", "--height", "100000", "--no-cache")
    assert bad.returncode == 2 and "Traceback" not in bad.stderr
    assert bad.stderr.strip().count("\n") == 0 and "would need" in bad.stderr


# ---------------------------------------------------------------------------------------------
# First use (issue 22)
# ---------------------------------------------------------------------------------------------


def test_render_ignores_fit_section_and_applies_overrides(tmp_path, capsys):
    """kd = "albedo" with a free list naming kd: fine to render; --specular/--fog apply."""
    from difflight import _cli, io

    path = tmp_path / "s.toml"
    text = _scene_file(path).read_text()
    text = text.replace("kd = [", 'kd = "albedo"\nold_kd = [', 1)
    text = "\n".join(line for line in text.splitlines() if not line.startswith("old_kd"))
    path.write_text('free = ["material.kd"]\n' + text)
    with pytest.raises(ValueError, match="cannot be fitted"):
        io.read_scene(path)  # the library's reader checks the fit section ...
    gb = _gbuffer_npz(tmp_path / "g.npz", albedo=np.full((6, 8, 3), 0.5))
    out = tmp_path / "o.npy"
    assert main(["render", "--scene", str(path), "--gbuffer", str(gb), "-o", str(out)]) == 0
    assert np.load(out).shape == (6, 8, 3)  # ... rendering does not
    scene, _ = _cli._read_scene(path)
    over = _cli._override(scene, "none", True)
    assert scene.specular == "blinn" and scene.fog is None
    assert over.specular is None and over.fog is not None


def test_free_replaces_the_file_list_and_drops_its_constraints(tmp_path, capsys):
    from difflight import _cli

    path = _scene_file(tmp_path / "s.toml", free=["material.kd"],
                       constraints={"material.kd": {"min": 0.0, "max": 1.0}})
    _, spec = _cli._read_scene(path, free=["material.ks"])
    assert spec == {"free": ["material.ks"], "constraints": {}}
    assert "constraints on material.kd no longer apply" in capsys.readouterr().err
    _, spec = _cli._read_scene(path, free=True)  # no --free: the file's list and bounds
    assert spec["free"] == ["material.kd"] and spec["constraints"]["material.kd"]["max"] == 1.0


def test_unconverged_fit_exits_1_in_plain_words(tmp_path, capsys):
    import difflight as dl

    gb = _gbuffer_npz(tmp_path / "g.npz")
    _scene_file(tmp_path / "s.toml", free=["material.shininess"])
    from difflight import io

    truth = dl.Scene(dl.scenes.demo_scene().lights,
                     dl.Material(0.3, (0.7, 0.45, 0.3), 0.9, 60.0), 0.05)
    np.save(tmp_path / "t.npy", np.asarray(dl.shade(truth, io.read_gbuffer(gb)), np.float32))
    argv = ["fit", str(tmp_path / "s.toml"), "--observation", str(gb), str(tmp_path / "t.npy"),
            "--max-steps", "1", "--quiet", "-o", str(tmp_path / "o")]
    assert main(argv) == 1
    out = capsys.readouterr().out
    assert "compiling (" in out
    assert "NOT converged: the solver used all 1 allowed steps" in out
    assert "--max-steps" in out and "may not be solveable" not in out
    row = next(line for line in out.splitlines() if line.startswith("material.shininess"))
    assert row.split()[-1] == "-"  # no standard error at an unconverged point
    assert (tmp_path / "o" / "fitted.toml").exists()


def test_demo_figure_has_four_labelled_panels():
    from fitting._demo import FIGURE_TITLES, figure

    rng = np.random.default_rng(0)
    images = [rng.uniform(0, 1, (6, 8, 3)) for _ in range(3)]
    fig = figure(images, np.ones((6, 8), bool))
    titles = [ax.get_title() for ax in fig.axes]
    assert titles[:4] == list(FIGURE_TITLES) and len(fig.axes) == 5  # + the colour bar
    assert fig.axes[4].get_ylabel().startswith("linear radiance")


def test_make_samples_counts_clipping_inside_the_mask_only():
    import importlib.util
    from pathlib import Path

    spec = importlib.util.spec_from_file_location(
        "make_samples", Path(__file__).parent.parent / "scripts" / "make_samples.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    photo = np.array([[[1.2, 0.5, 0.5], [-0.1, 0.5, 0.5], [-0.2, 1.5, 0.5], [-1, -1, -1]]])
    mask = np.array([[True, True, True, False]])
    assert mod.clipping(photo, mask) == {"inside": 3, "above": 2, "below": 2}
