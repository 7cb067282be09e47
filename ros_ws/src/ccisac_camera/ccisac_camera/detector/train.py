"""``ccisac-train-detector``: train the two-stage UAV detector from scratch on frames rendered on the fly.

Recipe (defaults in ``config/camera_node.yaml``, key ``train_*``; the shipped weights used them)
    * Data: flights of the default scenario (``config/scene_node.yaml``) from the training seeds
      ``train_seed_first .. train_seed_last`` (disjoint from the evaluation seeds of ``evaluate``);
      each step renders ``train_frames_per_step`` frames from two random flights, three quarters of
      them chosen where the UAV is on the image.
    * Stage 1: a 136x240 window of the half-resolution frame (grid-aligned, containing the UAV when
      there is one, 80 % of the time), CenterNet focal loss on a Gaussian heatmap (sigma 0.8 cells).
    * Stage 2: per frame one positive patch (centre = the true box centre jittered by up to
      :data:`POSITIVE_JITTER_PX`; after :data:`HARD_MINING_START` steps the stage-1 peak nearest to the
      UAV, as at inference), and negatives: random patches, patches on birds, and the stage-1 false
      peaks (hard negatives). Loss: BCE on the score + the box losses below on the positives (the
      ``1 - IoU`` term from :data:`IOU_LOSS_START` on).
    * Adam, cosine learning-rate decay, ``torch.set_num_threads(1)``.
    * Fine-tune (``--finetune --init STAGE1.pt``, keys ``finetune_*``; the second stage of the shipped
      weights): from trained weights with a fresh Adam, a linear warm-up, the IoU loss from the first step,
      ``positives_per_frame`` stage-2 positives per frame (re-centred ones as the refinement pass sees) and a
      ``hard_share`` of the on-image frames drawn as the hardest of :data:`HARD_CANDIDATES` (:func:`hardness`:
      tiny, flat, border-cut or occluded UAVs).
    * Stage 2 only (``--refine --init WEIGHTS``, keys ``refine_*``; the last runs of the shipped weights): the
      fine-tune with stage 1 and the first :data:`STAGE2_FROZEN_LAYERS` stage-2 layers frozen, for the dense
      box head of :class:`~.model.RefineNet` (``--init`` loads the tensors that match, :func:`~.model.load_compatible`).
    * Stage-2 box loss: smooth-L1 and ``1 - IoU`` on the decoded box, Distribution Focal Loss on the four edge
      distributions (:func:`edge_dfl_loss`) and BCE on the box mask (:func:`box_mask_target`).
    * Occluded frames (``--occluded-share``): that share of the on-image frames of a flight with an occluder
      comes from the frames at the occluder (:func:`occluder_frames`). A mostly hidden UAV (visible fraction
      below :data:`MIN_VISIBLE_FRACTION`) is "difficult" as in the evaluation: no stage-2 positive and no
      negative on it.
    * Weight averaging (``ccisac-train-detector average W1 W2 ... --out F``, :func:`average_weights`): the
      shipped weights are the uniform average of runs fine-tuned from the same weights (a model soup).
    * ONNX export (``ccisac-train-detector export-onnx --out F``): the detector as one YOLO-format ONNX graph
      for the OpenCV DNN backend (:mod:`.onnx_backend`).
    * Seeded: the data of step ``i`` is drawn from ``numpy.random.default_rng((seed, i))``, so a run
      resumed from a checkpoint (``--resume``) continues with exactly the data it would have seen.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ccisac_msgs_py import cli

from ..render import Renderer
from ..scene import Scene, SceneConfig, default_config_path, read_node_params
from .model import (
    BOX_UNIT_PX,
    COARSE_DOWNSCALE,
    COARSE_STRIDE,
    EDGE_BIN_PX,
    EDGE_BINS,
    PATCH_PX,
    TwoStageDetector,
    edge_positions_px,
    load_compatible,
)

#: Largest offset [px] between a positive stage-2 patch centre and the true box centre (a stage-1 cell is
#: 16 px wide, so its centre is at most ~11 px from the UAV centre; plus margin).
POSITIVE_JITTER_PX = 12
#: Smallest distance [px] of a negative patch centre from the UAV centre.
NEGATIVE_MIN_DIST_PX = 40
#: Step from which stage-2 samples come from the stage-1 peaks (hard examples).
HARD_MINING_START = 300
#: Step from which the stage-2 box also gets an IoU loss (1 - IoU of the decoded boxes). It weighs the
#: small boxes by their relative error, which smooth-L1 in 16-px units does not; it starts once the box
#: head has warmed up (IoU losses are flat for boxes that do not overlap).
IOU_LOSS_START = 1400
#: Weights of the stage-2 box losses: smooth-L1 and 1 - IoU on the decoded box, Distribution Focal Loss on
#: the four edge distributions, BCE on the per-pixel box mask (RefineNet).
BOX_L1_WEIGHT = 2.0
BOX_IOU_WEIGHT = 2.0
EDGE_DFL_WEIGHT = 1.0
MASK_WEIGHT = 1.0
#: Stage-2 backbone layers that a stage-2-only run keeps frozen (with stage 1): the two full-resolution layers
#: (16 and 24 channels, 96 and 48 px maps) are generic low-level features and the costliest part of the backward
#: pass (freezing them makes a step ~3x cheaper on the CPU).
STAGE2_FROZEN_LAYERS = 2
#: Side [cells] of the stage-2 box-mask map (stride EDGE_BIN_PX in the patch).
MASK_CELLS = PATCH_PX // EDGE_BIN_PX
#: Ground truth counts as a UAV to find when this much of it is visible (below: ignored, PASCAL "difficult").
MIN_VISIBLE_FRACTION = 0.3
#: Stage-1 training window (H, W) in half-resolution pixels.
COARSE_CROP_HW = (136, 240)
#: Heatmap Gaussian sigma [cells].
HEATMAP_SIGMA_CELLS = 0.8
#: Candidate frames per hard example (``TrainConfig.hard_share``).
HARD_CANDIDATES = 4
#: Jitter [px] of the extra positives (``positives_per_frame`` > 1): re-centred patches as in pass 2.
RECENTRED_JITTER_PX = 4
#: A frame is "at the occluder" (``TrainConfig.occluded_share``) when the occluder lies within this distance
#: [px] of the UAV's projected centre: about half the box of the default airframe at the scenario's ranges.
OCCLUDER_NEAR_PX = 16


@dataclass
class TrainConfig:
    """One training run of the detector. The fields ``seed`` .. ``seed_last`` default to the ``train_*`` keys
    of ``camera_node.yaml`` (pinned equal by tests/contract/test_config_defaults.py); the recipe's stages
    come from the file itself (:meth:`from_yaml`, :meth:`finetune_from_yaml`, :meth:`refine_from_yaml`)."""

    seed: int = 0
    steps: int = 2400
    frames_per_step: int = 8
    lr: float = 2e-3
    seed_first: int = 1000
    seed_last: int = 1999
    #: Weights (.pt) to start from instead of a random initialisation (fine-tuning); "" = from scratch.
    init: str = ""
    #: Stage-2 positive patches per frame (1: the peak/jittered one; more add re-centred ones, as pass 2 sees).
    positives_per_frame: int = 1
    #: Share of the on-image frames drawn as hard examples (the hardest of HARD_CANDIDATES frames).
    hard_share: float = 0.0
    #: Step from which the IoU box loss is on (see IOU_LOSS_START).
    iou_loss_start: int = IOU_LOSS_START
    #: Linear learning-rate warm-up [steps] (useful when fine-tuning with a fresh optimiser).
    warmup_steps: int = 0
    #: Train stage 2 only: stage 1 and the first STAGE2_FROZEN_LAYERS stage-2 layers frozen (weights and
    #: BatchNorm statistics), no stage-1 loss.
    stage2_only: bool = False
    #: Share of the on-image frames of a flight with an occluder drawn from the frames where the UAV is at
    #: the occluder (:func:`occluder_frames`); partly hidden UAVs are otherwise a few % of such a flight.
    occluded_share: float = 0.0

    @classmethod
    def from_yaml(cls, path=None) -> TrainConfig:
        """The first stage of the shipped weights (keys ``train_*`` of camera_node.yaml)."""
        p = _recipe(path)
        return cls(seed=int(p("train_seed")), steps=int(p("train_steps")),
                   frames_per_step=int(p("train_frames_per_step")), lr=float(p("train_lr")),
                   seed_first=int(p("train_seed_first")), seed_last=int(p("train_seed_last")))

    @classmethod
    def finetune_from_yaml(cls, path=None) -> TrainConfig:
        """The fine-tuning stage of the shipped weights (keys ``finetune_*``; the rest as :meth:`from_yaml`)."""
        base = cls.from_yaml(path)
        p = _recipe(path)
        return cls(seed=int(p("finetune_seed")), steps=int(p("finetune_steps")),
                   frames_per_step=int(p("finetune_frames_per_step", base.frames_per_step)),
                   lr=float(p("finetune_lr")), seed_first=base.seed_first, seed_last=base.seed_last,
                   positives_per_frame=int(p("finetune_positives_per_frame")),
                   hard_share=float(p("finetune_hard_share")),
                   iou_loss_start=int(p("finetune_iou_loss_start")),
                   warmup_steps=int(p("finetune_warmup_steps")))

    @classmethod
    def refine_from_yaml(cls, path=None) -> TrainConfig:
        """The stage-2-only run of the shipped weights (keys ``refine_*``; stage 1 frozen; needs ``init``)."""
        base = cls.from_yaml(path)
        p = _recipe(path)
        return cls(seed=int(p("refine_seed")), steps=int(p("refine_steps")),
                   frames_per_step=int(p("refine_frames_per_step", base.frames_per_step)),
                   lr=float(p("refine_lr")), seed_first=base.seed_first, seed_last=base.seed_last,
                   positives_per_frame=int(p("refine_positives_per_frame")),
                   hard_share=float(p("refine_hard_share")),
                   iou_loss_start=int(p("refine_iou_loss_start")),
                   warmup_steps=int(p("refine_warmup_steps")), stage2_only=True)


_MISSING = object()


def _recipe(path=None):
    """``get(key[, default])`` over ``camera_node: ros__parameters`` of ``path`` (default: the package's
    camera_node.yaml); a missing key without a default is a ``ValueError`` naming the key and the file."""
    src = path or default_config_path("camera_node.yaml")
    params = read_node_params(src, "camera_node")

    def get(key: str, default=_MISSING):
        if key in params:
            return params[key]
        if default is _MISSING:
            raise ValueError(f"{src}: no key {key!r} under 'camera_node: ros__parameters:' (the detector recipe)")
        return default

    return get


def gt_box_px(truth, width_px: int, height_px: int):
    """The truth box (x0, y0, x1, y1) [px] of a UAV to find, or None (not in view / mostly hidden)."""
    if not truth.in_view or truth.visible_fraction < MIN_VISIBLE_FRACTION:
        return None
    xc, yc, w, h = truth.box_xywh
    return ((xc - w / 2) * width_px, (yc - h / 2) * height_px, (xc + w / 2) * width_px, (yc + h / 2) * height_px)


class FrameSource:
    """Rendered frames of random flights of the training seeds (one Scene/Renderer per seed, cached)."""

    def __init__(self, scene_config: SceneConfig, seed_first: int, seed_last: int):
        self.base = scene_config
        self.seed_first, self.seed_last = seed_first, seed_last
        self._cache: dict[int, tuple[Scene, Renderer]] = {}

    def scene(self, seed: int) -> tuple[Scene, Renderer]:
        if seed not in self._cache:
            if len(self._cache) >= 4:
                self._cache.pop(next(iter(self._cache)))
            from dataclasses import replace

            sc = Scene(replace(self.base, seed=seed))
            self._cache[seed] = (sc, Renderer(sc, noise_seed=seed))
        return self._cache[seed]

    def frames(self, rng: np.random.Generator, n: int, on_image_share: float = 0.75, hard_share: float = 0.0,
               occluded_share: float = 0.0):
        """``n`` (rgb, truth, setup) triples from two random flights.

        With ``hard_share`` > 0, that share of the on-image frames is the hardest of :data:`HARD_CANDIDATES`
        random on-image frames (:func:`hardness`: small, flat, border-cut or occluded UAVs). With
        ``occluded_share`` > 0 and a flight with an occluder, that share of its on-image frames is drawn
        first from the frames at the occluder (:func:`occluder_frames`).
        """
        out = []
        for j in range(2):
            seed = int(rng.integers(self.seed_first, self.seed_last + 1))
            sc, rd = self.scene(seed)
            fid = int(rng.integers(0, 100_000))
            setup = sc.flight_setup(fid)
            uv, depth = sc.camera.project(setup.flight.position_enu_m)
            on = np.flatnonzero(sc.camera.in_image(uv) & (depth > 0))
            at_occluder = occluder_frames(setup, uv, on) if occluded_share > 0 else on[:0]
            m = n // 2 if j == 0 else n - n // 2
            for _ in range(m):
                if len(on) and rng.random() < on_image_share:
                    if len(at_occluder) and rng.random() < occluded_share:
                        truth = sc.truth(fid * sc.frames_per_flight + int(rng.choice(at_occluder)))
                        out.append((rd.render(truth), truth, setup))
                        continue
                    if hard_share > 0 and rng.random() < hard_share:
                        cands = [sc.truth(fid * sc.frames_per_flight + int(rng.choice(on)))
                                 for _ in range(HARD_CANDIDATES)]
                        truth = max(cands, key=lambda t: hardness(t, sc.camera.width_px, sc.camera.height_px))
                        out.append((rd.render(truth), truth, setup))
                        continue
                    i = int(rng.choice(on))
                else:
                    i = int(rng.integers(0, sc.frames_per_flight))
                truth = sc.truth(fid * sc.frames_per_flight + i)
                out.append((rd.render(truth), truth, setup))
        return out


def occluder_frames(setup, uv: np.ndarray, on: np.ndarray) -> np.ndarray:
    """The frames of ``on`` (indices into the flight) whose projected UAV centre ``uv[k]`` [px] lies within
    :data:`OCCLUDER_NEAR_PX` of the flight's occluder (empty without one): where the UAV is partly hidden,
    or about to be."""
    if setup.occluder_alpha is None or len(on) == 0:
        return on[:0]
    import cv2

    side = 2 * OCCLUDER_NEAR_PX + 1
    near = cv2.dilate((setup.occluder_alpha > 0.05).astype(np.uint8), np.ones((side, side), np.uint8))
    h, w = near.shape
    x = np.clip(np.round(uv[on, 0]).astype(int), 0, w - 1)
    y = np.clip(np.round(uv[on, 1]).astype(int), 0, h - 1)
    return on[near[y, x] > 0]


def hardness(truth, width_px: int, height_px: int) -> float:
    """How hard a frame's UAV is to localise (higher = harder; -1 when it is no UAV to find).

    Small and flat boxes (the short side in px), border-cut and partly occluded UAVs (the hidden share).
    """
    if gt_box_px(truth, width_px, height_px) is None:
        return -1.0
    _, _, w, h = truth.box_xywh
    short = min(w * width_px, h * height_px)
    return 8.0 / max(short, 1.0) + 2.0 * (1.0 - truth.visible_fraction)


def box_iou_loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Mean ``1 - IoU`` of centre-size boxes (n, 4) = (dx, dy, w, h) in the same units (w, h >= 1/16 unit)."""
    pw, ph = pred[:, 2].clamp(min=1.0 / BOX_UNIT_PX), pred[:, 3].clamp(min=1.0 / BOX_UNIT_PX)
    tw, th = target[:, 2], target[:, 3]
    ix = (torch.min(pred[:, 0] + pw / 2, target[:, 0] + tw / 2) - torch.max(pred[:, 0] - pw / 2, target[:, 0] - tw / 2))
    iy = (torch.min(pred[:, 1] + ph / 2, target[:, 1] + th / 2) - torch.max(pred[:, 1] - ph / 2, target[:, 1] - th / 2))
    inter = ix.clamp(min=0) * iy.clamp(min=0)
    return (1.0 - inter / (pw * ph + tw * th - inter)).mean()


