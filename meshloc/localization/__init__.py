"""Stages of the outdoor localizer: initialization strategies and render-and-match refinement.

The :class:`~meshloc.localization.localizer.Localizer` in :mod:`meshloc.localization.localizer` chains them.

Holds: The outdoor Localizer: its config and presets, query checks, strategies (GFr, SNN, LFr),
  render-and-match refinement, verification of accepted poses and their calibrated confidence,
  map-view features, dataset runs.
May import: geometry, meshes, datasets, features, retrieval, mapping, util, errors, renderers.
"""

from meshloc.localization.refine import RefineConfig, Refinement, Round, refine_pose
from meshloc.localization.strategies import STRATEGIES, LfrScore, lfr_scores, snn_candidates, snn_rerank
from meshloc.localization.verify import Evidence, VerifyConfig

__all__ = ["STRATEGIES", "Evidence", "LfrScore", "RefineConfig", "Refinement", "Round", "VerifyConfig", "lfr_scores",
           "refine_pose", "snn_candidates", "snn_rerank"]
