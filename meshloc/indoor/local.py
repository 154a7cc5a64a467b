"""Local-feature retrieval indoors: XFeat features of perspective views stored at every place.

At build time every database place gets ``yaws`` level perspective views (the query's field
of view, evenly spaced yaws) rendered from the textured mesh, and each view keeps the
descriptors of its ``max_keypoints`` strongest XFeat keypoints (:class:`LocalViews`). A
query is ranked against every stored view by the number of *mutual* nearest neighbours
with a cosine above ``min_cossim`` (:func:`mutual_counts`): the outdoor LFr from the map
store, over all views at once, with no render and no extraction per candidate.

Why: the rings' colour and edge statistics put a hypothesis within 50 cm / 10 deg in the
top 16 for about half of the ZInD crops; the mesh is textured from real photos of the
room, so local features match across the real-to-rendered gap where the pooled statistics
do not (README: the variants table). The views' hypotheses (place, view yaw) go to the
PnP verification together with the rings' (:func:`merge_hypotheses`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.indoor.rerank import Hypothesis

CHUNK_VIEWS = 128  # views scored per matrix product (bounds the similarity block's memory)


@dataclass(frozen=True)
class LocalViews:
    """The stored perspective views' layout and their features."""

    yaws: int = 8  # evenly spaced, level, at every place
    width: int = 320
    height: int = 240
    fov_deg: float = 90.0
    matcher: str = "xfeat"  # the feature family (its descriptors must be what the query gets)
    max_keypoints: int = 256  # per view, strongest first
    min_cossim: float = 0.82  # a mutual nearest neighbour counts above this cosine
    # two stages (rank_views): every view's strongest coarse_keypoints against the query's strongest
    # coarse_query, then the shortlist's views in full with the query's 512 strongest (on ZInD seed 1,
    # 2 crops, a sweep: the true place among the first 5 distinct ones for 0.81-0.83 of the textured
    # crops whether the coarse stage keeps 32 or 64 keypoints and the fine one 512 or 1024; every view
    # in full took 3.5 s a query, this 0.2 s)
    coarse_keypoints: int = 32
    coarse_query: int = 256
    shortlist: int = 64

    def __post_init__(self) -> None:
        if self.yaws < 1 or self.width < 16 or self.height < 16 or not 1 <= self.fov_deg < 179 \
                or self.max_keypoints < 1 or not -1 <= self.min_cossim < 1 \
                or not 1 <= self.coarse_keypoints <= self.max_keypoints or self.coarse_query < 1 or self.shortlist < 1:
            raise ValueError(f"LocalViews: need yaws >= 1, width/height >= 16, fov in [1, 179), "
                             f"1 <= coarse_keypoints <= max_keypoints, coarse_query and shortlist >= 1, "
                             f"min_cossim in [-1, 1); got {self}")

    @property
    def camera(self) -> Camera:
        return Camera.from_fov(self.width, self.height, self.fov_deg)

    def yaw_deg(self, k: int | np.ndarray):
        return np.asarray(k) * (360.0 / self.yaws)

    def extractor(self):
        from meshloc import features

        return features.create(self.matcher, max_size=max(self.width, self.height), max_keypoints=self.max_keypoints)


def build_local_views(renderer, positions: np.ndarray, spec: LocalViews, extractor=None,
                      progress: Callable[[int, int], None] | None = None) -> tuple[np.ndarray, dict[str, float]]:
    """(P * yaws, max_keypoints, D) float16 descriptors (zero rows where a view has fewer
    keypoints; row ``p * yaws + k`` is place p at yaw k) and the timings."""
    extractor = extractor or spec.extractor()
    cam = spec.camera
    out: np.ndarray | None = None
    t_render = t_extract = 0.0
    n = len(positions) * spec.yaws
    for p, pos in enumerate(positions):
        for k in range(spec.yaws):
            t0 = time.perf_counter()
            rgb = renderer.render(cam, Pose.from_yaw_pitch(pos, float(spec.yaw_deg(k)))).rgb
            t1 = time.perf_counter()
            d = extractor.extract(rgb).descriptors_numpy()[:spec.max_keypoints]
            t_extract += time.perf_counter() - t1
            t_render += t1 - t0
            if out is None:
                out = np.zeros((n, spec.max_keypoints, d.shape[1]), np.float16)
            out[p * spec.yaws + k, :len(d)] = d
        if progress is not None:
            progress(p + 1, len(positions))
    if out is None:
        raise ValueError("no places to build local views at")
    return out, {"render": t_render, "extract": t_extract}


