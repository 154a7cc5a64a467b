"""Indoor localization against a room mesh: panorama database -> viewport retrieval ->
circular-descriptor Bayesian re-ranking -> refinement (after Render-Rank-Refine / SPVLoc).

>>> from meshloc.indoor import DatabaseConfig, IndoorLocalizer, build_database
>>> db = build_database(floor.scene, floor.rooms, DatabaseConfig(height=1.43))
>>> res = IndoorLocalizer(db, floor.scene).localize(rgb, camera, gravity=(pitch, roll))
>>> res.stage_pose("retrieval"), res.stage_pose("rerank"), res.stage_pose("refine"), res.ambiguity

Modules: :mod:`.rings` (per-column feature rings, masked circular correlation),
:mod:`.circular` (rotation-invariant circular descriptors), :mod:`.database` (the grid
panorama database and its folder), :mod:`.rerank` (hypotheses, posterior, ambiguity),
:mod:`.refine` (render-and-compare search, PnP), :mod:`.verify` (PnP at distinct places and
the uniqueness gate), :mod:`.dense` (XFeat ring channels), :mod:`.correlate` (the masked circular
correlation), :mod:`.layout` (lines against a bare layout mesh; experimental, not in the
pipeline), :mod:`.localize` (the pipeline),
:mod:`meshloc.evaluation.indoor` runs the ZInD fold protocol; :mod:`meshloc.synth.rooms` generates test rooms.

Holds: Indoor localization against a room mesh: panorama database, rings and circular correlation,
  circular descriptors, re-rank, refinement.
May import: geometry, meshes, datasets, features, retrieval, localization, util, errors, renderers.
"""

from meshloc.indoor.circular import CircularSpec, circular_descriptor
from meshloc.indoor.database import DatabaseConfig, PanoDatabase, build_database, grid_points
from meshloc.indoor.localize import IndoorLocalizer, IndoorResult, IndoorLocalizerConfig
from meshloc.indoor.refine import IndoorRefineConfig, SearchConfig
from meshloc.indoor.rerank import Hypothesis, RerankConfig, posterior
from meshloc.indoor.rings import Ring, RingIndex, RingSpec, query_ring

__all__ = ["CircularSpec", "DatabaseConfig", "Hypothesis", "IndoorLocalizer", "IndoorResult", "IndoorLocalizerConfig",
           "PanoDatabase", "IndoorRefineConfig", "RerankConfig", "Ring", "RingIndex", "RingSpec",
           "SearchConfig", "build_database", "circular_descriptor", "grid_points", "posterior", "query_ring"]
