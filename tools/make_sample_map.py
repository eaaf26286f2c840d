"""Generate mapdb/data/sample_maps/ (package data, so `mapdb demo` works from a wheel): one synthetic mixed landscape, georeferenced, in two seasons.

    python tools/make_sample_map.py [--out mapdb/data/sample_maps] [--seed 0]

The place is a village of street grids in a patchwork of small fields. The village (about 40 % of
the area) has detached and terraced houses with gabled, hipped and flat roofs (ridge lines,
chimneys, solar panels), yards with driveways, patios, pools, sheds, garden beds, fences and hedges,
parked cars, a school with a schoolyard and a car park, a supermarket, a church with a cemetery,
apartment blocks and a park with a pond. Around it: fields of 30-150 m with crop rows, tramlines,
grass margins, farm tracks and hedgerows, woods of individual crowns, an orchard, a farm, a sports
ground and a meandering river with banks, riparian trees and bridges; asphalt roads with edge and
centre lines and zebra crossings.

The layout is made once from the seed; each season then renders it with its own crops (some fields
ploughed), lawns, foliage, water level, pool covers, parked cars, a few new and demolished buildings
and its own sun, so shadows fall another way. Roads, buildings and field boundaries persist, so
there is matchable structure at the 20-100 m scale everywhere. Pixels are shaded from a height
model (Lambert + cast shadows), blurred like a camera and given sensor noise.

Output: sample_summer.tif, sample_autumn.tif: 1536 x 1536 RGB uint8, EPSG:32633, 0.5 m/px,
JPEG (YCbCr) in 256 px tiles with 2x/4x overviews and an internal validity mask (an invalid strip
along the east edge in summer, the north edge in autumn). Deterministic: the same seed writes the
same bytes (with the same GDAL/libjpeg). Needs numpy, OpenCV and rasterio only.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import rasterio
from rasterio.enums import Resampling
from rasterio.transform import from_origin

SIZE = 1536  # pixels per side
RES = 0.5  # metres per pixel; object sizes below are in pixels at this resolution
CRS = "EPSG:32633"  # UTM 33N; a fictitious place in the fields of southern Bohemia
ORIGIN = (455000.0, 5411000.0)  # upper-left corner (x, y)
SEASONS = {  # sun azimuth (deg clockwise from north), elevation, ambient share, colour grade
    "summer": {"sun_az": 145.0, "sun_el": 58.0, "ambient": 0.40, "grade": (1.00, 1.00, 1.02),
               "exposure": 1.0},
    "autumn": {"sun_az": 205.0, "sun_el": 38.0, "ambient": 0.46, "grade": (1.05, 1.0, 0.91),
               "exposure": 0.95},
}
JPEG_QUALITY = 90

Colour = tuple[float, float, float]

# ground materials: FIXED pixels keep the layout's albedo in both seasons (asphalt, paint,
# paving, gravel); the others are coloured per season
FIXED, GRASS, LAWN, MEADOW, FIELD, FOREST, GARDEN, SPORT, HEDGE, POOL, WATER, BANK = range(12)

ASPHALT: Colour = (0.35, 0.35, 0.36)
PAINT: Colour = (0.86, 0.86, 0.83)
CONCRETE: Colour = (0.64, 0.63, 0.60)
GRAVEL: Colour = (0.62, 0.58, 0.50)
DIRT: Colour = (0.54, 0.47, 0.38)
FENCE: Colour = (0.30, 0.27, 0.24)
DRIVES: list[Colour] = [CONCRETE, (0.56, 0.46, 0.41), GRAVEL, (0.40, 0.40, 0.41),
                        (0.70, 0.66, 0.58)]  # concrete, red pavers, gravel, asphalt, sandstone


@dataclass
class Field:
    poly: np.ndarray  # (K, 2) float pixel coordinates (x, y), convex
    use: str  # crop name, 'meadow', 'forest', 'orchard', 'farm'
    angle: float  # row direction, radians
    period: float  # row spacing in pixels
    autumn: str  # what the parcel is in autumn (crop state)
    autumn_angle: float  # new row direction after ploughing
    in_town: bool = False  # inside the village outline (mostly built over)


@dataclass
class Building:
    cx: float
    cy: float
    length: float  # along the ridge, px
    width: float
    angle: float  # radians, ridge direction
    height: float  # ridge / roof height, m
    eave: float  # eave height, m
    roof: str  # 'gable', 'hip', 'flat', 'dome'
    colour: Colour
    chimney: bool = False
    season: str = "both"  # 'both', 'summer' (demolished by autumn), 'autumn' (built since)
    solar: str = ""  # '' none, 'both' panels in both seasons, 'autumn' installed since
    parent: Building | None = None  # a wing stands and falls with its main building


@dataclass
class Car:
    x: float
    y: float
    angle: float  # radians, long axis
    colour: Colour
    season: str = "both"  # 'both', 'summer', 'autumn': parked there in that season only
    length: float = 9.0  # px (4.5 m)
    width: float = 3.8
    height: float = 1.5  # m


@dataclass
class Tree:
    x: float
    y: float
    r: float  # crown radius, px
    height: float  # m
    conifer: bool
    autumn: str  # 'green', 'yellow', 'orange', 'red', 'brown', 'bare', 'felled'
    tint: float  # per-tree colour variation


# --------------------------------------------------------------------------- noise and geometry


def value_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Smooth noise in about [-1, 1] with features of `cell` pixels (cubic-upsampled grid)."""
    h, w = shape
    gh, gw = math.ceil(h / cell) + 3, math.ceil(w / cell) + 3
    grid = rng.uniform(-1, 1, (gh, gw)).astype(np.float32)
    big = cv2.resize(grid, (int(gw * cell), int(gh * cell)), interpolation=cv2.INTER_CUBIC)
    return big[int(cell): int(cell) + h, int(cell): int(cell) + w]


def fbm(rng: np.random.Generator, shape: tuple[int, int], cells: list[float]) -> np.ndarray:
    out = np.zeros(shape, np.float32)
    for i, c in enumerate(cells):
        out += value_noise(rng, shape, c) * 0.6 ** i
    return out / sum(0.6 ** i for i in range(len(cells)))


def clip_halfplane(poly: np.ndarray, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """The part of convex `poly` where (x - p) . n >= 0 (Sutherland-Hodgman, one plane)."""
    out = []
    k = len(poly)
    for i in range(k):
        a, b = poly[i], poly[(i + 1) % k]
        da, db = (a - p) @ n, (b - p) @ n
        if da >= 0:
            out.append(a)
        if (da >= 0) != (db >= 0):
            out.append(a + (b - a) * (da / (da - db)))
    return np.array(out)


def poly_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, 1)) - np.dot(y, np.roll(x, 1))))


def split_parcels(rng: np.random.Generator, poly: np.ndarray, min_area: float) -> list[np.ndarray]:
    """Recursive straight cuts across the longest axis: field-like convex parcels."""
    area = poly_area(poly)
    if area < min_area or (area < 2.5 * min_area and rng.random() < 0.4):
        return [poly]
    centre = poly.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((poly - centre).T))
    axis = vecs[:, -1]  # longest direction: cut across it
    ang = math.atan2(axis[1], axis[0]) + rng.normal(0, 0.18)
    n = np.array([math.cos(ang), math.sin(ang)])
    proj = (poly - centre) @ n
    p = centre + n * (proj.min() + (proj.max() - proj.min()) * rng.uniform(0.35, 0.65))
    a, b = clip_halfplane(poly, p, n), clip_halfplane(poly, p, -n)
    if len(a) < 3 or len(b) < 3 or min(poly_area(a), poly_area(b)) < 0.25 * min_area:
        return [poly]
    return split_parcels(rng, a, min_area) + split_parcels(rng, b, min_area)


def polyline_dist(pts: np.ndarray, shape: tuple[int, int], width: int) -> np.ndarray:
    """Mask of pixels within width/2 of a polyline."""
    m = np.zeros(shape, np.uint8)
    cv2.polylines(m, [np.round(pts * 16).astype(np.int32)], False, 1, max(1, int(width)),
                  lineType=cv2.LINE_8, shift=4)
    return m.astype(bool)


def fill(mask_shape: tuple[int, int], polys: list[np.ndarray], offset=(0.0, 0.0)) -> np.ndarray:
    m = np.zeros(mask_shape, np.uint8)
    pts = [np.round((p - np.asarray(offset)) * 16).astype(np.int32) for p in polys]
    cv2.fillPoly(m, pts, 1, lineType=cv2.LINE_8, shift=4)
    return m.astype(bool)


def curve(rng: np.random.Generator, start: np.ndarray, end: np.ndarray, wiggle: float,
          n: int = 64) -> np.ndarray:
    t = np.linspace(0, 1, n)[:, None]
    d = end - start
    normal = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    bend = sum(rng.uniform(-1, 1) * wiggle / (k + 1) * np.sin(np.pi * (k + 1) * t)
               for k in range(3))
    return start + d * t + normal * bend


def offset_line(pts: np.ndarray, d: float) -> np.ndarray:
    t = np.gradient(pts, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True) + 1e-9
    return pts + np.stack([-t[:, 1], t[:, 0]], axis=1) * d


def resample(pts: np.ndarray, step: float) -> tuple[np.ndarray, np.ndarray]:
    """Points every `step` px along a polyline and the unit tangents there."""
    cum = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
    s = np.arange(0, cum[-1], step)
    p = np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=1)
    q = np.stack([np.interp(s + 1, cum, pts[:, 0]), np.interp(s + 1, cum, pts[:, 1])], axis=1)
    t = q - p
    return p, t / (np.linalg.norm(t, axis=1, keepdims=True) + 1e-9)


def rect(c: np.ndarray, u: np.ndarray, hl: float, hw: float) -> np.ndarray:
    """Corners of the rectangle centred at c with half sizes hl along unit u and hw across."""
    v = np.array([-u[1], u[0]])
    return np.array([c + u * hl + v * hw, c - u * hl + v * hw, c - u * hl - v * hw,
                     c + u * hl - v * hw])


def corners(b: Building, grow: float = 0.0) -> np.ndarray:
    u = np.array([math.cos(b.angle), math.sin(b.angle)])
    return rect(np.array([b.cx, b.cy]), u, b.length / 2 + grow, b.width / 2 + grow)


# --------------------------------------------------------------------------- the ground layout


class Canvas:
    """The persistent ground: a material per pixel, the albedo of FIXED pixels, a per-object tint
    for the seasonal ones, the field parcel of FIELD pixels and the height (m) of persistent
    low structures (bridge decks, hedges, fences, walls). Painting is local to a bounding box."""

    def __init__(self, size: int, structure: np.ndarray) -> None:
        self.size = size
        self.st = structure
        self.mat = np.full((size, size), GRASS, np.uint8)
        self.rgb = np.zeros((size, size, 3), np.float32)
        self.tint = np.zeros((size, size), np.float32)
        self.parcel = np.full((size, size), -1, np.int16)
        self.height = np.zeros((size, size), np.float32)

    def _box(self, pts: np.ndarray, pad: float) -> tuple[int, int, int, int]:
        x0, y0 = np.floor(pts.min(axis=0) - pad).astype(int)
        x1, y1 = np.ceil(pts.max(axis=0) + pad).astype(int) + 1
        return max(x0, 0), max(y0, 0), min(x1, self.size), min(y1, self.size)

    def poly(self, polys: list[np.ndarray]):
        x0, y0, x1, y1 = self._box(np.vstack(polys), 1)
        if x1 <= x0 or y1 <= y0:
            return None
        return fill((y1 - y0, x1 - x0), polys, offset=(x0, y0)), x0, y0

    def line(self, pts: np.ndarray, width: float, closed: bool = False):
        x0, y0, x1, y1 = self._box(pts, width / 2 + 2)
        if x1 <= x0 or y1 <= y0:
            return None
        m = np.zeros((y1 - y0, x1 - x0), np.uint8)
        cv2.polylines(m, [np.round((pts - [x0, y0]) * 16).astype(np.int32)], closed, 1,
                      max(1, round(width)), lineType=cv2.LINE_8, shift=4)
        return m.astype(bool), x0, y0

    def full(self, mask: np.ndarray):
        return mask, 0, 0

    def paint(self, loc, mat: int, colour: Colour = (0, 0, 0), tex: float = 0.06,
              tint: float = 0.0, height: float = 0.0, parcel: int = -1) -> None:
        if loc is None:
            return
        m, x0, y0 = loc
        sl = np.s_[y0:y0 + m.shape[0], x0:x0 + m.shape[1]]
        self.mat[sl][m] = mat
        self.tint[sl][m] = tint
        self.height[sl][m] = height
        if mat == FIXED:
            self.rgb[sl][m] = np.asarray(colour, np.float32) * (1 + tex * self.st[sl][m])[:, None]
        if parcel >= 0:
            self.parcel[sl][m] = parcel

    def where(self, x: float, y: float) -> int:
        xi, yi = int(x), int(y)
        if 0 <= xi < self.size and 0 <= yi < self.size:
            return int(self.mat[yi, xi])
        return -1


