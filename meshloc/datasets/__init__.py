"""Dataset folders (DATASET.md layout): typed records, a strict reader and an atomic writer.

Holds: Folders on disk: the DATASET.md dataset (queries, priors, ground truth), rigs, ZInD tours,
  pose files and the localization results folder.
May import: geometry, meshes, util, errors.
"""

from meshloc.datasets.dataset import (
    DATASET_JSON,
    GT_POSES_TXT,
    KINDS,
    PRIORS_CSV,
    QUERIES_DIR,
    QUERIES_TXT,
    Dataset,
    DatasetInfo,
    Query,
    read_info,
    read_priors,
    read_queries,
    write_dataset,
)
from meshloc.datasets.priors import Prior

__all__ = [
    "DATASET_JSON", "GT_POSES_TXT", "KINDS", "PRIORS_CSV", "QUERIES_DIR", "QUERIES_TXT",
    "Dataset", "DatasetInfo", "Prior", "Query", "read_info", "read_priors", "read_queries", "write_dataset",
]
