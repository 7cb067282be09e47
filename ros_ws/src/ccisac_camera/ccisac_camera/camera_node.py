"""``camera_node``: Task A. Renders the frame of each truth instant, detects the UAV, publishes box + crop.

Wiring only; the cores are :class:`ccisac_camera.render.Renderer` (the camera's view of the
world of ``scene_node``), :class:`ccisac_camera.detector.infer.Detector` (the shipped
two-stage detector) and :func:`ccisac_camera.crops.make_crop` (eq. (10)).

For every truth instant (``/ccisac/truth`` + ``/ccisac/truth/camera``, paired by stamp) it
publishes, stamped with that capture time:

* ``/ccisac/camera/detection``: eq. (9) box and score, or the explicit "no detection";
* ``/ccisac/camera/crop``: the 64x64 crop, when detected;
* ``/ccisac/camera/image[/compressed]``: the full frame, every ``image_every_n``-th frame,
  as ``publish_image`` says (``compressed`` = JPEG keeps MCAP logs usable).

A camera that falls behind drops frames rather than lag: an instant whose turn comes more
than ``max_frame_age_s`` after its capture is skipped (counted as ``dropped_frames``; the BS
then runs that slot without VSI).

The camera renders the UAV where the truth says; the sky, occluders and birds of a flight
come from the scenario of ``seed`` (``scene_node.yaml`` for the other scenario parameters),
so ``seed`` must match scene_node's (the launcher sets both).
"""

from __future__ import annotations

import time

import cv2
import numpy as np
from rclpy.node import Node

from ccisac_msgs_py import convert, topics
from ccisac_msgs_py.node_runtime import (
    Diagnostics,
    Param,
    ParameterError,
    RateLimitedLog,
    declare_parameters,
    node_defaults,
    node_main,
)
from ccisac_msgs_py.types import ContractError

NODE_PARAMS = (
    Param("source", "where frames come from (render: the synthetic camera)", choices=("render",)),
    Param("seed", "scenario seed of the world to render (= scene_node's seed)", lo=0, hi=2**31 - 1),
    Param("score_threshold", "detections below this score are 'no detection'", lo=0.0, hi=1.0),
    Param("top_k", "stage-1 cells refined per frame", lo=1, hi=64),
    Param("weights", "detector weights file ('' = the shipped ones)"),
    Param("publish_image", "full frames on the graph", choices=("none", "compressed", "raw")),
    Param("image_every_n", "publish every n-th full frame", lo=1, hi=10_000),
    Param("jpeg_quality", "JPEG quality of compressed frames", lo=1, hi=100),
    Param(
        "max_frame_age_s", "drop a truth instant older than this when its turn comes [s] (0 = never)", lo=0.0, hi=60.0
    ),
)


