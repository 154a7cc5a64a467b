"""Map build throughput (render, describe, index) with 0, 1 and 2 workers.

    python benchmarks/map_build.py                 # 96 views at 640x480, vlad-xfeat
    python benchmarks/map_build.py --quick         # 48 views at 320x240

It builds the same map of the generated example scene (grid sampler, 8 yaws) with
``--workers 0`` (one process), 1 and 2 (local Dask cluster). Per stage it reports views/s:
``render`` and ``describe`` per worker-second (the time measured inside the workers),
``index`` for building the FAISS index, and ``overall`` = views / wall time of the
render + describe stage (what the parallelism buys, including worker start-up and the
descriptor load in each worker). The fit (render ``--fit-views`` views + fit the VLAD
vocabulary and PCA) is timed separately.

The retrieval latency of the index at 1e4..1e6 descriptors (exact vs IVF-PQ, recall@10)
is measured by benchmarks/index.py.

Writes benchmarks/results/map_build.json atomically and prints a Markdown table. The
maps built with 1 and 2 workers are also compared with the single-process one
(``max_abs_diff_vs_first``: the map must not depend on the worker count).
"""

from __future__ import annotations

import argparse
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

OUT = ROOT / "benchmarks" / "results" / "map_build.json"


def make_dataset(root: Path) -> Path:
    """The example scene as a (non-georeferenced) DATASET.md folder: grid sampler only."""
    from meshloc.datasets import DatasetInfo, write_dataset
    from meshloc.synth.primitives import example_scene
    from meshloc.meshes.io import save_scene

    (root / "mesh").mkdir(parents=True, exist_ok=True)
    save_scene(example_scene(seed=1), root / "mesh" / "scene.glb")
    write_dataset(root, DatasetInfo(name="bench", kind="outdoor", crs=None, origin=(0, 0, 0),
                                    mesh=("mesh/scene.glb",)), [])
    return root


def bench_build(dataset: Path, work: Path, args, workers: int) -> dict:
    from meshloc.geometry.camera import Camera
    from meshloc.mapping import MapConfig, build_map

    cam = Camera.from_fov(args.width, args.width * 3 // 4, 60.0)
    opts = {"input_size": [cam.width, cam.height]}
    if args.descriptor == "vlad-xfeat":
        opts.update(n_clusters=args.clusters, pca_dim=args.pca_dim)
    cfg = MapConfig(sampler="grid", grid_spacing=3.0, yaws=8, camera=cam.to_colmap(), descriptor=args.descriptor,
                    descriptor_options=opts, max_views=args.views, fit_views=args.fit_views,
                    chunk_size=args.chunk_size, workers=workers)
    out = work / f"map_w{workers}"
    t0 = time.perf_counter()
    m = build_map(dataset, out, cfg, progress=False)
    total = time.perf_counter() - t0
    bt, sv = m.manifest["build_time_s"], m.manifest["stage_views_per_s"]
    row = {"workers": workers, "n_views": m.n_views, "camera": f"{cam.width}x{cam.height}",
           "descriptor": args.descriptor, "dim": int(m.descriptors.shape[1]),
           "render_views_per_s": sv["render"], "describe_views_per_s": sv["describe"],
           "index_views_per_s": sv["index"], "overall_views_per_s": m.manifest["views_per_s"],
           "fit_s": bt["fit"], "fit_views": m.manifest["fit"]["views"], "render_describe_wall_s": bt["render_describe_wall"],
           "total_s": total}
    row["descriptors"] = np.asarray(m.descriptors)  # compared across worker counts, not saved
    shutil.rmtree(out)
    return row


def fmt(v, nd=1) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="48 views at 320x240")
    ap.add_argument("--views", type=int, default=None)
    ap.add_argument("--width", type=int, default=None, help="render width (4:3, 60 deg hfov)")
    ap.add_argument("--descriptor", default="vlad-xfeat")
    ap.add_argument("--clusters", type=int, default=32)
    ap.add_argument("--pca-dim", type=int, default=64)
    ap.add_argument("--fit-views", type=int, default=32)
    ap.add_argument("--chunk-size", type=int, default=8)
    ap.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2])
    args = ap.parse_args()
    args.views = args.views or (48 if args.quick else 96)
    args.width = args.width or (320 if args.quick else 640)

    import torch

    info = {"python": platform.python_version(), "machine": platform.machine(), "cpus": os.cpu_count(),
            "torch_threads": torch.get_num_threads(), "load_avg_start": list(os.getloadavg()),
            "processor": platform.processor() or platform.uname().machine}
    builds = []
    with tempfile.TemporaryDirectory(prefix="meshloc-bench-") as tmp:
        ds = make_dataset(Path(tmp) / "ds")
        for w in args.workers:
            print(f"building with --workers {w} ...", flush=True)
            builds.append(bench_build(ds, Path(tmp), args, w))
    ref = builds[0].pop("descriptors")
    for b in builds[1:]:
        b["max_abs_diff_vs_first"] = float(np.abs(b.pop("descriptors") - ref).max())
    info["load_avg_end"] = list(os.getloadavg())

    from meshloc.util.files import write_json_atomic

    write_json_atomic(OUT, {"machine": info, "map_build": builds,
                            "args": {k: v for k, v in vars(args).items()}})
    print(f"\nmap build ({builds[0]['n_views']} views, {builds[0]['camera']}, {args.descriptor} dim "
          f"{builds[0]['dim']}; {info['cpus']} CPUs, load {info['load_avg_start'][0]:.1f})\n")
    print("| workers | render views/s | describe views/s | index views/s | overall views/s | fit s | total s "
          "| max diff vs 0 |")
    print("|---|---|---|---|---|---|---|---|")
    for b in builds:
        print(f"| {b['workers']} | {fmt(b['render_views_per_s'])} | {fmt(b['describe_views_per_s'])} | "
              f"{fmt(b['index_views_per_s'], 0)} | {fmt(b['overall_views_per_s'], 2)} | {fmt(b['fit_s'])} | "
              f"{fmt(b['total_s'])} | {b.get('max_abs_diff_vs_first', 0.0):.1e} |")
    print(f"\nwrote {OUT}")


if __name__ == "__main__":
    main()
