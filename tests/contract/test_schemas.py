"""MCAP schema text and the MCAP writer, checked against an independent reader (rosbags)."""

from pathlib import Path

import numpy as np
import pytest
from rclpy.serialization import serialize_message
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_types_from_msg, get_typestore

from ccisac_msgs_py import convert, mcap_io, schemas, topics
from ccisac_msgs_py.types import ESI, MSI, VSI, BeamDecision, Crop, Detection, Phase, SlotResources, UAVTruth

STAMP = 1_234_567_890_000


def sample_messages():
    truth = UAVTruth(
        STAMP,
        (80.0, -60.0, 120.0),
        (3.0, -4.0, 1.5),
        in_view=True,
        box_xywh=(0.4, 0.3, 0.02, 0.01),
        visible_fraction=1.0,
        flight_id=2,
        frame_index=9,
    )
    odom, cam = convert.truth_to_msgs(truth)
    img = np.arange(64 * 64 * 3, dtype=np.uint8).reshape(64, 64, 3)
    from sensor_msgs.msg import CompressedImage

    comp = CompressedImage(format="jpeg", data=b"\xff\xd8\xff\xd9")
    comp.header.stamp = convert.stamp_to_msg(STAMP)
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

    diag = DiagnosticArray(status=[DiagnosticStatus(name="n", message="ok", values=[KeyValue(key="a", value="1")])])
    return {
        topics.TRUTH.name: odom,
        topics.TRUTH_CAMERA.name: cam,
        topics.IMAGE.name: convert.rgb_to_image_msg(STAMP, np.zeros((54, 96, 3), np.uint8)),
        topics.IMAGE_COMPRESSED.name: comp,
        topics.DETECTION.name: convert.detection_to_msg(Detection(STAMP, True, 0.5, 0.4, 0.02, 0.01, 0.93)),
        topics.CROP.name: convert.crop_to_msg(Crop(STAMP, img)),
        topics.VSI.name: convert.vsi_to_msg(VSI(STAMP, True, 2.3, 0.6, 0.93)),
        topics.ESI.name: convert.esi_to_msg(ESI(STAMP, True, 2.31, 0.61, -3.0, 160.0, 17.5)),
        topics.MSI.name: convert.msi_to_msg(MSI(STAMP, True, 0, 2.31, 0.61)),
        topics.BEAM.name: convert.beam_to_msg(BeamDecision(STAMP, 4, 3, 9, 2, Phase.TRACK, True, 2)),
        topics.RESOURCES.name: convert.resources_to_msg(SlotResources(STAMP, 2, 0.53, 4.47, 0.04, 4.96, 1)),
        topics.DIAGNOSTICS_TOPIC.name: diag,
        **spatial_samples(),
    }


def spatial_samples():
    from ccisac_msgs_py import spatial

    k = [[800.0, 0.0, 480.0], [0.0, 800.0, 270.0], [0.0, 0.0, 1.0]]
    cell = (1.0, 1.2, 1.4, 1.6)
    return {
        topics.TF_CAMERA.name: spatial.camera_transform(STAMP, (70.7, -70.7, 0.0), np.eye(3)),
        topics.TF_UAV.name: spatial.uav_transform(STAMP, (80.0, -60.0, 120.0), (0.0, 0.0, 0.0, 1.0)),
        topics.CAMERA_INFO.name: spatial.camera_info(STAMP, 960, 540, k),
        topics.CAMERA_FRUSTUM.name: spatial.frustum_markers(STAMP, 960, 540, k),
        topics.DETECTION_BOX.name: spatial.detection_box_marker(STAMP, True, (0.5, 0.4, 0.02, 0.01), (960, 540)),
        topics.BS_MARKERS.name: spatial.slot_markers(STAMP, [cell], cell, True, vsi=(2.3, 0.6), label="track"),
    }


def test_every_topic_has_a_sample():
    assert set(sample_messages()) == {t.name for t in topics.ALL_TOPICS}


