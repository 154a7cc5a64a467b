"""Initialization stages: global retrieval (GFr), spatial nearest neighbours around the prior
(SNN), SNN re-ranking of a retrieval list (SNNr) and local-feature re-ranking (LFr).

The four strategies of the localizer chain them (see :data:`STRATEGIES`):

- ``gfr``: retrieval top-1.
- ``gfr-lfr``: retrieval top-k, re-ranked by LFr.
- ``snn-lfr``: every view within 5 m of the prior (10 m, then 20 m while none is found), LFr.
- ``gfr-snnr-lfr``: retrieval top-50, the 10 nearest to the prior kept, LFr.
- ``oracle``: no initialization search, the refinement starts at the ground-truth pose
  (ablations: an upper bound of what refinement can do).

LFr ranks by the matcher's full match (e.g. LighterGlue) on every candidate, or (``lfr_cheap``,
the default) by its cheap match (mutual nearest neighbours) with the full match counting only
the ``lfr_confirm`` best of that ranking.

Functions here are plain array code so they can be tested without a map.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np

from meshloc.features import Features, Matcher, Matches

STRATEGIES = ("gfr", "gfr-lfr", "snn-lfr", "gfr-snnr-lfr", "oracle")
NEEDS_PRIOR = frozenset({"snn-lfr", "gfr-snnr-lfr"})
NEEDS_RETRIEVAL = frozenset({"gfr", "gfr-lfr", "gfr-snnr-lfr"})
NEEDS_LFR = frozenset({"gfr-lfr", "snn-lfr", "gfr-snnr-lfr"})
NEEDS_GT = frozenset({"oracle"})


def snn_candidates(radius_fn: Callable[[np.ndarray, float], np.ndarray], prior_xy: np.ndarray,
                   radii: Sequence[float], max_candidates: int | None = None) -> tuple[np.ndarray, float | None]:
    """Views within the first radius that holds any (ids sorted by distance), and that radius.

    ``radius_fn(xy, r)`` is :meth:`SpatialIndex.radius`. Returns an empty array and None when
    even the largest radius holds no view. ``max_candidates`` keeps the nearest ones.
    """
    for r in radii:
        ids = np.asarray(radius_fn(np.asarray(prior_xy, np.float64), float(r)), dtype=np.int64)
        if len(ids):
            return (ids if max_candidates is None else ids[:max_candidates]), float(r)
    return np.zeros(0, np.int64), None


def snn_rerank(ids: np.ndarray, views_xy: np.ndarray, prior_xy: np.ndarray, keep: int,
               max_dist: float | None = None) -> np.ndarray:
    """The ``keep`` of ``ids`` nearest to the prior (stable: retrieval order breaks ties),
    dropping views farther than ``max_dist`` from it."""
    ids = np.asarray(ids, dtype=np.int64)
    ids = ids[ids >= 0]  # FAISS pads with -1
    if not len(ids):
        return ids
    d = np.linalg.norm(views_xy[ids] - np.asarray(prior_xy, np.float64)[None, :2], axis=1)
    order = np.argsort(d, kind="stable")
    if max_dist is not None:
        order = order[d[order] <= max_dist]
    return ids[order[:keep]]


@dataclass(frozen=True)
class LfrScore:
    view_id: int
    n_matches: int  # matches of the matcher
    n_verified: int  # of those, inliers of a fundamental matrix (== n_matches without verification)
    full: bool = True  # counted with the full matcher (False: the cheap ranking match)
    matches: Matches | None = field(default=None, compare=False, repr=False)  # the full matcher's, kept for refinement


def verified_count(kpts0: np.ndarray, kpts1: np.ndarray, threshold_px: float, seed: int = 0) -> int:
    """Inliers of a fundamental matrix fitted by MAGSAC++ (OpenCV USAC); 0 below 8 matches.

    Mutual-NN matchers let through scattered wrong matches; counting only those that agree
    with one epipolar geometry makes LFr prefer views that actually see the same scene.
    """
    import cv2

    if len(kpts0) < 8:
        return 0
    params = cv2.UsacParams()
    params.threshold = float(threshold_px)
    params.confidence = 0.999
    params.maxIterations = 2000
    params.score = cv2.SCORE_METHOD_MAGSAC
    params.loMethod = cv2.LOCAL_OPTIM_SIGMA
    params.sampler = cv2.SAMPLING_UNIFORM
    params.randomGeneratorState = int(seed)
    params.isParallel = False
    try:
        F, mask = cv2.findFundamentalMat(np.ascontiguousarray(kpts0 - 0.5, np.float64),
                                         np.ascontiguousarray(kpts1 - 0.5, np.float64), params)
    except cv2.error:
        return 0
    return 0 if F is None or mask is None else int(mask.sum())


def lfr_scores(query_features: Features, ids: Sequence[int], view_features: Callable[[int], Features],
               matcher: Matcher, verify: bool = True, threshold_px: float = 3.0, cheap: bool = False,
               confirm: int = 3) -> list[LfrScore]:
    """Match the query against each candidate view and count the (verified) matches.

    ``threshold_px`` is the epipolar threshold at matching resolution; it is scaled to the
    coarser original image of each pair. ``cheap`` (for a matcher that ``has_cheap_match``): rank
    every candidate with :meth:`Matcher.match_cheap`, then count the ``confirm`` best of that ranking again with the
    full matcher (:func:`best_lfr` prefers those). The full matcher's matches are kept on their
    scores, so the refinement's first round need not match the chosen view again.
    """
    def score(i: int, full: bool) -> LfrScore:
        f = view_features(int(i))
        m = (matcher.match_features if full else matcher.match_cheap)(query_features, f)
        n_ver = len(m)
        if verify:
            s = max(max(query_features.extra.get("scale", (1.0, 1.0))), max(f.extra.get("scale", (1.0, 1.0))))
            n_ver = verified_count(m.kpts0, m.kpts1, threshold_px * s)
        return LfrScore(int(i), len(m), n_ver, full, m if full else None)

    cheap = cheap and matcher.has_cheap_match  # else the full match on every candidate
    out = [score(i, not cheap) for i in ids]
    if cheap:
        for j in sorted(range(len(out)), key=lambda j: _rank_key(out, j), reverse=True)[:max(confirm, 1)]:
            out[j] = score(out[j].view_id, True)
    return out


def _rank_key(scores: Sequence[LfrScore], j: int) -> tuple:
    return scores[j].full, scores[j].n_verified, scores[j].n_matches, -j


def best_lfr(scores: Sequence[LfrScore]) -> LfrScore | None:
    """The candidate with the most verified matches (those of the full matcher before cheap
    counts, then more raw matches, then the earlier in the list)."""
    if not scores:
        return None
    return scores[max(range(len(scores)), key=lambda j: _rank_key(scores, j))]


def yaw_difference_deg(a, b) -> np.ndarray:
    """Absolute difference of azimuths in degrees, in [0, 180]."""
    d = np.mod(np.asarray(a, np.float64) - np.asarray(b, np.float64), 360.0)
    return np.minimum(d, 360.0 - d)


def views_near(views_xyz: np.ndarray, views_yaw: np.ndarray, ids: np.ndarray, center: np.ndarray,
               yaw_deg: float, dist_m: float, yaw_tol_deg: float = 45.0) -> bool:
    """Whether any of ``ids`` is within ``dist_m`` (3D) of ``center`` and ``yaw_tol_deg`` of its yaw."""
    ids = np.asarray(ids, dtype=np.int64)
    ids = ids[ids >= 0]
    if not len(ids):
        return False
    d = np.linalg.norm(views_xyz[ids] - center[None], axis=1)
    dy = yaw_difference_deg(views_yaw[ids], yaw_deg)
    return bool(np.any((d <= dist_m) & (dy <= yaw_tol_deg)))
