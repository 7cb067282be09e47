"""Domain objects exchanged on the CC-ISAC graph (pure Python, no rclpy).

Every object carries ``stamp_ns``: the capture time of the camera frame it belongs to,
in nanoseconds of the graph clock. Objects validate themselves on construction and
raise :class:`ContractError` (a ``ValueError``) naming the field and what was expected,
so bad values never travel further than the converter that met them.

Units are in the field names: ``_rad``, ``_m``, ``_mps`` (m/s), ``_db``, ``_ms``;
normalised image coordinates are fractions of the image width/height in ``[0, 1]``.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from . import frames


class ContractError(ValueError):
    """A value that violates the topic contract (wrong range, NaN/inf, wrong content)."""


def _finite(owner: str, name: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ContractError(f"{owner}.{name}: expected a real number, got {value!r}") from None
    if not math.isfinite(v):
        raise ContractError(f"{owner}.{name}: expected a finite number, got {v}")
    return v


def _in_range(owner: str, name: str, value, lo: float, hi: float, *, lo_open: bool = False) -> float:
    v = _finite(owner, name, value)
    if v < lo or v > hi or (lo_open and v == lo):
        bracket = "(" if lo_open else "["
        raise ContractError(f"{owner}.{name}: expected a value in {bracket}{lo}, {hi}], got {v}")
    return v


def _int_in_range(owner: str, name: str, value, lo: int, hi: int) -> int:
    v = _finite(owner, name, value)
    if v != int(v) or not lo <= v <= hi:
        raise ContractError(f"{owner}.{name}: expected an integer in [{lo}, {hi}], got {value!r}")
    return int(v)


def _stamp(owner: str, stamp_ns) -> int:
    if isinstance(stamp_ns, bool) or not isinstance(stamp_ns, (int, np.integer)):
        raise ContractError(f"{owner}.stamp_ns: expected an integer number of nanoseconds, got {stamp_ns!r}")
    if stamp_ns < 0:
        raise ContractError(f"{owner}.stamp_ns: expected >= 0, got {stamp_ns}")
    return int(stamp_ns)


def _vector(owner: str, name: str, value, n: int) -> tuple[float, ...]:
    arr = np.asarray(value, dtype=float).reshape(-1) if np.size(value) == n else None
    if arr is None:
        raise ContractError(f"{owner}.{name}: expected {n} numbers, got {value!r}")
    if not np.all(np.isfinite(arr)):
        raise ContractError(f"{owner}.{name}: expected finite numbers, got {arr.tolist()}")
    return tuple(float(x) for x in arr)


# Largest range [m] and speed [m/s] the graph accepts: well beyond the paper's
# envelope (altitude <= 400 m, speed <= 27 m/s) so that only nonsense is rejected.
MAX_RANGE_M = 10_000.0
MAX_SPEED_MPS = 200.0
# SNR values [dB] outside this interval are not physical for this system.
SNR_DB_LIMITS = (-100.0, 200.0)


class Phase(enum.IntEnum):
    """CC-ISAC state of the BS for one sensing slot (paper Sec. III)."""

    IDLE = 0  # no target known
    SEARCH = 1  # Task B: vision-guided diffusive scan, hierarchical fallback
    TRACK = 2  # Task C: scan around the predicted beam
    LOST = 3  # track lost, re-search next slot


class Method(enum.IntEnum):
    """Angle predictor used for tracking (paper Sec. VI-B)."""

    MMFE = 0
    ECHO_ONLY = 1
    KF = 2
    MMFE_NOFUSE = 3
    VISION_ONLY = 4

    @property
    def cli_name(self) -> str:
        return self.name.lower().replace("_", "-")

    @classmethod
    def from_cli_name(cls, name: str) -> Method:
        for m in cls:
            if m.cli_name == name:
                return m
        raise ContractError(f"method: expected one of {[m.cli_name for m in cls]}, got {name!r}")


class ScanStage(enum.IntEnum):
    """Which part of a slot's scan found the UAV (eq. (13) candidate sets)."""

    NONE = 0  # not found this slot
    I1 = 1
    I2 = 2
    I3 = 3
    I4 = 4
    HIERARCHICAL = 5  # adaptive hierarchical fallback


