"""topic_echo_node over DDS in an isolated domain: in-process, as a process, and with a bad parameter."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from ccisac_msgs_py import convert, topics
from ccisac_msgs_py.topic_echo_node import TopicEchoNode
from ccisac_msgs_py.types import VSI
from ros_harness import wait_for, wait_for_subscribers

EXE = Path(sys.prefix) / "lib" / "ccisac_msgs_py" / "topic_echo_node"


def vsi_msgs():
    good = [convert.vsi_to_msg(VSI(1000 + i, True, 2.2, 0.6, 0.9)) for i in range(3)]
    bad = convert.vsi_to_msg(VSI(2000, True, 2.2, 0.6, 0.9))
    bad.position[1] = float("nan")
    return good, bad


def test_in_process_counts_valid_and_rejected(ros_context, spin):
    from rclpy.node import Node

    echo = TopicEchoNode({"topics": [topics.VSI.name]}, context=ros_context)
    src = Node("test_source", context=ros_context)
    pub = src.create_publisher(topics.VSI.msg_class, topics.VSI.name, topics.VSI.qos.to_rclpy())
    spin(echo, src)
    assert wait_for_subscribers(pub)
    good, bad = vsi_msgs()
    for m in [*good, bad]:
        pub.publish(m)
    assert wait_for(lambda: echo.valid[topics.VSI.name] == 3 and echo.rejected[topics.VSI.name] == 1, 10.0)
    assert echo.diag.counters["received"] == 4 and echo.diag.counters["rejected"] == 1


def test_as_a_process_fed_by_a_test_node(ros_context, spin, processes):
    from rclpy.node import Node

    proc = processes.start(EXE, "--topic", topics.VSI.name, "--verbose", "--count", "3")
    src = Node("test_source", context=ros_context)
    pub = src.create_publisher(topics.VSI.msg_class, topics.VSI.name, topics.VSI.qos.to_rclpy())
    spin(src)
    assert wait_for_subscribers(pub, timeout_s=20.0), processes.output(proc)
    good, bad = vsi_msgs()
    pub.publish(bad)
    for m in good:
        pub.publish(m)
    proc.wait(timeout=20)
    out = processes.output(proc)
    assert proc.returncode == 0, out
    assert out.count("/ccisac/vsi: VSI(") == 3
    assert "rejected" in out and "theta_rad" in out


def test_invalid_parameter_exits_nonzero_naming_it():
    r = subprocess.run([str(EXE), "--ros-args", "-p", "max_messages:=-5"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "max_messages" in r.stderr
    r = subprocess.run([str(EXE), "--topic", "/not/a/topic"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "/not/a/topic" in r.stderr
