"""Coarse stage: the top-K database panoramas for a query panorama's global descriptor.

Each panorama is described as a whole through its strip (:mod:`meshloc.retrieval.strip`:
the elevation band that shows the place, padded across the 0/360 seam, described by any
registered descriptor). This module holds the database panoramas (:class:`PanoramaDatabase`:
rendered in memory or read from a panoramic map folder) and their search.

Search (:class:`PanoramaIndex`): inner product over L2-normalised vectors (FAISS
:class:`~meshloc.retrieval.FeatureIndex`), optionally only among the panoramas within
``radius`` of a GNSS prior (:class:`~meshloc.retrieval.SpatialIndex`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import numpy as np

from meshloc.geometry.camera import Camera
from meshloc.geometry.pose import Pose
from meshloc.retrieval import FeatureIndex, SpatialIndex
from meshloc.retrieval.strip import CoarseError, PanoramaDescriber


@dataclass(frozen=True)
class CoarseResult:
    """Top-K database panoramas for one query, best first."""

    ids: np.ndarray  # (k,) int64
    scores: np.ndarray  # (k,) float32 inner products
    n_candidates: int  # database panoramas eligible (all, or those near the prior)

    def __len__(self) -> int:
        return len(self.ids)


class PanoramaIndex:
    """Descriptors and positions of the database panoramas; top-K search with a prior filter."""

    def __init__(self, descriptors: np.ndarray, positions: np.ndarray, index_kind: str = "auto") -> None:
        d = np.ascontiguousarray(descriptors, np.float32)
        p = np.asarray(positions, np.float64)
        if d.ndim != 2 or p.ndim != 2 or p.shape[1] not in (2, 3) or len(d) != len(p):
            raise CoarseError(f"need (N, D) descriptors and (N, 2|3) positions, got {d.shape} and {p.shape}")
        self.descriptors = d
        self.positions = p
        self.features = FeatureIndex.build(d, kind=index_kind)
        self.spatial = SpatialIndex(p)

    def __len__(self) -> int:
        return len(self.descriptors)

    def search(self, query: np.ndarray, k: int = 10, prior_xy: Sequence[float] | None = None,
               radius_m: float | None = None) -> CoarseResult:
        """Top ``k`` by inner product; with ``prior_xy`` and ``radius_m`` only panoramas that close."""
        q = np.asarray(query, np.float32).reshape(1, -1)
        if q.shape[1] != self.descriptors.shape[1]:
            raise CoarseError(f"query descriptor has dim {q.shape[1]}, the database {self.descriptors.shape[1]}")
        if k < 1:
            raise CoarseError(f"k must be >= 1, got {k}")
        if prior_xy is None or radius_m is None:
            scores, ids = self.features.search(q, min(k, len(self)))
            keep = ids[0] >= 0
            return CoarseResult(ids[0][keep].astype(np.int64), scores[0][keep], len(self))
        near = np.asarray(self.spatial.radius(np.asarray(prior_xy, np.float64)[:2], float(radius_m)), np.int64)
        if not len(near):
            return CoarseResult(np.zeros(0, np.int64), np.zeros(0, np.float32), 0)
        s = self.descriptors[near] @ q[0]
        order = np.argsort(-s, kind="stable")[:k]
        return CoarseResult(near[order], s[order].astype(np.float32), len(near))


@dataclass(eq=False)
class PanoramaDatabase:
    """Database panoramas: their camera, world -> camera poses, descriptors and image access.

    ``image(i)`` / ``depth(i)`` come from callables so that a database can keep renders in
    memory, read them from a map folder or re-render them on demand. Depth is the renderer's
    ray distance (0 where nothing was hit), needed only for the metric pose.
    """

    camera: Camera
    poses: list[Pose]
    descriptors: np.ndarray
    image_fn: Callable[[int], np.ndarray]
    depth_fn: Callable[[int], np.ndarray] | None = None
    frames: np.ndarray | None = None  # sequence index of every panorama (recall in frames)
    _index: PanoramaIndex | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        if not self.camera.is_panorama:
            raise CoarseError(f"database panoramas need an EQUIRECTANGULAR camera, got {self.camera.model}")
        if len(self.poses) != len(self.descriptors):
            raise CoarseError(f"{len(self.poses)} poses but {len(self.descriptors)} descriptors")

    def __len__(self) -> int:
        return len(self.poses)

    @property
    def positions(self) -> np.ndarray:
        return np.array([p.center for p in self.poses]).reshape(-1, 3)

    @property
    def index(self) -> PanoramaIndex:
        if self._index is None:
            self._index = PanoramaIndex(self.descriptors, self.positions)
        return self._index

    def image(self, i: int) -> np.ndarray:
        return self.image_fn(int(i))

    def depth(self, i: int) -> np.ndarray:
        if self.depth_fn is None:
            raise CoarseError("this panorama database has no depth (needed for the metric pose)")
        return self.depth_fn(int(i))

    @classmethod
    def render(cls, renderer, camera: Camera, poses: Sequence[Pose], describer: PanoramaDescriber,
               fit: bool = False, frames: np.ndarray | None = None) -> "PanoramaDatabase":
        """Render every panorama (RGB + depth, kept in memory), fit (optionally) and describe."""
        renders = [renderer.render(camera, p) for p in poses]
        rgb = [r.rgb for r in renders]
        depth = [r.depth for r in renders]
        if fit:
            describer.fit(rgb, camera)
        desc = describer.describe(rgb, camera)
        return cls(camera, list(poses), desc, rgb.__getitem__, depth.__getitem__, frames)

    @classmethod
    def from_map(cls, map_folder, renderer=None, cache: int = 32) -> "PanoramaDatabase":
        """A panoramic map folder (EQUIRECTANGULAR camera, one view per point) as a database.

        Images come from the map's kept renders when present, else (and depth always) from
        ``renderer`` (default: the map's backend on its own mesh), re-rendered on demand
        with the last ``cache`` renders kept.
        """
        from collections import OrderedDict

        cam = map_folder.camera
        if not cam.is_panorama:
            raise CoarseError(f"{map_folder.root}: not a panoramic map (camera {cam.model}); build it with panoramas")
        poses = [map_folder.view_pose(i) for i in range(map_folder.n_views)]
        state: dict[str, Any] = {"renderer": renderer}
        renders: OrderedDict[int, Any] = OrderedDict()

        def render(i: int):
            if i not in renders:
                if state["renderer"] is None:
                    import renderers

                    state["renderer"] = renderers.create(map_folder.manifest["renderer"], map_folder.load_scene())
                renders[i] = state["renderer"].render(cam, poses[i])
                while len(renders) > cache:
                    renders.popitem(last=False)
            renders.move_to_end(i)
            return renders[i]

        def image(i: int) -> np.ndarray:
            kept = map_folder.cached_render(i)
            return kept if kept is not None else render(i).rgb

        frames = np.arange(map_folder.n_views)
        return cls(cam, poses, np.asarray(map_folder.descriptors, np.float32), image, lambda i: render(i).depth, frames)
