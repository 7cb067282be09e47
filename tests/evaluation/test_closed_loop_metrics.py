"""Closed-loop metrics (``study.closed_loop``) on constructed slot sequences with known answers.

Every record is built from the contract types: a UAV at a known BS direction, beam decisions with the
phase, hit and beam count of the sequence, an MSI with a known angle error in TRACK slots (and a much
larger one elsewhere, so that a slot outside TRACK that leaked into the RMSE would show), resources from
``ccisac_bs.resources.slot_resources`` (the paper numerology).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from ccisac_bringup.engine.records import SlotRecord
from ccisac_bringup.study.closed_loop import closed_loop_metrics, reacquisition_times_s
from ccisac_bs.resources import slot_resources
from ccisac_msgs_py import frames
from ccisac_msgs_py.types import ESI, MSI, VSI, BeamDecision, Method, Phase, ScanStage, UAVTruth

DT = 0.1  # frame period [s]
T0 = 1_700_000_000 * 10**9
TH, PH = math.radians(125.0), math.radians(40.0)
TRACK_ERR = (math.radians(0.5), math.radians(-0.2))  # MSI - truth in TRACK slots
OTHER_ERR = (math.radians(3.0), math.radians(3.0))  # elsewhere


def rec(k: int, phase: Phase, hit: bool, beams: int, *, in_view: bool = True, vsi: bool = True, flight: int = 0,
        theta: float = TH, fallback: bool = False, esi: bool | None = None, err=None) -> SlotRecord:
    stamp = T0 + flight * 10**12 + int(round(k * DT * 1e9))
    pos = tuple(float(c) for c in frames.bs_polar_to_enu(theta, PH, 150.0))
    truth = UAVTruth(stamp, pos, (1.0, 0.0, 0.0), in_view=in_view, box_xywh=(0.5, 0.5, 0.05, 0.05) if in_view
                     else (0.0, 0.0, 0.0, 0.0), visible_fraction=1.0 if in_view else 0.0, flight_id=flight,
                     frame_index=k)
    d = err or (TRACK_ERR if phase is Phase.TRACK else OTHER_ERR)
    valid = phase is not Phase.IDLE
    msi = MSI(stamp, valid, Method.MMFE, ((theta + d[0]) % (2 * math.pi)) if valid else 0.0,
              PH + d[1] if valid else 0.0, fallback)
    esi_valid = hit if esi is None else esi
    e = ESI(stamp, esi_valid, (theta + math.radians(0.1)) % (2 * math.pi) if esi_valid else 0.0,
            PH - math.radians(0.1) if esi_valid else 0.0, 0.0, 150.0 if esi_valid else 0.0, 20.0 if esi_valid else 0.0)
    stage = (ScanStage.HIERARCHICAL if beams > 25 else ScanStage.I1) if hit else ScanStage.NONE
    beam = BeamDecision(stamp, 4, 5, 7, beams, phase, hit, stage)
    return SlotRecord(stamp, k, truth, VSI(stamp, True, theta, PH, 0.9) if vsi else None, e, msi, beam,
                      slot_resources(beams, stamp))


def t_comm(beams) -> float:
    return float(np.mean([max(0, 70 - 4 * b) / 15.0 for b in beams]))


#: (phase, hit, beams, in_view, vsi) of the reference flight.
SEQUENCE = [
    (Phase.IDLE, False, 0, False, False),  # 0 out of view
    (Phase.SEARCH, True, 3, True, True),  # 1 enters the view, found: reacquired in 1 period
    (Phase.TRACK, True, 1, True, True),  # 2
    (Phase.TRACK, True, 2, True, True),  # 3
    (Phase.TRACK, False, 30, True, True),  # 4 loss
    (Phase.LOST, False, 25, True, False),  # 5 Echo-only re-scan, vision gap
    (Phase.SEARCH, True, 5, True, True),  # 6 found: reacquired 3 periods after the loss slot began
    (Phase.TRACK, True, 1, True, True),  # 7
    (Phase.TRACK, False, 28, True, True),  # 8 loss
    (Phase.LOST, False, 25, True, False),  # 9 still open at the end of the flight
]


def sequence(flight: int = 0, seq=SEQUENCE):
    return [rec(k, p, h, b, in_view=v, vsi=s, flight=flight) for k, (p, h, b, v, s) in enumerate(seq)]


def test_a_constructed_flight_gives_the_known_answers():
    m = closed_loop_metrics(sequence(), DT)
    assert m["search_beams"] == pytest.approx(4.0)
    assert m["track_beams"] == pytest.approx((1 + 2 + 30 + 1 + 28) / 5)
    assert m["lost_beams"] == pytest.approx(25.0)
    assert m["beams_per_slot"] == pytest.approx(sum(s[2] for s in SEQUENCE) / 10)
    assert m["track_fraction"] == pytest.approx(0.5) and m["hit_fraction"] == pytest.approx(0.5)
    assert m["phase_fraction"] == pytest.approx({"idle": 0.1, "search": 0.2, "track": 0.5, "lost": 0.2})
    assert m["duration_s"] == pytest.approx(1.0)  # stamp span 0.9 s + one frame period
    assert m["losses_per_min"] == pytest.approx(2 / (1.0 / 60.0))
    assert m["reacquire_ms_p50"] == pytest.approx(200.0)  # of 100 and 300 ms
    assert m["reacquire_ms_p95"] == pytest.approx(100.0 + 0.95 * 200.0)
    assert m["rmse_deg"]["n"] == 5
    assert m["rmse_deg"]["az"] == pytest.approx(0.5, abs=1e-9) and m["rmse_deg"]["el"] == pytest.approx(0.2, abs=1e-9)
    assert m["esi_rmse_deg"]["n"] == 5 and m["esi_rmse_deg"]["az"] == pytest.approx(0.1, abs=1e-9)
    assert m["t_comm_ms"] == pytest.approx(t_comm([s[2] for s in SEQUENCE]))
    assert m["t_sens_ms"] == pytest.approx(np.mean([4 * s[2] / 15 for s in SEQUENCE]))
    assert m["vision_gap_fraction"] == pytest.approx(0.3) and m["fallback_fraction"] == 0.0
    c = m["counts"]
    assert c == {"slots": 10, "flights": 1, "idle_slots": 1, "search_slots": 2, "track_slots": 5, "lost_slots": 2,
                 "hits": 5, "losses": 2, "hierarchical_slots": 0, "vision_gap_slots": 3, "fallback_slots": 0,
                 "in_view_slots": 9, "track_slots_in_fov": 5, "reacquisitions": 2, "reacquire_unresolved": 1}
    assert m["rmse_deg_fov"] == m["rmse_deg"]  # 125 / 40 deg: inside the FoV window
    json.dumps(m, allow_nan=False)


def test_reacquisition_starts_at_a_loss_or_an_entry_and_ends_at_the_next_hit():
    times, open_ = reacquisition_times_s(sequence(), DT)
    assert times == pytest.approx([0.1, 0.3]) and open_ == 1
    # a loss re-found by the next (LOST) slot: two periods
    seq = [(Phase.TRACK, True, 1, True, True), (Phase.TRACK, False, 30, True, True), (Phase.LOST, True, 2, True, False),
           (Phase.TRACK, True, 1, True, True)]
    assert reacquisition_times_s(sequence(seq=seq), DT) == (pytest.approx([0.2]), 0)
    # entering the view while tracked (echo tracking outside the camera) starts nothing
    seq = [(Phase.TRACK, True, 1, False, False), (Phase.TRACK, True, 1, True, True)]
    assert reacquisition_times_s(sequence(seq=seq), DT) == ([], 0)
    # an entry into the view while a loss is open does not restart it (twice here)
    seq = [(Phase.TRACK, False, 30, False, False), (Phase.IDLE, False, 0, False, False),
           (Phase.SEARCH, False, 20, True, True), (Phase.SEARCH, True, 4, True, True),
           (Phase.TRACK, False, 30, False, False), (Phase.IDLE, False, 0, False, False),
           (Phase.SEARCH, True, 1, True, True)]
    times, open_ = reacquisition_times_s(sequence(seq=seq), DT)
    assert times == pytest.approx([0.4, 0.3]) and open_ == 0


def test_never_in_track():
    seq = [(Phase.SEARCH, False, 20, True, True)] * 4 + [(Phase.IDLE, False, 0, True, False)] * 2
    m = closed_loop_metrics(sequence(seq=seq), DT)
    assert m["track_fraction"] == 0.0 and m["hit_fraction"] == 0.0 and m["track_beams"] is None
    assert m["search_beams"] == 20.0 and m["losses_per_min"] == 0.0 and m["fallback_fraction"] is None
    assert m["reacquire_ms_p50"] is None and m["reacquire_ms_p95"] is None
    assert m["counts"]["reacquisitions"] == 0 and m["counts"]["reacquire_unresolved"] == 1  # in view from the start
    assert m["rmse_deg"] == {"az": None, "el": None, "n": 0}
    json.dumps(m, allow_nan=False)


def test_always_in_track():
    seq = [(Phase.TRACK, True, 1, True, True)] * 8
    m = closed_loop_metrics(sequence(seq=seq), DT)
    assert m["track_fraction"] == 1.0 and m["track_beams"] == 1.0 and m["search_beams"] is None
    assert m["losses_per_min"] == 0.0 and m["counts"]["reacquisitions"] == 0
    assert m["reacquire_ms_p50"] is None and m["rmse_deg"]["n"] == 8
    assert m["t_comm_ms"] == pytest.approx(66 / 15)
    json.dumps(m, allow_nan=False)


def test_empty():
    m = closed_loop_metrics([], DT)
    assert m["counts"]["slots"] == 0 and m["counts"]["flights"] == 0 and m["duration_s"] == 0.0
    for k in ("search_beams", "track_beams", "track_fraction", "losses_per_min", "reacquire_ms_p50", "t_comm_ms"):
        assert m[k] is None, k
    assert m["rmse_deg"]["az"] is None
    json.dumps(m, allow_nan=False)


def test_flights_are_separate_and_the_azimuth_wraps():
    a = [rec(0, Phase.TRACK, True, 1, theta=math.radians(359.8)), rec(1, Phase.TRACK, False, 30)]
    b = [rec(0, Phase.SEARCH, True, 2, flight=1), rec(1, Phase.TRACK, True, 1, flight=1, fallback=True)]
    m = closed_loop_metrics(a + b, DT)
    assert m["counts"]["flights"] == 2 and m["duration_s"] == pytest.approx(0.4)
    assert m["counts"]["reacquisitions"] == 1 and m["counts"]["reacquire_unresolved"] == 1
    assert m["reacquire_ms_p50"] == pytest.approx(100.0)
    assert m["rmse_deg"]["az"] == pytest.approx(0.5, abs=1e-9)  # 359.8 + 0.5 deg wraps to 0.3 deg
    assert m["fallback_fraction"] == pytest.approx(1 / 3) and m["counts"]["fallback_slots"] == 1


def test_the_fov_rmse_leaves_out_the_track_slots_outside_the_fov_window():
    inside = [rec(k, Phase.TRACK, True, 1) for k in range(3)]
    outside = rec(3, Phase.TRACK, True, 1, theta=math.radians(200.0), err=OTHER_ERR)  # FoV window: 110 .. 150 deg
    m = closed_loop_metrics(inside + [outside], DT)
    assert m["rmse_deg"]["n"] == 4 and m["rmse_deg_fov"]["n"] == 3 and m["counts"]["track_slots_in_fov"] == 3
    assert m["rmse_deg_fov"]["az"] == pytest.approx(0.5, abs=1e-9)
    assert m["rmse_deg"]["az"] == pytest.approx(math.sqrt((3 * 0.5**2 + 3.0**2) / 4), abs=1e-9)


def test_a_bad_frame_period_is_refused():
    for bad in (0.0, -0.1, math.nan):
        with pytest.raises(ValueError, match="frame_period_s"):
            closed_loop_metrics([], bad)


# --- ccisac-paper's closed loop: the cases' parameters, hierarchical-only, the aggregation, the engine ------------

def test_every_case_maps_to_the_engines_parameters():
    from ccisac_bringup.study import paper

    t = 0.5 / 30
    p = {n: paper.case_parameters(paper.parse_case(n), t) for n in paper.ALL_CASES}
    assert p["snr0"] == {"echo.snr_db": 0.0, "echo_loss_rate": 0.0, "sync_offset_mode": "none", "sync_offset_max_s": t}
    assert p["snr-2"]["echo.snr_db"] == -2.0 and p["snr-1"]["echo.snr_db"] == -1.0
    assert (p["few_lost"]["echo_loss_rate"], p["many_lost"]["echo_loss_rate"]) == (0.2, 0.9)
    assert [p[f"offset_{m}"]["sync_offset_mode"] for m in ("delay", "random", "advance")] == ["delay", "random",
                                                                                              "advance"]
    # one BS stream per (flight, level, SNR): the loss and offset cases share snr0's, the methods too
    s = lambda c, f=3, lv=4: paper.closed_loop_seed(0, f, lv, p[c])  # noqa: E731
    assert s("snr0") == s("many_lost") == s("offset_delay") != s("snr-1")
    assert s("snr0") != s("snr0", f=7) and s("snr0") != s("snr0", lv=5) and 0 <= s("snr0") < 2**31
    o = paper.engine_overrides(p["few_lost"], 5, "kf", 11, 80, 0.1)
    assert o["bs_node"]["codebook.level"] == 5 and o["bs_node"]["method"] == "kf" and o["bs_node"]["seed"] == 11
    assert o["bs_node"]["echo_loss_rate"] == 0.2
    assert o["bs_node"]["latency_ms"] == paper.load_config()["closed_loop_latency_ms"]
    assert "method" not in paper.engine_overrides(p["snr0"], 5, paper.HIERARCHICAL_ONLY, 11, 80, 0.1)["bs_node"]
    assert "scan_mode" not in o["bs_node"]  # bs_node.yaml's default: the paper's I1 -> I4 scan
    post = paper.engine_overrides(p["snr0"], 5, paper.POSTERIOR_METHOD, 11, 80, 0.1)["bs_node"]
    assert (post["method"], post["scan_mode"]) == ("mmfe", "posterior") and post["seed"] == 11


def test_mmfe_posterior_runs_the_engine_with_the_posterior_scan():
    from ccisac_bringup.engine import closed_loop as engine
    from ccisac_bringup.study import paper

    p = paper.case_parameters(paper.parse_case("snr0"), 0.5 / 30)
    for method, mode in (("mmfe", "diffusive"), (paper.POSTERIOR_METHOD, "posterior")):
        loop = engine.ClosedLoop(engine.engine_parameters(paper.engine_overrides(p, 4, method, 0, 12, 0.1)))
        assert loop.bs.tracker.cfg.scan_mode == mode and loop.bs.method.cli_name == "mmfe"
        assert (loop.bs.tracker.posteriors is None) == (mode == "diffusive")


def test_hierarchical_only_searches_every_slot_and_tracks_while_it_finds():
    from ccisac_bringup.study.paper import HierarchicalOnlyTracker
    from ccisac_bs.codebook import Beam
    from ccisac_bs.scanning import geometric_illuminator

    tr = HierarchicalOnlyTracker(4)
    target = Beam.from_angles(TH, PH, 4)
    on = geometric_illuminator(*(float(x) for x in frames.spatial_frequencies(TH, PH)))
    off = lambda beam: False  # noqa: E731
    truths = [rec(k, Phase.TRACK, True, 1).truth for k in range(4)]
    out = [tr.step(u.stamp_ns, None, ill) for u, ill in zip(truths, (on, on, off, on))]
    assert [o.beam.phase for o in out] == [Phase.SEARCH, Phase.TRACK, Phase.TRACK, Phase.SEARCH]
    assert [o.beam.hit for o in out] == [True, True, False, True]
    assert (out[0].beam.m_h, out[0].beam.m_v) == (target.m_h, target.m_v)
    assert out[0].beam.stage is ScanStage.HIERARCHICAL
    assert all(not o.msi.valid for o in out) and out[2].beam.stage is ScanStage.NONE
    assert 4 <= out[0].beam.beams_scanned <= 4 * 4 and out[2].beam.beams_scanned == 4  # a miss stops at the root
    assert out[0].resources.beams == out[0].beam.beams_scanned
    m = closed_loop_metrics([SlotRecord(u.stamp_ns, k, u, None, o.esi, o.msi, o.beam, o.resources)
                             for k, (u, o) in enumerate(zip(truths, out))], DT)
    # entering the view, found at once (100 ms); lost in slot 2, found by slot 3's search (200 ms)
    assert m["counts"]["losses"] == 1 and m["rmse_deg"]["n"] == 0 and m["reacquire_ms_p50"] == pytest.approx(150.0)
    assert m["counts"]["hierarchical_slots"] == 3 and m["search_beams"] == pytest.approx(
        (out[0].beam.beams_scanned + out[3].beam.beams_scanned) / 2)


def test_the_aggregation_orders_levels_and_methods():
    from ccisac_bringup.study import paper

    one = closed_loop_metrics(sequence(), DT)
    cells = [("snr0", "s6", {"kf": one, "hierarchical-only": one, "mmfe": one}), ("snr-1", "s2", {"mmfe": one}),
             ("snr0", "s2", {"vision-only": one})]
    res = paper.closed_loop_results(cells)
    assert list(res) == ["snr0", "snr-1"] and list(res["snr0"]) == ["s2", "s6"]
    assert list(res["snr0"]["s6"]) == ["kf", "mmfe", "hierarchical-only"]
    assert paper.CLOSED_LOOP_METHODS == ("vision-only", "echo-only", "kf", "mmfe", "mmfe-nofuse", "hierarchical-only",
                                         "mmfe-posterior")


def test_the_report_puts_the_closed_loop_beside_the_protocol():
    from ccisac_bringup.study import paper
    from ccisac_bringup.study.report import closed_loop_section, closed_loop_text

    c = closed_loop_metrics(sequence(), DT)
    proto = {"tracking_overhead": {"mmfe": {"s4": 1.24}}, "steering_overhead": {"s4": {"v2eda": 3.5,
                                                                                       "hierarchical": 10.0}},
             "rmse_deg": {"mmfe": {"az": 0.25, "el": 0.1}}, "comm_time_ms": {"s4": {"tracking_mmfe": {
                 "paper": {"t_comm_ms": 4.3}}}}}
    cl = {"s4": {"mmfe": c, "hierarchical-only": c}}
    lines = closed_loop_section(proto, cl)
    row = next(x for x in lines if x.startswith("| 4 | mmfe |"))
    assert "| 10 | 0.500 | 120.0 | 200 / 290 | 4.00 (3.50) | 12.40 (1.24) | 0.500 / 0.200 (0.250 / 0.100) |" in row
    assert "(4.300)" in row
    # mmfe-posterior: MMFE's RMSE, the posterior-ordered steering and tracking of the protocol
    post = {**proto, "tracking_overhead_posterior": {"mmfe": {"s4": 1.11}},
            "steering_overhead": {"s4": {"v2eda": 3.5, "v2eda_posterior": 2.5, "hierarchical": 10.0}}}
    prow = next(x for x in closed_loop_section(post, {"s4": {"mmfe-posterior": c}})
                if x.startswith("| 4 | mmfe-posterior |"))
    assert "| 4.00 (2.50) | 12.40 (1.11) | 0.500 / 0.200 (0.250 / 0.100) |" in prow
    hrow = next(x for x in lines if x.startswith("| 4 | hierarchical-only |"))
    assert "4.00 (–)" in hrow and "12.40 (10.00)" in hrow
    txt = closed_loop_text(proto, cl, "W")
    assert "scans 1.24 .. 10.00 times" in txt and "2.00 times the protocol's" in txt and "over W" in txt
    report = paper.closed_loop_report({"snr0": {**proto, "closed_loop": cl}},
                                      {"closed_loop": {"flights": [3], "runs": 2, "frame_period_s": 0.1,
                                                       "latency_ms": 0.0}})
    assert report[0] == "## H. Closed loop beside the paper's protocol" and "### `snr0`" in report
    assert "held-out flight 3 (2 runs)" in report[2] and "100 ms apart" in report[2]


@pytest.fixture(scope="module")
def engine_job():
    """A (case, level) job of ccisac-paper on 12 frames of flight 3, VSI = truth + 0.3 deg, through the engine."""
    from types import SimpleNamespace

    from ccisac_bringup.study import paper

    n = 12
    truths = paper.flight_truths(3, np.arange(n), 0, 3)
    th = np.array([u.theta_rad for u in truths]) + math.radians(0.3)
    ph = np.array([u.phi_rad for u in truths])
    table = SimpleNamespace(det_valid=np.ones(n, bool), box=np.tile([0.5, 0.5, 0.05, 0.05], (n, 1)),
                            score=np.full(n, 0.9), vsi=np.stack([th, ph], 1), vsi_valid=np.r_[np.ones(n - 2, bool),
                                                                                             False, False])
    frames_ = paper.closed_loop_frames(truths, table)
    case = paper.parse_case("few_lost")
    job = {"kind": "closed_loop", "case": case.name, "case_params": paper.case_parameters(case, 0.5 / 30),
           "level": 3, "methods": ("kf", "mmfe", "hierarchical-only"), "frames": {3: frames_}, "seed": 0,
           "frame_period_s": 0.1}
    return job, paper._run_job(job), truths


def test_a_closed_loop_job_runs_the_engine_on_the_given_frames(engine_job):
    from ccisac_bringup.study import paper

    job, (case, key, out), truths = engine_job
    assert (case, key, list(out)) == ("few_lost", "s3", ["kf", "mmfe", "hierarchical-only"])
    for m in out.values():
        assert m["counts"]["slots"] == 12 and m["counts"]["vision_gap_slots"] == 2
        assert m["frame_period_s"] == 0.1 and m["duration_s"] == pytest.approx(1.2)
        json.dumps(m, allow_nan=False)
    assert out["kf"]["counts"]["search_slots"] >= 1 and out["hierarchical-only"]["rmse_deg"]["n"] == 0
    recs = paper.run_closed_loop(job["frames"][3], job["case_params"], 3, "kf",
                                 paper.closed_loop_seed(0, 3, 3, job["case_params"]), 0.1)
    assert [r.stamp_ns for r in recs] == [u.stamp_ns for u in truths] and all(r.beam.level == 3 for r in recs)
    assert recs[0].vsi == job["frames"][3][1][0] and recs[0].truth == truths[0]
    assert recs[0].beam.phase is Phase.SEARCH and recs[-1].vsi.valid is False
    assert paper._run_job(job) == engine_job[1]  # seeded: the same numbers again


def test_the_cases_text_counts_the_orderings_of_both_protocols():
    from ccisac_bringup.study import paper

    def cell(mm, eo, kf):
        return {k: {"rmse_deg_fov": {"az": v}, "track_beams": v} for k, v in (("mmfe", mm), ("echo-only", eo),
                                                                                 ("kf", kf))}

    proto = {"rmse_deg": {"mmfe": {"az": 0.1}, "echo-only": {"az": 0.2}, "kf": {"az": 0.3}}}
    res = {"snr0": {**proto, "closed_loop": {"s2": cell(1, 2, 3), "s4": cell(3, 2, 1)}}}
    txt = paper.closed_loop_cases_text(res)
    assert "holds in 1 of 2 (case, level) cells of the closed loop" in txt and "in 2 of 2 of the paper's" in txt
    assert "the same ordering holds in 1 of 2 cells" in txt
