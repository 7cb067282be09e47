"""``ccisac_msgs_py.timing`` (clocks, the stamp join) and the deadline-timer arithmetic of node_runtime:
on a fake clock, no DDS, no sleeps."""

from __future__ import annotations

import subprocess
import sys

import pytest

from ccisac_msgs_py.node_runtime import IDLE_TIMER_S, MIN_TIMER_S, DeadlineTimer, deadline_period_ns
from ccisac_msgs_py.timing import NS_PER_S, Clock, FakeClock, MonotonicClock, StampJoin, WallClock, seconds_to_ns

MS = 1_000_000  # ns


def test_seconds_to_ns_rounds_to_the_nearest_nanosecond():
    assert seconds_to_ns(1.0) == NS_PER_S and seconds_to_ns(0.0005) == 500_000 and seconds_to_ns(1e-10) == 0
    assert seconds_to_ns(0.1) == 100_000_000  # not 99_999_999 (0.1 * 1e9 truncated)


def test_fake_clock_moves_only_when_told():
    c = FakeClock(10)
    assert c.now_ns() == 10 == c.now_ns()
    assert c.advance(0.5) == 10 + NS_PER_S // 2 == c.now_ns()
    c.set(3)
    assert c.now_ns() == 3
    with pytest.raises(ValueError, match="seconds >= 0"):
        c.advance(-1.0)


def test_real_clocks_are_clocks_and_monotonic_does_not_go_back():
    m = MonotonicClock()
    a, b = m.now_ns(), m.now_ns()
    assert b >= a
    assert WallClock().now_ns() > 1_600_000_000 * NS_PER_S  # after 2020: the epoch clock of the stamps
    assert all(isinstance(c, Clock) for c in (m, WallClock(), FakeClock()))


def test_the_cores_import_no_rclpy():
    mods = ["ccisac_msgs_py.timing", "ccisac_msgs_py.faults", "ccisac_bs.slots", "ccisac_bs.bs_faults",
            "ccisac_camera.frame_pipeline"]
    code = f"import sys\nfor m in {mods!r}: __import__(m)\nassert 'rclpy' not in sys.modules, 'rclpy imported'"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr


# --- the stamp join --------------------------------------------------------------------------------

def join(clock=None, **kw):
    kw.setdefault("capacity", 8)
    return StampJoin(("a", "b"), clock=clock or FakeClock(), **kw)


def test_a_frame_leaves_the_join_when_all_its_parts_are_here_in_part_order():
    j = join()
    assert j.add("b", 5, "B5") is None and j.add("a", 7, "A7") is None
    assert len(j) == 2 and 5 in j and j.has("b", 5) and not j.has("a", 5)
    assert j.add("a", 5, "A5") == ("A5", "B5")
    assert 5 not in j and j.released_ns == 5 and len(j) == 1


def test_a_part_given_twice_replaces_the_first_and_keeps_its_arrival():
    clock = FakeClock()
    j = join(clock, wait_s=0.1)
    j.add("a", 1, "first")
    clock.advance(0.05)
    j.add("a", 1, "second")
    assert j.get(1) == {"a": "second"} and j.deadline(1) == seconds_to_ns(0.1)


def test_unknown_parts_and_bad_configurations_are_refused():
    with pytest.raises(KeyError, match="unknown part"):
        join().add("c", 1, None)
    with pytest.raises(ValueError, match="distinct"):
        StampJoin(("a", "a"), 4, FakeClock())
    with pytest.raises(ValueError, match="capacity"):
        StampJoin(("a",), 0, FakeClock())
    with pytest.raises(ValueError, match="wait_s"):
        StampJoin(("a",), 4, FakeClock(), wait_s=-1.0)
    with pytest.raises(ValueError, match="deadline parts"):
        StampJoin(("a",), 4, FakeClock(), wait_s=1.0, deadline_parts=("z",))


def test_each_part_is_bounded_and_the_oldest_stamps_go_first_counted():
    dropped = []
    j = join(capacity=2, on_overflow=lambda part, stamp: dropped.append((part, stamp)))
    for s in (3, 1, 2):
        j.add("a", s, s)
    assert dropped == [("a", 1)] and j.overflows == {"a": 1} and j.oldest("a") == 2
    j.add("b", 9, 9)  # the other part has its own bound
    assert j.count("b") == 1 and j.overflows["b"] == 0
    j.add("b", 2, "b2")  # completes 2 ...
    j.add("b", 8, 8)
    j.add("b", 7, 7)  # ... and the b of 7 is now the oldest of three b's
    assert dropped[-1] == ("b", 7) and not j.has("b", 7) and 7 not in j


def test_a_part_dropped_by_the_bound_takes_an_empty_entry_with_it_but_not_the_other_part():
    j = join(capacity=1)
    j.add("a", 1, "a1")
    j.add("b", 4, "b4")
    j.add("a", 2, "a2")  # drops the a of 1 (the entry goes), the b of 4 stays
    assert 1 not in j and j.has("b", 4) and j.has("a", 2)


