"""Throughput: a query against one feature extraction, a map view against one XFeat extraction.

    python benchmarks/throughput.py                          # city + toufeng queries, build scaling 0/1/2/4 workers
    python benchmarks/throughput.py --scenes city --queries 8 --workers 0,2

Every figure is a ratio to something measured in the same process, minutes apart, so that it
survives this shared machine's noise:

- **queries** (per scene, ``gfr-snnr-lfr`` + ``xfeat-lighterglue`` at ``max_size`` 1000): the
  per-stage median and p90 seconds, for LFr and refinement from the map's feature store
  (``store``) and for the render path (``render``: every candidate rendered and extracted);
  ``query / extraction`` = median query time / median time of one extraction of the same query
  image by the same matcher (target <= 4); recall and wrong fixes, so speed is never bought
  with accuracy.
- **build** (generated city, ``--build-views`` 640x480 views spread over its plan, vlad-xfeat +
  the xfeat feature store): views/s of the render + describe + extract stage with 0 (this process), 1, 2 and 4 Dask workers (one
  torch thread each); ``build / extraction`` = views/s with one process / XFeat extractions/s
  at 640x480 (target >= 0.6); peak memory of the one-process build; bytes per view of the map
  and of its feature store. ``--chunk-size`` 16 (not the builder's 64) gives the 192 views 12
  tasks, so that 4 workers all have work to the end.

Scenes: ``city`` (generated, seed 0, one block, 1000 px queries), ``toufeng`` (the real drone
image of ../shared/data/odm-toufeng on its photo-textured mesh; skipped without the data).
Work folders go to out/bench_throughput/ and are reused. Writes
benchmarks/results/throughput.json (load average at the start and end of each figure) and
prints the tables.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from meshloc.util.files import write_json_atomic  # noqa: E402

WORK = ROOT / "out" / "bench_throughput"
OUT = ROOT / "benchmarks" / "results" / "throughput.json"
TOUFENG = ROOT.parent / "shared" / "data" / "odm-toufeng"
STAGES = ("read", "describe", "retrieve", "prior_filter", "extract", "lfr", "render", "match", "lift", "pnp", "verify",
          "verify_render")
MATCHER = "xfeat-lighterglue"
STRATEGY = "gfr-snnr-lfr"


def load() -> float:
    return round(os.getloadavg()[0], 2)


def stats(xs) -> dict:
    xs = [float(x) for x in xs if x is not None]
    if not xs:
        return {"median": None, "p90": None, "n": 0}
    return {"median": float(np.median(xs)), "p90": float(np.percentile(xs, 90)), "n": len(xs)}


def folder_bytes(root: Path, skip=("renders", "work")) -> int:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file() and p.relative_to(root).parts[0] not in skip)


# ------------------------------------------------------------------------------ scenes
def city_scene(n_queries: int) -> tuple[Path, Path]:
    from meshloc.mapping import MapConfig, build_map
    from meshloc.synth import CityParams, generate_city_dataset

    ds = WORK / "city"
    generate_city_dataset(ds, CityParams(seed=0, size=1, n_queries=n_queries, image_width=1000), log=print)
    build_map(ds, WORK / "city_map", MapConfig(), resume=True, progress=False, log=print)
    return ds, WORK / "city_map"


def toufeng_scene() -> tuple[Path, Path] | None:
    from localize import toufeng_roads

    from meshloc.datasets import Dataset
    from meshloc.mapping import MapConfig, build_map

    if not (TOUFENG / "dataset.json").is_file():
        print(f"skipped toufeng: {TOUFENG} not found")
        return None
    ds = Dataset.load(TOUFENG)
    prior = ds.priors[ds.queries[0].name]
    WORK.mkdir(parents=True, exist_ok=True)
    roads = toufeng_roads(WORK / "toufeng_grid.osm", ds.frame, prior.local_xyz[:2])
    cfg = MapConfig(sampler="road", roads=str(roads), spacing=10.0, yaws=8, height=80.0, pitch=-60.0)
    build_map(TOUFENG, WORK / "toufeng_map", cfg, resume=True, progress=False, log=print)
    return TOUFENG, WORK / "toufeng_map"


# ------------------------------------------------------------------------------ queries
def query_rows(name: str, ds_dir: Path, map_dir: Path, repeats: int) -> dict:
    """Both modes on every query (``repeats`` passes over a one-query dataset), then the extraction baseline."""
    from meshloc import features
    from meshloc.datasets import Dataset
    from meshloc.evaluation.metrics import evaluate
    from meshloc.localization.config import LocalizerConfig
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.query import read_query_image
    from meshloc.localization.run import localize_dataset

    ds = Dataset.load(ds_dir)
    out: dict = {"scene": name, "n_queries": len(ds.queries), "modes": {}, "load_start": load()}
    for mode in ("store", "render"):
        cfg = LocalizerConfig(strategy=STRATEGY, matcher=MATCHER, threads=1, stored_features=mode == "store")
        with Localizer.from_map(map_dir, cfg) as loc:
            if mode == "store" and loc.view_features.__class__.__name__ != "StoredViewFeatures":
                raise SystemExit(f"{map_dir} has no xfeat feature store")
            passes = [localize_dataset(loc, ds_dir, WORK / f"{name}_results_{mode}_{k}", progress=False)
                      for k in range(repeats)]
        res = [r for p in passes for r in p]
        total = [(r.t_init_s or 0.0) + (r.t_refine_s or 0.0) + r.times.get("read", 0.0) for r in res]
        # recall of the first pass (a pass is one result per query); times and wrong fixes over all
        m = evaluate(passes[0], ds.gt, ((0.5, 2.0), (2.0, 5.0), (5.0, 10.0))).to_json() if ds.gt else None
        wrong = sum(1 for r in res if r.status == "ok" and r.name in ds.gt
                    and not _within(r.pose, ds.gt[r.name], 5.0, 10.0))
        out["modes"][mode] = {
            "total_s": stats(total), "t_init_s": stats([r.t_init_s for r in res]),
            "t_refine_s": stats([r.t_refine_s for r in res]),
            "stages": {s: stats([r.times.get(s) for r in res]) for s in STAGES},
            "recall": None if m is None else m["recall"], "n_ok": sum(r.status == "ok" for r in res),
            "wrong_fixes": wrong, "n": len(res), "load_end": load(),
        }
    # one extraction of each query image by the same matcher, same settings (torch threads included:
    # the localizer ran with cfg.threads), this process
    from meshloc.util.torch_helpers import torch_threads

    matcher = features.create(MATCHER, max_size=cfg.max_size, max_keypoints=cfg.max_keypoints)
    images = [read_query_image(q.image_path) for q in ds.queries]
    ext = []
    with torch_threads(cfg.threads):
        matcher.extract(images[0])  # warm: model load
        for _ in range(max(1, repeats)):
            for im in images:
                t0 = time.perf_counter()
                matcher.extract(im)
                ext.append(time.perf_counter() - t0)
    out["extraction_s"] = stats(ext)
    for mode, row in out["modes"].items():
        row["query_over_extraction"] = row["total_s"]["median"] / out["extraction_s"]["median"]
    out["load_end"] = load()
    return out


def _within(pose, gt, m: float, deg: float) -> bool:
    dt, dr = pose.error(gt)
    return dt <= m and dr <= deg


# ------------------------------------------------------------------------------ build
def extraction_rate(map_dir: Path, n: int = 16) -> float:
    """XFeat extractions/s at the map's 640x480 (its own renders), 1024 keypoints, one torch thread."""
    import renderers
    import torch

    from meshloc import features
    from meshloc.geometry.camera import Camera
    from meshloc.mapping import MapFolder

    torch.set_num_threads(1)
    m = MapFolder.load(map_dir)
    cam = Camera.from_colmap(m.manifest["camera"])
    with renderers.create("embree", m.load_scene()) as r:
        images = [r.render(cam, m.view_pose(int(i))).rgb for i in np.linspace(0, m.n_views - 1, n).astype(int)]
    x = features.create("xfeat", max_size=max(cam.width, cam.height), max_keypoints=1024)  # no resize
    x.extract(images[0])
    t0 = time.perf_counter()
    for im in images:
        x.extract(im)
    return len(images) / (time.perf_counter() - t0)


