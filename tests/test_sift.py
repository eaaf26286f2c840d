import cv2
import numpy as np

from conftest import texture
from mapdb import fine, sift


def test_sift_matches_recover_a_known_homography():
    img = texture(320, 320, seed=3)
    h = np.array([[0.98, -0.17, 20.0], [0.17, 0.98, -8.0], [0.0, 0.0, 1.0]])
    warped = cv2.warpPerspective(img, h, (320, 320))
    a, b = sift.detect(img), sift.detect(warped)
    assert a["descriptors"].shape[1] == 128 and len(a["keypoints"]) > 50
    pairs = sift.match(a["descriptors"], b["descriptors"])
    est, inl = fine.estimate_homography(a["keypoints"][pairs[:, 0]], b["keypoints"][pairs[:, 1]])
    assert est is not None and inl.sum() >= 20
    assert np.allclose(fine.project(est, np.array([[160.0, 160.0]])), fine.project(h, np.array([[160.0, 160.0]])), atol=2)


def test_sift_empty_and_region():
    flat = np.full((64, 64, 3), 128, np.uint8)
    e = sift.detect(flat)
    assert e["keypoints"].shape == (0, 2) and e["descriptors"].shape == (0, 128)
    assert sift.match(e["descriptors"], e["descriptors"]).shape == (0, 2)
    img = texture(256, 256, seed=1)
    r = sift.detect(img, region=(0, 0, 128, 128))
    assert len(r["keypoints"]) and (r["keypoints"] < 129).all()
