"""A build's plan before it starts: tiles per level, pack size, peak memory and time, and whether
the machine can take it (free disk at the output, available memory).

Everything is arithmetic on the tile counts (`tiling.count_tiles`), so a plan of a billion tiles
is refused in microseconds. The per-tile constants were measured on the development machine
(2-core x86-64, 1 thread, xfeat preset, `mapdb build` of the bundled 1536 px sample map at
256 / 512 / 1024 px tiles, batch 8; peak RSS 474 / 733 / 1136 MB, 1.0-1.7 s per megapixel of
tiles); they are estimates, said so where they are printed.
"""

from __future__ import annotations

import math
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Optional, Sequence

from mapdb.errors import InputError

JPEG_BYTES_PER_PX = 0.35  # tile JPEG at quality 90: 0.32 B/px measured on the sample map
DENSE_RATIO = 0.9  # float16 dense features after shuffle + gzip 1 (0.86 measured)
ROW_BYTES = 600  # the small per-tile columns, compressed (transform, bounds, lon/lat, ...)
FILE_BYTES = 256 * 1024  # HDF5 metadata and the manifest
BASE_MEM = 400e6  # python, torch, GDAL and the backbone, resident (241 MB measured + slack)
MODEL_BYTES_PER_PX = 120  # backbone activations per tile pixel in a batch
PREFETCH = 16  # tiles read ahead (build._prefetch depth)
READ_BYTES_PER_PX = 8  # a read tile: RGB + mask + the warp's buffers
SPEC_BYTES = 450  # one planned TileSpec in memory (424 B measured)
SECONDS_PER_MPX = 1.5  # feature extraction + reading + JPEG, per megapixel of tiles, 1 thread
DISK_MARGIN = 1.2  # the estimate x this must fit the free space


class PlanError(InputError):
    """The build would not fit the machine (disk or memory); `--force` builds anyway."""


@dataclass(frozen=True)
class BuildPlan:
    tiles_per_level: tuple[int, ...]  # candidates per level (tiles below --min-valid are skipped)
    gsds: tuple[float, ...]
    tile_px: int
    batch_size: int
    pack_bytes: float  # estimated pack size if every candidate is kept
    peak_bytes: float  # estimated peak resident memory
    seconds: float  # estimated build time on one thread of the measured machine
    disk_free: Optional[int]  # bytes free at the output folder (None: unknown)
    mem_available: Optional[int]  # bytes of memory available (None: unknown)

    @property
    def tiles(self) -> int:
        return sum(self.tiles_per_level)

    def problems(self) -> list[str]:
        """Why the machine cannot take the plan ([] = it fits)."""
        out = []
        if self.disk_free is not None and self.pack_bytes * DISK_MARGIN > self.disk_free:
            out.append(f"the pack needs ~{human(self.pack_bytes)} on disk and "
                       f"{human(self.disk_free)} is free")
        if self.mem_available is not None and self.peak_bytes > self.mem_available:
            out.append(f"the build needs ~{human(self.peak_bytes)} of memory and "
                       f"{human(self.mem_available)} is available")
        return out

    def format(self) -> str:
        levels = ", ".join(f"{n:,} at {g:g} m/px" for n, g in zip(self.tiles_per_level, self.gsds))
        return (f"plan: {self.tiles:,} candidate tiles of {self.tile_px} px ({levels}); estimated "
                f"(per-tile constants measured on a 2-core x86 CPU, mapdb/plan.py): pack "
                f"~{human(self.pack_bytes)}, peak memory ~{human(self.peak_bytes)}, time "
                f"~{duration(self.seconds)} on one thread")

    def check(self, force: bool = False) -> None:
        """Raise PlanError when the plan would not fit, unless `force`."""
        problems = self.problems()
        if problems and not force:
            raise PlanError(f"build refused: {'; '.join(problems)} ({self.tiles:,} tiles of "
                            f"{self.tile_px} px); raise --gsd, lower --tile-px, --overlap or "
                            f"--batch-size, clip the area, or pass --force to build anyway")


def make_plan(tiles_per_level: Sequence[int], gsds: Sequence[float], tile_px: int,
              batch_size: int, *, global_dim: int, dense_dim: int, dense_stride: int,
              out_dir: Path, already_bytes: int = 0) -> BuildPlan:
    """The plan of a build of these candidate counts; `already_bytes`: a partial pack being
    resumed (its size is already on disk)."""
    n = int(sum(tiles_per_level))
    px2 = float(tile_px) ** 2
    cells = (tile_px // max(1, dense_stride)) ** 2
    per_tile = (px2 * JPEG_BYTES_PER_PX + cells * dense_dim * 2 * DENSE_RATIO
                + global_dim * 4 + ROW_BYTES)
    index_bytes = n * global_dim * 4  # a flat index holds the descriptors
    pack_bytes = FILE_BYTES + n * per_tile + index_bytes
    in_flight = min(n, batch_size)
    peak = (BASE_MEM + in_flight * px2 * MODEL_BYTES_PER_PX
            + min(n, PREFETCH + batch_size) * px2 * READ_BYTES_PER_PX
            + n * SPEC_BYTES + 2 * index_bytes)  # descriptors + index at finalize
    return BuildPlan(tuple(int(t) for t in tiles_per_level), tuple(float(g) for g in gsds),
                     int(tile_px), int(batch_size), pack_bytes, peak,
                     n * px2 / 1e6 * SECONDS_PER_MPX,
                     _disk_free(out_dir, already_bytes), available_memory())


def _disk_free(out_dir: Path, already: int) -> Optional[int]:
    try:
        return int(shutil.disk_usage(out_dir).free) + int(already)
    except OSError:
        return None


def available_memory() -> Optional[int]:
    """Bytes of memory available to a new process: MemAvailable (Linux), else free pages."""
    try:
        with open("/proc/meminfo", encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return int(os.sysconf("SC_AVPHYS_PAGES")) * int(os.sysconf("SC_PAGE_SIZE"))
    except (ValueError, OSError, AttributeError):
        return None


def human(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB", "TB", "PB"):
        if abs(n) < 1000 or unit == "PB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.3g} {unit}"
        n /= 1000
    return f"{n:.3g} PB"


def duration(s: float) -> str:
    if not math.isfinite(s):
        return "forever"
    if s < 120:
        return f"{s:.0f} s"
    if s < 7200:
        return f"{s / 60:.0f} min"
    if s < 2 * 86400:
        return f"{s / 3600:.1f} h"
    return f"{s / 86400:.3g} days"
