"""``v2eda_node``: detection + crop of a frame -> the visual sensing information (VSI), paper Sec. IV.

Wiring only; the model is :class:`ccisac_bs.models.v2eda.V2EDA` with the shipped weights.
Pairs ``/ccisac/camera/detection`` and ``/ccisac/camera/crop`` by header stamp (the frame's
capture time) and publishes ``/ccisac/vsi`` with the same stamp:

* detected and its crop here -> V2EDA -> VSI(valid, theta, phi, score of the detection);
* "no detection" -> VSI(valid = False) at once (the BS then tracks Echo-only);
* detected but its crop not here within ``crop_wait_s`` -> VSI(valid = False), counted.
"""

from __future__ import annotations

import time

import numpy as np
from rclpy.node import Node

from ccisac_msgs_py import convert, topics
from ccisac_msgs_py.node_runtime import (
    Diagnostics,
    InputGuard,
    Param,
    ParameterError,
    declare_parameters,
    node_defaults,
    node_main,
)
from ccisac_msgs_py.types import VSI

#: Shortest period [s] the crop-wait deadline timer is armed with (a deadline already due fires this soon).
MIN_TIMER_S = 0.0005
#: Period [s] of the deadline timer while nothing waits. It is never cancelled: a cancel from one callback
#: can meet the executor taking the same timer as ready ("timer is canceled", RCLError), which a
#: multi-threaded executor (ccisac-launch --single-process) hit; an idle wake-up per second costs nothing.
IDLE_TIMER_S = 1.0

PARAMS = (
    Param("model", "V2EDA variant to run", choices=("v2eda", "v2eda-nocrop", "v2eda-concat", "v2eda-single-token")),
    Param("weights_dir", "directory of the model weights ('' = the shipped ones)"),
    Param("crop_wait_s", "bounded wait for the crop of a detected frame [s]", lo=0.0, hi=1.0),
    Param("buffer_frames", "frames kept while pairing detections and crops", lo=2, hi=10_000),
)


class V2edaNode(Node):
    """Pairs detections with crops and publishes the VSI of each frame."""

    def __init__(self, overrides: dict | None = None, **node_kwargs):
        super().__init__("v2eda_node", **node_kwargs)
        p = declare_parameters(self, PARAMS, {**node_defaults("ccisac_bs", "v2eda_node"), **(overrides or {})})
        import torch

        from .models.inference import FrozenV2EDA
        from .models.weights import load_weights

        torch.set_num_threads(1)
        try:
            model, _meta = load_weights(p["model"], p["weights_dir"] or None)
        except (FileNotFoundError, ValueError, KeyError) as exc:
            raise ParameterError(f"parameter 'model'/'weights_dir': cannot load {p['model']}: {exc}") from None
        self.model = FrozenV2EDA(model.eval(), p["model"])  # batch-1 frozen program (models/inference.py)
        self.uses_crop = p["model"] != "v2eda-nocrop"
        self.crop_wait_s = float(p["crop_wait_s"])
        self.buffer = int(p["buffer_frames"])
        self.detections: dict[int, tuple[object, float]] = {}
        self.crops: dict[int, object] = {}
        self.done_stamp = -1
        self.diag = Diagnostics(self)
        self.guard = InputGuard(self.diag, self.get_logger())
        self.pub = self.create_publisher(topics.VSI.msg_class, topics.VSI.name, topics.VSI.qos.to_rclpy())
        self.create_subscription(
            topics.DETECTION.msg_class, topics.DETECTION.name, self._on_detection, topics.DETECTION.qos.to_rclpy()
        )
        self.create_subscription(topics.CROP.msg_class, topics.CROP.name, self._on_crop, topics.CROP.qos.to_rclpy())
        # Deadline timer (as bs_node's): armed for the oldest waiting detection's crop_wait_s, idle (1 s) when none
        # waits; the periodic 5 ms timer cost ~20 % of a core (idle v2eda_node) in wake-ups (docs/perf.md).
        self.expire_timer = self.create_timer(IDLE_TIMER_S, self._on_expire_timer)

    def _on_detection(self, msg) -> None:
        det = self.guard.decode(topics.DETECTION, msg)
        if det is None:
            return
        if det.stamp_ns <= self.done_stamp or det.stamp_ns in self.detections:
            self.diag.count("stale_or_duplicate")
            return
        if not det.detected:
            self._publish(VSI(det.stamp_ns, False))
            return
        self.detections[det.stamp_ns] = (det, time.monotonic())
        self._trim(self.detections)
        self._try(det.stamp_ns)
        self._arm_expiry()

    def _on_crop(self, msg) -> None:
        crop = self.guard.decode(topics.CROP, msg)
        if crop is None:
            return
        if crop.stamp_ns <= self.done_stamp:
            self.diag.count("stale_or_duplicate")
            return
        self.crops[crop.stamp_ns] = crop
        self._trim(self.crops)
        self._try(crop.stamp_ns)
        self._arm_expiry()

    def _trim(self, d: dict) -> None:
        while len(d) > self.buffer:
            del d[min(d)]
            self.diag.count("buffer_overflow")

    def _try(self, stamp: int) -> None:
        if stamp not in self.detections or (self.uses_crop and stamp not in self.crops):
            return
        det, _ = self.detections.pop(stamp)
        crop = self.crops.pop(stamp, None)
        t0 = time.perf_counter()
        theta, phi = self.model.predict_angles(
            np.array([det.box_xywh]), None if not self.uses_crop else crop.image[None]
        )
        self.diag.latency("v2eda", time.perf_counter() - t0)
        self._publish(VSI(stamp, True, float(theta[0]), float(phi[0]), det.score))

    def _on_expire_timer(self) -> None:
        self._expire()
        self._arm_expiry()

    def _arm_expiry(self) -> None:
        """Arm the expiry timer for the oldest waiting detection's deadline (arrival + crop_wait_s)."""
        if not self.detections:
            self.expire_timer.timer_period_ns = int(IDLE_TIMER_S * 1e9)
            self.expire_timer.reset()
            return
        first = min(arrived for _, arrived in self.detections.values())
        remaining = first + self.crop_wait_s - time.monotonic()
        self.expire_timer.timer_period_ns = int(max(remaining, MIN_TIMER_S) * 1e9)
        self.expire_timer.reset()

    def _expire(self) -> None:
        now = time.monotonic()
        for stamp in sorted(self.detections):
            if now - self.detections[stamp][1] >= self.crop_wait_s:
                del self.detections[stamp]
                self.diag.count("crop_missing")
                self._publish(VSI(stamp, False))

    def _publish(self, vsi: VSI) -> None:
        self.done_stamp = max(self.done_stamp, vsi.stamp_ns)
        self.pub.publish(convert.vsi_to_msg(vsi))
        self.diag.count("published")
        if not vsi.valid:
            self.diag.count("invalid_vsi")


#: The node class, for running several nodes in one process (ccisac-launch --single-process).
NODE_CLASS = V2edaNode


def main(argv: list[str] | None = None) -> int:
    return node_main(
        V2edaNode, "v2eda_node", "V2EDA: detection + crop -> VSI (BS azimuth/elevation from vision).", argv
    )


if __name__ == "__main__":
    raise SystemExit(main())
