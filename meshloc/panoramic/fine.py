"""Fine stage: re-rank the coarse top-K by face matching with fundamental-matrix verification.

Query and candidate panoramas are split into the same :class:`~meshloc.panoramic.faces.FaceLayout`
(four 90-degree side faces by default). Corresponding faces are matched with any registered
:mod:`meshloc.features` matcher, every face pair is verified by a fundamental matrix fitted
with MAGSAC++ (:func:`meshloc.localization.strategies.verified_count`, the LFr verification
of pinhole queries), and a candidate's score is the sum of its face pairs' inliers. The
candidate with the most inliers is the top-1; candidates with fewer than ``min_inliers``
keep their coarse order behind the others (a handful of inliers is no evidence of a place).

The query and the candidate are rarely taken with the same heading (a street driven the
other way round is 180 degrees off). ``yaw_mode``:

- ``"shifts"`` (default): every query face is matched with every candidate face once
  (features extracted once per face); for each cyclic shift s the pairs (i, i + s) are
  summed and the best shift wins. Exact for offsets that are multiples of 360 / n, and
  still overlapping faces in between.
- ``"correlate"``: estimate the yaw offset first by the masked circular correlation of
  column rings (:mod:`meshloc.indoor.rings`), resample the candidate's faces turned by that
  offset, and match only the n corresponding pairs (n instead of n^2 matchings).
- ``"none"``: assume both are taken with the same heading (pairs (i, i)).

Pinhole and rig queries: each query image is a view with its own camera; with ``shifts``
it is matched against every candidate face and keeps its best one, with ``correlate`` the
candidate is resampled into a view with the query's own intrinsics at the estimated yaw.

The cheaper variant (``keypoint_budget``): keep only the ``budget`` highest-scoring keypoints
of every face before matching (matching and RANSAC cost fall with the square / linearly).
"""

from __future__ import annotations

import time
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.features import Features, Matcher, Matches, create
from meshloc.localization.strategies import verified_count
from meshloc.panoramic.coarse import CoarseResult, PanoramaDatabase
from meshloc.panoramic.faces import Face, FaceLayout, FaceSampler, face_from_rotation, yaw_rotation
from meshloc.geometry.pose import Pose

YAW_MODES = ("shifts", "correlate", "none")
MIN_F_MATCHES = 8  # the 8-point fundamental matrix


class FineError(ValueError):
    """Invalid fine-stage settings or query views."""


@dataclass(frozen=True)
class FineConfig:
    faces: FaceLayout = field(default_factory=FaceLayout)
    yaw_mode: str = "shifts"
    epipolar_px: float = 1.5  # F-matrix inlier threshold, face pixels at matching resolution
    keypoint_budget: int | None = None  # keep the best N keypoints per face (the cheap variant)
    min_inliers: int = 12  # a candidate with fewer summed inliers keeps its coarse rank (no evidence)
    ring_width: int = 256  # yaw_mode="correlate": working panorama width of the rings
    ring_columns: int = 128  # ... ring length (360 / columns degrees per column)
    feature_cache: int = 64  # candidate panoramas whose face features are kept
    ring_cache: int = 100_000  # candidate rings kept (small; a map would store them with the panoramas)
    seed: int = 0

    def __post_init__(self) -> None:
        if self.yaw_mode not in YAW_MODES:
            raise FineError(f"yaw_mode must be one of {', '.join(YAW_MODES)}, got {self.yaw_mode!r}")
        if not self.epipolar_px > 0:
            raise FineError(f"epipolar_px must be positive, got {self.epipolar_px}")
        if int(self.min_inliers) < 0:
            raise FineError(f"min_inliers must be >= 0, got {self.min_inliers}")
        if self.keypoint_budget is not None and int(self.keypoint_budget) < MIN_F_MATCHES:
            raise FineError(f"keypoint_budget must be >= {MIN_F_MATCHES}, got {self.keypoint_budget}")


# ---------------------------------------------------------------------------- query views
@dataclass(eq=False)
class QueryView:
    """One pinhole image of the query (a panorama face or a rig camera) and its features."""

    image: np.ndarray
    camera: Camera  # undistorted pinhole
    cam_from_rig: Pose  # query rig (panorama) frame -> this view
    features: Features
    yaw_deg: float = 0.0  # longitude of the optical axis in the rig frame (0 for one pinhole image)


