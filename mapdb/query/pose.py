"""The camera's pose from a verified match: where the drone is, not where the picture's centre is.

A fix's inlier correspondences pair frame pixels with map points (working-CRS x, y and the
terrain height h: the pack's plane, or its DEM). With the frame's intrinsics this is a
perspective-n-point problem; its solution is the camera's position (the point vertically below it
is the drone's position), its height above the map surface and its attitude. A camera tilted by t
degrees at height a sees its image centre a * tan(t) from that point: 17 m for 0.5 degrees at
2 km.

Geometry is solved in a local east/north/up frame in true metres around the points (the working
CRS's scale and meridian convergence, from pyproj, map it back), so the attitude is relative to
true north and heights are true metres.

Two solvers, compared in `tests/test_pose.py` and the benchmark (DESIGN.md):
- "pnp": OpenCV's planar IPPE (or SQPnP when the points are not coplanar), then Levenberg-Marquardt
  on the reprojection error (`solvePnPRefineLM`), with lens distortion;
- "homography": Zhang's decomposition of the plane-to-image homography with K (planar only, no
  refinement and no attitude prior: the simpler solver it is measured against).

The position's covariance comes from the reprojection residuals propagated through the Jacobian
of the projection (`covariance`), in true metres east/north.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import cv2
import numpy as np

from mapdb import camera
from mapdb.camera import Intrinsics

MIN_POINTS = 6
PLANAR_TOL_M = 1e-3  # points whose heights span less than this are treated as a plane
FOCAL_FOV_RANGE = (5.0, 150.0)  # an estimated focal must give a field of view in this range
FOCAL_AGREEMENT = 0.2  # the two homography constraints must agree on f within this fraction
FOCAL_MIN_TILT_DEG = 4.0  # below this the homography barely constrains the focal length


@dataclass(frozen=True)
class CameraPose:
    """A solved camera pose."""

    x: float  # working CRS of the camera's ground point (the drone's position)
    y: float
    height_m: float  # camera height above the points' height datum (0 = the pack's plane)
    yaw_deg: float  # mapdb convention (mapdb.camera), true north
    roll_deg: float
    pitch_deg: float
    rms_px: float  # reprojection RMS of the correspondences, pixels of the solved image
    n: int  # correspondences used
    cov_en: np.ndarray  # (2, 2) covariance of the position, true metres east/north
    focal_px: float  # the focal length used (of the solved image)
    focal_estimated: bool  # ... estimated from the match, not given
    method: str
    cov_tilt: Optional[np.ndarray] = None  # (2, 2) covariance of (roll, pitch), degrees^2
    ground_xy: Optional[tuple[float, float]] = None  # centroid of the matched map points

    @property
    def tilt_deg(self) -> float:
        return camera.tilt_deg(self.roll_deg, self.pitch_deg)


@dataclass(frozen=True)
class AttitudePrior:
    """What is known of the camera's tilt before matching: the logged attitude (roll, pitch,
    mapdb convention) or nadir, with a 1-sigma in degrees (per axis)."""

    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    sigma_deg: float = 3.0


@dataclass(frozen=True)
class LocalFrame:
    """True east/north metres around `origin` (working CRS) through the CRS's local Jacobian."""

    origin: tuple[float, float]
    jac: np.ndarray  # (2, 2) d(working x, y) / d(east, north metres)

    @classmethod
    def at(cls, crs, x: float, y: float) -> "LocalFrame":
        from mapdb.geo import enu_jacobian

        return cls((float(x), float(y)), enu_jacobian(crs, x, y))

    def to_local(self, xy: np.ndarray) -> np.ndarray:
        d = np.asarray(xy, np.float64) - np.asarray(self.origin)
        return np.linalg.solve(self.jac, d.T).T

    def to_grid(self, en: np.ndarray) -> np.ndarray:
        return np.asarray(self.origin) + np.asarray(en, np.float64) @ self.jac.T

    def rotation(self) -> np.ndarray:
        """(3, 3) rotation of true ENU into the grid frame (meridian convergence)."""
        u, _, vt = np.linalg.svd(self.jac)
        r = np.eye(3)
        r[:2, :2] = u @ vt
        return r


