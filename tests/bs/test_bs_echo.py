"""Eq. (1) echo synthesis, range-Doppler processing, CFAR, the link budget, and the fast path."""

import math

import numpy as np
import pytest

from ccisac_bs import echo, radar
from ccisac_bs.codebook import Beam
from ccisac_bs.echo import EchoTarget, FmcwParams
from ccisac_bs.physics_config import RadarConfig, load_physics_config, replace
from ccisac_bs.radar import EchoSimulator
from ccisac_msgs_py import types

CFG = load_physics_config()


def small_cfg(**echo_changes):
    """A small waveform for the full time-domain path: 128 samples, 32 chirps, same 1.17 m range bins."""
    ch = dict(samples_per_chirp=128, chirps_per_dwell=32, sample_rate_hz=2.5e6)
    ch.update(echo_changes)
    return replace(CFG, echo=ch, radar={"min_range_m": 5.0, "max_range_m": 140.0})


def test_waveform_defaults_reproduce_the_authors_bins():
    fm = FmcwParams(CFG.echo)
    assert fm.range_bin_m == pytest.approx(1.171875, rel=1e-3)  # theirs used c = 3e8
    assert fm.velocity_bin_mps == pytest.approx(0.7576, rel=1e-3)
    assert fm.max_range_m > 600.0 and fm.max_speed_mps > 27.0  # the scenario envelope fits unambiguously


def test_delay_and_doppler_land_in_the_right_bins_and_signs_follow_the_contract():
    cfg = replace(small_cfg(link_gain_db=90.0), radar={"subbin": False, "min_range_m": 5.0, "max_range_m": 140.0})
    fm = FmcwParams(cfg.echo)
    rng = np.random.default_rng(0)
    for d, v in ((73.4, 7.0), (21.0, -12.5), (120.2, 0.0)):
        target = EchoTarget.from_angles(math.radians(130), math.radians(40), d, v)
        beam = Beam.from_psi(target.psi_h_rad, target.psi_v_rad, 3)
        rd = radar.process_cube(echo.synthesize_if(target, beam, cfg.echo, rng), beam, cfg)
        power = np.abs(rd.cells) ** 2
        k, col = np.unravel_index(np.argmax(power), power.shape)
        mu = float(fm.doppler_hz(v))
        assert k == round(float(fm.range_bin(d, mu)))  # tau = 2 d / c -> beat S tau, with the Doppler coupling
        assert col - cfg.echo.chirps_per_dwell // 2 == round(float(fm.doppler_bin(mu)))  # mu = 2 v_closing / lambda
        res = EchoSimulator(cfg).dwell(target, beam, rng, fast=False)
        assert res.range_m == pytest.approx(d, abs=0.5 * fm.range_bin_m + 0.05)
        assert res.radial_velocity_mps == pytest.approx(v, abs=0.5 * fm.velocity_bin_mps + 0.05)
        assert mu * v <= 0  # receding (v > 0, contract) lowers the frequency


@pytest.mark.parametrize("kind, tol", [("ca", 0.15), ("os", 0.5)])
def test_cfar_false_alarm_rate_is_within_tolerance_of_its_setting(kind, tol):
    rng = np.random.default_rng(1)
    pfa = 1e-3
    rc = RadarConfig(cfar=kind, cfar_pfa=pfa)
    hits = cells = 0
    for _ in range(3):
        x = rng.standard_normal((128, 1024)) + 1j * rng.standard_normal((128, 1024))
        p = np.abs(radar.doppler_fft(radar.range_fft(x))) ** 2
        thr, _ = radar.cfar_threshold(p, rc, wrap_range=True)
        hits += int((p > thr).sum())
        cells += p.size
    assert hits / cells == pytest.approx(pfa, rel=tol)