@dataclass
class Scene:
    canvas: Canvas
    fields: list[Field]
    buildings: list[Building]
    cars: list[Car]
    trees: list[Tree]
    water: np.ndarray  # (H, W) float32 distance to the summer shore inside water, px (0 outside)
    built_up: float  # share of the area in village blocks, streets and building plots


@dataclass
class Cell:
    """A street block of a grid: u along the streets of one direction, v across."""

    o: np.ndarray  # world px of (u, v) = (0, 0)
    angle: float  # direction of u, radians
    u0: float
    u1: float
    v0: float
    v1: float
    use: str = "houses"

    @property
    def U(self) -> np.ndarray:
        return np.array([math.cos(self.angle), math.sin(self.angle)])

    @property
    def V(self) -> np.ndarray:
        return np.array([-math.sin(self.angle), math.cos(self.angle)])

    def w(self, u: float, v: float) -> np.ndarray:
        return self.o + u * self.U + v * self.V

    def rect(self, u0: float, u1: float, v0: float, v1: float) -> np.ndarray:
        return np.array([self.w(u0, v0), self.w(u1, v0), self.w(u1, v1), self.w(u0, v1)])

    @property
    def centre(self) -> np.ndarray:
        return self.w((self.u0 + self.u1) / 2, (self.v0 + self.v1) / 2)


ROOFS: dict[str, Colour] = {"terracotta": (0.63, 0.31, 0.22), "red": (0.55, 0.22, 0.18),
                            "brown": (0.42, 0.25, 0.19), "slate": (0.30, 0.32, 0.35),
                            "anthracite": (0.20, 0.20, 0.22), "grey": (0.52, 0.51, 0.50),
                            "flat": (0.66, 0.65, 0.62), "bitumen": (0.26, 0.26, 0.27),
                            "metal": (0.60, 0.63, 0.66), "green_metal": (0.30, 0.42, 0.36),
                            "copper": (0.36, 0.55, 0.47), "wood": (0.45, 0.36, 0.27)}
HOUSE_ROOFS = ["terracotta"] * 5 + ["red"] * 2 + ["brown"] * 2 + ["slate", "anthracite",
                                                                   "anthracite", "grey"]
CAR_COLOURS: list[Colour] = [(0.85, 0.85, 0.84), (0.12, 0.12, 0.13), (0.55, 0.56, 0.58),
                             (0.35, 0.36, 0.38), (0.60, 0.12, 0.10), (0.16, 0.22, 0.42),
                             (0.82, 0.82, 0.80), (0.25, 0.30, 0.26), (0.70, 0.62, 0.45)]


class Layout:
    """Everything placed so far, with the collision masks the placers consult."""

    def __init__(self, rng: np.random.Generator, size: int, structure: np.ndarray) -> None:
        self.rng = rng
        self.size = size
        self.cv = Canvas(size, structure)
        self.taken = np.zeros((size, size), bool)  # building footprints (+ a margin)
        self.buildings: list[Building] = []
        self.cars: list[Car] = []
        self.trees: list[Tree] = []

    def add_building(self, b: Building, margin: float = 1.5, force: bool = False) -> bool:
        poly = corners(b, grow=margin)
        if poly.min() < 2 or poly.max() > self.size - 2:
            return False
        x0, y0 = np.floor(poly.min(axis=0)).astype(int)
        x1, y1 = np.ceil(poly.max(axis=0)).astype(int)
        m = fill((y1 - y0, x1 - x0), [poly], offset=(x0, y0))
        if not force and (m & self.taken[y0:y1, x0:x1]).any():
            return False
        self.taken[y0:y1, x0:x1] |= m
        self.buildings.append(b)
        return True

    def car(self, p: np.ndarray, angle: float, persist: float = 0.75, **kw) -> None:
        rng = self.rng
        season = "both" if rng.random() < persist else str(rng.choice(["summer", "autumn"]))
        col = CAR_COLOURS[int(rng.integers(len(CAR_COLOURS)))]
        self.cars.append(Car(float(p[0]), float(p[1]), angle + rng.normal(0, 0.03), col, season,
                             **kw))

    def tree(self, p: np.ndarray, r: float, height: float, conifer: bool = False,
             allowed: tuple[int, ...] = (GRASS, LAWN, MEADOW, FOREST, HEDGE, BANK, GARDEN)
             ) -> None:
        xi, yi = round(float(p[0])), round(float(p[1]))
        if not (0 <= xi < self.size and 0 <= yi < self.size) or self.taken[yi, xi]:
            return
        if self.cv.mat[yi, xi] not in allowed:
            return
        rng = self.rng
        states, probs = ["green", "yellow", "orange", "red", "brown", "bare"], \
            [0.20, 0.26, 0.24, 0.08, 0.16, 0.06]
        state = "green" if conifer else str(rng.choice(states, p=probs))
        if rng.random() < 0.02:
            state = "felled"
        self.trees.append(Tree(float(p[0]), float(p[1]), float(r), float(height), conifer, state,
                               float(rng.uniform(-1, 1))))


# --------------------------------------------------------------------------- roads and water


def _main_roads(rng: np.random.Generator, size: int) -> tuple[list, np.ndarray]:
    """Two main roads crossing near the middle and a country road; (polyline, width, kind)."""
    jx, jy = size * rng.uniform(0.40, 0.46), size * rng.uniform(0.50, 0.56)
    a = curve(rng, np.array([-40.0, jy + rng.uniform(-60, 60)]),
              np.array([size + 40.0, jy + rng.uniform(-60, 60)]), 45 * size / 1536, 120)
    b = curve(rng, np.array([jx + rng.uniform(-50, 50), -40.0]),
              np.array([jx + rng.uniform(-50, 50), size + 40.0]), 40 * size / 1536, 120)
    d = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)
    i, j = np.unravel_index(np.argmin(d), d.shape)
    junction = (a[i] + b[j]) / 2
    start = b[int(0.80 * len(b))]  # a country road off the south arm, eastwards
    c = curve(rng, start, np.array([size + 40.0, start[1] + rng.uniform(-120, 40)]),
              50 * size / 1536, 80)
    return [(a, 15.0, "main"), (b, 13.0, "main"), (c, 11.0, "country")], junction


def _river(rng: np.random.Generator, size: int) -> tuple[np.ndarray, np.ndarray]:
    """A meandering river from the north edge to the east edge; polyline and width per point."""
    p0 = np.array([size * rng.uniform(0.66, 0.74), -40.0])
    p1 = np.array([size + 40.0, size * rng.uniform(0.78, 0.88)])
    pts = curve(rng, p0, p1, 120 * size / 1536, 240)
    d = p1 - p0
    nrm = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    t = np.linspace(0, 1, len(pts))[:, None]
    pts = pts + nrm * (22 * np.sin(2 * np.pi * t * rng.uniform(4, 6) + rng.uniform(0, 6)))
    width = 24 + 5 * np.sin(2 * np.pi * t[:, 0] * 3 + rng.uniform(0, 6))
    return pts, width


