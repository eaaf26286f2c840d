"""`mapdb build`: GeoTIFF mosaics -> a self-contained pack.

The pipeline is a short composition of the stages: tiling plans and reads tiles (rasterio), the
backbone extracts global and dense features (torch), the pack stores everything (h5py), and the
index is built over the global descriptors (faiss). Reading the next tiles runs in a background
thread so the backbone is rarely idle.
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import logging
import os
import queue
import threading
import time
from datetime import datetime, timezone
from pathlib import Path
from pprint import pformat
from typing import Iterator, Optional, Sequence

import numpy as np

from mapdb import __version__
from mapdb.errors import InputError, PackError, PackExistsError
from mapdb.outputs import check_outputs, reserve, write_error
from mapdb.types import Tile

logger = logging.getLogger(__name__)

JPEG_QUALITY = 90  # tile imagery; fine matching at 0.5 m/px is insensitive above ~85
# Storage encodings (benchmarks/size.md measures each: MB/km² and SR side by side). int8 dense
# features (per-cell scale, cosine to float16 > 0.9998) localize every benchmark frame exactly as
# float16 did at 0.57 of the pack size; the tile imagery stays as it was.
DENSE_DTYPE = "int8"
IMAGE_FORMAT = "jpeg"
CHROMA = "4:4:4"
CHROMAS = ("4:4:4", "4:2:0")
# `--compact`: the smallest combination measured that kept SR on both benchmarks (4.7 MB/km² at
# 0.5 m/px; benchmarks/size.md). WebP at quality 50-70 is smaller still (3.4-3.8 MB/km²) and as
# good at 0.5 m/px, but lost 5-11 points of SR on the 5 m/px NAIP benchmark.
COMPACT = {"dense_dtype": "int4", "image_format": "jpeg", "jpeg_quality": 75, "chroma": "4:2:0"}
RESERVE_MARGIN = 1 << 20  # bytes beyond a batch's own that must be writable before it is written


def partial_path(pack: Path) -> Path:
    return pack.with_name(pack.name + ".partial")


def encode_jpeg(array: np.ndarray, quality: int = JPEG_QUALITY, image_format: str = IMAGE_FORMAT,
                chroma: str = CHROMA) -> bytes:
    """One tile's image file: JPEG (chroma 4:4:4 or 4:2:0) or lossy WebP (always 4:2:0)."""
    from PIL import Image

    buf = io.BytesIO()
    # Fixed encoder settings keep the bytes identical between an interrupted and a full build.
    if image_format == "webp":
        Image.fromarray(array).save(buf, format="WEBP", quality=quality, method=4)
    else:
        Image.fromarray(array).save(buf, format="JPEG", quality=quality, optimize=False,
                                    subsampling=0 if chroma == "4:4:4" else 2)
    return buf.getvalue()


def resolve_encoding(compact: bool, dense_dtype: Optional[str], image_format: Optional[str],
                     jpeg_quality: Optional[int], chroma: Optional[str]) -> dict:
    """The storage encoding of a build: the defaults, or `COMPACT`'s with `compact`, each
    overridden by a value given; refused with one line when out of range."""
    from mapdb.pack import DENSE_DTYPES, IMAGE_FORMATS

    base = dict(COMPACT) if compact else {"dense_dtype": DENSE_DTYPE, "image_format": IMAGE_FORMAT,
                                          "jpeg_quality": JPEG_QUALITY, "chroma": CHROMA}
    given = {"dense_dtype": dense_dtype, "image_format": image_format,
             "jpeg_quality": jpeg_quality, "chroma": chroma}
    enc = {**base, **{k: v for k, v in given.items() if v is not None}}
    if enc["dense_dtype"] not in DENSE_DTYPES:
        raise InputError(f"--dense must be one of {', '.join(DENSE_DTYPES)}, "
                         f"got {enc['dense_dtype']!r}")
    if enc["image_format"] not in IMAGE_FORMATS:
        raise InputError(f"--image-format must be one of {', '.join(IMAGE_FORMATS)}, "
                         f"got {enc['image_format']!r}")
    if enc["chroma"] not in CHROMAS:
        raise InputError(f"--chroma must be one of {', '.join(CHROMAS)}, got {enc['chroma']!r}")
    q = enc["jpeg_quality"]
    if isinstance(q, bool) or not isinstance(q, (int, np.integer)) or not 1 <= q <= 100:
        raise InputError(f"--image-quality must be an integer 1..100, got {q!r}")
    if enc["image_format"] == "webp":
        enc["chroma"] = "4:2:0"  # lossy WebP has no other
    enc["jpeg_quality"] = int(q)
    return enc


