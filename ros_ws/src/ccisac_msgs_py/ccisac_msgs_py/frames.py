"""Frames and angle conventions of the CC-ISAC graph: the one place they are defined.

World frame ``bs_enu``
    East-North-Up, origin at the ISAC base station (BS) on the ground (paper Sec. II,
    Fig. 1). Metres.

BS polar coordinates (paper eqs. (4)-(6), docs/reference.md section 4)
    * azimuth ``theta`` [rad]: compass bearing, clockwise from north,
      ``theta = atan2(E, N)`` wrapped to ``[0, 2*pi)`` (as the authors compute it);
    * elevation ``phi`` [rad]: angle above the horizon, ``phi = asin(U / d)``;
    * range ``d`` [m]: ``|p|``.

    With this convention ``E = d cos(phi) sin(theta)`` and ``U = d sin(phi)``, so the
    spatial frequencies of eq. (6)::

        psi_h = pi sin(theta) cos(phi) = pi E / d,     psi_v = pi sin(phi) = pi U / d

    are the direction cosines along East and Up times pi: the BS uniform planar array
    (UPA) lies in the East-Up plane, horizontal elements along East, vertical elements
    along Up, half-wavelength spacing. Such an array cannot tell a direction from its
    mirror image through its own plane (theta and 180 deg - theta give the same
    psi_h); the camera's window theta in [110, 150] deg lies in the southern half-space
    (N < 0), so the inversion :func:`angles_from_spatial_frequencies` takes the branch
    theta in [90, 270] deg, i.e. the array faces south.

Camera frame ``camera_optical``
    REP 103 optical convention: x right, y down, z along the optical axis; the camera
    sits at :data:`CAMERA_POSITION_ENU_M` (100 m from the BS; the bearing from the camera
    to the BS is 315 deg, docs/reference.md section 4) and looks skyward. Its intrinsics and
    orientation belong to the camera package (``ccisac_camera.world``).

Image coordinates
    Normalised box ``[x_c, y_c, w, h]`` of eq. (9): x to the right, y down, each in
    ``[0, 1]`` as fractions of the image width and height.

FoV window and model normalisation (paper Table "Simulation Parameters", eqs. (26)-(27))
    The part of the BS angle domain the camera sees: theta in [110, 150] deg and
    phi in [10, 80] deg (the paper's table swaps the min/max labels; the values are
    these). The learning models work on angles normalised to ``[0, 1]`` over this
    window: ``a = (theta - theta_min) / (theta_max - theta_min)``, likewise ``b``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

#: Frame id of the world frame (ENU at the BS), used in every header that carries
#: BS-frame quantities.
BS_FRAME = "bs_enu"
#: Frame id of the camera (REP 103 optical frame).
CAMERA_FRAME = "camera_optical"
#: Frame id of the UAV body (x forward, y left, z up: REP 103 body frame).
UAV_FRAME = "uav"

#: Camera position in ``bs_enu`` [m]: 100 m from the BS at bearing 135 deg seen from
#: the BS (the BS is at bearing 315 deg seen from the camera), on the ground
#: (docs/reference.md section 4, after the authors' virtual BS).
CAMERA_DISTANCE_M = 100.0
CAMERA_BEARING_FROM_BS_RAD = math.radians(135.0)
CAMERA_POSITION_ENU_M = (
    CAMERA_DISTANCE_M * math.sin(CAMERA_BEARING_FROM_BS_RAD),
    CAMERA_DISTANCE_M * math.cos(CAMERA_BEARING_FROM_BS_RAD),
    0.0,
)


@dataclass(frozen=True)
class AngleWindow:
    """A rectangle in (theta, phi) [rad]: the BS angles that the camera can see."""

    theta_min_rad: float
    theta_max_rad: float
    phi_min_rad: float
    phi_max_rad: float

    def __post_init__(self) -> None:
        vals = (self.theta_min_rad, self.theta_max_rad, self.phi_min_rad, self.phi_max_rad)
        if not all(math.isfinite(v) for v in vals):
            raise ValueError(f"AngleWindow: bounds must be finite, got {vals}")
        if not self.theta_min_rad < self.theta_max_rad:
            raise ValueError(
                f"AngleWindow: theta_min_rad ({self.theta_min_rad}) must be < theta_max_rad ({self.theta_max_rad})"
            )
        if not -math.pi / 2 <= self.phi_min_rad < self.phi_max_rad <= math.pi / 2:
            raise ValueError(
                "AngleWindow: need -pi/2 <= phi_min_rad < phi_max_rad <= pi/2, got "
                f"[{self.phi_min_rad}, {self.phi_max_rad}]"
            )

    @property
    def theta_span_rad(self) -> float:
        return self.theta_max_rad - self.theta_min_rad

    @property
    def phi_span_rad(self) -> float:
        return self.phi_max_rad - self.phi_min_rad

    def contains(self, theta_rad, phi_rad):
        """True where (theta, phi) lies inside the window (bounds included). Broadcasts."""
        theta = np.asarray(theta_rad)
        phi = np.asarray(phi_rad)
        return (
            (theta >= self.theta_min_rad)
            & (theta <= self.theta_max_rad)
            & (phi >= self.phi_min_rad)
            & (phi <= self.phi_max_rad)
        )


#: The camera's FoV window at the BS (paper Table "Simulation Parameters").
FOV_WINDOW = AngleWindow(
    theta_min_rad=math.radians(110.0),
    theta_max_rad=math.radians(150.0),
    phi_min_rad=math.radians(10.0),
    phi_max_rad=math.radians(80.0),
)


def wrap_bearing(theta_rad):
    """Wrap a bearing [rad] to ``[0, 2*pi)``. Broadcasts."""
    return np.mod(theta_rad, 2.0 * np.pi)


def enu_to_bs_polar(position_enu_m):
    """ENU position(s) at the BS [m], shape ``(..., 3)`` -> ``(theta, phi, d)``.

    theta [rad] in ``[0, 2*pi)`` (compass bearing), phi [rad] in ``[-pi/2, pi/2]``,
    d [m]. Each output has shape ``(...)``. The BS position itself (d = 0) has no
    direction: it raises ``ValueError``.
    """
    p = np.asarray(position_enu_m, dtype=float)
    if p.shape[-1:] != (3,):
        raise ValueError(f"position_enu_m: expected shape (..., 3), got {p.shape}")
    east, north, up = p[..., 0], p[..., 1], p[..., 2]
    d = np.sqrt(east**2 + north**2 + up**2)
    if np.any(d == 0.0):
        raise ValueError("position_enu_m: a point at the BS (d = 0) has no direction")
    theta = wrap_bearing(np.arctan2(east, north))
    phi = np.arcsin(np.clip(up / d, -1.0, 1.0))
    return theta, phi, d


def bs_polar_to_enu(theta_rad, phi_rad, range_m):
    """Inverse of :func:`enu_to_bs_polar`: ``(theta, phi, d)`` -> ENU [m], shape ``(..., 3)``."""
    theta = np.asarray(theta_rad, dtype=float)
    phi = np.asarray(phi_rad, dtype=float)
    d = np.asarray(range_m, dtype=float)
    cos_phi = np.cos(phi)
    return np.stack(
        np.broadcast_arrays(d * cos_phi * np.sin(theta), d * cos_phi * np.cos(theta), d * np.sin(phi)),
        axis=-1,
    )


def radial_velocity(position_enu_m, velocity_enu_mps):
    """Radial velocity v_parallel [m/s] seen from the BS: ``p . v / |p|`` (positive = receding).

    Shapes ``(..., 3)`` each; returns ``(...)``. This is the v_parallel of eq. (1)'s
    Doppler shift mu = 2 v_parallel f_c / c.
    """
    p = np.asarray(position_enu_m, dtype=float)
    v = np.asarray(velocity_enu_mps, dtype=float)
    d = np.linalg.norm(p, axis=-1)
    if np.any(d == 0.0):
        raise ValueError("position_enu_m: radial velocity undefined at the BS (d = 0)")
    return np.sum(p * v, axis=-1) / d


def spatial_frequencies(theta_rad, phi_rad):
    """Eq. (6): ``psi_h = pi sin(theta) cos(phi)``, ``psi_v = pi sin(phi)`` [rad]. Broadcasts."""
    theta = np.asarray(theta_rad, dtype=float)
    phi = np.asarray(phi_rad, dtype=float)
    return np.pi * np.sin(theta) * np.cos(phi), np.pi * np.sin(phi)


def angles_from_spatial_frequencies(psi_h, psi_v):
    """Invert eq. (6) on the array's southern half-space: theta in [90, 270] deg.

    ``psi_h, psi_v`` [rad] with ``(psi_h/pi)^2 + (psi_v/pi)^2 <= 1`` (a real
    direction); returns ``(theta, phi)`` [rad]. See the module docstring for the
    mirror ambiguity that makes the branch choice necessary.
    """
    u = np.asarray(psi_h, dtype=float) / np.pi
    w = np.asarray(psi_v, dtype=float) / np.pi
    if np.any(u**2 + w**2 > 1.0 + 1e-12):
        raise ValueError("psi_h, psi_v: (psi_h/pi)^2 + (psi_v/pi)^2 must be <= 1 (a real direction)")
    phi = np.arcsin(np.clip(w, -1.0, 1.0))
    cos_phi = np.cos(phi)
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(cos_phi > 0, np.clip(u / np.where(cos_phi > 0, cos_phi, 1.0), -1.0, 1.0), 0.0)
    theta = np.pi - np.arcsin(s)
    return wrap_bearing(theta), phi


def physical_direction(theta_rad: float, phi_rad: float) -> tuple[float, float]:
    """A predicted ``(theta, phi)`` [rad] as a real direction with the same spatial frequencies (eq. (6)).

    A predictor that extrapolates (the KF, a learned head near the zenith) can return an elevation past
    +-pi/2 or a bearing outside ``[0, 2 pi)``. The array sees only ``(psi_h, psi_v)``, so such a prediction
    names a beam all the same: the bearing is wrapped, and an elevation past +-pi/2 is mapped through eq. (6)
    and back (:func:`angles_from_spatial_frequencies`: the southern branch), which keeps the beam and gives
    angles the contract accepts. A direction already in the domain is returned unchanged (bit for bit).
    """
    theta, phi = float(theta_rad), float(phi_rad)
    if not 0.0 <= theta < 2.0 * math.pi:
        theta = float(wrap_bearing(theta))
    if abs(phi) > math.pi / 2:
        t, f = angles_from_spatial_frequencies(*spatial_frequencies(theta, phi))
        theta, phi = float(t), float(f)
    return theta, phi


def normalise_angles(theta_rad, phi_rad, window: AngleWindow = FOV_WINDOW):
    """BS angles [rad] -> model units ``(a, b)`` in ``[0, 1]`` over ``window`` (inverse of eqs. (26)-(27))."""
    a = (np.asarray(theta_rad, dtype=float) - window.theta_min_rad) / window.theta_span_rad
    b = (np.asarray(phi_rad, dtype=float) - window.phi_min_rad) / window.phi_span_rad
    return a, b


def denormalise_angles(a, b, window: AngleWindow = FOV_WINDOW):
    """Eqs. (26)-(27) / (29)-(30): model outputs ``(a, b)`` in ``[0, 1]`` -> ``(theta, phi)`` [rad]."""
    theta = np.asarray(a, dtype=float) * window.theta_span_rad + window.theta_min_rad
    phi = np.asarray(b, dtype=float) * window.phi_span_rad + window.phi_min_rad
    return theta, phi
