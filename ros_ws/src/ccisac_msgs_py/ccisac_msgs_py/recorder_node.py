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

Taking the messages (docs/perf.md section 8): a thread of the node's own waits on the raw subscriptions and, at
each wake-up, takes every message that is ready, topic by topic in the order of ``topics``, each topic's in the
order received (``RecorderNode.TAKE_THREAD``). The executor spins the rest (the flush timer, diagnostics,
parameter services) and never sees the subscriptions: rclpy's executor rebuilt its wait set of every entity and
ran a task per message, about 3/4 of the recorder's CPU. Writes to the file are serialised by a lock.
"""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

from rclpy.node import Node

from . import cli, spatial, topics
from .mcap_io import McapWriter
from .node_runtime import (
    Diagnostics,
    Param,
    ParameterError,
    RateLimitedLog,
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


#: Longest wait [s] of the take thread's wait set between two checks of its stop flag (a stop also wakes it at once).
TAKE_WAIT_S = 1.0


def _taken_by_own_thread():
    """A callback group no executor ever runs (``can_execute`` is False): its subscriptions stay out of the executor's
    wait set, for the recorder's take thread (module docstring)."""
    from rclpy.callback_groups import CallbackGroup

    class TakenByOwnThread(CallbackGroup):
        def can_execute(self, entity) -> bool:
            return False

        def beginning_execution(self, entity) -> bool:
            return False

        def ending_execution(self, entity) -> None:
            pass

    return TakenByOwnThread()


class RecorderNode(Node):
    """Raw subscriptions to the contract topics, written to one MCAP file."""

    #: True: the node's own thread takes every ready message per wake-up (module docstring); False: the executor
    #: takes them one per callback (the recorder before docs/perf.md section 8; ``bench/message_bench.py
    #: --recorder`` measures the two side by side). The same messages are written either way.
    TAKE_THREAD = True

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
        self.rlog = RateLimitedLog(self.get_logger())  # a flood of bad messages logs one line per topic per 5 s
        self.clock = RosClock(self)  # log times: the node's clock (simulated time with use_sim_time)
        from rclpy.event_handler import SubscriptionEventCallbacks

        self._lock = threading.Lock()  # the writer: the take thread writes, the executor's timer flushes
        group = _taken_by_own_thread() if self.TAKE_THREAD else None
        self._subs = []
        for t in self.topics:
            # no QoS event handlers: rclpy's default ones are two waitables per subscription that every spin puts
            # in the wait set (38 for the contract's topics, about 2/3 of the recorder's CPU per message;
            # docs/graph.md, "Per-message cost"); an incompatible publisher is still reported by its own
            # publisher's default handler, on the publishing node
            sub = self.create_subscription(
                t.msg_class, t.name, lambda data, info, t=t: self._on_raw(t, data, info), t.qos.to_rclpy(), raw=True,
                event_callbacks=SubscriptionEventCallbacks(use_default_callbacks=False), callback_group=group,
            )
            self._subs.append((sub, t))
        self.create_timer(float(p["flush_period_s"]), self._flush, clock=steady_clock())
        self._taker = None
        if self.TAKE_THREAD:
            from rclpy.guard_condition import GuardCondition

            # a write error on the take thread ends the process from the executor's thread (SystemExit there)
            self._failed_gc = self.create_guard_condition(self._exit_failed)

            self._stop_taking = threading.Event()
            self._wake_taker = GuardCondition(None, None, self.context)  # no node's: the take thread's alone
            self._taker = threading.Thread(target=self._take_loop, name="recorder_take", daemon=True)
            self._taker.start()
        self.get_logger().info(f"recording {len(self.topics)} topics to {self.path}")

    def _take_loop(self) -> None:
        """The take thread: wait on the subscriptions, take every ready message of each (module docstring)."""
        from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

        subs = [(sub.handle, sub.msg_type, t) for sub, t in self._subs]
        timeout_ns = int(TAKE_WAIT_S * 1e9)
        ws = None
        while not self._stop_taking.is_set() and self.context.ok():
            try:
                with self.context.handle:  # the executor's guard around its wait: the context outlives it
                    if ws is None:
                        ws = _rclpy.WaitSet(len(subs), 1, 0, 0, 0, 0, self.context.handle)
                    ws.clear_entities()
                    for handle, _, _ in subs:
                        ws.add_subscription(handle)
                    ws.add_guard_condition(self._wake_taker.handle)
                    ws.wait(timeout_ns)
                    ready = ws.get_ready_entities("subscription")
                    for handle, msg_type, t in subs:
                        if handle.pointer not in ready:
                            continue
                        while not self._stop_taking.is_set():
                            taken = handle.take_message(msg_type, True)
                            if taken is None:
                                break
                            try:
                                self._on_raw(t, *taken)
                            except Exception as exc:  # one bad message must not stop the recording: log, count, go on
                                self.diag.count("record_errors")
                                self.rlog.error(t.name, f"cannot record a message of {t.name}: {exc!r}")
            except Exception:
                if self._stop_taking.is_set() or not self.context.ok():  # shut down while waiting or taking
                    return
                raise

    def _stop_take_thread(self) -> None:
        """Stop the take thread and wait for it (its message in hand is written first)."""
        if self._taker is not None:
            self._stop_taking.set()
            self._wake_taker.trigger()
            self._taker.join()
            self._taker = None

    def _on_raw(self, topic: topics.Topic, data: bytes, info) -> None:
        if self.failed is not None:
            self.diag.count("dropped_after_error")
            return
        recv = self.clock.now_ns()
        sent = info.get("source_timestamp", recv) if isinstance(info, dict) else recv
        t0 = time.perf_counter()
        try:
            with self._lock:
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
            with self._lock:
                self.writer.write_cdr(tf_topic, cdr, recv, sent)
        except OSError as exc:
            self._fail(exc)

    def _flush(self) -> None:
        if self.failed is None:
            try:
                with self._lock:
                    self.writer.flush()
            except OSError as exc:
                self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        """Stop recording after a write error: logged once, exit code 3 (from the executor's thread: on the take
        thread the exit is handed to it through a guard condition)."""
        if self.failed is not None:
            return
        self.failed = exc
        self.diag.count("write_errors")
        self.diag.message = f"recording stopped: {exc}"
        self.get_logger().error(
            f"cannot write {self.path}: {exc.strerror or exc} (errno {exc.errno}); recording stopped, "
            "the file is readable up to its last flushed chunk"
        )
        if threading.current_thread() is self._taker:
            self._stop_taking.set()
            self._failed_gc.trigger()
            return
        raise SystemExit(3)

    def _exit_failed(self) -> None:
        raise SystemExit(3)

    def close(self) -> None:
        """Finish the file (summary and index); a complete MCAP after SIGINT/SIGTERM."""
        self._stop_take_thread()
        if self.failed is None:
            try:
                self.writer.close()
            except OSError as exc:
                self.get_logger().error(f"cannot finish {self.path}: {exc}")
                return
            counts = ", ".join(f"{k}={v}" for k, v in sorted(self.writer.counts.items()))
            print(f"recorder_node: wrote {self.path}: {counts or 'no messages'}", flush=True)

    def destroy_node(self):
        self._stop_take_thread()  # before its subscriptions go
        return super().destroy_node()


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
