"""The in-memory mesh scene that every renderer and ray caster consumes.

Geometry is stored in the *local* frame (metres, z up) as float32, after the float64 shift
by ``origin`` (``crs_xyz = local_xyz + origin``) done by the loader, so that vertex buffers
keep sub-centimetre precision at 10^6 m coordinates.

A scene is a list of parts (one per mesh file / material); :class:`MeshScene` is a
:class:`renderers.mesh.Mesh` (the arrays a renderer draws, face ids global across parts)
with the georeference, label names and source files added, so it goes to any renderer as
it is. :class:`~renderers.mesh.MeshPart` is the renderers' own part type.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from renderers.mesh import Mesh, MeshPart

__all__ = ["SEMANTIC_LABELS", "MeshPart", "MeshScene"]

# Default semantic label names (indoor meshes); label -1 means "none".
SEMANTIC_LABELS: dict[int, str] = {
    0: "floor", 1: "ceiling", 2: "wall", 3: "door", 4: "window", 5: "opening", 6: "object",
}


@dataclass(eq=False)
class MeshScene(Mesh):
    """All the parts of a map, in one local frame."""

    origin: np.ndarray = field(default_factory=lambda: np.zeros(3))  # float64, CRS offset
    crs: str | None = None
    label_names: dict[int, str] = field(default_factory=lambda: dict(SEMANTIC_LABELS))
    source: list[str] = field(default_factory=list)  # files it was loaded from

    def __post_init__(self) -> None:
        super().__post_init__()
        self.origin = np.asarray(self.origin, dtype=np.float64).reshape(3)
