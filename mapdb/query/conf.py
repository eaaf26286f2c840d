"""The query's configuration: one frozen record, validated once at start (`QueryConf.from_dict`).

Unknown keys, values of the wrong type, choices that are not offered and numbers out of range are
refused with one line naming the key and what it accepts; the `fine` sub-record is checked at the
same time, not per frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from mapdb.config import Conf, option
from mapdb.fine import FineConf


@dataclass(frozen=True)
class QueryConf(Conf):
    _name = "query conf"

    # retrieval
    top_k: int = option(5, "candidates verified per yaw hypothesis (1 = the paper's top-1)", min=1,
                        max=100)
    rerank: str = option("dense", "'dense': re-rank the global top-rerank_m by region-level dense "
                         "similarity; 'none': global descriptor only", choices=("dense", "none"))
    rerank_m: int = option(32, "global candidates re-ranked", min=1, max=1000)
    retrieval_only: bool = option(False, "ablation: report the retrieved tile's centre, no matching")
    # coarse and fine matching
    coarse: str = option("sascm", "'sascm' or 'none' (fine matching over the whole retrieved "
                         "tile)", choices=("sascm", "none"))
    head: Optional[Path] = option(None, "trained SASCM 4D-conv head weights; None = "
                                  "training-free SoftMNN")
    head_pool: int = option(2, "cells averaged per side before the trained head: the shipped "
                            "head learned on 12x12 frame / 16x16 tile grids, half the query's, "
                            "and the 4D convolutions cost 2^4 x less per halving", min=1, max=4)
    matcher: str = option("xfeat", "fine matcher: 'xfeat' (mutual NN), 'lighterglue', or 'sift' "
                          "(the classical baseline)", choices=("xfeat", "lighterglue", "sift"))
    fine_weights: Optional[Path] = option(None, "fine-tuned XFeat weights (`mapdb train fine`) "
                                          "for the fine matcher; None = the official XFeat")
    fine: FineConf = option(FineConf(), "mapdb.fine options (keypoints, RANSAC)")
    region_margin: float = option(1.5, "region B side = region A side x margin (+ 2 coarse cells)",
                                  min=1, max=10)
    fine_min_px: int = option(320, "upsample regions A/B until the frame's short side has this "
                              "many px", min=32, max=4096)
    fine_max_up: float = option(4.0, "... by at most this factor", min=1, max=16)
    fine_reuse_up: float = option(0.5, "reuse the previous frame's (or a cached) fine scale up to "
                                  "this many octaves finer than the ideal", min=0, max=4)
    fine_reuse_down: float = option(0.25, "... or this many octaves coarser", min=0, max=4)
    fine_tile_max_kp: int = option(8192, "keypoints of an upsampled tile (fine top_k x f^2, "
                                   "capped)", min=1, max=65536)
    # verification policy
    min_inliers: int = option(15, "inliers for an 'ok' fix", min=4, max=10000)
    distinct_ratio: float = option(0.7, "'ambiguous' when another place has more than this "
                                   "fraction of the best's evidence", min=0, max=1,
                                   min_open=True)
    distinct_m: float = option(15.0, "'another place': a verified position farther than this "
                               "from the best, metres", min=0, min_open=True)
    distinct_frac: float = option(0.1, "... and farther than this fraction of the frame's "
                                  "ground width (a high frame's candidates spread more)", min=0,
                                  max=1)
    accept_inliers: int = option(40, "stop trying hypotheses once a fix is this well verified",
                                 min=1, max=100000)
    scale_tol: float = option(1.6, "accepted homography scale range when the frame's gsd is "
                              "known", min=1, min_open=True)
    max_aniso: float = option(2.0, "accepted homography anisotropy (shear) at the frame centre",
                              min=1)
    max_rot_deg: float = option(30.0, "accepted residual rotation (at least half the sweep step "
                                "+ 7.5)", min=0, max=180, min_open=True)
    # camera pose
    position: str = option("camera", "what lat/lon report: 'camera' (the drone: the camera pose "
                           "solved from the fix) or 'centre' (the image centre's ground point, as "
                           "the paper)", choices=("camera", "centre"))
    pose_method: str = option("pnp", "'pnp' (IPPE/SQPnP + Levenberg-Marquardt) or 'homography' "
                              "(decomposition with K)", choices=("pnp", "homography"))
    attitude_sigma_deg: float = option(1.0, "1-sigma of a logged camera attitude (gimbal, "
                                       "autopilot), degrees: how much the pose trusts it, when "
                                       "the log does not say (its attitude_sigma_deg column)",
                                       min=0, min_open=True)
    free_tilt_sigmas_deg: tuple[float, ...] = option(
        (3.0,), "without a logged attitude: the tilt regimes a flight may fly in (1-sigma from "
        "nadir, degrees); with several, its fixes' evidence picks among them (e.g. [3, 10] for "
        "a fixed wing: better on co-registered maps, worse on cross-date ones; DESIGN)", min=0,
        min_open=True, max=90)
    pose_inflation: float = option(6.1, "reprojection residuals are worth this much less than "
                                   "independent ones (correlated matching errors); calibrated, and "
                                   "where each flight's estimate starts (learn_inflation)",
                                   min=1)
    learn_inflation: bool = option(True, "with a logged attitude, the flight's fixes re-estimate "
                                   "pose_inflation from how far their images' own tilts stray "
                                   "from the log's (the map pair's misregistration; DESIGN)")
    pose_floor_m: float = option(1.5, "1-sigma, metres, added east and north to every fix's "
                                 "covariance: where the map itself is off (a displacement the "
                                 "matches cannot show); calibrated", min=0, max=1000)
    max_alt_err: float = option(0.3, "refuse a fix whose camera height differs from the logged "
                                "altitude by more than this fraction", min=0, min_open=True)
    max_tilt_err_deg: float = option(10.0, "refuse a fix whose camera tilt differs from the logged "
                                     "attitude by more than this", min=0, min_open=True)
    # flight continuity
    independent: bool = option(False, "localize every frame alone (the paper); default: a track "
                               "filter over the flight gives search priors and gates fixes")
    track_accel: float = option(2.0, "track filter: white acceleration noise, m/s^2", min=0,
                                min_open=True)
    max_speed_mps: float = option(40.0, "fastest the platform flies, m/s (locks a track from "
                                  "its first two fixes)", min=0, min_open=True)
    max_gap_s: float = option(10.0, "a longer gap between frames drops the track lock", min=0,
                              min_open=True)
    track_misses: int = option(5, "frames in a row without a fix before the lock is dropped",
                               min=1, max=100000)
    gate_p: float = option(0.999, "gate of a locked track (chi-square probability, 2 dof): a "
                           "fix outside it is 'inconsistent'", choices=(0.99, 0.999))
    track_reset_inliers: int = option(120, "a fix this well verified overrides an inconsistent "
                                      "track, which restarts from it", min=1,
                                      max=100000)
    fix_floor_m: float = option(2.0, "added (1-sigma, metres) to every fix's uncertainty in the "
                                "track filter: what the covariance does not model", min=0)
    frame_interval_s: float = option(1.0, "time between frames that carry no timestamp, s",
                                     min=0, min_open=True)
    search_tilt_deg: float = option(15.0, "the track predicts the camera; the frame centre may "
                                    "be up to height x tan(this) away", min=0, max=80)
    # yaw hypotheses
    rotations: int = option(8, "yaw sweep size (the prior, its opposite, then 360/rotations "
                            "steps)", min=1, max=72)
    sweep: str = option("auto", "with a logged yaw: 'auto' sweeps until a fix verified the log's "
                        "offset, then only the likely hypotheses; 'always'; 'never' (prior and "
                        "opposite only)", choices=("auto", "always", "never"))
    yaw_tol_deg: float = option(10.0, "hypotheses closer than this to an earlier one are not "
                                "tried again", min=0, max=90, min_open=True)
    sweep_factor: float = option(2.0, "with a logged yaw, swept hypotheses need this x "
                                 "min_inliers", min=1)
    sweep_top_k: int = option(2, "... and verify only this many candidates", min=1, max=100)
    # frame
    gsd: Optional[float] = option(None, "frame ground resolution override, m/px", min=0,
                                  min_open=True, max=1000)
    decode_max_side: Optional[int] = option(None, "decode photos at most this big (None: what "
                                            "the pack level needs)", min=64,
                                            max=16384)
    weights: Optional[Path] = option(None, "backbone weights file for presets the user supplies")
    # caches
    tile_cache: int = option(64, "decoded tiles (and their fine features) kept in memory", min=1,
                             max=4096)
    dense_cache: int = option(1024, "tiles' dense features kept in memory (float16, ~128 KB "
                              "each)", min=1, max=65536)

    @property
    def min_verified(self) -> int:
        """Inliers an 'ok' fix needs (none for the retrieval-only ablation)."""
        return 0 if self.retrieval_only else self.min_inliers
