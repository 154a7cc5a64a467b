"""Local features of map views, as LFr asks for them: a component the Localizer is given.

:class:`ViewFeatures` extracts a view's features from the map's kept render, or from a
re-render at the view's pose, and keeps the last ``cache_size`` in an LRU. Anything with
the same call signature (``view_id -> Features``) can stand in for it (the ablation shares
one across its runs).

Both sources take a :class:`~meshloc.geometry.semantics.LabelPolicy`: keypoints on a dropped
class (e.g. vegetation) are left out of a view's features, so LFr and the refinement never
match them. The stored path reads each keypoint's label from the store; the render path
reads the label image of a render at the view (one more render when the RGB came from the
map's kept renders).
"""

from __future__ import annotations

from typing import Any, Protocol

from meshloc.features import Features, Matcher
from meshloc.geometry.semantics import LabelPolicy, keypoint_labels
from renderers import LRUCache


class ViewFeatureSource(Protocol):
    def __call__(self, view_id: int) -> Features: ...


class ViewFeatures:
    """Features of map views for one matcher, extracted on demand and kept in a bounded cache."""

    def __init__(self, map_folder: Any, renderer: Any, matcher: Matcher, cache_size: int = 256,
                 policy: LabelPolicy = LabelPolicy()) -> None:
        self.map = map_folder
        self.renderer = renderer
        self.matcher = matcher
        self.policy = policy
        self._cache: LRUCache[int, Features] = LRUCache(cache_size)

    def image(self, view_id: int):
        """The view's RGB: its kept render, or a render at its pose with the map's camera."""
        return self._image_and_label(view_id, False)[0]

    def _image_and_label(self, view_id: int, with_label: bool):
        img = self.map.cached_render(view_id)
        if img is not None and not with_label:
            return img, None
        res = self.renderer.render(self.map.camera, self.map.view_pose(view_id))
        return (res.rgb if img is None else img), res.label

    def _features(self, view_id: int) -> Features:
        img, label = self._image_and_label(view_id, self.policy.active)
        f = self.matcher.extract(img)
        keep = self.policy.keep(keypoint_labels(f.keypoints, label)) if label is not None else None
        return f if keep is None else f.select(keep)

    def __call__(self, view_id: int) -> Features:
        return self._cache.get_or_make(int(view_id), lambda: self._features(int(view_id)))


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

    def __init__(self, map_folder: Any, store: Any, matcher: Matcher, cache_size: int = 256,
                 policy: LabelPolicy = LabelPolicy()) -> None:
        if store.family != matcher.family:
            raise ValueError(f"feature store family {store.family!r} is not the matcher's ({matcher.family!r})")
        self.map = map_folder
        self.store = store
        self.matcher = matcher
        self.policy = policy
        cam = map_folder.camera
        self.net_size, self.scale = downscaled_size(cam.width, cam.height, int(store.info.get("max_size", 1000)))
        self._cache: LRUCache[int, Features] = LRUCache(cache_size)

    def view(self, view_id: int):
        """The view's stored features, less the keypoints the policy drops (unknown labels are kept)."""
        v = self.store.view(int(view_id))
        return v.select(self.policy.keep(v.labels))

    def __call__(self, view_id: int) -> Features:
        return self._cache.get_or_make(int(view_id), lambda: self._features(self.view(int(view_id))))

    def _features(self, v) -> Features:
        cam = self.map.camera
        return self.matcher.stored_features(v.keypoints, v.descriptors, (cam.width, cam.height), self.net_size,
                                            self.scale)

    def stored(self, view_id: int):
        """The view's :class:`~meshloc.localization.refine.StoredRound` input: features, 3D points, pose."""
        from meshloc.localization.refine import StoredView2D3D

        v = self.view(int(view_id))
        pose = self.map.view_pose(int(view_id))
        pts = v.points_world(self.map.camera, pose)
        return StoredView2D3D(int(view_id), self(view_id), pts, v.valid, self.map.camera, pose)
