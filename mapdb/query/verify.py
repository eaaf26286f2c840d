"""The verification policy: which verified candidate is the fix, and when there is none.

Pure decisions over `Candidate` records (no models, no pack): a candidate counts when its
inliers reach its own bar (`min_inliers` x `factor`: a swept yaw hypothesis, one try among
many, must be better verified); the best by score wins; it is refused as AMBIGUOUS when another
place has almost as much evidence; NO_MATCH when nothing passes.

"Another place" is farther than `distinct_m` and than `distinct_frac` of the frame's ground
width: overlapping tiles verify one frame at centres that differ by a few frame pixels, i.e. by
a share of the footprint (on cross-date NAIP flights at 1-1.8 km, not the benchmark's dates, up
to 4 % of the width, 80 m; a wrong tile lay 28 % or more away), so a fixed radius in metres
called a high frame's own overlapping tiles rivals.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np

from mapdb.query.conf import QueryConf
from mapdb.types import Status


@dataclass
class Candidate:
    """A retrieved tile and, once verified, where it puts the frame."""

    tile: int
    retrieval: float  # similarity of the retrieval stage (global or dense re-rank)
    inliers: int = 0
    score: float = 0.0
    factor: float = 1.0  # its inlier bar is min_inliers x this
    yaw: Optional[float] = None  # estimated heading of the image top (grid north)
    center_px: Optional[tuple[float, float]] = None  # frame centre in tile px
    xy: Optional[tuple[float, float]] = None  # frame centre in the working CRS
    match: object = None  # the `match.Match` that verified it
    prep: object = None  # the `prepare.Prepared` hypothesis it was verified under
    level: int = 0

    @property
    def evidence(self) -> float:
        """Inliers in units of its own bar: a fix from a try among many counts for less."""
        return self.inliers / self.factor


@dataclass(frozen=True)
class Decision:
    status: Status
    best: Optional[Candidate] = None
    rival: Optional[Candidate] = None
    message: str = ""


def distance(a: Sequence[float], b: Sequence[float]) -> float:
    return float(np.hypot(a[0] - b[0], a[1] - b[1]))


class Policy:
    def __init__(self, conf: QueryConf) -> None:
        self.conf = conf

    def passes(self, cand: Candidate) -> bool:
        return cand.inliers >= self.conf.min_verified * cand.factor

    def settled(self, best: Optional[Candidate]) -> bool:
        """Stop trying hypotheses: the best is verified well enough."""
        return best is not None and (best.inliers >= self.conf.accept_inliers
                                     or self.conf.retrieval_only)

    def best(self, verified: Sequence[Candidate]) -> Optional[Candidate]:
        """The highest-scoring candidate that reaches its bar."""
        ok = [v for v in verified if self.passes(v)]
        return max(ok, key=lambda v: v.score, default=None)

    def distinct(self, width_m: Optional[float] = None) -> float:
        """Metres between two places for a frame whose footprint is `width_m` wide."""
        if width_m is None or not width_m > 0:
            return self.conf.distinct_m
        return max(self.conf.distinct_m, self.conf.distinct_frac * width_m)

    def seen(self, xy: Sequence[float], verified: Sequence[Candidate],
             radius: Optional[float] = None) -> bool:
        """Overlapping tiles show the same ground: a candidate whose coarse match puts the frame
        where an earlier one already verified it well adds nothing (not even a rival)."""
        r = self.conf.distinct_m if radius is None else radius
        return any(v.inliers >= self.conf.accept_inliers and v.xy is not None
                   and distance(v.xy, xy) <= r for v in verified)

    def rival(self, best: Candidate, verified: Sequence[Candidate],
              radius: Optional[float] = None) -> Optional[Candidate]:
        """The best-verified candidate that puts the frame somewhere else (farther than
        `radius`, default `distinct_m`)."""
        if self.conf.retrieval_only or best.xy is None:
            return None
        r = self.conf.distinct_m if radius is None else radius
        others = [v for v in verified if v is not best and v.xy is not None
                  and distance(v.xy, best.xy) > r]
        return max(others, key=lambda v: v.evidence, default=None)

    @property
    def gate_d2(self) -> float:
        from mapdb.query.track import CHI2_2D

        return CHI2_2D[self.conf.gate_p]

    def gate(self, d2: float, inliers: int) -> Status:
        """A fix `d2` (squared Mahalanobis distance) from a locked track's prediction: OK inside
        the gate, OK outside it only when verified far better than a track's frame (the track
        then restarts from it), otherwise INCONSISTENT."""
        if d2 <= self.gate_d2 or inliers >= self.conf.track_reset_inliers:
            return Status.OK
        return Status.INCONSISTENT

    def decide(self, verified: Sequence[Candidate], radius: Optional[float] = None) -> Decision:
        """The fix among `verified`; `radius`: metres between two places (`distinct`)."""
        best = self.best(verified)
        if best is None:
            top = max(verified, key=lambda v: v.inliers, default=None)
            n = 0 if top is None else top.inliers
            return Decision(Status.NO_MATCH, top,
                            message=f"best candidate has {n} plausible inliers, not enough")
        rival = self.rival(best, verified, radius)
        if rival is not None and rival.evidence > self.conf.distinct_ratio * best.evidence:
            # Two places explain the frame about equally well: a guess, not a fix.
            return Decision(Status.AMBIGUOUS, best, rival,
                            f"{best.inliers} inliers at tile {best.tile} but {rival.inliers} at "
                            f"tile {rival.tile}, elsewhere")
        return Decision(Status.OK, best, rival)
