"""The noise-only shortcut of the fast path (echo.is_noise_only, echo.synthesize_noise_only, EchoSimulator's
``noise_shortcut``): a dwell whose echo is negligible is drawn as its false-alarm process. Its detection
statistics match the synthesised fast path's (seeded Monte-Carlo, within statistical tolerance), the dwells
above the threshold are unchanged bit for bit, and the paper protocol's ESI dwells (the true beam) never take it."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ccisac_bs import echo
from ccisac_bs.codebook import Beam
from ccisac_bs.echo import EchoTarget, peak_cell_snr, synthesize_fast, synthesize_noise_only
from ccisac_bs.physics_config import load_physics_config, replace
from ccisac_bs.radar import EchoSimulator, cfar_detect

CFG = load_physics_config()


def _stress_cfg(link_gain_db: float):
    """A small waveform (128 samples, 32 chirps) with a 40-bin range gate around the target's bins and
    Pfa = 5e-4, so that the false alarms of the 7 evaluated patch rows are ~1/6 of the dwell's (the default
    Pfa = 1e-7 over ~930 bins would leave them invisible)."""
    ch = dict(samples_per_chirp=128, chirps_per_dwell=32, sample_rate_hz=2.5e6, link_gain_db=link_gain_db)
    return replace(CFG, echo=ch, radar={"min_range_m": 36.0, "max_range_m": 82.0, "cfar_pfa": 5e-4})


#: The target of the Monte-Carlo (60 m: bin ~51, the gate's bins 31..69) and a beam far from it.
TARGET = EchoTarget.from_angles(math.radians(130.0), math.radians(40.0), 60.0, 4.0)
FAR_BEAM = Beam(3, 1, 8)


def _link_gain_for(snr_db: float, beam: Beam) -> float:
    """The link gain [dB] that puts TARGET's peak-cell SNR through ``beam`` at ``snr_db``."""
    at_zero = 10.0 * math.log10(peak_cell_snr(TARGET, beam, _stress_cfg(0.0).echo))
    return snr_db - at_zero


def _detections(cfg, beam: Beam, shortcut: bool, n: int, seed: int) -> tuple[float, float, float]:
    """(detection probability, mean log(peak / noise) of the detections, share of them inside the patch rows)."""
    rng = np.random.default_rng(seed)
    det, logs, inside = 0, [], 0
    for _ in range(n):
        rd = (synthesize_noise_only(cfg.echo, cfg.radar, rng) if shortcut
              else synthesize_fast(TARGET, beam, cfg.echo, cfg.radar, rng))
        peak = cfar_detect(rd, cfg)
        if peak is not None:
            det += 1
            logs.append(math.log(peak.power / rd.noise_cell_power))
            k0 = synthesize_fast(TARGET, beam, cfg.echo, cfg.radar, np.random.default_rng(0)).k0
            inside += k0 + 10 <= peak.k <= k0 + 16  # the 7 evaluated rows of the patch
    return det / n, float(np.mean(logs)), inside / max(det, 1)


@pytest.mark.parametrize("snr_db", [-60.0, echo.NOISE_ONLY_CELL_SNR_DB - 0.1])
def test_noise_only_dwells_detect_like_the_synthesised_fast_path(snr_db):
    """Far below the threshold and just below it, the shortcut's detection probability, exceedance power and
    share of detections inside the patch match the synthesised patch's within 3.5 sigma."""
    cfg = _stress_cfg(_link_gain_for(snr_db, FAR_BEAM))
    assert EchoSimulator(cfg).noise_only(TARGET, FAR_BEAM)
    n = 1500
    pd_s, log_s, in_s = _detections(cfg, FAR_BEAM, True, n, 1)
    pd_f, log_f, in_f = _detections(cfg, FAR_BEAM, False, n, 2)
    assert 0.3 < pd_f < 0.7  # the patch rows and the rest of the gate both matter
    assert abs(pd_s - pd_f) < 3.5 * math.sqrt(2 * pd_f * (1 - pd_f) / n)
    assert abs(log_s - log_f) < 0.15  # ~ln(1/Pfa) + 1 = 8.6; sd of the mean ~0.03
    assert 0.1 < in_f < 0.3 and abs(in_s - in_f) < 3.5 * math.sqrt(2 * in_f * (1 - in_f) / (n * pd_f))


