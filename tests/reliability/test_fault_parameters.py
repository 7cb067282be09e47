"""Fault parameters of the nodes: defaults off, bad values rejected at start-up naming the parameter."""

from __future__ import annotations

import pytest

from ccisac_msgs_py.node_runtime import ParameterError, node_defaults

pytestmark = pytest.mark.reliability


def test_yaml_defaults_are_off():
    cam = node_defaults("ccisac_camera", "camera_node")
    assert cam["fault.camera_blackout"] == "" and cam["fault.occlusion"] == ""
    assert cam["fault.detector_miss_rate"] == 0.0 and cam["fault.camera_blackout_period_s"] == 0.0
    bs = node_defaults("ccisac_bs", "bs_node")
    assert bs["fault.echo_loss_bursts"] == "" and bs["fault.snr_steps"] == "" and bs["fault.clock_jitter_s"] == 0.0
    assert cam["fault.t0_ns"] == 0 and bs["fault.t0_ns"] == 0


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"fault.camera_blackout": "4:2"}, "fault.camera_blackout"),
        ({"fault.occlusion": "1:x"}, "fault.occlusion"),
        ({"fault.detector_miss_rate": 1.5}, "fault.detector_miss_rate"),
        ({"fault.camera_blackout_period_s": 5.0}, "fault.camera_blackout_duration_s"),
    ],
)
def test_camera_node_rejects_bad_fault_parameters(ros_context, overrides, match):
    from ccisac_camera.camera_node import CameraNode

    with pytest.raises(ParameterError, match=match):
        CameraNode(overrides, context=ros_context)


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        ({"fault.echo_loss_bursts": "1:3,2:4"}, "fault.echo_loss_bursts"),
        ({"fault.snr_steps": "5:0,4:1"}, "fault.snr_steps"),
        ({"fault.snr_steps": "5:500"}, "fault.snr_steps"),
        ({"fault.clock_jitter_s": -0.1}, "fault.clock_jitter_s"),
    ],
)
def test_bs_node_rejects_bad_fault_parameters(ros_context, overrides, match):
    from ccisac_bs.bs_node import BsNode

    with pytest.raises(ParameterError, match=match):
        BsNode(overrides, context=ros_context)


def test_bs_node_fault_schedule(ros_context):
    from ccisac_bs.bs_node import BsNode

    node = BsNode({"fault.echo_loss_bursts": "1:2", "fault.snr_steps": "3:-150,4:0", "fault.t0_ns": 10**18},
                  context=ros_context)
    try:
        at = [node._fault_state(10**18 + int(t * 1e9)) for t in (0.5, 1.5, 3.5, 4.5)]
        assert [a[0] for a in at] == [False, True, False, False]
        assert [a[1].cfg.echo.snr_db for a in at] == [node.base_snr_db, node.base_snr_db, -150.0, node.base_snr_db]
        assert node.diag.counters["fault.t0_ns"] == 10**18
        assert node.diag.counters["fault.echo_loss_burst.0.start_s"] == 1.0
    finally:
        node.destroy_node()


def test_occlusion_paints_the_box_with_the_sky_around_it():
    import numpy as np

    from ccisac_camera.camera_node import occlude

    rgb = np.full((100, 200, 3), 120, np.uint8)
    rgb[40:60, 90:110] = 10  # the "UAV": a dark 20x20 px blob at the centre
    occlude(rgb, (0.5, 0.5, 0.1, 0.2))
    assert np.all(rgb == 120)  # gone: the patch took the colour of its border (the sky)
    edge = np.full((50, 50, 3), 200, np.uint8)
    occlude(edge, (0.0, 0.0, 0.2, 0.2))  # a box cut by the image corner is clipped, not an error
    assert edge.dtype == np.uint8
