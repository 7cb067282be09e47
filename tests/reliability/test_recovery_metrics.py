"""ccisac_bringup.study.recovery and ccisac_msgs_py.faults on constructed inputs with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ccisac_bringup.study import recovery
from ccisac_bringup.study.recovery import FaultWindow, Slots
from ccisac_msgs_py import faults

pytestmark = pytest.mark.reliability

IDLE, SEARCH, TRACK, LOST = 0, 1, 2, 3
MS = 1_000_000  # ns


def slots_100ms(phases, hits, beams, in_fov=None):
    n = len(phases)
    return Slots.from_lists([k * 100 * MS for k in range(n)], phases, hits, beams, in_fov)


def test_a_held_track_reacquires_in_zero_slots():
    s = slots_100ms([TRACK] * 10, [True] * 10, [1] * 10)
    r = recovery.window_recovery(s, FaultWindow("echo_loss_burst", 200 * MS, 500 * MS))
    assert r["frames"] == 3 and r["decided"] == 3 and r["track_continuity"] == 1.0
    assert r["reacquired"] and r["reacquire_slots"] == 0 and r["reacquire_s"] == 0.0
    assert r["beams_in_recovery"] == 1 and r["first_slot_after_s"] == 0.0


def test_lost_track_reacquires_after_search_with_known_slots_time_and_beams():
    # slots 0-2 track, 3-5 (window 300..600 ms) lost/idle, 6 lost miss, 7 search miss, 8 search hit, 9 track
    phases = [TRACK, TRACK, TRACK, LOST, IDLE, IDLE, LOST, SEARCH, SEARCH, TRACK]
    hits = [True, True, True, False, False, False, False, False, True, True]
    beams = [1, 1, 1, 3, 0, 0, 2, 10, 4, 1]
    s = slots_100ms(phases, hits, beams)
    r = recovery.window_recovery(s, FaultWindow("camera_blackout", 300 * MS, 600 * MS))
    assert r["track_continuity"] == 0.0 and r["beams_in_window"] == 3
    assert r["reacquire_slots"] == 2  # slots 6 and 7 before the hit at slot 8
    assert math.isclose(r["reacquire_s"], 0.2) and r["beams_in_recovery"] == 2 + 10 + 4
    m = recovery.recovery_metrics(s, [FaultWindow("camera_blackout", 300 * MS, 600 * MS)])
    assert m["by_kind"]["camera_blackout"]["reacquire_slots"] == {"max": 2.0, "median": 2.0}
    assert m["baseline"]["slots"] == 7 and math.isclose(m["baseline"]["track_fraction"], 4 / 7)


def test_out_of_fov_slots_are_not_counted_and_never_reacquired_is_reported():
    phases = [TRACK, TRACK, IDLE, IDLE, IDLE, IDLE]
    s = slots_100ms(phases, [True, True, False, False, False, False], [1, 1, 0, 0, 0, 0],
                    in_fov=[True, True, True, False, True, True])
    r = recovery.window_recovery(s, FaultWindow("snr_step", 100 * MS, 300 * MS))
    assert r["track_continuity"] == 0.5  # slots 1 (track) and 2 (idle)
    assert not r["reacquired"] and r["reacquire_slots"] is None
    assert math.isclose(r["first_slot_after_s"], 0.1)  # slot 3 is out of the FoV window: slot 4 counts


def test_a_kill_gap_shows_as_frames_without_decisions():
    stamps = [0, 100, 200, 600, 700]  # no decisions at 300..500 ms: the node was down
    s = Slots.from_lists([t * MS for t in stamps], [TRACK, TRACK, TRACK, SEARCH, TRACK],
                         [True, True, True, True, True], [1, 1, 1, 5, 1],
                         frame_stamps_ns=[t * 100 * MS for t in range(8)])
    r = recovery.window_recovery(s, FaultWindow("kill.bs_node", 250 * MS, 300 * MS))
    assert r["frames"] == 0 and r["decided"] == 0
    assert math.isclose(r["first_slot_after_s"], 0.3) and r["reacquire_slots"] == 0
    assert r["beams_in_recovery"] == 5


def test_slots_validate_their_inputs():
    with pytest.raises(ValueError, match="phase"):
        Slots(np.zeros(3, np.int64), np.zeros(2), np.zeros(3, bool), np.zeros(3), np.ones(3, bool), np.zeros(0))
    with pytest.raises(ValueError, match="start <= end"):
        FaultWindow("x", 5, 4)


def test_report_lines_name_every_kind():
    s = slots_100ms([TRACK] * 5, [True] * 5, [1] * 5)
    m = recovery.recovery_metrics(s, [FaultWindow("a", 0, 100 * MS), FaultWindow("b", 100 * MS, 200 * MS)])
    text = "\n".join(recovery.report_lines({"by_kind": m["by_kind"], "files": [{"input": "f", **m}]}))
    assert "## Recovery" in text and "| a | 1 | 1 |" in text and "| b |" in text


# --- ccisac_msgs_py.faults ---------------------------------------------------------------------

def test_window_and_step_parsing_and_errors_name_the_input():
    assert faults.parse_windows("p", " 6:7, 2:4 ") == ((2.0, 4.0), (6.0, 7.0))
    assert faults.parse_windows("p", "") == ()
    assert faults.parse_steps("p", "4:-60,6:0") == ((4.0, -60.0), (6.0, 0.0))
    for bad, match in (("2-4", "START:END"), ("4:2", "START < END"), ("1:3,2:4", "overlap"), ("a:3", "number"),
                       ("1:inf", "finite")):
        with pytest.raises(ValueError, match=f"^param 'x'.*{match}"):
            faults.parse_windows("param 'x'", bad)
    with pytest.raises(ValueError, match="increase"):
        faults.parse_steps("s", "5:0,5:1")
    with pytest.raises(ValueError, match="VALUE in"):
        faults.parse_steps("s", "5:300", -200, 100)


def test_schedules_in_flight_time():
    w = faults.parse_windows("w", "2:4")
    assert not faults.in_windows(w, 1.99) and faults.in_windows(w, 2.0) and not faults.in_windows(w, 4.0)
    assert [faults.in_periodic(5.0, 1.0, t) for t in (0.5, 5.5, 6.5, 10.2)] == [False, True, False, True]
    assert faults.periodic_spans(5.0, 1.0, 12.0) == ((5.0, 6.0), (10.0, 11.0))
    steps = faults.parse_steps("s", "4:-60,6:0")
    assert [faults.step_value(steps, t, 0.0) for t in (3.9, 4.0, 5.9, 6.0)] == [0.0, -60.0, -60.0, 0.0]
    assert faults.step_spans(steps, 0.0, 100.0) == ((4.0, 6.0),)
    assert faults.step_spans(faults.parse_steps("s", "4:-60,5:-70"), 0.0, 9.0) == ((4.0, 9.0),)
    clock = faults.FaultClock(0)
    assert clock.t_s(5_000_000_000) == 0.0 and clock.t_s(7_500_000_000) == 2.5
    assert faults.FaultClock(1_000_000_000).t_s(3_000_000_000) == 2.0


def test_diagnostics_round_trip():
    values = {
        **faults.window_keys(faults.CAMERA_BLACKOUT, ((2.0, 4.0),)),
        **faults.step_keys(faults.SNR_STEP, ((4.0, -60.0), (6.0, 0.0)), 0.0),
        **faults.periodic_keys("camera_blackout_periodic", 5.0, 1.0),
        "fault.kill.bs_node.0.start_s": 9.0,
        "fault.kill.bs_node.0.end_s": 9.1,
        "fault.camera_blackout_frames": 15,  # a counter, not a window
        faults.T0_KEY: 123,
    }
    rec = faults.faults_from_diagnostics({k: str(v) for k, v in values.items()}, horizon_s=12.0)
    assert rec.t0_ns == 123
    assert rec.windows == {"camera_blackout": ((2.0, 4.0),), "snr_step": ((4.0, 6.0),),
                           "camera_blackout_periodic": ((5.0, 6.0), (10.0, 11.0)), "kill.bs_node": ((9.0, 9.1),)}


def test_a_non_string_schedule_is_named():
    with pytest.raises(ValueError, match="quote it in YAML"):
        faults.parse_windows("parameter 'fault.occlusion'", 124)  # YAML 1.1: unquoted 2:4 is 124
