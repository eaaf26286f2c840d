"""The global-descriptor index (faiss only): build, serialize, search.

Descriptors are L2-normalised, so inner product is cosine similarity and higher scores are better.
Kinds (ids are row numbers; every search setting is stored in the serialized index):

- ``flat``: `IndexFlatIP`, exact, no training.
- ``ivfflat``: `IndexIVFFlat`, an inner-product coarse quantizer over `nlist ~ 4 sqrt(N)` lists
  holding the exact vectors; a query scans the `nprobe` nearest lists.
- ``ivfpq``: `IndexIVFPQ`, the same lists holding product-quantized residuals (`m` bytes a vector).
- ``ivfpq-rerank``: that IVF-PQ search for `k x k_factor` rows, re-ranked with the exact vectors
  (`IndexRefineFlat`).
- ``hnsw``: `IndexHNSWFlat` (graph of `HNSW_M` links a node), exact vectors.
- ``auto``: `flat` below `AUTO_IVF_MIN` tiles, `ivfflat` from there on.

Why `auto` picks so (benchmarks/index.md, `tools/bench_index.py`: 1M synthetic descriptors with
the statistics of real 128-d XFeat ones, cross-date queries, one query at a time on the 2-core
development CPU): exact search costs 2-4 ms a query at 100k vectors and ~50 ms at 1M; IVF-flat
answers 1M in ~1.9 ms at recall@10 0.989, trains in ~25 s on a sample, is deterministic and no
bigger than flat. Real descriptors are concentrated (pairwise cosine 0.98-0.996), so the ten
nearest rows of a query lie within ~1e-3 of each other: 32-byte PQ codes cannot rank them
(recall@10 0.025 at 1M), re-ranking needs 64-byte codes and k x 128 candidates (0.973, and it
stores the exact vectors too), HNSW needs efSearch 256 (0.968, 1.5 ms) after a 4-minute
single-threaded build.

Training uses faiss' k-means with a fixed seed on a fixed, evenly spaced sample of rows, and HNSW
inserts with one thread, so the same descriptors always give the same serialized bytes (a resumed
build equals an uninterrupted one). The index travels inside the pack as the uint8 array
`serialize()` returns.
"""

from __future__ import annotations

import logging
import math
from contextlib import contextmanager

import faiss
import numpy as np

logger = logging.getLogger(__name__)

AUTO_IVF_MIN = 100_000  # `auto` switches from exact search to IVF-flat at this many tiles
IVF_MIN_TRAIN = 1024  # fewer vectors than this cannot train an IVF index well: fall back to flat
TRAIN_SEED = 1234  # k-means seed of both the coarse quantizer and the product quantizer
POINTS_PER_CENTROID = 39  # faiss' own lower bound for a well-posed k-means
TRAIN_POINTS_PER_LIST = 64  # the coarse quantizer trains on at most this many rows per list
TRAIN_ITERATIONS = 10  # ... for 10 k-means rounds: recall@10 at 1M as with 25 rounds on 4000 lists
MAX_PQ_BITS = 8
MAX_SUBQUANTIZERS = 64
IVFFLAT_PROBE_FRACTION = 32  # ivfflat scans nlist / 32 lists (>= 16): recall@10 ~0.99 at 1M
RERANK_K_FACTOR = 128  # ivfpq-rerank re-ranks k x 128 PQ candidates with the exact vectors
RERANK_SUB_DIMS = 2  # ... coded with 2-dim PQ sub-vectors (64 bytes for 128-d)
HNSW_M = 32  # links per HNSW node
HNSW_EF_CONSTRUCTION = 40
HNSW_EF_SEARCH = 256
# faiss parallelises a search over its queries: a single query gains nothing from more threads
# and, when the cores are busy (torch's threads in the same process, other processes), waits for
# them to be scheduled; flat search over 100k vectors took 15.5 ms a query on two threads against
# 4.3 ms on one (benchmarks/index.md). Batches smaller than this search on one thread.
PARALLEL_MIN_QUERIES = 16
KINDS = ("auto", "flat", "ivfflat", "ivfpq", "ivfpq-rerank", "hnsw")
TRAINED = ("ivfflat", "ivfpq", "ivfpq-rerank")


def _as_matrix(x: np.ndarray, name: str) -> np.ndarray:
    x = np.ascontiguousarray(x, dtype=np.float32)
    if x.ndim != 2:
        raise ValueError(f"{name} must be a (N, D) array, got shape {x.shape}")
    if not np.isfinite(x).all():
        raise ValueError(f"{name} contains NaN or inf")
    return x


