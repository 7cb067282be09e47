"""Frames and angle conventions: eq. (6), BS polar coordinates, FoV window normalisation."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ccisac_msgs_py import frames


def test_bearing_convention_is_compass_clockwise_from_north():
    for enu, bearing in [((0, 1, 0), 0), ((1, 0, 0), 90), ((0, -1, 0), 180), ((-1, 0, 0), 270)]:
        theta, phi, d = frames.enu_to_bs_polar(np.array(enu, float))
        assert math.degrees(theta) == pytest.approx(bearing)
        assert phi == pytest.approx(0.0) and d == pytest.approx(1.0)
    _, phi, _ = frames.enu_to_bs_polar(np.array([0.0, 1.0, 1.0]))
    assert math.degrees(phi) == pytest.approx(45.0)


def test_camera_sits_south_east_of_bs_and_bs_is_at_315_deg_from_camera():
    cam = np.array(frames.CAMERA_POSITION_ENU_M)
    theta, phi, d = frames.enu_to_bs_polar(cam)
    assert math.degrees(theta) == pytest.approx(135.0) and d == pytest.approx(100.0)
    back, _, _ = frames.enu_to_bs_polar(-cam)
    assert math.degrees(back) == pytest.approx(315.0)
    # a UAV straight above the camera appears inside the FoV window
    above = cam + np.array([0.0, 0.0, 100.0])
    th, ph, _ = frames.enu_to_bs_polar(above)
    assert frames.FOV_WINDOW.contains(th, ph)
    assert math.degrees(ph) == pytest.approx(45.0)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(0.0, 2 * math.pi, exclude_max=True),
    st.floats(-1.5, 1.5),
    st.floats(1.0, 5000.0),
)
def test_polar_round_trip(theta, phi, d):
    enu = frames.bs_polar_to_enu(theta, phi, d)
    t2, p2, d2 = frames.enu_to_bs_polar(enu)
    assert d2 == pytest.approx(d, rel=1e-9)
    assert p2 == pytest.approx(phi, abs=1e-9)
    assert math.cos(t2 - theta) == pytest.approx(1.0, abs=1e-9)


def test_spatial_frequencies_are_direction_cosines_times_pi():
    rng = np.random.default_rng(0)
    p = rng.normal(size=(100, 3)) * 100
    theta, phi, d = frames.enu_to_bs_polar(p)
    psi_h, psi_v = frames.spatial_frequencies(theta, phi)
    np.testing.assert_allclose(psi_h, np.pi * p[:, 0] / d, atol=1e-12)
    np.testing.assert_allclose(psi_v, np.pi * p[:, 2] / d, atol=1e-12)


def test_spatial_frequency_inversion_on_the_southern_branch():
    theta = np.radians(np.linspace(91, 269, 50))
    phi = np.radians(np.linspace(-80, 80, 50))
    t2, p2 = frames.angles_from_spatial_frequencies(*frames.spatial_frequencies(theta, phi))
    np.testing.assert_allclose(t2, theta, atol=1e-9)
    np.testing.assert_allclose(p2, phi, atol=1e-9)
    # the mirror direction (northern half-space) has the same psi: the array cannot tell
    mirror = np.pi - theta
    np.testing.assert_allclose(
        frames.spatial_frequencies(mirror, phi)[0], frames.spatial_frequencies(theta, phi)[0], atol=1e-12
    )
    with pytest.raises(ValueError, match="real direction"):
        frames.angles_from_spatial_frequencies(np.pi, np.pi)


def test_window_normalisation_matches_eqs_26_27():
    w = frames.FOV_WINDOW
    assert math.degrees(w.theta_min_rad) == pytest.approx(110) and math.degrees(w.theta_max_rad) == pytest.approx(150)
    assert math.degrees(w.phi_min_rad) == pytest.approx(10) and math.degrees(w.phi_max_rad) == pytest.approx(80)
    a, b = frames.normalise_angles(w.theta_min_rad, w.phi_max_rad)
    assert (a, b) == pytest.approx((0.0, 1.0))
    th, ph = frames.denormalise_angles(0.25, 0.5)
    assert math.degrees(th) == pytest.approx(120.0) and math.degrees(ph) == pytest.approx(45.0)


def test_bad_inputs_are_named():
    with pytest.raises(ValueError, match="position_enu_m"):
        frames.enu_to_bs_polar(np.zeros(3))
    with pytest.raises(ValueError, match=r"shape \(\.\.\., 3\)"):
        frames.enu_to_bs_polar(np.zeros(2))
    with pytest.raises(ValueError, match="theta_min_rad"):
        frames.AngleWindow(1.0, 0.5, 0.1, 0.2)
