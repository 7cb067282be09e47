"""``foxglove_bridge_node`` / ``ccisac-foxglove-bridge``: the graph's topics on a Foxglove WebSocket, live.

Optional (``ccisac-launch --foxglove`` starts it with the graph; docs/graph.md, "Foxglove"): it subscribes *raw*
(CDR bytes, no deserialisation) to every contract topic with the topic's own QoS (transient local for the
camera's mounting and frustum, so a late bridge still has them; the bridge keeps the last message of such a
topic and sends it to each client that subscribes, so a late viewer has them too) and serves each as a channel
of a
``foxglove-sdk`` WebSocket server (default ``ws://127.0.0.1:8765``: this host only), message encoding ``cdr``,
schema encoding ``ros2msg`` with the same schema text the recorder writes into the MCAP
(:func:`ccisac_msgs_py.schemas.schema_text`). The Foxglove app connects with "Open connection > Foxglove
WebSocket" and the layout docs/foxglove/ccisac.json shows the camera, the 3-D scene and the angle plots.
Log time of a message: its arrival on the node's clock (simulated time under ``--clock lockstep``).
The contract transforms are also served on ``/tf`` and ``/tf_static`` as ``tf2_msgs/msg/TFMessage``, as the
recorder writes them (``topics.TF_RECORDED_AS``, ``spatial.tf_message_cdr``).

It lives in ccisac_bringup, the system package, so neither the camera nor the BS host needs foxglove-sdk. A
message that cannot be forwarded is counted (``forward_errors``) and logged, never fatal.
"""

from __future__ import annotations

from rclpy.node import Node

from ccisac_msgs_py import schemas, spatial, topics
from ccisac_msgs_py.node_runtime import (
    Diagnostics,
    Param,
    ParameterError,
    RateLimitedLog,
    RosClock,
    declare_parameters,
    node_defaults,
    node_main,
)

PARAMS = (
    Param("host", "address the WebSocket server binds (127.0.0.1: this host only; 0.0.0.0: every interface)"),
    Param("port", "WebSocket port (0 = any free port, logged)", lo=0, hi=65535),
    Param("topics", "topics to serve; [''] = every ccisac contract topic"),
    Param("server_name", "server name shown by the Foxglove app"),
    Param("message_backlog", "outgoing messages buffered per client (the oldest dropped beyond)", lo=16,
          hi=1_000_000),
)


def channel_schema(topic: topics.Topic):
    """The ``foxglove.Schema`` of a topic: its ROS type name and the ``ros2msg`` text of the MCAP."""
    import foxglove

    name = schemas.ros_type_name(topic.msg_type)
    return foxglove.Schema(name=name, encoding="ros2msg", data=schemas.schema_text(name).encode())


class FoxgloveBridgeNode(Node):
    """Raw subscriptions to the contract topics, forwarded to a Foxglove WebSocket server."""

    def __init__(self, overrides: dict | None = None, **node_kwargs):
        super().__init__("foxglove_bridge_node", **node_kwargs)
        defaults = {**node_defaults("ccisac_bringup", "foxglove_bridge_node"), **(overrides or {})}
        p = declare_parameters(self, PARAMS, defaults)
        names = [t for t in p["topics"] if t] or [t.name for t in topics.ALL_TOPICS]
        try:
            self.topics = [topics.by_name(n) for n in names]
        except KeyError as exc:
            raise ParameterError(f"parameter 'topics': {exc.args[0]}") from None
        try:
            import foxglove
        except ImportError:
            raise ParameterError("foxglove-sdk is not installed (pip install -r requirements.lock)") from None
        self.diag = Diagnostics(self)
        self.rlog = RateLimitedLog(self.get_logger())
        self.clock = RosClock(self)
        self.fox_context = foxglove.Context()  # this node's channels only (not the process-wide default context)
        #: the last message of each transient-local topic, for the clients that subscribe after it came
        self.latched: dict[str, tuple[bytes, int]] = {}
        self.channels = {}
        try:
            self.server = foxglove.start_server(name=p["server_name"], host=p["host"], port=int(p["port"]),
                                                context=self.fox_context, server_listener=_listener(self),
                                                message_backlog_size=int(p["message_backlog"]))
        except Exception as exc:  # noqa: BLE001 - the SDK raises its own error types (port in use, bad host)
            raise ParameterError(f"cannot serve on {p['host']}:{p['port']}: {exc}") from None
        #: contract transform topic -> its /tf or /tf_static channel
        self.tf_of = {t.name: topics.TF_RECORDED_AS[t.name] for t in self.topics if t.name in topics.TF_RECORDED_AS}
        for t in (*self.topics, *self.tf_of.values()):
            self.channels[t.name] = foxglove.Channel(t.name, schema=channel_schema(t), message_encoding="cdr",
                                                     context=self.fox_context)
        for t in self.topics:
            self.create_subscription(t.msg_class, t.name, lambda data, t=t: self._on_raw(t, data), t.qos.to_rclpy(),
                                     raw=True)
        self.port = int(self.server.port)
        self.get_logger().info(f"foxglove bridge: ws://{p['host']}:{self.port} serving {len(self.topics)} topics")

    def _on_raw(self, topic: topics.Topic, data: bytes) -> None:
        data, now = bytes(data), self.clock.now_ns()
        self._forward(topic, data, now)
        tf_topic = self.tf_of.get(topic.name)
        if tf_topic is not None:
            from rclpy.serialization import deserialize_message

            try:
                cdr = spatial.tf_message_cdr([deserialize_message(data, topic.msg_class)])
            except Exception as exc:  # noqa: BLE001 - one message must not stop the bridge
                self.diag.count("forward_errors")
                self.rlog.warn("tf", f"{topic.name}: no {tf_topic.name} message: {type(exc).__name__}: {exc}")
                return
            self._forward(tf_topic, cdr, now)

    def _forward(self, topic: topics.Topic, data: bytes, now: int) -> None:
        if topic.qos.durability is topics.Durability.TRANSIENT_LOCAL:
            self.latched[topic.name] = (data, now)
        try:
            self.channels[topic.name].log(data, log_time=now)
        except Exception as exc:  # noqa: BLE001 - one message must not stop the bridge
            self.diag.count("forward_errors")
            self.rlog.warn("forward", f"{topic.name}: not forwarded: {type(exc).__name__}: {exc}")
            return
        self.diag.count("forwarded")

    def close(self) -> None:
        """Stop the WebSocket server (clients see the connection close)."""
        server, self.server = getattr(self, "server", None), None
        if server is not None:
            server.stop()


def _listener(bridge: FoxgloveBridgeNode):
    """The server listener: sends a transient-local topic's last message when a client subscribes to it (every
    subscriber gets it again: a repeated static transform or frustum changes nothing)."""
    from foxglove.websocket import ServerListener

    class Listener(ServerListener):
        def on_subscribe(self, client, channel) -> None:
            last = bridge.latched.get(channel.topic)
            if last is not None:
                bridge.channels[channel.topic].log(last[0], log_time=last[1])

    return Listener()


#: The node class, for running several nodes in one process (ccisac-launch --single-process).
NODE_CLASS = FoxgloveBridgeNode


def main(argv: list[str] | None = None) -> int:
    return node_main(FoxgloveBridgeNode, "foxglove_bridge_node",
                     "Serve the ccisac topics on a Foxglove WebSocket (foxglove-sdk) for a live view.", argv)


if __name__ == "__main__":
    raise SystemExit(main())
