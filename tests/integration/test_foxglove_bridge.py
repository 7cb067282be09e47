"""foxglove_bridge_node: a WebSocket client (subprotocol foxglove.sdk.v1) sees every contract topic advertised
with its ros2msg schema, subscribes, and receives the CDR of what the graph published; a late client still gets
the camera's transient-local transform. In process (a test publisher), and with the graph (ccisac-launch
--foxglove, lockstep)."""

from __future__ import annotations

import asyncio
import json
import signal
import socket
import struct
import subprocess
import sys
import time

import numpy as np
import pytest
from rclpy.serialization import deserialize_message

from ccisac_msgs_py import convert, schemas, spatial, topics
from ccisac_msgs_py.node_runtime import ParameterError
from ccisac_msgs_py.types import VSI
from ros_harness import wait_for, wait_for_subscribers

websockets = pytest.importorskip("websockets")
SUBPROTOCOL = "foxglove.sdk.v1"  # what foxglove-sdk 0.30 speaks (the legacy foxglove.websocket.v1 is refused)
#: Bound on each wait for the server [s] (events, not sleeps: a wait ends as soon as its message comes).
WAIT_S = 20.0


class Client:
    """A minimal Foxglove WebSocket client: the advertised channels, subscriptions, binary message frames."""

    def __init__(self, ws):
        self.ws = ws
        self.channels: dict[str, dict] = {}
        self.subs: dict[int, str] = {}

    async def advertised(self, names: set[str]) -> dict[str, dict]:
        while not names <= set(self.channels):
            msg = await asyncio.wait_for(self.ws.recv(), WAIT_S)
            if isinstance(msg, str):
                op = json.loads(msg)
                if op["op"] == "advertise":
                    self.channels.update({c["topic"]: c for c in op["channels"]})
        return self.channels

    async def subscribe(self, topic: str) -> None:
        sub_id = len(self.subs) + 1
        self.subs[sub_id] = topic
        op = {"op": "subscribe", "subscriptions": [{"id": sub_id, "channelId": self.channels[topic]["id"]}]}
        await self.ws.send(json.dumps(op))

    async def message(self, topic: str) -> tuple[int, bytes]:
        """The next MessageData frame of ``topic``: (log time [ns], CDR payload)."""
        while True:
            msg = await asyncio.wait_for(self.ws.recv(), WAIT_S)
            if isinstance(msg, bytes) and msg[0] == 1:  # opcode 1: MessageData
                sub_id, log_time = struct.unpack_from("<IQ", msg, 1)
                if self.subs.get(sub_id) == topic:
                    return log_time, msg[13:]


def connect(port: int):
    return websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], open_timeout=WAIT_S)


def test_channels_schemas_and_messages(ros_context, spin, request):
    from rclpy.node import Node

    from ccisac_bringup.foxglove_bridge_node import FoxgloveBridgeNode

    src = Node("test_source", context=ros_context)
    # a latched publisher left alive (a failed test's traceback keeps the node) would feed later tests' graphs;
    # once spun, the spinner destroys it
    spun = []
    request.addfinalizer(lambda: None if spun else src.destroy_node())
    static = src.create_publisher(topics.TF_CAMERA.msg_class, topics.TF_CAMERA.name, topics.TF_CAMERA.qos.to_rclpy())
    tf = spatial.camera_transform(7, (70.0, -70.0, 0.0), np.eye(3))
    static.publish(tf)  # before the bridge exists: transient local brings it to the bridge, the bridge to clients
    bridge = FoxgloveBridgeNode({"port": 0}, context=ros_context)
    try:
        vsi_pub = src.create_publisher(topics.VSI.msg_class, topics.VSI.name, topics.VSI.qos.to_rclpy())
        spin(bridge, src)
        spun.append(True)
        assert wait_for_subscribers(vsi_pub, timeout_s=WAIT_S)
        assert wait_for(lambda: topics.TF_CAMERA.name in bridge.latched, WAIT_S)
        sent = VSI(123_456_789, True, 2.25, 0.61, 0.93)

        async def session():
            async with connect(bridge.port) as ws:
                assert ws.subprotocol == SUBPROTOCOL
                c = Client(ws)
                served = (*topics.ALL_TOPICS, topics.TF, topics.TF_STATIC)  # /tf, /tf_static: TF_RECORDED_AS
                channels = await c.advertised({t.name for t in served})
                assert set(channels) == {t.name for t in served}
                for t in served:
                    ch = channels[t.name]
                    name = schemas.ros_type_name(t.msg_type)
                    assert (ch["encoding"], ch["schemaEncoding"], ch["schemaName"]) == ("cdr", "ros2msg", name)
                    assert ch["schema"] == schemas.schema_text(name), t.name
                await c.subscribe(topics.VSI.name)
                await c.subscribe(topics.TF_CAMERA.name)
                await c.subscribe(topics.TF_STATIC.name)
                # the latched transform comes on subscription; the server handled the VSI subscription before it
                _, data = await c.message(topics.TF_CAMERA.name)
                got = deserialize_message(data, topics.TF_CAMERA.msg_class)  # (CDR padding bytes are unspecified)
                np.testing.assert_array_equal(spatial.transform_matrix(got), spatial.transform_matrix(tf))
                assert (got.header, got.child_frame_id) == (tf.header, tf.child_frame_id)
                _, data = await c.message(topics.TF_STATIC.name)  # the same transform as a tf2_msgs/TFMessage
                assert data == spatial.tf_message_cdr([tf])
                vsi_pub.publish(convert.vsi_to_msg(sent))
                _, data = await c.message(topics.VSI.name)
                return data

        data = asyncio.run(session())
        got = convert.vsi_from_msg(deserialize_message(data, topics.VSI.msg_class))
        assert got == sent
        assert bridge.diag.counters["forwarded"] >= 2 and not bridge.diag.counters.get("forward_errors")
    finally:
        bridge.close()


