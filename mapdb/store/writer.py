"""Writing a pack: `PackWriter` appends whole batches of rows to the partial file (`partial`)
and records the committed row count only after the rows are flushed, so an interrupted build
resumes at a batch boundary; `finalize` stores the index, checksums every dataset and writes the
final manifest. The caller then renames the partial file to the pack's name."""

from __future__ import annotations

import logging
from datetime import datetime, timezone
from pathlib import Path

import h5py
import numpy as np

from mapdb import __version__
from mapdb.errors import PackError
from mapdb.outputs import check_outputs, hdf5_write_failed, write_error
from mapdb.store.codec import dumps_manifest, quantize_dense, tile_crc
from mapdb.store.layout import (BATCH_KEYS, COLUMNS, CRC, INDEX, JPEG_BYTES, JPEG_LENGTH,
                                JPEG_OFFSET, REQUIRED_MANIFEST_KEYS, columns_for, dataset_sha256,
                                row_datasets, schema_for, walk_datasets)
from mapdb.store.partial import close_quietly, open_partial, partial_layout

logger = logging.getLogger("mapdb.pack")  # the pack contract's one log name, as before the split


def encode_batch(batch: dict, columns: dict, row_shapes: dict, dense_dtype: str,
                 last_candidate: int) -> tuple[int, dict]:
    """(B, the batch's per-tile columns as stored): shapes checked, masks bit-packed, dense
    features quantized when `dense_dtype` asks; ValueError naming the first bad key."""
    missing = [k for k in BATCH_KEYS + (("height",) if "height" in columns else ())
               if k not in batch]
    if missing:
        raise ValueError(f"pack batch lacks key(s) {missing}")
    b = len(batch["jpeg"])
    cols = {}
    for key, (_, dtype, _) in columns.items():
        if key == "dense_scale":
            continue  # made with the codes, below
        arr = np.asarray(batch[key])
        if key == "dense" and dense_dtype != "float16":
            if arr.shape != (b, *row_shapes["dense"]):
                raise ValueError(f"pack batch 'dense' must have shape "
                                 f"{(b, *row_shapes['dense'])}, got {arr.shape}")
            cols["dense"], cols["dense_scale"] = quantize_dense(arr, dense_dtype)
            continue
        if key == "mask":
            if arr.shape != (b, row_shapes["mask"][0], row_shapes["mask"][0]):
                raise ValueError(f"pack batch 'mask' must be ({b}, S, S) with S = tile_px, "
                                 f"got {arr.shape}")
            arr = np.packbits(arr.astype(bool), axis=-1, bitorder="big")
        elif arr.shape != (b, *row_shapes[key]):
            raise ValueError(f"pack batch {key!r} must have shape "
                             f"{(b, *row_shapes[key])}, got {arr.shape}")
        cols[key] = np.ascontiguousarray(arr.astype(dtype, casting="same_kind", copy=False))
    cand = cols["candidate"]
    if b and (cand[0] <= last_candidate or np.any(np.diff(cand) <= 0)):
        raise ValueError(f"pack batch candidates must increase past {last_candidate}, "
                         f"got {cand.tolist()}")
    return b, cols


def encode_imagery(jpegs: list[bytes], cols: dict, blob_end: int) -> None:
    """Add the image files' offsets into the byte stream (which ends at `blob_end`), their
    lengths and each tile's CRC to `cols`, the batch's encoded columns."""
    lengths = np.array([len(j) for j in jpegs], np.int64)
    if np.any(lengths == 0) or np.any(lengths >= 2 ** 31):
        raise ValueError("pack batch 'jpeg' entries must be non-empty and < 2 GiB")
    offsets = blob_end + np.concatenate([[0], np.cumsum(lengths)[:-1]])
    cols[JPEG_OFFSET] = offsets.astype("<i8")
    cols[JPEG_LENGTH] = lengths.astype("<i4")
    heights, scales = cols.get("height"), cols.get("dense_scale")
    cols[CRC] = np.array([tile_crc(cols["transform"][j], jpegs[j], cols["mask"][j],
                                   cols["dense"][j], None if heights is None else heights[j],
                                   None if scales is None else scales[j])
                          for j in range(len(jpegs))], "<u4")


