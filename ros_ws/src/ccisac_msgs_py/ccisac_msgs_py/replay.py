"""``replay`` / ``ccisac-replay FILE.mcap [--rate R] [--topics ...] [--loop] [--clock [HZ]]``: play an MCAP back.

Like ``ros2 bag play``: republishes the recorded CDR bytes (no deserialisation) with
the recorded inter-message timing (log times), scaled by ``--rate``, each topic with
its contract QoS, so ``v2eda_node`` / ``bs_node`` can be re-run on a recorded camera
stream; at the end it waits (at most ``ACK_WAIT_S``) until the reliable topics' subscribers
acknowledged everything. Header stamps are the recorded ones (capture times of the original frames).
A damaged or foreign file stops with an error naming the file and byte offset before
anything is published.

``--clock [HZ]`` (parameter ``clock_hz``; as ``ros2 bag play --clock``, docs/reference.md section 6; 40 Hz
without a value): publishes ``/clock`` from the log times, the playback time ``log0 + elapsed x rate``, at HZ
while it waits between messages and, before each message, that message's log time (never backwards within
one pass; ``--loop`` starts the time over). Nodes with ``use_sim_time`` then live in the recording's time:
a recorded truth is as old, by their clock, as it was when it was recorded, not too old to use
(docs/graph.md, "Clocks").
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from . import cli, topics
from .mcap_io import McapReadError, read_messages
from .node_runtime import Param, ParameterError, declare_parameters, node_defaults

PARAMS = (
    Param("rate", "playback speed factor", lo=0.01, hi=1000.0),
    Param("topics", "topics to republish; [''] = every contract topic in the file except /diagnostics"),
    Param("loop", "start over at the end"),
    Param("discovery_wait_s", "wait for subscribers before the first message [s] (the longest wait when "
          "wait_for_subscribers > 0)", lo=0.0, hi=600.0),
    Param("wait_for_subscribers", "start once every replayed topic has this many subscribers (0 = wait "
          "discovery_wait_s)", lo=0, hi=64),
    Param("clock_hz", "publish /clock from the log times at this rate [Hz] and before each message (0 = no "
          "/clock)", lo=0.0, hi=10_000.0),
)
#: ``--clock`` without a value: the rate [Hz] of ``ros2 bag play --clock``.
DEFAULT_CLOCK_HZ = 40.0
#: Longest wait [s] at the end for the subscribers to acknowledge what was published (reliable topics): a
#: replay that exits at once can take its last messages down with its DDS writers.
ACK_WAIT_S = 2.0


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


class ClockPublisher:
    """``/clock`` of a replay: ``publish(t_ns)`` sends ``t_ns`` [ns] unless it would step back (or repeat)
    within a pass; :meth:`restart` begins a new pass (``--loop``: the time starts over)."""

    def __init__(self, publisher):
        self._pub = publisher
        self.last_ns: int | None = None
        self.published = 0

    def publish(self, t_ns: int) -> None:
        t_ns = int(t_ns)
        if self.last_ns is not None and t_ns <= self.last_ns:
            return
        from .convert import stamp_to_msg

        msg = topics.CLOCK.msg_class()
        msg.clock = stamp_to_msg(max(t_ns, 0))
        self._pub.publish(msg)
        self.last_ns = t_ns
        self.published += 1

    def restart(self) -> None:
        self.last_ns = None


def play(publishers: dict, path: Path, rate: float, loop: bool, stop=lambda: False,
         clock: ClockPublisher | None = None, clock_hz: float = 0.0) -> int:
    """Publish the messages of ``path`` on ``publishers`` (topic -> publisher) with their recorded timing;
    with ``clock``, ``/clock`` from the log times (module docstring) at ``clock_hz`` between messages."""
    published = 0
    period = 1.0 / clock_hz if clock is not None and clock_hz > 0 else None
    while True:
        t_wall0 = None
        t_log0 = None
        if clock is not None:
            clock.restart()
        for rec in read_messages(path, list(publishers)):
            if stop():
                return published
            if t_wall0 is None:
                t_wall0, t_log0 = time.monotonic(), rec.log_time_ns
            due = t_wall0 + (rec.log_time_ns - t_log0) / 1e9 / rate
            while (delay := due - time.monotonic()) > 0:
                if period is None:
                    time.sleep(delay)
                    break
                time.sleep(min(delay, period))
                if stop():
                    return published
                elapsed_ns = int((time.monotonic() - t_wall0) * rate * 1e9)
                clock.publish(min(t_log0 + elapsed_ns, rec.log_time_ns))  # the playback time, up to this message
            if clock is not None:
                clock.publish(rec.log_time_ns)  # the message's own time, before the message
            publishers[rec.topic].publish(rec.data)
            published += 1
        if not loop or published == 0:
            return published


#: Poll period [s] of the wait for subscribers.
SUBSCRIBER_POLL_S = 0.05


def wait_for_subscribers(publishers: dict, count: int, timeout_s: float, now=time.monotonic,
                         sleep=time.sleep) -> bool:
    """Wait until every publisher has ``count`` matched subscriptions, at most ``timeout_s`` [s].

    ``count`` 0: wait ``timeout_s`` (discovery time for subscribers we do not know of). Returns whether the
    subscribers are there (True for ``count`` 0). Volatile topics lose what is published before a
    subscriber matches, so a consumer that must see every message sets ``count``.
    """
    if count <= 0:
        sleep(timeout_s)
        return True
    deadline = now() + timeout_s
    while True:
        if all(pub.get_subscription_count() >= count for pub in publishers.values()):
            return True
        if now() >= deadline:
            return False
        sleep(SUBSCRIBER_POLL_S)


def main(argv: list[str] | None = None) -> int:
    import rclpy
    from rclpy.node import Node

    argv = list(sys.argv if argv is None else argv)
    parser = cli.ArgumentParser(prog="ccisac-replay", description="Republish an MCAP recording with its timing.")
    parser.add_argument("file", type=Path, help="MCAP file (written by recorder_node or ros2 bag record)")
    parser.add_argument("--rate", type=float, default=None, help="speed factor (default 1.0)")
    parser.add_argument("--topics", nargs="+", default=None, help="only these topics")
    parser.add_argument("--loop", action="store_true", help="start over at the end")
    parser.add_argument("--clock", type=float, nargs="?", const=DEFAULT_CLOCK_HZ, default=None, metavar="HZ",
                        help=f"publish /clock from the log times (as ros2 bag play --clock), at HZ between "
                        f"messages (default {DEFAULT_CLOCK_HZ:g}) and before each message")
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
        overrides = {k: v for k, v in (("rate", args.rate), ("loop", args.loop or None), ("clock_hz", args.clock))
                     if v is not None}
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
        clock_hz = float(p["clock_hz"])
        clock = None
        if clock_hz > 0:
            clock = ClockPublisher(node.create_publisher(topics.CLOCK.msg_class, topics.CLOCK.name,
                                                         topics.CLOCK.qos.to_rclpy()))
        matched = wait_for_subscribers(publishers, int(p["wait_for_subscribers"]), float(p["discovery_wait_s"]))
        if not matched:
            print(f"replay: not every topic has {p['wait_for_subscribers']} subscriber(s) after "
                  f"{p['discovery_wait_s']:g} s; publishing anyway", file=sys.stderr, flush=True)
        total = sum(counts[t.name] for t in chosen)
        with_clock = f", /clock at {clock_hz:g} Hz" if clock is not None else ""
        print(f"replay: {args.file}: {total} messages on {len(chosen)} topics at rate {p['rate']}{with_clock}",
              flush=True)
        published = play(publishers, args.file, float(p["rate"]), bool(p["loop"]), stop=lambda: not rclpy.ok(),
                         clock=clock, clock_hz=clock_hz)
        from rclpy.duration import Duration

        for pub in publishers.values():  # the last messages reach their subscribers before the writers go
            pub.wait_for_all_acked(Duration(seconds=ACK_WAIT_S))
        ticks = f", {clock.published} /clock ticks" if clock is not None else ""
        print(f"replay: published {published} messages{ticks}", flush=True)
        return 0
    except KeyboardInterrupt:
        return 0
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    raise SystemExit(main())