@dataclass(frozen=True)
class UAVTruth:
    """Ground truth of the UAV at one camera frame (the physical world; scene_node).

    ``position_enu_m``, ``velocity_enu_mps``: in ``bs_enu``; ``attitude_xyzw``: unit
    quaternion of the body frame (x forward, y left, z up) in ``bs_enu``. The camera
    side: ``in_view`` and the normalised pixel box ``box_xywh`` of the visible UAV,
    ``visible_fraction`` in [0, 1] (1 = unoccluded and fully inside the image).
    ``flight_id`` and ``frame_index`` identify the sample (datasets split by flight).
    BS-frame polar quantities are derived, never stored twice.
    """

    stamp_ns: int
    position_enu_m: tuple[float, float, float]
    velocity_enu_mps: tuple[float, float, float]
    attitude_xyzw: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)
    in_view: bool = False
    box_xywh: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    visible_fraction: float = 0.0
    flight_id: int = 0
    frame_index: int = 0

    def __post_init__(self) -> None:
        o = "UAVTruth"
        object.__setattr__(self, "stamp_ns", _stamp(o, self.stamp_ns))
        p = _vector(o, "position_enu_m", self.position_enu_m, 3)
        if not 0.0 < math.dist(p, (0.0, 0.0, 0.0)) <= MAX_RANGE_M:
            raise ContractError(f"{o}.position_enu_m: expected 0 < |p| <= {MAX_RANGE_M} m, got {p}")
        object.__setattr__(self, "position_enu_m", p)
        v = _vector(o, "velocity_enu_mps", self.velocity_enu_mps, 3)
        if math.dist(v, (0.0, 0.0, 0.0)) > MAX_SPEED_MPS:
            raise ContractError(f"{o}.velocity_enu_mps: expected |v| <= {MAX_SPEED_MPS} m/s, got {v}")
        object.__setattr__(self, "velocity_enu_mps", v)
        q = _vector(o, "attitude_xyzw", self.attitude_xyzw, 4)
        n = math.sqrt(sum(c * c for c in q))
        if abs(n - 1.0) > 1e-3:
            raise ContractError(f"{o}.attitude_xyzw: expected a unit quaternion, got norm {n}")
        object.__setattr__(self, "attitude_xyzw", tuple(c / n for c in q))
        object.__setattr__(self, "in_view", bool(self.in_view))
        box = _check_box(o, self.box_xywh, allow_empty=not self.in_view)
        object.__setattr__(self, "box_xywh", box)
        object.__setattr__(self, "visible_fraction", _in_range(o, "visible_fraction", self.visible_fraction, 0.0, 1.0))
        object.__setattr__(self, "flight_id", _int_in_range(o, "flight_id", self.flight_id, 0, 2**31 - 1))
        object.__setattr__(self, "frame_index", _int_in_range(o, "frame_index", self.frame_index, 0, 2**31 - 1))

    @property
    def theta_rad(self) -> float:
        return float(frames.enu_to_bs_polar(self.position_enu_m)[0])

    @property
    def phi_rad(self) -> float:
        return float(frames.enu_to_bs_polar(self.position_enu_m)[1])

    @property
    def range_m(self) -> float:
        return float(frames.enu_to_bs_polar(self.position_enu_m)[2])

    @property
    def radial_velocity_mps(self) -> float:
        return float(frames.radial_velocity(self.position_enu_m, self.velocity_enu_mps))


def _check_box(owner: str, box, *, allow_empty: bool) -> tuple[float, float, float, float]:
    xc, yc, w, h = _vector(owner, "box_xywh", box, 4)
    if allow_empty and (xc, yc, w, h) == (0.0, 0.0, 0.0, 0.0):
        return (0.0, 0.0, 0.0, 0.0)
    for name, val in (("x_c", xc), ("y_c", yc)):
        _in_range(owner, name, val, 0.0, 1.0)
    for name, val in (("w", w), ("h", h)):
        _in_range(owner, name, val, 0.0, 1.0, lo_open=True)
    return (xc, yc, w, h)


@dataclass(frozen=True)
class Detection:
    """Detector output for one frame, eq. (9): normalised ``[x_c, y_c, w, h]`` and a score.

    ``detected = False`` is the explicit "no detection"; its box and score are zero.
    """

    stamp_ns: int
    detected: bool
    x_c: float = 0.0
    y_c: float = 0.0
    w: float = 0.0
    h: float = 0.0
    score: float = 0.0

    def __post_init__(self) -> None:
        o = "Detection"
        object.__setattr__(self, "stamp_ns", _stamp(o, self.stamp_ns))
        object.__setattr__(self, "detected", bool(self.detected))
        box = _check_box(o, (self.x_c, self.y_c, self.w, self.h), allow_empty=not self.detected)
        for name, val in zip(("x_c", "y_c", "w", "h"), box):
            object.__setattr__(self, name, val)
        object.__setattr__(self, "score", _in_range(o, "score", self.score, 0.0, 1.0))
        if not self.detected and self.score != 0.0:
            raise ContractError(f"{o}.score: a 'no detection' carries score 0, got {self.score}")

    @classmethod
    def none(cls, stamp_ns: int) -> Detection:
        """The explicit "no detection" for a frame."""
        return cls(stamp_ns=stamp_ns, detected=False)

    @property
    def box_xywh(self) -> tuple[float, float, float, float]:
        return (self.x_c, self.y_c, self.w, self.h)


