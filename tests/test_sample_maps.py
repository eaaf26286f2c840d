"""mapdb/data/sample_maps/: the committed GeoTIFFs are what their README.md says (EPSG:32633,
0.5 m/px, co-registered, an invalid strip on the documented edge, JPEG tiles with overviews), and
tools/make_sample_map.py regenerates them byte for byte."""

from __future__ import annotations

import hashlib
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rasterio
from rasterio.windows import Window

from mapdb.tiling import open_mosaic

ROOT = Path(__file__).resolve().parents[1]
MAPS = ROOT / "mapdb" / "data" / "sample_maps"
NAMES = ("sample_summer.tif", "sample_autumn.tif")
REGEN_TIMEOUT_S = 60  # ~9 s on an idle 2-core machine; a busier one skips instead of stalling

# file -> (invalid edge, approximate invalid share from the README)
EDGES = {"sample_summer.tif": ("east", 0.09), "sample_autumn.tif": ("north", 0.07)}


@pytest.mark.parametrize("name", NAMES)
def test_sample_map_opens_as_documented(name):
    m = open_mosaic(MAPS / name)
    assert m.crs.to_epsg() == 32633
    assert m.res == pytest.approx(0.5, abs=1e-3)
    assert (m.width, m.height, m.count, m.dtype) == (1536, 1536, 3, "uint8")
    assert m.transform.almost_equals(rasterio.transform.from_origin(455000.0, 5411000.0, 0.5, 0.5))
    edge, share = EDGES[name]
    assert 1 - m.valid_fraction == pytest.approx(share, abs=0.03), m.valid_fraction
    # 768 m x 768 m = 0.59 km², less the invalid strip (geodesic, so within a percent)
    assert m.valid_area_m2 == pytest.approx(768.0 ** 2 * m.valid_fraction, rel=0.01)

    with rasterio.open(MAPS / name) as src:
        assert src.compression.name.lower() == "jpeg" and src.block_shapes[0] == (256, 256)
        assert src.overviews(1) == [2, 4]
        valid = src.read_masks(1, out_shape=(192, 192)) > 0
        rgb = src.read(out_shape=(3, 192, 192))
        # the outer 64 px of the strip at full resolution: masked and black (the RGB under the
        # mask is 0; nearer the strip's inner edge JPEG ringing leaves a few grey levels)
        w = (Window(src.width - 64, 0, 64, src.height) if edge == "east"
             else Window(0, 0, src.width, 64))
        assert not src.read_masks(1, window=w).any() and not src.read(window=w).any()
    assert 0 < valid.mean() < 1
    strip = valid[:, -4:] if edge == "east" else valid[:4, :]
    opposite = valid[:, :4] if edge == "east" else valid[-4:, :]
    assert not strip.any() and opposite.all()
    assert rgb[:, valid].std() > 20  # a textured scene, not a flat fill


def test_the_two_seasons_are_coregistered_and_differ():
    import cv2

    a, b = (open_mosaic(MAPS / n) for n in NAMES)
    assert a.transform == b.transform and a.crs == b.crs
    assert (a.width, a.height) == (b.width, b.height)
    grey, valid = [], []
    for n in NAMES:
        with rasterio.open(MAPS / n) as src:
            grey.append(src.read().mean(axis=0))
            valid.append(src.read_masks(1) > 0)
    both = valid[0] & valid[1]
    assert np.abs(grey[0] - grey[1])[both].mean() > 5  # another season, not a copy

    def edges(img):  # band-passed structure: roads, buildings, field borders
        return cv2.Laplacian(cv2.GaussianBlur(img, (0, 0), 4), cv2.CV_64F)[both]

    same = np.corrcoef(edges(grey[0]), edges(grey[1]))[0, 1]
    shifted = np.corrcoef(edges(grey[0]), edges(np.roll(grey[1], 40, axis=1)))[0, 1]
    assert same > 0.1 and same > 5 * abs(shifted), (same, shifted)  # the same ground, pixel
    # for pixel (~0.2 measured, ~0.01 when 20 m off)


def test_regenerating_gives_identical_bytes(tmp_path):
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, str(ROOT / "tools" / "make_sample_map.py"),
                               "--out", str(tmp_path)], capture_output=True, text=True,
                              timeout=REGEN_TIMEOUT_S, cwd=tmp_path, check=False)
    except subprocess.TimeoutExpired:
        pytest.skip(f"make_sample_map.py took over {REGEN_TIMEOUT_S} s on this machine")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert sorted(p.name for p in tmp_path.glob("*.tif")) == sorted(NAMES)
    for name in NAMES:
        new = hashlib.sha256((tmp_path / name).read_bytes()).hexdigest()
        old = hashlib.sha256((MAPS / name).read_bytes()).hexdigest()
        took = time.perf_counter() - t0
        assert new == old, f"{name} differs from the committed file (regenerated in {took:.0f} s)"
