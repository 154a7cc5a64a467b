"""Recall and time against the number of LFr candidates, now that LFr matches stored features.

    python benchmarks/lfr_curve.py                    # seeds 0 and 1 of the demo city, k = 5, 10, 20, 50
    python benchmarks/lfr_curve.py --seeds 0 --ks 5,20

For each generated city (the `make demo` city: 2x2 blocks, 20 queries, map with the default
settings and the xfeat feature store) and each k: ``gfr-snnr-lfr`` keeping the k views nearest
the prior among the retrieved ones (``snnr_keep`` = k, ``snnr_retrieve`` = max(50, k)) and
``gfr-lfr`` re-ranking the top k (``top_k`` = k), with xfeat-lighterglue; each also with the
cheap ranking matcher (``lfr_cheap``: mutual nearest neighbours on the stored descriptors,
the full matcher confirming only the winner) for the largest k's. Reports recall at (0.5 m, 2°),
(2 m, 5°), (5 m, 10°), wrong fixes (ok beyond (5 m, 10°)), median t_init and median query time.
Writes benchmarks/results/lfr_curve.json (load average at the start and end of each row) and
prints a table.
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


def run(ds: Path, map_dir: Path, strategy: str, k: int, cheap: bool) -> dict:
    from meshloc.datasets import Dataset
    from meshloc.evaluation.metrics import evaluate
    from meshloc.localization.config import config_from_preset
    from meshloc.localization.localizer import Localizer
    from meshloc.localization.run import localize_dataset

    over = {"top_k": k} if strategy == "gfr-lfr" else {"snnr_keep": k, "snnr_retrieve": max(50, k)}
    cfg = config_from_preset("city", strategy=strategy, matcher=MATCHER, threads=1, lfr_cheap=cheap, **over)
    gt = Dataset.load(ds).gt
    l0 = load()
    with Localizer.from_map(map_dir, cfg) as loc:
        res = localize_dataset(loc, ds, WORK / "results" / f"{ds.name}_{strategy}_{k}_{int(cheap)}", progress=False)
    m = evaluate(res, gt, THRESHOLDS).to_json()
    wrong = 0
    for r in res:
        if r.status == "ok":
            dt, dr = r.pose.error(gt[r.name])
            wrong += not (dt <= 5.0 and dr <= 10.0)
    total = [(r.t_init_s or 0) + (r.t_refine_s or 0) + r.times.get("read", 0) for r in res]
    return {"city": ds.name, "strategy": strategy, "k": k, "lfr_cheap": cheap, "n": len(res),
            "n_ok": sum(r.status == "ok" for r in res), "recall": m["recall"], "wrong_fixes": wrong,
            "t_init_median_s": float(np.median([r.t_init_s or 0 for r in res])),
            "lfr_median_s": float(np.median([r.times.get("lfr", 0) for r in res])),
            "query_median_s": float(np.median(total)), "load_start": l0, "load_end": load()}


def table(rows: list[dict]) -> str:
    lines = ["| strategy | k | cheap LFr | queries | ok | wrong | (0.5 m, 2°) | (2 m, 5°) | (5 m, 10°) | LFr s | "
             "query s | load |", "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|---:|---|"]
    keys = sorted({(r["strategy"], r["k"], r["lfr_cheap"]) for r in rows}, key=lambda x: (x[0], x[2], x[1]))
    for s, k, c in keys:
        sel = [r for r in rows if (r["strategy"], r["k"], r["lfr_cheap"]) == (s, k, c)]
        n = sum(r["n"] for r in sel)
        rec = [sum(r["recall"][i] * r["n"] for r in sel) / n for i in range(3)]
        lines.append(f"| {s} | {k} | {'yes' if c else 'no'} | {n} | {sum(r['n_ok'] for r in sel)} | "
                     f"{sum(r['wrong_fixes'] for r in sel)} | {rec[0]:.3f} | {rec[1]:.3f} | {rec[2]:.3f} | "
                     f"{np.median([r['lfr_median_s'] for r in sel]):.2f} | "
                     f"{np.median([r['query_median_s'] for r in sel]):.2f} | "
                     f"{min(r['load_start'] for r in sel)}–{max(r['load_end'] for r in sel)} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--ks", default="5,10,20,50")
    ap.add_argument("--strategies", default="gfr-snnr-lfr,gfr-lfr")
    ap.add_argument("--cheap-ks", default="20,50", help="k's also run with the cheap ranking matcher")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()
    ks = [int(k) for k in args.ks.split(",")]
    cheap_ks = [int(k) for k in args.cheap_ks.split(",") if k]
    t0 = time.perf_counter()
    doc = {"command": "python benchmarks/lfr_curve.py " + " ".join(sys.argv[1:]),
           "environment": {"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()},
           "load_avg_start": list(os.getloadavg()), "rows": []}
    for seed in (int(s) for s in args.seeds.split(",")):
        ds, map_dir = city(seed)
        for strategy in args.strategies.split(","):
            for k in ks:
                for cheap in (False, True) if k in cheap_ks else (False,):
                    row = run(ds, map_dir, strategy, k, cheap)
                    doc["rows"].append(row)
                    print(f"{ds.name} {strategy} k={k} cheap={cheap}: ok {row['n_ok']}/{row['n']} wrong "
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
