"""Place-recognition metric: Recall@N for coarse and coarse+fine rankings.

A query is *recalled at N* when any of the first N database panoramas of its ranking is a
positive: within ``tolerance`` metres of the query's true position (horizontal distance by
default), or within ``tolerance`` sequence frames of its true frame. Queries without any
positive in the database are left out of the population (counted in ``n_no_positive``), as
in the usual place-recognition protocols: no ranking could recall them.

The coarse+fine ranking is the fine stage's re-ranked top-K followed by the rest of the
coarse list (:func:`merge_rankings`), so Recall@N for N > K is defined for both.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

RECALL_NS = (1, 5, 10, 20)


@dataclass(frozen=True)
class RecallReport:
    recall: dict[int, float]  # N -> share of the queries recalled at N
    n_queries: int  # population (queries with at least one positive)
    n_no_positive: int
    tolerance: float
    unit: str  # "m" | "frames"

    def to_json(self) -> dict:
        return {"recall_at_n": {str(n): round(v, 4) for n, v in self.recall.items()}, "n_queries": self.n_queries,
                "n_no_positive": self.n_no_positive, "tolerance": self.tolerance, "unit": self.unit}


def positives_by_distance(query_xyz: np.ndarray, db_xyz: np.ndarray, tolerance_m: float,
                          use_z: bool = False) -> list[np.ndarray]:
    """Per query, the ids of database panoramas within ``tolerance_m`` (xy, or xyz with ``use_z``)."""
    q = np.asarray(query_xyz, np.float64).reshape(len(query_xyz), -1)
    d = np.asarray(db_xyz, np.float64).reshape(len(db_xyz), -1)
    k = 3 if use_z else 2
    dist = np.linalg.norm(q[:, None, :k] - d[None, :, :k], axis=2)
    return [np.flatnonzero(row <= tolerance_m) for row in dist]


def positives_by_frames(query_frames: Sequence[int], db_frames: Sequence[int], tolerance: int) -> list[np.ndarray]:
    """Per query, the ids of database panoramas within ``tolerance`` frames of its frame."""
    d = np.asarray(db_frames, np.int64)
    return [np.flatnonzero(np.abs(d - int(f)) <= tolerance) for f in query_frames]


def recall_at_n(rankings: Sequence[np.ndarray], positives: Sequence[np.ndarray], ns: Sequence[int] = RECALL_NS,
                tolerance: float = float("nan"), unit: str = "m") -> RecallReport:
    """Recall@N of per-query rankings (database ids, best first; -1 entries are ignored)."""
    if len(rankings) != len(positives):
        raise ValueError(f"{len(rankings)} rankings but {len(positives)} positive sets")
    ns = tuple(sorted({int(n) for n in ns}))
    if not ns or ns[0] < 1:
        raise ValueError(f"N must be >= 1, got {ns}")
    hits = {n: 0 for n in ns}
    n_q = n_none = 0
    for rank, pos in zip(rankings, positives):
        pos = np.asarray(pos, np.int64)
        if not len(pos):
            n_none += 1
            continue
        n_q += 1
        r = np.asarray(rank, np.int64)
        r = r[r >= 0]
        hit = np.flatnonzero(np.isin(r, pos))
        first = int(hit[0]) if len(hit) else None  # 0-based rank of the first positive
        for n in ns:
            hits[n] += first is not None and first < n
    recall = {n: (hits[n] / n_q if n_q else 0.0) for n in ns}
    return RecallReport(recall, n_q, n_none, float(tolerance), unit)


def merge_rankings(coarse_ids: np.ndarray, fine_ids: np.ndarray) -> np.ndarray:
    """The fine order of the re-ranked candidates, then the coarse candidates it did not score."""
    fine_ids = np.asarray(fine_ids, np.int64)
    scored = set(fine_ids.tolist())
    rest = [int(i) for i in np.asarray(coarse_ids, np.int64) if int(i) not in scored]
    return np.concatenate([fine_ids, np.asarray(rest, np.int64)])


def compare(coarse: Sequence[np.ndarray], fine: Sequence[np.ndarray], positives: Sequence[np.ndarray],
            ns: Sequence[int] = RECALL_NS, tolerance: float = float("nan"), unit: str = "m") -> dict[str, RecallReport]:
    """``{"coarse": ..., "coarse+fine": ...}`` on the same positives."""
    return {"coarse": recall_at_n(coarse, positives, ns, tolerance, unit),
            "coarse+fine": recall_at_n(fine, positives, ns, tolerance, unit)}


def recall_json(reports: Mapping[str, RecallReport]) -> dict:
    """``{"coarse": {"1": r, "5": ...}, "coarse+fine": {...}}`` plus the population (for reports)."""
    out: dict = {k: {str(n): round(v, 4) for n, v in r.recall.items()} for k, r in reports.items()}
    any_r = next(iter(reports.values()), None)
    if any_r is not None:
        out["n_queries"], out["n_no_positive"] = any_r.n_queries, any_r.n_no_positive
        out["tolerance"], out["unit"] = any_r.tolerance, any_r.unit
    return out
