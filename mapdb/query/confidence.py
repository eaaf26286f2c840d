"""How likely a fix is right: a calibrated probability that it lies within 25 m.

A logistic model over what the verification saw: the inliers (log), how close the best rival
elsewhere came (rival evidence / best evidence), and whether the fix came from a swept yaw
hypothesis (one try among many); times the chance, from the fix's own covariance, that a fix
at the right place is within 25 m. Its coefficients are fitted by `tools/calibrate_confidence.py`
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


def within(radius_m: float, cov: np.ndarray, n: int = 64) -> float:
    """P(|x| < radius) for x ~ N(0, cov), cov 2x2 in m^2: the polar integral
    1/(2 pi sqrt|cov|) * integral of (1 - exp(-r^2 a/2)) / a over the angle, a = u^T cov^-1 u
    (the trapezoid rule over a full period converges fast)."""
    cov = np.asarray(cov, np.float64)
    det = float(np.linalg.det(cov))
    if not np.isfinite(det) or det <= 0:
        return 0.0
    th = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    u = np.stack([np.cos(th), np.sin(th)], 1)
    a = np.einsum("ni,ij,nj->n", u, np.linalg.inv(cov), u)
    return float(min(1.0, np.mean((1.0 - np.exp(-radius_m ** 2 * a / 2)) / a) / math.sqrt(det)))


def confidence(inliers: int, rival_ratio: float, swept: bool,
               cov: Optional[np.ndarray] = None, radius_m: float = 25.0) -> Optional[float]:
    """P(error < 25 m) of a fix, None when no fitted model ships: P(the match is at the right
    place), the fitted logistic, times P(within 25 m of the truth | right place) from the fix's
    own (calibrated) covariance, so a right-place fix whose pose is poorly determined (a tilted
    view without logged attitude at altitude) is not reported as a sure one."""
    w = _weights()
    if w is None:
        return None
    z = float(features(inliers, rival_ratio, swept) @ w)
    p = 1.0 / (1.0 + math.exp(-z))
    return p if cov is None else p * within(radius_m, cov)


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
