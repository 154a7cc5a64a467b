"""Speed of the indoor pipeline, stage by stage: database build, describe, correlate, re-render, re-rank, refine.

    python benchmarks/indoor.py                 # ZInD sample tour (fold 0 textured from the others)
    python benchmarks/indoor.py --quick         # fewer queries, coarser database
    python benchmarks/indoor.py --synthetic     # generated box rooms (no shared data needed)
    python benchmarks/indoor.py --correlation query-ncc --rerank none   # the fast retrieval path
    python benchmarks/indoor.py --views render  # re-render every hypothesis per query (no stored views)
    python benchmarks/indoor.py --local none    # no local-feature retrieval (rings' hypotheses only)

Rows: every stage's seconds per query and queries per second, plus "retrieve + re-rank"
(describe + correlate + re-render + re-rank: what comes before refinement) and the total;
the load average at the start and the end is written with them.

On the ZInD tour the mesh is textured from the panoramas of folds 1..3 (meshloc.meshes.colorize)
and the queries are perspective crops (the indoor preset's: 90 deg, 480x360, gravity known) of fold 0's
panoramas; without the shared data it falls back to the synthetic rooms. Writes
benchmarks/results/indoor.json (settings, database build times, per-stage seconds per
query and queries per second, plus the pose errors of the timed queries as a sanity check)
and prints a Markdown table. Timings are wall-clock on whatever else the machine is doing.
"""

from __future__ import annotations

import argparse
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import renderers  # noqa: E402
from meshloc.geometry.camera import Camera  # noqa: E402
from meshloc.indoor.database import DatabaseConfig, build_database, camera_height_from_poses  # noqa: E402
from meshloc.evaluation.folds import fold_split, load_floor, texture_scene  # noqa: E402
from meshloc.evaluation.indoor import IndoorEvalConfig, make_crops  # noqa: E402
from meshloc.indoor.localize import IndoorLocalizer, IndoorLocalizerConfig  # noqa: E402
from meshloc.indoor.refine import IndoorRefineConfig  # noqa: E402
from meshloc.synth.rooms import BoxRoom, box_rooms  # noqa: E402
from meshloc.util.files import write_json_atomic  # noqa: E402
from meshloc.geometry.pose import Pose  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "indoor.json"
ZIND = ROOT.parent / "shared" / "data" / "zind" / "sample_tour" / "000"
# stage name in the report -> the localizer's time keys it sums
STAGES = {"describe": ("describe",), "correlate": ("retrieve",), "re-render": ("rerender",), "re-rank": ("rerank",),
          "extract": ("extract",), "local retrieval": ("local",), "refine": ("pose_refine",)}
BEFORE_REFINE = ("describe", "correlate", "re-render", "re-rank")


def zind_setup(n_queries: int, spacing: float, seed: int):
    floor, images = load_floor(ZIND)
    names = [p.name for p in floor.panos]
    fold = fold_split(names, 4, seed)[0]
    t0 = time.perf_counter()
    scene, note, _ = texture_scene(floor.scene, floor.panos, images, set(fold), IndoorEvalConfig())
    t_tex = time.perf_counter() - t0
    cfg = DatabaseConfig(spacing=spacing, height=camera_height_from_poses([p.pose for p in floor.panos]))
    rng = np.random.default_rng(seed)
    by_name = {p.name: p for p in floor.panos}
    crops = [c for n in fold for c in make_crops(images[n], by_name[n], IndoorEvalConfig(crops=2), rng)][:n_queries]
    queries = [(c.image, c.camera, c.pose, (c.pitch_deg, c.roll_deg)) for c in crops]
    return scene, floor.rooms, cfg, queries, {"data": "zind sample_tour/000 fold 0", "texture": note,
                                                           "texture_s": round(t_tex, 2)}