def frame_intrinsics(frame, width: int, height: int) -> Optional[Intrinsics]:
    """The camera of a frame decoded at `width` x `height` px, from its metadata (focal length or
    field of view, principal point, distortion, all of the full image); None when the focal
    length is unknown."""
    full_w = frame.width or width
    full_h = frame.height or height
    f = frame.focal_px
    if f is None and frame.hfov_deg is not None:
        f = full_w / (2 * math.tan(math.radians(frame.hfov_deg) / 2))
    if f is None or not f > 0:
        return None
    dist = tuple(frame.distortion) if frame.distortion else ()
    if frame.cx_px is not None and frame.cy_px is not None:
        k = Intrinsics(int(full_w), int(full_h), float(f), float(frame.cx_px), float(frame.cy_px),
                       dist)
    else:
        k = Intrinsics.centred(full_w, full_h, f, dist)
    return k if width == full_w else k.scaled(width / full_w)


def _center(r: np.ndarray, t: np.ndarray) -> np.ndarray:
    return (-r.T @ t.reshape(3)).reshape(3)


def _reprojection(obj: np.ndarray, img: np.ndarray, k: Intrinsics, rvec, tvec) -> np.ndarray:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, k.K(), k.dist())
    return proj.reshape(-1, 2) - img


def _in_front(obj: np.ndarray, r: np.ndarray, t: np.ndarray) -> bool:
    z = (obj @ r.T + t.reshape(1, 3))[:, 2]
    return bool(np.all(z > 0)) and _center(r, t)[2] > 0


def solve_pnp(obj: np.ndarray, img: np.ndarray, k: Intrinsics) -> Optional[tuple]:
    """(rvec, tvec) of the camera seeing local points `obj` (N, 3) at pixels `img` (N, 2):
    IPPE for coplanar points (the two-fold planar ambiguity decided by reprojection error and
    the camera being above the ground), SQPnP otherwise, refined by Levenberg-Marquardt."""
    obj = np.ascontiguousarray(obj, np.float64)
    img = np.ascontiguousarray(img, np.float64).reshape(-1, 1, 2)
    if len(obj) < MIN_POINTS:
        return None
    planar = float(np.ptp(obj[:, 2])) < PLANAR_TOL_M
    flag = cv2.SOLVEPNP_IPPE if planar else cv2.SOLVEPNP_SQPNP
    try:
        n, rvecs, tvecs, errs = cv2.solvePnPGeneric(obj, img, k.K(), k.dist(), flags=flag)
    except cv2.error:
        return None
    best = None
    for rv, tv, e in zip(rvecs, tvecs, np.ravel(errs) if errs is not None else [0.0] * n):
        r, _ = cv2.Rodrigues(rv)
        if _in_front(obj, r, tv) and (best is None or e < best[2]):
            best = (rv, tv, float(e))
    if best is None:
        return None
    rv, tv = cv2.solvePnPRefineLM(obj, img, k.K(), k.dist(), best[0].copy(), best[1].copy())
    r, _ = cv2.Rodrigues(rv)
    return (rv, tv) if _in_front(obj, r, tv) else (best[0], best[1])


def solve_homography(obj: np.ndarray, img: np.ndarray, k: Intrinsics) -> Optional[tuple]:
    """(rvec, tvec) by decomposing the plane-to-image homography with K (Zhang): H ~ K [r1 r2 t]
    for points on z = 0 (their mean height is taken as the plane)."""
    if len(obj) < MIN_POINTS:
        return None
    z0 = float(np.mean(obj[:, 2]))
    und = k.undistort(img)
    h, _ = cv2.findHomography(obj[:, :2], und, 0)
    if h is None:
        return None
    m = np.linalg.solve(k.K(), h)
    lam = 2.0 / (np.linalg.norm(m[:, 0]) + np.linalg.norm(m[:, 1]))
    if m[2, 2] * lam < 0:  # the plane's origin must be in front of the camera
        lam = -lam
    r1, r2, t = m[:, 0] * lam, m[:, 1] * lam, m[:, 2] * lam
    u, _, vt = np.linalg.svd(np.column_stack([r1, r2, np.cross(r1, r2)]))
    r = u @ vt
    if np.linalg.det(r) < 0:
        return None
    t = t - r @ np.array([0.0, 0.0, z0])  # back from the plane z = z0 to the local frame
    if not _in_front(obj, r, t):
        return None
    rv, _ = cv2.Rodrigues(r)
    return rv, t.reshape(3, 1)


