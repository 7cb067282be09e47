"""Domain objects <-> messages: round trips for every mapping, rejection of bad values and content."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import Image, JointState

from ccisac_msgs_py import convert, topics
from ccisac_msgs_py.types import (
    ESI,
    MSI,
    VSI,
    BeamDecision,
    ContractError,
    Crop,
    Detection,
    Method,
    Phase,
    ScanStage,
    SlotResources,
    UAVTruth,
)

STAMP = 1_700_000_000_123_456_789
unit = st.floats(0.0, 1.0)
size = st.floats(1e-4, 1.0)
theta = st.floats(0.0, 2 * math.pi)
phi = st.floats(-math.pi / 2, math.pi / 2)


def wire(msg):
    """Through CDR and back, as on DDS or in MCAP."""
    return deserialize_message(serialize_message(msg), type(msg))


def test_stamps_round_trip_and_reject_negative():
    assert convert.stamp_from_msg(convert.stamp_to_msg(STAMP)) == STAMP
    with pytest.raises(ContractError, match="stamp_ns"):
        convert.stamp_to_msg(-1)


@settings(max_examples=50, deadline=None)
@given(unit, unit, size, size, unit)
def test_detection_round_trip(xc, yc, w, h, score):
    det = Detection(STAMP, True, xc, yc, w, h, score)
    assert convert.detection_from_msg(wire(convert.detection_to_msg(det))) == det


def test_no_detection_is_explicit():
    none = Detection.none(STAMP)
    back = convert.detection_from_msg(wire(convert.detection_to_msg(none)))
    assert back == none and not back.detected
    with pytest.raises(ContractError, match="score"):
        Detection(STAMP, False, score=0.5)


@settings(max_examples=50, deadline=None)
@given(st.booleans(), theta, phi, unit)
def test_vsi_round_trip(valid, th, ph, score):
    v = VSI(STAMP, valid, th, ph, score)
    assert convert.vsi_from_msg(wire(convert.vsi_to_msg(v))) == v


@settings(max_examples=50, deadline=None)
@given(st.booleans(), theta, phi, st.floats(-150, 150), st.floats(0, 5000), st.floats(-50, 80))
def test_esi_round_trip(valid, th, ph, v, d, snr):
    e = ESI(STAMP, valid, th, ph, v, d, snr)
    assert convert.esi_from_msg(wire(convert.esi_to_msg(e))) == e


@pytest.mark.parametrize("method", list(Method))
def test_msi_round_trip(method):
    m = MSI(STAMP, True, method, 2.2, 0.7, fallback=method is Method.ECHO_ONLY)
    assert convert.msi_from_msg(wire(convert.msi_to_msg(m))) == m


@pytest.mark.parametrize("level", range(2, 7))
def test_beam_round_trip(level):
    n = 2**level
    b = BeamDecision(STAMP, level, 1, n, beams_scanned=7, phase=Phase.TRACK, hit=True, stage=ScanStage.I3)
    assert convert.beam_from_msg(wire(convert.beam_to_msg(b))) == b
    with pytest.raises(ContractError, match="m_v"):
        BeamDecision(STAMP, level, 1, n + 1, 1, Phase.SEARCH, False)


def test_resources_round_trip():
    r = SlotResources(STAMP, 3, 0.8, 3.867, 0.107, 4.893, 1)
    assert convert.resources_from_msg(wire(convert.resources_to_msg(r))) == r


def test_truth_round_trip_through_odometry_and_camera_record():
    q = (0.1, -0.2, 0.3, 0.9)
    n = math.sqrt(sum(c * c for c in q))
    t = UAVTruth(
        STAMP,
        (80.0, -60.0, 120.0),
        (3.0, -4.0, 1.5),
        tuple(c / n for c in q),
        True,
        (0.4, 0.3, 0.02, 0.015),
        0.8,
        flight_id=12,
        frame_index=345,
    )
    odom, cam = convert.truth_to_msgs(t)
    assert odom.header.frame_id == "bs_enu" and odom.child_frame_id == "uav"
    # REP 105: the twist is in the body frame, so it differs from the ENU velocity here
    assert (odom.twist.twist.linear.x, odom.twist.twist.linear.y) != pytest.approx((3.0, -4.0))
    back = convert.truth_from_msgs(wire(odom), wire(cam))
    np.testing.assert_allclose(back.velocity_enu_mps, t.velocity_enu_mps, atol=1e-12)
    np.testing.assert_allclose(back.position_enu_m, t.position_enu_m)
    assert (back.box_xywh, back.visible_fraction, back.flight_id, back.frame_index, back.in_view) == (
        t.box_xywh,
        t.visible_fraction,
        12,
        345,
        True,
    )
    assert back.range_m == pytest.approx(math.dist((0, 0, 0), t.position_enu_m))
    assert back.radial_velocity_mps == pytest.approx(np.dot(t.position_enu_m, t.velocity_enu_mps) / back.range_m)
    cam.header.stamp.nanosec += 1
    with pytest.raises(ContractError, match="does not match"):
        convert.truth_from_msgs(odom, cam)


def test_crop_round_trip_and_image_checks():
    rng = np.random.default_rng(1)
    img = rng.integers(0, 256, size=(64, 64, 3), dtype=np.uint8)
    c = Crop(STAMP, img)
    assert convert.crop_from_msg(wire(convert.crop_to_msg(c))) == c
    bad = convert.rgb_to_image_msg(STAMP, np.zeros((32, 64, 3), np.uint8))
    with pytest.raises(ContractError, match="64x64"):
        convert.crop_from_msg(bad)
    m = convert.crop_to_msg(c)
    m.encoding = "mono16"
    with pytest.raises(ContractError, match="encoding"):
        convert.crop_from_msg(m)
    m = convert.crop_to_msg(c)
    m.data = m.data[:-1]
    with pytest.raises(ContractError, match="bytes"):
        convert.crop_from_msg(m)
    empty = Image(encoding="rgb8")
    with pytest.raises(ContractError, match="pixels per side"):
        convert.rgb_from_image_msg(empty)
    bgr = convert.rgb_to_image_msg(STAMP, img[..., ::-1].copy())
    bgr.encoding = "bgr8"
    assert np.array_equal(convert.rgb_from_image_msg(bgr)[1], img)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("field", ["theta_rad", "phi_rad", "score"])
def test_nan_and_inf_rejected_from_the_wire(bad, field):
    msg = convert.vsi_to_msg(VSI(STAMP, True, 2.0, 0.5, 0.9))
    msg.position[msg.name.index(field)] = bad
    with pytest.raises(ContractError, match=field):
        convert.vsi_from_msg(msg)


@pytest.mark.parametrize(
    "kwargs, field",
    [
        (dict(x_c=1.5), "x_c"),
        (dict(w=0.0), "w"),
        (dict(h=-0.1), "h"),
        (dict(score=1.2), "score"),
    ],
)
def test_out_of_range_detection_rejected(kwargs, field):
    base = dict(x_c=0.5, y_c=0.5, w=0.1, h=0.1, score=0.9)
    with pytest.raises(ContractError, match=field):
        Detection(STAMP, True, **{**base, **kwargs})


def test_out_of_range_values_rejected():
    with pytest.raises(ContractError, match="range_m"):
        ESI(STAMP, True, 2.0, 0.5, 0.0, -1.0, 10.0)
    with pytest.raises(ContractError, match="phi_rad"):
        VSI(STAMP, True, 2.0, 2.0, 0.5)
    with pytest.raises(ContractError, match="position_enu_m"):
        UAVTruth(STAMP, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    with pytest.raises(ContractError, match="velocity_enu_mps"):
        UAVTruth(STAMP, (1.0, 0.0, 0.0), (500.0, 0.0, 0.0))
    with pytest.raises(ContractError, match="attitude_xyzw"):
        UAVTruth(STAMP, (1.0, 0.0, 0.0), (0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 2.0))
    with pytest.raises(ContractError, match="stamp_ns"):
        VSI(-5, False)
    with pytest.raises(ContractError, match="method"):
        MSI(STAMP, True, 9)


def test_wrong_content_on_the_right_topic_is_rejected():
    esi_msg = convert.esi_to_msg(ESI(STAMP, True, 2.0, 0.5, 1.0, 100.0, 12.0))
    with pytest.raises(ContractError, match="expected fields"):
        convert.vsi_from_msg(esi_msg)
    js = JointState(name=["valid", "theta_rad", "phi_rad", "score"], position=[1.0, 2.0])
    js.header.frame_id = "bs_enu"
    with pytest.raises(ContractError, match="values"):
        convert.vsi_from_msg(js)
    flag = convert.vsi_to_msg(VSI(STAMP, True, 2.0, 0.5, 0.9))
    flag.position[0] = 0.5
    with pytest.raises(ContractError, match="0 or 1"):
        convert.vsi_from_msg(flag)
    with pytest.raises(ContractError, match="JointState"):
        convert.vsi_from_msg(Image())
    frame = convert.vsi_to_msg(VSI(STAMP, True, 2.0, 0.5, 0.9))
    frame.header.frame_id = "camera_optical"
    with pytest.raises(ContractError, match="frame_id"):
        convert.vsi_from_msg(frame)


def test_decoder_table_covers_each_topic_type():
    for name, decode in convert.DECODERS.items():
        assert callable(decode), name
        assert topics.by_name(name)
