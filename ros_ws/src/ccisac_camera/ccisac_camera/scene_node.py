"""``scene_node``: the physical world. Publishes the UAV ground truth of every camera frame.

Wiring only; the world is :class:`ccisac_camera.scene.Scene` (seeded flights of
``config/scene_node.yaml``). It publishes frame k's truth on ``/ccisac/truth`` (Odometry:
position, attitude, velocity) and ``/ccisac/truth/camera`` (in view, pixel box, visible fraction,
flight id, frame index), stamped with frame k's capture time: that stamp is the capture time of
frame k for every node downstream. The same truth as a transform ``bs_enu -> uav`` goes on ``/ccisac/tf/uav``
(and ``/tf`` where tf2_msgs is installed; docs/graph.md, "Spatial topics"). The BS synthesises its echoes
from this truth, the camera renders it, the evaluation compares against it. Two clocks (``clock``;
docs/graph.md, "Clocks"):

* ``wall``: a timer at ``fps`` on the node's ROS clock; the stamp is that clock's time of the tick
  (system time, or ``/clock`` with ``use_sim_time``: the timer then follows ``/clock`` too).
* ``lockstep``: the node owns the simulated time. It publishes ``/clock`` = frame k's stamp
  (``ccisac_msgs_py.timing.lockstep_stamp_ns``: ``LOCKSTEP_T0_NS`` + k / fps, the same on every
  machine), then frame k's truth, and advances to frame k+1 only once bs_node's decision of frame k
  (``/ccisac/bs/beam`` at or after that stamp: slots run in frame order) is out. Every other node runs
  on ``use_sim_time``, so no wait of theirs expires while the clock waits for the slowest of them. A
  decision that does not come within ``lockstep.watchdog_s`` of host time (a dead or stuck BS) is given
  up: logged, counted (``lockstep_timeouts``), and the clock advances, so the run always ends. The
  current time is published again every ``CLOCK_REPUBLISH_S`` (a node that starts late, or lost a best
  effort tick, catches up), from start-up on, so the clock is set before frame 0. The node itself does
  not run on ``use_sim_time`` (it is the source; a ``use_sim_time`` of true is refused).

After ``duration_s`` (0 = never) of frames it exits with code 0: the flight is over (in lockstep,
once the last frame's decision is out). The flight starts once ``wait_for_subscribers`` nodes
subscribe to the truth (the launcher sets the number of truth consumers in the graph, so the
recording starts at frame 0), or after ``wait_timeout_s`` of host time.
"""

from __future__ import annotations

import dataclasses
import time

import cv2
from rclpy.node import Node

from ccisac_msgs_py import convert, spatial, topics
from ccisac_msgs_py.node_runtime import (
    USE_SIM_TIME,
    Diagnostics,
    Param,
    ParameterError,
    declare_parameters,
    node_defaults,
    node_main,
    steady_clock,
)
from ccisac_msgs_py.timing import NS_PER_S, lockstep_stamp_ns
from ccisac_msgs_py.types import ContractError

from .scene import SceneConfig, shared_scene

#: OpenCV worker threads of the scene process (the truth box rasterises the UAV sprite each frame): one,
#: as in camera_node (CV2_THREADS there).
CV2_THREADS = 1
#: The clocks of the node (module docstring).
CLOCKS = ("wall", "lockstep")
#: Host time [s] between two publications of the current ``/clock`` under lockstep (and between the checks of
#: the start condition and the watchdog): a node that starts late or lost a best-effort tick has it this soon.
CLOCK_REPUBLISH_S = 0.1

