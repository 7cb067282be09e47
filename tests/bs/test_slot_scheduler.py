"""bs_node's slot scheduler (``ccisac_bs.slots``) on a fake clock: every slot rule, no DDS, no sleeps."""

from __future__ import annotations

import math
from collections import Counter

import numpy as np
import pytest

from ccisac_bs.slots import Slot, SlotConfig, SlotScheduler
from ccisac_msgs_py import frames
from ccisac_msgs_py.timing import FakeClock, seconds_to_ns
from ccisac_msgs_py.types import VSI, Phase, UAVTruth

FRAME_NS = 33_333_333  # 30 fps
T0_NS = 1_000_000_000  # stamp of frame 0
WAIT_S = 0.1  # bs_node.yaml's vsi_wait_s
LATE_MAX_AGE_S = 0.2  # bs_node.yaml's late_vsi_max_age_s
THETA, PHI, RANGE_M = math.radians(128.0), math.radians(42.0), 100.0


def stamp(k: int) -> int:
    return T0_NS + k * FRAME_NS


def truth(k: int) -> UAVTruth:
    return UAVTruth(stamp(k), tuple(frames.bs_polar_to_enu(THETA, PHI, RANGE_M)), (0.0, 0.0, 0.0))


def vsi(k: int, valid: bool = True) -> VSI:
    return VSI(stamp(k), valid, THETA + 0.01, PHI - 0.01, 0.9) if valid else VSI(stamp(k), False)


