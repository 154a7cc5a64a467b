"""Retrieval recall on a generated city: does the map's global descriptor find a nearby view?

    python benchmarks/retrieval_recall.py [--queries 100] [--seed 0] [--threads 1] [--overwrite]

A synthetic city (:mod:`meshloc.synth`, seed 0, 2x2 blocks) is mapped along its roads (a
point every 6 m, 8 yaws, 256x192 pinhole views with a 60 deg horizontal field of view,
vlad-xfeat). Two query sets are then described with the map's own descriptor and searched
in its index (top 10):

- ``render``: views of the *map* scene rendered by the map's renderer at viewpoints that are
  not in the map: a random map view moved 1-3 m sideways (in a random direction, with a
  clear line of sight from the map view), its yaw turned by 5-20 deg either way and its
  height set to 1.4-1.9 m over the ground. No appearance gap: this measures the descriptor
  and the sampling alone.
- ``real``: the city's query images (rendered from the detailed query scene with sun,
  shadows, camera effects: the appearance gap) at their ground-truth poses; ``real-street``
  leaves out the hard ones (courtyards, outside the city) that no road view can see.

A query counts as retrieved at k when one of its first k results stands within R metres
(horizontally) of it and looks within 45 deg of its yaw, for R = 10 and 25 m. ``any`` is the
share of queries for which such a view exists at all (the ceiling of recall@k), ``chance``
the recall@5 of a random ranking (what a broken descriptor would get). Writes
benchmarks/results/retrieval_recall.json (atomically) and prints a Markdown table.

The city and the map go to out/bench/{city,map} and are reused when built with the same
parameters (the map through ``build_map(resume=True)``, which checks the config hash).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from dataclasses import dataclass
from math import comb
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from meshloc.util.files import write_json_atomic

WORK = ROOT / "out" / "bench"
RESULTS = ROOT / "benchmarks" / "results" / "retrieval_recall.json"
RADII_M = (10.0, 25.0)
MAX_YAW_DEG = 45.0
KS = (1, 5, 10)


@dataclass(frozen=True)
class QuerySet:
    """Queries with known positions: images, centres (N, 3) and yaws (N,) in the map's frame."""

    name: str
    names: list[str]
    images: list[np.ndarray]
    xyz: np.ndarray
    yaw: np.ndarray


def yaw_diff_deg(a, b) -> np.ndarray:
    """Absolute difference of angles in degrees, wrapped to [0, 180]."""
    return np.abs((np.asarray(a, float) - np.asarray(b, float) + 180.0) % 360.0 - 180.0)


def good_views(q_xyz: np.ndarray, q_yaw: np.ndarray, v_xyz: np.ndarray, v_yaw: np.ndarray,
               radius: float, max_yaw: float = MAX_YAW_DEG) -> np.ndarray:
    """(Q, N) bool: map view j is a correct answer for query i (horizontal distance, yaw)."""
    d = np.linalg.norm(q_xyz[:, None, :2] - v_xyz[None, :, :2], axis=-1)
    return (d <= radius) & (yaw_diff_deg(q_yaw[:, None], v_yaw[None, :]) <= max_yaw)


def recall_at(ranked: np.ndarray, good: np.ndarray, ks=KS) -> dict[int, float]:
    """Share of queries with a correct view among their first k results (ids -1 never count)."""
    hit = np.take_along_axis(good, np.clip(ranked, 0, None), axis=1) & (ranked >= 0)
    return {k: float(hit[:, :k].any(axis=1).mean()) for k in ks}


def chance_recall(good: np.ndarray, k: int) -> float:
    """Expected recall@k of a uniformly random ranking: 1 - C(N-m, k) / C(N, k) per query."""
    n = good.shape[1]
    return float(np.mean([1.0 - comb(n - int(m), k) / comb(n, k) for m in good.sum(axis=1)]))


# ---------------------------------------------------------------------------- inputs
def city_and_map(work: Path, seed: int, size: int, spacing: float, yaws: int, width: int, height: int,
                 hfov: float, overwrite: bool):
    from meshloc.geometry.camera import Camera
    from meshloc.mapping import MapConfig, build_map
    from meshloc.synth import CityParams, generate_city_dataset

    t0 = time.perf_counter()
    city = generate_city_dataset(work / "city", CityParams(seed=seed, size=size), overwrite=overwrite, log=print)
    t_city = time.perf_counter() - t0
    cfg = MapConfig(sampler="road", spacing=spacing, yaws=yaws, camera=Camera.from_fov(width, height, hfov).to_colmap(),
                    descriptor="vlad-xfeat", descriptor_options={"input_size": [width, height]}, seed=seed)
    t0 = time.perf_counter()
    mf = build_map(city.root, work / "map", cfg, resume=True, overwrite=overwrite, log=print)
    return city.root, mf, cfg, {"city_s": t_city, "map_s": time.perf_counter() - t0, "city_reused": city.reused}


