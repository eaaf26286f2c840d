"""What to try for a frame: at which pack level and scale, under which yaw hypotheses.

Scale: with the frame's ground resolution known (altitude x field of view, or `gsd`), the
nearest pack level, with the homography's scale bounded by `scale_tol`; unknown, every level,
assuming the frame spans about three quarters of a tile, with a wide scale range.

Yaw: the logged yaw is a prior, not a fact (DJI photos of one pass can face the other way from
what their XMP says). The prior corrected by the offset a previous fix verified, the prior, its
opposite, then an even sweep; without a prior the sweep alone. Swept hypotheses beyond the
likely ones are long shots: they verify fewer candidates and need more inliers.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

from mapdb import prepare
from mapdb.errors import FrameError
from mapdb.query.conf import QueryConf
from mapdb.types import Frame, Status

UNKNOWN_SCALE_FILL = 0.75  # without altitude: the frame is assumed to span this much of a tile
UNKNOWN_SCALE_RANGE = (0.33, 3.0)
MAX_LEVEL_RATIO = 64.0  # a frame this much finer or coarser than every level cannot match


@dataclass(frozen=True)
class ScalePlan:
    level: int  # pack level to match at
    frame_gsd: float  # assumed m/px of the full-resolution frame
    scale_range: tuple[float, float]  # accepted homography scale (frame at level gsd -> tile)
    known: bool  # the frame's scale came from its metadata


@dataclass(frozen=True)
class YawHypothesis:
    yaw: float  # heading of the image top tried, degrees clockwise from north
    swept: bool  # beyond the likely hypotheses (needs `sweep_factor` x the inliers)
    top_k: int  # candidates to verify
    factor: float  # inlier bar multiplier


def above_terrain(frame: Frame, ground: Optional[float]) -> Frame:
    """A frame logging only its height in the terrain's datum (alt_amsl_m): its height above
    the ground at a pack's typical terrain height `ground` (the scale plan tolerates the rest;
    the pose then measures the real height). Other frames as they are."""
    import dataclasses

    if frame.alt_agl_m is not None or frame.alt_amsl_m is None or ground is None:
        return frame
    if frame.alt_amsl_m - ground <= 0:
        return frame
    return dataclasses.replace(frame, alt_agl_m=frame.alt_amsl_m - ground)


def frame_gsd(frame: Frame, conf: QueryConf) -> Optional[float]:
    return conf.gsd or frame.gsd()


def scale_plans(frame: Frame, conf: QueryConf, levels: Sequence[float], tile_px: int,
                full_width: int) -> list[ScalePlan]:
    """The levels to try, best first; FrameError(NO_SCALE) when the frame cannot match any."""
    g = frame_gsd(frame, conf)
    if g is not None:
        level = prepare.nearest_level(g, levels)
        ratio = g / levels[level]
        if not 1 / MAX_LEVEL_RATIO <= ratio <= MAX_LEVEL_RATIO:
            raise FrameError(Status.NO_SCALE, f"frame gsd {g:.3f} m/px is far from every pack "
                             f"level {list(levels)}")
        return [ScalePlan(level, g, (1 / conf.scale_tol, conf.scale_tol), True)]
    return [ScalePlan(lv, lg * UNKNOWN_SCALE_FILL * tile_px / full_width, UNKNOWN_SCALE_RANGE,
                      False) for lv, lg in enumerate(levels)]


@dataclass
class YawMemory:
    """How a flight's logged yaw relates to the truth, learned from its fixes."""

    offset: Optional[float] = None  # verified (estimated - logged) yaw of the last fix, [0, 360)

    def learn(self, logged: Optional[float], estimated: Optional[float]) -> None:
        if logged is not None and estimated is not None:
            self.offset = (estimated - logged) % 360.0

    def sweep_needed(self, mode: str) -> bool:
        """Sweep beyond the likely hypotheses? 'auto': until a fix verified the offset."""
        return mode == "always" or (mode == "auto" and self.offset is None)


def yaw_plan(prior: Optional[float], conf: QueryConf, memory: YawMemory) -> list[YawHypothesis]:
    tol = conf.yaw_tol_deg
    off = memory.offset
    first = None
    # a small offset is the noise of the last estimate: the log itself is the better prior
    if prior is not None and off is not None and min(off, 360.0 - off) > tol:
        first = prior + off
    n_likely = len(prepare.yaw_hypotheses(prior, 1, first, tol))
    yaws = prepare.yaw_hypotheses(prior, conf.rotations, first, tol)
    if prior is not None and not memory.sweep_needed(conf.sweep):
        yaws = yaws[:n_likely]
    out = []
    for k, yaw in enumerate(yaws):
        swept = prior is not None and k >= n_likely
        out.append(YawHypothesis(yaw, swept, min(conf.top_k, conf.sweep_top_k) if swept
                                 else conf.top_k, conf.sweep_factor if swept else 1.0))
    return out