def test_ca_cfar_factor_and_os_cfar_factor_meet_pfa_for_independent_cells():
    rng = np.random.default_rng(2)
    n, pfa = 24, 1e-2
    train = rng.exponential(size=(200_000, n))
    cut = rng.exponential(size=200_000)
    assert np.mean(cut > radar.ca_cfar_factor(pfa, n) * train.sum(axis=1)) == pytest.approx(pfa, rel=0.1)
    k = 18
    kth = np.partition(train, k - 1, axis=1)[:, k - 1]
    assert np.mean(cut > radar.os_cfar_factor(pfa, n, k) * kth) == pytest.approx(pfa, rel=0.1)


def test_fast_path_is_statistically_indistinguishable_from_the_full_time_domain_path():
    # Near the detection threshold (Pd ~ 0.7) so that detection and estimates are noise-limited.
    cfg = small_cfg(link_gain_db=25.0)
    sim = EchoSimulator(cfg)
    rng = np.random.default_rng(3)
    n = 200
    stats = {}
    for fast in (True, False):
        det, er, ev, ef, em = 0, [], [], [], []
        for _ in range(n):
            target = EchoTarget.from_angles(math.radians(rng.uniform(115, 145)), math.radians(rng.uniform(15, 75)),
                                            rng.uniform(80, 120), rng.uniform(-20, 20))
            beam = Beam.from_psi(target.psi_h_rad, target.psi_v_rad, 3)
            res = sim.dwell(target, beam, rng, fast=fast)
            if res.detected and abs(res.range_m - target.range_m) < 3.0:
                det += 1
                er.append(res.range_m - target.range_m)
                ev.append(res.radial_velocity_mps - target.radial_velocity_mps)
                ef.append(res.psi_h_focused_rad - target.psi_h_rad)
                em.append(res.psi_h_rad - target.psi_h_rad)
        em = np.abs(em)
        rms = [float(np.sqrt(np.mean(np.square(e)))) for e in (er, ev, ef)]
        # MUSIC is near its threshold here: compare its outlier rate and its median error, not its RMSE.
        stats[fast] = (det / n, rms, float(np.mean(em > 0.3)), float(np.median(em)))
    (pd_fast, rms_fast, out_fast, med_fast), (pd_full, rms_full, out_full, med_full) = stats[True], stats[False]
    assert 0.3 < pd_full < 0.98  # the test point is in the interesting region
    sd = math.sqrt(pd_full * (1 - pd_full) * 2 / n)
    assert abs(pd_fast - pd_full) < 3.5 * sd
    for a, b in zip(rms_fast, rms_full):  # range, velocity, focused angle
        assert 0.7 < a / b < 1.4
    assert abs(out_fast - out_full) < 3.5 * math.sqrt(max(out_full, 0.01) * 2 / n)
    assert 0.7 < med_fast / med_full < 1.4


#: (link gain [dB], range [m]) pairs the link budget covers at every level's cell corners at SNR 0 dB
#: (docs/physics.md section 3): the default 20 dB (the authors' p100) to 60 m, where the level-1 corner
#: is the limit (the default scenario's BS ranges are ~30-150 m, mostly ~70-110 m; narrower beams reach
#: further), and the 60 dB calibration of the paper's 30..400 m altitude option to 600 m.
CORNER_COVERAGE = [(None, 30.0), (None, 60.0), (60.0, 30.0), (60.0, 600.0)]


@pytest.mark.parametrize(("link_gain_db", "range_m"), CORNER_COVERAGE)
@pytest.mark.parametrize("level", [1, 2, 4, 6])
def test_link_budget_detects_on_target_at_cell_corners_and_rejects_off_target(link_gain_db, range_m, level):
    # Worst case of the tiling: the UAV at a cell corner (tx gain (2/pi)^2 per axis), SNR 0 dB,
    # in the cell of a direction of the camera's FoV window.
    cfg = CFG if link_gain_db is None else replace(CFG, echo={"link_gain_db": link_gain_db})
    sim = EchoSimulator(cfg)
    rng = np.random.default_rng(4)
    beam = Beam.from_angles(math.radians(130.0), math.radians(45.0), level)
    w = beam.width_psi
    ch, cv = beam.center_psi
    # Off target: 3 cells away (its sidelobes still detect the UAV at short range; the gate rejects).
    off = Beam(level, beam.m_h + 3, beam.m_v) if level >= 4 else None
    n = 150
    hits = off_hits = 0
    for _ in range(n):
        target = EchoTarget(ch - 0.499 * w, cv - 0.499 * w, range_m, rng.uniform(-20, 20))
        hits += sim.dwell(target, beam, rng).hit
        if off is not None:
            off_hits += sim.dwell(target, off, rng).hit
    assert hits / n >= 0.97  # Pd >= 0.99 by the link budget; 0.97 leaves room for 150 trials
    assert off_hits / n <= 0.02