def clear_line(renderer, start: np.ndarray, end: np.ndarray, margin: float = 0.4) -> bool:
    """Whether nothing of the scene lies between ``start`` and ``end`` (+ margin), horizontally.

    One ray through the centre of a 3x3 pinhole at ``start`` aimed at ``end``: a query moved
    off the road into a wall, tree trunk or pole would see that surface closer than its offset.
    """
    from meshloc.geometry.camera import Camera
    from meshloc.geometry.pose import Pose

    d = end - start
    dist = float(np.linalg.norm(d[:2]))
    yaw = float(np.degrees(np.arctan2(d[0], d[1])))  # grid azimuth: clockwise from +y
    pitch = float(np.degrees(np.arctan2(d[2], dist)))
    res = renderer.render(Camera.from_fov(3, 3, 10.0), Pose.from_yaw_pitch(start, yaw, pitch))
    depth = float(res.depth[1, 1])
    return not (res.mask[1, 1] and np.isfinite(depth) and depth <= dist + margin)


def perturbed_queries(mf, renderer, n: int, rng: np.random.Generator, offset=(1.0, 3.0), dyaw=(5.0, 20.0),
                      height=(1.4, 1.9), min_coverage: float = 0.05) -> tuple[QuerySet, dict]:
    """Renders of the map scene at ``n`` unmapped viewpoints near random map views."""
    from meshloc.geometry.pose import Pose

    cam = mf.camera
    map_height = float(mf.manifest["sampler"]["height"])
    v = mf.views
    xyz, yaw, pitch = mf.xyz, v["yaw"].to_numpy(float), v["pitch"].to_numpy(float)
    names, images, q_xyz, q_yaw, src = [], [], [], [], []
    rejected = {"blocked": 0, "empty": 0}
    while len(images) < n:
        if sum(rejected.values()) > 20 * n:
            raise RuntimeError(f"could place only {len(images)} of {n} queries ({rejected})")
        i = int(rng.integers(len(v)))
        r, az = rng.uniform(*offset), rng.uniform(0.0, 2 * np.pi)
        c = xyz[i] + np.array([r * np.sin(az), r * np.cos(az), rng.uniform(*height) - map_height])
        y = (yaw[i] + rng.choice([-1.0, 1.0]) * rng.uniform(*dyaw)) % 360.0
        if not clear_line(renderer, xyz[i], c):
            rejected["blocked"] += 1
            continue
        out = renderer.render(cam, Pose.from_yaw_pitch(c, y, pitch[i]))
        if out.mask.mean() < min_coverage:  # looking at the sky only: nothing to retrieve by
            rejected["empty"] += 1
            continue
        names.append(f"render{len(images):03d}")
        images.append(out.rgb)
        q_xyz.append(c)
        q_yaw.append(y)
        src.append(i)
    qs = QuerySet("render", names, images, np.array(q_xyz), np.array(q_yaw))
    return qs, {"rejected": rejected, "source_view": src}


def real_queries(dataset_dir: Path, frame) -> tuple[QuerySet, set[str]]:
    """The synth city's query images at their GT poses, and the names of the hard ones."""
    from meshloc.datasets import Dataset
    from meshloc.util.images import read_rgb

    ds = Dataset.load(dataset_dir)
    if ds.frame.crs != frame.crs or not np.allclose(ds.frame.origin, frame.origin):
        raise RuntimeError(f"{dataset_dir}: the dataset's frame differs from the map's")
    names = [q.name for q in ds.queries if q.name in ds.gt]
    images = [read_rgb(ds.query(nm).image_path) for nm in names]
    xyz = np.array([ds.gt[nm].center for nm in names])
    yaw = np.array([ds.gt[nm].yaw_pitch_roll[0] for nm in names])
    hard_file = dataset_dir / "meta" / "hard_queries.txt"
    hard = set()
    if hard_file.is_file():
        hard = {ln.split()[0] for ln in hard_file.read_text().splitlines() if ln.strip() and not ln.startswith("#")}
    return QuerySet("real", names, images, xyz, yaw % 360.0), hard


# ---------------------------------------------------------------------------- measurement
def evaluate(qs: QuerySet, ranked: np.ndarray, v_xyz: np.ndarray, v_yaw: np.ndarray, select=None) -> dict:
    sel = np.ones(len(qs.names), bool) if select is None else np.asarray(select, bool)
    row: dict = {"queries": int(sel.sum())}
    for radius in RADII_M:
        good = good_views(qs.xyz[sel], qs.yaw[sel], v_xyz, v_yaw, radius)
        key = f"{radius:g}m"
        row[key] = {"recall": {str(k): v for k, v in recall_at(ranked[sel], good).items()},
                    "any": float(good.any(axis=1).mean()), "chance_at_5": chance_recall(good, 5)}
    return row


def per_query(qs: QuerySet, ranked: np.ndarray, scores: np.ndarray, v_xyz: np.ndarray, v_yaw: np.ndarray) -> list[dict]:
    rows = []
    for i, nm in enumerate(qs.names):
        d = np.linalg.norm(v_xyz[ranked[i], :2] - qs.xyz[i, :2], axis=1)
        dy = yaw_diff_deg(v_yaw[ranked[i]], qs.yaw[i])
        ok = (d <= RADII_M[0]) & (dy <= MAX_YAW_DEG)
        rows.append({"name": nm, "x": float(qs.xyz[i, 0]), "y": float(qs.xyz[i, 1]), "yaw": float(qs.yaw[i]),
                     "top10": ranked[i].tolist(), "scores": [round(float(s), 5) for s in scores[i]],
                     "dist_m": [round(float(x), 2) for x in d], "dyaw_deg": [round(float(x), 1) for x in dy],
                     "first_rank_within_10m": int(np.argmax(ok)) + 1 if ok.any() else None})
    return rows


