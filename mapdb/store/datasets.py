"""Reads of one open pack file: each read of a damaged chunk reported as a DamagedPackError
naming the dataset, open datasets kept (each keeps its chunk cache), and whole per-tile columns
read on first use and cached read-only (nothing is read at open: a 100,000-tile pack opens in
~5 ms, benchmarks/index.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import h5py
import numpy as np

from mapdb.errors import DamagedPackError
from mapdb.store.layout import COLUMNS, JPEG_BYTES, JPEG_LENGTH, JPEG_OFFSET


def _short(exc: BaseException) -> str:
    return str(exc).splitlines()[0][:200] if str(exc) else type(exc).__name__


class Datasets:
    """The datasets of the pack file `f` at `path`. `columns`: batch key -> cached column."""

    def __init__(self, f: h5py.File, path: Path) -> None:
        self.f = f
        self.path = path
        self.columns: dict[str, np.ndarray] = {}  # whole columns, read on first use
        self._handles: dict[str, h5py.Dataset] = {}  # open datasets keep their chunk cache

    def read(self, name: str, sel: Any = ()) -> np.ndarray:
        """`dataset[sel]`, with a damaged chunk reported as a DamagedPackError naming the
        dataset."""
        try:
            ds = self._handles.get(name)
            if ds is None:
                ds = self._handles[name] = self.f[name]
            return ds[sel]
        except OSError as exc:
            err = DamagedPackError(f"{self.path}: cannot read /{name} ({_short(exc)}); the pack "
                                   f"is damaged: run `mapdb verify {self.path}` and rebuild it")
            err.what = f"/{name} cannot be read: {_short(exc)}"
            raise err from None

    def column(self, key: str) -> np.ndarray:
        """A whole per-tile column (a `COLUMNS` key or a dataset name), cached read-only."""
        if key not in self.columns:
            name = COLUMNS[key][0] if key in COLUMNS else key
            arr = np.asarray(self.read(name))
            arr.setflags(write=False)
            self.columns[key] = arr
        return self.columns[key]

    def cell(self, key: str, i: int) -> np.ndarray:
        """Row `i` of a per-tile column: from the column when it is already cached, else one row
        from the file (a query touches a few tiles of a pack that may hold millions)."""
        col = self.columns.get(key)
        return col[i] if col is not None else self.read(COLUMNS[key][0], i)

    def image(self, i: int) -> bytes:
        """Tile `i`'s image file, cut from the byte stream."""
        off, n = int(self.read(JPEG_OFFSET, i)), int(self.read(JPEG_LENGTH, i))
        return self.read(JPEG_BYTES, slice(off, off + n)).tobytes()

    def close(self) -> None:
        self._handles.clear()
