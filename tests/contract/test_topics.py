"""The topic contract: unique names, types that exist, QoS policy as documented."""

import importlib

import pytest

from ccisac_msgs_py import convert, topics


def test_names_unique_and_types_importable():
    names = [t.name for t in topics.ALL_TOPICS]
    assert len(names) == len(set(names))
    for t in topics.ALL_TOPICS:
        pkg, sub, cls = t.msg_type.split("/")
        assert sub == "msg"
        assert getattr(importlib.import_module(f"{pkg}.msg"), cls) is t.msg_class


def test_qos_policy():
    assert topics.IMAGE.qos.reliability is topics.Reliability.BEST_EFFORT
    for t in (topics.TRUTH, topics.DETECTION, topics.CROP, topics.VSI, topics.ESI, topics.MSI, topics.BEAM):
        assert t.qos.reliability is topics.Reliability.RELIABLE
    q = topics.STATE.to_rclpy()
    assert q.depth == topics.STATE.depth


def test_every_data_topic_has_a_decoder():
    views = {t.name for t in topics.SPATIAL_TOPICS}  # transforms, camera model, markers: for viewers, no record
    assert set(convert.DECODERS) == {t.name for t in topics.ALL_TOPICS} - {topics.DIAGNOSTICS_TOPIC.name} - views


def test_unknown_topic_is_named():
    with pytest.raises(KeyError, match="/nope"):
        topics.by_name("/nope")


def test_cli_prints_table(capsys):
    assert topics.main([]) == 0
    out = capsys.readouterr().out
    assert "/ccisac/vsi" in out and "sensor_msgs/msg/JointState" in out
