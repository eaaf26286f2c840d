"""Whole-pack operations: `mapdb merge` (shard packs -> one pack) and `mapdb subset` (a pack cut to
a mission area). Both are one function over finished packs: pick rows (which source pack, which
row, in output order), copy them, rebuild the index, write a new manifest with new checksums.

The copy is generic: every dataset of the source except the JPEG byte stream and the index is a
per-tile column (N rows, schemas/pack-layout.md) and is copied row-selected with the source's
dtype, chunks, filters and attributes, so a per-tile dataset added by a later schema is carried
without a change here. Only three are rewritten: `/imagery/jpeg` and `/imagery/jpeg_offset`
(the selected tiles' JPEG files back to back) and, when `subset --levels` drops levels,
`/tiles/level` (indexes into the new `levels`). h5py is used directly here, beside mapdb/store/,
because the copy works dataset by dataset rather than through the writer's fixed batch keys.

A merge checks every shard's datasets against that shard's manifest checksums while it reads
them (each shard is read once, in row order), so a damaged shard is refused, not carried.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Optional, Sequence

import h5py
import numpy as np

from mapdb import pack as P
from mapdb.errors import GeorefError, InputError, PackError, PackExistsError
from mapdb.outputs import check_outputs, write_error

logger = logging.getLogger(__name__)

BLOCK_BYTES = 8 * 1024 * 1024  # rows copied per block: about this many uncompressed bytes
# Manifest entries two shards of one build share; anything else may differ (created, paths,
# counts, checksums, the shard itself, the batch size).
SAME_BUILD_KEYS = ("schema_version", "crs_wkt", "levels", "tile_px", "overlap", "min_valid",
                   "preset", "models", "jpeg_quality", "encoding")
RUN_ONLY_ARGS = ("shard", "batch_size", "dem")  # build_args that may differ between shards


# -- the generic row copy -------------------------------------------------------------------------
def row_datasets(f: h5py.File, n: int, path: Path) -> list[str]:
    """Every per-tile dataset of an open pack (all but the JPEG stream and the index)."""
    names = [x for x in P._walk_datasets(f) if x not in (P.JPEG_BYTES, P.INDEX)]
    odd = [x for x in names if not f[x].shape or f[x].shape[0] != n]
    if odd:
        raise PackError(f"{path}: dataset(s) {', '.join('/' + x for x in odd)} are not per-tile "
                        f"({n} rows); this mapdb cannot copy them, use the mapdb that wrote it")
    return names


def _layout(f: h5py.File, names: Sequence[str]) -> dict:
    return {x: (f[x].dtype.str, f[x].shape[1:]) for x in names}


def _layout_text(a: dict, b: dict, name: str) -> str:
    def one(d):
        return f"{d[name][0]} {d[name][1]}" if name in d else "absent"
    return f"{one(a)} vs {one(b)}"


def _block_rows(ds: h5py.Dataset) -> int:
    row = max(1, int(np.prod(ds.shape[1:], dtype=np.int64)) * ds.dtype.itemsize)
    return max(1, BLOCK_BYTES // row)


def _gather(ds_of: Sequence[h5py.Dataset], src: np.ndarray, row: np.ndarray) -> np.ndarray:
    """Rows `row[j]` of source `src[j]`'s dataset, j in order (rows increase per source)."""
    first = ds_of[int(src[0])]
    out = np.empty((len(src), *first.shape[1:]), first.dtype)
    for s in np.unique(src):
        at = np.flatnonzero(src == s)
        r = row[at]
        if r[-1] - r[0] + 1 == len(r):  # one contiguous slice: the usual case
            out[at] = ds_of[int(s)][int(r[0]):int(r[-1]) + 1]
        else:
            out[at] = ds_of[int(s)][r]
    return out


def _le(arr: np.ndarray) -> bytes:
    return np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<")).tobytes()


