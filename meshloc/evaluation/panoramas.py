"""The indoor fold protocol with the tour's real panoramas themselves as queries.

``meshloc indoor eval --queries panoramas`` (:func:`run_panorama_eval`) runs the fold
protocol (:func:`meshloc.evaluation.folds.run_folds`, the same seeded folds and texturing
as the perspective protocol) and, per fold:

1. renders database panoramas (RGB + ray-distance depth) on the room grid
   (:func:`meshloc.indoor.database.grid_points`, ``spacing``) and describes them
   (:mod:`meshloc.panoramic.coarse`);
2. localizes every panorama of the fold: coarse top-K -> face re-rank -> metric pose
   (:class:`~meshloc.panoramic.pose.PanoramicLocalizer`) -> the render-and-compare check of
   every pose the inlier gate accepts (:mod:`meshloc.panoramic.verify`, ``check``), so that an
   ok rests on more than the PnP inliers.

The report has the perspective protocol's keys, with its stage names: ``retrieval`` (the
coarse top-1 candidate's position, turned by the yaw the face shifts found for it),
``rerank`` (the fine top-1, likewise) and ``refine`` (the metric pose, or no_fix), per
subset (all / textured / untextured rooms), plus ``recall_at_n``: Recall@N for coarse and
coarse+fine with a tolerance of ``tolerance_m`` (the place-recognition metric), and next to the
pose recall the ``wrong_fixes``: ok answers more than 1 m from the truth.

Each query's record is journaled as soon as it is known and ``resume=True`` continues an
interrupted run (:func:`meshloc.evaluation.folds.fold_journal`).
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

from meshloc.datasets.results import QueryResult, result_from_json, result_to_json
from meshloc.evaluation.folds import (
    STAGES, SUBSETS, THRESHOLDS, WRONG_FIX_M, Fold, FoldJournal, fold_journal, fold_report, load_floor, pose_from_json, pose_to_json, run_folds,
    run_key, stage_table, write_fold_report,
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
from meshloc.panoramic.verify import VERIFY_FAILED, RenderCheckConfig, RenderChecker
from meshloc.retrieval.strip import StripSpec, create_panorama_descriptor
from meshloc.util.torch_helpers import torch_threads

STAGE_KEYS = {"retrieval": ("describe", "coarse"), "rerank": ("describe", "coarse", "fine"),
              "refine": ("describe", "coarse", "fine", "pose", "verify")}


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
    # every pose the gate accepts is verified by render-and-compare (None: not verified)
    check: RenderCheckConfig | None = field(default_factory=RenderCheckConfig)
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
    """One panorama query's outcome as the report needs it, and as the journal stores it (:meth:`to_json`)."""

    name: str
    fold: int
    room_id: str
    textured: bool
    gt: Pose
    stages: dict[str, QueryResult]  # retrieval / rerank / refine
    coarse_ranking: list[int]  # database ids, best first
    fine_ranking: list[int]  # the re-ranked candidates, then the rest of the coarse list
    fine_top1: int | None  # None: no candidate was re-ranked
    times: dict[str, float] = field(default_factory=dict)
    check: dict | None = None  # RenderCheck.to_json() of a pose the gate accepted

    @classmethod
    def from_result(cls, name: str, fold: int, room_id: str, textured: bool, gt: Pose, result: PanoramicResult,
                    database_poses: Sequence[Pose]) -> "PanoramaRecord":
        def candidate(stage: str) -> QueryResult:
            ids = result.coarse.ids if stage == "retrieval" else (
                result.fine.ids if result.fine else np.zeros(0, np.int64))
            pose = _candidate_pose(result, database_poses, int(ids[0])) if len(ids) else None
            if pose is None:
                return QueryResult(name, "no_fix", "no candidates")
            return QueryResult(name, "ok", pose=pose, init_view_id=int(ids[0]))

        r = result
        refine = QueryResult(name, r.pose.status, r.pose.reason, r.pose.pose, r.pose.n_inliers, r.pose.n_matches,
                             r.pose.db_id, times=dict(r.times))
        fine_top = int(r.fine.ids[0]) if r.fine is not None and len(r.fine.ids) else None
        return cls(name, fold, room_id, textured, gt,
                   {"retrieval": candidate("retrieval"), "rerank": candidate("rerank"), "refine": refine},
                   [int(i) for i in r.coarse_ranking], [int(i) for i in r.fine_ranking], fine_top,
                   {k: float(v) for k, v in r.times.items()},
                   None if r.pose.check is None else r.pose.check.to_json())

    def query_result(self, stage: str) -> QueryResult:
        return self.stages[stage]

    def to_json(self) -> dict:
        d = {k: getattr(self, k) for k in ("name", "fold", "room_id", "textured", "coarse_ranking", "fine_ranking",
                                           "fine_top1", "times", "check")}
        return d | {"gt": pose_to_json(self.gt), "stages": {s: result_to_json(r) for s, r in self.stages.items()}}

    @classmethod
    def from_json(cls, d: dict) -> "PanoramaRecord":
        return cls(**(d | {"gt": pose_from_json(d["gt"]),
                           "stages": {s: result_from_json(r) for s, r in d["stages"].items()}}))