#: Side [px] of the square crop fed to V2EDA (docs/reference.md section 2).
CROP_SIZE_PX = 64


@dataclass(frozen=True, eq=False)
class Crop:
    """The UAV crop i_c of eq. (10), resized to ``CROP_SIZE_PX`` square, RGB uint8 ``(H, W, 3)``."""

    stamp_ns: int
    image: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        o = "Crop"
        object.__setattr__(self, "stamp_ns", _stamp(o, self.stamp_ns))
        img = np.asarray(self.image)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ContractError(f"{o}.image: expected uint8 array of shape (H, W, 3), got {img.dtype} {img.shape}")
        if img.shape[:2] != (CROP_SIZE_PX, CROP_SIZE_PX):
            raise ContractError(
                f"{o}.image: expected {CROP_SIZE_PX}x{CROP_SIZE_PX} pixels, got {img.shape[1]}x{img.shape[0]}"
            )
        object.__setattr__(self, "image", img)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Crop) and self.stamp_ns == other.stamp_ns and np.array_equal(self.image, other.image)


def _angles(owner: str, theta, phi, valid: bool) -> tuple[float, float]:
    theta = _finite(owner, "theta_rad", theta)
    phi = _finite(owner, "phi_rad", phi)
    if valid:
        _in_range(owner, "theta_rad", theta, 0.0, 2.0 * math.pi)
        _in_range(owner, "phi_rad", phi, -math.pi / 2, math.pi / 2)
    return theta, phi


@dataclass(frozen=True)
class VSI:
    """Visual sensing information S^(v) = (theta, phi) [rad] from V2EDA (Sec. III-B).

    ``valid = False`` when vision has nothing for this frame (no detection); ``score``
    is the detection score the VSI came from, so the BS can judge its reliability.
    """

    stamp_ns: int
    valid: bool
    theta_rad: float = 0.0
    phi_rad: float = 0.0
    score: float = 0.0

    def __post_init__(self) -> None:
        o = "VSI"
        object.__setattr__(self, "stamp_ns", _stamp(o, self.stamp_ns))
        object.__setattr__(self, "valid", bool(self.valid))
        th, ph = _angles(o, self.theta_rad, self.phi_rad, self.valid)
        object.__setattr__(self, "theta_rad", th)
        object.__setattr__(self, "phi_rad", ph)
        object.__setattr__(self, "score", _in_range(o, "score", self.score, 0.0, 1.0))


@dataclass(frozen=True)
class ESI:
    """Echo sensing information S^(e) = [theta, phi, v, d, SNR, valid] (Sec. III-B).

    theta, phi [rad] from 2-D MUSIC; ``radial_velocity_mps`` from the Doppler FFT
    (positive = receding); ``range_m`` from the range FFT; ``snr_db`` the detection
    SNR of the CFAR peak. ``valid = False``: no echo detected this slot.
    """

    stamp_ns: int
    valid: bool
    theta_rad: float = 0.0
    phi_rad: float = 0.0
    radial_velocity_mps: float = 0.0
    range_m: float = 0.0
    snr_db: float = 0.0

    def __post_init__(self) -> None:
        o = "ESI"
        object.__setattr__(self, "stamp_ns", _stamp(o, self.stamp_ns))
        object.__setattr__(self, "valid", bool(self.valid))
        th, ph = _angles(o, self.theta_rad, self.phi_rad, self.valid)
        object.__setattr__(self, "theta_rad", th)
        object.__setattr__(self, "phi_rad", ph)
        object.__setattr__(
            self,
            "radial_velocity_mps",
            _in_range(o, "radial_velocity_mps", self.radial_velocity_mps, -MAX_SPEED_MPS, MAX_SPEED_MPS),
        )
        object.__setattr__(self, "range_m", _in_range(o, "range_m", self.range_m, 0.0, MAX_RANGE_M))
        object.__setattr__(self, "snr_db", _in_range(o, "snr_db", self.snr_db, *SNR_DB_LIMITS))


