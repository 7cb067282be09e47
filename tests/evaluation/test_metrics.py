"""Metric code on constructed inputs with known answers."""

import math

import numpy as np
import pytest

from ccisac_bringup.study import metrics as evaluation
from ccisac_bs.codebook import Beam, beam_center_psi
from ccisac_msgs_py import frames


def centre_angles(level, m_h, m_v):
    psi_h, psi_v = beam_center_psi(m_h, level), beam_center_psi(m_v, level)
    return frames.angles_from_spatial_frequencies(psi_h, psi_v)


@pytest.mark.parametrize("level", range(2, 7))
def test_a_perfect_vsi_costs_one_beam_in_every_accounting(level):
    rng = np.random.default_rng(level)
    th = rng.uniform(math.radians(112), math.radians(148), 50)
    ph = rng.uniform(math.radians(12), math.radians(78), 50)
    stats = evaluation.scan_statistics(evaluation.geometric_scans(th, ph, th, ph, level))
    assert stats["hit_rates"]["I1"] == 1.0 and stats["hit_rates"]["miss"] == 0.0
    assert stats["overhead"] == {"simulation": 1.0, "paper_eq": 1.0, "authors_eq": 1.0}
    assert stats["hierarchical_baseline"] == 2.5 * level


def test_known_error_distribution_gives_the_expected_hit_rates():
    """Truth at beam centres, predictions offset by whole cells: 40% I1, 20% I2, 20% I3, 10% I4, 10% miss."""
    level = 4
    offsets = [(0, 0)] * 4 + [(1, 0), (0, -1)] + [(1, 1), (-1, 1)] + [(2, 1)] + [(4, 0)]
    tt, tp, pt, pp = [], [], [], []
    for dh, dv in offsets:
        a = centre_angles(level, 8, 8)
        b = centre_angles(level, 8 + dh, 8 + dv)
        tt.append(a[0]), tp.append(a[1]), pt.append(b[0]), pp.append(b[1])
    stats = evaluation.scan_statistics(evaluation.geometric_scans(pt, pp, tt, tp, level))
    assert stats["hit_rates"] == pytest.approx({"I1": 0.4, "I2": 0.2, "I3": 0.2, "I4": 0.1, "miss": 0.1})
    assert stats["top_k"]["top4"] == pytest.approx(0.9)
    # the authors' formula: 1*0.4 + 3.5*0.2 + 7.5*0.2 + 17.5*0.1 + 2.5*s*0.1
    assert stats["overhead"]["authors_eq"] == pytest.approx(0.4 + 0.7 + 1.5 + 1.75 + 0.25 * level)
    # simulation: the miss scanned all 25 beams and then found the UAV hierarchically
    assert stats["overhead"]["simulation"] > stats["overhead"]["paper_eq"] - 25


def test_truncation_at_the_codebook_corner_is_counted():
    level = 2
    a = centre_angles(level, 1, 1)
    res = evaluation.geometric_scans([a[0]], [a[1]], [a[0]], [a[1]], level)[0]
    assert res.set_sizes[1] == 2  # only two of the four 4-neighbours of (1, 1) exist
    assert Beam.from_angles(a[0], a[1], level) == Beam(level, 1, 1)


def test_rmse_and_comm_time():
    r = evaluation.rmse_deg([0.01, -0.01], [0.5, 0.5], [0.0, 0.0], [0.5, 0.52])
    assert r["az"] == pytest.approx(math.degrees(0.01)) and r["el"] == pytest.approx(math.degrees(0.02 / math.sqrt(2)))
    t = evaluation.comm_time_ms([1, 1, 3])
    assert t["paper"]["t_comm_ms"] == pytest.approx((70 - 4 * 5 / 3) / 15)
    assert 0 < t["fr2"]["t_sens_ms"] < t["paper"]["t_sens_ms"]
    assert math.isnan(evaluation.rmse_deg([], [], [], [])["az"])