def estimate_focal(obj_xy: np.ndarray, img: np.ndarray, cx: float, cy: float,
                   width: int) -> Optional[float]:
    """Focal length (px) from the plane-to-image homography of a tilted view, with the principal
    point at (cx, cy) and square pixels: the columns of K^-1 H must be orthogonal and of equal
    length (two equations in 1/f^2, solved by least squares). None when the view is too close to
    fronto-parallel to tell, the two equations disagree, or the field of view is implausible."""
    h, _ = cv2.findHomography(np.asarray(obj_xy, np.float64),
                              np.asarray(img, np.float64) - [cx, cy], 0)
    if h is None:
        return None
    h = h / np.linalg.norm(h)
    a = np.array([h[0, 0] * h[0, 1] + h[1, 0] * h[1, 1],
                  h[0, 0] ** 2 + h[1, 0] ** 2 - h[0, 1] ** 2 - h[1, 1] ** 2])
    c = np.array([h[2, 0] * h[2, 1], h[2, 0] ** 2 - h[2, 1] ** 2])
    u = -float(a @ c) / max(float(a @ a), 1e-300)  # 1 / f^2
    if not u > 0:
        return None
    f = 1.0 / math.sqrt(u)
    # each equation alone, where it carries weight: noise near fronto-parallel makes them differ
    singles = [-ai / ci for ai, ci in zip(a, c) if abs(ai) > 0.1 * np.abs(a).max() and ci != 0]
    if not singles or any(s <= 0 or abs(math.sqrt(s) - f) > FOCAL_AGREEMENT * f
                          for s in singles):
        return None
    fov = math.degrees(2 * math.atan(width / (2 * f)))
    return f if FOCAL_FOV_RANGE[0] <= fov <= FOCAL_FOV_RANGE[1] else None


def covariance(obj: np.ndarray, img: np.ndarray, k: Intrinsics, rvec, tvec) -> np.ndarray:
    """(3, 3) covariance of the camera centre (local metres) from the reprojection residuals:
    sigma^2 (J^T J)^-1 over the pose parameters (rotation vector, centre), J by central
    differences of the projection."""
    rvec = np.asarray(rvec, np.float64).reshape(3)
    r, _ = cv2.Rodrigues(rvec)
    c = _center(r, np.asarray(tvec, np.float64))
    p0 = np.concatenate([rvec, c])
    res = _reprojection(obj, img, k, rvec, np.asarray(tvec)).reshape(-1)
    dof = max(len(res) - 6, 1)
    sigma2 = float(res @ res) / dof
    steps = np.array([1e-6] * 3 + [1e-3 * max(1.0, abs(c[2]))] * 3)
    jac = np.empty((len(res), 6))
    for i in range(6):
        d = np.zeros(6)
        d[i] = steps[i]
        cols = []
        for sgn in (1.0, -1.0):
            p = p0 + sgn * d
            rr, _ = cv2.Rodrigues(p[:3])
            cols.append(_reprojection(obj, img, k, p[:3], -rr @ p[3:]).reshape(-1))
        jac[:, i] = (cols[0] - cols[1]) / (2 * steps[i])
    try:
        cov = sigma2 * np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return np.full((3, 3), np.inf)
    return cov[3:, 3:]


def _prepare(img, world, k: Intrinsics, frame: LocalFrame, method: str):
    """(pixels, local points, initial (rvec, tvec)) of a pose problem, None when it has too few
    points or does not solve."""
    img = np.asarray(img, np.float64)
    world = np.asarray(world, np.float64)
    if len(img) < MIN_POINTS:
        return None
    obj = np.column_stack([frame.to_local(world[:, :2]), world[:, 2]])
    sol = solve_pnp(obj, img, k) if method == "pnp" else solve_homography(obj, img, k)
    return None if sol is None else (img, obj, sol)


def solve(img: np.ndarray, world: np.ndarray, k: Intrinsics, frame: LocalFrame,
          method: str = "pnp", prior: Optional[AttitudePrior] = None,
          inflation: float = 1.0) -> Optional[CameraPose]:
    """The camera pose from pixels `img` (N, 2) of the solved image (OpenCV convention, the
    image `k` describes) and map points `world` (N, 3: working-CRS x, y, height in metres).

    With `prior`, the pose is the maximum a posteriori one: reprojection residuals (at their
    own robust scale x `inflation`) against the prior's tilt. A near-nadir view over a plane
    tells its tilt only through perspective, which cross-date matching errors of a pixel or two
    already blur by degrees; the prior keeps that blur from moving the position by
    height x tan(error). `inflation` > 1 says the residuals are correlated (fewer independent
    points than there are), widening the covariance alike.
    """
    got = _prepare(img, world, k, frame, method)
    if got is None:
        return None
    img, obj, sol = got
    if method == "homography":  # the decomposition as it is: the baseline it is measured as
        return _pose(obj, img, k, sol, frame, method, False)
    return _map_pose(obj, img, k, sol, frame, method, prior, inflation)


