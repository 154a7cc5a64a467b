"""The indoor gate's thresholds, re-applied to the development runs' place tries (no localization run).

    .venv/bin/python benchmarks/indoor_gate.py   # -> benchmarks/results/indoor_dev/gate.json

Reads every benchmarks/results/indoor_dev/*/tries.json whose solved tries carry their evidence (the
re-render agreement; runs of benchmarks/indoor_dev.py since the gate gained its checks) and prints two
tables for minimum inliers x minimum re-render ratio:

- per try: every solved place as if it were the answer (right = within 50 cm, wrong = beyond 1 m). The
  strictest view: a wrong place that passes here could be a wrong fix wherever it outscores the right one.
- per query: what the gate sees (the best place, the 0.5x test against distinct places, then the ratio),
  for each run.

The tries do not depend on the gate's thresholds, so these numbers are exact for the variants' searches.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from meshloc.indoor.verify import GateConfig
from meshloc.util.files import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
DEV = ROOT / "benchmarks" / "results" / "indoor_dev"
FLOORS = (40, 45, 50, 55, 60, 70)
RATIOS = (None, 0.5, 0.7, 0.8)


def rr_ratio(t: dict) -> float:
    return (t["verify_rr_agree"] or 0) / max(t["inliers"], 1)


def passes(t: dict, floor: int, ratio: float | None) -> bool:
    return t["inliers"] >= floor and (ratio is None or rr_ratio(t) >= ratio)


def per_query(tries: list[dict], floor: int, ratio: float | None, gate: GateConfig) -> tuple[int, int]:
    """(ok within 50 cm, ok beyond 1 m) with the gate's uniqueness test, as verify.gate applies it."""
    by: dict[str, list[dict]] = {}
    for t in tries:
        by.setdefault(t["name"], []).append(t)
    good = bad = 0
    for ts in by.values():
        best = max(ts, key=lambda t: t["inliers"])
        far = [t["inliers"] for t in ts if t is not best
               and np.linalg.norm(np.subtract(t["center"], best["center"])[:2]) > gate.distinct_m]
        if max(far, default=0) > gate.max_second_ratio * best["inliers"] or not passes(best, floor, ratio):
            continue
        good += best["err_m"] < 0.5
        bad += best["err_m"] > 1.0
    return good, bad


def main() -> None:
    load0 = os.getloadavg()[0]
    runs: dict[str, list[dict]] = {}
    for f in sorted(DEV.glob("*/tries.json")):
        solved = [t for t in json.loads(f.read_text())["tries"] if t["err_m"] is not None]
        if solved and all("verify_rr_agree" in t for t in solved):
            runs[f.parent.name] = solved
    every = [t for ts in runs.values() for t in ts]
    gate = GateConfig()
    doc = {"runs": {k: len(v) for k, v in runs.items()}, "solved_tries": len(every),
           "current": {"min_inliers": gate.min_inliers, "rerender_min_ratio": gate.checks.rerender_min_ratio},
           "wrong_tries": sorted(({"inliers": t["inliers"], "rr_ratio": round(rr_ratio(t), 2),
                                   "err_m": round(t["err_m"], 2), "name": t["name"]}
                                  for t in every if t["err_m"] > 1.0), key=lambda w: -w["inliers"]),
           "per_try": [], "per_query": []}
    head = " | ".join("no re-render check" if r is None else f"re-render >= {r:g}x" for r in RATIOS)
    print(f"{len(every)} solved place tries in {', '.join(runs)}; right (< 50 cm) / wrong (> 1 m) passing:")
    print(f"| min inliers | {head} |")
    for floor in FLOORS:
        cells = []
        for r in RATIOS:
            p = [t for t in every if passes(t, floor, r)]
            right, wrong = sum(t["err_m"] < 0.5 for t in p), sum(t["err_m"] > 1.0 for t in p)
            doc["per_try"].append({"min_inliers": floor, "rerender_min_ratio": r, "right": right, "wrong": wrong})
            cells.append(f"{right} / {wrong}")
        print(f"| {floor} | " + " | ".join(cells) + " |")
    for name, ts in runs.items():
        n = len({t["name"] for t in ts})
        print(f"{name} ({n} queries with a solved place): ok within 50 cm / wrong fixes")
        print(f"| min inliers | {head} |")
        for floor in FLOORS:
            cells = []
            for r in RATIOS:
                good, bad = per_query(ts, floor, r, gate)
                doc["per_query"].append({"run": name, "min_inliers": floor, "rerender_min_ratio": r,
                                         "ok_within_50cm": good, "wrong": bad})
                cells.append(f"{good} / {bad}")
            print(f"| {floor} | " + " | ".join(cells) + " |")
    doc.update(load_avg_start=round(load0, 2), load_avg_end=round(os.getloadavg()[0], 2))
    write_json_atomic(DEV / "gate.json", doc)


if __name__ == "__main__":
    main()
