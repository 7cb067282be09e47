"""Per-message CPU cost of the Python nodes' messages: build, serialise, publish (docs/graph.md, "Per-message cost").

For each message kind a node publishes per camera frame (scene_node: truth Odometry + camera record, the
``bs_enu -> uav`` transform, ``/clock``; v2eda_node: VSI; bs_node: ESI, MSI, resources, beam and the slot's
MarkerArray), it prints the CPU time [us per message, ``time.process_time`` of this process, all its threads]
of:

* ``build``: the domain object -> message conversion of the nodes (``ccisac_msgs_py.convert`` / ``spatial``);
* ``ser``: ``rclpy.serialization.serialize_message`` of the built message (the C conversion + CDR alone);
* ``pub0`` / ``pub1``: ``Publisher.publish`` of the built message on a real rclpy publisher with the topic's
  QoS, with no subscriber and with one subscriber in a second process that spins (DDS write included);
* ``total1``: build + pub1, what a node pays per message of that kind.

Rows ``<kind>.cdr`` (where ``ccisac_msgs_py.convert`` has them): the serialised paths the nodes publish
(``convert.*_to_cdr``, ``spatial.uav_transform_cdr``, ``spatial.slot_markers_cdr``: the same messages as bytes,
``Publisher.publish`` of bytes); their ``ser`` is 0 (nothing left to serialise).

Usage: ``python bench/message_bench.py [--reps N] [--json OUT]``; set ``ROS_DOMAIN_ID`` (and
``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``) so the benchmark's topics stay off other graphs.

``--recorder``: instead, recorder_node's CPU per message [us, ``time.process_time`` of the process that spins it:
its executor and its take thread] with its own take thread (``RecorderNode.TAKE_THREAD``, every ready message per
wake-up) and without (the executor takes each message), in alternating rounds (``--rounds``, the median
reported). Each round: a new recorder (a file under a temporary directory, on the single-threaded executor, as
ccisac-launch runs it) and ``--frames`` frames at ``--fps`` from a publisher process, one message per contract topic
per frame, spread over the frame's first milliseconds (``RECORDER_SPREAD_S`` apart) as several nodes publish them;
the CPU from the first message of the round to its last one taken, over the messages. It checks that every
message was written, in order per topic. On the contract topics: use a ROS_DOMAIN_ID of your own.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time

import numpy as np

#: Bench topics live under this prefix (never a contract topic name, so no graph on the domain reacts).
PREFIX = "/ccisac_bench"


def _inputs():
    """Representative domain objects of one frame (values of a tracked slot; fixed, no randomness)."""
    from ccisac_msgs_py.types import ESI, MSI, VSI, BeamDecision, Method, Phase, ScanStage, SlotResources, UAVTruth

    stamp = 1_700_000_123_456_789_012
    truth = UAVTruth(stamp_ns=stamp, position_enu_m=(12.5, -48.25, 61.0), velocity_enu_mps=(3.5, -1.25, 0.5),
                     attitude_xyzw=(0.01, -0.02, 0.3, 0.9535), in_view=True, box_xywh=(0.51, 0.43, 0.031, 0.022),
                     visible_fraction=1.0, flight_id=3, frame_index=417)
    vsi = VSI(stamp, True, 0.31, -0.77, 0.93)
    esi = ESI(stamp, True, 0.305, -0.772, 2.1, 78.5, 17.3)
    msi = MSI(stamp, True, Method.MMFE, 0.307, -0.771, False)
    beam = BeamDecision(stamp, 5, 17, 9, 3, Phase.TRACK, True, ScanStage.NONE)
    res = SlotResources(stamp, 3, 0.375, 9.625, 0.375, 9.625, 1)
    return stamp, truth, vsi, esi, msi, beam, res


def _marker_inputs(n_scanned: int):
    """The arguments of ``spatial.slot_markers`` for a slot that lit ``n_scanned`` beams."""
    centre = np.array([0.9, -1.2])
    width = 2 * np.pi / 64
    cells = [(centre[0] + (i - n_scanned / 2) * width - width / 2, centre[0] + (i - n_scanned / 2) * width + width / 2,
              centre[1] - width / 2, centre[1] + width / 2) for i in range(n_scanned)]
    return cells, cells[n_scanned // 2]


def kinds():
    """name -> (msg class, QoS spec, zero-argument builder returning the message)."""
    from ccisac_msgs_py import convert, spatial, topics

    stamp, truth, vsi, esi, msi, beam, res = _inputs()
    label = "track s=5 beams=3 hit, mmfe"

    def markers(n):
        cells, chosen = _marker_inputs(n)
        return lambda: spatial.slot_markers(stamp, cells, chosen, True, vsi=(0.31, -0.77), esi=(0.305, -0.772, 78.5),
                                            msi=(0.307, -0.771), label=label)

    def clock():
        msg = topics.CLOCK.msg_class()
        msg.clock = convert.stamp_to_msg(stamp)
        return msg

    table = {
        "truth_pair": (None, topics.STATE, lambda: convert.truth_to_msgs(truth)),
        "tf_uav": (topics.TF_UAV.msg_class, topics.TF_UAV.qos,
                   lambda: spatial.uav_transform(stamp, truth.position_enu_m, truth.attitude_xyzw)),
        "clock": (topics.CLOCK.msg_class, topics.CLOCK.qos, clock),
        "vsi": (topics.VSI.msg_class, topics.VSI.qos, lambda: convert.vsi_to_msg(vsi)),
        "esi": (topics.ESI.msg_class, topics.ESI.qos, lambda: convert.esi_to_msg(esi)),
        "msi": (topics.MSI.msg_class, topics.MSI.qos, lambda: convert.msi_to_msg(msi)),
        "beam": (topics.BEAM.msg_class, topics.BEAM.qos, lambda: convert.beam_to_msg(beam)),
        "resources": (topics.RESOURCES.msg_class, topics.RESOURCES.qos, lambda: convert.resources_to_msg(res)),
        "markers_3beams": (topics.BS_MARKERS.msg_class, topics.BS_MARKERS.qos, markers(3)),
        "markers_30beams": (topics.BS_MARKERS.msg_class, topics.BS_MARKERS.qos, markers(30)),
    }
    if hasattr(convert, "vsi_to_cdr"):  # the serialised paths the nodes publish (rows "<kind>.cdr")
        def markers_cdr(n):
            cells, chosen = _marker_inputs(n)
            return lambda: spatial.slot_markers_cdr(stamp, cells, chosen, True, vsi=(0.31, -0.77),
                                                    esi=(0.305, -0.772, 78.5), msi=(0.307, -0.771), label=label)

        cdr = {
            "truth_pair": lambda: convert.truth_to_cdr(truth),
            "tf_uav": lambda: spatial.uav_transform_cdr(stamp, truth.position_enu_m, truth.attitude_xyzw),
            "vsi": lambda: convert.vsi_to_cdr(vsi),
            "esi": lambda: convert.esi_to_cdr(esi),
            "msi": lambda: convert.msi_to_cdr(msi),
            "beam": lambda: convert.beam_to_cdr(beam),
            "resources": lambda: convert.resources_to_cdr(res),
            "markers_3beams": markers_cdr(3),
            "markers_30beams": markers_cdr(30),
        }
        for name, build in cdr.items():
            cls, qos, _ = table[name]
            table[f"{name}.cdr"] = (cls, qos, build)
    return table


def _cpu_us(fn, reps: int) -> float:
    """CPU time [us] per call of ``fn`` (process time: every thread of this process), best of 3 rounds."""
    best = float("inf")
    for _ in range(3):
        t0 = time.process_time()
        for _ in range(reps):
            fn()
        best = min(best, (time.process_time() - t0) / reps * 1e6)
    return best


def _topic_list(names):
    from ccisac_msgs_py import topics

    out = []
    for name, (cls, qos, _build) in names.items():
        name = name.replace(".", "_")
        if cls is None:  # the truth pair: two topics
            out.append((f"{PREFIX}/{name}/odom", topics.TRUTH.msg_class, qos))
            out.append((f"{PREFIX}/{name}/camera", topics.TRUTH_CAMERA.msg_class, qos))
        else:
            out.append((f"{PREFIX}/{name}", cls, qos))
    return out


def _subscriber(ready, stop) -> None:
    """A second process subscribing to every bench topic and spinning until ``stop`` is set."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init()
    node = rclpy.create_node("message_bench_sub")
    got = [0]
    for topic, cls, qos in _topic_list(kinds()):
        node.create_subscription(cls, topic, lambda _m: got.__setitem__(0, got[0] + 1), qos.to_rclpy())
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    ready.set()
    while not stop.is_set():
        ex.spin_once(timeout_sec=0.05)
    node.destroy_node()
    rclpy.shutdown()


