"""The indoor gate's thresholds, re-applied to the development runs' place tries (no localization run).

    .venv/bin/python benchmarks/indoor_gate.py   # -> benchmarks/results/indoor_dev_480/gate.json
    .venv/bin/python benchmarks/indoor_gate.py --dev benchmarks/results/indoor_dev --width 320  # the 320 px preset's
    # photo-coloured PnP checked on the atlas: minimum counts of agreeing matches instead of ratios
    .venv/bin/python benchmarks/indoor_gate.py --dev benchmarks/results/indoor_dev_projective --runs 'projective4_pnp*' \
        --agree --out benchmarks/results/indoor_dev_projective/gate_pnp.json

Reads every DEV/*/tries.json of a run with crops WIDTH wide (the preset's) whose solved tries carry their evidence (the
re-render agreement; runs of benchmarks/indoor_dev.py since the gate gained its checks) and prints two
tables for minimum inliers x minimum re-render ratio:

- per try: every solved place as if it were the answer (right = within 50 cm, wrong = beyond 1 m). The
  strictest view: a wrong place that passes here could be a wrong fix wherever it outscores the right one.
- per query: :func:`meshloc.indoor.verify.gate` itself on each query's tries (the best place, the 0.5x
  test against distinct places, then the checks on its evidence, read back by evidence_from_funnel).

The tries do not depend on the gate's thresholds, so these numbers are exact for the variants' searches.
"""

from __future__ import annotations

import argparse
import json
import os
from dataclasses import replace
from pathlib import Path

from meshloc.evaluation.indoor import indoor_config_from_preset
from meshloc.geometry.pose import Pose
from meshloc.indoor.verify import GateConfig, PlaceTry, gate
from meshloc.localization.verify import evidence_from_funnel, verdict
from meshloc.util.files import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
DEV = ROOT / "benchmarks" / "results" / "indoor_dev_480"  # benchmarks/indoor_dev.py's runs
FLOORS = (40, 45, 50, 55, 60, 70, 80, 100, 120)
RATIOS = (None, 0.5, 0.7, 0.8)
AGREES = (None, 10, 15, 20, 25, 30)  # --agree: minimum agreeing matches of the re-render


def place_try(t: dict) -> PlaceTry:
    """A dumped solved try as the gate sees it: its inliers, its pose's centre, its evidence."""
    return PlaceTry(None, Pose.from_yaw_pitch(t["center"], 0.0), t["inliers"], None,
                    evidence_from_funnel(t["inliers"], t))


def config(floor: int, ratio: float | None, agree: int | None = None) -> GateConfig:
    base = GateConfig()
    return replace(base, min_inliers=floor, checks=replace(base.checks, rerender_min_ratio=ratio,
                                                           rerender_min_agree=agree))


def passes(t: PlaceTry, cfg: GateConfig) -> bool:
    """The try as the only solved place: the inlier minimum and the checks."""
    return t.n_inliers >= cfg.min_inliers and verdict(t.evidence, cfg.checks) is None


def per_query(tries: list[tuple[dict, PlaceTry]], cfg: GateConfig) -> tuple[int, int]:
    """(ok within 50 cm, ok beyond 1 m): :func:`meshloc.indoor.verify.gate` on each query's tries."""
    by: dict[str, list[tuple[dict, PlaceTry]]] = {}
    for row, t in tries:
        by.setdefault(row["name"], []).append((row, t))
    good = bad = 0
    for pairs in by.values():
        best, _, _ = gate([t for _, t in pairs], cfg)
        if best is not None:
            err = next(row["err_m"] for row, t in pairs if t is best)
            good += err < 0.5
            bad += err > 1.0
    return good, bad


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dev", type=Path, default=DEV, help="folder of the development runs (writes gate.json there)")
    ap.add_argument("--width", type=int, default=indoor_config_from_preset().crop_width,
                    help="crop width of the runs read (inlier counts grow with it)")
    ap.add_argument("--runs", default="*", help="only the runs (folders of --dev) matching this pattern")
    ap.add_argument("--agree", action="store_true", help="minimum agreeing re-render matches instead of ratios")
    ap.add_argument("--out", type=Path, default=None, help="the JSON written (default DEV/gate.json)")
    args = ap.parse_args()
    dev = args.dev
    # (ratio, agree) per column: the re-render check as a share of the PnP's inliers, or as a count (--agree)
    columns = [(None, a) for a in AGREES] if args.agree else [(r, None) for r in RATIOS]
    load0 = os.getloadavg()[0]
    runs: dict[str, list[tuple[dict, PlaceTry]]] = {}
    for f in sorted(dev.glob(f"{args.runs}/tries.json")):
        if json.loads((f.parent / "report.json").read_text())["config"]["crop_width"] != args.width:
            continue  # another crop size's inlier counts (a variant of the development runs)
        solved = [t for t in json.loads(f.read_text())["tries"] if t["err_m"] is not None]
        if solved and all("verify_rr_agree" in t for t in solved):
            runs[f.parent.name] = [(t, place_try(t)) for t in solved]
    every = [pair for pairs in runs.values() for pair in pairs]
    now = GateConfig()  # the library's default gate (the 480 px preset's; "indoor-320" keeps 60 inliers)
    doc = {"runs": {k: len(v) for k, v in runs.items()}, "solved_tries": len(every),
           "current": {"min_inliers": now.min_inliers, "rerender_min_ratio": now.checks.rerender_min_ratio},
           "wrong_tries": sorted(({"inliers": row["inliers"], "rr_ratio": round(t.evidence.rr_ratio, 2),
                                   "err_m": round(row["err_m"], 2), "name": row["name"]}
                                  for row, t in every if row["err_m"] > 1.0), key=lambda w: -w["inliers"]),
           "per_try": [], "per_query": []}
    head = " | ".join("no re-render check" if r is None and a is None else
                      f"re-render >= {r:g}x" if a is None else f">= {a} agree" for r, a in columns)
    print(f"{len(every)} solved place tries in {', '.join(runs)}; right (< 50 cm) / wrong (> 1 m) passing:")
    print(f"| min inliers | {head} |")
    for floor in FLOORS:
        cells = []
        for r, a in columns:
            p = [row for row, t in every if passes(t, config(floor, r, a))]
            right, wrong = sum(row["err_m"] < 0.5 for row in p), sum(row["err_m"] > 1.0 for row in p)
            doc["per_try"].append({"min_inliers": floor, "rerender_min_ratio": r, "rerender_min_agree": a,
                                   "right": right, "wrong": wrong})
            cells.append(f"{right} / {wrong}")
        print(f"| {floor} | " + " | ".join(cells) + " |")
    for name, ts in runs.items():
        n = len({row["name"] for row, _ in ts})
        print(f"{name} ({n} queries with a solved place): ok within 50 cm / wrong fixes")
        print(f"| min inliers | {head} |")
        for floor in FLOORS:
            cells = []
            for r, a in columns:
                good, bad = per_query(ts, config(floor, r, a))
                doc["per_query"].append({"run": name, "min_inliers": floor, "rerender_min_ratio": r,
                                         "rerender_min_agree": a, "ok_within_50cm": good, "wrong": bad})
                cells.append(f"{good} / {bad}")
            print(f"| {floor} | " + " | ".join(cells) + " |")
    doc.update(load_avg_start=round(load0, 2), load_avg_end=round(os.getloadavg()[0], 2))
    write_json_atomic(args.out or dev / "gate.json", doc)


if __name__ == "__main__":
    main()
