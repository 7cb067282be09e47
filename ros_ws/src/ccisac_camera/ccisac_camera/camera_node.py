"""``camera_node``: Task A. Renders the frame of each truth instant, detects the UAV, publishes box + crop.

Wiring only; the core is :class:`ccisac_camera.frame_pipeline.FramePipeline`: the frame-age drop
(``max_frame_age_s``, counted ``dropped_frames``), the camera faults (``fault.*``, docs/reliability.md),
the render (:class:`ccisac_camera.render.Renderer`, the world of ``scene_node``) and detect-then-track
(:class:`ccisac_camera.detector.infer.TrackedDetector`: stage 2 alone at the predicted centre while the
UAV is held, a full detection every ``track.full_every`` frames and on a lost or weak track; counts
``detect_tracked``, ``detect_full``, ``detect_fallbacks``). For every truth instant (``/ccisac/truth`` +
``/ccisac/truth/camera``, paired by stamp in a :class:`ccisac_msgs_py.timing.StampJoin`) it publishes,
stamped with that capture time:

* ``/ccisac/camera/detection``: eq. (9) box and score, or the explicit "no detection";
* ``/ccisac/camera/crop``: the 64x64 crop (eq. (10)), when detected;
* ``/ccisac/camera/image[/compressed]``: the full frame, every ``image_every_n``-th frame,
  as ``publish_image`` says (``compressed`` = JPEG keeps MCAP logs usable; with ``image_camera_jpeg`` the
  simulated camera's own JPEG, whose decoding is the frame the detector saw, else encoded at ``jpeg_quality``),
  each followed by its
  ``/ccisac/camera/camera_info`` (the pinhole model; same stamp and frame_id) and ``/ccisac/camera/detection_box``
  (the detection's box on it, an ImageMarker);
* once at start (transient local): ``/ccisac/tf_static/camera`` (``bs_enu -> camera_optical``, and ``/tf_static``
  where tf2_msgs is installed) and ``/ccisac/camera/frustum`` (docs/graph.md, "Spatial topics").

The sky, occluders and birds of a flight come from the scenario of ``seed`` (``scene_node.yaml`` for
the other scenario parameters), so ``seed`` must match scene_node's (the launcher sets both).

Real frames (``source``: folder | video | mcap, :mod:`ccisac_camera.sources`; docs/camera.md, "Frame
sources"): no truth is subscribed; the frames of ``source.path`` are paced on the node's clock at the file's
rate (:class:`ccisac_camera.sources.SourcePlayer`, a deadline timer), each stamped with its capture time,
detected and published as above (no occlusion fault: it needs the truth's box). A frame that cannot be read
is counted (``source_unreadable``) and named in the log; ``source_frames`` counts the others, ``source_end``
is 1 once the source is exhausted (the node stays up).

Run-time parameters (docs/graph.md, "Run-time parameters"): the detector's ``score_threshold`` and
``top_k``, ``max_frame_age_s``, ``image_every_n``, ``jpeg_quality`` and the ``fault.*`` windows and rates may
be set while the node runs; they hold from the next frame on. The rest is read-only.
"""

from __future__ import annotations

import cv2
from rclpy.node import Node

from ccisac_msgs_py import convert, spatial, topics
from ccisac_msgs_py.node_runtime import (
    DeadlineTimer,
    Diagnostics,
    DynamicParameters,
    Param,
    ParameterError,
    RateLimitedLog,
    RosClock,
    declare_parameters,
    node_defaults,
    node_main,
)
from ccisac_msgs_py.types import ContractError

from . import frame_pipeline as fp
from .sources import SOURCES, STAMPS, SourcePlayer, open_source

#: OpenCV worker threads of the camera process. One: the per-frame operations (blend, noise, resize, JPEG)
#: are a few milliseconds each, and on the two-core host a second OpenCV thread only competes with the
#: other nodes (docs/perf.md: render 12.8 -> 9.8 ms process CPU per frame, wall time no worse).
CV2_THREADS = 1
#: The occlusion fault (``frame_pipeline.occlude``), also under its old name here.
occlude = fp.occlude