def _candidate_pose(result: PanoramicResult, database_poses: Sequence[Pose], db_id: int) -> Pose | None:
    """The candidate's position with the query heading the face shifts found for it."""
    c = next((c for c in result.fine.candidates if c.db_id == db_id), None) if result.fine else None
    if c is None:
        return None
    R = yaw_rotation(c.yaw_offset_deg).T @ database_poses[db_id].R  # query <- candidate <- world
    return Pose.from_center(R, database_poses[db_id].center)


def database_poses(floor, config, pcfg: PanoramaEvalConfig) -> list[Pose]:
    """The rendered database panoramas: the room grid (``spacing``, ``margin``) at the camera height, yaw 0."""
    height = config.database.height or camera_height_from_poses([p.pose for p in floor.panos])
    xy, _ = grid_points(floor.rooms, pcfg.spacing, pcfg.margin)
    if not len(xy):
        raise ValueError("no grid point fits inside the rooms (check spacing and margin)")
    return [Pose.from_yaw_pitch([x, y, height], 0.0) for x, y in xy]


class PanoramaProtocol:
    """The panorama-query protocol's parts for :func:`~meshloc.evaluation.folds.run_folds`."""

    def __init__(self, floor, images: dict[str, np.ndarray], config, pcfg: PanoramaEvalConfig) -> None:
        self.images, self.config, self.pcfg = images, config, pcfg
        self.by_name = {p.name: p for p in floor.panos}
        self.db_poses = database_poses(floor, config, pcfg)
        self.camera = Camera.equirectangular(pcfg.width)
        self.describer = create_panorama_descriptor(pcfg.descriptor, pcfg.strip)
        self.matcher = FaceReranker(pcfg.matcher, pcfg.fine).matcher  # loaded once, shared by the folds

    def queries(self, fold: int, names: list[str]) -> list:
        cap = self.config.max_queries_per_fold
        return [self.by_name[n] for n in (names if cap is None else names[:cap])]

    def prepare(self, fold: Fold) -> "PanoramaFold":
        return PanoramaFold(self, fold)

    def failed(self, pano, fold: Fold, reason: str) -> PanoramaRecord:
        return PanoramaRecord(pano.name, fold.index, pano.room_id, pano.room_id in fold.textured_rooms, pano.pose,
                              {s: QueryResult(pano.name, "no_fix", reason=reason) for s in STAGES}, [], [], None)

    @staticmethod
    def record_from_json(d: dict) -> PanoramaRecord:
        return PanoramaRecord.from_json(d)


class PanoramaFold:
    """One fold's rendered database panoramas (on the fold's textured scene) and its localizer."""

    def __init__(self, protocol: PanoramaProtocol, fold: Fold) -> None:
        import renderers

        t0 = time.perf_counter()
        self.protocol, self.fold = protocol, fold
        self.renderer = renderers.create(protocol.config.database.backend, fold.scene)
        d = protocol.describer
        db = PanoramaDatabase.render(self.renderer, protocol.camera, protocol.db_poses, d, fit=d.requires_fit)
        pcfg = protocol.pcfg
        reranker = FaceReranker(protocol.matcher, pcfg.fine)  # a new database: no cached candidate features
        checker = None if pcfg.check is None else RenderChecker(self.renderer, fold.scene.normals, pcfg.check)
        self.loc = PanoramicLocalizer(db, d, reranker, pcfg.gate, pcfg.top_k, checker=checker)
        self.info = {"db_views": len(db), "db_build_s": round(time.perf_counter() - t0, 2)}

    def localize(self, pano) -> PanoramaRecord:
        pr, cam = self.protocol, self.protocol.camera
        img = pr.images[pano.name]
        if img.shape[1] != cam.width:
            img = cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)
        res = self.loc.localize(img, cam, retrieve=pr.pcfg.retrieve)
        return PanoramaRecord.from_result(pano.name, self.fold.index, pano.room_id,
                                          pano.room_id in self.fold.textured_rooms, pano.pose, res, pr.db_poses)

    def close(self) -> None:
        self.renderer.close()