def test_default_link_gain_misses_level1_corners_beyond_its_coverage():
    # The other side of the budget: a level-1 (widest) beam does not reach a corner UAV at 120 m with
    # the default link gain (post-SNR ~8 dB), while the level-6 beam of its cell still does (~28 dB on axis).
    sim = EchoSimulator(CFG)
    rng = np.random.default_rng(6)
    wide = Beam.from_angles(math.radians(130.0), math.radians(45.0), 1)
    ch, cv = wide.center_psi
    w6 = Beam.from_psi(ch, cv, 6).width_psi  # the UAV at the centre of the level-6 cell in the level-1 corner
    corner = EchoTarget(ch - 0.5 * wide.width_psi + 0.5 * w6, cv - 0.5 * wide.width_psi + 0.5 * w6, 120.0, 5.0)
    narrow = Beam.from_psi(corner.psi_h_rad, corner.psi_v_rad, 6)
    assert sum(sim.dwell(corner, wide, rng).hit for _ in range(40)) <= 4
    assert sum(sim.dwell(corner, narrow, rng).hit for _ in range(40)) >= 38


def test_link_budget_matches_the_measured_detection_snr():
    sim = EchoSimulator(CFG)
    rng = np.random.default_rng(5)
    for d in (60.0, 150.0):  # on axis: ~40 and ~24 dB with the default link gain
        target = EchoTarget.from_angles(math.radians(130), math.radians(40), d, 0.0)
        beam = Beam.from_psi(target.psi_h_rad, target.psi_v_rad, 4)
        tx2 = abs(complex(beam.gain(target.psi_h_rad, target.psi_v_rad))) ** 2
        rx2 = abs(complex(echo.rx_combiner_gain(beam, CFG.echo, target.psi_h_rad, target.psi_v_rad))) ** 2
        budget = echo.link_budget(CFG.echo, d, tx2, rx2).post_snr_db
        measured = np.mean([sim.dwell(target, beam, rng).snr_db for _ in range(30)])
        assert measured == pytest.approx(budget, abs=3.5)  # scalloping (<= 2.8 dB) and the noise-floor estimate


def test_dwell_accepts_a_uav_truth_and_returns_a_contract_esi():
    truth = types.UAVTruth(stamp_ns=5, position_enu_m=(40.0, -60.0, 50.0), velocity_enu_mps=(1.0, 2.0, 0.5))
    target = EchoTarget.from_truth(truth)
    assert target.range_m == pytest.approx(truth.range_m)
    assert target.radial_velocity_mps == pytest.approx(truth.radial_velocity_mps)
    beam = Beam.from_angles(truth.theta_rad, truth.phi_rad, 4)
    res = EchoSimulator(CFG).dwell(truth, beam, np.random.default_rng(6), stamp_ns=5)
    assert isinstance(res.esi, types.ESI) and res.esi.valid and res.esi.stamp_ns == 5
    assert res.esi.theta_rad == pytest.approx(truth.theta_rad, abs=math.radians(0.5))
    assert res.esi.phi_rad == pytest.approx(truth.phi_rad, abs=math.radians(0.5))
    assert res.esi.range_m == pytest.approx(truth.range_m, abs=0.6)
    assert res.esi.radial_velocity_mps == pytest.approx(truth.radial_velocity_mps, abs=0.4)
    with pytest.raises(TypeError, match="target"):
        EchoSimulator(CFG).dwell((1.0, 2.0), beam, np.random.default_rng(0))
