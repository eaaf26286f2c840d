"""mapdb.localize: homography projection, the local similarity of a homography (sign convention:
image y down, positive = clockwise on the ground), the plausibility checks, the yaw a verified match
implies, and tile pixels to the working CRS through the tile's Affine."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest
from affine import Affine

from mapdb.localize import estimated_yaw, plausible, project, similarity_of, tile_to_world
from mapdb.prepare import rotate_scale
from mapdb.types import TileSpec


def _sim(scale: float, cw_deg: float, tx: float = 0.0, ty: float = 0.0) -> np.ndarray:
    """Similarity that turns image content clockwise (on screen, y down) by cw_deg."""
    t = math.radians(cw_deg)
    return np.array([[scale * math.cos(t), -scale * math.sin(t), tx],
                     [scale * math.sin(t), scale * math.cos(t), ty], [0.0, 0.0, 1.0]])


PERSPECTIVE = np.array([[1.1, 0.05, 12.0], [-0.03, 0.95, -7.0], [2e-4, -1e-4, 1.0]])

# -- project -------------------------------------------------------------------------------------


def test_project_identity_translation_and_shapes():
    pts = np.array([[0.0, 0.0], [10.0, 5.0], [-3.0, 7.5]])
    assert project(np.eye(3), pts) == pytest.approx(pts)
    shifted = project(_sim(1.0, 0.0, 4.0, -2.0), pts)
    assert shifted.shape == (3, 2) and shifted == pytest.approx(pts + [4.0, -2.0])
    one = project(_sim(2.0, 0.0), (3.0, 4.0))
    assert one.shape == (2,) and one == pytest.approx([6.0, 8.0])
    assert project(np.eye(3) * 5.0, [1.0, 2.0]) == pytest.approx([1.0, 2.0])  # scale-invariant


def test_project_matches_opencv_on_a_perspective_homography():
    pts = np.random.default_rng(1).uniform(-200, 400, (50, 2))
    ref = cv2.perspectiveTransform(pts[None].astype(np.float64), PERSPECTIVE)[0]
    assert project(PERSPECTIVE, pts) == pytest.approx(ref, rel=1e-9, abs=1e-9)


# -- similarity_of -------------------------------------------------------------------------------


@pytest.mark.parametrize("scale", [0.3, 1.0, 2.5])
@pytest.mark.parametrize("cw", [-170.0, -45.0, -5.0, 0.0, 12.0, 90.0, 179.0])
def test_similarity_of_recovers_scale_and_rotation(scale, cw):
    s, rot, aniso = similarity_of(_sim(scale, cw, 30.0, -20.0), (17.0, 40.0))
    assert s == pytest.approx(scale)
    assert rot == pytest.approx(cw, abs=1e-9)
    assert aniso == pytest.approx(1.0)


def test_positive_rotation_is_clockwise_on_screen_as_opencv_draws_it():
    # OpenCV's getRotationMatrix2D angle is counter-clockwise on screen: -20 is 20 deg clockwise
    m = np.r_[cv2.getRotationMatrix2D((50.0, 50.0), -20.0, 1.5), [[0, 0, 1]]]
    s, rot, _ = similarity_of(m, (50.0, 50.0))
    assert s == pytest.approx(1.5) and rot == pytest.approx(20.0)
    # the image's "up" vector, turned clockwise, leans to the right
    up = project(m, (50.0, 0.0)) - project(m, (50.0, 50.0))
    assert up[0] > 0 and up[1] < 0


def test_similarity_of_uses_the_local_jacobian_of_a_perspective_homography():
    at = (120.0, 80.0)
    eps = 1e-4
    def d(dx: float, dy: float) -> np.ndarray:  # central difference along (dx, dy)
        return project(PERSPECTIVE, (at[0] + dx, at[1] + dy)) - project(PERSPECTIVE,
                                                                       (at[0] - dx, at[1] - dy))

    jac = np.c_[d(eps, 0.0), d(0.0, eps)] / (2 * eps)
    sv = np.linalg.svd(jac, compute_uv=False)
    s, rot, aniso = similarity_of(PERSPECTIVE, at)
    assert s == pytest.approx(math.sqrt(np.linalg.det(jac)), rel=1e-5)
    assert aniso == pytest.approx(sv[0] / sv[1], rel=1e-5)
    # the Jacobian's rotation part: atan2 of its antisymmetric over symmetric trace
    ref = math.degrees(math.atan2(jac[1, 0] - jac[0, 1], jac[0, 0] + jac[1, 1]))
    assert rot == pytest.approx(ref, abs=1e-4)
    # it differs from place to place (perspective), so the point matters
    assert similarity_of(PERSPECTIVE, (0.0, 0.0))[0] != pytest.approx(s, rel=1e-3)


def test_anisotropy_and_mirrors():
    s, _, aniso = similarity_of(np.diag([2.0, 1.0, 1.0]), (0.0, 0.0))
    assert aniso == pytest.approx(2.0) and s == pytest.approx(math.sqrt(2.0))
    _, _, aniso = similarity_of(np.diag([-1.0, 1.0, 1.0]), (5.0, 5.0))
    assert aniso == math.inf  # a mirror


# -- plausible -----------------------------------------------------------------------------------

AT = (64.0, 64.0)
RANGE = (1 / 1.6, 1.6)


def test_plausible_accepts_a_nadir_match_at_the_right_scale():
    assert plausible(_sim(1.0, 0.0, 5, 5), AT, RANGE)
    assert plausible(_sim(1.4, -25.0), AT, RANGE, max_rot_deg=30.0)
    assert plausible(PERSPECTIVE, AT, RANGE, max_rot_deg=30.0)  # mild perspective


@pytest.mark.parametrize("h, why", [
    (None, "no homography"),
    (np.full((3, 3), np.nan), "not finite"),
    (np.diag([-1.0, 1.0, 1.0]), "mirror"),
    (np.diag([1.0, -1.0, 1.0]) @ _sim(1.0, 30.0), "mirror of a rotation"),
    (_sim(2.0, 0.0), "scale too large"),
    (_sim(0.4, 0.0), "scale too small"),
    (np.array([[1.0, 1.5, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]), "shear"),
    (np.diag([1.6, 0.7, 1.0]), "anisotropic"),
    (_sim(1.0, 45.0), "residual rotation"),
    (_sim(1.0, -120.0), "residual rotation the other way"),
])
def test_plausible_rejects(h, why):
    assert not plausible(h, AT, RANGE, max_aniso=2.0, max_rot_deg=30.0), why


def test_plausible_rotation_bound_is_the_argument():
    assert not plausible(_sim(1.0, 45.0), AT, RANGE, max_rot_deg=30.0)
    assert plausible(_sim(1.0, 45.0), AT, RANGE, max_rot_deg=50.0)
    assert plausible(_sim(1.0, 170.0), AT, RANGE)  # default 180: rotation not checked


# -- estimated_yaw -------------------------------------------------------------------------------


@pytest.mark.parametrize("applied, residual, expected", [(30.0, 10.0, 40.0), (350.0, 20.0, 10.0),
                                                         (10.0, -20.0, 350.0), (0.0, 0.0, 0.0),
                                                         (180.0, -179.0, 1.0)])
def test_estimated_yaw_adds_the_residual_rotation(applied, residual, expected):
    yaw = estimated_yaw(applied, _sim(1.2, residual, 3.0, 4.0), (20.0, 30.0))
    assert 0.0 <= yaw < 360.0
    assert min(abs(yaw - expected), 360 - abs(yaw - expected)) < 1e-6


@pytest.mark.parametrize("heading, hypothesis", [(100.0, 80.0), (33.0, 45.0), (350.0, 5.0),
                                                 (200.0, 200.0)])
def test_estimated_yaw_recovers_the_heading_from_a_wrong_hypothesis(heading, hypothesis):
    """Camera -> prepared (rotate_scale under the hypothesis) and camera -> north-up ground (the
    heading) fix the homography prepared -> ground; its residual gives the heading back."""
    w, h = 320, 240
    cam = np.zeros((h, w, 3), np.uint8)
    _, _, m_prep = rotate_scale(cam, hypothesis, 0.5)
    t = math.radians(heading)
    # ground offset of a camera offset (x right, y down; top of image faces `heading`)
    r = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    pts = np.random.default_rng(3).uniform(0, [w, h], (40, 2))
    ground = (pts - [w / 2, h / 2]) @ r.T * 0.5 + [1000.0, 2000.0]
    prepared = np.c_[pts, np.ones(len(pts))] @ m_prep.T
    hom, _ = cv2.findHomography(prepared, ground, 0)
    centre = tuple(m_prep @ [w / 2, h / 2, 1.0])
    assert plausible(hom, centre, RANGE, max_rot_deg=30.0)
    yaw = estimated_yaw(hypothesis, hom, centre)
    assert min(abs(yaw - heading % 360), 360 - abs(yaw - heading % 360)) < 1e-3


# -- tile_to_world -------------------------------------------------------------------------------


def test_tile_to_world_through_an_affine():
    tr = Affine(0.5, 0.0, 500000.0, 0.0, -0.5, 5000000.0)
    assert tile_to_world(tr, (0.0, 0.0)) == (500000.0, 5000000.0)  # upper-left pixel corner
    assert tile_to_world(tr, (10.0, 20.0)) == pytest.approx((500005.0, 4999990.0))
    assert tile_to_world(tr, np.array([0.5, 0.5])) == pytest.approx((500000.25, 4999999.75))
    x, y = tile_to_world(tr, (np.float32(3), np.float32(4)))
    assert type(x) is float and type(y) is float
    spec = TileSpec(index=0, level=0, gsd=0.5, source=0, grid_row=0, grid_col=0, size=256,
                    transform=tr)
    assert tile_to_world(tr, (128.0, 128.0)) == pytest.approx(spec.center)


def test_tile_to_world_rotated_affine():
    tr = Affine.translation(1000.0, 2000.0) @ Affine.rotation(30.0) @ Affine.scale(2.0, -2.0)
    x, y = tile_to_world(tr, (10.0, 0.0))
    assert (x, y) == pytest.approx((1000.0 + 20 * math.cos(math.radians(30)),
                                    2000.0 + 20 * math.sin(math.radians(30))))
    back = ~tr @ (x, y)
    assert back == pytest.approx((10.0, 0.0))
