"""The indoor fold protocol with the tour's real panoramas themselves as queries.

``meshloc indoor eval --queries panoramas`` (:func:`run_panorama_eval`) runs the fold
protocol (:func:`meshloc.evaluation.folds.run_folds`, the same seeded folds and texturing
as the perspective protocol) and, per fold:

1. renders database panoramas (RGB + ray-distance depth) on the room grid
   (:func:`meshloc.indoor.database.grid_points`, ``spacing``) and describes them
   (:mod:`meshloc.panoramic.coarse`);
2. localizes every panorama of the fold: coarse top-K -> face re-rank -> metric pose
   (:class:`~meshloc.panoramic.pose.PanoramicLocalizer`).

The report has the perspective protocol's keys, with its stage names: ``retrieval`` (the
coarse top-1 candidate's position, turned by the yaw the face shifts found for it),
``rerank`` (the fine top-1, likewise) and ``refine`` (the metric pose, or no_fix), per
subset (all / textured / untextured rooms), plus ``recall_at_n``: Recall@N for coarse and
coarse+fine with a tolerance of ``tolerance_m`` (the place-recognition metric).
"""

from __future__ import annotations

import csv
import io
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np

from meshloc.datasets.results import QueryResult
from meshloc.evaluation.folds import (
    STAGES, SUBSETS, THRESHOLDS, Fold, fold_report, load_floor, run_folds, stage_table, write_fold_report,
)
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.indoor.database import camera_height_from_poses, grid_points
from meshloc.localization.refine import RefineConfig
from meshloc.panoramic.coarse import PanoramaDatabase
from meshloc.panoramic.faces import yaw_rotation
from meshloc.panoramic.fine import FaceReranker, FineConfig
from meshloc.panoramic.pose import PanoramicLocalizer, PanoramicResult
from meshloc.panoramic.recall import RECALL_NS, compare, positives_by_distance, recall_json
from meshloc.retrieval.strip import StripSpec, create_panorama_descriptor
from meshloc.util.torch_helpers import torch_threads

STAGE_KEYS = {"retrieval": ("describe", "coarse"), "rerank": ("describe", "coarse", "fine"),
              "refine": ("describe", "coarse", "fine", "pose")}


@dataclass(frozen=True)
class PanoramaEvalConfig:
    width: int = 1024  # database renders and (downsampled) query panoramas
    spacing: float = 1.0  # m between database panoramas on the room grid
    margin: float = 0.3  # m from the walls
    descriptor: str = "gem-xfeat"
    strip: StripSpec = field(default_factory=lambda: StripSpec(width=512, elev_min_deg=-45.0, elev_max_deg=45.0))
    # Defaults from the ZInD sample tour (empty rooms, textures from other panoramas): XFeat finds
    # ~10x SIFT's matches there, ring correlation gives the candidate's yaw to a few degrees
    # (face shifts only to 90), and XFeat's keypoints on 326 px faces have a median
    # reprojection error of ~1.6 px, above the pinhole gate's 1.5 px (poses right to ~5 cm).
    matcher: str = "xfeat"
    fine: FineConfig = field(default_factory=lambda: FineConfig(yaw_mode="correlate"))
    gate: RefineConfig = field(default_factory=lambda: RefineConfig(max_reproj_px=2.0))
    top_k: int = 10
    retrieve: int = 20
    tolerance_m: float = 1.0  # Recall@N: a database panorama this close is a correct place
    # torch threads while the folds run (restored after); None leaves torch's setting. On a
    # busy machine two XFeat threads fighting for cores were ~30x slower than one.
    torch_threads: int | None = 1

    def to_json(self) -> dict:
        d = asdict(self)
        d["strip"], d["fine"]["faces"] = self.strip.to_json(), asdict(self.fine.faces)
        return d