def _paint_main_road(L: Layout, pts: np.ndarray, w: float, kind: str, town: np.ndarray) -> None:
    cv, size = L.cv, L.size
    water = cv.mat == WATER
    cv.paint(cv.line(pts, w + 8), GRASS)  # verge
    deck = cv.line(pts, w + 4)
    if deck is not None:  # bridge deck and parapets where the road crosses water
        m, x0, y0 = deck
        over = m & cv2.dilate(water[y0:y0 + m.shape[0], x0:x0 + m.shape[1]].astype(np.uint8),
                              np.ones((9, 9), np.uint8)).astype(bool)
        cv.paint((over, x0, y0), FIXED, CONCRETE, height=2.5)
        for side in (-1, 1):
            par = cv.line(offset_line(pts, side * (w / 2 + 1.5)), 1.5)
            if par is not None:
                pm, px0, py0 = par
                sub = water[py0:py0 + pm.shape[0], px0:px0 + pm.shape[1]]
                pm = pm & cv2.dilate(sub.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
                cv.paint((pm, px0, py0), FIXED, (0.74, 0.73, 0.70), height=3.4)
    road = cv.line(pts, w)
    m, x0, y0 = road
    h = cv.height[y0:y0 + m.shape[0], x0:x0 + m.shape[1]].copy()
    cv.paint(road, FIXED, ASPHALT, tex=0.07)
    cv.height[y0:y0 + m.shape[0], x0:x0 + m.shape[1]][m] = np.where(h[m] > 0, 2.5, 0.0)
    for side in (-1, 1):  # edge lines
        cv.paint(cv.line(offset_line(pts, side * (w / 2 - 1.5)), 1), FIXED, PAINT, tex=0.03)
    if kind == "main":  # centre dashes, 3 m on 6 m off
        dash = np.zeros((size, size), np.uint8)
        p, t = resample(pts, 18.0)
        for a, d in zip(p, t):
            e = a + d * 6
            cv2.line(dash, (int(a[0] * 16), int(a[1] * 16)), (int(e[0] * 16), int(e[1] * 16)),
                     1, 1, shift=4)
        cv.paint(cv.full(dash.astype(bool)), FIXED, PAINT, tex=0.03)
        # sidewalks where the road runs through the village
        inside = town[np.clip(pts[:, 1].astype(int), 0, size - 1),
                      np.clip(pts[:, 0].astype(int), 0, size - 1)]
        for side in (-1, 1):
            off = offset_line(pts, side * (w / 2 + 4.5))
            runs = np.split(np.arange(len(pts)), np.where(np.diff(inside.astype(int)))[0] + 1)
            for r in runs:
                if inside[r[0]] and len(r) > 2:
                    cv.paint(cv.line(off[r], 4), FIXED, CONCRETE, tex=0.05)


def _zebra(L: Layout, p: np.ndarray, t: np.ndarray, w: float) -> None:
    """A zebra crossing across a road of width w at p (t: road direction)."""
    n = np.array([-t[1], t[0]])
    for k in np.arange(-w / 2 + 2, w / 2 - 1, 2.0):
        L.cv.paint(L.cv.poly([rect(p + n * k, t, 3.0, 0.5)]), FIXED, PAINT, tex=0.03)


# --------------------------------------------------------------------------- the village


def _town_blob(rng: np.random.Generator, size: int, centre: np.ndarray) -> np.ndarray:
    th = np.linspace(0, 2 * np.pi, 120, endpoint=False)
    r = 0.40 * size * (1 + sum(rng.uniform(-0.09, 0.09) * np.cos(k * th + rng.uniform(0, 6))
                                for k in range(2, 6)))
    return fill((size, size), [centre + np.stack([np.cos(th) * r, np.sin(th) * r * 0.92], 1)])


GAP = 9.0  # block edge to street centre line, px: 5.5 m asphalt + 1.75 m sidewalks


def _grid_cells(rng: np.random.Generator, town: np.ndarray, blocked: np.ndarray,
                roads: list, junction: np.ndarray) -> list[Cell]:
    """Street blocks of four neighbourhoods (the quadrants of the main roads), each its own grid."""
    size = town.shape[0]
    a, b = roads[0][0], roads[1][0]
    ia = int(np.argmin(np.linalg.norm(a - junction, axis=1)))
    ta = a[min(ia + 2, len(a) - 1)] - a[max(ia - 2, 0)]
    base = math.atan2(ta[1], ta[0])
    yy, xx = np.mgrid[0:size, 0:size]
    north = yy < np.interp(xx, a[:, 0], a[:, 1])
    west = xx < np.interp(yy, b[:, 1], b[:, 0])
    quad = north.astype(np.int8) * 2 + west
    twisted = int(rng.integers(4))
    taken = blocked.copy()
    cells: list[Cell] = []
    for q in rng.permutation(4):
        ang = base + (np.pi / 2 if rng.random() < 0.35 else 0.0) + rng.normal(0, 0.03)
        if q == twisted:
            ang += rng.choice([-1, 1]) * rng.uniform(0.3, 0.5)
        o = junction + rng.uniform(-40, 40, 2)
        us = np.cumsum(rng.uniform(130, 200, 16)) - 8 * 165 + rng.uniform(0, 60)
        vs = np.cumsum(rng.uniform(100, 136, 20)) - 10 * 118 + rng.uniform(0, 40)
        region = town & (quad == q)
        for i in range(len(us) - 1):
            for j in range(len(vs) - 1):
                c = Cell(o, ang, us[i] + GAP, us[i + 1] - GAP, vs[j] + GAP, vs[j + 1] - GAP)
                cells += _fit_cell(c, region, taken)
    return cells


def _fit_cell(c: Cell, region: np.ndarray, taken: np.ndarray) -> list[Cell]:
    """The cell, trimmed side by side until it (with its half of the streets) lies in the region
    and clear of everything taken; [] when too little is left."""
    size = region.shape[0]
    g = GAP - 1.5  # neighbours share the street: their grown rectangles must not touch
    u0, u1, v0, v1 = c.u0, c.u1, c.v0, c.v1
    for _ in range(10):
        if u1 - u0 < 52 or v1 - v0 < 46:
            return []
        grown = c.rect(u0 - g, u1 + g, v0 - g, v1 + g)
        box = np.clip(np.r_[np.floor(grown.min(0)), np.ceil(grown.max(0)) + 1], 0, size
                      ).astype(int)
        if box[2] - box[0] < 8 or box[3] - box[1] < 8:
            return []
        m = fill((box[3] - box[1], box[2] - box[0]), [grown], offset=(box[0], box[1]))
        sl = np.s_[box[1]:box[3], box[0]:box[2]]
        bad = m & (~region[sl] | taken[sl])
        clipped = m.sum() < 0.97 * (u1 - u0 + 2 * g) * (v1 - v0 + 2 * g)  # off the map
        if not bad.any() and not clipped:
            taken[sl] |= m
            return [Cell(c.o, c.angle, u0, u1, v0, v1, c.use)]
        if clipped:  # off the map edge: trim the corner farthest out
            q = grown[np.argmax(np.linalg.norm(grown - size / 2, axis=1))][None]
        else:
            ys, xs = np.nonzero(bad)
            q = np.stack([xs + box[0] + 0.5, ys + box[1] + 0.5], 1)
        rel = q - c.o
        uu, vv = rel @ c.U, rel @ c.V
        cu, cv_ = (u0 + u1) / 2, (v0 + v1) / 2
        du, dv = (uu - cu) / ((u1 - u0) / 2 + g), (vv - cv_) / ((v1 - v0) / 2 + g)
        sides = np.where(np.abs(du) >= np.abs(dv), np.where(du > 0, 1, 0), np.where(dv > 0, 3, 2))
        side = int(np.bincount(sides, minlength=4).argmax())
        pick = sides == side
        if side == 0:
            u0 = max(u0 + 12, float(uu[pick].max()) + g + 1)
        elif side == 1:
            u1 = min(u1 - 12, float(uu[pick].min()) - g - 1)
        elif side == 2:
            v0 = max(v0 + 12, float(vv[pick].max()) + g + 1)
        else:
            v1 = min(v1 - 12, float(vv[pick].min()) - g - 1)
    return []


def _paint_streets(L: Layout, cells: list[Cell]) -> np.ndarray:
    """Asphalt rings round every block, sidewalks along the block edges; returns the block mask."""
    size = L.size
    street = np.zeros((size, size), np.uint8)
    walk = np.zeros((size, size), np.uint8)
    block = np.zeros((size, size), np.uint8)
    for c in cells:
        for m, g in ((street, GAP), (walk, 3.5), (block, 0.0)):
            poly = c.rect(c.u0 - g, c.u1 + g, c.v0 - g, c.v1 + g)
            cv2.fillPoly(m, [np.round(poly * 16).astype(np.int32)], 1, shift=4)
    street_m = street.astype(bool) & ~walk.astype(bool)
    walk_m = walk.astype(bool) & ~block.astype(bool)
    L.cv.paint(L.cv.full(street_m), FIXED, ASPHALT, tex=0.08)
    L.cv.paint(L.cv.full(walk_m), FIXED, CONCRETE, tex=0.05)
    L.taken |= street_m | walk_m
    return street.astype(bool)


def _fence(L: Layout, a: np.ndarray, b: np.ndarray, kind: str) -> None:
    if kind == "fence":
        L.cv.paint(L.cv.line(np.array([a, b]), 1), FIXED, FENCE, tex=0.1, height=1.1)
    elif kind == "hedge":
        L.cv.paint(L.cv.line(np.array([a, b]), 3), HEDGE, tint=float(L.rng.normal()),
                   height=float(L.rng.uniform(1.4, 2.2)))
    elif kind == "wall":
        L.cv.paint(L.cv.line(np.array([a, b]), 1.5), FIXED, (0.70, 0.68, 0.64), height=1.4)


def _roof(rng: np.random.Generator) -> tuple[str, Colour]:
    name = HOUSE_ROOFS[int(rng.integers(len(HOUSE_ROOFS)))]
    return name, tuple(float(x) * rng.uniform(0.9, 1.1) for x in ROOFS[name])


def _house(L: Layout, c: Cell, uc: float, vc: float, along: float, across: float,
           ridge_u: bool, **kw) -> Building | None:
    rng = L.rng
    roof = str(rng.choice(["gable", "gable", "gable", "hip", "hip", "flat"]))
    _, col = _roof(rng)
    if roof == "flat":
        col = tuple(float(x) * rng.uniform(0.9, 1.05) for x in
                    ROOFS[str(rng.choice(["flat", "bitumen", "grey"]))])
    eave = rng.uniform(3.0, 6.5)
    length, width = (along, across) if ridge_u else (across, along)
    ang = c.angle + (0.0 if ridge_u else np.pi / 2)
    p = c.w(uc, vc)
    b = Building(float(p[0]), float(p[1]), length, width, ang,
                 eave + (0.6 if roof == "flat" else rng.uniform(2.5, 4.5)), eave, roof, col,
                 chimney=roof != "flat" and rng.random() < 0.5,
                 solar="both" if roof != "flat" and rng.random() < 0.12 else "", **kw)
    return b if L.add_building(b) else None


def _detached_plot(L: Layout, c: Cell, ua: float, ub: float, vf: float, vb: float) -> None:
    """A house plot between ua..ub along the street, front line vf (the street side), back vb."""
    rng, cv = L.rng, L.cv
    sg = 1.0 if vb > vf else -1.0
    f, depth = ub - ua, abs(vb - vf)
    V = lambda d: vf + sg * d  # distance from the front line -> v
    cv.paint(cv.poly([c.rect(ua, ub, min(vf, vb), max(vf, vb))]), LAWN,
             tint=float(rng.normal()))
    hl = float(min(f - rng.uniform(7, 11), rng.uniform(18, 32)))
    hd = float(rng.uniform(16, 24))
    sb = float(rng.uniform(6, 13))
    if sb + hd + 8 > depth:
        hd = max(12.0, depth - sb - 8)
    left = rng.random() < 0.5
    side = float(rng.uniform(2, 4))
    uh = ua + side + hl / 2 if left else ub - side - hl / 2
    # driveway beside the house, or a path to the door when there is no room
    room = f - hl - side - 2
    if room >= 8:
        du = (uh + hl / 2 + 1.5, uh + hl / 2 + 7.5) if left else (uh - hl / 2 - 7.5,
                                                                  uh - hl / 2 - 1.5)
        dlen = sb + hd * rng.uniform(0.5, 1.0)
        col = DRIVES[int(rng.integers(len(DRIVES)))]
        cv.paint(cv.poly([c.rect(du[0], du[1], min(V(0), V(dlen)), max(V(0), V(dlen)))]),
                 FIXED, col, tex=0.08)
        if rng.random() < 0.6:
            L.car(c.w((du[0] + du[1]) / 2, V(rng.uniform(5, max(6, dlen - 5)))),
                  c.angle + np.pi / 2)
        if rng.random() < 0.3 and dlen + 12 < depth - 6:  # a garage at the end of the drive
            gp = c.w((du[0] + du[1]) / 2, V(dlen + 6))
            L.add_building(Building(float(gp[0]), float(gp[1]), 12, 7.5, c.angle + np.pi / 2,
                                    2.8, 2.5, "flat", ROOFS[str(rng.choice(["flat", "bitumen"]))]),
                           margin=0.5)
    else:
        cv.paint(cv.poly([c.rect(uh - 1.2, uh + 1.2, min(V(0), V(sb)), max(V(0), V(sb)))]),
                 FIXED, DRIVES[int(rng.integers(len(DRIVES)))], tex=0.08)
    house = _house(L, c, uh, V(sb + hd / 2), hl, hd, ridge_u=rng.random() < 0.7)
    back = V(sb + hd)  # the back yard: a wing or a patio, pool, bed, shed, trees
    by = depth - sb - hd
    wing = house is not None and house.roof != "flat" and by > 20 and rng.random() < 0.3
    if wing:
        wl, ww = min(by - 8, hd * rng.uniform(0.6, 1.0)), hl * rng.uniform(0.35, 0.5)
        wp = c.w(uh + (hl / 2 - ww / 2) * rng.choice([-1, 1]), V(sb + hd - 2 + wl / 2))
        L.add_building(Building(float(wp[0]), float(wp[1]), wl + 2, ww, c.angle + np.pi / 2,
                                house.height - 0.6, house.eave, "gable", house.colour,
                                parent=house), margin=0.5, force=True)
    elif rng.random() < 0.6:
        pd = min(by - 2, rng.uniform(5, 9))
        cv.paint(cv.poly([c.rect(uh - hl * 0.35, uh + hl * 0.35, min(back, V(sb + hd + pd)),
                                 max(back, V(sb + hd + pd)))]), FIXED, DRIVES[
            int(rng.integers(len(DRIVES)))], tex=0.08)
    if by > 26 and not wing and rng.random() < 0.16:
        pl, pw = rng.uniform(13, 19), rng.uniform(7, 9.5)
        pc, pv = (ua + ub) / 2 + rng.uniform(-3, 3), V(sb + hd + 9 + pw / 2)
        cv.paint(cv.poly([c.rect(pc - pl / 2 - 1.5, pc + pl / 2 + 1.5, pv - pw / 2 - 1.5,
                                 pv + pw / 2 + 1.5)]), FIXED, (0.80, 0.78, 0.74), tex=0.03)
        cv.paint(cv.poly([c.rect(pc - pl / 2, pc + pl / 2, pv - pw / 2, pv + pw / 2)]), POOL,
                 tint=float(rng.uniform(-1, 1)))
    elif by > 16 and rng.random() < 0.35:
        gl, gw = rng.uniform(10, min(18, f - 6)), rng.uniform(6, 9)
        gu = ua + 3 + gl / 2 if rng.random() < 0.5 else ub - 3 - gl / 2
        gv = V(depth - 3 - gw / 2)
        cv.paint(cv.poly([c.rect(gu - gl / 2, gu + gl / 2, gv - gw / 2, gv + gw / 2)]), GARDEN,
                 tint=float(rng.uniform(0, 1)))
    if by > 14 and rng.random() < 0.35:
        su = ub - 5 if left else ua + 5
        sp = c.w(su, V(depth - 5))
        L.add_building(Building(float(sp[0]), float(sp[1]), 6.5, 5, c.angle, 2.6, 2.0, "gable",
                                ROOFS[str(rng.choice(["wood", "green_metal", "anthracite"]))]),
                       margin=0.5)
    for _ in range(int(rng.integers(0, 4)) if by > 9 else 0):
        tp = c.w(rng.uniform(ua + 3, ub - 3), V(rng.uniform(sb + hd + 5, depth - 2)))
        L.tree(tp, rng.uniform(3, 6.5), rng.uniform(5, 11), rng.random() < 0.25)
    if rng.random() < 0.3:
        L.tree(c.w(rng.uniform(ua + 3, ub - 3), V(rng.uniform(2, sb - 1))), rng.uniform(2.5, 4.5),
               rng.uniform(4, 7), rng.random() < 0.3)
    # boundaries: sides and back fenced, hedged or open; sometimes a low front fence
    kinds = ["fence", "fence", "fence", "hedge", "none"]
    for a, b in ((c.w(ua, V(0)), c.w(ua, V(depth))), (c.w(ub, V(0)), c.w(ub, V(depth))),
                 (c.w(ua, V(depth)), c.w(ub, V(depth)))):
        _fence(L, a, b, kinds[int(rng.integers(len(kinds)))])


def _terrace_row(L: Layout, c: Cell, vf: float, vb: float) -> None:
    """Terraced houses along the street: one roof line, varied units, narrow back gardens."""
    rng, cv = L.rng, L.cv
    sg = 1.0 if vb > vf else -1.0
    depth = abs(vb - vf)
    V = lambda d: vf + sg * d
    cv.paint(cv.poly([c.rect(c.u0, c.u1, min(vf, vb), max(vf, vb))]), LAWN,
             tint=float(rng.normal()))
    sb, hd = rng.uniform(8, 11), min(depth - 14, rng.uniform(18, 22))
    eave, rise = rng.uniform(5.5, 7.5), rng.uniform(3, 4)
    name, _ = _roof(rng)
    u = c.u0 + rng.uniform(2, 6)
    cv.paint(cv.poly([c.rect(c.u0, c.u1, min(V(0), V(sb)), max(V(0), V(sb)))]), FIXED,
             DRIVES[int(rng.integers(len(DRIVES)))], tex=0.08)
    while u < c.u1 - 14:
        wu = min(rng.uniform(11, 15), c.u1 - 2 - u)
        if wu < 10:
            break
        p = c.w(u + wu / 2, V(sb + hd / 2))
        col = tuple(float(x) * rng.uniform(0.85, 1.12) for x in ROOFS[name])
        L.add_building(Building(float(p[0]), float(p[1]), wu, hd, c.angle, eave + rise, eave,
                                "gable", col, chimney=rng.random() < 0.4,
                                solar="both" if rng.random() < 0.1 else ""), force=True)
        if rng.random() < 0.5:
            L.car(c.w(u + wu / 2, V(rng.uniform(3, sb - 3))), c.angle + np.pi / 2, persist=0.6)
        _fence(L, c.w(u, V(sb + hd)), c.w(u, V(depth)), "fence" if rng.random() < 0.8 else "hedge")
        if rng.random() < 0.5:
            cv.paint(cv.poly([c.rect(u + 1, u + wu - 1, min(V(sb + hd), V(sb + hd + 5)),
                                     max(V(sb + hd), V(sb + hd + 5)))]), FIXED,
                     DRIVES[int(rng.integers(len(DRIVES)))], tex=0.08)
        if rng.random() < 0.25:
            L.tree(c.w(u + wu / 2, V(depth - 4)), rng.uniform(2.5, 4.5), rng.uniform(4, 7))
        u += wu
    _fence(L, c.w(c.u0, V(depth)), c.w(c.u1, V(depth)), "fence")


def _parking(L: Layout, c: Cell, ua: float, ub: float, va: float, vb: float,
             occupancy: float = 0.6) -> None:
    """An asphalt car park: rows of 2.5 m x 5 m bays either side of 6 m aisles, parked cars."""
    rng, cv = L.rng, L.cv
    cv.paint(cv.poly([c.rect(ua, ub, va, vb)]), FIXED, (0.38, 0.38, 0.39), tex=0.07)
    v = va + 1
    while v + 32 <= vb:
        for row, facing in ((v, 1), (v + 22, -1)):  # bays v..v+10 and v+22..v+32, aisle between
            for u in np.arange(ua + 2, ub - 5, 5.0):
                cv.paint(cv.line(np.array([c.w(u, row), c.w(u, row + 10)]), 1), FIXED, PAINT,
                         tex=0.03)
                if u + 5 <= ub - 2 and rng.random() < occupancy:
                    L.car(c.w(u + 2.5, row + 5), c.angle + np.pi / 2, persist=0.5)
        v += 34


def _school(L: Layout, c: Cell) -> None:
    rng = L.rng
    du, dv = c.u1 - c.u0, c.v1 - c.v0
    ua, va = c.u0 + 6, c.v0 + 6
    wing = rng.uniform(22, 28)
    L.cv.paint(L.cv.poly([c.rect(c.u0, c.u1, c.v0, c.v1)]), LAWN, tint=-0.5)
    for p, length, width, ang in ((c.w(ua + du * 0.3, va + wing / 2), du * 0.6, wing, c.angle),
                                  (c.w(ua + wing / 2, va + dv * 0.35), dv * 0.7 - wing, wing,
                                   c.angle + np.pi / 2)):
        L.add_building(Building(float(p[0]), float(p[1]), length, width, ang, 9.0, 9.0, "flat",
                                ROOFS["flat"]), margin=-1)
    # schoolyard with a basketball court, car park along the far edge
    yu0, yu1, yv0, yv1 = ua + wing + 8, c.u1 - 4, va + wing + 6, c.v1 - 40
    L.cv.paint(L.cv.poly([c.rect(yu0, yu1, yv0, yv1)]), FIXED, (0.42, 0.41, 0.41), tex=0.06)
    cu, cvv = (yu0 + yu1) / 2, (yv0 + yv1) / 2
    for k in range(4):
        a = [(-28, -15), (28, -15), (28, 15), (-28, 15)]
        p0, p1 = a[k], a[(k + 1) % 4]
        L.cv.paint(L.cv.line(np.array([c.w(cu + p0[0], cvv + p0[1]), c.w(cu + p1[0], cvv + p1[1])]),
                             1), FIXED, PAINT, tex=0.03)
    L.cv.paint(L.cv.line(np.array([c.w(cu, cvv - 15), c.w(cu, cvv + 15)]), 1), FIXED, PAINT)
    _parking(L, c, c.u0 + wing + 8, c.u1 - 4, c.v1 - 36, c.v1 - 2, 0.7)
    for k in range(6):
        L.tree(c.w(c.u0 + 4 + k * du / 6, c.v1 - 38), rng.uniform(4, 6), rng.uniform(8, 13))


def _supermarket(L: Layout, c: Cell) -> None:
    rng = L.rng
    du, dv = c.u1 - c.u0, c.v1 - c.v0
    bl, bw = du * rng.uniform(0.45, 0.55), dv * 0.5
    p = c.w(c.u1 - 4 - bl / 2, c.v0 + 4 + bw / 2)
    b = Building(float(p[0]), float(p[1]), bl, bw, c.angle, 7.5, 7.5, "flat", ROOFS["flat"])
    L.add_building(b, margin=-1)
    for k in range(5):  # rooftop units
        q = c.w(c.u1 - 10 - k * bl / 5.5, c.v0 + 10 + (k % 2) * bw * 0.5)
        L.add_building(Building(float(q[0]), float(q[1]), 7, 4, c.angle, 9.0, 9.0, "flat",
                                (0.55, 0.56, 0.58)), margin=-5)
    _parking(L, c, c.u0 + 2, c.u1 - bl - 8, c.v0 + 2, c.v1 - 2, 0.65)
    _parking(L, c, c.u1 - bl - 4, c.u1 - 2, c.v0 + bw + 8, c.v1 - 2, 0.55)


def _apartments(L: Layout, c: Cell) -> None:
    rng, cv = L.rng, L.cv
    cv.paint(cv.poly([c.rect(c.u0, c.u1, c.v0, c.v1)]), LAWN, tint=0.3)
    du, dv = c.u1 - c.u0, c.v1 - c.v0
    n = 2 if dv < 100 else 3
    for k in range(n):
        vc = c.v0 + (k + 0.5) * dv / n
        bl, bw = du * rng.uniform(0.5, 0.65), 24
        uc = c.u0 + 4 + bl / 2 if k % 2 == 0 else c.u1 - 4 - bl / 2
        p = c.w(uc, vc)
        L.add_building(Building(float(p[0]), float(p[1]), bl, bw, c.angle, rng.uniform(11, 15),
                                11.0, "flat", ROOFS[str(rng.choice(["flat", "bitumen"]))]),
                       margin=0)
        pu0 = c.u0 + bl + 10 if k % 2 == 0 else c.u0 + 3
        pu1 = c.u1 - 3 if k % 2 == 0 else c.u1 - bl - 10
        if pu1 - pu0 > 20:
            _parking(L, c, pu0, pu1, vc - 17, vc + 17, 0.7)
    for _ in range(10):
        L.tree(c.w(rng.uniform(c.u0, c.u1), rng.uniform(c.v0, c.v1)), rng.uniform(4, 7),
               rng.uniform(9, 15))


def _church(L: Layout, c: Cell) -> None:
    rng, cv = L.rng, L.cv
    du = c.u1 - c.u0
    cv.paint(cv.poly([c.rect(c.u0, c.u1, c.v0, c.v1)]), LAWN, tint=0.6)
    cv.paint(cv.poly([c.rect(c.u0, c.u0 + du * 0.45, c.v0, c.v1)]), FIXED, (0.60, 0.55, 0.50),
             tex=0.1)  # the square
    nl, nw = 60, 24
    p = c.w(c.u0 + du * 0.45 - 4 - nl / 2, (c.v0 + c.v1) / 2)
    L.add_building(Building(float(p[0]), float(p[1]), nl, nw, c.angle, 16.0, 9.0, "gable",
                            ROOFS["red"]), margin=0)
    t = c.w(c.u0 + du * 0.45 - 4 - nl - 6, (c.v0 + c.v1) / 2)
    L.add_building(Building(float(t[0]), float(t[1]), 13, 13, c.angle, 30.0, 22.0, "hip",
                            ROOFS["copper"]), margin=-1)
    # cemetery: rows of graves between gravel paths, walled
    gu0, gu1, gv0, gv1 = c.u0 + du * 0.45 + 6, c.u1 - 4, c.v0 + 4, c.v1 - 4
    cv.paint(cv.line(np.array([c.w(gu0, (gv0 + gv1) / 2), c.w(gu1, (gv0 + gv1) / 2)]), 4),
             FIXED, GRAVEL)
    for v in np.arange(gv0 + 3, gv1 - 3, 7.0):
        if abs(v - (gv0 + gv1) / 2) < 5:
            continue
        for u in np.arange(gu0 + 3, gu1 - 3, 4.0):
            if rng.random() < 0.85:
                g = c.w(u, v)
                k = rng.uniform(0.6, 1.3)
                col = tuple(float(x) * k for x in (0.55, 0.54, 0.52))
                cv.paint(cv.poly([rect(g, c.V, 2.0, 1.0)]), FIXED, col, tex=0.05, height=0.5)
    for a, b in ((c.w(gu0 - 3, gv0 - 2), c.w(gu1 + 2, gv0 - 2)),
                 (c.w(gu1 + 2, gv0 - 2), c.w(gu1 + 2, gv1 + 2)),
                 (c.w(gu1 + 2, gv1 + 2), c.w(gu0 - 3, gv1 + 2))):
        _fence(L, a, b, "wall")
    for k in range(8):
        L.tree(c.w(gu0 + k * (gu1 - gu0) / 8, gv0 + 1), rng.uniform(3, 4), rng.uniform(8, 12),
               conifer=True)


def _park(L: Layout, c: Cell) -> None:
    rng, cv = L.rng, L.cv
    cv.paint(cv.poly([c.rect(c.u0, c.u1, c.v0, c.v1)]), LAWN, tint=-1.0)
    corners_ = [c.w(c.u0, c.v0), c.w(c.u1, c.v1), c.w(c.u1, c.v0), c.w(c.u0, c.v1)]
    mid = c.centre
    pond_c = c.w(c.u0 + (c.u1 - c.u0) * 0.7, (c.v0 + c.v1) / 2)
    th = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    rad = 1 + sum(rng.uniform(-0.15, 0.15) * np.cos(k * th + rng.uniform(0, 6)) for k in (2, 3))
    r = min(c.u1 - c.u0, c.v1 - c.v0) * 0.28
    pond = pond_c + np.stack([np.cos(th) * rad * r * 1.3, np.sin(th) * rad * r], 1)
    for p in corners_:
        path = curve(rng, p, mid, 20, 24)
        cv.paint(cv.line(path, 4), FIXED, GRAVEL, tex=0.1)
    cv.paint(cv.poly([pond_c + (pond - pond_c) * 1.12]), BANK)
    cv.paint(cv.poly([pond]), WATER)
    pg = c.w(c.u0 + (c.u1 - c.u0) * 0.22, c.v0 + (c.v1 - c.v0) * 0.3)
    cv.paint(cv.poly([rect(pg, c.U, 14, 10)]), FIXED, (0.76, 0.68, 0.52), tex=0.1)  # playground
    for k in range(3):
        q = pg + c.U * (k * 9 - 9) + c.V * rng.uniform(-4, 4)
        L.add_building(Building(float(q[0]), float(q[1]), 5, 3, c.angle, 2.5, 2.0, "gable",
                                (0.62, 0.20, 0.15) if k % 2 else (0.20, 0.35, 0.60)), margin=0)
    for _ in range(22):
        L.tree(c.w(rng.uniform(c.u0 + 4, c.u1 - 4), rng.uniform(c.v0 + 4, c.v1 - 4)),
               rng.uniform(4, 8), rng.uniform(8, 17), rng.random() < 0.2)


def _fill_cell(L: Layout, c: Cell) -> None:
    if c.use == "school":
        return _school(L, c)
    if c.use == "supermarket":
        return _supermarket(L, c)
    if c.use == "apartments":
        return _apartments(L, c)
    if c.use == "church":
        return _church(L, c)
    if c.use == "park":
        return _park(L, c)
    rng = L.rng
    vm = c.v0 + (c.v1 - c.v0) * rng.uniform(0.45, 0.55)
    for vf, vb in ((c.v0, vm), (c.v1, vm)):
        if c.use == "terrace" and abs(vb - vf) > 34:
            _terrace_row(L, c, vf, vb)
            continue
        u = c.u0
        while u < c.u1 - 18:
            f = float(rng.uniform(26, 46))
            if c.u1 - (u + f) < 24:
                f = c.u1 - u
            _detached_plot(L, c, u, u + f, vf, vb)
            u += f


def _assign_cells(rng: np.random.Generator, cells: list[Cell], junction: np.ndarray,
                  road_a: np.ndarray) -> None:
    """Special blocks: church near the junction, a supermarket on the main road, a school,
    apartments, a park; some terraces; the rest detached houses."""
    area = lambda c: (c.u1 - c.u0) * (c.v1 - c.v0)
    big = [c for c in cells if c.u1 - c.u0 > 120 and c.v1 - c.v0 > 70]
    dist_j = lambda c: float(np.linalg.norm(c.centre - junction))
    dist_a = lambda c: float(np.min(np.linalg.norm(road_a - c.centre, axis=1)))
    free = sorted(big, key=dist_j)
    order = [("church", lambda c: dist_j(c)), ("supermarket", lambda c: dist_a(c) - area(c) / 400),
             ("school", lambda c: abs(dist_j(c) - 300)), ("park", lambda c: abs(dist_j(c) - 380)),
             ("apartments", lambda c: abs(dist_j(c) - 220)),
             ("apartments", lambda c: abs(dist_j(c) - 450))]
    for use, key in order:
        cand = [c for c in free if c.use == "houses"]
        if cand:
            min(cand, key=key).use = use
    for c in cells:
        if c.use == "houses" and rng.random() < 0.15:
            c.use = "terrace"


def _roadside_houses(L: Layout, pts: np.ndarray, w: float, town: np.ndarray) -> None:
    """Older houses fronting the main road where the grids left room."""
    rng, size = L.rng, L.size
    for p, t in zip(*resample(pts, 14.0)):
        xi, yi = int(p[0]), int(p[1])
        if not (0 <= xi < size and 0 <= yi < size and town[yi, xi]):
            continue
        n = np.array([-t[1], t[0]])
        for side in (-1, 1):
            if rng.random() < 0.5:
                continue
            hl, hd = rng.uniform(18, 28), rng.uniform(15, 20)
            off = w / 2 + 7 + rng.uniform(4, 10) + hd / 2
            c = p + n * side * off
            cell = Cell(c, math.atan2(t[1], t[0]), 0, 0, 0, 0)  # house-centred frame
            loc = L.cv.poly([cell.rect(-hl / 2 - 5, hl / 2 + 5, -hd / 2 - 5, hd / 2 + 5)])
            if loc is None:
                continue
            m, x0, y0 = loc
            if (L.taken[y0:y0 + m.shape[0], x0:x0 + m.shape[1]] & m).any() or \
                    (L.cv.mat[y0:y0 + m.shape[0], x0:x0 + m.shape[1]][m] == WATER).any():
                continue
            L.cv.paint(loc, LAWN, tint=float(rng.normal()))
            if _house(L, cell, 0.0, 0.0, hl, hd, ridge_u=rng.random() < 0.8):
                _fence(L, cell.w(-hl / 2 - 5, -hd / 2 - 5), cell.w(-hl / 2 - 5, hd / 2 + 5),
                       "fence" if rng.random() < 0.7 else "hedge")
                kerb = p + t * (hl / 2 + 3) + n * side * (w / 2 + 0.5)  # drive to the road
                end = cell.w(hl / 2 + 3, 0) + n * side * hd / 3
                L.cv.paint(L.cv.line(np.array([kerb, end]), 5), FIXED,
                           DRIVES[int(rng.integers(len(DRIVES)))], tex=0.08)
                if rng.random() < 0.5:
                    L.car((kerb + end) / 2 + n * side * 3, math.atan2(n[1], n[0]))


# --------------------------------------------------------------------------- fields and farms


CROP_NAMES = ["wheat", "wheat", "barley", "maize", "beet", "grass", "rapeseed", "potato"]
AUTUMN_OF = {"wheat": ["ploughed", "stubble", "winter_crop"], "barley": ["stubble", "ploughed"],
             "maize": ["maize_dry", "maize_cut"], "beet": ["beet", "soil"], "grass": ["grass"],
             "rapeseed": ["winter_crop", "ploughed"], "potato": ["soil", "ploughed"]}


def _fields(rng: np.random.Generator, size: int, town: np.ndarray) -> list[Field]:
    square = np.array([[0, 0], [size, 0], [size, size], [0, size]], float)
    s = size / 1536
    out = []
    for poly in split_parcels(rng, square, (118 * s) ** 2):
        c = np.clip(poly.mean(axis=0), 0, size - 1).astype(int)
        edges = np.diff(np.vstack([poly, poly[:1]]), axis=0)
        longest = edges[np.argmax(np.linalg.norm(edges, axis=1))]
        ang = math.atan2(longest[1], longest[0])
        use = CROP_NAMES[int(rng.integers(len(CROP_NAMES)))]
        if town[c[1], c[0]] and rng.random() < 0.4:
            use = "meadow"  # paddocks and greens between the village blocks
        aut = AUTUMN_OF.get(use, [use])
        out.append(Field(poly, use, ang, float(rng.uniform(3.0, 5.5)),
                         aut[int(rng.integers(len(aut)))], ang + rng.choice([0, np.pi / 2]),
                         in_town=bool(town[c[1], c[0]])))
    return out


def _assign_fields(rng: np.random.Generator, fields: list[Field], town: np.ndarray,
                   junction: np.ndarray) -> None:
    size = town.shape[0]
    dist_town = cv2.distanceTransform((~town).astype(np.uint8), cv2.DIST_L2, 5)

    def inland(f: Field) -> bool:  # away from the edges that lose pixels to the invalid strips
        c = f.poly.mean(axis=0) / size
        return 0.06 < c[0] < 0.85 and 0.12 < c[1] < 0.94

    def near_town(f: Field) -> float:
        c = np.clip(f.poly.mean(axis=0), 0, size - 1).astype(int)
        return float(dist_town[c[1], c[0]])

    farmland = [f for f in fields if not f.in_town and inland(f)]
    by_near = sorted(farmland, key=near_town)[:16]
    uses = ["farm", "orchard"]
    for use, side in zip(uses, (150, 100)):  # big enough for a pitch, a farmyard
        f = next((f for f in by_near if f.use not in uses and poly_area(f.poly) > side ** 2),
                 None)
        if f is not None:
            f.use = f.autumn = use
    rest = [f for f in farmland if f.use not in uses]
    order = rng.permutation(len(rest))
    far = sorted(rest, key=lambda f: -near_town(f))
    for f in far[:3]:
        f.use = f.autumn = "forest"
    for k in order[:5]:
        if rest[k].use not in ("forest",):
            rest[k].use = rest[k].autumn = "meadow"
    for f in fields:  # small woods also on the edges
        if f.use not in ("forest", "farm", "orchard") and not f.in_town and \
                not inland(f) and \
                rng.random() < 0.12:
            f.use = f.autumn = "forest"


def _paint_fields(L: Layout, fields: list[Field]) -> list[tuple[np.ndarray, np.ndarray]]:
    """Parcels, grass margins, farm tracks and ditches along some edges; returns hedge edges."""
    rng, cv = L.rng, L.cv
    hedges = []
    for k, f in enumerate(fields):
        mat = {"meadow": MEADOW, "forest": FOREST, "orchard": MEADOW,
               "farm": GRASS}.get(f.use, FIELD)
        cv.paint(cv.poly([f.poly]), mat, parcel=k, tint=float(rng.normal()))
    for f in fields:
        cv.paint(cv.line(f.poly, 4, closed=True), GRASS)
    for f in fields:
        for e in range(len(f.poly)):
            a, b = f.poly[e], f.poly[(e + 1) % len(f.poly)]
            r = rng.random()
            if r < 0.22:  # a farm track with a grassy middle
                pts = np.array([a, b])
                cv.paint(cv.line(pts, 8), FIXED, DIRT, tex=0.14)
                for sd in (-1, 1):
                    cv.paint(cv.line(offset_line(np.array([a, a + (b - a) * 0.5, b]), sd * 2.2),
                                     1), FIXED, (0.46, 0.40, 0.33), tex=0.1)
                cv.paint(cv.line(pts, 1.5), GRASS)
            elif r < 0.30:  # a ditch
                cv.paint(cv.line(np.array([a, b]), 4), BANK)
                cv.paint(cv.line(np.array([a, b]), 1.5), FIXED, (0.20, 0.22, 0.18), tex=0.1)
            elif r < 0.55 and not f.in_town:
                hedges.append((a, b))
    return hedges


def _farm(L: Layout, f: Field) -> None:
    rng, cv = L.rng, L.cv
    c = f.poly.mean(axis=0)
    u = np.array([math.cos(f.angle), math.sin(f.angle)])
    v = np.array([-u[1], u[0]])
    yard = c + (f.poly - c) * 0.75
    cv.paint(cv.poly([yard]), FIXED, GRAVEL, tex=0.14)
    kinds = ["metal", "green_metal", "terracotta", "metal", "flat"]
    for k, kind in enumerate(kinds):
        for _ in range(30):
            p = c + u * rng.uniform(-60, 60) + v * rng.uniform(-45, 45)
            length, width = rng.uniform(44, 76), rng.uniform(22, 32)
            eave = rng.uniform(4.5, 6.5)
            b = Building(float(p[0]), float(p[1]), length, width,
                         f.angle + (np.pi / 2 if k % 2 else 0.0),
                         eave + (0.8 if kind == "flat" else rng.uniform(3, 5)), eave,
                         "flat" if kind == "flat" else "gable", ROOFS[kind])
            if _inside(yard, corners(b)) and L.add_building(b, margin=4):
                break
    for k in range(3):  # silos
        for _ in range(20):
            p = c + u * rng.uniform(-60, 60) + v * rng.uniform(-45, 45)
            d = rng.uniform(9, 13)
            if _inside(yard, rect(p, u, d / 2, d / 2)) and L.add_building(
                    Building(float(p[0]), float(p[1]), d, d, 0.0, rng.uniform(12, 16), 11,
                             "dome", (0.70, 0.71, 0.72)), margin=1):
                break
    for _ in range(6):
        p = c + u * rng.uniform(-50, 50) + v * rng.uniform(-40, 40)
        if _inside(yard, rect(p, u, 8, 4)):
            L.car(p, f.angle, persist=0.3, length=12.0, width=5.0, height=2.5)  # tractors


def _inside(poly: np.ndarray, pts: np.ndarray) -> bool:
    c = poly.astype(np.float32).reshape(-1, 1, 2)
    return all(cv2.pointPolygonTest(c, (float(p[0]), float(p[1])), False) > 0 for p in pts)


SPORT_HALF = (118.0, 110.0)  # half sizes of the sports ground's site (pitch, clubhouse, car park)


def _place_sport(town: np.ndarray, blocked: np.ndarray, junction: np.ndarray,
                 angle: float) -> np.ndarray | None:
    """A site for the sports ground inside the village outline, clear of roads and water."""
    size = town.shape[0]
    u = np.array([math.cos(angle), math.sin(angle)])
    yy, xx = np.mgrid[0:size:24, 0:size:24]
    pts = np.stack([xx.ravel(), yy.ravel()], 1).astype(float)
    d = np.linalg.norm(pts - junction, axis=1)
    for k in np.argsort(np.abs(d - 0.26 * size)):
        c = pts[k]
        if abs(d[k] - 0.26 * size) > 0.15 * size:
            break
        site = rect(c, u, *SPORT_HALF)
        if site.min() < 0 or site.max() >= size:
            continue
        m = fill((size, size), [site])
        if not (m & blocked).any() and town[m].mean() > 0.9:
            return c
    return None


def _sport(L: Layout, c: np.ndarray, ang: float) -> None:
    """A football pitch (105 x 68 m) with its lines, a clubhouse and a car park."""
    rng, cv = L.rng, L.cv
    u = np.array([math.cos(ang), math.sin(ang)])
    v = np.array([-u[1], u[0]])
    cv.paint(cv.poly([rect(c, u, *SPORT_HALF)]), GRASS)
    c = c + v * 10  # the pitch sits off-centre on its site: clubhouse one side, car park other
    scale, hl, hw = 1.0, 105.0, 68.0
    pitch = cv.poly([rect(c, u, hl + 4, hw + 4)])
    cv.paint(pitch, SPORT)
    m, x0, y0 = pitch  # mowing stripes across the pitch, kept by the groundskeeper all year
    yy, xx = np.nonzero(m)
    along = (xx + x0 - c[0]) * u[0] + (yy + y0 - c[1]) * u[1]
    cv.tint[yy + y0, xx + x0] = np.where(np.floor(along / 11.0) % 2 == 0, 1.0, -1.0)
    line = lambda a, b: cv.paint(cv.line(np.array([a, b]), 1), FIXED, PAINT,
                                 tex=0.02)
    box = rect(c, u, hl, hw)
    for k in range(4):
        line(box[k], box[(k + 1) % 4])
    line(c + v * hw, c - v * hw)
    th = np.linspace(0, 2 * np.pi, 48)
    cv.paint(cv.line(c + 18 * scale * np.stack([np.cos(th), np.sin(th)], 1), 1), FIXED, PAINT,
             tex=0.02)
    for sd in (-1, 1):
        for dl, dw in ((33, 40), (11, 18)):
            pa = c + u * sd * hl
            q = [pa + v * dw * scale, pa + v * dw * scale - u * sd * dl * scale,
                 pa - v * dw * scale - u * sd * dl * scale, pa - v * dw * scale]
            for k in range(3):
                line(q[k], q[k + 1])
    hp = c + v * (hw + 14) + u * (hl * 0.5)
    L.add_building(Building(float(hp[0]), float(hp[1]), 28, 14, ang, 5.5, 3.5, "gable",
                            ROOFS["brown"]), margin=1)
    _parking(L, Cell(c, ang, 0, 0, 0, 0), -hl * 0.5, hl * 0.5, -(hw + 48), -(hw + 14), 0.5)
    for k in range(9):
        L.tree(c - v * (hw + 10) + u * (k - 4) * 22, rng.uniform(4, 6), rng.uniform(9, 14))


def _orchard(L: Layout, f: Field) -> None:
    rng = L.rng
    c = f.poly.mean(axis=0)
    u = np.array([math.cos(f.angle), math.sin(f.angle)])
    v = np.array([-u[1], u[0]])
    inner = c + (f.poly - c) * 0.88
    for a in np.arange(-400, 400, 14.0):
        for b in np.arange(-400, 400, 11.0):
            p = c + u * a + v * b
            if 0 <= p[0] < L.size and 0 <= p[1] < L.size and rng.random() < 0.93 and \
                    cv2.pointPolygonTest(inner.astype(np.float32).reshape(-1, 1, 2),
                                         (float(p[0]), float(p[1])), False) > 0:
                L.tree(p + rng.normal(0, 0.5, 2), rng.uniform(3, 4.2), rng.uniform(4, 6))


def _forest(L: Layout, f: Field) -> None:
    rng = L.rng
    x0, y0 = f.poly.min(axis=0)
    x1, y1 = f.poly.max(axis=0)
    sp = 9.0
    conifer_share = rng.uniform(0.2, 0.8)
    inner = (f.poly.mean(axis=0) + (f.poly - f.poly.mean(axis=0)) * 0.97).astype(np.float32)
    for y in np.arange(y0, y1, sp):
        for x in np.arange(x0, x1, sp):
            px, py = x + rng.uniform(-0.45, 0.45) * sp, y + rng.uniform(-0.45, 0.45) * sp
            if rng.random() < 0.93 and cv2.pointPolygonTest(inner.reshape(-1, 1, 2),
                                                            (float(px), float(py)), False) > 0:
                con = rng.random() < conifer_share
                L.tree(np.array([px, py]), rng.uniform(4, 6.5) if con else rng.uniform(5.5, 9.5),
                       rng.uniform(14, 24), con)


# --------------------------------------------------------------------------- scene


def make_scene(seed: int, size: int = SIZE) -> Scene:
    rng = np.random.default_rng([seed, 0])
    shape = (size, size)
    structure = fbm(np.random.default_rng([seed, 1]), shape, [6, 2.5, 1.2])
    L = Layout(rng, size, structure)
    cv = L.cv
    roads, junction = _main_roads(rng, size)
    river, rwidth = _river(rng, size)
    town = _town_blob(rng, size, junction + rng.uniform(-40, 40, 2))

    fields = _fields(rng, size, town)
    _assign_fields(rng, fields, town, junction)
    hedges = _paint_fields(L, fields)

    # the river: water, banks of mud and reeds; later the roads bridge it
    water = np.zeros(shape, np.uint8)
    for k in range(len(river) - 1):
        cv2.line(water, tuple(np.round(river[k] * 16).astype(int)),
                 tuple(np.round(river[k + 1] * 16).astype(int)), 1, int(rwidth[k]), shift=4)
    water_m = water.astype(bool)
    bank = cv2.dilate(water, np.ones((9, 9), np.uint8)).astype(bool) & ~water_m
    cv.paint(cv.full(bank), BANK, tint=0.0)
    cv.paint(cv.full(water_m), WATER)

    blocked = np.zeros(shape, bool)
    for pts, w, _ in roads:
        blocked |= polyline_dist(pts, shape, int(w + 14))
    blocked |= cv2.dilate(water, np.ones((31, 31), np.uint8)).astype(bool)
    for f in fields:
        if f.use == "farm":
            blocked |= fill(shape, [f.poly])
    ia = int(np.argmin(np.linalg.norm(roads[0][0] - junction, axis=1)))
    ta = roads[0][0][ia + 1] - roads[0][0][ia - 1]
    sport_angle = math.atan2(ta[1], ta[0]) + rng.normal(0, 0.05)
    sport_at = _place_sport(town, blocked, junction, sport_angle)
    if sport_at is not None:
        blocked |= fill(shape, [rect(sport_at, np.array([math.cos(sport_angle),
                                                         math.sin(sport_angle)]),
                                     SPORT_HALF[0] + GAP, SPORT_HALF[1] + GAP)])
    cells = _grid_cells(rng, town, blocked, roads, junction)
    _assign_cells(rng, cells, junction, roads[0][0])
    for c in cells:  # block interiors first (plots), then the streets round them
        cv.paint(cv.poly([c.rect(c.u0, c.u1, c.v0, c.v1)]), LAWN, tint=float(rng.normal()))
    for c in cells:
        _fill_cell(L, c)
    streets = _paint_streets(L, cells)
    if sport_at is not None:
        _sport(L, sport_at, sport_angle)

    for pts, w, kind in roads:
        _paint_main_road(L, pts, w, kind, town)
        road = polyline_dist(pts, shape, int(w + 2))
        L.taken |= road
    _zebras(L, roads, junction)
    for pts, w, kind in roads[:2]:
        _roadside_houses(L, pts, w, town)

    for f in fields:
        if f.use == "farm":
            _farm(L, f)
        elif f.use == "orchard":
            _orchard(L, f)
        elif f.use == "forest":
            _forest(L, f)
    _country_trees(L, fields, hedges, river, roads)
    depth = cv2.distanceTransform((cv.mat == WATER).astype(np.uint8), cv2.DIST_L2, 5)
    _changes(rng, L.buildings)
    built = (streets | fill(shape, [c.rect(c.u0, c.u1, c.v0, c.v1) for c in cells])
             | cv2.dilate(L.taken.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool))
    built &= ~np.isin(cv.mat, [FIELD, FOREST, WATER, BANK, MEADOW])
    return Scene(cv, fields, L.buildings, L.cars, L.trees, depth, float(built.mean()))


def _changes(rng: np.random.Generator, buildings: list[Building]) -> None:
    """Between the seasons: 3 houses built, 2 demolished, 3 roofs get solar panels."""
    wings = {id(b.parent) for b in buildings if b.parent is not None}
    houses = [b for b in buildings if b.roof in ("gable", "hip") and 16 <= b.length <= 34
              and b.width >= 12 and b.parent is None and id(b) not in wings and not b.solar]
    pick = rng.choice(len(houses), size=min(8, len(houses)), replace=False)
    for n, k in enumerate(pick):
        if n < 3:
            houses[k].season = "autumn"
        elif n < 5:
            houses[k].season = "summer"
        else:
            houses[k].solar = "autumn"


def _zebras(L: Layout, roads: list, junction: np.ndarray) -> None:
    for pts, w, kind in roads[:2]:
        p, t = resample(pts, 1.0)
        d = np.linalg.norm(p - junction, axis=1)
        for target in (40.0, 200.0):
            for sgn in (-1, 1):
                idx = np.where(np.abs(d - target) < 1.0)[0]
                idx = [i for i in idx if np.sign((p[i] - junction) @ t[i]) == sgn]
                if idx:
                    _zebra(L, p[idx[0]], t[idx[0]], w)


def _country_trees(L: Layout, fields: list[Field], hedges: list, river: np.ndarray,
                   roads: list) -> None:
    rng = L.rng
    for a, b in hedges:  # hedgerows along field edges
        n = int(np.linalg.norm(b - a) / 7)
        for t in np.linspace(0.03, 0.97, max(n, 1)):
            if rng.random() < 0.85:
                p = a + (b - a) * t + rng.normal(0, 1.2, 2)
                L.tree(p, rng.uniform(3, 6), rng.uniform(5, 12), rng.random() < 0.1)
    p, t = resample(river, 9.0)  # riparian trees
    for q, d in zip(p, t):
        nrm = np.array([-d[1], d[0]])
        for side in (-1, 1):
            if rng.random() < 0.45:
                L.tree(q + nrm * side * rng.uniform(16, 22), rng.uniform(4, 7.5),
                       rng.uniform(9, 18))
    for pts, w, kind in roads:  # an avenue along the country road
        if kind != "country":
            continue
        p, t = resample(pts, 18.0)
        for q, d in zip(p, t):
            nrm = np.array([-d[1], d[0]])
            for side in (-1, 1):
                if rng.random() < 0.8:
                    L.tree(q + nrm * side * (w / 2 + 6), rng.uniform(4.5, 6.5),
                           rng.uniform(10, 15))
    meadows = [f for f in fields if f.use == "meadow"]
    for _ in range(30):  # solitary trees
        if not meadows:
            break
        f = meadows[int(rng.integers(len(meadows)))]
        c = f.poly.mean(axis=0)
        p = c + (f.poly[int(rng.integers(len(f.poly)))] - c) * rng.uniform(0.1, 0.8)
        L.tree(p, rng.uniform(5, 9), rng.uniform(10, 20))


# --------------------------------------------------------------------------- rendering


CROPS: dict[str, tuple[Colour, Colour, float]] = {  # (ground, plant/row colour, row contrast)
    "wheat": ((0.66, 0.60, 0.36), (0.58, 0.56, 0.30), 0.5),
    "barley": ((0.74, 0.67, 0.44), (0.66, 0.60, 0.38), 0.4),
    "maize": ((0.44, 0.35, 0.25), (0.20, 0.36, 0.14), 0.9),
    "beet": ((0.42, 0.34, 0.25), (0.19, 0.34, 0.15), 0.85),
    "potato": ((0.46, 0.37, 0.27), (0.25, 0.40, 0.17), 0.9),
    "grass": ((0.30, 0.45, 0.21), (0.36, 0.52, 0.24), 0.25),
    "rapeseed": ((0.50, 0.45, 0.31), (0.42, 0.38, 0.26), 0.45),
    "ploughed": ((0.36, 0.27, 0.20), (0.26, 0.19, 0.14), 0.9),
    "stubble": ((0.78, 0.72, 0.55), (0.64, 0.58, 0.43), 0.5),
    "maize_dry": ((0.52, 0.44, 0.32), (0.62, 0.54, 0.34), 0.8),
    "maize_cut": ((0.47, 0.39, 0.29), (0.60, 0.53, 0.38), 0.6),
    "soil": ((0.44, 0.35, 0.27), (0.37, 0.29, 0.22), 0.7),
    "winter_crop": ((0.42, 0.34, 0.25), (0.34, 0.44, 0.22), 0.6),
}
SEASONAL: dict[int, tuple[Colour, Colour, float]] = {  # summer, autumn colour, patchiness
    GRASS: ((0.34, 0.46, 0.22), (0.45, 0.46, 0.28), 0.10),
    LAWN: ((0.30, 0.45, 0.19), (0.41, 0.45, 0.24), 0.08),
    MEADOW: ((0.35, 0.47, 0.23), (0.48, 0.46, 0.29), 0.14),
    FOREST: ((0.14, 0.19, 0.10), (0.30, 0.24, 0.15), 0.10),
    SPORT: ((0.27, 0.48, 0.19), (0.32, 0.46, 0.21), 0.04),
    HEDGE: ((0.17, 0.29, 0.12), (0.33, 0.30, 0.15), 0.10),
    BANK: ((0.35, 0.39, 0.25), (0.42, 0.38, 0.29), 0.12),
}
FOLIAGE: dict[str, Colour] = {"green": (0.20, 0.32, 0.13), "conifer": (0.11, 0.20, 0.12),
                              "yellow": (0.64, 0.56, 0.16), "orange": (0.66, 0.38, 0.11),
                              "red": (0.54, 0.19, 0.11), "brown": (0.43, 0.31, 0.18),
                              "bare": (0.38, 0.33, 0.29)}


def _render_ground(scene: Scene, season: str, rng: np.random.Generator,
                   img: np.ndarray) -> None:
    cv = scene.canvas
    k = 0 if season == "summer" else 1
    mat, st, tint = cv.mat, cv.st, cv.tint
    fine = rng.normal(0, 1, mat.shape).astype(np.float32)
    patch = fbm(rng, mat.shape, [80, 25])  # this season's growth, moisture, wear
    for m_id, cols in SEASONAL.items():
        m = mat == m_id
        col = np.asarray(cols[k], np.float32)
        shade = 1 + cols[2] * patch[m] + 0.07 * tint[m] * (m_id != SPORT) + 0.07 * st[m] + \
            0.04 * fine[m]
        img[m] = col * shade[:, None]
    m = mat == SPORT  # the pitch's mowing stripes (its tint), fainter in autumn
    img[m] *= (1 + (0.07 if season == "summer" else 0.045) * tint[m])[:, None]
    m = mat == GARDEN  # vegetable beds: rows in summer, dug soil in autumn
    if m.any():
        yy, xx = np.nonzero(m)
        rows = np.sin((xx + yy * 0.3) * 2.1 + tint[m] * 6) > 0
        soil = np.asarray((0.40, 0.31, 0.23), np.float32)
        if season == "summer":
            img[m] = np.where(rows[:, None], np.asarray((0.24, 0.40, 0.16), np.float32), soil)
        else:
            img[m] = soil * (1 + 0.1 * fine[m])[:, None]
    m = mat == POOL  # summer: blue; autumn: most are covered
    if m.any():
        blue = np.asarray((0.32, 0.64, 0.72) if season == "summer" else (0.26, 0.48, 0.52))
        cover = np.asarray((0.17, 0.27, 0.24), np.float32)
        covered = (tint[m] > -0.3) & (season == "autumn")
        img[m] = np.where(covered[:, None], cover, blue.astype(np.float32))
    _render_fields(scene, season, rng, img)
    _render_water(scene, season, img)


def _render_fields(scene: Scene, season: str, rng: np.random.Generator, img: np.ndarray) -> None:
    cv = scene.canvas
    size = cv.size
    for idx, f in enumerate(scene.fields):
        if f.use not in CROPS:
            continue
        use = f.use if season == "summer" else f.autumn
        ground, plant, contrast = CROPS[use]
        # stubble keeps the harvested crop's rows and tramlines; ploughing and sowing do not
        ang = f.angle if season == "summer" or use in ("stubble", "maize_dry", "maize_cut",
                                                       "winter_crop", "beet") else f.autumn_angle
        x0, y0 = np.floor(f.poly.min(axis=0)).astype(int).clip(0, size)
        x1, y1 = np.ceil(f.poly.max(axis=0)).astype(int).clip(0, size)
        if x1 <= x0 or y1 <= y0:
            continue
        m = (cv.mat[y0:y1, x0:x1] == FIELD) & (cv.parcel[y0:y1, x0:x1] == idx)
        if not m.any():
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32)
        t = xx * math.cos(ang + np.pi / 2) + yy * math.sin(ang + np.pi / 2)  # across the rows
        rows = 0.5 + 0.5 * np.sin(2 * np.pi * t / f.period + rng.uniform(0, 6))
        patch = fbm(rng, (y1 - y0, x1 - x0), [90, 30])  # soil moisture, growth patches
        fine = rng.normal(0, 1, (y1 - y0, x1 - x0)).astype(np.float32)
        mix = np.clip(rows * contrast + 0.25 * fine * (contrast > 0) + 0.15 * patch, 0, 1)
        mix = mix[..., None]
        col = np.asarray(ground, np.float32) * (1 - mix) + np.asarray(plant, np.float32) * mix
        col *= (1 + 0.10 * patch + 0.05 * fine)[..., None]
        if use in ("wheat", "barley", "rapeseed", "stubble", "winter_crop", "maize_dry"):
            tram = (t % 72.0 < 1.6) | ((t - 5.0) % 72.0 < 1.6)  # tractor tramlines
            col[tram] *= np.float32(0.78)
        if use == "grass" and season == "summer" and f.period > 4.5:
            col *= (1 + 0.06 * np.sign(np.sin(2 * np.pi * t / 22.0)))[..., None]  # mowing
        img[y0:y1, x0:x1][m] = col[m]


