"""Flight families: kinematic limits, attitude follows acceleration, flights that leave the view."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ccisac_camera import trajectories as tr
from ccisac_camera import world

FPS = 30.0
N = 240
LIMITS = tr.FlightLimits()


@pytest.fixture(scope="module")
def flights():
    cam = world.default_camera()
    out = []
    for i, fam in enumerate(tr.FAMILIES * 3):
        rng = np.random.default_rng((7, i))
        out.append(tr.generate_flight(rng, fam, N, FPS, cam, exit_rate=0.5))
    return out


def test_speed_acceleration_and_jerk_limits(flights):
    dt = 1.0 / FPS
    for f in flights:
        speed = np.linalg.norm(f.velocity_enu_mps, axis=1)
        assert speed.max() <= LIMITS.max_speed_mps + 1e-9, f.family
        # position integrates the velocity
        assert np.allclose(np.diff(f.position_enu_m, axis=0) / dt, f.velocity_enu_mps[1:], atol=1e-6)
        acc_fd = np.linalg.norm(np.diff(f.velocity_enu_mps, axis=0), axis=1) / dt
        assert acc_fd.max() <= LIMITS.max_accel_mps2 + 1e-6, f.family
        jerk = np.linalg.norm(np.diff(f.accel_enu_mps2, axis=0), axis=1) / dt
        assert jerk.max() <= LIMITS.max_jerk_mps3 + 1e-6, f.family


def test_families_move_differently(flights):
    by = {}
    for f in flights:
        before_exit = f.velocity_enu_mps[: int(0.3 * N)]  # exits start at 35 % of a flight or later
        by.setdefault(f.family, []).append(np.linalg.norm(before_exit, axis=1).mean())
    assert max(by["hover"]) < 3.0
    assert min(by["straight"]) > 3.0
    assert set(by) == set(tr.FAMILIES)


def test_attitude_follows_acceleration(flights):
    for f in flights[:6]:
        z_body = Rotation.from_quat(f.attitude_xyzw).apply([0.0, 0.0, 1.0])
        thrust = f.accel_enu_mps2 + np.array([0.0, 0.0, tr.GRAVITY_MPS2])
        thrust /= np.linalg.norm(thrust, axis=1, keepdims=True)
        assert np.allclose(z_body, thrust, atol=1e-6)


def test_some_flights_leave_the_view(flights):
    cam = world.default_camera()
    left = 0
    for f in flights:
        uv, depth = cam.project(f.position_enu_m)
        inside = cam.in_image(uv) & (depth > 0)
        left += bool(inside.any() and not inside.all())
    assert left >= 3


def test_flights_are_seeded():
    cam = world.default_camera()
    a = tr.generate_flight(np.random.default_rng(3), "evasive", 60, FPS, cam)
    b = tr.generate_flight(np.random.default_rng(3), "evasive", 60, FPS, cam)
    c = tr.generate_flight(np.random.default_rng(4), "evasive", 60, FPS, cam)
    assert np.array_equal(a.position_enu_m, b.position_enu_m)
    assert not np.array_equal(a.position_enu_m, c.position_enu_m)


def test_bad_arguments():
    cam = world.default_camera()
    with pytest.raises(ValueError, match="family"):
        tr.generate_flight(np.random.default_rng(0), "loop", 10, FPS, cam)
    with pytest.raises(ValueError, match="exit_rate"):
        tr.generate_flight(np.random.default_rng(0), "hover", 10, FPS, cam, exit_rate=2.0)
    with pytest.raises(ValueError, match="max_speed_mps"):
        tr.FlightLimits(max_speed_mps=0.0)
    with pytest.raises(ValueError, match="Envelope"):
        tr.Envelope(100.0, 50.0)
