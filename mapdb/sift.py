"""SIFT + ratio-test matching (OpenCV): the classical baseline of the paper's comparisons.

Same shapes as `mapdb.fine`: detect -> {keypoints (N, 2) x,y px, scores (N,), descriptors (N, 128)}.
"""

from __future__ import annotations

from typing import Optional

import cv2
import numpy as np

default_conf = {
    "max_keypoints": 4096,  # strongest responses kept
    "ratio": 0.8,  # Lowe's ratio test
}


def detect(image: np.ndarray, conf: Optional[dict] = None,
           region: Optional[tuple[float, float, float, float]] = None) -> dict:
    conf = {**default_conf, **(conf or {})}
    gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image
    mask = None
    if region is not None:
        h, w = gray.shape
        x0, y0, x1, y1 = (int(round(v)) for v in region)
        mask = np.zeros((h, w), np.uint8)
        mask[max(y0, 0):max(min(y1, h), 0), max(x0, 0):max(min(x1, w), 0)] = 255
    sift = cv2.SIFT_create(nfeatures=conf["max_keypoints"])
    kps, desc = sift.detectAndCompute(gray, mask)
    if desc is None or not kps:
        return {"keypoints": np.zeros((0, 2), np.float32), "scores": np.zeros(0, np.float32),
                "descriptors": np.zeros((0, 128), np.float32)}
    return {"keypoints": np.array([k.pt for k in kps], np.float32),
            "scores": np.array([k.response for k in kps], np.float32),
            "descriptors": desc.astype(np.float32)}


def match(d0: np.ndarray, d1: np.ndarray, ratio: float = default_conf["ratio"]) -> np.ndarray:
    """Ratio-test matches that are also mutual nearest neighbours -> (K, 2) index pairs."""
    if len(d0) < 2 or len(d1) < 2:
        return np.zeros((0, 2), np.int64)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    fwd = bf.knnMatch(d0, d1, k=2)
    back = {m.queryIdx: m.trainIdx for m in bf.match(d1, d0)}
    pairs = [(m.queryIdx, m.trainIdx) for m, n in (p for p in fwd if len(p) == 2)
             if m.distance < ratio * n.distance and back.get(m.trainIdx) == m.queryIdx]
    return np.array(pairs, np.int64).reshape(-1, 2)
