"""Seeded UAV flights: six families of reference paths, tracked under speed, acceleration and jerk limits.

What this module implements
    * :class:`FlightLimits` and :class:`Envelope`: the kinematic limits (speed 0..27 m/s, paper
      Sec. VI robustness text / docs/reference.md section 1) and the altitude envelope.
    * Reference generators for the families ``hover`` (hover with drift), ``straight`` (straight
      passes), ``orbit`` (circles and figure-eights), ``waypoints`` (random waypoints), ``evasive``
      (evasive turns), ``climb`` (climbs and descents).
    * :func:`track`: a point-mass quadrotor that follows a reference with a PD law whose jerk,
      acceleration and speed are clipped to the limits (norm projections, so a limit is never exceeded
      and the clipping of one quantity never breaks the bound on the one before it).
    * :func:`attitude_from_acceleration`: attitude follows acceleration: the body z axis is the
      specific-thrust direction ``(a + g e_up) / |a + g e_up|`` (a quadrotor tilts its thrust to
      accelerate), the body x axis the heading of the velocity (held while hovering).

The generator is hand-written because no library generates this mix of families with hard jerk
limits; scipy's Rotation turns the body axes into quaternions.

Flights start inside the camera's view and the BS window (anchors are back-projected random
pixels at random altitudes, kept if their BS angles are inside ``frames.FOV_WINDOW``); with the rate
``exit_rate`` a flight dashes out of the view (vision loss is a real case), and straight passes
leave it by themselves.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from ccisac_msgs_py import frames

from .world import PinholeCamera

#: Standard gravity [m/s^2].
GRAVITY_MPS2 = 9.80665

FAMILIES = ("hover", "straight", "orbit", "waypoints", "evasive", "climb")


@dataclass(frozen=True)
class FlightLimits:
    """Kinematic limits of the simulated quadrotor.

    ``max_speed_mps``: 27 m/s, the top of the paper's 0..27 m/s range. ``max_accel_mps2`` 8 m/s^2
    and ``max_jerk_mps3`` 25 m/s^3: a documented choice for a camera-carrying quadrotor (about
    0.8 g of horizontal acceleration, reached in a third of a second).
    """

    max_speed_mps: float = 27.0
    max_accel_mps2: float = 8.0
    max_jerk_mps3: float = 25.0

    def __post_init__(self) -> None:
        for name in ("max_speed_mps", "max_accel_mps2", "max_jerk_mps3"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"FlightLimits.{name}: expected a positive number, got {v}")


@dataclass(frozen=True)
class Envelope:
    """Altitude envelope [m] of the flights (above the ground plane of the BS and the camera).

    Default 20..90 m: the UAV stays resolvable (>= ~6 px at the far edge, see docs/camera.md) and the
    camera view at these altitudes spans the BS window's elevations. The paper's 30..400 m is
    available as ``Envelope(30, 400)`` (above ~150 m the UAV shrinks to a few pixels).
    """

    min_altitude_m: float = 20.0
    max_altitude_m: float = 90.0

    def __post_init__(self) -> None:
        if not 0.0 < self.min_altitude_m < self.max_altitude_m:
            raise ValueError(
                f"Envelope: need 0 < min_altitude_m < max_altitude_m, got {self.min_altitude_m}, {self.max_altitude_m}"
            )


@dataclass(frozen=True)
class Flight:
    """One sampled flight: time [s] (N,), position [m] / velocity [m/s] / acceleration [m/s^2] in
    ``bs_enu`` (N, 3), attitude quaternions xyzw (N, 4), its family and whether it was told to exit."""

    family: str
    t_s: np.ndarray
    position_enu_m: np.ndarray
    velocity_enu_mps: np.ndarray
    accel_enu_mps2: np.ndarray
    attitude_xyzw: np.ndarray
    exits_view: bool = False
    meta: dict = field(default_factory=dict)


# --------------------------------------------------------------------------------------------------
# anchors


def sample_anchor(rng: np.random.Generator, camera: PinholeCamera, envelope: Envelope,
                  margin_px: float = 60.0, window: frames.AngleWindow = frames.FOV_WINDOW,
                  max_tries: int = 200) -> np.ndarray:
    """A point [m] (3,) that the camera sees (``margin_px`` inside the image) at an altitude in the
    envelope and whose BS angles lie in ``window``."""
    for _ in range(max_tries):
        uv = np.array([rng.uniform(margin_px, camera.width_px - margin_px),
                       rng.uniform(margin_px, camera.height_px - margin_px)])
        h = rng.uniform(envelope.min_altitude_m, envelope.max_altitude_m)
        p = camera.back_project(uv, h)
        if not np.all(np.isfinite(p)):
            continue
        theta, phi, _ = frames.enu_to_bs_polar(p)
        if window.contains(theta, phi):
            return p
    raise RuntimeError("sample_anchor: no point of the envelope is both in view and in the BS window")


# --------------------------------------------------------------------------------------------------
# reference paths: each returns p_ref (N, 3) for times t (N,)


def _ref_hover(rng, t, anchor, camera, envelope, view_half_m):
    drift_v = rng.normal(0.0, 0.25, 3) * np.array([1, 1, 0.3])
    p = anchor + t[:, None] * drift_v
    for _ in range(2):
        amp = rng.uniform(0.2, 1.5, 3) * np.array([1, 1, 0.4])
        w = rng.uniform(0.2, 1.2, 3)
        ph = rng.uniform(0, 2 * np.pi, 3)
        p = p + amp * np.sin(w * t[:, None] + ph)
    return p, {}


def _ref_straight(rng, t, anchor, camera, envelope, view_half_m):
    speed = rng.uniform(5.0, 25.0)
    heading = rng.uniform(0, 2 * np.pi)
    climb = rng.uniform(-0.15, 0.15)
    d = np.array([math.sin(heading), math.cos(heading), climb])
    d /= np.linalg.norm(d)
    t_mid = rng.uniform(0.3, 0.7) * t[-1]
    return anchor + (t - t_mid)[:, None] * speed * d, {"speed_mps": speed}


def _ref_orbit(rng, t, anchor, camera, envelope, view_half_m):
    radius = rng.uniform(0.25, 0.9) * view_half_m
    speed = rng.uniform(1.0, max(1.5, min(20.0, math.sqrt(6.0 * radius))))  # centripetal a = v^2/R <= 6 m/s^2
    omega = speed / radius * rng.choice([-1.0, 1.0])
    ph = rng.uniform(0, 2 * np.pi)
    rot = rng.uniform(0, 2 * np.pi)
    s = omega * t + ph
    if rng.random() < 0.5:  # circle
        x, y = radius * np.cos(s), radius * np.sin(s)
        kind = "circle"
    else:  # figure-eight (lemniscate of Gerono)
        x, y = radius * np.sin(s), radius * np.sin(s) * np.cos(s)
        kind = "figure_eight"
    c, sn = math.cos(rot), math.sin(rot)
    z = rng.uniform(0.0, 3.0) * np.sin(rng.uniform(0.1, 0.5) * t)
    p = anchor + np.stack([c * x - sn * y, sn * x + c * y, z], axis=-1)
    return p, {"shape": kind, "radius_m": radius, "speed_mps": speed}


def _ref_waypoints(rng, t, anchor, camera, envelope, view_half_m):
    n = int(rng.integers(3, 7))
    pts = [anchor] + [sample_anchor(rng, camera, envelope) for _ in range(n - 1)]
    speed = rng.uniform(3.0, 20.0)
    seg = np.array([np.linalg.norm(b - a) for a, b in zip(pts[:-1], pts[1:])])
    s_cum = np.concatenate([[0.0], np.cumsum(seg)])
    s = np.minimum(speed * t, s_cum[-1])
    p = np.stack([np.interp(s, s_cum, [q[i] for q in pts]) for i in range(3)], axis=-1)
    return p, {"speed_mps": speed, "n_waypoints": n}


def _ref_evasive(rng, t, anchor, camera, envelope, view_half_m):
    speed = rng.uniform(10.0, 24.0)
    dt = t[1] - t[0]
    heading = rng.uniform(0, 2 * np.pi)
    next_turn = rng.uniform(0.8, 2.5)
    vel = np.zeros((len(t), 3))
    vz = 0.0
    for i, ti in enumerate(t):
        if ti >= next_turn:
            heading += rng.choice([-1.0, 1.0]) * math.radians(rng.uniform(45.0, 150.0))
            vz = rng.uniform(-3.0, 3.0)
            next_turn = ti + rng.uniform(0.8, 2.5)
        vel[i] = (speed * math.sin(heading), speed * math.cos(heading), vz)
    p = anchor + np.cumsum(vel, axis=0) * dt - vel[0] * dt
    return p, {"speed_mps": speed}


def _ref_climb(rng, t, anchor, camera, envelope, view_half_m):
    vz = rng.uniform(2.0, 8.0) * rng.choice([-1.0, 1.0])
    vh = rng.normal(0.0, 2.0, 2)
    v = np.array([vh[0], vh[1], vz])
    return anchor + t[:, None] * v, {"vertical_speed_mps": vz}


_REFERENCES = {
    "hover": _ref_hover, "straight": _ref_straight, "orbit": _ref_orbit,
    "waypoints": _ref_waypoints, "evasive": _ref_evasive, "climb": _ref_climb,
}


def _add_exit(rng, t, p_ref, camera):
    """Replace the tail of a reference by a dash out of the camera view (from a random time)."""
    i0 = int(rng.uniform(0.35, 0.75) * len(t))
    speed = rng.uniform(8.0, 22.0)
    start = p_ref[i0]
    # aim at a point far outside the image at the same altitude: direction away from the view centre
    centre = camera.back_project(np.array([camera.cx_px, camera.cy_px]), max(start[2], 1.0))
    d = start - centre
    d[2] = 0.0
    n = np.linalg.norm(d)
    d = d / n if n > 1e-6 else np.array([1.0, 0.0, 0.0])
    ang = rng.uniform(-0.6, 0.6)
    c, s = math.cos(ang), math.sin(ang)
    d = np.array([c * d[0] - s * d[1], s * d[0] + c * d[1], rng.uniform(-0.1, 0.1)])
    p = p_ref.copy()
    p[i0:] = start + (t[i0:] - t[i0])[:, None] * speed * d
    return p


# --------------------------------------------------------------------------------------------------
# tracking under limits


def _clip_norm(x: np.ndarray, limit: float) -> np.ndarray:
    n = float(np.linalg.norm(x))
    return x if n <= limit else x * (limit / n)


#: PD gains of the tracking law [1/s^2], [1/s] (critically damped around 0.8 rad/s: a documented choice
#: that keeps the quadrotor close to its reference without overshooting the limits often).
TRACK_KP = 1.2
TRACK_KD = 2.2


def track(p_ref: np.ndarray, dt_s: float, limits: FlightLimits, p0=None, v0=None):
    """Follow ``p_ref`` (N, 3) [m] sampled every ``dt_s`` [s] under ``limits``.

    The reference velocity is the finite difference of ``p_ref``. Per step: PD acceleration command,
    jerk = (command - a) / dt clipped to ``max_jerk``, a clipped to ``max_accel``, v = v + a dt clipped
    to ``max_speed``, p = p + v dt. Returns (p, v, a), each (N, 3).
    """
    n = len(p_ref)
    v_ref = np.gradient(p_ref, dt_s, axis=0)
    p = np.array(p_ref[0] if p0 is None else p0, dtype=float)
    v = np.array(_clip_norm(v_ref[0], limits.max_speed_mps) if v0 is None else v0, dtype=float)
    a = np.zeros(3)
    P, V, A = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    jmax_dt = limits.max_jerk_mps3 * dt_s
    for i in range(n):
        P[i], V[i], A[i] = p, v, a
        a_cmd = TRACK_KP * (p_ref[i] - p) + TRACK_KD * (_clip_norm(v_ref[i], limits.max_speed_mps) - v)
        a = _clip_norm(a + _clip_norm(a_cmd - a, jmax_dt), limits.max_accel_mps2)
        v = _clip_norm(v + a * dt_s, limits.max_speed_mps)
        p = p + v * dt_s
    return P, V, A


def attitude_from_acceleration(v: np.ndarray, a: np.ndarray, initial_yaw_rad: float = 0.0) -> np.ndarray:
    """Quaternions xyzw (N, 4) of the body frame (x forward, y left, z up) from v, a (N, 3).

    Body z = (a + g e_up) normalised (thrust direction); yaw = compass heading of the horizontal
    velocity when it exceeds 1 m/s, held otherwise.
    """
    n = len(v)
    thrust = a + np.array([0.0, 0.0, GRAVITY_MPS2])
    z_b = thrust / np.linalg.norm(thrust, axis=1, keepdims=True)
    yaw = np.empty(n)
    cur = initial_yaw_rad
    for i in range(n):
        if math.hypot(v[i, 0], v[i, 1]) > 1.0:
            cur = math.atan2(v[i, 0], v[i, 1])
        yaw[i] = cur
    heading = np.stack([np.sin(yaw), np.cos(yaw), np.zeros(n)], axis=1)
    x_b = heading - np.sum(heading * z_b, axis=1, keepdims=True) * z_b
    x_b /= np.linalg.norm(x_b, axis=1, keepdims=True)
    y_b = np.cross(z_b, x_b)
    mats = np.stack([x_b, y_b, z_b], axis=2)  # columns: body axes in ENU (body -> world)
    return Rotation.from_matrix(mats).as_quat()


def generate_flight(rng: np.random.Generator, family: str, n_frames: int, fps: float, camera: PinholeCamera,
                    envelope: Envelope = Envelope(), limits: FlightLimits = FlightLimits(),
                    exit_rate: float = 0.0) -> Flight:
    """Sample one flight of ``family`` with ``n_frames`` samples at ``fps`` [1/s]."""
    if family not in _REFERENCES:
        raise ValueError(f"family: expected one of {FAMILIES}, got {family!r}")
    if n_frames < 2 or not fps > 0:
        raise ValueError(f"generate_flight: need n_frames >= 2 and fps > 0, got {n_frames}, {fps}")
    if not 0.0 <= exit_rate <= 1.0:
        raise ValueError(f"exit_rate: expected a probability in [0, 1], got {exit_rate}")
    dt = 1.0 / fps
    t = np.arange(n_frames) * dt
    anchor = sample_anchor(rng, camera, envelope)
    # half the height of the view [m] at the anchor's depth: the scale of orbits
    view_half_m = camera.to_camera(anchor)[2] * camera.height_px / 2.0 / camera.fy_px
    p_ref, meta = _REFERENCES[family](rng, t, anchor, camera, envelope, view_half_m)
    exits = family != "straight" and rng.random() < exit_rate
    if exits:
        p_ref = _add_exit(rng, t, p_ref, camera)
    # keep the reference inside the altitude envelope (a real pilot's geofence)
    p_ref[:, 2] = np.clip(p_ref[:, 2], envelope.min_altitude_m, envelope.max_altitude_m)
    p, v, a = track(p_ref, dt, limits)
    q = attitude_from_acceleration(v, a, initial_yaw_rad=rng.uniform(0, 2 * np.pi))
    return Flight(family, t, p, v, a, q, exits_view=bool(exits), meta=meta)
