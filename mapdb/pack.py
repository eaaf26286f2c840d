"""The pack contract (h5py only): write, resume, finalize, open, verify, summarize.

A pack is one HDF5 file with columnar datasets, one row per tile, described in
`schemas/pack-layout.md`; its root attribute `manifest` (JSON, `schemas/manifest.schema.json`)
says how it was built and holds a sha256 per dataset. `PackWriter` writes `PACK.partial` a whole
batch at a time and records the committed row count only after the rows are flushed, so an
interrupted build resumes at a batch boundary. `Pack` opens a finished pack read-only and refuses
anything it cannot trust (not HDF5, truncated, unfinished, other schema version, missing datasets,
a manifest that does not validate against its schema). Every tile's rows carry a CRC32
(`/tiles/crc`, `tile_crc`) that `Pack` checks the first time the tile is read: a damaged tile is
recorded in `Pack.damaged` and refused (`DamagedTileError`), so a query skips it and says so.
"""

from __future__ import annotations

import hashlib
import io
import json
import logging
import math
import zlib
from datetime import datetime, timezone
from functools import cached_property
from pathlib import Path
from typing import Any, Optional, Sequence

import h5py
import numpy as np
from affine import Affine

from mapdb import __version__
from mapdb.errors import DamagedPackError, DamagedTileError, ManifestError, PackError
from mapdb.outputs import check_outputs, hdf5_write_failed, is_enospc, write_error
from mapdb.types import Tile, TileSpec

logger = logging.getLogger(__name__)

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


def _json_default(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"manifest value of type {type(obj).__name__} is not JSON serializable")


def dumps_manifest(manifest: dict) -> str:
    """The manifest as the canonical JSON string stored in the pack (sorted keys)."""
    return json.dumps(manifest, sort_keys=True, default=_json_default, allow_nan=False)


def _le_bytes(arr: Any, dtype: str) -> bytes:
    return np.ascontiguousarray(arr, dtype=np.dtype(dtype)).tobytes()


def tile_crc(transform: np.ndarray, jpeg: bytes, mask: np.ndarray, dense: np.ndarray,
             height: Optional[np.ndarray] = None, dense_scale: Optional[np.ndarray] = None) -> int:
    """CRC32 of one tile's stored rows, in this order: its `/tiles/transform` row (f8), its image
    file, its `/imagery/mask` row (bit-packed u1), its `/features/dense` row as stored (f2, or the
    i1 / u1 codes of a quantized pack), in a quantized pack its `/features/dense_scale` row (f2)
    and, in a pack with terrain, its `/tiles/height` row (f4), all little-endian C order. It
    depends on the content only, not on the row number, so merging or subsetting packs copies it
    as it is."""
    c = zlib.crc32(_le_bytes(transform, "<f8"))
    c = zlib.crc32(bytes(jpeg), c)
    c = zlib.crc32(_le_bytes(mask, "u1"), c)
    dense = np.asarray(dense)
    c = zlib.crc32(_le_bytes(dense, dense.dtype.str if dense.dtype.kind in "iu" else "<f2"), c)
    if dense_scale is not None:
        c = zlib.crc32(_le_bytes(dense_scale, "<f2"), c)
    if height is not None:
        c = zlib.crc32(_le_bytes(height, "<f4"), c)
    return c & 0xFFFFFFFF


def schema_for(dense_dtype: str) -> int:
    """The schema version a pack with this dense encoding is written as: 3 for float16 (the
    layout a schema-3 reader knows), 4 for quantized features (a schema-3 reader would misread
    the integer codes as values, so it must refuse the pack)."""
    return 3 if dense_dtype == "float16" else 4


def quantize_dense(dense: np.ndarray, dtype: str) -> tuple[np.ndarray, np.ndarray]:
    """(..., C) float features -> (codes, scale): per cell (per spatial position) one float16
    scale = max |x| / L and codes round(x / scale) in -L..L (L = 127 for int8, 7 for int4).
    int4 codes are packed two a byte, channel 2k in the high nibble, 2k+1 in the low, each in
    two's complement. Every value comes back within scale / 2 (`dequantize_dense`)."""
    levels = DENSE_LEVELS[dtype]
    x = np.asarray(dense, np.float32)
    if dtype == "int4" and x.shape[-1] % 2:
        raise ValueError(f"int4 dense features need an even channel count, got {x.shape[-1]}")
    scale = (np.abs(x).max(axis=-1) / levels).astype(np.float16)
    s = scale.astype(np.float32)
    s[~(s > 0)] = 1.0  # an all-zero cell (or one whose scale underflows) codes as zeros
    q = np.clip(np.rint(x / s[..., None]), -levels, levels).astype(np.int8)
    if dtype == "int4":
        u = q.view(np.uint8) & 0x0F
        q = ((u[..., 0::2] << 4) | u[..., 1::2]).astype(np.uint8)
    return np.ascontiguousarray(q), scale