def mutual_counts(query: np.ndarray, bank, min_cossim: float, chunk: int = CHUNK_VIEWS) -> np.ndarray:
    """(V,) number of mutual nearest neighbours between the query's descriptors (N, D) and each
    view's (``bank``: (V, K, D), zero rows for padding) with a cosine above ``min_cossim``."""
    import torch

    q = torch.as_tensor(np.ascontiguousarray(query, np.float32))
    b = bank if isinstance(bank, torch.Tensor) else torch.as_tensor(np.asarray(bank, np.float32))
    n = len(q)
    if n == 0:
        return np.zeros(len(b), np.int64)
    ar = torch.arange(n)[None]
    out = []
    with torch.inference_mode():
        for v0 in range(0, len(b), chunk):
            s = torch.matmul(b[v0:v0 + chunk], q.T)  # (v, K, N)
            best_q_val, best_q = s.max(dim=2)  # each view keypoint's nearest query keypoint
            best_k = s.argmax(dim=1)  # (v, N): each query keypoint's nearest view keypoint
            back = torch.gather(best_q, 1, best_k)  # the view keypoint's choice, seen from the query
            val = torch.gather(best_q_val, 1, best_k)
            out.append(((back == ar) & (val > min_cossim)).sum(dim=1).numpy())
    return np.concatenate(out).astype(np.int64)


def rank_views(query: np.ndarray, bank, spec: LocalViews) -> np.ndarray:
    """(V,) mutual-NN counts of the shortlisted views (-1 for the others); ``query``: (N, D)
    descriptors, strongest first. The coarse stage ranks every view by its strongest
    ``coarse_keypoints`` against the query's strongest ``coarse_query``; the ``shortlist`` best
    are counted again with all of their keypoints and the whole query."""
    import torch

    b = bank if isinstance(bank, torch.Tensor) else torch.as_tensor(np.asarray(bank, np.float32))
    if spec.shortlist >= len(b):
        return mutual_counts(query, b, spec.min_cossim)
    coarse = mutual_counts(query[:spec.coarse_query], b[:, :spec.coarse_keypoints], spec.min_cossim)
    cand = np.argsort(-coarse, kind="stable")[:spec.shortlist]
    out = np.full(len(b), -1, np.int64)
    out[cand] = mutual_counts(query, b[torch.from_numpy(cand)], spec.min_cossim)
    return out


def local_hypotheses(counts: np.ndarray, positions: np.ndarray, room_ids: Sequence[str], spec: LocalViews,
                     top_k: int) -> list[Hypothesis]:
    """The ``top_k`` views with the most mutual matches as hypotheses (place, view yaw; score = count)."""
    order = np.argsort(-counts, kind="stable")[:top_k]
    return [Hypothesis(int(v // spec.yaws), positions[v // spec.yaws], float(spec.yaw_deg(v % spec.yaws)),
                       float(counts[v]), room_ids[v // spec.yaws]) for v in order]


MERGES = ("interleave", "local-first")


def merge_hypotheses(local: Sequence[Hypothesis], rings: Sequence[Hypothesis],
                     how: str = "interleave") -> list[Hypothesis]:
    """The order the verification tries places in: ``"interleave"`` alternates the two lists (local
    first), so that neither source's best places are pushed out of the few tried when the other
    misses; ``"local-first"`` puts every local hypothesis before the rings'."""
    if how == "local-first":
        return [*local, *rings]
    if how != "interleave":
        raise ValueError(f"unknown merge {how!r}; expected one of {', '.join(MERGES)}")
    out: list[Hypothesis] = []
    for k in range(max(len(local), len(rings))):
        out += [h[k] for h in (local, rings) if k < len(h)]
    return out
