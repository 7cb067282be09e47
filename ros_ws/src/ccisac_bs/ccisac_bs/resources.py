"""Sensing/communication time split (paper Sec. III-E, eq. (22)) and coherence time (Sec. III-D).

Two numerologies for one 5 ms half-frame carrying ``beams`` sensing (SSB) beams:

* ``paper``: the paper's / authors' plots, 15 kHz, 70 OFDM symbols per half-frame, 4
  symbols per SSB beam, each symbol counted as 1/15 ms (the authors' formula
  ``T_comm = (70 - 4 beams) / 15`` ms, docs/reference.md section 2; it ignores the cyclic
  prefix, so the half-frame sums to 4.67 ms, not 5). More than 17 beams do not fit; the
  communication time is then 0 and the sensing time is reported in full.
* ``fr2``: 3GPP FR2 SSB case D (120 kHz, mu = 3): 560 symbols per half-frame with the
  real symbol durations (normal CP, the first symbol of every 0.5 ms carries 16 kappa Tc
  more; TS 38.211 sec. 5.3.1), SSB first symbols ``{4, 8, 16, 20} + 28 n``,
  ``n in {0..3, 5..8, 10..13, 15..18}`` (TS 38.213 sec. 4.1), at most L_max = 64 SSBs per
  half-frame. ``beams > 64`` need ``ceil(beams / 64)`` half-frames; T_sens is then the
  total sensing time and T_comm the rest of those half-frames.

Coherence time: ``Delta T_s = tan(1 / 2^(s+1)) d / v_perp`` (the misalignment bound
``Delta alpha <= 1 / 2^(s+1)`` of the paper's elevation analysis).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ccisac_msgs_py import types

HALF_FRAME_MS = 5.0
SYMBOLS_PER_SSB = 4
# ---- paper numerology (15 kHz) ------------------------------------------------------------------
PAPER_SYMBOLS_PER_HALF_FRAME = 70
PAPER_SYMBOL_MS = 1.0 / 15.0
# ---- 3GPP FR2, SSB case D (120 kHz) ---------------------------------------------------------------
FR2_MU = 3
FR2_SCS_HZ = 15e3 * 2**FR2_MU
FR2_SYMBOLS_PER_SLOT = 14
FR2_SLOTS_PER_HALF_FRAME = 5 * 2**FR2_MU
FR2_SYMBOLS_PER_HALF_FRAME = FR2_SYMBOLS_PER_SLOT * FR2_SLOTS_PER_HALF_FRAME  # 560
FR2_L_MAX = 64
#: NR basic time unit Tc = 1 / (480 kHz * 4096) [s] and kappa = 64 (TS 38.211 sec. 4.1).
NR_TC_S = 1.0 / (480e3 * 4096)
NR_KAPPA = 64
CASE_D_BASE_SYMBOLS = (4, 8, 16, 20)
CASE_D_N = tuple(list(range(0, 4)) + list(range(5, 9)) + list(range(10, 14)) + list(range(15, 19)))
#: First OFDM symbol of each of the 64 case-D SSBs within the half-frame.
CASE_D_FIRST_SYMBOLS = tuple(sorted(b + 28 * n for n in CASE_D_N for b in CASE_D_BASE_SYMBOLS))


def fr2_symbol_durations_s() -> np.ndarray:
    """Durations [s] of the 560 symbols of an FR2 (mu = 3) half-frame, CP included."""
    base = (2048 + 144) * NR_KAPPA * 2.0**-FR2_MU * NR_TC_S
    dur = np.full(FR2_SYMBOLS_PER_HALF_FRAME, base)
    per_half_ms = 7 * 2**FR2_MU  # symbols per 0.5 ms
    dur[::per_half_ms] += 16 * NR_KAPPA * NR_TC_S
    return dur


def _check_beams(beams) -> int:
    if isinstance(beams, bool) or not isinstance(beams, (int, np.integer)) or beams < 0:
        raise ValueError(f"beams: expected a non-negative integer beam count, got {beams!r}")
    return int(beams)


def paper_times_ms(beams: int) -> tuple[float, float]:
    """``(T_sens, T_comm)`` [ms] in the paper's 15 kHz numerology (the authors' formula)."""
    b = _check_beams(beams)
    t_sens = SYMBOLS_PER_SSB * b * PAPER_SYMBOL_MS
    t_comm = max(0, PAPER_SYMBOLS_PER_HALF_FRAME - SYMBOLS_PER_SSB * b) * PAPER_SYMBOL_MS
    return t_sens, t_comm


@dataclass(frozen=True)
class Fr2Times:
    t_sens_ms: float
    t_comm_ms: float
    half_frames: int
    last_ssb_end_ms: float  # end of the last sensing SSB, from the start of its half-frame


def fr2_times(beams: int) -> Fr2Times:
    """FR2 case D: sensing time of ``beams`` SSBs at their real symbol positions, over the half-frames needed."""
    b = _check_beams(beams)
    dur = fr2_symbol_durations_s()
    starts = np.concatenate([[0.0], np.cumsum(dur)])
    ssb_s = np.array([dur[f:f + SYMBOLS_PER_SSB].sum() for f in CASE_D_FIRST_SYMBOLS])
    half_frames = max(1, math.ceil(b / FR2_L_MAX))
    full, rest = divmod(b, FR2_L_MAX)
    t_sens = full * ssb_s.sum() + ssb_s[:rest].sum()
    last = b - (half_frames - 1) * FR2_L_MAX
    last_end = starts[CASE_D_FIRST_SYMBOLS[last - 1] + SYMBOLS_PER_SSB] if b > 0 else 0.0
    return Fr2Times(float(t_sens * 1e3), float(half_frames * HALF_FRAME_MS - t_sens * 1e3), half_frames,
                    float(last_end * 1e3))


def slot_resources(beams: int, stamp_ns: int = 0) -> types.SlotResources:
    """Both numerologies for a slot's beam count, as the contract's ``SlotResources``."""
    t_sp, t_cp = paper_times_ms(beams)
    fr2 = fr2_times(beams)
    return types.SlotResources(stamp_ns=stamp_ns, beams=_check_beams(beams), t_sens_paper_ms=t_sp, t_comm_paper_ms=t_cp,
                               t_sens_fr2_ms=fr2.t_sens_ms, t_comm_fr2_ms=fr2.t_comm_ms,
                               half_frames_fr2=fr2.half_frames)


# ---- coherence time ---------------------------------------------------------------------------
def misalignment_bound_rad(level) -> np.ndarray:
    """Delta alpha_max = 1 / 2^(s+1) [rad] (half the level-s beamwidth, Sec. III-D)."""
    return 1.0 / 2.0 ** (np.asarray(level, dtype=float) + 1.0)


def angular_variation_rad(delta_t_s, v_perp_mps, range_m) -> np.ndarray:
    """Delta alpha = arctan(v_perp Delta t / d) [rad]. Broadcasts."""
    return np.arctan(np.asarray(v_perp_mps, float) * np.asarray(delta_t_s, float) / np.asarray(range_m, float))


def coherence_time_s(level, range_m, v_perp_mps) -> np.ndarray:
    """Delta T_s = tan(1 / 2^(s+1)) d / v_perp [s]. Broadcasts; v_perp = 0 gives inf."""
    v = np.asarray(v_perp_mps, dtype=float)
    if np.any(v < 0) or np.any(np.asarray(range_m, float) <= 0):
        raise ValueError("coherence_time_s: expected v_perp_mps >= 0 and range_m > 0")
    with np.errstate(divide="ignore"):
        return np.tan(misalignment_bound_rad(level)) * np.asarray(range_m, float) / v