@dataclass(frozen=True)
class MSI:
    """Multimodal sensing information S^(f) = (theta~, phi~) [rad] (Sec. III-C).

    ``method``: the predictor that produced it; ``fallback``: True when the BS fell
    back to Echo-only because vision was missing or unreliable (Sec. V-B).
    """

    stamp_ns: int
    valid: bool
    method: Method = Method.MMFE
    theta_rad: float = 0.0
    phi_rad: float = 0.0
    fallback: bool = False

    def __post_init__(self) -> None:
        o = "MSI"
        object.__setattr__(self, "stamp_ns", _stamp(o, self.stamp_ns))
        object.__setattr__(self, "valid", bool(self.valid))
        try:
            object.__setattr__(self, "method", Method(int(_finite(o, "method", self.method))))
        except ValueError:
            raise ContractError(
                f"{o}.method: expected one of {[int(m) for m in Method]}, got {self.method!r}"
            ) from None
        th, ph = _angles(o, self.theta_rad, self.phi_rad, self.valid)
        object.__setattr__(self, "theta_rad", th)
        object.__setattr__(self, "phi_rad", ph)
        object.__setattr__(self, "fallback", bool(self.fallback))


#: Codebook levels the system supports (paper Table "Simulation Parameters").
LEVEL_MIN, LEVEL_MAX = 2, 6


@dataclass(frozen=True)
class BeamDecision:
    """The BS's beam for one sensing slot.

    ``level`` s, the beam ``(m_h, m_v)`` in ``[1, 2^s]^2`` (eq. (8)), the number of
    beams illuminated this slot, the phase, whether the UAV was detected (``hit``)
    and in which stage of the scan (``stage``).
    """

    stamp_ns: int
    level: int
    m_h: int
    m_v: int
    beams_scanned: int
    phase: Phase
    hit: bool
    stage: ScanStage = ScanStage.NONE

    def __post_init__(self) -> None:
        o = "BeamDecision"
        object.__setattr__(self, "stamp_ns", _stamp(o, self.stamp_ns))
        s = _int_in_range(o, "level", self.level, LEVEL_MIN, LEVEL_MAX)
        object.__setattr__(self, "level", s)
        object.__setattr__(self, "m_h", _int_in_range(o, "m_h", self.m_h, 1, 2**s))
        object.__setattr__(self, "m_v", _int_in_range(o, "m_v", self.m_v, 1, 2**s))
        object.__setattr__(
            self, "beams_scanned", _int_in_range(o, "beams_scanned", self.beams_scanned, 0, 4**LEVEL_MAX)
        )
        try:
            object.__setattr__(self, "phase", Phase(_int_in_range(o, "phase", self.phase, 0, 255)))
        except ValueError:
            raise ContractError(f"{o}.phase: expected one of {[int(p) for p in Phase]}, got {self.phase!r}") from None
        object.__setattr__(self, "hit", bool(self.hit))
        try:
            object.__setattr__(self, "stage", ScanStage(_int_in_range(o, "stage", self.stage, 0, 255)))
        except ValueError:
            raise ContractError(
                f"{o}.stage: expected one of {[int(p) for p in ScanStage]}, got {self.stage!r}"
            ) from None


@dataclass(frozen=True)
class SlotResources:
    """Time split of one 5 ms half-frame for a slot's beam count (Sec. III-E, eq. (22)).

    ``*_paper_ms``: the paper's numerology (15 kHz, 70 symbols per half-frame, 4 per
    SSB beam); ``*_fr2_ms``: 3GPP FR2 SSB case D at 120 kHz with the real SSB symbol
    positions. ``half_frames_fr2`` > 1 when the beams exceed one half-frame's SSBs.
    """

    stamp_ns: int
    beams: int
    t_sens_paper_ms: float
    t_comm_paper_ms: float
    t_sens_fr2_ms: float
    t_comm_fr2_ms: float
    half_frames_fr2: int = 1

    def __post_init__(self) -> None:
        o = "SlotResources"
        object.__setattr__(self, "stamp_ns", _stamp(o, self.stamp_ns))
        object.__setattr__(self, "beams", _int_in_range(o, "beams", self.beams, 0, 4**LEVEL_MAX))
        for name in ("t_sens_paper_ms", "t_comm_paper_ms", "t_sens_fr2_ms", "t_comm_fr2_ms"):
            object.__setattr__(self, name, _in_range(o, name, getattr(self, name), 0.0, 1e6))
        object.__setattr__(
            self, "half_frames_fr2", _int_in_range(o, "half_frames_fr2", self.half_frames_fr2, 0, 4**LEVEL_MAX)
        )
