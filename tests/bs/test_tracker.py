"""The CC-ISAC state machine on constructed inputs (geometric illuminator, scripted predictor)."""

from __future__ import annotations

import math
from dataclasses import dataclass

from ccisac_bs.codebook import Beam
from ccisac_bs.tracker import CcIsacTracker, TrackerConfig
from ccisac_msgs_py import frames
from ccisac_msgs_py.types import ESI, VSI, Method, Phase, ScanStage

THETA, PHI = math.radians(130.0), math.radians(40.0)


@dataclass
class Dwell:
    hit: bool
    esi: ESI


def illuminator(theta, phi, present=True):
    """Hit iff the UAV (theta, phi) lies in the beam's cell; the hit carries a perfect ESI."""
    psi_h, psi_v = frames.spatial_frequencies(theta, phi)

    def illuminate(beam: Beam):
        hit = present and bool(beam.contains_psi(float(psi_h), float(psi_v)))
        return Dwell(hit, ESI(0, True, theta, phi, 0.0, 150.0, 20.0) if hit else ESI(0, False))

    return illuminate


class ScriptedPredictor:
    """Predicts (theta + offset, phi) and records what it was given."""

    def __init__(self, d_theta=0.0):
        self.d_theta = d_theta
        self.calls = []

    def predict_one(self, vh, eh, vnow):
        self.calls.append((vh, eh, vnow))
        return THETA + self.d_theta, PHI, Method.MMFE, not vnow.valid, True


def vsi(k, theta=THETA, phi=PHI):
    return VSI(k, True, theta, phi, 0.9)


def test_idle_without_vision_spends_no_beams():
    tr = CcIsacTracker(TrackerConfig(level=4), ScriptedPredictor())
    out = tr.step(1, None, illuminator(THETA, PHI))
    assert out.beam.phase is Phase.IDLE and out.beam.beams_scanned == 0 and not out.beam.hit
    assert out.resources.beams == 0 and tr.phase is Phase.IDLE


def test_perfect_vsi_costs_one_beam_then_tracking_at_one_beam_per_slot():
    pred = ScriptedPredictor()
    tr = CcIsacTracker(TrackerConfig(level=5, history=6), pred)
    out = tr.step(1, vsi(1), illuminator(THETA, PHI))
    assert (out.beam.phase, out.beam.beams_scanned, out.beam.stage) == (Phase.SEARCH, 1, ScanStage.I1)
    assert out.esi.valid and tr.phase is Phase.TRACK
    for k in range(2, 10):
        out = tr.step(k, vsi(k), illuminator(THETA, PHI))
        assert out.beam.phase is Phase.TRACK and out.beam.beams_scanned == 1 and out.beam.hit
    assert len(tr.history) == 6
    vh, eh, _ = pred.calls[0]
    assert len(vh) == len(eh) == 6 and not vh[0].valid and eh[-1].valid  # padded with invalid steps


def test_prediction_one_beam_off_is_found_in_I2():
    level = 4
    dpsi = math.pi / 2**level
    psi_h, psi_v = frames.spatial_frequencies(THETA, PHI)
    theta_off, _ = frames.angles_from_spatial_frequencies(float(psi_h) + dpsi, float(psi_v))
    pred = ScriptedPredictor(d_theta=float(theta_off) - THETA)
    tr = CcIsacTracker(TrackerConfig(level=level), pred)
    tr.step(1, vsi(1), illuminator(THETA, PHI))
    out = tr.step(2, vsi(2), illuminator(THETA, PHI))
    assert out.beam.stage is ScanStage.I2 and 2 <= out.beam.beams_scanned <= 5


