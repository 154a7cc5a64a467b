"""Texturing the ZInD sample tour from its panoramas, leave one out (`meshloc mesh colorize`).

    python benchmarks/texturing.py         # skips without ../shared/data/zind

Every panorama but one textures the floor's mesh (texture mode, 0.05 m texels, panoramas at
1024 px); the held-out one, in a room with at least three panoramas, is then compared with
a render of the textured mesh at its pose (grey-level correlation away from the nadir and
the zenith), against a render of the bare label-coloured mesh. Writes
benchmarks/results/texturing.json with coverage, seconds and both correlations.
"""

from __future__ import annotations

import collections
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshloc.util.files import write_json_atomic  # noqa: E402

TOUR = ROOT.parent / "shared" / "data" / "zind" / "sample_tour" / "000"
OUT = ROOT / "benchmarks" / "results" / "texturing.json"


def correlation(a: np.ndarray, b: np.ndarray, m: np.ndarray) -> float:
    x, y = a[m].astype(float), b[m].astype(float)
    x, y = x - x.mean(), y - y.mean()
    return float((x * y).sum() / np.sqrt((x * x).sum() * (y * y).sum()))


def main() -> int:
    if not (TOUR / "zind_data.json").is_file():
        print(f"skip: {TOUR} not found")
        return 0
    import cv2

    import renderers
    from meshloc.datasets.zind import load_zind_tour, main_floor
    from meshloc.meshes.colorize import SourceImage, colorize
    from meshloc.util.images import read_rgb

    load0 = list(os.getloadavg())
    floor = main_floor(load_zind_tour(TOUR))
    per_room = collections.Counter(p.room_id for p in floor.panos)
    held = next(p for p in floor.panos if per_room[p.room_id] >= 3)
    srcs = []
    for p in floor.panos:
        cam = p.camera.scaled(1024)
        srcs.append(SourceImage(p.name, cam, p.pose, cv2.resize(read_rgb(p.image_path), cam.size,
                                                                   interpolation=cv2.INTER_AREA)))
    t0 = time.perf_counter()
    cpu0 = time.process_time()
    out, stats = colorize(floor.scene, srcs, texel_size_m=0.05, exclude={held.name})
    wall, cpu = time.perf_counter() - t0, time.process_time() - cpu0
    cam = held.camera.scaled(256)
    real = cv2.cvtColor(cv2.resize(read_rgb(held.image_path), cam.size, interpolation=cv2.INTER_AREA),
                        cv2.COLOR_RGB2GRAY)
    rows = np.zeros((cam.height, cam.width), bool)
    rows[int(0.1 * cam.height):int(0.85 * cam.height)] = True

    def grey(scene):
        with renderers.create("embree", scene) as r:
            res = r.render(cam, held.pose)
        return cv2.cvtColor(res.rgb, cv2.COLOR_RGB2GRAY), res.mask & rows

    g, m = grey(out)
    g0, m0 = grey(floor.scene)
    result = {
        "command": "python benchmarks/texturing.py", "tour": str(TOUR), "held_out": held.name,
        "sources": len(stats.used), "texel_size_m": 0.05, "coverage": round(stats.coverage, 4),
        "wall_s": round(wall, 2), "cpu_s": round(cpu, 2),
        "correlation_textured": round(correlation(g, real, m), 3),
        "correlation_bare_mesh": round(correlation(g0, real, m0), 3),
        "load_avg_start": load0, "load_avg_end": list(os.getloadavg()),
    }
    write_json_atomic(OUT, result)
    print(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