def _render_water(scene: Scene, season: str, img: np.ndarray) -> None:
    d = scene.water
    water = d > 0
    st = scene.canvas.st
    if season == "autumn":  # low water: a band of wet mud inside the summer shore
        mud = water & (d <= 3.5)
        img[mud] = np.asarray((0.38, 0.34, 0.27), np.float32) * (1 + 0.15 * st[mud])[:, None]
        water = d > 3.5
    depth = np.clip(d / 12.0, 0, 1)[..., None]
    shallow = np.asarray((0.24, 0.30, 0.25) if season == "summer" else (0.25, 0.28, 0.25))
    deep = np.asarray((0.08, 0.14, 0.17) if season == "summer" else (0.11, 0.14, 0.15))
    col = (shallow * (1 - depth) + deep * depth).astype(np.float32)
    img[water] = col[water] * (1 + 0.04 * st[water])[:, None]


def _rect_uv(x0: int, y0: int, x1: int, y1: int, cx: float, cy: float, angle: float):
    """Pixel centres of the window [y0:y1, x0:x1] in the frame of a rectangle centred at (cx, cy)
    and rotated by `angle`: (u along its length, v across it)."""
    yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32) + 0.5
    u = (xx - cx) * math.cos(angle) + (yy - cy) * math.sin(angle)
    v = -(xx - cx) * math.sin(angle) + (yy - cy) * math.cos(angle)
    return u, v


