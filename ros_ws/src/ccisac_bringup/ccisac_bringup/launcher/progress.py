"""The one-line live view of a run (``ccisac-launch`` on a terminal): frames, phase, beams per slot."""

from __future__ import annotations

import math
import sys
import threading
import time


class Progress:
    """A one-line live view (frames, phase, beams per slot) when stdout is a terminal.

    Its own ROS node (``ccisac_launch_progress``) on a thread counts ``/ccisac/truth`` frames and
    ``/ccisac/bs/beam`` decisions and rewrites the line twice a second.
    """

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self.frames = 0
        self.slots = 0
        self.beams = 0
        self.phase = "-"
        self._stop = threading.Event()
        self._thread = None

    def start(self) -> None:
        if not self.enabled:
            return
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node

        from ccisac_msgs_py import convert, topics
        from ccisac_msgs_py.types import Phase

        ctx = rclpy.context.Context()
        rclpy.init(context=ctx)
        node = Node("ccisac_launch_progress", context=ctx)

        def on_truth(_msg):
            self.frames += 1

        def on_beam(msg):
            try:
                b = convert.beam_from_msg(msg)
            except ValueError:
                return
            self.slots += 1
            self.beams += b.beams_scanned
            self.phase = Phase(b.phase).name.lower()

        node.create_subscription(topics.TRUTH.msg_class, topics.TRUTH.name, on_truth, topics.TRUTH.qos.to_rclpy())
        node.create_subscription(topics.BEAM.msg_class, topics.BEAM.name, on_beam, topics.BEAM.qos.to_rclpy())
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        last = 0.0
        while not self._stop.is_set():
            ex.spin_once(timeout_sec=0.1)
            if time.monotonic() - last > 0.5:
                last = time.monotonic()
                mean = self.beams / self.slots if self.slots else math.nan
                sys.stdout.write(f"\rframes {self.frames:6d}  phase {self.phase:<6}  beams/slot {mean:5.2f}   ")
                sys.stdout.flush()
        node.destroy_node()
        ctx.try_shutdown()
        sys.stdout.write("\n")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