def write_rows(paths: Sequence[Path], src: np.ndarray, row: np.ndarray, out: Path,
               manifest: dict, *, check_sources: bool = False,
               rewrite: Optional[dict[str, Callable[[np.ndarray], np.ndarray]]] = None) -> Path:
    """Write `out` with row j = row `row[j]` of pack `paths[src[j]]` (rows increasing per
    source), the index rebuilt (`manifest["build_args"]["index"]`) and `manifest` (counts,
    index and checksums filled in). `check_sources`: every source row is read, in order; compare
    each source dataset with its manifest checksum. `rewrite[name]` maps a block of a column."""
    src, row = np.asarray(src, np.int64), np.asarray(row, np.int64)
    n = len(src)
    part = out.with_name(out.name + ".partial")
    files = [h5py.File(p, "r") for p in paths]
    g = None
    try:
        names = _common_layout(paths, files)
        hashes = _Hashes(names + [P.JPEG_BYTES], len(files), check_sources)
        part.unlink(missing_ok=True)
        g = h5py.File(part, "w", libver=P.LIBVER)
        for k, v in files[0].attrs.items():
            if k not in ("manifest", "state", "committed", "last_candidate"):
                g.attrs[k] = v
        g.attrs["state"] = "partial"
        g.attrs["committed"] = n
        lengths = np.concatenate([f[P.JPEG_LENGTH][()] for f in files])
        starts = np.cumsum([0] + [f[P.JPEG_LENGTH].shape[0] for f in files])
        out_len = lengths[starts[src] + row].astype(np.int64)
        offsets = np.concatenate([[0], np.cumsum(out_len)[:-1]]).astype("<i8")
        for x in names:
            _copy_column(g, files, x, src, row, offsets, (rewrite or {}).get(x), hashes)
        _copy_jpegs(g, files, src, row, int(out_len.sum()), hashes)
        if check_sources:
            _check_source_hashes(paths, files, names + [P.JPEG_BYTES], hashes.src)
        _finish(g, manifest, hashes.out, n)
        g.close()
    except OSError as exc:
        raise write_error(exc, part) from None
    finally:
        for f in files:
            f.close()
        if g is not None and g.id.valid:
            g.close()
            part.unlink(missing_ok=True)
    os.replace(part, out)
    return out


class _Hashes:
    """sha256 of every dataset written (`out[name]`) and, when checking, of every source's
    rows as read (`src[(source, name)]`)."""

    def __init__(self, names: list[str], n_sources: int, check_sources: bool) -> None:
        self.check = check_sources
        self.out = {x: hashlib.sha256() for x in names}
        self.src = {(s, x): hashlib.sha256() for s in range(n_sources) for x in names} \
            if check_sources else {}


def _common_layout(paths: Sequence[Path], files: list) -> list[str]:
    """The per-tile datasets of the first pack, refused unless every pack holds the same."""
    names = row_datasets(files[0], files[0][P.JPEG_LENGTH].shape[0], paths[0])
    layout = _layout(files[0], names)
    for path, f in zip(paths[1:], files[1:]):
        other = _layout(f, row_datasets(f, f[P.JPEG_LENGTH].shape[0], path))
        if other != layout:
            diff = sorted(set(other.items()) ^ set(layout.items()))
            raise PackError(f"{path} and {paths[0]} hold different per-tile datasets "
                            f"(/{diff[0][0]}: {_layout_text(layout, other, diff[0][0])}); "
                            f"merge only packs of one build and one schema")
    return names


