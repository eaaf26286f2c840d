"""The global-descriptor index: every kind, the auto choice, serialization, search semantics."""

from __future__ import annotations

import logging

import faiss
import numpy as np
import pytest

from mapdb import index as fi



def unit_rows(n: int, d: int, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_flat_self_query_returns_itself_first():
    x = unit_rows(500, 32)
    idx = fi.build_index(x, "flat")
    assert fi.index_kind(idx) == "flat" and idx.ntotal == 500
    scores, ids = fi.search(idx, x, 3)
    assert scores.shape == ids.shape == (500, 3) and ids.dtype == np.int64
    np.testing.assert_array_equal(ids[:, 0], np.arange(500))
    np.testing.assert_allclose(scores[:, 0], 1.0, atol=1e-5)
    assert np.all(np.diff(scores, axis=1) <= 0)  # best first
    exact = x @ x[7]
    np.testing.assert_allclose(scores[7], np.sort(exact)[::-1][:3], atol=1e-5)


def clustered_rows(n: int, d: int, seed: int = 0) -> np.ndarray:
    """Unit rows concentrated on a small cap in clusters, like real global descriptors (pairwise
    cosine ~0.99): harder to index than isotropic ones."""
    rng = np.random.default_rng(seed)
    centres = rng.standard_normal((16, d)) * 0.15 + 1.0
    x = centres[rng.integers(0, 16, n)] + 0.05 * rng.standard_normal((n, d))
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def recall_at_10(idx, x: np.ndarray, q: np.ndarray) -> float:
    _, truth = fi.search(fi.build_index(x, "flat"), q, 10)
    _, ids = fi.search(idx, q, 10)
    return float(np.mean([len(set(a) & set(b)) / 10 for a, b in zip(ids, truth)]))


def test_auto_is_flat_for_small_packs():
    assert fi.index_kind(fi.build_index(unit_rows(2000, 16), "auto")) == "flat"
    assert fi.AUTO_IVF_MIN == 100_000


def test_auto_switches_to_ivfflat_at_the_threshold(monkeypatch):
    x = clustered_rows(3000, 32)
    monkeypatch.setattr(fi, "AUTO_IVF_MIN", 3000)
    assert fi.index_kind(fi.build_index(x, "auto")) == "ivfflat"
    assert fi.index_kind(fi.build_index(x[:2999], "auto")) == "flat"


@pytest.mark.parametrize("kind", ["ivfflat", "ivfpq-rerank", "hnsw"])
def test_approximate_kinds_keep_recall(kind):
    x = clustered_rows(4000, 64, seed=5)
    idx = fi.build_index(x, kind)
    assert fi.index_kind(idx) == kind and idx.ntotal == 4000
    rng = np.random.default_rng(6)
    q = x[rng.choice(4000, 100, replace=False)] + 0.01 * rng.standard_normal((100, 64))
    q = (q / np.linalg.norm(q, axis=1, keepdims=True)).astype(np.float32)
    assert recall_at_10(idx, x, q) >= 0.9
    scores, ids = fi.search(idx, x[:20], 10)  # a row finds itself first, at cosine 1
    np.testing.assert_array_equal(ids[:, 0], np.arange(20))
    np.testing.assert_allclose(scores[:, 0], 1.0, atol=1e-4)
    assert np.all(np.diff(scores, axis=1) <= 1e-6)


def test_ivf_kinds_follow_their_params():
    threads = faiss.omp_get_max_threads()  # whatever mapdb.threads set it to so far
    x = clustered_rows(3000, 64, seed=7)
    flat_ivf = fi.build_index(x, "ivfflat")
    p = fi.ivf_params(3000)
    assert flat_ivf.nlist == p["nlist"] and flat_ivf.nprobe == p["nprobe"]
    rr = fi.build_index(x, "ivfpq-rerank")
    assert rr.k_factor == fi.RERANK_K_FACTOR
    base = faiss.downcast_index(rr.base_index)
    assert base.nprobe == p["nprobe"] and base.pq.M == 64 // fi.RERANK_SUB_DIMS
    assert base.ntotal == 3000  # added once, through the refine index
    h = fi.build_index(x, "hnsw")
    assert h.hnsw.efSearch == fi.HNSW_EF_SEARCH
    assert faiss.omp_get_max_threads() == threads  # the one-thread insert restored the setting


@pytest.mark.parametrize("kind", ["ivfflat", "ivfpq-rerank", "hnsw"])
def test_new_kinds_are_deterministic(kind):
    x = clustered_rows(2000, 32, seed=8)
    a, b = fi.serialize(fi.build_index(x, kind)), fi.serialize(fi.build_index(x, kind))
    np.testing.assert_array_equal(a, b)


def test_ivf_trains_on_an_evenly_spaced_sample():
    p = fi.ivf_params(1_000_000)
    assert p["nlist"] == 4000 and p["train"] == 4000 * fi.TRAIN_POINTS_PER_LIST
    assert fi.ivf_params(2000)["train"] == 2000  # small sets train on every row


def test_single_queries_search_on_one_thread(monkeypatch):
    faiss.omp_set_num_threads(2)  # as if two were configured: batches use them, singles not
    seen = []
    idx = fi.build_index(unit_rows(300, 8), "flat")

    class Spy:
        d, ntotal = idx.d, idx.ntotal

        def search(self, q, k):
            seen.append((len(q), faiss.omp_get_max_threads()))
            return idx.search(q, k)

    fi.search(Spy(), unit_rows(1, 8), 3)
    fi.search(Spy(), unit_rows(fi.PARALLEL_MIN_QUERIES, 8), 3)
    assert seen == [(1, 1), (fi.PARALLEL_MIN_QUERIES, 2)]
    assert faiss.omp_get_max_threads() == 2


def test_ivfpq_on_3000_vectors():
    x = unit_rows(3000, 64, seed=1)
    idx = fi.build_index(x, "ivfpq")
    assert fi.index_kind(idx) == "ivfpq" and idx.ntotal == 3000
    p = fi.ivfpq_params(3000, 64)
    assert idx.nlist == p["nlist"] and idx.pq.M == p["m"] and 64 % p["m"] == 0
    assert idx.nprobe == p["nprobe"]
    q = x[::10]
    scores, ids = fi.search(idx, q, 10)
    recall10 = np.mean([(ids[j] == 10 * j).any() for j in range(len(q))])
    assert recall10 >= 0.95
    # a perturbed query still finds its source row (not only exact self-matches)
    noisy = q + 0.05 * unit_rows(len(q), 64, seed=2)
    noisy /= np.linalg.norm(noisy, axis=1, keepdims=True)
    _, ids = fi.search(idx, noisy, 10)
    assert np.mean([(ids[j] == 10 * j).any() for j in range(len(q))]) >= 0.9


def test_ivfpq_training_is_deterministic():
    x = unit_rows(1500, 32, seed=3)
    a, b = fi.serialize(fi.build_index(x, "ivfpq")), fi.serialize(fi.build_index(x, "ivfpq"))
    np.testing.assert_array_equal(a, b)


def test_ivfpq_params_follow_the_rules():
    for n, d in [(3000, 64), (100_000, 256), (2_000_000, 384), (1024, 1000), (50_000, 7)]:
        p = fi.ivfpq_params(n, d)
        assert d % p["m"] == 0 and p["m"] <= 64
        assert p["nlist"] <= round(4 * np.sqrt(n)) and n // p["nlist"] >= 39
        assert 1 <= p["nbits"] <= 8 and n >= 39 * 2 ** p["nbits"]
        assert 1 <= p["nprobe"] <= p["nlist"]
    assert fi.ivfpq_params(1_000_000, 256)["nlist"] == 4000


@pytest.mark.parametrize("kind", ["ivfflat", "ivfpq", "ivfpq-rerank"])
def test_too_few_vectors_for_ivf_fall_back_to_flat(caplog, kind):
    x = unit_rows(200, 16)
    with caplog.at_level(logging.WARNING, logger="mapdb.index"):
        idx = fi.build_index(x, kind)
    assert fi.index_kind(idx) == "flat" and "too few" in caplog.text


@pytest.mark.parametrize("kind", ["flat", "ivfflat", "ivfpq", "ivfpq-rerank", "hnsw"])
def test_serialize_round_trip(kind):
    x = unit_rows(1200, 24, seed=4)
    idx = fi.build_index(x, kind)
    arr = fi.serialize(idx)
    assert arr.dtype == np.uint8 and arr.ndim == 1
    back = fi.deserialize(arr)
    assert fi.index_kind(back) == kind and back.ntotal == 1200
    q = x[:50]
    s1, i1 = fi.search(idx, q, 5)
    s2, i2 = fi.search(back, q, 5)
    np.testing.assert_array_equal(i1, i2)
    np.testing.assert_allclose(s1, s2)
    # search settings travel with the bytes
    if kind in ("ivfflat", "ivfpq"):
        assert back.nprobe == idx.nprobe
    if kind == "ivfpq-rerank":
        assert back.k_factor == idx.k_factor
        assert faiss.downcast_index(back.base_index).nprobe == fi.ivf_params(1200)["nprobe"]
    if kind == "hnsw":
        assert back.hnsw.efSearch == fi.HNSW_EF_SEARCH


def test_k_larger_than_n_pads_with_minus_one():
    x = unit_rows(4, 8)
    scores, ids = fi.search(fi.build_index(x, "flat"), x[:2], 7)
    assert ids.shape == (2, 7)
    assert (ids[:, 4:] == -1).all() and np.isneginf(scores[:, 4:]).all()
    assert sorted(ids[0, :4].tolist()) == [0, 1, 2, 3]


def test_empty_index_and_input_checks():
    idx = fi.build_index(np.zeros((0, 8), np.float32), "flat")
    scores, ids = fi.search(idx, unit_rows(3, 8), 2)
    assert (ids == -1).all() and np.isneginf(scores).all()
    with pytest.raises(ValueError, match="dimension"):
        fi.search(fi.build_index(unit_rows(5, 8), "flat"), unit_rows(1, 9), 1)
    with pytest.raises(ValueError, match="kind"):
        fi.build_index(unit_rows(5, 8), "lsh")
    with pytest.raises(ValueError, match="NaN"):
        fi.build_index(np.full((3, 4), np.nan, np.float32), "flat")
    with pytest.raises(ValueError, match="k must"):
        fi.search(idx, unit_rows(1, 8), 0)


def test_cli_offers_every_kind():
    from mapdb.cli import build

    opt = next(p for p in build.params if p.name == "index_kind")
    assert tuple(opt.type.choices) == fi.KINDS  # cli.py keeps its own list (no faiss import)
