"""Hostile input on the node callbacks themselves (not only the converters): whatever arrives on a
subscribed topic, in any order and with any stamp, the callback returns, counts it, and the node
keeps working. The nodes are built in-process (``NODE_CLASS``) and their callbacks called directly."""

from __future__ import annotations

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from sensor_msgs.msg import Image, JointState

from ccisac_msgs_py import convert, frames
from ccisac_msgs_py.types import VSI, UAVTruth

pytestmark = pytest.mark.reliability

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
stamps = st.integers(-(2**31), 2**31 - 1)
SETTINGS = settings(max_examples=120, deadline=None,
                    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])


def joint_state(names, values, sec, frame_id):
    msg = JointState(name=list(names), position=list(values))
    msg.header.stamp.sec, msg.header.frame_id = sec, frame_id
    return msg


@st.composite
def records(draw, kind):
    right = list(convert.RECORD_FIELDS[kind])
    names = draw(st.one_of(st.just(right), st.lists(st.sampled_from(right + ["x", ""]), max_size=9)))
    n = len(names)
    values = draw(st.one_of(st.lists(floats, min_size=n, max_size=n), st.lists(floats, max_size=10)))
    frame = draw(st.sampled_from([convert.RECORD_FRAMES[kind], "", "map"]))
    return joint_state(names, values, draw(stamps), frame)


@st.composite
def odometries(draw):
    msg = Odometry()
    msg.header.stamp.sec = draw(stamps)
    msg.header.frame_id = draw(st.sampled_from([frames.BS_FRAME, "", "map"]))
    p = msg.pose.pose.position
    p.x, p.y, p.z = draw(floats), draw(floats), draw(floats)
    v = msg.twist.twist.linear
    v.x, v.y, v.z = draw(floats), draw(floats), draw(floats)
    return msg


@st.composite
def images(draw):
    h, w = draw(st.integers(0, 80)), draw(st.integers(0, 80))
    enc = draw(st.sampled_from(["rgb8", "bgr8", "mono8", "16UC1", "", "jpeg"]))
    step = draw(st.sampled_from([w * 3, w, 0, w * 3 + 1]))
    nbytes = draw(st.sampled_from([h * step, 0, max(0, h * step - 1), 5]))
    msg = Image(height=h, width=w, encoding=enc, step=step, data=bytes(nbytes))
    msg.header.stamp.sec = draw(stamps)
    return msg


def test_bs_node_callbacks_survive_anything_and_keep_tracking(ros_context):
    from ccisac_bs.bs_node import NODE_CLASS

    node = NODE_CLASS({"codebook.level": 4}, context=ros_context)
    try:
        @SETTINGS
        @given(vsi=records("vsi"), truth=odometries(), order=st.booleans())
        def hostile(vsi, truth, order):
            calls = [lambda: node._on_vsi(vsi), lambda: node._on_truth(truth)]
            for call in calls if order else calls[::-1]:
                call()  # must not raise
            node._on_timer()

        hostile()
        c = node.diag.counters
        assert c.get("rejected", 0) > 50  # the bad ones were counted, not dropped silently
        # ... and the node still tracks a good UAV afterwards (stamps after everything above)
        theta, phi, d = math.radians(128.0), math.radians(42.0), 100.0
        slots_before = c.get("slots", 0)
        base = 2**31 * 1_000_000_000
        for k in range(6):
            stamp = base + k * 33_333_333
            truth = UAVTruth(stamp, tuple(frames.bs_polar_to_enu(theta, phi, d)), (0.0, 0.0, 0.0))
            node._on_truth(convert.truth_to_msgs(truth)[0])
            node._on_vsi(convert.vsi_to_msg(VSI(stamp, True, theta, phi, 0.9)))
        assert c["slots"] - slots_before == 6
        assert node.tracker.phase.name == "TRACK"
    finally:
        node.destroy_node()


def test_bs_node_counts_a_failed_slot_and_decides_the_next_one(ros_context):
    """A slot whose core raises (a bug, a predictor's output the contract refuses) is counted and logged; the
    node keeps deciding the frames after it."""
    from ccisac_bs.bs_node import NODE_CLASS

    node = NODE_CLASS({"codebook.level": 4}, context=ros_context)
    try:
        run, calls = node.slot_core.run, []

        def flaky(slot):
            calls.append(slot.stamp_ns)
            if len(calls) == 2:
                raise ValueError("a broken slot")
            return run(slot)

        node.slot_core.run = flaky
        theta, phi, d = math.radians(128.0), math.radians(42.0), 100.0
        base = 2**31 * 1_000_000_000
        for k in range(4):
            stamp = base + k * 33_333_333
            truth = UAVTruth(stamp, tuple(frames.bs_polar_to_enu(theta, phi, d)), (0.0, 0.0, 0.0))
            node._on_truth(convert.truth_to_msgs(truth)[0])
            node._on_vsi(convert.vsi_to_msg(VSI(stamp, True, theta, phi, 0.9)))
        c = node.diag.counters
        assert len(calls) == 4 and c["slot_errors"] == 1 and c["slots"] == 3
    finally:
        node.destroy_node()


def test_v2eda_node_callbacks_survive_anything(ros_context):
    from ccisac_bs.v2eda_node import NODE_CLASS

    node = NODE_CLASS({}, context=ros_context)
    try:
        @SETTINGS
        @given(det=records("detection"), crop=images(), order=st.booleans())
        def hostile(det, crop, order):
            calls = [lambda: node._on_detection(det), lambda: node._on_crop(crop)]
            for call in calls if order else calls[::-1]:
                call()

        hostile()
        assert node.diag.counters.get("rejected", 0) > 50
    finally:
        node.destroy_node()


def test_camera_node_callbacks_survive_anything(ros_context):
    from ccisac_camera.camera_node import NODE_CLASS

    node = NODE_CLASS({"max_frame_age_s": 0.0}, context=ros_context)
    try:
        @settings(max_examples=60, deadline=None,
                  suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
        @given(odom=odometries(), cam=records("truth_camera"), order=st.booleans())
        def hostile(odom, cam, order):
            calls = [lambda: node._on_odom(odom), lambda: node._on_cam(cam)]
            for call in calls if order else calls[::-1]:
                call()

        hostile()
        c = node.diag.counters
        assert c["received"] >= 120 and c.get("rejected", 0) > 20
    finally:
        node.destroy_node()
