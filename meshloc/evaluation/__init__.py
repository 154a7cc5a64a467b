"""Evaluation: how well, how fast, and where the queries get lost.

Holds: Scoring and studies: metrics, the funnel, the indoor fold protocols, the ablation grid, the
  HTML report, match images.
May import: every pipeline and stage room below it (not commands, not synth); renderers.
"""
