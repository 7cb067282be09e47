"""``topic_echo_node`` / ``ccisac-topic-echo``: watch the ccisac topics and check every message against the contract.

ros2cli is not on PyPI; this node is the venv user's ``ros2 topic echo`` for the graph,
with the contract's validation: each message is decoded by its topic's converter
(``convert.DECODERS``), valid ones are counted (and printed with ``verbose``), invalid
ones are counted as rejected with a rate-limited log line naming the problem.

The names ``echo_node`` / ``ccisac-echo`` still start it (:func:`main_old_name`, with a notice): in this
project "echo" is the radar echo (``ccisac-echo-check``, ``ccisac-echo-plots``), so the watcher was
renamed; the old names go away in the next release.
"""

from __future__ import annotations

import sys
from collections import defaultdict

from rclpy.node import Node

from . import cli, topics
from .convert import DECODERS
from .node_runtime import Diagnostics, Param, RateLimitedLog, declare_parameters, node_defaults, run_node
from .types import ContractError

PARAMS = (
    Param("topics", "contract topics to watch; [''] = all ccisac topics"),
    Param("verbose", "print every decoded message"),
    Param("max_messages", "exit after this many valid messages (0 = never)", lo=0, hi=2**31 - 1),
)


class TopicEchoNode(Node):
    """Subscribes to contract topics, validates every message, counts valid/rejected per topic."""

    def __init__(self, overrides: dict | None = None, **node_kwargs):
        super().__init__("topic_echo_node", **node_kwargs)
        defaults = {**node_defaults("ccisac_msgs_py", "topic_echo_node"), **(overrides or {})}
        p = declare_parameters(self, PARAMS, defaults)
        names = [t for t in p["topics"] if t] or [t.name for t in topics.ALL_TOPICS if t.name in DECODERS]
        unknown = [n for n in names if n not in DECODERS]
        if unknown:
            from .node_runtime import ParameterError

            raise ParameterError(
                f"parameter 'topics': not ccisac contract topics: {unknown}; known: {sorted(DECODERS)}"
            )
        self.verbose = bool(p["verbose"])
        self.max_messages = int(p["max_messages"])
        self.valid: dict[str, int] = defaultdict(int)
        self.rejected: dict[str, int] = defaultdict(int)
        self.diag = Diagnostics(self)
        self.rlog = RateLimitedLog(self.get_logger())
        for name in names:
            t = topics.by_name(name)
            self.create_subscription(
                t.msg_class, name, lambda msg, name=name: self._on_msg(name, msg), t.qos.to_rclpy()
            )
        if not self.verbose:
            self.create_timer(1.0, self._summary)

    def _on_msg(self, topic: str, msg) -> None:
        self.diag.count("received")
        try:
            obj = DECODERS[topic](msg)
        except ContractError as exc:
            self.rejected[topic] += 1
            self.diag.count("rejected")
            self.rlog.warn(topic, f"{topic}: rejected: {exc}")
            return
        self.valid[topic] += 1
        if self.verbose:
            print(f"{topic}: {obj}", flush=True)
        if self.max_messages and sum(self.valid.values()) >= self.max_messages:
            self._summary()
            raise SystemExit(0)

    def _summary(self) -> None:
        parts = [
            f"{t}={self.valid[t]}" + (f"(-{self.rejected[t]})" if self.rejected[t] else "")
            for t in sorted(set(self.valid) | set(self.rejected))
        ]
        print("valid(-rejected): " + (" ".join(parts) if parts else "no messages yet"), flush=True)


#: The node class, for running several nodes in one process (ccisac-launch --single-process).
NODE_CLASS = TopicEchoNode


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv if argv is None else argv)
    parser = cli.ArgumentParser(
        prog="ccisac-topic-echo",
        description="Watch ccisac topics and validate every message against the contract "
        "(ROS parameters: topics, verbose, max_messages; pass them with --ros-args -p name:=value).",
    )
    parser.add_argument("--topic", action="append", default=[], help="topic to watch (repeatable; default all)")
    parser.add_argument("--verbose", action="store_true", help="print every message")
    parser.add_argument("--count", type=int, default=None, help="exit after this many valid messages")
    from rclpy.utilities import remove_ros_args

    args = parser.parse_args(remove_ros_args(argv)[1:])
    overrides: dict = {}
    if args.topic:
        overrides["topics"] = args.topic
    if args.verbose:
        overrides["verbose"] = True
    if args.count is not None:
        overrides["max_messages"] = args.count

    def factory(_rest):
        return TopicEchoNode(overrides)

    try:
        return run_node(factory, argv, name="topic_echo_node")
    except SystemExit as exc:
        return int(exc.code or 0)


#: The executables that still start this node under its old name, and the release that drops them.
OLD_NAMES = ("echo_node", "ccisac-echo")
OLD_NAMES_REMOVED_IN = "0.2.0"


def main_old_name(argv: list[str] | None = None) -> int:
    """``echo_node`` / ``ccisac-echo``: the same as :func:`main`, after a notice naming the new command."""
    print(
        f"note: {'/'.join(OLD_NAMES)} is now topic_echo_node / ccisac-topic-echo; the old names are removed "
        f"in {OLD_NAMES_REMOVED_IN}",
        file=sys.stderr,
    )
    return main(argv)


if __name__ == "__main__":
    raise SystemExit(main())
