"""Dataset folders (DATASET.md layout): typed records, a strict reader and an atomic writer."""

from meshloc.datasets.dataset import (
    DATASET_JSON,
    GT_POSES_TXT,
    KINDS,
    PRIORS_CSV,
    QUERIES_DIR,
    QUERIES_TXT,
    Dataset,
    DatasetInfo,
    Prior,
    Query,
    read_info,
    read_priors,
    read_queries,
    write_dataset,
)

__all__ = [
    "DATASET_JSON", "GT_POSES_TXT", "KINDS", "PRIORS_CSV", "QUERIES_DIR", "QUERIES_TXT",
    "Dataset", "DatasetInfo", "Prior", "Query", "read_info", "read_priors", "read_queries", "write_dataset",
]