def _edges_px(boxes: torch.Tensor) -> torch.Tensor:
    """(n, 4) boxes (dx, dy, w, h) [BOX_UNIT_PX] -> (n, 4) edges left, right, top, bottom [px from the patch centre]."""
    b = boxes * BOX_UNIT_PX
    return torch.stack([b[:, 0] - b[:, 2] / 2, b[:, 0] + b[:, 2] / 2, b[:, 1] - b[:, 3] / 2, b[:, 1] + b[:, 3] / 2], 1)


def edge_dfl_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """Distribution Focal Loss: (n, 4, EDGE_BINS) edge logits vs (n, 4) boxes (dx, dy, w, h) [BOX_UNIT_PX].

    Each true edge (clamped to the bins) is split between its two neighbouring bin centres by linear
    interpolation; the loss is the cross-entropy against that two-hot target.
    """
    pos = edge_positions_px()
    u = ((_edges_px(target) - pos[0]) / EDGE_BIN_PX).clamp(0.0, EDGE_BINS - 1 - 1e-4)
    lo = u.floor().long()
    w_lo = lo.float() + 1.0 - u
    logp = torch.log_softmax(logits, dim=2)
    lp_lo = logp.gather(2, lo[..., None])[..., 0]
    lp_hi = logp.gather(2, (lo + 1)[..., None])[..., 0]
    return -(w_lo * lp_lo + (1.0 - w_lo) * lp_hi).mean()


