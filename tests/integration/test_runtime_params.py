"""Run-time parameters of real nodes over DDS (docs/graph.md, "Run-time parameters"): ``set_parameters`` on a
read-only parameter, or with a value outside its choices or range, is refused with a reason; a valid change
of a dynamic one is accepted and holds from the node's next slot. Each frame waits for bs_node's output to
the one before, so the host's load cannot decide which slot a change reaches."""

from __future__ import annotations

import math
import sys
from pathlib import Path

from ccisac_msgs_py import convert, frames, topics
from ccisac_msgs_py.types import VSI, Method, UAVTruth
from ros_harness import Collector, wait_for, wait_for_subscribers

LIB = Path(sys.prefix) / "lib"


def _set(src, node_name: str, **values):
    """``/<node>/set_parameters`` with ``values`` (dots as ``__``); the results, one per parameter."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    client = src.create_client(SetParameters, f"/{node_name}/set_parameters")
    assert client.wait_for_service(timeout_sec=30.0), f"/{node_name}/set_parameters not offered"
    req = SetParameters.Request(parameters=[Parameter(k.replace("__", "."), value=v).to_parameter_msg()
                                            for k, v in values.items()])
    future = client.call_async(req)
    assert wait_for(future.done, timeout_s=30.0), "set_parameters: no response"
    src.destroy_client(client)
    return future.result().results


def test_bs_node_refuses_bad_sets_and_applies_a_valid_one_at_the_next_slot(ros_context, spin, processes):
    from rclpy.node import Node

    src = Node("src", context=ros_context)
    pub_t = src.create_publisher(topics.TRUTH.msg_class, topics.TRUTH.name, topics.TRUTH.qos.to_rclpy())
    pub_v = src.create_publisher(topics.VSI.msg_class, topics.VSI.name, topics.VSI.qos.to_rclpy())
    msis, esis = Collector(src, topics.MSI), Collector(src, topics.ESI)
    spin(src)
    proc = processes.start(LIB / "ccisac_bs" / "bs_node", "--ros-args", "-p", "codebook.level:=4")
    assert wait_for_subscribers(pub_v, timeout_s=30.0), processes.output(proc)

    (bogus,) = _set(src, "bs_node", method="bogus")
    assert not bogus.successful and "method" in bogus.reason and "echo-only" in bogus.reason, bogus.reason
    (level,) = _set(src, "bs_node", codebook__level=5)
    assert not level.successful and "read-only" in level.reason, level.reason
    (rate,) = _set(src, "bs_node", echo_loss_rate=1.5)
    assert not rate.successful and rate.reason, rate.reason
    (bursts,) = _set(src, "bs_node", fault__echo_loss_bursts="3:1")  # END before START: refused by the fault plan
    assert not bursts.successful and "fault.echo_loss_bursts" in bursts.reason, bursts.reason

    theta, phi, d = math.radians(128.0), math.radians(42.0), 100.0

    def frame(k: int):
        stamp = 1_000_000_000 + k * 33_333_333
        th = theta + 0.002 * k
        pub_t.publish(convert.truth_to_msgs(UAVTruth(stamp, tuple(frames.bs_polar_to_enu(th, phi, d)),
                                                     (3.0, -2.0, 0.0)))[0])
        pub_v.publish(convert.vsi_to_msg(VSI(stamp, True, th + 0.01, phi - 0.01, 0.9)))
        assert len(msis.wait(k + 1, timeout_s=30.0)) == k + 1, processes.output(proc)
        assert len(esis.wait(k + 1, timeout_s=30.0)) == k + 1, processes.output(proc)
        return convert.msi_from_msg(msis.messages[k]), convert.esi_from_msg(esis.messages[k])

    before = [frame(k) for k in range(5)]
    assert all(e.valid for _m, e in before), before  # searched, then tracked with echoes
    assert all(m.method is not Method.ECHO_ONLY for m, _e in before[1:]), before
    results = _set(src, "bs_node", method="echo-only", echo_loss_rate=1.0)
    assert all(r.successful for r in results), [r.reason for r in results]
    after = [frame(k) for k in range(5, 8)]
    assert all(m.valid and m.method is Method.ECHO_ONLY for m, _e in after[:1]), after  # from the next slot on
    assert not any(e.valid for _m, e in after), after  # every echo lost from the next slot on
    assert proc.poll() is None, processes.output(proc)


def test_v2eda_node_declares_read_only_and_dynamic_parameters(ros_context, spin, processes):
    from rcl_interfaces.srv import DescribeParameters
    from rclpy.node import Node

    src = Node("src", context=ros_context)
    spin(src)
    proc = processes.start(LIB / "ccisac_bs" / "v2eda_node")
    (wait,) = _set(src, "v2eda_node", crop_wait_s=0.2)
    assert wait.successful, wait.reason
    (model,) = _set(src, "v2eda_node", model="v2eda-nocrop")
    assert not model.successful and "read-only" in model.reason, model.reason
    (neg,) = _set(src, "v2eda_node", crop_wait_s=-1.0)
    assert not neg.successful
    client = src.create_client(DescribeParameters, "/v2eda_node/describe_parameters")
    assert client.wait_for_service(timeout_sec=30.0)
    future = client.call_async(DescribeParameters.Request(names=["model", "crop_wait_s"]))
    assert wait_for(future.done, timeout_s=30.0)
    model_d, wait_d = future.result().descriptors
    assert model_d.read_only and "one of" in model_d.additional_constraints
    assert not wait_d.read_only and "dynamic" in wait_d.additional_constraints
    assert proc.poll() is None, processes.output(proc)
