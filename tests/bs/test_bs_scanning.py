"""Diffusive scanning (eq. (13)), the hierarchical fallback, and the three overhead accountings."""

import math

import numpy as np
import pytest

from ccisac_bs import scanning
from ccisac_bs.codebook import Beam, beam_center_psi
from ccisac_bs.echo import EchoTarget
from ccisac_bs.physics_config import load_physics_config
from ccisac_bs.radar import EchoSimulator
from ccisac_bs.scanning import diffusive_sets, geometric_illuminator, overheads, scan
from ccisac_msgs_py.types import ScanStage


def _sizes(beam):
    return tuple(len(s) for s in diffusive_sets(beam))


def test_candidate_set_sizes_with_truncation_at_corners_and_edges():
    assert scanning.FULL_SET_SIZES == (1, 4, 4, 16)
    assert _sizes(Beam(4, 8, 8)) == (1, 4, 4, 16)  # interior
    assert _sizes(Beam(4, 1, 1)) == (1, 2, 1, 5)  # corner: (2,0),(2,1),(2,2),(0,2),(1,2)
    assert _sizes(Beam(4, 16, 16)) == (1, 2, 1, 5)
    assert _sizes(Beam(4, 1, 8)) == (1, 3, 2, 9)  # edge
    assert _sizes(Beam(4, 2, 2)) == (1, 4, 4, 7)  # one ring in: a 4x4 block of the 5x5 remains
    assert _sizes(Beam(3, 2, 4)) == (1, 4, 4, 11)  # one ring in from one edge: 4x5 block
    for s in diffusive_sets(Beam(3, 1, 8)):
        assert all(1 <= b.m_h <= 8 and 1 <= b.m_v <= 8 for b in s)
    union = [b for s in diffusive_sets(Beam(4, 8, 8)) for b in s]
    assert len(set(union)) == 25 and {(b.m_h, b.m_v) for b in union} == {
        (8 + i, 8 + j) for i in range(-2, 3) for j in range(-2, 3)}


def _psi_of(beam, frac=(0.5, 0.5)):
    w = beam.width_psi
    return (float(beam_center_psi(beam.m_h, beam.level)) + (frac[0] - 0.5) * w,
            float(beam_center_psi(beam.m_v, beam.level)) + (frac[1] - 0.5) * w)


@pytest.mark.parametrize("center", [Beam(4, 8, 8), Beam(4, 1, 1), Beam(6, 64, 30)])
def test_a_perfect_vsi_costs_exactly_one_beam_in_every_accounting(center):
    res = scan(center, geometric_illuminator(*_psi_of(center, (0.3, 0.8))))
    assert res.found and res.stage == ScanStage.I1 and res.beam == center
    o = overheads(res)
    assert (o.simulation, o.paper, o.authors) == (1, 1.0, 1.0)


def test_accountings_for_hits_in_later_sets_and_in_the_fallback():
    center = Beam(4, 8, 8)
    sets = diffusive_sets(center)
    # every beam of I2..I4 is found in its set after exactly the beams before it
    for i, cand in enumerate(sets[1:], start=2):
        for j, beam in enumerate(cand):
            res = scan(center, geometric_illuminator(*_psi_of(beam)))
            assert res.stage == ScanStage(i) and res.beam == beam
            assert res.beams_scanned == sum(len(s) for s in sets[: i - 1]) + j + 1
    o = overheads(scan(center, geometric_illuminator(*_psi_of(sets[1][0]))))
    assert o.paper == 1 + 4 / 2 and o.authors == 3.5
    # far away: 25 diffusive beams, then 4 levels of the hierarchical search
    far = Beam(4, 1, 16)
    res = scan(center, geometric_illuminator(*_psi_of(far)))
    assert res.stage == ScanStage.HIERARCHICAL and res.beam == far
    assert res.hierarchical_beams == res.beams_scanned - 25 and 4 <= res.hierarchical_beams <= 16
    o = overheads(res)
    assert o.simulation == res.beams_scanned
    assert o.paper == 25 + 2.5 * 4
    assert overheads(res, "log2k").paper == 25 + 8
    assert o.authors == 2.5 * 4
    # truncated sets enter eq. (over) with their actual sizes
    corner = Beam(4, 1, 1)
    res = scan(corner, geometric_illuminator(*_psi_of(Beam(4, 3, 3))))
    assert res.stage == ScanStage.I4 and overheads(res).paper == 1 + 2 + 1 + 5 / 2
    assert overheads(res).authors == 17.5


