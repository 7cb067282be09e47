"""camera_node's work on one truth instant, without rclpy: render, inject the camera faults, detect.

:class:`FramePipeline` turns a :class:`ccisac_msgs_py.types.UAVTruth` into the frame's detection, crop
and rendered image (:class:`FrameOutput`), or nothing (the frame is too old):

* a frame whose turn comes more than ``max_frame_age_s`` [s] after its capture (its stamp, on the clock of
  the stamps: camera_node's ROS clock, simulated time under ``use_sim_time``) is dropped
  (``dropped_frames``): a camera that falls behind drops frames rather than lag, and the BS runs that slot
  without VSI. Under the lockstep clock (docs/graph.md, "Clocks") the clock waits for the camera, the age is
  0 and no frame is dropped;
* camera faults (:class:`CameraFaults`, docs/reliability.md; all off by default): ``fault.camera_blackout``
  windows and ``fault.camera_blackout_period_s`` / ``_duration_s`` (the camera is blind: no render, the
  explicit "no detection", no frame), ``fault.occlusion`` windows (the UAV's box is painted over with the
  surrounding sky before detection, :func:`occlude`), ``fault.detector_miss_rate`` (a detection is dropped
  with this probability). Windows are in flight time since frame 0 (``fault.t0_ns``, 0 = the first truth
  seen); the configuration and the counts of affected frames go to the diagnostics (``fault.*`` keys);
* detection is detect-then-track (:class:`ccisac_camera.detector.infer.TrackedDetector`), reset at a new
  flight and after a detector failure (counted ``detect_errors``, the frame gets "no detection").

:meth:`FramePipeline.process_frame` does the same for a real frame without truth (``ccisac_camera.sources``:
no render, no occlusion fault); :meth:`FramePipeline.retune` applies camera_node's run-time parameter changes
(:data:`DYNAMIC_KEYS`) between two frames. :class:`InOrderWorker` runs the full frame's encode + publish off
the detection's critical path.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from ccisac_msgs_py import faults
from ccisac_msgs_py.timing import Clock, StampJoin, seconds_to_ns
from ccisac_msgs_py.types import Crop, Detection, UAVTruth

#: Occlusion fault: the painted patch is the UAV's box grown by this fraction of its size on
#: each side plus OCCLUSION_PAD_PX pixels (covers the anti-aliased edge and the shadow).
OCCLUSION_GROW = 0.5
OCCLUSION_PAD_PX = 2
#: Stream id of the fault-injection random generator (independent of the scenario's draws).
FAULT_RNG_STREAM = 9
#: Diagnostics key of the detector miss rate (recorded when > 0).
MISS_RATE_KEY = "fault.detector_miss_rate"
#: A half of a truth instant more than this older (by stamp) than the newest waiting half of its kind will
#: never pair: dropped (``unpaired``) [s].
UNPAIRED_HORIZON_S = 1.0
#: Halves of each kind kept waiting for the other (the oldest dropped first, ``unpaired``): 1 s of stamps
#: (UNPAIRED_HORIZON_S) at up to this many frames per second.
PAIR_CAPACITY = 1024
#: The halves of a truth instant: ``/ccisac/truth`` (odometry) and ``/ccisac/truth/camera``.
ODOM, CAM = "odom", "cam"
#: camera_node parameters :meth:`FramePipeline.retune` applies between two frames.
DYNAMIC_KEYS = frozenset({
    "score_threshold", "top_k", "max_frame_age_s", "fault.camera_blackout", "fault.camera_blackout_period_s",
    "fault.camera_blackout_duration_s", "fault.occlusion", "fault.detector_miss_rate",
})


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


class TruthPairing:
    """The two halves of each truth instant (:data:`ODOM`, :data:`CAM`) joined by stamp [ns]
    (:class:`ccisac_msgs_py.timing.StampJoin`); a half that will never pair (:data:`UNPAIRED_HORIZON_S`,
    :data:`PAIR_CAPACITY`) is dropped and reported to ``on_unpaired(n)``."""

    def __init__(self, clock: Clock, on_unpaired: Callable[[int], None]):
        self.join = StampJoin((ODOM, CAM), PAIR_CAPACITY, clock, on_overflow=lambda _part, _stamp: on_unpaired(1))
        self.on_unpaired = on_unpaired

    def add(self, part: str, stamp_ns: int, half) -> tuple | None:
        """Store one half; the (odometry, camera truth) pair when both of ``stamp_ns`` are here, else None."""
        pair = self.join.add(part, stamp_ns, half)
        dropped = self.join.prune(seconds_to_ns(UNPAIRED_HORIZON_S))
        if dropped:
            self.on_unpaired(dropped)
        return pair


def build_detector(params: dict):
    """camera_node's detector from its parameters (a bad one raises ``ValueError`` naming it): the shipped
    two-stage torch detector, detect-then-track, or the onnx backend (no stage 2 of its own to track with:
    a full detection on every frame)."""
    from .detector.infer import Detector, TrackedDetector

    for key in ("flips", "track.background", "track.fold_bn"):
        if not isinstance(params[key], bool):
            raise ValueError(f"parameter '{key}': expected true or false, got {params[key]!r}")
    threshold = float(params["score_threshold"])
    if params["backend"] == "onnx":
        from .detector.onnx_backend import OnnxDetector

        return TrackedDetector(OnnxDetector.from_params(params, threshold), full_every=1)
    return TrackedDetector(
        Detector(params["weights"] or None, threshold, int(params["top_k"]), num_threads=1, flips=params["flips"],
                 fold_tracked=params["track.fold_bn"], runtime=params["runtime"]),
        full_every=int(params["track.full_every"]), passes=int(params["track.passes"]),
        max_gap_s=float(params["track.max_gap_s"]), search_every=int(params["track.search_every"]),
        background=params["track.background"], merge_after=int(params["track.merge_after"]),
    )


class CameraFaults:
    """camera_node's fault plan from its ``fault.*`` parameters and ``seed`` (``ValueError`` naming a bad one)."""

    def __init__(self, params: dict):
        self.plan, self.miss_rate = self._plan(params)
        self.rng = np.random.default_rng([int(params["seed"]), FAULT_RNG_STREAM])

    @staticmethod
    def _plan(params: dict) -> tuple[faults.FaultPlan, float]:
        plan = faults.FaultPlan(int(params["fault.t0_ns"]))
        plan.add_windows(faults.CAMERA_BLACKOUT, "parameter 'fault.camera_blackout'", params["fault.camera_blackout"])
        plan.add_windows(faults.OCCLUSION, "parameter 'fault.occlusion'", params["fault.occlusion"])
        plan.add_periodic(faults.CAMERA_BLACKOUT_PERIODIC, params["fault.camera_blackout_period_s"],
                          params["fault.camera_blackout_duration_s"], "fault.camera_blackout_period_s",
                          "parameter 'fault.camera_blackout_duration_s'")
        return plan, plan.add_value(MISS_RATE_KEY, params["fault.detector_miss_rate"])

    @staticmethod
    def check(params: dict) -> None:
        """``ValueError`` naming the first bad ``fault.*`` value of ``params`` (nothing changes)."""
        CameraFaults._plan(params)

    def retune(self, params: dict, counters=None) -> None:
        """New windows and miss rate from ``params`` (camera_node's values), between two frames (run-time
        parameters): frame 0 stays the one already known, the generator goes on; the plan's record in
        ``counters`` is replaced if it was written. ``ValueError`` naming a bad value, nothing changed."""
        plan, miss_rate = self._plan(params)
        plan.clock = self.plan.clock
        if counters is not None and faults.T0_KEY in counters:
            for key in self.plan.config:
                counters.pop(key, None)
            counters.update(plan.config)
            if not plan.on:
                counters.pop(faults.T0_KEY, None)
        self.plan, self.miss_rate = plan, miss_rate

    def blackout(self, t_s: float) -> bool:
        """The camera is blind at flight time ``t_s`` [s] (a window or a periodic window)."""
        return self.plan.active(faults.CAMERA_BLACKOUT, t_s) or self.plan.active(faults.CAMERA_BLACKOUT_PERIODIC, t_s)

    def occluded(self, t_s: float) -> bool:
        return self.plan.active(faults.OCCLUSION, t_s)

    def miss(self) -> bool:
        """Drop this detection? (one draw from the fault generator, only with a miss rate > 0)."""
        return self.miss_rate > 0 and self.rng.random() < self.miss_rate