@dataclass(eq=False)
class QueryViews:
    """A query prepared for the fine stage; the rig frame is the panorama's own camera frame."""

    kind: str  # "panorama" | "pinhole" | "rig"
    views: list[QueryView]
    image: np.ndarray | None = None  # the panorama or the single pinhole image (for rings)
    camera: Camera | None = None
    extract_s: float = 0.0
    _ring: object | None = field(default=None, repr=False)

    def __len__(self) -> int:
        return len(self.views)


# ---------------------------------------------------------------------------- results
@dataclass(eq=False)
class FacePair:
    """One matched (query view, candidate face) pair."""

    view: int  # index into QueryViews.views
    face: Face  # the candidate face (in the candidate panorama's frame)
    matches: Matches  # kpts0: query view pixels, kpts1: candidate face pixels
    n_inliers: int  # fundamental-matrix inliers

    @property
    def n_matches(self) -> int:
        return len(self.matches)


@dataclass(eq=False)
class CandidateScore:
    """A candidate's fine score (the sum of its chosen face pairs' inliers)."""

    db_id: int
    coarse_rank: int
    coarse_score: float
    n_inliers: int
    n_matches: int
    yaw_offset_deg: float  # candidate longitude - query longitude of the same direction
    pairs: list[FacePair]
    time_s: float


@dataclass(eq=False)
class FineResult:
    """Candidates sorted by summed inliers (coarse order breaks ties and orders those below
    ``FineConfig.min_inliers``, whose few inliers are no evidence of the place)."""

    candidates: list[CandidateScore]
    times: dict[str, float] = field(default_factory=dict)

    @property
    def ids(self) -> np.ndarray:
        return np.array([c.db_id for c in self.candidates], np.int64)

    @property
    def best(self) -> CandidateScore | None:
        return self.candidates[0] if self.candidates else None


def face_camera(view: Camera, pano: Camera) -> Camera:
    """The view's intrinsics, scaled down when it is sharper than the candidate panorama
    (resampling a 512-wide panorama into a 640 px, 60-degree view would only interpolate)."""
    f_pano = pano.width / (2 * np.pi)
    s = f_pano / max(view.fx, view.fy)
    if s >= 0.9:
        return view
    return view.scaled(max(8, int(round(view.width * s))), max(8, int(round(view.height * s))))


