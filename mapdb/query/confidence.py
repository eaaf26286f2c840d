"""How likely a fix is right: a calibrated probability that it lies within 25 m.

A logistic model over what the verification saw: the inliers (log), how close the best rival
elsewhere came (rival evidence / best evidence), and whether the fix came from a swept yaw
hypothesis (one try among many). Its coefficients are fitted by `tools/calibrate_confidence.py`
on simulated flights over the bundled sample maps, with relaxed acceptance so that wrong fixes
occur, and shipped in `mapdb/data/confidence.json` with the command that made them; the
benchmark reports the reliability curve on flights it never saw.
"""

from __future__ import annotations

import json
import math
from functools import lru_cache
from pathlib import Path
from typing import Optional

import numpy as np

MODEL = Path(__file__).resolve().parents[1] / "data" / "confidence.json"
FEATURES = ("bias", "log_inliers", "rival_ratio", "swept")


def features(inliers: int, rival_ratio: float, swept: bool) -> np.ndarray:
    return np.array([1.0, math.log(max(inliers, 1)), min(max(rival_ratio, 0.0), 1.0),
                     1.0 if swept else 0.0])


@lru_cache(maxsize=1)
def _weights(path: str = str(MODEL)) -> Optional[np.ndarray]:
    p = Path(path)
    if not p.is_file():
        return None
    data = json.loads(p.read_text())
    if list(data.get("features", [])) != list(FEATURES):
        return None
    return np.asarray(data["weights"], np.float64)


def confidence(inliers: int, rival_ratio: float, swept: bool) -> Optional[float]:
    """P(error < 25 m) of a fix, None when no fitted model ships."""
    w = _weights()
    if w is None:
        return None
    z = float(features(inliers, rival_ratio, swept) @ w)
    return 1.0 / (1.0 + math.exp(-z))


def fit(x: np.ndarray, y: np.ndarray, weights: Optional[np.ndarray] = None, l2: float = 1e-2,
        iters: int = 50) -> np.ndarray:
    """Weighted logistic regression by iteratively reweighted least squares (ridge on all but
    the bias)."""
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    sw = np.ones(len(y)) if weights is None else np.asarray(weights, np.float64)
    w = np.zeros(x.shape[1])
    reg = l2 * np.eye(x.shape[1])
    reg[0, 0] = 0.0
    for _ in range(iters):
        p = 1.0 / (1.0 + np.exp(-(x @ w)))
        g = x.T @ (sw * (p - y)) + reg @ w
        h = (x * (sw * p * (1 - p))[:, None]).T @ x + reg + 1e-9 * np.eye(x.shape[1])
        step = np.linalg.solve(h, g)
        w -= step
        if np.abs(step).max() < 1e-8:
            break
    return w
