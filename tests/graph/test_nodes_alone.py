"""Each node of the graph run alone (`<venv>/lib/<pkg>/<exe>`), fed by a test node over DDS."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import numpy as np

from ccisac_msgs_py import convert, frames, topics
from ccisac_msgs_py.types import VSI, Crop, Detection, UAVTruth
from ros_harness import Collector, wait_for, wait_for_subscribers

LIB = Path(sys.prefix) / "lib"


def exe(pkg: str, name: str) -> Path:
    return LIB / pkg / name


def test_scene_node_publishes_truth_at_its_rate_then_ends_the_flight(ros_context, spin, processes):
    from rclpy.node import Node

    sink = Node("sink", context=ros_context)
    odom, cam = Collector(sink, topics.TRUTH), Collector(sink, topics.TRUTH_CAMERA)
    spin(sink)
    proc = processes.start(
        exe("ccisac_camera", "scene_node"),
        "--ros-args",
        "-p",
        "duration_s:=2.0",
        "-p",
        "wait_for_subscribers:=1",
        "-p",
        "seed:=5",
    )
    proc.wait(timeout=60)
    assert proc.returncode == 0, processes.output(proc)
    got = odom.wait(40, timeout_s=5.0)
    assert 40 <= len(got) <= 60  # 2 s at 30 fps, minus what was published before discovery
    truths = [convert.truth_from_msgs(o, c) for o, c in zip(got, cam.wait(len(got)))]
    stamps = [t.stamp_ns for t in truths]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    assert all(t.range_m > 10 for t in truths)


def test_camera_node_detects_the_uav_of_the_truth_it_receives(ros_context, spin, processes):
    from rclpy.node import Node

    from ccisac_camera.scene import Scene, SceneConfig

    src = Node("src", context=ros_context)
    pub_o = src.create_publisher(topics.TRUTH.msg_class, topics.TRUTH.name, topics.TRUTH.qos.to_rclpy())
    pub_c = src.create_publisher(
        topics.TRUTH_CAMERA.msg_class, topics.TRUTH_CAMERA.name, topics.TRUTH_CAMERA.qos.to_rclpy()
    )
    dets, crops = Collector(src, topics.DETECTION), Collector(src, topics.CROP)
    spin(src)
    proc = processes.start(
        exe("ccisac_camera", "camera_node"),
        "--ros-args",
        "-p",
        "seed:=3",
        "-p",
        "publish_image:=none",
        "-p",
        "max_frame_age_s:=0.0",
    )
    assert wait_for_subscribers(pub_c, timeout_s=30.0), processes.output(proc)
    scene = Scene(SceneConfig.from_yaml(seed=3))
    sent = [scene.truth(k) for k in range(10)]
    for t in sent:
        o, c = convert.truth_to_msgs(t)
        pub_o.publish(o)
        pub_c.publish(c)
        time.sleep(0.03)
    got = [convert.detection_from_msg(m) for m in dets.wait(len(sent), timeout_s=30.0)]
    assert [d.stamp_ns for d in got] == [t.stamp_ns for t in sent]
    in_view = [(d, t) for d, t in zip(got, sent) if t.in_view and t.visible_fraction > 0.5]
    hits = [d for d, t in in_view if d.detected and abs(d.x_c - t.box_xywh[0]) < 0.05]
    assert len(hits) >= 0.8 * len(in_view)
    assert len(crops.wait(len(hits), timeout_s=5.0)) >= len(hits)


def test_v2eda_node_turns_detections_into_vsi(ros_context, spin, processes):
    from rclpy.node import Node

    src = Node("src", context=ros_context)
    pub_d = src.create_publisher(topics.DETECTION.msg_class, topics.DETECTION.name, topics.DETECTION.qos.to_rclpy())
    pub_c = src.create_publisher(topics.CROP.msg_class, topics.CROP.name, topics.CROP.qos.to_rclpy())
    vsis = Collector(src, topics.VSI)
    spin(src)
    proc = processes.start(exe("ccisac_bs", "v2eda_node"))
    assert wait_for_subscribers(pub_c, timeout_s=30.0), processes.output(proc)
    crop = Crop(100, np.full((64, 64, 3), 180, np.uint8))
    pub_c.publish(convert.crop_to_msg(crop))
    pub_d.publish(convert.detection_to_msg(Detection(100, True, 0.5, 0.5, 0.02, 0.01, 0.95)))
    pub_d.publish(convert.detection_to_msg(Detection.none(200)))
    pub_d.publish(convert.detection_to_msg(Detection(300, True, 0.3, 0.6, 0.02, 0.01, 0.9)))  # its crop never comes
    got = {v.stamp_ns: v for v in (convert.vsi_from_msg(m) for m in vsis.wait(3, timeout_s=20.0))}
    assert set(got) == {100, 200, 300}, processes.output(proc)
    assert got[100].valid and frames.FOV_WINDOW.contains(got[100].theta_rad, got[100].phi_rad)
    assert got[100].score == 0.95
    assert not got[200].valid and not got[300].valid


def test_bs_node_tracks_a_uav_given_truth_and_vsi(ros_context, spin, processes):
    from rclpy.node import Node

    src = Node("src", context=ros_context)
    pub_t = src.create_publisher(topics.TRUTH.msg_class, topics.TRUTH.name, topics.TRUTH.qos.to_rclpy())
    pub_v = src.create_publisher(topics.VSI.msg_class, topics.VSI.name, topics.VSI.qos.to_rclpy())
    beams, esis = Collector(src, topics.BEAM), Collector(src, topics.ESI)
    spin(src)
    # Each frame's VSI is sent before its truth, and the next frame only once this one's beam is out, with the
    # longest VSI wait: every slot runs with its own VSI whatever the host's load (a VSI that came after its
    # slot's vsi_wait_s, 0.1 s by default, turned the first slot IDLE on a loaded host).
    proc = processes.start(exe("ccisac_bs", "bs_node"), "--ros-args", "-p", "codebook.level:=4",
                           "-p", "vsi_wait_s:=1.0")
    assert wait_for_subscribers(pub_v, timeout_s=30.0), processes.output(proc)
    assert wait_for_subscribers(pub_t, timeout_s=30.0), processes.output(proc)
    theta, phi, d = math.radians(128.0), math.radians(42.0), 100.0
    bad = convert.vsi_to_msg(VSI(5, True, theta, phi, 0.9))
    bad.position[1] = float("nan")
    pub_v.publish(bad)  # hostile input: counted as rejected, the node carries on
    for k in range(15):
        stamp = 1_000_000_000 + k * 33_333_333
        th = theta + 0.002 * k
        pos = frames.bs_polar_to_enu(th, phi, d)
        truth = UAVTruth(stamp, tuple(pos), (3.0, -2.0, 0.0))
        pub_v.publish(convert.vsi_to_msg(VSI(stamp, True, th + 0.01, phi - 0.01, 0.9)))
        pub_t.publish(convert.truth_to_msgs(truth)[0])
        assert len(beams.wait(k + 1, timeout_s=30.0)) == k + 1, processes.output(proc)
    got = [convert.beam_from_msg(m) for m in beams.wait(15, timeout_s=30.0)]
    assert len(got) == 15, processes.output(proc)
    assert got[0].phase.name == "SEARCH" and got[0].hit
    assert all(b.phase.name == "TRACK" for b in got[1:]) and all(b.hit for b in got)
    errs = [
        abs(e.theta_rad - (theta + 0.002 * i)) for i, e in enumerate(convert.esi_from_msg(m) for m in esis.wait(15))
    ]
    assert np.median(errs) < math.radians(1.0)


def test_bs_node_searches_around_a_late_vsi_when_no_target_is_known(ros_context, spin, processes):
    # The wiring of bs_node's slot scheduler over DDS: a VSI that comes after its slot ran steers the next
    # slot's search while no target is known. Each input waits for bs_node's output to the one before, so
    # the host's load cannot decide what is late. Every timing rule is tested on a fake clock, with the
    # real tracker too, in tests/bs/test_slot_scheduler.py.
    from rclpy.node import Node

    src = Node("src", context=ros_context)
    pub_t = src.create_publisher(topics.TRUTH.msg_class, topics.TRUTH.name, topics.TRUTH.qos.to_rclpy())
    pub_v = src.create_publisher(topics.VSI.msg_class, topics.VSI.name, topics.VSI.qos.to_rclpy())
    beams, diags = Collector(src, topics.BEAM), Collector(src, topics.DIAGNOSTICS_TOPIC)
    spin(src)
    proc = processes.start(exe("ccisac_bs", "bs_node"), "--ros-args", "-p", "codebook.level:=4")
    assert wait_for_subscribers(pub_v, timeout_s=30.0), processes.output(proc)
    theta, phi, d = math.radians(128.0), math.radians(42.0), 100.0

    def late_vsis() -> int:
        values = [kv for arr in list(diags.messages) for st in arr.status if st.name.endswith("bs_node")
                  for kv in st.values if kv.key == "late_vsi"]
        return int(values[-1].value) if values else 0

    for k in range(2):
        stamp = 1_000_000_000 + k * 33_333_333
        pub_t.publish(convert.truth_to_msgs(UAVTruth(stamp, tuple(frames.bs_polar_to_enu(theta, phi, d)),
                                                     (0.0, 0.0, 0.0)))[0])
        assert len(beams.wait(k + 1, timeout_s=30.0)) == k + 1, processes.output(proc)  # the slot ran (no VSI)
        pub_v.publish(convert.vsi_to_msg(VSI(stamp, True, theta + 0.01, phi - 0.01, 0.9)))  # ... then it comes
        assert wait_for(lambda k=k: late_vsis() >= k + 1, timeout_s=30.0), processes.output(proc)
    got = [convert.beam_from_msg(m) for m in beams.messages]
    # its diagnostics say its read-only scan mode first (Diagnostics.info; ccisac-eval names the closed loop by it)
    first = [st.values[0] for arr in list(diags.messages) for st in arr.status if st.name.endswith("bs_node")]
    assert first and all((kv.key, kv.value) == (topics.CONFIG_SCAN_MODE_KEY, "diffusive") for kv in first)
    assert got[0].phase.name == "IDLE"  # nothing known yet, no VSI: no scan
    assert got[1].phase.name == "SEARCH" and got[1].hit, got  # around the late VSI of frame 0
