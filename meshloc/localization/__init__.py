"""Stages of the outdoor localizer: initialization strategies and render-and-match refinement.

The :class:`~meshloc.localization.localizer.Localizer` in :mod:`meshloc.localization.localizer` chains them.
"""

from meshloc.localization.refine import RefineConfig, Refinement, Round, refine_pose
from meshloc.localization.strategies import STRATEGIES, LfrScore, lfr_scores, snn_candidates, snn_rerank

__all__ = ["STRATEGIES", "LfrScore", "RefineConfig", "Refinement", "Round", "lfr_scores", "refine_pose",
           "snn_candidates", "snn_rerank"]
