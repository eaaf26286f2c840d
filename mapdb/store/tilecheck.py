"""Per-tile checks at read time: a tile's stored rows against its CRC32 in `/tiles/crc`, once
per tile, on its first read. A damaged tile is recorded (`damaged`) and refused with a
DamagedTileError, so a query skips it and says so."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable, Optional

import h5py
import numpy as np

from mapdb.errors import DamagedPackError, DamagedTileError
from mapdb.store.codec import tile_crc
from mapdb.store.layout import CRC

logger = logging.getLogger("mapdb.pack")  # the pack contract's one log name, as before the split


class TileChecks:
    """Which tiles of one open pack can be trusted.

    `read_rows(i)` reads everything `tile_crc` covers of tile `i` (a DamagedPackError when it
    cannot); `crc` is the pack's `/tiles/crc`, None for a pack without one (schema 1 and 2),
    whose tiles fail only when their rows cannot be read.
    """

    def __init__(self, path: Path, n: int, crc: Optional[h5py.Dataset],
                 read_rows: Callable[[int], dict]) -> None:
        self.path = path
        self.n = n
        self._crc_ds = crc
        self._read_rows = read_rows
        self.damaged: dict[int, str] = {}  # tile -> why it is refused
        self._checked: set[int] = set()
        self._fresh: Optional[tuple[int, dict]] = None  # the rows the last check read
        self._crc: Optional[np.ndarray] = None

    def _crc_of(self, i: int) -> Optional[int]:
        """The stored CRC of tile `i`; None when it cannot be read (its chunk is damaged)."""
        if self._crc is None:  # the whole column, chunk by chunk: a bad chunk costs its rows
            ds = self._crc_ds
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

    def damage(self, i: int) -> Optional[str]:
        """Why tile `i` (a valid row) cannot be trusted, None when it is sound; checked on the
        first call, then remembered."""
        if i in self._checked:
            return self.damaged.get(i)
        self._checked.add(i)
        why = None
        try:
            rows = self._read_rows(i)
        except DamagedPackError as exc:
            why = getattr(exc, "what", str(exc))
        else:
            if self._crc_ds is not None:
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

    def sound(self, i: int) -> Optional[dict]:
        """Raise DamagedTileError for a damaged tile; the rows the check just read, if any."""
        why = self.damage(i)
        if why is not None:
            raise DamagedTileError(i, f"{self.path}: tile {i} is damaged ({why}); run "
                                      f"`mapdb verify {self.path}`")
        fresh, self._fresh = self._fresh, None
        return fresh[1] if fresh is not None and fresh[0] == i else None
