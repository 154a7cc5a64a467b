"""The README's indoor crop figures: `meshloc indoor eval` on the ZInD sample tour for each seed,
one after another, with the load average at start and end written next to each report.

    .venv/bin/python benchmarks/indoor_eval.py            # seeds 0, 2, 3 -> benchmarks/results/indoor_eval*/
    .venv/bin/python benchmarks/indoor_eval.py --seeds 0  # one seed
    .venv/bin/python benchmarks/indoor_eval.py --preset indoor-320 --results benchmarks/results/indoor_eval_320
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from meshloc.util.files import write_json_atomic

ROOT = Path(__file__).resolve().parents[1]
TOUR = ROOT.parent / "shared" / "data" / "zind" / "sample_tour" / "000"
RESULTS = ROOT / "benchmarks" / "results"


def out_dir(seed: int, results: Path = RESULTS) -> Path:
    return results / ("indoor_eval" if seed == 0 else f"indoor_eval_seed{seed}")


def with_load(report_json: Path, load_start: float, load_end: float) -> dict:
    """The report with this run's load average at start and end added (rewritten whole, then renamed)."""
    report = json.loads(report_json.read_text())
    report.update(load_avg_start=round(load_start, 2), load_avg_end=round(load_end, 2))
    write_json_atomic(report_json, report)
    return report


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 2, 3])
    ap.add_argument("--preset", default="indoor", help="meshloc indoor eval --preset (meshloc.evaluation.indoor.PRESETS)")
    ap.add_argument("--results", type=Path, default=RESULTS, help="folder of the indoor_eval*/ outputs")
    args = ap.parse_args()
    if not TOUR.is_dir():
        sys.exit(f"{TOUR}: the ZInD sample tour is not here (../shared/data)")
    rows = []
    for seed in args.seeds:
        out = out_dir(seed, args.results)
        load0, t0 = os.getloadavg()[0], time.perf_counter()
        cmd = [str(Path(sys.executable).with_name("meshloc")), "indoor", "eval", "--zind", str(TOUR), "--folds", "4", "--crops", "4",
               "--fov", "90", "--seed", str(seed), "--preset", args.preset, "--out", str(out)]
        subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, env={**os.environ, "PYOPENGL_PLATFORM": "egl"})
        run = {"command": " ".join(["meshloc", *cmd[1:]]), "seed": seed, "wall_s": round(time.perf_counter() - t0, 1),
               "load_avg_start": round(load0, 2), "load_avg_end": round(os.getloadavg()[0], 2)}
        (out / "run.json").write_text(json.dumps(run, indent=2) + "\n")
        report = with_load(out / "report.json", load0, os.getloadavg()[0])
        refine = report["stages"]["refine"]
        rows.append((seed, refine, run))
    print("| seed | subset | n | 10 cm, 5° | 50 cm, 10° | 1 m | ok | wrong | wall s (load) |")
    print("|---|---|---:|---:|---:|---:|---:|---:|---|")
    for seed, refine, run in rows:
        for subset in ("all", "textured", "untextured"):
            b = refine[subset]
            if b is None:
                continue
            print(f"| {seed} | {subset} | {b['n_queries']} | {b['recall'][0]:.3f} | {b['recall'][4]:.3f} | "
                  f"{b['recall'][8]:.3f} | {b['n_ok']} | {b['wrong_fixes']} | {run['wall_s']} "
                  f"({run['load_avg_start']} -> {run['load_avg_end']}) |")


if __name__ == "__main__":
    main()
