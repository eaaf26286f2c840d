"""The global-descriptor index: flat and IVF-PQ, serialization, search semantics."""

from __future__ import annotations

import logging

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


def test_auto_is_flat_for_small_packs():
    assert fi.index_kind(fi.build_index(unit_rows(2000, 16), "auto")) == "flat"
    assert fi.AUTO_IVFPQ_MIN == 100_000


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


def test_too_few_vectors_for_ivfpq_fall_back_to_flat(caplog):
    x = unit_rows(200, 16)
    with caplog.at_level(logging.WARNING, logger="mapdb.index"):
        idx = fi.build_index(x, "ivfpq")
    assert fi.index_kind(idx) == "flat" and "too few" in caplog.text


@pytest.mark.parametrize("kind", ["flat", "ivfpq"])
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
    if kind == "ivfpq":
        assert back.nprobe == idx.nprobe  # search settings travel with the bytes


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
        fi.build_index(unit_rows(5, 8), "hnsw")
    with pytest.raises(ValueError, match="NaN"):
        fi.build_index(np.full((3, 4), np.nan, np.float32), "flat")
    with pytest.raises(ValueError, match="k must"):
        fi.search(idx, unit_rows(1, 8), 0)
