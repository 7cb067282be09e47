"""The whole graph as processes in an isolated domain, checked from its MCAP read by rosbags.

The run is ``--clock lockstep`` (docs/graph.md, "Clocks"): every frame is decided before the next one is
captured, so the counts below are exact whatever the host's load (in wall mode a loaded host drops camera
frames, counted, and the test's verdict depended on how many: it failed once under load on that bound).
Wall-clock behaviour of the whole graph is exercised by tests/reliability/test_fault_recovery.py."""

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
    args = ["--clock", "lockstep", "--duration", str(DURATION_S), "--fps", str(FPS), "--seed", "11", "--level", "4",
            "--out", str(out)]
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
    assert frames == round(DURATION_S * FPS)  # the whole flight
    assert len(msgs[topics.TRUTH_CAMERA.name]) == frames
    # lockstep: a frame's age at the camera is 0, nothing is dropped, and the clock advances only once the
    # frame's decision is out: every frame has its detection, VSI and slot records
    assert last_counter(msgs, "camera_node", "dropped_frames") == 0
    assert last_counter(msgs, "scene_node", "lockstep_timeouts") == 0
    for name in (topics.DETECTION.name, topics.VSI.name, topics.BEAM.name, topics.ESI.name, topics.MSI.name,
                 topics.RESOURCES.name):
        assert len(msgs[name]) == frames, name
    summary = json.loads((run / "summary.json").read_text())
    assert summary["frames"] == frames and summary["dropped_frames"] == 0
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
        # a MarkerArray has no header of its own: its markers' (one stamp per array) stand for it
        heads = [m.header if hasattr(m, "header") else m.markers[0].header for m in lst
                 if hasattr(m, "header") or getattr(m, "markers", None)]
        stamps = [h.stamp.sec * 10**9 + h.stamp.nanosec for h in heads]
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
