"""``replay`` / ``ccisac-replay FILE.mcap [--rate R] [--topics ...] [--loop]``: play an MCAP back onto the graph.

Like ``ros2 bag play``: republishes the recorded CDR bytes (no deserialisation) with
the recorded inter-message timing (log times), scaled by ``--rate``, each topic with
its contract QoS, so ``v2eda_node`` / ``bs_node`` can be re-run on a recorded camera
stream. Header stamps are the recorded ones (capture times of the original frames).
A damaged or foreign file stops with an error naming the file and byte offset before
anything is published.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from . import topics
from .mcap_io import McapReadError, read_messages
from .node_runtime import Param, ParameterError, declare_parameters, node_defaults

PARAMS = (
    Param("rate", "playback speed factor", lo=0.01, hi=1000.0),
    Param("topics", "topics to republish; [''] = every contract topic in the file except /diagnostics"),
    Param("loop", "start over at the end"),
    Param("discovery_wait_s", "wait for subscribers before the first message [s]", lo=0.0, hi=60.0),
)


def check_file(path: Path) -> dict[str, int]:
    """Read the whole file once: message count per topic, or McapReadError naming file and offset."""
    counts: dict[str, int] = {}
    for rec in read_messages(path):
        counts[rec.topic] = counts.get(rec.topic, 0) + 1
    return counts


def replayable(counts: dict[str, int], names: list[str] | None) -> list[topics.Topic]:
    """The contract topics of the file to republish (all but /diagnostics unless asked for)."""
    out = []
    for name in counts:
        try:
            t = topics.by_name(name)
        except KeyError:
            continue  # not a contract topic (e.g. /rosout): not ours to replay
        if (names is None and t is not topics.DIAGNOSTICS_TOPIC) or (names is not None and name in names):
            out.append(t)
    return out


def play(publishers: dict, path: Path, rate: float, loop: bool, stop=lambda: False) -> int:
    """Publish the messages of ``path`` on ``publishers`` (topic -> publisher) with their recorded timing."""
    published = 0
    while True:
        t_wall0 = None
        t_log0 = None
        for rec in read_messages(path, list(publishers)):
            if stop():
                return published
            if t_wall0 is None:
                t_wall0, t_log0 = time.monotonic(), rec.log_time_ns
            due = t_wall0 + (rec.log_time_ns - t_log0) / 1e9 / rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            publishers[rec.topic].publish(rec.data)
            published += 1
        if not loop or published == 0:
            return published


def main(argv: list[str] | None = None) -> int:
    import rclpy
    from rclpy.node import Node

    argv = list(sys.argv if argv is None else argv)
    parser = argparse.ArgumentParser(prog="ccisac-replay", description="Republish an MCAP recording with its timing.")
    parser.add_argument("file", type=Path, help="MCAP file (written by recorder_node or ros2 bag record)")
    parser.add_argument("--rate", type=float, default=None, help="speed factor (default 1.0)")
    parser.add_argument("--topics", nargs="+", default=None, help="only these topics")
    parser.add_argument("--loop", action="store_true", help="start over at the end")
    from rclpy.utilities import remove_ros_args

    args = parser.parse_args(remove_ros_args(argv)[1:])
    if not args.file.is_file():
        print(f"replay: {args.file}: no such file", file=sys.stderr)
        return 2
    try:
        counts = check_file(args.file)
    except McapReadError as exc:
        print(f"replay: {exc}", file=sys.stderr)
        return 2
    rclpy.init(args=argv)
    node = Node("replay")
    try:
        overrides = {k: v for k, v in (("rate", args.rate), ("loop", args.loop or None)) if v is not None}
        if args.topics:
            overrides["topics"] = args.topics
        try:
            p = declare_parameters(node, PARAMS, {**node_defaults("ccisac_msgs_py", "replay"), **overrides})
            names = [t for t in p["topics"] if t] or None
            for name in names or []:
                topics.by_name(name)
        except (ParameterError, KeyError) as exc:
            print(f"replay: invalid configuration: {exc}", file=sys.stderr)
            return 2
        chosen = replayable(counts, names)
        publishers = {t.name: node.create_publisher(t.msg_class, t.name, t.qos.to_rclpy()) for t in chosen}
        time.sleep(float(p["discovery_wait_s"]))
        total = sum(counts[t.name] for t in chosen)
        print(f"replay: {args.file}: {total} messages on {len(chosen)} topics at rate {p['rate']}", flush=True)
        published = play(publishers, args.file, float(p["rate"]), bool(p["loop"]), stop=lambda: not rclpy.ok())
        print(f"replay: published {published} messages", flush=True)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    raise SystemExit(main())
