"""Real frames through a real camera_node (docs/camera.md, "Frame sources"): a folder of rendered frames with
one corrupt file, and the same frames as a short MJPG video, played under simulated time (the test owns
``/clock``, so the node's pacing and its stamps do not depend on the host's load), detected and published
without truth; the corrupt file is counted and named, never a crash."""

from __future__ import annotations

import sys
import threading
import time
from pathlib import Path

import cv2
import pytest

from ccisac_msgs_py import convert, topics
from ros_harness import Collector, wait_for

LIB = Path(sys.prefix) / "lib"
FPS = 10.0  # source.fps of the folder, the video's own rate
T0_NS = 1_000 * 1_000_000_000  # the simulated clock starts here
N = 6


@pytest.fixture(scope="module")
def rendered():
    """``N`` consecutive frames of seed 3's scenario with the UAV in view, and their truths."""
    from ccisac_camera.render import Renderer
    from ccisac_camera.scene import Scene, SceneConfig

    scene = Scene(SceneConfig.from_yaml(seed=3))
    renderer = Renderer(scene)
    k = next(k for k in range(600) if all(scene.truth(j).in_view and scene.truth(j).visible_fraction > 0.8
                                          for j in range(k, k + N)))
    truths = [scene.truth(j) for j in range(k, k + N)]
    return [renderer.render(t) for t in truths], truths


class SimClock:
    """Publishes ``/clock`` from ``T0_NS``, 20 ms of simulated time every 10 ms of host time, on a thread."""

    def __init__(self, node):
        self.pub = node.create_publisher(topics.CLOCK.msg_class, topics.CLOCK.name, topics.CLOCK.qos.to_rclpy())
        self.t_ns = T0_NS
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self):
        while not self._stop.is_set():
            msg = topics.CLOCK.msg_class()
            msg.clock = convert.stamp_to_msg(self.t_ns)
            self.pub.publish(msg)
            self.t_ns += 20_000_000
            time.sleep(0.01)

    def start(self):
        self._thread.start()

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=5.0)


def _set(src, node_name: str, **values):
    """``/<node>/set_parameters`` with ``values``; the results, one per parameter."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    client = src.create_client(SetParameters, f"/{node_name}/set_parameters")
    assert client.wait_for_service(timeout_sec=30.0)
    future = client.call_async(SetParameters.Request(
        parameters=[Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]))
    assert wait_for(future.done, timeout_s=30.0), "set_parameters: no response"
    return future.result().results


def _counters(diags) -> dict:
    out: dict = {}
    for arr in list(diags.messages):
        for st in arr.status:
            if st.name.endswith("camera_node"):
                out.update({kv.key: kv.value for kv in st.values})
    return out


def _play(ros_context, spin, processes, source: str, path: Path, expect: int):
    from rclpy.node import Node

    src = Node("src", context=ros_context)
    dets, diags = Collector(src, topics.DETECTION), Collector(src, topics.DIAGNOSTICS_TOPIC)
    clock = SimClock(src)
    spin(src)
    proc = processes.start(
        LIB / "ccisac_camera" / "camera_node", "--ros-args", "-p", f"source:={source}", "-p", f"source.path:={path}",
        "-p", f"source.fps:={FPS}", "-p", "max_frame_age_s:=0.0", "-p", "publish_image:=none",
        "-p", "use_sim_time:=true",
    )
    # discovery both ways before the clock starts: no frame is played before the test listens
    assert wait_for(lambda: src.count_publishers(topics.DETECTION.name) >= 1
                    and clock.pub.get_subscription_count() >= 1, 60.0), processes.output(proc)
    clock.start()
    try:
        got = [convert.detection_from_msg(m) for m in dets.wait(expect, timeout_s=60.0)]
        assert wait_for(lambda: _counters(diags).get("source_end") == "1", 30.0), processes.output(proc)
    finally:
        clock.stop()
    assert proc.poll() is None, processes.output(proc)  # still up after the end of the source
    return got, _counters(diags), proc, src


def test_a_folder_with_a_corrupt_file_through_camera_node(ros_context, spin, processes, rendered, tmp_path):
    frames, truths = rendered
    folder = tmp_path / "frames"
    folder.mkdir()
    for i, rgb in enumerate(frames):
        cv2.imwrite(str(folder / f"{i:03d}_frame.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    (folder / "003_broken.png").write_bytes(b"\x89PNG\r\n\x1a\n cut short")  # sorts between frames 2 and 3
    got, counters, proc, src = _play(ros_context, spin, processes, "folder", folder, N)
    assert len(got) == N  # the readable ones, each once
    assert counters["source_frames"] == str(N) and counters["source_unreadable"] == "1"
    assert "003_broken.png" in processes.output(proc)
    # stamps: capture times on the node's (simulated) clock, 1/FPS apart, the broken file's slot left out
    steps = [(b.stamp_ns - a.stamp_ns) for a, b in zip(got, got[1:])]
    assert steps == [100_000_000] * 2 + [200_000_000] + [100_000_000] * (N - 4), steps
    assert got[0].stamp_ns >= T0_NS
    hits = [d for d, t in zip(got, truths) if d.detected and abs(d.x_c - t.box_xywh[0]) < 0.05]
    assert len(hits) >= 0.8 * N, got  # the live detector finds the UAV in real (file) frames
    (ro,) = _set(src, "camera_node", source="render")
    assert not ro.successful and "read-only" in ro.reason
    (thr,) = _set(src, "camera_node", score_threshold=0.9)
    assert thr.successful, thr.reason


def test_a_short_video_through_camera_node(ros_context, spin, processes, rendered, tmp_path):
    frames, truths = rendered
    path = tmp_path / "clip.avi"
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (w, h))
    for rgb in frames:
        writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    writer.release()
    got, counters, _proc, _src = _play(ros_context, spin, processes, "video", path, N)
    assert len(got) == N and counters["source_frames"] == str(N) and counters.get("source_unreadable") is None
    assert [(b.stamp_ns - a.stamp_ns) for a, b in zip(got, got[1:])] == [100_000_000] * (N - 1)
    hits = [d for d, t in zip(got, truths) if d.detected and abs(d.x_c - t.box_xywh[0]) < 0.05]
    assert len(hits) >= 0.8 * N, got
