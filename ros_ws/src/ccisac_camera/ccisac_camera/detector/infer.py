"""Run the shipped UAV detector on a frame: eq. (9) box + score (or the explicit "no detection") and the
eq. (10) crop.

:class:`Detector` is what ``camera_node`` wraps: ``detect(rgb, stamp_ns) -> (Detection, Crop | None)``.
Weights: ``share/ccisac_camera/weights/detector.pt`` of the installed package, else ``weights/`` of the
source tree, else a path given explicitly.
"""

from __future__ import annotations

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
    (:data:`~.model.RECENTRED_FLIPS`; False only for the ablation, ``ccisac-eval-detector --no-flips``)."""

    def __init__(self, weights: str | Path | None = None, score_threshold: float = DEFAULT_SCORE_THRESHOLD,
                 top_k: int = TOP_K, num_threads: int | None = None, flips: bool = RECENTRED_FLIPS):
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
    * when the tracked score falls below the threshold (a fallback in the same frame, so a lost track
      costs one full detection and no missed frame),
    * and every ``full_every``-th frame regardless, so that a track held on a distractor, or a second
      object that looks more like a UAV, is replaced within ``full_every`` frames.

    ``full_every = 1`` is a full detection on every frame: the protocol of ``ccisac-eval-detector`` and of
    the offline tools. Counts: ``tracked`` (frames answered by the track), ``full`` (full detections),
    ``fallbacks`` (tracked frames that fell back).
    """

    def __init__(self, detector: Detector, full_every: int = 10, passes: int = 1, max_gap_s: float = 0.2):
        if full_every < 1:
            raise ValueError(f"full_every: expected >= 1 frames, got {full_every}")
        if passes < 1:
            raise ValueError(f"passes: expected >= 1, got {passes}")
        if not max_gap_s > 0:
            raise ValueError(f"max_gap_s: expected > 0 s, got {max_gap_s}")
        self.detector = detector
        self.full_every = int(full_every)
        self.passes = int(passes)
        self.max_gap_ns = int(max_gap_s * 1e9)
        self.counts = {"tracked": 0, "full": 0, "fallbacks": 0}
        #: (score, box, mode) of the last :meth:`detect`, before thresholding (for the evaluation).
        self.last_raw: tuple | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the track (a new flight, a camera restart)."""
        self._last: tuple[int, float, float] | None = None  # (stamp_ns, cx, cy) of the last detection
        self._prev: tuple[int, float, float] | None = None
        self._since_full = 0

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

    def detect_raw(self, rgb: np.ndarray, stamp_ns: int):
        """(score, box [px] or None, mode) with mode ``"tracked"`` or ``"full"``, before thresholding."""
        img = as_frame(rgb)
        prior = self.predicted_centre(stamp_ns) if self._since_full + 1 < self.full_every else None
        if prior is not None:
            score, box = self.detector.model.detect_at(img, *prior, refine_passes=self.passes,
                                                         flips=self.detector.flips)
            if score >= self.detector.score_threshold:
                self.counts["tracked"] += 1
                self._since_full += 1
                return score, box, "tracked"
            self.counts["fallbacks"] += 1
        score, box = self.detector.detect_raw(img)
        self.counts["full"] += 1
        self._since_full = 0
        return score, box, "full"

    def detect(self, rgb: np.ndarray, stamp_ns: int = 0) -> tuple[Detection, Crop | None]:
        """Like :meth:`Detector.detect`, on the next frame of the sequence; updates the track."""
        score, box, mode = self.detect_raw(rgb, stamp_ns)
        self.last_raw = (score, box, mode)
        det, crop = self.detector.to_detection(score, box, rgb, stamp_ns)
        if det.detected:
            h, w = rgb.shape[:2]
            self._prev, self._last = self._last, (int(stamp_ns), det.x_c * w, det.y_c * h)
        else:
            self._last = self._prev = None
        return det, crop
