"""The `make demo` table, recorded: runs scripts/demo.py and writes benchmarks/results/demo.json.

    python benchmarks/demo.py              # OUT = out/bench_demo (reused city and map when present)

The JSON holds the demo's table (every row's metrics and funnel sentence, as table.json),
the stage times and the load average at start and end, so that the README's demo figures
come from a committed file.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))

from meshloc.util.files import write_json_atomic  # noqa: E402

OUT = ROOT / "benchmarks" / "results" / "demo.json"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "bench_demo")
    args = ap.parse_args(argv)
    import demo

    load0 = list(os.getloadavg())
    t0 = time.perf_counter()
    rc = demo.main(["--out", str(args.out), "--no-screenshot"])
    if rc:
        return rc
    table = json.loads((args.out / "table.json").read_text())
    times = json.loads((args.out / "demo_times.json").read_text())
    write_json_atomic(OUT, {
        "command": "python benchmarks/demo.py (scripts/demo.py, what `make demo` runs)",
        "environment": {"machine": platform.machine(), "cpus": os.cpu_count(), "python": platform.python_version()},
        "load_avg_start": load0, "load_avg_end": list(os.getloadavg()), "wall_s": round(time.perf_counter() - t0, 1),
        "times_s": times, "thresholds": table["thresholds"], "columns": table["columns"],
        "rows": [{k: r[k] for k in ("init", "matcher", "metrics", "best_in_init", "best_overall")} for r in table["rows"]],
        "funnel_text": table["funnel_text"], "queries": table["queries"],
    })
    print(f"wrote {OUT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
