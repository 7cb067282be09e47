"""Run the shipped UAV detector on a frame: eq. (9) box + score (or the explicit "no detection") and the
eq. (10) crop.

:class:`Detector` is what ``camera_node`` wraps: ``detect(rgb, stamp_ns) -> (Detection, Crop | None)``.
Weights: ``share/ccisac_camera/weights/detector.pt`` of the installed package, else ``weights/`` of the
source tree, else a path given explicitly.
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import ThreadPoolExecutor, wait
from pathlib import Path

import numpy as np
import torch

from ccisac_msgs_py.types import ContractError, Crop, Detection

from ..crops import make_crop
from .model import RECENTRED_FLIPS, TOP_K, TwoStageDetector

#: File name of the shipped weights.
WEIGHTS_NAME = "detector.pt"
#: Default score threshold (``camera_node.yaml: score_threshold``; tests/contract/test_config_defaults.py pins
#: it and the other detector arguments to that file).
DEFAULT_SCORE_THRESHOLD = 0.5
#: A background full detection whose box overlaps the track's box of its frame by at least this IoU found
#: the object the track holds (the true-positive IoU of the evaluation, ``evaluate.IOU_TP``).
SAME_OBJECT_IOU = 0.5


def as_frame(rgb) -> np.ndarray:
    """The frame as a uint8 (H, W, 3) array, or a ContractError naming what it got."""
    img = np.asarray(rgb)
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise ContractError(f"rgb: expected a uint8 (H, W, 3) frame, got {img.dtype} {img.shape}")
    return img


def default_weights_path() -> Path:
    """The shipped weights: installed share dir first, then the source tree (``ccisac_msgs_py.paths.share_file``)."""
    from ccisac_msgs_py.paths import share_file

    try:
        return share_file("ccisac_camera", "weights", WEIGHTS_NAME)
    except FileNotFoundError as exc:
        raise FileNotFoundError(
            f"no detector weights ({exc}); train them with ccisac-train-detector --out <file>"
        ) from None


class Detector:
    """The trained two-stage detector (torch, CPU). ``flips``: the flip-averaged re-centred pass
    (:data:`~.model.RECENTRED_FLIPS`; False only for the ablation, ``ccisac-eval-detector --no-flips``).
    ``fold_tracked``: the tracked pass (:meth:`TwoStageDetector.detect_at`) on a copy of stage 2 with batch norm
    folded into its convolutions (:meth:`TwoStageDetector.fold_tracked_pass`): faster, equal to float rounding
    only, so off by default (the offline figures keep the unfolded pass bit for bit). ``runtime``: the networks in
    torch (default) or, exported to ONNX, in onnxruntime, the tracked pass and the full detection
    (:meth:`TwoStageDetector.compile_runtime`; implies the folded copy; equal to float rounding only)."""

    def __init__(self, weights: str | Path | None = None, score_threshold: float = DEFAULT_SCORE_THRESHOLD,
                 top_k: int = TOP_K, num_threads: int | None = None, flips: bool = RECENTRED_FLIPS,
                 fold_tracked: bool = False, runtime: str = "torch"):
        if not 0.0 <= score_threshold <= 1.0:
            raise ValueError(f"score_threshold: expected a value in [0, 1], got {score_threshold}")
        if top_k < 1:
            raise ValueError(f"top_k: expected >= 1, got {top_k}")
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        path = Path(weights) if weights else default_weights_path()
        self.model = TwoStageDetector()
        try:
            self.model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True))
        except FileNotFoundError:
            raise
        except Exception as exc:  # noqa: BLE001 - torch raises pickle, zip and key errors for foreign files
            raise ValueError(f"{path}: not detector weights of this model ({exc})") from None
        self.model.eval()
        if runtime != "torch":
            self.model.compile_runtime(runtime)  # stage 1 and the folded stage 2 exported, run in that runtime
        elif fold_tracked:
            self.model.fold_tracked_pass()  # the tracked pass with batch norm folded (TwoStageDetector.detect_at)
        self.weights_path = path
        self.score_threshold = float(score_threshold)
        self.top_k = int(top_k)
        self.flips = bool(flips)

    def detect_raw(self, rgb: np.ndarray):
        """(score, box (x0, y0, x1, y1) [px] or None) of the best candidate, before thresholding."""
        img = as_frame(rgb)
        return self.model.detect_boxes(img, top_k=self.top_k, flips=self.flips)

    def detect(self, rgb: np.ndarray, stamp_ns: int = 0) -> tuple[Detection, Crop | None]:
        """Eq. (9) detection (normalised, clamped to the image) and the eq. (10) 64x64 crop."""
        score, box = self.detect_raw(rgb)
        return self.to_detection(score, box, rgb, stamp_ns)

    def to_detection(self, score, box, rgb, stamp_ns: int) -> tuple[Detection, Crop | None]:
        return box_to_detection(score, box, rgb, stamp_ns, self.score_threshold)


def box_to_detection(score: float, box, rgb: np.ndarray, stamp_ns: int,
                     score_threshold: float) -> tuple[Detection, Crop | None]:
    """A best box (x0, y0, x1, y1) [px] or None and its score -> the eq. (9) detection (normalised, clamped to
    the image; "no detection" below ``score_threshold`` or when less than a pixel is left) and the eq. (10)
    crop. Every backend ends here."""
    h, w = rgb.shape[:2]
    if box is None or score < score_threshold:
        return Detection.none(stamp_ns), None
    x0, y0 = max(0.0, box[0]), max(0.0, box[1])
    x1, y1 = min(float(w), box[2]), min(float(h), box[3])
    if x1 - x0 < 1.0 or y1 - y0 < 1.0:
        return Detection.none(stamp_ns), None
    det = Detection(stamp_ns=stamp_ns, detected=True, x_c=(x0 + x1) / 2 / w, y_c=(y0 + y1) / 2 / h,
                    w=(x1 - x0) / w, h=(y1 - y0) / h, score=min(1.0, max(0.0, score)))
    return det, make_crop(rgb, det)


class TrackedDetector:
    """Detect-then-track on a frame sequence: stage 2 alone at the predicted centre while the UAV is held.

    The full two-stage detection (:meth:`Detector.detect`) searches the whole frame; it is ~70 % of the
    camera's time per frame (docs/perf.md). Once the UAV is found, its next centre is predicted at constant
    pixel velocity from the last two detections, ``c_t = c_last + (c_last - c_prev) (t - t_last) /
    (t_last - t_prev)`` [px], and only stage 2 runs there (:meth:`TwoStageDetector.detect_at`: one patch,
    no stage 1: ``detect_tracked`` vs ``detect`` in bench/results.json, docs/perf.md section 5). The full
    detection runs instead

    * when no UAV is held (the last frame had none, or the last detection is older than ``max_gap_s``),
      at most every ``search_every``-th frame while none is held (the frames between get "no detection"),
    * when the tracked score falls below the threshold (a fallback in the same frame, so a lost track
      costs one full detection and no missed frame),
    * and every ``full_every``-th frame regardless, so that a track held on a distractor, or a second
      object that looks more like a UAV, is replaced within ``full_every`` frames.

    ``background = True`` (camera_node; docs/camera.md, "The full detection off the critical path") runs
    every full detection on a worker thread of its own instead, one at a time, so that no frame waits for
    one: the frame that submits it is answered by the tracked pass (or, with no track held or a weak one, by
    "no detection"), and its result is merged at the start of the ``merge_after``-th frame after it, waiting
    for it there if it has not landed (counted ``full_waits``). The merge point is a frame count, never a
    time, so the sequence of answers is the same however long the pass takes (a lockstep run stays
    reproducible). The merge (:meth:`_merge`): "no detection" drops the track, as a full detection of the
    submitting frame would have; a box on the object the track held there leaves the track as it is;
    another box starts the track anew from it, caught up through the frames since (``catch_up``). A reset
    (a new flight) waits for a pass in flight and drops it.

    ``full_every = 1`` (and ``background = False``, ``search_every = 1``) is a full detection on every
    frame: the protocol of ``ccisac-eval-detector`` and of the offline tools. Counts: ``tracked`` (frames
    answered by the track), ``full`` (full detections), ``fallbacks`` (tracked frames whose score fell below
    the threshold); with ``background`` also ``full_waits`` (merges that waited for the worker) and
    ``catch_up`` (tracked passes of a merge on the frames since its submission).
    """

    def __init__(self, detector: Detector, full_every: int = 10, passes: int = 1, max_gap_s: float = 0.2,
                 search_every: int = 1, background: bool = False, merge_after: int = 2):
        if full_every < 1:
            raise ValueError(f"full_every: expected >= 1 frames, got {full_every}")
        if passes < 1:
            raise ValueError(f"passes: expected >= 1, got {passes}")
        if not max_gap_s > 0:
            raise ValueError(f"max_gap_s: expected > 0 s, got {max_gap_s}")
        if search_every < 1:
            raise ValueError(f"search_every: expected >= 1 frames, got {search_every}")
        if merge_after < 1:
            raise ValueError(f"merge_after: expected >= 1 frames, got {merge_after}")
        self.detector = detector
        self.full_every = int(full_every)
        self.passes = int(passes)
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.search_every = int(search_every)
        self.background = bool(background)
        self.merge_after = int(merge_after)
        self._frame = 0  # frames seen (background)
        self._history: deque = deque(maxlen=self.merge_after + 1)  # (stamp_ns, box [px]) of the track's frames
        self.counts = {"tracked": 0, "full": 0, "fallbacks": 0}
        self._pool = None
        self._pending: tuple | None = None  # (frame number, stamp_ns, frame shape, Future) of a full detection
        if self.background:
            self.counts["full_waits"] = self.counts["catch_up"] = 0
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="full_detection")
        #: (score, box, mode) of the last :meth:`detect`, before thresholding (for the evaluation).
        self.last_raw: tuple | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the track (a new flight, a camera restart); a full detection in flight is waited for and
        dropped."""
        self._drop_pending()
        self._last: tuple[int, float, float] | None = None  # (stamp_ns, cx, cy) of the last detection
        self._prev: tuple[int, float, float] | None = None
        self._since_full = 0
        self._search_wait = 0  # frames to skip before the next full detection while no track is held
        self._history.clear()
        self._after_submit: list[tuple[int, np.ndarray]] = []  # (stamp_ns, frame) since the pending submission

    def close(self) -> None:
        """Wait for a full detection in flight and stop the worker thread (``background``)."""
        self._drop_pending()
        if self._pool is not None:
            self._pool.shutdown(wait=True)

    def _drop_pending(self) -> None:
        pending, self._pending = getattr(self, "_pending", None), None
        if pending is not None:
            wait([pending[3]])

    def predicted_centre(self, stamp_ns: int) -> tuple[float, float] | None:
        """Constant-velocity prediction of the UAV centre [px] at ``stamp_ns``, or None (no track held)."""
        if self._last is None or not 0 <= stamp_ns - self._last[0] <= self.max_gap_ns:
            return None
        t1, x1, y1 = self._last
        if self._prev is None or t1 <= self._prev[0]:
            return x1, y1
        t0, x0, y0 = self._prev
        k = (stamp_ns - t1) / (t1 - t0)
        return x1 + k * (x1 - x0), y1 + k * (y1 - y0)

    def _search_due(self) -> bool:
        """No track held: is this frame's full detection due (at most every ``search_every``-th frame)?"""
        if self._search_wait > 0:
            self._search_wait -= 1
            return False
        self._search_wait = self.search_every - 1
        return True

    def detect_raw(self, rgb: np.ndarray, stamp_ns: int):
        """(score, box [px] or None, mode) with mode ``"tracked"``, ``"full"`` or ``"searching"`` (no full
        detection answered this frame: none due while searching, or it runs in the background), before
        thresholding."""
        img = as_frame(rgb)
        if self.background:
            return self._detect_background(img, stamp_ns)
        prior = self.predicted_centre(stamp_ns) if self._since_full + 1 < self.full_every else None
        if prior is not None:
            score, box = self._tracked(img, prior)
            if score >= self.detector.score_threshold:
                return score, box, "tracked"
            self.counts["fallbacks"] += 1
        elif self.predicted_centre(stamp_ns) is None and not self._search_due():
            return 0.0, None, "searching"
        score, box = self.detector.detect_raw(img)
        self.counts["full"] += 1
        self._since_full = 0
        self._search_wait = self.search_every - 1  # a full detection is the search of its frame
        return score, box, "full"

    def _tracked(self, img: np.ndarray, prior: tuple[float, float]):
        score, box = self.detector.model.detect_at(img, *prior, refine_passes=self.passes, flips=self.detector.flips)
        if score >= self.detector.score_threshold:
            self.counts["tracked"] += 1
            self._since_full += 1
        return score, box

    def _detect_background(self, img: np.ndarray, stamp_ns: int):
        self._frame += 1
        if self._pending is not None and self._frame - self._pending[0] >= self.merge_after:
            self._merge()
        elif self._pending is not None:
            self._after_submit.append((int(stamp_ns), img))  # for the catch-up of a merge that starts a track
        prior = self.predicted_centre(stamp_ns)
        if prior is not None:
            score, box = self._tracked(img, prior)
            if score >= self.detector.score_threshold:
                if self._since_full >= self.full_every and self._pending is None:  # the periodic full detection
                    self._submit(img, stamp_ns)
                return score, box, "tracked"
            self.counts["fallbacks"] += 1  # a weak track: searched for at once, this frame has none
            if self._pending is None:
                self._submit(img, stamp_ns)
            return score, box, "searching"
        if self._search_wait > 0:  # no track held: a full detection at most every search_every-th frame
            self._search_wait -= 1
        elif self._pending is None:
            self._submit(img, stamp_ns)
        return 0.0, None, "searching"

    def _submit(self, img: np.ndarray, stamp_ns: int) -> None:
        """Start the full detection of this frame on the worker (``img`` must not change until it lands)."""
        self.counts["full"] += 1
        self._since_full = 0
        self._search_wait = self.search_every - 1  # a full detection is the search of its frame
        self._pending = (self._frame, int(stamp_ns), img.shape, self._pool.submit(self.detector.detect_raw, img))

    def _merge(self) -> None:
        """Apply the full detection submitted ``merge_after`` frames ago (waiting for it if it has not landed).
        Its error is raised here. "No detection" drops the track; a box on the object the track held in the
        submitting frame (IoU >= :data:`SAME_OBJECT_IOU` with the track's box there) leaves the track as it is;
        any other box starts the track anew from it and catches up: the tracked pass on each frame since the
        submitting one (``catch_up``, stopped at the first weak one), so that the track reaches this frame with
        a velocity (a UAV moving ~20 px per frame is lost from a position ``merge_after`` frames old)."""
        _frame, stamp, shape, future = self._pending
        self._pending = None
        after, self._after_submit = self._after_submit, []
        if not future.done():
            self.counts["full_waits"] += 1
        score, box = future.result()
        h, w = shape[:2]
        if box is not None:  # clamped to the frame as Detection is (box_to_detection)
            box = (max(0.0, box[0]), max(0.0, box[1]), min(float(w), box[2]), min(float(h), box[3]))
        if box is None or score < self.detector.score_threshold or box[2] - box[0] < 1.0 or box[3] - box[1] < 1.0:
            self._last = self._prev = None
            self._history.clear()
            return
        held = next((b for t, b in self._history if t == stamp), None)
        if held is not None and iou(held, box) >= SAME_OBJECT_IOU:
            return
        self._prev, self._last = None, (stamp, (box[0] + box[2]) / 2, (box[1] + box[3]) / 2)
        self._history.clear()
        self._history.append((stamp, box))
        for stamp_j, img_j in after:  # catch-up: the track through the frames since, for its velocity
            prior = self.predicted_centre(stamp_j)
            if prior is None:
                break
            score, box = self.detector.model.detect_at(img_j, *prior, refine_passes=self.passes,
                                                       flips=self.detector.flips)
            self.counts["catch_up"] += 1
            box = (max(0.0, box[0]), max(0.0, box[1]), min(float(w), box[2]), min(float(h), box[3]))
            if score < self.detector.score_threshold or box[2] - box[0] < 1.0 or box[3] - box[1] < 1.0:
                break
            self._prev, self._last = self._last, (stamp_j, (box[0] + box[2]) / 2, (box[1] + box[3]) / 2)
            self._history.append((stamp_j, box))

    def detect(self, rgb: np.ndarray, stamp_ns: int = 0) -> tuple[Detection, Crop | None]:
        """Like :meth:`Detector.detect`, on the next frame of the sequence; updates the track."""
        score, box, mode = self.detect_raw(rgb, stamp_ns)
        self.last_raw = (score, box, mode)
        det, crop = self.detector.to_detection(score, box, rgb, stamp_ns)
        if det.detected:
            h, w = rgb.shape[:2]
            self._prev, self._last = self._last, (int(stamp_ns), det.x_c * w, det.y_c * h)
            self._history.append((int(stamp_ns), ((det.x_c - det.w / 2) * w, (det.y_c - det.h / 2) * h,
                                                  (det.x_c + det.w / 2) * w, (det.y_c + det.h / 2) * h)))
        else:
            self._last = self._prev = None
            self._history.clear()
        return det, crop


def iou(a, b) -> float:
    """IoU of two boxes (x0, y0, x1, y1) [px] (the track's same-object test and the evaluation's match)."""
    ix = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    iy = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = ix * iy
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0
