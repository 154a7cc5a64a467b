"""Retrieval index scale benchmark: build time, per-query latency and recall@10 of IVF-PQ
against exact search, at 1e4, 1e5 and 1e6 descriptors (synthetic, clustered, unit norm), over a
grid of nprobe x rerank (exact re-ranking of rerank * 10 PQ candidates), for 8-bit PQ codes
(``ivfpq``) and 4-bit fast-scan codes (``ivfpq-fs``) of the same size.

    python benchmarks/index.py [--quick] [--sizes 1000000] [--dim 256] [--queries 200] [--threads 1]

Writes benchmarks/results/index.json (atomically) and prints a Markdown table. ``--quick``
skips 1e6. Latency is measured one query at a time (as the localizer searches), p50/p90 over
the queries; ``batch`` is the amortised time per query when all are searched in one call.
The IVF-PQ index is saved and loaded the way a map loads it: the re-rank reads the candidates'
rows from a memory-mapped descriptors .npy (in the page cache: it was just written), not from
a copy in RAM. ``auto``: the kind FeatureIndex.build picks at that size (flat below 50 000).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshloc.util.files import write_json_atomic  # noqa: E402
from meshloc.retrieval import FeatureIndex  # noqa: E402
from meshloc.retrieval.index import FLAT_THRESHOLD  # noqa: E402

K = 10


def unit_rows(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def clustered(n: int, d: int, seed: int, rank: int = 8, chunk: int = 20_000) -> np.ndarray:
    """Unit vectors around n/100 random centres, each cluster spread in its own rank-8 subspace
    (like descriptors of neighbouring views), plus isotropic noise. Made in chunks (1e6 x 256
    float32 is 1 GB already)."""
    rng = np.random.default_rng(seed)
    n_centres = max(100, n // 100)
    centres = unit_rows(rng.standard_normal((n_centres, d)))
    basis = (rng.standard_normal((n_centres, rank, d)) / np.sqrt(d)).astype(np.float32)
    out = np.empty((n, d), np.float32)
    for s in range(0, n, chunk):
        m = min(chunk, n - s)
        lab = rng.integers(0, n_centres, m)
        x = centres[lab] + 0.5 * np.einsum("nr,nrd->nd", rng.standard_normal((m, rank)).astype(np.float32), basis[lab])
        out[s:s + m] = unit_rows(x + 0.02 / np.sqrt(d) * rng.standard_normal((m, d)).astype(np.float32))
    return out


def latency(index: FeatureIndex, q: np.ndarray) -> tuple[float, float, float, np.ndarray]:
    """(p50 ms, p90 ms one query at a time, ms per query in one batch call, batch ids)."""
    index.search(q[:1], K)  # warm-up
    times = []
    for i in range(len(q)):
        t = time.perf_counter()
        index.search(q[i:i + 1], K)
        times.append((time.perf_counter() - t) * 1e3)
    t = time.perf_counter()
    _, ids = index.search(q, K)
    batch = (time.perf_counter() - t) * 1e3 / len(q)
    return float(np.percentile(times, 50)), float(np.percentile(times, 90)), batch, ids


def recall(ids: np.ndarray, exact: np.ndarray) -> float:
    return float(np.mean([len(set(a) & set(b)) / K for a, b in zip(ids, exact)]))


NPROBES = (16, 32, 64, 128, 256)
RERANKS = (0, 4, 8, 16, 32)
# 32-byte codes either way: 8-bit codes of 8-d pieces, or 4-bit fast-scan codes of 4-d pieces
VARIANTS = (("ivfpq", {"fastscan": False}), ("ivfpq-fs", {"fastscan": True}))


def run(n: int, d: int, n_queries: int, seed: int, tmp: Path) -> list[dict]:
    t = time.perf_counter()
    x = clustered(n, d, seed)
    rng = np.random.default_rng(seed + 1)
    q = unit_rows(x[rng.choice(n, n_queries, replace=False)] + 0.05 / np.sqrt(d) * rng.standard_normal((n_queries, d)))
    print(f"n={n:.0e}: data {time.perf_counter() - t:.1f} s, load {os.getloadavg()[0]:.2f}", flush=True)
    rows = []
    auto = "flat" if n < FLAT_THRESHOLD else "ivfpq"

    t = time.perf_counter()
    flat = FeatureIndex.build(x, kind="flat")
    build = time.perf_counter() - t
    p50, p90, batch, exact = latency(flat, q)
    rows.append({"n": n, "kind": "flat", "params": {}, "auto": auto == "flat", "build_s": build,
                 "latency_ms_p50": p50, "latency_ms_p90": p90, "batch_ms_per_query": batch, "recall_at_10": 1.0,
                 "index_bytes_per_vector": 4 * d, "load_avg_1m": os.getloadavg()[0]})
    print(f"  flat  build {build:.2f} s  p50 {p50:.2f} ms", flush=True)
    del flat

    # as a map stores and loads it: the index file holds the codes, the re-rank reads descriptors.npy
    np.save(tmp / "descriptors.npy", x)
    mm = np.load(tmp / "descriptors.npy", mmap_mode="r")
    for variant, opts in VARIANTS:
        t = time.perf_counter()
        FeatureIndex.build(x, kind="ivfpq", rerank=0, seed=seed, **opts).save(tmp / "index.faiss")
        build = time.perf_counter() - t
        index = FeatureIndex.load(tmp / "index.faiss", vectors=mm)
        for nprobe in sorted({min(p, index.info()["nlist"]) for p in NPROBES}):
            for rerank in RERANKS:
                index.nprobe, index.rerank = nprobe, rerank
                p50, p90, batch, ids = latency(index, q)
                info = index.info()
                params = {k: info[k] for k in ("nlist", "m", "nbits", "fastscan", "nprobe", "rerank")}
                rows.append({"n": n, "kind": variant + (f"+rerank{rerank}" if rerank else ""), "params": params,
                             "auto": auto == "ivfpq",
                             "build_s": build, "latency_ms_p50": p50, "latency_ms_p90": p90,
                             "batch_ms_per_query": batch, "recall_at_10": recall(ids, exact),
                             "index_bytes_per_vector": info["m"] * info["nbits"] / 8 + 8,
                             "load_avg_1m": os.getloadavg()[0]})
                print(f"  {rows[-1]['kind']} nprobe {nprobe} build {build:.1f} s p50 {p50:.2f} ms p90 {p90:.2f} ms "
                      f"recall@10 {rows[-1]['recall_at_10']:.3f} load {rows[-1]['load_avg_1m']:.2f}", flush=True)
        del index
    del mm
    return rows


def table(rows: list[dict]) -> str:
    out = [("| N | index | nlist / m / nprobe / rerank | build s | p50 ms/query | p90 ms | batch ms/query | recall@10 "
            "| index bytes/vec |"),
           "|---:|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        p = r["params"]
        cfg = f"{p['nlist']} / {p['m']} / {p['nprobe']} / {p['rerank']}" if p else "-"
        out.append(f"| {r['n']:.0e} | {r['kind']}{' (auto)' if r['auto'] else ''} | {cfg} | {r['build_s']:.2f} "
                   f"| {r['latency_ms_p50']:.3f} | {r['latency_ms_p90']:.3f} | {r['batch_ms_per_query']:.3f} "
                   f"| {r['recall_at_10']:.3f} | {r['index_bytes_per_vector']:.0f} |")
    return "\n".join(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="skip 1e6")
    ap.add_argument("--sizes", type=int, nargs="+", help="database sizes (default 1e4 1e5 1e6)")
    ap.add_argument("--dim", type=int, default=256)
    ap.add_argument("--queries", type=int, default=200)
    ap.add_argument("--queries-1e6", type=int, default=100, help="queries at 1e6 (exact search is slow there)")
    ap.add_argument("--threads", type=int, default=0, help="FAISS OpenMP threads (0 = FAISS default)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "index.json")
    args = ap.parse_args()

    import faiss

    if args.threads:
        faiss.omp_set_num_threads(args.threads)
    sizes = args.sizes or [10_000, 100_000] + ([] if args.quick else [1_000_000])
    load0 = list(os.getloadavg())
    rows = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="meshloc-index-bench-") as tmp:
        for n in sizes:
            rows += run(n, args.dim, args.queries_1e6 if n >= 1_000_000 else args.queries, args.seed, Path(tmp))
    meta = {"dim": args.dim, "k": K, "queries": args.queries, "queries_1e6": args.queries_1e6, "sizes": sizes,
            "faiss": faiss.__version__, "threads": faiss.omp_get_max_threads(), "cpus": os.cpu_count(),
            "load_avg_start": load0, "load_avg_end": list(os.getloadavg()),
            "machine": platform.processor() or platform.machine(),
            "python": platform.python_version(), "total_s": time.perf_counter() - t0,
            "command": "python benchmarks/index.py " + " ".join(sys.argv[1:]),
            "data": "unit vectors, n/100 centres, rank-8 spread per cluster, queries = noisy database vectors",
            "rerank_vectors": "memory-mapped descriptors .npy in the page cache"}
    write_json_atomic(args.out, {"benchmark": "index", "meta": meta, "results": rows})
    print()
    print(table(rows))
    print(f"\nwritten {args.out} ({meta['total_s']:.0f} s, {meta['threads']} threads, "
          f"load {load0[0]:.2f} -> {meta['load_avg_end'][0]:.2f})")


if __name__ == "__main__":
    main()
