"""``scene_node``: the physical world. Publishes the UAV ground truth of every camera frame.

Wiring only; the world is :class:`ccisac_camera.scene.Scene` (seeded flights of
``config/scene_node.yaml``). At ``fps`` it publishes frame k's truth on ``/ccisac/truth``
(Odometry: position, attitude, velocity) and ``/ccisac/truth/camera`` (in view, pixel box,
visible fraction, flight id, frame index), stamped with the wall-clock time of the tick that
publishes it: that stamp is the capture time of frame k for every node downstream. The BS synthesises its
echoes from this truth, the camera renders it, the evaluation compares against it.
After ``duration_s`` (0 = never) it exits with code 0: the flight is over. The flight
starts once ``wait_for_subscribers`` nodes subscribe to the truth (the launcher sets the
number of truth consumers in the graph, so the recording starts at frame 0), or after
``wait_timeout_s``.
"""

from __future__ import annotations

import dataclasses
import time

import cv2
from rclpy.node import Node

from ccisac_msgs_py import convert, topics
from ccisac_msgs_py.node_runtime import Diagnostics, Param, ParameterError, declare_parameters, node_defaults, node_main

from .scene import Scene, SceneConfig

#: OpenCV worker threads of the scene process (the truth box rasterises the UAV sprite each frame): one,
#: as in camera_node (CV2_THREADS there).
CV2_THREADS = 1

NODE_PARAMS = (
    Param("duration_s", "publish this long, then exit 0 (0 = until stopped) [s]", lo=0.0, hi=1e7),
    Param("start_frame", "first global frame index of the scenario", lo=0, hi=2**31 - 1),
    Param("wait_for_subscribers", "start the flight once this many nodes subscribe to the truth", lo=0, hi=64),
    Param("wait_timeout_s", "... or after this long [s]", lo=0.0, hi=600.0),
)


class SceneNode(Node):
    """Publishes the scenario's truth at the camera frame rate."""

    def __init__(self, overrides: dict | None = None, **node_kwargs):
        super().__init__("scene_node", **node_kwargs)
        cv2.setNumThreads(CV2_THREADS)
        defaults = {**node_defaults("ccisac_camera", "scene_node"), **(overrides or {})}
        scene_keys = [f.name for f in dataclasses.fields(SceneConfig) if f.name in defaults]
        specs = (*NODE_PARAMS, *(Param(k, "scenario parameter (ccisac_camera.scene.SceneConfig)") for k in scene_keys))
        p = declare_parameters(self, specs, defaults)
        try:
            cfg = SceneConfig(**{k: (tuple(p[k]) if isinstance(p[k], list) else p[k]) for k in scene_keys})
        except (ValueError, TypeError) as exc:
            raise ParameterError(str(exc)) from None
        self.scene = Scene(cfg)
        self.k = int(p["start_frame"])
        self.n_frames = int(round(float(p["duration_s"]) * cfg.fps)) or None
        self.published = 0
        self.finished = False
        #: Exit the process when the flight is over (False when several nodes share a process).
        self.exit_when_done = True
        self.diag = Diagnostics(self)
        self.pub_odom = self.create_publisher(topics.TRUTH.msg_class, topics.TRUTH.name, topics.TRUTH.qos.to_rclpy())
        self.pub_cam = self.create_publisher(
            topics.TRUTH_CAMERA.msg_class, topics.TRUTH_CAMERA.name, topics.TRUTH_CAMERA.qos.to_rclpy()
        )
        self.wait_for = int(p["wait_for_subscribers"])
        self.wait_deadline = time.monotonic() + float(p["wait_timeout_s"])
        self.create_timer(1.0 / cfg.fps, self._tick)
        self.get_logger().info(f"scene seed {cfg.seed}, {cfg.fps} fps, {self.n_frames or 'unbounded'} frames")

    def _tick(self) -> None:
        if self.wait_for and self.published == 0:
            if self.pub_odom.get_subscription_count() < self.wait_for and time.monotonic() < self.wait_deadline:
                return
            self.wait_for = 0
        if self.n_frames is not None and self.published >= self.n_frames:
            if not self.finished:
                self.finished = True
                self.get_logger().info(f"flight over after {self.published} frames")
            if self.exit_when_done:
                raise SystemExit(0)
            return
        t0 = time.perf_counter()
        truth = self.scene.truth(self.k)
        stamp = time.time_ns()
        odom, cam = convert.truth_to_msgs(dataclasses.replace(truth, stamp_ns=stamp))
        self.pub_odom.publish(odom)
        self.pub_cam.publish(cam)
        self.k += 1
        self.published += 1
        if self.published == 1:
            self.get_logger().info(f"flight started at frame {self.k - 1}")
        self.diag.count("published", 2)
        self.diag.latency("truth", time.perf_counter() - t0)


#: The node class, for running several nodes in one process (ccisac-launch --single-process).
NODE_CLASS = SceneNode


def main(argv: list[str] | None = None) -> int:
    return node_main(
        SceneNode, "scene_node", "The synthetic airspace: publishes UAV ground truth per camera frame.", argv
    )


if __name__ == "__main__":
    raise SystemExit(main())