def test_target_gone_goes_lost_then_idle():
    tr = CcIsacTracker(TrackerConfig(level=3, lost_slots_before_idle=2), ScriptedPredictor())
    tr.step(1, vsi(1), illuminator(THETA, PHI))
    phases = []
    for k in range(2, 5):  # 1 tracking slot + 2 lost slots, all missing: diffusive sets + hierarchical
        out = tr.step(k, None, illuminator(THETA, PHI, present=False))
        phases.append((out.beam.phase, tr.phase))
        assert not out.beam.hit and out.beam.beams_scanned > 25
    assert phases == [(Phase.TRACK, Phase.LOST), (Phase.LOST, Phase.LOST), (Phase.LOST, Phase.IDLE)]
    out = tr.step(5, None, illuminator(THETA, PHI, present=False))
    assert out.beam.phase is Phase.IDLE and out.beam.beams_scanned == 0
    # vision back: a search slot re-acquires
    out = tr.step(9, vsi(9), illuminator(THETA, PHI))
    assert out.beam.phase is Phase.SEARCH and out.beam.hit and tr.phase is Phase.TRACK


def test_lost_echo_keeps_the_track_but_not_the_esi():
    tr = CcIsacTracker(TrackerConfig(level=4), ScriptedPredictor())
    tr.step(1, vsi(1), illuminator(THETA, PHI))
    out = tr.step(2, vsi(2), illuminator(THETA, PHI), echo_lost=True)
    assert out.beam.hit and not out.esi.valid and tr.phase is Phase.TRACK
    assert not tr.history[-1][1].valid


def test_vision_missing_while_tracking_reports_the_fallback():
    tr = CcIsacTracker(TrackerConfig(level=4), ScriptedPredictor())
    tr.step(1, vsi(1), illuminator(THETA, PHI))
    out = tr.step(2, None, illuminator(THETA, PHI))
    assert out.msi.valid and out.msi.fallback and out.beam.hit


def test_reset_forgets_the_track():
    tr = CcIsacTracker(TrackerConfig(level=4), ScriptedPredictor())
    tr.step(1, vsi(1), illuminator(THETA, PHI))
    tr.reset()
    assert tr.phase is Phase.IDLE and not tr.history


def test_sync_offsets_lie_in_their_intervals():
    import numpy as np
    import pytest

    from ccisac_bs.tracker import sync_offset_s

    rng = np.random.default_rng(0)
    t = 1 / 60
    for mode, lo, hi in (("delay", -t, 0.0), ("advance", 0.0, t), ("random", -t, t), ("none", 0.0, 0.0)):
        d = [sync_offset_s(mode, t, rng) for _ in range(200)]
        assert lo <= min(d) and max(d) <= hi
    with pytest.raises(ValueError, match="sync offset mode"):
        sync_offset_s("sideways", t, rng)


def test_a_prediction_past_the_zenith_still_steers_the_beam_it_names():
    """A predictor that extrapolates past phi = 90 deg (the KF near the zenith) names a beam all the same: the
    tracker turns it into a real direction with the same spatial frequencies (eq. (6)) instead of failing on
    the MSI's contract (a study run of the KF at s = 6 once raised ContractError here)."""
    theta, phi = math.radians(130.0), math.radians(88.0)  # the UAV almost overhead

    class PastZenith(ScriptedPredictor):
        def predict_one(self, vh, eh, vnow):
            return theta + math.pi, math.pi - phi, Method.KF, False, True  # the same direction, phi > 90 deg

    tr = CcIsacTracker(TrackerConfig(level=4), PastZenith())
    tr.step(1, vsi(1, theta, phi), illuminator(theta, phi))
    out = tr.step(2, vsi(2, theta, phi), illuminator(theta, phi))
    assert out.msi.valid and abs(out.msi.phi_rad) <= math.pi / 2 and 0 <= out.msi.theta_rad < 2 * math.pi
    psi = frames.spatial_frequencies(out.msi.theta_rad, out.msi.phi_rad)
    assert all(math.isclose(a, b, abs_tol=1e-9) for a, b in zip(psi, frames.spatial_frequencies(theta, phi)))
    assert out.beam.hit and out.beam.beams_scanned == 1  # the predicted beam holds the UAV


def test_physical_direction_keeps_a_direction_in_the_domain_bit_for_bit():
    for t, f in ((THETA, PHI), (0.0, -math.pi / 2), (6.28, math.pi / 2)):
        assert frames.physical_direction(t, f) == (t, f)
    t, f = frames.physical_direction(-0.5, 0.2)
    assert math.isclose(t, 2 * math.pi - 0.5) and f == 0.2