# ---------------------------------------------------------------------------- the re-ranker
class FaceReranker:
    """Prepares queries and scores candidate panoramas for one matcher and configuration."""

    def __init__(self, matcher: Matcher | str = "sift", config: FineConfig = FineConfig(), *,
                 max_size: int = 1024, max_keypoints: int = 2048) -> None:
        self.matcher = create(matcher, max_size=max_size, max_keypoints=max_keypoints) if isinstance(matcher, str) \
            else matcher
        self.config = config
        self._samplers: dict[str, FaceSampler] = {}
        self._cache: OrderedDict[tuple, Features] = OrderedDict()  # (candidate, face) -> features
        self._rings: OrderedDict[tuple, object] = OrderedDict()  # candidate -> RingIndex of its ring

    def sampler(self, camera: Camera) -> FaceSampler:
        key = camera.to_colmap()
        if key not in self._samplers:
            self._samplers[key] = FaceSampler(camera, self.config.faces)
        return self._samplers[key]

    def _extract(self, image: np.ndarray) -> Features:
        f = self.matcher.extract(image)
        b = self.config.keypoint_budget
        if b is not None and len(f) > b:
            f = f.select(np.sort(np.argsort(-f.scores, kind="stable")[:b]))
        return f

    # ------------------------------------------------------------------ queries
    def prepare_panorama(self, image: np.ndarray, camera: Camera) -> QueryViews:
        t0 = time.perf_counter()
        s = self.sampler(camera)
        faces = s.faces()
        views = [QueryView(im, f.camera, f.cam_from_pano, self._extract(im), f.yaw_deg)
                 for f, im in zip(faces, s.resample(image, faces))]
        return self._with_ring(QueryViews("panorama", views, image, camera), t0)

    def _with_ring(self, q: QueryViews, t0: float) -> QueryViews:
        if self.config.yaw_mode == "correlate" and q.image is not None:
            from meshloc.indoor.rings import query_ring

            q._ring = query_ring(self._ring_spec(), q.image, q.camera)
        q.extract_s = time.perf_counter() - t0
        return q

    def prepare_pinhole(self, image: np.ndarray, camera: Camera) -> QueryViews:
        t0 = time.perf_counter()
        image, pin = camera.undistort_image(image)
        view = QueryView(image, pin, Pose.identity(), self._extract(image))
        return self._with_ring(QueryViews("pinhole", [view], image, pin), t0)

    def prepare_rig(self, images: Sequence[np.ndarray], cameras: Sequence[Camera],
                    cams_from_rig: Sequence[Pose]) -> QueryViews:
        if not (len(images) == len(cameras) == len(cams_from_rig)) or not images:
            raise FineError("a rig needs one camera and one cam_from_rig pose per image (and at least one image)")
        t0 = time.perf_counter()
        views = []
        for im, cam, T in zip(images, cameras, cams_from_rig):
            im, pin = cam.undistort_image(im)
            views.append(QueryView(im, pin, T, self._extract(im), face_from_rotation(pin, T.R).yaw_deg))
        return QueryViews("rig", views, None, None, time.perf_counter() - t0)

    def prepare(self, image: np.ndarray, camera: Camera) -> QueryViews:
        return self.prepare_panorama(image, camera) if camera.is_panorama else self.prepare_pinhole(image, camera)

    # ------------------------------------------------------------------ scoring
    def _verify(self, fq: Features, fd: Features) -> tuple[Matches, int]:
        m = self.matcher.match_features(fq, fd)
        if len(m) < MIN_F_MATCHES:
            return m, 0
        # threshold at matching resolution -> pixels of the coarser of the two images
        s = max(max(fq.extra.get("scale", (1.0, 1.0))), max(fd.extra.get("scale", (1.0, 1.0))))
        return m, verified_count(m.kpts0, m.kpts1, self.config.epipolar_px * s, self.config.seed)

    def _face_features(self, db_id: int, image: np.ndarray, camera: Camera, faces: list[Face]) -> list[Features]:
        """Features of the candidate's ``faces`` (resampled once; cached per candidate and face)."""
        keys = [(db_id, camera.to_colmap(), f.camera.to_colmap(), tuple(np.round(f.cam_from_pano.R, 6).ravel()))
                for f in faces]
        have = {k: self._cache[k] for k in keys if db_id >= 0 and k in self._cache}
        missing = [(k, f) for k, f in zip(keys, faces) if k not in have]
        uniq = list({k: f for k, f in missing}.items())
        if uniq:
            ims = self.sampler(camera).resample(image, [f for _, f in uniq])
            for (k, _), im in zip(uniq, ims):
                have[k] = self._extract(im)
                if db_id >= 0 and self.config.feature_cache > 0:
                    self._cache[k] = have[k]
            limit = self.config.feature_cache * max(1, self.config.faces.n)
            while len(self._cache) > limit:
                self._cache.popitem(last=False)
        for k in keys:
            if k in self._cache:
                self._cache.move_to_end(k)
        return [have[k] for k in keys]

    def estimate_yaw_offsets(self, query: QueryViews, image: np.ndarray, camera: Camera,
                             db_id: int = -1) -> list[float]:
        """Per query view, candidate longitude minus query-rig longitude of the same direction,
        from the masked circular correlation of column rings (:mod:`meshloc.indoor.rings`)."""
        from meshloc.indoor.rings import RingIndex, find_peaks, query_ring

        spec = self._ring_spec()
        key = (db_id, camera.to_colmap())
        index = self._rings.get(key) if db_id >= 0 else None
        if index is None:
            index = RingIndex(query_ring(spec, image, camera).values[None])
            if db_id >= 0 and self.config.ring_cache > 0:
                self._rings[key] = index
                while len(self._rings) > self.config.ring_cache:
                    self._rings.popitem(last=False)

        def offset(ring, view_yaw: float) -> float:
            # score[s]: query column w against candidate column w + s; a ring's column 0 is
            # its image's optical axis, at ``view_yaw`` in the query rig
            peak = find_peaks(index.correlate(ring.values, ring.mask), per_row=1)[0]
            return (peak.shift * spec.degrees_per_column - view_yaw) % 360.0

        if query.image is not None:  # panorama or one pinhole image: one ring for the whole query
            if query._ring is None:
                query._ring = query_ring(spec, query.image, query.camera)
            return [offset(query._ring, 0.0)] * len(query.views)
        return [offset(query_ring(spec, v.image, v.camera), v.yaw_deg) for v in query.views]

    def precompute_rings(self, database: PanoramaDatabase) -> None:
        """Compute every database panorama's ring now (yaw_mode="correlate"), as a map build would."""
        from meshloc.indoor.rings import RingIndex, query_ring

        spec = self._ring_spec()
        for i in range(len(database)):
            key = (i, database.camera.to_colmap())
            if key not in self._rings:
                self._rings[key] = RingIndex(query_ring(spec, database.image(i), database.camera).values[None])

    def _ring_spec(self):
        from meshloc.indoor.rings import RingSpec

        return RingSpec(width=self.config.ring_width, columns=self.config.ring_columns, bands=8, features="stats",
                        label_weight=0.0)

    def score(self, query: QueryViews, image: np.ndarray, camera: Camera, db_id: int = -1,
              coarse_rank: int = 0, coarse_score: float = float("nan")) -> CandidateScore:
        """Match the query against one candidate panorama (``image``, EQUIRECTANGULAR ``camera``).

        Query view v looks at longitude yaw_v of the query rig; for a rig yaw offset o it
        pairs with the candidate face of the view's own camera at longitude yaw_v + o (for a
        panorama query these are exactly the candidate's layout faces). ``shifts`` tries the
        n offsets k * 360 / n and keeps the best sum, ``correlate`` uses the estimated one.
        """
        t0 = time.perf_counter()
        cfg = self.config
        n_views = len(query.views)
        if cfg.yaw_mode == "correlate":
            offsets = [[o] for o in self.estimate_yaw_offsets(query, image, camera, db_id)]
        elif cfg.yaw_mode == "none":
            offsets = [[0.0]] * n_views
        else:
            offsets = [list(np.arange(cfg.faces.n) * 360.0 / cfg.faces.n)] * n_views
        # the view's orientation in the query rig, turned by the offset about the vertical
        faces = [[face_from_rotation(face_camera(v.camera, camera), v.cam_from_rig.R @ yaw_rotation(o).T, j)
                  for j, o in enumerate(offs)] for v, offs in zip(query.views, offsets)]
        feats = self._face_features(db_id, image, camera, [f for row in faces for f in row])
        table, k = [], 0
        for i, (v, row) in enumerate(zip(query.views, faces)):
            table.append([FacePair(i, f, *self._verify(v.features, feats[k + j])) for j, f in enumerate(row)])
            k += len(row)
        totals = np.sum([[p.n_inliers for p in row] for row in table], axis=0)  # per offset (shifts)
        s = int(np.argmax(totals))  # ties: the smallest offset
        pairs = [row[s] for row in table]
        n_inl = sum(p.n_inliers for p in pairs)
        return CandidateScore(int(db_id), int(coarse_rank), float(coarse_score), int(n_inl),
                              int(sum(p.n_matches for p in pairs)), float(offsets[0][s]), pairs,
                              time.perf_counter() - t0)

    def rerank(self, query: QueryViews, coarse: CoarseResult, database: PanoramaDatabase,
               top_k: int | None = None) -> FineResult:
        """Score the first ``top_k`` (default: all) coarse candidates; best first."""
        ids = coarse.ids if top_k is None else coarse.ids[:top_k]
        t0 = time.perf_counter()
        cands = [self.score(query, database.image(i), database.camera, int(i), r, float(coarse.scores[r]))
                 for r, i in enumerate(ids)]
        m = self.config.min_inliers
        order = sorted(range(len(cands)), key=lambda j: (-(cands[j].n_inliers if cands[j].n_inliers >= m else 0), j))
        return FineResult([cands[j] for j in order], {"fine": time.perf_counter() - t0})