def keep_tile(tile: Tile, min_valid: float, source_valid_px: Optional[float]) -> bool:
    """A tile is kept when at least `min_valid` of it is valid, or, for a mosaic smaller than a
    tile, when it holds at least `min_valid` of the whole source's valid area."""
    valid = tile.valid_fraction
    if valid >= min_valid:
        return True
    if source_valid_px and valid > 0:
        return valid * tile.spec.size ** 2 >= min_valid * source_valid_px
    return False


def _prefetch(it: Iterator, depth: int = 16) -> Iterator:
    """Run `it` in a background thread (rasterio releases the GIL while it reads and warps)."""
    q: queue.Queue = queue.Queue(maxsize=depth)
    done = object()
    stop = threading.Event()

    def worker():
        try:
            for item in it:
                q.put(item)
                if stop.is_set():
                    return
            q.put(done)
        except BaseException as exc:  # re-raised in the consumer
            q.put(exc)

    t = threading.Thread(target=worker, daemon=True)
    t.start()
    try:
        while True:
            item = q.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        # The caller closes the rasters next and GDAL crashes when a dataset is closed under a read
        # in another thread: wait for the worker (draining unblocks a put on a full queue).
        while t.is_alive():
            try:
                q.get_nowait()
            except queue.Empty:
                t.join(timeout=0.05)


def fingerprint(conf: dict) -> str:
    return hashlib.sha256(json.dumps(conf, sort_keys=True, default=str).encode()).hexdigest()


def build(inputs: Sequence[Path], pack: Path, *, executor: str = "inline",
          workers: Optional[int] = None, scheduler: Optional[str] = None,
          scheduler_timeout: float = 10.0, **kwargs) -> Path:
    """Build `pack` from `inputs` (keyword arguments: `build_pack`'s).

    `executor`: "inline" (this process, a reader thread), "local" (a Dask LocalCluster of
    `workers` processes) or "dask" (the Dask scheduler at `scheduler`, reached within
    `scheduler_timeout` s); see mapdb.distributed. The cluster is had before any other work and
    closed on any exit.
    """
    if executor == "inline" and workers is None and scheduler is None:
        return build_pack(inputs, pack, **kwargs)
    from mapdb import distributed

    with distributed.session(executor, workers, scheduler, scheduler_timeout) as sess:
        return build_pack(inputs, pack, session=sess, **kwargs)


def _check_args(tile_px: int, overlap: float, batch_size: int) -> None:
    """Refuse bad sizes before any file is opened."""
    from mapdb import tiling

    if tile_px < 64 or tile_px % 32:
        raise InputError(f"--tile-px must be a multiple of 32 and >= 64, got {tile_px}")
    tiling.stride_px(tile_px, overlap)  # the one overlap check
    if batch_size < 1:
        raise InputError(f"--batch-size must be at least 1, got {batch_size}")


def _open_dem(dem: Optional[Path], dem_scale: float, mosaics, wcrs):
    """The terrain model of a build (None without `dem`), refused unless it covers the inputs."""
    if dem is None:
        return None
    from mapdb import terrain

    terrain_dem = terrain.open_dem(Path(dem), dem_scale)
    terrain.check_covers(terrain_dem, wcrs, *_footprint_points(mosaics, wcrs))
    return terrain_dem


def _str(path: Optional[Path]) -> Optional[str]:
    return None if path is None else str(path)


