"""``recorder_node`` / ``ccisac-recorder``: record every ccisac topic to a rosbag2-compatible MCAP.

Subscribes *raw* (CDR bytes, no deserialisation) to each contract topic with the
topic's own QoS, and writes them with :class:`ccisac_msgs_py.mcap_io.McapWriter`
(profile ros2, ros2msg schemas, cdr, ``offered_qos_profiles`` and ``topic_type_hash``
channel metadata). Log time = receive time on the node's ROS clock, as ``ros2 bag record`` logs it:
system time, or simulated time with ``use_sim_time`` (under ``ccisac-launch --clock lockstep`` the
recording's log times are then on the time base of its header stamps, and ``ccisac-replay --clock``
plays them back as that simulated time; a message taken before the first ``/clock`` is logged at 0,
as rosbag2 does); publish time = the DDS source timestamp (host time). ``/clock`` itself is not
recorded (``topics.CLOCK``). The contract transforms (``/ccisac/tf/uav``, ``/ccisac/tf_static/camera``) are
also written on ``/tf`` and ``/tf_static`` as ``tf2_msgs/msg/TFMessage`` (``topics.TF_RECORDED_AS``).

Losing nothing:
* the open chunk is flushed every ``flush_period_s`` (host time: the bound on what SIGKILL loses holds
  under simulated time too) and whenever it exceeds
  ``chunk_size_bytes``, so SIGKILL loses at most that much and the file stays readable
  up to its last chunk;
* SIGINT/SIGTERM finish the file (summary, index): a complete MCAP; so does the death of the launcher
  that started it, SIGKILL included (``node_runtime.watch_supervisor``);
* a file left unfinished (the recorder itself killed) is rewritten into a complete one by
  ``ccisac-mcap-recover`` (``ccisac_msgs_py.mcap_recover``; ccisac-launch runs it by itself);
* a write error (disk full) is logged once with the file and the OS error, recording
  stops, the node exits non-zero, and what was flushed before stays readable.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from rclpy.node import Node

from . import cli, spatial, topics
from .mcap_io import McapWriter
from .node_runtime import (
    Diagnostics,
    Param,
    ParameterError,
    RosClock,
    declare_parameters,
    node_defaults,
    run_node,
    steady_clock,
)

PARAMS = (
    Param("output", "MCAP file to write (its directory is created)"),
    Param("topics", "topics to record; [''] = every ccisac contract topic and /diagnostics"),
    Param("chunk_size_bytes", "MCAP chunk size [bytes]", lo=4096, hi=64 * 1024 * 1024),
    Param("flush_period_s", "flush the open chunk at least this often [s]", lo=0.05, hi=60.0),
    Param("compression", "chunk compression", choices=("zstd", "lz4", "none")),
)


class RecorderNode(Node):
    """Raw subscriptions to the contract topics, written to one MCAP file."""

    def __init__(self, overrides: dict | None = None, **node_kwargs):
        super().__init__("recorder_node", **node_kwargs)
        defaults = {**node_defaults("ccisac_msgs_py", "recorder_node"), **(overrides or {})}
        p = declare_parameters(self, PARAMS, defaults)
        names = [t for t in p["topics"] if t] or [t.name for t in topics.ALL_TOPICS]
        try:
            self.topics = [topics.by_name(n) for n in names]
        except KeyError as exc:
            raise ParameterError(f"parameter 'topics': {exc.args[0]}") from None
        self.path = Path(p["output"])
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = McapWriter(self.path, chunk_size=int(p["chunk_size_bytes"]), compression=p["compression"])
        self.failed: OSError | None = None
        self.diag = Diagnostics(self)
        self.clock = RosClock(self)  # log times: the node's clock (simulated time with use_sim_time)
        from rclpy.event_handler import SubscriptionEventCallbacks

        for t in self.topics:
            # no QoS event handlers: rclpy's default ones are two waitables per subscription that every spin puts
            # in the wait set (38 for the contract's topics, about 2/3 of the recorder's CPU per message;
            # docs/graph.md, "Per-message cost"); an incompatible publisher is still reported by its own
            # publisher's default handler, on the publishing node
            self.create_subscription(
                t.msg_class, t.name, lambda data, info, t=t: self._on_raw(t, data, info), t.qos.to_rclpy(), raw=True,
                event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False),
            )
        self.create_timer(float(p["flush_period_s"]), self._flush, clock=steady_clock())
        self.get_logger().info(f"recording {len(self.topics)} topics to {self.path}")

    def _on_raw(self, topic: topics.Topic, data: bytes, info) -> None:
        if self.failed is not None:
            self.diag.count("dropped_after_error")
            return
        recv = self.clock.now_ns()
        sent = info.get("source_timestamp", recv) if isinstance(info, dict) else recv
        t0 = time.perf_counter()
        try:
            self.writer.write_cdr(topic, data, recv, sent)
        except OSError as exc:
            self._fail(exc)
            return
        self.diag.count("received")
        tf_topic = topics.TF_RECORDED_AS.get(topic.name)
        if tf_topic is not None:
            self._write_tf(tf_topic, topic, data, recv, sent)
        self.diag.latency("write", time.perf_counter() - t0)

    def _write_tf(self, tf_topic: topics.Topic, topic: topics.Topic, data: bytes, recv: int, sent: int) -> None:
        """The contract transform ``data`` again on ``/tf`` or ``/tf_static`` as a ``TFMessage``
        (``topics.TF_RECORDED_AS``; read from the CDR, not deserialised: docs/graph.md, "Per-message cost"); a
        transform that does not decode is counted, the original is kept."""
        try:
            cdr = spatial.tf_message_cdr_of_transform(data, topic.msg_class)
        except Exception:  # noqa: BLE001 - one bad message never stops the recording
            self.diag.count("tf_errors")
            return
        try:
            self.writer.write_cdr(tf_topic, cdr, recv, sent)
        except OSError as exc:
            self._fail(exc)

    def _flush(self) -> None:
        if self.failed is None:
            try:
                self.writer.flush()
            except OSError as exc:
                self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self.failed = exc
        self.diag.count("write_errors")
        self.diag.message = f"recording stopped: {exc}"
        self.get_logger().error(
            f"cannot write {self.path}: {exc.strerror or exc} (errno {exc.errno}); recording stopped, "
            "the file is readable up to its last flushed chunk"
        )
        raise SystemExit(3)

    def close(self) -> None:
        """Finish the file (summary and index); a complete MCAP after SIGINT/SIGTERM."""
        if self.failed is None:
            try:
                self.writer.close()
            except OSError as exc:
                self.get_logger().error(f"cannot finish {self.path}: {exc}")
                return
            counts = ", ".join(f"{k}={v}" for k, v in sorted(self.writer.counts.items()))
            print(f"recorder_node: wrote {self.path}: {counts or 'no messages'}", flush=True)


#: The node class, for running several nodes in one process (ccisac-launch --single-process).
NODE_CLASS = RecorderNode


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    parser = cli.ArgumentParser(
        prog="ccisac-recorder",
        description="Record every ccisac topic to a rosbag2-compatible MCAP file "
        "(ROS parameters: output, topics, chunk_size_bytes, flush_period_s, compression).",
    )
    parser.add_argument("-o", "--output", help="MCAP file to write (default: the 'output' parameter)")
    parser.add_argument("--topic", action="append", default=[], help="topic to record (repeatable; default all)")
    from rclpy.utilities import remove_ros_args

    args = parser.parse_args(remove_ros_args(argv)[1:])
    overrides: dict = {}
    if args.output:
        overrides["output"] = args.output
    if args.topic:
        overrides["topics"] = args.topic
    try:
        return run_node(lambda _rest: RecorderNode(overrides), argv, name="recorder_node")
    except SystemExit as exc:
        return int(exc.code or 0)


if __name__ == "__main__":
    raise SystemExit(main())
