"""`mapdb query`: localize every frame of a flight against a pack.

Per frame, under each scale and yaw hypothesis (`hypotheses`):
  1. prepare: resample the frame to the pack level's resolution and rotate it north-up;
  2. retrieve: the top-k tiles (global descriptor via FAISS, dense re-rank; `retrieve`);
  3. coarse: SASCM finds region B, where the frame centre lands in each tile (`mapdb.coarse`);
  4. fine: keypoints of region A (frame centre) and region B matched, robust homography,
     plausibility (`match`);
  5. decide: the verification policy picks the fix or says why there is none (`verify`);
  6. geometry: frame centre -> tile px -> working CRS -> WGS84.
A frame that fails gets a `Status` and never stops the run; fixes.csv is written as the flight
goes (`output`).
"""

from __future__ import annotations

import dataclasses
import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from pprint import pformat
from typing import Any, Mapping, Optional, Union

import numpy as np

from mapdb.errors import FrameError, InputError, MapdbError, PackError
from mapdb.query.conf import QueryConf
from mapdb.query.hypotheses import ScalePlan, YawHypothesis, YawMemory
from mapdb.query.output import FIX_COLUMNS, STAGES, FixWriter, format_summary, write_fixes
from mapdb.query.track import Flight, SearchPrior, StartPrior, Track
from mapdb.query.verify import Candidate, Policy
from mapdb.types import Fix, Frame, Position, Status

__all__ = ["FIX_COLUMNS", "STAGES", "Localizer", "QueryConf", "QueryResult", "format_summary",
           "query", "write_fixes"]

logger = logging.getLogger(__name__)
ConfLike = Union[QueryConf, Mapping[str, Any], None]


