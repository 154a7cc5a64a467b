"""The outdoor localizer: one query image (+ camera, optional GNSS prior and gravity) -> pose.

>>> loc = Localizer.from_map("out/map", LocalizerConfig(strategy="gfr-snnr-lfr"))
>>> res = loc.localize(image, camera, prior=prior)          # QueryResult, in memory
>>> localize_dataset(loc, "data/city", "out/results")       # a DATASET.md folder (run.py)

A :class:`Localizer` is given its parts: the map folder (views, camera, frame), the global
descriptor and index (retrieval strategies), the renderer, the matcher and the config, and
optionally a source of map-view features for LFr. :meth:`Localizer.from_map` builds them
all from a map folder; an ablation passes caching wrappers of the same parts.

Pipeline per query (stage names are the keys of ``QueryResult.times``)::

    read -> [describe -> retrieve] -> [prior_filter] -> [extract -> lfr]   (t_init_s)
         -> render -> match -> lift -> pnp  (x iterations) -> verify      (t_refine_s)

The initialization picks one map view (:mod:`meshloc.localization.strategies`); the
refinement (:mod:`meshloc.localization.refine`) renders at that view's pose with the query's
intrinsics and solves the query pose from real<->rendered matches. The retrieved view's pose
is reported as ``init_pose`` only, never as the estimate: a query that cannot be refined is
a ``no_fix`` with its reason. A pose the refinement accepted is then verified with evidence
the PnP did not optimise (:mod:`meshloc.localization.verify`: prior, re-render, coverage, ...;
``verification failed: <check>`` when it fails) and given a calibrated ``confidence``
(:mod:`meshloc.localization.confidence`; below ``min_confidence``: ``low confidence``) and the
standard deviations of its PnP covariance.

Single queries raise :class:`~meshloc.errors.MeshlocError` on bad input (missing image,
intrinsics that do not fit the image, a prior-based strategy without a prior).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from meshloc.datasets import Prior
from meshloc.datasets.results import QueryResult
from meshloc.errors import InputError
from meshloc.features import Features, Matcher
from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.geometry.semantics import LabelPolicy
from meshloc.localization.config import LocalizerConfig
from meshloc.localization.confidence import confidence, stored_models
from meshloc.localization.query import (
    LocalizationError, QueryPackage, check_query_image, has_xy, read_query_image,
)
from meshloc.localization.refine import BAD_INPUT, NO_CANDIDATES, NO_PRIOR, TOO_FEW_MATCHES, Refinement, refine_pose
from meshloc.localization.strategies import (
    NEEDS_GT, NEEDS_LFR, NEEDS_PRIOR, NEEDS_RETRIEVAL, LfrScore, best_lfr, lfr_scores, snn_candidates, snn_rerank,
    views_near,
)
from meshloc.localization.verify import LOW_CONFIDENCE, Evidence, confidence_features, gather_evidence, verdict
from meshloc.localization.view_features import StoredViewFeatures, ViewFeatures, ViewFeatureSource
from meshloc.util.torch_helpers import torch_threads

FUNNEL_DISTANCES_M = (10, 25)
FUNNEL_YAW_TOL_DEG = 45.0


# ---------------------------------------------------------------------------- outcome
@dataclass(eq=False)
class Initialization:
    """What the initialization found; ``reason`` is set when it found nothing to refine."""

    view_id: int | None
    pose: Pose | None
    reason: str | None = None
    retrieved: np.ndarray | None = None  # retrieval list (view ids, best first)
    prior_ids: np.ndarray | None = None  # after the prior filter (SNN / SNNr)
    candidates: np.ndarray | None = None  # what LFr (or top-1) chose from
    lfr: list[LfrScore] = field(default_factory=list)
    query_features: Features | None = None


@dataclass(eq=False)
class Localization:
    """A query's :class:`QueryResult` with the intermediate data (for visualisation)."""

    result: QueryResult
    image: np.ndarray  # the query image as localized (undistorted when the camera had distortion)
    camera: Camera
    init: Initialization | None = None
    refinement: Refinement | None = None
    evidence: Evidence | None = None  # what verification measured about an accepted pose
    view_image: Any = None  # view id -> RGB of that map view (a round that matched stored features shows it)