def final_manifest(manifest: dict, update: dict, schema: int, tile_px: int, committed: int,
                   index_kind: str) -> dict:
    """The manifest a finished pack carries, checksums still empty; ValueError when the counts
    disagree with the committed rows or a required key is missing."""
    final = {**manifest, **update}
    final["schema_version"] = schema
    final.setdefault("mapdb_version", __version__)
    final.setdefault("created", datetime.now(timezone.utc).isoformat(timespec="seconds"))
    final["tile_px"] = int(tile_px)
    counts = dict(final.get("counts") or {})
    if counts.get("tiles", committed) != committed:
        raise ValueError(f"manifest counts.tiles={counts['tiles']} but {committed} rows "
                         f"were committed")
    final["counts"] = {**counts, "tiles": committed}
    index_info = dict(final.get("index") or {})
    final["index"] = {**index_info, "kind": index_kind,
                      "ntotal": int(index_info.get("ntotal", committed))}
    final["checksums"] = {}
    missing = [k for k in REQUIRED_MANIFEST_KEYS if k not in final]
    if missing:
        raise ValueError(f"pack manifest lacks required key(s) {missing}")
    return final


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
        self._columns = columns_for(row_shapes, dense_dtype)
        self.committed = int(f.attrs["committed"])
        self.last_candidate = int(f.attrs["last_candidate"])
        self._blob_end = 0
        if self.committed:
            last = self.committed - 1
            self._blob_end = int(f[JPEG_OFFSET][last]) + int(f[JPEG_LENGTH][last])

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
        row_shapes, layout = partial_layout(tile_px, global_dim, dense_shape, fingerprint,
                                            height_grid, dense_dtype)
        f = open_partial(path, layout, row_shapes, dense_dtype, manifest)
        writer = cls(f, path, manifest, row_shapes, dense_dtype)
        if writer.committed:
            logger.info("resuming %s at row %d (candidate %d)", path, writer.committed,
                        writer.last_candidate + 1)
        return writer

    def append(self, batch: dict) -> None:
        """Write one batch of B rows, flush, then commit it.

        Keys (first dim B): transform (B,6) f64 (a..f), bounds (B,4) f64, lonlat (B,5,2) f64,
        level, source (B,) i16, grid (B,2) i32 (row, col), valid (B,) f32, candidate (B,) i64
        strictly increasing past `last_candidate`, global (B,D) f32, dense (B,h,w,C) f16,
        jpeg list of B JPEG files (bytes), mask (B,S,S) bool.
        """
        b, cols = encode_batch(batch, self._columns, self._row_shapes, self.dense_dtype,
                               self.last_candidate)
        if b == 0:
            return
        jpegs = [bytes(j) for j in batch["jpeg"]]
        encode_imagery(jpegs, cols, self._blob_end)
        start, stop = self.committed, self.committed + b
        blob_stop = self._blob_end + int(cols[JPEG_LENGTH].sum(dtype=np.int64))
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
        final = final_manifest(self._manifest, manifest_update, self._schema,
                               self._row_shapes["mask"][0], self.committed, index_kind)
        index_bytes = np.ascontiguousarray(index_bytes, dtype=np.uint8).reshape(-1)
        try:
            for name in row_datasets(self._f):
                self._f[name].resize(self.committed, axis=0)
            self._f[JPEG_BYTES].resize(self._blob_end, axis=0)
            if INDEX in self._f:
                del self._f[INDEX]
            ids = self._f.create_dataset(INDEX, data=index_bytes)  # contiguous, written once
            ids.attrs["kind"] = index_kind
            self._f.flush()
            final["checksums"] = {n: dataset_sha256(self._f[n]) for n in walk_datasets(self._f)}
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
        close_quietly(self._f)

    def __enter__(self) -> "PackWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