NODE_PARAMS = (
    Param("source", "where frames come from: render (the synthetic camera, one frame per truth instant), folder "
          "(images sorted by name), video (a file or /dev/videoN), mcap (an image topic); docs/camera.md",
          choices=SOURCES),
    Param("source.path", "folder, video file or device, or MCAP file of the source ('' with render)"),
    Param("source.fps", "frame rate of a folder, and of a video that gives none [1/s]", lo=1e-3, hi=1000.0),
    Param("source.topic", "image topic of an MCAP source (CompressedImage or Image)"),
    Param("source.stamp", "stamp of a source frame: clock (its due time on the node's clock) or file (the "
          "file's own capture time where it has one: MCAP header stamps)", choices=STAMPS),
    Param("seed", "scenario seed of the world to render (= scene_node's seed)", lo=0, hi=2**31 - 1),
    Param("score_threshold", "detections below this score are 'no detection'", lo=0.0, hi=1.0, dynamic=True),
    Param("top_k", "stage-1 cells refined per frame", lo=1, hi=64, dynamic=True),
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
    Param("track.background", "true: full detections on a worker thread beside the tracked pass, merged "
          "track.merge_after frames later (no frame waits for one); false: in the frame that needs one"),
    Param("track.fold_bn", "true: the tracked pass on stage 2 with batch norm folded into its convolutions "
          "(faster; equal to float rounding, not bit for bit)"),
    Param("runtime", "runtime of the two-stage detector's networks: torch (eager), or onnxruntime (stage 1 and the "
          "batch-norm folded stage 2 exported to ONNX, the full and the tracked pass; faster; equal to float "
          "rounding, not bit for bit)", choices=("torch", "onnxruntime")),
    Param("track.search_every", "with no track held, a full detection at most every n frames", lo=1, hi=10_000),
    Param("track.merge_after", "a background full detection is merged at the start of the n-th frame after its "
          "own, waiting there if it has not landed", lo=1, hi=100),
    Param("publish_image", "full frames on the graph", choices=("none", "compressed", "raw")),
    Param("image_every_n", "publish every n-th full frame", lo=1, hi=10_000, dynamic=True),
    Param("jpeg_quality", "JPEG quality of compressed frames encoded here", lo=1, hi=100, dynamic=True),
    Param("image_camera_jpeg", "true: a compressed frame is the simulated camera's own JPEG (the bytes the "
          "detected frame was decoded from, at the flight's quality; no second encode), where it has one; false: "
          "every frame encoded at jpeg_quality"),
    Param("max_frame_age_s", "drop a frame older than this when its turn comes [s] (0 = never)", lo=0.0, hi=60.0,
          dynamic=True),
    # fault injection (docs/reliability.md)
    Param("fault.t0_ns", "stamp of the flight's frame 0 for fault windows [ns] (0 = first truth seen)", lo=0,
          hi=2**63 - 1),
    Param("fault.camera_blackout", "blackout windows 'START:END,...' [s of flight time] ('' = none)", dynamic=True),
    Param("fault.camera_blackout_period_s", "periodic blackout: every period [s] (0 = off)", lo=0.0, hi=3600.0,
          dynamic=True),
    Param("fault.camera_blackout_duration_s", "periodic blackout: for this long [s]", lo=0.0, hi=3600.0,
          dynamic=True),
    Param("fault.occlusion", "occlusion bursts 'START:END,...' [s of flight time] ('' = none)", dynamic=True),
    Param("fault.detector_miss_rate", "probability that a detection is dropped", lo=0.0, hi=1.0, dynamic=True),
)


