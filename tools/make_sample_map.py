"""Generate sample_maps/: one synthetic rural place, georeferenced, in two seasons.

    python tools/make_sample_map.py [--out sample_maps] [--seed 0]

The scene (fields with crop rows and tramlines, asphalt roads with markings, farm tracks, a village
and a farm with gabled/hipped/flat roofs and chimneys, forests, hedgerows, an orchard, a lake and a
stream) is laid out once from the seed; each season then renders it with its own crops, foliage,
water level, changes (new buildings, solar panels, felled trees) and sun, so shadows fall another
way. Pixels are shaded from a height model (Lambert + cast shadows), blurred like a camera and given
sensor noise, so there is texture, edges and corners at the pixel scale.

Output: sample_summer.tif, sample_autumn.tif: 1536 x 1536 RGB uint8, EPSG:32633, 0.5 m/px,
JPEG (YCbCr) in 256 px tiles with 2x/4x overviews and an internal validity mask (an invalid strip
along the east edge in summer, the north edge in autumn). Deterministic: the same seed writes the
same bytes (with the same GDAL/libjpeg). Needs numpy, OpenCV and rasterio only.
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import rasterio
from rasterio.enums import Resampling
from rasterio.transform import from_origin

SIZE = 1536  # pixels per side
RES = 0.5  # metres per pixel
CRS = "EPSG:32633"  # UTM 33N; a fictitious place in the fields of southern Bohemia
ORIGIN = (455000.0, 5411000.0)  # upper-left corner (x, y)
SEASONS = {  # sun azimuth (deg clockwise from north), elevation, ambient share, colour grade
    "summer": dict(sun_az=145.0, sun_el=58.0, ambient=0.38, grade=(1.00, 1.00, 1.02), exposure=1.0),
    "autumn": dict(sun_az=218.0, sun_el=31.0, ambient=0.46, grade=(1.06, 1.0, 0.90), exposure=0.93),
}
JPEG_QUALITY = 90

Colour = tuple[float, float, float]


@dataclass
class Field:
    poly: np.ndarray  # (K, 2) float pixel coordinates (x, y), convex
    use: str  # crop name, 'meadow', 'forest', 'village', 'orchard', 'farmyard'
    angle: float  # row direction, radians
    period: float  # row spacing in pixels
    autumn: str  # what the parcel is in autumn (crop state)
    autumn_angle: float  # new row direction after ploughing
    hedge: list[int] = field(default_factory=list)  # edge indices with hedgerows


@dataclass
class Building:
    cx: float
    cy: float
    length: float  # along the ridge, px
    width: float
    angle: float  # radians, ridge direction
    height: float  # ridge / roof height, m
    eave: float  # eave height, m
    roof: str  # 'gable', 'hip', 'flat'
    colour: Colour
    chimney: bool
    season: str = "both"  # 'both' or 'autumn' (built between the two dates)
    solar: bool = False  # panels added by autumn


@dataclass
class Tree:
    x: float
    y: float
    r: float  # crown radius, px
    height: float  # m
    conifer: bool
    autumn: str  # 'green', 'yellow', 'orange', 'red', 'brown', 'bare', 'felled'
    tint: float  # per-tree colour variation


@dataclass
class Scene:
    fields: list[Field]
    roads: list[tuple[np.ndarray, float, str]]  # (polyline (K, 2), width px, 'asphalt'|'track')
    buildings: list[Building]
    trees: list[Tree]
    lake: np.ndarray  # polygon (K, 2)
    stream: np.ndarray  # polyline (K, 2)
    yards: list[np.ndarray]  # concrete polygons
    structure: np.ndarray  # (H, W) float32 persistent fine structure (canopy clumps, gravel)


# --------------------------------------------------------------------------- noise and geometry


def value_noise(rng: np.random.Generator, shape: tuple[int, int], cell: float) -> np.ndarray:
    """Smooth noise in about [-1, 1] with features of `cell` pixels (cubic-upsampled grid)."""
    h, w = shape
    gh, gw = int(math.ceil(h / cell)) + 3, int(math.ceil(w / cell)) + 3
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
    cov = np.cov((poly - centre).T)
    _, vecs = np.linalg.eigh(cov)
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


# --------------------------------------------------------------------------- layout


def curve(rng: np.random.Generator, start: np.ndarray, end: np.ndarray, wiggle: float,
          n: int = 64) -> np.ndarray:
    t = np.linspace(0, 1, n)[:, None]
    d = end - start
    normal = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    bend = sum(rng.uniform(-1, 1) * wiggle / (k + 1) * np.sin(np.pi * (k + 1) * t)
               for k in range(3))
    return start + d * t + normal * bend


def make_scene(seed: int, size: int = SIZE) -> Scene:
    rng = np.random.default_rng([seed, 0])
    shape = (size, size)
    s = size / 1536  # layout scale for other sizes

    # roads: a curving W-E main road, a N-S road crossing it, tracks off them
    main = curve(rng, np.array([-30.0, size * rng.uniform(0.4, 0.55)]),
                 np.array([size + 30.0, size * rng.uniform(0.45, 0.6)]), 90 * s)
    side = curve(rng, np.array([size * rng.uniform(0.35, 0.5), -30.0]),
                 np.array([size * rng.uniform(0.45, 0.6), size + 30.0]), 70 * s)
    d = np.linalg.norm(main[:, None, :] - side[None, :, :], axis=2)
    i, j = np.unravel_index(np.argmin(d), d.shape)
    junction = (main[i] + side[j]) / 2
    roads: list[tuple[np.ndarray, float, str]] = [(main, 14 * s, "asphalt"),
                                                  (side, 11 * s, "asphalt")]
    for k in range(4):
        base = main if k % 2 == 0 else side
        p0 = base[int(rng.uniform(0.12, 0.88) * (len(base) - 1))]
        if np.linalg.norm(p0 - junction) < 220 * s:
            p0 = base[int(0.1 * len(base))] if k < 2 else base[int(0.9 * len(base))]
        tang = base[min(len(base) - 1, 1 + int(0.5 * len(base)))] - base[int(0.5 * len(base)) - 1]
        nrm = np.array([-tang[1], tang[0]]) / np.linalg.norm(tang) * (1 if k < 2 else -1)
        roads.append((curve(rng, p0, p0 + nrm * rng.uniform(300, 600) * s, 25 * s, 24),
                      7 * s, "track"))

    # parcels
    square = np.array([[0, 0], [size, 0], [size, size], [0, size]], float)
    parcels = split_parcels(rng, square, (165 * s) ** 2)
    crops = ["wheat", "barley", "maize", "beet", "grass", "rapeseed"]
    autumn_of = {"wheat": ["ploughed", "stubble"], "barley": ["stubble", "ploughed"],
                 "maize": ["maize_dry", "maize_cut"], "beet": ["beet", "soil"],
                 "grass": ["grass"], "rapeseed": ["winter_crop"]}
    fields: list[Field] = []
    for poly in parcels:
        c = poly.mean(axis=0)
        edges = np.diff(np.vstack([poly, poly[:1]]), axis=0)
        longest = edges[np.argmax(np.linalg.norm(edges, axis=1))]
        ang = math.atan2(longest[1], longest[0])
        use = crops[int(rng.integers(len(crops)))]
        if np.linalg.norm(c - junction) < 190 * s:
            use = "village"
        f = Field(poly, use, ang, float(rng.uniform(3.0, 5.5)), "",
                  ang + rng.choice([0, np.pi / 2]))
        f.autumn = autumn_of.get(use, [use])[int(rng.integers(2)) % len(autumn_of.get(use, [use]))]
        f.hedge = [e for e in range(len(poly)) if rng.random() < 0.28]
        fields.append(f)
    def inland(f: Field) -> bool:  # away from the edges that lose pixels to the invalid strips
        c = f.poly.mean(axis=0) / size
        return 0.1 < c[0] < 0.78 and 0.2 < c[1] < 0.9

    far = sorted([f for f in fields if f.use != "village" and inland(f)],
                 key=lambda f: -np.linalg.norm(f.poly.mean(axis=0) - junction))
    for f, use in zip(far[:4], ["forest", "forest", "forest", "meadow"]):
        f.use = f.autumn = use
    road_mask = np.zeros(shape, bool)
    for pts, w, _ in roads:
        road_mask |= polyline_dist(pts, shape, int(w + 10))
    dist_road = cv2.distanceTransform((~road_mask).astype(np.uint8), cv2.DIST_L2, 5)

    def room(f: Field) -> float:  # free space around the parcel centre
        x, y = np.clip(f.poly.mean(axis=0), 0, size - 1).astype(int)
        return float(dist_road[y, x])

    near = sorted([f for f in fields if f.use not in ("village", "forest")],
                  key=lambda f: np.linalg.norm(f.poly.mean(axis=0) - junction))[:8]
    farm = max(near[1:], key=room)  # the farm: off the road, near the village
    farm.use = farm.autumn = "farmyard"
    near = [f for f in near if f is not farm]
    near[0].use = near[0].autumn = "orchard"
    for f in near[1:4]:
        f.use = f.autumn = "meadow"

    # water: a lake in the meadow farthest from the roads, a stream from it to the nearest edge
    cand = [f for f in fields if f.use not in ("village", "forest", "orchard", "farmyard")
            and inland(f)]
    lake_f = max(cand, key=room)
    lake_f.use = lake_f.autumn = "meadow"
    lc = lake_f.poly.mean(axis=0)
    lr = min(95 * s, 0.8 * dist_road[int(lc[1]), int(lc[0])])
    th = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    rad = lr * (1 + sum(rng.uniform(-0.12, 0.12) * np.cos(k * th + rng.uniform(0, 6)) for k in
                        range(2, 6)))
    lake = lc + np.stack([np.cos(th) * rad * 1.3, np.sin(th) * rad * 0.85], axis=1)
    edge_pt = min([np.array([lc[0], -20.0]), np.array([lc[0], size + 20.0]),
                   np.array([-20.0, lc[1]]), np.array([size + 20.0, lc[1]])],
                  key=lambda p: np.linalg.norm(p - lc))
    stream = curve(rng, lc, edge_pt, 60 * s, 80)
    stream += rng.normal(0, 2.0, stream.shape).cumsum(axis=0) * 0.3

    occupied = road_mask | fill(shape, [lake]) | polyline_dist(stream, shape, 16)
    buildings = _place_buildings(rng, roads[:2], junction, fields, occupied, s)
    barns = [_corners(b) for b in buildings if b.length > 40 * s]  # the farm
    yards = []
    if barns:
        hull = cv2.convexHull(np.vstack(barns).astype(np.float32)).reshape(-1, 2).astype(float)
        yards.append(hull.mean(axis=0) + (hull - hull.mean(axis=0)) * 1.2)
        occupied |= fill(shape, yards)
    for b in buildings:
        occupied |= fill(shape, [_corners(b, grow=4)])
    trees = _place_trees(rng, fields, stream, buildings, occupied, shape, s)
    srng = np.random.default_rng([seed, 1])
    structure = fbm(srng, shape, [6, 2.5, 1.2])  # persistent: canopy clumps, gravel, roof wear
    return Scene(fields, roads, buildings, trees, lake, stream, yards, structure)


ROOFS: dict[str, Colour] = {"terracotta": (0.63, 0.31, 0.22), "brown": (0.45, 0.24, 0.19),
                            "slate": (0.32, 0.33, 0.36), "anthracite": (0.21, 0.21, 0.23),
                            "flat": (0.66, 0.65, 0.62), "metal": (0.60, 0.63, 0.66),
                            "green_metal": (0.30, 0.42, 0.36)}


def _corners(b: Building, grow: float = 0.0) -> np.ndarray:
    u = np.array([math.cos(b.angle), math.sin(b.angle)])
    v = np.array([-u[1], u[0]])
    hl, hw = b.length / 2 + grow, b.width / 2 + grow
    c = np.array([b.cx, b.cy])
    return np.array([c + u * hl + v * hw, c - u * hl + v * hw, c - u * hl - v * hw,
                     c + u * hl - v * hw])


def _place_buildings(rng, main_roads, junction, fields, occupied, s) -> list[Building]:
    shape = occupied.shape
    taken = occupied.copy()
    out: list[Building] = []

    def try_add(b: Building) -> bool:
        poly = _corners(b, grow=3)
        if poly.min() < 4 or poly.max() > shape[0] - 4:
            return False
        x0, y0 = np.floor(poly.min(axis=0)).astype(int)
        x1, y1 = np.ceil(poly.max(axis=0)).astype(int)
        m = fill((y1 - y0, x1 - x0), [poly], offset=(x0, y0))  # local: cheap per candidate
        if (m & taken[y0:y1, x0:x1]).any():
            return False
        taken[y0:y1, x0:x1] |= m
        out.append(b)
        return True

    roofs = ["terracotta"] * 4 + ["brown", "slate", "anthracite", "flat"]
    for pts, w, _ in main_roads:  # houses along both roads near the junction, facing the road
        seg = np.diff(pts, axis=0)
        for k in range(len(pts) - 1):
            p = pts[k]
            if np.linalg.norm(p - junction) > 260 * s:
                continue
            t = seg[k] / np.linalg.norm(seg[k])
            nrm = np.array([-t[1], t[0]])
            for side in (-1, 1):
                for _ in range(2):
                    depth, length = rng.uniform(16, 22) * s, rng.uniform(20, 34) * s
                    off = w / 2 + 5 * s + rng.uniform(6, 16) * s + depth / 2
                    c = p + t * rng.uniform(0, np.linalg.norm(seg[k])) + nrm * side * off
                    kind = roofs[int(rng.integers(len(roofs)))]
                    flat = kind == "flat"
                    eave = rng.uniform(3, 6)
                    b = Building(float(c[0]), float(c[1]), length, depth,
                                 math.atan2(t[1], t[0]) + rng.normal(0, 0.03),
                                 eave + (0.6 if flat else rng.uniform(2.5, 4.5)), eave,
                                 "flat" if flat else str(rng.choice(["gable", "gable", "hip"])),
                                 ROOFS[kind], chimney=not flat and rng.random() < 0.6)
                    if try_add(b):
                        break
    farm = next(f for f in fields if f.use == "farmyard")
    fc = farm.poly.mean(axis=0)
    for k in range(4):  # a farm: barns and sheds
        ang = farm.angle + (np.pi / 2 if k % 2 else 0.0) + rng.normal(0, 0.02)
        for _ in range(40):
            c = fc + (farm.poly[int(rng.integers(len(farm.poly)))] - fc) * rng.uniform(0, 0.6)
            length, width = rng.uniform(46, 80) * s, rng.uniform(22, 34) * s
            eave = rng.uniform(4.5, 6.5)
            kind = ["metal", "green_metal", "terracotta", "flat"][k]
            b = Building(float(c[0]), float(c[1]), length, width, ang,
                         eave + (0.8 if kind == "flat" else rng.uniform(3, 5)), eave,
                         "flat" if kind == "flat" else "gable", ROOFS[kind], chimney=False)
            if try_add(b):
                break
    houses = [b for b in out if b.length < 40 * s]
    for b in rng.choice(houses, size=min(3, len(houses)), replace=False):
        if b.roof != "flat":
            b.solar = True  # panels installed by autumn
    for k in range(12):  # new houses in autumn, near the others
        if sum(b.season == "autumn" for b in out) >= 3:
            break
        ref = houses[int(rng.integers(len(houses)))]
        c = np.array([ref.cx, ref.cy]) + rng.uniform(-60, 60, 2) * s
        b = Building(float(c[0]), float(c[1]), rng.uniform(22, 30) * s, rng.uniform(16, 20) * s,
                     ref.angle, rng.uniform(7, 8.5), 4.0, "gable", ROOFS["anthracite"], True,
                     season="autumn")
        try_add(b)
    return out


def _place_trees(rng, fields, stream, buildings, occupied, shape, s) -> list[Tree]:
    size = shape[0]
    trees: list[Tree] = []
    states = ["green", "yellow", "orange", "red", "brown", "bare"]
    probs = [0.22, 0.25, 0.24, 0.08, 0.16, 0.05]

    def add(x, y, r, height, conifer):
        xi, yi = int(round(x)), int(round(y))
        if not (0 <= xi < size and 0 <= yi < size) or occupied[yi, xi]:
            return
        state = "green" if conifer else str(rng.choice(states, p=probs))
        if rng.random() < 0.03:
            state = "felled"
        trees.append(Tree(float(x), float(y), float(r), float(height), conifer, state,
                          float(rng.uniform(-1, 1))))

    for f in fields:
        if f.use == "forest":
            x0, y0 = f.poly.min(axis=0)
            x1, y1 = f.poly.max(axis=0)
            sp = 9 * s
            conifer_share = rng.uniform(0.2, 0.8)
            m = fill(shape, [f.poly.mean(axis=0) + (f.poly - f.poly.mean(axis=0)) * 0.96])
            for y in np.arange(y0, y1, sp):
                for x in np.arange(x0, x1, sp):
                    px, py = x + rng.uniform(-0.45, 0.45) * sp, y + rng.uniform(-0.45, 0.45) * sp
                    xi, yi = int(np.clip(px, 0, size - 1)), int(np.clip(py, 0, size - 1))
                    if m[yi, xi] and rng.random() < 0.93:
                        con = rng.random() < conifer_share
                        add(px, py, rng.uniform(4, 6.5) * s if con else rng.uniform(5.5, 9.5) * s,
                            rng.uniform(14, 24), con)
        elif f.use == "orchard":
            c = f.poly.mean(axis=0)
            u = np.array([math.cos(f.angle), math.sin(f.angle)])
            v = np.array([-u[1], u[0]])
            m = fill(shape, [c + (f.poly - c) * 0.85])
            for a in np.arange(-400, 400, 14 * s):
                for b in np.arange(-400, 400, 12 * s):
                    p = c + u * a + v * b
                    xi, yi = int(p[0]), int(p[1])
                    if 0 <= xi < size and 0 <= yi < size and m[yi, xi] and rng.random() < 0.94:
                        add(p[0] + rng.normal(0, 0.6), p[1] + rng.normal(0, 0.6),
                            rng.uniform(3, 4.2) * s, rng.uniform(4, 6), False)
        for e in f.hedge:  # hedgerows along some field edges
            a, b = f.poly[e], f.poly[(e + 1) % len(f.poly)]
            n = int(np.linalg.norm(b - a) / (7 * s))
            for t in np.linspace(0.03, 0.97, max(n, 1)):
                if rng.random() < 0.85:
                    p = a + (b - a) * t + rng.normal(0, 1.2, 2)
                    add(p[0], p[1], rng.uniform(3, 6) * s, rng.uniform(5, 12), rng.random() < 0.1)
    seg = np.diff(stream, axis=0)
    for k in range(0, len(stream) - 1):  # trees along the stream banks
        t = seg[k] / (np.linalg.norm(seg[k]) + 1e-9)
        nrm = np.array([-t[1], t[0]])
        for side in (-1, 1):
            if rng.random() < 0.55:
                p = stream[k] + nrm * side * rng.uniform(9, 13) * s
                add(p[0], p[1], rng.uniform(4, 7.5) * s, rng.uniform(9, 18), False)
    for b in buildings:  # garden trees
        for _ in range(2):
            ang = rng.uniform(0, 2 * np.pi)
            d = max(b.length, b.width) / 2 + rng.uniform(8, 18) * s
            add(b.cx + d * math.cos(ang), b.cy + d * math.sin(ang), rng.uniform(3.5, 6) * s,
                rng.uniform(6, 12), rng.random() < 0.25)
    meadows = [f for f in fields if f.use == "meadow"]
    for _ in range(40):  # solitary trees
        f = meadows[int(rng.integers(len(meadows)))]
        c = f.poly.mean(axis=0)
        p = c + (f.poly[int(rng.integers(len(f.poly)))] - c) * rng.uniform(0.1, 0.8)
        add(p[0], p[1], rng.uniform(5, 9) * s, rng.uniform(10, 20), False)
    return trees


# --------------------------------------------------------------------------- rendering


CROPS: dict[str, tuple[Colour, Colour, float]] = {  # (ground, plant/row colour, row contrast)
    "wheat": ((0.66, 0.60, 0.36), (0.58, 0.56, 0.30), 0.5),
    "barley": ((0.74, 0.67, 0.44), (0.66, 0.60, 0.38), 0.4),
    "maize": ((0.44, 0.35, 0.25), (0.20, 0.36, 0.14), 0.9),
    "beet": ((0.42, 0.34, 0.25), (0.19, 0.34, 0.15), 0.85),
    "grass": ((0.30, 0.45, 0.21), (0.36, 0.52, 0.24), 0.25),
    "rapeseed": ((0.50, 0.45, 0.31), (0.42, 0.38, 0.26), 0.45),
    "meadow": ((0.31, 0.45, 0.22), (0.35, 0.48, 0.23), 0.0),
    "ploughed": ((0.36, 0.27, 0.20), (0.26, 0.19, 0.14), 0.9),
    "stubble": ((0.78, 0.72, 0.55), (0.64, 0.58, 0.43), 0.5),
    "maize_dry": ((0.52, 0.44, 0.32), (0.62, 0.54, 0.34), 0.8),
    "maize_cut": ((0.47, 0.39, 0.29), (0.60, 0.53, 0.38), 0.6),
    "soil": ((0.44, 0.35, 0.27), (0.37, 0.29, 0.22), 0.7),
    "winter_crop": ((0.42, 0.34, 0.25), (0.34, 0.44, 0.22), 0.6),
    "grass_autumn": ((0.40, 0.47, 0.24), (0.45, 0.50, 0.27), 0.2),
    "forest": ((0.16, 0.22, 0.12), (0.16, 0.22, 0.12), 0.0),
    "village": ((0.33, 0.46, 0.23), (0.33, 0.46, 0.23), 0.0),
    "orchard": ((0.33, 0.47, 0.23), (0.36, 0.48, 0.24), 0.0),
    "farmyard": ((0.40, 0.44, 0.25), (0.40, 0.44, 0.25), 0.0),
}
FOLIAGE: dict[str, Colour] = {"green": (0.20, 0.32, 0.13), "conifer": (0.11, 0.20, 0.12),
                              "yellow": (0.64, 0.56, 0.16), "orange": (0.66, 0.38, 0.11),
                              "red": (0.54, 0.19, 0.11), "brown": (0.43, 0.31, 0.18),
                              "bare": (0.38, 0.33, 0.29)}


def _render_fields(scene: Scene, season: str, rng, img: np.ndarray) -> None:
    size = img.shape[0]
    for f in scene.fields:
        use = f.use if season == "summer" else f.autumn
        if season == "autumn" and use in ("grass", "meadow", "village", "orchard"):
            use = "grass_autumn"
        ground, plant, contrast = CROPS[use]
        ang = f.angle if season == "summer" or use in ("maize_dry", "maize_cut", "winter_crop") \
            else f.autumn_angle
        x0, y0 = np.floor(f.poly.min(axis=0)).astype(int).clip(0, size)
        x1, y1 = np.ceil(f.poly.max(axis=0)).astype(int).clip(0, size)
        if x1 <= x0 or y1 <= y0:
            continue
        m = fill((y1 - y0, x1 - x0), [f.poly], offset=(x0, y0))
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
        if use in ("grass", "meadow") and season == "summer" and f.period > 4.5:
            col *= (1 + 0.06 * np.sign(np.sin(2 * np.pi * t / 22.0)))[..., None]  # mowing stripes
        region = img[y0:y1, x0:x1]
        region[m] = col[m]
    margin = np.zeros(img.shape[:2], np.uint8)  # grass margins between parcels
    for f in scene.fields:
        cv2.polylines(margin, [np.round(f.poly * 16).astype(np.int32)], True, 1, 3, shift=4)
    grass = (0.36, 0.46, 0.24) if season == "summer" else (0.45, 0.47, 0.29)
    img[margin.astype(bool)] = np.asarray(grass, np.float32) * \
        (1 + 0.12 * scene.structure[margin.astype(bool)])[:, None]


def _render_water(scene: Scene, season: str, img: np.ndarray) -> None:
    shape = img.shape[:2]
    lake = fill(shape, [scene.lake])
    stream = polyline_dist(scene.stream, shape, 7)
    water = lake | stream
    bank = cv2.dilate(water.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & ~water
    img[bank] = np.asarray((0.42, 0.40, 0.30), np.float32)
    if season == "autumn":  # low water: a mud band inside the old shore
        c = scene.lake.mean(axis=0)
        low = fill(shape, [c + (scene.lake - c) * 0.86]) | polyline_dist(scene.stream, shape, 4)
        mud = water & ~low
        img[mud] = np.asarray((0.37, 0.34, 0.28), np.float32) * \
            (1 + 0.15 * scene.structure[mud])[:, None]
        water = low
    dist = cv2.distanceTransform(water.astype(np.uint8), cv2.DIST_L2, 5)
    depth = np.clip(dist / 25.0, 0, 1)[..., None]
    shallow = np.asarray((0.22, 0.28, 0.24) if season == "summer" else (0.24, 0.27, 0.25))
    deep = np.asarray((0.07, 0.13, 0.16) if season == "summer" else (0.10, 0.13, 0.15))
    col = (shallow * (1 - depth) + deep * depth).astype(np.float32)
    img[water] = col[water] * (1 + 0.04 * scene.structure[water])[:, None]


def _render_roads(scene: Scene, img: np.ndarray) -> None:
    shape = img.shape[:2]
    st = scene.structure
    for pts, w, kind in scene.roads:
        if kind == "asphalt":
            verge = polyline_dist(pts, shape, int(w + 6))
            img[verge] = np.asarray((0.40, 0.47, 0.27), np.float32)
            road = polyline_dist(pts, shape, int(w))
            img[road] = np.asarray((0.37, 0.37, 0.38), np.float32) * (1 + 0.06 * st[road])[:, None]
            for side in (-1, 1):  # edge lines
                off = _offset(pts, side * (w / 2 - 1.5))
                line = polyline_dist(off, shape, 1)
                img[line] = np.asarray((0.75, 0.75, 0.74), np.float32)
            dash = np.zeros(shape, np.uint8)  # centre dashes, 3 m on 6 m off
            cum = np.concatenate([[0], np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))])
            s = np.arange(0, cum[-1], 18)
            xs, ys = np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])
            xe, ye = np.interp(s + 6, cum, pts[:, 0]), np.interp(s + 6, cum, pts[:, 1])
            for a in zip(xs, ys, xe, ye):
                cv2.line(dash, (int(a[0] * 16), int(a[1] * 16)), (int(a[2] * 16), int(a[3] * 16)),
                         1, 1, shift=4)
            img[dash.astype(bool)] = np.asarray((0.82, 0.82, 0.80), np.float32)
        else:
            track = polyline_dist(pts, shape, int(w))
            img[track] = np.asarray((0.57, 0.52, 0.44), np.float32) * \
                (1 + 0.10 * st[track])[:, None]
            mid = polyline_dist(pts, shape, 2)
            img[mid] = np.asarray((0.38, 0.44, 0.26), np.float32)
            for side in (-1, 1):  # wheel ruts
                rut = polyline_dist(_offset(pts, side * w * 0.3), shape, 1)
                img[rut] *= np.float32(0.85)
    for y in scene.yards:
        m = fill(shape, [y])
        img[m] = np.asarray((0.58, 0.57, 0.54), np.float32) * (1 + 0.07 * st[m])[:, None]


def _offset(pts: np.ndarray, d: float) -> np.ndarray:
    t = np.gradient(pts, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True) + 1e-9
    return pts + np.stack([-t[:, 1], t[:, 0]], axis=1) * d


def _render_buildings(scene: Scene, season: str, img: np.ndarray, height: np.ndarray) -> None:
    size = img.shape[0]
    for b in scene.buildings:
        if b.season == "autumn" and season != "autumn":
            continue
        poly = _corners(b)
        x0, y0 = np.floor(poly.min(axis=0)).astype(int).clip(0, size)
        x1, y1 = np.ceil(poly.max(axis=0)).astype(int).clip(0, size)
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(np.float32) + 0.5
        u = (xx - b.cx) * math.cos(b.angle) + (yy - b.cy) * math.sin(b.angle)
        v = -(xx - b.cx) * math.sin(b.angle) + (yy - b.cy) * math.cos(b.angle)
        hl, hw = b.length / 2, b.width / 2
        inside = (np.abs(u) <= hl) & (np.abs(v) <= hw)
        rise = b.height - b.eave
        if b.roof == "gable":
            h = b.eave + rise * (1 - np.abs(v) / hw)
        elif b.roof == "hip":
            h = b.eave + rise * np.minimum(1 - np.abs(v) / hw, (hl - np.abs(u)) / hw)
            h = np.minimum(h, b.height)
        else:
            h = np.full_like(u, b.height)
            rim = inside & ((hl - np.abs(u) < 1.2) | (hw - np.abs(v) < 1.2))
            h[rim] += 0.5
        col = np.broadcast_to(np.asarray(b.colour, np.float32), u.shape + (3,)).copy()
        st = scene.structure[y0:y1, x0:x1]
        if b.roof == "flat":
            col *= (1 + 0.08 * st)[..., None]
            unit = (np.abs(u - hl * 0.3) < 2.5) & (np.abs(v + hw * 0.2) < 2.0)
            h[unit] += 1.5
            col[unit] = (0.52, 0.53, 0.55)
        else:
            col *= (1 + 0.08 * np.sin(2 * np.pi * v / 2.2) + 0.05 * st)[..., None]  # tile courses
        if b.chimney:
            ch = (np.abs(u - hl * 0.45) < 1.4) & (np.abs(v - hw * 0.35) < 1.4)
            h[ch] = b.height + 1.2
            col[ch] = (0.40, 0.30, 0.27)
        if b.solar and season == "autumn":
            panel = (np.abs(u) < hl * 0.6) & (v > hw * 0.15) & (v < hw * 0.85)
            grid = (np.abs(((u + hl) % 4.0) - 2.0) < 0.35) | (np.abs(((v + hw) % 3.3) - 1.6) < 0.3)
            col[panel] = (0.10, 0.13, 0.22)
            col[panel & grid] = (0.55, 0.57, 0.60)
        reg, hreg = img[y0:y1, x0:x1], height[y0:y1, x0:x1]
        reg[inside] = col[inside]
        hreg[inside] = h[inside]


def _render_trees(scene: Scene, season: str, img: np.ndarray, height: np.ndarray) -> None:
    size = img.shape[0]
    st = scene.structure
    for t in scene.trees:
        if season == "autumn" and t.autumn == "felled":
            stump = (int(t.x), int(t.y))
            cv2.circle(img, stump, max(1, int(t.r * 0.25)), (0.50, 0.42, 0.32), -1)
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
    while step < 160:
        reach = np.maximum(reach, shift(reach, step) - step * drop)
        step *= 2
    shadow = (reach > height + 0.25).astype(np.float32)
    shadow = cv2.GaussianBlur(shadow, (0, 0), 0.7)
    return ambient + (1 - ambient) * lambert * (1 - shadow)


def render(scene: Scene, season: str, seed: int) -> np.ndarray:
    """The season's RGB image (H, W, 3) uint8."""
    conf = SEASONS[season]
    rng = np.random.default_rng([seed, 10 + list(SEASONS).index(season)])
    size = scene.structure.shape[0]
    img = np.zeros((size, size, 3), np.float32)
    height = np.zeros((size, size), np.float32)
    _render_fields(scene, season, rng, img)
    _render_water(scene, season, img)
    _render_roads(scene, img)
    _render_buildings(scene, season, img, height)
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
    profile = dict(driver="GTiff", width=w, height=h, count=3, dtype="uint8", crs=CRS,
                   transform=from_origin(ORIGIN[0], ORIGIN[1], RES, RES), tiled=True,
                   blockxsize=256, blockysize=256, compress="JPEG", photometric="YCBCR",
                   jpeg_quality=JPEG_QUALITY, interleave="pixel")
    with rasterio.Env(GDAL_TIFF_INTERNAL_MASK=True, GDAL_NUM_THREADS=1):
        with rasterio.open(path, "w", **profile) as dst:
            dst.write(rgb.transpose(2, 0, 1))
            dst.write_mask(mask)
            dst.update_tags(SEASON=season, GENERATOR=f"tools/make_sample_map.py --seed {seed}",
                            DESCRIPTION="synthetic rural scene for mapdb tests and the demo")
            dst.build_overviews([2, 4], Resampling.average)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parents[1] / "sample_maps")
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
    print(f"{len(scene.fields)} parcels, {len(scene.buildings)} buildings, "
          f"{len(scene.trees)} trees in {time.perf_counter() - t0:.1f} s")


if __name__ == "__main__":
    main()
