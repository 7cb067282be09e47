"""recorder_node's take thread (recorder_node.py, "Taking the messages"): every message of a burst on several
topics is written, in order per topic, and the executor never runs the subscriptions; a write error on that
thread ends the spin with exit code 3 from the executor's thread, as a write error in a callback did."""

from __future__ import annotations

import threading
import time

import pytest

from ccisac_msgs_py import mcap_io, topics

#: Topics of the burst (reliable, keep-last depths >= BURST, so none is dropped by its QoS).
BURST_TOPICS = (topics.DETECTION, topics.BEAM, topics.MSI)
BURST = 40


def _spin_until(ex, done, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not done() and time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.05)


def _publisher(ctx):
    import rclpy

    node = rclpy.create_node("recorder_take_test_pub", context=ctx)
    pubs = {t.name: node.create_publisher(t.msg_class, t.name, t.qos.to_rclpy()) for t in BURST_TOPICS}
    return node, pubs


def _wait_matched(node, pubs, timeout_s: float = 20.0) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and any(p.get_subscription_count() < 1 for p in pubs.values()):
        time.sleep(0.05)
    time.sleep(0.3)


def test_a_burst_on_several_topics_is_written_whole_and_in_order(ros_context, tmp_path):
    from rclpy.executors import SingleThreadedExecutor

    from ccisac_msgs_py.recorder_node import RecorderNode

    out = tmp_path / "take.mcap"
    rec = RecorderNode({"output": str(out), "topics": [t.name for t in BURST_TOPICS]}, context=ros_context)
    assert rec.TAKE_THREAD and rec._taker is not None and rec._taker.is_alive()
    executed = []
    for sub, _t in rec._subs:  # the executor must never run these: the take thread takes their messages
        sub.callback = lambda *a: executed.append(a)
    pub_node, pubs = _publisher(ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(rec)
    try:
        _wait_matched(pub_node, pubs)
        for k in range(BURST):
            for t in BURST_TOPICS:
                msg = t.msg_class()
                msg.header.stamp.sec = k + 1
                pubs[t.name].publish(msg)
        _spin_until(ex, lambda: rec.diag.counters.get("received", 0) >= BURST * len(BURST_TOPICS))
    finally:
        rec.close()
        ex.shutdown(timeout_sec=1.0)
        rec.destroy_node()
        pub_node.destroy_node()
    assert executed == []
    stamps: dict[str, list[int]] = {}
    for m in mcap_io.read_messages(out):
        stamps.setdefault(m.topic, []).append(int(m.deserialize().header.stamp.sec))
    for t in BURST_TOPICS:
        assert stamps[t.name] == list(range(1, BURST + 1)), t.name


def test_a_write_error_on_the_take_thread_ends_the_spin_with_exit_code_3(ros_context, tmp_path):
    from rclpy.executors import SingleThreadedExecutor

    from ccisac_msgs_py.recorder_node import RecorderNode

    rec = RecorderNode({"output": str(tmp_path / "full.mcap"), "topics": [topics.BEAM.name]}, context=ros_context)
    failing_thread = []

    def disk_full(*_a, **_kw):
        failing_thread.append(threading.current_thread().name)
        raise OSError(28, "No space left on device")

    rec.writer.write_cdr = disk_full
    pub_node, pubs = _publisher(ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(rec)
    try:
        _wait_matched(pub_node, {topics.BEAM.name: pubs[topics.BEAM.name]})
        pubs[topics.BEAM.name].publish(topics.BEAM.msg_class())
        with pytest.raises(SystemExit) as exc:
            _spin_until(ex, lambda: False)
        assert exc.value.code == 3
        assert failing_thread == ["recorder_take"]
        assert rec.diag.counters["write_errors"] == 1 and isinstance(rec.failed, OSError)
        rec._taker.join(5.0)
        assert not rec._taker.is_alive()  # the take thread stopped at the error
    finally:
        ex.shutdown(timeout_sec=1.0)
        rec.destroy_node()
        pub_node.destroy_node()


def test_a_message_that_cannot_be_recorded_is_counted_and_the_next_ones_are_written(ros_context, tmp_path):
    # not an I/O error (those end the recording, above): one message the writer refuses; the take thread logs it,
    # counts it (record_errors) and goes on with the next
    from rclpy.executors import SingleThreadedExecutor

    from ccisac_msgs_py.recorder_node import RecorderNode

    out = tmp_path / "one_bad.mcap"
    rec = RecorderNode({"output": str(out), "topics": [topics.BEAM.name]}, context=ros_context)
    write = rec.writer.write_cdr
    calls = []

    def refuse_the_first(*a, **kw):
        calls.append(threading.current_thread().name)
        if len(calls) == 1:
            raise ValueError("a message the writer cannot take")
        return write(*a, **kw)

    rec.writer.write_cdr = refuse_the_first
    pub_node, pubs = _publisher(ros_context)
    ex = SingleThreadedExecutor(context=ros_context)
    ex.add_node(rec)
    n = 5
    try:
        _wait_matched(pub_node, {topics.BEAM.name: pubs[topics.BEAM.name]})
        for k in range(n):
            msg = topics.BEAM.msg_class()
            msg.header.stamp.sec = k + 1
            pubs[topics.BEAM.name].publish(msg)
        _spin_until(ex, lambda: rec.diag.counters.get("received", 0) >= n - 1)
        assert rec.diag.counters["record_errors"] == 1 and rec.failed is None
        assert rec._taker.is_alive() and set(calls) == {"recorder_take"}
    finally:
        rec.close()
        ex.shutdown(timeout_sec=1.0)
        rec.destroy_node()
        pub_node.destroy_node()
    got = [int(m.deserialize().header.stamp.sec) for m in mcap_io.read_messages(out) if m.topic == topics.BEAM.name]
    assert got == list(range(2, n + 1))
