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
