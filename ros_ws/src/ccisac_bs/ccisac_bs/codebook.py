"""Multi-resolution hierarchical codebook, paper eqs. (6)-(8), and the eq. (12) index map.

Domain (docs/physics.md, "Codebook and index conventions"). Each axis of the codebook
tiles the spatial-frequency interval ``psi in [0, pi)`` (``Delta Psi = pi``): the authors'
bins of width ``pi / 2^s`` and the paper's elevation coverage ``[0, pi/2]`` (psi_v = pi
sin(phi) in [0, pi], Sec. III-D) both give this interval; on the horizontal axis it is the
eastern half (psi_h >= 0) of the array's southern half-space, which contains the camera's
FoV window. At level s (eq. (7)) the bin width is ``Delta psi = pi / 2^s`` and beam
``m in [1, 2^s]`` owns the cell ``[(m - 1) Delta psi, m Delta psi)``, centred at
``(m - 1/2) Delta psi``.

Eq. (12), ``m = floor(psi / Delta psi + 0.5)``, is nearest-centre rounding. With the
centres at ``(m - 1/2) Delta psi`` it reads ``m = floor((psi + Delta psi / 2) / Delta psi
+ 0.5) = floor(psi / Delta psi) + 1``, the cell that contains psi. This is the map used
everywhere here (VSI -> centre beam, and the geometric hit criterion: a UAV is in beam
``m`` iff ``beam_index(psi_uav) == m``), so the two can never disagree. Taken literally
with centres at ``m Delta psi``, eq. (12) gives indices ``0 .. 2^s`` (2^s + 1 beams) and
cells shifted by half a bin at each level, which breaks the nesting of eq. (8)
(a parent's cell would not be the union of its four children's cells);
:func:`eq12_literal_index` keeps that reading for comparison only. Directions outside
the domain are clipped to the edge beam (:func:`beam_index` says which ones with
``in_domain``).

Hierarchy (eq. (8)). The four children of the level-(s-1) beam ``(k_h, k_v)`` are
``m = 2 (k - 1) + b``, ``b in {1, 2}``; their cells tile the parent's cell exactly.

Beams. The level-s beam is the conjugate steering vector of its cell centre on a
``2^(s+1) x 2^(s+1)`` array (the paper's tables pair s = 2 .. 6 with 8x8 .. 128x128). A
coarser level ``l`` activates a ``2^(l+1) x 2^(l+1)`` sub-array (Xiao et al. 2016), so
level-l beams are wide beams of exactly the right width: with ``N = 2^(l+1)`` elements the
first nulls are ``2 pi / N = Delta psi`` from the centre and the gain at the cell edge is
``|sin(pi/2) / (N sin(pi / (2N)))| ~ 2/pi`` (-3.9 dB) per axis, so the beams of every
level tile the domain with no hole deeper than -7.8 dB (cell corners).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ccisac_msgs_py import frames

from .array import UPA, ula_inner, ula_steering

#: Codebook domain per axis in spatial frequency [rad]: psi in [PSI_MIN, PSI_MIN + PSI_SPAN).
PSI_MIN_RAD = 0.0
PSI_SPAN_RAD = math.pi
#: Lowest level of the hierarchical search (4 beams) and the finest level the system uses.
LEVEL_ROOT, LEVEL_MAX = 1, 6
#: Cell-edge tolerance of the index map, in cells (floating-point ties go to the upper cell).
EDGE_TOLERANCE_CELLS = 1e-9


def _check_level(level) -> int:
    if isinstance(level, bool) or not isinstance(level, (int, np.integer)) or not LEVEL_ROOT <= level <= LEVEL_MAX:
        raise ValueError(f"level: expected an integer in [{LEVEL_ROOT}, {LEVEL_MAX}], got {level!r}")
    return int(level)


def beamwidth(level: int) -> float:
    """Eq. (7): ``Delta psi = Delta Psi / 2^s`` [rad], the same on both axes."""
    return PSI_SPAN_RAD / 2 ** _check_level(level)


def beams_per_axis(level: int) -> int:
    return 2 ** _check_level(level)


def array_side(level: int) -> int:
    """Elements per axis of the (sub-)array that forms level-``level`` beams: 2^(s+1)."""
    return 2 ** (_check_level(level) + 1)


def beam_index(psi_rad, level: int) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (12) on one axis: spatial frequency [rad] -> beam index in ``[1, 2^s]``.

    Returns ``(m, in_domain)``: ``m = floor((psi - PSI_MIN) / Delta psi) + 1`` clipped to
    ``[1, 2^s]`` (int array) and whether psi lay inside ``[0, pi]`` (psi = pi exactly, the
    zenith / end-fire, belongs to the last beam).
    """
    dpsi = beamwidth(level)
    psi = np.asarray(psi_rad, dtype=float)
    if not np.all(np.isfinite(psi)):
        raise ValueError(f"psi_rad: expected finite spatial frequencies, got {psi}")
    # A relative tolerance of 1e-9 cell resolves floating-point ties at the cell edges upward, so
    # that psi = (m - 1) * Delta psi computed in floating point lands in beam m.
    raw = np.floor((psi - PSI_MIN_RAD) / dpsi + EDGE_TOLERANCE_CELLS).astype(np.int64) + 1
    n = 2**level
    in_domain = (psi >= PSI_MIN_RAD) & (psi <= PSI_MIN_RAD + PSI_SPAN_RAD)
    return np.clip(raw, 1, n), in_domain