def build_pack(inputs: Sequence[Path], pack: Path, *, crs: Optional[str] = None,
          gsd: Optional[list[float]] = None, tile_px: int = 512, overlap: float = 0.5,
          min_valid: float = 0.5, bands: Optional[list[int]] = None, preset: str = "xfeat",
          weights: Optional[Path] = None, index: str = "auto", batch_size: int = 8,
          threads: Optional[int] = None, device: str = "cpu", overwrite: bool = False,
          bounds_lonlat: Optional[tuple] = None, jpeg_quality: Optional[int] = None,
          progress: bool = True, pretrained: bool = True, dem: Optional[Path] = None,
          dem_scale: float = 1.0, force: bool = False, compact: bool = False,
          dense_dtype: Optional[str] = None, image_format: Optional[str] = None,
          chroma: Optional[str] = None, shard: Optional[tuple[int, int]] = None,
          session=None, chunk_tiles: Optional[int] = None) -> Path:
    """Build `pack` from `inputs`; resumes `pack.partial` when a previous run was interrupted.

    `dem`: a terrain model (any CRS and resolution; values x `dem_scale` = metres) whose heights
    each tile stores on a small grid, so the query solves camera poses over relief.
    The plan (tiles, pack size, memory, time: `mapdb.plan`) is logged before any tile is made,
    and a plan that would not fit the disk or the memory is refused (PlanError) unless `force`.
    Storage (`resolve_encoding`): `dense_dtype` float16 / int8 / int4 (per-cell scale),
    `image_format` jpeg / webp at `jpeg_quality` with `chroma`; `compact` starts from `COMPACT`.
    `shard` (i, n): build only shard i of n of the candidate grid (`shard_range`); `mapdb merge`
    joins the n shard packs into the pack of a whole build.
    `session`: a `distributed.Session` whose Dask workers read and extract the tiles (None:
    this process); `chunk_tiles` candidates per Dask task. Returns the path of the finished pack.
    """
    from mapdb import extract, tiling

    pack = Path(pack)
    inputs = [Path(p) for p in inputs]
    # the partial file of an interrupted build is resumed, so it may exist
    check_outputs({"-o": pack, "-o (partial)": partial_path(pack)},
                  inputs + [Path(p) for p in (dem, weights) if p is not None],
                  overwrite=overwrite, keep=["-o (partial)"], error=PackError,
                  exists_error=PackExistsError)
    _check_args(tile_px, overlap, batch_size)
    enc = resolve_encoding(compact, dense_dtype, image_format, jpeg_quality, chroma)
    jpeg_quality = enc["jpeg_quality"]

    mosaics = [tiling.open_mosaic(p, bands) for p in inputs]
    wcrs = tiling.working_crs(mosaics, crs)
    gsds = sorted(gsd) if gsd else [tiling.native_gsd(mosaics, wcrs)]
    counts = tiling.count_tiles(mosaics, wcrs, gsds, tile_px, overlap, bounds_lonlat)
    model, minfo = extract.load_backbone(preset, weights, device=device, pretrained=pretrained)
    if shard is not None:  # a shard writes about 1/n of the candidates (contiguous blocks)
        counts = [-(-c // int(shard[1])) for c in counts]
    _plan(counts, gsds, tile_px, batch_size, minfo, pack, force)  # before any list of tiles
    specs = tiling.plan_tiles(mosaics, wcrs, gsds, tile_px, overlap, bounds_lonlat)
    terrain_dem = _open_dem(dem, dem_scale, mosaics, wcrs)
    extract.set_threads(threads)

    build_args = {"crs": crs, "gsd": gsds, "tile_px": tile_px, "overlap": overlap,
                  "min_valid": min_valid, "bands": bands, "preset": preset, "index": index,
                  "batch_size": batch_size, "bounds_lonlat": bounds_lonlat,
                  "jpeg_quality": jpeg_quality, "compact": compact,
                  "dense_dtype": enc["dense_dtype"], "image_format": enc["image_format"],
                  "chroma": enc["chroma"],
                  "dem": _str(dem), "dem_scale": dem_scale}
    lo, hi = 0, len(specs)
    if shard is not None:  # in build_args and the manifest, hence in the fingerprint
        lo, hi = shard_range(len(specs), *shard)
        build_args["shard"] = [int(shard[0]), int(shard[1])]
    manifest = _manifest(mosaics, wcrs, build_args, minfo, enc, terrain_dem)
    if shard is not None:
        manifest["shard"] = {"index": int(shard[0]), "count": int(shard[1]),
                             "candidates": [lo, hi], "total_candidates": len(specs)}
    fp = fingerprint(manifest)  # inputs' sha256 are in the manifest
    logger.debug("build %s\n%s", pack, pformat(build_args))
    logger.info("%d tile candidates over %d level(s) %s m/px in %s", len(specs), len(gsds), gsds,
                manifest["crs"])

    part = partial_path(pack)
    writer = _open_writer(part, manifest, tile_px, minfo, fp, terrain_dem, enc)
    start = max(writer.last_candidate + 1, lo)
    if writer.committed:
        logger.warning("resuming %s: %d tiles already built", part, writer.committed)

    source_valid_px = _source_valid_px(specs, mosaics)
    todo = specs[start:hi]
    bar = _progress(total=hi - lo, initial=start - lo, enabled=progress)
    with _writing(writer, part, bar):
        if session is not None:
            from mapdb import distributed

            job = distributed.Job(
                mosaics=tuple(mosaics), crs_wkt=wcrs.to_wkt(), gsds=tuple(gsds), tile_px=tile_px,
                min_valid=min_valid, source_valid_px=source_valid_px, preset=preset,
                weights=_str(weights), device=device, pretrained=pretrained, threads=threads,
                jpeg_quality=jpeg_quality, encoding=enc, dem=_str(dem), dem_scale=dem_scale,
                batch_size=batch_size, models=manifest["models"], mapdb_version=__version__)
            _build_distributed(writer, session, job, todo, chunk_tiles, bar)
        elif todo:
            _build_inline(writer, model, todo, tiling.TileReader(mosaics, wcrs, gsds, tile_px),
                          min_valid, source_valid_px, batch_size, wcrs, device, enc, terrain_dem,
                          bar)
    _finalize(writer, part, pack, manifest, index, lo, hi, min_valid)
    return pack


def _open_writer(part: Path, manifest: dict, tile_px: int, minfo: dict, fp: str, terrain_dem,
                 enc: dict):
    """The partial pack's writer: a new file, or the interrupted build's to resume."""
    from mapdb.pack import PackWriter

    try:
        return PackWriter.open(part, manifest, tile_px=tile_px, global_dim=minfo["global_dim"],
                               dense_shape=(tile_px // minfo["dense_stride"],) * 2
                               + (minfo["dense_dim"],), fingerprint=fp,
                               height_grid=_grid(terrain_dem), dense_dtype=enc["dense_dtype"])
    except OSError as exc:
        raise write_error(exc, part) from None


@contextlib.contextmanager
def _writing(writer, part: Path, bar):
    """Tiles being written: on any failure the writer closes (its committed batches stay for a
    resume), a full disk becomes one line naming the file; the progress bar always closes."""
    try:
        yield
    except OSError as exc:
        writer.close()
        raise write_error(exc, part) from None
    except BaseException:
        writer.close()
        raise
    finally:
        bar.close()


def _manifest(mosaics, wcrs, build_args: dict, minfo: dict, enc: dict, terrain_dem) -> dict:
    """The pack's manifest (before the counts and the index that finishing adds); the inputs'
    sha256 are in it, so its fingerprint tells a resumable partial file from another build's."""
    from mapdb import geo
    from mapdb.weights import file_sha256

    a = build_args
    return {
        "mapdb_version": __version__,
        "crs_wkt": wcrs.to_wkt(),
        "crs": geo.crs_name(wcrs),
        "levels": a["gsd"],
        "tile_px": a["tile_px"],
        "overlap": a["overlap"],
        "min_valid": a["min_valid"],
        "preset": a["preset"],
        "models": {"backbone": {k: minfo[k] for k in
                                ("backbone", "weights_name", "weights_sha256", "global_dim",
                                 "dense_dim", "dense_stride")}},
        "build_args": build_args,
        "inputs": [{"path": str(m.path), "sha256": file_sha256(m.path),
                    "crs": geo.crs_name(m.crs), "bounds_lonlat": list(m.bounds_lonlat),
                    "width": m.width, "height": m.height, "bands": list(m.bands)}
                   for m in mosaics],
        "jpeg_quality": enc["jpeg_quality"],
        "encoding": {"dense": enc["dense_dtype"], "image": enc["image_format"],
                     "quality": enc["jpeg_quality"], "chroma": enc["chroma"]},
        "area_km2": float(sum(m.valid_area_m2 for m in mosaics) / 1e6),
        "dem": None if terrain_dem is None else _dem_record(terrain_dem),
    }


def _source_valid_px(specs, mosaics) -> dict:
    """{(source, level): the source's valid pixels at that level} (for `keep_tile`)."""
    out = {}
    for spec in specs:
        key = (spec.source, spec.level)
        if key not in out:
            out[key] = mosaics[spec.source].valid_area_m2 / spec.gsd ** 2
    return out


def _build_distributed(writer, session, job, todo: list, chunk_tiles: Optional[int], bar) -> None:
    """The `todo` candidates read and extracted by the session's Dask workers; this process
    appends their rows as they come."""
    from mapdb import distributed

    kept, t0 = 0, time.perf_counter()
    for rows in distributed.run(session, job, todo, chunk_tiles=chunk_tiles, on_done=bar.update):
        append_rows(writer, rows)
        kept += len(rows["jpeg"])
        bar.set_postfix_str(f"{kept / (time.perf_counter() - t0):.1f} tiles/s")


def _build_inline(writer, model, todo: list, reader, min_valid: float, source_valid_px: dict,
                  batch_size: int, crs, device: str, enc: dict, dem, bar) -> None:
    """Read, extract and append the `todo` candidates in this process (a reader thread ahead of
    the backbone), `batch_size` kept tiles at a time."""
    kept, t0 = 0, time.perf_counter()
    with reader:
        def tiles():
            for spec in todo:
                yield spec, reader.read(spec)

        batch: list[tuple[int, Tile]] = []
        # closing(): the prefetch thread stops before the reader closes, on any exit
        with contextlib.closing(_prefetch(tiles())) as items:
            for spec, tile in items:
                bar.update(1)
                if keep_tile(tile, min_valid, source_valid_px[(spec.source, spec.level)]):
                    batch.append((spec.index, tile))
                if len(batch) == batch_size:
                    _write_batch(writer, model, batch, crs, device, enc, dem)
                    kept += len(batch)
                    batch = []
                    bar.set_postfix_str(f"{kept / (time.perf_counter() - t0):.1f} tiles/s")
        if batch:
            _write_batch(writer, model, batch, crs, device, enc, dem)


def _finalize(writer, part: Path, pack: Path, manifest: dict, index: str, lo: int, hi: int,
              min_valid: float) -> None:
    """Index the committed tiles, finish the manifest and move the partial file into place."""
    from mapdb import index as faiss_index

    n = writer.committed
    if n == 0:
        writer.close()
        part.unlink(missing_ok=True)
        raise PackError(f"{pack}: no tile has at least {min_valid:.0%} valid pixels; lower --min-valid "
                        f"or check the inputs' nodata/alpha")
    desc = writer.read_global()
    idx = faiss_index.build_index(desc, index)
    update = {"created": datetime.now(timezone.utc).isoformat(timespec="seconds"),
              "counts": {"tiles": n, "candidates": hi - lo, "skipped_invalid": hi - lo - n},
              "index": {"kind": faiss_index.index_kind(idx), "ntotal": int(idx.ntotal)}}
    index_bytes = faiss_index.serialize(idx)
    try:
        reserve(part, int(index_bytes.nbytes) + 2 * len(json.dumps(manifest, default=str))
                + RESERVE_MARGIN)
        writer.finalize(update, index_bytes, faiss_index.index_kind(idx))
    except OSError as exc:
        writer.close()
        raise write_error(exc, part) from None
    os.replace(part, pack)
    logger.info("wrote %s: %d tiles (%d skipped below %.0f%% valid)", pack, n, hi - lo - n,
                100 * min_valid)


def _plan(counts, gsds, tile_px: int, batch_size: int, minfo: dict, pack: Path, force: bool):
    """Log the build's plan; refuse one the machine cannot take unless `force`."""
    from mapdb.plan import make_plan

    part = partial_path(pack)
    plan = make_plan(counts, gsds, tile_px, batch_size, global_dim=minfo["global_dim"],
                     dense_dim=minfo["dense_dim"], dense_stride=minfo["dense_stride"],
                     out_dir=pack.parent if str(pack.parent) else Path("."),
                     already_bytes=part.stat().st_size if part.is_file() else 0)
    logger.info("%s", plan.format())
    if force and plan.problems():
        logger.warning("--force: building although %s", "; ".join(plan.problems()))
    plan.check(force)
    return plan


def _footprint_points(mosaics, crs, n: int = 24) -> tuple[np.ndarray, np.ndarray]:
    """An n x n grid of points inside each input's pixel footprint, in the working CRS."""
    from mapdb import geo

    xs, ys = [], []
    for m in mosaics:
        c, r = np.meshgrid((np.arange(n) + 0.5) * m.width / n, (np.arange(n) + 0.5) * m.height / n)
        sx, sy = m.transform @ (c.ravel(), r.ravel())
        wx, wy = geo.transform_xy(sx, sy, m.crs, crs)
        xs.append(wx)
        ys.append(wy)
    return np.concatenate(xs), np.concatenate(ys)


def _grid(dem) -> int:
    from mapdb import terrain

    return terrain.GRID if dem is not None else 0


def _dem_record(dem) -> dict:
    from mapdb import terrain
    from mapdb.weights import file_sha256

    return {"path": str(dem.path), "sha256": file_sha256(dem.path), "scale": dem.scale,
            "grid": terrain.GRID}


def shard_range(n_candidates: int, i: int, n: int) -> tuple[int, int]:
    """Candidates [lo, hi) of shard i of n: contiguous blocks of the canonical order (level,
    source, grid row, grid col), equal in count to within one. Blocks, not every n-th tile, so a
    shard reads about 1/n of the source (whole rows of tiles share the source's blocks)."""
    if not (isinstance(i, int) and isinstance(n, int) and n >= 1 and 0 <= i < n):
        raise InputError(f"--shard must be I/N with 0 <= I < N, got {i}/{n}")
    return (n_candidates * i) // n, (n_candidates * (i + 1)) // n


def _write_batch(writer, model, batch: list[tuple[int, Tile]], crs, device: str, enc: dict,
                 dem=None) -> None:
    append_rows(writer, tile_rows(model, batch, crs, device, enc, dem))


def append_rows(writer, rows: dict) -> None:
    """Append a batch of rows, after reserving the disk it may take."""
    # A full disk must stop the build between batches: a failed HDF5 write leaves a file that
    # neither closes nor reopens. Compressed rows take at most their raw size; the margin covers
    # the partly filled chunks rewritten and the metadata.
    raw = sum(np.asarray(v).nbytes for k, v in rows.items() if k != "jpeg")
    reserve(writer.path, int(1.25 * (raw + sum(map(len, rows["jpeg"])))) + RESERVE_MARGIN)
    writer.append(rows)


def tile_rows(model, batch: list[tuple[int, Tile]], crs, device: str, enc: dict,
              dem=None) -> dict:
    """The pack rows (a `PackWriter.append` batch) of (candidate ordinal, tile) pairs, stored
    as `enc` says (`resolve_encoding`)."""
    from mapdb import extract, geo

    tiles = [t for _, t in batch]
    feats = extract.extract_batch(model, np.stack([t.array for t in tiles]), device=device)
    t = [tl.transform for tl in tiles]
    return {
        "transform": np.array([[a.a, a.b, a.c, a.d, a.e, a.f] for a in t], np.float64),
        "bounds": np.array([tl.spec.bounds for tl in tiles], np.float64),
        "lonlat": np.stack([geo.tile_lonlat_polygon(tl.spec, crs) for tl in tiles]).astype(np.float64),
        "level": np.array([tl.spec.level for tl in tiles], np.int16),
        "source": np.array([tl.spec.source for tl in tiles], np.int16),
        "grid": np.array([[tl.spec.grid_row, tl.spec.grid_col] for tl in tiles], np.int32),
        "valid": np.array([tl.valid_fraction for tl in tiles], np.float32),
        "candidate": np.array([i for i, _ in batch], np.int64),
        "global": feats["global"].astype(np.float32),
        # quantized packs code the float32 features themselves (PackWriter), not a float16 copy
        "dense": feats["dense"].astype(np.float16 if enc["dense_dtype"] == "float16"
                                       else np.float32),
        "jpeg": [encode_jpeg(tl.array, enc["jpeg_quality"], enc["image_format"], enc["chroma"])
                 for tl in tiles],
        "mask": np.stack([tl.mask for tl in tiles]),
        **({} if dem is None else {"height": _heights(dem, crs, tiles)}),
    }


def _heights(dem, crs, tiles: list[Tile]) -> np.ndarray:
    from mapdb import terrain

    return terrain.tile_heights(dem, crs, [t.spec for t in tiles])


class _NoBar:
    def update(self, n):
        pass

    def set_postfix_str(self, s):
        pass

    def close(self):
        pass


def _progress(total: int, initial: int, enabled: bool):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="tile", desc="build", leave=False,
                disable=not logging.getLogger("mapdb").isEnabledFor(logging.INFO))
