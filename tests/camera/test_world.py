"""Camera geometry: the FoV corners against the BS window, projection round trips, bad input."""

import math

import numpy as np
import pytest

from ccisac_camera import world
from ccisac_msgs_py import frames

W, H = world.IMAGE_WIDTH_PX, world.IMAGE_HEIGHT_PX


def _bs_deg(points):
    theta, phi, _ = frames.enu_to_bs_polar(points)
    return np.degrees(theta), np.degrees(phi)


def test_camera_sits_where_the_contract_says():
    cam = world.default_camera()
    assert np.allclose(cam.position_enu_m, frames.CAMERA_POSITION_ENU_M)
    assert (cam.width_px, cam.height_px) == (960, 540)
    # the BS is at bearing 315 deg seen from the camera
    e, n, _ = -cam.position_enu_m
    assert math.degrees(math.atan2(e, n)) % 360 == pytest.approx(315.0)


def test_mid_edges_and_centre_map_onto_the_window_at_the_reference_altitude():
    cam = world.default_camera()
    h = world.REFERENCE_ALTITUDE_M
    pts = cam.back_project(np.array([[0.0, H / 2], [W, H / 2], [W / 2, H / 2]]), h)
    theta, phi = _bs_deg(pts)
    assert theta[0] == pytest.approx(110.0, abs=1.0)
    assert theta[1] == pytest.approx(150.0, abs=1.0)
    assert theta[2] == pytest.approx(130.0, abs=0.5)
    assert phi[2] == pytest.approx(45.0, abs=0.5)


def test_fov_corners_orientation_and_window_coverage():
    cam = world.default_camera()
    corners = cam.image_corners()  # TL, TR, BL, BR
    low, high = 20.0, 90.0  # default altitude envelope
    th_lo, ph_lo = _bs_deg(cam.back_project(corners, low))
    th_hi, ph_hi = _bs_deg(cam.back_project(corners, high))
    # image x grows with theta, image top is the high-phi side
    assert th_lo[1] > th_lo[0] and th_lo[3] > th_lo[2]
    assert ph_lo[0] > ph_lo[2] and ph_hi[1] > ph_hi[3]
    # the envelope's lowest corners reach the window's low-phi edge, the highest ones most of its high-phi side
    assert ph_lo.min() < 15.0 and ph_lo.min() > 5.0
    assert ph_hi.max() > 65.0  # phi 70..80 deg needs altitudes above ~100 m (docs/camera.md)
    # at the reference altitude the bottom corners lie inside the window
    th_ref, ph_ref = _bs_deg(cam.back_project(corners, world.REFERENCE_ALTITUDE_M))
    assert frames.FOV_WINDOW.contains(np.radians(th_ref[2:]), np.radians(ph_ref[2:])).all()


def test_projection_round_trip():
    cam = world.default_camera()
    rng = np.random.default_rng(0)
    uv = np.stack([rng.uniform(0, W, 200), rng.uniform(0, H, 200)], axis=1)
    alt = rng.uniform(10, 300, 200)
    pts = cam.back_project(uv, alt)
    assert np.allclose(pts[:, 2], alt)
    uv2, depth = cam.project(pts)
    assert np.all(depth > 0)
    assert np.allclose(uv2, uv, atol=1e-6)


def test_points_behind_the_camera_have_no_pixel():
    cam = world.default_camera()
    behind = cam.position_enu_m - 10.0 * cam.rotation_cam_from_enu[2]
    uv, depth = cam.project(behind)
    assert depth < 0 and np.all(np.isnan(uv))


def test_bad_camera_parameters_are_rejected():
    with pytest.raises(ValueError, match="focal"):
        world.PinholeCamera(960, 540, -1.0, 1.0, 480, 270, np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="rotation"):
        world.PinholeCamera(960, 540, 1.0, 1.0, 480, 270, np.zeros(3), 2 * np.eye(3))
    with pytest.raises(ValueError, match="vertical"):
        world.rotation_from_axis((0, 0, 1), 0.0)
    with pytest.raises(ValueError, match="reference_altitude_m"):
        world.design_camera(reference_altitude_m=-5.0)
