"""Work shared by the runs of an ablation grid: caching wrappers around the localizer's parts.

Every run gets its own :class:`~meshloc.localization.localizer.Localizer`, built from the
same loaded parts wrapped here: :class:`CachedDescriptor`, :class:`CachedIndex`,
:class:`CachedRenderer`, :class:`CachedMatcher` and, as its map-view feature source,
:class:`SharedViewFeatures`. They all draw on one :class:`SharedWork`:

- per query (until :meth:`SharedWork.start_query`): the global descriptor, the retrieval
  list (searched once at the longest k of the grid), the query's local features per matcher,
  refinement renders (same camera and pose) and matches;
- across queries, in bounded LRUs: LFr candidate renders (shared by all matchers), their
  label images (for the runs with a semantic policy) and their features per matcher (and per
  policy: the features less the keypoints on dropped classes).

Timings stay those of a standalone run: a cache hit charges the run (its :class:`Account`)
the seconds the first computation took, to the stage that would have spent them; a run never
pays for what its own standalone localizer would have cached itself (a view it re-ranked for
an earlier query).
"""

from __future__ import annotations

import dataclasses
import hashlib
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from meshloc.datasets.results import QueryResult
from meshloc.geometry.semantics import LabelPolicy, keypoint_labels
from meshloc.localization.strategies import NEEDS_LFR
from renderers import LRUCache


def content_key(a: np.ndarray) -> bytes:
    """A digest of an array's shape, dtype and bytes (1 MB hashes in about a millisecond)."""
    a = np.ascontiguousarray(a)
    h = hashlib.blake2b(digest_size=16)
    h.update(repr((a.shape, a.dtype.str)).encode())
    h.update(memoryview(a).cast("B"))
    return h.digest()


@dataclass
class Account:
    """The seconds cache hits saved one run on one query, to charge back (see the module notes)."""

    strategy: str
    phase: str = "init"  # becomes "refine" at the first refinement render
    stages: dict[str, float] = field(default_factory=dict)
    init_s: float = 0.0
    refine_s: float = 0.0

    def charge(self, stage: str, seconds: float, phase: str | None = None) -> None:
        self.stages[stage] = self.stages.get(stage, 0.0) + seconds
        if (phase or self.phase) == "init":
            self.init_s += seconds
        else:
            self.refine_s += seconds

    def apply(self, r: QueryResult) -> QueryResult:
        if not self.stages:
            return r
        times = dict(r.times)
        for k, v in self.stages.items():
            times[k] = times.get(k, 0.0) + v
        return dataclasses.replace(
            r, times=times,
            t_init_s=None if r.t_init_s is None else r.t_init_s + self.init_s,
            t_refine_s=None if r.t_refine_s is None else r.t_refine_s + self.refine_s)


