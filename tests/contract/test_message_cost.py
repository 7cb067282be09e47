"""The cheap serialisers the nodes publish with (docs/graph.md, "Per-message cost") against the messages built the
old way: every field the same, floats bit for bit, for the same inputs.

The references below are the builders as they were before the CDR paths (Python messages, numpy rotation) kept
small here; each comparison decodes both byte strings with rclpy and compares every field. Fast-CDR leaves the
padding bytes of ``serialize_message`` uninitialised (two serialisations of one message may differ there), so the
bytes are compared for length, and the new bytes (templates and writers with zero padding, the same in every run)
for zeros wherever the two differ.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from geometry_msgs.msg import TransformStamped
from nav_msgs.msg import Odometry
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker, MarkerArray

from ccisac_msgs_py import convert, frames, spatial
from ccisac_msgs_py.types import (
    ESI,
    MSI,
    VSI,
    BeamDecision,
    ContractError,
    Method,
    Phase,
    ScanStage,
    SlotResources,
    UAVTruth,
)

# --- the old builders (reference) ---------------------------------------------------------------


def old_record(kind: str, stamp_ns: int, values: dict) -> JointState:
    names = convert.RECORD_FIELDS[kind]
    msg = JointState()
    msg.header.stamp = convert.stamp_to_msg(stamp_ns)
    msg.header.frame_id = convert.RECORD_FRAMES[kind]
    msg.name = list(names)
    msg.position = [float(values[n]) for n in names]
    msg.velocity = [math.nan] * len(names)
    msg.effort = [math.nan] * len(names)
    return msg


def old_rotate(q_xyzw, vec, inverse: bool = False) -> np.ndarray:
    x, y, z, w = q_xyzw
    if inverse:
        x, y, z = -x, -y, -z
    u = np.array([x, y, z])
    v = np.asarray(vec, dtype=float)
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def old_truth(truth: UAVTruth) -> tuple[Odometry, JointState]:
    odom = Odometry()
    odom.header.stamp = convert.stamp_to_msg(truth.stamp_ns)
    odom.header.frame_id = frames.BS_FRAME
    odom.child_frame_id = frames.UAV_FRAME
    p = odom.pose.pose.position
    p.x, p.y, p.z = truth.position_enu_m
    o = odom.pose.pose.orientation
    o.x, o.y, o.z, o.w = truth.attitude_xyzw
    vb = old_rotate(truth.attitude_xyzw, truth.velocity_enu_mps, inverse=True)
    lin = odom.twist.twist.linear
    lin.x, lin.y, lin.z = (float(c) for c in vb)
    xc, yc, w, h = truth.box_xywh
    cam = old_record("truth_camera", truth.stamp_ns, {
        "in_view": truth.in_view, "x_c": xc, "y_c": yc, "w": w, "h": h, "visible_fraction": truth.visible_fraction,
        "flight_id": truth.flight_id, "frame_index": truth.frame_index})
    return odom, cam


def old_transform(stamp_ns: int, translation_m, rotation_xyzw) -> TransformStamped:
    t = np.asarray(translation_m, dtype=float).reshape(3)
    q = np.asarray(rotation_xyzw, dtype=float).reshape(4)
    q = q / float(np.linalg.norm(q))
    msg = TransformStamped()
    msg.header.stamp = convert.stamp_to_msg(int(stamp_ns))
    msg.header.frame_id = frames.BS_FRAME
    msg.child_frame_id = frames.UAV_FRAME
    tr = msg.transform.translation
    tr.x, tr.y, tr.z = (float(c) for c in t)
    r = msg.transform.rotation
    r.x, r.y, r.z, r.w = (float(c) for c in q)
    return msg


def old_slot_markers(stamp_ns, scanned, chosen, hit, *, vsi=None, esi=None, msi=None, label="",
                     range_m=spatial.BEAM_MARKER_RANGE_M) -> MarkerArray:
    s, mk, pts = spatial, spatial._marker, spatial._points
    out = []
    m = mk(stamp_ns, frames.BS_FRAME, s.NS_SCANNED, Marker.LINE_LIST, s.COLOURS[s.NS_SCANNED])
    if scanned:
        m.scale.x = s.SCANNED_LINE_M
        m.points = pts(s.cell_segments(scanned, range_m, s.SCANNED_EDGE_SAMPLES).reshape(-1, 3))
    else:
        m.action = Marker.DELETE
    out.append(m)
    m = mk(stamp_ns, frames.BS_FRAME, s.NS_CHOSEN, Marker.LINE_LIST, s.COLOURS["chosen_hit" if hit else "chosen_miss"])
    if chosen is not None:
        m.scale.x = s.CHOSEN_LINE_M
        m.points = pts(s.cell_segments(chosen, range_m))
    else:
        m.action = Marker.DELETE
    out.append(m)
    for ns, angles in ((s.NS_VSI, vsi), (s.NS_ESI, esi), (s.NS_MSI, msi)):
        m = mk(stamp_ns, frames.BS_FRAME, ns, Marker.ARROW, s.COLOURS[ns])
        if angles is not None:
            m.scale.x, m.scale.y, m.scale.z = s.RAY_ARROW_M
            m.points = pts(s.ray_points(angles[0], angles[1], s.RAY_LENGTH_M))
        else:
            m.action = Marker.DELETE
        out.append(m)
    m = mk(stamp_ns, frames.BS_FRAME, s.NS_ESI_RANGE, Marker.SPHERE, s.COLOURS[s.NS_ESI_RANGE])
    if esi is not None and esi[2] > 0:
        m.scale.x = m.scale.y = m.scale.z = s.ESI_POINT_M
        p = frames.bs_polar_to_enu(esi[0], esi[1], esi[2])
        m.pose.position.x, m.pose.position.y, m.pose.position.z = (float(c) for c in p)
    else:
        m.action = Marker.DELETE
    out.append(m)
    m = mk(stamp_ns, frames.BS_FRAME, s.NS_LABEL, Marker.TEXT_VIEW_FACING, s.COLOURS[s.NS_LABEL])
    m.scale.z = s.LABEL_HEIGHT_M
    m.pose.position.z = -s.LABEL_HEIGHT_M
    m.text = label
    if not label:
        m.action = Marker.DELETE
    out.append(m)
    return MarkerArray(markers=out)


# --- comparison ----------------------------------------------------------------------------------


def differences(a, b, path: str = "msg") -> str:
    """'' when two decoded messages hold the same values (floats bit for bit), else the first difference."""
    if hasattr(a, "get_fields_and_field_types"):
        if type(a) is not type(b):
            return f"{path}: {type(a).__name__} != {type(b).__name__}"
        for f in a.get_fields_and_field_types():
            d = differences(getattr(a, f), getattr(b, f), f"{path}.{f}")
            if d:
                return d
        return ""
    if isinstance(a, (float, np.floating)) or isinstance(b, (float, np.floating)):
        return "" if struct.pack("<d", float(a)) == struct.pack("<d", float(b)) else f"{path}: {a!r} != {b!r}"
    if isinstance(a, (str, bytes, int, np.integer)):
        return "" if a == b else f"{path}: {a!r} != {b!r}"
    la, lb = list(a), list(b)
    if len(la) != len(lb):
        return f"{path}: {len(la)} != {len(lb)} items"
    for i, (x, y) in enumerate(zip(la, lb)):
        d = differences(x, y, f"{path}[{i}]")
        if d:
            return d
    return ""


def assert_same_wire(old_msg, new_cdr: bytes, cls, *, zero_padding: bool = False) -> None:
    """``new_cdr`` carries the same message as ``old_msg`` serialised by rclpy (module docstring); with
    ``zero_padding`` (the hand-written encoders) the bytes differ only where the new ones are zero."""
    ref = serialize_message(old_msg)
    assert isinstance(new_cdr, bytes) and len(new_cdr) == len(ref)
    diff = differences(deserialize_message(ref, cls), deserialize_message(new_cdr, cls))
    assert not diff, diff
    if zero_padding:
        assert all(new_cdr[i] == 0 for i in range(len(ref)) if new_cdr[i] != ref[i])


def random_stamp(rng) -> int:
    return int(rng.integers(0, 2**31 - 1)) * convert.NS_PER_S + int(rng.integers(0, convert.NS_PER_S))


# --- the tests -----------------------------------------------------------------------------------


def test_records_are_the_old_messages():
    rng = np.random.default_rng(11)
    u = lambda lo, hi: float(rng.uniform(lo, hi))  # noqa: E731
    for _ in range(120):
        st, valid = random_stamp(rng), bool(rng.random() < 0.7)
        level = int(rng.integers(2, 7))
        cases = [
            (VSI(st, valid, u(0, 2 * math.pi), u(-1.5, 1.5), u(0, 1)), convert.vsi_to_cdr, "vsi"),
            (ESI(st, valid, u(0, 2 * math.pi), u(-1.5, 1.5), u(-30, 30), u(0, 400), u(0, 30)), convert.esi_to_cdr,
             "esi"),
            (MSI(st, valid, Method(int(rng.choice([int(m) for m in Method]))), u(0, 2 * math.pi), u(-1.5, 1.5),
                 bool(rng.random() < .5)), convert.msi_to_cdr, "msi"),
            (BeamDecision(st, level, int(rng.integers(1, 2**level + 1)), int(rng.integers(1, 2**level + 1)),
                          int(rng.integers(0, 99)), Phase(int(rng.choice([int(p) for p in Phase]))), valid,
                          ScanStage(int(rng.choice([int(s) for s in ScanStage])))), convert.beam_to_cdr, "beam"),
            (SlotResources(st, int(rng.integers(0, 99)), u(0, 5), u(0, 20), u(0, 5), u(0, 20), int(rng.integers(0, 9))),
             convert.resources_to_cdr, "resources"),
        ]
        for obj, to_cdr, kind in cases:
            values = {k: (int(v) if isinstance(v, (Method, Phase, ScanStage)) else v) for k, v in obj.__dict__.items()}
            ref = old_record(kind, obj.stamp_ns, values)
            assert_same_wire(ref, to_cdr(obj), JointState, zero_padding=True)
            assert_same_wire(ref, serialize_message(getattr(convert, f"{kind}_to_msg")(obj)), JointState)


def test_truth_is_the_old_messages():
    rng = np.random.default_rng(12)
    for _ in range(200):
        q = rng.normal(size=4)
        q = tuple(float(c) for c in q / np.linalg.norm(q))
        truth = UAVTruth(random_stamp(rng), tuple(float(c) for c in rng.normal(size=3) * 80),
                         tuple(float(c) for c in rng.normal(size=3) * 10.0 ** rng.integers(-2, 2)), q,
                         in_view=bool(rng.random() < .5), box_xywh=tuple(float(c) for c in rng.uniform(0, 1, 4)),
                         visible_fraction=float(rng.uniform()), flight_id=int(rng.integers(0, 99)),
                         frame_index=int(rng.integers(0, 10**6)))
        odom_ref, cam_ref = old_truth(truth)
        odom, cam = convert.truth_to_cdr(truth)
        assert_same_wire(odom_ref, odom, Odometry, zero_padding=True)
        assert_same_wire(cam_ref, cam, JointState, zero_padding=True)
        odom_msg, cam_msg = convert.truth_to_msgs(truth)
        assert_same_wire(odom_ref, serialize_message(odom_msg), Odometry)
        assert_same_wire(cam_ref, serialize_message(cam_msg), JointState)


def test_rotation_is_bit_identical_to_the_array_form():
    rng = np.random.default_rng(13)
    for i in range(5000):
        q = rng.normal(size=4)
        q = q / np.linalg.norm(q)
        v = rng.normal(size=3) * 10.0 ** rng.integers(-4, 5)
        ref = tuple(float(c) for c in old_rotate(tuple(q), tuple(v), inverse=bool(i % 2)))
        assert convert._rotate(tuple(q), tuple(v), inverse=bool(i % 2)) == ref


def test_uav_transform_and_recorded_tf_are_the_old_messages():
    rng = np.random.default_rng(14)
    for _ in range(200):
        st, t, q = random_stamp(rng), rng.normal(size=3) * 100, rng.normal(size=4)
        ref = old_transform(st, t, q)
        assert_same_wire(ref, spatial.uav_transform_cdr(st, t, q), TransformStamped, zero_padding=True)
        assert_same_wire(ref, serialize_message(spatial.uav_transform(st, t, q)), TransformStamped)
        # the recorder's /tf copy, read straight from the CDR, is what the deserialising path writes
        cdr = serialize_message(ref)
        assert spatial.tf_message_cdr_of_transform(cdr) == spatial.tf_message_cdr([ref])


def test_recorded_tf_of_other_input_takes_the_deserialising_path():
    ref = old_transform(5, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))
    cdr = serialize_message(ref)
    with pytest.raises(Exception):  # noqa: B017 - whatever rclpy raises for a cut message
        spatial.tf_message_cdr_of_transform(cdr[:20])
    longer = old_transform(5, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0))
    longer.child_frame_id = "a_much_longer_child_frame"
    assert spatial.tf_message_cdr_of_transform(serialize_message(longer)) == spatial.tf_message_cdr([longer])


def test_slot_markers_are_the_old_messages():
    rng = np.random.default_rng(15)
    labels = ["", "track s=5 beams=3 hit, mmfe", "search s=3 beams=17 miss", "é ü"]
    for i in range(100):
        n, w = int(rng.integers(0, 40)), float(rng.uniform(0.01, 0.3))
        cells = []
        for _ in range(n):
            h, v = (float(c) for c in rng.uniform(-3.3, 3.3, 2))
            cells.append((h, h + w, v, v + w))
        if n and i % 3 == 0:  # a beam scanned twice in one slot, and the chosen beam among the scanned ones
            cells.append(cells[0])
        chosen = cells[-1] if cells and rng.random() < 0.8 else None
        kw = dict(vsi=tuple(float(c) for c in rng.uniform(-3, 3, 2)) if rng.random() < .7 else None,
                  esi=(*(float(c) for c in rng.uniform(-3, 3, 2)), float(rng.uniform(-10, 200)))
                  if rng.random() < .7 else None,
                  msi=tuple(float(c) for c in rng.uniform(-3, 3, 2)) if rng.random() < .7 else None,
                  label=labels[i % len(labels)])
        st, hit = random_stamp(rng), bool(rng.random() < .5)
        ref = old_slot_markers(st, cells, chosen, hit, **kw)
        assert_same_wire(ref, spatial.slot_markers_cdr(st, cells, chosen, hit, **kw), MarkerArray, zero_padding=True)
        assert_same_wire(ref, serialize_message(spatial.slot_markers(st, cells, chosen, hit, **kw)), MarkerArray)


def test_stamps_are_written_as_rclpy_writes_them():
    """Negative stamps are refused by name; seconds past int32 wrap on the wire exactly as rclpy's field does."""
    with pytest.raises(ContractError, match="stamp_ns"):
        convert.stamp_parts(-1)
    with pytest.raises(ContractError, match="stamp_ns"):
        spatial.slot_markers_cdr(-5, [], None, False)
    for st in (2**31 * convert.NS_PER_S, (2**32 - 1) * convert.NS_PER_S + 7, 2**32 * convert.NS_PER_S + 9):
        vsi = VSI(st, True, 1.0, 0.5, 0.9)
        assert_same_wire(old_record("vsi", st, vsi.__dict__), convert.vsi_to_cdr(vsi), JointState, zero_padding=True)
        assert_same_wire(old_transform(st, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)),
                         spatial.uav_transform_cdr(st, (1.0, 2.0, 3.0), (0.0, 0.0, 0.0, 1.0)), TransformStamped,
                         zero_padding=True)
        assert_same_wire(old_slot_markers(st, [], None, True, label="x"),
                         spatial.slot_markers_cdr(st, [], None, True, label="x"), MarkerArray, zero_padding=True)
    with pytest.raises(ValueError, match="translation_m"):
        spatial.uav_transform_cdr(0, (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0))