def run(reps: int) -> dict[str, dict[str, float]]:
    import rclpy
    from rclpy.serialization import serialize_message

    table = kinds()
    rclpy.init()
    node = rclpy.create_node("message_bench_pub")
    pubs = {t: node.create_publisher(cls, t, qos.to_rclpy()) for t, cls, qos in _topic_list(table)}

    def publishers(name):
        name = name.replace(".", "_")
        return [p for t, p in pubs.items() if t.startswith(f"{PREFIX}/{name}/") or t == f"{PREFIX}/{name}"]

    def publish_fn(name, msgs):
        ps = publishers(name)
        return lambda: [p.publish(m) for p, m in zip(ps, msgs)]

    results: dict[str, dict[str, float]] = {}
    for name, (_cls, _qos, build) in table.items():
        built = build()
        msgs = built if isinstance(built, tuple) else (built,)
        results[name] = {
            "build": _cpu_us(build, reps),
            "ser": _cpu_us(lambda msgs=msgs: [m if isinstance(m, bytes) else serialize_message(m) for m in msgs],
                           reps),
            "pub0": _cpu_us(publish_fn(name, msgs), reps),
            "bytes": sum(len(m if isinstance(m, bytes) else serialize_message(m)) for m in msgs),
        }
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    proc = ctx.Process(target=_subscriber, args=(ready, stop), daemon=True)
    proc.start()
    ready.wait(60)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and any(p.get_subscription_count() < 1 for p in pubs.values()):
        time.sleep(0.05)  # discovery of the subscriber (not a measurement)
    time.sleep(1.0)  # let the reliable readers match the writers before measuring
    for name, (_cls, _qos, build) in table.items():
        built = build()
        msgs = built if isinstance(built, tuple) else (built,)
        results[name]["pub1"] = _cpu_us(publish_fn(name, msgs), reps)
        results[name]["total1"] = results[name]["build"] + results[name]["pub1"]
    stop.set()
    proc.join(10)
    node.destroy_node()
    rclpy.shutdown()
    return results


