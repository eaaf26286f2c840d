"""The fix confidence model: features, the weighted logistic fit, the shipped coefficients."""

from __future__ import annotations

import json
import math

import numpy as np

from mapdb.evaluate import reliability
from mapdb.query import confidence as conf


def test_fit_recovers_a_known_logistic_and_honours_weights():
    rng = np.random.default_rng(0)
    n = 4000
    inl = rng.integers(5, 300, n)
    x = np.stack([conf.features(int(i), r, False) for i, r in zip(inl, rng.uniform(0, 1, n))])
    true = np.array([-10.0, 3.0, -2.0, 0.0])
    y = rng.random(n) < 1 / (1 + np.exp(-(x @ true)))
    w = conf.fit(x, y.astype(float), l2=1e-6)
    assert np.allclose(w[:3], true[:3], atol=0.6)
    # weighting the wrong samples up moves the probabilities down
    heavier = conf.fit(x, y.astype(float), np.where(y, 1.0, 3.0), l2=1e-6)
    assert heavier[0] < w[0]
    rel = reliability(1 / (1 + np.exp(-(x @ w))), y)
    assert all(abs(b["predicted"] - b["observed"]) < 0.1 for b in rel if b["n"] > 200)


def test_the_shipped_model_orders_fixes_sensibly():
    model = json.loads(conf.MODEL.read_text())
    assert model["features"] == list(conf.FEATURES) and "command" in model
    weak, strong = conf.confidence(12, 0.0, False), conf.confidence(300, 0.0, False)
    assert 0 <= weak < strong <= 1
    assert conf.confidence(60, 0.9, False) < conf.confidence(60, 0.0, False)  # a close rival
    assert math.isclose(sum(b["n"] for b in model["training_reliability"]),
                        model["samples_inside"] + model["samples_outside"])


def test_within_is_the_gaussian_mass_inside_the_radius():
    # isotropic: the Rayleigh law, closed form
    for sigma in (1.0, 10.0, 25.0, 80.0):
        want = 1 - math.exp(-25.0 ** 2 / (2 * sigma ** 2))
        assert math.isclose(conf.within(sigma ** 2 * np.eye(2), 25.0), want, abs_tol=1e-9)
    # elongated and correlated: against sampling
    rng = np.random.default_rng(1)
    a = np.array([[3.0, 1.0], [0.5, 0.4]]) * 12.0
    cov = a @ a.T
    e = rng.multivariate_normal([0, 0], cov, 400_000)
    mc = float(np.mean(np.hypot(e[:, 0], e[:, 1]) < 25.0))
    assert abs(conf.within(cov, 25.0) - mc) < 3e-3
    assert conf.within(np.zeros((2, 2)), 25.0) == 1.0  # a point: certainly inside


def test_an_imprecise_fix_is_less_confident_than_a_precise_one_at_the_same_place():
    place = conf.confidence(200, 0.0, False)
    precise = conf.confidence(200, 0.0, False, 3.0 ** 2 * np.eye(2))
    loose = conf.confidence(200, 0.0, False, 30.0 ** 2 * np.eye(2))
    assert math.isclose(precise, place, rel_tol=1e-6)
    assert loose < 0.6 * place
