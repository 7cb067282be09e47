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


# --- the VSI tail ---------------------------------------------------------------------------------------------

def test_cell_distance_counts_whole_cells_per_level():
    th, ph = centre_angles(4, 8, 8)
    for (dh, dv), want in (((0, 0), 0), ((1, 0), 1), ((1, -1), 1), ((2, 1), 2), ((0, -3), 3), ((5, 2), 5)):
        pt, pp = centre_angles(4, 8 + dh, 8 + dv)
        assert evaluation.cell_distance([pt], [pp], [th], [ph], 4)[0] == want
    # one cell at s = 5 is half a cell at s = 4: the same error costs more cells at a finer level
    t5, p5 = centre_angles(5, 16, 16)
    q5, r5 = centre_angles(5, 18, 16)
    assert evaluation.cell_distance([q5], [r5], [t5], [p5], 5)[0] == 2
    assert evaluation.cell_distance([q5], [r5], [t5], [p5], 6)[0] == 4


def _tail_case():
    """Six frames with a VSI, one per cause, constructed so that exactly one cause applies to each."""
    w = frames.FOV_WINDOW
    inside = frames.denormalise_angles(np.array([0.5, 0.3, 0.5, 0.5, 0.5, 0.6]),
                                       np.array([0.5, 0.7, 0.5, 0.5, 0.5, 0.4]))
    truth = np.stack(inside, -1)
    truth[0] = (w.theta_max_rad + 0.2, truth[0, 1])  # truth outside the window
    vsi = truth + np.radians(10.0)  # every VSI 10 deg off in both angles
    good_box = (0.5, 0.5, 0.05, 0.05)
    truth_box = np.array([good_box] * 6)
    truth_box[3] = (0.01, 0.5, 0.04, 0.05)  # cut by the left image edge
    in_view = np.ones(6, bool)
    iou = np.full(6, 0.9)
    iou[1] = 0.0  # false detection: the box misses the UAV
    vis = np.ones(6)
    vis[4] = 0.5  # half occluded
    flight = np.array([0, 0, 1, 1, 1, 1])
    frame = np.array([10, 11, 0, 12, 13, 14])
    prev = evaluation.previous_flight_truth(flight, truth)
    vsi[2] = prev[2] + np.radians(0.5)  # the first sample of flight 1 sees the previous flight's last direction
    return vsi, truth, flight, frame, in_view, iou, truth_box, vis, prev


def test_every_cause_is_attributed_on_constructed_frames():
    vsi, truth, flight, frame, in_view, iou, truth_box, vis, prev = _tail_case()
    cause = evaluation.vsi_causes(vsi, truth, flight, frame, in_view, iou, truth_box, vis, prev)
    assert [evaluation.TAIL_CAUSES[i] for i in cause] == list(evaluation.TAIL_CAUSES)
    # without the visible fraction, the occluded frame is the regression's; without the previous flight's
    # truth, the mixed-up frame is too
    c2 = evaluation.vsi_causes(vsi, truth, flight, frame, in_view, iou, truth_box, None, None)
    assert evaluation.TAIL_CAUSES[c2[4]] == "regression" and evaluation.TAIL_CAUSES[c2[2]] == "regression"
    # a frame with several causes gets the first: outside the window AND a false detection -> outside
    iou[0] = 0.0
    c3 = evaluation.vsi_causes(vsi, truth, flight, frame, in_view, iou, truth_box, vis, prev)
    assert evaluation.TAIL_CAUSES[c3[0]] == "truth_outside_window"


def test_vsi_tail_shares_and_counts():
    vsi, truth, flight, frame, in_view, iou, truth_box, vis, prev = _tail_case()
    cause = evaluation.vsi_causes(vsi, truth, flight, frame, in_view, iou, truth_box, vis, prev)
    t = evaluation.vsi_tail(vsi, truth, cause, (2, 6))
    assert t["n"] == 6 and sum(t["causes"].values()) == 6 and t["causes"]["occlusion"] == 1
    d6 = evaluation.cell_distance(vsi[:, 0], vsi[:, 1], truth[:, 0], truth[:, 1], 6)
    d2 = evaluation.cell_distance(vsi[:, 0], vsi[:, 1], truth[:, 0], truth[:, 1], 2)
    for key, d in (("s6", d6), ("s2", d2)):
        for k, name in ((1, "beyond_1_cell"), (2, "beyond_2_cells"), (4, "beyond_4_cells")):
            assert t[key][name] == pytest.approx(np.mean(d > k))
            assert sum(t[key][f"causes_{name}"].values()) == int(np.sum(d > k))
    # 10 deg (and the mixed-up VSI, the previous flight's direction) is several cells at s = 6, none at s = 2
    assert t["s6"]["beyond_2_cells"] == 1.0 and t["s2"]["beyond_2_cells"] == 0.0
    assert set(t["s6"]["causes_beyond_2_cells"].values()) == {1}
    assert t["error_deg"]["el"]["p50"] == pytest.approx(10.0, abs=1e-6)  # five of the six are 10 deg off
    empty = evaluation.vsi_tail(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, int), (3,))
    assert empty["n"] == 0 and empty["s3"]["beyond_1_cell"] is None
