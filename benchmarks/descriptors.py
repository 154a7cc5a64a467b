"""Global-descriptor speed on CPU: ms per image for each registered descriptor at 640x480
input (and each learned model's default input size), one image per call and in batches.

    python benchmarks/descriptors.py [--threads 1] [--images 16] [--only vlad-xfeat,gem-xfeat]

Learned models run with randomly initialised weights of the real architecture (written to a
temporary checkpoint and loaded through the normal loader): speed does not depend on the
values. Writes benchmarks/results/descriptors.json (atomically) and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshloc.synth.primitives import noise_texture  # noqa: E402
from meshloc.util.files import write_json_atomic  # noqa: E402
from meshloc.retrieval import DESCRIPTORS, available, create_descriptor  # noqa: E402

# name -> list of (options, input sizes)
CASES = {
    "vlad-xfeat": [{}],
    "gem-xfeat": [{}],
    "cosplace": [{"backbone": "resnet50", "fc_output_dim": 2048}, {"backbone": "resnet18", "fc_output_dim": 512}],
    "eigenplaces": [{"backbone": "resnet50", "fc_output_dim": 2048}],
    "netvlad": [{"whiten_dim": 4096}],
    "megaloc": [{}],
}
SIZES = {"megaloc": [(448, 336), (644, 476)]}  # sides must be multiples of 14


def timed(fn, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0 = torch default)")
    ap.add_argument("--images", type=int, default=8, help="images per batch measurement")
    ap.add_argument("--only", default="", help="comma-separated descriptor names (merged into an existing JSON)")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "descriptors.json")
    args = ap.parse_args()

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    names = [n for n in (args.only.split(",") if args.only else CASES) if n]
    load_start = os.getloadavg()
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in names:
            for opts in CASES[name]:
                for size in SIZES.get(name, [(640, 480)]):
                    if name in ("vlad-xfeat", "gem-xfeat") and name not in available():
                        continue
                    images = [noise_texture(rng, (size[1], size[0])) for _ in range(args.images)]
                    if issubclass(DESCRIPTORS[name], (DESCRIPTORS["vlad-xfeat"], DESCRIPTORS["gem-xfeat"])):
                        d = create_descriptor(name, input_size=size, **opts)
                    else:
                        ckpt = Path(tmp) / f"{name}.pth"
                        torch.save(DESCRIPTORS[name].network(**opts).state_dict(), ckpt)
                        d = create_descriptor(name, checkpoint=ckpt, input_size=size, **opts)
                    fit_s = None
                    if d.requires_fit:
                        t = time.perf_counter()
                        d.fit(images * 4)  # 4 x images renders: enough for 64 words and a PCA
                        fit_s = time.perf_counter() - t
                    d.describe(images[:1])  # warm-up (lazy model, allocator)
                    single = timed(lambda d=d: d.describe(images[:1]), 3) * 1e3
                    batch = timed(lambda d=d: d.describe(images), 2) * 1e3 / len(images)
                    rows.append({"name": name, "options": opts, "input_size": list(size), "dim": d.dim,
                                 "ms_per_image_single": single, "ms_per_image_batch": batch,
                                 "batch_size": d.batch_size, "fit_s": fit_s, "fit_images": 4 * len(images)
                                 if fit_s is not None else None})
                    print(f"{name} {opts} {size}: {single:.0f} ms single, {batch:.0f} ms/img batched", flush=True)
                    del d
    meta = {"threads": torch.get_num_threads(), "cpus": os.cpu_count(), "load_avg_start": load_start,
            "load_avg_end": os.getloadavg(), "torch": torch.__version__, "device": "cpu"}
    if args.only and args.out.exists():  # --only refreshes those rows and keeps the others
        old = json.loads(args.out.read_text()).get("results", [])
        rows = [r for r in old if r["name"] not in names] + rows
    write_json_atomic(args.out, {"benchmark": "descriptors", "meta": meta, "results": rows})
    print("\n| descriptor | options | input | dim | ms/image (1 per call) | ms/image (batched) |")
    print("|---|---|---|---:|---:|---:|")
    for r in rows:
        o = ", ".join(f"{k}={v}" for k, v in r["options"].items()) or "-"
        print(f"| {r['name']} | {o} | {r['input_size'][0]}x{r['input_size'][1]} | {r['dim']} | "
              f"{r['ms_per_image_single']:.0f} | {r['ms_per_image_batch']:.0f} |")
    print(f"\nwritten {args.out} ({meta['threads']} torch threads, load {meta['load_avg_start'][0]:.1f} -> {meta['load_avg_end'][0]:.1f})")


if __name__ == "__main__":
    main()