def test_the_threshold_is_where_the_echo_starts_to_show():
    """The Monte-Carlo above can fail: 20 dB above the threshold the synthesised patch detects visibly more."""
    cfg = _stress_cfg(_link_gain_for(echo.NOISE_ONLY_CELL_SNR_DB + 20.0, FAR_BEAM))
    assert not EchoSimulator(cfg).noise_only(TARGET, FAR_BEAM)
    n = 1500
    pd_s, _, _ = _detections(cfg, FAR_BEAM, True, n, 1)
    pd_f, _, _ = _detections(cfg, FAR_BEAM, False, n, 2)
    assert pd_f - pd_s > 5 * math.sqrt(2 * 0.25 / n)


def test_peak_cell_snr_is_the_link_budget_of_the_two_gains():
    rs = np.random.default_rng(4)
    for _ in range(50):
        t = EchoTarget.from_angles(rs.uniform(1.8, 4.4), rs.uniform(0.05, 1.2), rs.uniform(20, 600), 0.0)
        beam = Beam(int(rs.integers(1, 7)), 1, 1)
        beam = Beam(beam.level, int(rs.integers(1, 2**beam.level + 1)), int(rs.integers(1, 2**beam.level + 1)))
        tx = abs(complex(beam.gain(t.psi_h_rad, t.psi_v_rad))) ** 2
        rx = abs(complex(echo.rx_combiner_gain(beam, CFG.echo, t.psi_h_rad, t.psi_v_rad))) ** 2
        want = echo.link_budget(CFG.echo, t.range_m, tx, rx).post_snr_db
        assert 10 * math.log10(max(peak_cell_snr(t, beam, CFG.echo), 1e-300)) == pytest.approx(want, abs=1e-6)


def _near_and_far(seed: int):
    """Random UAVs and the beams of their level around them (near: sidelobes; far: noise only)."""
    rs = np.random.default_rng(seed)
    out = []
    for _ in range(60):
        t = EchoTarget.from_angles(rs.uniform(1.8, 4.4), rs.uniform(0.05, 1.2), rs.uniform(30, 400),
                                   rs.uniform(-20, 20))
        level = int(rs.integers(2, 7))
        c = Beam.from_psi(t.psi_h_rad, t.psi_v_rad, level)
        n = 2**level
        out.append((t, Beam(level, int(np.clip(c.m_h + rs.integers(-3, 4), 1, n)),
                            int(np.clip(c.m_v + rs.integers(-3, 4), 1, n)))))
    return out


def _fields(res):
    e = res.esi
    return (res.beam, res.detected, res.hit, res.snr_db, res.range_m, res.radial_velocity_mps, res.psi_h_rad,
            res.psi_v_rad, res.psi_h_focused_rad, res.psi_v_focused_rad, res.quality_sigma, e.valid, e.theta_rad,
            e.phi_rad, e.range_m, e.radial_velocity_mps, e.snr_db)


def test_dwells_above_the_threshold_are_unchanged_bit_for_bit():
    on, off = EchoSimulator(CFG), EchoSimulator(CFG, noise_shortcut=False)
    assert on.noise_shortcut and not EchoSimulator(CFG, reference=True).noise_shortcut
    pairs = _near_and_far(5)
    above = [(t, b) for t, b in pairs if not on.noise_only(t, b)]
    assert 20 < len(above) < len(pairs)  # both kinds occur
    r1, r2 = np.random.default_rng(6), np.random.default_rng(6)
    detected = 0
    for t, b in above:
        a, w = on.dwell(t, b, r1, stamp_ns=3), off.dwell(t, b, r2, stamp_ns=3)
        assert repr(_fields(a)) == repr(_fields(w))  # NaN-safe exact comparison
        assert r1.bit_generator.state == r2.bit_generator.state
        detected += a.detected
    assert detected > 5


