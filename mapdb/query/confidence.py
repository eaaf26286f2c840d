"""How likely a fix is right: a calibrated probability that it lies within 25 m.

Two ways a fix misses 25 m, and two factors:
- the wrong place (a chance match): a logistic model over what the verification saw, the
  inliers (log), how close the best rival elsewhere came (rival evidence / best evidence), and
  whether the fix came from a swept yaw hypothesis (one try among many). Its coefficients are
  fitted by `tools/calibrate_confidence.py` on simulated flights over the bundled sample maps,
  with relaxed acceptance so that wrong fixes occur, and shipped in `mapdb/data/confidence.json`
  with the command that made them. There every fix at the right place is within a few metres,
  so the model learns P(right place);
- the right place, imprecisely: from high up and without a logged attitude, a degree of tilt
  moves the camera tens of metres. `within(cov, 25)` is the probability mass of the fix's own
  covariance inside 25 m.
The confidence is their product; the benchmark reports its reliability on flights it never saw.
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


def place(inliers: int, rival_ratio: float, swept: bool) -> Optional[float]:
    """P(the fix is at the right place), None when no fitted model ships."""
    w = _weights()
    if w is None:
        return None
    z = float(features(inliers, rival_ratio, swept) @ w)
    return 1.0 / (1.0 + math.exp(-z))


_ANGLES = np.linspace(0.0, 2 * math.pi, 256, endpoint=False)
_DIRS = np.stack([np.cos(_ANGLES), np.sin(_ANGLES)])  # (2, 256) unit vectors


def within(cov, radius: float) -> float:
    """P(|e| < radius) for a 2-D e ~ N(0, cov): in polar coordinates the radial integral is
    closed, (1 - exp(-r^2 q / 2)) / q with q = u' cov^-1 u, leaving a smooth integral over the
    direction u (256 points: exact to ~1e-12 for any eccentricity a fix has)."""
    c = np.asarray(cov, np.float64)
    det = float(np.linalg.det(c))
    if not np.all(np.isfinite(c)) or det <= 0.0:
        return 1.0 if np.allclose(c, 0.0) else 0.0
    q = np.einsum("in,ij,jn->n", _DIRS, np.linalg.inv(c), _DIRS)
    mass = (1.0 - np.exp(-0.5 * radius ** 2 * q)) / q
    return float(min(max(mass.mean() / math.sqrt(det), 0.0), 1.0))


def confidence(inliers: int, rival_ratio: float, swept: bool, cov=None,
               radius: float = 25.0) -> Optional[float]:
    """P(error < `radius`) of a fix: P(right place) times, given the fix's horizontal covariance
    `cov` (m^2), its mass within `radius`. None when no fitted model ships."""
    p = place(inliers, rival_ratio, swept)
    if p is None or cov is None:
        return p
    return p * within(cov, radius)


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
