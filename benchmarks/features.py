"""Time feature extraction and matching per matcher on this machine.

    .venv/bin/python benchmarks/features.py [--quick] [--threads N] [--matchers sift,xfeat,...]

For each matcher and image size (640x480, and 1000x750 = 1000 px max side) it times
``extract`` (one image) and ``match_features`` (one pair) on a synthetic textured image and its
warp by a known homography, and reports keypoints, matches and the share of matches within
3 px of the true homography (no RANSAC). Writes benchmarks/results/features.json atomically
and prints a Markdown table.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from meshloc import features  # noqa: E402
from meshloc.util.files import write_json_atomic  # noqa: E402

OUT = Path(__file__).resolve().parent / "results" / "features.json"
SIZES = [(640, 480), (1000, 750)]


def texture(w: int, h: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = np.zeros((h, w, 3), np.float32)
    for cell, amp in ((4, 0.5), (16, 0.3), (64, 0.2)):
        noise = rng.random((h // cell + 2, w // cell + 2, 3)).astype(np.float32)
        img += amp * cv2.resize(noise, (w, h), interpolation=cv2.INTER_CUBIC)
    img = (img * 255).clip(0, 255).astype(np.uint8)
    for _ in range(int(40 * w * h / (640 * 480))):
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        x, y = int(rng.integers(0, w)), int(rng.integers(0, h))
        r = int(rng.integers(5, 40) * w / 640)
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), r, colour, -1)
        else:
            cv2.rectangle(img, (x, y), (x + 2 * r, y + int(1.5 * r)), colour, -1)
    return img


def homography(w: int, h: int) -> np.ndarray:
    a, s = np.deg2rad(15.0), 0.85
    c = np.array([w / 2, h / 2])
    A = s * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    H = np.eye(3)
    H[:2, :2], H[:2, 2] = A, c - A @ c
    H[2, :2] = [2e-4 * 640 / w, -1e-4 * 640 / w]
    return H


def warp(img: np.ndarray, H: np.ndarray) -> np.ndarray:
    T = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])  # COLMAP <-> OpenCV pixel centres
    return cv2.warpPerspective(img, np.linalg.inv(T) @ H @ T, (img.shape[1], img.shape[0]))


def timed(fn, repeats: int) -> tuple[float, float, object]:
    """(min ms, median ms, last result). The table shows the minimum: on a shared machine it is
    the run least disturbed by other processes."""
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times) * 1000.0, statistics.median(times) * 1000.0, out


def bench(name: str, w: int, h: int, repeats: int, max_keypoints: int) -> dict:
    img0 = texture(w, h)
    H = homography(w, h)
    img1 = warp(img0, H)
    m = features.create(name, max_size=max(w, h), max_keypoints=max_keypoints)
    t = time.perf_counter()
    f0 = m.extract(img0)  # includes the lazy model load
    first_ms = (time.perf_counter() - t) * 1000.0
    extract_ms, extract_med, f1 = timed(lambda: m.extract(img1), repeats)
    m.match_features(f0, f1)  # warm-up of the matcher (LightGlue load)
    match_ms, match_med, mt = timed(lambda: m.match_features(f0, f1), repeats)
    p = np.c_[mt.kpts0, np.ones(len(mt))] @ H.T
    err = np.linalg.norm(p[:, :2] / p[:, 2:] - mt.kpts1, axis=1)
    return {
        "matcher": name,
        "size": f"{w}x{h}",
        "keypoints": [len(f0), len(f1)],
        "matches": len(mt),
        "within_3px": float(np.mean(err < 3.0)) if len(mt) else 0.0,
        "first_extract_ms": first_ms,
        "extract_ms": extract_ms,
        "match_ms": match_ms,
        "extract_ms_median": extract_med,
        "match_ms_median": match_med,
        "pair_ms": 2 * extract_ms + match_ms,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="3 repeats instead of 7")
    ap.add_argument("--threads", type=int, default=None, help="torch.set_num_threads (default: torch's)")
    ap.add_argument("--max-keypoints", type=int, default=2048)
    ap.add_argument("--matchers", default=None, help="comma-separated names (default: all available)")
    ap.add_argument("--out", type=Path, default=OUT)
    args = ap.parse_args()

    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    names = args.matchers.split(",") if args.matchers else features.available()
    repeats = 3 if args.quick else 7
    rows = []
    for name in names:
        for w, h in SIZES:
            row = bench(name, w, h, repeats, args.max_keypoints)
            rows.append(row)
            msg = f"  {name} {w}x{h}: extract {row['extract_ms']:.0f} ms, match {row['match_ms']:.0f} ms"
            print(msg, file=sys.stderr)

    write_json_atomic(
        args.out,
        {
            "date": datetime.now(timezone.utc).isoformat(timespec="seconds"),
            "machine": {
                "cpu": _cpu_name(),
                "cores": _cores(),
                "load_avg_1min": os.getloadavg()[0],
                "torch_threads": torch.get_num_threads(),
                "python": platform.python_version(),
                "torch": torch.__version__,
                "opencv": cv2.__version__,
            },
            "settings": {"repeats": repeats, "max_keypoints": args.max_keypoints, "max_size": "longest image side"},
            "results": rows,
        },
    )
    print("| matcher | size | kpts | matches | ≤3 px | extract ms (min) | match ms (min) | pair ms | first ms |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['matcher']} | {r['size']} | {r['keypoints'][0]} | {r['matches']} | {r['within_3px']:.2f} | "
            f"{r['extract_ms']:.0f} | {r['match_ms']:.0f} | {r['pair_ms']:.0f} | {r['first_extract_ms']:.0f} |"
        )
    print(f"\nwritten {args.out}", file=sys.stderr)


def _cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 0


if __name__ == "__main__":
    main()
