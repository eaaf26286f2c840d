"""mapdb.prepare: yaw hypotheses, the north-up rotation convention (checked against a camera image
rendered independently with OpenCV), scale, centre mapping, masks, level choice and centre crops."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from mapdb.prepare import (
    Prepared,
    center_crop,
    nearest_level,
    prepare,
    rotate_scale,
    yaw_hypotheses,
)

# -- yaw hypotheses ------------------------------------------------------------------------------


def _ang_dist(a: float, b: float) -> float:
    d = abs(a - b) % 360.0
    return min(d, 360.0 - d)


def test_prior_first_then_its_opposite_then_the_sweep():
    hyps = yaw_hypotheses(30.0, 8)
    assert hyps[:2] == pytest.approx([30.0, 210.0])
    assert hyps == pytest.approx([30.0, 210.0, 75.0, 120.0, 165.0, 255.0, 300.0, 345.0])
    assert len(hyps) == len({round(h, 6) for h in hyps})  # 210 is not tried twice


@pytest.mark.parametrize("n", [4, 6, 8, 12])
def test_unknown_prior_sweeps_the_circle_from_north(n):
    hyps = yaw_hypotheses(None, n)
    assert len(hyps) == n >= 4
    assert hyps == pytest.approx([k * 360.0 / n for k in range(n)])
    # every heading is within half a step of some hypothesis
    for true in np.arange(0.0, 360.0, 7.0):
        assert min(_ang_dist(true, h) for h in hyps) <= 180.0 / n + 1e-9


@pytest.mark.parametrize("prior, first, second", [(-90.0, 270.0, 90.0), (370.0, 10.0, 190.0),
                                                  (720.0, 0.0, 180.0), (359.5, 359.5, 179.5)])
def test_hypotheses_are_normalised_to_0_360(prior, first, second):
    hyps = yaw_hypotheses(prior, 8)
    assert hyps[0] == pytest.approx(first) and hyps[1] == pytest.approx(second)
    assert all(0.0 <= h < 360.0 for h in hyps)


def test_a_verified_offset_is_tried_first_and_near_duplicates_dropped():
    # the last fix said the log is ~177 deg off: prior + offset first, then prior, then the sweep
    hyps = yaw_hypotheses(220.0, 8, first=220.0 + 177.0, tol_deg=10.0)
    assert hyps[:2] == pytest.approx([37.0, 220.0])
    assert all(_ang_dist(h, 40.0) > 10.0 for h in hyps[1:])  # prior + 180 is within 10 deg of it
    assert all(_ang_dist(a, b) > 10.0 for i, a in enumerate(hyps) for b in hyps[:i])
    # the likely set alone (a sweep of 1) is what a verified flight tries
    assert yaw_hypotheses(220.0, 1, first=300.0, tol_deg=10.0) == pytest.approx([300.0, 220.0, 40.0])
    # without a logged yaw, `first` starts the sweep
    assert yaw_hypotheses(None, 4, first=30.0) == pytest.approx([30.0, 0.0, 120.0, 210.0, 300.0])


def test_degenerate_sweep_sizes():
    assert yaw_hypotheses(10.0, 1) == pytest.approx([10.0, 190.0])
    assert yaw_hypotheses(10.0, 0) == pytest.approx([10.0, 190.0])  # clamped to 1
    assert yaw_hypotheses(None, 1) == pytest.approx([0.0])
    # a sweep of 2 with a prior only repeats prior/opposite: no duplicates
    assert yaw_hypotheses(10.0, 2) == pytest.approx([10.0, 190.0])


# -- the north-up convention, independently of rotate_scale --------------------------------------

RED, GREEN = (255, 0, 0), (0, 255, 0)
WORLD = 401  # north-up world image, odd so it has a centre pixel


def _world() -> np.ndarray:
    """North-up ground: a red marker to the north of the centre and a green one to the east."""
    img = np.full((WORLD, WORLD, 3), 90, np.uint8)
    c = WORLD // 2
    cv2.circle(img, (c, c - 60), 9, RED, -1)  # north = up
    cv2.circle(img, (c + 60, c), 9, GREEN, -1)  # east = right
    return img


def _camera_view(world: np.ndarray, heading: float, size=(240, 180)) -> np.ndarray:
    """What a nadir camera over the world centre sees when its image top faces `heading`.

    Camera right is heading + 90. A camera pixel offset (dx, dy) (y down) is the world offset
    dx * right + (-dy) * top, with top = (sin h, -cos h) and right = (cos h, sin h) in world
    image axes (x east, y south). Coordinates are continuous with pixel (0, 0) spanning [0, 1);
    OpenCV's warps put pixel centres on integers, hence the half-pixel shifts.
    """
    w, h = size
    t = math.radians(heading)
    r = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    wc = np.array([world.shape[1] / 2.0, world.shape[0] / 2.0])
    cc = np.array([w / 2.0, h / 2.0])
    m = np.c_[r, wc - r @ cc]  # camera px -> world px
    m[:, 2] += r @ [0.5, 0.5] - 0.5  # in OpenCV's pixel-centre coordinates
    return cv2.warpAffine(world, m, (w, h), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                          borderValue=(90, 90, 90))


def _centroid(img: np.ndarray, colour) -> np.ndarray:
    other = [i for i in range(3) if colour[i] == 0]
    on = next(i for i in range(3) if colour[i] == 255)
    sel = (img[..., on] > 180) & np.all(img[..., other] < 80, axis=-1)
    assert sel.sum() > 50, "marker not found"
    ys, xs = np.nonzero(sel)
    return np.array([xs.mean(), ys.mean()]) + 0.5  # pixel (0, 0) spans [0, 1)


@pytest.mark.parametrize("heading", [0.0, 30.0, 90.0, 135.0, 250.0, -40.0])
def test_rotating_by_the_heading_makes_the_camera_image_north_up(heading):
    cam = _camera_view(_world(), heading)
    # sanity of the independent rendering: heading 90 (top faces east) puts east at the top
    if heading == 90.0:
        g = _centroid(cam, GREEN)
        assert g[1] < cam.shape[0] / 2 - 40 and abs(g[0] - cam.shape[1] / 2) < 3
    out, _, m = rotate_scale(cam, heading, 1.0)
    centre = m @ np.array([cam.shape[1] / 2.0, cam.shape[0] / 2.0, 1.0])
    red, green = _centroid(out, RED) - centre, _centroid(out, GREEN) - centre
    # within 2 px (2 degrees at 60 px): the sub-pixel placement is tested further below
    assert red == pytest.approx([0.0, -60.0], abs=2.0)  # north is up
    assert green == pytest.approx([60.0, 0.0], abs=2.0)  # east is right
    # M really maps input px to output px
    red_in = np.r_[_centroid(cam, RED), 1.0]
    assert m @ red_in == pytest.approx(_centroid(out, RED), abs=2.0)


def test_a_wrong_hypothesis_leaves_the_residual_rotation():
    cam = _camera_view(_world(), 100.0)
    out, _, m = rotate_scale(cam, 80.0, 1.0)  # 20 degrees short
    centre = m @ np.array([cam.shape[1] / 2.0, cam.shape[0] / 2.0, 1.0])
    red = _centroid(out, RED) - centre
    # north still needs a further clockwise turn of 20 degrees: it sits 20 degrees
    # counter-clockwise of up (towards the left)
    ang = math.degrees(math.atan2(red[0], -red[1]))
    assert ang == pytest.approx(-20.0, abs=2.0)


# -- scale, canvas, mask, centre -----------------------------------------------------------------


def _rotated_box(w: int, h: int, yaw: float, s: float) -> tuple[float, float]:
    c, sn = abs(math.cos(math.radians(yaw))), abs(math.sin(math.radians(yaw)))
    return s * (w * c + h * sn), s * (w * sn + h * c)


@pytest.mark.parametrize("yaw, scale", [(0.0, 0.5), (0.0, 1.7), (37.0, 0.8), (90.0, 1.0),
                                        (215.0, 0.3), (300.0, 0.12)])
def test_output_size_and_mask_follow_scale_and_rotation(yaw, scale):
    h, w = 240, 320
    img = np.full((h, w, 3), 200, np.uint8)
    out, mask, m = rotate_scale(img, yaw, scale)
    bw, bh = _rotated_box(w, h, yaw, scale)
    assert out.shape[1] == pytest.approx(bw, abs=2) and out.shape[0] == pytest.approx(bh, abs=2)
    assert mask.shape == out.shape[:2] and mask.dtype == bool
    # the mask covers the frame's area and only where pixels were drawn (the one-pixel rim is
    # interpolated with the black surround, so compare one pixel in from it)
    assert mask.sum() == pytest.approx(w * h * scale * scale, rel=0.05)
    k = np.ones((3, 3), np.uint8)
    inner = cv2.erode(mask.astype(np.uint8), k, borderType=cv2.BORDER_CONSTANT, borderValue=0) > 0
    outer = cv2.dilate(mask.astype(np.uint8), k) > 0
    assert inner.sum() > 0.5 * mask.sum()
    assert np.all(out[inner] == 200) and not out[~outer].any()
    if yaw % 90 != 0:
        assert not mask[0, 0] and not mask[-1, -1]  # canvas corners are outside a rotated frame
    # the linear part of M is the scaled rotation
    assert math.hypot(m[0, 0], m[1, 0]) == pytest.approx(scale)


@pytest.mark.parametrize("yaw, image_gsd, level_gsd", [(0.0, 0.25, 0.5), (37.0, 0.25, 0.5),
                                                       (123.0, 0.5, 0.5), (250.0, 0.1, 1.0),
                                                       (-30.0, 1.0, 0.5)])
def test_prepare_maps_the_image_centre_to_prepared_center(yaw, image_gsd, level_gsd):
    h, w = 180, 260
    img = np.full((h, w, 3), 60, np.uint8)
    cv2.circle(img, (w // 2, h // 2), 12, RED, -1)  # a marker on the image centre
    prep = prepare(img, image_gsd, 2, level_gsd, yaw)
    assert isinstance(prep, Prepared)
    assert prep.gsd == level_gsd and prep.level == 2
    assert prep.yaw_deg == pytest.approx(yaw % 360.0) and 0 <= prep.yaw_deg < 360
    scale = image_gsd / level_gsd
    bw, bh = _rotated_box(w, h, yaw, scale)
    assert prep.image.shape[1] == pytest.approx(bw, abs=2)
    assert prep.image.shape[0] == pytest.approx(bh, abs=2)
    assert prep.mask.sum() == pytest.approx(w * h * scale * scale, rel=0.06)
    found = _centroid(prep.image, RED) if scale * 12 >= 5 else None
    if found is not None:
        # the marker centre is at pixel w/2 (pixel centres at +0.5): allow half a source pixel
        assert found == pytest.approx(prep.center, abs=0.5 * scale + 1.0)
    assert prep.center[0] == pytest.approx(prep.image.shape[1] / 2, abs=1.0)
    assert prep.center[1] == pytest.approx(prep.image.shape[0] / 2, abs=1.0)


def _blob_centroid(image: np.ndarray) -> np.ndarray:
    """Intensity centroid in continuous px, pixel (0, 0) spanning [0, 1) (rasterio convention)."""
    a = image[..., 0].astype(np.float64)
    yy, xx = np.mgrid[0:a.shape[0], 0:a.shape[1]]
    return np.array([(a * (xx + 0.5)).sum() / a.sum(), (a * (yy + 0.5)).sum() / a.sum()])


@pytest.mark.parametrize("scale, yaw", [(4.0, 0.0), (4.0, 30.0), (2.0, 75.0), (1.0, 135.0)])
def test_prepare_centre_is_subpixel_exact(scale, yaw):
    h, w = 90, 130
    yy, xx = np.mgrid[0:h, 0:w]
    g = np.exp(-((xx + 0.5 - w / 2) ** 2 + (yy + 0.5 - h / 2) ** 2) / (2 * 6.0 ** 2))
    img = np.repeat((g * 255).astype(np.uint8)[..., None], 3, axis=2)
    assert _blob_centroid(img) == pytest.approx([w / 2, h / 2], abs=0.05)
    prep = prepare(img, scale, 0, 1.0, yaw)
    assert _blob_centroid(prep.image) == pytest.approx(prep.center, abs=0.25)


def test_heavy_downscale_is_antialiased():
    """scale < 0.5 resizes with INTER_AREA first: a fine checkerboard averages to grey."""
    yy, xx = np.mgrid[0:400, 0:400]
    board = (((yy + xx) % 2) * 255).astype(np.uint8)
    img = np.repeat(board[..., None], 3, axis=2)
    out, mask, _ = rotate_scale(img, 30.0, 0.2)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    vals = out[inner][:, 0].astype(float)
    assert abs(vals.mean() - 127.5) < 10 and vals.std() < 12  # no aliasing into stripes


# -- level choice, crops -------------------------------------------------------------------------


@pytest.mark.parametrize("gsd, level", [(0.3, 0), (0.70, 0), (0.72, 1), (1.0, 1), (1.40, 1),
                                        (1.45, 2), (9.0, 2)])
def test_nearest_level_is_chosen_in_log_scale(gsd, level):
    levels = [0.5, 1.0, 2.0]
    assert nearest_level(gsd, levels) == level
    # 0.72 and 1.45 are linearly nearer the finer level; log scale says otherwise
    if gsd in (0.72, 1.45):
        assert int(np.argmin([abs(gsd - g) for g in levels])) == level - 1


def _prep(image: np.ndarray, center) -> Prepared:
    return Prepared(image, np.ones(image.shape[:2], bool), 0.5, 0, 0.0, center, np.eye(3))


def test_center_crop_inside():
    img = np.random.default_rng(0).integers(0, 255, (200, 300, 3), dtype=np.uint8)
    crop, (x0, y0) = center_crop(_prep(img, (150.0, 100.0)), 64)
    assert (x0, y0) == (118, 68) and crop.shape == (64, 64, 3)
    assert np.array_equal(crop, img[68:132, 118:182])


def test_center_crop_pads_with_zeros_around_a_small_frame():
    img = np.full((60, 100, 3), 7, np.uint8)
    crop, (x0, y0) = center_crop(_prep(img, (50.0, 30.0)), 128)
    assert (x0, y0) == (-14, -34) and crop.shape == (128, 128, 3)
    assert np.all(crop[34:94, 14:114] == 7)
    inside = np.zeros((128, 128), bool)
    inside[34:94, 14:114] = True
    assert np.all(crop[~inside] == 0)


def test_center_crop_off_the_edge_and_fully_outside():
    img = np.full((50, 50, 3), 9, np.uint8)
    crop, (x0, y0) = center_crop(_prep(img, (0.0, 0.0)), 20)
    assert (x0, y0) == (-10, -10)
    assert np.all(crop[10:, 10:] == 9) and np.all(crop[:10] == 0) and np.all(crop[:, :10] == 0)
    crop, _ = center_crop(_prep(img, (500.0, 500.0)), 20)
    assert crop.shape == (20, 20, 3) and not crop.any()


# -- rectification of tilted frames --------------------------------------------------------------


@pytest.mark.parametrize("roll,pitch", [(0.0, 25.0), (-12.0, 8.0), (30.0, -30.0)])
def test_a_tilted_frame_rectified_matches_the_nadir_view(tmp_path, make_geotiff, roll, pitch):
    """Render the same place from the same point, tilted and straight down; rectified with the
    known tilt, the tilted frame shows what the nadir one shows, pixel for pixel."""
    import rasterio

    from mapdb import simulate as sm
    from mapdb.camera import Intrinsics
    from mapdb.prepare import nadir_homography, prepare

    rng = np.random.default_rng(3)  # fine texture: a wrong warp cannot hide in smooth areas
    noise = cv2.GaussianBlur(rng.uniform(0, 255, (1400, 1400, 3)).astype(np.float32), (0, 0), 2.0)
    texture = np.clip((noise - noise.mean()) * 4 + 128, 0, 255).astype(np.uint8)
    path = make_geotiff(size=(1400, 1400), res=0.25, data=texture)
    cam = sm.Camera(320, 240, 60.0)
    with rasterio.open(path) as src:
        work = sm.working_crs(src)
        x, y = src.transform @ (700, 700)
        tilted, _ = sm.render_frame(src, work, sm.Pose(x, y, 40.0, 30.0, roll, pitch), cam)
        nadir, _ = sm.render_frame(src, work, sm.Pose(x, y, 40.0, 30.0), cam)
    tilted, nadir = tilted.astype(np.uint8), nadir.astype(np.uint8)
    k = Intrinsics.centred(320, 240, cam.focal_px)
    gsd = cam.gsd(40.0)
    hpre = nadir_homography(k, roll, pitch)
    rect = prepare(tilted, gsd, 0, gsd, 30.0, hpre)
    ref = prepare(nadir, gsd, 0, gsd, 30.0)
    # the nadir point: the principal point of the nadir view (pixel corners), in each canvas
    pp = np.array([160.0, 120.0, 1.0])
    a, b = rect.to_prep @ np.linalg.inv(hpre) @ pp, ref.to_prep @ pp
    off = a[:2] / a[2] - b[:2] / b[2]
    # compare where both canvases hold valid pixels, after aligning them by that offset
    h, w = ref.image.shape[:2]
    ys, xs = np.mgrid[0:h, 0:w]
    u, v = np.rint(xs + off[0]).astype(int), np.rint(ys + off[1]).astype(int)
    inside = (u >= 0) & (v >= 0) & (u < rect.image.shape[1]) & (v < rect.image.shape[0])
    both = inside.copy()
    both[inside] = ref.mask[inside] & rect.mask[v[inside], u[inside]]
    erode = cv2.erode(both.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
    diff = np.abs(ref.image[erode].astype(float) - rect.image[v[erode], u[erode]].astype(float))
    assert erode.sum() > 0.05 * h * w  # a 25 deg tilt at 40 m moves the view by 19 m
    assert np.median(diff) < 4, np.median(diff)  # the opposite tilt: ~38