@dataclass
class Timer:
    ms: dict = field(default_factory=dict)

    @contextmanager
    def __call__(self, stage: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.ms[stage] = self.ms.get(stage, 0.0) + 1000 * (time.perf_counter() - t0)


@dataclass(frozen=True)
class Shot:
    """One decoded frame as the stages need it."""

    frame: Frame
    image: np.ndarray  # decoded pixels (possibly smaller than the full image)
    k: Any  # `camera.Intrinsics` of the decoded image, None when the focal length is unknown
    rectify: Optional[np.ndarray]  # nadir homography of a frame with a logged tilt, else None

    @property
    def size(self) -> tuple[int, int]:
        return self.image.shape[1], self.image.shape[0]


MIN_RECTIFY_DEG = 0.5  # a logged tilt below this is not worth a perspective warp


def _chw(hwc: np.ndarray):
    import torch

    return torch.from_numpy(np.ascontiguousarray(np.asarray(hwc, np.float32).transpose(2, 0, 1)))


class Localizer:
    """The pack, the models and the caches; `localize(frame)` -> Fix. Frames are expected in
    flight order (what a fix teaches carries to the next frame); `new_flight()` between flights."""

    def __init__(self, pack_path: Path, conf: ConfLike = None, device: str = "cpu"):
        from mapdb import extract
        from mapdb.models import load_model
        from mapdb.pack import Pack
        from mapdb.query.cache import TileCache
        from mapdb.query.match import Matcher
        from mapdb.query.retrieve import Retriever

        self.conf = c = QueryConf.coerce(conf)
        self.pack = Pack(Path(pack_path))
        m = self.pack.manifest
        self.levels = list(m["levels"])
        self.tile_px = int(m["tile_px"])
        self.crs_name = m.get("crs", "")
        backbone, info = extract.load_backbone(m["preset"], c.weights, device=device)
        self._check_models(info)
        self.matcher = Matcher(c, device)
        self.head = load_model("sascm", weights=c.head, device=device) if c.head else None
        self.tiles = TileCache(self.pack, c.tile_cache, c.dense_cache)
        self.retriever = Retriever(self.pack, backbone, self.tiles, c, device)
        self.policy = Policy(c)
        self.flight = Flight(Track(c.track_accel, c.max_speed_mps, c.max_gap_s, c.track_misses,
                                   c.gate_p), c.frame_interval_s)
        # the retrieval-only ablation's "fixes" are tile centres: nothing a track can follow
        self.tracking = not (c.independent or c.retrieval_only)
        b = self.pack.bounds()
        self._centres = np.column_stack([(b[:, 0] + b[:, 2]) / 2, (b[:, 1] + b[:, 3]) / 2])
        logger.debug("query conf\n%s", pformat(c.to_dict()))

    @property
    def yaw(self) -> YawMemory:
        """How this flight's logged yaw relates to the truth (learned from its fixes)."""
        return self.flight.yaw

    def set_start(self, prior: Optional[StartPrior]) -> None:
        """Search the flight's first frames within `prior` (until the track locks); refused when
        the prior lies wholly outside the pack."""
        from mapdb import geo

        if prior is None:
            self.flight.start = None
            return
        x, y = (float(v[0]) for v in geo.from_lonlat([prior.lon], [prior.lat], self.pack.crs))
        d = np.hypot(self._centres[:, 0] - x, self._centres[:, 1] - y)
        reach = self.tile_px * max(self.levels) / np.sqrt(2)
        if not np.any(d <= prior.radius_m + reach):
            raise InputError(f"--prior {prior.lat},{prior.lon},{prior.radius_m:g}: lies outside "
                             f"the pack {self.pack.path} (nearest tile {d.min():.0f} m away); "
                             "check the coordinates (LAT,LON order) or the pack")
        self.flight.start = SearchPrior(np.array([x, y]), prior.radius_m, "start")

    def new_flight(self) -> None:
        """Forget what the previous frames taught (track, yaw offset): the next frame starts a
        flight. The pack's caches stay."""
        self.flight.reset()

    def observe(self, frame: Frame, fix: Fix) -> None:
        """Learn from a fix of this flight (made now, or read back when a query resumes): the
        yaw offset, and the track (an accepted fix updates it, anything else is a miss)."""
        fl = self.flight
        t = fl.time_of(frame.timestamp)
        if fix.ok:
            fl.yaw.learn(frame.yaw_deg, fix.yaw_deg)
            fl.heading = fix.yaw_deg
            if self.tracking and fix.x is not None:
                fl.track.offer(t, (fix.x, fix.y), self._fix_cov(frame, fix))
            fl.fixes += 1
        elif frame.status is None:
            fl.track.miss()
        fl.t_last = t

    def _fix_cov(self, frame: Frame, fix: Fix) -> np.ndarray:
        """A fix's position covariance for the track (m^2), with the floor of what it does not
        model; an image-centre fix (no pose) is the camera's position only within the tilt."""
        floor = self.conf.fix_floor_m ** 2 * np.eye(2)
        if fix.sigma_e_m is not None and fix.sigma_n_m is not None:
            return np.array([[fix.sigma_e_m ** 2, fix.cov_en_m2 or 0.0],
                             [fix.cov_en_m2 or 0.0, fix.sigma_n_m ** 2]]) + floor
        alt = fix.alt_m or frame.alt_agl_m or 100.0
        return floor + (alt * np.tan(np.radians(3.0))) ** 2 * np.eye(2)

    def _check_models(self, info: dict) -> None:
        want = self.pack.manifest["models"]["backbone"]
        for key in ("backbone", "weights_sha256", "global_dim", "dense_dim", "dense_stride"):
            if want.get(key) != info.get(key):
                raise PackError(
                    f"{self.pack.path}: built with {want.get('backbone')} weights "
                    f"{str(want.get('weights_sha256'))[:12]} but this mapdb loads {info.get('backbone')} "
                    f"weights {str(info.get('weights_sha256'))[:12]} ({key} differs); rebuild the pack "
                    f"or supply the weights it was built with")

    # -- one frame ---------------------------------------------------------------------------
    def localize(self, frame: Frame) -> Fix:
        timer = Timer()
        t0 = time.perf_counter()
        try:
            fix = self._localize(frame, timer)
        except FrameError as exc:
            fix = Fix(frame.name, exc.status, message=str(exc))
        except (KeyboardInterrupt, MemoryError):
            raise
        except MapdbError as exc:  # e.g. a tile of a damaged pack: this frame, not the flight
            fix = Fix(frame.name, Status.ERROR, message=str(exc))
        except Exception as exc:  # one bad frame never stops a flight
            logger.warning("%s: internal error %s: %s", frame.name, type(exc).__name__, exc,
                           exc_info=logger.isEnabledFor(logging.DEBUG))
            fix = Fix(frame.name, Status.ERROR, message=f"{type(exc).__name__}: {exc}")
        fix.ms = {k: round(v, 1) for k, v in timer.ms.items()}
        fix.ms_total = round(1000 * (time.perf_counter() - t0), 1)
        self.observe(frame, fix)
        return fix

    def _localize(self, frame: Frame, timer: Timer) -> Fix:
        from mapdb.query import hypotheses

        if frame.status is not None:
            raise FrameError(frame.status, frame.error or "")
        frame = self._above_terrain(frame)
        c = self.conf
        known = hypotheses.frame_gsd(frame, c) is not None
        plans = hypotheses.scale_plans(frame, c, self.levels, self.tile_px, frame.width or 1) \
            if known else None
        with timer("load"):
            image = self._load(frame, plans)
        full_w = frame.width or image.shape[1]
        if plans is None:
            plans = hypotheses.scale_plans(frame, c, self.levels, self.tile_px, full_w)
        decoded = image.shape[1] / full_w  # the decode may have shrunk the image
        shot = self._shot(frame, image)
        t = self.flight.time_of(frame.timestamp)
        pred = self.flight.prediction(t) if self.tracking else None
        prior = self._search_prior(frame, pred)
        d = None
        if prior is not None:  # the track (or a log) says where: look there first
            near = self._tiles_near(prior, frame)
            yaw = self.flight.heading if pred is not None and frame.yaw_deg is None else None
            d = self._search(shot, plans, decoded, timer, near, yaw)
            if d.status is not Status.OK:
                logger.debug("%s: nothing verified near the %s prior (%s); global search",
                             frame.name, prior.source, d.status)
        if d is None or d.status is not Status.OK:
            d = self._search(shot, plans, decoded, timer)
        if d.status is not Status.OK:
            top = d.best
            return Fix(frame.name, d.status, inliers=0 if top is None else top.inliers,
                       score=0.0 if top is None else round(top.score, 3),
                       tile=-1 if top is None else top.tile, message=d.message)
        self.last_decision = d  # what decided this frame (calibration tools read it)
        fix = self._fix(shot, d.best, timer)
        fix.confidence = self._confidence(d)
        return self._gate(frame, fix, pred)

    @staticmethod
    def _confidence(d) -> Optional[float]:
        from mapdb.query.confidence import confidence

        ratio = d.rival.evidence / max(d.best.evidence, 1e-9) if d.rival is not None else 0.0
        p = confidence(d.best.inliers, ratio, d.best.factor > 1)
        return None if p is None else round(p, 4)

    def _search(self, shot: Shot, plans: list[ScalePlan], decoded: float, timer: Timer,
                near: Optional[np.ndarray] = None, yaw: Optional[float] = None):
        """Every scale and yaw hypothesis until one is verified well enough; the decision.
        With `near` only those tiles are candidates; with `yaw` (the track's heading of a frame
        that logs none) only that hypothesis is tried."""
        from mapdb.query import hypotheses

        c = self.conf
        verified: list[Candidate] = []
        for plan in plans:
            hyps = [YawHypothesis(yaw, False, c.top_k, 1.0)] if yaw is not None else \
                hypotheses.yaw_plan(shot.frame.yaw_deg, c, self.yaw)
            for hyp in hyps:
                verified += self._try(shot, plan.frame_gsd / decoded, plan, hyp, timer, near)
                if self.policy.settled(self.policy.best(verified)):
                    break
            if self.policy.settled(self.policy.best(verified)):
                break
        return self.policy.decide(verified)

    def _search_prior(self, frame: Frame, pred) -> Optional[SearchPrior]:
        """Where this frame must be: the locked track, else the frame's own prior (prior_lat /
        prior_lon / prior_sigma_m), else the flight's start prior until the first fix."""
        from mapdb import geo

        if not self.tracking:
            return None
        if pred is not None:
            return SearchPrior(pred.xy, pred.radius(3.0), "track")
        if frame.prior_lat is not None and frame.prior_lon is not None:
            x, y = (float(v[0]) for v in geo.from_lonlat([frame.prior_lon], [frame.prior_lat],
                                                         self.pack.crs))
            sigma = frame.prior_sigma_m or 50.0
            return SearchPrior(np.array([x, y]), 3.0 * sigma, "frame")
        if self.flight.start is not None and self.flight.fixes == 0:
            return self.flight.start
        return None

    def _tiles_near(self, prior: SearchPrior, frame: Frame) -> np.ndarray:
        """Tiles whose centre lies within the prior's radius plus what separates the camera's
        position from the frame centre (height x tan(search_tilt)) and a tile's half diagonal."""
        alt = frame.alt_agl_m or 0.0
        reach = (prior.radius + alt * np.tan(np.radians(self.conf.search_tilt_deg))
                 + self.tile_px * self.pack.gsd_col() / np.sqrt(2))
        d = np.hypot(self._centres[:, 0] - prior.xy[0], self._centres[:, 1] - prior.xy[1])
        return np.flatnonzero(d <= reach)

    def _gate(self, frame: Frame, fix: Fix, pred) -> Fix:
        """A fix outside the locked track's gate is 'inconsistent' (its position kept for
        inspection) unless verified far better than any track would be, which restarts it."""
        if pred is None or not fix.ok or fix.x is None:
            return fix
        d2 = self.flight.track.distance2(pred, (fix.x, fix.y), self._fix_cov(frame, fix))
        status = self.policy.gate(d2, fix.inliers)
        if status is Status.OK and d2 > self.policy.gate_d2:
            logger.info("%s: %d inliers override the track (%.0f sigma off); it restarts here",
                        frame.name, fix.inliers, np.sqrt(d2))
            self.flight.track.reset()
        if status is not Status.OK:
            fix.status = status
            fix.message = (f"{np.hypot(fix.x - pred.xy[0], fix.y - pred.xy[1]):.0f} m from the "
                           f"track's prediction ({np.sqrt(d2):.1f} sigma) with {fix.inliers} "
                           "inliers")
        return fix

    def _above_terrain(self, frame: Frame) -> Frame:
        """A frame logging only its height in the terrain's datum (alt_amsl_m): its height above
        ground from a pack with terrain, at the pack's typical terrain height (the scale plan
        tolerates the rest; the pose then measures the real height)."""
        if frame.alt_agl_m is not None or frame.alt_amsl_m is None:
            return frame
        ground = self.tiles.median_height()
        if ground is None or frame.alt_amsl_m - ground <= 0:
            return frame
        return dataclasses.replace(frame, alt_agl_m=frame.alt_amsl_m - ground)

    def _shot(self, frame: Frame, image: np.ndarray) -> Shot:
        from mapdb import camera, prepare
        from mapdb.query import pose

        k = pose.frame_intrinsics(frame, image.shape[1], image.shape[0])
        rectify = None
        if k is not None and frame.roll_deg is not None and frame.pitch_deg is not None \
                and camera.tilt_deg(frame.roll_deg, frame.pitch_deg) >= MIN_RECTIFY_DEG:
            rectify = prepare.nadir_homography(k, frame.roll_deg, frame.pitch_deg)
        return Shot(frame, image, k, rectify)

    def _load(self, frame: Frame, plans: Optional[list[ScalePlan]]) -> np.ndarray:
        from mapdb import flight

        max_side = self.conf.decode_max_side
        if max_side is None and plans and frame.width:
            # decode just big enough for the finest fine-matching scale (fine_max_up x the pack
            # level): a 4000 px photo then decodes at a reduced DCT scale, 2-4x faster
            p = plans[0]
            max_side = int(self.conf.fine_max_up * max(frame.width, frame.height or 0)
                           * p.frame_gsd / self.levels[p.level])
        return flight.load_image(frame, max_side=max_side)

    def _try(self, shot: Shot, image_gsd: float, plan: ScalePlan, hyp: YawHypothesis,
             timer: Timer, near: Optional[np.ndarray] = None) -> list[Candidate]:
        """Prepare the frame under one hypothesis, retrieve and verify its candidates; returns
        those that passed the geometric checks."""
        from mapdb import prepare
        from mapdb.query.match import fine_factor, in_box, keep_inside, subset

        c = self.conf
        image = shot.image
        with timer("prepare"):
            prep = prepare.prepare(image, image_gsd, plan.level, self.levels[plan.level], hyp.yaw,
                                   shot.rectify)
        with timer("retrieve"):
            q = self.retriever.describe(prep)
            cands = self.retriever.search(q, prep.level, hyp.top_k, near)
        with timer("rerank"):
            cands = self.retriever.rerank(q, cands)[:hyp.top_k]
        if not cands:
            return []
        if c.retrieval_only:  # ablation: the retrieved tile's centre is the fix
            top = cands[0]
            top.center_px = (self.tile_px / 2.0, self.tile_px / 2.0)
            top.xy = self._world(top.tile, top.center_px)
            top.score, top.factor = top.retrieval, hyp.factor
            return [top]
        f = fine_factor(c, min(image.shape[:2]), image_gsd, prep.gsd)
        with timer("fine"):
            prep_f = prep if f == 1 else prepare.prepare(image, image_gsd, prep.level, prep.gsd / f,
                                                         prep.yaw_deg, shot.rectify)
            ox, oy, side = q.box  # region A: the frame's central region, at the fine scale
            fr = self.matcher.detect(prep_f.image, region=tuple(v * f for v in (
                ox, oy, ox + side, oy + side)))
            fr = keep_inside(fr, prep_f.mask)
        if len(fr["keypoints"]) < 4:
            return []
        out: list[Candidate] = []
        for cand in cands:
            with timer("coarse"):
                box = self._region_b(q, prep, cand, out)
            if box is None:
                continue
            with timer("tile"):
                tall = self.tiles.fine(cand.tile, f, self.matcher.detect_tile)
            with timer("fine"):
                tf = subset(tall, in_box(tall["keypoints"], tuple(v * f for v in box)))
                size_b = (int(self.tile_px * f),) * 2
                m = self.matcher.verify(fr, tf, prep_f.image.shape[1::-1], size_b, prep_f.center,
                                        f, self.tile_px, plan.scale_range)
            if m is not None:
                out.append(self._verified(cand, m, prep_f, hyp, plan))
                if near is not None and m.inliers >= c.accept_inliers:
                    break  # near a prediction, the first well-verified tile is the answer
        return out

    def _region_b(self, q, prep, cand: Candidate, verified: list[Candidate]):
        """Where in the tile to look (x0, y0, x1, y1 tile px): around SASCM's estimate of where
        the frame centre lands, or the whole tile; None when that place is already verified."""
        from mapdb import coarse

        whole = (0.0, 0.0, float(self.tile_px), float(self.tile_px))
        if self.conf.coarse != "sascm":
            return whole
        s = self.retriever.stride
        tdense = self.tiles.dense(cand.tile).astype(np.float32)
        cm = coarse.coarse_match(_chw(q.dense), _chw(tdense), head=self.head)
        if cm.get("center_b") is None or cm.get("support", 0) <= 0:
            return whole
        r, col = cm["center_b"]
        ox, oy, side = q.box
        # centre of the frame crop's cell grid -> where the frame centre lands
        cy = (r + 0.5) * s + (prep.center[1] - oy - q.dense.shape[0] * s / 2)
        cx = (col + 0.5) * s + (prep.center[0] - ox - q.dense.shape[1] * s / 2)
        if self.policy.seen(self._world(cand.tile, (cx, cy)), verified):
            return None
        half = side * self.conf.region_margin / 2 + 2 * s
        return (cx - half, cy - half, cx + half, cy + half)

    def _verified(self, cand: Candidate, m, prep_f, hyp: YawHypothesis,
                  plan: ScalePlan) -> Candidate:
        from mapdb import localize

        cand.inliers, cand.match, cand.center_px = m.inliers, m, m.center_px
        cand.xy = self._world(cand.tile, m.center_px)
        cand.yaw = localize.estimated_yaw(prep_f.yaw_deg, m.h, prep_f.center)
        cand.score = m.inliers + cand.retrieval  # inliers dominate; retrieval breaks ties
        cand.factor, cand.prep, cand.level = hyp.factor, prep_f, plan.level
        return cand

    def _world(self, tile: int, px) -> tuple[float, float]:
        from mapdb import localize

        return localize.tile_to_world(self.pack.spec(tile).transform, px)

    def _fix(self, shot: Shot, cand: Candidate, timer: Timer) -> Fix:
        """The fix: the image centre's ground point, and the camera's position when its pose
        can be solved (`position: camera`); IMPLAUSIBLE when that pose contradicts the log."""
        from mapdb import geo

        frame = shot.frame
        x, y = cand.xy
        lon, lat = (float(v[0]) for v in geo.to_lonlat([x], [y], self.pack.crs))
        fix = Fix(frame.name, Status.OK, lat=lat, lon=lon, x=x, y=y, crs=self.crs_name,
                  yaw_deg=None if cand.yaw is None else round(cand.yaw, 1), inliers=cand.inliers,
                  score=round(cand.score, 3), tile=cand.tile, ground_lat=lat, ground_lon=lon,
                  position=Position.CENTRE)
        if self.conf.position == "centre" or self.conf.retrieval_only:
            return fix
        with timer("pose"):
            cp, why = self._camera_pose(shot, cand)
        if cp is None:
            logger.info("%s: %s; reporting the image centre", frame.name, why)
            return fix
        clon, clat = (float(v[0]) for v in geo.to_lonlat([cp.x], [cp.y], self.pack.crs))
        fix.lat, fix.lon, fix.x, fix.y = clat, clon, cp.x, cp.y
        ground = self.tiles.height_at(cp.x, cp.y, cand.level)  # terrain under the camera
        height = cp.height_m - (ground or 0.0)
        fix.alt_m, fix.yaw_deg = round(height, 2), round(cp.yaw_deg, 2)
        fix.roll_deg, fix.pitch_deg = round(cp.roll_deg, 2), round(cp.pitch_deg, 2)
        fix.position = Position.CAMERA
        fix.sigma_e_m, fix.sigma_n_m = (float(np.sqrt(cp.cov_en[i, i])) for i in (0, 1))
        fix.cov_en_m2 = float(cp.cov_en[0, 1])
        problem = self._implausible(frame, cp, height)
        if problem:
            fix.status, fix.message = Status.IMPLAUSIBLE, problem
        return fix

    def _camera_pose(self, shot: Shot, cand: Candidate):
        """(CameraPose, '') from the candidate's inlier correspondences, or (None, why not)."""
        from mapdb import localize, terrain
        from mapdb.query import pose

        m, prep = cand.match, cand.prep
        f = prep.gsd and self.levels[cand.level] / prep.gsd  # the fine matching scale
        # frame keypoints: prepared px (OpenCV centres) -> decoded image px
        corner = np.asarray(m.frame_kp, np.float64) + 0.5
        img = localize.project(np.linalg.inv(prep.to_prep), corner) - 0.5
        tile_px = (np.asarray(m.tile_kp, np.float64) + 0.5) / f
        t = self.pack.spec(cand.tile).transform
        wx, wy = t @ (tile_px[:, 0], tile_px[:, 1])
        hts = self.tiles.heights(cand.tile)  # None: the pack is a plane at height 0
        wz = np.zeros(len(wx)) if hts is None else terrain.grid_height(hts, self.tile_px, tile_px)
        world = np.column_stack([wx, wy, wz])
        lf = pose.LocalFrame.at(self.pack.crs, float(np.mean(wx)), float(np.mean(wy)))
        frame, k = shot.frame, shot.k
        if k is None:
            cp = pose.solve_unknown_focal(img, world, shot.size, lf)
            return (cp, "") if cp is not None else (
                None, "focal length unknown and not told by this near-nadir view")
        c = self.conf
        prior = pose.AttitudePrior(frame.roll_deg, frame.pitch_deg, c.attitude_sigma_deg) \
            if frame.roll_deg is not None and frame.pitch_deg is not None else \
            pose.AttitudePrior(0.0, 0.0, c.free_tilt_sigma_deg)
        cp = pose.solve(img, world, k, lf, c.pose_method, prior, c.pose_inflation)
        return (cp, "") if cp is not None else (None, "the camera pose did not solve")

    def _implausible(self, frame: Frame, cp, height: float) -> str:
        """Why a solved pose cannot be the camera's (below ground, or far from the logged height
        or tilt), '' when it can. A free and strong false-fix filter."""
        c = self.conf
        if height <= 0:
            return f"the camera would be {height:.1f} m, below the map surface"
        alt = frame.alt_agl_m
        if alt and abs(height - alt) > c.max_alt_err * alt:
            return (f"the camera would be {height:.0f} m above the ground, the log says "
                    f"{alt:.0f} m (more than {c.max_alt_err:.0%} off)")
        if frame.roll_deg is not None and frame.pitch_deg is not None:
            err = float(np.hypot(cp.roll_deg - frame.roll_deg, cp.pitch_deg - frame.pitch_deg))
            if err > c.max_tilt_err_deg:
                return (f"the camera tilt (roll {cp.roll_deg:.1f}, pitch {cp.pitch_deg:.1f}) is "
                        f"{err:.0f} deg from the logged attitude")
        return ""


# -- the pipeline -------------------------------------------------------------------------------
@dataclass
class QueryResult:
    fixes: list[Fix]  # every row of fixes.csv (resumed rows included)
    fixes_path: Path
    seconds: float
    frames_run: int  # frames localized by this run


def query(pack: Path, flight: Path, fixes_path: Path, *, geojson: Optional[Path] = None,
          kml: Optional[Path] = None, conf: ConfLike = None, profile: bool = False,
          threads: Optional[int] = None, device: str = "cpu", overwrite: bool = False,
          resume: bool = False, progress: bool = True,
          flight_options: Optional[Mapping[str, Any]] = None,
          prior: Optional[StartPrior] = None, track: Optional[Path] = None) -> QueryResult:
    """Localize every frame of `flight` against `pack`, in time order; fixes.csv is written as
    the flight goes (`resume`: keep its rows and continue after them), the filtered `track`
    (CSV, with covariance) too; GeoJSON / KML at the end. `prior`: where the flight starts.
    `flight_options`: keyword arguments of `mapdb.flight.read_flight` (kind, srt, images, fps,
    camera, hfov, focal_px, time_offset)."""
    from mapdb import extract
    from mapdb import flight as flights
    from mapdb.outputs import check_outputs
    from mapdb.query.output import TrackWriter, write_tracks
    from mapdb.query.track import time_order

    conf = QueryConf.coerce(conf)  # a bad setting fails here, before any work
    fixes_path = Path(fixes_path)
    opts = dict(flight_options or {})
    inputs = [Path(pack), Path(flight)] + [Path(opts[k]) for k in ("srt", "images", "camera")
                                           if opts.get(k)]
    check_outputs({"-o": fixes_path, "--geojson": geojson, "--kml": kml, "--track": track},
                  inputs, overwrite=overwrite, keep=["-o", "--track"] if resume else [])
    extract.set_threads(threads)
    frames = time_order(flights.read_flight(Path(flight), **opts), str(flight))
    loc = Localizer(pack, conf, device=device)
    loc.set_start(prior)
    t0 = time.perf_counter()
    run = 0
    with FixWriter(fixes_path, profile, resume=resume) as writer, \
            TrackWriter(track, loc.pack.crs, resume=resume) as tracker:
        if writer.done:
            logger.info("%s: resuming after %d frames", fixes_path, len(writer.done))
        done = {f.image: f for f in writer.rows}
        try:
            for frame in _progress(frames, progress):
                if frame.name in done:
                    loc.observe(frame, done[frame.name])
                    continue
                fix = loc.localize(frame)
                if not fix.ok:
                    logger.info("%s: %s %s", frame.name, fix.status, fix.message)
                writer.write(fix)
                tracker.write(frame.name, loc.flight)
                run += 1
        finally:  # interrupted too: the tracks hold every fix made so far
            write_tracks(writer.rows, geojson, kml)
    return QueryResult(writer.rows, fixes_path, time.perf_counter() - t0, run)


def _progress(frames: list, enabled: bool):
    if not enabled or not logging.getLogger("mapdb").isEnabledFor(logging.INFO):
        return frames
    from tqdm import tqdm

    return tqdm(frames, unit="frame", desc="query", leave=False)