def test_hierarchical_search_costs_2_5_scans_per_level_on_average():
    rng = np.random.default_rng(11)
    level = 5
    counts = []
    for h, v in rng.uniform(0, np.pi, (400, 2)):
        beam, ill, _ = scanning.hierarchical_search(level, geometric_illuminator(h, v))
        assert beam == Beam.from_psi(h, v, level)
        assert [b.level for b in ill] == sorted(b.level for b in ill)
        counts.append(len(ill))
    assert np.mean(counts) == pytest.approx(2.5 * level, abs=0.35)


def test_miss_without_fallback_and_bad_illuminator():
    res = scan(Beam(3, 4, 4), lambda beam: False, hierarchical=False)
    assert not res.found and res.stage == ScanStage.NONE and res.beams_scanned == 25
    res = scan(Beam(3, 4, 4), lambda beam: False)
    assert not res.found and res.beams_scanned == 25 + 4
    with pytest.raises(TypeError, match="illuminate"):
        scan(Beam(3, 4, 4), lambda beam: "yes")


def test_physical_criterion_finds_the_uav_around_a_predicted_angle():
    cfg = load_physics_config()
    sim = EchoSimulator(cfg)
    rng = np.random.default_rng(3)
    theta, phi = math.radians(130.0), math.radians(45.0)
    target = EchoTarget.from_angles(theta, phi, 250.0, 4.0)
    truth_beam = Beam.from_psi(target.psi_h_rad, target.psi_v_rad, 4)
    # tracking: prediction one cell off in psi_h -> the UAV is found in I2, by the physical dwell
    pred = Beam(4, truth_beam.m_h - 1, truth_beam.m_v)
    res = scan(pred, scanning.physical_illuminator(sim, target, rng))
    assert res.found
    assert abs(res.beam.m_h - truth_beam.m_h) <= 1 and abs(res.beam.m_v - truth_beam.m_v) <= 1
    assert res.payload.esi.valid and res.payload.esi.range_m == pytest.approx(250.0, abs=1.0)
    # VSI right on: I1
    res = scanning.scan_around_angles(theta, phi, 4, scanning.physical_illuminator(sim, target, rng))
    assert res.stage == ScanStage.I1


@pytest.mark.parametrize(("link_gain_db", "max_range_m"), [(20.0, 100.0), (60.0, 600.0)])
def test_physical_hierarchical_fallback_finds_the_uav_over_the_range_envelope(link_gain_db, max_range_m):
    # The default link gain (20 dB) covers the default scenario's ranges; the 60 dB calibration the
    # paper's 30..400 m altitude option (docs/physics.md section 3).
    sim = EchoSimulator(load_physics_config(echo__link_gain_db=link_gain_db))
    rng = np.random.default_rng(8)
    found = near = 0
    n = 40
    for _ in range(n):
        target = EchoTarget.from_angles(math.radians(rng.uniform(110, 150)), math.radians(rng.uniform(10, 80)),
                                        rng.uniform(30, max_range_m), rng.uniform(-20, 20))
        beam, ill, payload = scanning.hierarchical_search(4, scanning.physical_illuminator(sim, target, rng))
        assert len(ill) <= 8 * 4
        if beam is not None:
            found += 1
            truth = Beam.from_psi(target.psi_h_rad, target.psi_v_rad, 4)
            near += max(abs(truth.m_h - beam.m_h), abs(truth.m_v - beam.m_v)) <= 1
            assert payload.hit and payload.beam == beam
    assert found >= n - 2 and near == found


# --- posterior-ordered scanning (beyond the paper) -----------------------------------------------------------