def _copy_column(g, files: list, x: str, src: np.ndarray, row: np.ndarray,
                 offsets: np.ndarray, rewrite, hashes: _Hashes) -> None:
    """Dataset `x` of the selected rows, block by block, with the first pack's storage
    settings; the JPEG offsets are the new stream's, `rewrite` maps a block."""
    n = len(src)
    d0 = files[0][x]
    d = g.create_dataset(x, shape=(n, *d0.shape[1:]), maxshape=(None, *d0.shape[1:]),
                         dtype=d0.dtype, chunks=d0.chunks or True, compression=d0.compression,
                         compression_opts=d0.compression_opts, shuffle=d0.shuffle,
                         fletcher32=d0.fletcher32)
    for k, v in d0.attrs.items():
        d.attrs[k] = v
    ds_of = [f[x] for f in files]
    step = _block_rows(d0)
    for a in range(0, n, step):
        s, r = src[a:a + step], row[a:a + step]
        block = _gather(ds_of, s, r)
        for si in np.unique(s) if hashes.check else ():
            hashes.src[(int(si), x)].update(_le(block[s == si]))
        if x == P.JPEG_OFFSET:
            block = offsets[a:a + step]
        elif rewrite is not None:
            block = rewrite(block)
        d[a:a + len(block)] = block
        hashes.out[x].update(_le(np.asarray(block, d0.dtype)))


def _copy_jpegs(g, files: list, src: np.ndarray, row: np.ndarray, total: int,
                hashes: _Hashes) -> None:
    """The JPEG stream: the selected files back to back, read per run of consecutive rows of
    one source (at most BLOCK_BYTES)."""
    n = len(src)
    blob = g.create_dataset(P.JPEG_BYTES, shape=(total,), maxshape=(None,), dtype="u1",
                            chunks=files[0][P.JPEG_BYTES].chunks)
    offs = [f[P.JPEG_OFFSET][()] for f in files]
    lens = [f[P.JPEG_LENGTH][()] for f in files]
    pos, j = 0, 0
    while j < n:
        s, k = int(src[j]), j
        nbytes = 0
        while k < n and int(src[k]) == s and row[k] - row[j] == k - j and nbytes < BLOCK_BYTES:
            nbytes += int(lens[s][row[k]])
            k += 1
        b0 = int(offs[s][row[j]])
        data = files[s][P.JPEG_BYTES][b0:b0 + nbytes]
        blob[pos:pos + nbytes] = data
        hashes.out[P.JPEG_BYTES].update(data.tobytes())
        if hashes.check:
            hashes.src[(s, P.JPEG_BYTES)].update(data.tobytes())
        pos, j = pos + nbytes, k