class StageTimer:
    """Accumulates wall time per stage into ``times`` (insertion order = pipeline order)."""

    def __init__(self, times: dict[str, float], stage: str) -> None:
        self.times, self.stage = times, stage

    def __enter__(self) -> None:
        self.t0 = time.perf_counter()

    def __exit__(self, *exc) -> None:
        self.times[self.stage] = self.times.get(self.stage, 0.0) + time.perf_counter() - self.t0


# ---------------------------------------------------------------------------- localizer
def label_policy(map_folder: Any, config: LocalizerConfig) -> LabelPolicy:
    """``config.drop_classes`` on the label names of the map's mesh (loaded, and cached by the
    map folder, only when there are classes to drop)."""
    if not config.drop_classes:
        return LabelPolicy()
    return LabelPolicy.resolve(config.drop_classes, map_folder.load_scene().label_names)


class Localizer:
    """Localizes queries against one map with the parts it is given (see the module notes)."""

    def __init__(self, map_folder: Any, descriptor: Any, index: Any, renderer: Any, matcher: Matcher,
                 config: LocalizerConfig = LocalizerConfig(), *, view_features: ViewFeatureSource | None = None,
                 policy: LabelPolicy | None = None, owns_renderer: bool = False) -> None:
        s = config.strategy
        if s in NEEDS_RETRIEVAL and (descriptor is None or index is None):
            raise ValueError(f"strategy {s} needs a global descriptor and an index")
        self.map = map_folder
        self.config = config
        self.descriptor = descriptor
        self.index = index
        self.renderer = renderer
        self.matcher = matcher
        # ``policy``: config.drop_classes resolved on the map mesh's label names; a given
        # ``view_features`` must follow the same policy
        self.policy = policy if policy is not None else label_policy(map_folder, config)
        self.view_features = view_features or ViewFeatures(map_folder, renderer, matcher, config.feature_cache,
                                                           self.policy)
        self.spatial = map_folder.spatial() if s in NEEDS_PRIOR else None
        views = map_folder.views
        self.views_xyz = views[["x", "y", "z"]].to_numpy(np.float64)
        self.views_yaw = views["yaw"].to_numpy(np.float64)
        self.frame = map_folder.frame
        self.confidence_models = stored_models()
        self._owns_renderer = owns_renderer

    @classmethod
    def from_map(cls, map_folder: Any, config: LocalizerConfig = LocalizerConfig(),
                 allow_network: str | None = None, allow_outside_paths: bool = False) -> "Localizer":
        """Load a map folder (or take a loaded :class:`~meshloc.mapping.MapFolder`) and build every part:
        its descriptor and index (for retrieval strategies), its mesh and renderer, the matcher.
        ``allow_network`` (``owner/name@COMMIT``) lets a learned descriptor load torch.hub weights;
        ``allow_outside_paths`` lets the mesh's own files lead outside its folder."""
        import renderers
        from meshloc import features
        from meshloc.mapping import MapFolder

        m = MapFolder.load(map_folder) if isinstance(map_folder, (str, Path)) else map_folder
        m.import_plugins()
        manifest_desc = (m.manifest.get("descriptor") or {}).get("name")
        if config.descriptor is not None and config.descriptor != manifest_desc:
            raise InputError(Path(m.root) / "manifest.json",
                             f"the map was built with descriptor {manifest_desc!r}, but {config.descriptor!r} "
                             f"was requested; rebuild the map with that descriptor or leave the option out")
        retrieval = config.strategy in NEEDS_RETRIEVAL
        descriptor = m.descriptor(allow_network) if retrieval else None
        index = m.index() if retrieval else None
        backend = config.backend or m.manifest.get("renderer", "embree")
        renderer = renderers.create(backend, m.load_scene(allow_outside_paths=allow_outside_paths))
        matcher = features.create(config.matcher, max_size=config.max_size, max_keypoints=config.max_keypoints,
                                  weights=config.weights)
        policy = label_policy(m, config)
        view_features = None
        if config.stored_features and matcher.family in m.feature_families:
            view_features = StoredViewFeatures(m, m.feature_store(matcher.family), matcher, config.feature_cache,
                                               policy)
        return cls(m, descriptor, index, renderer, matcher, config, view_features=view_features, policy=policy,
                   owns_renderer=True)

    @property
    def backend(self) -> str:
        return getattr(self.renderer, "name", type(self.renderer).__name__)

    def close(self) -> None:
        if self._owns_renderer:
            self.renderer.close()

    def __enter__(self) -> "Localizer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ single query
    def localize(self, query_image: np.ndarray | str | Path, camera: Camera,
                 prior: Prior | Sequence[float] | None = None, gravity: Sequence[float] | None = None,
                 name: str = "query", gt_pose: Pose | None = None) -> QueryResult:
        """Localize one query; ``query_image`` is RGB uint8 or a path. Raises MeshlocError on bad input."""
        times: dict[str, float] = {}
        with StageTimer(times, "read"):
            image = read_query_image(query_image) if isinstance(query_image, (str, Path)) else query_image
            where = query_image if isinstance(query_image, (str, Path)) else f"query {name!r}"
            check_query_image(image, camera, where)
            q = QueryPackage(name, image, camera, self.as_prior(prior, name), gravity, gt_pose)
        return self.run(q, times).result

    def run(self, q: QueryPackage, times: dict[str, float] | None = None) -> Localization:
        """Localize a :class:`QueryPackage`; the :class:`Localization` keeps the intermediate data."""
        with torch_threads(self.config.threads):
            return self._localize(q, {} if times is None else times)

    def _localize(self, q: QueryPackage, times: dict[str, float]) -> Localization:
        cfg = self.config
        if cfg.strategy in NEEDS_PRIOR and not has_xy(q.prior):
            raise LocalizationError(NO_PRIOR, f"strategy {cfg.strategy} needs a prior position; "
                                              f"query {q.name!r} has none")
        if cfg.strategy in NEEDS_GT and q.gt_pose is None:
            raise LocalizationError(BAD_INPUT, f"strategy {cfg.strategy} starts at the ground-truth pose; "
                                               f"query {q.name!r} has none")
        with StageTimer(times, "read"):
            image, camera = q.image, q.camera
            if camera.has_distortion:  # matching and rendering want the pinhole image
                image, camera = camera.undistort_image(image)

        t0 = time.perf_counter()
        init = self._initialize(q, image, times)
        t_init = time.perf_counter() - t0

        ref: Refinement | None = None
        ev: Evidence | None = None
        t_refine = None
        if init.reason is None:
            t0 = time.perf_counter()
            stored, stored_matches = None, None
            if init.view_id is not None and hasattr(self.view_features, "stored") and self.stored_round_fits(camera):
                stored = self.view_features.stored(init.view_id)  # the first round from stored 2D-3D points
                # LFr's full-matcher matches of the chosen view are those the first round would compute
                stored_matches = next((s.matches for s in init.lfr or () if s.view_id == init.view_id), None)
            ref = refine_pose(image, camera, init.pose, self.renderer, self.matcher, cfg.refine,
                              query_features=init.query_features, gravity=q.gravity, stored=stored,
                              policy=self.policy, stored_matches=stored_matches)
            for k, v in ref.times.items():
                times[k] = times.get(k, 0.0) + v
            if ref.pose is not None and cfg.verify.enabled:
                ev = self._verify(q, camera, init, ref, times)
            t_refine = time.perf_counter() - t0
        result = self._result(q, init, ref, times, t_init, t_refine, ev)
        return Localization(result, image, camera, init, ref, ev, self.view_image)

    def _verify(self, q: QueryPackage, camera: Camera, init: Initialization, ref: Refinement,
                times: dict[str, float]) -> Evidence:
        """Evidence about the accepted pose, its verdict and confidence (see verify.py)."""
        cfg = self.config
        prior_xy = np.asarray(q.prior.local_xyz[:2], np.float64) if has_xy(q.prior) else None
        ev = gather_evidence(ref, camera, cfg.verify, scale=ref.threshold_px / cfg.refine.threshold_px,
                             prior_xy=prior_xy, prior_acc_m=None if q.prior is None else q.prior.h_acc_m,
                             renderer=self.renderer, matcher=self.matcher, max_rel_jump=cfg.refine.max_rel_jump,
                             lfr=init.lfr, chosen_view=init.view_id, views_xyz=self.views_xyz,
                             prior_yaw_deg=None if q.prior is None else q.prior.local_yaw_deg,
                             prior_yaw_acc_deg=None if q.prior is None else q.prior.heading_acc_deg)
        for k, v in ev.times.items():
            times[k] = times.get(k, 0.0) + v
        return ev

    # ------------------------------------------------------------------ internals
    def stored_round_fits(self, camera: Any) -> bool:
        """Whether the map views are large enough for the query (``camera``) that the first refinement
        round may run on a view's stored 2D-3D points (``config.stored_round_min_scale``)."""
        cfg = self.config
        query_side = min(max(camera.width, camera.height), cfg.max_size)
        return max(self.map.camera.width, self.map.camera.height) >= cfg.stored_round_min_scale * query_side

    def view_image(self, view_id: int) -> np.ndarray:
        """A map view's RGB: its kept render, or a render at its pose (for match images)."""
        img = self.map.cached_render(int(view_id))
        if img is None:
            img = self.renderer.render(self.map.camera, self.map.view_pose(int(view_id))).rgb
        return img

    def as_prior(self, prior: Prior | Sequence[float] | None, name: str) -> Prior | None:
        """A :class:`Prior` in the map's frame, from a Prior or local (x, y[, z])."""
        if prior is None or isinstance(prior, Prior):
            if prior is not None and prior.local_xyz is None:
                prior = prior.with_frame(self.frame)
            return prior
        xyz = np.asarray(prior, np.float64).reshape(-1)
        if xyz.shape not in ((2,), (3,)) or not np.all(np.isfinite(xyz[:2])):
            raise InputError(None, f"query {name!r}: a prior is a Prior or local (x, y[, z]), got {prior!r}")
        return Prior.from_local(name, np.append(xyz, np.nan) if len(xyz) == 2 else xyz)

    def _initialize(self, q: QueryPackage, image: np.ndarray, times: dict[str, float]) -> Initialization:
        cfg, s = self.config, self.config.strategy
        if s == "oracle":
            return Initialization(None, q.gt_pose)
        init = Initialization(None, None)
        prior_xy = None if q.prior is None else np.asarray(q.prior.local_xyz[:2], np.float64)
        if s in NEEDS_RETRIEVAL:
            with StageTimer(times, "describe"):
                desc = self.descriptor.describe([image])
            with StageTimer(times, "retrieve"):
                k = cfg.retrieval_k
                _, ids = self.index.search(np.asarray(desc, np.float32).reshape(1, -1), min(k, self.map.n_views))
                init.retrieved = ids[0][ids[0] >= 0].astype(np.int64)
        if s == "gfr":
            init.candidates = init.retrieved[:1]
        elif s == "gfr-lfr":
            init.candidates = init.retrieved[:cfg.top_k]
        elif s == "snn-lfr":
            with StageTimer(times, "prior_filter"):
                init.prior_ids, _ = snn_candidates(self.spatial.radius, prior_xy, cfg.snn_radii,
                                                   cfg.snn_max_candidates)
            init.candidates = init.prior_ids
        else:  # gfr-snnr-lfr
            with StageTimer(times, "prior_filter"):
                init.prior_ids = snn_rerank(init.retrieved, self.views_xyz[:, :2], prior_xy, cfg.snnr_keep,
                                            cfg.prior_max_dist_m)
            init.candidates = init.prior_ids
        if not len(init.candidates):
            where = {"snn-lfr": f"no map view within {cfg.snn_radii[-1]:g} m of the prior",
                     "gfr-snnr-lfr": f"no retrieved view within {cfg.prior_max_dist_m:g} m of the prior"}
            init.reason = f"{NO_CANDIDATES}: {where.get(s, 'retrieval returned no view')}"
            return init
        view = int(init.candidates[0])
        if s in NEEDS_LFR:
            with StageTimer(times, "extract"):
                init.query_features = self.matcher.extract(image)
            with StageTimer(times, "lfr"):
                init.lfr = lfr_scores(init.query_features, init.candidates, self.view_features, self.matcher,
                                      verify=cfg.lfr_verify, threshold_px=cfg.refine.threshold_px,
                                      cheap=cfg.lfr_cheap, confirm=cfg.lfr_confirm)
            best = best_lfr(init.lfr)
            view = best.view_id
            if best.n_verified < cfg.lfr_min_matches:
                what = "verified matches" if cfg.lfr_verify else "matches"
                init.reason = (f"{TOO_FEW_MATCHES}: the best of {len(init.lfr)} LFr candidates has "
                               f"{best.n_verified} < {cfg.lfr_min_matches} {what}")
        init.view_id = view
        init.pose = self.map.view_pose(view)
        return init

    def _funnel(self, q: QueryPackage, init: Initialization, ref: Refinement | None) -> dict[str, Any]:
        f: dict[str, Any] = {}
        if init.candidates is not None:
            f["n_candidates"] = int(len(init.candidates))
        if init.lfr:
            f["lfr_best_verified"] = max(s.n_verified for s in init.lfr)
        if ref is not None:
            f["n_lifted"] = ref.n_lifted
            if ref.reproj_median_px is not None:
                f["reproj_median_px"] = ref.reproj_median_px
        gt = q.gt_pose
        if gt is None or self.config.strategy == "oracle":
            return f
        c, yaw = gt.center, gt.yaw_pitch_roll[0]
        for d in FUNNEL_DISTANCES_M:
            if init.retrieved is not None:
                f[f"gt_in_topk_{d}m"] = views_near(self.views_xyz, self.views_yaw, init.retrieved, c, yaw, d,
                                                   FUNNEL_YAW_TOL_DEG)
            if init.prior_ids is not None:
                f[f"gt_in_prior_{d}m"] = views_near(self.views_xyz, self.views_yaw, init.prior_ids, c, yaw, d,
                                                    FUNNEL_YAW_TOL_DEG)
        if init.view_id is not None:
            for d in FUNNEL_DISTANCES_M:
                f[f"gt_chosen_{d}m"] = views_near(self.views_xyz, self.views_yaw, [init.view_id], c, yaw, d,
                                                  FUNNEL_YAW_TOL_DEG)
            f["gt_chosen_dist_m"] = float(np.linalg.norm(self.views_xyz[init.view_id] - c))
        return f

    def _result(self, q: QueryPackage, init: Initialization, ref: Refinement | None, times: dict[str, float],
                t_init: float, t_refine: float | None, ev: Evidence | None = None) -> QueryResult:
        prior_dist = None
        if init.view_id is not None and has_xy(q.prior):
            prior_dist = float(np.linalg.norm(self.views_xyz[init.view_id, :2] - q.prior.local_xyz[:2]))
        kw: dict[str, Any] = dict(init_view_id=init.view_id, init_pose=init.pose, init_prior_dist_m=prior_dist,
                                  t_init_s=t_init, t_refine_s=t_refine, times=dict(times),
                                  funnel=self._funnel(q, init, ref))
        if ref is not None:
            kw.update(n_matches=ref.n_matches, n_inliers=ref.n_inliers)
        if ref is None or ref.pose is None:
            reason = init.reason if ref is None else ref.reason
            return QueryResult(q.name, "no_fix", reason=reason, **kw)
        if ev is not None:
            kw["funnel"].update(ev.funnel())
            reason = verdict(ev, self.config.verify)
            conf = confidence(confidence_features(ev), self.confidence_models)
            if reason is None and conf is not None and self.config.min_confidence is not None \
                    and conf < self.config.min_confidence:
                reason = f"{LOW_CONFIDENCE}: {conf:.2f} < {self.config.min_confidence:g}"
            if reason is not None:
                return QueryResult(q.name, "no_fix", reason=reason, **kw)
            kw["confidence"] = conf
            if ev.covariance is not None:
                sx, sy, sz = ev.covariance.std_center_m
                kw.update(std_x_m=float(sx), std_y_m=float(sy), std_z_m=float(sz),
                          std_rot_deg=ev.covariance.std_rot_deg)
        pose = ref.pose
        if self.frame.is_georeferenced:
            lat, lon, alt = self.frame.local_to_wgs84(pose.center)
            kw.update(lat=lat, lon=lon, alt=alt, heading_deg=self.frame.yaw_to_heading(pose.yaw_pitch_roll[0],
                                                                                        pose.center))
        return QueryResult(q.name, "ok", pose=pose, **kw)
