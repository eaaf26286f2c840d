"""The pack layout as data: schema versions, dataset names, the per-tile columns and their
dtypes, and the two walks every stage shares (which datasets a file holds, each one's sha256).
`schemas/pack-layout.md` describes the same layout in prose."""

from __future__ import annotations

import hashlib
from typing import Any

import h5py
import numpy as np

# 2: optional per-tile terrain heights (tiles/height); 3: per-tile CRC32 (tiles/crc); 4: dense
# features quantized to int8 or int4 with a per-cell scale (features/dense_scale). A pack with
# float16 features is still written as 3 (a schema-3 reader reads it); 1 and 2 still open (their
# tiles cannot be checked at query time: a logged note; DESIGN.md).
SCHEMA_VERSION = 4  # the newest layout this mapdb writes (see `schema_for`)
READABLE_VERSIONS = (1, 2, 3, 4)
MANIFEST_SCHEMA = "manifest.schema.json"  # in mapdb/data/, identical to schemas/
FORMAT = "mapdb-pack"  # root attribute `format`: tells a pack from any other HDF5 file
# v108: attributes larger than 64 KiB (the manifest); not v110, whose superblock marks a file
# "open for write" so that a partial file left by kill -9 could not be reopened to resume.
LIBVER = "v108"
GZIP_LEVEL = 4
GZIP_LEVEL_DENSE = 1  # float16 features gain ~2 % from level 4 over 1 at 1.5x the write time
ROW_CHUNK_BYTES = 64 * 1024  # target uncompressed chunk size of the small per-tile columns
BLOB_CHUNK = 64 * 1024  # chunk of the JPEG byte stream: a tile read touches one or two chunks
HASH_BLOCK_BYTES = 8 * 1024 * 1024  # checksums read datasets in blocks of about this size

# Top-level manifest keys every finished pack carries; equal to the schema's `required`.
REQUIRED_MANIFEST_KEYS = (
    "schema_version", "mapdb_version", "created", "crs_wkt", "crs", "levels", "tile_px", "overlap",
    "min_valid", "preset", "models", "build_args", "inputs", "counts", "area_km2", "index",
    "checksums", "jpeg_quality",
)

# batch key -> dataset path of the per-tile columns: (dtype, row shape or a name resolved at open).
COLUMNS: dict[str, tuple[str, np.dtype, Any]] = {
    "transform": ("tiles/transform", np.dtype("<f8"), (6,)),
    "bounds": ("tiles/bounds", np.dtype("<f8"), (4,)),
    "lonlat": ("tiles/lonlat", np.dtype("<f8"), (5, 2)),
    "level": ("tiles/level", np.dtype("<i2"), ()),
    "source": ("tiles/source", np.dtype("<i2"), ()),
    "grid": ("tiles/grid", np.dtype("<i4"), (2,)),
    "valid": ("tiles/valid", np.dtype("<f4"), ()),
    "candidate": ("tiles/candidate", np.dtype("<i8"), ()),
    "global": ("features/global", np.dtype("<f4"), "global"),
    "dense": ("features/dense", np.dtype("<f2"), "dense"),
    "mask": ("imagery/mask", np.dtype("u1"), "mask"),  # bit-packed along each row
}
JPEG_BYTES = "imagery/jpeg"  # all tiles' JPEG files back to back, uint8 (total_bytes,)
JPEG_OFFSET = "imagery/jpeg_offset"  # (N,) int64 start of tile i in JPEG_BYTES
JPEG_LENGTH = "imagery/jpeg_length"  # (N,) int32 byte length of tile i
INDEX = "index/faiss"  # serialized faiss index, uint8 (nbytes,), contiguous
# optional: terrain heights of each tile's lattice samples (`mapdb build --dem`), NaN = unknown
HEIGHT = "tiles/height"  # (N, G, G) float32, G = mapdb.terrain.GRID; metres
HEIGHT_COLUMN = (HEIGHT, np.dtype("<f4"), "height")
# schema 3: CRC32 of each tile's stored rows, `tile_crc` (what a query reads of the tile)
CRC = "tiles/crc"  # (N,) uint32
# schema 4: quantized dense features (`mapdb build --dense int8|int4`): /features/dense holds the
# integer codes (int8: i1 (N, h, w, C); int4: two codes a byte, u1 (N, h, w, C/2)) and this the
# per-cell scale, value = code x scale (`dequantize_dense`)
DENSE_SCALE = "features/dense_scale"  # (N, h, w) float16
DENSE_DTYPES = ("float16", "int8", "int4")
DENSE_LEVELS = {"int8": 127, "int4": 7}  # largest code magnitude (symmetric: -L..L)
IMAGE_FORMATS = ("jpeg", "webp")  # tile imagery files in /imagery/jpeg (Pillow decodes either)
ROW_DATASETS = tuple(c[0] for c in COLUMNS.values()) + (JPEG_OFFSET, JPEG_LENGTH)
DATASETS = ROW_DATASETS + (JPEG_BYTES, INDEX)
BATCH_KEYS = tuple(COLUMNS) + ("jpeg",)


def schema_for(dense_dtype: str) -> int:
    """The schema version a pack with this dense encoding is written as: 3 for float16 (the
    layout a schema-3 reader knows), 4 for quantized features (a schema-3 reader would misread
    the integer codes as values, so it must refuse the pack)."""
    return 3 if dense_dtype == "float16" else 4


def row_chunk(row_shape: tuple, dtype: np.dtype) -> int:
    row_bytes = max(1, int(np.prod(row_shape, dtype=np.int64)) * dtype.itemsize)
    return int(min(4096, max(64, ROW_CHUNK_BYTES // row_bytes)))


def dataset_sha256(ds: h5py.Dataset) -> str:
    """sha256 of a dataset's logical content: its C-order little-endian bytes, read in blocks.

    Equal to `hashlib.sha256(ds[()].tobytes()).hexdigest()` for the little-endian dtypes a pack
    uses; independent of chunking and compression.
    """
    h = hashlib.sha256()
    n = ds.shape[0] if ds.shape else 0
    if not ds.shape:
        h.update(np.ascontiguousarray(ds[()]).tobytes())
        return h.hexdigest()
    row_bytes = max(1, int(np.prod(ds.shape[1:], dtype=np.int64)) * ds.dtype.itemsize)
    step = max(1, HASH_BLOCK_BYTES // row_bytes)
    le = ds.dtype.newbyteorder("<")
    for start in range(0, n, step):
        block = ds[start:start + step]
        h.update(np.ascontiguousarray(block, dtype=le).tobytes())
    return h.hexdigest()


def walk_datasets(f: h5py.File) -> list[str]:
    names: list[str] = []
    f.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
    return sorted(names)


def columns_for(row_shapes: dict, dense_dtype: str = "float16") -> dict:
    """The per-tile columns a pack with these row shapes holds (heights only when asked for;
    quantized dense features as their codes plus the per-cell scale)."""
    cols = {**COLUMNS, **({"height": HEIGHT_COLUMN} if "height" in row_shapes else {})}
    if dense_dtype != "float16":
        code = np.dtype("i1") if dense_dtype == "int8" else np.dtype("u1")
        cols["dense"] = (COLUMNS["dense"][0], code, "dense")
        cols["dense_scale"] = (DENSE_SCALE, np.dtype("<f2"), "dense_scale")
    return cols


def row_datasets(f: h5py.File) -> tuple:
    return ROW_DATASETS + tuple(n for n in (HEIGHT, CRC, DENSE_SCALE) if n in f)
