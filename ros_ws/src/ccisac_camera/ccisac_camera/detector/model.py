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
    Five stride-2 conv-BN-ReLU layers and an MLP give a score logit ("a UAV is at the patch centre"); a dense
    head gives the box ``(dx, dy, w, h)`` in units of :data:`BOX_UNIT_PX` relative to the patch centre from
    per-edge distributions over 2-px bins (see :class:`RefineNet`).

:class:`TwoStageDetector` runs stage 1 on the whole frame, refines the :data:`TOP_K` best cells and keeps
the highest stage-2 score; the winner's patch is re-centred on its box and regressed once more
(:data:`REFINE_PASSES`, iterative refinement as in cascade detectors). The re-centred pass runs on the patch
and its three flips (:data:`RECENTRED_FLIPS`, flip test-time augmentation): the box is the mean of the four
un-flipped boxes, and the score is their mean score, "a UAV is at the centre of the re-centred patch", which
no longer depends on how far the stage-1 cell was from the UAV. Below the score threshold the frame gets the
explicit "no detection".
"""

from __future__ import annotations

import copy
import math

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
#: The re-centred passes average the patch and its horizontal, vertical and double flips (box and score).
#: Chosen on the validation seeds 8000..8019 (docs/camera.md section 8): +7 of 2357 UAVs found, fewer
#: false positives, median IoU 0.937 -> 0.941, for three more stage-2 patches per full detection.
RECENTRED_FLIPS = True
#: Width of a stage-2 edge bin [px] (the stride of the finest decoder map).
EDGE_BIN_PX = 2
#: Edge bins outside the patch on each side (a box edge may lie slightly beyond a patch).
EDGE_MARGIN_BINS = 4
#: Edge bins per axis: the patch plus both margins.
EDGE_BINS = PATCH_PX // EDGE_BIN_PX + 2 * EDGE_MARGIN_BINS


def stable_sigmoid(x: float) -> float:
    """The logistic function of a Python float without overflow for large ``|x|`` (a score from a logit)."""
    if x >= 0:
        return 1.0 / (1.0 + math.exp(-x))
    e = math.exp(x)
    return e / (1.0 + e)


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


class EdgeHead(nn.Module):
    """1-D head: a profile (B, C, L) along one patch axis -> logits (B, 2, L + 2 * EDGE_MARGIN_BINS) of the
    low and the high box edge over the :data:`EDGE_BIN_PX` bins of that axis (plus a margin outside the patch)."""

    def __init__(self, cin: int, width: int = 32):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv1d(cin, width, 5, padding=2), nn.ReLU(inplace=True),
            nn.Conv1d(width, width, 5, padding=4, dilation=2), nn.ReLU(inplace=True),
            nn.Conv1d(width, 2, 1),
        )

    def forward(self, profile: torch.Tensor) -> torch.Tensor:
        return self.net(nn.functional.pad(profile, (EDGE_MARGIN_BINS, EDGE_MARGIN_BINS)))


def add_upsampled(a: torch.Tensor, b: torch.Tensor, s: int) -> torch.Tensor:
    """``a`` (B, C, H, W) plus ``b`` (B, C, H / s, W / s) upsampled by the integer factor ``s`` (nearest neighbour:
    each value of ``b`` over an s x s block), without the upsampled copy of ``b``: ``a`` viewed as
    (B, C, H / s, s, W / s, s) plus ``b`` broadcast over the two s axes (docs/camera.md, "The full detection off
    the critical path"). With a gradient to compute (training), the sum with the copy, as before."""
    bb, c, h, w = b.shape
    if a.requires_grad or b.requires_grad:  # training: the upsampled copy, whose gradient sums as it always did
        return a + b[:, :, :, None, :, None].expand(bb, c, h, s, w, s).reshape(bb, c, h * s, w * s)
    return (a.reshape(bb, c, h, s, w, s) + b[:, :, :, None, :, None]).reshape(bb, c, h * s, w * s)


def max_over(x: torch.Tensor, dim: int) -> torch.Tensor:
    """``x.amax(dim=dim)`` as a tree of elementwise maxima (halves, then halves of those): the same values (a
    maximum does not round, and an element taken twice changes nothing), a few times less CPU than ``amax`` on the
    (1, 32, 48, 48) maps of the box head in this torch (docs/camera.md, "The full detection off the critical
    path"). With a gradient to compute (training) it is ``amax`` itself, whose gradient splits ties evenly (the
    tree's would split them by halves)."""
    if x.requires_grad:
        return x.amax(dim=dim)
    while x.shape[dim] > 1:
        n = x.shape[dim]
        half = n // 2
        y = torch.maximum(x.narrow(dim, 0, half), x.narrow(dim, half, half))
        if n % 2:
            y = torch.maximum(y, x.narrow(dim, n - 1, 1))  # the odd one out, into every slice (all meet at the end)
        x = y
    return x.squeeze(dim)


def edge_positions_px() -> torch.Tensor:
    """Centres of the edge bins [px] relative to the patch centre, shape (EDGE_BINS,)."""
    i = torch.arange(EDGE_BINS, dtype=torch.float32) - EDGE_MARGIN_BINS
    return (i + 0.5) * EDGE_BIN_PX - PATCH_PX / 2


class RefineNet(nn.Module):
    """Stage 2: (B, 3, 96, 96) in [0, 1] -> (score logit (B,), box (B, 4) = dx, dy, w, h in BOX_UNIT_PX).

    Backbone: six 3x3 conv-BN-ReLU layers (strides 1, 2, 2, 2, 2, 2: maps of 96, 48, 24, 12, 6, 3 px side).
    Score: an MLP on the 3x3 map. Box (dense): a small top-down decoder fuses the 24/12/6 maps into a
    stride-4 map and adds the stride-2 map (``d48``: (B, 32, 48, 48)); a 1x1 conv gives a per-pixel box-mask
    logit (trained against the box coverage of each 2x2 cell). Max- and mean-pooling ``d48`` (and the mask)
    along y gives a profile along x, from which :class:`EdgeHead` gives the left and right edges as softmax
    distributions over :data:`EDGE_BINS` bins of :data:`EDGE_BIN_PX` px; likewise top/bottom from the profile
    along y. Each edge is the expectation of its distribution (Distribution Focal Loss / GFL, Li et al. 2020),
    so a thin, flat or border-cut box keeps its own extent instead of a global regression's average shape.
    """

    def __init__(self):
        super().__init__()
        self.features = nn.Sequential(
            _cbr(3, 16), _cbr(16, 24, 2), _cbr(24, 32, 2), _cbr(32, 48, 2), _cbr(48, 64, 2), _cbr(64, 64, 2),
        )
        self.mlp = nn.Sequential(nn.Flatten(), nn.Linear(64 * 3 * 3, 128), nn.ReLU(inplace=True), nn.Linear(128, 1))
        self.lat3, self.lat4, self.lat5 = nn.Conv2d(32, 32, 1), nn.Conv2d(48, 32, 1), nn.Conv2d(64, 32, 1)
        self.fuse = _cbr(32, 32)
        self.lat2 = nn.Conv2d(24, 32, 1)
        self.mask = nn.Conv2d(32, 1, 1)
        self.edge_x, self.edge_y = EdgeHead(2 * 32 + 1), EdgeHead(2 * 32 + 1)
        self.register_buffer("positions", edge_positions_px(), persistent=False)

    def score_and_maps(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Backbone and score: (B, 3, 96, 96) -> score logits (B,), the six feature maps (for :meth:`dense_box`)."""
        f = x - 0.5
        maps = []
        for layer in self.features:
            f = layer(f)
            maps.append(f)
        return self.mlp(f)[:, 0], maps

    def dense_box(self, maps: list[torch.Tensor]) -> dict:
        """Box head on the maps of :meth:`score_and_maps`: ``box`` (B, 4) [BOX_UNIT_PX], ``edge_logits``
        (B, 4, EDGE_BINS) in the order left, right, top, bottom, ``mask_logits`` (B, 48, 48)."""
        f2, f3, f4, f5 = maps[1:5]
        d = add_upsampled(add_upsampled(self.lat3(f3), self.lat4(f4), 2), self.lat5(f5), 4)
        d = self.fuse(torch.relu(d))
        d = torch.relu(add_upsampled(self.lat2(f2), d, 2))
        mask = self.mask(d)
        m = torch.sigmoid(mask)
        prof_x = torch.cat([max_over(d, 2), d.mean(dim=2), max_over(m, 2)], dim=1)
        prof_y = torch.cat([max_over(d, 3), d.mean(dim=3), max_over(m, 3)], dim=1)
        logits = torch.cat([self.edge_x(prof_x), self.edge_y(prof_y)], dim=1)
        e = (torch.softmax(logits, dim=2) * self.positions).sum(dim=2)
        box = torch.stack([(e[:, 0] + e[:, 1]) / 2, (e[:, 2] + e[:, 3]) / 2, e[:, 1] - e[:, 0], e[:, 3] - e[:, 2]], 1)
        return {"box": box / BOX_UNIT_PX, "edge_logits": logits, "mask_logits": mask[:, 0]}

    def forward_dense(self, x: torch.Tensor) -> dict:
        """All outputs: ``score`` (B,) and those of :meth:`dense_box`."""
        score, maps = self.score_and_maps(x)
        return {"score": score, **self.dense_box(maps)}

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.forward_dense(x)
        return out["score"], out["box"]

    def flip_averaged(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One patch (1, 3, 96, 96) and its horizontal, vertical and double flips as one batch of 4 (flip
        test-time augmentation): each flipped box is mapped back (the flipped axis' offset changes sign), and
        the four scores (probabilities) and boxes are averaged. Returns (score (), box (4,) [BOX_UNIT_PX])."""
        return flip_average(*self(flip_batch(x)))


def flip_batch(x: torch.Tensor) -> torch.Tensor:
    """One patch (1, 3, 96, 96) -> (4, 3, 96, 96): it, its horizontal, vertical and double flip."""
    return torch.cat([x, x.flip(3), x.flip(2), x.flip(2).flip(3)])


#: The sign of (dx, dy) in each flip of :func:`flip_batch`.
FLIP_SIGNS = ((1.0, 1.0), (-1.0, 1.0), (1.0, -1.0), (-1.0, -1.0))


def flip_average(score_logits: torch.Tensor, boxes: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Stage 2's outputs on :func:`flip_batch` (logits (4,), boxes (4, 4)) -> the mean probability () and the mean
    box (4,) [BOX_UNIT_PX], each flipped box mapped back (the flipped axis' offset changes sign)."""
    box = torch.cat([boxes[:, :2] * torch.tensor(FLIP_SIGNS), boxes[:, 2:]], dim=1)
    return torch.sigmoid(score_logits).mean(), box.mean(dim=0)


def load_compatible(model: nn.Module, state: dict) -> list[str]:
    """Load the tensors of ``state`` whose name and shape match ``model`` (fine-tuning from earlier designs).

    The score row of the earlier stage-2 MLP (``refine.mlp.3``: 5 outputs = score, dx, dy, w, h) is taken as
    the score of this one. Returns the names of the model's tensors that kept their initialisation.
    """
    own = model.state_dict()
    merged, fresh = {}, []
    for k, v in own.items():
        w = state.get(k)
        if w is not None and k.startswith("refine.mlp.3.") and w.shape[0] == 5 and v.shape[0] == 1:
            w = w[:1]
        if w is not None and w.shape == v.shape:
            merged[k] = w
        else:
            merged[k] = v
            fresh.append(k)
    model.load_state_dict(merged)
    return fresh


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
        """The PATCH_PX square patch of a frame centred on (cx, cy) [px] (edge-replicated outside the frame).

        A window that would not overlap the frame at all is moved until it holds one frame pixel.
        """
        import cv2

        h, w = rgb.shape[:2]
        x0 = min(max(int(round(cx)) - PATCH_PX // 2, 1 - PATCH_PX), w - 1)
        y0 = min(max(int(round(cy)) - PATCH_PX // 2, 1 - PATCH_PX), h - 1)
        pad = (max(0, -y0), max(0, y0 + PATCH_PX - h), max(0, -x0), max(0, x0 + PATCH_PX - w))
        sub = rgb[max(0, y0):min(h, y0 + PATCH_PX), max(0, x0):min(w, x0 + PATCH_PX)]
        if any(pad):
            sub = cv2.copyMakeBorder(sub, *pad, cv2.BORDER_REPLICATE)
        return sub

    @torch.no_grad()
    def detect_boxes(self, rgb: np.ndarray, top_k: int = TOP_K, refine_passes: int = REFINE_PASSES,
                     flips: bool = RECENTRED_FLIPS):
        """Best candidate of a frame: (score in [0, 1], box (x0, y0, x1, y1) [px]) or (0.0, None).

        ``refine_passes`` > 1 re-centres the stage-2 patch on the refined box and regresses again
        (iterative box refinement, as in cascade detectors). With ``flips`` the score is the last pass's,
        the mean over the patch and its flips, as the box (:meth:`_regress`), and the first pass only ranks
        the candidates; without, the score is the first pass's.
        """
        exported = self.__dict__.get("_exported")  # the networks in onnxruntime (compile_runtime)
        if exported is None:
            self.eval()
            logits = self.coarse(self.coarse_input(rgb))[0, 0]
        else:
            logits = torch.from_numpy(exported.coarse(self.coarse_input(rgb).numpy()))[0, 0]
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
        if exported is not None:
            scores = torch.sigmoid(torch.from_numpy(exported.scores(x.numpy())))
            i = int(torch.argmax(scores))
            box = exported.refine(x[i:i + 1].numpy())[1][0]  # the dense box head on the winner only
            return self._regress(rgb, *centres[i], float(scores[i]), box, refine_passes, flips)
        score_logit, maps = self.refine.score_and_maps(x)
        scores = torch.sigmoid(score_logit)
        i = int(torch.argmax(scores))
        ccx, ccy = centres[i]
        # the dense box head runs on the winner only (the score needs only the backbone)
        box = self.refine.dense_box([m[i:i + 1] for m in maps])["box"][0]
        return self._regress(rgb, ccx, ccy, float(scores[i]), box, refine_passes, flips)

    def fold_tracked_pass(self) -> None:
        """Give the first stage-2 pass of :meth:`detect_at` (one patch) a copy of stage 2 with each batch norm
        folded into the convolution before it (``torch.nn.utils.fusion.fuse_conv_bn_eval``: 7 fewer layers per
        pass). Its outputs equal the unfolded ones to float rounding (~1e-6;
        ``tests/camera/test_tracked_detector.py``); the full detection keeps the unfolded modules. Call it
        once the weights are loaded (``infer.Detector`` does); :meth:`train` drops the copy (new weights may
        follow). Kept outside the module's state (no state_dict key)."""
        self.eval()
        folded = copy.deepcopy(self.refine)
        for block in folded.modules():
            if (isinstance(block, nn.Sequential) and len(block) == 3 and isinstance(block[0], nn.Conv2d)
                    and isinstance(block[1], nn.BatchNorm2d)):
                block[0] = torch.nn.utils.fusion.fuse_conv_bn_eval(block[0], block[1])
                block[1] = nn.Identity()
        self.__dict__["_tracked_refine"] = folded.eval()

    def compile_runtime(self, runtime: str) -> None:
        """Run the detector's networks in ``runtime`` (``exported.RUNTIMES``): ``"onnxruntime"`` exports stage 1 and
        the folded copy of stage 2 (:meth:`fold_tracked_pass`) to ONNX and runs :meth:`detect_boxes` and
        :meth:`detect_at` on them (``exported.ExportedDetector``; equal to the torch passes to float rounding);
        ``"torch"`` keeps torch, with the folded tracked pass. Like the folded copy, dropped by :meth:`train` and kept
        out of the state dict."""
        from .exported import RUNTIMES, ExportedDetector

        if runtime not in RUNTIMES:
            raise ValueError(f"detector runtime {runtime!r}: expected one of {RUNTIMES}")
        self.fold_tracked_pass()
        self.__dict__.pop("_exported", None)
        if runtime != "torch":
            self.__dict__["_exported"] = ExportedDetector(self.coarse, self.__dict__["_tracked_refine"])

    def train(self, mode: bool = True):
        if mode:
            self.__dict__.pop("_tracked_refine", None)
            self.__dict__.pop("_exported", None)
        return super().train(mode)

    @torch.inference_mode()
    def detect_at(self, rgb: np.ndarray, cx: float, cy: float, refine_passes: int = 1,
                  flips: bool = RECENTRED_FLIPS):
        """Stage 2 only, on the patch centred on a prior centre ``(cx, cy)`` [px] (a track's prediction;
        clamped to the frame, so a prediction outside it uses the patch at the nearest border pixel).

        Returns ``(score in [0, 1], box (x0, y0, x1, y1) [px])`` like :meth:`detect_boxes`: the score that
        a UAV is at the patch centre and the box regressed from that patch (``refine_passes`` and ``flips``
        as there; with one pass, one patch and no flips). Several times cheaper than a full detection
        (bench/results.json: ``detect_tracked`` vs ``detect``).
        """
        refine = self.__dict__.get("_tracked_refine", self.refine)  # the folded copy (fold_tracked_pass)
        if refine is self.refine or refine_passes > 1:  # the copy is always in eval mode (0.2 ms less a pass)
            self.eval()
        h, w = rgb.shape[:2]
        # a prediction can leave the frame (a UAV flying out): the patch stays centred on the frame
        ccx, ccy = float(round(min(max(cx, 0.0), w - 1.0))), float(round(min(max(cy, 0.0), h - 1.0)))
        patch = self._patch_tensor(rgb, ccx, ccy)
        exported = self.__dict__.get("_exported")  # the networks in onnxruntime (compile_runtime)
        if exported is not None:
            logit, box = exported.refine(patch.numpy())
            return self._regress(rgb, ccx, ccy, stable_sigmoid(float(logit[0])), box[0], refine_passes, flips)
        score_logit, maps = refine.score_and_maps(patch)
        box = refine.dense_box(maps)["box"][0]
        return self._regress(rgb, ccx, ccy, float(torch.sigmoid(score_logit[0])), box, refine_passes, flips)

    def _patch_tensor(self, rgb: np.ndarray, cx: float, cy: float) -> torch.Tensor:
        return torch.from_numpy(self.patch_at(rgb, cx, cy)[None]).permute(0, 3, 1, 2).float() / 255.0

    @torch.no_grad()
    def _recentred_pass(self, rgb: np.ndarray, cx: float, cy: float, flips: bool) -> tuple[float, list[float]]:
        """Stage 2 on the patch centred on ``(cx, cy)`` [px]: (score, [dx, dy, w, h] [px]).

        Without ``flips``: the patch alone, its box only (score NaN: the caller keeps the first pass's).
        With ``flips``: :meth:`RefineNet.flip_averaged` (the patch and its three flips, averaged).
        """
        x = self._patch_tensor(rgb, cx, cy)
        exported = self.__dict__.get("_exported")  # the networks in onnxruntime (compile_runtime)
        if exported is not None:
            if not flips:
                return float("nan"), (exported.refine(x.numpy())[1][0] * BOX_UNIT_PX).tolist()
            logits, boxes = exported.refine(flip_batch(x).numpy())
            score, box = flip_average(torch.from_numpy(logits), torch.from_numpy(boxes))
            return float(score), (box * BOX_UNIT_PX).tolist()
        if not flips:
            return float("nan"), (self.refine(x)[1][0] * BOX_UNIT_PX).tolist()
        score, box = self.refine.flip_averaged(x)
        return float(score), (box * BOX_UNIT_PX).tolist()

    def _regress(self, rgb: np.ndarray, ccx: float, ccy: float, score: float, box: torch.Tensor | np.ndarray,
                 refine_passes: int, flips: bool):
        """(score, box [px]) from the first pass's ``score`` and ``box`` (units of BOX_UNIT_PX, relative to the
        patch centre ``(ccx, ccy)``), re-centred and regressed ``refine_passes - 1`` more times
        (:meth:`_recentred_pass`). With ``flips`` the score is the last pass's; without, the first pass's
        (the detector before the flip-averaged pass)."""
        dx, dy, bw, bh = (box * BOX_UNIT_PX).tolist()
        for _ in range(refine_passes - 1):
            ccx, ccy = float(round(ccx + dx)), float(round(ccy + dy))
            last, (dx, dy, bw, bh) = self._recentred_pass(rgb, ccx, ccy, flips)
            score = last if flips else score
        cx, cy = ccx + dx, ccy + dy
        bw, bh = max(bw, 1.0), max(bh, 1.0)
        return score, (cx - bw / 2, cy - bh / 2, cx + bw / 2, cy + bh / 2)
