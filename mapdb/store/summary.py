"""`mapdb info`: a finished pack summarized (what it covers, how it was built, the bytes each
part takes, the memory a query will need) as a JSON-friendly dict, and as a few lines."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from mapdb.store.layout import COLUMNS, DENSE_SCALE, INDEX, JPEG_BYTES, walk_datasets
from mapdb.store.reader import Pack

# Resident memory of a query process before the pack's share (Python, torch, OpenCV, faiss,
# XFeat, one 640x480 frame's matching), measured with tools/query_rss.py (benchmarks/
# distributed.md): 504 MB peak for a frame fixed at its first hypothesis, 863 MB for one that
# failed every yaw hypothesis (the most work one frame does); 2-core VM, 1 thread.
QUERY_BASE_BYTES = 510 * 10**6
QUERY_WORST_BASE_BYTES = 870 * 10**6
QUERY_TILE_CACHE = 64  # query conf tile_cache / dense_cache defaults (mapdb/query/conf.py)
QUERY_DENSE_CACHE = 1024
QUERY_TILE_ENTRY_PER_PX = 2.33e6 / 512**2  # a cached tile: decoded RGB + fine keypoints


def query_memory(n: int, global_dim: int, index_bytes: int, tile_px: int = 512,
                 dense_row_bytes: int = 0) -> dict:
    """Estimated resident memory of a process that opened a pack of `n` tiles for a query.

    bytes: the base runtime plus the pack's share (the deserialized index, the global
    descriptors and the per-tile columns the retrieval reads whole). max_bytes: the worst
    frame's working memory plus the query's tile caches full (at most `n` tiles)."""
    pack_part = int(index_bytes) + n * (global_dim * 4 + 4 * 8 + 2 + 3 * 8)
    caches = (min(n, QUERY_DENSE_CACHE) * int(dense_row_bytes)
              + int(min(n, QUERY_TILE_CACHE) * QUERY_TILE_ENTRY_PER_PX * tile_px ** 2))
    return {"bytes": QUERY_BASE_BYTES + pack_part, "pack_bytes": pack_part,
            "base_bytes": QUERY_BASE_BYTES,
            "max_bytes": QUERY_WORST_BASE_BYTES + pack_part + caches, "cache_bytes": caches}


def info(path: Path) -> dict:
    """A summary of a pack as a JSON-friendly dict."""
    with Pack(path) as p:
        m = p.manifest
        size = Path(path).stat().st_size
        area = float(m.get("area_km2") or 0.0)
        return {
            "path": str(path),
            "tiles": p.n,
            "area_km2": area,
            "bytes": size,
            "bytes_per_km2": size / area if area > 0 else None,
            "levels": p.levels,
            "tiles_per_level": {str(g): int(c) for g, c in zip(
                p.levels, np.bincount(p.levels_col(), minlength=len(p.levels)))},
            "tile_px": p.tile_px,
            "overlap": m.get("overlap"),
            "crs": m.get("crs"),
            "preset": m.get("preset"),
            "models": m.get("models", {}),
            "index": m.get("index", {}),
            "counts": m.get("counts", {}),
            "created": m.get("created"),
            "mapdb_version": m.get("mapdb_version"),
            "schema_version": m.get("schema_version"),
            "jpeg_quality": m.get("jpeg_quality"),
            "inputs": [i.get("path") for i in m.get("inputs", [])],
            "encoding": m.get("encoding") or {"dense": p.dense_dtype, "image": "jpeg",
                                              "quality": m.get("jpeg_quality"), "chroma": "4:4:4"},
            "storage": storage(p._f),
            "query_memory": query_memory(
                p.n, int(p._f[COLUMNS["global"][0]].shape[1]), int(p._f[INDEX].shape[0]),
                p.tile_px, _dense_cache_bytes(p)),
        }


def _dense_cache_bytes(p: "Pack") -> int:
    """Bytes of one tile's dense features as the query caches them (float16, decoded: an int4
    row stores two channels a byte)."""
    shape = p._f[COLUMNS["dense"][0]].shape[1:]
    return int(np.prod(shape)) * (2 if p.dense_dtype == "int4" else 1) * 2


# what `mapdb info` reports the bytes of: group -> the datasets in it
STORAGE_GROUPS = {"dense": (COLUMNS["dense"][0], DENSE_SCALE), "imagery": (JPEG_BYTES,),
                  "global": (COLUMNS["global"][0],), "index": (INDEX,)}


def storage(f: h5py.File) -> dict:
    """Bytes each part of a pack takes in the file (compressed, as stored): dense features,
    tile imagery, global descriptors, the index and everything else (`other`)."""
    sizes = {n: int(f[n].id.get_storage_size()) for n in walk_datasets(f)}
    out = {g: sum(sizes.pop(n, 0) for n in names) for g, names in STORAGE_GROUPS.items()}
    out["other"] = sum(sizes.values())
    return out


def _human_bytes(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if abs(n) < 1000 or unit == "GB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def _model_line(role: str, d: dict) -> str:
    name = d.get("name") or d.get("backbone") or d.get("weights_name") or "?"
    sha = d.get("weights_sha256")
    dims = [f"{d[k]}-d {k.split('_')[0]}" for k in ("global_dim", "dense_dim") if d.get(k)]
    stride = f" / {d['dense_stride']} px" if d.get("dense_stride") else ""
    weights = (f", weights {sha[:12]}" if sha
               else ", random weights" if "weights_sha256" in d else "")
    return f"  {role}: {name} ({', '.join(dims)}{stride}{weights})"


def format_info(d: dict) -> str:
    """A few human-readable lines from `info()`."""
    levels = ", ".join(f"{g:g}" for g in d["levels"])
    per_km2 = f" ({_human_bytes(d['bytes_per_km2'])}/km²)" if d.get("bytes_per_km2") else ""
    overlap = f", {d['overlap']:.0%} overlap" if d.get("overlap") is not None else ""
    idx = d.get("index") or {}
    counts = d.get("counts") or {}
    enc, st = d.get("encoding") or {}, d.get("storage") or {}
    area = d.get("area_km2") or 0
    parts = ", ".join(f"{k} {_human_bytes(v)}" + (f" ({_human_bytes(v / area)}/km²)" if area else "")
                      for k, v in st.items())
    lines = [
        f"{d['path']}: {d['tiles']} tiles over {d['area_km2']:.3g} km² in {d.get('crs')}",
        f"  levels {levels} m/px, {d['tile_px']} px tiles{overlap}; "
        f"{counts.get('skipped_invalid', 0)} of {counts.get('candidates', d['tiles'])} candidates "
        f"skipped as mostly invalid",
        f"  size {_human_bytes(d['bytes'])}{per_km2}; index {idx.get('kind')} "
        f"({idx.get('ntotal')} vectors)",
    ]
    if st:
        lines.append(f"  stored: {parts}; dense {enc.get('dense')}, imagery {enc.get('image')} "
                     f"q{enc.get('quality')} {enc.get('chroma')}")
    if d.get("query_memory"):
        q = d["query_memory"]
        lines.append(f"  on the drone: file {_human_bytes(d['bytes'])}; about "
                     f"{_human_bytes(q['bytes'])} resident when opened for a query, up to "
                     f"{_human_bytes(q['max_bytes'])} with full tile caches and hard frames "
                     f"({_human_bytes(q['pack_bytes'])} of it this pack's)")
    for role, m in (d.get("models") or {}).items():
        if isinstance(m, dict):
            lines.append(_model_line(role, m))
    inputs = d.get("inputs") or []
    shown = ", ".join(Path(i).name for i in inputs[:3]) + (", ..." if len(inputs) > 3 else "")
    lines.append(f"  built {d.get('created')} by mapdb {d.get('mapdb_version')} "
                 f"(preset {d.get('preset')}) from {len(inputs)} input(s): {shown}")
    return "\n".join(lines)
