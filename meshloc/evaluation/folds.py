"""The indoor fold protocol, whatever the queries: split, texture from the other folds, localize.

:func:`run_folds` runs it on one ZInD floor. For each of ``config.folds`` seeded folds of
the panoramas (:func:`fold_split`) it textures the floor's mesh from the panoramas of the
*other* folds (:func:`texture_scene`), then hands a :class:`Fold` to the protocol's own
``localize_fold``, which builds its database on that scene, localizes its queries and
returns one record per query. Two protocols use it: perspective crops
(:mod:`meshloc.evaluation.indoor`) and the panoramas themselves
(:mod:`meshloc.evaluation.panoramas`).

A record has ``name``, ``fold``, ``textured`` (some panorama of another fold lies in its
room), ``gt`` (Pose), ``times`` (seconds per stage) and ``query_result(stage)``; the report
blocks (:func:`stage_table`) are the same for both.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Protocol, Sequence

import numpy as np

from meshloc.datasets.results import QueryResult
from meshloc.evaluation.metrics import evaluate
from meshloc.geometry.pose import Pose
from meshloc.geometry.scene import MeshScene

# An ok answer further than this from the truth is a wrong fix (the gate's failure, worse than no_fix).
WRONG_FIX_M = 1.0
# (metres, degrees): 10 cm / 50 cm / 1 m, each with 5 deg, 10 deg and no rotation bound (180).
THRESHOLDS: tuple[tuple[float, float], ...] = tuple((m, d) for m in (0.1, 0.5, 1.0) for d in (5.0, 10.0, 180.0))
STAGES = ("retrieval", "rerank", "refine")
SUBSETS = ("all", "textured", "untextured")
TEXTURES = ("colorize", "labels")
REPORT_JSON = "report.json"
REPORT_MD = "report.md"
PER_QUERY_CSV = "per_query.csv"


class FoldRecord(Protocol):
    name: str
    fold: int
    textured: bool

    @property
    def gt(self) -> Pose: ...

    @property
    def times(self) -> Mapping[str, float]: ...

    def query_result(self, stage: str) -> QueryResult: ...


@dataclass(eq=False)
class Fold:
    """What a protocol's ``localize_fold`` gets: this fold's panoramas and the mesh textured without them."""

    index: int
    names: list[str]  # the fold's panoramas (the queries come from them)
    scene: MeshScene  # textured from the other folds' panoramas
    textured_rooms: set[str]  # rooms where some panorama of another fold lies


def fold_split(names: Sequence[str], folds: int, seed: int | None) -> list[list[str]]:
    """Balanced folds, each in the given order: a seeded permutation dealt round-robin, or
    (``seed=None``) ``names[k::folds]``."""
    if folds < 1:
        raise ValueError(f"folds must be >= 1, got {folds}")
    perm = np.arange(len(names)) if seed is None else np.random.default_rng(seed).permutation(len(names))
    return [[names[i] for i in sorted(perm[k::folds])] for k in range(folds)]


def texture_scene(scene, panos, images: dict[str, np.ndarray], exclude: set[str], config) -> tuple[Any, str, dict]:
    """(scene, note, stats): textured from the panoramas not in ``exclude`` (``config.texture ==
    "colorize"``, ``config.texel_size_m``, panoramas downsampled to ``config.source_width``), or
    left with its label colours (``"labels"``)."""
    import cv2

    from meshloc.geometry.camera import Camera
    from meshloc.meshes.colorize import colorize

    if config.texture == "labels":
        return scene, "label colours (texture=labels)", {}
    srcs = []
    for p in panos:
        img = images[p.name]
        w = config.source_width
        small = cv2.resize(img, (w, w // 2), interpolation=cv2.INTER_AREA) if img.shape[1] > w else img
        srcs.append((small, Camera.equirectangular(small.shape[1], small.shape[0]), p.pose, p.name))
    tex, stats = colorize(scene, srcs, mode="texture", texel_size_m=config.texel_size_m, exclude=exclude)
    return tex, f"colorize(texture, {config.texel_size_m} m texels, other folds' panoramas)", stats.summary()


def load_floor(tour_dir: str | Path, floor_id: str | None = None, allow_outside_paths: bool = False):
    """(floor, images by panorama name) of a ZInD tour: ``floor_id`` or the floor with most panoramas;
    image paths confined to the tour folder unless ``allow_outside_paths``."""
    from meshloc.datasets.zind import load_zind_tour, main_floor
    from meshloc.util.images import read_rgb

    floor = main_floor(load_zind_tour(tour_dir, floors=[floor_id] if floor_id else None,
                                      allow_outside_paths=allow_outside_paths), floor_id)
    return floor, {p.name: read_rgb(p.image_path) for p in floor.panos}


def run_folds(floor, images: dict[str, np.ndarray], config,
              localize_fold: Callable[[Fold], tuple[list[FoldRecord], dict]],
              log: Callable[[str], None] = lambda s: None) -> tuple[list[FoldRecord], list[dict], set[str]]:
    """Every fold of ``floor``: (records, per-fold info, texture notes).

    ``floor`` has ``panos`` (name, pose, room_id) and ``scene``; ``config`` has ``folds``,
    ``seed``, ``texture``, ``texel_size_m`` and ``source_width``. ``localize_fold(fold)``
    returns the fold's records and a dict of its own facts (database size, timings).
    """
    names = [p.name for p in floor.panos]
    records: list[FoldRecord] = []
    fold_info: list[dict] = []
    notes: set[str] = set()
    folds = fold_split(names, config.folds, config.seed)
    for k, fold in enumerate(folds):
        t0 = time.perf_counter()
        others = [p for p in floor.panos if p.name not in fold]
        scene, note, tstats = texture_scene(floor.scene, floor.panos, images, set(fold), config)
        notes.add(note)
        t1 = time.perf_counter()
        recs, info = localize_fold(Fold(k, list(fold), scene, {p.room_id for p in others}))
        t2 = time.perf_counter()
        records.extend(recs)
        fold_info.append({"fold": k, "panoramas": list(fold), "n_queries": len(recs), "texture_s": round(t1 - t0, 2),
                          **info, "fold_s": round(t2 - t0, 2), "colorize": tstats})
        ok = sum(1 for r in recs if (p := r.query_result("refine").pose) is not None and r.gt.error(p)[0] <= 0.5)
        log(f"fold {k + 1}/{len(folds)}: {len(fold)} panoramas, {len(recs)} queries, "
            + ", ".join(f"{key} {v}" for key, v in info.items()) + f"; refined within 50 cm: {ok}/{len(recs)}")
    return records, fold_info, notes


# ---------------------------------------------------------------------------- report blocks
def error_summary(t_m: Sequence[float], r_deg: Sequence[float]) -> dict:
    """min / max / mean / median of finite translation (cm) and rotation (deg) errors."""
    t = np.asarray([x for x in t_m if math.isfinite(x)]) * 100
    r = np.asarray([x for x in r_deg if math.isfinite(x)])

    def s(a: np.ndarray, nd: int) -> dict:
        if len(a) == 0:
            return {"min": None, "max": None, "mean": None, "median": None}
        return {"min": round(float(a.min()), nd), "max": round(float(a.max()), nd),
                "mean": round(float(a.mean()), nd), "median": round(float(np.median(a)), nd)}

    return {"n": int(len(t)), "t_cm": s(t, 1), "r_deg": s(r, 2)}


def gate_counts(results: Sequence[QueryResult], gt: dict[str, Pose]) -> dict:
    """ok / no_fix counts and the wrong fixes: ok answers further than :data:`WRONG_FIX_M` from the truth."""
    ok = [r for r in results if r.status == "ok" and r.pose is not None]
    wrong = sum(1 for r in ok if r.pose.error(gt[r.name])[0] > WRONG_FIX_M)
    return {"n_ok": len(ok), "n_no_fix": len(results) - len(ok), "wrong_fixes": wrong,
            "wrong_fix_rate": round(wrong / len(results), 4) if results else None}


def stage_block(results: Sequence[QueryResult], gt: dict[str, Pose], seconds: float) -> dict:
    """:meth:`Metrics.to_json` at :data:`THRESHOLDS`, plus error statistics and queries per second."""
    m = evaluate(results, gt, THRESHOLDS)
    block = m.to_json()
    block["errors"] = error_summary([e.t_m for e in m.errors], [e.r_deg for e in m.errors])
    block.update(gate_counts(results, gt))
    block["qps"] = round(len(results) / seconds, 3) if seconds > 0 else None
    return block


def stage_table(records: Sequence[FoldRecord], stage_keys: Mapping[str, Sequence[str]]) -> dict:
    """stage -> subset -> :func:`stage_block` (None for an empty subset); a stage's QPS counts the
    seconds of its ``stage_keys`` (the cumulative pipeline up to it)."""
    out: dict = {}
    for stage, keys in stage_keys.items():
        out[stage] = {}
        for subset in SUBSETS:
            sel = [r for r in records if subset == "all" or (r.textured == (subset == "textured"))]
            if not sel:
                out[stage][subset] = None
                continue
            t = sum(sum(r.times.get(k, 0.0) for k in keys) for r in sel)
            out[stage][subset] = stage_block([r.query_result(stage) for r in sel], {r.name: r.gt for r in sel}, t)
    return out


def fold_report(tour_dir, floor, config_json: dict, records: Sequence[FoldRecord], fold_info: list[dict],
                notes: set[str], t_start: float, **fields: Any) -> dict:
    """The report keys both protocols share, around their own ``fields``."""
    totals: dict[str, float] = {}
    for r in records:
        for k, v in r.times.items():
            totals[k] = totals.get(k, 0.0) + v
    return {
        "tour": str(tour_dir), "floor": floor.floor_id, "config": config_json,
        "texture": "; ".join(sorted(notes)), "n_queries": len(records),
        "n_textured": sum(r.textured for r in records), "n_untextured": sum(not r.textured for r in records),
        "thresholds": [list(t) for t in THRESHOLDS],
        "db_views_mean": float(np.mean([f["db_views"] for f in fold_info])) if fold_info else 0.0,
        **fields,
        "stage_seconds_per_query": {k: round(v / max(len(records), 1), 4) for k, v in totals.items()},
        "folds": fold_info, "wall_s": round(time.perf_counter() - t_start, 1),
    }


def write_fold_report(out: str | Path, report: dict, markdown: str, per_query_csv: str) -> None:
    from meshloc.util.files import write_json_atomic, write_text_atomic

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / REPORT_JSON, report)
    write_text_atomic(out / REPORT_MD, markdown)
    write_text_atomic(out / PER_QUERY_CSV, per_query_csv)