@dataclass(eq=False)
class PanoramaRecord:
    name: str
    fold: int
    room_id: str
    textured: bool
    gt: Pose
    result: PanoramicResult
    database_poses: list[Pose]

    @property
    def times(self) -> dict[str, float]:
        return self.result.times

    def _candidate_pose(self, db_id: int) -> Pose | None:
        """The candidate's position with the query heading the face shifts found for it."""
        c = next((c for c in self.result.fine.candidates if c.db_id == db_id), None) if self.result.fine else None
        if c is None:
            return None
        R = yaw_rotation(c.yaw_offset_deg).T @ self.database_poses[db_id].R  # query <- candidate <- world
        return Pose.from_center(R, self.database_poses[db_id].center)

    def query_result(self, stage: str) -> QueryResult:
        r = self.result
        if stage == "refine":
            return QueryResult(self.name, r.pose.status, r.pose.reason, r.pose.pose, r.pose.n_inliers, r.pose.n_matches,
                               r.pose.db_id, times=dict(r.times))
        ids = r.coarse.ids if stage == "retrieval" else (r.fine.ids if r.fine else np.zeros(0, np.int64))
        pose = self._candidate_pose(int(ids[0])) if len(ids) else None
        if pose is None:
            return QueryResult(self.name, "no_fix", "no candidates")
        return QueryResult(self.name, "ok", pose=pose, init_view_id=int(ids[0]))