def solve_unknown_focal(img: np.ndarray, world: np.ndarray, size: tuple[int, int],
                        frame: LocalFrame) -> Optional[CameraPose]:
    """`solve` for a frame whose focal length is unknown: estimated from the match (principal
    point at the image centre of a `size` (w, h) image); None when the view does not tell."""
    w, h = size
    img = np.asarray(img, np.float64)
    world = np.asarray(world, np.float64)
    if len(img) < MIN_POINTS:
        return None
    obj = np.column_stack([frame.to_local(world[:, :2]), world[:, 2]])
    f = estimate_focal(obj[:, :2], img, (w - 1) / 2.0, (h - 1) / 2.0, w)
    if f is None:
        return None
    k = Intrinsics.centred(w, h, f)
    sol = solve_pnp(obj, img, k)
    if sol is None:
        return None
    pose = _pose(obj, img, k, sol, frame, "pnp", True)
    return pose if pose.tilt_deg >= FOCAL_MIN_TILT_DEG else None


def _pose(obj, img, k: Intrinsics, sol, frame: LocalFrame, method: str,
          estimated: bool) -> CameraPose:
    rvec, tvec = sol
    r, _ = cv2.Rodrigues(rvec)
    c = _center(r, tvec)
    res = _reprojection(obj, img, k, rvec, tvec)
    yaw, roll, pitch = camera.attitude(r.T)
    x, y = frame.to_grid(c[:2])
    cov = covariance(obj, img, k, rvec, tvec)
    return CameraPose(float(x), float(y), float(c[2]), yaw, roll, pitch,
                      float(np.sqrt(np.mean(np.sum(res ** 2, axis=1)))), len(obj), cov[:2, :2],
                      k.focal_px, estimated, method)


def _params_to_rt(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(yaw, roll, pitch, cx, cy, cz) -> world->camera rvec, tvec."""
    r = camera.camera_to_enu(p[0], p[1], p[2]).T
    return cv2.Rodrigues(r)[0], -r @ p[3:6]


def robust_sigma(res: np.ndarray) -> float:
    """Per-coordinate scale of (N, 2) pixel residuals (MAD), floored at a quarter pixel."""
    return max(0.25, 1.4826 * float(np.median(np.abs(res))))


@dataclass(frozen=True)
class _Fit:
    """A maximum a posteriori pose: parameters (yaw, roll, pitch, centre east, north, up), the
    cost it minimised (robust reprojection chi-square + the prior's) and its covariance."""

    p: np.ndarray
    cost: float
    cov: np.ndarray  # (6, 6)


def _map_fit(obj, img, k: Intrinsics, sol, prior: Optional[AttitudePrior],
             inflation: float, iters: int = 30) -> _Fit:
    """Levenberg-Marquardt on (yaw, roll, pitch, centre): Huber-weighted reprojection residuals
    over sigma x inflation, plus the prior's tilt residuals; covariance from the same system.
    `iters` 0: no iteration, the covariance at `sol` itself."""
    r, _ = cv2.Rodrigues(sol[0])
    yaw, roll, pitch = camera.attitude(r.T)
    p = np.array([yaw, roll, pitch, *_center(r, sol[1])])
    sigma = robust_sigma(_reprojection(obj, img, k, sol[0], sol[1])) * inflation

    def residuals(q: np.ndarray) -> np.ndarray:
        rv, tv = _params_to_rt(q)
        e = _reprojection(obj, img, k, rv, tv).reshape(-1) / sigma
        w = np.sqrt(np.minimum(1.0, 2.0 / np.maximum(np.abs(e), 1e-12)))  # Huber at 2 sigma
        out = e * w
        if prior is not None:
            out = np.concatenate([out, [(q[1] - prior.roll_deg) / prior.sigma_deg,
                                        (q[2] - prior.pitch_deg) / prior.sigma_deg]])
        return out

    steps = np.array([1e-4, 1e-4, 1e-4, 1e-3, 1e-3, 1e-3]) * np.array(
        [1, 1, 1, 1, 1, max(1.0, abs(p[5]))])
    lam = 1e-3
    cost = float(residuals(p) @ residuals(p))
    jac = None
    for _ in range(iters):
        e0 = residuals(p)
        jac = np.column_stack([(residuals(p + d) - residuals(p - d)) / (2 * d[i])
                               for i, d in enumerate(np.diag(steps))])
        jtj, jte = jac.T @ jac, jac.T @ e0
        step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-12), -jte)
        new = p + step
        c_new = float(residuals(new) @ residuals(new))
        if c_new < cost:
            p, cost, lam = new, c_new, lam * 0.3
            if np.all(np.abs(step) < steps * 1e-2):
                break
        else:
            lam *= 10.0
    if jac is None:
        jac = np.column_stack([(residuals(p + d) - residuals(p - d)) / (2 * d[i])
                               for i, d in enumerate(np.diag(steps))])
    try:
        cov = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        cov = np.full((6, 6), np.inf)
    return _Fit(p, cost, cov)