class CameraNode(Node):
    """Renders, detects and publishes one frame per truth instant."""

    def __init__(self, overrides: dict | None = None, **node_kwargs):
        super().__init__("camera_node", **node_kwargs)
        cv2.setNumThreads(CV2_THREADS)
        defaults = {**node_defaults("ccisac_camera", "camera_node"), **(overrides or {})}
        p = declare_parameters(self, NODE_PARAMS, defaults)
        try:
            camera_faults = fp.CameraFaults(p)  # before the weights load: a bad fault parameter fails fast
        except ValueError as exc:
            raise ParameterError(str(exc)) from None
        from .render import Renderer
        from .scene import SceneConfig, shared_scene

        self.rendered = p["source"] == "render"
        try:
            source = None if self.rendered else open_source(p["source"], p["source.path"], float(p["source.fps"]),
                                                            p["source.topic"])
            self.detector = fp.build_detector(p)
            # one scene with scene_node where both run in one process (scene.shared_scene: the UAV sprite drawn
            # once per frame); a scene of its own otherwise
            self.scene = shared_scene(SceneConfig.from_yaml(seed=int(p["seed"]))) if self.rendered else None
        except (ValueError, FileNotFoundError) as exc:
            raise ParameterError(str(exc)) from None
        self.renderer = Renderer(self.scene) if self.rendered else None
        if self.renderer is not None:
            self.renderer.prepare(0)  # the first flight's sky, before the first frame arrives
        self.publish_image = p["publish_image"]
        self.image_every_n = int(p["image_every_n"])
        self.image_camera_jpeg = bool(p["image_camera_jpeg"])
        self.jpeg_quality = int(p["jpeg_quality"])
        self.frames = 0
        self.diag = Diagnostics(self)
        self.rlog = RateLimitedLog(self.get_logger())
        # the node's ROS clock (simulated time with use_sim_time): arrivals in the join, and the frame age, whose
        # stamps are capture times on that same clock (under --clock lockstep a frame's age is 0)
        self.clock = RosClock(self)
        self.truths = fp.TruthPairing(self.clock, lambda n: self.diag.count("unpaired", n))
        self.pipeline = fp.FramePipeline(self.renderer, self.detector, camera_faults, float(p["max_frame_age_s"]),
                                         self.clock, self.diag, self.rlog.warn)
        # the compressed full frame is encoded and published on a worker thread (cv2.imencode releases the GIL),
        # off the detection's critical path; one frame in flight at most, so frames stay in order
        compressed = self.publish_image == "compressed"
        self._images = fp.InOrderWorker("camera_image", self._image_failed) if compressed else None
        self.pub_det, self.pub_crop = (self.create_publisher(t.msg_class, t.name, t.qos.to_rclpy())
                                       for t in (topics.DETECTION, topics.CROP))
        img = topics.IMAGE_COMPRESSED if compressed else topics.IMAGE
        self.pub_img = None if self.publish_image == "none" else self.create_publisher(
            img.msg_class, img.name, img.qos.to_rclpy())
        self._publish_spatial()
        # run-time parameters: validated on set, applied before the next frame (_retune)
        self.params = DynamicParameters(self, NODE_PARAMS, p, lambda values, _changed: fp.CameraFaults.check(values))
        if self.rendered:  # one frame per truth instant
            self.create_subscription(topics.TRUTH.msg_class, topics.TRUTH.name, self._on_odom,
                                     topics.TRUTH.qos.to_rclpy())
            self.create_subscription(topics.TRUTH_CAMERA.msg_class, topics.TRUTH_CAMERA.name, self._on_cam,
                                     topics.TRUTH_CAMERA.qos.to_rclpy())
        else:  # frames of a file or device, paced on the node's clock; no truth to pair
            self.player = SourcePlayer(source, self.clock, p["source.stamp"])
            self.source_timer = DeadlineTimer(self, self._on_source_timer)
            self.source_timer.arm(self.player.next_deadline(), self.clock.now_ns())
            self.get_logger().info(f"camera_node: frames from {source.description}")

    def _retune(self) -> None:
        """Apply the accepted run-time parameter changes before the next frame."""
        changes = self.params.take()
        if not changes:
            return
        values = self.params.changes.values
        try:
            self.pipeline.retune(changes, values)
        except Exception as exc:  # noqa: BLE001 - a change that cannot be applied must not stop the camera
            self.diag.count("parameter_errors")
            self.rlog.warn("params", f"parameters {sorted(changes)} not applied: {type(exc).__name__}: {exc}")
            return
        self.image_every_n = int(values["image_every_n"])
        self.jpeg_quality = int(values["jpeg_quality"])
        self.diag.count("parameter_changes", len(changes))

    def _on_source_timer(self) -> None:
        """The source's next frame, if due: detected and published, or counted and named if unreadable."""
        try:
            played = self.player.poll()
            if played is not None:
                frame = played.frame
                if frame.rgb is None:
                    self.diag.count("source_unreadable")
                    self.get_logger().warning(f"source: {frame.name}: {frame.error}; skipped")
                else:
                    self.diag.count("source_frames")
                    self._frame_rgb(played.stamp_ns, frame.rgb, played.due_ns)
            if self.player.ended and not self.diag.counters.get("source_end"):
                self.diag.count("source_end")
                self.get_logger().info(f"source: end after {self.diag.counters.get('source_frames', 0)} frames "
                                       f"({self.diag.counters.get('source_unreadable', 0)} unreadable)")
        except Exception as exc:  # noqa: BLE001 - one bad frame must not stop the camera
            self.diag.count("source_errors")
            self.rlog.warn("source", f"source: {type(exc).__name__}: {exc}")
        finally:
            self.source_timer.arm(self.player.next_deadline(), self.clock.now_ns())

    def _on_odom(self, msg) -> None:
        self._keep(fp.ODOM, msg)

    def _on_cam(self, msg) -> None:
        self._keep(fp.CAM, msg)

    def _keep(self, part: str, msg) -> None:
        """One half of a truth instant, by its stamp; a complete instant is a frame (bad input counted)."""
        self.diag.count("received")
        try:
            pair = self.truths.add(part, convert.stamp_from_msg(msg.header.stamp), msg)
            truth = None if pair is None else convert.truth_from_msgs(*pair)
        except ContractError as exc:
            self.diag.count("rejected")
            self.rlog.warn("truth", f"truth: rejected: {exc}")
            truth = None
        if truth is not None:
            self._frame(truth)

    def _frame(self, truth) -> None:
        self._retune()
        self._publish(truth.stamp_ns, self.pipeline.process(truth))

    def _frame_rgb(self, stamp_ns: int, rgb, due_ns: int) -> None:
        self._retune()
        self._publish(stamp_ns, self.pipeline.process_frame(rgb, stamp_ns, due_ns))

    def _publish(self, stamp_ns: int, out) -> None:
        if out is None:
            return
        self.pub_det.publish(convert.detection_to_msg(out.detection))
        if out.crop is not None:
            self.pub_crop.publish(convert.crop_to_msg(out.crop))
        if out.rgb is not None:
            if self.pub_img is not None and self.frames % self.image_every_n == 0:
                self._publish_image(stamp_ns, out.rgb, out.jpeg if self.image_camera_jpeg else None)
                d = out.detection  # its box on that image, for an image viewer (docs/graph.md, "Spatial topics")
                self.pub_box.publish(spatial.detection_box_marker(stamp_ns, d.detected, (d.x_c, d.y_c, d.w, d.h),
                                                                  (out.rgb.shape[1], out.rgb.shape[0])))
            self.frames += 1
        self.diag.count("published")

    def _publish_image(self, stamp_ns: int, rgb, jpeg=None) -> None:
        """Publish the full frame: raw at once; compressed on the worker thread, after the previous one (``jpeg``:
        the camera's own bytes of ``rgb``, published as they are; None: encoded at ``jpeg_quality``)."""
        if self._images is None:
            self._send_image(stamp_ns, rgb)
        else:
            self._images.submit(lambda: self._send_image(stamp_ns, rgb, jpeg))

    def _send_image(self, stamp_ns: int, rgb, jpeg=None) -> None:
        """The full frame, then its CameraInfo (same stamp and frame_id; K scaled to the frame's size)."""
        self.pub_img.publish(self._image_msg(stamp_ns, rgb, jpeg))
        cam = self.camera_model
        self.pub_info.publish(spatial.camera_info(stamp_ns, cam.width_px, cam.height_px, cam.intrinsics,
                                                  image_size_px=(rgb.shape[1], rgb.shape[0])))

    def _publish_spatial(self) -> None:
        """The camera in space (docs/graph.md, "Spatial topics"): its mounting ``bs_enu -> camera_optical`` and
        frustum, once (transient local: late subscribers get them), from the world model (the rendered scene's
        camera, else ``world.default_camera``); the CameraInfo publisher of the full frames."""
        from .world import default_camera

        cam = self.camera_model = self.scene.camera if self.scene is not None else default_camera()
        stamp = self.clock.now_ns()
        tf = spatial.camera_transform(stamp, cam.position_enu_m, cam.rotation_cam_from_enu)
        self.pub_static = {t.name: self.create_publisher(t.msg_class, t.name, t.qos.to_rclpy())
                           for t in (topics.TF_CAMERA, topics.CAMERA_FRUSTUM)}
        self.pub_static[topics.TF_CAMERA.name].publish(tf)
        self.pub_static[topics.CAMERA_FRUSTUM.name].publish(
            spatial.frustum_markers(stamp, cam.width_px, cam.height_px, cam.intrinsics))
        tf_class = spatial.tf_message_class()
        if tf_class is not None:  # /tf_static for rviz and tf2 (where tf2_msgs is installed)
            self.pub_static[topics.TF_STATIC.name] = self.create_publisher(
                tf_class, topics.TF_STATIC.name, topics.TF_STATIC.qos.to_rclpy())
            self.pub_static[topics.TF_STATIC.name].publish(tf_class(transforms=[tf]))
        self.pub_info, self.pub_box = (None, None) if self.pub_img is None else (
            self.create_publisher(t.msg_class, t.name, t.qos.to_rclpy()) for t in (topics.CAMERA_INFO,
                                                                                    topics.DETECTION_BOX))

    def _image_failed(self, exc: Exception) -> None:
        self.diag.count("image_errors")
        self.rlog.warn("image", f"full frame: not published: {exc}")

    def _image_msg(self, stamp_ns: int, rgb, jpeg=None):
        if self.publish_image == "raw":
            return convert.rgb_to_image_msg(stamp_ns, rgb)
        data = jpeg.tobytes() if jpeg is not None else fp.encode_jpeg(rgb, self.jpeg_quality)
        msg = topics.IMAGE_COMPRESSED.msg_class(format="jpeg", data=data)
        msg.header.stamp = convert.stamp_to_msg(stamp_ns)
        msg.header.frame_id = "camera_optical"
        return msg

    def destroy_node(self):
        if self._images is not None:
            self._images.close()
        self.detector.close()  # the background full detection's worker
        self.pipeline.close()  # the worker that prepares the next flight
        if not self.rendered:
            self.player.close()
        return super().destroy_node()


#: The node class, for running several nodes in one process (ccisac-launch --single-process).
NODE_CLASS = CameraNode


def main(argv: list[str] | None = None) -> int:
    return node_main(CameraNode, "camera_node", "Task A camera: renders each truth instant, detects the UAV, "
                     "publishes box, crop and frames.", argv)


if __name__ == "__main__":
    raise SystemExit(main())