BUILD_CHILD = """
import json, resource, sys, time
from meshloc.mapping import MapConfig, build_map
t0 = time.perf_counter()
m = build_map(sys.argv[1], sys.argv[2], MapConfig(workers=int(sys.argv[3]), max_views=int(sys.argv[4]),
              chunk_size=int(sys.argv[5])), progress=False, log=lambda s: None)
print(json.dumps({"wall_s": time.perf_counter() - t0, "n_views": m.n_views,
                  "views_per_s": m.manifest["views_per_s"], "stage_views_per_s": m.manifest["stage_views_per_s"],
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def build_rows(ds_dir: Path, workers: list[int], n_views: int, chunk_size: int) -> list[dict]:
    rows = []
    for w in workers:
        out = WORK / f"build_w{w}"
        shutil.rmtree(out, ignore_errors=True)
        l0 = load()
        proc = subprocess.run([sys.executable, "-c", BUILD_CHILD, str(ds_dir), str(out), str(w), str(n_views),
                               str(chunk_size)], cwd=ROOT,
                              capture_output=True, text=True, env={**os.environ, "PYOPENGL_PLATFORM": "egl"})
        if proc.returncode:
            raise SystemExit(f"build with {w} workers failed:\n{proc.stderr[-3000:]}")
        row = json.loads(proc.stdout.strip().splitlines()[-1])
        row.update(workers=w, load_start=l0, load_end=load(),
                   bytes_per_view=folder_bytes(out) / row["n_views"],
                   feature_store_bytes_per_view=folder_bytes(out / "features") / row["n_views"]
                   if (out / "features").is_dir() else None)
        rows.append(row)
        print(f"build {w} workers: {row['views_per_s']:.2f} views/s ({row['n_views']} views), "
              f"peak RSS {row['peak_rss_mb']:.0f} MB, load {l0} -> {row['load_end']}", flush=True)
        if w != workers[0]:
            shutil.rmtree(out, ignore_errors=True)
    return rows


# ------------------------------------------------------------------------------ tables
def fmt(x, nd=2) -> str:
    return "–" if x is None else f"{x:.{nd}f}"


def tables(doc: dict) -> str:
    lines = ["| scene | mode | query s (median / p90) | extraction s | query / extraction | lfr s | refine s | "
             "of which verify s | ok | wrong | recall (5 m, 10°) | load |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    for q in doc["queries"]:
        for mode, r in q["modes"].items():
            lines.append(f"| {q['scene']} | {mode} | {fmt(r['total_s']['median'])} / {fmt(r['total_s']['p90'])} | "
                         f"{fmt(q['extraction_s']['median'], 3)} | {fmt(r['query_over_extraction'], 1)} | "
                         f"{fmt(r['stages']['lfr']['median'])} | {fmt(r['t_refine_s']['median'])} | "
                         f"{fmt(r['stages']['verify_render']['median'])} | {r['n_ok']}/{r['n']} | {r['wrong_fixes']} | "
                         f"{fmt(None if r['recall'] is None else r['recall'][-1])} | {q['load_start']} → {r['load_end']} |")
    if doc.get("build"):
        b = doc["build"]
        lines += ["", f"XFeat extractions/s at 640x480 (1 thread): {b['extractions_per_s']:.2f}", "",
                  "| workers | views | views/s | build / extraction | peak RSS MB | bytes/view | store bytes/view | load |",
                  "|---:|---:|---:|---:|---:|---:|---:|---|"]
        for r in b["rows"]:
            lines.append(f"| {r['workers']} | {r['n_views']} | {r['views_per_s']:.2f} | "
                         f"{r['views_per_s'] / b['extractions_per_s']:.2f} | {r['peak_rss_mb']:.0f} | "
                         f"{r['bytes_per_view']:.0f} | {fmt(r['feature_store_bytes_per_view'], 0)} | "
                         f"{r['load_start']} → {r['load_end']} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scenes", default="city,toufeng")
    ap.add_argument("--queries", type=int, default=8, help="city queries")
    ap.add_argument("--repeats", type=int, default=3, help="passes over toufeng's single query")
    ap.add_argument("--workers", default="0,1,2,4", help="build scaling; empty to skip")
    ap.add_argument("--build-views", type=int, default=192, help="views per scaling build (an even subset of the plan)")
    ap.add_argument("--chunk-size", type=int, default=16,
                    help="views per build task: the default 64 gives a 192-view build 3 tasks, too few for 4 workers")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()

    doc: dict = {"command": "python benchmarks/throughput.py " + " ".join(sys.argv[1:]),
                 "environment": {"machine": platform.machine(), "cpus": os.cpu_count(),
                                 "python": platform.python_version()},
                 "load_avg_start": list(os.getloadavg()), "queries": []}
    t0 = time.perf_counter()
    scenes = [s for s in args.scenes.split(",") if s]
    city = None
    if "city" in scenes or args.workers:
        city = city_scene(args.queries)
    if "city" in scenes:
        doc["queries"].append(query_rows("city", *city, repeats=1))
        write_json_atomic(args.out, doc)  # kept if a later figure fails
    if "toufeng" in scenes:
        tf = toufeng_scene()
        if tf is not None:
            doc["queries"].append(query_rows("toufeng", *tf, repeats=args.repeats))
            write_json_atomic(args.out, doc)
    workers = [int(w) for w in args.workers.split(",") if w.strip()]
    if workers:
        l0 = load()
        rate = extraction_rate(city[1])
        doc["build"] = {"extractions_per_s": rate, "extraction_load": [l0, load()], "chunk_size": args.chunk_size,
                        "rows": build_rows(city[0], workers, args.build_views, args.chunk_size)}
    doc["load_avg_end"] = list(os.getloadavg())
    doc["wall_s"] = round(time.perf_counter() - t0, 1)
    doc["peak_rss_mb_this_process"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    write_json_atomic(args.out, doc)
    print(tables(doc))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