def _render_buildings(scene: Scene, season: str, img: np.ndarray, height: np.ndarray) -> None:
    size = img.shape[0]
    st = scene.canvas.st
    for b in scene.buildings:
        poly = corners(b)
        x0, y0 = np.floor(poly.min(axis=0)).astype(int).clip(0, size)
        x1, y1 = np.ceil(poly.max(axis=0)).astype(int).clip(0, size)
        if x1 <= x0 or y1 <= y0:
            continue
        u, v = _rect_uv(x0, y0, x1, y1, b.cx, b.cy, b.angle)
        hl, hw = b.length / 2, b.width / 2
        inside = (np.abs(u) <= hl) & (np.abs(v) <= hw)
        reg, hreg = img[y0:y1, x0:x1], height[y0:y1, x0:x1]
        there = (b.parent or b).season
        if there not in ("both", season) and b.parent is not None:
            continue
        if there not in ("both", season):  # not there (yet / any more): a bare plot
            site = (np.abs(u) <= hl + 2) & (np.abs(v) <= hw + 2)
            reg[site] = np.asarray((0.50, 0.43, 0.34), np.float32) * \
                (1 + 0.15 * st[y0:y1, x0:x1][site])[:, None]
            continue
        rise = b.height - b.eave
        if b.roof == "gable":
            h = b.eave + rise * (1 - np.abs(v) / hw)
        elif b.roof == "hip":
            h = b.eave + rise * np.minimum(1 - np.abs(v) / hw, (hl - np.abs(u)) / hw)
            h = np.minimum(h, b.height)
        elif b.roof == "dome":
            rho = np.sqrt(u ** 2 + v ** 2) / hw
            inside = rho <= 1
            h = b.eave + rise * np.sqrt(np.clip(1 - rho ** 2, 0, 1))
        else:
            h = np.full_like(u, b.height)
            rim = inside & ((hl - np.abs(u) < 1.2) | (hw - np.abs(v) < 1.2))
            h[rim] += 0.5
        col = np.broadcast_to(np.asarray(b.colour, np.float32), u.shape + (3,)).copy()
        sst = st[y0:y1, x0:x1]
        if b.roof == "flat":
            col *= (1 + 0.08 * sst)[..., None]
            if b.length > 14 and b.width > 10:
                unit = (np.abs(u - hl * 0.3) < 2.5) & (np.abs(v + hw * 0.2) < 2.0)
                h[unit] += 1.5
                col[unit] = (0.52, 0.53, 0.55)
        elif b.roof != "dome":
            col *= (1 + 0.06 * np.sin(2 * np.pi * v / 2.2) + 0.05 * sst)[..., None]  # courses
            ridge = (np.abs(v) < 0.6) if b.roof == "gable" else np.zeros_like(inside)
            col[ridge] *= np.float32(0.8)
            gutter = inside & ((hw - np.abs(v) < 0.7) | (hl - np.abs(u) < 0.7))
            col[gutter] *= np.float32(0.75)
        if b.chimney:
            ch = (np.abs(u - hl * 0.45) < 1.4) & (np.abs(v - hw * 0.35) < 1.4)
            h[ch] = b.height + 1.2
            col[ch] = (0.40, 0.30, 0.27)
        if b.solar in ("both", season) and b.roof != "flat":
            panel = (np.abs(u) < hl * 0.6) & (v > hw * 0.15) & (v < hw * 0.85)
            grid = (np.abs(((u + hl) % 4.0) - 2.0) < 0.35) | (np.abs(((v + hw) % 3.3) - 1.6) < 0.3)
            col[panel] = (0.10, 0.13, 0.22)
            col[panel & grid] = (0.55, 0.57, 0.60)
        top = inside & (h > hreg)
        reg[top] = col[top]
        hreg[top] = h[top]


