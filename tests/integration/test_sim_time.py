"""ROS time in the nodes (docs/graph.md, "Clocks"): with ``use_sim_time`` they stamp, wait and time out on the
``/clock`` a test publishes, not on the wall; scene_node's lockstep clock waits for each decision, with a
watchdog. Nodes run as processes (``<venv>/lib/<pkg>/<exe>``), fed by a test node over DDS."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

from ccisac_msgs_py import convert, frames, topics
from ccisac_msgs_py.timing import LOCKSTEP_T0_NS, NS_PER_S, FakeClock, StampJoin, arrival_ns, lockstep_stamp_ns
from ccisac_msgs_py.types import UAVTruth
from ros_harness import Collector, wait_for, wait_for_subscribers

LIB = Path(sys.prefix) / "lib"
MS = 1_000_000


def exe(pkg: str, name: str) -> Path:
    return LIB / pkg / name


class ClockSource:
    """Publishes ``/clock`` (the contract's QoS, as rclpy's time source subscribes)."""

    def __init__(self, node):
        self.pub = node.create_publisher(topics.CLOCK.msg_class, topics.CLOCK.name, topics.CLOCK.qos.to_rclpy())
        self.sent: list[int] = []

    def set(self, t_ns: int) -> None:
        msg = topics.CLOCK.msg_class()
        msg.clock = convert.stamp_to_msg(t_ns)
        self.pub.publish(msg)
        self.sent.append(t_ns)


def diag_stamps(diags: Collector, node: str) -> list[int]:
    """Header stamps [ns] of the /diagnostics arrays of ``node`` received so far (its ROS clock)."""
    return [convert.stamp_from_msg(arr.header.stamp) for arr in list(diags.messages)
            if any(st.name.endswith(node) for st in arr.status)]


def last_counter(diags: Collector, node: str, key: str) -> int:
    values = [int(kv.value) for arr in list(diags.messages) for st in arr.status if st.name.endswith(node)
              for kv in st.values if kv.key == key]
    return values[-1] if values else 0


# --- the cores: arrivals and the lockstep stamps (no DDS) ---------------------------------------------------------

def test_under_simulated_time_an_arrival_never_precedes_its_stamp():
    # A node on /clock can take frame k before the /clock tick of frame k (two topics, no order between them):
    # its wait must count from the frame's instant, not from the previous tick, or it is cut by a frame period.
    wall, sim = FakeClock(5 * NS_PER_S), FakeClock(5 * NS_PER_S, simulated=True)
    assert arrival_ns(wall, 6 * NS_PER_S) == 5 * NS_PER_S  # host time: the arrival is now, whatever the stamp
    assert arrival_ns(sim, 6 * NS_PER_S) == 6 * NS_PER_S and arrival_ns(sim, 4 * NS_PER_S) == 5 * NS_PER_S
    join = StampJoin(("truth", "vsi"), 8, sim, wait_s=0.1, deadline_parts=("truth",))
    join.add("truth", 5_100 * MS, "t")  # frame at 5.1 s taken while the clock still reads 5.0 s
    assert join.deadline(5_100 * MS) == 5_200 * MS
    sim.set(5_100 * MS)  # the tick of the frame: the wait is not over
    assert join.expired() == []
    sim.set(5_200 * MS)
    assert [s for s, _ in join.expired()] == [5_100 * MS]


def test_lockstep_stamps_are_a_function_of_the_frame_alone():
    assert LOCKSTEP_T0_NS > 0  # ROS time 0 means "not set"
    assert [lockstep_stamp_ns(k, 10.0) for k in range(3)] == [NS_PER_S, 1_100 * MS, 1_200 * MS]
    assert lockstep_stamp_ns(30, 30.0) == 2 * NS_PER_S and lockstep_stamp_ns(1, 30.0) == NS_PER_S + 33_333_333


# --- nodes on use_sim_time, fed a /clock by the test ----------------------------------------------------------------

def test_scene_node_stamps_and_ticks_follow_the_published_clock(ros_context, spin, processes):
    from rclpy.node import Node

    src = Node("clock_src", context=ros_context)
    clock = ClockSource(src)
    odom = Collector(src, topics.TRUTH)
    spin(src)
    proc = processes.start(exe("ccisac_camera", "scene_node"), "--ros-args", "-p", "use_sim_time:=true",
                           "-p", "fps:=10.0", "-p", "wait_for_subscribers:=1", "-p", "seed:=5")
    assert wait_for_subscribers(clock.pub, timeout_s=30.0), processes.output(proc)
    assert wait_for(lambda: src.count_subscribers(topics.TRUTH.name) >= 1 and
                    src.count_publishers(topics.TRUTH.name) >= 1, 30.0), processes.output(proc)
    c0 = 1_000 * NS_PER_S  # far from the epoch: a wall-clock stamp could not pass for it
    for i in range(12):  # 1.2 s of simulated time, one tick at a time
        before = len(odom.messages)
        clock.set(c0 + i * 100 * MS)
        # the tick's frame, if it makes one, before the next tick: /clock keeps only the newest tick (depth 1),
        # so ticks sent faster than a loaded scene_node takes them would be skipped, not queued
        wait_for(lambda before=before: len(odom.messages) > before, 2.0)
    got = odom.wait(8, timeout_s=10.0)
    stamps = [convert.stamp_from_msg(m.header.stamp) for m in got]
    assert len(stamps) >= 8, processes.output(proc)
    assert set(stamps) <= set(clock.sent), stamps  # each stamp is a time the clock said, not the wall's
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    n = len(odom.messages)
    time.sleep(0.8)  # the clock stands still: 8 frame periods of wall time and not one tick
    assert len(odom.messages) == n, "scene_node ticked on the wall clock"
    clock.set(c0 + 1_300 * MS)
    assert wait_for(lambda: len(odom.messages) == n + 1, 10.0)
    assert convert.stamp_from_msg(odom.messages[-1].header.stamp) == c0 + 1_300 * MS


def test_bs_node_vsi_deadline_follows_the_published_clock(ros_context, spin, processes):
    from rclpy.node import Node

    src = Node("clock_src", context=ros_context)
    clock = ClockSource(src)
    pub_t = src.create_publisher(topics.TRUTH.msg_class, topics.TRUTH.name, topics.TRUTH.qos.to_rclpy())
    pub_v = src.create_publisher(topics.VSI.msg_class, topics.VSI.name, topics.VSI.qos.to_rclpy())
    beams, diags = Collector(src, topics.BEAM), Collector(src, topics.DIAGNOSTICS_TOPIC)
    spin(src)
    proc = processes.start(exe("ccisac_bs", "bs_node"), "--ros-args", "-p", "use_sim_time:=true",
                           "-p", "vsi_wait_s:=0.1")
    assert wait_for_subscribers(pub_v, timeout_s=30.0), processes.output(proc)
    assert wait_for_subscribers(clock.pub, timeout_s=30.0), processes.output(proc)
    c0 = 2_000 * NS_PER_S
    # the node has the clock once its diagnostics (1 Hz of host time) carry it as their stamp
    assert wait_for(lambda: (clock.set(c0), c0 in diag_stamps(diags, "bs_node"))[1], 20.0, 0.2), \
        processes.output(proc)
    pos = tuple(frames.bs_polar_to_enu(math.radians(128.0), math.radians(42.0), 100.0))
    pub_t.publish(convert.truth_to_msgs(UAVTruth(c0, pos, (0.0, 0.0, 0.0)))[0])  # its VSI never comes
    time.sleep(1.0)  # 10 x vsi_wait_s of wall time: on the wall clock the slot would have run long ago
    clock.set(c0 + 50 * MS)
    time.sleep(0.5)
    assert beams.messages == [], "bs_node's VSI wait ran on the wall clock"
    clock.set(c0 + 100 * MS)  # vsi_wait_s of simulated time after the truth: the slot runs without its VSI
    got = beams.wait(1, timeout_s=10.0)
    assert len(got) == 1 and convert.beam_from_msg(got[0]).stamp_ns == c0, processes.output(proc)
    assert wait_for(lambda: last_counter(diags, "bs_node", "vsi_missing") == 1, 10.0)
    assert all(c0 <= s <= c0 + 100 * MS for s in diag_stamps(diags, "bs_node") if s)  # stamps: the sim clock


# --- scene_node's lockstep clock ---------------------------------------------------------------------------------

class FakeBs:
    """Answers each truth with a beam decision of its stamp (bs_node's role in the lockstep), when ``answer``."""

    def __init__(self, node):
        self.answer = True
        self.pub = node.create_publisher(topics.BEAM.msg_class, topics.BEAM.name, topics.BEAM.qos.to_rclpy())
        self.truths: list[int] = []
        node.create_subscription(topics.TRUTH.msg_class, topics.TRUTH.name, self._on_truth, topics.TRUTH.qos.to_rclpy())

    def _on_truth(self, msg) -> None:
        self.truths.append(convert.stamp_from_msg(msg.header.stamp))
        if self.answer:
            beam = topics.BEAM.msg_class()
            beam.header.stamp = msg.header.stamp
            self.pub.publish(beam)


def start_lockstep_scene(processes, *params: str):
    args = ["--ros-args", "-p", "clock:=lockstep", "-p", "fps:=10.0", "-p", "wait_for_subscribers:=1", "-p", "seed:=5"]
    for p in params:
        args += ["-p", p]
    return processes.start(exe("ccisac_camera", "scene_node"), *args)


def test_lockstep_scene_node_publishes_clock_and_advances_on_each_decision(ros_context, spin, processes):
    from rclpy.node import Node

    node = Node("fake_bs", context=ros_context)
    bs = FakeBs(node)
    ticks: list[int] = []
    node.create_subscription(topics.CLOCK.msg_class, topics.CLOCK.name,
                             lambda m: ticks.append(convert.stamp_from_msg(m.clock)), topics.CLOCK.qos.to_rclpy())
    cam = Collector(node, topics.TRUTH_CAMERA)
    spin(node)
    bs.answer = False  # hold frame 0: the clock must wait
    proc = start_lockstep_scene(processes, "duration_s:=2.0", "lockstep.watchdog_s:=30.0")
    assert wait_for(lambda: len(bs.truths) == 1, 30.0), processes.output(proc)
    time.sleep(1.0)  # 10 frame periods of wall time
    assert bs.truths == [LOCKSTEP_T0_NS] and set(ticks) <= {LOCKSTEP_T0_NS}, (bs.truths, set(ticks))  # held
    bs.answer = True
    beam = topics.BEAM.msg_class()
    beam.header.stamp = convert.stamp_to_msg(LOCKSTEP_T0_NS)
    bs.pub.publish(beam)  # the decision of frame 0: the rest of the flight runs as fast as the decisions come
    proc.wait(timeout=30)
    assert proc.returncode == 0, processes.output(proc)  # the flight is over after 2 s of simulated time
    expected = [lockstep_stamp_ns(k, 10.0) for k in range(20)]
    assert bs.truths == expected
    # /clock is best effort (as in ROS): a tick may be lost under load, but every tick is a frame's stamp, in order
    assert set(ticks) <= set(expected) and ticks == sorted(ticks) and ticks[0] == LOCKSTEP_T0_NS, ticks
    assert [convert.stamp_from_msg(m.header.stamp) for m in cam.wait(20)] == expected


def test_lockstep_watchdog_advances_the_clock_without_a_decision(ros_context, spin, processes):
    from rclpy.node import Node

    node = Node("silent_bs", context=ros_context)
    bs = FakeBs(node)
    bs.answer = False  # a dead BS
    diags = Collector(node, topics.DIAGNOSTICS_TOPIC)
    spin(node)
    proc = start_lockstep_scene(processes, "duration_s:=0.3", "lockstep.watchdog_s:=0.5")
    assert wait_for(lambda: len(bs.truths) == 1, 30.0), processes.output(proc)
    t_first = time.monotonic()
    proc.wait(timeout=60)
    assert proc.returncode == 0, processes.output(proc)  # the run ends: 3 frames, each given up
    assert bs.truths == [lockstep_stamp_ns(k, 10.0) for k in range(3)]
    assert time.monotonic() - t_first >= 1.0  # frames 0 and 1 (at least) waited their watchdog
    # the final diagnostics (published as the node stops, acknowledged before it exits) reach the collector's
    # executor thread after the process has gone: wait for them, not for the first read
    assert wait_for(lambda: last_counter(diags, "scene_node", "lockstep_timeouts") == 3, 10.0), \
        last_counter(diags, "scene_node", "lockstep_timeouts")
    assert processes.output(proc).count("no decision of frame") == 3


def test_lockstep_scene_node_refuses_to_follow_the_clock_it_owns(processes):
    proc = processes.start(exe("ccisac_camera", "scene_node"), "--ros-args", "-p", "clock:=lockstep",
                           "-p", "use_sim_time:=true")
    assert proc.wait(timeout=60) == 2
    assert "use_sim_time" in processes.output(proc)
