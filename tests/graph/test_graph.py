"""The whole graph as processes in an isolated domain, checked from its MCAP read by rosbags."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from ccisac_msgs_py import convert, topics
from ccisac_msgs_py.types import Phase

DURATION_S = 10.0
#: 10 fps keeps the whole graph (5 processes) well inside 2 shared cores; 30/60 fps are benchmarked (bench/).
FPS = 10.0


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("graph") / "run"
    args = ["--duration", str(DURATION_S), "--fps", str(FPS), "--seed", "11", "--level", "4", "--out", str(out)]
    r = subprocess.run([sys.executable, "-m", "ccisac_bringup.launcher", *args], capture_output=True, text=True,
                       timeout=240)
    assert r.returncode == 0, r.stdout[-4000:] + r.stderr[-4000:]
    return out


def read(run):
    by_topic: dict[str, list] = {}
    with AnyReader([run / "graph.mcap"]) as reader:
        for conn, _ts, raw in reader.messages():
            by_topic.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
    return by_topic


@pytest.mark.slow
def test_every_topic_is_recorded_and_counts_match_the_frames(run):
    msgs = read(run)
    expected = {t.name for t in topics.ALL_TOPICS} - {topics.IMAGE.name}  # the default publishes JPEG frames
    assert expected <= set(msgs), f"missing: {expected - set(msgs)}"
    frames = len(msgs[topics.TRUTH.name])
    assert frames >= 0.9 * DURATION_S * FPS
    assert len(msgs[topics.TRUTH_CAMERA.name]) == frames
    # the camera drops a frame older than max_frame_age_s (to stay real time; load-dependent, counted):
    # every frame is detected or counted as dropped, none lost silently; the VSI follows the detections
    too_old = last_counter(msgs, "camera_node", "dropped_frames")
    assert too_old <= 0.2 * frames, too_old
    for name in (topics.DETECTION.name, topics.VSI.name):
        assert frames - 3 <= len(msgs[name]) + too_old <= frames, (name, too_old)  # the last may be in flight
    for name in (topics.BEAM.name, topics.ESI.name, topics.MSI.name, topics.RESOURCES.name):
        assert frames - 3 <= len(msgs[name]) <= frames, name  # a slot per frame, with or without its VSI
    summary = json.loads((run / "summary.json").read_text())
    assert summary["frames"] == frames and summary["dropped_frames"] <= 3
    codes, unclean = summary["node_exit_codes"], summary["unclean_stops"]
    # every node stopped with 0; a teardown hang after the run is reported (never the recorder's), not failed
    assert {n: c for n, c in codes.items() if n not in unclean} == {n: 0 for n in codes if n not in unclean}
    assert set(unclean) <= set(codes) - {"recorder_node"}, unclean


def last_counter(msgs, node: str, key: str) -> int:
    """The last value of a diagnostics counter of ``node`` in the recording (0 if never reported)."""
    value = 0
    for arr in msgs[topics.DIAGNOSTICS_TOPIC.name]:
        for st in arr.status:
            if st.name.endswith(node):
                value = int(next((kv.value for kv in st.values if kv.key == key), value))
    return value


@pytest.mark.slow
def test_stamps_are_monotonic_per_topic(run):
    msgs = read(run)
    for name, lst in msgs.items():
        if name == topics.DIAGNOSTICS_TOPIC.name:
            continue
        stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in lst]
        assert stamps == sorted(stamps), name


@pytest.mark.slow
def test_tracking_is_reached_within_a_second_and_esi_follows_the_truth(run):
    from ccisac_msgs_py import mcap_io

    recs = list(mcap_io.read_messages(run / "graph.mcap"))
    truth = {}
    first_det = None
    beams = []
    esi_err = []
    esis = []
    for r in recs:
        if r.topic == topics.TRUTH.name:
            t = convert.truth_from_odometry(r.deserialize())
            truth[t.stamp_ns] = t
        elif r.topic == topics.DETECTION.name:
            d = convert.detection_from_msg(r.deserialize())
            if d.detected and first_det is None:
                first_det = d.stamp_ns
        elif r.topic == topics.BEAM.name:
            beams.append(convert.beam_from_msg(r.deserialize()))
        elif r.topic == topics.ESI.name:
            esis.append(convert.esi_from_msg(r.deserialize()))
    assert first_det is not None, "the detector never saw the UAV"
    tracking = [b.stamp_ns for b in beams if b.phase is Phase.TRACK]
    assert tracking, "never tracked"
    assert (tracking[0] - first_det) / 1e9 <= 1.0
    track_stamps = set(tracking)
    for e in esis:
        if e.valid and e.stamp_ns in track_stamps and e.stamp_ns in truth:
            t = truth[e.stamp_ns]
            esi_err.append((abs(e.theta_rad - t.theta_rad), abs(e.phi_rad - t.phi_rad)))
    assert len(esi_err) >= 0.5 * len(tracking)
    err = np.degrees(np.median(np.array(esi_err), axis=0))
    assert err[0] < 1.0 and err[1] < 1.0, err
    assert math.isfinite(json.loads((run / "summary.json").read_text())["latency_ms"]["p99"])
