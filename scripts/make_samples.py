"""Generate the sample inputs of the README's "fit a material to a photograph" example.

    python scripts/make_samples.py samples/            # then see README, "Files and formats"

Writes into the given folder (nothing is committed; run it again to regenerate):

* ``gbuffer.exr``  a Blender-style multilayer OpenEXR G-buffer of a sphere on a floor
  (channels ``ViewLayer.Normal.X/Y/Z``, ``ViewLayer.Position.X/Y/Z``, ``ViewLayer.Mask.V``),
  float32, in VIEW space (eye at the origin, looking down -z), so no camera transform is needed.
* ``target.png``   a photograph-like 8-bit sRGB target: the demo lights on a "true" material,
  with signal-dependent sensor noise (sigma^2 = 4e-4 I + 2.5e-5, linear units), clipped and
  quantised as a camera would.
* ``scene.toml``   the lights and a deliberately wrong starting material, with
  ``free = ["material.kd", "material.ks", "material.shininess"]`` and bounds.
* ``truth.toml``   the scene that rendered the target (to compare a fit against).

Deterministic for a given ``--seed``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

import difflight as dl
from difflight import io

TRUE_MATERIAL = dict(ka=(0.3, 0.3, 0.3), kd=(0.62, 0.38, 0.22), ks=(0.35, 0.35, 0.35),
                     shininess=40.0, emissive=0.0)
START_MATERIAL = dict(ka=(0.3, 0.3, 0.3), kd=(0.5, 0.5, 0.5), ks=(0.1, 0.1, 0.1),
                      shininess=10.0, emissive=0.0)
FIT = {
    "free": ["material.kd", "material.ks", "material.shininess"],
    "constraints": {"material.kd": {"min": 0.0, "max": 1.0},
                    "material.ks": {"min": 0.0, "max": 1.0},
                    "material.shininess": {"min": 1.0, "max": 500.0}},
}


def _with_material(scene: dl.Scene, material: dict) -> dl.Scene:
    return dl.Scene(scene.lights, dl.Material(**material), scene.global_ambient, scene.fog,
                    scene.specular)


def clipping(photo: np.ndarray, mask: np.ndarray) -> dict[str, int]:
    """Pixels inside ``mask`` with a channel above 1 or below 0 (what the 8-bit file clips).

    Background pixels are 0 plus noise, so about half of them go below 0; they carry no
    information for a fit (outside the mask) and are not counted.
    """
    inside = mask.astype(bool)
    return {"inside": int(inside.sum()),
            "above": int((np.any(photo > 1.0, axis=-1) & inside).sum()),
            "below": int((np.any(photo < 0.0, axis=-1) & inside).sum())}


def make_samples(folder: Path, *, height: int = 96, seed: int = 0,
                 overwrite: bool = False) -> dict:
    """Write the four sample files into ``folder``; return their paths by name."""
    if height < 8:
        raise ValueError(f"--size: must be >= 8, got {height}")
    width = height * 4 // 3
    gbuffer = dl.scenes.sphere_on_plane(height, width)
    lights = dl.scenes.demo_scene()
    truth = _with_material(lights, TRUE_MATERIAL)
    start = _with_material(lights, START_MATERIAL)
    clean = np.asarray(dl.shade(truth, gbuffer), np.float64)
    rng = np.random.default_rng(seed)
    sigma = np.sqrt(4e-4 * np.clip(clean, 0, None) + 2.5e-5)
    photo = clean + sigma * rng.standard_normal(clean.shape)

    folder = Path(folder)
    paths = {name: folder / name for name in ("gbuffer.exr", "target.png", "scene.toml",
                                              "truth.toml")}
    if not overwrite:
        for p in paths.values():
            if p.exists():
                raise FileExistsError(f"{p}: exists; pass --overwrite to replace it")
    io.write_gbuffer(paths["gbuffer.exr"], gbuffer, overwrite=overwrite)
    io.write_png(paths["target.png"], photo, bits=8, overwrite=overwrite)
    clipped = clipping(photo, np.asarray(gbuffer.mask))
    io.write_scene(paths["scene.toml"], start, fit=FIT, overwrite=overwrite)
    io.write_scene(paths["truth.toml"], truth, overwrite=overwrite)
    print(f"wrote {paths['gbuffer.exr']} ({width}x{height} G-buffer, view space)")
    print(f"wrote {paths['target.png']} (8-bit sRGB; of {clipped['inside']} pixels inside the "
          f"mask, {clipped['above']} clipped above 1 and {clipped['below']} below 0 by the "
          "noise)")
    print(f"wrote {paths['scene.toml']} (starting guess, free: {', '.join(FIT['free'])})")
    print(f"wrote {paths['truth.toml']} (the material that made the target)")
    return paths


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folder", type=Path, help="output folder (created if needed)")
    parser.add_argument("--size", type=int, default=96, help="image height in pixels (96)")
    parser.add_argument("--seed", type=int, default=0, help="noise seed (0)")
    parser.add_argument("--overwrite", action="store_true", help="replace existing files")
    args = parser.parse_args(argv)
    try:
        make_samples(args.folder, height=args.size, seed=args.seed, overwrite=args.overwrite)
    except (ValueError, FileExistsError) as e:
        print(f"make_samples: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
