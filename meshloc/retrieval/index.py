"""Nearest-neighbour indices: FAISS inner product over global descriptors, and a k-d tree over
view positions.

``FeatureIndex`` kinds:

- ``flat``: exact ``IndexFlatIP`` (brute force; exact, fine up to ~1e5 views).
- ``ivfpq``: ``IVF{nlist}`` lists of PQ codes with inner-product metric, by default 4-bit
  fast-scan codes (``PQ{m}x4fs``, SIMD-scanned: 5-6x faster to scan than 8-bit ``PQ{m}x8`` codes
  of the same size), optionally with an OPQ rotation in front. Trained on a seeded sample of the
  database. By default (``rerank``) the PQ search returns ``rerank * k`` candidates that are
  re-ranked by exact inner products against the database rows themselves (``vectors``: a map's
  memory-mapped ``descriptors.npy``), so the index file holds only the codes (32 bytes + 8-byte
  id per 256-d vector). The older ``refine`` (``IndexRefineFlat``) does the same with its own
  in-RAM copy of every vector inside the index; such indices, and 8-bit ones, still load.
- ``auto``: flat below ``flat_threshold`` (50 000) vectors, IVF-PQ above.

The IVF-PQ defaults (fast-scan, ``DEFAULT_NPROBE`` 128, ``DEFAULT_RERANK`` 8, nlist ~ sqrt(N))
come from ``benchmarks/index.py`` (README "Index"): recall@10 against exact search 0.973 at
1e6 256-d vectors, 1.8 ms per single query on one thread.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from meshloc.util.files import atomic_path
from meshloc.retrieval.base import RetrievalError

KINDS = ("auto", "flat", "ivfpq")
FLAT_THRESHOLD = 50_000
# from benchmarks/index.py at 1e6 x 256-d: recall@10 0.973 at 1.8 ms per query, one thread; at
# 1e6 recall is bound by the lists visited (rerank 4 to 32 give the same), 8 leaves a margin
DEFAULT_NPROBE = 128
DEFAULT_RERANK = 8
DEFAULT_FASTSCAN = True


def _faiss():
    import faiss

    return faiss


class FeatureIndex:
    """Top-k inner-product search over L2-normalised descriptors (row i of the database = id i)."""

    def __init__(self, index: Any, kind: str, params: dict[str, Any] | None = None, *,
                 vectors: np.ndarray | None = None, rerank: int = 0) -> None:
        """``vectors``: the (ntotal, dim) database rows (an ndarray or np.memmap; only the
        candidates' rows are read), needed when ``rerank`` > 0."""
        self.index = index
        self.kind = kind
        self.params = dict(params or {})
        self.params.pop("rerank", None)  # a search setting, reported by info() from the attribute
        self.vectors: np.ndarray | None = None
        self._rerank = 0
        if vectors is not None:
            self.vectors = _check_vectors(vectors, self.ntotal, self.dim)
        self.rerank = rerank

    def __repr__(self) -> str:
        return f"FeatureIndex(kind={self.kind!r}, ntotal={self.ntotal}, dim={self.dim})"

    # ------------------------------------------------------------------ build
    @classmethod
    def build(cls, descriptors: np.ndarray, kind: str = "auto", *, nlist: int | None = None, m: int | None = None,
              nbits: int | None = None, fastscan: bool | None = None, opq: bool = False, opq_iters: int = 25,
              nprobe: int = DEFAULT_NPROBE, rerank: int | None = None, refine: int = 0, train_size: int | None = None,
              flat_threshold: int = FLAT_THRESHOLD, seed: int = 0) -> "FeatureIndex":
        """Index ``descriptors`` (N, D) float32 rows.

        IVF-PQ parameters: ``nlist`` inverted lists (default ~sqrt(N), at most N / 39), ``m``
        PQ sub-quantisers of ``nbits`` bits (must divide D; default: the largest divisor of D
        giving sub-vectors of >= 8 dims, i.e. 32 bytes per 256-d vector - FAISS trains 4-d
        sub-quantisers ~10x slower; default ``nbits`` 8), ``fastscan``: 4-bit codes scanned with
        SIMD lookups (``IVF-PQ...x4fs``; default m: 4-d sub-vectors, the same bytes per vector;
        coarser scores, many times faster to scan; default ``DEFAULT_FASTSCAN`` unless ``nbits``
        is given and not 4), ``opq`` learned rotation (``opq_iters`` alternations;
        training cost grows with it), ``nprobe`` lists visited per query, ``rerank`` exact
        re-ranking factor against ``descriptors`` themselves (kept by reference, not copied;
        default ``DEFAULT_RERANK``, 0 = off; a loaded index gets the rows from
        :meth:`load`), ``refine`` the older re-ranking against a copy stored in the index
        (``IndexRefineFlat``; 0 = off, excludes ``rerank``), ``train_size`` training sample
        (default max(64 nlist, 40 * 2^nbits) capped at N), ``seed`` for the sample and the k-means.
        """
        faiss = _faiss()
        x = _as_matrix(descriptors, "descriptors")
        n, d = x.shape
        if kind not in KINDS:
            raise RetrievalError(f"unknown index kind {kind!r}; expected one of {', '.join(KINDS)}")
        if n == 0:
            raise RetrievalError("cannot build an index over 0 descriptors")
        if kind == "auto":
            kind = "flat" if n < flat_threshold else "ivfpq"
        if kind == "flat":
            index = faiss.IndexFlatIP(d)
            index.add(x)
            return cls(index, "flat", {})

        if fastscan is None:
            fastscan = DEFAULT_FASTSCAN and nbits in (None, 4)
        nbits = int(nbits or (4 if fastscan else 8))
        if fastscan and nbits != 4:
            raise RetrievalError(f"ivfpq: fastscan codes are 4 bits, got nbits={nbits}")
        piece = 4 if fastscan else 8
        m = int(m or max(k for k in range(1, max(1, d // piece) + 1) if d % k == 0))
        if d % m:
            raise RetrievalError(f"ivfpq: m={m} sub-quantisers must divide the dimension {d}")
        nlist = int(nlist or max(1, min(round(math.sqrt(n)), n // 39)))
        ntrain_min = max(nlist, 2 ** nbits)
        if n < ntrain_min:
            raise RetrievalError(
                f"ivfpq: {n} descriptors are too few to train nlist={nlist} / {2 ** nbits} PQ centroids; use kind='flat'"
            )
        # "np": no polysemous training (slow, and only useful for Hamming-filtered search)
        key = (f"OPQ{m}," if opq else "") + (f"IVF{nlist},PQ{m}x4fs" if fastscan else f"IVF{nlist},PQ{m}x{nbits}np")
        index = faiss.index_factory(d, key, faiss.METRIC_INNER_PRODUCT)
        if opq:
            rot = faiss.downcast_VectorTransform(index.chain.at(0))
            rot.niter = int(opq_iters)
            rot.niter_pq_0 = min(rot.niter_pq_0, max(4, int(opq_iters)))  # first PQ fit: faiss default 40
        ntrain = min(n, int(train_size or max(64 * nlist, 40 * 2 ** nbits)))
        rng = np.random.default_rng(seed)
        sample = x if ntrain >= n else x[np.sort(rng.choice(n, ntrain, replace=False))]
        faiss.extract_index_ivf(index).cp.seed = seed  # the coarse k-means
        index.train(np.ascontiguousarray(sample))
        if rerank is None:
            rerank = 0 if refine else DEFAULT_RERANK
        if refine and rerank:
            raise RetrievalError("ivfpq: give refine (a vector copy in the index) or rerank, not both")
        if refine:
            index = faiss.IndexRefineFlat(index)
            index.k_factor = float(refine)
        index.add(x)
        out = cls(index, "ivfpq", {"nlist": nlist, "m": m, "nbits": nbits, "fastscan": bool(fastscan), "opq": bool(opq),
                                   "refine": int(refine), "train_size": ntrain, "seed": seed},
                  vectors=x if rerank else None, rerank=int(rerank))
        out.nprobe = nprobe
        return out

    # ------------------------------------------------------------------ query
    @property
    def ntotal(self) -> int:
        return int(self.index.ntotal)

    @property
    def dim(self) -> int:
        return int(self.index.d)

    @property
    def nprobe(self) -> int | None:
        if self.kind != "ivfpq":
            return None
        return int(_faiss().extract_index_ivf(self.index).nprobe)

    @nprobe.setter
    def nprobe(self, value: int) -> None:
        if self.kind != "ivfpq":
            return  # exact search visits everything; nothing to set
        ivf = _faiss().extract_index_ivf(self.index)
        if int(value) < 1:
            raise RetrievalError(f"nprobe must be positive, got {value}")
        ivf.nprobe = min(int(value), ivf.nlist)

    @property
    def rerank(self) -> int | None:
        """Exact re-ranking factor (ivfpq only; 0 = the PQ order as is)."""
        return self._rerank if self.kind == "ivfpq" else None

    @rerank.setter
    def rerank(self, value: int) -> None:
        value = int(value or 0)
        if self.kind != "ivfpq" or value == 0:
            self._rerank = 0
            return
        if value < 1:
            raise RetrievalError(f"rerank must be >= 0, got {value}")
        if self.params.get("refine"):
            raise RetrievalError("this index re-ranks with its own vector copy (refine); rerank must be 0")
        if self.vectors is None:
            raise RetrievalError("rerank needs the database vectors (FeatureIndex.load(path, vectors=...))")
        self._rerank = value

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(scores (M, k) float32 inner products, best first; ids (M, k) int64). Missing results
        (k > ntotal, or too few candidates in the visited lists) are id -1, score -inf.
        With ``rerank`` the scores are exact and equal scores rank by id."""
        q = _as_matrix(queries, "queries", squeeze_ok=True)
        if q.shape[1] != self.dim:
            raise RetrievalError(f"queries have dimension {q.shape[1]}, the index holds {self.dim}-d descriptors")
        if int(k) < 1:
            raise RetrievalError(f"k must be positive, got {k}")
        if self._rerank:
            _, cand = self.index.search(q, min(self._rerank * int(k), self.ntotal))
            return self._exact_top(q, cand, int(k))
        scores, ids = self.index.search(q, int(k))
        ids = ids.astype(np.int64, copy=False)
        scores = scores.astype(np.float32, copy=False)
        scores[ids < 0] = -np.inf
        return scores, ids

    def _exact_top(self, q: np.ndarray, cand: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Top ``k`` of each query's candidate ids by exact inner product with ``self.vectors``."""
        assert self.vectors is not None
        scores = np.full((len(q), k), -np.inf, np.float32)
        ids = np.full((len(q), k), -1, np.int64)
        for i in range(len(q)):
            # ascending ids: the memmap is read in file order, and the stable sort below puts
            # equal scores in id order, whatever order the PQ search returned them in
            c = np.sort(cand[i][cand[i] >= 0]).astype(np.int64, copy=False)
            s = np.asarray(self.vectors[c], np.float32) @ q[i]
            top = np.argsort(-s, kind="stable")[:k]
            scores[i, :len(top)] = s[top]
            ids[i, :len(top)] = c[top]
        return scores, ids

    def info(self) -> dict[str, Any]:
        """For the map manifest: kind, size, dim, the search settings and the build parameters.
        ``rerank`` > 0: the map re-ranks against its descriptors.npy (not stored in the index)."""
        return {"kind": self.kind, "ntotal": self.ntotal, "dim": self.dim, "nprobe": self.nprobe,
                "rerank": self.rerank, **self.params}

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | Path) -> None:
        faiss = _faiss()
        with atomic_path(path) as tmp:
            faiss.write_index(self.index, str(tmp))

    @classmethod
    def load(cls, path: str | Path, *, vectors: np.ndarray | None = None, rerank: int = 0) -> "FeatureIndex":
        """Read an index file; ``vectors`` (the database rows, e.g. a map's memory-mapped
        descriptors.npy) and ``rerank`` restore the exact re-ranking, which the file does not
        hold (a map's manifest records ``rerank``)."""
        faiss = _faiss()
        path = Path(path)
        if not path.is_file():
            raise RetrievalError(f"{path}: index file not found")
        try:
            index = faiss.read_index(str(path))
        except RuntimeError as e:
            raise RetrievalError(f"{path}: not a FAISS index ({str(e).splitlines()[0][:200]})") from None
        if index.metric_type != faiss.METRIC_INNER_PRODUCT:
            raise RetrievalError(f"{path}: FAISS index uses metric {index.metric_type}, meshloc needs inner product")
        if isinstance(index, faiss.IndexFlat):
            return cls(index, "flat", {})
        refine = isinstance(index, faiss.IndexRefine)
        base = faiss.downcast_index(index.base_index) if refine else index
        try:
            ivf = faiss.downcast_index(faiss.extract_index_ivf(base))
        except RuntimeError:
            raise RetrievalError(f"{path}: unsupported FAISS index type {type(index).__name__}") from None
        if not isinstance(ivf, (faiss.IndexIVFPQ, faiss.IndexIVFPQFastScan)):
            raise RetrievalError(f"{path}: unsupported FAISS index type {type(ivf).__name__} (expected IVF-PQ)")
        params = {"nlist": int(ivf.nlist), "m": int(ivf.pq.M), "nbits": int(ivf.pq.nbits),
                  "fastscan": isinstance(ivf, faiss.IndexIVFPQFastScan),
                  "opq": isinstance(base, faiss.IndexPreTransform), "refine": int(index.k_factor) if refine else 0}
        return cls(index, "ivfpq", params, vectors=vectors, rerank=rerank)


class SpatialIndex:
    """k-d tree over view positions in the local frame (xy, or xyz with ``use_z``)."""

    def __init__(self, xyz: np.ndarray, use_z: bool = False) -> None:
        from scipy.spatial import cKDTree

        xyz = np.asarray(xyz, np.float64)
        if xyz.ndim != 2 or xyz.shape[1] not in (2, 3) or (use_z and xyz.shape[1] != 3):
            raise RetrievalError(f"positions must be (N, 3) (or (N, 2) without use_z), got shape {xyz.shape}")
        if not np.isfinite(xyz).all():
            raise RetrievalError("positions contain NaN or infinite values")
        self.use_z = bool(use_z)
        self.xyz = xyz
        self._dims = 3 if use_z else 2
        self.tree = cKDTree(xyz[:, :self._dims])

    def __len__(self) -> int:
        return len(self.xyz)

    def _point(self, xy) -> np.ndarray:
        p = np.asarray(xy, np.float64)
        if p.shape[-1] < self._dims:
            raise RetrievalError(f"query point needs {self._dims} coordinates, got {p.shape[-1]}")
        return p[..., :self._dims]

    def radius(self, xy, r: float) -> np.ndarray | list[np.ndarray]:
        """Ids within distance ``r`` (inclusive) of a point, nearest first; for an (M, 2|3) array of
        points, a list of such arrays."""
        p = self._point(xy)
        if p.ndim == 2:
            return [self.radius(q, r) for q in p]
        ids = np.asarray(self.tree.query_ball_point(p, float(r)), np.int64)
        if len(ids) == 0:
            return ids
        dist = np.linalg.norm(self.tree.data[ids] - p, axis=1)
        return ids[np.lexsort((ids, dist))]  # ties broken by id: deterministic

    def knn(self, xy, k: int) -> tuple[np.ndarray, np.ndarray]:
        """(distances, ids) of the ``k`` nearest views, (k,) for one point or (M, k) for M points;
        k > N pads with inf / -1."""
        if int(k) < 1:
            raise RetrievalError(f"k must be positive, got {k}")
        p = self._point(xy)
        dist, ids = self.tree.query(p, k=int(k))
        dist = np.asarray(dist, np.float64).reshape(p.shape[:-1] + (int(k),))
        ids = np.asarray(ids, np.int64).reshape(dist.shape)
        ids[ids >= len(self.xyz)] = -1
        return dist, ids


def _check_vectors(v: np.ndarray, n: int, d: int) -> np.ndarray:
    """The re-ranking rows as given (a memmap stays one: checking finiteness would read it all)."""
    if not isinstance(v, np.ndarray):
        v = np.asarray(v, np.float32)
    if v.shape != (n, d) or not np.issubdtype(v.dtype, np.floating):
        raise RetrievalError(f"re-ranking vectors must be ({n}, {d}) floats like the index, got {v.shape} {v.dtype}")
    return v


def _as_matrix(x: np.ndarray, what: str, squeeze_ok: bool = False) -> np.ndarray:
    x = np.asarray(x)
    if squeeze_ok and x.ndim == 1:
        x = x[None]
    if x.ndim != 2:
        raise RetrievalError(f"{what} must be a 2-D (N, D) array, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise RetrievalError(f"{what} contain NaN or infinite values")
    return np.ascontiguousarray(x, dtype=np.float32)
