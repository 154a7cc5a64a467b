"""Local features of map views, as LFr asks for them: a component the Localizer is given.

:class:`ViewFeatures` extracts a view's features from the map's kept render, or from a
re-render at the view's pose, and keeps the last ``cache_size`` in an LRU. Anything with
the same call signature (``view_id -> Features``) can stand in for it (the ablation shares
one across its runs).
"""

from __future__ import annotations

from typing import Any, Protocol

from meshloc.features import Features, Matcher
from renderers import LRUCache


class ViewFeatureSource(Protocol):
    def __call__(self, view_id: int) -> Features: ...


class ViewFeatures:
    """Features of map views for one matcher, extracted on demand and kept in a bounded cache."""

    def __init__(self, map_folder: Any, renderer: Any, matcher: Matcher, cache_size: int = 256) -> None:
        self.map = map_folder
        self.renderer = renderer
        self.matcher = matcher
        self._cache: LRUCache[int, Features] = LRUCache(cache_size)

    def image(self, view_id: int):
        """The view's RGB: its kept render, or a render at its pose with the map's camera."""
        img = self.map.cached_render(view_id)
        if img is None:
            img = self.renderer.render(self.map.camera, self.map.view_pose(view_id)).rgb
        return img

    def __call__(self, view_id: int) -> Features:
        return self._cache.get_or_make(int(view_id), lambda: self.matcher.extract(self.image(int(view_id))))


def downscaled_size(width: int, height: int, max_size: int) -> tuple[tuple[int, int], tuple[float, float]]:
    """((w, h) the matcher sees, (sx, sy) original per seen pixel), as Matcher.extract downscales."""
    s = min(1.0, max_size / max(width, height))
    if s == 1.0:
        return (width, height), (1.0, 1.0)
    ws, hs = max(1, round(width * s)), max(1, round(height * s))
    return (ws, hs), (width / ws, height / hs)


class StoredViewFeatures:
    """Map-view features read from the map's feature store (no render, no extraction).

    The store's family must be the matcher's (:attr:`meshloc.features.Matcher.family`); its
    features are rebuilt as the matcher keeps them (e.g. as tensors) and the last
    ``cache_size`` kept. :meth:`stored` gives a view's 2D-3D points for the refinement.
    """

    def __init__(self, map_folder: Any, store: Any, matcher: Matcher, cache_size: int = 256) -> None:
        if store.family != matcher.family:
            raise ValueError(f"feature store family {store.family!r} is not the matcher's ({matcher.family!r})")
        self.map = map_folder
        self.store = store
        self.matcher = matcher
        cam = map_folder.camera
        self.net_size, self.scale = downscaled_size(cam.width, cam.height, int(store.info.get("max_size", 1000)))
        self._cache: LRUCache[int, Features] = LRUCache(cache_size)

    def __call__(self, view_id: int) -> Features:
        return self._cache.get_or_make(int(view_id), lambda: self._features(self.store.view(int(view_id))))

    def _features(self, v) -> Features:
        cam = self.map.camera
        return self.matcher.stored_features(v.keypoints, v.descriptors, (cam.width, cam.height), self.net_size,
                                            self.scale)

    def stored(self, view_id: int):
        """The view's :class:`~meshloc.localization.refine.StoredRound` input: features, 3D points, pose."""
        from meshloc.localization.refine import StoredView2D3D

        v = self.store.view(int(view_id))
        pose = self.map.view_pose(int(view_id))
        pts = v.points_world(self.map.camera, pose)
        return StoredView2D3D(int(view_id), self(view_id), pts, v.valid, self.map.camera, pose)