class Harness:
    """A scheduler on a fake clock that records the slots it runs; ``phase`` is set by the test."""

    def __init__(self, wait_s=WAIT_S, late_max_age_s=LATE_MAX_AGE_S, buffer=64, phase=Phase.IDLE):
        self.clock = FakeClock(5 * T0_NS)
        self.ran: list[Slot] = []
        self.phase = phase
        self.counters: Counter[str] = Counter()
        self.s = SlotScheduler(SlotConfig(wait_s, late_max_age_s, buffer), self.clock, self.ran.append,
                               lambda: self.phase, self.counters)

    def frames_run(self) -> list[int]:
        return [(x.stamp_ns - T0_NS) // FRAME_NS for x in self.ran]

    def expire(self) -> None:
        """Advance the clock to the next deadline and poll, as the deadline timer does."""
        deadline = self.s.next_deadline()
        assert deadline is not None
        self.clock.set(max(deadline, self.clock.now_ns()))
        self.s.poll()


def test_a_vsi_on_time_runs_its_slot_at_once():
    h = Harness()
    h.s.add_truth(truth(0))
    assert h.ran == [] and h.s.next_deadline() == h.clock.now_ns() + seconds_to_ns(WAIT_S)
    h.clock.advance(0.01)
    h.s.add_vsi(vsi(0))
    assert h.frames_run() == [0] and h.ran[0].vsi == vsi(0) and not h.ran[0].late
    assert h.s.next_deadline() is None and h.s.last_slot_ns == stamp(0) and h.counters == Counter()


def test_a_vsi_before_its_truth_runs_the_slot_when_the_truth_comes():
    h = Harness()
    h.s.add_vsi(vsi(0))
    assert h.ran == [] and h.s.next_deadline() is None  # nothing to wait for without a truth
    h.s.add_truth(truth(0))
    assert h.frames_run() == [0] and h.ran[0].vsi == vsi(0)


def test_without_its_vsi_the_slot_runs_vsi_wait_s_after_its_truth_as_vision_missing():
    h = Harness()
    h.s.add_truth(truth(0))
    arrived = h.clock.now_ns()
    h.clock.advance(WAIT_S - 1e-6)
    h.s.poll()
    assert h.ran == []  # still waiting
    assert h.s.next_deadline() == arrived + seconds_to_ns(WAIT_S)
    h.clock.advance(1e-6)
    h.s.poll()
    assert h.frames_run() == [0] and h.ran[0].vsi is None and h.counters["vsi_missing"] == 1
    h.s.add_vsi(vsi(0))  # ... then it comes: late, kept, no second slot
    assert h.frames_run() == [0] and h.counters["late_vsi"] == 1 and h.s.late_vsi == vsi(0)


def test_a_later_vsi_releases_the_earlier_slots_in_frame_order():
    h = Harness()
    for k in range(3):
        h.s.add_truth(truth(k))
    h.s.add_vsi(vsi(2))
    assert h.frames_run() == [0, 1, 2]
    assert [x.vsi for x in h.ran] == [None, None, vsi(2)] and h.counters["vsi_missing"] == 2


def test_a_vsi_of_a_frame_whose_truth_is_not_here_releases_the_older_slots():
    h = Harness()
    h.s.add_truth(truth(0))
    h.s.add_truth(truth(1))
    h.s.add_vsi(vsi(2))
    assert h.frames_run() == [0, 1] and h.s.next_deadline() is None
    h.s.add_truth(truth(2))  # its VSI was waiting for it
    assert h.frames_run() == [0, 1, 2] and h.ran[2].vsi == vsi(2)


def test_a_truth_older_than_a_waiting_vsi_runs_at_once():
    h = Harness()
    h.s.add_vsi(vsi(1))
    h.s.add_truth(truth(0))  # a later VSI is here: frame 0 waits no longer
    assert h.frames_run() == [0] and h.ran[0].vsi is None


def test_slots_run_in_frame_order_when_truths_come_out_of_order():
    h = Harness()
    h.s.add_truth(truth(1))
    h.clock.advance(0.01)
    h.s.add_truth(truth(0))
    h.expire()
    assert h.frames_run() == [0, 1]


def test_a_slot_waits_for_the_oldest_truth_not_only_for_its_own_deadline():
    h = Harness()
    h.s.add_truth(truth(1))
    h.clock.advance(0.05)
    h.s.add_truth(truth(0))  # arrived later, deadline later: frame 1 (due first) waits for frame 0
    assert h.s.next_deadline() == h.clock.now_ns() + seconds_to_ns(WAIT_S)
    h.clock.advance(0.06)
    h.s.poll()
    assert h.ran == []
    h.expire()
    assert h.frames_run() == [0, 1]


def test_a_valid_vsi_completes_its_slot_also_when_an_invalid_one_is_what_vision_says():
    h = Harness()
    h.s.add_truth(truth(0))
    h.s.add_vsi(vsi(0, valid=False))  # "no detection" is the frame's VSI: the slot runs with it
    assert h.frames_run() == [0] and h.ran[0].vsi == vsi(0, valid=False) and h.counters["vsi_missing"] == 0


@pytest.mark.parametrize(("phase", "used"), [(Phase.IDLE, True), (Phase.LOST, True), (Phase.SEARCH, False),
                                             (Phase.TRACK, False)])
def test_a_late_vsi_steers_a_slot_only_while_no_target_is_known(phase, used):
    h = Harness(phase=phase)
    h.s.add_truth(truth(0))
    h.expire()
    h.s.add_vsi(vsi(0))  # late
    h.s.add_truth(truth(1))
    h.expire()
    assert h.ran[1].vsi == (vsi(0) if used else None) and h.ran[1].late is used
    assert h.counters["late_vsi_used"] == int(used) and h.counters["vsi_missing"] == 2


@pytest.mark.parametrize(("frames_later", "used"), [(1, True), (6, True), (7, False)])
def test_a_late_vsi_is_used_only_up_to_late_vsi_max_age_s(frames_later, used):
    # 0.2 s = 6 frames of 33.3 ms: frame 6 may still search around the late VSI of frame 0, frame 7 not
    h = Harness()
    h.s.add_truth(truth(0))
    h.expire()
    h.s.add_vsi(vsi(0))
    h.s.add_truth(truth(frames_later))
    h.expire()
    assert (h.ran[-1].vsi is not None) is used


def test_late_vsi_max_age_zero_never_uses_a_late_vsi():
    h = Harness(late_max_age_s=0.0)
    h.s.add_truth(truth(0))
    h.expire()
    h.s.add_vsi(vsi(0))
    h.s.add_truth(truth(1))
    h.expire()
    assert h.ran[1].vsi is None and h.counters["late_vsi"] == 1 and h.counters["late_vsi_used"] == 0


def test_only_the_newest_valid_late_vsi_is_kept():
    h = Harness()
    for k in range(3):
        h.s.add_truth(truth(k))
    h.expire()
    assert h.frames_run() == [0, 1, 2]
    h.s.add_vsi(vsi(1))
    h.s.add_vsi(vsi(0))  # older: does not replace the kept one
    h.s.add_vsi(vsi(2, valid=False))  # invalid: nothing to search around
    assert h.s.late_vsi == vsi(1) and h.counters["late_vsi"] == 3


def test_the_phase_is_asked_as_each_slot_is_about_to_run():
    # slot 1 found the target (TRACK): slot 2, released in the same batch, must not search around the late VSI
    h = Harness()
    h.s.add_truth(truth(0))
    h.expire()
    h.s.add_vsi(vsi(0))

    def run(slot):
        h.ran.append(slot)
        h.phase = Phase.TRACK

    h.s.run_slot = run
    h.s.add_truth(truth(1))
    h.s.add_truth(truth(2))
    h.s.add_vsi(vsi(3))
    assert h.frames_run() == [0, 1, 2] and [x.late for x in h.ran[1:]] == [True, False]


def test_truth_overflow_drops_the_oldest_waiting_truth():
    h = Harness(buffer=2)
    for k in range(3):
        h.s.add_truth(truth(k))
    assert h.counters["truth_overflow"] == 1 and h.s.waiting_truths == 2
    h.expire()
    assert h.frames_run() == [1, 2]  # frame 0 never runs


def test_waiting_vsis_are_bounded_too_without_counting_a_truth_overflow():
    h = Harness(buffer=2)
    h.s.add_truth(truth(0))
    h.s.add_vsi(vsi(0))
    for k in (5, 6, 7):  # VSIs of frames whose truths never come
        h.s.add_vsi(vsi(k))
    for k in (5, 6, 7):
        h.s.add_truth(truth(k))
    assert h.frames_run() == [0, 5, 6, 7] and [x.vsi for x in h.ran[1:]] == [None, vsi(6), vsi(7)]
    assert h.counters["truth_overflow"] == 0


def test_a_stale_or_duplicate_truth_is_counted_and_dropped():
    h = Harness()
    h.s.add_truth(truth(1))
    h.s.add_truth(truth(1))  # duplicate of a waiting truth
    assert h.counters["stale_or_duplicate_truth"] == 1
    h.s.add_vsi(vsi(1))
    h.s.add_truth(truth(1))  # its slot ran
    h.s.add_truth(truth(0))  # older than the last slot
    assert h.counters["stale_or_duplicate_truth"] == 3 and h.frames_run() == [1]


def test_the_late_vsi_search_with_the_real_tracker():
    # bs_node's late-VSI scenario, deterministic: the camera lags, every VSI comes after its slot ran.
    # Frame 0: nothing known, no VSI -> IDLE. Frame 1 searches around the late VSI of frame 0 -> found,
    # then the BS tracks on its echoes (Echo-only) although no VSI ever came in time.
    from ccisac_bs.echo import EchoTarget
    from ccisac_bs.models.robust import Predictor
    from ccisac_bs.physics_config import load_physics_config
    from ccisac_bs.radar import EchoSimulator
    from ccisac_bs.tracker import CcIsacTracker, TrackerConfig
    from ccisac_msgs_py.types import Method

    physics = load_physics_config(codebook__level=4)
    sim, rng = EchoSimulator(physics), np.random.default_rng(0)
    tracker = CcIsacTracker(TrackerConfig(level=4, method=Method.MMFE), Predictor.from_weights(Method.MMFE))
    beams = []

    def run(slot):
        target = EchoTarget.from_enu(np.asarray(slot.truth.position_enu_m), slot.truth.velocity_enu_mps)
        beams.append(tracker.step(slot.stamp_ns, slot.vsi, lambda b: sim.dwell(target, b, rng,
                                                                              stamp_ns=slot.stamp_ns)).beam)

    clock = FakeClock()
    s = SlotScheduler(SlotConfig(0.05, LATE_MAX_AGE_S, 64), clock, run, lambda: tracker.phase)
    for k in range(6):
        s.add_truth(truth(k))
        clock.advance(0.3)  # the slot runs without its VSI ...
        s.poll()
        s.add_vsi(vsi(k))  # ... which comes late
        clock.advance(0.05)
    assert [b.phase for b in beams] == [Phase.IDLE, Phase.SEARCH, *[Phase.TRACK] * 4], beams
    assert beams[1].hit and all(b.hit for b in beams[2:])
    assert s.counters["late_vsi"] == 6 and s.counters["late_vsi_used"] == 1 and s.counters["vsi_missing"] == 6
