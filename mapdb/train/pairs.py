"""Cross-date training pairs for the SASCM head: a simulated frame and map tiles of another date.

A *place* is two or more co-registered GeoTIFFs of the same ground on different dates. For every
ordered pair of dates (frame date, map date) of a place:
  - map tiles: north-up nadir renders of the map date on a regular grid (stride half a tile), as a
    pack's tiles are;
  - frames: `mapdb.simulate.render_frame` of the frame date at a random position, with the
    residual yaw, scale and tilt a prepared query frame keeps after the query's north-up
    resampling, plus the simulator's appearance changes (exposure, white balance, haze, blur,
    noise);
  - positive pair: the frame and a tile that contains the frame centre's ground point (at least
    `edge_px` inside), with the centre's cell in the tile as ground truth;
  - negative pair: the same frame and a tile that does not contain the centre.
Features of the frozen backbone are computed once per frame and tile (`build_dataset`) so that
training touches only the small head.

Named sets (the split is by place, never by frame): "train" = LEVIR-CD Austin test_1-3, the NAIP
North Dakota quarter-quad's western half on 2009/2010 and the bundled sample maps; "val" = LEVIR
test_4 and the NAIP eastern half on 2012/2014. All four NAIP dates show one quarter-quad, so its
halves are what keeps NAIP validation off the training ground.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

from mapdb.errors import InputError

logger = logging.getLogger(__name__)

Box = tuple[float, float, float, float]  # (x0, y0, x1, y1) in the working CRS


@dataclass(frozen=True)
class Place:
    """Co-registered GeoTIFFs of one place on >= 2 dates; `frac` limits it to a part of the
    raster, (x0, y0, x1, y1) as fractions of width/height from the upper-left corner."""

    name: str
    dates: tuple[Path, ...]
    frac: Box = (0.0, 0.0, 1.0, 1.0)


@dataclass(frozen=True)
class PairConf:
    tile_px: int = 256  # map tile side, px (16 cells of the stride-16 dense features)
    frame_px: int = 192  # frame side, px (12 cells)
    gsd_factors: tuple[float, ...] = (1.0, 2.0)  # tile gsd = native gsd x factor (per place)
    min_tiles: int = 4  # a gsd factor whose tile grid is smaller is skipped
    frames: int = 40  # frames per (place, date pair, gsd factor)
    negatives: int = 1  # negative tiles per frame
    rot_deg: float = 15.0  # residual yaw after north-up preparation, uniform +-
    scale_jitter: float = 0.15  # frame gsd / tile gsd in [1 - j, 1 + j]
    tilt_deg: float = 5.0  # roll and pitch, uniform +-
    edge_px: int = 16  # a positive tile holds the frame centre at least this far inside
    hfov_deg: float = 60.0  # of the rendering camera (sets the altitude for a gsd)
    appearance: bool = True  # simulate.DEFAULT_APPEARANCE on frames (tiles stay as mapped)


def default_data_root() -> Path:
    """$MAPDB_SHARED_DATA, else ../shared/data beside the checkout or the working directory."""
    env = os.environ.get("MAPDB_SHARED_DATA")
    if env:
        return Path(env)
    for base in (Path(__file__).resolve().parents[2], Path.cwd()):
        p = base.parent / "shared" / "data"
        if p.is_dir():
            return p
    return Path("../shared/data")


def named_places(name: str, root: Optional[Path] = None) -> list[Place]:
    """The places of a named set: 'train', 'val', or one of their members (e.g. 'levir-test_4')."""
    root = Path(root) if root is not None else default_data_root()
    levir, naip = root / "levir-austin", root / "naip-northdakota"
    naip_date = lambda d: naip / f"m_4709963_se_14_1_{d}.tif"  # noqa: E731
    sample = Path(__file__).resolve().parents[1] / "data" / "sample_maps"  # package data
    train = [Place(f"levir-test_{i}", (levir / f"test_{i}_A_EPSG4326.tif",
                                       levir / f"test_{i}_B_EPSG4326.tif")) for i in (1, 2, 3)]
    train += [Place("naip-west-2009-2010", (naip_date("20090818"), naip_date("20100629")),
                    (0.0, 0.0, 0.5, 1.0)),
              Place("sample-maps", (sample / "sample_summer.tif", sample / "sample_autumn.tif"))]
    val = [Place("levir-test_4", (levir / "test_4_A_EPSG4326.tif", levir / "test_4_B_EPSG4326.tif")),
           Place("naip-east-2012-2014", (naip_date("20120731"), naip_date("20140720")),
                 (0.5, 0.0, 1.0, 1.0))]
    sets = {"train": train, "val": val}
    sets.update({p.name: [p] for p in train + val})
    if name not in sets:
        raise InputError(f"unknown data set {name!r}; named sets: {', '.join(sets)}, or give "
                         "GeoTIFF paths of >= 2 dates of one place")
    out = sets[name]
    for p in out:
        for d in p.dates:
            if not d.is_file():
                raise InputError(f"{d}: missing file of the named set {name!r}; set "
                                 "MAPDB_SHARED_DATA to the shared data folder or give GeoTIFFs")
    return out


def resolve_sources(sources: Sequence[str], root: Optional[Path] = None) -> list[Place]:
    """CLI SOURCES: names of sets, and/or GeoTIFF paths (all paths together = one place whose
    dates they are, in the order given)."""
    places, tifs = [], []
    for s in sources:
        p = Path(s)
        if p.suffix.lower() in (".tif", ".tiff") or p.is_file():
            if not p.is_file():
                raise InputError(f"{p}: no such GeoTIFF")
            tifs.append(p)
        else:
            places.extend(named_places(s, root))
    if len(tifs) == 1:
        raise InputError(f"{tifs[0]}: one date only; give GeoTIFFs of >= 2 dates of the same "
                         "place (co-registered) so that frames and tiles differ in date")
    if tifs:
        places.append(Place("+".join(t.stem for t in tifs), tuple(tifs)))
    if not places:
        raise InputError("no training sources; give GeoTIFFs of >= 2 dates or a named set")
    return places


# ------------------------------------------------------------------------------------- geometry
@dataclass(frozen=True)
class TileSpec:
    """A north-up nadir map tile: centre (working CRS), gsd (m/px), side (px)."""

    x: float
    y: float
    gsd: float
    px: int

    def pose_camera(self, hfov_deg: float):
        from mapdb import simulate

        cam = simulate.Camera(self.px, self.px, hfov_deg)
        return simulate.Pose(self.x, self.y, self.gsd * cam.focal_px, 0.0), cam


def tile_px(work_crs, tile: TileSpec, x: float, y: float) -> tuple[float, float]:
    """Tile pixel (col, row), continuous (pixel (0, 0) spans [0, 1)), of working-CRS (x, y).

    Inverts the nadir pinhole of `TileSpec.pose_camera`: image x = east, image y = south, one
    pixel = gsd true metres, via the local ENU Jacobian the renderer uses."""
    from mapdb.geo import enu_jacobian

    jac = enu_jacobian(work_crs, tile.x, tile.y)
    e, n = np.linalg.solve(jac, np.array([x - tile.x, y - tile.y]))
    return (float(e / tile.gsd + tile.px / 2.0), float(-n / tile.gsd + tile.px / 2.0))


def px_to_cell(col: float, row: float, stride: int = 16) -> tuple[float, float]:
    """Continuous pixel (col, row) -> cell coordinate (row, col), cell centres at integers."""
    return (row / stride - 0.5, col / stride - 0.5)


def contains(work_crs, tile: TileSpec, x: float, y: float, margin_px: float = 0.0) -> bool:
    c, r = tile_px(work_crs, tile, x, y)
    return margin_px <= c < tile.px - margin_px and margin_px <= r < tile.px - margin_px


def _native_gsd(src, work_crs) -> float:
    from mapdb.tiling import pixel_size

    sx, sy = pixel_size(src.crs, src.transform, src.width, src.height, work_crs)
    return float(max(sx, sy))


def _area(srcs, work_crs, frac: Box, margin: float) -> Optional[Box]:
    """Working-CRS rectangle valid on every date, inside `frac` of the first, shrunk by margin."""
    from mapdb import simulate
    from mapdb.geo import transform_xy

    boxes = []
    for src in srcs:
        try:
            boxes.append(simulate._planning_area(src, work_crs, 0.0))
        except InputError:
            return None
    s = srcs[0]
    fx0, fy0, fx1, fy1 = frac
    cols = np.array([fx0, fx1, fx1, fx0]) * s.width
    rows = np.array([fy0, fy0, fy1, fy1]) * s.height
    sx, sy = s.transform @ (cols, rows)
    wx, wy = (sx, sy) if s.crs == work_crs else transform_xy(sx, sy, s.crs, work_crs)
    # the inner axis-aligned box of the fraction's corners (sorted pairs: robust to a small
    # rotation between the source and working grids)
    xs, ys = np.sort(wx), np.sort(wy)
    boxes.append((xs[1], ys[1], xs[2], ys[2]))
    b = (max(b[0] for b in boxes) + margin, max(b[1] for b in boxes) + margin,
         min(b[2] for b in boxes) - margin, min(b[3] for b in boxes) - margin)
    return b if b[0] < b[2] and b[1] < b[3] else None


def tile_grid(area: Box, gsd: float, side_px: int) -> list[tuple[float, float]]:
    """Tile centres on a half-tile-stride grid covering `area` (already shrunk by the half tile)."""
    step = side_px * gsd / 2.0
    nx = int(math.floor((area[2] - area[0]) / step)) + 1
    ny = int(math.floor((area[3] - area[1]) / step)) + 1
    ox = area[0] + ((area[2] - area[0]) - (nx - 1) * step) / 2
    oy = area[1] + ((area[3] - area[1]) - (ny - 1) * step) / 2
    return [(ox + i * step, oy + j * step) for j in range(ny) for i in range(nx)]


# ------------------------------------------------------------------------------------- sampling
@dataclass
class Dataset:
    """Backbone features of frames and tiles and the pairs between them.

    frames (F, hf, wf, C) / tiles (T, ht, wt, C) float16 dense features (L2 per cell);
    pair_frame, pair_tile (P,) int indices; label (P,) +1 / -1; truth (P, 2) float (row, col)
    cell of the frame centre in the tile (NaN for negatives); group (P,) place/date-pair name.
    """

    frames: np.ndarray
    tiles: np.ndarray
    pair_frame: np.ndarray
    pair_tile: np.ndarray
    label: np.ndarray
    truth: np.ndarray
    group: np.ndarray
    info: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.label)

    def save(self, path: Path) -> None:
        np.savez_compressed(path, frames=self.frames, tiles=self.tiles, pair_frame=self.pair_frame,
                            pair_tile=self.pair_tile, label=self.label, truth=self.truth,
                            group=self.group, info=json.dumps(self.info))

    @classmethod
    def load(cls, path: Path) -> "Dataset":
        z = np.load(path, allow_pickle=False)
        return cls(z["frames"], z["tiles"], z["pair_frame"], z["pair_tile"], z["label"],
                   z["truth"], z["group"], json.loads(str(z["info"])))


@dataclass(frozen=True)
class RawPair:
    """One sampled pair before feature extraction (images as rendered)."""

    frame: np.ndarray  # (frame_px, frame_px, 3) uint8
    tile: np.ndarray  # (tile_px, tile_px, 3) uint8
    label: int
    truth_px: tuple[float, float]  # (col, row) tile px of the frame centre; NaN if negative
    centre: tuple[float, float]  # frame centre's ground point, working CRS
    tile_spec: TileSpec
    group: str


def sample_place(place: Place, conf: PairConf, rng: np.random.Generator):
    """Yield `RawPair`s of one place: every ordered date pair x gsd factor x conf.frames frames."""
    from mapdb import simulate

    srcs = [simulate._open(d) for d in place.dates]
    try:
        work = simulate.working_crs(srcs[0])
        native = max(_native_gsd(s, work) for s in srcs)
        stretch = [simulate._stretch(s) for s in srcs]
        ranges = simulate._appearance_ranges(None if conf.appearance else {})
        for factor in conf.gsd_factors:
            g = native * factor
            half = conf.tile_px * g / 2.0 * 1.02
            area = _area(srcs, work, place.frac, half)
            centres = tile_grid(area, g, conf.tile_px) if area else []
            if len(centres) < conf.min_tiles:
                logger.info("%s: gsd x%g gives %d tiles (< %d), skipped", place.name, factor,
                            len(centres), conf.min_tiles)
                continue
            specs = [TileSpec(x, y, g, conf.tile_px) for x, y in centres]
            for fi, ti in [(a, b) for a in range(len(srcs)) for b in range(len(srcs)) if a != b]:
                group = f"{place.name}:{fi}->{ti}:x{factor:g}"
                tiles = {}

                def tile_img(k: int) -> Optional[np.ndarray]:
                    if k not in tiles:
                        pose, cam = specs[k].pose_camera(conf.hfov_deg)
                        img, _ = simulate.render_frame(srcs[ti], work, pose, cam, stretch[ti])
                        tiles[k] = None if img is None else np.clip(np.rint(img), 0, 255).astype(
                            np.uint8)
                    return tiles[k]

                made = tries = 0
                while made < conf.frames and tries < 20 * conf.frames:
                    tries += 1
                    pair = _one_frame(srcs[fi], stretch[fi], work, area, specs, conf, g, ranges,
                                      rng, tile_img, group)
                    if pair:
                        made += 1
                        yield from pair
                if made < conf.frames:
                    logger.warning("%s: only %d of %d frames rendered", group, made, conf.frames)
    finally:
        for s in srcs:
            s.close()


def render_random_frame(src, stretch, work, area: Box, conf: PairConf, g: float, ranges,
                        rng) -> Optional[tuple[np.ndarray, tuple[float, float]]]:
    """A frame of `src` at a random place of `area` (gsd about g, yaw, tilt and appearance drawn
    from conf's ranges) and its centre's ground point; None when it falls off the data."""
    from mapdb import simulate

    x = rng.uniform(area[0], area[2])
    y = rng.uniform(area[1], area[3])
    cam = simulate.Camera(conf.frame_px, conf.frame_px, conf.hfov_deg)
    gf = g * rng.uniform(1 - conf.scale_jitter, 1 + conf.scale_jitter)
    pose = simulate.Pose(x, y, gf * cam.focal_px, rng.uniform(-conf.rot_deg, conf.rot_deg),
                         rng.uniform(-conf.tilt_deg, conf.tilt_deg),
                         rng.uniform(-conf.tilt_deg, conf.tilt_deg))
    img, _ = simulate.render_frame(src, work, pose, cam, stretch)
    if img is None:
        return None
    frame = simulate.apply_appearance(img, simulate.draw_appearance(rng, ranges), rng)
    return frame, simulate.ground_point(work, pose)


def _one_frame(src, stretch, work, area, specs, conf: PairConf, g, ranges, rng, tile_img,
               group) -> list[RawPair]:
    shot = render_random_frame(src, stretch, work, area, conf, g, ranges, rng)
    if shot is None:
        return []
    frame, (cx, cy) = shot
    pos = [k for k, t in enumerate(specs) if contains(work, t, cx, cy, conf.edge_px)]
    neg = [k for k, t in enumerate(specs) if not contains(work, t, cx, cy, -conf.edge_px)]
    if not pos or len(neg) < conf.negatives:
        return []
    out = []
    kp = pos[rng.integers(len(pos))]
    for k, label in [(kp, 1)] + [(int(n), -1) for n in rng.choice(neg, conf.negatives,
                                                                     replace=False)]:
        timg = tile_img(k)
        if timg is None:
            return []
        truth = tile_px(work, specs[k], cx, cy) if label > 0 else (np.nan, np.nan)
        out.append(RawPair(frame, timg, label, truth, (cx, cy), specs[k], group))
    return out


def _file_key(p: Path) -> str:
    st = Path(p).stat()
    return f"{Path(p).resolve()}:{st.st_size}:{st.st_mtime_ns}"


def dataset_key(places: Sequence[Place], conf: PairConf, seed: int, backbone_sha: str) -> str:
    blob = json.dumps({"places": [(p.name, [_file_key(d) for d in p.dates], p.frac)
                                  for p in places], "conf": asdict(conf), "seed": seed,
                       "backbone": backbone_sha}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def build_dataset(places: Sequence[Place], conf: PairConf, backbone, seed: int = 0,
                  batch: int = 16) -> Dataset:
    """Render every place's pairs and describe frames and tiles with the frozen `backbone`
    (an `extract` backbone: `mapdb.extract.extract_batch`)."""
    from mapdb import extract

    rng = np.random.default_rng(seed)
    stride = int(getattr(backbone, "dense_stride", 16))  # truth in the backbone's own cells
    frames, tiles, tile_ids, frame_ids = [], [], {}, {}
    pf, pt, lab, tru, grp = [], [], [], [], []
    for place in places:
        n0 = len(lab)
        for p in sample_place(place, conf, rng):
            fkey = id(p.frame)
            if fkey not in frame_ids:
                frame_ids[fkey] = len(frames)
                frames.append(p.frame)
            tkey = (p.group.split(":")[0], p.group.split(":")[1].split("->")[1], p.tile_spec)
            if tkey not in tile_ids:
                tile_ids[tkey] = len(tiles)
                tiles.append(p.tile)
            pf.append(frame_ids[fkey])
            pt.append(tile_ids[tkey])
            lab.append(p.label)
            tru.append(px_to_cell(*p.truth_px, stride))
            grp.append(p.group)
        logger.info("%s: %d pairs", place.name, len(lab) - n0)
    if not lab:
        raise InputError("no training pairs could be rendered: the sources are too small for "
                         f"{conf.tile_px} px tiles at these gsd factors, or mostly nodata")

    def describe(images: list) -> np.ndarray:
        out = [extract.extract_batch(backbone, images[i:i + batch])["dense"]
               for i in range(0, len(images), batch)]
        return np.concatenate(out).astype(np.float16)

    return Dataset(describe(frames), describe(tiles), np.array(pf, np.int64), np.array(pt, np.int64),
                   np.array(lab, np.int8), np.array(tru, np.float32), np.array(grp),
                   {"places": [{"name": p.name, "dates": [str(d) for d in p.dates],
                                "frac": list(p.frac)} for p in places],
                    "conf": asdict(conf), "seed": seed, "frames": len(frames),
                    "tiles": len(tiles), "pairs": len(lab)})
