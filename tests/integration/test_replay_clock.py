"""``ccisac-replay --clock``: a recorded camera stream drives v2eda_node + bs_node on ``use_sim_time``
(docs/graph.md, "Clocks"): their clock is the recording's, every slot is decided with its VSI, nothing is
stale. Nodes and the replay run as processes."""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from ccisac_msgs_py import convert, mcap_io, topics
from ccisac_msgs_py.timing import NS_PER_S
from ccisac_msgs_py.types import Crop, Detection
from ros_harness import Collector, wait_for

LIB = Path(sys.prefix) / "lib"
MS = 1_000_000
#: The recording's time: far from today's epoch (a wall-clock node would find every stamp ~55 years old).
S0_NS = 3_000 * NS_PER_S
FRAMES, FRAME_NS = 10, 100 * MS
#: Recorded latencies after capture [ns]: the truth at once, detection + crop as a camera sends them.
TRUTH_LAG_NS, CAMERA_LAG_NS = 1 * MS, 20 * MS


def write_recording(path: Path) -> list[int]:
    """Truth, detection and crop of FRAMES frames of scenario 11, captured at S0_NS + k FRAME_NS and logged at
    the recorded latencies; returns the capture stamps."""
    from ccisac_camera.scene import Scene, SceneConfig

    scene = Scene(SceneConfig.from_yaml(seed=11, fps=10.0))
    stamps = []
    with mcap_io.McapWriter(path) as w:
        for k in range(FRAMES):
            stamp = S0_NS + k * FRAME_NS
            truth = dataclasses.replace(scene.truth(k), stamp_ns=stamp)
            odom, cam = convert.truth_to_msgs(truth)
            w.write(topics.TRUTH, odom, stamp + TRUTH_LAG_NS)
            w.write(topics.TRUTH_CAMERA, cam, stamp + TRUTH_LAG_NS)
            x, y, bw, bh = truth.box_xywh
            w.write(topics.DETECTION, convert.detection_to_msg(Detection(stamp, True, x, y, bw, bh, 0.9)),
                    stamp + CAMERA_LAG_NS)
            w.write(topics.CROP, convert.crop_to_msg(Crop(stamp, np.full((64, 64, 3), 150, np.uint8))),
                    stamp + CAMERA_LAG_NS)
            stamps.append(stamp)
    return stamps


def counters(diags: Collector, node: str) -> dict[str, int]:
    """The last diagnostics counters of ``node``."""
    last: dict[str, int] = {}
    for arr in list(diags.messages):
        for st in arr.status:
            if st.name.endswith(node):
                last = {kv.key: int(kv.value) for kv in st.values if kv.value.lstrip("-").isdigit()}
    return last


def test_replay_clock_drives_v2eda_and_bs_node_in_the_recordings_time(ros_context, spin, processes, tmp_path):
    from rclpy.node import Node

    path = tmp_path / "camera_stream.mcap"
    stamps = write_recording(path)
    sink = Node("sink", context=ros_context)
    beams, vsis = Collector(sink, topics.BEAM), Collector(sink, topics.VSI)
    diags = Collector(sink, topics.DIAGNOSTICS_TOPIC)
    spin(sink)
    sim = ("--ros-args", "-p", "use_sim_time:=true")
    v2eda = processes.start(LIB / "ccisac_bs" / "v2eda_node", *sim)
    bs = processes.start(LIB / "ccisac_bs" / "bs_node", *sim, "-p", "codebook.level:=4")
    ready = wait_for(lambda: sink.count_subscribers(topics.CROP.name) >= 1 and
                     sink.count_subscribers(topics.TRUTH.name) >= 1 and
                     sink.count_subscribers(topics.CLOCK.name) >= 2, 60.0)
    assert ready, processes.output(v2eda) + processes.output(bs)
    # rate 0.5: 100 ms of the recording's time per 200 ms of wall time, a margin for a loaded host
    replay = processes.start(LIB / "ccisac_msgs_py" / "replay", str(path), "--clock", "--rate", "0.5",
                             "--topics", topics.TRUTH.name, topics.DETECTION.name, topics.CROP.name,
                             "--ros-args", "-p", "discovery_wait_s:=60.0", "-p", "wait_for_subscribers:=1")
    assert replay.wait(timeout=60) == 0, processes.output(replay)
    assert "/clock ticks" in processes.output(replay)
    got = beams.wait(FRAMES, timeout_s=20.0)
    assert sorted(convert.beam_from_msg(m).stamp_ns for m in got) == stamps, (
        processes.output(bs), processes.output(replay), counters(diags, "bs_node"), counters(diags, "v2eda_node"),
        [convert.vsi_from_msg(m).stamp_ns for m in vsis.messages])
    assert sorted(convert.vsi_from_msg(m).stamp_ns for m in vsis.wait(FRAMES)) == stamps
    assert all(convert.vsi_from_msg(m).valid for m in vsis.messages)  # every crop in time (crop_wait_s, sim)
    # the nodes lived in the recording's time: their diagnostics are stamped with it (0 before the first tick)
    end_ns = stamps[-1] + CAMERA_LAG_NS
    assert wait_for(lambda: any(S0_NS <= convert.stamp_from_msg(a.header.stamp) <= end_ns for a in diags.messages
                                if any(st.name.endswith("bs_node") for st in a.status)), 10.0)
    for arr in diags.messages:
        if any(st.name.endswith(("bs_node", "v2eda_node")) for st in arr.status):
            s = convert.stamp_from_msg(arr.header.stamp)
            assert s == 0 or S0_NS <= s <= end_ns, s  # never the wall's time
    # every slot decided with its own VSI; nothing stale, nothing waited out
    assert wait_for(lambda: counters(diags, "bs_node").get("slots", 0) == FRAMES, 10.0)
    bs_counts, v2eda_counts = counters(diags, "bs_node"), counters(diags, "v2eda_node")
    assert bs_counts.get("vsi_missing", 0) == 0 and bs_counts.get("late_vsi", 0) == 0, bs_counts
    assert bs_counts.get("stale_or_duplicate_truth", 0) == 0, bs_counts
    assert v2eda_counts.get("crop_missing", 0) == 0 and v2eda_counts.get("stale_or_duplicate", 0) == 0, v2eda_counts