def synthetic_setup(n_queries: int, spacing: float, seed: int):
    scene, regions = box_rooms([BoxRoom("a", (0, 0), (5, 4), seed=1), BoxRoom("b", (8, 0), (4, 4), seed=2)])
    r = renderers.create("embree", scene)
    cam = Camera.from_fov(320, 240, 90)
    rng = np.random.default_rng(seed)
    queries = []
    for k in range(n_queries):
        x0, X = ((0, 5), (8, 4))[k % 2]
        c = np.array([x0 + rng.uniform(0.8, X - 0.8), rng.uniform(0.8, 3.2), 1.5])
        yaw, pitch, roll = rng.uniform(0, 360), *rng.uniform(-10, 10, 2)
        pose = Pose.from_yaw_pitch(c, yaw, pitch, roll)
        queries.append((r.render(cam, pose).rgb, cam, pose, (pitch, roll)))
    return scene, regions, DatabaseConfig(spacing=spacing, height=1.5), queries, {"data": "synthetic box rooms"}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--synthetic", action="store_true")
    ap.add_argument("--queries", type=int, default=None)
    ap.add_argument("--spacing", type=float, default=None)
    ap.add_argument("--refine", default="verify", choices=("none", "search", "pnp", "pnp+search", "verify"))
    ap.add_argument("--correlation", default="ncc", choices=("ncc", "query-ncc", "cosine"))
    ap.add_argument("--rerank", default="circular", choices=("circular", "none"))
    ap.add_argument("--views", default="stored", choices=("stored", "render"),
                    help="re-rank from view descriptors stored at build time, or render per query")
    ap.add_argument("--local", default="stored", choices=("stored", "none"),
                    help="local-feature retrieval from XFeat views stored at every place (meshloc.indoor.local)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    n_q = args.queries or (6 if args.quick else 16)
    spacing = args.spacing or (1.0 if args.quick else 0.5)
    use_zind = not args.synthetic and (ZIND / "zind_data.json").is_file()
    import os
    from dataclasses import replace

    from meshloc.indoor.database import PlaceViews
    from meshloc.indoor.rerank import RerankConfig, render_camera
    from meshloc.util.torch_helpers import torch_threads

    load0 = os.getloadavg()
    scene, regions, db_cfg, queries, info = (zind_setup if use_zind else synthetic_setup)(n_q, spacing, args.seed)
    db_cfg = replace(db_cfg, ring=replace(db_cfg.ring, correlation=args.correlation))
    if args.views == "stored" and args.rerank == "circular":
        # the re-rank camera of these queries (RerankConfig.render_width of the query camera)
        rcam = render_camera(queries[0][1], RerankConfig().render_width)
        db_cfg = replace(db_cfg, views=PlaceViews(rcam.width, rcam.height, rcam.hfov_deg))

    if args.local == "stored":
        from meshloc.indoor.local import LocalViews

        db_cfg = replace(db_cfg, local=LocalViews())
    renderer = renderers.create(db_cfg.backend, scene)
    t0 = time.perf_counter()
    db = build_database(scene, regions, db_cfg, renderer=renderer)
    t_build = time.perf_counter() - t0
    _ = db.index  # FFTs of the rings
    t_index = time.perf_counter() - t0 - t_build
    loc = IndoorLocalizer(db, scene, IndoorLocalizerConfig(rerank=RerankConfig(mode=args.rerank),
                                                           refine=IndoorRefineConfig(mode=args.refine)), renderer=renderer)
    per_stage = {k: [] for k in STAGES}
    errs = {"retrieval": [], "rerank": [], "refine": []}
    for img, cam, gt, grav in queries:
        with torch_threads(1):
            res = loc.localize(img, cam, gravity=grav)
        for k, keys in STAGES.items():
            per_stage[k].append(sum(res.times.get(t, 0.0) for t in keys))
        for s in errs:
            p = res.stage_pose(s)
            errs[s].append(gt.error(p) if p is not None else (float("inf"), float("inf")))
    rows = []
    total = 0.0
    for k, v in per_stage.items():
        mean = float(np.mean(v))
        total += mean
        rows.append({"stage": k, "s_per_query": round(mean, 4), "qps": round(1 / mean, 2) if mean > 0 else None})
    pre = sum(r["s_per_query"] for r in rows if r["stage"] in BEFORE_REFINE)
    rows.append({"stage": "retrieve + re-rank", "s_per_query": round(pre, 4), "qps": round(1 / pre, 2) if pre > 0 else None})
    if args.local == "stored":
        loc_s = pre + sum(r["s_per_query"] for r in rows if r["stage"] in ("extract", "local retrieval"))
        rows.append({"stage": "retrieve + re-rank + local retrieval", "s_per_query": round(loc_s, 4),
                     "qps": round(1 / loc_s, 2) if loc_s > 0 else None})
    rows.append({"stage": "total", "s_per_query": round(total, 4), "qps": round(1 / total, 3) if total > 0 else None})
    report = {
        **info, "machine": platform.platform(), "python": platform.python_version(),
        "n_queries": len(queries), "query_camera": queries[0][1].to_colmap(), "refine": args.refine,
        "correlation": args.correlation, "rerank": args.rerank,
        "rerank_views": "stored" if db.view_descriptors is not None else "render",
        "load_average": {"start": [round(v, 2) for v in load0], "end": [round(v, 2) for v in os.getloadavg()]},
        "database": {"views": len(db), "spacing_m": spacing, "width": db.spec.width, "columns": db.spec.columns,
                     "bands": db.spec.bands, "ring_dim": db.spec.dim, "build_s": round(t_build, 2),
                     "render_s": round(db.manifest["timings_s"]["render"], 2),
                     "views_s": round(db.manifest["timings_s"]["views"], 2),
                     "view_yaws": None if db_cfg.views is None else db_cfg.views.yaws,
                     "local_views": None if db_cfg.local is None else len(db) * db_cfg.local.yaws,
                     "local_s": round(sum(v for k, v in db.manifest["timings_s"].items() if k.startswith("local_")), 2),
                     "s_per_view": round(t_build / len(db), 4), "index_s": round(t_index, 3)},
        "stages": rows,
        "median_error": {s: {"t_m": round(float(np.median([e[0] for e in v])), 3),
                             "r_deg": round(float(np.median([e[1] for e in v])), 2)} for s, v in errs.items()},
    }
    ok = [e for e in errs["refine"] if np.isfinite(e[0])]
    report["refine_ok"], report["refine_beyond_1m"] = len(ok), sum(e[0] > 1.0 for e in ok)
    write_json_atomic(args.out, report)
    print(f"load average {load0[0]:.2f} -> {os.getloadavg()[0]:.2f}; correlation {args.correlation}, re-rank "
          f"{args.rerank} ({report['rerank_views']} views), refine {args.refine}")
    print(f"{info['data']}: database {len(db)} views in {t_build:.1f} s ({t_build / len(db) * 1000:.0f} ms/view), "
          f"{len(queries)} queries")
    print("| stage | s / query | queries / s |")
    print("|---|---:|---:|")
    for r in rows:
        print(f"| {r['stage']} | {r['s_per_query']:.4f} | {r['qps']} |")
    print(f"refine: {len(ok)} of {len(queries)} ok, {sum(e[0] > 1.0 for e in ok)} beyond 1 m")
    print("median errors: " + ", ".join(f"{s} {v['t_m']} m / {v['r_deg']}°" for s, v in report["median_error"].items()))
    print(f"-> {args.out}")


if __name__ == "__main__":
    main()
