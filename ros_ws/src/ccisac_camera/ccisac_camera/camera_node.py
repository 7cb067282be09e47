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

Detection is detect-then-track (:class:`ccisac_camera.detector.infer.TrackedDetector`): while the UAV is
held, only the detector's stage 2 runs at the predicted centre, and the full detection every
``track.full_every`` frames, on a lost track and in the same frame when the tracked score drops below
``score_threshold``. ``track.full_every: 1`` detects every frame in full. Counts in ``/diagnostics``:
``detect_tracked``, ``detect_full``, ``detect_fallbacks``.

A camera that falls behind drops frames rather than lag: an instant whose turn comes more
than ``max_frame_age_s`` after its capture is skipped (counted as ``dropped_frames``; the BS
then runs that slot without VSI).

Fault injection (issue 9, ``ccisac_msgs_py.faults``; all off by default): ``fault.camera_blackout``
windows and ``fault.camera_blackout_period_s`` / ``_duration_s`` (the camera is blind: no render,
the explicit "no detection", no frame), ``fault.occlusion`` windows (the UAV's box is painted over
with the surrounding sky before detection), ``fault.detector_miss_rate`` (a detection is dropped
with this probability). Windows are in flight time since frame 0 (``fault.t0_ns``, 0 = the first
truth seen). The configuration and the counts of affected frames are in ``/diagnostics``
(``fault.*`` keys).

