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
from .model import TOP_K, TwoStageDetector

#: File name of the shipped weights.
WEIGHTS_NAME = "detector.pt"
#: Default score threshold (``camera_node.yaml: score_threshold``).
DEFAULT_SCORE_THRESHOLD = 0.5


def default_weights_path() -> Path:
    """The shipped weights: installed share dir first, then the source tree."""
    from ccisac_msgs_py.paths import share_dir

    try:
        p = share_dir("ccisac_camera") / "weights" / WEIGHTS_NAME
        if p.is_file():
            return p
    except FileNotFoundError:
        pass
    p = Path(__file__).resolve().parents[2] / "weights" / WEIGHTS_NAME
    if p.is_file():
        return p
    raise FileNotFoundError(
        f"no detector weights: neither share/ccisac_camera/weights/{WEIGHTS_NAME} nor {p} exists; "
        "train them with ccisac-train-detector --out <file>"
    )


class Detector:
    """The trained two-stage detector (torch, CPU)."""

    def __init__(self, weights: str | Path | None = None, score_threshold: float = DEFAULT_SCORE_THRESHOLD,
                 top_k: int = TOP_K, num_threads: int | None = None):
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

    def detect_raw(self, rgb: np.ndarray):
        """(score, box (x0, y0, x1, y1) [px] or None) of the best candidate, before thresholding."""
        img = np.asarray(rgb)
        if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
            raise ContractError(f"rgb: expected a uint8 (H, W, 3) frame, got {img.dtype} {img.shape}")
        return self.model.detect_boxes(img, top_k=self.top_k)

    def detect(self, rgb: np.ndarray, stamp_ns: int = 0) -> tuple[Detection, Crop | None]:
        """Eq. (9) detection (normalised, clamped to the image) and the eq. (10) 64x64 crop."""
        score, box = self.detect_raw(rgb)
        return self.to_detection(score, box, rgb, stamp_ns)

    def to_detection(self, score, box, rgb, stamp_ns: int) -> tuple[Detection, Crop | None]:
        h, w = rgb.shape[:2]
        if box is None or score < self.score_threshold:
            return Detection.none(stamp_ns), None
        x0, y0 = max(0.0, box[0]), max(0.0, box[1])
        x1, y1 = min(float(w), box[2]), min(float(h), box[3])
        if x1 - x0 < 1.0 or y1 - y0 < 1.0:
            return Detection.none(stamp_ns), None
        det = Detection(stamp_ns=stamp_ns, detected=True, x_c=(x0 + x1) / 2 / w, y_c=(y0 + y1) / 2 / h,
                        w=(x1 - x0) / w, h=(y1 - y0) / h, score=min(1.0, max(0.0, score)))
        return det, make_crop(rgb, det)