#: Gap [s] between two messages of one frame in ``--recorder`` (the frame's messages then arrive spread over about
#: 19 x 0.5 ms, as the nodes of a graph publish them in turn, not as one burst).
RECORDER_SPREAD_S = 0.0005


def _frame_publisher(ready, go, done, frames: int, fps: float) -> None:
    """``--recorder``'s publisher process: one message per contract topic per frame (its index in a float64 field
    where it has one: a header stamp), ``frames`` frames at ``fps`` each time ``go`` is set."""
    import rclpy

    from ccisac_msgs_py import topics

    rclpy.init()
    node = rclpy.create_node("message_bench_frames")
    pubs = [(node.create_publisher(t.msg_class, t.name, t.qos.to_rclpy()), t.msg_class) for t in topics.ALL_TOPICS]
    ready.set()
    while True:  # until the parent terminates it
        go.wait()
        go.clear()
        t0 = time.monotonic()
        for k in range(frames):
            for pub, cls in pubs:
                msg = cls()
                if hasattr(msg, "header"):
                    msg.header.stamp.sec = k + 1
                pub.publish(msg)
                time.sleep(RECORDER_SPREAD_S)
            time.sleep(max(0.0, t0 + (k + 1) / fps - time.monotonic()))
        done.set()


def recorder_cost(frames: int, fps: float, rounds: int) -> dict[str, list[float]]:
    """``--recorder`` (module docstring): CPU us per message per round, by arm."""
    ctx_mp = mp.get_context("spawn")
    ready, go, done = ctx_mp.Event(), ctx_mp.Event(), ctx_mp.Event()
    proc = ctx_mp.Process(target=_frame_publisher, args=(ready, go, done, frames, fps), daemon=True)
    proc.start()
    ready.wait(60)
    try:
        return _recorder_rounds(done, go, frames, rounds)
    finally:
        proc.kill()  # rclpy's SIGTERM handler only shuts its context down, and the process waits on ``go``
        proc.join(10)


