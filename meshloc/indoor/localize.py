"""The indoor localizer: viewport retrieval -> circular-descriptor re-ranking -> refinement.

With local views in the database (:mod:`meshloc.indoor.local`) the verification takes the
local-feature retrieval's hypotheses first and the re-ranked ring hypotheses after them.

>>> loc = IndoorLocalizer(db, scene)                       # db: PanoDatabase of the scene
>>> res = loc.localize(rgb, camera, gravity=(pitch, roll))  # IndoorResult with one pose per stage

Every stage's estimate is kept (``retrieval``: top-1 hypothesis; ``rerank``: top of the
posterior; ``refine``: the refined pose or a no_fix), so that one run reports the
"retrieval only", "retrieval + re-rank" and "+ refine" rows side by side.

``gravity=(pitch_deg, roll_deg)`` is the query's measured tilt (an IMU gives it); with
``None`` the query is taken as level for retrieval and re-ranking, and the refinement
searches pitch and roll too. A full panorama query (EQUIRECTANGULAR) gets retrieval only:
the circular descriptor and the refinement need a principal point.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.indoor.database import PanoDatabase
from meshloc.indoor.refine import IndoorRefineConfig, RefineOutcome, refine
from meshloc.indoor.local import MERGES, local_hypotheses, merge_hypotheses, rank_views
from meshloc.indoor.verify import verify, verify_image
from meshloc.indoor.rerank import Hypothesis, RerankConfig, Reranked, hypotheses_from_peaks, render_camera, rerank
from meshloc.indoor.rings import find_peaks, query_ring
from meshloc.geometry.pose import Pose
from meshloc.datasets.results import QueryResult

STAGES = ("retrieval", "rerank", "refine")


@dataclass(frozen=True)
class IndoorLocalizerConfig:
    top_k: int = 16  # hypotheses kept from retrieval (and re-rendered)
    peaks_per_pano: int = 2  # yaw peaks per panorama (symmetric rooms have two good yaws)
    peak_sep_deg: float = 30.0
    local_top_k: int = 16  # hypotheses from the local-feature retrieval (when the database has local views)
    local_query_keypoints: int = 512  # the query's strongest keypoints it matches
    merge: str = "local-first"  # how local and ring hypotheses are ordered for the verification (local.MERGES)
    rerank: RerankConfig = field(default_factory=RerankConfig)
    refine: IndoorRefineConfig = field(default_factory=IndoorRefineConfig)

    def __post_init__(self) -> None:
        if self.merge not in MERGES:
            raise ValueError(f"IndoorLocalizerConfig: merge must be one of {', '.join(MERGES)}, got {self.merge!r}")
        if self.local_top_k < 0 or self.local_query_keypoints < 1:
            raise ValueError(f"IndoorLocalizerConfig: local_top_k must be >= 0 and local_query_keypoints >= 1, got "
                             f"{self.local_top_k}, {self.local_query_keypoints}")
        if self.top_k < 1 or self.peaks_per_pano < 1:
            raise ValueError(f"IndoorLocalizerConfig: top_k and peaks_per_pano must be >= 1, got {self.top_k}, "
                             f"{self.peaks_per_pano}")


@dataclass(eq=False)
class IndoorResult:
    name: str
    hypotheses: list[Hypothesis]  # retrieval order
    reranked: Reranked | None
    refined: RefineOutcome | None
    pitch_deg: float  # used for the hypothesis poses
    roll_deg: float
    times: dict[str, float] = field(default_factory=dict)

    def stage_pose(self, stage: str) -> Pose | None:
        if stage == "retrieval":
            return self.hypotheses[0].pose(self.pitch_deg, self.roll_deg)
        if stage == "rerank":
            h = self.reranked.best if self.reranked is not None else self.hypotheses[0]
            return h.pose(self.pitch_deg, self.roll_deg)
        if stage == "refine":
            return None if self.refined is None else self.refined.pose
        raise ValueError(f"unknown stage {stage!r}; expected one of {STAGES}")

    @property
    def ambiguity(self) -> float | None:
        """A(v): the highest circular-descriptor similarity at a place distinct from the chosen one."""
        return None if self.reranked is None else self.reranked.ambiguity

    @property
    def ambiguity_margin(self) -> float | None:
        """cos(v) - A(v): how much better the chosen place explains the query than any other (< 0
        cannot happen for the best likelihood, but can after the prior's weighting)."""
        if self.reranked is None or self.reranked.ambiguity is None:
            return None
        return float(self.reranked.similarity[0] - self.reranked.ambiguity)

    def query_result(self, stage: str) -> QueryResult:
        """The :class:`~meshloc.datasets.results.QueryResult` of one stage (times cumulative up to it)."""
        pose = self.stage_pose(stage)
        best = self.hypotheses[0]
        t_init = sum(self.times.get(k, 0.0) for k in ("describe", "retrieve"))
        if stage != "retrieval":
            t_init += sum(self.times.get(k, 0.0) for k in ("rerender", "rerank"))
        keys = {"retrieval": ("describe", "retrieve"), "rerank": ("describe", "retrieve", "rerender", "rerank"),
                "refine": ("describe", "retrieve", "rerender", "rerank", "extract", "local", "pose_refine")}[stage]
        times = {k: v for k, v in self.times.items() if k in keys}
        funnel: dict = {}
        if self.ambiguity is not None:
            funnel["ambiguity"] = float(self.ambiguity)
        if stage == "refine" and self.refined is not None:
            t_ref = self.refined.times.get("refine")
            if pose is None:
                return QueryResult(self.name, "no_fix", reason=self.refined.reason, init_view_id=best.index,
                                   init_pose=best.pose(self.pitch_deg, self.roll_deg), t_init_s=t_init,
                                   t_refine_s=t_ref, times=times, funnel=funnel)
            return QueryResult(self.name, "ok", pose=pose, n_inliers=self.refined.n_inliers, init_view_id=best.index,
                               init_pose=best.pose(self.pitch_deg, self.roll_deg), t_init_s=t_init,
                               t_refine_s=t_ref, times=times, funnel=funnel)
        if pose is None:
            return QueryResult(self.name, "no_fix", reason="stage not run", times=times)
        return QueryResult(self.name, "ok", pose=pose, init_view_id=best.index, t_init_s=t_init,
                           times=times, funnel=funnel)


class IndoorLocalizer:
    """Localizes queries against one :class:`PanoDatabase` of one scene (renderer built once)."""

    def __init__(self, db: PanoDatabase, scene, config: IndoorLocalizerConfig = IndoorLocalizerConfig(), renderer=None,
                 verify_renderer=None, first_renderer=None, check_renderer=None) -> None:
        """``verify_renderer``: what the verification's PnP renders with (default ``renderer``), e.g. a
        :class:`renderers.projective.ProjectiveRenderer` colouring the renders from the photos;
        ``first_renderer``: what renders each place's first PnP round (default ``verify_renderer``);
        ``check_renderer``: what renders the gate's re-render check (default ``verify_renderer``)."""
        if renderer is None:
            import renderers

            renderer = renderers.create(db.config.backend, scene)
        self.db = db
        self.scene = scene
        self.config = config
        self.renderer = renderer
        self.verify_renderer = verify_renderer or renderer
        self.first_renderer = first_renderer
        self.check_renderer = check_renderer or self.verify_renderer
        self.normals = scene.normals
        self._matcher = None
        self._local_extractor = None

    def _stored_views(self, camera: Camera) -> np.ndarray | None:
        """The database's view descriptors when they are this query's re-rank views (else None: render)."""
        views = self.db.config.views  # set exactly when the database holds view descriptors
        if views is None:
            return None
        rr = self.config.rerank
        return self.db.view_descriptors if views.matches(render_camera(camera, rr.render_width), rr.circular) else None

    def _render_rgb(self, camera: Camera, pose: Pose) -> np.ndarray:
        return self.renderer.render(camera, pose).rgb

    @property
    def matcher(self):
        mode = self.config.refine.mode
        if self._matcher is None and mode in ("pnp", "pnp+search", "verify"):
            from meshloc import features

            name = self.config.refine.verify.matcher if mode == "verify" else self.config.refine.matcher
            self._matcher = features.create(name, max_size=640)
        return self._matcher

    def local_retrieve(self, image: np.ndarray, feats) -> list[Hypothesis] | None:
        """The local-feature retrieval's hypotheses (None without local views or with ``local_top_k`` 0).

        ``feats``: the verification matcher's features of ``image``, reused when that matcher's
        descriptors are the local views' (same family, e.g. xfeat and xfeat-lighterglue)."""
        spec = self.db.config.local
        if spec is None or self.config.local_top_k == 0:
            return None
        family = self.config.refine.verify.matcher.split("-")[0]
        if family != spec.matcher.split("-")[0]:
            if self._local_extractor is None:
                self._local_extractor = spec.extractor()
            feats = self._local_extractor.extract(image)
        keep = np.argsort(-np.asarray(feats.scores), kind="stable")[:self.config.local_query_keypoints]
        counts = rank_views(feats.descriptors_numpy()[keep].astype(np.float32), self.db.local_bank, spec)
        return local_hypotheses(counts, self.db.positions, self.db.room_ids, spec, self.config.local_top_k)

    def retrieve(self, image: np.ndarray, camera: Camera, pitch_deg: float = 0.0, roll_deg: float = 0.0,
                 label: np.ndarray | None = None) -> tuple[list[Hypothesis], dict[str, float]]:
        """Top-K (position, yaw, score) hypotheses by masked circular correlation of rings."""
        t0 = time.perf_counter()
        spec = self.db.spec
        ring = query_ring(spec, image, camera, pitch_deg, roll_deg, label, dense=self.db.dense)
        q = self.db.stats.apply(ring.values, ring.mask)
        t1 = time.perf_counter()
        scores = self.db.index.correlate(q, ring.mask)
        sep = max(1, int(round(self.config.peak_sep_deg / spec.degrees_per_column)))
        peaks = find_peaks(scores, self.config.peaks_per_pano, sep)
        hyps = hypotheses_from_peaks(peaks, self.db.positions, self.db.room_ids, spec.columns, self.config.top_k)
        return hyps, {"describe": t1 - t0, "retrieve": time.perf_counter() - t1}

    def localize(self, image: np.ndarray, camera: Camera, *, gravity: tuple[float, float] | None = None,
                 label: np.ndarray | None = None, name: str = "query") -> IndoorResult:
        pitch, roll = (0.0, 0.0) if gravity is None else (float(gravity[0]), float(gravity[1]))
        hyps, times = self.retrieve(image, camera, pitch, roll, label)
        if camera.is_panorama:
            return IndoorResult(name, hyps, None, None, pitch, roll, times)
        rr = rerank(image, camera, hyps, self._render_rgb, self.config.rerank, pitch_deg=pitch, roll_deg=roll,
                    stored=self._stored_views(camera))
        times.update(rr.times)
        init = rr.best.pose(pitch, roll)
        if self.config.refine.mode == "verify":
            vcfg = self.config.refine.verify
            # the image at the verification's width, once: its features serve LFr and the PnP
            img_v, cam_v = verify_image(image, camera, vcfg)
            t0 = time.perf_counter()
            feats = self.matcher.extract(img_v)
            t1 = time.perf_counter()
            times["extract"] = t1 - t0
            order = rr.hypotheses
            local = self.local_retrieve(img_v, feats)
            if local is not None:
                times["local"] = time.perf_counter() - t1
                order = merge_hypotheses(local, rr.hypotheses, self.config.merge)
            v = verify(img_v, cam_v, order, self.verify_renderer, self.matcher, vcfg, pitch_deg=pitch, roll_deg=roll,
                       gravity_known=gravity is not None, query_features=feats, first_renderer=self.first_renderer,
                       check_renderer=self.check_renderer)
            ref = RefineOutcome(v.pose, v.reason, "pnp", None, len(v.tries), v.n_inliers, v.times, v.second_inliers,
                                 v.tries)
        else:
            ref = refine(image, camera, init, self.renderer, self.normals, self.config.refine,
                         gravity_known=gravity is not None, matcher=self.matcher)
        times["pose_refine"] = ref.times.get("refine", 0.0)
        return IndoorResult(name, hyps, rr, ref, pitch, roll, times)