class SharedWork:
    """The caches of a grid, the account of the run in progress, and counters of the work done."""

    def __init__(self, map_folder: Any, renderer: Any, view_image_cache: int = 64, search_k: int = 1) -> None:
        self.map = map_folder
        self.renderer = renderer  # the real one (views are rendered with the map's camera)
        self.counts: Counter[str] = Counter()  # "describe", "search", "view_render", "extract", ... (computed)
        self.hits: Counter[str] = Counter()  # the same keys: served from a cache
        self.account: Account | None = None
        self.search_k = search_k  # the longest retrieval list of the grid
        self._query: dict[Any, Any] = {}
        self._render_rgbs: list[np.ndarray] = []  # images of this query's refinement renders
        self._view_images: LRUCache[int, np.ndarray] = LRUCache(view_image_cache)
        self._view_render_s: dict[int, float] = {}
        self._view_labels: LRUCache[int, tuple[Any, float]] = LRUCache(view_image_cache)
        self._view_feats: dict[Any, LRUCache[int, tuple[Any, float]]] = {}

    # ------------------------------------------------------------------ bookkeeping
    def start_query(self) -> None:
        self._query.clear()
        self._render_rgbs.clear()

    def charge(self, stage: str, seconds: float, phase: str | None = None) -> None:
        if self.account is not None:
            self.account.charge(stage, seconds, phase)

    def is_render_image(self, image: np.ndarray) -> bool:
        return any(image is rgb for rgb in self._render_rgbs)

    def note_render(self, rgb: np.ndarray) -> None:
        self._render_rgbs.append(rgb)

    def cached(self, kind: str, key: Any, compute: Callable[[], Any], stage: str | None,
               phase: str | None = None) -> Any:
        """``compute()`` once per query for ``key``; a hit charges its seconds to ``stage``."""
        k = (kind, key)
        hit = self._query.get(k)
        if hit is not None:
            self.hits[kind] += 1
            if stage is not None:
                self.charge(stage, hit[1], phase)
            return hit[0]
        t0 = time.perf_counter()
        value = compute()
        self._query[k] = (value, time.perf_counter() - t0)
        self.counts[kind] += 1
        return value

    # ------------------------------------------------------------------ views (LFr candidates)
    def view_image(self, view_id: int) -> tuple[np.ndarray, bool]:
        """(RGB of map view ``view_id``, whether it came from this cache)."""
        img = self._view_images.get_recent(view_id)
        if img is not None:
            self.hits["view_render"] += 1
            return img, True
        t0 = time.perf_counter()
        img = self.map.cached_render(view_id)
        if img is None:
            res = self.renderer.render(self.map.camera, self.map.view_pose(view_id))
            img = res.rgb
            self._view_labels.put(view_id, (res.label, 0.0))  # came with the render: nothing more to charge
        self._view_render_s[view_id] = time.perf_counter() - t0
        self.counts["view_render"] += 1
        self._view_images.put(view_id, img)
        return img, False

    def view_label(self, view_id: int) -> tuple[Any, float]:
        """(label image of map view ``view_id`` or None, the seconds it cost): from the view's
        render, or from a render of its own when the RGB was a kept render."""
        entry = self._view_labels.get_recent(view_id)
        if entry is not None:
            self.hits["view_label"] += 1
            return entry
        t0 = time.perf_counter()
        label = self.renderer.render(self.map.camera, self.map.view_pose(view_id)).label
        entry = (label, time.perf_counter() - t0)
        self.counts["view_label"] += 1
        self._view_labels.put(view_id, entry)
        return entry

    def policy_view_features(self, matcher_name: str, matcher: Any, view_id: int, own_hit: bool, cache_size: int,
                             policy: LabelPolicy) -> Any:
        """:meth:`view_features` less the keypoints ``policy`` drops, shared by the runs with that policy."""
        if not policy.active:
            return self.view_features(matcher_name, matcher, view_id, own_hit, cache_size)
        store = self._view_feats.setdefault((matcher_name, policy.drop_ids), LRUCache(cache_size))
        entry = store.get_recent(view_id)
        if entry is not None:
            self.hits["view_select"] += 1
            if not own_hit:
                self.charge("lfr", entry[1], "init")
            return entry[0]
        f = self.view_features(matcher_name, matcher, view_id, own_hit, cache_size)
        label, label_s = self.view_label(view_id)
        sel = f if label is None else f.select(policy.keep(keypoint_labels(f.keypoints, label)))
        extract_s = self._view_feats[matcher_name].get_recent(view_id)[1]
        store.put(view_id, (sel, self._view_render_s.get(view_id, 0.0) + extract_s + label_s))
        return sel

    def view_features(self, matcher_name: str, matcher: Any, view_id: int, own_hit: bool, cache_size: int) -> Any:
        """Features of a map view for a matcher, shared by the runs with that matcher; ``own_hit``:
        the asking run would have had them in its own cache (nothing to charge)."""
        store = self._view_feats.setdefault(matcher_name, LRUCache(cache_size))
        entry = store.get_recent(view_id)
        if entry is not None:
            self.hits["view_extract"] += 1
            if not own_hit:
                self.charge("lfr", self._view_render_s.get(view_id, 0.0) + entry[1], "init")
            return entry[0]
        img, img_hit = self.view_image(view_id)
        t0 = time.perf_counter()
        f = matcher.extract(img)
        store.put(view_id, (f, time.perf_counter() - t0))
        self.counts["view_extract"] += 1
        if img_hit and not own_hit:
            self.charge("lfr", self._view_render_s.get(view_id, 0.0), "init")
        return f