def dequantize_dense(codes: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """float32 features from `quantize_dense`'s codes (int8: i1; int4: packed u1) and scale."""
    codes = np.asarray(codes)
    if codes.dtype == np.uint8:  # int4: two nibbles a byte, sign-extended
        hi = (codes >> 4).astype(np.int8)
        lo = (codes & 0x0F).astype(np.int8)
        q = np.empty((*codes.shape[:-1], 2 * codes.shape[-1]), np.int8)
        q[..., 0::2] = np.where(hi > 7, hi - 16, hi)
        q[..., 1::2] = np.where(lo > 7, lo - 16, lo)
    else:
        q = codes
    return q.astype(np.float32) * np.asarray(scale, np.float32)[..., None]


def _row_chunk(row_shape: tuple, dtype: np.dtype) -> int:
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


def _walk_datasets(f: h5py.File) -> list[str]:
    names: list[str] = []
    f.visititems(lambda name, obj: names.append(name) if isinstance(obj, h5py.Dataset) else None)
    return sorted(names)


def _columns(row_shapes: dict, dense_dtype: str = "float16") -> dict:
    """The per-tile columns a pack with these row shapes holds (heights only when asked for;
    quantized dense features as their codes plus the per-cell scale)."""
    cols = {**COLUMNS, **({"height": HEIGHT_COLUMN} if "height" in row_shapes else {})}
    if dense_dtype != "float16":
        code = np.dtype("i1") if dense_dtype == "int8" else np.dtype("u1")
        cols["dense"] = (COLUMNS["dense"][0], code, "dense")
        cols["dense_scale"] = (DENSE_SCALE, np.dtype("<f2"), "dense_scale")
    return cols


def _row_datasets(f: h5py.File) -> tuple:
    return ROW_DATASETS + tuple(n for n in (HEIGHT, CRC, DENSE_SCALE) if n in f)


def dense_encoding(dtype: np.dtype) -> str:
    """The `DENSE_DTYPES` name of a stored /features/dense dtype."""
    return {"f": "float16", "i": "int8", "u": "int4"}[np.dtype(dtype).kind]


class PackWriter:
    """Writes a pack's partial file a batch at a time; see `open`, `append`, `finalize`.

    Attributes:
        committed: rows safely written (durable across a crash).
        last_candidate: candidate ordinal of the last committed row, -1 if none; a resumed build
            continues with the candidate after it.
    """

    def __init__(self, f: h5py.File, path: Path, manifest: dict, row_shapes: dict,
                 dense_dtype: str = "float16") -> None:
        self._f = f
        self.path = path
        self._manifest = dict(manifest)
        self._row_shapes = row_shapes  # batch key -> row shape (as given: dense unquantized)
        self.dense_dtype = dense_dtype
        self._schema = schema_for(dense_dtype)
        self._columns = _columns(row_shapes, dense_dtype)
        self.committed = int(f.attrs["committed"])
        self.last_candidate = int(f.attrs["last_candidate"])
        self._blob_end = 0
        if self.committed:
            last = self.committed - 1
            self._blob_end = int(f[JPEG_OFFSET][last]) + int(f[JPEG_LENGTH][last])

    # -- opening -------------------------------------------------------------------------------
    @classmethod
    def open(cls, partial_path: Path, manifest: dict, *, tile_px: int, global_dim: int,
             dense_shape: tuple[int, int, int], fingerprint: str,
             height_grid: int = 0, dense_dtype: str = "float16") -> "PackWriter":
        """Create `partial_path`, or resume it when it holds a build with the same fingerprint.

        A partial file from another build (different fingerprint or shapes) or one that cannot be
        opened is replaced, with a warning. Rows beyond the committed count are dropped.
        `dense_dtype`: how /features/dense is stored (`DENSE_DTYPES`; int8 / int4 quantize the
        float features `append` is given, with a per-cell scale).
        """
        path = Path(partial_path)
        check_outputs({"partial pack": path}, overwrite=True, error=PackError)
        mask_shape = (int(tile_px), math.ceil(int(tile_px) / 8))
        if len(dense_shape) != 3:
            raise ValueError(f"dense_shape must be (h, w, C), got {dense_shape}")
        if dense_dtype not in DENSE_DTYPES:
            raise ValueError(f"dense_dtype must be one of {DENSE_DTYPES}, got {dense_dtype!r}")
        if dense_dtype == "int4" and int(dense_shape[2]) % 2:
            raise ValueError(f"int4 dense features need an even channel count, got {dense_shape}")
        named = {"global": (int(global_dim),), "dense": tuple(int(v) for v in dense_shape),
                 "mask": mask_shape}
        row_shapes = {k: named[v[2]] if isinstance(v[2], str) else v[2] for k, v in COLUMNS.items()}
        if height_grid:
            row_shapes["height"] = (int(height_grid), int(height_grid))
        if dense_dtype != "float16":
            row_shapes["dense_scale"] = row_shapes["dense"][:2]
        layout = {"tile_px": int(tile_px), "global_dim": int(global_dim),
                  "dense_shape": list(row_shapes["dense"]), "fingerprint": str(fingerprint),
                  "height_grid": int(height_grid), "dense_dtype": dense_dtype}

        f = None
        try:
            f = cls._resume(path, layout) if path.exists() else None
            if f is None:
                f = cls._create(path, layout, row_shapes, dense_dtype)
            f.attrs["manifest"] = dumps_manifest(manifest)
            f.attrs["state"] = "partial"
            f.flush()
        except (OSError, RuntimeError) as exc:  # h5py reports a failed flush as RuntimeError
            hdf5_write_failed()
            if f is not None:
                _close_quietly(f)
            raise write_error(exc, path) from None
        writer = cls(f, path, manifest, row_shapes, dense_dtype)
        if writer.committed:
            logger.info("resuming %s at row %d (candidate %d)", path, writer.committed,
                        writer.last_candidate + 1)
        return writer

    @staticmethod
    def _resume(path: Path, layout: dict) -> Optional[h5py.File]:
        """The partial file reopened and truncated to its committed rows; None to start over."""
        try:
            f = h5py.File(path, "r+", libver=LIBVER)
        except OSError as exc:
            if is_enospc(exc):
                raise
            logger.warning("%s is unreadable (%s); starting the build over", path, exc)
            path.unlink()
            return None
        try:
            a = f.attrs
            # "complete": finalized but not yet renamed; resuming it re-finalizes the same rows.
            same = (a.get("format") == FORMAT and a.get("state") in ("partial", "complete")
                    and int(a.get("schema_version", -1)) == schema_for(layout["dense_dtype"])
                    and all(_attr_equal(a.get(k), v) for k, v in layout.items())
                    and all(name in f for name in DATASETS[:-1] + (CRC,)))
            if not same:
                why = ("another build's settings or inputs" if a.get("format") == FORMAT
                       else "no resumable build")
                logger.warning("%s holds %s; starting the build over", path, why)
            else:
                n = int(a["committed"])
                if any(f[name].shape[0] < n for name in _row_datasets(f)):
                    logger.warning("%s is inconsistent (fewer rows than committed); starting over",
                                   path)
                    same = False
            if not same:
                f.close()
                path.unlink()
                return None
            for name in _row_datasets(f):  # rows written after the last commit are overwritten
                f[name].resize(n, axis=0)
            end = int(f[JPEG_OFFSET][n - 1]) + int(f[JPEG_LENGTH][n - 1]) if n else 0
            f[JPEG_BYTES].resize(end, axis=0)
            if INDEX in f:  # a finalize that did not complete
                del f[INDEX]
            return f
        except (KeyError, ValueError, TypeError) as exc:
            f.close()
            logger.warning("%s is damaged (%s); starting the build over", path, exc)
            path.unlink()
            return None
        except BaseException:
            f.close()
            raise

    @staticmethod
    def _create(path: Path, layout: dict, row_shapes: dict, dense_dtype: str) -> h5py.File:
        f = h5py.File(path, "w", libver=LIBVER)
        try:
            f.attrs["format"] = FORMAT
            f.attrs["schema_version"] = schema_for(dense_dtype)
            f.attrs["state"] = "partial"
            f.attrs["committed"] = 0
            f.attrs["last_candidate"] = -1
            for k, v in layout.items():
                f.attrs[k] = v
            for key, (name, dtype, _) in _columns(row_shapes, dense_dtype).items():
                shape = row_shapes[key]
                if key == "dense" and dense_dtype == "int4":
                    shape = (*shape[:2], shape[2] // 2)  # two codes a byte
                per_tile = key in ("dense", "mask", "dense_scale")  # read with its tile's rows
                chunks = (1, *shape) if per_tile else (_row_chunk(shape, dtype), *shape)
                level = GZIP_LEVEL_DENSE if key == "dense" else GZIP_LEVEL
                f.create_dataset(name, shape=(0, *shape), maxshape=(None, *shape), dtype=dtype,
                                 chunks=chunks, compression="gzip", compression_opts=level,
                                 shuffle=dtype.itemsize > 1)
            f[COLUMNS["mask"][0]].attrs["encoding"] = "numpy.packbits(axis=-1, bitorder='big')"
            if dense_dtype != "float16":  # documentation: the reader goes by the dtype
                f[COLUMNS["dense"][0]].attrs["encoding"] = (
                    f"{dense_dtype} codes x /{DENSE_SCALE} (per cell)"
                    + (", two a byte, high nibble first" if dense_dtype == "int4" else ""))
            f[COLUMNS["mask"][0]].attrs["width"] = int(layout["tile_px"])
            f.create_dataset(JPEG_BYTES, shape=(0,), maxshape=(None,), dtype="u1",
                             chunks=(BLOB_CHUNK,))  # JPEG does not compress further
            for name, dtype in ((JPEG_OFFSET, "<i8"), (JPEG_LENGTH, "<i4"), (CRC, "<u4")):
                f.create_dataset(name, shape=(0,), maxshape=(None,), dtype=dtype,
                                 chunks=(4096,), compression="gzip",
                                 compression_opts=GZIP_LEVEL, shuffle=True)
            f.flush()
            return f
        except BaseException:
            f.close()
            raise

    # -- writing -------------------------------------------------------------------------------
    def _check_batch(self, batch: dict) -> tuple[int, dict]:
        missing = [k for k in BATCH_KEYS + (("height",) if "height" in self._columns else ())
                   if k not in batch]
        if missing:
            raise ValueError(f"pack batch lacks key(s) {missing}")
        b = len(batch["jpeg"])
        cols = {}
        for key, (_, dtype, _) in self._columns.items():
            if key == "dense_scale":
                continue  # made with the codes, below
            arr = np.asarray(batch[key])
            if key == "dense" and self.dense_dtype != "float16":
                if arr.shape != (b, *self._row_shapes["dense"]):
                    raise ValueError(f"pack batch 'dense' must have shape "
                                     f"{(b, *self._row_shapes['dense'])}, got {arr.shape}")
                cols["dense"], cols["dense_scale"] = quantize_dense(arr, self.dense_dtype)
                continue
            if key == "mask":
                if arr.shape != (b, self._row_shapes["mask"][0], self._row_shapes["mask"][0]):
                    raise ValueError(f"pack batch 'mask' must be ({b}, S, S) with S = tile_px, "
                                     f"got {arr.shape}")
                arr = np.packbits(arr.astype(bool), axis=-1, bitorder="big")
            elif arr.shape != (b, *self._row_shapes[key]):
                raise ValueError(f"pack batch {key!r} must have shape "
                                 f"{(b, *self._row_shapes[key])}, got {arr.shape}")
            cols[key] = np.ascontiguousarray(arr.astype(dtype, casting="same_kind", copy=False))
        cand = cols["candidate"]
        if b and (cand[0] <= self.last_candidate or np.any(np.diff(cand) <= 0)):
            raise ValueError(f"pack batch candidates must increase past {self.last_candidate}, "
                             f"got {cand.tolist()}")
        return b, cols

    def append(self, batch: dict) -> None:
        """Write one batch of B rows, flush, then commit it.

        Keys (first dim B): transform (B,6) f64 (a..f), bounds (B,4) f64, lonlat (B,5,2) f64,
        level, source (B,) i16, grid (B,2) i32 (row, col), valid (B,) f32, candidate (B,) i64
        strictly increasing past `last_candidate`, global (B,D) f32, dense (B,h,w,C) f16,
        jpeg list of B JPEG files (bytes), mask (B,S,S) bool.
        """
        b, cols = self._check_batch(batch)
        if b == 0:
            return
        jpegs = [bytes(j) for j in batch["jpeg"]]
        lengths = np.array([len(j) for j in jpegs], np.int64)
        if np.any(lengths == 0) or np.any(lengths >= 2 ** 31):
            raise ValueError("pack batch 'jpeg' entries must be non-empty and < 2 GiB")
        offsets = self._blob_end + np.concatenate([[0], np.cumsum(lengths)[:-1]])
        cols[JPEG_OFFSET] = offsets.astype("<i8")
        cols[JPEG_LENGTH] = lengths.astype("<i4")
        heights, scales = cols.get("height"), cols.get("dense_scale")
        cols[CRC] = np.array([tile_crc(cols["transform"][j], jpegs[j], cols["mask"][j],
                                       cols["dense"][j], None if heights is None else heights[j],
                                       None if scales is None else scales[j])
                              for j in range(b)], "<u4")
        start, stop = self.committed, self.committed + b
        blob_stop = self._blob_end + int(lengths.sum())
        try:
            for key, arr in cols.items():
                ds = self._f[self._columns[key][0] if key in self._columns else key]
                ds.resize(stop, axis=0)
                ds[start:stop] = arr
            blob = self._f[JPEG_BYTES]
            blob.resize(blob_stop, axis=0)
            blob[self._blob_end:blob_stop] = np.frombuffer(b"".join(jpegs), np.uint8)
            self._f.flush()  # the rows are on disk before the commit says so
            self._commit(stop, int(cols["candidate"][-1]))
        except (OSError, RuntimeError) as exc:
            hdf5_write_failed()
            raise write_error(exc, self.path) from None
        self.committed, self.last_candidate, self._blob_end = stop, int(cols["candidate"][-1]), \
            blob_stop

    def _commit(self, committed: int, last_candidate: int) -> None:
        self._f.attrs["committed"] = committed
        self._f.attrs["last_candidate"] = last_candidate
        self._f.flush()

    def read_global(self) -> np.ndarray:
        """The committed global descriptors (N, D) float32, e.g. to build the index."""
        return np.asarray(self._f[COLUMNS["global"][0]][: self.committed], np.float32)

    def finalize(self, manifest_update: dict, index_bytes: np.ndarray, index_kind: str) -> None:
        """Store the index, checksum every dataset, write the final manifest and close.

        The caller then renames the partial file to the final pack name.
        """
        final = {**self._manifest, **manifest_update}
        final["schema_version"] = self._schema
        final.setdefault("mapdb_version", __version__)
        final.setdefault("created", datetime.now(timezone.utc).isoformat(timespec="seconds"))
        final["tile_px"] = int(self._row_shapes["mask"][0])
        counts = dict(final.get("counts") or {})
        if counts.get("tiles", self.committed) != self.committed:
            raise ValueError(f"manifest counts.tiles={counts['tiles']} but {self.committed} rows "
                             f"were committed")
        final["counts"] = {**counts, "tiles": self.committed}
        index_info = dict(final.get("index") or {})
        final["index"] = {**index_info, "kind": index_kind,
                          "ntotal": int(index_info.get("ntotal", self.committed))}
        final["checksums"] = {}
        missing = [k for k in REQUIRED_MANIFEST_KEYS if k not in final]
        if missing:
            raise ValueError(f"pack manifest lacks required key(s) {missing}")
        index_bytes = np.ascontiguousarray(index_bytes, dtype=np.uint8).reshape(-1)
        try:
            for name in _row_datasets(self._f):
                self._f[name].resize(self.committed, axis=0)
            self._f[JPEG_BYTES].resize(self._blob_end, axis=0)
            if INDEX in self._f:
                del self._f[INDEX]
            ids = self._f.create_dataset(INDEX, data=index_bytes)  # contiguous, written once
            ids.attrs["kind"] = index_kind
            self._f.flush()
            final["checksums"] = {n: dataset_sha256(self._f[n]) for n in _walk_datasets(self._f)}
            self._f.attrs["manifest"] = dumps_manifest(final)
            self._f.attrs["state"] = "complete"
            self._f.flush()
            self._f.close()
        except (OSError, RuntimeError) as exc:
            hdf5_write_failed()
            raise write_error(exc, self.path) from None
        self._manifest = final
        logger.info("finalized %s: %d tiles, %s index", self.path, self.committed, index_kind)

    def close(self) -> None:
        """Close without finalizing (the partial file stays resumable). Safe to call twice."""
        _close_quietly(self._f)

    def __enter__(self) -> "PackWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _close_quietly(f: h5py.File) -> None:
    try:
        if f.id.valid:
            f.close()
    except (OSError, RuntimeError) as exc:  # e.g. the disk is still full: committed rows
        hdf5_write_failed()  # are already durable
        logger.debug("closing a pack after a failed write: %s", str(exc).splitlines()[0])


def _attr_equal(stored: Any, expected: Any) -> bool:
    if stored is None:
        return False
    if isinstance(expected, list):
        return list(np.asarray(stored).tolist()) == expected
    if isinstance(stored, bytes):
        stored = stored.decode()
    return type(expected)(stored) == expected


def _short(exc: BaseException) -> str:
    return str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__


def _validate_manifest(manifest: Any, path: Path) -> None:
    """One ManifestError naming the first key that does not validate against the schema."""
    from mapdb import schemacheck

    if not isinstance(manifest, dict):
        raise ManifestError(f"{path}: the manifest is not a JSON object; the pack is corrupt, "
                            f"rebuild it")
    problems = schemacheck.errors(manifest, schemacheck.load(MANIFEST_SCHEMA))
    if problems:
        where, what = problems[0]
        more = f" (and {len(problems) - 1} more problem(s))" if len(problems) > 1 else ""
        raise ManifestError(f"{path}: manifest key {where!r} {what}{more} "
                            f"(mapdb/data/{MANIFEST_SCHEMA}); the pack is corrupt or was not "
                            f"written by mapdb: rebuild it")


class Pack:
    """A finished pack, opened read-only. Use as a context manager or call `close()`.

    Attributes: path, manifest (dict), n (tiles), tile_px, levels (GSD m/px per level), crs.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if not self.path.exists():
            raise PackError(f"{self.path}: no such pack; build it with `mapdb build ... -o "
                            f"{self.path}`")
        if self.path.is_dir():
            raise PackError(f"{self.path} is a directory, not a pack file")
        try:
            self._f = h5py.File(self.path, "r")
        except OSError:
            raise PackError(f"{self.path} is not a mapdb pack or is corrupt; rebuild it with "
                            f"`mapdb build`") from None
        try:
            self.manifest = self._check()
        except BaseException:
            self._f.close()
            raise
        self.n = int(self._f[COLUMNS["transform"][0]].shape[0])
        self.tile_px = int(self.manifest["tile_px"])
        self.levels: list[float] = [float(g) for g in self.manifest["levels"]]
        self._cache: dict[str, np.ndarray] = {}  # whole columns, read on first use
        self._handles: dict[str, h5py.Dataset] = {}  # open datasets keep their chunk cache
        self._index = None
        # per-tile checks: each tile is checked once, on its first read
        self.has_crc = CRC in self._f and self.version >= 3
        self.damaged: dict[int, str] = {}  # tile -> why it is refused
        self._checked: set[int] = set()
        self._fresh: Optional[tuple[int, dict]] = None  # the rows the last check read
        self._crc: Optional[np.ndarray] = None
        if not self.has_crc:
            logger.info("%s is a schema %d pack without per-tile checksums: damaged imagery is "
                        "not noticed at query time; `mapdb verify` checks it, a rebuild adds them",
                        self.path, self.version)

    def _check(self) -> dict:
        f, p = self._f, self.path
        if f.attrs.get("format") != FORMAT:
            raise PackError(f"{p} is not a mapdb pack or is corrupt; rebuild it with `mapdb build`")
        self.version = version = int(f.attrs.get("schema_version", -1))
        if version not in READABLE_VERSIONS:
            raise PackError(f"{p} has pack schema version {version} but this mapdb "
                            f"({__version__}) reads versions {list(READABLE_VERSIONS)}; rebuild the pack "
                            f"with this mapdb (`mapdb build ... -o {p} --overwrite`)")
        if f.attrs.get("state") != "complete":
            raise PackError(f"{p} is an unfinished build; run the same `mapdb build` command "
                            f"again to resume it")
        try:
            manifest = json.loads(f.attrs["manifest"])
        except (KeyError, ValueError, TypeError):
            raise PackError(f"{p} has no readable manifest; the pack is corrupt, "
                            f"rebuild it") from None
        _validate_manifest(manifest, p)
        missing = [n for n in DATASETS + ((CRC,) if version >= 3 else ()) if n not in f]
        if missing:
            raise PackError(f"{p} lacks dataset(s) {', '.join('/' + n for n in missing)}; the pack "
                            f"is corrupt, rebuild it")
        dense = f[COLUMNS["dense"][0]]
        if dense.dtype.kind not in "fiu" or (dense.dtype.kind in "iu") != (DENSE_SCALE in f) \
                or (dense.dtype.kind in "iu" and version < 4):
            raise PackError(f"{p} has /{COLUMNS['dense'][0]} of dtype {dense.dtype} "
                            f"{'with' if DENSE_SCALE in f else 'without'} /{DENSE_SCALE} in a "
                            f"schema {version} pack; the pack is corrupt, rebuild it")
        rows = {n: f[n].shape[0] for n in _row_datasets(f)}
        if len(set(rows.values())) != 1:
            raise PackError(f"{p} has columns of different lengths {rows}; the pack is corrupt, "
                            f"rebuild it")
        return manifest

    # -- lifecycle -----------------------------------------------------------------------------
    def close(self) -> None:
        self._handles.clear()
        if self._f.id.valid:
            self._f.close()

    def __enter__(self) -> "Pack":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __len__(self) -> int:
        return self.n

    def __repr__(self) -> str:
        return f"Pack({str(self.path)!r}, n={self.n}, crs={self.manifest.get('crs')!r})"

    # -- columns -------------------------------------------------------------------------------
    def _read(self, name: str, sel: Any = ()) -> np.ndarray:
        """`dataset[sel]`, with a damaged chunk reported as a DamagedPackError naming the
        dataset."""
        try:
            ds = self._handles.get(name)
            if ds is None:
                ds = self._handles[name] = self._f[name]
            return ds[sel]
        except OSError as exc:
            err = DamagedPackError(f"{self.path}: cannot read /{name} ({_short(exc)}); the pack "
                                   f"is damaged: run `mapdb verify {self.path}` and rebuild it")
            err.what = f"/{name} cannot be read: {_short(exc)}"
            raise err from None

    # -- per-tile checks -------------------------------------------------------------------------
    def _rows(self, i: int) -> dict:
        """Everything stored for tile `i` that `tile_crc` covers, read from the file."""
        off, n = int(self._read(JPEG_OFFSET, i)), int(self._read(JPEG_LENGTH, i))
        return {"transform": self._cell("transform", i),
                "jpeg": self._read(JPEG_BYTES, slice(off, off + n)).tobytes(),
                "mask": self._read(COLUMNS["mask"][0], i),
                "dense": self._read(COLUMNS["dense"][0], i),
                "height": self._read(HEIGHT, i) if HEIGHT in self._f else None,
                "dense_scale": self._read(DENSE_SCALE, i) if self.dense_quantized else None}

    def _crc_of(self, i: int) -> Optional[int]:
        """The stored CRC of tile `i`; None when it cannot be read (its chunk is damaged)."""
        if self._crc is None:  # the whole column, chunk by chunk: a bad chunk costs its rows
            ds = self._f[CRC]
            step = (ds.chunks or (ds.shape[0] or 1,))[0]
            col = np.zeros(self.n, np.int64)
            for a in range(0, self.n, step):
                try:
                    col[a:a + step] = ds[a:a + step]
                except OSError:
                    col[a:a + step] = -1
            self._crc = col
        v = int(self._crc[i])
        return None if v < 0 else v

    def tile_damage(self, i: int) -> Optional[str]:
        """Why tile `i` cannot be trusted (its rows fail their CRC or cannot be read), None when
        it is sound. Checked on the first call, then remembered (`damaged`)."""
        i = self._row(i)
        if i in self._checked:
            return self.damaged.get(i)
        self._checked.add(i)
        why = None
        try:
            rows = self._rows(i)
        except DamagedPackError as exc:
            why = getattr(exc, "what", str(exc))
        else:
            if self.has_crc:
                want = self._crc_of(i)
                if want is None:
                    why = f"its checksum in /{CRC} cannot be read"
                elif tile_crc(**rows) != want:
                    why = f"its stored rows do not match /{CRC}"
            if why is None:
                self._fresh = (i, rows)
        if why is not None:
            self.damaged[i] = why
            logger.info("%s: tile %d is damaged (%s); it is skipped", self.path, i, why)
        return why

    def _sound(self, i: int) -> Optional[dict]:
        """Raise DamagedTileError for a damaged tile; the rows the check just read, if any."""
        why = self.tile_damage(i)
        if why is not None:
            raise DamagedTileError(i, f"{self.path}: tile {i} is damaged ({why}); run "
                                      f"`mapdb verify {self.path}`")
        fresh, self._fresh = self._fresh, None
        return fresh[1] if fresh is not None and fresh[0] == i else None

    def _column(self, key: str) -> np.ndarray:
        """A whole per-tile column, read on first use and cached read-only (nothing is read at
        open: a 100,000-tile pack opens in ~5 ms, benchmarks/index.md)."""
        if key not in self._cache:
            name = COLUMNS[key][0] if key in COLUMNS else key
            arr = np.asarray(self._read(name))
            arr.setflags(write=False)
            self._cache[key] = arr
        return self._cache[key]

    @cached_property
    def crs(self):
        """The working CRS (rasterio CRS)."""
        from rasterio.crs import CRS

        return CRS.from_wkt(self.manifest["crs_wkt"])

    def transforms(self) -> np.ndarray:
        """(N, 6) float64 affine coefficients (a, b, c, d, e, f): tile pixel -> working CRS."""
        return self._column("transform")

    def bounds(self) -> np.ndarray:
        """(N, 4) float64 (left, bottom, right, top) in the working CRS."""
        return self._column("bounds")

    def lonlat(self) -> np.ndarray:
        """(N, 5, 2) float64 (lon, lat) footprint points of each tile."""
        return self._column("lonlat")

    def levels_col(self) -> np.ndarray:
        """(N,) int16 level of each tile (index into `levels`)."""
        return self._column("level")

    def gsd_col(self) -> np.ndarray:
        """(N,) float64 metres per pixel of each tile."""
        return np.asarray(self.levels, np.float64)[self.levels_col()]

    def sources(self) -> np.ndarray:
        """(N,) int16 index of each tile's input file in manifest["inputs"]."""
        return self._column("source")

    def grid(self) -> np.ndarray:
        """(N, 2) int32 (row, col) of each tile in its level's grid."""
        return self._column("grid")

    def valid(self) -> np.ndarray:
        """(N,) float32 valid-pixel fraction of each tile."""
        return self._column("valid")

    def candidates(self) -> np.ndarray:
        """(N,) int64 ordinal of each tile among the build's enumerated candidates."""
        return self._column("candidate")

    def global_desc(self) -> np.ndarray:
        """(N, D) float32 L2-normalised global descriptors (cached, read-only)."""
        return self._column("global")

    def _row(self, i: int) -> int:
        i = int(i)
        if not 0 <= i < self.n:
            raise IndexError(f"tile {i} out of range 0..{self.n - 1} in {self.path}")
        return i

    def _cell(self, key: str, i: int) -> np.ndarray:
        """Row `i` of a per-tile column: from the column when it is already cached, else one row
        from the file (a query touches a few tiles of a pack that may hold millions)."""
        col = self._cache.get(key)
        return col[i] if col is not None else self._read(COLUMNS[key][0], i)

    def spec(self, i: int) -> TileSpec:
        """Where tile `i` sits (no pixels)."""
        i = self._row(i)
        level = int(self._cell("level", i))
        row, col = (int(v) for v in self._cell("grid", i))
        return TileSpec(index=i, level=level, gsd=self.levels[level],
                        source=int(self._cell("source", i)), grid_row=row, grid_col=col,
                        size=self.tile_px,
                        transform=Affine(*(float(v) for v in self._cell("transform", i))))

    def jpeg(self, i: int) -> bytes:
        """The stored JPEG file of tile `i` (DamagedTileError when the tile is damaged)."""
        i = self._row(i)
        rows = self._sound(i)
        if rows is not None:
            return rows["jpeg"]
        off, n = int(self._read(JPEG_OFFSET, i)), int(self._read(JPEG_LENGTH, i))
        return self._read(JPEG_BYTES, slice(off, off + n)).tobytes()

    def mask(self, i: int) -> np.ndarray:
        """(S, S) bool valid-pixel mask of tile `i`."""
        i = self._row(i)
        self._sound(i)
        packed = self._read(COLUMNS["mask"][0], i)
        return np.unpackbits(packed, axis=-1, count=self.tile_px, bitorder="big").astype(bool)

    def tile(self, i: int) -> Tile:
        """Tile `i` with its decoded RGB pixels, mask and georeference."""
        from PIL import Image

        spec = self.spec(i)
        data = self.jpeg(i)  # DamagedTileError when the tile fails its check
        try:
            with Image.open(io.BytesIO(data)) as im:
                rgb = np.asarray(im.convert("RGB"))
        except (OSError, ValueError) as exc:
            raise PackError(f"{self.path}: tile {i} imagery cannot be decoded ({exc}); run "
                            f"`mapdb verify {self.path}` and rebuild the pack") from None
        if rgb.shape != (self.tile_px, self.tile_px, 3):
            raise PackError(f"{self.path}: tile {i} imagery is {rgb.shape}, expected "
                            f"{self.tile_px}px square; the pack is corrupt, rebuild it")
        return Tile(spec=spec, crs=self.crs, array=rgb, mask=self.mask(i))

    def dense(self, ids: Sequence[int] | np.ndarray) -> np.ndarray:
        """(k, h, w, C) float32 dense features of tiles `ids` (any order, repeats allowed);
        quantized features (schema 4) come back decoded (`dequantize_dense`)."""
        ids = np.asarray(ids, np.int64).reshape(-1)
        name = COLUMNS["dense"][0]
        h, w, c = self._f[name].shape[1:]
        out = np.empty((len(ids), h, w, 2 * c if self.dense_dtype == "int4" else c), np.float32)
        for j, i in enumerate(ids):
            rows = self._sound(self._row(i))
            if rows is None:
                rows = {"dense": self._read(name, int(i)),
                        "dense_scale": self._read(DENSE_SCALE, int(i))
                        if self.dense_quantized else None}
            out[j] = (dequantize_dense(rows["dense"], rows["dense_scale"]) if self.dense_quantized
                      else rows["dense"])
        return out

    @cached_property
    def dense_dtype(self) -> str:
        """How /features/dense is stored: float16, int8 or int4 (`DENSE_DTYPES`)."""
        return dense_encoding(self._f[COLUMNS["dense"][0]].dtype)

    @property
    def dense_quantized(self) -> bool:
        return self.dense_dtype != "float16"

    @property
    def has_heights(self) -> bool:
        """Built with a DEM (`mapdb build --dem`): tiles know their terrain heights."""
        return HEIGHT in self._f

    def heights(self, i: int) -> Optional[np.ndarray]:
        """(G, G) float32 terrain heights of tile `i`'s lattice samples (NaN unknown), or None
        for a pack built without a DEM."""
        if not self.has_heights:
            return None
        i = self._row(i)
        rows = self._sound(i)
        return np.asarray(rows["height"] if rows is not None else self._read(HEIGHT, i),
                          np.float32)

    def index(self, check: bool = True):
        """The deserialized faiss index over `global_desc()` (cached). `check`: its bytes must
        match their sha256 in the manifest (the index is stored uncompressed, so nothing else
        would notice a flipped byte); DamagedPackError when not."""
        if self._index is None:
            from mapdb import index as faiss_index

            raw = self._read(INDEX)
            want = (self.manifest.get("checksums") or {}).get(INDEX)
            if check and want and hashlib.sha256(np.ascontiguousarray(raw).tobytes()
                                                 ).hexdigest() != want:
                raise DamagedPackError(f"{self.path}: /{INDEX} does not match its checksum; the "
                                       f"pack is damaged: run `mapdb verify {self.path}` and "
                                       f"rebuild it")
            try:
                self._index = faiss_index.deserialize(raw)
            except RuntimeError as exc:  # faiss' own reader rejects a damaged stream
                raise PackError(f"{self.path}: /{INDEX} cannot be deserialized ({exc}); rebuild "
                                f"the pack") from None
        return self._index


# -- verify / info -----------------------------------------------------------------------------
VERIFY_SAMPLE = 256  # descriptors self-queried against the index
IVFPQ_SELF_RECALL = 0.8  # fraction of samples that must find themselves in an approximate top-10


def verify(path: Path) -> list[str]:
    """Recheck a pack: every dataset's sha256 against the manifest, then the index against the
    descriptors. Returns one problem string per failure, each naming the dataset; [] = OK."""
    problems: list[str] = []
    with Pack(path) as p:
        stored = dict(p.manifest.get("checksums") or {})
        present = set(_walk_datasets(p._f))
        bad = set()
        for name in sorted(set(stored) | present):
            if name not in present:
                problems.append(f"/{name}: listed in the manifest checksums but missing")
                continue
            if name not in stored:
                problems.append(f"/{name}: not covered by the manifest checksums")
                continue
            try:
                digest = dataset_sha256(p._f[name])
            except (OSError, ValueError) as exc:
                problems.append(f"/{name}: unreadable ({exc})")
                bad.add(name)
                continue
            if digest != stored[name]:
                problems.append(f"/{name}: sha256 mismatch (manifest {stored[name][:12]}..., "
                                f"data {digest[:12]}...)")
                bad.add(name)
        if INDEX not in bad:
            gname = COLUMNS["global"][0]
            problems += _verify_index(p, check_recall=gname not in bad)
        problems += _verify_tiles(p)
    return problems


def _verify_tiles(p: Pack, shown: int = 20) -> list[str]:
    """Every tile through the query's own check (`Pack.tile_damage`): one line naming the
    damaged tiles, as the query would skip them."""
    for i in range(p.n):
        p.tile_damage(i)
    if not p.damaged:
        return []
    ids = sorted(p.damaged)
    listed = ", ".join(f"{i} ({p.damaged[i]})" for i in ids[:shown])
    more = f", and {len(ids) - shown} more" if len(ids) > shown else ""
    return [f"tiles: {len(ids)} damaged, a query skips them: {listed}{more}"]


def _verify_index(p: Pack, check_recall: bool) -> list[str]:
    from mapdb import index as faiss_index

    name = "/" + INDEX
    try:
        idx = p.index(check=False)  # the checksums were compared above
    except Exception as exc:  # faiss raises RuntimeError on a damaged stream
        return [f"{name}: cannot be deserialized ({exc})"]
    kind = faiss_index.index_kind(idx)
    out = []
    if idx.ntotal != p.n:
        out.append(f"{name}: holds {idx.ntotal} vectors but the pack has {p.n} tiles")
    if kind != p.manifest.get("index", {}).get("kind"):
        out.append(f"{name}: is a {kind} index, the manifest says "
                   f"{p.manifest.get('index', {}).get('kind')}")
    if out or not check_recall or p.n == 0:
        return out
    desc = p.global_desc()
    if idx.d != desc.shape[1]:
        return [f"{name}: dimension {idx.d} != descriptor dimension {desc.shape[1]}"]
    rows = np.unique(np.linspace(0, p.n - 1, min(VERIFY_SAMPLE, p.n)).round().astype(np.int64))
    k = min(10, p.n)
    scores, ids = faiss_index.search(idx, desc[rows], k)
    if kind == "flat":
        # Exact search: the row must be first, or tied with the first (duplicate descriptors).
        tied = scores >= scores[:, :1] - 1e-5
        ok = np.array([(ids[j][tied[j]] == r).any() for j, r in enumerate(rows)])
        if not ok.all():
            out.append(f"{name}: {int((~ok).sum())} of {len(rows)} sampled descriptors do not "
                       f"retrieve themselves first")
    else:
        ok = (ids == rows[:, None]).any(axis=1)
        if ok.mean() < IVFPQ_SELF_RECALL:
            out.append(f"{name}: only {ok.mean():.0%} of {len(rows)} sampled descriptors find "
                       f"themselves in their top-{k} (expected >= {IVFPQ_SELF_RECALL:.0%})")
    return out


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
    sizes = {n: int(f[n].id.get_storage_size()) for n in _walk_datasets(f)}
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