def evaluate_folds(floor, images: dict[str, np.ndarray], config, pcfg: PanoramaEvalConfig = PanoramaEvalConfig(),
                   log: Callable[[str], None] = lambda s: None,
                   journal: FoldJournal | None = None) -> tuple[list[PanoramaRecord], list[dict], set[str]]:
    """Run the folds on a loaded floor (``floor.panos``: name, pose, room_id; ``floor.scene``;
    ``floor.rooms``) with ``images`` by panorama name. ``config`` gives the fold settings
    (folds, seed, texture: an :class:`~meshloc.evaluation.indoor.IndoorEvalConfig`); ``journal``:
    a :class:`~meshloc.evaluation.folds.FoldJournal`."""
    with torch_threads(pcfg.torch_threads):
        return run_folds(floor, images, config, PanoramaProtocol(floor, images, config, pcfg), log, journal)


def summarize(records: Sequence[PanoramaRecord], pcfg: PanoramaEvalConfig, db_positions: np.ndarray) -> dict:
    """The stage x subset blocks, Recall@N against the database panoramas at ``db_positions``,
    the pose recall and, next to it, the wrong fixes."""
    out: dict = {"stages": stage_table(records, STAGE_KEYS)}
    pos = positives_by_distance([r.gt.center for r in records], np.asarray(db_positions), pcfg.tolerance_m) \
        if records else []
    rep = compare([np.asarray(r.coarse_ranking, np.int64) for r in records],
                  [np.asarray(r.fine_ranking, np.int64) for r in records], pos, RECALL_NS, pcfg.tolerance_m, "m")
    out["recall_at_n"] = recall_json(rep)
    refine = [r.query_result("refine") for r in records]
    ok = [r.pose.error(rec.gt) for r, rec in zip(refine, records) if r.pose is not None]
    out["pose_recall_0.5m_5deg"] = round(sum(1 for t, d in ok if t <= 0.5 and d <= 5.0) / max(len(records), 1), 4)
    out["wrong_fixes"] = sum(1 for t, _ in ok if t > WRONG_FIX_M)
    out["n_ok"] = len(ok)
    out["rejected_by_check"] = sum(1 for r in refine if (r.reason or "").startswith(VERIFY_FAILED))
    return out


def run_panorama_eval(tour_dir: str | Path, out: str | Path, config, pcfg: PanoramaEvalConfig = PanoramaEvalConfig(),
                      *, floor_id: str | None = None, log: Callable[[str], None] = print,
                      allow_outside_paths: bool = False, resume: bool = False) -> dict:
    """``meshloc indoor eval --queries panoramas``: report.json / report.md / per_query.csv in ``out``
    (``resume``: continue an interrupted run of the same settings)."""
    t_start = time.perf_counter()
    floor, images = load_floor(tour_dir, floor_id, allow_outside_paths)
    cfg = config.to_json()
    cfg["queries"] = "panoramas"
    key = run_key(tour_dir, floor.floor_id, [p.name for p in floor.panos], {"queries": "panoramas", "config": cfg,
                                                                           "panorama": pcfg.to_json()})
    with fold_journal(out, key, resume) as journal:
        records, fold_info, notes = evaluate_folds(floor, images, config, pcfg, log, journal)
        positions = np.array([p.center for p in database_poses(floor, config, pcfg)])
        report = fold_report(tour_dir, floor, cfg, records, fold_info, notes, t_start, panorama=pcfg.to_json(),
                             **summarize(records, pcfg, positions), by_ambiguity={}, by_margin={}, funnel={})
        write_fold_report(out, report, markdown(report), per_query_csv(records))
        journal.close(remove=True)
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
    refused = report.get("rejected_by_check", "n/a")
    lines += ["", f"Pose recall at (0.5 m, 5°): {report['pose_recall_0.5m_5deg']:.3f}, with "
                  f"**{report.get('wrong_fixes', ref.get('wrong_fixes', 'n/a'))} wrong fixes** (ok answers more than "
                  f"1 m off) among {ref.get('n_ok', '?')} ok; poses the inlier gate accepted that the "
                  f"render-and-compare check refused: {refused}.", ""]
    return "\n".join(lines)


def per_query_csv(records: Sequence[PanoramaRecord]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["name", "fold", "room_id", "textured", "status", "reason", "n_inliers", "coarse_top1", "fine_top1",
                "t_err_m", "r_err_deg", "check_score", "check_shift_deg", "check_far_score"])
    for r in records:
        q = r.query_result("refine")
        err = q.pose.error(r.gt) if q.pose is not None else (None, None)
        c = r.check or {}
        w.writerow([r.name, r.fold, r.room_id, r.textured, q.status, q.reason or "", q.n_inliers,
                    r.coarse_ranking[0] if r.coarse_ranking else "", "" if r.fine_top1 is None else r.fine_top1,
                    "" if err[0] is None else f"{err[0]:.4f}", "" if err[1] is None else f"{err[1]:.3f}",
                    *(c.get(k, "") for k in ("score", "best_shift_deg", "far_score"))])
    return buf.getvalue()