def test_schema_text_layout():
    text = schemas.schema_text("nav_msgs/msg/Odometry")
    assert text.startswith(schemas.msg_text("nav_msgs/msg/Odometry").rstrip("\n"))
    blocks = text.split(schemas.SEPARATOR + "\n")
    names = [b.split("\n", 1)[0] for b in blocks[1:]]
    assert all(n.startswith("MSG: ") for n in names)
    deps = [n[5:] for n in names]
    assert len(deps) == len(set(deps))
    for needed in ("std_msgs/Header", "builtin_interfaces/Time", "geometry_msgs/Pose", "geometry_msgs/Quaternion"):
        assert needed in deps
    assert schemas.type_hash("nav_msgs/msg/Odometry").startswith("RIHS01_")


@pytest.mark.parametrize("topic", topics.ALL_TOPICS, ids=lambda t: t.name)
def test_rosbags_decodes_cdr_with_our_schema(topic):
    """rosbags parses our schema text and decodes rclpy's CDR to the same values."""
    type_name = schemas.ros_type_name(topic.msg_type)
    store = get_typestore(Stores.EMPTY)
    store.register(get_types_from_msg(schemas.schema_text(type_name), type_name))
    msg = sample_messages()[topic.name]
    decoded = store.deserialize_cdr(serialize_message(msg), type_name)
    if type_name == "visualization_msgs/msg/MarkerArray":  # no header of its own: each marker has one
        assert [m.ns for m in decoded.markers] == [m.ns for m in msg.markers]
        assert len(decoded.markers[0].points) == len(msg.markers[0].points) > 0
        decoded, msg = decoded.markers[0], msg.markers[0]
    assert decoded.header.stamp.sec == msg.header.stamp.sec
    if type_name == "sensor_msgs/msg/JointState":
        assert list(decoded.name) == list(msg.name)
        np.testing.assert_array_equal(decoded.position, msg.position)
    if type_name == "sensor_msgs/msg/Image":
        assert bytes(decoded.data) == bytes(msg.data)


def test_mcap_written_by_us_reads_back_in_rosbags(tmp_path: Path):
    path = tmp_path / "x.mcap"
    samples = sample_messages()
    with mcap_io.McapWriter(path) as w:
        for i, (name, msg) in enumerate(samples.items()):
            w.write(topics.by_name(name), msg, STAMP + i)
    with AnyReader([path]) as reader:
        seen = {}
        for conn, _ts, raw in reader.messages():
            seen[conn.topic] = reader.deserialize(raw, conn.msgtype)
            meta = conn.ext.offered_qos_profiles if hasattr(conn.ext, "offered_qos_profiles") else None
            assert meta is None or isinstance(meta, (str, list))
    assert set(seen) == set(samples)
    assert list(seen[topics.ESI.name].name) == list(samples[topics.ESI.name].name)
    # our own reader gives the same messages back through rclpy
    back = {m.topic: m.deserialize() for m in mcap_io.read_messages(path)}
    assert convert.esi_from_msg(back[topics.ESI.name]) == convert.esi_from_msg(samples[topics.ESI.name])


def test_channel_metadata_is_rosbag2_style(tmp_path: Path):
    import yaml
    from mcap.reader import make_reader

    path = tmp_path / "m.mcap"
    with mcap_io.McapWriter(path) as w:
        w.write(topics.IMAGE, sample_messages()[topics.IMAGE.name], STAMP)
        w.write(topics.VSI, sample_messages()[topics.VSI.name], STAMP)
    with open(path, "rb") as fh:
        summary = make_reader(fh).get_summary()
    assert summary is not None
    for ch in summary.channels.values():
        assert ch.message_encoding == "cdr"
        qos = yaml.safe_load(ch.metadata["offered_qos_profiles"])[0]
        expected = "best_effort" if ch.topic == topics.IMAGE.name else "reliable"
        assert qos["reliability"] == expected and qos["history"] == "keep_last"
        assert ch.metadata["topic_type_hash"].startswith("RIHS01_")
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {s.name for s in summary.schemas.values()} == {"sensor_msgs/msg/Image", "sensor_msgs/msg/JointState"}


def test_writer_rejects_wrong_type(tmp_path: Path):
    with mcap_io.McapWriter(tmp_path / "w.mcap") as w, pytest.raises(TypeError, match="/ccisac/vsi"):
        w.write(topics.VSI, sample_messages()[topics.TRUTH.name], STAMP)
