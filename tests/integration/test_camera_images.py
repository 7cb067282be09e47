"""camera_node's full frames: JPEG-encoded and published on a worker thread, in order, none lost."""

from __future__ import annotations

import cv2
import numpy as np

from ccisac_camera.scene import Scene, SceneConfig
from ccisac_msgs_py import convert


def _node(ros_context, **params):
    from ccisac_camera.camera_node import NODE_CLASS

    node = NODE_CLASS({"max_frame_age_s": 0.0, "seed": 3, **params}, context=ros_context)
    sent = []
    node.pub_img.publish = sent.append  # record what the worker thread publishes, in its order
    return node, sent


def test_compressed_frames_come_out_in_order_and_decode(ros_context):
    node, sent = _node(ros_context, publish_image="compressed")
    scene = Scene(SceneConfig.from_yaml(seed=3))
    truths = [scene.truth(k) for k in range(8)]
    try:
        for t in truths:
            node._frame(t)
    finally:
        node.destroy_node()  # waits for the frame in flight
    assert [convert.stamp_from_msg(m.header.stamp) for m in sent] == [t.stamp_ns for t in truths]
    img = cv2.imdecode(np.frombuffer(bytes(sent[-1].data), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (scene.camera.height_px, scene.camera.width_px, 3)
    assert all(m.format == "jpeg" for m in sent)


def test_a_failed_encode_is_counted_and_the_camera_goes_on(ros_context):
    node, sent = _node(ros_context, publish_image="compressed")
    scene = Scene(SceneConfig.from_yaml(seed=3))
    real = node._image_msg
    calls = []

    def flaky(stamp_ns, rgb, jpeg=None):
        calls.append(stamp_ns)
        if len(calls) == 2:
            raise RuntimeError("encoder failure")
        return real(stamp_ns, rgb, jpeg)

    node._image_msg = flaky
    try:
        for k in range(4):
            node._frame(scene.truth(k))
    finally:
        node.destroy_node()
    assert len(sent) == 3 and node.diag.counters["image_errors"] == 1
    assert node.diag.counters["published"] == 4  # every detection went out


def test_a_detector_failure_is_counted_and_the_frame_gets_no_detection(ros_context):
    node, _ = _node(ros_context, publish_image="compressed")
    scene = Scene(SceneConfig.from_yaml(seed=3))
    dets = []
    node.pub_det.publish = dets.append
    real = node.detector.detect

    def broken_once(rgb, stamp_ns):
        if not dets:
            raise RuntimeError("detector bug")
        return real(rgb, stamp_ns)

    node.detector.detect = broken_once
    try:
        for k in range(3):
            node._frame(scene.truth(k))
    finally:
        node.destroy_node()
    assert node.diag.counters["detect_errors"] == 1 and len(dets) == 3
    assert not convert.detection_from_msg(dets[0]).detected


def test_flips_parameter_reaches_the_detector_and_a_non_bool_is_rejected(ros_context):
    import pytest

    from ccisac_msgs_py.node_runtime import ParameterError

    node, _ = _node(ros_context, publish_image="compressed", flips=False)
    try:
        assert node.detector.detector.flips is False
    finally:
        node.destroy_node()
    node, _ = _node(ros_context, publish_image="compressed")
    try:
        assert node.detector.detector.flips is True  # the YAML default
    finally:
        node.destroy_node()
    from ccisac_camera.camera_node import NODE_CLASS

    with pytest.raises(ParameterError, match="flips"):
        NODE_CLASS({"flips": "yes"}, context=ros_context)
