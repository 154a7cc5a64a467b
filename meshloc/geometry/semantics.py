"""Semantic classes of mesh labels, and the policy that drops keypoints on some of them.

A mesh's labels are ids with names (``MeshScene.label_names``: the synthetic city's "tree",
CityJSON's "vegetation", a PLY's own table); :data:`CLASS_NAMES` maps names to a few *policy
classes*, so one policy (``LocalizerConfig.drop_classes = ("vegetation",)``) means the same
on every mesh. Keypoints on sky (no surface) need no class: lifting drops them as misses.

A keypoint's label is the label of the pixel it lies in (pixel index = floor of its COLMAP
coordinate, as :meth:`meshloc.features.Matcher.extract` reads a mask); -1 = unknown, which no
policy drops (an old map without stored labels behaves as before).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from meshloc.errors import MeshlocError

UNKNOWN = -1  # a keypoint whose label is unknown (no labels in the mesh, or outside the image)

# policy class -> the label names (lower case) that belong to it
CLASS_NAMES: dict[str, frozenset[str]] = {
    # photogrammetry turns trees into blobs whose texture matches nothing real
    "vegetation": frozenset({"vegetation", "tree", "trees", "plant", "plantcover", "plant_cover", "bush", "shrub",
                             "hedge", "foliage", "grass"}),
    # reflections and waves: the surface's appearance changes between map and query
    "water": frozenset({"water", "waterbody", "water_body", "river", "lake", "sea", "pond"}),
    # objects that move between the mapping and the query
    "dynamic": frozenset({"car", "vehicle", "truck", "bus", "bicycle", "motorcycle", "person", "people",
                          "pedestrian", "rider"}),
}
SEMANTIC_CLASSES: tuple[str, ...] = tuple(CLASS_NAMES)


def label_class(name: str) -> str | None:
    """The policy class of a label name ("Tree" -> "vegetation"), or None."""
    key = str(name).strip().lower().replace(" ", "_").replace("-", "_")
    return next((c for c, names in CLASS_NAMES.items() if key in names), None)


def check_classes(classes: Iterable[str], what: str = "drop_classes") -> tuple[str, ...]:
    """``classes`` as a sorted tuple without repeats; an unknown class is a one-line error."""
    out = tuple(sorted({str(c) for c in classes}))
    bad = [c for c in out if c not in CLASS_NAMES]
    if bad:
        raise MeshlocError(f"unknown semantic class {bad[0]!r} in {what}; expected one of {', '.join(SEMANTIC_CLASSES)}")
    return out


def keypoint_labels(keypoints: np.ndarray, label: np.ndarray | None) -> np.ndarray:
    """(N,) int16 label of each keypoint's pixel in a per-pixel ``label`` image (UNKNOWN where
    the image is None or the keypoint lies outside it)."""
    kp = np.asarray(keypoints, np.float64).reshape(-1, 2)
    out = np.full(len(kp), UNKNOWN, np.int16)
    if label is None or not len(kp):
        return out
    h, w = label.shape[:2]
    col, row = np.floor(kp[:, 0]), np.floor(kp[:, 1])
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    out[inside] = np.asarray(label)[row[inside].astype(np.int64), col[inside].astype(np.int64)]
    return out


@dataclass(frozen=True)
class LabelPolicy:
    """Which label ids of one mesh to drop keypoints on (resolved from class names once)."""

    classes: tuple[str, ...] = ()
    drop_ids: frozenset[int] = frozenset()

    @classmethod
    def resolve(cls, classes: Iterable[str], label_names: Mapping[int, str] | None) -> "LabelPolicy":
        classes = check_classes(classes)
        ids = frozenset(int(i) for i, n in (label_names or {}).items() if label_class(n) in classes)
        return cls(classes, ids)

    @property
    def active(self) -> bool:
        """Whether the policy can drop anything (some class names a label of this mesh)."""
        return bool(self.drop_ids)

    def keep(self, labels: np.ndarray | None) -> np.ndarray | None:
        """(N,) bool: keypoints with these labels to keep; None when all are kept."""
        if not self.active or labels is None:
            return None
        return ~np.isin(np.asarray(labels), list(self.drop_ids))

    def keep_image(self, label: np.ndarray | None) -> np.ndarray | None:
        """(H, W) bool mask of the pixels to keep keypoints in; None when all are kept."""
        return self.keep(label)

    def describe(self) -> str:
        return "keep all" if not self.classes else "drop " + "+".join(self.classes)
