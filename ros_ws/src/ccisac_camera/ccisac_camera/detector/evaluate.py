"""``ccisac-eval-detector``: the detector on unseen scene seeds, PASCAL-VOC style, with an impairment breakdown.

Protocol
    * Frames: for each seed in ``--seeds FIRST:LAST`` the global frames ``0, 11, 22, ...`` (``--frames`` of
      them; the stride 11 visits every flight phase and ~1 flight per 22 frames) of the default scenario.
    * Ground truth: the truth box when the UAV is in view with ``visible_fraction >= 0.3``; a UAV that is
      in view but more hidden than that is "difficult": a detection on it is neither TP nor FP.
    * One detection per frame (single target). TP: IoU >= 0.5 with the truth box. Recall, precision,
      false positives per frame and median IoU use the score threshold of ``camera_node.yaml``;
      median IoU is over the frames with a UAV to find (a miss counts as IoU 0).
      mAP@0.5 is the all-point interpolated average precision over every candidate (no threshold).
    * Breakdown: recall (and false positives per frame) per impairment category of the frame.
    * ``--track N`` evaluates camera_node's detect-then-track (:class:`~.infer.TrackedDetector`, full
      detection at least every N frames) instead of a full detection per frame. A track needs
      consecutive frames, so use it with ``--stride 1``, and compare with a ``--stride 1`` run without
      ``--track`` on the same frames. ``tracked_share`` is the share of frames answered by the track.
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import replace

import numpy as np

from ccisac_msgs_py import cli

from ..render import Renderer
from ..scene import Scene, SceneConfig, default_config_path, read_node_params
from .infer import Detector, TrackedDetector, iou
from .train import MIN_VISIBLE_FRACTION, _parse_seeds, gt_box_px

#: IoU for a true positive (PASCAL VOC, mAP@0.5).
IOU_TP = 0.5
#: Stride between evaluated frames of a seed.
FRAME_STRIDE = 11
#: A UAV narrower than this [px] counts as "small".
SMALL_BOX_PX = 10.0
#: Motion-blur streak [px] above which a frame counts as "motion_blur".
BLUR_STREAK_PX = 3.0
#: A bird closer than this to the UAV centre [px] is a "bird_near" distractor.
BIRD_NEAR_PX = 120.0
#: Bins of the extra breakdowns (frames with a UAV to find): the short box side [px], the visible fraction.
SHORT_SIDE_BINS_PX = (0.0, 6.0, 10.0, 20.0, 40.0, math.inf)
VISIBLE_BINS = (MIN_VISIBLE_FRACTION, 0.6, 0.9, 0.99, 1.0)


def _bin_label(value: float, edges, fmt: str = "{:g}") -> str:
    """``"lo-hi"`` of the bin [lo, hi) holding ``value`` (the last bin also holds its upper edge)."""
    for j, (lo, hi) in enumerate(zip(edges[:-1], edges[1:])):
        if lo <= value < hi or (j == len(edges) - 2 and value == hi):
            return f"{fmt.format(lo)}-{fmt.format(hi)}" if math.isfinite(hi) else f">={fmt.format(lo)}"
    return "other"


def frame_row(det, score: float, box, gt, difficult: bool, truth, width_px: int, height_px: int) -> dict:
    """The evaluation fields of one frame that :func:`summarise` counts: the detection ``det`` (normalised,
    eq. (9)), the raw candidate ``score``/``box`` [px] before thresholding, the ground-truth box ``gt`` [px] (None:
    no UAV to find) and whether the frame is ``difficult`` (then the candidate is matched to the truth's box)."""
    det_box = None
    if det.detected:
        det_box = ((det.x_c - det.w / 2) * width_px, (det.y_c - det.h / 2) * height_px,
                   (det.x_c + det.w / 2) * width_px, (det.y_c + det.h / 2) * height_px)
    ref = gt
    if ref is None and difficult:
        xc, yc, w, h = truth.box_xywh
        ref = ((xc - w / 2) * width_px, (yc - h / 2) * height_px, (xc + w / 2) * width_px, (yc + h / 2) * height_px)
    return {"gt": gt is not None, "difficult": bool(difficult), "score": score if box is not None else 0.0,
            "has_cand": box is not None, "cand_iou": iou(box, ref) if (box is not None and ref is not None) else 0.0,
            "det": det.detected, "det_iou": iou(det_box, gt) if (det_box and gt) else 0.0}


def average_precision(scores, is_tp, n_gt: int) -> float:
    """All-point interpolated AP (PASCAL VOC 2010+) of scored detections against ``n_gt`` objects."""
    if n_gt == 0:
        return float("nan")
    order = np.argsort(-np.asarray(scores, dtype=float), kind="stable")
    tp = np.asarray(is_tp, dtype=float)[order]
    ctp, cfp = np.cumsum(tp), np.cumsum(1.0 - tp)
    recall = ctp / n_gt
    precision = ctp / np.maximum(ctp + cfp, 1e-12)
    mrec = np.concatenate([[0.0], recall, [1.0]])
    mpre = np.concatenate([[0.0], precision, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    idx = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(np.sum((mrec[idx + 1] - mrec[idx]) * mpre[idx + 1]))


def frame_categories(truth, setup, camera, box) -> list[str]:
    """Impairment categories of a frame with a UAV to find."""
    cats = []
    W, H = camera.width_px, camera.height_px
    if box[0] <= 0.5 or box[1] <= 0.5 or box[2] >= W - 0.5 or box[3] >= H - 0.5:
        cats.append("edge")
    if setup.occluder_alpha is not None:
        x0, y0, x1, y1 = (int(math.floor(box[0])), int(math.floor(box[1])), int(math.ceil(box[2])),
                          int(math.ceil(box[3])))
        if setup.occluder_alpha[max(0, y0):y1, max(0, x0):x1].max(initial=0.0) > 0.05:
            cats.append("occluded")
    if box[2] - box[0] < SMALL_BOX_PX:
        cats.append("small")
    uv0, _ = camera.project(np.asarray(truth.position_enu_m))
    uv1, _ = camera.project(np.asarray(truth.position_enu_m) + 0.01 * np.asarray(truth.velocity_enu_mps))
    if np.hypot(*(uv1 - uv0)) / 0.01 * setup.sky.exposure_s >= BLUR_STREAK_PX:
        cats.append("motion_blur")
    c = np.array([(box[0] + box[2]) / 2, (box[1] + box[3]) / 2])
    for bird in setup.birds:
        if truth.frame_index >= bird.first_frame and np.hypot(*(bird.position(truth.frame_index) - c)) < BIRD_NEAR_PX:
            cats.append("bird_near")
            break
    return cats or ["clean"]


def _no_uav_category(truth, setup) -> list[str]:
    birds = any(truth.frame_index >= b.first_frame for b in setup.birds)
    return ["no_uav_bird"] if birds else ["no_uav"]


def evaluate(detector: Detector, seeds: range, frames_per_seed: int, scene_config: SceneConfig | None = None,
             progress: bool = False, stride: int = FRAME_STRIDE, track_full_every: int | None = None) -> dict:
    """Run the protocol; returns the metrics dict (the ``--json`` output).

    ``stride``: global frames ``0, stride, 2 stride, ...`` of each seed. ``track_full_every``: evaluate a
    :class:`TrackedDetector` with that ``full_every`` (one per seed, reset at every new flight) instead
    of one full detection per frame; adds ``tracked_share`` to the result.
    """
    from tqdm import tqdm

    base = scene_config or SceneConfig.from_yaml()
    rows = []
    total = len(seeds) * frames_per_seed
    bar = tqdm(total=total, desc="eval detector", disable=not progress)
    tracked = 0
    for seed in seeds:
        scene = Scene(replace(base, seed=seed))
        renderer = Renderer(scene, noise_seed=seed)
        cam = scene.camera
        tracker = None if track_full_every is None else TrackedDetector(detector, full_every=track_full_every)
        flight = -1
        for j in range(frames_per_seed):
            truth = scene.truth(j * stride)
            setup = scene.flight_setup(truth.flight_id)
            rgb = renderer.render(truth)
            if tracker is None:
                score, box = detector.detect_raw(rgb)
                det = detector.to_detection(score, box, rgb, truth.stamp_ns)[0]
            else:
                if truth.flight_id != flight:
                    tracker.reset()
                    flight = truth.flight_id
                det = tracker.detect(rgb, truth.stamp_ns)[0]
                score, box, mode = tracker.last_raw
                tracked += mode == "tracked"
            gt = gt_box_px(truth, cam.width_px, cam.height_px)
            difficult = truth.in_view and truth.visible_fraction < MIN_VISIBLE_FRACTION
            rows.append({
                **frame_row(det, score, box, gt, difficult, truth, cam.width_px, cam.height_px),
                "cats": frame_categories(truth, setup, cam, gt) if gt is not None else _no_uav_category(truth, setup),
                "short_px": min(gt[2] - gt[0], gt[3] - gt[1]) if gt is not None else None,
                "visible": float(truth.visible_fraction) if gt is not None else None,
            })
            bar.update(1)
    bar.close()
    res = summarise(rows)
    res["stride"] = int(stride)
    if track_full_every is not None:
        res["track_full_every"] = int(track_full_every)
        res["tracked_share"] = tracked / len(rows) if rows else float("nan")
    return res


def summarise(rows: list[dict]) -> dict:
    n_gt = sum(r["gt"] for r in rows)
    tp = sum(r["gt"] and r["det"] and r["det_iou"] >= IOU_TP for r in rows)
    fp = sum(r["det"] and not (r["gt"] and r["det_iou"] >= IOU_TP) and not r["difficult"] for r in rows)
    ious = [r["det_iou"] if r["det"] else 0.0 for r in rows if r["gt"]]
    scores, flags = [], []
    for r in rows:
        if not r["has_cand"] or (r["difficult"] and r["cand_iou"] >= IOU_TP):
            continue
        scores.append(r["score"])
        flags.append(r["gt"] and r["cand_iou"] >= IOU_TP)
    cats: dict[str, dict] = {}
    for r in rows:
        for c in r["cats"]:
            d = cats.setdefault(c, {"frames": 0, "tp": 0, "fp": 0})
            d["frames"] += 1
            d["tp"] += int(r["gt"] and r["det"] and r["det_iou"] >= IOU_TP)
            d["fp"] += int(r["det"] and not (r["gt"] and r["det_iou"] >= IOU_TP) and not r["difficult"])
    breakdown = {}
    for c, d in sorted(cats.items()):
        entry = {"frames": d["frames"], "fp_per_frame": d["fp"] / d["frames"]}
        if not c.startswith("no_uav"):
            entry["recall"] = d["tp"] / d["frames"]
        breakdown[c] = entry
    by_size, by_visible = {}, {}
    for r in rows:
        if not r["gt"] or r.get("short_px") is None:
            continue
        hit = int(r["det"] and r["det_iou"] >= IOU_TP)
        iou_r = r["det_iou"] if r["det"] else 0.0
        for table, label in ((by_size, _bin_label(r["short_px"], SHORT_SIDE_BINS_PX)),
                             (by_visible, _bin_label(r["visible"], VISIBLE_BINS))):
            d = table.setdefault(label, {"frames": 0, "tp": 0, "ious": []})
            d["frames"] += 1
            d["tp"] += hit
            d["ious"].append(iou_r)

    def _table(t):
        return {k: {"frames": d["frames"], "recall": d["tp"] / d["frames"], "median_iou": float(np.median(d["ious"]))}
                for k, d in sorted(t.items())}

    return {
        "frames": len(rows), "gt_frames": n_gt, "difficult_frames": sum(r["difficult"] for r in rows),
        "recall": tp / n_gt if n_gt else float("nan"),
        "precision": tp / (tp + fp) if tp + fp else float("nan"),
        "map50": average_precision(scores, flags, n_gt),
        "median_iou": float(np.median(ious)) if ious else float("nan"),
        "fp_per_frame": fp / len(rows) if rows else float("nan"),
        "breakdown": breakdown,
        "by_short_side_px": _table(by_size),
        "by_visible_fraction": _table(by_visible),
    }


def main(argv: list[str] | None = None) -> int:
    p = read_node_params(default_config_path("camera_node.yaml"), "camera_node")
    ap = cli.ArgumentParser(prog="ccisac-eval-detector", description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", default=f"{p.get('eval_seed_first', 9000)}:{p.get('eval_seed_last', 9009)}",
                    help="evaluation scene seeds FIRST:LAST (inclusive), unseen in training")
    ap.add_argument("--frames", type=int, default=int(p.get("eval_frames", 200)), help="frames per seed")
    ap.add_argument("--weights", type=cli.input_file, default=p.get("weights") or None,
                    help="weights file (default: the shipped ones)")
    ap.add_argument("--score-threshold", type=cli.number(0.0, 1.0), default=float(p.get("score_threshold", 0.5)))
    ap.add_argument("--stride", type=int, default=FRAME_STRIDE, help="frames between evaluated frames of a seed")
    ap.add_argument("--track", type=int, default=None, metavar="N",
                    help="evaluate detect-then-track with a full detection at least every N frames (use --stride 1)")
    ap.add_argument("--no-flips", action="store_true",
                    help="ablation: the re-centred pass on the patch alone, scored by the first pass "
                         "(the detector before the flip-averaged pass)")
    ap.add_argument("--onnx", type=cli.input_file, default=None, metavar="FILE",
                    help="evaluate a YOLO-format ONNX detector through OpenCV DNN instead (detector/onnx_backend.py; "
                         "ours: ccisac-train-detector export-onnx); its input size, layout and class are camera_node's "
                         "onnx.* parameters")
    ap.add_argument("--json", action="store_true", help="print the metrics as JSON")
    args = ap.parse_args(argv)
    try:
        first, last = _parse_seeds(args.seeds)
    except ValueError as exc:
        ap.error(str(exc))
    if args.frames < 1:
        ap.error(f"--frames: expected >= 1, got {args.frames}")
    if args.stride < 1:
        ap.error(f"--stride: expected >= 1 frames, got {args.stride}")
    if args.track is not None and args.track < 1:
        ap.error(f"--track: expected >= 1 frames, got {args.track}")
    import torch

    torch.set_num_threads(1)
    if args.onnx is not None:
        if args.track not in (None, 1) or args.no_flips or args.weights:
            ap.error("--onnx: not with --track N > 1, --no-flips or --weights (they set up the torch model)")
        from .onnx_backend import OnnxDetector

        try:
            det = OnnxDetector.from_params({**p, "onnx.model": args.onnx}, args.score_threshold)
        except (ValueError, FileNotFoundError) as exc:
            ap.error(f"--onnx: {exc}")
    else:
        try:
            det = Detector(args.weights, score_threshold=args.score_threshold, flips=not args.no_flips)
        except (ValueError, FileNotFoundError) as exc:  # missing, or not this detector's weights
            ap.error(f"--weights: {exc}")
    res = evaluate(det, range(first, last + 1), args.frames, progress=not args.json and sys.stderr.isatty(),
                   stride=args.stride, track_full_every=args.track)
    res["seeds"] = f"{first}:{last}"
    res["backend"] = "onnx" if args.onnx is not None else "torch"
    res["flips"] = getattr(det, "flips", None)
    if args.json:
        print(json.dumps(res, indent=2))
        return 0
    print(f"seeds {first}:{last}, {res['frames']} frames ({res['gt_frames']} with a UAV to find, "
          f"{res['difficult_frames']} difficult)")
    print(f"recall@0.5 {res['recall']:.4f}  precision@0.5 {res['precision']:.4f}  mAP@0.5 {res['map50']:.4f}  "
          f"median IoU {res['median_iou']:.3f}  FP/frame {res['fp_per_frame']:.4f}")
    if "tracked_share" in res:
        print(f"detect-then-track (full detection at least every {res['track_full_every']} frames): "
              f"{res['tracked_share']:.1%} of the frames answered by the track")
    print(f"{'category':<14}{'frames':>8}{'recall':>10}{'FP/frame':>10}")
    for c, d in res["breakdown"].items():
        rec = f"{d['recall']:.4f}" if "recall" in d else "-"
        print(f"{c:<14}{d['frames']:>8}{rec:>10}{d['fp_per_frame']:>10.4f}")
    for name, key in (("short side px", "by_short_side_px"), ("visible", "by_visible_fraction")):
        print(f"{name:<14}{'frames':>8}{'recall':>10}{'med IoU':>10}")
        for c, d in res[key].items():
            print(f"{c:<14}{d['frames']:>8}{d['recall']:>10.4f}{d['median_iou']:>10.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
