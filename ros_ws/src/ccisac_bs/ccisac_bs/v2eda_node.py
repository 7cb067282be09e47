"""``v2eda_node``: detection + crop of a frame -> the visual sensing information (VSI), paper Sec. IV.

Wiring only; the model is :class:`ccisac_bs.models.v2eda.V2EDA` with the shipped weights, the
pairing a :class:`ccisac_msgs_py.timing.StampJoin`. Pairs ``/ccisac/camera/detection`` and
``/ccisac/camera/crop`` by header stamp (the frame's capture time) and publishes ``/ccisac/vsi``
with the same stamp:

* detected and its crop here -> V2EDA -> VSI(valid, theta, phi, score of the detection);
* "no detection" -> VSI(valid = False) at once (the BS then tracks Echo-only);
* detected but its crop not here within ``crop_wait_s`` (on the node's ROS clock: simulated time with
  ``use_sim_time``, docs/graph.md "Clocks") -> VSI(valid = False), counted (``crop_missing``).

A detection or crop at or before the newest published stamp, or a second detection of a waiting frame,
is counted (``stale_or_duplicate``); at most ``buffer_frames`` detections and crops wait (the oldest
dropped first, ``buffer_overflow``). ``v2eda-nocrop`` pairs nothing: each detection is its frame.
``crop_wait_s`` may be set while the node runs (docs/graph.md, "Run-time parameters"): it holds from the
next input on, for the frames already waiting too; the other parameters are read-only.
"""

from __future__ import annotations

import time

from rclpy.node import Node

from ccisac_msgs_py import convert, topics
from ccisac_msgs_py.node_runtime import (
    DeadlineTimer,
    Diagnostics,
    DynamicParameters,
    InputGuard,
    Param,
    ParameterError,
    RosClock,
    declare_parameters,
    node_defaults,
    node_main,
)
from ccisac_msgs_py.timing import StampJoin
from ccisac_msgs_py.types import VSI

from .model_names import V2EDA_NAMES
from .vsi import VsiEstimator

PARAMS = (
    Param("model", "V2EDA variant to run", choices=V2EDA_NAMES),
    Param("weights_dir", "directory of the model weights ('' = the shipped ones)"),
    Param("crop_wait_s", "bounded wait for the crop of a detected frame [s]", lo=0.0, hi=1.0, dynamic=True),
    Param("buffer_frames", "frames kept while pairing detections and crops", lo=2, hi=10_000),
)
#: Parts of a frame in the stamp join.
DETECTION, CROP = "detection", "crop"


class V2edaNode(Node):
    """Pairs detections with crops and publishes the VSI of each frame."""

    def __init__(self, overrides: dict | None = None, **node_kwargs):
        super().__init__("v2eda_node", **node_kwargs)
        p = declare_parameters(self, PARAMS, {**node_defaults("ccisac_bs", "v2eda_node"), **(overrides or {})})
        self.params = DynamicParameters(self, PARAMS, p)  # crop_wait_s: from the next input (_retune)
        import torch

        from .models.inference import FrozenV2EDA
        from .models.weights import load_weights

        torch.set_num_threads(1)
        try:
            model, _meta = load_weights(p["model"], p["weights_dir"] or None)
        except (FileNotFoundError, ValueError, KeyError) as exc:
            raise ParameterError(f"parameter 'model'/'weights_dir': cannot load {p['model']}: {exc}") from None
        self.model = FrozenV2EDA(model.eval(), p["model"])  # batch-1 frozen program (models/inference.py)
        self.vsi = VsiEstimator(self.model)  # detection + crop -> VSI (vsi.py, shared with the offline engine)
        self.uses_crop = p["model"] != "v2eda-nocrop"
        self.diag = Diagnostics(self)
        self.guard = InputGuard(self.diag, self.get_logger())
        self.clock = RosClock(self)  # the crop waits: the node's clock (use_sim_time: /clock, docs/graph.md Clocks)
        self.frames = StampJoin(
            (DETECTION, CROP) if self.uses_crop else (DETECTION,), int(p["buffer_frames"]), self.clock,
            wait_s=float(p["crop_wait_s"]), deadline_parts=(DETECTION,),
            on_overflow=lambda _part, _stamp: self.diag.count("buffer_overflow"),
        )
        self.pub = self.create_publisher(topics.VSI.msg_class, topics.VSI.name, topics.VSI.qos.to_rclpy())
        self.create_subscription(
            topics.DETECTION.msg_class, topics.DETECTION.name, self._on_detection, topics.DETECTION.qos.to_rclpy()
        )
        self.create_subscription(topics.CROP.msg_class, topics.CROP.name, self._on_crop, topics.CROP.qos.to_rclpy())
        # at the oldest waiting detection's crop_wait_s deadline: a periodic 5 ms timer cost ~20 % of a core
        # (idle v2eda_node) in wake-ups (docs/perf.md)
        self.expire_timer = DeadlineTimer(self, self._on_expire_timer)

    def _retune(self) -> None:
        """Apply the accepted run-time parameter changes before the next input is handled: a new
        ``crop_wait_s`` holds for the frames waiting too (``StampJoin.set_wait_s``)."""
        changes = self.params.take()
        if "crop_wait_s" in changes:
            self.frames.set_wait_s(float(changes["crop_wait_s"]))
        if changes:
            self.diag.count("parameter_changes", len(changes))

    def _on_detection(self, msg) -> None:
        self._retune()
        det = self.guard.decode(topics.DETECTION, msg)
        if det is None:
            return
        if self.frames.is_stale(det.stamp_ns) or self.frames.has(DETECTION, det.stamp_ns):
            self.diag.count("stale_or_duplicate")
            return
        if not det.detected:
            self._publish(self.vsi.vsi(det, None))
            return
        self._paired(self.frames.add(DETECTION, det.stamp_ns, det))

    def _on_crop(self, msg) -> None:
        self._retune()
        crop = self.guard.decode(topics.CROP, msg)
        if crop is None:
            return
        if self.frames.is_stale(crop.stamp_ns):
            self.diag.count("stale_or_duplicate")
            return
        if self.uses_crop:
            self._paired(self.frames.add(CROP, crop.stamp_ns, crop))

    def _paired(self, frame: tuple | None) -> None:
        """Run V2EDA on a complete frame (detection[, crop]) and publish its VSI; re-arm the expiry timer."""
        if frame is not None:
            det, crop = frame if self.uses_crop else (frame[0], None)
            t0 = time.perf_counter()
            vsi = self.vsi.vsi(det, crop)
            self.diag.latency("v2eda", time.perf_counter() - t0)
            self._publish(vsi)
        self.expire_timer.arm(self.frames.next_deadline(), self.clock.now_ns())

    def _on_expire_timer(self) -> None:
        self._retune()
        for stamp, _parts in self.frames.expired():
            self.diag.count("crop_missing")
            self._publish(VSI(stamp, False))
        self.expire_timer.arm(self.frames.next_deadline(), self.clock.now_ns())

    def _publish(self, vsi: VSI) -> None:
        self.frames.release(vsi.stamp_ns)
        self.pub.publish(convert.vsi_to_cdr(vsi))  # vsi_to_msg serialised (docs/graph.md, "Per-message cost")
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