class CameraNode(Node):
    """Renders, detects and publishes one frame per truth instant."""

    def __init__(self, overrides: dict | None = None, **node_kwargs):
        super().__init__("camera_node", **node_kwargs)
        defaults = {**node_defaults("ccisac_camera", "camera_node"), **(overrides or {})}
        p = declare_parameters(self, NODE_PARAMS, defaults)
        from .detector.infer import Detector
        from .render import Renderer
        from .scene import Scene, SceneConfig

        try:
            self.scene = Scene(SceneConfig.from_yaml(seed=int(p["seed"])))
            self.detector = Detector(p["weights"] or None, float(p["score_threshold"]), int(p["top_k"]), num_threads=1)
        except (ValueError, FileNotFoundError) as exc:
            raise ParameterError(str(exc)) from None
        self.renderer = Renderer(self.scene)
        self.renderer.prepare(0)  # the first flight's sky, before the first frame arrives
        self.publish_image = p["publish_image"]
        self.image_every_n = int(p["image_every_n"])
        self.jpeg_quality = int(p["jpeg_quality"])
        self.max_age_ns = int(float(p["max_frame_age_s"]) * 1e9)
        self.odom: dict[int, object] = {}
        self.cam: dict[int, object] = {}
        self.frames = 0
        self.diag = Diagnostics(self)
        self.rlog = RateLimitedLog(self.get_logger())
        self.pub_det = self.create_publisher(
            topics.DETECTION.msg_class, topics.DETECTION.name, topics.DETECTION.qos.to_rclpy()
        )
        self.pub_crop = self.create_publisher(topics.CROP.msg_class, topics.CROP.name, topics.CROP.qos.to_rclpy())
        img_topic = topics.IMAGE_COMPRESSED if self.publish_image == "compressed" else topics.IMAGE
        self.pub_img = (
            None
            if self.publish_image == "none"
            else self.create_publisher(img_topic.msg_class, img_topic.name, img_topic.qos.to_rclpy())
        )
        self.create_subscription(topics.TRUTH.msg_class, topics.TRUTH.name, self._on_odom, topics.TRUTH.qos.to_rclpy())
        self.create_subscription(
            topics.TRUTH_CAMERA.msg_class, topics.TRUTH_CAMERA.name, self._on_cam, topics.TRUTH_CAMERA.qos.to_rclpy()
        )

    def _on_odom(self, msg) -> None:
        self.diag.count("received")
        self.odom[convert.stamp_from_msg(msg.header.stamp)] = msg
        self._pair()

    def _on_cam(self, msg) -> None:
        self.diag.count("received")
        self.cam[convert.stamp_from_msg(msg.header.stamp)] = msg
        self._pair()

    def _pair(self) -> None:
        for stamp in sorted(set(self.odom) & set(self.cam)):
            odom, cam = self.odom.pop(stamp), self.cam.pop(stamp)
            try:
                truth = convert.truth_from_msgs(odom, cam)
            except ContractError as exc:
                self.diag.count("rejected")
                self.rlog.warn("truth", f"truth: rejected: {exc}")
                continue
            self._frame(truth)
        for d in (self.odom, self.cam):  # an unpaired half older than 1 s will never pair
            for s in [s for s in d if d and s < max(d) - 1_000_000_000]:
                del d[s]
                self.diag.count("unpaired")

    def _frame(self, truth) -> None:
        if self.max_age_ns and time.time_ns() - truth.stamp_ns > self.max_age_ns:
            self.diag.count("dropped_frames")
            return
        t0 = time.perf_counter()
        rgb = self.renderer.render(truth)
        t1 = time.perf_counter()
        det, crop = self.detector.detect(rgb, truth.stamp_ns)
        t2 = time.perf_counter()
        self.pub_det.publish(convert.detection_to_msg(det))
        if crop is not None:
            self.pub_crop.publish(convert.crop_to_msg(crop))
        if self.pub_img is not None and self.frames % self.image_every_n == 0:
            self.pub_img.publish(self._image_msg(truth.stamp_ns, rgb))
        self.frames += 1
        self.diag.count("published")
        self.diag.count("detections", int(det.detected))
        self.diag.latency("render", t1 - t0)
        self.diag.latency("detect", t2 - t1)

    def _image_msg(self, stamp_ns: int, rgb: np.ndarray):
        if self.publish_image == "raw":
            return convert.rgb_to_image_msg(stamp_ns, rgb)
        ok, buf = cv2.imencode(
            ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality]
        )
        msg = topics.IMAGE_COMPRESSED.msg_class()
        msg.header.stamp = convert.stamp_to_msg(stamp_ns)
        msg.header.frame_id = "camera_optical"
        msg.format = "jpeg"
        msg.data = buf.tobytes() if ok else b""
        return msg


#: The node class, for running several nodes in one process (ccisac-launch --single-process).
NODE_CLASS = CameraNode


def main(argv: list[str] | None = None) -> int:
    return node_main(
        CameraNode,
        "camera_node",
        "Task A camera: renders each truth instant, detects the UAV, publishes box, crop and frames.",
        argv,
    )


if __name__ == "__main__":
    raise SystemExit(main())