The camera renders the UAV where the truth says; the sky, occluders and birds of a flight
come from the scenario of ``seed`` (``scene_node.yaml`` for the other scenario parameters),
so ``seed`` must match scene_node's (the launcher sets both).
"""

from __future__ import annotations

import math
import time
from concurrent.futures import Future, ThreadPoolExecutor

import cv2
import numpy as np
from rclpy.node import Node

from ccisac_msgs_py import convert, faults, topics
from ccisac_msgs_py.node_runtime import (
    Diagnostics,
    Param,
    ParameterError,
    RateLimitedLog,
    declare_parameters,
    node_defaults,
    node_main,
)
from ccisac_msgs_py.types import ContractError, Detection

#: Occlusion fault: the painted patch is the UAV's box grown by this fraction of its size on
#: each side plus OCCLUSION_PAD_PX pixels (covers the anti-aliased edge and the shadow).
OCCLUSION_GROW = 0.5
OCCLUSION_PAD_PX = 2
#: Stream id of the fault-injection random generator (independent of the scenario's draws).
FAULT_RNG_STREAM = 9
#: OpenCV worker threads of the camera process. One: the per-frame operations (blend, noise, resize, JPEG)
#: are a few milliseconds each, and on the two-core host a second OpenCV thread only competes with the
#: other nodes (docs/perf.md: render 12.8 -> 9.8 ms process CPU per frame, wall time no worse).
CV2_THREADS = 1

NODE_PARAMS = (
    Param("source", "where frames come from (render: the synthetic camera)", choices=("render",)),
    Param("seed", "scenario seed of the world to render (= scene_node's seed)", lo=0, hi=2**31 - 1),
    Param("score_threshold", "detections below this score are 'no detection'", lo=0.0, hi=1.0),
    Param("top_k", "stage-1 cells refined per frame", lo=1, hi=64),
    Param("flips", "true: the re-centred stage-2 pass averages the patch and its 3 flips (box and score); "
          "false: one patch, first-pass score (cheaper)"),
    Param("weights", "detector weights file ('' = the shipped ones)"),
    Param("backend", "detector backend: torch (the shipped model, detect-then-track) or onnx (any YOLO-format "
          "ONNX model through OpenCV DNN, full detection on every frame)", choices=("torch", "onnx")),
    Param("onnx.model", "ONNX file of the onnx backend (ccisac-train-detector export-onnx writes ours)"),
    Param("onnx.layout", "output layout of the ONNX model", choices=("yolov5", "yolov8")),
    Param("onnx.input_h", "ONNX model input height [px]", lo=1, hi=8192),
    Param("onnx.input_w", "ONNX model input width [px]", lo=1, hi=8192),
    Param("onnx.class_index", "class index of the UAV in the ONNX model's output", lo=0, hi=10_000),
    Param("track.full_every", "full two-stage detection at least every n frames; in between stage 2 alone at "
          "the predicted centre while the UAV is held (1 = full detection on every frame)", lo=1, hi=10_000),
    Param("track.passes", "stage-2 passes of a tracked frame", lo=1, hi=4),
    Param("track.max_gap_s", "a track older than this is not followed [s]", lo=1e-3, hi=10.0),
    Param("publish_image", "full frames on the graph", choices=("none", "compressed", "raw")),
    Param("image_every_n", "publish every n-th full frame", lo=1, hi=10_000),
    Param("jpeg_quality", "JPEG quality of compressed frames", lo=1, hi=100),
    Param(
        "max_frame_age_s", "drop a truth instant older than this when its turn comes [s] (0 = never)", lo=0.0, hi=60.0
    ),
    # fault injection (issue 9)
    Param("fault.t0_ns", "stamp of the flight's frame 0 for fault windows [ns] (0 = first truth seen)", lo=0,
          hi=2**63 - 1),
    Param("fault.camera_blackout", "blackout windows 'START:END,...' [s of flight time] ('' = none)"),
    Param("fault.camera_blackout_period_s", "periodic blackout: every period [s] (0 = off)", lo=0.0, hi=3600.0),
    Param("fault.camera_blackout_duration_s", "periodic blackout: for this long [s]", lo=0.0, hi=3600.0),
    Param("fault.occlusion", "occlusion bursts 'START:END,...' [s of flight time] ('' = none)"),
    Param("fault.detector_miss_rate", "probability that a detection is dropped", lo=0.0, hi=1.0),
)


class CameraNode(Node):
    """Renders, detects and publishes one frame per truth instant."""

    def __init__(self, overrides: dict | None = None, **node_kwargs):
        super().__init__("camera_node", **node_kwargs)
        cv2.setNumThreads(CV2_THREADS)
        defaults = {**node_defaults("ccisac_camera", "camera_node"), **(overrides or {})}
        p = declare_parameters(self, NODE_PARAMS, defaults)
        self._init_faults(p)  # before the weights load: a bad fault parameter fails fast
        from .detector.infer import Detector, TrackedDetector
        from .render import Renderer
        from .scene import Scene, SceneConfig

        if not isinstance(p["flips"], bool):
            raise ParameterError(f"parameter 'flips': expected true or false, got {p['flips']!r}")
        try:
            self.scene = Scene(SceneConfig.from_yaml(seed=int(p["seed"])))
            if p["backend"] == "onnx":  # no stage 2 of its own to track with: a full detection on every frame
                from .detector.onnx_backend import OnnxDetector

                self.detector = TrackedDetector(OnnxDetector.from_params(p, float(p["score_threshold"])),
                                                full_every=1)
            else:
                self.detector = TrackedDetector(
                    Detector(p["weights"] or None, float(p["score_threshold"]), int(p["top_k"]), num_threads=1,
                             flips=p["flips"]),
                    full_every=int(p["track.full_every"]), passes=int(p["track.passes"]),
                    max_gap_s=float(p["track.max_gap_s"]),
                )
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
        self.flight_id = -1
        # the compressed full frame is encoded and published on a worker thread (cv2.imencode releases the GIL),
        # off the detection's critical path; one frame in flight at most, so frames stay in order
        self._image_pool = (
            ThreadPoolExecutor(1, thread_name_prefix="camera_image") if self.publish_image == "compressed" else None
        )
        self._image_future: Future | None = None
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

    def _init_faults(self, p: dict) -> None:
        try:
            self.blackout = faults.parse_windows("parameter 'fault.camera_blackout'", p["fault.camera_blackout"])
            self.occlusion = faults.parse_windows("parameter 'fault.occlusion'", p["fault.occlusion"])
        except ValueError as exc:
            raise ParameterError(str(exc)) from None
        self.blackout_period_s = float(p["fault.camera_blackout_period_s"])
        self.blackout_duration_s = float(p["fault.camera_blackout_duration_s"])
        if self.blackout_period_s > 0 and not 0 < self.blackout_duration_s < self.blackout_period_s:
            raise ParameterError(
                "parameter 'fault.camera_blackout_duration_s': expected 0 < duration < "
                f"fault.camera_blackout_period_s = {self.blackout_period_s:g} s, got {self.blackout_duration_s:g}"
            )
        self.miss_rate = float(p["fault.detector_miss_rate"])
        self.fault_clock = faults.FaultClock(int(p["fault.t0_ns"]))
        self.fault_rng = np.random.default_rng([int(p["seed"]), FAULT_RNG_STREAM])
        self.fault_config = {
            **faults.window_keys(faults.CAMERA_BLACKOUT, self.blackout),
            **faults.periodic_keys(f"{faults.CAMERA_BLACKOUT}_periodic", self.blackout_period_s,
                                   self.blackout_duration_s),
            **faults.window_keys(faults.OCCLUSION, self.occlusion),
        }
        if self.miss_rate > 0:
            self.fault_config["fault.detector_miss_rate"] = self.miss_rate
        self.faults_on = bool(self.fault_config)

    def _fault_time(self, stamp_ns: int) -> float:
        """Flight time [s] of a frame; records the fault configuration in the diagnostics once t0 is known."""
        t = self.fault_clock.t_s(stamp_ns)
        if self.faults_on and faults.T0_KEY not in self.diag.counters:
            self.diag.counters.update(self.fault_config)
            self.diag.counters[faults.T0_KEY] = self.fault_clock.t0_ns
        return t

    def _on_odom(self, msg) -> None:
        self._keep(self.odom, msg)

    def _on_cam(self, msg) -> None:
        self._keep(self.cam, msg)

    def _keep(self, halves: dict, msg) -> None:
        """Store one half of a truth instant by its stamp (a bad stamp is counted, never raised)."""
        self.diag.count("received")
        try:
            stamp = convert.stamp_from_msg(msg.header.stamp)
        except ContractError as exc:
            self.diag.count("rejected")
            self.rlog.warn("truth", f"truth: rejected: {exc}")
            return
        halves[stamp] = msg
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
        t_s = self._fault_time(truth.stamp_ns)
        if self.max_age_ns and time.time_ns() - truth.stamp_ns > self.max_age_ns:
            self.diag.count("dropped_frames")
            return
        if faults.in_windows(self.blackout, t_s) or faults.in_periodic(
            self.blackout_period_s, self.blackout_duration_s, t_s
        ):
            self.pub_det.publish(convert.detection_to_msg(Detection.none(truth.stamp_ns)))
            self.diag.count("fault.camera_blackout_frames")
            self.diag.count("published")
            return
        t0 = time.perf_counter()
        rgb = self.renderer.render(truth)
        if truth.in_view and faults.in_windows(self.occlusion, t_s):
            occlude(rgb, truth.box_xywh)
            self.diag.count("fault.occluded_frames")
        t1 = time.perf_counter()
        if truth.flight_id != self.flight_id:  # a new flight: the UAV is elsewhere
            self.detector.reset()
            self.flight_id = truth.flight_id
        try:
            det, crop = self.detector.detect(rgb, truth.stamp_ns)
        except Exception as exc:  # noqa: BLE001 - one failed frame must not stop the camera
            self.detector.reset()
            det, crop = Detection.none(truth.stamp_ns), None
            self.diag.count("detect_errors")
            self.rlog.warn("detect", f"detector failed on frame {truth.stamp_ns}: {exc!r}; published 'no detection'")
        if det.detected and self.miss_rate > 0 and self.fault_rng.random() < self.miss_rate:
            det, crop = Detection.none(truth.stamp_ns), None
            self.diag.count("fault.detector_misses")
        t2 = time.perf_counter()
        self.pub_det.publish(convert.detection_to_msg(det))
        if crop is not None:
            self.pub_crop.publish(convert.crop_to_msg(crop))
        if self.pub_img is not None and self.frames % self.image_every_n == 0:
            self._publish_image(truth.stamp_ns, rgb)
        self.frames += 1
        self.diag.count("published")
        self.diag.count("detections", int(det.detected))
        self.diag.counters.update({f"detect_{k}": v for k, v in self.detector.counts.items()})
        self.diag.latency("render", t1 - t0)
        self.diag.latency("detect", t2 - t1)

    def _publish_image(self, stamp_ns: int, rgb: np.ndarray) -> None:
        """Publish the full frame: raw at once; compressed on the worker thread, after the previous one."""
        if self._image_pool is None:
            self.pub_img.publish(self._image_msg(stamp_ns, rgb))
            return
        self._wait_image()
        self._image_future = self._image_pool.submit(lambda: self.pub_img.publish(self._image_msg(stamp_ns, rgb)))

    def _wait_image(self) -> None:
        if self._image_future is None:
            return
        try:
            self._image_future.result()
        except Exception as exc:  # noqa: BLE001 - a failed encode/publish is counted, never raised
            self.diag.count("image_errors")
            self.rlog.warn("image", f"full frame: not published: {exc}")
        self._image_future = None

    def destroy_node(self):
        if self._image_pool is not None:
            self._wait_image()
            self._image_pool.shutdown(wait=True)
        return super().destroy_node()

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


def occlude(rgb: np.ndarray, box_xywh) -> None:
    """Occlusion fault: paint the normalised box ``[x_c, y_c, w, h]`` (grown by ``OCCLUSION_GROW``) of the
    (H, W, 3) uint8 frame ``rgb`` in place with the mean colour of the patch's border (the sky around it)."""
    h, w = rgb.shape[:2]
    xc, yc, bw, bh = box_xywh
    gx, gy = bw * w * (0.5 + OCCLUSION_GROW) + OCCLUSION_PAD_PX, bh * h * (0.5 + OCCLUSION_GROW) + OCCLUSION_PAD_PX
    x0, x1 = max(0, int(xc * w - gx)), min(w, int(math.ceil(xc * w + gx)))
    y0, y1 = max(0, int(yc * h - gy)), min(h, int(math.ceil(yc * h + gy)))
    if x1 <= x0 or y1 <= y0:
        return
    patch = rgb[y0:y1, x0:x1]
    border = np.concatenate([patch[0], patch[-1], patch[:, 0], patch[:, -1]]).reshape(-1, 3)
    patch[:] = border.mean(axis=0).astype(np.uint8)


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
