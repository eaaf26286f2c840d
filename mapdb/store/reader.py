"""Reading a finished pack: `Pack` opens it (`opening.open_finished`), then serves the per-tile
columns whole and cached, single tiles (georeference, imagery, mask, terrain heights), dense
features decoded from their stored encoding, and the faiss index. Every tile is checked against
its CRC on its first read (`tilecheck.TileChecks`)."""

from __future__ import annotations

import hashlib
import io
import logging
from functools import cached_property
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from affine import Affine

from mapdb.errors import DamagedPackError, PackError
from mapdb.store.codec import dense_encoding, dequantize_dense
from mapdb.store.datasets import Datasets
from mapdb.store.layout import (COLUMNS, CRC, DENSE_SCALE, HEIGHT, INDEX, JPEG_BYTES, JPEG_LENGTH,
                                JPEG_OFFSET)
from mapdb.store.opening import open_finished
from mapdb.store.tilecheck import TileChecks
from mapdb.types import Tile, TileSpec

logger = logging.getLogger("mapdb.pack")  # the pack contract's one log name, as before the split


class Pack:
    """A finished pack, opened read-only. Use as a context manager or call `close()`.

    Attributes: path, manifest (dict), n (tiles), tile_px, levels (GSD m/px per level), crs.
    """

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._f, self.manifest, self.version = open_finished(self.path)
        self.n = int(self._f[COLUMNS["transform"][0]].shape[0])
        self.tile_px = int(self.manifest["tile_px"])
        self.levels: list[float] = [float(g) for g in self.manifest["levels"]]
        self._data = Datasets(self._f, self.path)
        self._cache = self._data.columns  # whole columns, read on first use
        self._index = None
        # per-tile checks: each tile is checked once, on its first read
        self.has_crc = CRC in self._f and self.version >= 3
        self._checks = TileChecks(self.path, self.n, self._f[CRC] if self.has_crc else None,
                                  self._rows)
        if not self.has_crc:
            logger.info("%s is a schema %d pack without per-tile checksums: damaged imagery is "
                        "not noticed at query time; `mapdb verify` checks it, a rebuild adds them",
                        self.path, self.version)

    # -- lifecycle -----------------------------------------------------------------------------
    def close(self) -> None:
        self._data.close()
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

    # -- per-tile checks and columns ----------------------------------------------------------------
    @property
    def damaged(self) -> dict[int, str]:
        """tile -> why it is refused, for the tiles checked so far."""
        return self._checks.damaged

    def _rows(self, i: int) -> dict:
        """Everything stored for tile `i` that `tile_crc` covers, read from the file."""
        off, n = int(self._data.read(JPEG_OFFSET, i)), int(self._data.read(JPEG_LENGTH, i))
        return {"transform": self._data.cell("transform", i),
                "jpeg": self._data.read(JPEG_BYTES, slice(off, off + n)).tobytes(),
                "mask": self._data.read(COLUMNS["mask"][0], i),
                "dense": self._data.read(COLUMNS["dense"][0], i),
                "height": self._data.read(HEIGHT, i) if HEIGHT in self._f else None,
                "dense_scale": self._data.read(DENSE_SCALE, i) if self.dense_quantized else None}

    def tile_damage(self, i: int) -> Optional[str]:
        """Why tile `i` cannot be trusted (its rows fail their CRC or cannot be read), None when
        it is sound. Checked on the first call, then remembered (`damaged`)."""
        return self._checks.damage(self._row(i))

    def _sound(self, i: int) -> Optional[dict]:
        """Raise DamagedTileError for a damaged tile; the rows the check just read, if any."""
        return self._checks.sound(self._row(i))

    def _column(self, key: str) -> np.ndarray:
        """A whole per-tile column, read on first use and cached read-only."""
        return self._data.column(key)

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

    def spec(self, i: int) -> TileSpec:
        """Where tile `i` sits (no pixels)."""
        i = self._row(i)
        level = int(self._data.cell("level", i))
        row, col = (int(v) for v in self._data.cell("grid", i))
        return TileSpec(index=i, level=level, gsd=self.levels[level],
                        source=int(self._data.cell("source", i)), grid_row=row, grid_col=col,
                        size=self.tile_px,
                        transform=Affine(*(float(v) for v in self._data.cell("transform", i))))

    def jpeg(self, i: int) -> bytes:
        """The stored JPEG file of tile `i` (DamagedTileError when the tile is damaged)."""
        i = self._row(i)
        rows = self._sound(i)
        if rows is not None:
            return rows["jpeg"]
        return self._data.image(i)

    def mask(self, i: int) -> np.ndarray:
        """(S, S) bool valid-pixel mask of tile `i`."""
        i = self._row(i)
        self._sound(i)
        packed = self._data.read(COLUMNS["mask"][0], i)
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
                rows = {"dense": self._data.read(name, int(i)),
                        "dense_scale": self._data.read(DENSE_SCALE, int(i))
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
        return np.asarray(rows["height"] if rows is not None else self._data.read(HEIGHT, i),
                          np.float32)

    def index(self, check: bool = True):
        """The deserialized faiss index over `global_desc()` (cached). `check`: its bytes must
        match their sha256 in the manifest (the index is stored uncompressed, so nothing else
        would notice a flipped byte); DamagedPackError when not."""
        if self._index is None:
            from mapdb import index as faiss_index

            raw = self._data.read(INDEX)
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