def _render_cars(scene: Scene, season: str, img: np.ndarray, height: np.ndarray) -> None:
    size = img.shape[0]
    for c in scene.cars:
        if c.season not in ("both", season):
            continue
        r = int(c.length / 2 + 2)
        x0, y0 = max(0, int(c.x) - r), max(0, int(c.y) - r)
        x1, y1 = min(size, int(c.x) + r + 1), min(size, int(c.y) + r + 1)
        if x1 <= x0 or y1 <= y0:
            continue
        u, v = _rect_uv(x0, y0, x1, y1, c.x, c.y, c.angle)
        hl, hw = c.length / 2, c.width / 2
        body = (np.abs(u) <= hl) & (np.abs(v) <= hw)
        col = np.broadcast_to(np.asarray(c.colour, np.float32), u.shape + (3,)).copy()
        glass = body & (np.abs(v) < hw - 0.5) & (((u > hl * 0.05) & (u < hl * 0.45)) |
                                                 ((u < -hl * 0.45) & (u > -hl * 0.75)))
        col[glass] = (0.10, 0.11, 0.13)
        h = np.where(glass | (np.abs(u) < hl * 0.5), c.height, c.height * 0.65)
        img[y0:y1, x0:x1][body] = col[body]
        height[y0:y1, x0:x1][body] = np.maximum(height[y0:y1, x0:x1][body], h[body])