def test_a_noise_only_dwell_that_detects_is_a_false_alarm_with_noise_snapshots():
    cfg = replace(CFG, radar={"cfar_pfa": 1e-4})  # ~12 exceedances in the gate per dwell
    sim = EchoSimulator(cfg)
    t, b = TARGET, Beam(4, 1, 16)
    assert sim.noise_only(t, b)
    rng = np.random.default_rng(7)
    res = [sim.dwell(t, b, rng) for _ in range(20)]
    assert all(r.detected for r in res)
    # the detection SNR over the expected noise floor: ~ln(1/Pfa) + the largest of ~12 Exp(1) excesses
    snr = np.array([r.snr_db for r in res])
    assert np.all(snr > 10 * math.log10(math.log(1e4))) and np.all(snr < 14.0)


def _paper_table(flight: int, frame_index, scene_seed: int, frame_stride: int):
    """A FrameTable of the study's rows ``frame_index`` of ``flight`` (their stamps and truths; the camera columns
    empty: resimulate_echo reads the stamps and ids)."""
    from ccisac_bringup.study import paper
    from ccisac_bs.training.datasets import FrameTable

    truths = paper.flight_truths(flight, frame_index, scene_seed, frame_stride)
    n = len(truths)
    z = lambda *shape, dt=float: np.zeros((n, *shape), dt)  # noqa: E731
    return FrameTable(stamp_ns=np.array([t.stamp_ns for t in truths], np.int64), flight_id=np.full(n, flight),
                      frame_index=np.asarray(frame_index), truth=np.array([(t.theta_rad, t.phi_rad, t.range_m)
                                                                          for t in truths]),
                      det_valid=z(dt=bool), box=z(4), score=z(), crop=z(64, 64, 3, dt=np.uint8),
                      crop_valid=z(dt=bool), vsi=z(2), vsi_valid=z(dt=bool), esi=z(4), esi_valid=z(dt=bool))


def test_the_paper_protocols_esi_dwells_are_unchanged(monkeypatch):
    """The paper protocol's ESI (study/simulate.py: the training tables and ``resimulate_echo``, the beam of
    codebook.level containing the frame's true direction) is synthesised in full: the same ESI as with the
    shortcut off everywhere. On flight 39 of the study's scenario (rows 30-79) the UAV leaves the codebook's domain
    now and then (the beam then misses it and the dwell is noise only: ~0.4 % of the rows of flights 0-59); without
    the opt-out those dwells would take the shortcut and the rows after them would draw other noise."""
    from ccisac_bringup.study import paper, simulate

    cfg = paper.load_config()
    stride, seed = int(cfg["frame_stride"]), int(cfg["scene_seed"])
    flight, rows = 39, np.arange(30, 80)
    table = _paper_table(flight, rows, seed, stride)
    level = CFG.codebook.level
    truths = paper.flight_truths(flight, rows, seed, stride)
    assert any(EchoSimulator(CFG).noise_only(EchoTarget.from_truth(t), Beam.from_angles(t.theta_rad, t.phi_rad, level))
               for t in truths)  # the rows exercise the shortcut's condition
    offsets = np.linspace(-0.5, 0.5, len(rows)) / 30.0
    got = [simulate.resimulate_echo(table, snr, stride, seed, off) for snr, off in ((0.0, None), (-2.0, offsets))]
    monkeypatch.setattr(EchoSimulator, "NOISE_SHORTCUT_DEFAULT", False)
    want = [simulate.resimulate_echo(table, snr, stride, seed, off) for snr, off in ((0.0, None), (-2.0, offsets))]
    for a, b in zip(got, want):
        assert np.array_equal(a.esi_valid, b.esi_valid) and np.array_equal(a.esi, b.esi)
    assert all(x.esi_valid.sum() >= 10 for x in want)  # valid ESIs (rows 62-79) after the noise-only dwells
