"""Recall and time against the number of LFr candidates, now that LFr matches stored features.

    python benchmarks/lfr_curve.py                    # seeds 0 and 1 of the generated city, the default rows
    python benchmarks/lfr_curve.py --seeds 2 --rows full:5,cheap3:20

For each generated city (2x2 blocks, 20 queries, a map with the default MapConfig and the xfeat
feature store) ``gfr-snnr-lfr`` with xfeat-lighterglue keeps the k views nearest the prior among
the retrieved ones (``snnr_keep`` = k, ``snnr_retrieve`` = max(50, k)) and ranks them, per row
``MODE:K``: ``full`` counts every candidate with the full matcher (LighterGlue, ~0.6 s each);
``cheapN`` ranks with the cheap match (mutual nearest neighbours on the stored descriptors +
epipolar count, ~20 ms) and counts the N best of that ranking again with the full matcher
(``lfr_cheap``, ``lfr_confirm`` = N). Reports recall at (0.5 m, 2°), (2 m, 5°), (5 m, 10°),
wrong fixes (ok beyond (5 m, 10°)), median LFr and query time. Writes
benchmarks/results/lfr_curve.json (load average at the start and end of each row) and prints a
table. (``benchmarks/results/lfr_curve_rank_only.json``: an earlier run in which the cheap
ranking alone chose the view, i.e. ``cheap1``, with k = 5, 10, 20, 50.)
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshloc.util.files import write_json_atomic  # noqa: E402

WORK = ROOT / "out" / "bench_lfr_curve"
OUT = ROOT / "benchmarks" / "results" / "lfr_curve.json"
THRESHOLDS = ((0.5, 2.0), (2.0, 5.0), (5.0, 10.0))
MATCHER = "xfeat-lighterglue"


def load() -> float:
    return round(os.getloadavg()[0], 2)


def city(seed: int) -> tuple[Path, Path]:
    from meshloc.mapping import MapConfig, build_map
    from meshloc.synth import CityParams, generate_city_dataset

    ds = WORK / f"city{seed}"
    generate_city_dataset(ds, CityParams(seed=seed, size=2, n_queries=20), log=print)
    build_map(ds, WORK / f"map{seed}", MapConfig(), resume=True, progress=False, log=print)
    return ds, WORK / f"map{seed}"


def run(ds: Path, map_dir: Path, strategy: str, k: int, confirm: int | None) -> dict:
    """One row; ``confirm`` None: the full matcher on every candidate."""
    from meshloc.datasets import Dataset
    from meshloc.evaluation.metrics import evaluate
    from meshloc.localization.config import config_from_preset
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.run import localize_dataset

    over = {"top_k": k} if strategy == "gfr-lfr" else {"snnr_keep": k, "snnr_retrieve": max(50, k)}
    cheap = confirm is not None
    cfg = config_from_preset("city", strategy=strategy, matcher=MATCHER, threads=1, lfr_cheap=cheap,
                             lfr_confirm=confirm or 1, **over)
    gt = Dataset.load(ds).gt
    l0 = load()
    with Localizer.from_map(map_dir, cfg) as loc:
        res = localize_dataset(loc, ds, WORK / "results" / f"{ds.name}_{strategy}_{k}_{confirm or 'full'}",
                               progress=False)
    m = evaluate(res, gt, THRESHOLDS).to_json()
    wrong = 0
    for r in res:
        if r.status == "ok":
            dt, dr = r.pose.error(gt[r.name])
            wrong += not (dt <= 5.0 and dr <= 10.0)
    total = [(r.t_init_s or 0) + (r.t_refine_s or 0) + r.times.get("read", 0) for r in res]
    return {"city": ds.name, "strategy": strategy, "k": k, "mode": f"cheap{confirm}" if cheap else "full", "n": len(res),
            "n_ok": sum(r.status == "ok" for r in res), "recall": m["recall"], "wrong_fixes": wrong,
            "t_init_median_s": float(np.median([r.t_init_s or 0 for r in res])),
            "lfr_median_s": float(np.median([r.times.get("lfr", 0) for r in res])),
            "query_median_s": float(np.median(total)), "load_start": l0, "load_end": load()}


def table(rows: list[dict]) -> str:
    lines = ["| strategy | LFr ranking | k | queries | ok | wrong | (0.5 m, 2°) | (2 m, 5°) | (5 m, 10°) | LFr s | "
             "query s | load |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    keys = sorted({(r["strategy"], r["mode"], r["k"]) for r in rows})
    for s, c, k in keys:
        sel = [r for r in rows if (r["strategy"], r["mode"], r["k"]) == (s, c, k)]
        n = sum(r["n"] for r in sel)
        rec = [sum(r["recall"][i] * r["n"] for r in sel) / n for i in range(3)]
        lines.append(f"| {s} | {c} | {k} | {n} | {sum(r['n_ok'] for r in sel)} | "
                     f"{sum(r['wrong_fixes'] for r in sel)} | {rec[0]:.3f} | {rec[1]:.3f} | {rec[2]:.3f} | "
                     f"{np.median([r['lfr_median_s'] for r in sel]):.2f} | "
                     f"{np.median([r['query_median_s'] for r in sel]):.2f} | "
                     f"{min(r['load_start'] for r in sel)}–{max(r['load_end'] for r in sel)} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--rows", default="full:5,full:10,full:20,cheap3:5,cheap3:10,cheap3:20,cheap3:50,cheap1:20",
                    help="MODE:K, comma separated; MODE full or cheapN (N: candidates the full matcher confirms)")
    ap.add_argument("--strategies", default="gfr-snnr-lfr")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    rows = [(m, int(k)) for m, k in (r.split(":") for r in args.rows.split(","))]
    t0 = time.perf_counter()
    doc = {"command": "python benchmarks/lfr_curve.py " + " ".join(sys.argv[1:]),
           "environment": {"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()},
           "load_avg_start": list(os.getloadavg()), "rows": []}
    for seed in (int(s) for s in args.seeds.split(",")):
        ds, map_dir = city(seed)
        for strategy in args.strategies.split(","):
            for mode, k in rows:
                row = run(ds, map_dir, strategy, k, None if mode == "full" else int(mode.removeprefix("cheap")))
                doc["rows"].append(row)
                print(f"{ds.name} {strategy} {mode} k={k}: ok {row['n_ok']}/{row['n']} wrong "
                      f"{row['wrong_fixes']} recall {row['recall']} query {row['query_median_s']:.2f} s "
                      f"(load {row['load_start']} -> {row['load_end']})", flush=True)
                write_json_atomic(args.out, {**doc, "partial": True})
    doc["load_avg_end"] = list(os.getloadavg())
    doc["wall_s"] = round(time.perf_counter() - t0, 1)
    write_json_atomic(args.out, doc)
    print(table(doc["rows"]))
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
