"""Shadow rays from the samples of each shading model: pixels, vertices, face centroids.

    .venv/bin/python benchmarks/shadow_samples.py            # 1024 x 1024 pixels, 7 calls each
    .venv/bin/python benchmarks/shadow_samples.py --size 256 --repeat 3

The mesh and lights of benchmarks/shadows.py (an icosphere of 81,920 triangles on a 100 x 100
grid plane: 101,920 triangles, 51,163 vertices; 4 point lights): ``dl.visibility(...,
shading=)`` for ``"phong"`` (every pixel), ``"gouraud"`` (every vertex) and ``"flat"`` (every
face centroid), the median of ``--repeat`` calls after one warm-up call (the BVH reused, as
in a fit that moves lights). Prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import shadows  # noqa: E402

import difflight as dl  # noqa: E402


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", type=int, default=1024)
    parser.add_argument("--repeat", type=int, default=7)
    args = parser.parse_args(argv)
    mesh = shadows.sphere_on_plane()
    cam = shadows.camera(args.size)
    frags = dl.rasterize(mesh, cam)
    scene = dl.Scene([dl.PointLight(np.asarray(shadows.LIGHTS), 0.0, 1.0, 1.0)],
                     dl.Material(ka=0.1, kd=0.7, ks=0.3, shininess=20.0))
    seconds = {}
    for shading in dl.SHADING_MODELS:
        def call(shading=shading):
            return dl.visibility(mesh, scene, frags, cam, shading=shading)

        call()
        times = []
        for _ in range(args.repeat):
            t = time.perf_counter()
            call()
            times.append(time.perf_counter() - t)
        seconds[shading] = statistics.median(times)
    print(json.dumps({"pixels": args.size * args.size, "vertices": mesh.vertex_count,
                      "faces": mesh.face_count, "lights": len(shadows.LIGHTS),
                      "median_s": seconds}))


if __name__ == "__main__":
    main()
