"""Generate a large, valid pack quickly from small real builds (for open / memory / query-time
measurements at scale, `tools/bench_index.py packs`).

    python tools/make_big_pack.py SOURCE.h5 -o big.h5 --tiles 100000 --donor naip_a.h5 --donor ...

Rows 0..n-1 are SOURCE's tiles, copied verbatim: frames rendered over SOURCE's imagery find them as
in SOURCE itself. Every further row is a *distractor*: the imagery, mask and dense features of a
donor pack's tile (another place: use donors that do not overlap SOURCE, or the frames would match
them too), its global descriptor jittered by isotropic noise (mean cosine `JITTER_COS` to the donor
row, the cross-date gap of the same tile measured on LEVIR Austin and NAIP: median 0.997), laid on
a lattice of the source's tile spacing east of the source area, on level 0. Nothing runs the
backbone; the pack is written through `mapdb.pack.PackWriter`, its index built by
`mapdb.index.build_index`, so `mapdb verify` checks it like any other pack. An interrupted run
resumes (same arguments, same bytes).
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

logger = logging.getLogger("make_big_pack")

JITTER_COS = 0.997  # mean cosine of a distractor's descriptor to its donor tile's
BATCH = 256  # rows per PackWriter batch
EAST_GAP_M = 10_000.0  # the distractor lattice starts this far east of the source area
DROP_MANIFEST = ("checksums", "counts", "index", "created")  # finalize writes these again


def load_rows(pack) -> dict:
    """Every per-tile column of a pack, whole (a small pack: this is what gets copied)."""
    ids = np.arange(pack.n)
    return {
        "transform": pack.transforms(), "bounds": pack.bounds(), "lonlat": pack.lonlat(),
        "level": pack.levels_col(), "source": pack.sources(), "grid": pack.grid(),
        "valid": pack.valid(), "candidate": pack.candidates(), "global": pack.global_desc(),
        "dense": pack.dense(ids).astype(np.float16),
        "jpeg": [pack.jpeg(i) for i in ids], "mask": np.stack([pack.mask(i) for i in ids]),
    }


def jitter(desc: np.ndarray, cos: float, seed: int) -> np.ndarray:
    """Unit rows near `desc`: Gaussian noise of per-dim sigma s with 1 / sqrt(1 + d s^2) = cos."""
    n, d = desc.shape
    sigma = math.sqrt((1.0 / cos ** 2 - 1.0) / d)
    rng = np.random.default_rng(seed)
    out = desc + rng.standard_normal((n, d)).astype(np.float32) * np.float32(sigma)
    return (out / np.linalg.norm(out, axis=1, keepdims=True)).astype(np.float32)


def lattice(k: np.ndarray, cols: int, origin: tuple[float, float], gsd: float, tile_px: int,
            stride_m: float) -> dict:
    """Transforms, bounds and grid cells of lattice positions `k` (row-major, `cols` wide) whose
    upper-left tile corner is at `origin` (x, y) of the working CRS."""
    r, c = np.divmod(k, cols)
    x0, y0 = origin[0] + c * stride_m, origin[1] - r * stride_m
    side = tile_px * gsd
    n = len(k)
    transform = np.stack([np.full(n, gsd), np.zeros(n), x0, np.zeros(n), np.full(n, -gsd), y0], 1)
    bounds = np.stack([x0, y0 - side, x0 + side, y0], 1)
    return {"transform": transform, "bounds": bounds,
            "grid": np.stack([r, c], 1).astype(np.int32)}


def lonlat_polygons(transform: np.ndarray, tile_px: int, crs) -> np.ndarray:
    """(n, 5, 2) lon/lat of each tile's corners UL, UR, LR, LL, UL (as geo.tile_lonlat_polygon)."""
    from mapdb import geo

    px = np.array([(0, 0), (tile_px, 0), (tile_px, tile_px), (0, tile_px), (0, 0)], np.float64)
    a, b, c, d, e, f = (transform[:, i:i + 1] for i in range(6))
    xs = a * px[:, 0] + b * px[:, 1] + c
    ys = d * px[:, 0] + e * px[:, 1] + f
    lons, lats = geo.to_lonlat(xs.ravel(), ys.ravel(), crs)
    return np.stack([lons, lats], -1).reshape(len(transform), 5, 2)


def _pool(donors: list[Path], input_offset: int) -> tuple[dict, list[dict]]:
    """The donor tiles of all `donors`, their `source` renumbered after the first
    `input_offset` inputs; and the donors' input records."""
    from mapdb.pack import Pack

    parts, inputs = [], []
    for path in donors:
        with Pack(path) as p:
            rows = load_rows(p)
            rows["source"] = rows["source"] + input_offset + len(inputs)
            inputs += p.manifest["inputs"]
            parts.append(rows)
    pool = {k: (sum((r[k] for r in parts), []) if k == "jpeg" else
                np.concatenate([r[k] for r in parts])) for k in parts[0]}
    return pool, inputs


def _placement(real: dict, n_d: int, level_gsd: float, tile_px: int, overlap: float) -> dict:
    """Lattice cells of the distractors in the source's level-0 tile grid, east of its tiles."""
    stride = tile_px * level_gsd * (1.0 - overlap)
    t0, (r0, c0) = real["transform"][0], real["grid"][0]
    ox, oy = t0[2] - c0 * stride, t0[5] + r0 * stride  # where grid cell (0, 0) starts
    col0 = math.ceil((real["bounds"][:, 2].max() + EAST_GAP_M - ox) / stride)
    row0 = math.floor((oy - real["bounds"][:, 3].max()) / stride)
    cols = math.ceil(math.sqrt(n_d))
    cells = lattice(np.arange(n_d), cols, (ox + col0 * stride, oy - row0 * stride), level_gsd,
                    tile_px, stride)
    cells["grid"] += np.array([row0, col0], np.int32)
    return cells