def evaluate_folds(floor, images: dict[str, np.ndarray], config, pcfg: PanoramaEvalConfig = PanoramaEvalConfig(),
                   log: Callable[[str], None] = lambda s: None) -> tuple[list[PanoramaRecord], list[dict], set[str]]:
    """Run the folds on a loaded floor (``floor.panos``: name, pose, room_id; ``floor.scene``;
    ``floor.rooms``) with ``images`` by panorama name. ``config`` gives the fold settings
    (folds, seed, texture: an :class:`~meshloc.evaluation.indoor.IndoorEvalConfig`)."""
    import renderers

    by_name = {p.name: p for p in floor.panos}
    height = config.database.height or camera_height_from_poses([p.pose for p in floor.panos])
    xy, _ = grid_points(floor.rooms, pcfg.spacing, pcfg.margin)
    if not len(xy):
        raise ValueError("no grid point fits inside the rooms (check spacing and margin)")
    db_poses = [Pose.from_yaw_pitch([x, y, height], 0.0) for x, y in xy]
    cam = Camera.equirectangular(pcfg.width)
    describer = create_panorama_descriptor(pcfg.descriptor, pcfg.strip)
    matcher = FaceReranker(pcfg.matcher, pcfg.fine).matcher

    def localize_fold(fold: Fold) -> tuple[list[PanoramaRecord], dict]:
        t0 = time.perf_counter()
        with renderers.create(config.database.backend, fold.scene) as r:
            db = PanoramaDatabase.render(r, cam, db_poses, describer, fit=describer.requires_fit)
        reranker = FaceReranker(matcher, pcfg.fine)  # a new database: no cached candidate features
        loc = PanoramicLocalizer(db, describer, reranker, pcfg.gate, pcfg.top_k)
        t1 = time.perf_counter()
        queries = fold.names if config.max_queries_per_fold is None else fold.names[:config.max_queries_per_fold]
        recs = []
        for n in queries:
            img = images[n]
            if img.shape[1] != pcfg.width:
                img = cv2.resize(img, (pcfg.width, pcfg.width // 2), interpolation=cv2.INTER_AREA)
            res = loc.localize(img, cam, retrieve=pcfg.retrieve)
            p = by_name[n]
            recs.append(PanoramaRecord(n, fold.index, p.room_id, p.room_id in fold.textured_rooms, p.pose, res,
                                       db_poses))
        return recs, {"db_views": len(db), "db_build_s": round(t1 - t0, 2),
                      "localize_s": round(time.perf_counter() - t1, 2)}

    with torch_threads(pcfg.torch_threads):
        return run_folds(floor, images, config, localize_fold, log)


def summarize(records: Sequence[PanoramaRecord], pcfg: PanoramaEvalConfig) -> dict:
    out: dict = {"stages": stage_table(records, STAGE_KEYS)}
    pos = positives_by_distance([r.gt.center for r in records], np.array([p.center for p in records[0].database_poses]),
                                pcfg.tolerance_m) if records else []
    rep = compare([r.result.coarse_ranking for r in records], [r.result.fine_ranking for r in records], pos,
                  RECALL_NS, pcfg.tolerance_m, "m")
    out["recall_at_n"] = recall_json(rep)
    refine = [r.query_result("refine") for r in records]
    ok = [r.pose.error(rec.gt) for r, rec in zip(refine, records) if r.pose is not None]
    out["pose_recall_0.5m_5deg"] = round(sum(1 for t, d in ok if t <= 0.5 and d <= 5.0) / max(len(records), 1), 4)
    return out


def run_panorama_eval(tour_dir: str | Path, out: str | Path, config, pcfg: PanoramaEvalConfig = PanoramaEvalConfig(),
                      *, floor_id: str | None = None, log: Callable[[str], None] = print,
                      allow_outside_paths: bool = False) -> dict:
    """``meshloc indoor eval --queries panoramas``: report.json / report.md / per_query.csv in ``out``."""
    t_start = time.perf_counter()
    floor, images = load_floor(tour_dir, floor_id, allow_outside_paths)
    records, fold_info, notes = evaluate_folds(floor, images, config, pcfg, log)
    cfg = config.to_json()
    cfg["queries"] = "panoramas"
    report = fold_report(tour_dir, floor, cfg, records, fold_info, notes, t_start, panorama=pcfg.to_json(),
                         **summarize(records, pcfg), by_ambiguity={}, by_margin={}, funnel={})
    write_fold_report(out, report, markdown(report), per_query_csv(records))
    return report


def markdown(report: dict) -> str:
    ths = [tuple(t) for t in THRESHOLDS]
    lines = [f"# Indoor evaluation with panorama queries: {report['tour']}", "",
             f"{report['n_queries']} real panoramas as queries, {report['config']['folds']} folds, database "
             f"{report['db_views_mean']:.0f} rendered panoramas per fold ({report['panorama']['spacing']} m grid, "
             f"{report['panorama']['width']} px); texture: {report['texture']}.", "",
             "| stage | subset | n | " + " | ".join(f"{m * 100:g} cm" + ("" if d >= 180 else f", {d:g}°")
                                                   for m, d in ths) + " | ok | wrong fixes | median t (cm) | median R (°) |",
             "|---|---|---" + "|---:" * (len(ths) + 4) + "|"]
    for subset in SUBSETS:
        for stage in STAGES:
            b = report["stages"][stage].get(subset)
            if b is None:
                continue
            e = b["errors"]
            med_t = "n/a" if e["t_cm"]["median"] is None else f"{e['t_cm']['median']:.1f}"
            med_r = "n/a" if e["r_deg"]["median"] is None else f"{e['r_deg']['median']:.2f}"
            lines.append(f"| {stage} | {subset} | {b['n_queries']} | "
                         + " | ".join("n/a" if r is None else f"{100 * r:.1f}" for r in b["recall"])
                         + f" | {b.get('n_ok', '')} | **{b.get('wrong_fixes', 'n/a')}** | {med_t} | {med_r} |")
    rn = report["recall_at_n"]
    lines += ["", f"Recall@N (a database panorama within {rn.get('tolerance')} m; {rn.get('n_queries')} queries "
                  f"with one, {rn.get('n_no_positive')} without):", "",
              "| ranking | " + " | ".join(f"R@{n}" for n in RECALL_NS) + " |", "|---" + "|---:" * len(RECALL_NS) + "|"]
    for k in ("coarse", "coarse+fine"):
        lines.append(f"| {k} | " + " | ".join(f"{rn[k][str(n)]:.3f}" for n in RECALL_NS) + " |")
    ref = report["stages"]["refine"]["all"]
    lines += ["", f"Pose recall at (0.5 m, 5°): {report['pose_recall_0.5m_5deg']:.3f}, with "
                  f"{ref.get('wrong_fixes', 'n/a')} wrong fixes (ok answers more than 1 m off) among {ref.get('n_ok', '?')} ok.", ""]
    return "\n".join(lines)


def per_query_csv(records: Sequence[PanoramaRecord]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["name", "fold", "room_id", "textured", "status", "reason", "n_inliers", "coarse_top1", "fine_top1",
                "t_err_m", "r_err_deg"])
    for r in records:
        q = r.query_result("refine")
        err = q.pose.error(r.gt) if q.pose is not None else (None, None)
        fine_top = int(r.result.fine.ids[0]) if r.result.fine is not None and len(r.result.fine.ids) else ""
        w.writerow([r.name, r.fold, r.room_id, r.textured, q.status, q.reason or "", q.n_inliers,
                    int(r.result.coarse.ids[0]) if len(r.result.coarse.ids) else "", fine_top,
                    "" if err[0] is None else f"{err[0]:.4f}", "" if err[1] is None else f"{err[1]:.3f}"])
    return buf.getvalue()
