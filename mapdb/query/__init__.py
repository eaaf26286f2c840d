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

import logging
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from pprint import pformat
from typing import Any, Mapping, Optional, Union

import numpy as np

from mapdb.errors import DamagedPackError, DamagedTileError, FrameError, MapdbError, PackError
from mapdb.query.conf import QueryConf
from mapdb.query.hypotheses import ScalePlan, YawHypothesis, YawMemory
from mapdb.query.output import FIX_COLUMNS, STAGES, FixWriter, format_summary, write_fixes
from mapdb.query.match import Verifier
from mapdb.query.pose import CameraSolver
from mapdb.query.track import Flight, StartPrior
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


def _shrink(image: np.ndarray, max_side: Optional[int]) -> np.ndarray:
    import cv2

    h, w = image.shape[:2]
    if max_side is None or max(h, w) <= max_side:
        return image
    s = max_side / max(h, w)
    return cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))),
                      interpolation=cv2.INTER_AREA)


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
        self.solver = CameraSolver(self.pack, self.tiles, c)
        self.verifier = Verifier(self.pack, self.tiles, self.matcher, self.policy, c, self.head,
                                 self.retriever.stride)
        self.flight = Flight(c, self.pack.crs)
        self.last_learned: Optional[dict] = None  # what the pose learned from the last frame
        logger.debug("query conf\n%s", pformat(c.to_dict()))

    @property
    def yaw(self) -> YawMemory:
        """How this flight's logged yaw relates to the truth (learned from its fixes)."""
        return self.flight.yaw

    def set_start(self, prior: Optional[StartPrior]) -> None:
        """Search the flight's first frames within `prior` (until the first fix); refused when
        the prior lies wholly outside the pack."""
        reach = self.tile_px * max(self.levels) / np.sqrt(2)
        self.flight.set_start(prior, self.retriever.centres, reach, f"the pack {self.pack.path}")

    def new_flight(self) -> None:
        """Forget what the previous frames taught (track, yaw offset): the next frame starts a
        flight. The pack's caches stay."""
        self.flight.reset()
        self.solver.new_flight()
        self.last_learned = None

    def observe(self, frame: Frame, fix: Fix, learned: Optional[dict] = None) -> Optional[dict]:
        """Learn from a fix of this flight (made now, or read back when a query resumes, with
        what the pose learned from it then: `learned`). Returns what the pose learned from
        it (JSON-able; None: nothing), which `localize` keeps as `last_learned`."""
        self.flight.observe(frame, fix)
        if learned is not None:
            self.solver.relearn(learned)
            return learned
        return self.solver.observe(frame.name, fix.status is Status.OK)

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
    def localize(self, frame: Frame, image: Optional[np.ndarray] = None) -> Fix:
        """The fix of one frame. `image`: its pixels already decoded ((H, W, 3) uint8 RGB, a
        live video or camera frame), else they are read from `frame.path`."""
        timer = Timer()
        t0 = time.perf_counter()
        try:
            fix = self._localize(frame, timer, image)
        except FrameError as exc:
            fix = Fix(frame.name, exc.status, message=str(exc))
        except (KeyboardInterrupt, MemoryError):
            raise
        except DamagedPackError as exc:
            if not isinstance(exc, DamagedTileError):
                raise  # a column or the index: no frame can be trusted, stop (exit status 3)
            fix = Fix(frame.name, Status.ERROR, message=str(exc))  # counted in pack.damaged
        except MapdbError as exc:  # this frame, not the flight
            fix = Fix(frame.name, Status.ERROR, message=str(exc))
        except Exception as exc:  # one bad frame never stops a flight
            logger.warning("%s: internal error %s: %s", frame.name, type(exc).__name__, exc,
                           exc_info=logger.isEnabledFor(logging.DEBUG))
            fix = Fix(frame.name, Status.ERROR, message=f"{type(exc).__name__}: {exc}")
        fix.ms = {k: round(v, 1) for k, v in timer.ms.items()}
        fix.ms_total = round(1000 * (time.perf_counter() - t0), 1)
        self.last_learned = self.observe(frame, fix)
        return fix

    def _localize(self, frame: Frame, timer: Timer, pixels: Optional[np.ndarray] = None) -> Fix:
        from mapdb.query import hypotheses

        if frame.status is not None:
            raise FrameError(frame.status, frame.error or "")
        frame = hypotheses.above_terrain(frame, self.tiles.median_height())
        c = self.conf
        known = hypotheses.frame_gsd(frame, c) is not None
        plans = hypotheses.scale_plans(frame, c, self.levels, self.tile_px, frame.width or 1) \
            if known else None
        with timer("load"):
            image = self._load(frame, plans, pixels)
        full_w = frame.width or image.shape[1]
        if plans is None:
            plans = hypotheses.scale_plans(frame, c, self.levels, self.tile_px, full_w)
        decoded = image.shape[1] / full_w  # the decode may have shrunk the image
        shot = self._shot(frame, image)
        t = self.flight.time_of(frame.timestamp)
        pred = self.flight.prediction(t, frame.yaw_deg)
        prior = self.flight.search_prior(frame, pred)
        d = None
        if prior is not None:  # the track (or a log) says where: look there first
            near = self.retriever.near(prior.xy, prior.radius, frame.alt_agl_m)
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
        fix.confidence = self._confidence(d, fix.cov_en)
        self.flight.gate(frame, fix, pred, self.policy)
        return fix

    @staticmethod
    def _confidence(d, cov) -> Optional[float]:
        from mapdb.query.confidence import confidence

        ratio = d.rival.evidence / max(d.best.evidence, 1e-9) if d.rival is not None else 0.0
        p = confidence(d.best.inliers, ratio, d.best.factor > 1, cov)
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
        # the frame's ground width, when its scale is known rather than swept
        width = shot.image.shape[1] * plans[0].frame_gsd / decoded if plans[0].known else None
        return self.policy.decide(verified, self.policy.distinct(width))

    def _shot(self, frame: Frame, image: np.ndarray) -> Shot:
        from mapdb import camera, prepare
        from mapdb.query import pose

        k = pose.frame_intrinsics(frame, image.shape[1], image.shape[0])
        rectify = None
        if k is not None and frame.roll_deg is not None and frame.pitch_deg is not None \
                and camera.tilt_deg(frame.roll_deg, frame.pitch_deg) >= MIN_RECTIFY_DEG:
            rectify = prepare.nadir_homography(k, frame.roll_deg, frame.pitch_deg)
        return Shot(frame, image, k, rectify)

    def _load(self, frame: Frame, plans: Optional[list[ScalePlan]],
              pixels: Optional[np.ndarray] = None) -> np.ndarray:
        from mapdb import flight

        max_side = self.conf.decode_max_side
        if max_side is None and plans and frame.width:
            # decode just big enough for the finest fine-matching scale (fine_max_up x the pack
            # level): a 4000 px photo then decodes at a reduced DCT scale, 2-4x faster
            p = plans[0]
            max_side = int(self.conf.fine_max_up * max(frame.width, frame.height or 0)
                           * p.frame_gsd / self.levels[p.level])
        if pixels is not None:  # decoded already: shrink as the decode would have
            return _shrink(pixels, max_side)
        return flight.load_image(frame, max_side=max_side)

    def _try(self, shot: Shot, image_gsd: float, plan: ScalePlan, hyp: YawHypothesis,
             timer: Timer, near: Optional[np.ndarray] = None) -> list[Candidate]:
        """Prepare the frame under one hypothesis, retrieve its candidates and verify them;
        returns those that passed the geometric checks."""
        from mapdb import prepare

        with timer("prepare"):
            prep = prepare.prepare(shot.image, image_gsd, plan.level, self.levels[plan.level],
                                   hyp.yaw, shot.rectify)
        with timer("retrieve"):
            q = self.retriever.describe(prep)
            cands = self.retriever.search(q, prep.level, hyp.top_k, near)
        if near is None:  # near a prediction, distance already ranks the tiles
            with timer("rerank"):
                cands = self.retriever.rerank(q, self.tiles.usable(cands))
        cands = self.tiles.usable(cands, hyp.top_k)  # a damaged tile is skipped (and counted)
        if not cands:
            return []
        return self.verifier.verify(shot.image, image_gsd, prep, q, cands, plan, hyp, timer,
                                    first_good=near is not None, rectify=shot.rectify)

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
            self.solver.apply(fix, shot, cand)
        return fix