def _batch(rows: np.ndarray, n_real: int, real: dict, pool: dict, cells: dict,
           desc: np.ndarray, tile_px: int, crs) -> dict:
    """Pack rows `rows`: copies of the source below `n_real`, distractors from there on."""
    r, k = rows[rows < n_real], rows[rows >= n_real] - n_real
    if not len(k):  # only source rows: a copy of the source
        out = {key: [real[key][i] for i in r] if key == "jpeg" else real[key][r] for key in real}
        out["global"] = desc[rows]
        return out
    donor = k % len(pool["global"])
    last = int(real["candidate"][-1])
    dist = {
        "transform": cells["transform"][k], "bounds": cells["bounds"][k],
        "lonlat": lonlat_polygons(cells["transform"][k], tile_px, crs),
        "level": np.zeros(len(k), np.int16), "source": pool["source"][donor],
        "grid": cells["grid"][k], "valid": pool["valid"][donor],
        "candidate": last + 1 + k, "dense": pool["dense"][donor],
        "jpeg": [pool["jpeg"][i] for i in donor], "mask": pool["mask"][donor],
    }
    out = {key: ([real[key][i] for i in r] + val if key == "jpeg" else
                 np.concatenate([real[key][r], val])) for key, val in dist.items()}
    out["global"] = desc[rows]
    return out


def make(source: Path, out: Path, tiles: int, donors: list[Path], seed: int = 0,
         kind: str = "auto", overwrite: bool = False) -> Path:
    """Write `out`: SOURCE's tiles, then distractors up to `tiles` rows (see the module doc)."""
    from mapdb import index as faiss_index
    from mapdb.build import fingerprint, partial_path
    from mapdb.errors import InputError, PackError
    from mapdb.outputs import check_outputs
    from mapdb.pack import Pack, PackWriter

    check_outputs({"-o": out}, [source, *donors], overwrite=overwrite, error=PackError)
    with Pack(source) as src:
        real, m, crs = load_rows(src), dict(src.manifest), src.crs
    n_real = len(real["global"])
    if tiles < n_real:
        raise InputError(f"--tiles {tiles} is fewer than the {n_real} tiles of {source}")
    if tiles > n_real and not donors:
        raise InputError("distractor tiles need at least one --donor pack")
    pool, donor_inputs = _pool(donors, len(m["inputs"])) if tiles > n_real else ({}, [])
    n_d, tile_px, gsd = tiles - n_real, int(m["tile_px"]), float(m["levels"][0])
    cells = _placement(real, n_d, gsd, tile_px, float(m["overlap"])) if n_d else {}
    desc = np.concatenate([real["global"]] + (
        [jitter(pool["global"][np.arange(n_d) % len(pool["global"])], JITTER_COS, seed)]
        if n_d else []))
    args = {"tool": "make_big_pack", "source": str(source), "source_sha": m["checksums"],
            "donors": [str(d) for d in donors], "tiles": tiles, "seed": seed, "kind": kind,
            "jitter_cos": JITTER_COS}
    stride_km2 = (tile_px * gsd * (1.0 - float(m["overlap"])) / 1000.0) ** 2
    manifest = {**{k: v for k, v in m.items() if k not in DROP_MANIFEST},
                "inputs": m["inputs"] + donor_inputs,
                "build_args": {**m["build_args"], "synthetic": {k: v for k, v in args.items()
                                                                if k != "source_sha"}},
                "area_km2": float(m["area_km2"]) + n_d * stride_km2}
    part = partial_path(out)
    writer = PackWriter.open(part, manifest, tile_px=tile_px, global_dim=desc.shape[1],
                             dense_shape=real["dense"].shape[1:], fingerprint=fingerprint(args))
    t = time.perf_counter()
    with writer:
        for b0 in range(writer.committed, tiles, BATCH):
            rows = np.arange(b0, min(b0 + BATCH, tiles))
            writer.append(_batch(rows, n_real, real, pool, cells, desc, tile_px, crs))
            if b0 // BATCH % 40 == 0:
                logger.info("%d / %d rows, %.0f rows/s", rows[-1] + 1, tiles,
                            (rows[-1] + 1) / (time.perf_counter() - t))
        idx = faiss_index.build_index(desc, kind)
        counts = m.get("counts", {})
        update = {"counts": {"tiles": tiles, "candidates": counts.get("candidates", n_real) + n_d,
                             "skipped_invalid": counts.get("skipped_invalid", 0)},
                  "index": {"kind": faiss_index.index_kind(idx), "ntotal": int(idx.ntotal)}}
        writer.finalize(update, faiss_index.serialize(idx), faiss_index.index_kind(idx))
    os.replace(part, out)
    logger.info("wrote %s: %d tiles (%d copied from %s, %d distractors) in %.0f s", out, tiles,
                n_real, source, n_d, time.perf_counter() - t)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("source", type=Path, help="small real pack whose tiles are copied first")
    ap.add_argument("-o", "--output", type=Path, required=True)
    ap.add_argument("--tiles", type=int, required=True, help="rows of the generated pack")
    ap.add_argument("--donor", type=Path, action="append", default=[],
                    help="pack of another place whose tiles become distractors (repeatable)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--index", default="auto", help="mapdb.index kind (default auto)")
    ap.add_argument("--overwrite", action="store_true")
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    from mapdb.errors import MapdbError

    try:
        make(a.source, a.output, a.tiles, a.donor, a.seed, a.index, a.overwrite)
    except MapdbError as exc:
        logger.error("%s", exc)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
