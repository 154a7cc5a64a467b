"""Metric pose of a panorama (or rig) query from its best candidate, and the whole pipeline.

The fine stage leaves face-pair matches between the query views and the top candidate's
faces. The candidate side is mapped from face pixels to its panorama pixels
(:func:`~meshloc.panoramic.faces.face_to_pano`, exact) and lifted through the candidate's
rendered equirectangular depth (ray distance; :func:`meshloc.geometry.lifting.lift_keypoints`
handles the seam). The query side keeps its view pixels: every query view is one camera of
a rig with its known ``cam_from_rig`` (a panorama's faces are a rig of rotations), and
:func:`meshloc.geometry.pnp.solve_generalized_pnp` (PoseLib's generalized absolute pose) solves the
world -> rig pose from all views at once.

Acceptance is the pinhole localizer's ``no_fix`` gate (:class:`~meshloc.localization.refine.RefineConfig`:
``min_inliers``, ``max_reproj_px`` median, optional gravity check), with the same
canonical reasons, and then, for panorama queries when the localizer has a ``checker``, a
check independent of the inliers: a panorama rendered at the pose must look like the query
at that heading (:mod:`meshloc.panoramic.verify`; reason ``verification failed: ...``). The
candidate's pose is never returned as the estimate.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.geometry.lifting import lift_keypoints
from meshloc.localization.refine import (NO_CANDIDATES, TOO_FEW_LIFTED, TOO_FEW_MATCHES, RefineConfig,
                                         accept_round)
from meshloc.panoramic.coarse import CoarseResult, PanoramaDatabase
from meshloc.panoramic.faces import compose_panorama, face_to_pano
from meshloc.panoramic.fine import CandidateScore, FaceReranker, FineResult, QueryViews
from meshloc.panoramic.recall import merge_rankings
from meshloc.panoramic.verify import RenderCheck, RenderChecker
from meshloc.geometry.pnp import PnPResult, RigView, solve_generalized_pnp
from meshloc.geometry.pose import Pose
from meshloc.datasets.results import QueryResult
from meshloc.retrieval.strip import PanoramaDescriber


@dataclass(eq=False)
class PanoramaPose:
    """The outcome: ``pose`` (world -> query rig / panorama camera) is None exactly when ``reason`` says why."""

    pose: Pose | None
    reason: str | None
    db_id: int | None
    n_matches: int = 0
    n_lifted: int = 0
    pnp: PnPResult | None = None
    lift_counts: dict[str, int] = field(default_factory=dict)
    times: dict[str, float] = field(default_factory=dict)
    check: RenderCheck | None = None  # the render-and-compare verification of a PnP pose the gate accepted

    @property
    def status(self) -> str:
        return "ok" if self.pose is not None else "no_fix"

    @property
    def n_inliers(self) -> int:
        return 0 if self.pnp is None or self.pnp.pose is None else self.pnp.n_inliers


def _scale(query: QueryViews, candidate: CandidateScore) -> float:
    """Query pixels per matching pixel of the coarser image (faces are usually not downscaled)."""
    s = 1.0
    for p in candidate.pairs:
        s = max(s, max(query.views[p.view].features.extra.get("scale", (1.0, 1.0))))
    return s


def estimate_pose(query: QueryViews, candidate: CandidateScore, db_pose: Pose, db_depth: np.ndarray,
                  db_camera: Camera, config: RefineConfig = RefineConfig(), *,
                  gravity: np.ndarray | None = None) -> PanoramaPose:
    """World -> query-rig pose from the candidate's face-pair matches and its depth.

    ``db_pose`` / ``db_depth`` / ``db_camera``: the candidate panorama's world -> camera pose,
    rendered ray-distance depth and EQUIRECTANGULAR camera. ``gravity``: the measured world
    down direction in the query rig frame (optional gate).
    """
    t0 = time.perf_counter()
    n_matches = sum(p.n_matches for p in candidate.pairs)
    out = PanoramaPose(None, None, candidate.db_id, n_matches)
    if n_matches < config.min_inliers:
        out.reason = f"{TOO_FEW_MATCHES}: {n_matches} < {config.min_inliers}"
        return out
    views, counts = [], {}
    for p in candidate.pairs:
        if not p.n_matches:
            continue
        uv = face_to_pano(p.matches.kpts1, p.face, db_camera)
        lifted = lift_keypoints(uv, db_depth, db_camera, db_pose, max_rel_jump=config.max_rel_jump)
        for k, v in lifted.counts().items():
            counts[k] = counts.get(k, 0) + v
        v = query.views[p.view]
        views.append(RigView(p.matches.kpts0[lifted.valid], lifted.points3d[lifted.valid], v.camera, v.cam_from_rig))
    t1 = time.perf_counter()
    out.lift_counts, out.n_lifted = counts, counts.get("ok", 0)
    out.times["lift"] = t1 - t0
    if out.n_lifted < config.min_inliers:
        out.reason = f"{TOO_FEW_LIFTED}: {out.n_lifted} of {n_matches} < {config.min_inliers}"
        return out
    scale = _scale(query, candidate)
    out.pnp = solve_generalized_pnp([v for v in views if len(v.points2d)], threshold_px=config.threshold_px * scale,
                                    max_iterations=config.ransac_iterations, seed=config.seed)
    out.times["pnp"] = time.perf_counter() - t1
    reason, _ = accept_round(out.pnp, config, scale, gravity, out.n_lifted)
    out.reason = reason
    out.pose = out.pnp.pose if reason is None else None
    return out


# ---------------------------------------------------------------------------- the pipeline
@dataclass(eq=False)
class PanoramicResult:
    """Everything one query went through: coarse list, fine re-rank, pose and stage times."""

    coarse: CoarseResult
    fine: FineResult | None
    pose: PanoramaPose
    times: dict[str, float]

    @property
    def coarse_ranking(self) -> np.ndarray:
        return self.coarse.ids

    @property
    def fine_ranking(self) -> np.ndarray:
        """The re-ranked candidates followed by the rest of the coarse list."""
        return self.coarse.ids if self.fine is None else merge_rankings(self.coarse.ids, self.fine.ids)

    def query_result(self, name: str, database: PanoramaDatabase | None = None) -> QueryResult:
        """The localizer's per-query record (``init_pose``: the chosen candidate's pose, not the estimate)."""
        p = self.pose
        init = None if database is None or p.db_id is None else database.poses[p.db_id]
        return QueryResult(name=name, status=p.status, reason=p.reason, pose=p.pose, n_inliers=p.n_inliers,
                           n_matches=p.n_matches, init_view_id=p.db_id, init_pose=init,
                           t_init_s=self.times.get("describe", 0.0) + self.times.get("coarse", 0.0)
                           + self.times.get("fine", 0.0),
                           t_refine_s=self.times.get("pose", 0.0) + self.times.get("verify", 0.0),
                           times=dict(self.times))


class PanoramicLocalizer:
    """coarse (whole-panorama descriptor, top-K) -> fine (face re-rank) -> metric pose -> verification.

    ``checker`` (:class:`~meshloc.panoramic.verify.RenderChecker`): verify every pose of a
    panorama query that the gate accepts by render-and-compare; None skips it (rig and pinhole
    queries are not checked either: they see only part of the sphere).
    """

    def __init__(self, database: PanoramaDatabase, describer: PanoramaDescriber, reranker: FaceReranker,
                 gate: RefineConfig = RefineConfig(), top_k: int = 10, prior_radius_m: float | None = None,
                 checker: RenderChecker | None = None) -> None:
        if top_k < 1:
            raise ValueError(f"top_k must be >= 1, got {top_k}")
        self.database, self.describer, self.reranker = database, describer, reranker
        self.gate, self.top_k, self.prior_radius_m = gate, int(top_k), prior_radius_m
        self.checker = checker

    def localize(self, image: np.ndarray, camera: Camera, *, prior_xy: Sequence[float] | None = None,
                 gravity: np.ndarray | None = None, fine: bool = True, retrieve: int | None = None) -> PanoramicResult:
        """Localize one query image: an EQUIRECTANGULAR panorama, or a single pinhole image
        (described through the part of a panorama it covers: weak, give a prior).

        ``retrieve``: length of the coarse list (default ``top_k``; longer for Recall@20);
        only its first ``top_k`` are re-ranked. ``fine=False``: coarse only, no pose.
        """
        if camera.is_panorama:
            return self._run(lambda: (image, camera), lambda: self.reranker.prepare_panorama(image, camera),
                             prior_xy, gravity, fine, retrieve, check=True)
        return self.localize_rig([image], [camera], [Pose.identity()], prior_xy=prior_xy, gravity=gravity,
                                 fine=fine, retrieve=retrieve)

    def localize_rig(self, images: Sequence[np.ndarray], cameras: Sequence[Camera], cams_from_rig: Sequence[Pose], *,
                     prior_xy: Sequence[float] | None = None, gravity: np.ndarray | None = None, fine: bool = True,
                     retrieve: int | None = None) -> PanoramicResult:
        """Localize a rig (pinhole images with fixed ``cam_from_rig``): the coarse stage describes
        the panorama composed from the views (:func:`compose_panorama`), the pose is world -> rig."""
        def pano():
            cam = self.database.camera
            rgb, _ = compose_panorama([_rgb(im) for im in images], list(cameras), list(cams_from_rig), cam)
            return rgb, cam

        return self._run(pano, lambda: self.reranker.prepare_rig(images, cameras, cams_from_rig),
                         prior_xy, gravity, fine, retrieve)

    def _run(self, pano, views_fn, prior_xy, gravity, fine: bool, retrieve: int | None,
             check: bool = False) -> PanoramicResult:
        times: dict[str, float] = {}
        t0 = time.perf_counter()
        image, camera = pano()
        q = self.describer.describe([image], camera)[0]
        t1 = time.perf_counter()
        times["describe"] = t1 - t0
        coarse = self.database.index.search(q, max(self.top_k, retrieve or 0), prior_xy,
                                            self.prior_radius_m if prior_xy is not None else None)
        t2 = time.perf_counter()
        times["coarse"] = t2 - t1
        if not fine:
            return PanoramicResult(coarse, None, PanoramaPose(None, "coarse only", None), times)
        if not len(coarse):
            return PanoramicResult(coarse, None, PanoramaPose(None, f"{NO_CANDIDATES}: none near the prior", None),
                                   times)
        views = views_fn()
        ranked = self.reranker.rerank(views, coarse, self.database, self.top_k)
        t3 = time.perf_counter()
        times["fine"] = t3 - t2
        best = ranked.best
        pose = estimate_pose(views, best, self.database.poses[best.db_id], self.database.depth(best.db_id),
                             self.database.camera, self.gate, gravity=gravity)
        t4 = time.perf_counter()
        times["pose"] = t4 - t3
        if check and self.checker is not None and pose.pose is not None:
            pose.check = self.checker.check(image, camera, pose.pose)
            if pose.check.reason is not None:
                pose.pose, pose.reason = None, pose.check.reason
            times["verify"] = time.perf_counter() - t4
        return PanoramicResult(coarse, ranked, pose, times)


def _rgb(image: np.ndarray) -> np.ndarray:
    return np.repeat(image[..., None], 3, axis=2) if image.ndim == 2 else image


def localize_dataset(localizer: PanoramicLocalizer, dataset_dir, out_dir=None, *,
                     log=lambda s: None) -> list[QueryResult]:
    """Localize every query of a DATASET.md folder: ``queries.txt`` images (EQUIRECTANGULAR or
    pinhole) and the rigs of ``rigs.txt`` (:mod:`meshloc.datasets.rig`; one world -> rig pose
    each, named by the rig). Priors (``priors.csv``) filter the coarse stage when the localizer
    has a ``prior_radius_m``. With ``out_dir`` the results folder (poses.txt, results.csv) is
    written there (:func:`meshloc.datasets.results.write_results`)."""
    from pathlib import Path

    from meshloc.datasets.dataset import Dataset
    from meshloc.datasets.rig import RIGS_TXT, read_rigs
    from meshloc.localization.query import read_query_image
    from meshloc.datasets.results import write_results

    ds = Dataset.load(dataset_dir)
    frame = ds.frame

    def prior_xy(name: str):
        p = ds.priors.get(name)
        if p is None:
            return None
        p = p.with_frame(frame) if p.local_xyz is None else p
        xyz = p.local_xyz
        return None if xyz is None or not np.all(np.isfinite(xyz[:2])) else xyz[:2]

    results = []
    for q in ds.queries:
        res = localizer.localize(read_query_image(q.image_path), q.camera, prior_xy=prior_xy(q.name))
        results.append(res.query_result(q.name, localizer.database))
        log(f"{q.name}: {res.pose.status} {res.pose.reason or ''}")
    rig_file = Path(dataset_dir) / RIGS_TXT
    if rig_file.is_file():
        for rig in read_rigs(rig_file, query_names=ds.names).values():
            res = localizer.localize_rig([read_query_image(c.path) for c in rig.cameras],
                                         [c.camera for c in rig.cameras], [c.cam_from_rig for c in rig.cameras],
                                         prior_xy=prior_xy(rig.name))
            results.append(res.query_result(rig.name, localizer.database))
            log(f"{rig.name}: {res.pose.status} {res.pose.reason or ''}")
    if out_dir is not None:
        write_results(out_dir, results)
    return results
