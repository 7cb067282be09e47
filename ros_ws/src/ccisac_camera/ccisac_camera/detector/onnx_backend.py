"""The optional second detector backend: any single-class YOLO-format ONNX detector through OpenCV DNN.

Two halves:

:class:`OnnxDetector` (run time: the network runs in OpenCV DNN)
    Reads an ONNX file with ``cv2.dnn.readNetFromONNX`` and runs it on a frame. The model contract is the
    common YOLO one: input ``(1, 3, H, W)`` RGB in [0, 1] (the frame letterboxed to ``input_hw``, grey 114
    padding, as YOLOv5/v8 train), output boxes ``(cx, cy, w, h)`` [input px] with scores, in either layout

    * ``yolov5``: ``(1, N, 5 + C)`` = box, objectness, C class scores; score = objectness * class score;
    * ``yolov8``: ``(1, 4 + C, N)`` = box, C class scores (no objectness); score = class score.

    The UAV class is ``class_index``; the frame's detection (eq. (9): one target) is the best-scoring row,
    mapped back through the letterbox, then thresholded and cropped as the torch :class:`~.infer.Detector`
    does (:func:`~.infer.box_to_detection`).

:func:`export_onnx` / :class:`ExportGraph` (export time: torch + the ``onnx`` package)
    Our own two-stage detector as one ONNX graph in the ``yolov5`` layout, ``(1, 1, 6)``: the winner's box,
    its score as objectness, class score 1. The graph is :meth:`~.model.TwoStageDetector.detect_boxes` in
    tensor operations: stage 1 on the 2x-downscaled frame, 3x3 peak suppression, the :data:`~.model.TOP_K`
    best peaks, their patches gathered from the replicate-padded frame, stage 2, the winner re-centred and
    regressed again on the patch and its three flips (:data:`~.model.RECENTRED_FLIPS`). The one difference
    is stage 1's input: the 2x2 mean is taken of the [0, 1] frame, where cv2's ``INTER_AREA`` rounds it to
    uint8 first (< 0.5 grey level); the tests bound what that moves.

Written by hand because no library maps our detector's patch gather to ONNX; the ONNX operators it needs
(TopK, Gather, replicate Pad) are all in OpenCV 5's importer.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from torch import nn

from ccisac_msgs_py.types import ContractError, Crop, Detection

from . import model as m
from .infer import DEFAULT_SCORE_THRESHOLD, Detector, as_frame, box_to_detection

#: Output layouts understood by :class:`OnnxDetector` (module docstring).
LAYOUTS = ("yolov5", "yolov8")
#: Letterbox padding grey level (the YOLOv5/v8 convention).
LETTERBOX_GREY = 114
#: Frame size (H, W) the exported graph takes: the camera's 960x540 (camera_node.yaml, world.py).
EXPORT_INPUT_HW = (540, 960)
#: ONNX opset of the export (TopK with dynamic k, Gather, Pad 'edge' mode).
EXPORT_OPSET = 17


class OnnxDetector:
    """A YOLO-format ONNX detector run by OpenCV DNN: ``detect(rgb, stamp_ns) -> (Detection, Crop | None)``.

    ``input_hw``: the model's input size (H, W) [px]; ``layout``: one of :data:`LAYOUTS`; ``class_index``:
    the UAV's class. The frame is letterboxed to ``input_hw`` (no resize when it already has that size).
    """

    def __init__(self, path: str | Path, input_hw: tuple[int, int] = EXPORT_INPUT_HW, layout: str = "yolov5",
                 class_index: int = 0, score_threshold: float = DEFAULT_SCORE_THRESHOLD):
        import cv2

        if layout not in LAYOUTS:
            raise ValueError(f"layout: expected one of {LAYOUTS}, got {layout!r}")
        if len(input_hw) != 2 or min(input_hw) < 1:
            raise ValueError(f"input_hw: expected (H, W) > 0 px, got {input_hw}")
        if class_index < 0:
            raise ValueError(f"class_index: expected >= 0, got {class_index}")
        if not 0.0 <= score_threshold <= 1.0:
            raise ValueError(f"score_threshold: expected a value in [0, 1], got {score_threshold}")
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such ONNX file (export ours: ccisac-train-detector export-onnx)")
        try:
            self.net = cv2.dnn.readNetFromONNX(str(path))
        except cv2.error as exc:
            raise ValueError(f"{path}: OpenCV DNN cannot read it as an ONNX model ({exc})") from None
        self.path = path
        self.input_hw = (int(input_hw[0]), int(input_hw[1]))
        self.layout = layout
        self.class_index = int(class_index)
        self.score_threshold = float(score_threshold)

    @classmethod
    def from_params(cls, p: dict, score_threshold: float) -> OnnxDetector:
        """The detector of camera_node's ``onnx.*`` parameters (camera_node and ``ccisac-eval-detector --onnx``)."""
        if not p.get("onnx.model"):
            raise ValueError("parameter 'onnx.model': backend 'onnx' needs an ONNX file")
        return cls(p["onnx.model"], (int(p["onnx.input_h"]), int(p["onnx.input_w"])), p["onnx.layout"],
                   int(p["onnx.class_index"]), score_threshold)

    def letterbox(self, rgb: np.ndarray) -> tuple[np.ndarray, float, tuple[float, float]]:
        """Frame (h, w, 3) -> input blob (1, 3, H, W) in [0, 1], its scale and (x, y) padding [input px]."""
        import cv2

        h, w = rgb.shape[:2]
        ih, iw = self.input_hw
        if (h, w) == (ih, iw):
            img, scale, pad = rgb, 1.0, (0.0, 0.0)
        else:
            scale = min(ih / h, iw / w)
            nh, nw = round(h * scale), round(w * scale)
            px, py = (iw - nw) / 2, (ih - nh) / 2
            img = cv2.copyMakeBorder(
                cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR),
                int(np.floor(py)), int(np.ceil(py)), int(np.floor(px)), int(np.ceil(px)),
                cv2.BORDER_CONSTANT, value=(LETTERBOX_GREY,) * 3,
            )
            pad = (float(np.floor(px)), float(np.floor(py)))
        blob = cv2.dnn.blobFromImage(img, scalefactor=1.0 / 255.0, swapRB=False)  # RGB frames stay RGB
        return blob, scale, pad

    def decode(self, out: np.ndarray) -> tuple[float, np.ndarray | None]:
        """The best row of a raw output: (score, box (cx, cy, w, h) [input px]) or (0.0, None) if none."""
        out = np.asarray(out, dtype=np.float32)
        if out.ndim == 3 and out.shape[0] == 1:
            out = out[0]
        if out.ndim != 2:
            raise ContractError(f"ONNX output: expected (1, N, 5 + C) or (1, 4 + C, N), got {out.shape}")
        rows = out if self.layout == "yolov5" else out.T
        first_class = 5 if self.layout == "yolov5" else 4
        if rows.shape[1] <= first_class + self.class_index:
            raise ContractError(f"ONNX output {out.shape} ({self.layout}): no column for class {self.class_index}")
        if len(rows) == 0:
            return 0.0, None
        scores = rows[:, first_class + self.class_index]
        if self.layout == "yolov5":
            scores = scores * rows[:, 4]
        i = int(np.argmax(scores))
        return float(scores[i]), rows[i, :4].astype(np.float64)

    def detect_raw(self, rgb: np.ndarray):
        """(score, box (x0, y0, x1, y1) [frame px] or None) of the best row, before thresholding."""
        img = as_frame(rgb)
        blob, scale, (px, py) = self.letterbox(img)
        self.net.setInput(blob)
        score, box = self.decode(self.net.forward())
        if box is None:
            return 0.0, None
        cx, cy, bw, bh = box
        cx, cy, bw, bh = (cx - px) / scale, (cy - py) / scale, bw / scale, bh / scale
        return score, (cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2)

    def detect(self, rgb: np.ndarray, stamp_ns: int = 0) -> tuple[Detection, Crop | None]:
        """Eq. (9) detection (normalised, clamped to the image) and the eq. (10) 64x64 crop."""
        score, box = self.detect_raw(rgb)
        return self.to_detection(score, box, rgb, stamp_ns)

    def to_detection(self, score, box, rgb, stamp_ns: int) -> tuple[Detection, Crop | None]:
        return box_to_detection(score, box, rgb, stamp_ns, self.score_threshold)