def _recorder_rounds(done, go, frames: int, rounds: int) -> dict[str, list[float]]:
    import tempfile
    import threading
    from pathlib import Path

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from ccisac_msgs_py import mcap_io, topics
    from ccisac_msgs_py.recorder_node import RecorderNode

    expected = frames * len(topics.ALL_TOPICS)
    arms = {"executor takes": False, "take thread": True}
    out: dict[str, list[float]] = {arm: [] for arm in arms}
    with tempfile.TemporaryDirectory(prefix="message_bench_recorder_") as tmp:
        for r in range(rounds):
            for arm, own in arms.items():
                RecorderNode.TAKE_THREAD = own
                ctx = Context()
                rclpy.init(context=ctx)
                path = Path(tmp) / f"{r}_{own}.mcap"
                node = RecorderNode({"output": str(path)}, context=ctx)
                ex = SingleThreadedExecutor(context=ctx)
                ex.add_node(node)
                spinner = threading.Thread(target=ex.spin, daemon=True)
                spinner.start()
                deadline = time.monotonic() + 30
                while time.monotonic() < deadline and any(
                        node.count_publishers(t.name) < 1 for t in topics.ALL_TOPICS):
                    time.sleep(0.05)  # discovery (not measured)
                time.sleep(1.0)
                base = node.diag.counters.get("received", 0)
                done.clear()
                t0 = time.process_time()
                go.set()
                done.wait(600)
                deadline = time.monotonic() + 30
                while node.diag.counters.get("received", 0) - base < expected and time.monotonic() < deadline:
                    time.sleep(0.001)
                cpu = time.process_time() - t0
                got = node.diag.counters.get("received", 0) - base
                node.close()
                ex.shutdown(timeout_sec=1.0)
                node.destroy_node()
                ctx.try_shutdown()
                # every frame's message on every topic, in order (the recorder's own /diagnostics aside; a
                # transient-local topic also has the publisher's history of earlier rounds, before these)
                stamps: dict[str, list[int]] = {}
                for rec in mcap_io.read_messages(path, [t.name for t in topics.ALL_TOPICS if hasattr(
                        t.msg_class(), "header") and t.name != topics.DIAGNOSTICS_TOPIC.name]):
                    stamps.setdefault(rec.topic, []).append(int(rec.deserialize().header.stamp.sec))
                bad = [tp for tp, st in stamps.items() if st[-frames:] != list(range(1, frames + 1))]
                if got < expected or bad or not stamps:
                    raise SystemExit(f"message_bench --recorder: {arm}: {got} of {expected} messages taken; "
                                     f"lost or out of order on {bad}")
                out[arm].append(cpu / got * 1e6)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reps", type=int, default=2000, help="messages per measurement (default 2000)")
    parser.add_argument("--json", help="also write the table to this JSON file")
    parser.add_argument("--recorder", action="store_true", help="recorder_node's CPU per message, take thread or not")
    parser.add_argument("--frames", type=int, default=150, help="--recorder: frames per round (default 150)")
    parser.add_argument("--fps", type=float, default=30.0, help="--recorder: frame rate (default 30)")
    parser.add_argument("--rounds", type=int, default=3, help="--recorder: rounds of each arm (default 3)")
    args = parser.parse_args(argv)
    if args.reps < 1:
        print(f"--reps: expected >= 1, got {args.reps}", file=sys.stderr)
        return 2
    if args.recorder:
        if args.frames < 1 or args.rounds < 1 or not args.fps > 0:
            print("--frames, --rounds: expected >= 1; --fps: expected > 0", file=sys.stderr)
            return 2
        res = recorder_cost(args.frames, args.fps, args.rounds)
        print(f"recorder_node: {args.frames} frames x 1 message per contract topic at {args.fps:g} fps per round, "
              f"CPU us per message (rounds; median)")
        for arm, vals in res.items():
            print(f"  {arm:15s} {' '.join(f'{v:7.1f}' for v in vals)}   median {float(np.median(vals)):7.1f}")
        return 0
    res = run(args.reps)
    print(f"{'kind':<20}{'build':>9}{'ser':>9}{'pub0':>9}{'pub1':>9}{'total1':>9}{'bytes':>8}   [CPU us/message]")
    for name, r in res.items():
        print(f"{name:<20}{r['build']:9.1f}{r['ser']:9.1f}{r['pub0']:9.1f}{r['pub1']:9.1f}{r['total1']:9.1f}"
              f"{r['bytes']:8d}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