def _render_trees(scene: Scene, season: str, img: np.ndarray, height: np.ndarray) -> None:
    size = img.shape[0]
    st = scene.canvas.st
    for t in scene.trees:
        if season == "autumn" and t.autumn == "felled":
            cv2.circle(img, (int(t.x), int(t.y)), max(1, int(t.r * 0.25)), (0.50, 0.42, 0.32), -1)
            continue
        state = "conifer" if t.conifer else ("green" if season == "summer" else t.autumn)
        r = t.r
        x0, y0 = int(max(0, t.x - r - 1)), int(max(0, t.y - r - 1))
        x1, y1 = int(min(size, t.x + r + 2)), int(min(size, t.y + r + 2))
        if x1 <= x0 or y1 <= y0:
            continue
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32) + 0.5
        rho = np.sqrt((xx - t.x) ** 2 + (yy - t.y) ** 2) / r
        clump = st[y0:y1, x0:x1]
        crown = rho < 1 + 0.18 * clump  # ragged outline
        depth = min(t.height * 0.6, r * RES * 1.6)
        if t.conifer:
            h = t.height - depth * 1.4 * rho + 0.6 * clump
        else:
            h = t.height - depth * (1 - np.sqrt(np.clip(1 - rho ** 2, 0, 1))) + 1.0 * clump
        if state == "bare":  # leafless: sparse branches, the ground shows through
            crown &= (clump > 0.15) | (rho < 0.2)
            h = h * 0.7
        hreg, reg = height[y0:y1, x0:x1], img[y0:y1, x0:x1]
        top = crown & (h > hreg)
        col = np.asarray(FOLIAGE[state], np.float32) * (1 + 0.08 * t.tint)
        shade = (1 + 0.22 * clump)[..., None]
        reg[top] = (col * shade)[top]
        hreg[top] = h[top]


