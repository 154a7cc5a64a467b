"""Semantic-aware matching: does dropping map keypoints on vegetation help on a photogrammetry-like map?

    python benchmarks/semantic.py [--size 2] [--queries 48] [--matchers xfeat-lighterglue,xfeat]
                                  [--policies none,vegetation] [--threads 1] [--store-bits B --out FILE]

A generated city (:mod:`meshloc.synth`, seed 0, ``--artefacts``: the map mesh has melted
facades, holes and every tree as a blobby ellipsoid labelled vegetation; queries are rendered
from the clean query scene, with real trees) at ``--detail 1`` m, its map mesh as a GLB (which
keeps the labels and the textures). One map (the demo's settings: road views every 6 m, 8
yaws, 256x192, vlad-xfeat, XFeat features stored with their labels) serves every policy: the
policy is applied at query time. For each matcher x policy, gfr-snnr-lfr with the demo's
localizer settings (2 render-match rounds, 2.5 px median reprojection gate): recall at
(0.5 m, 2 deg), (2 m, 5 deg), (5 m, 10 deg), *wrong* fixes (ok answers beyond 5 m / 10 deg),
no_fix, and the queries one policy fixes (within 5 m, 10 deg) and the other does not. Queries
are also split by how much vegetation the map shows at their true pose (the share of
labelled-vegetation pixels in a render of the map mesh there).

Writes benchmarks/results/semantic.json (with the load average at start and end) and prints
the table. Work folders go to out/bench_semantic/ and are reused when present. ``--store-bits B``
builds the same map with B-bit stored descriptors (map_bits<B>/), for a comparison in one run.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshloc.util.files import write_json_atomic  # noqa: E402

WORK = ROOT / "out" / "bench_semantic"
RESULTS = ROOT / "benchmarks" / "results" / "semantic.json"
THRESHOLDS = ((0.5, 2.0), (2.0, 5.0), (5.0, 10.0))
MAP_CAMERA = "PINHOLE 256 192 221.70 221.70 128 96"  # the demo's map (scripts/demo.py)
MAP = dict(spacing=6.0, yaws=8, camera=MAP_CAMERA, descriptor="vlad-xfeat",
           descriptor_options={"n_clusters": 32, "pca_dim": 128, "input_size": [256, 192]}, fit_views=96,
           chunk_size=64)
LOCALIZER = dict(strategy="gfr-snnr-lfr", max_keypoints=1024, max_size=640,
                 refine=dict(iterations=2, max_reproj_px=2.5))
VEG_SPLIT = 0.05  # queries whose true view shows more than this share of vegetation (map mesh) are "with trees"


def parse_policies(text: str) -> list[tuple[str, ...]]:
    from meshloc.evaluation.ablation.spec import parse_drop_policies

    return list(parse_drop_policies(text))


def policy_name(p: tuple[str, ...]) -> str:
    return "keep all" if not p else "drop " + "+".join(p)


def vegetation_share(map_dir: Path, ds_dir: Path) -> dict[str, float]:
    """Per query: the share of its pixels showing the map's vegetation at the true pose."""
    import renderers
    from meshloc.datasets import Dataset
    from meshloc.geometry.semantics import LabelPolicy
    from meshloc.mapping import MapFolder

    ds = Dataset.load(ds_dir)
    m = MapFolder.load(map_dir)
    scene = m.load_scene()
    veg = LabelPolicy.resolve(["vegetation"], scene.label_names).drop_ids
    out = {}
    with renderers.create("embree", scene) as r:
        for q in ds.queries:
            gt = ds.gt.get(q.name)
            if gt is None:
                continue
            cam = q.camera.pinhole_equivalent()
            cam = cam.scaled(max(16, cam.width // 4), max(16, cam.height // 4))  # a share needs no detail
            lab = r.render(cam, gt).label
            out[q.name] = 0.0 if lab is None else float(np.isin(lab, list(veg)).mean())
    return out


def store_vegetation(map_dir: Path) -> dict:
    from meshloc.geometry.semantics import LabelPolicy
    from meshloc.mapping import MapFolder

    m = MapFolder.load(map_dir)
    st = m.feature_store("xfeat")
    labels = None if st is None or st.labels is None else np.asarray(st.labels)
    veg = LabelPolicy.resolve(["vegetation"], m.load_scene().label_names).drop_ids
    if labels is None:
        return {"labels": False}
    return {"labels": True, "n_keypoints": int(len(labels)),
            "vegetation_share": float(np.isin(labels, list(veg)).mean()),
            "unknown_share": float((labels < 0).mean()),
            "label_counts": {int(k): int(v) for k, v in zip(*np.unique(labels, return_counts=True))}}


def run(map_dir: Path, ds_dir: Path, matcher: str, policy: tuple[str, ...], threads: int | None,
        veg: dict[str, float]) -> dict:
    from meshloc.datasets import Dataset
    from meshloc.evaluation.metrics import evaluate
    from meshloc.localization.config import config_from_preset
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.run import localize_dataset

    gt = Dataset.load(ds_dir).gt
    cfg = config_from_preset("city", **LOCALIZER, matcher=matcher, drop_classes=list(policy), threads=threads)
    key = f"{matcher}__{'-'.join(policy) or 'keep'}"
    t0 = time.perf_counter()
    with Localizer.from_map(map_dir, cfg) as loc:
        res = localize_dataset(loc, ds_dir, WORK / f"results_{map_dir.name}" / key, progress=False)
    seconds = time.perf_counter() - t0
    metrics = evaluate(res, gt, THRESHOLDS).to_json()
    per_query = []
    m, d = THRESHOLDS[-1]
    for r in res:
        err = None if r.pose is None else r.pose.error(gt[r.name])
        per_query.append({"name": r.name, "status": r.status, "reason": r.reason, "n_inliers": r.n_inliers,
                          "n_matches": r.n_matches, "t_m": None if err is None else err[0],
                          "r_deg": None if err is None else err[1], "vegetation_share": veg.get(r.name),
                          "within_last": err is not None and err[0] <= m and err[1] <= d,
                          "t_init_s": r.t_init_s, "t_refine_s": r.t_refine_s})
    wrong = [q for q in per_query if q["status"] == "ok" and not q["within_last"]]
    row = {"matcher": matcher, "policy": list(policy), "policy_name": policy_name(policy), "key": key,
           "n_queries": len(res), "n_ok": sum(r.status == "ok" for r in res), "n_wrong": len(wrong),
           "n_no_fix": sum(r.status == "no_fix" for r in res), "recall": metrics["recall"],
           "median_t_m": metrics["median_t_m"], "median_r_deg": metrics["median_r_deg"],
           "t_init_s_median": metrics["t_init_s_median"], "t_refine_s_median": metrics["t_refine_s_median"],
           "seconds": round(seconds, 1), "per_query": per_query}
    for part, sel in (("with_trees", lambda q: (q["vegetation_share"] or 0) > VEG_SPLIT),
                      ("without_trees", lambda q: (q["vegetation_share"] or 0) <= VEG_SPLIT)):
        qs = [q for q in per_query if sel(q)]
        row[part] = {"n": len(qs), "within_last": sum(q["within_last"] for q in qs),
                     "wrong": sum(q["status"] == "ok" and not q["within_last"] for q in qs)}
    return row


def paired(rows: list[dict]) -> list[dict]:
    """Per matcher, against its keep-all row: queries fixed (within the last threshold) by one and not the other."""
    out = []
    for r in rows:
        if not r["policy"]:
            continue
        base = next((b for b in rows if b["matcher"] == r["matcher"] and not b["policy"]), None)
        if base is None:
            continue
        a = {q["name"]: q["within_last"] for q in base["per_query"]}
        b = {q["name"]: q["within_last"] for q in r["per_query"]}
        out.append({"matcher": r["matcher"], "policy": r["policy_name"],
                    "gained": sorted(n for n in b if b[n] and not a.get(n)),
                    "lost": sorted(n for n in b if a.get(n) and not b[n])})
    return out


def fmt(v, nd=1) -> str:
    return "-" if v is None else f"{v:.{nd}f}"


def table(rows: list[dict]) -> str:
    head = ["matcher", "policy", *(f"({m:g} m, {d:g}°)" for m, d in THRESHOLDS), "wrong", "no_fix",
            f"with trees (> {VEG_SPLIT:.0%}): ok / wrong", "without: ok / wrong", "t_init", "t_refine"]
    lines = ["| " + " | ".join(head) + " |", "|" + "|".join(["---", "---"] + ["--:"] * (len(head) - 2)) + "|"]
    for r in rows:
        w, wo = r["with_trees"], r["without_trees"]
        lines.append("| " + " | ".join([
            r["matcher"], r["policy_name"], *(fmt(100 * x) for x in r["recall"]), str(r["n_wrong"]),
            str(r["n_no_fix"]), f"{w['within_last']}/{w['n']} / {w['wrong']}",
            f"{wo['within_last']}/{wo['n']} / {wo['wrong']}", fmt(r["t_init_s_median"], 2),
            fmt(r["t_refine_s_median"], 2)]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=2, help="blocks per side")
    ap.add_argument("--detail", type=float, default=1.0, help="wall and ground grid step (m) of the district")
    ap.add_argument("--queries", type=int, default=48)
    ap.add_argument("--matchers", default="xfeat-lighterglue,xfeat")
    ap.add_argument("--policies", default="none,vegetation")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on shared cores)")
    ap.add_argument("--store-bits", type=int, default=None, choices=range(2, 9), metavar="B",
                    help="feature-store bits of the map (default: MapConfig's); its own map folder (map_bits<B>)")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args(argv)

    import torch

    from meshloc.errors import MeshlocError
    from meshloc.mapping import MapConfig, build_map
    from meshloc.synth import CityParams, generate_city_dataset

    torch.set_num_threads(args.threads)
    load_start = os.getloadavg()
    t_start = time.perf_counter()
    WORK.mkdir(parents=True, exist_ok=True)
    params = CityParams(seed=args.seed, size=args.size, n_queries=args.queries, detail_m=args.detail,
                        artefacts=True)
    t0 = time.perf_counter()
    try:  # reused when it holds the same parameters
        city = generate_city_dataset(WORK / "city", params, log=print).root
    except MeshlocError as e:
        print(f"regenerating the city ({e})")
        city = generate_city_dataset(WORK / "city", params, overwrite=True, log=print).root
    city_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    extra = {} if args.store_bits is None else {"local_descriptor_bits": args.store_bits}
    cfg = MapConfig(**MAP, **extra)
    map_dir = WORK / ("map" if args.store_bits is None else f"map_bits{args.store_bits}")
    try:  # a finished map of the same settings and city files is reused
        m = build_map(city, map_dir, cfg, resume=True, progress=True, log=print)
    except MeshlocError as e:
        print(f"rebuilding the map ({e})")
        m = build_map(city, map_dir, cfg, overwrite=True, progress=True, log=print)
    map_s = time.perf_counter() - t0
    print(f"city {city_s:.0f} s, map {map_s:.0f} s: {m.n_views} views", flush=True)

    store = store_vegetation(map_dir)
    print(f"stored keypoints: {store}", flush=True)
    veg = vegetation_share(map_dir, city)
    rows = []
    for matcher in [x.strip() for x in args.matchers.split(",") if x.strip()]:
        for policy in parse_policies(args.policies):
            row = run(map_dir, city, matcher, policy, args.threads, veg)
            rows.append(row)
            print(f"{matcher:>18} {row['policy_name']:<16} recall {' '.join(fmt(100 * x) for x in row['recall'])}  "
                  f"ok {row['n_ok']}  wrong {row['n_wrong']}  no_fix {row['n_no_fix']}  ({row['seconds']:.0f} s)",
                  flush=True)
    out = {
        "command": "python benchmarks/semantic.py " + " ".join(sys.argv[1:] if argv is None else argv),
        "city": params.to_json(), "map": {**MAP, **extra, "n_views": m.n_views}, "localizer": LOCALIZER,
        "thresholds": [list(t) for t in THRESHOLDS], "store": store,
        "queries_with_trees": sum(v > VEG_SPLIT for v in veg.values()), "vegetation_split": VEG_SPLIT,
        "rows": rows, "paired": paired(rows),
        "environment": {"cpus": os.cpu_count(), "torch_threads": args.threads, "load_avg_start": list(load_start),
                        "load_avg_end": list(os.getloadavg())},
        "seconds": {"city": round(city_s, 1), "map": round(map_s, 1), "total": round(time.perf_counter() - t_start, 1)},
    }
    write_json_atomic(args.out, out)
    print("\n" + table(rows))
    for p in out["paired"]:
        print(f"{p['matcher']} {p['policy']} vs keep all: gained {len(p['gained'])} {p['gained']}, "
              f"lost {len(p['lost'])} {p['lost']}")
    print(f"load average {load_start[0]:.2f} -> {out['environment']['load_avg_end'][0]:.2f}; wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