def _centre_angles(beam):
    from ccisac_msgs_py import frames

    return frames.angles_from_spatial_frequencies(*beam.center_psi)


def test_gaussian_posterior_masses_order_the_cells():
    from ccisac_bs.vsi import VsiPosterior

    centre = Beam(5, 16, 20)
    th, ph = _centre_angles(centre)
    narrow = VsiPosterior.gaussian(math.radians(0.05), math.radians(0.05))
    cells, mass = narrow.cell_masses(th, ph, 5)
    assert tuple(cells[0]) == (16, 20) and mass[0] > 0.99  # a sharp posterior: the VSI's own cell
    wide = VsiPosterior.gaussian(math.radians(0.1), math.radians(1.2))  # much wider in elevation
    cells, mass = wide.cell_masses(th, ph, 5)
    assert mass.sum() == pytest.approx(1.0) and np.all(np.diff(mass) <= 1e-15)
    assert tuple(cells[0]) == (16, 20)
    # the next cells are the vertical neighbours (m_v +- 1) before the horizontal ones
    assert {tuple(c) for c in cells[1:3]} == {(16, 19), (16, 21)}
    with pytest.raises(ValueError, match="sigma_phi_rad"):
        VsiPosterior.gaussian(0.01, 0.0)


def test_empirical_posterior_puts_the_measured_errors_in_their_cells():
    from ccisac_bs.vsi import VsiPosterior

    level, centre = 4, Beam(4, 8, 8)
    th, ph = _centre_angles(centre)
    other = Beam(4, 8, 10)
    th2, ph2 = _centre_angles(other)
    post = VsiPosterior.empirical([[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [th2 - th, ph2 - ph]])
    cells, mass = post.cell_masses(th, ph, level)
    assert [tuple(c) for c in cells] == [(8, 8), (8, 10)]
    np.testing.assert_allclose(mass, [0.75, 0.25])
    back = VsiPosterior.from_dict(post.to_dict())
    np.testing.assert_allclose(back.cell_masses(th, ph, level)[1], mass)


def test_posterior_scan_stops_at_the_first_hit():
    cells = [(8, 8), (8, 9), (9, 8), (8, 7)]
    lit = []

    def illuminate(beam):
        lit.append(beam)
        return (beam.m_h, beam.m_v) == (9, 8)

    res = scanning.posterior_scan(cells, [0.5, 0.2, 0.2, 0.1], 4, illuminate, mass_bound=0.99)
    assert res.found and res.beam == Beam(4, 9, 8) and res.beams_scanned == 3 and tuple(lit) == res.illuminated
    assert res.stage == ScanStage.I2 and res.hierarchical_beams == 0  # (9, 8) is in I2 around (8, 8)


@pytest.mark.parametrize("bound, tried", [(0.5, 1), (0.7, 2), (0.85, 3), (1.0, 4)])
def test_posterior_scan_falls_back_once_the_mass_tried_passes_the_bound(bound, tried):
    truth = Beam(4, 2, 14)  # far from every posterior cell
    psi = truth.center_psi
    ill = geometric_illuminator(*psi)
    cells, masses = [(8, 8), (8, 9), (9, 8), (8, 7)], [0.5, 0.2, 0.15, 0.15]
    res = scanning.posterior_scan(cells, masses, 4, ill, mass_bound=bound)
    h_beam, h_ill, _ = scanning.hierarchical_search(4, ill)
    assert res.found and res.beam == truth == h_beam and res.stage == ScanStage.HIERARCHICAL
    assert res.sets_scanned == tried and res.beams_scanned == tried + len(h_ill)
    capped = scanning.posterior_scan(cells, masses, 4, ill, mass_bound=1.0, max_beams=2)
    assert capped.sets_scanned == 2
    miss = scanning.posterior_scan(cells, masses, 4, ill, mass_bound=bound, hierarchical=False)
    assert not miss.found and miss.stage == ScanStage.NONE and miss.beams_scanned == tried
    with pytest.raises(ValueError, match="mass_bound"):
        scanning.posterior_scan(cells, masses, 4, ill, mass_bound=0.0)