def test_deadlines_come_from_the_deadline_parts_only():
    clock = FakeClock(1000 * MS)
    j = join(clock, wait_s=0.05, deadline_parts=("a",))
    j.add("b", 1, "b1")  # a b alone never expires: no deadline
    assert j.deadline(1) is None and j.next_deadline() is None
    clock.advance(0.01)
    j.add("a", 2, "a2")
    assert j.deadline(2) == 1060 * MS == j.next_deadline()
    clock.advance(0.049)
    assert j.expired() == []
    clock.advance(0.001)
    assert j.expired() == [(2, {"a": "a2"})] and j.released_ns == 2
    assert j.next_deadline() is None and 1 in j  # the lone b is still there


def test_expired_pops_every_due_entry_in_stamp_order():
    clock = FakeClock()
    j = join(clock, wait_s=0.1)  # every part starts the wait
    j.add("a", 30, 1)
    clock.advance(0.02)
    j.add("b", 10, 2)
    clock.advance(0.02)
    j.add("a", 20, 3)
    assert j.next_deadline() == 100 * MS  # the first arrival's
    assert [s for s, _ in j.expired(now_ns=150 * MS)] == [10, 20, 30]
    assert j.released_ns == 30 and len(j) == 0


def test_without_wait_s_nothing_expires():
    clock = FakeClock()
    j = join(clock)
    j.add("a", 1, 1)
    clock.advance(1e6)
    assert j.next_deadline() is None and j.expired() == [] and 1 in j


def test_released_stamps_make_input_stale():
    j = join()
    assert not j.is_stale(0) and j.released_ns is None
    j.release(10)
    j.release(5)  # the newest stays
    assert j.released_ns == 10 and j.is_stale(10) and j.is_stale(3) and not j.is_stale(11)
    j.add("a", 4, "late")  # the join does not refuse it: staleness is the caller's policy
    assert j.pop(4) == {"a": "late"} and j.released_ns == 10


def test_prune_drops_parts_too_old_to_pair_relative_to_the_newest_of_their_part():
    j = join()
    for s in (0, 500, 1500, 2000):
        j.add("a", s * MS, s)
    j.add("b", 100 * MS, "b")  # the newest (and only) b: stays
    assert j.prune(1000 * MS) == 2  # a's older than 2000 - 1000 ms
    assert (j.oldest("a"), j.newest("a")) == (1500 * MS, 2000 * MS) and j.has("b", 100 * MS)
    assert j.prune(1000 * MS) == 0


def test_oldest_and_newest_by_part():
    j = join()
    assert j.oldest() is None and j.newest("a") is None
    j.add("a", 5, 0)
    j.add("b", 9, 0)
    j.add("a", 2, 0)
    assert (j.oldest(), j.newest(), j.oldest("b"), j.newest("a")) == (2, 9, 9, 5)


# --- the deadline timer ----------------------------------------------------------------------------

def test_deadline_period_arithmetic():
    now = 10 * NS_PER_S
    assert deadline_period_ns(None, now) == seconds_to_ns(IDLE_TIMER_S)  # nothing waits: the idle period
    assert deadline_period_ns(now + 30 * MS, now) == 30 * MS  # fires at the deadline
    assert deadline_period_ns(now + 1, now) == seconds_to_ns(MIN_TIMER_S)  # never shorter than MIN_TIMER_S
    assert deadline_period_ns(now - NS_PER_S, now) == seconds_to_ns(MIN_TIMER_S)  # already due: at once


class FakeTimer:
    def __init__(self, period_s, callback):
        self.timer_period_ns, self.callback, self.resets, self.cancelled = seconds_to_ns(period_s), callback, 0, False

    def reset(self):
        self.resets += 1

    def cancel(self):  # never called: a cancel can race the executor (node_runtime.IDLE_TIMER_S)
        self.cancelled = True


class FakeNode:
    def __init__(self):
        self.timers = []

    def create_timer(self, period_s, callback):
        self.timers.append(FakeTimer(period_s, callback))
        return self.timers[-1]


def test_deadline_timer_is_one_timer_re_armed_never_cancelled():
    node, calls = FakeNode(), []
    t = DeadlineTimer(node, lambda: calls.append(1))
    assert len(node.timers) == 1 and node.timers[0].timer_period_ns == seconds_to_ns(IDLE_TIMER_S)
    clock = FakeClock(NS_PER_S)
    t.arm(clock.now_ns() + 40 * MS, clock.now_ns())
    assert node.timers[0].timer_period_ns == 40 * MS and node.timers[0].resets == 1
    t.arm(None, clock.now_ns())
    assert node.timers[0].timer_period_ns == seconds_to_ns(IDLE_TIMER_S) and node.timers[0].resets == 2
    assert len(node.timers) == 1 and not node.timers[0].cancelled
    node.timers[0].callback()
    assert calls == [1]
