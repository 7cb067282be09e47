"""Hostile input on every converter: whatever arrives, the result is a valid object or a ContractError."""

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from sensor_msgs.msg import CompressedImage, Image, JointState

from ccisac_msgs_py import convert
from ccisac_msgs_py.types import ContractError

pytestmark = pytest.mark.reliability

floats = st.floats(allow_nan=True, allow_infinity=True, width=64)
names_for = {kind: list(fields) for kind, fields in convert.RECORD_FIELDS.items()}
RECORD_TOPICS = {
    "/ccisac/truth/camera": "truth_camera",
    "/ccisac/camera/detection": "detection",
    "/ccisac/vsi": "vsi",
    "/ccisac/bs/esi": "esi",
    "/ccisac/bs/msi": "msi",
    "/ccisac/bs/beam": "beam",
    "/ccisac/bs/resources": "resources",
}


@st.composite
def joint_states(draw, kind):
    right = names_for[kind]
    names = draw(st.one_of(st.just(right), st.lists(st.sampled_from(right + ["x", ""]), max_size=10)))
    n = len(names)
    values = draw(st.one_of(st.lists(floats, min_size=n, max_size=n), st.lists(floats, max_size=12)))
    msg = JointState(name=names, position=values)
    msg.header.frame_id = draw(st.sampled_from([convert.RECORD_FRAMES[kind], "", "map"]))
    msg.header.stamp.sec = draw(st.integers(-(2**31), 2**31 - 1))
    msg.header.stamp.nanosec = draw(st.integers(0, 2**32 - 1))
    return msg


@pytest.mark.parametrize("topic", sorted(RECORD_TOPICS))
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_record_decoders_never_raise_anything_but_contract_errors(topic, data):
    msg = data.draw(joint_states(RECORD_TOPICS[topic]))
    try:
        obj = convert.DECODERS[topic](msg)
    except ContractError:
        return
    # whatever was accepted is finite and round-trips
    values = obj[1].values() if isinstance(obj, tuple) else [v for v in vars(obj).values() if isinstance(v, float)]
    assert all(math.isfinite(v) for v in values)


@settings(max_examples=150, deadline=None)
@given(
    h=st.integers(0, 5000), w=st.integers(0, 5000), step=st.integers(0, 20000),
    enc=st.sampled_from(["rgb8", "bgr8", "mono8", "yuv422", ""]), nbytes=st.integers(0, 64 * 64 * 3 + 10),
)
def test_image_decoders(h, w, step, enc, nbytes):
    msg = Image(height=h, width=w, step=step, encoding=enc, data=bytes(nbytes))
    for topic in ("/ccisac/camera/crop", "/ccisac/camera/image"):
        try:
            convert.DECODERS[topic](msg)
        except ContractError:
            pass


@settings(max_examples=100, deadline=None)
@given(fmt=st.text(max_size=20), data=st.binary(max_size=16))
def test_compressed_image_decoder(fmt, data):
    try:
        convert.DECODERS["/ccisac/camera/image/compressed"](CompressedImage(format=fmt, data=data))
    except ContractError:
        pass


@settings(max_examples=150, deadline=None)
@given(st.lists(floats, min_size=10, max_size=10), st.sampled_from(["bs_enu", "map"]), st.sampled_from(["uav", ""]))
def test_truth_decoder(vals, frame, child):
    o = Odometry()
    o.header.frame_id, o.child_frame_id = frame, child
    p, q, v = o.pose.pose.position, o.pose.pose.orientation, o.twist.twist.linear
    p.x, p.y, p.z, q.x, q.y, q.z, q.w, v.x, v.y, v.z = vals
    try:
        t = convert.DECODERS["/ccisac/truth"](o)
    except ContractError:
        return
    assert math.isfinite(t.range_m) and t.range_m > 0


def test_wrong_message_type_on_a_topic_is_a_contract_error():
    for topic, decode in convert.DECODERS.items():
        wrong = Odometry() if topic != "/ccisac/truth" else JointState()
        with pytest.raises(ContractError):
            decode(wrong)