class SharedViewFeatures:
    """One run's map-view feature source (see :mod:`meshloc.localization.view_features`),
    served by :class:`SharedWork`; remembers which views the run itself asked for."""

    def __init__(self, work: SharedWork, matcher_name: str, matcher: Any, cache_size: int,
                 policy: LabelPolicy = LabelPolicy()) -> None:
        self.work, self.matcher_name, self.matcher, self.cache_size = work, matcher_name, matcher, cache_size
        self.policy = policy
        self._seen: LRUCache[int, None] = LRUCache(cache_size)  # this run's own LRU, as a standalone one keeps

    def __call__(self, view_id: int) -> Any:
        view_id = int(view_id)
        own_hit = view_id in self._seen
        self._seen.put(view_id, None)
        return self.work.policy_view_features(self.matcher_name, self.matcher, view_id, own_hit, self.cache_size,
                                              self.policy)


# ---------------------------------------------------------------------------- wrappers
class Wrapper:
    """Delegates every attribute it does not define to the wrapped part."""

    def __init__(self, inner: Any, work: SharedWork) -> None:
        self.inner = inner
        self.work = work

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)


class CachedDescriptor(Wrapper):
    def describe(self, images: Sequence[np.ndarray]) -> np.ndarray:
        key = tuple(content_key(im) for im in images)
        return self.work.cached("describe", key, lambda: self.inner.describe(images), "describe", "init")


class CachedIndex(Wrapper):
    """One search per query, at the longest list any run asks for; shorter lists are its prefix
    (FAISS returns the top-k sorted by score)."""

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        q = np.ascontiguousarray(queries, np.float32)
        k_search = max(int(k), self.work.search_k)
        scores, ids = self.work.cached("search", (content_key(q), k_search),
                                       lambda: self.inner.search(q, k_search), "retrieve", "init")
        return scores[:, :k], ids[:, :k]


class CachedRenderer(Wrapper):
    """Refinement renders: the same (camera, pose) gives the same render, shared by runs."""

    def render(self, camera: Any, pose: Any) -> Any:
        if self.work.account is not None:
            self.work.account.phase = "refine"
        key = (camera.to_colmap(), np.asarray(pose.R, np.float64).tobytes(), np.asarray(pose.t, np.float64).tobytes())

        def compute():
            res = self.inner.render(camera, pose)
            self.work.note_render(res.rgb)
            return res

        return self.work.cached("render", key, compute, "render")

    def close(self) -> None:
        """The real renderer belongs to the grid, not to one run."""


class CachedMatcher(Wrapper):
    """Query and render features, and matches, shared by the runs that use this matcher."""

    def __init__(self, inner: Any, work: SharedWork, strategy: str) -> None:
        super().__init__(inner, work)
        # the query image is extracted in the initialization by LFr strategies, else by the refinement
        self._query_phase = "init" if strategy in NEEDS_LFR else "refine"

    def extract(self, image: np.ndarray, mask: np.ndarray | None = None) -> Any:
        work = self.work
        if work.is_render_image(image):
            stage, phase = "match", "refine"  # refine_pose times the render's extraction as "match"
        else:
            stage, phase = "extract", self._query_phase
        key = (id(self.inner), content_key(image), None if mask is None else content_key(mask))
        return work.cached("extract", key, lambda: self.inner.extract(image, mask), stage, phase)

    def _match_stage(self) -> str:
        """The stage a match is charged to: LFr during initialization, else the refinement's match."""
        account = self.work.account
        return "lfr" if account is None or account.phase == "init" else "match"

    def match_features(self, f0: Any, f1: Any) -> Any:
        # the cached value keeps f0 and f1 alive, so their ids cannot be reused meanwhile
        value = self.work.cached("match", (id(self.inner), id(f0), id(f1)),
                                 lambda: (self.inner.match_features(f0, f1), f0, f1), self._match_stage())
        return value[0]

    def match_cheap(self, f0: Any, f1: Any) -> Any:
        """The cheap match (LFr's ranking, verification's re-render), cached and charged like the full
        one (an override, else ``__getattr__`` would hand the runs the inner matcher's uncached, untimed call)."""
        if not self.inner.has_cheap_match:
            return self.match_features(f0, f1)
        value = self.work.cached("match_cheap", (id(self.inner), id(f0), id(f1)),
                                 lambda: (self.inner.match_cheap(f0, f1), f0, f1), self._match_stage())
        return value[0]
