"""recorder_node and replay as processes over DDS: nothing lost, SIGKILL-safe, timing kept, bad files refused."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from ccisac_msgs_py import convert, mcap_io, topics
from ccisac_msgs_py.types import ESI, VSI, Crop, Detection
from ros_harness import Collector, wait_for

LIB = Path(sys.prefix) / "lib" / "ccisac_msgs_py"
RECORDED = (topics.DETECTION, topics.VSI, topics.ESI)


def sample(topic, i: int):
    stamp = 1_000_000_000 + i * 33_333_333
    if topic is topics.DETECTION:
        return convert.detection_to_msg(Detection(stamp, True, 0.5, 0.4, 0.02, 0.01, 0.9))
    if topic is topics.VSI:
        return convert.vsi_to_msg(VSI(stamp, True, 2.3, 0.6, 0.9))
    return convert.esi_to_msg(ESI(stamp, True, 2.3, 0.6, 1.0, 150.0, 15.0))


def start_recorder(processes, out: Path, *extra: str):
    return processes.start(LIB / "recorder_node", "--output", str(out), *extra)


def wait_matched(pubs, timeout_s=20.0, node=None) -> bool:
    """Every publisher matched; with ``node``, also every topic's subscription by recorder_node discovered
    (not some other subscriber's match)."""

    def recorder_on(p) -> bool:
        return any(i.node_name == "recorder_node" for i in node.get_subscriptions_info_by_topic(p.topic_name))

    return wait_for(
        lambda: all(p.get_subscription_count() >= 1 and (node is None or recorder_on(p)) for p in pubs), timeout_s
    )


def flushed_counts(path: Path) -> dict[str, int]:
    """Messages per test topic in what the recorder has flushed so far (read while it writes)."""
    counts: dict[str, int] = {}
    if path.exists():
        for m in mcap_io.read_messages(path, [t.name for t in RECORDED], allow_partial=True):
            counts[m.topic] = counts.get(m.topic, 0) + 1
    return counts


def make_publishers(node):
    return {t: node.create_publisher(t.msg_class, t.name, t.qos.to_rclpy()) for t in RECORDED}


def test_recorded_counts_equal_published_and_rosbags_decodes_all(ros_context, spin, processes, tmp_path):
    from rclpy.duration import Duration
    from rclpy.node import Node

    out = tmp_path / "run" / "graph.mcap"
    rec = start_recorder(processes, out)
    src = Node("test_source", context=ros_context)
    pubs = make_publishers(src)
    spin(src)
    assert wait_matched(pubs.values(), node=src), processes.output(rec)
    n = 60
    for i in range(n):
        for t, p in pubs.items():
            p.publish(sample(t, i))
        if i == 0:
            # the first round acknowledged by the recorder's readers before the rest: a matched subscription is
            # not yet a reader that has matched this writer (on a loaded host 44 of 60 samples sent before that
            # never reached it); then the writers' reliable history (depth 50) covers the burst
            for p in pubs.values():
                assert p.wait_for_all_acked(Duration(seconds=30)), "the first round was not acknowledged"
        time.sleep(0.01)
    # stop once the recorder has written them all (its flushed chunks, read while it writes), not after a sleep:
    # on a loaded host 46 of 60 per topic were still unwritten after 1 s
    expected = {t.name: n for t in RECORDED}
    assert wait_for(lambda: flushed_counts(out) == expected, 60.0), (flushed_counts(out), processes.output(rec))
    assert processes.stop(rec) == 0, processes.output(rec)
    with AnyReader([out]) as reader:
        counts: dict[str, int] = {}
        for conn, _ts, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            counts[conn.topic] = counts.get(conn.topic, 0) + 1
            if conn.topic != topics.DIAGNOSTICS_TOPIC.name:
                assert list(msg.name)[0] in ("detected", "valid")
    assert counts.pop(topics.DIAGNOSTICS_TOPIC.name, 0) >= 1  # the graph's diagnostics are recorded too
    assert counts == {t.name: n for t in RECORDED}
    assert "wrote" in processes.output(rec)


@pytest.mark.reliability
def test_sigkill_leaves_a_file_readable_up_to_its_last_chunk(ros_context, spin, processes, tmp_path):
    from rclpy.node import Node

    out = tmp_path / "killed.mcap"
    rec = start_recorder(processes, out, "--ros-args", "-p", "flush_period_s:=0.2")
    src = Node("test_source", context=ros_context)
    pubs = make_publishers(src)
    spin(src)
    assert wait_matched(pubs.values()), processes.output(rec)
    sent = 0
    for i in range(40):
        pubs[topics.VSI].publish(sample(topics.VSI, i))
        sent += 1
        time.sleep(0.01)
    time.sleep(1.0)  # several flush periods: everything so far is in complete chunks
    rec.send_signal(signal.SIGKILL)
    rec.wait(timeout=10)
    report = mcap_io.ReadReport()
    msgs = list(mcap_io.read_messages(out, [topics.VSI.name], allow_partial=True, report=report))
    assert len(msgs) == sent
    assert all(convert.vsi_from_msg(m.deserialize()).valid for m in msgs)
    stamps = [convert.vsi_from_msg(m.deserialize()).stamp_ns for m in msgs]
    assert stamps == sorted(stamps)


def test_replay_republishes_in_order_with_recorded_timing(ros_context, spin, processes, tmp_path):
    from rclpy.node import Node

    path = tmp_path / "in.mcap"
    n = 20
    with mcap_io.McapWriter(path) as w:
        for i in range(n):
            w.write(topics.VSI, sample(topics.VSI, i), 5_000_000_000 + i * 50_000_000)  # 50 ms apart
    sink = Node("test_sink", context=ros_context)
    col = Collector(sink, topics.VSI)
    spin(sink)
    t0 = time.monotonic()
    proc = processes.start(LIB / "replay", str(path), "--rate", "2.0", "--ros-args", "-p", "discovery_wait_s:=60.0",
                           "-p", "wait_for_subscribers:=1")  # starts when the sink has matched: no load race
    got = col.wait(n, timeout_s=30.0)
    proc.wait(timeout=30)
    assert proc.returncode == 0, processes.output(proc)
    assert len(got) == n
    stamps = [convert.vsi_from_msg(m).stamp_ns for m in got]
    assert stamps == [1_000_000_000 + i * 33_333_333 for i in range(n)]
    # 19 gaps of 50 ms at rate 2 take at least 0.475 s: the recorded timing was kept, not flushed at once
    assert time.monotonic() - t0 >= 0.475


@pytest.mark.reliability
def test_replay_refuses_damaged_or_foreign_files(tmp_path):
    good = tmp_path / "g.mcap"
    with mcap_io.McapWriter(good) as w:
        for i in range(200):
            w.write(topics.VSI, sample(topics.VSI, i), i)
    data = good.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 3])
    foreign = tmp_path / "foreign.mcap"
    foreign.write_bytes(b"PK\x03\x04 not an mcap" * 10)
    for bad, what in ((cut, "truncated or corrupt"), (foreign, "not an MCAP file")):
        r = subprocess.run([str(LIB / "replay"), str(bad)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2
        assert str(bad) in r.stderr and what in r.stderr and "byte offset" in r.stderr
    r = subprocess.run([str(LIB / "replay"), str(tmp_path / "missing.mcap")], capture_output=True, text=True)
    assert r.returncode == 2 and "no such file" in r.stderr


@pytest.fixture
def small_disk(tmp_path):
    """A 96 KiB tmpfs (root only): the recorder's disk fills up mid-run."""
    import os
    import shutil

    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root and mount(8) for a size-limited tmpfs")
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.strip()}")
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


@pytest.mark.reliability
def test_disk_full_gives_a_clear_error_and_a_readable_file(ros_context, spin, processes, small_disk):
    from rclpy.node import Node

    out = small_disk / "full.mcap"
    rec = start_recorder(processes, out, "--ros-args", "-p", "flush_period_s:=0.1", "-p", "compression:=none",
                         "-p", "chunk_size_bytes:=8192")
    src = Node("test_source", context=ros_context)
    pub = src.create_publisher(topics.CROP.msg_class, topics.CROP.name, topics.CROP.qos.to_rclpy())
    spin(src)
    assert wait_for(lambda: pub.get_subscription_count() >= 1, 20.0), processes.output(rec)
    rng = np.random.default_rng(0)
    for i in range(60):  # 60 incompressible 12 KiB crops: far more than 96 KiB
        pub.publish(convert.crop_to_msg(Crop(1000 + i, rng.integers(0, 256, (64, 64, 3), dtype=np.uint8))))
        time.sleep(0.02)
        if rec.poll() is not None:
            break
    rec.wait(timeout=20)
    log = processes.output(rec)
    assert rec.returncode == 3, log
    assert str(out) in log and "No space left on device" in log
    report = mcap_io.ReadReport()
    msgs = list(mcap_io.read_messages(out, [topics.CROP.name], allow_partial=True, report=report))
    assert 1 <= len(msgs) < 60 and report.partial
    assert all(convert.crop_from_msg(m.deserialize()).image.shape == (64, 64, 3) for m in msgs)


def test_replay_waits_for_its_subscribers_on_events_not_a_fixed_time():
    """wait_for_subscribers: starts as soon as every topic has its subscribers, gives up at the timeout."""
    from ccisac_msgs_py.replay import wait_for_subscribers

    class Pub:
        def __init__(self, counts):
            self.counts = iter(counts)
            self.last = 0

        def get_subscription_count(self):
            self.last = next(self.counts, self.last)
            return self.last

    t = [0.0]

    def sleep(dt):
        t[0] += dt

    pubs = {"a": Pub([0, 0, 1]), "b": Pub([1])}
    assert wait_for_subscribers(pubs, 1, 10.0, now=lambda: t[0], sleep=sleep)
    assert t[0] < 0.5  # two polls, not the 10 s timeout
    t[0] = 0.0
    assert not wait_for_subscribers({"a": Pub([0])}, 1, 2.0, now=lambda: t[0], sleep=sleep)
    assert t[0] >= 2.0
    t[0] = 0.0
    assert wait_for_subscribers({"a": Pub([0])}, 0, 1.5, now=lambda: t[0], sleep=sleep) and t[0] == 1.5
