"""Camera geometry of the synthetic airspace: a pinhole camera 100 m from the BS, looking at the sky.

What this module implements
    * :class:`PinholeCamera`: intrinsics ``K = [[f_x, 0, c_x], [0, f_y, c_y], [0, 0, 1]]`` and the pose
      (position in ``bs_enu``, rotation ``R`` from ``bs_enu`` to the REP 103 optical frame: x right,
      y down, z along the optical axis); :meth:`~PinholeCamera.project` (``u = f_x x/z + c_x``,
      ``v = f_y y/z + c_y``) and :meth:`~PinholeCamera.back_project` (the ray of a pixel, cut by a
      horizontal plane at a given altitude).
    * :func:`design_camera`: the derivation of the default camera from the BS window of
      ``ccisac_msgs_py.frames.FOV_WINDOW`` (paper Table "Simulation Parameters").

Why the window can only be met at one reference altitude
    The camera is 100 m from the BS (``frames.CAMERA_POSITION_ENU_M``), so one pixel (one ray from the
    camera) crosses many BS directions: the BS angles of a UAV depend on its pixel *and* its range
    (parallax). That is the reason V2EDA exists (it also reads the box size, a range cue). A camera can
    therefore match the window theta in [110, 150] deg, phi in [10, 80] deg only on one surface; we use
    the horizontal plane at the reference altitude ``h_ref`` (:data:`REFERENCE_ALTITUDE_M`) and let the
    altitude spread of the flights cover the window's phi extent (a pinhole camera fitted to the whole
    phi span at one altitude would need a vertical FoV above 110 deg; see docs/camera.md).

Derivation (:func:`design_camera`)
    1. Optical axis: through the point whose BS angles are the window centre
       ``(theta_c, phi_c) = (130, 45) deg`` at altitude ``h_ref``.
    2. Orientation about the axis (roll): image x grows with theta (left edge ~110 deg, right edge
       ~150 deg) and image y grows downwards with *falling* phi... no: image *top* is the high-phi side
       (towards the BS, near its zenith), so ``a = x_c`` and ``b ~ 1 - y_c`` to first order.
       The roll is fitted so that the two mid-points of the left and right image edges have the same
       phi at ``h_ref``.
    3. Focal length (square pixels, ``f_x = f_y``): fitted so that those two mid-points land on
       ``theta_min`` and ``theta_max`` at ``h_ref``.
    Steps 2 and 3 are a 3-residual, 2-unknown least-squares problem solved once (``scipy.optimize``).
    The test ``tests/camera/test_world.py`` projects the FoV corners and checks the result.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from ccisac_msgs_py import frames

#: Image size [px] of the camera (DeepSense 6G scenario 23: 960x540 RGB; docs/reference.md sections 1, 4).
IMAGE_WIDTH_PX = 960
IMAGE_HEIGHT_PX = 540

#: Reference altitude [m] at which the image's horizontal mid-line spans the BS window in theta
#: (documented design choice: the middle of the default altitude envelope of ``trajectories``).
REFERENCE_ALTITUDE_M = 60.0


def rotation_from_axis(forward_enu, roll_rad: float) -> np.ndarray:
    """Rotation ``R`` (3x3) from ``bs_enu`` to the optical frame for an optical axis and a roll.

    ``forward_enu``: optical axis (3,), any length, not vertical. Roll 0: image x is horizontal and
    points to the right of the axis seen from behind the camera, image y points down (towards the
    horizon below the axis). A positive roll turns the image x axis towards image y about the axis.
    Rows of ``R`` are the optical x, y, z axes expressed in ENU.
    """
    f = np.asarray(forward_enu, dtype=float)
    f = f / np.linalg.norm(f)
    right = np.cross(f, (0.0, 0.0, 1.0))
    n = np.linalg.norm(right)
    if n < 1e-9:
        raise ValueError(f"forward_enu: the optical axis must not be vertical, got {forward_enu}")
    right /= n
    down = np.cross(f, right)
    c, s = math.cos(roll_rad), math.sin(roll_rad)
    x_axis = c * right + s * down
    y_axis = -s * right + c * down
    return np.stack([x_axis, y_axis, f])


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """Pinhole camera: intrinsics [px] and pose in ``bs_enu``.

    ``rotation_cam_from_enu``: 3x3, ``x_cam = R (p_enu - position_enu_m)``.
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    position_enu_m: np.ndarray
    rotation_cam_from_enu: np.ndarray

    def __post_init__(self) -> None:
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"PinholeCamera: image size must be positive, got {self.width_px}x{self.height_px}")
        if not (self.fx_px > 0 and self.fy_px > 0):
            raise ValueError(f"PinholeCamera: focal lengths must be > 0 px, got {self.fx_px}, {self.fy_px}")
        r = np.asarray(self.rotation_cam_from_enu, dtype=float)
        if r.shape != (3, 3) or not np.allclose(r @ r.T, np.eye(3), atol=1e-9):
            raise ValueError("PinholeCamera.rotation_cam_from_enu: expected a 3x3 rotation matrix")
        object.__setattr__(self, "rotation_cam_from_enu", r)
        object.__setattr__(self, "position_enu_m", np.asarray(self.position_enu_m, dtype=float).reshape(3))

    @property
    def intrinsics(self) -> np.ndarray:
        """K (3x3) [px]."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def hfov_rad(self) -> float:
        return 2.0 * math.atan(self.width_px / 2.0 / self.fx_px)

    @property
    def vfov_rad(self) -> float:
        return 2.0 * math.atan(self.height_px / 2.0 / self.fy_px)

    def to_camera(self, points_enu_m) -> np.ndarray:
        """ENU points [m] ``(..., 3)`` -> optical-frame points [m] ``(..., 3)``."""
        p = np.asarray(points_enu_m, dtype=float)
        return (p - self.position_enu_m) @ self.rotation_cam_from_enu.T

    def project(self, points_enu_m) -> tuple[np.ndarray, np.ndarray]:
        """ENU points [m] ``(..., 3)`` -> (pixels ``(..., 2)`` [px, x right / y down], depth ``(...)`` [m]).

        Pixel coordinates are continuous, with pixel ``(i, j)`` covering ``[i, i+1) x [j, j+1)``.
        Points behind the camera (depth <= 0) get NaN pixels.
        """
        pc = self.to_camera(points_enu_m)
        z = pc[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            zs = np.where(z > 1e-9, z, np.nan)
            u = self.fx_px * pc[..., 0] / zs + self.cx_px
            v = self.fy_px * pc[..., 1] / zs + self.cy_px
        return np.stack([u, v], axis=-1), z

    def ray_enu(self, pixels_uv) -> np.ndarray:
        """Pixels ``(..., 2)`` [px] -> unit ray directions in ENU ``(..., 3)``."""
        uv = np.asarray(pixels_uv, dtype=float)
        d = np.stack(
            [(uv[..., 0] - self.cx_px) / self.fx_px, (uv[..., 1] - self.cy_px) / self.fy_px, np.ones(uv.shape[:-1])],
            axis=-1,
        )
        d = d @ self.rotation_cam_from_enu  # R^T d for row vectors
        return d / np.linalg.norm(d, axis=-1, keepdims=True)

    def back_project(self, pixels_uv, altitude_m) -> np.ndarray:
        """Pixels ``(..., 2)`` [px] and altitude(s) [m] -> ENU points [m] ``(..., 3)`` on that horizontal plane.

        Rays that do not climb (pointing at or below the horizon) give NaN.
        """
        ray = self.ray_enu(pixels_uv)
        h = np.asarray(altitude_m, dtype=float) - self.position_enu_m[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = np.where(ray[..., 2] > 1e-9, h / ray[..., 2], np.nan)
        return self.position_enu_m + t[..., None] * ray

    def in_image(self, pixels_uv) -> np.ndarray:
        """True where a pixel coordinate lies inside the image. Shape ``(...)``."""
        uv = np.asarray(pixels_uv, dtype=float)
        return (uv[..., 0] >= 0) & (uv[..., 0] < self.width_px) & (uv[..., 1] >= 0) & (uv[..., 1] < self.height_px)

    def image_corners(self) -> np.ndarray:
        """The four image corners [px], (4, 2): top-left, top-right, bottom-left, bottom-right."""
        w, h = float(self.width_px), float(self.height_px)
        return np.array([[0.0, 0.0], [w, 0.0], [0.0, h], [w, h]])


def _window_centre_point(window: frames.AngleWindow, altitude_m: float) -> np.ndarray:
    theta_c = 0.5 * (window.theta_min_rad + window.theta_max_rad)
    phi_c = 0.5 * (window.phi_min_rad + window.phi_max_rad)
    return frames.bs_polar_to_enu(theta_c, phi_c, altitude_m / math.sin(phi_c))


@functools.lru_cache(maxsize=8)
def design_camera(
    width_px: int = IMAGE_WIDTH_PX,
    height_px: int = IMAGE_HEIGHT_PX,
    reference_altitude_m: float = REFERENCE_ALTITUDE_M,
    window: frames.AngleWindow = frames.FOV_WINDOW,
) -> PinholeCamera:
    """The default camera, derived from the BS window (see the module docstring for the three steps)."""
    if not 0.0 < reference_altitude_m <= 1000.0:
        raise ValueError(f"reference_altitude_m: expected (0, 1000] m, got {reference_altitude_m}")
    position = np.asarray(frames.CAMERA_POSITION_ENU_M, dtype=float)
    axis = _window_centre_point(window, reference_altitude_m) - position
    cx, cy = width_px / 2.0, height_px / 2.0
    mid_edges = np.array([[0.0, cy], [float(width_px), cy]])

    def make(params) -> PinholeCamera:
        roll, log_f = params
        f = math.exp(log_f)
        return PinholeCamera(width_px, height_px, f, f, cx, cy, position, rotation_from_axis(axis, roll))

    def residuals(params) -> np.ndarray:
        cam = make(params)
        pts = cam.back_project(mid_edges, reference_altitude_m)
        theta, phi, _ = frames.enu_to_bs_polar(pts)
        return np.array([theta[0] - window.theta_min_rad, theta[1] - window.theta_max_rad, phi[0] - phi[1]])

    # Start: image top towards the BS (roll pi turns the image so x grows with theta), f from the FoV.
    start = np.array([math.pi, math.log(width_px)])
    sol = least_squares(residuals, start, xtol=1e-12, ftol=1e-12)
    return make(sol.x)


def default_camera() -> PinholeCamera:
    """The camera of the default scenario (960x540, :data:`REFERENCE_ALTITUDE_M`, the paper's window)."""
    return design_camera()


def pixel_size_px(camera: PinholeCamera, size_m, distance_m):
    """Approximate image size [px] of an object of ``size_m`` [m] at ``distance_m`` [m] (``f size / d``)."""
    return camera.fx_px * np.asarray(size_m, dtype=float) / np.asarray(distance_m, dtype=float)