def eq12_literal_index(psi_rad, level: int) -> np.ndarray:
    """Eq. (12) read with centres at ``m Delta psi``: ``floor(psi / Delta psi + 0.5)`` (comparison only)."""
    return np.floor(np.asarray(psi_rad, dtype=float) / beamwidth(level) + 0.5).astype(np.int64)


def beam_center_psi(m, level: int) -> np.ndarray:
    """Inverse of eq. (12): centre ``(m - 1/2) Delta psi`` [rad] of beam index ``m`` in ``[1, 2^s]``."""
    m_arr = np.asarray(m)
    n = beams_per_axis(level)
    if np.any((m_arr < 1) | (m_arr > n)):
        raise ValueError(f"m: expected beam indices in [1, {n}] at level {level}, got {m}")
    return PSI_MIN_RAD + (m_arr - 0.5) * beamwidth(level)


@dataclass(frozen=True, order=True)
class Beam:
    """Codebook beam ``f_(s, m_h, m_v)``: level s and index pair ``(m_h, m_v) in [1, 2^s]^2`` (eq. (8))."""

    level: int
    m_h: int
    m_v: int

    def __post_init__(self) -> None:
        s = _check_level(self.level)
        n = 2**s
        for name in ("m_h", "m_v"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= n:
                raise ValueError(f"Beam.{name}: expected an integer in [1, {n}] at level {s}, got {v!r}")
        object.__setattr__(self, "level", s)
        object.__setattr__(self, "m_h", int(self.m_h))
        object.__setattr__(self, "m_v", int(self.m_v))

    @classmethod
    def from_psi(cls, psi_h_rad: float, psi_v_rad: float, level: int) -> Beam:
        """Eq. (12): the beam whose cell contains ``(psi_h, psi_v)`` (clipped to the domain)."""
        (m_h, _), (m_v, _) = beam_index(psi_h_rad, level), beam_index(psi_v_rad, level)
        return cls(level, int(m_h), int(m_v))

    @classmethod
    def from_angles(cls, theta_rad: float, phi_rad: float, level: int) -> Beam:
        """Eqs. (6) and (12): the beam of the direction ``(theta, phi)`` [rad]."""
        return cls.from_psi(*frames.spatial_frequencies(theta_rad, phi_rad), level)

    @property
    def width_psi(self) -> float:
        return beamwidth(self.level)

    @functools.cached_property
    def center_psi(self) -> tuple[float, float]:
        """Cell centre ``(psi_h, psi_v)`` [rad]."""
        return float(beam_center_psi(self.m_h, self.level)), float(beam_center_psi(self.m_v, self.level))

    def center_angles(self) -> tuple[float, float]:
        """Cell centre as ``(theta, phi)`` [rad] (southern branch); ValueError if it is not a real direction."""
        return tuple(float(x) for x in frames.angles_from_spatial_frequencies(*self.center_psi))

    def contains_psi(self, psi_h_rad, psi_v_rad, dilation_cells: float = 0.0):
        """True where ``(psi_h, psi_v)`` lies in the cell, grown by ``dilation_cells`` cell widths per side.

        With no dilation this is ``beam_index(psi) == (m_h, m_v)`` inside the domain (a direction
        outside ``[0, pi]^2`` is in no cell).
        """
        if dilation_cells == 0.0:  # exactly the eq. (12) map, so the geometric hit and the index agree
            (mh, in_h), (mv, in_v) = beam_index(psi_h_rad, self.level), beam_index(psi_v_rad, self.level)
            return (mh == self.m_h) & (mv == self.m_v) & in_h & in_v
        w = self.width_psi
        ch, cv = self.center_psi
        half = (0.5 + dilation_cells) * w
        dh = np.asarray(psi_h_rad, dtype=float) - ch
        dv = np.asarray(psi_v_rad, dtype=float) - cv
        return (np.abs(dh) <= half) & (np.abs(dv) <= half)

    def children(self) -> tuple[Beam, Beam, Beam, Beam]:
        """Eq. (8): the four level-(s+1) beams ``m = 2 (k - 1) + b``, order (b_h, b_v) = (1,1),(2,1),(1,2),(2,2)."""
        if self.level >= LEVEL_MAX:
            raise ValueError(f"Beam.children: level {self.level} is the finest level ({LEVEL_MAX})")
        s = self.level + 1
        return tuple(Beam(s, 2 * (self.m_h - 1) + b_h, 2 * (self.m_v - 1) + b_v) for b_v in (1, 2) for b_h in (1, 2))

    def parent(self) -> Beam:
        """The level-(s-1) beam ``k = ceil(m / 2)`` whose cell contains this one."""
        if self.level <= LEVEL_ROOT:
            raise ValueError(f"Beam.parent: level {self.level} is the root level ({LEVEL_ROOT})")
        return Beam(self.level - 1, (self.m_h + 1) // 2, (self.m_v + 1) // 2)

    def ancestor(self, level: int) -> Beam:
        """The beam of level ``level`` <= this level whose cell contains this one."""
        level = _check_level(level)
        if level > self.level:
            raise ValueError(f"Beam.ancestor: level {level} is finer than this beam's level {self.level}")
        shift = self.level - level
        return Beam(level, (self.m_h - 1 >> shift) + 1, (self.m_v - 1 >> shift) + 1)

    # ---- the transmit beam f ------------------------------------------------------------
    @property
    def array(self) -> UPA:
        """The (sub-)array that forms this beam: 2^(s+1) x 2^(s+1) elements."""
        n = array_side(self.level)
        return UPA(n, n)

    def weights(self) -> tuple[np.ndarray, np.ndarray]:
        """``f = f_h ⊗ f_v``: unit-norm conjugate-matched steering to the cell centre, shapes (N,), (N,)."""
        n = array_side(self.level)
        ch, cv = self.center_psi
        return ula_steering(ch, n), ula_steering(cv, n)

    def gain(self, psi_h_rad, psi_v_rad) -> np.ndarray:
        """Complex transmit gain ``a^H(psi) f`` of this beam toward ``(psi_h, psi_v)`` [rad]; ``|.| <= 1``.

        Separable: ``(v^H f_h)(u^H f_v)``, each a closed-form ULA kernel. Broadcasts.
        """
        n = array_side(self.level)
        ch, cv = self.center_psi
        return ula_inner(psi_h_rad, ch, n) * ula_inner(psi_v_rad, cv, n)


def all_beams(level: int) -> list[Beam]:
    """The K = 4^s beams of a level, ``m_v`` major."""
    n = beams_per_axis(level)
    return [Beam(level, m_h, m_v) for m_v in range(1, n + 1) for m_h in range(1, n + 1)]


#: Gain of a beam at the edge of its own cell, one axis: |D_N(pi/N)| -> 2/pi for large N (-3.92 dB).
def cell_edge_gain(level: int) -> float:
    n = array_side(level)
    return float(abs(ula_inner(0.0, math.pi / n, n)))