def _sun_shade(height: np.ndarray, az: float, el: float, ambient: float) -> np.ndarray:
    """Lambert shading of the height model with cast shadows; flat sunlit ground = 1."""
    a, e = math.radians(az), math.radians(el)
    sx, sy, sz = math.sin(a) * math.cos(e), -math.cos(a) * math.cos(e), math.sin(e)  # image x/y
    gy, gx = np.gradient(height, RES)
    norm = np.sqrt(gx ** 2 + gy ** 2 + 1)
    lambert = np.clip((-gx * sx - gy * sy + sz) / norm / sz, 0, 1.6)
    # cast shadow: p is dark if the height along the ray towards the sun rises above the ray
    d = np.array([sx, sy]) / math.hypot(sx, sy)
    drop = RES * math.tan(e)  # ray rise per pixel step

    def shift(arr: np.ndarray, k: float) -> np.ndarray:  # out(p) = arr(p + k d)
        m = np.float32([[1, 0, k * d[0]], [0, 1, k * d[1]]])
        return cv2.warpAffine(arr, m, arr.shape[::-1],
                              flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                              borderMode=cv2.BORDER_REPLICATE)

    reach = shift(height, 1) - drop  # max over k in [1, 2^j] of h(p + k d) - k drop
    step = 1
    while step < 128:
        reach = np.maximum(reach, shift(reach, step) - step * drop)
        step *= 2
    shadow = (reach > height + 0.25).astype(np.float32)
    shadow = cv2.GaussianBlur(shadow, (0, 0), 0.7)
    return ambient + (1 - ambient) * lambert * (1 - shadow)


def render(scene: Scene, season: str, seed: int) -> np.ndarray:
    """The season's RGB image (H, W, 3) uint8."""
    conf = SEASONS[season]
    rng = np.random.default_rng([seed, 10 + list(SEASONS).index(season)])
    img = scene.canvas.rgb.copy()
    height = scene.canvas.height.copy()
    _render_ground(scene, season, rng, img)
    _render_buildings(scene, season, img, height)
    _render_cars(scene, season, img, height)
    _render_trees(scene, season, img, height)
    img *= _sun_shade(height, conf["sun_az"], conf["sun_el"], conf["ambient"])[..., None]
    img *= np.asarray(conf["grade"], np.float32) * conf["exposure"]
    img = cv2.GaussianBlur(img, (0, 0), 0.55)  # camera optics
    img += rng.normal(0, 0.008, img.shape).astype(np.float32)  # sensor noise
    return np.clip(img * 255 + 0.5, 0, 255).astype(np.uint8)


def valid_mask(size: int, season: str) -> np.ndarray:
    """A jagged swath edge: summer loses an east strip, autumn a north strip (uint8 0/255)."""
    yy, xx = np.mgrid[0:size, 0:size]
    if season == "summer":
        edge = size - 180 + (yy // 32) * 64 // (size // 32) + ((yy // 32) % 3) * 6
        bad = xx >= edge
    else:
        edge = 70 + (size - xx) * 60 // size + ((xx // 48) % 2) * 10
        bad = yy < edge
    return np.where(bad, 0, 255).astype(np.uint8)


def write_geotiff(path: Path, rgb: np.ndarray, mask: np.ndarray, season: str, seed: int) -> None:
    h, w = mask.shape
    rgb = np.where(mask[..., None] > 0, rgb, 0)
    profile = {"driver": "GTiff", "width": w, "height": h, "count": 3, "dtype": "uint8",
               "crs": CRS, "transform": from_origin(ORIGIN[0], ORIGIN[1], RES, RES),
               "tiled": True, "blockxsize": 256, "blockysize": 256, "compress": "JPEG",
               "photometric": "YCBCR", "jpeg_quality": JPEG_QUALITY, "interleave": "pixel"}
    with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True, GDAL_NUM_THREADS=1), \
            rasterio.open(path, "w", **profile) as dst:
        dst.write(rgb.transpose(2, 0, 1))
        dst.write_mask(mask)
        dst.update_tags(SEASON=season, GENERATOR=f"tools/make_sample_map.py --seed {seed}",
                        DESCRIPTION="synthetic village and fields for mapdb tests and the demo")
        dst.build_overviews([2, 4], Resampling.average)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "mapdb" / "data" / "sample_maps")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=SIZE, help="pixels per side (default 1536)")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    cv2.setNumThreads(1)  # same bytes whatever the core count
    args.out.mkdir(parents=True, exist_ok=True)
    scene = make_scene(args.seed, args.size)
    for season in SEASONS:
        path = args.out / f"sample_{season}.tif"
        write_geotiff(path, render(scene, season, args.seed), valid_mask(args.size, season), season,
                      args.seed)
        print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    print(f"{len(scene.fields)} parcels, {len(scene.buildings)} buildings, {len(scene.cars)} cars, "
          f"{len(scene.trees)} trees, {scene.built_up:.0%} built up, "
          f"in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