class ExportGraph(nn.Module):
    """:meth:`~.model.TwoStageDetector.detect_boxes` as tensor operations: frame (1, 3, 540, 960) in [0, 1]
    -> (1, 1, 6) = (cx, cy, w, h) [px], score, 1 (the ``yolov5`` layout of :class:`OnnxDetector`)."""

    #: Replicate padding of the frame [px] for the patch gathers: a re-centred patch may start up to
    #: PATCH_PX - 1 px outside the frame (``TwoStageDetector.patch_at`` clamps it there).
    PAD = m.PATCH_PX

    def __init__(self, det: m.TwoStageDetector, top_k: int = m.TOP_K, flips: bool = m.RECENTRED_FLIPS):
        super().__init__()
        self.det, self.top_k, self.flips = det.eval(), int(top_k), bool(flips)

    def _patches(self, frame_p: torch.Tensor, x0: torch.Tensor, y0: torch.Tensor) -> torch.Tensor:
        """Patches (K, 3, P, P) of the padded frame whose top-left corners are (x0, y0) [frame px], (K,)."""
        ar = torch.arange(m.PATCH_PX)
        rows = y0[:, None] + self.PAD + ar[None]  # (K, P)
        cols = x0[:, None] + self.PAD + ar[None]
        k, width = rows.shape[0], frame_p.shape[3]
        p = frame_p[0][:, rows.reshape(-1)].reshape(3, k, m.PATCH_PX, width).permute(1, 0, 2, 3)
        return torch.gather(p, 3, cols[:, None, None, :].expand(k, 3, m.PATCH_PX, m.PATCH_PX))

    def _corner(self, c: torch.Tensor, size: int) -> torch.Tensor:
        """``patch_at``'s top-left corner for centres ``c`` [px] on an axis of ``size`` px."""
        return torch.clamp(torch.round(c).long() - m.PATCH_PX // 2, 1 - m.PATCH_PX, size - 1)

    def forward(self, frame: torch.Tensor) -> torch.Tensor:
        h, w = frame.shape[2], frame.shape[3]
        small = nn.functional.avg_pool2d(frame, m.COARSE_DOWNSCALE)
        ph, pw = -small.shape[2] % m.COARSE_STRIDE, -small.shape[3] % m.COARSE_STRIDE
        small = nn.functional.pad(small, (0, pw, 0, ph), mode="replicate")
        logits = self.det.coarse(small)[0, 0]
        peak = logits == nn.functional.max_pool2d(logits[None, None], 3, 1, 1)[0, 0]
        vals, idx = torch.topk(torch.where(peak, logits, torch.full_like(logits, -1e9)).reshape(-1), self.top_k)
        gw = logits.shape[1]
        r = torch.div(idx, gw, rounding_mode="floor")
        cell = m.COARSE_DOWNSCALE * m.COARSE_STRIDE
        ccx, ccy = (idx - r * gw).float() * cell + cell / 2, r.float() * cell + cell / 2
        frame_p = nn.functional.pad(frame, (self.PAD,) * 4, mode="replicate")
        score_logit, box = self.det.refine(self._patches(frame_p, self._corner(ccx, w), self._corner(ccy, h)))
        score = torch.sigmoid(score_logit) * (vals > -1e8).float()  # fewer peaks than top_k: never a winner
        i = torch.argmax(score)
        cx, cy = torch.round(ccx[i] + box[i, 0] * m.BOX_UNIT_PX), torch.round(ccy[i] + box[i, 1] * m.BOX_UNIT_PX)
        x0, y0 = self._corner(cx[None], w), self._corner(cy[None], h)
        if self.flips:  # the patch and its x, y and double flips, as TwoStageDetector._recentred_pass
            final_score, b2 = self.det.refine.flip_averaged(self._patches(frame_p, x0, y0))
        else:
            b2 = self.det.refine(self._patches(frame_p, x0, y0))[1][0]
            final_score = score[i]
        b2 = b2 * m.BOX_UNIT_PX
        bw, bh = torch.clamp(b2[2], min=1.0), torch.clamp(b2[3], min=1.0)
        row = torch.stack([cx + b2[0], cy + b2[1], bw, bh, final_score, torch.ones_like(final_score)])
        return row[None, None]


def export_onnx(weights: str | Path | None, out: str | Path, flips: bool | None = None) -> Path:
    """Write our detector (the shipped weights, or ``weights``) as one ONNX graph (:class:`ExportGraph`)."""
    import warnings

    try:
        import onnx  # noqa: F401 - torch.onnx.export needs it
    except ImportError:
        raise RuntimeError("export-onnx needs the 'onnx' package (requirements.lock pins it)") from None
    det = Detector(weights)
    graph = ExportGraph(det.model, flips=m.RECENTRED_FLIPS if flips is None else flips).eval()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    x = torch.zeros(1, 3, *EXPORT_INPUT_HW)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the TorchScript-based exporter's deprecation and tracer notes
        torch.onnx.export(graph, (x,), str(out), dynamo=False, opset_version=EXPORT_OPSET,
                          input_names=["frame"], output_names=["rows"])
    return out
