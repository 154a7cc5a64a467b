"""Indoor localization against a room mesh: panorama database -> viewport retrieval ->
circular-descriptor Bayesian re-ranking -> refinement (after Render-Rank-Refine / SPVLoc).

>>> from meshloc.indoor import DatabaseConfig, IndoorLocalizer, build_database, regions_from_zind
>>> db = build_database(floor.scene, regions_from_zind(floor), DatabaseConfig(height=1.43))
>>> res = IndoorLocalizer(db, floor.scene).localize(rgb, camera, gravity=(pitch, roll))
>>> res.stage_pose("retrieval"), res.stage_pose("rerank"), res.stage_pose("refine"), res.ambiguity

Modules: :mod:`.rings` (per-column feature rings, masked circular correlation),
:mod:`.circular` (rotation-invariant circular descriptors), :mod:`.database` (the grid
panorama database and its folder), :mod:`.rerank` (hypotheses, posterior, ambiguity),
:mod:`.refine` (render-and-compare search, PnP), :mod:`.localize` (the pipeline),
:mod:`.evaluate` (the ZInD fold protocol), :mod:`.synthetic` (generated rooms for tests).
"""

from meshloc.indoor.circular import CircularSpec, circular_descriptor
from meshloc.indoor.database import DatabaseConfig, PanoDatabase, RoomRegion, build_database, grid_points, \
    regions_from_zind
from meshloc.indoor.localize import IndoorLocalizer, IndoorResult, LocalizeConfig
from meshloc.indoor.refine import RefineConfig, SearchConfig
from meshloc.indoor.rerank import Hypothesis, RerankConfig, posterior
from meshloc.indoor.rings import Ring, RingIndex, RingSpec, query_ring

__all__ = ["CircularSpec", "DatabaseConfig", "Hypothesis", "IndoorLocalizer", "IndoorResult", "LocalizeConfig",
           "PanoDatabase", "RefineConfig", "RerankConfig", "Ring", "RingIndex", "RingSpec", "RoomRegion",
           "SearchConfig", "build_database", "circular_descriptor", "grid_points", "posterior", "query_ring",
           "regions_from_zind"]
