"""Localization on Dask workers: queries/s with 0 (this process) and N workers, same answers.

    python benchmarks/localize_workers.py                  # 32 generated-city queries; 0, 1 and 2 workers
    python benchmarks/localize_workers.py --queries 16 --workers 0,2

gfr-snnr-lfr + xfeat-lighterglue from the map's feature store, one torch thread per process.
Each row runs ``localize_queries`` in its own process: wall time (with the workers' start: imports,
map and models), queries/s over it, and whether every answer (status, pose) equals the one-process
run's. The last row repeats the
most workers with ``MALLOC_TRIM_THRESHOLD_=65536`` exported, the value Dask's nanny gave every
worker before meshloc.util.dask_pool left it out: the same-run measure of that fix.

Work folders go to out/bench_localize_workers/ and are reused. Writes
benchmarks/results/localize_workers.json (load average at the start and end of each row) and
prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

WORK = ROOT / "out" / "bench_localize_workers"
OUT = ROOT / "benchmarks" / "results" / "localize_workers.json"

CHILD = """
import json, sys, time
from pathlib import Path
from meshloc.localization.config import LocalizerConfig
from meshloc.localization.run import localize_queries

if __name__ == "__main__":
    map_dir, ds_dir, out, workers = sys.argv[1:5]
    cfg = LocalizerConfig(strategy="gfr-snnr-lfr", matcher="xfeat-lighterglue", threads=1, stored_features=True)
    t0 = time.perf_counter()
    res = localize_queries(map_dir, cfg, ds_dir, out, workers=int(workers), progress=False)
    wall = time.perf_counter() - t0
    print(json.dumps({"wall_s": wall, "answers": {r.name: [r.status, None if r.pose is None else
                      [float(x) for x in list(r.pose.R.ravel()) + list(r.pose.t)]] for r in res}}))
"""


def load() -> float:
    return round(os.getloadavg()[0], 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--queries", type=int, default=32)
    ap.add_argument("--workers", default="0,1,2")
    ap.add_argument("--out", type=Path, default=OUT)
    a = ap.parse_args()

    from meshloc.mapping import MapConfig, build_map
    from meshloc.synth import CityParams, generate_city_dataset
    from meshloc.util.files import write_json_atomic

    ds = WORK / f"city{a.queries}"
    generate_city_dataset(ds, CityParams(seed=0, size=1, n_queries=a.queries, image_width=1000), log=print)
    map_dir = WORK / f"city{a.queries}_map"
    build_map(ds, map_dir, MapConfig(), resume=True, progress=False, log=print)

    workers = [int(w) for w in a.workers.split(",") if w.strip()]
    plan = [(w, None) for w in workers] + [(max(workers), "65536")]
    doc = {"command": "python benchmarks/localize_workers.py " + " ".join(sys.argv[1:]), "cpus": os.cpu_count(),
           "queries": a.queries, "load_avg_start": list(os.getloadavg()), "rows": []}
    base = None
    for w, trim in plan:
        out = WORK / f"results_w{w}{'_trim' if trim else ''}"
        env = {**os.environ, "PYOPENGL_PLATFORM": "egl"}
        env.pop("MALLOC_TRIM_THRESHOLD_", None)
        if trim:
            env["MALLOC_TRIM_THRESHOLD_"] = trim
        l0 = load()
        proc = subprocess.run([sys.executable, "-c", CHILD, str(map_dir), str(ds), str(out), str(w)], cwd=ROOT,
                              capture_output=True, text=True, env=env)
        if proc.returncode:
            raise SystemExit(f"localize with {w} workers failed:\n{proc.stderr[-3000:]}")
        got = json.loads(proc.stdout.strip().splitlines()[-1])
        if base is None:
            base = got["answers"]
        same = got["answers"] == base
        row = {"workers": w, "malloc_trim_threshold": trim, "wall_s": got["wall_s"],
               "queries_per_s": a.queries / got["wall_s"], "answers_equal_one_process": same,
               "n_ok": sum(v[0] == "ok" for v in got["answers"].values()), "load_start": l0, "load_end": load()}
        doc["rows"].append(row)
        write_json_atomic(a.out, doc)
        print(f"workers {w}{' (MALLOC_TRIM_THRESHOLD_=' + trim + ')' if trim else ''}: {got['wall_s']:.1f} s, "
              f"{row['queries_per_s']:.2f} queries/s, {row['n_ok']} ok, same answers: {same}, load {l0} -> "
              f"{row['load_end']}", flush=True)
    doc["load_avg_end"] = list(os.getloadavg())
    write_json_atomic(a.out, doc)
    print("\n| workers | wall s | queries/s | ok | answers = one process | load |\n|---|--:|--:|--:|---|---|")
    for r in doc["rows"]:
        name = f"{r['workers']}" + (f" (MALLOC_TRIM_THRESHOLD_={r['malloc_trim_threshold']}, as before)"
                                    if r["malloc_trim_threshold"] else "")
        print(f"| {name} | {r['wall_s']:.1f} | {r['queries_per_s']:.2f} | {r['n_ok']}/{a.queries} | "
              f"{r['answers_equal_one_process']} | {r['load_start']} → {r['load_end']} |")
    print(f"\nwrote {a.out}")


if __name__ == "__main__":
    main()