# -- the pipeline -------------------------------------------------------------------------------
@dataclass
class QueryResult:
    fixes: list[Fix]  # every row of fixes.csv (resumed rows included)
    fixes_path: Path
    seconds: float
    frames_run: int  # frames localized by this run
    damaged: dict = field(default_factory=dict)  # tile -> why: damaged tiles the run skipped


def warn_damaged(pack, shown: int = 20) -> None:
    """One warning naming the damaged tiles a run skipped (none: nothing)."""
    if not pack.damaged:
        return
    ids = sorted(pack.damaged)
    listed = ", ".join(f"{i} ({pack.damaged[i]})" for i in ids[:shown])
    more = f", and {len(ids) - shown} more" if len(ids) > shown else ""
    logger.warning("%s: %d damaged tile(s) skipped: %s%s", pack.path, len(ids), listed, more)


def damaged_error(pack_path, damaged: Mapping) -> DamagedPackError:
    """What the run ends with when it skipped damaged tiles (exit status 3)."""
    return DamagedPackError(f"pack {pack_path} is damaged ({len(damaged)} tiles): run "
                            f"`mapdb verify {pack_path}`")


def query(pack: Path, flight: Path, fixes_path: Path, *, geojson: Optional[Path] = None,
          kml: Optional[Path] = None, gpx: Optional[Path] = None, conf: ConfLike = None,
          profile: bool = False, threads: Optional[int] = None, device: str = "cpu",
          overwrite: bool = False, resume: bool = False, progress: bool = True,
          flight_options: Optional[Mapping[str, Any]] = None,
          prior: Optional[StartPrior] = None, track: Optional[Path] = None) -> QueryResult:
    """Localize every frame of `flight` against `pack`, in time order; fixes.csv is written as
    the flight goes (`resume`: keep its rows and continue after them), the filtered `track`
    (CSV, with covariance) too; GeoJSON / KML / GPX at the end. `prior`: where the flight starts.
    `flight_options`: keyword arguments of `mapdb.flight.read_flight` (kind, srt, images, fps,
    camera, hfov, focal_px, time_offset)."""
    from mapdb import extract
    from mapdb import flight as flights
    from mapdb.outputs import check_not_inputs, check_outputs, write_error
    from mapdb.query.output import (LearnedLog, TrackWriter, learned_path, utc_times,
                                    write_tracks)
    from mapdb.query.track import time_order

    conf = QueryConf.coerce(conf)  # a bad setting fails here, before any work
    fixes_path = Path(fixes_path)
    opts = dict(flight_options or {})
    inputs = [Path(pack), Path(flight)] + [Path(opts[k]) for k in ("srt", "images", "camera")
                                           if opts.get(k)] + [conf.head, conf.weights]
    outputs = {"-o": fixes_path, "--geojson": geojson, "--kml": kml, "--gpx": gpx,
               "--track": track, "-o (learned)": learned_path(fixes_path)}
    # --resume keeps fixes.csv and the track and rewrites the GeoJSON / KML / GPX from all rows;
    # the learned evidence beside fixes.csv goes with it (kept on resume, else replaced)
    check_outputs(outputs, inputs, overwrite=overwrite, keep=list(outputs) if resume else [],
                  replace=["-o (learned)"])
    extract.set_threads(threads)
    frames = time_order(flights.read_flight(Path(flight), **opts), str(flight))
    check_not_inputs(outputs, [f.path for f in frames if f.path is not None],
                     what="one of the flight's photos")
    loc = Localizer(pack, conf, device=device)
    loc.set_start(prior)
    t0 = time.perf_counter()
    run = 0
    try:
        with FixWriter(fixes_path, profile, resume=resume) as writer, \
                TrackWriter(track, loc.pack.crs, resume=resume) as tracker, \
                LearnedLog(fixes_path, resume=resume and bool(writer.done),
                           kept=[f for f in writer.rows if f.ok]) as learned:
            if writer.done:
                logger.info("%s: resuming after %d frames", fixes_path, len(writer.done))
                if not learned.seen and any(f.ok for f in writer.rows):
                    logger.info("%s: missing or not of these rows; what the pose learned "
                                "from the kept fixes (kappa, tilt regimes) restarts",
                                learned.path)
            done = {f.image: f for f in writer.rows}
            try:
                for frame in _progress(frames, progress):
                    if frame.name in done:
                        fix = done[frame.name]
                        loc.observe(frame, fix, learned.get(frame.name) if fix.ok else None)
                        continue
                    fix = loc.localize(frame)
                    if not fix.ok:
                        logger.info("%s: %s %s", frame.name, fix.status, fix.message)
                    learned.write(fix, loc.last_learned)
                    writer.write(fix)
                    tracker.write(frame.name, loc.flight)
                    run += 1
            finally:  # interrupted too: the tracks hold every fix made so far
                write_tracks(writer.rows, geojson, kml, gpx, utc_times(frames))
                warn_damaged(loc.pack)
    except OSError as exc:  # a full disk: the rows written so far stay, --resume goes on
        raise write_error(exc, Path(exc.filename) if exc.filename else fixes_path, MapdbError,
                          then="run the same command with --resume to continue") from None
    return QueryResult(writer.rows, fixes_path, time.perf_counter() - t0, run,
                       dict(loc.pack.damaged))


def _progress(frames: list, enabled: bool):
    if not enabled or not logging.getLogger("mapdb").isEnabledFor(logging.INFO):
        return frames
    from tqdm import tqdm

    return tqdm(frames, unit="frame", desc="query", leave=False)
