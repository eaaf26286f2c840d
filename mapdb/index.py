"""The global-descriptor index (faiss only): build, serialize, search.

Descriptors are L2-normalised, so inner product is cosine similarity and higher scores are better.
Two kinds:

- ``flat``: `IndexFlatIP`, exact, no training; the default below `AUTO_IVFPQ_MIN` tiles.
- ``ivfpq``: `IndexIVFPQ` with an inner-product coarse quantizer, `nlist ~ 4 sqrt(N)` lists and `m`
  sub-quantizers dividing `D`. Training uses faiss' own k-means with a fixed seed on one fixed
  sample, so the same descriptors always give the same serialized bytes.

The index travels inside the pack as the uint8 array `serialize()` returns.
"""

from __future__ import annotations

import logging
import math

import faiss
import numpy as np

logger = logging.getLogger(__name__)

AUTO_IVFPQ_MIN = 100_000  # `auto` switches from exact search to IVF-PQ at this many tiles
IVFPQ_MIN_TRAIN = 1024  # fewer vectors than this cannot train IVF-PQ well: fall back to flat
TRAIN_SEED = 1234  # k-means seed of both the coarse quantizer and the product quantizer
POINTS_PER_CENTROID = 39  # faiss' own lower bound for a well-posed k-means
MAX_PQ_BITS = 8
MAX_SUBQUANTIZERS = 64
KINDS = ("auto", "flat", "ivfpq")


def _as_matrix(x: np.ndarray, name: str) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise ValueError(f"{name} must be a (N, D) array, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf")
    return x


def ivfpq_params(n: int, d: int) -> dict:
    """nlist, m, nbits and nprobe for `n` vectors of dimension `d`.

    nlist ~ 4 sqrt(n), capped so each list gets >= 39 training points; nbits (<= 8) likewise so
    every PQ centroid gets >= 39 points; m is the largest divisor of d that is <= 64 and leaves
    sub-vectors of >= 4 dims (at most 64 bytes per code); nprobe scans ~1/32 of the lists, >= 16.
    """
    nlist = max(1, min(round(4 * math.sqrt(n)), n // POINTS_PER_CENTROID))
    nbits = max(1, min(MAX_PQ_BITS, int(math.log2(max(2, n // POINTS_PER_CENTROID)))))
    m_cap = max(1, min(MAX_SUBQUANTIZERS, d // 4))
    m = max(k for k in range(1, m_cap + 1) if d % k == 0)
    nprobe = min(nlist, max(16, nlist // 32))
    return {"nlist": nlist, "m": m, "nbits": nbits, "nprobe": nprobe}


def build_index(desc: np.ndarray, kind: str = "auto") -> faiss.Index:
    """An inner-product index over `desc` (N, D) float32 L2-normalised rows; ids are row numbers.

    kind: "flat" (exact), "ivfpq" (approximate, compact), or "auto" (flat below 100k rows).
    Too few rows to train IVF-PQ -> a flat index and a warning.
    """
    if kind not in KINDS:
        raise ValueError(f"index kind must be one of {KINDS}, got {kind!r}")
    desc = _as_matrix(desc, "descriptors")
    n, d = desc.shape
    if kind == "auto":
        kind = "ivfpq" if n >= AUTO_IVFPQ_MIN else "flat"
    if kind == "ivfpq" and n < IVFPQ_MIN_TRAIN:
        logger.warning("%d descriptors are too few to train an IVF-PQ index (need %d); "
                       "using an exact flat index", n, IVFPQ_MIN_TRAIN)
        kind = "flat"
    if kind == "flat":
        index = faiss.IndexFlatIP(d)
        index.add(desc)
        return index

    p = ivfpq_params(n, d)
    quantizer = faiss.IndexFlatIP(d)
    index = faiss.IndexIVFPQ(quantizer, d, p["nlist"], p["m"], p["nbits"],
                             faiss.METRIC_INNER_PRODUCT)
    index.own_fields = True
    quantizer.this.disown()  # the IVF index owns and frees its quantizer
    index.cp.seed = TRAIN_SEED
    index.pq.cp.seed = TRAIN_SEED
    index.cp.spherical = True  # centroids of unit vectors are compared by inner product
    logger.info("training IVF-PQ over %d x %d descriptors: %s", n, d, p)
    index.train(desc)
    index.add(desc)
    index.nprobe = p["nprobe"]
    return index


def serialize(index: faiss.Index) -> np.ndarray:
    """The index as a 1-D uint8 array (faiss' own format), for storage in the pack."""
    return np.asarray(faiss.serialize_index(index), dtype=np.uint8)


def deserialize(arr: np.ndarray) -> faiss.Index:
    """Inverse of `serialize`."""
    arr = np.ascontiguousarray(arr, dtype=np.uint8).reshape(-1)
    return faiss.deserialize_index(arr)


def search(index: faiss.Index, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Top-k rows per query: (scores (M, k) float32, ids (M, k) int64), best first.

    Where fewer than k rows exist (k > N, or IVF lists too sparse) ids are -1 and scores -inf.
    """
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    queries = _as_matrix(queries, "queries")
    if queries.shape[1] != index.d:
        raise ValueError(f"queries have dimension {queries.shape[1]}, the index {index.d}")
    if queries.shape[0] == 0 or index.ntotal == 0:
        m = queries.shape[0]
        return np.full((m, k), -np.inf, np.float32), np.full((m, k), -1, np.int64)
    scores, ids = index.search(queries, k)
    scores = np.where(ids < 0, -np.inf, scores).astype(np.float32)
    return scores, ids.astype(np.int64)


def index_kind(index: faiss.Index) -> str:
    """'flat' or 'ivfpq' (another faiss class -> its class name, lower-cased)."""
    index = faiss.downcast_index(index)
    if isinstance(index, faiss.IndexFlatIP):
        return "flat"
    if isinstance(index, faiss.IndexIVFPQ):
        return "ivfpq"
    return type(index).__name__.lower()