def table(rows: dict[str, dict]) -> str:
    head = ["queries", "n"]
    for r in RADII_M:
        head += [f"R@{k} {r:g} m" for k in KS] + [f"any {r:g} m", f"chance@5 {r:g} m"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name, row in rows.items():
        cells = [name, str(row["queries"])]
        for r in RADII_M:
            m = row[f"{r:g}m"]
            cells += [f"{m['recall'][str(k)]:.2f}" for k in KS] + [f"{m['any']:.2f}", f"{m['chance_at_5']:.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--queries", type=int, default=100, help="perturbed render queries")
    ap.add_argument("--seed", type=int, default=0, help="city, map and query seed")
    ap.add_argument("--size", type=int, default=2, help="city blocks per side")
    ap.add_argument("--spacing", type=float, default=6.0, help="m between map points along the roads")
    ap.add_argument("--yaws", type=int, default=8)
    ap.add_argument("--width", type=int, default=256, help="map view width (height = 3/4 of it)")
    ap.add_argument("--hfov", type=float, default=60.0)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1 is fastest on a shared 2-core machine)")
    ap.add_argument("--work", type=Path, default=WORK)
    ap.add_argument("--overwrite", action="store_true", help="rebuild city and map made with other settings")
    ap.add_argument("--out", type=Path, default=RESULTS)
    args = ap.parse_args()

    import torch

    import renderers

    torch.set_num_threads(args.threads)
    load_start = os.getloadavg()
    width, height = args.width, args.width * 3 // 4
    ds_dir, mf, cfg, build_times = city_and_map(args.work, args.seed, args.size, args.spacing, args.yaws, width,
                                                height, args.hfov, args.overwrite)
    print(mf.summary())
    desc, index = mf.descriptor(), mf.index()
    v_xyz, v_yaw = mf.xyz, mf.views["yaw"].to_numpy(float)
    k = min(max(KS), mf.n_views)

    renderer = renderers.create(mf.manifest["renderer"], mf.load_scene())
    try:
        t0 = time.perf_counter()
        rq, rq_info = perturbed_queries(mf, renderer, args.queries, np.random.default_rng([args.seed, 1]))
        t_render = time.perf_counter() - t0
    finally:
        renderer.close()
    real, hard = real_queries(ds_dir, mf.frame)

    results, details, timing = {}, {}, {"render_queries_s": t_render}
    for qs in (rq, real):
        t0 = time.perf_counter()
        q = desc.describe(qs.images)
        t_desc = time.perf_counter() - t0
        t0 = time.perf_counter()
        scores, ranked = index.search(q, k)
        timing[qs.name] = {"describe_ms_per_query": 1e3 * t_desc / len(qs.images),
                           "search_ms_per_query": 1e3 * (time.perf_counter() - t0) / len(qs.images)}
        results[qs.name] = evaluate(qs, ranked, v_xyz, v_yaw)
        details[qs.name] = per_query(qs, ranked, scores, v_xyz, v_yaw)
        if qs.name == "real":
            results["real-street"] = evaluate(qs, ranked, v_xyz, v_yaw, [nm not in hard for nm in qs.names])

    md = table(results)
    out = {
        "machine": {"python": platform.python_version(), "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
                    "load_avg_start": list(load_start), "load_avg_end": list(os.getloadavg())},
        "args": {k_: (str(v) if isinstance(v, Path) else v) for k_, v in vars(args).items()},
        "map": {"folder": str(mf.root), "n_views": mf.n_views, "camera": mf.manifest["camera"],
                "descriptor": mf.manifest["descriptor"]["name"], "dim": mf.manifest["descriptor"]["dim"],
                "sampler": mf.manifest["sampler"], "config_hash": mf.manifest["config_hash"]},
        "criteria": {"radii_m": list(RADII_M), "max_yaw_deg": MAX_YAW_DEG, "distance": "horizontal", "ks": list(KS)},
        "render_queries": {"offset_m": [1.0, 3.0], "dyaw_deg": [5.0, 20.0], "height_m": [1.4, 1.9], **rq_info},
        "results": results, "timing": {**build_times, **timing}, "table": md, "per_query": details,
    }
    write_json_atomic(args.out, out)
    print(f"\nmap: {mf.n_views} views ({cfg.spacing:g} m, {cfg.yaws} yaws, {width}x{height}, {args.hfov:g} deg hfov, "
          f"vlad-xfeat dim {mf.manifest['descriptor']['dim']}); hit = a top-k view within R m horizontally and "
          f"{MAX_YAW_DEG:g} deg yaw\n")
    print(md)
    print(f"\nwrote {args.out}")


if __name__ == "__main__":
    main()