@dataclass(frozen=True)
class FrameOutput:
    """What a frame publishes: its detection, the crop (detected) and the rendered frame (None: blackout).
    ``jpeg``: the simulated camera's own JPEG file bytes (n,) uint8 whose decoding is ``rgb`` bit for bit
    (``Renderer.last_jpeg``: the flight's quality); None where there are none (quality 100, a recorded source)
    or a fault drew on the frame after them (occlusion)."""

    detection: Detection
    crop: Crop | None
    rgb: np.ndarray | None
    jpeg: np.ndarray | None = None


class FramePipeline:
    """Render, fault-inject and detect one truth instant (module docstring).

    ``diag``: the node's diagnostics (``count(name, n)``, ``latency(stage, s)``, ``counters``);
    ``warn(key, text)``: its rate-limited log; ``clock``: the clock of the stamps [ns].
    """

    def __init__(self, renderer, detector, camera_faults: CameraFaults, max_frame_age_s: float, clock: Clock,
                 diag, warn: Callable[[str, str], None]):
        self.renderer = renderer
        self.detector = detector
        self.faults = camera_faults
        self.max_age_ns = seconds_to_ns(max_frame_age_s)
        self.clock = clock
        self.diag = diag
        self.warn = warn
        self.flight_id = -1
        # the next flight's sky and setup (~100-200 ms once per flight) built on a worker thread while this flight
        # runs, so that its first frame does not stall the camera (and queue the frames behind it)
        self._ahead = InOrderWorker("camera_next_flight", self._ahead_failed) if hasattr(renderer, "prepare") else None
        self._ahead_of = -1

    def _ahead_failed(self, exc: Exception) -> None:
        self.diag.count("prepare_errors")
        self.warn("prepare", f"could not prepare the next flight ahead: {exc!r}; its first frame builds it")

    def _prepare_next(self, flight_id: int) -> None:
        if self._ahead is None or flight_id == self._ahead_of:
            return
        self._ahead_of = flight_id
        self._ahead.submit(lambda f=flight_id + 1: self.renderer.prepare(f))

    def close(self) -> None:
        """Stop the worker that prepares the next flight (waits for the one in flight)."""
        if self._ahead is not None:
            self._ahead.close()

    def retune(self, changes: dict, values: dict) -> None:
        """Apply run-time parameter changes (accepted and validated: ``ccisac_msgs_py.params``) between two
        frames; ``values``: camera_node's parameter values after them. :data:`DYNAMIC_KEYS` are the ones the
        pipeline applies (``score_threshold``, ``top_k``, ``max_frame_age_s``, the ``fault.*`` windows and
        rates); the others (``image_every_n``, ``jpeg_quality``) are the node's."""
        if "max_frame_age_s" in changes:
            self.max_age_ns = seconds_to_ns(float(values["max_frame_age_s"]))
        inner = getattr(self.detector, "detector", self.detector)  # TrackedDetector -> Detector / OnnxDetector
        if "score_threshold" in changes:
            inner.score_threshold = float(values["score_threshold"])
        if "top_k" in changes and hasattr(inner, "top_k"):
            inner.top_k = int(values["top_k"])
        if any(k.startswith("fault.") for k in changes):
            self.faults.retune(values, self.diag.counters)

    def _too_old(self, due_ns: int) -> bool:
        if self.max_age_ns and self.clock.now_ns() - due_ns > self.max_age_ns:
            self.diag.count("dropped_frames")
            return True
        return False

    def process(self, truth: UAVTruth) -> FrameOutput | None:
        """The frame of ``truth``; None when it is older than ``max_frame_age_s`` (dropped, counted)."""
        stamp = truth.stamp_ns
        t_s = self.faults.plan.flight_time_s(stamp, self.diag.counters)
        if self._too_old(stamp):
            return None
        if self.faults.blackout(t_s):
            self.diag.count("fault.camera_blackout_frames")
            return FrameOutput(Detection.none(stamp), None, None)
        t0 = time.perf_counter()
        rgb = self.renderer.render(truth)
        jpeg = getattr(self.renderer, "last_jpeg", None)
        self._prepare_next(truth.flight_id)
        if truth.in_view and self.faults.occluded(t_s):
            occlude(rgb, truth.box_xywh)
            jpeg = None  # the camera's bytes no longer decode to this frame
            self.diag.count("fault.occluded_frames")
        t1 = time.perf_counter()
        self.diag.latency("render", t1 - t0)
        return self._detect(rgb, stamp, truth.flight_id, jpeg)

    def process_frame(self, rgb: np.ndarray, stamp_ns: int, due_ns: int | None = None) -> FrameOutput | None:
        """A real frame (``ccisac_camera.sources``: (H, W, 3) uint8 RGB, captured at ``stamp_ns`` [ns]) without
        truth: the frame-age drop (counted from ``due_ns`` [ns], the instant it was due on the clock; default
        the stamp), the blackout windows and the miss rate apply; occlusion needs the truth's box: not here.
        One flight: the track is kept from frame to frame. None when dropped."""
        t_s = self.faults.plan.flight_time_s(stamp_ns, self.diag.counters)
        if self._too_old(stamp_ns if due_ns is None else due_ns):
            return None
        if self.faults.blackout(t_s):
            self.diag.count("fault.camera_blackout_frames")
            return FrameOutput(Detection.none(stamp_ns), None, None)
        return self._detect(rgb, stamp_ns, 0)

    def _detect(self, rgb: np.ndarray, stamp: int, flight_id: int, jpeg: np.ndarray | None = None) -> FrameOutput:
        t1 = time.perf_counter()
        if flight_id != self.flight_id:  # a new flight: the UAV is elsewhere
            self.detector.reset()
            self.flight_id = flight_id
        try:
            det, crop = self.detector.detect(rgb, stamp)
        except Exception as exc:  # noqa: BLE001 - one failed frame must not stop the camera
            self.detector.reset()
            det, crop = Detection.none(stamp), None
            self.diag.count("detect_errors")
            self.warn("detect", f"detector failed on frame {stamp}: {exc!r}; published 'no detection'")
        if det.detected and self.faults.miss():
            det, crop = Detection.none(stamp), None
            self.diag.count("fault.detector_misses")
        t2 = time.perf_counter()
        self.diag.count("detections", int(det.detected))
        self.diag.counters.update({f"detect_{k}": v for k, v in self.detector.counts.items()})
        self.diag.latency("detect", t2 - t1)
        return FrameOutput(det, crop, rgb, jpeg)


def encode_jpeg(rgb: np.ndarray, quality: int) -> bytes:
    """The (H, W, 3) RGB frame as JPEG bytes at ``quality`` (1..100); b"" if OpenCV cannot encode it."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    return buf.tobytes() if ok else b""


class InOrderWorker:
    """Runs jobs on one worker thread, one in flight at most (so they finish in the order submitted). A job
    that raises is reported to ``on_error(exc)`` when the next one is submitted or at :meth:`close`."""

    def __init__(self, name: str, on_error: Callable[[Exception], None]):
        self._pool = ThreadPoolExecutor(1, thread_name_prefix=name)
        self._future: Future | None = None
        self._on_error = on_error

    def submit(self, job: Callable[[], object]) -> None:
        """Wait for the job in flight, then start ``job``."""
        self.wait()
        self._future = self._pool.submit(job)

    def wait(self) -> None:
        if self._future is None:
            return
        try:
            self._future.result()
        except Exception as exc:  # noqa: BLE001 - a failed job is reported, never raised
            self._on_error(exc)
        self._future = None

    def close(self) -> None:
        """Wait for the job in flight and stop the thread."""
        self.wait()
        self._pool.shutdown(wait=True)
