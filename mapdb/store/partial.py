"""The partial file a build writes into (`PACK.partial`): its row shapes and layout attributes
from the build's settings, and opening it: resumed when it holds the same build (truncated to its
committed rows), else created anew with every per-tile column empty and chunked."""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Any, Optional

import h5py
import numpy as np

from mapdb.outputs import hdf5_write_failed, is_enospc, write_error
from mapdb.store.codec import dumps_manifest
from mapdb.store.layout import (BLOB_CHUNK, COLUMNS, CRC, DATASETS, DENSE_DTYPES, DENSE_SCALE,
                                FORMAT, GZIP_LEVEL, GZIP_LEVEL_DENSE, INDEX, JPEG_BYTES,
                                JPEG_LENGTH, JPEG_OFFSET, LIBVER, columns_for, row_chunk,
                                row_datasets, schema_for)

logger = logging.getLogger("mapdb.pack")  # the pack contract's one log name, as before the split


def partial_layout(tile_px: int, global_dim: int, dense_shape: tuple[int, int, int],
                   fingerprint: str, height_grid: int = 0,
                   dense_dtype: str = "float16") -> tuple[dict, dict]:
    """(row shapes, layout): batch key -> row shape (dense as given, unquantized), and the
    root attributes a resumed file must match (`open_partial`). ValueError for bad settings."""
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
    return row_shapes, layout


def open_partial(path: Path, layout: dict, row_shapes: dict, dense_dtype: str,
                 manifest: dict) -> h5py.File:
    """The partial file at `path`, resumed or created, with `manifest` stored and the state
    `partial`, flushed. A write that fails raises `write_error` (NoSpaceError for a full disk)."""
    f = None
    try:
        f = _resume(path, layout) if path.exists() else None
        if f is None:
            f = _create(path, layout, row_shapes, dense_dtype)
        f.attrs["manifest"] = dumps_manifest(manifest)
        f.attrs["state"] = "partial"
        f.flush()
    except (OSError, RuntimeError) as exc:  # h5py reports a failed flush as RuntimeError
        hdf5_write_failed()
        if f is not None:
            close_quietly(f)
        raise write_error(exc, path) from None
    return f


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
            if any(f[name].shape[0] < n for name in row_datasets(f)):
                logger.warning("%s is inconsistent (fewer rows than committed); starting over",
                               path)
                same = False
        if not same:
            f.close()
            path.unlink()
            return None
        for name in row_datasets(f):  # rows written after the last commit are overwritten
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
        for key, (name, dtype, _) in columns_for(row_shapes, dense_dtype).items():
            shape = row_shapes[key]
            if key == "dense" and dense_dtype == "int4":
                shape = (*shape[:2], shape[2] // 2)  # two codes a byte
            per_tile = key in ("dense", "mask", "dense_scale")  # read with its tile's rows
            chunks = (1, *shape) if per_tile else (row_chunk(shape, dtype), *shape)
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


def close_quietly(f: h5py.File) -> None:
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
