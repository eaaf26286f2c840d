"""The pack's tiles as the query needs them, each made once and kept while it is used.

Consecutive frames of a flight revisit the same tiles, so their decoded imagery, their dense
coarse features and their fine keypoints (per matching scale) are kept in least-recently-used
caches of bounded size.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Callable, Hashable, Optional

import numpy as np


class LRU:
    """A bounded mapping that forgets the least recently used entry first."""

    def __init__(self, maxsize: int) -> None:
        if maxsize < 1:
            raise ValueError(f"LRU size must be >= 1, got {maxsize}")
        self.maxsize = int(maxsize)
        self._d: OrderedDict = OrderedDict()
        self.hits = self.misses = 0

    def get(self, key: Hashable, make: Callable[[], Any]) -> Any:
        """The cached value of `key`, made by `make()` on a miss."""
        if key in self._d:
            self._d.move_to_end(key)
            self.hits += 1
            return self._d[key]
        self.misses += 1
        value = make()
        self._d[key] = value
        if len(self._d) > self.maxsize:
            self._d.popitem(last=False)
        return value

    def __len__(self) -> int:
        return len(self._d)

    def keys(self) -> list:
        return list(self._d)

    def __contains__(self, key: Hashable) -> bool:
        return key in self._d


class TileCache:
    """Decoded tiles, dense features and fine keypoints of one pack.

    `fine(tile, f, detect)` computes keypoints with `detect(image, mask, f)` (the matcher's
    job) once per (tile, scale).
    """

    def __init__(self, pack, tiles: int = 64, dense: int = 1024) -> None:
        self.pack = pack
        self._images = LRU(tiles)
        self._dense = LRU(dense)
        self._fine = LRU(tiles)
        self._heights = LRU(dense)
        self._median_height: Optional[float] = None

    def usable(self, cands: list, n: Optional[int] = None) -> list:
        """The first `n` (all) candidates whose tile is sound, checking each tile once
        (`Pack.tile_damage`): a damaged tile is skipped, and the pack counts it."""
        out = []
        for c in cands:
            if n is not None and len(out) >= n:
                break
            if self.pack.tile_damage(c.tile) is None:
                out.append(c)
        return out

    def image(self, tile: int):
        """`mapdb.types.Tile` with decoded RGB pixels and mask."""
        return self._images.get(tile, lambda: self.pack.tile(tile))

    def dense(self, tile: int) -> np.ndarray:
        """(h, w, C) float16 dense coarse features."""
        return self._dense.get(tile, lambda: self.pack.dense([tile])[0].astype(np.float16))

    def heights(self, tile: int) -> Optional[np.ndarray]:
        """(G, G) terrain heights of the tile's lattice, unknown samples filled with the mean of
        the known ones; None without terrain (a pack built without --dem)."""
        from mapdb.terrain import unknown_to_plane

        return self._heights.get(tile, lambda: unknown_to_plane(self.pack.heights(tile)))

    def height_at(self, x: float, y: float, level: int) -> Optional[float]:
        """Terrain height at a working-CRS point, from the tile of `level` whose centre is nearest
        among those holding it; None without terrain or outside the pack."""
        from mapdb.terrain import grid_height

        if not self.pack.has_heights:
            return None
        b = self.pack.bounds()
        inside = np.flatnonzero((b[:, 0] <= x) & (x <= b[:, 2]) & (b[:, 1] <= y) & (y <= b[:, 3])
                                & (self.pack.levels_col() == level))
        inside = np.array([t for t in inside if self.pack.tile_damage(int(t)) is None], np.int64)
        if len(inside) == 0:
            return None
        cx, cy = (b[inside, 0] + b[inside, 2]) / 2, (b[inside, 1] + b[inside, 3]) / 2
        tile = int(inside[np.argmin(np.hypot(cx - x, cy - y))])
        hts = self.heights(tile)
        if hts is None:
            return None
        col, row = ~self.pack.spec(tile).transform @ (x, y)
        return float(grid_height(hts, self.pack.tile_px, np.array([[col, row]]))[0])

    def median_height(self) -> Optional[float]:
        """A typical terrain height of the pack (from a sample of tiles), None without terrain."""
        if self._median_height is None and self.pack.has_heights:
            ids = np.unique(np.linspace(0, self.pack.n - 1, min(64, self.pack.n)).astype(int))
            vals = [h for i in ids if self.pack.tile_damage(int(i)) is None
                    for h in [self.pack.heights(int(i))] if h is not None]
            known = np.concatenate([v[np.isfinite(v)] for v in vals]) if vals else np.zeros(0)
            self._median_height = float(np.median(known)) if known.size else None
        return self._median_height

    def fine(self, tile: int, f: float, detect: Callable[[np.ndarray, np.ndarray, float], dict]
             ) -> dict:
        """Fine keypoints of the whole tile upsampled by f (keypoints in tile px x f)."""
        def make() -> dict:
            t = self.image(tile)
            return detect(t.array, t.mask, f)

        return self._fine.get((tile, f), make)

    def fine_scales(self, tile: int) -> list[float]:
        """The scales `tile`'s fine keypoints are cached at (without touching the LRU order)."""
        return [f for (t, f) in self._fine.keys() if t == tile]
