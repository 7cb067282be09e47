"""A compact two-stage, single-class UAV detector (YOLO-style one-stage grid + a full-resolution refiner).

The paper uses YOLOv4 (eq. (9)); no pretrained weights can be downloaded here and the machine is a CPU,
so the detector is small and trained from scratch on rendered frames. A UAV is only ~6..70 px wide in a
960x540 frame, which a plain stride-32 YOLO grid on a downscaled frame would blur away; hence:

Stage 1, :class:`CoarseNet` (the one-stage YOLO part)
    Input: the frame downscaled 2x (480x272 after padding), RGB in [0, 1], shape (B, 3, 272, 480).
    Five 3x3 conv-BN-ReLU layers (strides 2, 2, 2, 1, 1 with dilation 2 in the last) give a stride-8
    grid (one cell = 16x16 full-resolution pixels, (B, 1, 34, 60)) of objectness logits: "the UAV's
    centre lies in this cell" (CenterNet-style Gaussian targets, focal loss).

Stage 2, :class:`RefineNet`
    Input: a :data:`PATCH_PX` square full-resolution patch centred on a stage-1 cell, (B, 3, 96, 96).
    Four stride-2 conv-BN-ReLU layers and an MLP give a score logit ("a UAV is at the patch centre") and
    the box ``(dx, dy, w, h)`` in units of :data:`BOX_UNIT_PX` relative to the patch centre.

:class:`TwoStageDetector` runs stage 1 on the whole frame, refines the :data:`TOP_K` best cells and keeps
the highest stage-2 score; the winner's patch is re-centred on its box and regressed once more
(:data:`REFINE_PASSES`, iterative refinement as in cascade detectors). Below the score threshold the frame
gets the explicit "no detection".
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

#: Downscale factor of the stage-1 input.
COARSE_DOWNSCALE = 2
#: Stride of the stage-1 grid in stage-1 input pixels (one cell = COARSE_DOWNSCALE * 8 frame pixels).
COARSE_STRIDE = 8
#: Stage-1 input size (H, W) for a 960x540 frame (540 / 2 = 270 padded to a multiple of 8).
COARSE_INPUT_HW = (272, 480)
#: Side of the stage-2 patch [full-resolution px] (holds the largest UAV of the default envelope).
PATCH_PX = 96
#: Unit of the stage-2 box outputs [px].
BOX_UNIT_PX = 16.0
#: Number of stage-1 cells refined per frame.
TOP_K = 6
#: Stage-2 passes on the best candidate (iterative box refinement).
REFINE_PASSES = 2


def _cbr(cin: int, cout: int, stride: int = 1, dilation: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, 3, stride=stride, padding=dilation, dilation=dilation, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class CoarseNet(nn.Module):
    """Stage 1: (B, 3, H, W) in [0, 1] -> objectness logits (B, 1, H/8, W/8)."""

    def __init__(self, width: int = 32):
        super().__init__()
        self.features = nn.Sequential(
            _cbr(3, 16, 2), _cbr(16, 24, 2), _cbr(24, width, 2), _cbr(width, width), _cbr(width, width, dilation=2),
        )
        self.head = nn.Conv2d(width, 1, 1)
        nn.init.constant_(self.head.bias, -4.0)  # prior ~2 % objectness: stable focal-loss start

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x - 0.5))


class RefineNet(nn.Module):
    """Stage 2: (B, 3, 96, 96) in [0, 1] -> (score logit (B,), box (B, 4) = dx, dy, w, h in BOX_UNIT_PX)."""

    def __init__(self):
        super().__init__()
        self.features = nn.Sequential(
            _cbr(3, 16), _cbr(16, 24, 2), _cbr(24, 32, 2), _cbr(32, 48, 2), _cbr(48, 64, 2), _cbr(64, 64, 2),
        )
        self.mlp = nn.Sequential(nn.Flatten(), nn.Linear(64 * 3 * 3, 128), nn.ReLU(inplace=True), nn.Linear(128, 5))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.mlp(self.features(x - 0.5))
        return out[:, 0], out[:, 1:]


class TwoStageDetector(nn.Module):
    """Both stages; :meth:`detect_boxes` maps an RGB frame to the best box [px] and its score."""

    def __init__(self):
        super().__init__()
        self.coarse = CoarseNet()
        self.refine = RefineNet()

    @staticmethod
    def coarse_input(rgb: np.ndarray) -> torch.Tensor:
        """RGB uint8 frame (H, W, 3) -> stage-1 tensor (1, 3, H', W') (2x area downscale, zero pad to /8)."""
        import cv2

        h, w = rgb.shape[:2]
        small = cv2.resize(rgb, (w // COARSE_DOWNSCALE, h // COARSE_DOWNSCALE), interpolation=cv2.INTER_AREA)
        sh, sw = small.shape[:2]
        ph, pw = -sh % COARSE_STRIDE, -sw % COARSE_STRIDE
        if ph or pw:
            small = np.pad(small, ((0, ph), (0, pw), (0, 0)), mode="edge")
        return torch.from_numpy(np.ascontiguousarray(small)).permute(2, 0, 1)[None].float() / 255.0

    @staticmethod
    def patch_at(rgb: np.ndarray, cx: float, cy: float) -> np.ndarray:
        """The PATCH_PX square patch of a frame centred on (cx, cy) [px] (edge-replicated outside the frame)."""
        import cv2

        x0, y0 = int(round(cx)) - PATCH_PX // 2, int(round(cy)) - PATCH_PX // 2
        h, w = rgb.shape[:2]
        pad = (max(0, -y0), max(0, y0 + PATCH_PX - h), max(0, -x0), max(0, x0 + PATCH_PX - w))
        sub = rgb[max(0, y0):min(h, y0 + PATCH_PX), max(0, x0):min(w, x0 + PATCH_PX)]
        if any(pad):
            sub = cv2.copyMakeBorder(sub, *pad, cv2.BORDER_REPLICATE)
        return sub

    @torch.no_grad()
    def detect_boxes(self, rgb: np.ndarray, top_k: int = TOP_K, refine_passes: int = REFINE_PASSES):
        """Best candidate of a frame: (score in [0, 1], box (x0, y0, x1, y1) [px]) or (0.0, None).

        ``refine_passes`` > 1 re-centres the stage-2 patch on the refined box and regresses again
        (iterative box refinement, as in cascade detectors); the score is the first pass's.
        """
        self.eval()
        logits = self.coarse(self.coarse_input(rgb))[0, 0]
        pooled = nn.functional.max_pool2d(logits[None, None], 3, 1, 1)[0, 0]
        peaks = torch.nonzero(logits == pooled)
        if len(peaks) == 0:
            return 0.0, None
        vals = logits[peaks[:, 0], peaks[:, 1]]
        order = torch.argsort(vals, descending=True)[:top_k]
        cell = COARSE_DOWNSCALE * COARSE_STRIDE
        centres = [((int(c) + 0.5) * cell, (int(r) + 0.5) * cell) for r, c in peaks[order].tolist()]
        patches = np.stack([self.patch_at(rgb, cx, cy) for cx, cy in centres])
        x = torch.from_numpy(patches).permute(0, 3, 1, 2).float() / 255.0
        score_logit, box = self.refine(x)
        scores = torch.sigmoid(score_logit)
        i = int(torch.argmax(scores))
        ccx, ccy = centres[i]
        dx, dy, bw, bh = (box[i] * BOX_UNIT_PX).tolist()
        for _ in range(refine_passes - 1):
            ccx, ccy = float(round(ccx + dx)), float(round(ccy + dy))
            p = torch.from_numpy(self.patch_at(rgb, ccx, ccy)[None]).permute(0, 3, 1, 2).float() / 255.0
            dx, dy, bw, bh = (self.refine(p)[1][0] * BOX_UNIT_PX).tolist()
        cx, cy = ccx + dx, ccy + dy
        bw, bh = max(bw, 1.0), max(bh, 1.0)
        return float(scores[i]), (cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2)