def test_bad_parameters_are_named(ros_context):
    from ccisac_bringup.foxglove_bridge_node import FoxgloveBridgeNode

    with pytest.raises(ParameterError, match="/nope"):
        FoxgloveBridgeNode({"topics": ["/nope"], "port": 0}, context=ros_context)
    first = FoxgloveBridgeNode({"port": 0}, context=ros_context)
    try:
        with pytest.raises(ParameterError, match=f"cannot serve on 127.0.0.1:{first.port}"):
            FoxgloveBridgeNode({"port": first.port}, context=ros_context)
    finally:
        first.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_ccisac_launch_foxglove_serves_the_running_graph(tmp_path):
    """The flight is long (lockstep, 60 s of frames): the client is served while it runs, then the launcher is
    stopped with SIGTERM (as Ctrl-C), so nothing depends on how fast the host starts the bridge."""
    port = free_port()
    config = tmp_path / "fox.yaml"
    config.write_text(f"foxglove_bridge_node:\n  ros__parameters:\n    port: {port}\n")
    out_dir = tmp_path / "run"
    args = ["--foxglove", "--config", str(config), "--clock", "lockstep", "--duration", "60", "--fps", "10",
            "--seed", "7", "--out", str(out_dir)]
    proc = subprocess.Popen([sys.executable, "-m", "ccisac_bringup.launcher", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True)

    async def session():
        deadline = time.monotonic() + 120.0
        while True:  # the bridge serves once its process is up: retry the connection until then
            try:
                ws = await connect(port)
                break
            except OSError:
                assert proc.poll() is None and time.monotonic() < deadline, "the bridge never served"
                await asyncio.sleep(0.2)
        async with ws:
            c = Client(ws)
            await c.advertised({topics.BS_MARKERS.name, topics.TF_CAMERA.name})
            await c.subscribe(topics.BS_MARKERS.name)
            await c.subscribe(topics.TF_CAMERA.name)
            got = {}
            for name in (topics.TF_CAMERA.name, topics.BS_MARKERS.name):
                got[name] = (await c.message(name))[1]
            return got

    try:
        got = asyncio.run(session())
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, out[-4000:]
    summary = json.loads((out_dir / "summary.json").read_text())
    # the bridge ran and stopped with 0 (or as a reported unclean stop: a teardown past its bound on a loaded host,
    # docs/reliability.md, "Ways a run ends")
    code = summary["node_exit_codes"]["foxglove_bridge_node"]
    assert code == 0 or "foxglove_bridge_node" in summary["unclean_stops"], summary
    tf = deserialize_message(got[topics.TF_CAMERA.name], topics.TF_CAMERA.msg_class)
    assert (tf.header.frame_id, tf.child_frame_id) == ("bs_enu", "camera_optical")
    markers = deserialize_message(got[topics.BS_MARKERS.name], topics.BS_MARKERS.msg_class)
    assert {m.ns for m in markers.markers} == set(spatial.BS_NAMESPACES)


def test_the_shipped_layout_is_current_and_names_only_the_contract():
    from pathlib import Path

    from ccisac_bringup import foxglove_layout
    from ccisac_msgs_py.convert import RECORD_FIELDS

    path = Path(__file__).resolve().parents[2] / "docs" / "foxglove" / "ccisac.json"
    assert path.read_text() == foxglove_layout.render(), (
        "docs/foxglove/ccisac.json is stale: python -m ccisac_bringup.foxglove_layout --write " + str(path))
    doc = json.loads(path.read_text())
    ids = set(doc["configById"])

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node["first"]) + leaves(node["second"])

    assert sorted(leaves(doc["layout"])) == sorted(ids)
    assert {i.split("!")[0] for i in ids} == {"Image", "3D", "Plot"}
    known = {t.name: t for t in topics.ALL_TOPICS}
    cfg = doc["configById"]
    image = cfg["Image!ccisac-camera"]["imageMode"]
    assert {image["imageTopic"], image["calibrationTopic"], *image["annotations"]} <= set(known)
    assert set(cfg["3D!ccisac-scene"]["topics"]) <= set(known)
    kinds = {topics.VSI.name: "vsi", topics.ESI.name: "esi", topics.MSI.name: "msi", topics.BEAM.name: "beam"}
    plotted = []
    for pid in (i for i in ids if i.startswith("Plot!")):
        for series in cfg[pid]["paths"]:
            topic, _, rest = series["value"].partition(".")
            if topic == foxglove_layout.TRUTH_ANGLES_TOPIC:
                assert rest in ("theta_rad", "phi_rad")
                continue
            index = int(rest.removeprefix("position[").removesuffix("]"))
            plotted.append((kinds[topic], RECORD_FIELDS[kinds[topic]][index]))
    assert {("vsi", "theta_rad"), ("esi", "phi_rad"), ("msi", "theta_rad"), ("beam", "beams_scanned")} <= set(plotted)
    script = doc["userNodes"]["ccisac-truth-angles"]["sourceCode"]
    assert f'inputs = ["{topics.TRUTH.name}"]' in script and foxglove_layout.TRUTH_ANGLES_TOPIC in script