def log_evidence(fit: _Fit, sigma_deg: float) -> float:
    """log p(matches | tilt prior of 1-sigma `sigma_deg` about nadir), Laplace's approximation
    about the MAP pose (up to what every prior shares): the fit's cost, the prior's
    normalisation and the posterior's volume. A wide prior pays for its volume unless the
    perspective of the matches asks for a tilt the narrow one forbids."""
    sign, logdet = np.linalg.slogdet(fit.cov)
    if sign <= 0 or not np.isfinite(logdet):
        return -np.inf
    return -0.5 * fit.cost - math.log(2 * math.pi * sigma_deg ** 2) + 0.5 * logdet


def _pose_of(p: np.ndarray, cov: np.ndarray, obj, img, k: Intrinsics, frame: LocalFrame,
             method: str) -> CameraPose:
    rv, tv = _params_to_rt(p)
    res = _reprojection(obj, img, k, rv, tv)
    x, y = frame.to_grid(p[3:5])
    return CameraPose(float(x), float(y), float(p[5]), float(p[0] % 360.0), float(p[1]),
                      float(p[2]), float(np.sqrt(np.mean(np.sum(res ** 2, axis=1)))), len(obj),
                      cov[3:5, 3:5], k.focal_px, False, method, cov[1:3, 1:3])


def _map_pose(obj, img, k: Intrinsics, sol, frame: LocalFrame, method: str,
              prior: Optional[AttitudePrior], inflation: float) -> CameraPose:
    fit = _map_fit(obj, img, k, sol, prior, inflation)
    return _pose_of(fit.p, fit.cov, obj, img, k, frame, method + "+prior" if prior else method)