def ivf_params(n: int) -> dict:
    """nlist, nprobe and the training sample size of an IVF index over `n` vectors.

    nlist ~ 4 sqrt(n), capped so each list gets >= 39 training points; the coarse k-means trains
    on at most 64 rows a list (evenly spaced: a spatially stratified sample, since rows follow the
    tile grid); nprobe scans ~1/32 of the lists, >= 16.
    """
    nlist = max(1, min(round(4 * math.sqrt(n)), n // POINTS_PER_CENTROID))
    nprobe = min(nlist, max(16, nlist // IVFFLAT_PROBE_FRACTION))
    return {"nlist": nlist, "nprobe": nprobe, "train": min(n, TRAIN_POINTS_PER_LIST * nlist)}


def ivfpq_params(n: int, d: int, sub_dims: int = 4) -> dict:
    """`ivf_params` plus m and nbits of the product quantizer, for `n` vectors of dimension `d`.

    nbits (<= 8) is capped so every PQ centroid gets >= 39 points; m is the largest divisor of d
    that is <= 64 and leaves sub-vectors of >= `sub_dims` dims (at most 64 bytes per code).
    """
    nbits = max(1, min(MAX_PQ_BITS, int(math.log2(max(2, n // POINTS_PER_CENTROID)))))
    m_cap = max(1, min(MAX_SUBQUANTIZERS, d // sub_dims))
    m = max(k for k in range(1, m_cap + 1) if d % k == 0)
    return {**ivf_params(n), "m": m, "nbits": nbits}


def build_index(desc: np.ndarray, kind: str = "auto") -> faiss.Index:
    """An inner-product index over `desc` (N, D) float32 L2-normalised rows; ids are row numbers.

    kind: one of KINDS (see the module docstring); "auto" is flat below 100k rows, else ivfflat.
    Too few rows to train an IVF index -> a flat index and a warning.
    """
    if kind not in KINDS:
        raise ValueError(f"index kind must be one of {KINDS}, got {kind!r}")
    desc = _as_matrix(desc, "descriptors")
    n, d = desc.shape
    if kind == "auto":
        kind = "ivfflat" if n >= AUTO_IVF_MIN else "flat"
    if kind in TRAINED and n < IVF_MIN_TRAIN:
        logger.warning("%d descriptors are too few to train an %s index (need %d); using an "
                       "exact flat index", n, kind, IVF_MIN_TRAIN)
        kind = "flat"
    if kind == "flat":
        index = faiss.IndexFlatIP(d)
        index.add(desc)
        return index
    if kind == "hnsw":
        return _build_hnsw(desc)
    return _build_ivf(desc, kind)


def _build_ivf(desc: np.ndarray, kind: str) -> faiss.Index:
    n, d = desc.shape
    if kind == "ivfflat":
        p = ivf_params(n)
    else:  # codes only pre-select for re-ranking: finer ones need a smaller k_factor
        p = ivfpq_params(n, d, RERANK_SUB_DIMS if kind == "ivfpq-rerank" else 4)
    quantizer = faiss.IndexFlatIP(d)
    if kind == "ivfflat":
        index = faiss.IndexIVFFlat(quantizer, d, p["nlist"], faiss.METRIC_INNER_PRODUCT)
    else:
        index = faiss.IndexIVFPQ(quantizer, d, p["nlist"], p["m"], p["nbits"],
                                 faiss.METRIC_INNER_PRODUCT)
        index.pq.cp.seed = TRAIN_SEED
    index.own_fields = True
    quantizer.this.disown()  # the IVF index owns and frees its quantizer
    index.cp.seed = TRAIN_SEED
    index.cp.spherical = True  # centroids of unit vectors are compared by inner product
    index.cp.niter = TRAIN_ITERATIONS
    rows = np.unique(np.linspace(0, n - 1, p["train"]).round().astype(np.int64))
    logger.info("training %s over %d of %d x %d descriptors: %s", kind, len(rows), n, d, p)
    index.train(desc[rows])
    index.nprobe = p["nprobe"]
    if kind == "ivfpq-rerank":
        refine = faiss.IndexRefineFlat(index)  # adds to the IVF-PQ and to its own exact store
        refine.own_fields = True
        index.this.disown()
        refine.k_factor = RERANK_K_FACTOR
        index = refine
    index.add(desc)
    return index


@contextmanager
def _one_thread():
    """faiss (OpenMP) on one thread of the calling thread, restored afterwards."""
    before = faiss.omp_get_max_threads()
    faiss.omp_set_num_threads(1)
    try:
        yield
    finally:
        faiss.omp_set_num_threads(before)


def _build_hnsw(desc: np.ndarray) -> faiss.Index:
    n, d = desc.shape
    index = faiss.IndexHNSWFlat(d, HNSW_M, faiss.METRIC_INNER_PRODUCT)
    index.hnsw.efConstruction = HNSW_EF_CONSTRUCTION
    index.hnsw.efSearch = HNSW_EF_SEARCH
    logger.info("inserting %d x %d descriptors into HNSW (M=%d, efConstruction=%d)", n, d,
                HNSW_M, HNSW_EF_CONSTRUCTION)
    with _one_thread():  # parallel inserts would link the graph in a timing-dependent order
        index.add(desc)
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
    if queries.shape[0] < PARALLEL_MIN_QUERIES:
        with _one_thread():
            scores, ids = index.search(queries, k)
    else:
        scores, ids = index.search(queries, k)
    scores = np.where(ids < 0, -np.inf, scores).astype(np.float32)
    return scores, ids.astype(np.int64)


def index_kind(index: faiss.Index) -> str:
    """One of KINDS but 'auto' (another faiss class -> its class name, lower-cased)."""
    index = faiss.downcast_index(index)
    if isinstance(index, faiss.IndexFlatIP):
        return "flat"
    if isinstance(index, faiss.IndexIVFFlat):
        return "ivfflat"
    if isinstance(index, faiss.IndexIVFPQ):
        return "ivfpq"
    if isinstance(index, faiss.IndexHNSWFlat):
        return "hnsw"
    if isinstance(index, faiss.IndexRefineFlat) and isinstance(
            faiss.downcast_index(index.base_index), faiss.IndexIVFPQ):
        return "ivfpq-rerank"
    return type(index).__name__.lower()