def box_mask_target(target: torch.Tensor) -> torch.Tensor:
    """(n, 4) boxes (dx, dy, w, h) [BOX_UNIT_PX] -> (n, MASK_CELLS, MASK_CELLS): the box's coverage of each cell."""
    e = _edges_px(target) + PATCH_PX / 2
    lo = torch.arange(MASK_CELLS, dtype=torch.float32) * EDGE_BIN_PX

    def cover(a, b):
        return (torch.min(b[:, None], lo + EDGE_BIN_PX) - torch.max(a[:, None], lo)).clamp(0, EDGE_BIN_PX) / EDGE_BIN_PX

    return cover(e[:, 2], e[:, 3])[:, :, None] * cover(e[:, 0], e[:, 1])[:, None, :]


def focal_loss(logits: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """CenterNet focal loss (alpha 2, beta 4) on a Gaussian heatmap, normalised by the number of peaks."""
    p = torch.sigmoid(logits).clamp(1e-4, 1 - 1e-4)
    pos = target >= 0.999
    pos_loss = -((1 - p) ** 2 * torch.log(p))[pos].sum()
    neg_loss = -(((1 - target) ** 4) * p**2 * torch.log(1 - p))[~pos].sum()
    return (pos_loss + neg_loss) / max(1, int(pos.sum()))


def coarse_sample(rng, rgb, box):
    """A stage-1 training window and its heatmap target: (3, 136, 240) float tensor, (1, 17, 30)."""
    x = TwoStageDetector.coarse_input(rgb)[0]
    _, H, W = x.shape
    ch, cw = COARSE_CROP_HW
    gh, gw = ch // COARSE_STRIDE, cw // COARSE_STRIDE
    centre = None
    if box is not None:
        centre = ((box[0] + box[2]) / 2 / COARSE_DOWNSCALE, (box[1] + box[3]) / 2 / COARSE_DOWNSCALE)
    if centre is not None and rng.random() < 0.8:
        lo_x = max(0, int(centre[0] - cw + 8) // COARSE_STRIDE)
        hi_x = min((W - cw) // COARSE_STRIDE, int(centre[0] - 8) // COARSE_STRIDE)
        lo_y = max(0, int(centre[1] - ch + 8) // COARSE_STRIDE)
        hi_y = min((H - ch) // COARSE_STRIDE, int(centre[1] - 8) // COARSE_STRIDE)
        ox = int(rng.integers(lo_x, max(lo_x, hi_x) + 1)) * COARSE_STRIDE
        oy = int(rng.integers(lo_y, max(lo_y, hi_y) + 1)) * COARSE_STRIDE
    else:
        ox = int(rng.integers(0, (W - cw) // COARSE_STRIDE + 1)) * COARSE_STRIDE
        oy = int(rng.integers(0, (H - ch) // COARSE_STRIDE + 1)) * COARSE_STRIDE
    target = torch.zeros(1, gh, gw)
    if centre is not None:
        gx, gy = (centre[0] - ox) / COARSE_STRIDE, (centre[1] - oy) / COARSE_STRIDE
        ix, iy = int(math.floor(gx)), int(math.floor(gy))
        if 0 <= ix < gw and 0 <= iy < gh:
            yy, xx = torch.meshgrid(torch.arange(gh), torch.arange(gw), indexing="ij")
            g = torch.exp(-((xx - ix) ** 2 + (yy - iy) ** 2) / (2 * HEATMAP_SIGMA_CELLS**2))
            target[0] = g
            target[0, iy, ix] = 1.0
    return x[:, oy:oy + ch, ox:ox + cw], target


def refine_samples(rng, rgb, truth, setup, box, peaks, positives: int = 1):
    """Stage-2 patches (n, 96, 96, 3) uint8, labels (n,), box targets (n, 4) for one frame.

    ``positives`` > 1 adds positives around the true centre: alternately jittered by up to
    :data:`RECENTRED_JITTER_PX` (what the refinement pass sees) and by up to :data:`POSITIVE_JITTER_PX`.
    A UAV in view but mostly hidden (``box`` None, visible fraction below :data:`MIN_VISIBLE_FRACTION`) is
    "difficult" as in the evaluation: no positive, and no negative within :data:`NEGATIVE_MIN_DIST_PX` of it.
    """
    H, W = rgb.shape[:2]
    patches, labels, targets = [], [], []
    centre = None
    if box is not None:
        centre = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])
        c = centre + rng.uniform(-POSITIVE_JITTER_PX, POSITIVE_JITTER_PX, 2)
        if peaks:  # the stage-1 peak nearest to the UAV, as seen at inference
            near = min(peaks, key=lambda p: np.hypot(p[0] - centre[0], p[1] - centre[1]))
            if np.hypot(near[0] - centre[0], near[1] - centre[1]) <= POSITIVE_JITTER_PX and rng.random() < 0.7:
                c = np.array(near, dtype=float)
        cs = [c]
        for j in range(1, positives):
            r = RECENTRED_JITTER_PX if j % 2 else POSITIVE_JITTER_PX
            cs.append(centre + rng.uniform(-r, r, 2))
        for c in cs:
            c = np.round(c)
            patches.append(TwoStageDetector.patch_at(rgb, c[0], c[1]))
            labels.append(1.0)
            targets.append([(centre[0] - c[0]) / BOX_UNIT_PX, (centre[1] - c[1]) / BOX_UNIT_PX,
                            (box[2] - box[0]) / BOX_UNIT_PX, (box[3] - box[1]) / BOX_UNIT_PX])
    keep_off = centre  # no negative near the UAV, nor near a difficult one (neither a UAV to find nor background)
    if keep_off is None and truth.in_view:
        keep_off = np.array([truth.box_xywh[0] * W, truth.box_xywh[1] * H])
    negs = [p for p in peaks
            if keep_off is None or np.hypot(p[0] - keep_off[0], p[1] - keep_off[1]) > NEGATIVE_MIN_DIST_PX]
    negs = negs[:2]
    k = truth.frame_index
    for bird in setup.birds:
        bp = bird.position(k)
        if k >= bird.first_frame and 0 <= bp[0] < W and 0 <= bp[1] < H:
            negs.append(tuple(np.round(bp + rng.uniform(-6, 6, 2))))
    while len(negs) < 3:
        negs.append((float(rng.integers(0, W)), float(rng.integers(0, H))))
    for p in negs:
        if keep_off is not None and np.hypot(p[0] - keep_off[0], p[1] - keep_off[1]) <= NEGATIVE_MIN_DIST_PX:
            continue
        patches.append(TwoStageDetector.patch_at(rgb, p[0], p[1]))
        labels.append(0.0)
        targets.append([0.0, 0.0, 0.0, 0.0])
    return patches, labels, targets


@torch.no_grad()
def coarse_peaks(model: TwoStageDetector, rgb: np.ndarray, k: int = 4) -> list[tuple[float, float]]:
    """Centres [px] of the ``k`` best stage-1 peaks of a frame."""
    model.eval()
    logits = model.coarse(model.coarse_input(rgb))[0, 0]
    pooled = nn.functional.max_pool2d(logits[None, None], 3, 1, 1)[0, 0]
    peaks = torch.nonzero(logits == pooled)
    vals = logits[peaks[:, 0], peaks[:, 1]]
    order = torch.argsort(vals, descending=True)[:k]
    cell = COARSE_DOWNSCALE * COARSE_STRIDE
    return [((c + 0.5) * cell, (r + 0.5) * cell) for r, c in peaks[order].tolist()]


def train(cfg: TrainConfig, out: Path, resume: Path | None = None, scene_config: SceneConfig | None = None,
          progress: bool = True, checkpoint_every: int = 100, max_steps: int | None = None) -> dict:
    """Run the recipe; writes ``out`` (weights) and ``out.with_suffix('.ckpt')`` (resumable state).

    ``max_steps``: stop after that many steps of this call (the schedule still spans ``cfg.steps``), e.g.
    to split a run; ``resume`` continues from a checkpoint.
    """
    from tqdm import tqdm

    torch.set_num_threads(1)
    torch.manual_seed(cfg.seed)
    model = TwoStageDetector()
    if cfg.init:
        fresh = load_compatible(model, torch.load(cfg.init, map_location="cpu", weights_only=True))
        if fresh and progress:
            print(f"{cfg.init}: {len(fresh)} tensors not in the init weights keep their initialisation")
    if cfg.stage2_only and not cfg.init and resume is None:
        raise ValueError("stage2_only: expected init weights (a trained stage 1) or a checkpoint to resume")
    frozen = [model.coarse, *model.refine.features[:STAGE2_FROZEN_LAYERS]] if cfg.stage2_only else []
    for m in frozen:
        m.requires_grad_(False)
    opt = torch.optim.Adam([p for p in model.parameters() if p.requires_grad], lr=cfg.lr)
    warm = max(0, cfg.warmup_steps)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / warm if warm else 1.0)
        * 0.5 * (1 + math.cos(math.pi * min(s, cfg.steps) / cfg.steps)))
    start = 0
    ckpt_path = out.with_suffix(".ckpt")
    if resume is not None:
        state = torch.load(resume, map_location="cpu", weights_only=False)
        model.load_state_dict(state["model"])
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        start = int(state["step"])
    source = FrameSource(scene_config or SceneConfig.from_yaml(), cfg.seed_first, cfg.seed_last)
    bce = nn.BCEWithLogitsLoss()
    stop = cfg.steps if max_steps is None else min(cfg.steps, start + max_steps)
    bar = tqdm(range(start, stop), initial=start, total=cfg.steps, desc="train detector", disable=not progress)
    t0 = time.time()
    history = {}
    for step in bar:
        rng = np.random.default_rng((cfg.seed, step))
        frames = source.frames(rng, cfg.frames_per_step, hard_share=cfg.hard_share,
                               occluded_share=cfg.occluded_share)
        xs, ys, patches, labels, targets = [], [], [], [], []
        for rgb, truth, setup in frames:
            box = gt_box_px(truth, rgb.shape[1], rgb.shape[0])
            if not cfg.stage2_only:
                x, y = coarse_sample(rng, rgb, box)
                xs.append(x)
                ys.append(y)
            peaks = coarse_peaks(model, rgb) if (step >= HARD_MINING_START or cfg.init) else []
            p, lab, tgt = refine_samples(rng, rgb, truth, setup, box, peaks, positives=cfg.positives_per_frame)
            patches += p
            labels += lab
            targets += tgt
        model.train()
        for m in frozen:
            m.eval()  # frozen layers keep their BatchNorm statistics too
        if cfg.stage2_only:
            loss1 = torch.zeros(())
        else:
            loss1 = focal_loss(model.coarse(torch.stack(xs)), torch.stack(ys))
        px = torch.from_numpy(np.stack(patches)).permute(0, 3, 1, 2).float() / 255.0
        lab = torch.tensor(labels)
        tgt = torch.tensor(targets)
        dense = model.refine.forward_dense(px)
        score, box_pred = dense["score"], dense["box"]
        loss_s = bce(score, lab)
        pos = lab > 0.5
        loss = loss1 + loss_s
        loss_b = loss_dfl = loss_iou = torch.zeros(())
        if pos.any():
            loss_b = nn.functional.smooth_l1_loss(box_pred[pos], tgt[pos], beta=0.1)
            loss_dfl = edge_dfl_loss(dense["edge_logits"][pos], tgt[pos])
            loss_mask = nn.functional.binary_cross_entropy_with_logits(dense["mask_logits"][pos],
                                                                       box_mask_target(tgt[pos]))
            loss = loss + BOX_L1_WEIGHT * loss_b + EDGE_DFL_WEIGHT * loss_dfl + MASK_WEIGHT * loss_mask
            if step >= cfg.iou_loss_start:
                loss_iou = box_iou_loss(box_pred[pos], tgt[pos])
                loss = loss + BOX_IOU_WEIGHT * loss_iou
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        history = {"step": step + 1, "loss_coarse": loss1.item(), "loss_score": loss_s.item(),
                   "loss_box": loss_b.item(), "loss_dfl": loss_dfl.item(), "loss_iou": loss_iou.item()}
        bar.set_postfix(coarse=f"{history['loss_coarse']:.3f}", score=f"{history['loss_score']:.3f}",
                        box=f"{history['loss_box']:.3f}", dfl=f"{history['loss_dfl']:.3f}",
                        iou=f"{history['loss_iou']:.3f}")
        if (step + 1) % checkpoint_every == 0 or step + 1 == stop:
            out.parent.mkdir(parents=True, exist_ok=True)
            torch.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                        "step": step + 1, "config": cfg.__dict__}, ckpt_path)
            torch.save(model.state_dict(), out)
    history["wall_s"] = time.time() - t0
    return history


def average_weights(paths: list[Path]) -> dict:
    """Uniform average of detector weight files ("model soup", Wortsman et al. 2022): every floating-point
    tensor (BatchNorm statistics included) is the mean over ``paths``; integer ones (BatchNorm step counts)
    come from the first. Meant for runs fine-tuned from the same weights, which stay in one loss basin."""
    if len(paths) < 2:
        raise ValueError(f"average: expected at least 2 weight files, got {len(paths)}")
    states = [torch.load(p, map_location="cpu", weights_only=True) for p in paths]
    keys = set(states[0])
    for p, st in zip(paths[1:], states[1:]):
        if set(st) != keys or any(st[k].shape != states[0][k].shape for k in keys):
            raise ValueError(f"{p}: not the same detector layout as {paths[0]}")
    return {k: (sum(st[k] for st in states) / len(states) if v.dtype.is_floating_point else v)
            for k, v in states[0].items()}


def main(argv: list[str] | None = None) -> int:
    import sys

    args_in = list(sys.argv[1:] if argv is None else argv)
    if args_in[:1] == ["average"]:
        return _average_main(args_in[1:])
    if args_in[:1] == ["export-onnx"]:
        return _export_main(args_in[1:])
    finetune, refine = "--finetune" in args_in, "--refine" in args_in
    if finetune and refine:
        return cli.fail("ccisac-train-detector", "--finetune and --refine: expected one of them")
    defaults = (TrainConfig.finetune_from_yaml() if finetune else TrainConfig.refine_from_yaml() if refine
                else TrainConfig.from_yaml())
    ap = cli.ArgumentParser(prog="ccisac-train-detector", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("detector_weights.pt"), help="weights file to write")
    ap.add_argument("--finetune", action="store_true",
                    help="stage 2 of the recipe: defaults from the finetune_* keys of camera_node.yaml (needs --init)")
    ap.add_argument("--refine", action="store_true",
                    help="stage 2 only, stage 1 frozen: defaults from the refine_* keys of camera_node.yaml "
                         "(needs --init)")
    ap.add_argument("--init", default=defaults.init, help="weights (.pt) to start from (fine-tuning)")
    ap.add_argument("--steps", type=cli.number(1, integer=True), default=defaults.steps)
    ap.add_argument("--seed", type=cli.number(0, integer=True), default=defaults.seed)
    ap.add_argument("--frames-per-step", type=cli.number(1, integer=True), default=defaults.frames_per_step)
    ap.add_argument("--lr", type=cli.number(0.0, lo_open=True), default=defaults.lr)
    ap.add_argument("--positives-per-frame", type=cli.number(1, integer=True), default=defaults.positives_per_frame)
    ap.add_argument("--hard-share", type=cli.number(0.0, 1.0), default=defaults.hard_share)
    ap.add_argument("--iou-loss-start", type=cli.number(0, integer=True), default=defaults.iou_loss_start)
    ap.add_argument("--warmup-steps", type=cli.number(0, integer=True), default=defaults.warmup_steps)
    ap.add_argument("--seeds", default=f"{defaults.seed_first}:{defaults.seed_last}",
                    help="training scene seeds FIRST:LAST (inclusive; keep disjoint from the evaluation seeds)")
    ap.add_argument("--occlusion-rate", type=cli.number(0.0, 1.0), default=None,
                    help="training scenes: P(a flight has an occluder across the UAV's path) instead of "
                         "scene_node.yaml's occlusion_rate (more occluded frames to learn from)")
    ap.add_argument("--occluded-share", type=cli.number(0.0, 1.0), default=defaults.occluded_share,
                    help="share of the on-image frames of a flight with an occluder drawn at the occluder")
    ap.add_argument("--resume", type=cli.input_file, default=None, help="checkpoint (.ckpt) to continue from")
    ap.add_argument("--max-steps", type=cli.number(1, integer=True), default=None,
                    help="stop after this many steps of this call")
    ap.add_argument("--no-progress", action="store_true")
    args = ap.parse_args(args_in)
    if (args.finetune or args.refine) and not args.init and args.resume is None:
        flag = "--finetune" if args.finetune else "--refine"
        ap.error(f"{flag}: expected --init WEIGHTS (trained weights) or --resume CKPT")
    if args.init and not Path(args.init).is_file():
        ap.error(f"--init {args.init}: no such file")
    try:
        first, last = _parse_seeds(args.seeds)
    except ValueError as exc:
        ap.error(str(exc))
    cfg = TrainConfig(seed=args.seed, steps=args.steps, frames_per_step=args.frames_per_step, lr=args.lr,
                      seed_first=first, seed_last=last, init=str(args.init or ""),
                      positives_per_frame=args.positives_per_frame, hard_share=args.hard_share,
                      iou_loss_start=args.iou_loss_start, warmup_steps=args.warmup_steps,
                      stage2_only=defaults.stage2_only, occluded_share=args.occluded_share)
    if not 0.0 <= cfg.occluded_share <= 1.0:
        ap.error(f"--occluded-share: expected a share in [0, 1], got {cfg.occluded_share}")
    scene_config = None
    if args.occlusion_rate is not None:
        scene_config = SceneConfig.from_yaml(occlusion_rate=args.occlusion_rate)
    hist = train(cfg, args.out, resume=args.resume, progress=not args.no_progress, max_steps=args.max_steps,
                 scene_config=scene_config)
    print(f"wrote {args.out} after {hist.get('step')} steps ({hist.get('wall_s', 0):.0f} s)")
    return 0


def _average_main(argv: list[str]) -> int:
    ap = cli.ArgumentParser(prog="ccisac-train-detector average",
                                 description="write the uniform average of detector weight files (a model soup)")
    ap.add_argument("weights", type=cli.input_file, nargs="+",
                    help="weight files (.pt) fine-tuned from the same weights")
    ap.add_argument("--out", type=Path, required=True, help="weights file to write")
    args = ap.parse_args(argv)
    try:
        avg = average_weights(args.weights)
    except (ValueError, FileNotFoundError) as exc:
        ap.error(str(exc))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    torch.save(avg, args.out)
    print(f"wrote {args.out}: the average of {len(args.weights)} weight files")
    return 0


def _parse_seeds(text: str) -> tuple[int, int]:
    try:
        a, b = (int(v) for v in text.split(":"))
    except ValueError:
        raise ValueError(f"--seeds: expected FIRST:LAST (integers), got {text!r}") from None
    if a < 0 or b < a:
        raise ValueError(f"--seeds: expected 0 <= FIRST <= LAST, got {text!r}")
    return a, b


def _export_main(argv: list[str]) -> int:
    from .onnx_backend import export_onnx

    ap = cli.ArgumentParser(
        prog="ccisac-train-detector export-onnx",
        description="write the detector as one YOLO-format ONNX graph (detector/onnx_backend.py) for camera_node's "
                    "onnx backend and ccisac-eval-detector --onnx")
    ap.add_argument("--weights", type=cli.input_file, default=None, help="weights file (default: the shipped ones)")
    ap.add_argument("--out", type=cli.output_file, required=True, help="the .onnx file to write")
    ap.add_argument("--no-flips", action="store_true", help="the re-centred pass on the patch alone")
    args = ap.parse_args(argv)
    try:
        out = export_onnx(args.weights, args.out, flips=not args.no_flips)
    except (ValueError, FileNotFoundError, RuntimeError) as exc:
        ap.error(str(exc))
    print(f"wrote {out} ({out.stat().st_size / 1e6:.1f} MB): input frame (1, 3, 540, 960) RGB in [0, 1], "
          "output (1, 1, 6) = cx, cy, w, h [px], score, class score (yolov5 layout)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