NODE_PARAMS = (
    Param("duration_s", "publish this long, then exit 0 (0 = until stopped) [s]", lo=0.0, hi=1e7),
    Param("start_frame", "first global frame index of the scenario", lo=0, hi=2**31 - 1),
    Param("wait_for_subscribers", "start the flight once this many nodes subscribe to the truth", lo=0, hi=64),
    Param("wait_timeout_s", "... or after this long [s]", lo=0.0, hi=600.0),
    Param("clock", "wall: frames at fps on the node's clock; lockstep: the node publishes /clock and advances "
          "a frame once bs_node's decision of the last one is out (docs/graph.md, Clocks)", choices=CLOCKS),
    Param("lockstep.watchdog_s", "lockstep: longest wait [s of host time] for a frame's decision before the "
          "clock advances without it (logged, counted lockstep_timeouts)", lo=0.1, hi=3600.0),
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
        self.scene = shared_scene(cfg)  # camera_node's too where both run in one process (scene.shared_scene)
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
        # bs_enu -> uav of each frame (docs/graph.md, "Spatial topics"); on /tf too where tf2_msgs is installed
        self.pub_tf_uav = self.create_publisher(topics.TF_UAV.msg_class, topics.TF_UAV.name,
                                                topics.TF_UAV.qos.to_rclpy())
        self.tf_class = spatial.tf_message_class()
        self.pub_tf = None if self.tf_class is None else self.create_publisher(
            self.tf_class, topics.TF.name, topics.TF.qos.to_rclpy())
        self.wait_for = int(p["wait_for_subscribers"])
        self.wait_deadline = time.monotonic() + float(p["wait_timeout_s"])  # discovery: host time
        self.fps = float(cfg.fps)
        self.lockstep = p["clock"] == "lockstep"
        if self.lockstep:
            if self.get_parameter(USE_SIM_TIME).value:
                raise ParameterError(f"parameter '{USE_SIM_TIME}': scene_node owns the clock under 'clock: "
                                     "lockstep' (it publishes /clock) and cannot also follow it")
            self.watchdog_ns = int(round(float(p["lockstep.watchdog_s"]) * NS_PER_S))
            self.pending_ns: int | None = None  # stamp of the frame whose decision the clock waits for
            self.pending_deadline_ns = 0  # host time (monotonic) at which the watchdog gives it up
            self.clock_ns = lockstep_stamp_ns(self.k, self.fps)  # set before frame 0
            self.pub_clock = self.create_publisher(
                topics.CLOCK.msg_class, topics.CLOCK.name, topics.CLOCK.qos.to_rclpy()
            )
            self.create_subscription(
                topics.BEAM.msg_class, topics.BEAM.name, self._on_beam, topics.BEAM.qos.to_rclpy()
            )
            self._publish_clock()
            self.create_timer(CLOCK_REPUBLISH_S, self._lockstep_tick, clock=steady_clock())
        else:
            self.create_timer(1.0 / cfg.fps, self._tick)  # the node's clock: follows /clock with use_sim_time
        self.get_logger().info(
            f"scene seed {cfg.seed}, {cfg.fps} fps, {self.n_frames or 'unbounded'} frames, clock {p['clock']}"
            + ("; one scene with this process's camera_node (its render reuses the truth's UAV sprite)"
               if self.scene.shares_sprites else "")
        )

    # --- both clocks ----------------------------------------------------------------------------------
    def _started(self) -> bool:
        """Whether the flight may run: it has, or every truth consumer is subscribed, or the wait timed out."""
        if self.wait_for and self.published == 0:
            if self.pub_odom.get_subscription_count() < self.wait_for and time.monotonic() < self.wait_deadline:
                return False
            self.wait_for = 0
        return True

    def _over(self) -> bool:
        """True once the flight's frames are out (logged once; exits unless ``exit_when_done`` is off)."""
        if self.n_frames is None or self.published < self.n_frames:
            return False
        if not self.finished:
            self.finished = True
            self.get_logger().info(f"flight over after {self.published} frames")
        if self.exit_when_done:
            raise SystemExit(0)
        return True

    def _publish_truth(self, stamp_ns: int | None) -> None:
        """Frame ``self.k``'s truth on both truth topics, stamped ``stamp_ns`` [ns] (None: the node's clock once
        the truth is computed, the instant it is published)."""
        t0 = time.perf_counter()
        truth = self.scene.truth(self.k)
        if stamp_ns is None:
            stamp_ns = self.get_clock().now().nanoseconds
        # the messages truth_to_msgs / uav_transform build, serialised from templates (docs/graph.md,
        # "Per-message cost")
        odom, cam = convert.truth_to_cdr(dataclasses.replace(truth, stamp_ns=stamp_ns))
        self.pub_odom.publish(odom)
        self.pub_cam.publish(cam)
        self.pub_tf_uav.publish(spatial.uav_transform_cdr(stamp_ns, truth.position_enu_m, truth.attitude_xyzw))
        if self.pub_tf is not None:
            tf = spatial.uav_transform(stamp_ns, truth.position_enu_m, truth.attitude_xyzw)
            self.pub_tf.publish(self.tf_class(transforms=[tf]))
        self.k += 1
        self.published += 1
        if self.published == 1:
            self.get_logger().info(f"flight started at frame {self.k - 1}")
        self.diag.count("published", 2)
        self.diag.latency("truth", time.perf_counter() - t0)

    # --- wall: a timer on the node's clock ------------------------------------------------------------
    def _tick(self) -> None:
        if not self._started() or self._over():
            return
        self._publish_truth(None)

    # --- lockstep: the node's own /clock, advanced by the decisions -----------------------------------
    def _publish_clock(self) -> None:
        msg = topics.CLOCK.msg_class()
        msg.clock = convert.stamp_to_msg(self.clock_ns)
        self.pub_clock.publish(msg)

    def _next_frame(self) -> None:
        """Advance the clock to the next frame and publish its truth, or end the flight."""
        self.pending_ns = None
        if self._over():
            return
        self.clock_ns = lockstep_stamp_ns(self.k, self.fps)
        self._publish_clock()  # first the time, then the frame of that time
        self.pending_ns = self.clock_ns
        self.pending_deadline_ns = time.monotonic_ns() + self.watchdog_ns
        self._publish_truth(self.clock_ns)

    def _on_beam(self, msg) -> None:
        try:
            stamp = convert.stamp_from_msg(msg.header.stamp)
        except ContractError:
            self.diag.count("rejected")
            return
        self.diag.count("received")
        if self.pending_ns is not None and stamp >= self.pending_ns:
            self._next_frame()

    def _lockstep_tick(self) -> None:
        """Host-time tick: the current /clock again, the start of the flight, and the watchdog."""
        self._publish_clock()
        if self.published == 0:
            if self._started():
                self._next_frame()
            return
        if self.pending_ns is not None and time.monotonic_ns() >= self.pending_deadline_ns:
            self.diag.count("lockstep_timeouts")
            self.get_logger().warning(
                f"lockstep: no decision of frame {self.k - 1} (stamp {self.pending_ns} ns) within "
                f"{self.watchdog_ns / NS_PER_S:g} s; the clock advances without it"
            )
            self._next_frame()


#: The node class, for running several nodes in one process (ccisac-launch --single-process).
NODE_CLASS = SceneNode


def main(argv: list[str] | None = None) -> int:
    return node_main(
        SceneNode, "scene_node", "The synthetic airspace: publishes UAV ground truth per camera frame.", argv
    )


if __name__ == "__main__":
    raise SystemExit(main())