def _finish(g, manifest: dict, out_hash: dict, n: int) -> None:
    """The rebuilt FAISS index and the manifest (checksums, counts, index), then `complete`."""
    from mapdb import index as faiss_index

    desc = np.asarray(g[P.COLUMNS["global"][0]][()], np.float32)
    idx = faiss_index.build_index(desc, manifest.get("build_args", {}).get("index", "auto"))
    kind = faiss_index.index_kind(idx)
    ids = g.create_dataset(P.INDEX, data=faiss_index.serialize(idx))
    ids.attrs["kind"] = kind
    g.flush()
    checksums = {x: h.hexdigest() for x, h in out_hash.items()}
    checksums[P.INDEX] = P.dataset_sha256(g[P.INDEX])
    cand = g[P.COLUMNS["candidate"][0]]
    g.attrs["last_candidate"] = int(cand[n - 1]) if n else -1
    final = {**manifest, "checksums": checksums,
             "index": {"kind": kind, "ntotal": int(idx.ntotal)},
             "created": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    final["counts"] = {**final.get("counts", {}), "tiles": n}
    g.attrs["manifest"] = P.dumps_manifest(final)
    g.attrs["state"] = "complete"


def _check_source_hashes(paths, files, names, src_hash) -> None:
    for s, f in enumerate(files):
        stored = json.loads(f.attrs["manifest"]).get("checksums") or {}
        for x in names:
            if stored.get(x) != src_hash[(s, x)].hexdigest():
                raise PackError(f"{paths[s]}: /{x} does not match its manifest checksum; the "
                                f"shard is damaged, rebuild it (`mapdb verify {paths[s]}`)")


# -- merge ----------------------------------------------------------------------------------------
def _build_identity(m: dict) -> dict:
    """What two shards of one build share (input paths may differ between machines)."""
    ident = {k: m.get(k) for k in SAME_BUILD_KEYS}
    ident["inputs"] = [{k: i.get(k) for k in ("sha256", "width", "height", "bands", "crs")}
                       for i in m.get("inputs", [])]
    ident["dem"] = None if not m.get("dem") else {k: m["dem"].get(k)
                                                  for k in ("sha256", "scale", "grid")}
    ident["build_args"] = {k: v for k, v in (m.get("build_args") or {}).items()
                           if k not in RUN_ONLY_ARGS}
    shard = m.get("shard") or {}
    ident["shards"] = (shard.get("count"), shard.get("total_candidates"))
    return ident


def _first_difference(a: dict, b: dict) -> str:
    for k in a:
        if a[k] != b.get(k):
            return k
    return ""


def merge(inputs: Sequence[Path], out: Path, *, overwrite: bool = False) -> Path:
    """Join the shard packs of one build (`mapdb build --shard I/N`) into the pack a whole build
    writes: rows in candidate order, index rebuilt, manifest listing the shards."""
    paths = [Path(p) for p in inputs]
    out = Path(out)
    check_outputs({"-o": out}, paths, overwrite=overwrite, error=PackError,
                  exists_error=PackExistsError)
    if len(paths) < 2:
        raise InputError("mapdb merge needs two or more shard packs (`mapdb build --shard I/N`)")
    manifests, cands = [], []
    for p in paths:
        with P.Pack(p) as pk:
            m = pk.manifest
            if not m.get("shard"):
                raise InputError(f"{p} is not a shard (built without --shard); merge joins the "
                                 f"shards of one build")
            manifests.append(m)
            cands.append(np.asarray(pk.candidates(), np.int64))
    ident0 = _build_identity(manifests[0])
    for p, m in zip(paths[1:], manifests[1:]):
        key = _first_difference(ident0, _build_identity(m))
        if key:
            what = "shard count" if key == "shards" else key
            raise InputError(f"{p} and {paths[0]} are not shards of one build: their {what} "
                             f"differ; merge only the shards of one `mapdb build`")
    seen: dict[int, Path] = {}
    for p, m in zip(paths, manifests):
        i = int(m["shard"]["index"])
        if i in seen:
            raise InputError(f"{p} and {seen[i]} are both shard {i}/{m['shard']['count']}; give "
                             f"each shard once")
        seen[i] = p
    count = int(manifests[0]["shard"]["count"])
    missing = sorted(set(range(count)) - set(seen))
    if missing:
        raise InputError(f"shard(s) {', '.join(f'{i}/{count}' for i in missing)} missing; build "
                         f"them with `mapdb build ... --shard I/{count}` and merge all {count}")
    allc = np.concatenate(cands)
    src = np.concatenate([np.full(len(c), s, np.int64) for s, c in enumerate(cands)])
    row = np.concatenate([np.arange(len(c), dtype=np.int64) for c in cands])
    order = np.argsort(allc, kind="stable")
    dup = np.flatnonzero(np.diff(allc[order]) == 0)
    if len(dup):
        a, b = src[order[dup[0]]], src[order[dup[0] + 1]]
        raise InputError(f"{paths[a]} and {paths[b]} overlap (both hold candidate "
                         f"{allc[order[dup[0]]]}); merge shards of one build, each once")
    m0 = manifests[0]
    total = int(m0["shard"]["total_candidates"])
    manifest = {k: v for k, v in m0.items() if k not in ("shard", "checksums")}
    manifest["build_args"] = {k: v for k, v in m0["build_args"].items() if k != "shard"}
    manifest["counts"] = {"tiles": len(allc), "candidates": total,
                          "skipped_invalid": total - len(allc)}
    manifest["shards"] = sorted(
        ({"path": str(p), "shard": [m["shard"]["index"], m["shard"]["count"]],
          "candidates": m["shard"]["candidates"], "tiles": m["counts"]["tiles"],
          "created": m.get("created"), "mapdb_version": m.get("mapdb_version"),
          "checksums_sha256": hashlib.sha256(json.dumps(m.get("checksums"), sort_keys=True)
                                             .encode()).hexdigest()}
         for p, m in zip(paths, manifests)), key=lambda d: d["shard"][0])
    versions = {m.get("mapdb_version") for m in manifests}
    if len(versions) > 1:
        logger.warning("shards were built by different mapdb versions %s", sorted(versions))
    write_rows(paths, src[order], row[order], out, manifest, check_sources=True)
    logger.info("merged %d shards into %s: %d tiles", len(paths), out, len(allc))
    return out


# -- mission areas ----------------------------------------------------------------------------------
@dataclass(frozen=True)
class Area:
    """A mission area in lon/lat: polygons (rings, even-odd) or a corridor (polyline + width)."""

    rings: tuple = ()  # each an (k, 2) array of (lon, lat), closed or not
    line: Optional[np.ndarray] = None  # (k, 2) lon/lat polyline of a corridor
    half_width_m: float = 0.0
    label: str = ""


def bbox_area(w: float, s: float, e: float, n: float, densify: int = 32) -> Area:
    if not (s < n and w < e and -90 <= s and n <= 90):
        raise InputError(f"--bbox {w},{s},{e},{n} must be W,S,E,N in degrees with W < E and S < N")
    t = np.linspace(0, 1, densify, endpoint=False)
    ring = np.concatenate([np.c_[w + (e - w) * t, np.full_like(t, s)],
                           np.c_[np.full_like(t, e), s + (n - s) * t],
                           np.c_[e - (e - w) * t, np.full_like(t, n)],
                           np.c_[np.full_like(t, w), n - (n - s) * t]])
    return Area(rings=(ring,), label=f"bbox {w},{s},{e},{n}")


def geojson_area(path: Path) -> Area:
    """Polygons and MultiPolygons of a GeoJSON file (geometry, Feature or FeatureCollection)."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"--geojson {path}: not readable GeoJSON ({exc})") from None
    rings: list = []

    def walk(obj):
        if not isinstance(obj, dict):
            return
        t = obj.get("type")
        if t == "FeatureCollection":
            for f in obj.get("features") or []:
                walk(f)
        elif t == "Feature":
            walk(obj.get("geometry"))
        elif t == "GeometryCollection":
            for gm in obj.get("geometries") or []:
                walk(gm)
        elif t == "Polygon":
            rings.extend(np.asarray(r, np.float64)[:, :2] for r in obj["coordinates"])
        elif t == "MultiPolygon":
            for poly in obj["coordinates"]:
                rings.extend(np.asarray(r, np.float64)[:, :2] for r in poly)

    walk(doc)
    if not rings:
        raise InputError(f"--geojson {path}: holds no Polygon or MultiPolygon; give an area "
                         f"(for a track use --corridor TRACK.gpx --width-m W)")
    return Area(rings=tuple(rings), label=f"geojson {path.name}")


def gpx_track(path: Path) -> np.ndarray:
    """(k, 2) lon/lat of a GPX file's track points (else route points, else waypoints)."""
    path = Path(path)
    try:
        root = ET.parse(path).getroot()
    except (OSError, ET.ParseError) as exc:
        raise InputError(f"--corridor {path}: not a readable GPX file ({exc})") from None
    for tag in ("trkpt", "rtept", "wpt"):
        pts = [(float(e.get("lon")), float(e.get("lat"))) for e in root.iter()
               if e.tag.rsplit("}", 1)[-1] == tag and e.get("lat") and e.get("lon")]
        if pts:
            return np.asarray(pts, np.float64)
    raise InputError(f"--corridor {path}: holds no track, route or waypoints")


def corridor_area(path: Path, width_m: float) -> Area:
    if not (width_m > 0):
        raise InputError(f"--width-m must be positive, got {width_m}")
    return Area(line=gpx_track(path), half_width_m=width_m / 2.0,
                label=f"corridor {Path(path).name} {width_m:g} m")


# pure geometry on axis-aligned rectangles (tiles in the working CRS), numpy only
def _in_rings(px: np.ndarray, py: np.ndarray, rings: Sequence[np.ndarray]) -> np.ndarray:
    """Even-odd point-in-polygon over all rings (holes are rings too)."""
    inside = np.zeros(px.shape, bool)
    for r in rings:
        x0, y0 = r[:, 0], r[:, 1]
        x1, y1 = np.roll(x0, -1), np.roll(y0, -1)
        for a, b, c, d in zip(x0, y0, x1, y1):
            cross = (b > py) != (d > py)
            with np.errstate(divide="ignore", invalid="ignore"):
                xi = a + (py - b) * (c - a) / (d - b)
            inside ^= cross & (px < xi)
    return inside


def _segments(rings: Sequence[np.ndarray]) -> np.ndarray:
    return np.concatenate([np.c_[r, np.roll(r, -1, axis=0)] for r in rings])  # (M, 4)


def _seg_rect_dist(rects: np.ndarray, segs: np.ndarray) -> np.ndarray:
    """(K,) distance from each rectangle (l, b, r, t) to the nearest segment (x0, y0, x1, y1);
    0 where one meets the other."""
    best = np.full(len(rects), np.inf)
    l, b, r, t = (rects[:, i:i + 1] for i in range(4))
    cx, cy = (l + r) / 2, (b + t) / 2
    hx, hy = (r - l) / 2, (t - b) / 2
    for s0 in range(0, len(segs), 256):
        s = segs[s0:s0 + 256]
        x0, y0, x1, y1 = (s[None, :, i] for i in range(4))
        # The distance from a rectangle to a segment is min over the segment of the box distance
        # |p - c| - h (clipped at 0): convex in the segment parameter, minimised by ternary search.
        hi = np.ones(np.broadcast(x0, cx).shape)
        lo = np.zeros_like(hi)

        def dist(u):
            px, py = x0 + u * (x1 - x0), y0 + u * (y1 - y0)
            dx = np.maximum(np.abs(px - cx) - hx, 0)
            dy = np.maximum(np.abs(py - cy) - hy, 0)
            return np.hypot(dx, dy)

        for _ in range(40):
            m1, m2 = lo + (hi - lo) / 3, hi - (hi - lo) / 3
            left = dist(m1) <= dist(m2)
            hi = np.where(left, m2, hi)
            lo = np.where(left, lo, m1)
        d = np.minimum(np.minimum(dist(lo), dist(np.zeros_like(lo))), dist(np.ones_like(lo)))
        best = np.minimum(best, d.min(axis=1))
    return best


def tiles_meeting(bounds: np.ndarray, rings: Sequence[np.ndarray] = (),
                  line: Optional[np.ndarray] = None, half_width: float = 0.0) -> np.ndarray:
    """(N,) bool: tile rectangles `bounds` (l, b, r, t) that meet the polygons `rings`, or lie
    within `half_width` of the polyline `line` (all in one metric CRS)."""
    keep = np.zeros(len(bounds), bool)
    if line is not None:
        pts = np.asarray(line, np.float64)
        segs = np.c_[pts[:-1], pts[1:]] if len(pts) > 1 else np.c_[pts, pts]
        lo, hi = pts.min(axis=0) - half_width, pts.max(axis=0) + half_width
    else:
        segs = _segments(rings)
        allp = np.concatenate(rings)
        lo, hi = allp.min(axis=0), allp.max(axis=0)
    near = np.flatnonzero((bounds[:, 0] <= hi[0]) & (bounds[:, 2] >= lo[0])
                          & (bounds[:, 1] <= hi[1]) & (bounds[:, 3] >= lo[1]))
    for c0 in range(0, len(near), 512):
        ids = near[c0:c0 + 512]
        rb = bounds[ids]
        d = _seg_rect_dist(rb, segs)
        if line is not None:
            keep[ids] = d <= half_width
            continue
        hit = d <= 1e-6  # the boundary crosses the tile (metres: the search's precision)
        cx, cy = (rb[:, 0] + rb[:, 2]) / 2, (rb[:, 1] + rb[:, 3]) / 2
        hit |= _in_rings(cx, cy, rings)  # the tile lies inside the area
        keep[ids] = hit  # (an area inside one tile crosses none of its edges: d == 0 there too)
    return keep


def _area_in_crs(area: Area, crs) -> Area:
    from mapdb import geo

    def proj(a):
        x, y = geo.from_lonlat(a[:, 0], a[:, 1], crs)
        return np.c_[x, y]

    if area.line is not None:
        return Area(line=proj(area.line), half_width_m=area.half_width_m, label=area.label)
    return Area(rings=tuple(proj(r) for r in area.rings), label=area.label)


def subset(pack: Path, out: Path, area: Area, *, levels: Optional[Sequence[float]] = None,
           overwrite: bool = False) -> Path:
    """Cut `pack` to the tiles that meet `area` (and, given `levels`, lie on those GSD levels):
    index rebuilt, manifest with the subset's provenance and checksums."""
    pack, out = Path(pack), Path(out)
    check_outputs({"-o": out}, [pack], overwrite=overwrite, error=PackError,
                  exists_error=PackExistsError)
    with P.Pack(pack) as p:
        m = p.manifest
        level_col = np.asarray(p.levels_col())
        keep_levels = list(range(len(p.levels)))
        if levels:
            keep_levels = []
            for g in levels:
                hit = [i for i, lv in enumerate(p.levels) if math.isclose(lv, g, rel_tol=1e-6)]
                if not hit:
                    raise InputError(f"--levels {g:g}: {pack} has levels "
                                     f"{', '.join(f'{v:g}' for v in p.levels)} m/px")
                keep_levels += hit
            keep_levels = sorted(set(keep_levels))
        local = _area_in_crs(area, p.crs)
        sel = tiles_meeting(np.asarray(p.bounds()), local.rings, local.line, local.half_width_m)
        sel &= np.isin(level_col, keep_levels)
        valid = np.asarray(p.valid(), np.float64)
        n0 = p.n
        ll = np.asarray(p.lonlat()).reshape(-1, 2)
        cover = (ll[:, 0].min(), ll[:, 1].min(), ll[:, 0].max(), ll[:, 1].max()) if n0 else None
    rows = np.flatnonzero(sel)
    if len(rows) == 0:
        raise GeorefError(f"{area.label}: no tile of {pack} meets the area (the pack covers "
                          f"lon/lat {_bounds_text(cover)}); check the area and the pack")
    remap = np.full(len(m["levels"]), -1, np.int16)  # old level index -> new
    for new, old in enumerate(keep_levels):
        remap[old] = new
    finest = keep_levels[0]
    at_finest = level_col == finest
    area_km2 = float(m.get("area_km2") or 0.0) * (valid[sel & at_finest].sum()
                                                   / max(valid[at_finest].sum(), 1e-12))
    manifest = {k: v for k, v in m.items() if k != "checksums"}
    manifest["levels"] = [m["levels"][i] for i in keep_levels]
    manifest["area_km2"] = area_km2
    manifest["counts"] = {"tiles": len(rows), "candidates": len(rows), "skipped_invalid": 0}
    manifest["subset"] = {"source": str(pack), "source_tiles": n0, "area": area.label,
                          "levels": manifest["levels"],
                          "source_checksums_sha256": hashlib.sha256(json.dumps(
                              m.get("checksums"), sort_keys=True).encode()).hexdigest(),
                          "source_created": m.get("created")}
    rewrite = {}
    if keep_levels != list(range(len(m["levels"]))):
        rewrite[P.COLUMNS["level"][0]] = lambda block: remap[block.astype(np.int64)]
    write_rows([pack], np.zeros(len(rows), np.int64), rows, out, manifest, rewrite=rewrite)
    logger.info("subset %s -> %s: %d of %d tiles (%s)", pack, out, len(rows), n0, area.label)
    return out


def _bounds_text(box) -> str:
    from mapdb import geo

    return geo.format_bounds(box) if box is not None else "nothing"