def mixture(fits: list[_Fit], weights: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and covariance of the poses `fits` weighted by `weights` (summing to 1): the
    covariance holds each pose's own and the spread between them."""
    w = np.asarray(weights, np.float64)
    ps = np.array([f.p for f in fits])
    ps[:, 0] = ps[0, 0] + (ps[:, 0] - ps[0, 0] + 180.0) % 360.0 - 180.0  # yaw about the first
    mean = w @ ps
    cov = sum(wi * (f.cov + np.outer(pi - mean, pi - mean)) for wi, f, pi in zip(w, fits, ps))
    return mean, cov


EVIDENCE_CLIP = 3.0  # one frame shifts the flight's belief in a regime by at most e^3


@dataclass
class TiltMemory:
    """Which tilt regime a flight without a logged attitude flies in: a gimbal holding the camera
    within a degree of nadir, a multirotor leaning a few degrees, a fixed wing banking ten.

    Each regime is a zero-mean tilt prior (`sigmas`, 1-sigma degrees). A single near-nadir frame
    barely tells them apart (perspective errors of a pixel blur its tilt by degrees), but the
    regime is the flight's, not the frame's: the log-evidence of every fix adds up, each frame's
    contribution clipped (`EVIDENCE_CLIP`) so a false fix cannot swing it, and each pose is the
    mixture of the regimes' poses under the flight's belief so far (this frame included)."""

    sigmas: tuple
    log_belief: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.log_belief = np.zeros(len(self.sigmas))

    @staticmethod
    def clipped(log_z: np.ndarray) -> np.ndarray:
        z = np.asarray(log_z, np.float64)
        if not np.isfinite(z).any():
            return np.zeros_like(z)
        z = np.where(np.isfinite(z), z, -np.inf) - np.max(z[np.isfinite(z)])
        return np.maximum(z, -EVIDENCE_CLIP)

    def weights(self, log_z: np.ndarray) -> np.ndarray:
        """The regimes' posterior weights for a frame of evidence `log_z`."""
        b = self.log_belief + self.clipped(log_z)
        w = np.exp(b - b.max())
        return w / w.sum()

    def learn(self, log_z: np.ndarray) -> None:
        self.log_belief = self.log_belief + self.clipped(log_z)
        self.log_belief -= self.log_belief.max()

    def belief(self) -> dict:
        w = np.exp(self.log_belief - self.log_belief.max())
        return {float(s): float(v) for s, v in zip(self.sigmas, w / w.sum())}


def solve_regimes(img: np.ndarray, world: np.ndarray, k: Intrinsics, frame: LocalFrame,
                  memory: TiltMemory, inflation: float = 1.0,
                  method: str = "pnp") -> tuple[Optional[CameraPose], np.ndarray]:
    """The pose of a frame without a logged attitude: one MAP pose per tilt regime of
    `memory`, combined under the flight's belief; also the frame's log-evidence per regime
    (for `memory.learn` once the fix is accepted). (None, []) when the pose does not solve."""
    got = _prepare(img, world, k, frame, method)
    if got is None:
        return None, np.zeros(0)
    img, obj, sol = got
    fits = [_map_fit(obj, img, k, sol, AttitudePrior(0.0, 0.0, s), inflation)
            for s in memory.sigmas]
    log_z = np.array([log_evidence(f, s) for f, s in zip(fits, memory.sigmas)])
    mean, cov = mixture(fits, memory.weights(log_z))
    return _pose_of(mean, cov, obj, img, k, frame, method + "+tilt regimes"), log_z


KAPPA_PRIOR_LOG_SD = 1.0  # the calibrated kappa is believed within a factor e before any fix
KAPPA_GRID = np.exp(np.linspace(0.0, math.log(30.0), 69))  # kappa 1..30, 5 % steps


@dataclass
class KappaMemory:
    """How much less than independent a flight's reprojection residuals are worth (kappa, the
    pose's inflation), learned from the flight's own fixes where the log gives the attitude.

    kappa stands for the map pair's misregistration, which the residuals cannot show: dates
    that disagree smoothly over a footprint bias the image's own tilt by degrees (kappa 4-11
    across the benchmark's dates) while a map of the flight's own date does not (kappa about 1).
    Each `ok` fix with a logged attitude adds the tilt its matches alone give (its PnP solution
    before the prior, covariance C from independent residuals there) against the log's: d ~ N(0, kappa^2 C + sigma_log^2 I), with C the image-only tilt's
    covariance. The estimate is the MAP kappa on a grid under a log-normal prior about the
    calibrated `kappa0` (1-sigma a factor e), so a few fixes move it little and a flight
    without a logged attitude keeps kappa0."""

    kappa0: float
    n: int = 0  # fixes learned from
    loglik: np.ndarray = None  # type: ignore[assignment]  # summed over them, on KAPPA_GRID

    def __post_init__(self) -> None:
        self.reset()

    def reset(self) -> None:
        self.n = 0
        self.loglik = np.zeros(len(KAPPA_GRID))

    def add(self, d: np.ndarray, cov: np.ndarray, sigma_log: float) -> None:
        """One fix's image-only tilt minus the log's (`d`, degrees), that tilt's covariance and
        the log's 1-sigma; a non-finite one is ignored. O(grid): flights of any length."""
        d, cov = np.asarray(d, np.float64), np.asarray(cov, np.float64)
        if not (np.all(np.isfinite(d)) and np.all(np.isfinite(cov))):
            return
        cs = (KAPPA_GRID ** 2)[:, None, None] * cov[None] + sigma_log ** 2 * np.eye(2)[None]
        _, logdet = np.linalg.slogdet(cs)
        maha = np.einsum("i,kij,j->k", d, np.linalg.inv(cs), d)
        self.loglik = self.loglik - 0.5 * (maha + logdet)
        self.n += 1

    def kappa(self) -> float:
        if not self.n:
            return float(self.kappa0)
        logp = self.loglik - 0.5 * ((np.log(KAPPA_GRID) - math.log(self.kappa0))
                                    / KAPPA_PRIOR_LOG_SD) ** 2
        return float(KAPPA_GRID[int(np.argmax(logp))])


def solve_with_image_tilt(img: np.ndarray, world: np.ndarray, k: Intrinsics, frame: LocalFrame,
                          prior: AttitudePrior, inflation: float
                          ) -> tuple[Optional[CameraPose], Optional[tuple[np.ndarray, np.ndarray]]]:
    """`solve` (pnp) with `prior`, and what `KappaMemory` learns from: the tilt (roll, pitch;
    degrees) the matches alone give (the PnP solution: no prior, independent residuals) and its
    (2, 2) covariance there. (None, None) when the pose does not solve."""
    got = _prepare(img, world, k, frame, "pnp")
    if got is None:
        return None, None
    img, obj, sol = got
    own = _map_fit(obj, img, k, sol, None, 1.0, iters=0)
    return _map_pose(obj, img, k, sol, frame, "pnp", prior, inflation), \
        (own.p[1:3], own.cov[1:3, 1:3])


def disputed_scale_cov(height: float, logged: Optional[float], camera_xy,
                       centroid_xy) -> np.ndarray:
    """Covariance (m^2, 2 x 2) of what a height the log disputes says about the position.

    A fit whose height is off by a fraction d of the logged one has the scale of the map
    wrong by about d: exact where it matched, wrong by d x the distance elsewhere. The camera
    lies `camera_xy - centroid_xy` from the matched ground, so its position is uncertain by d
    times that lever arm, along it. Zero without a logged height, negligible when they agree;
    a partial match that found a wrong scale (the tell of a false fix at high altitude) gets an
    ellipse that says so."""
    if not logged or logged <= 0:
        return np.zeros((2, 2))
    d = (height - logged) / logged
    arm = np.asarray(camera_xy, np.float64) - np.asarray(centroid_xy, np.float64)
    return d ** 2 * np.outer(arm, arm)


class CameraSolver:
    """The pose stage of the query: from a verified candidate to the camera's pose, and the
    checks against the log that refuse an impossible one."""

    def __init__(self, pack, tiles, conf) -> None:
        self.pack = pack
        self.tiles = tiles  # query.cache.TileCache: terrain heights of the tiles
        self.conf = conf
        self.levels = list(pack.levels)
        self.tile_px = int(pack.tile_px)
        self.tilt = TiltMemory(tuple(conf.free_tilt_sigmas_deg))
        self.kappa = KappaMemory(conf.pose_inflation)
        self._pending: Optional[tuple[str, np.ndarray]] = None  # (frame, log-evidence)
        self._pending_tilt: Optional[tuple] = None  # (frame, d, C, sigma_log)

    def new_flight(self) -> None:
        self.tilt.reset()
        self.kappa.reset()
        self._pending = self._pending_tilt = None

    def observe(self, name: str, ok: bool) -> Optional[dict]:
        """A frame's outcome: the tilt regimes and the flight's kappa learn from its pose only
        when it is an `ok` fix (a refused or inconsistent one may be a false match). Returns
        what was learned (JSON-able, for `relearn` when a query resumes), or None."""
        learned = {}
        if self._pending is not None and self._pending[0] == name and ok:
            learned["tilt"] = [float(v) for v in self.tilt.clipped(self._pending[1])]
        if self._pending_tilt is not None and self._pending_tilt[0] == name and ok:
            _, d, cov, sigma = self._pending_tilt
            v = [float(d[0]), float(d[1]), float(cov[0, 0]), float(cov[0, 1]),
                 float(cov[1, 1]), float(sigma)]
            if all(math.isfinite(x) for x in v):  # KappaMemory ignores the others too
                learned["kappa"] = v
        self._pending = self._pending_tilt = None
        if learned:
            self.relearn(learned)
        return learned or None

    def relearn(self, learned: dict) -> None:
        """Learn again what `observe` returned for a fix (a resumed query's kept rows); floats
        round-trip through JSON exactly, so the flight goes on as if never stopped."""
        if "tilt" in learned and len(learned["tilt"]) == len(self.tilt.sigmas):
            self.tilt.learn(np.asarray(learned["tilt"], np.float64))
        if "kappa" in learned and len(learned["kappa"]) == 6:
            d0, d1, c00, c01, c11, sigma = learned["kappa"]
            self.kappa.add(np.array([d0, d1]), np.array([[c00, c01], [c01, c11]]), sigma)

    def correspondences(self, cand) -> tuple[np.ndarray, np.ndarray]:
        """The candidate's inliers as decoded-image pixels (N, 2; OpenCV convention) and map
        points (N, 3: working-CRS x, y and the terrain height, 0 on a plane)."""
        from mapdb import localize, terrain

        m, prep = cand.match, cand.prep
        f = self.levels[cand.level] / prep.gsd  # the fine matching scale
        # frame keypoints: prepared px (OpenCV centres) -> decoded image px
        corner = np.asarray(m.frame_kp, np.float64) + 0.5
        img = localize.project(np.linalg.inv(prep.to_prep), corner) - 0.5
        tile_px = (np.asarray(m.tile_kp, np.float64) + 0.5) / f
        wx, wy = self.pack.spec(cand.tile).transform @ (tile_px[:, 0], tile_px[:, 1])
        hts = self.tiles.heights(cand.tile)
        wz = np.zeros(len(wx)) if hts is None else terrain.grid_height(hts, self.tile_px, tile_px)
        return img, np.column_stack([wx, wy, wz])

    def solve(self, shot, cand) -> tuple[Optional[CameraPose], str]:
        """(pose, '') from the candidate's correspondences, or (None, why not); the pose knows
        the centroid of the ground it matched (`ground_xy`)."""
        import dataclasses

        img, world = self.correspondences(cand)
        centroid = tuple(float(v) for v in np.mean(world[:, :2], axis=0))
        cp, why = self._solve(shot, img, world, LocalFrame.at(self.pack.crs, *centroid))
        return (dataclasses.replace(cp, ground_xy=centroid), "") if cp is not None else (None, why)

    def _solve(self, shot, img, world, lf: LocalFrame) -> tuple[Optional[CameraPose], str]:
        frame, k, c = shot.frame, shot.k, self.conf
        if k is None:
            cp = solve_unknown_focal(img, world, shot.size, lf)
            return (cp, "") if cp is not None else (
                None, "focal length unknown and not told by this near-nadir view")
        self._pending = self._pending_tilt = None
        if frame.roll_deg is not None and frame.pitch_deg is not None:
            sigma = frame.attitude_sigma_deg or c.attitude_sigma_deg  # the log's own, if it says
            prior = AttitudePrior(frame.roll_deg, frame.pitch_deg, sigma)
            if c.learn_inflation and c.pose_method == "pnp":
                cp, seen = solve_with_image_tilt(img, world, k, lf, prior, self.kappa.kappa())
            else:
                cp, seen = solve(img, world, k, lf, c.pose_method, prior, c.pose_inflation), None
            if seen is not None:
                d = seen[0] - np.array([frame.roll_deg, frame.pitch_deg])
                self._pending_tilt = (frame.name, d, seen[1], sigma)
        elif c.pose_method == "homography":
            cp = solve(img, world, k, lf, c.pose_method)
        else:
            cp, log_z = solve_regimes(img, world, k, lf, self.tilt, c.pose_inflation)
            if cp is not None:
                self._pending = (frame.name, log_z)
        return (cp, "") if cp is not None else (None, "the camera pose did not solve")

    def height_above_ground(self, cp: CameraPose, level: int) -> tuple[float, Optional[float]]:
        """(height above the map surface under the camera, height in the DEM's datum or None
        without a DEM)."""
        ground = self.tiles.height_at(cp.x, cp.y, level)  # terrain under the camera
        return cp.height_m - (ground or 0.0), (cp.height_m if ground is not None else None)

    def implausible(self, frame, cp: CameraPose, height: float) -> str:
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

    def apply(self, fix, shot, cand) -> None:
        """Make `fix` (the image centre's) the camera's when its pose solves: position, height
        above the ground, attitude, covariance; IMPLAUSIBLE when the pose contradicts the log.
        Without a pose the fix stays the image centre's, and the log says why."""
        import logging

        from mapdb import geo
        from mapdb.types import Position, Status

        cp, why = self.solve(shot, cand)
        if cp is None:
            logging.getLogger(__name__).info("%s: %s; reporting the image centre", fix.image, why)
            return
        lon, lat = (float(v[0]) for v in geo.to_lonlat([cp.x], [cp.y], self.pack.crs))
        height, datum_height = self.height_above_ground(cp, cand.level)
        fix.lat, fix.lon, fix.x, fix.y = lat, lon, cp.x, cp.y
        fix.alt_m, fix.yaw_deg = round(height, 2), round(cp.yaw_deg, 2)
        fix.alt_amsl_m = None if datum_height is None else round(datum_height, 2)
        fix.roll_deg, fix.pitch_deg = round(cp.roll_deg, 2), round(cp.pitch_deg, 2)
        fix.position = Position.CAMERA
        cov = cp.cov_en + self.conf.pose_floor_m ** 2 * np.eye(2)
        cov = cov + disputed_scale_cov(height, shot.frame.alt_agl_m, (cp.x, cp.y), cp.ground_xy)
        fix.sigma_e_m, fix.sigma_n_m = (float(np.sqrt(cov[i, i])) for i in (0, 1))
        fix.cov_en_m2 = float(cov[0, 1])
        problem = self.implausible(shot.frame, cp, height)
        if problem:
            fix.status, fix.message = Status.IMPLAUSIBLE, problem
