"""``ccisac-contact-sheet --out FILE.png``: rendered frames with the truth box and the detector's box.

Each tile is a frame of the scenario at half size with the truth box (green) and the detection (orange,
with its score; "no detection" written when there is none), plus a 3x zoom of the UAV's neighbourhood in
the corner (the UAV is only ~6..70 px wide). Frames are picked where the UAV is on the image, spread over
flights, plus a few without it.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from ccisac_msgs_py import cli

from .render import Renderer
from .scene import Scene, SceneConfig

GREEN = (40, 220, 40)
ORANGE = (255, 140, 0)
#: Side of the zoom inset [px of the frame] and its magnification.
ZOOM_SRC_PX = 64
ZOOM_FACTOR = 3


def pick_frames(scene: Scene, n: int, stride: int = 173, max_scan: int = 100000) -> list[int]:
    """``n`` frame indices, ~5/6 of them with the UAV in view, spread with ``stride``."""
    want_in = n - max(1, n // 6)
    inside, outside = [], []
    for k in range(0, max_scan, stride):
        t = scene.truth(k)
        (inside if t.in_view and t.visible_fraction > 0.3 else outside).append(k)
        if len(inside) >= want_in and len(outside) >= n - want_in:
            break
    return sorted(inside[:want_in] + outside[: n - want_in])


def _px(box, w: int, h: int) -> tuple[int, int, int, int]:
    xc, yc, bw, bh = box
    return (int(round((xc - bw / 2) * w)), int(round((yc - bh / 2) * h)),
            int(round((xc + bw / 2) * w)), int(round((yc + bh / 2) * h)))


def draw_tile(rgb: np.ndarray, truth, det) -> np.ndarray:
    """One half-size tile: boxes, score, a zoom inset of the UAV with 1-px boxes."""
    h, w = rgb.shape[:2]
    tile = rgb.copy()
    boxes = []
    if truth.in_view:
        boxes.append((_px(truth.box_xywh, w, h), GREEN))
    if det.detected:
        boxes.append((_px(det.box_xywh, w, h), ORANGE))
    for (x0, y0, x1, y1), col in boxes:
        pad = 3 if col == GREEN else 6
        cv2.rectangle(tile, (x0 - pad, y0 - pad), (x1 + pad, y1 + pad), col, 2)
    if det.detected:
        x0, y0 = _px(det.box_xywh, w, h)[:2]
        cv2.putText(tile, f"{det.score:.2f}", (x0, max(12, y0 - 10)), cv2.FONT_HERSHEY_SIMPLEX, 0.7, ORANGE, 2)
    else:
        cv2.putText(tile, "no detection", (10, h - 16), cv2.FONT_HERSHEY_SIMPLEX, 0.9, ORANGE, 2)
    small = cv2.resize(tile, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    if boxes:
        (x0, y0, x1, y1), _ = boxes[0]
        half = ZOOM_SRC_PX // 2
        cx, cy = min(max((x0 + x1) // 2, half), w - half), min(max((y0 + y1) // 2, half), h - half)
        zoom = cv2.resize(rgb[cy - half:cy + half, cx - half:cx + half], None, fx=ZOOM_FACTOR, fy=ZOOM_FACTOR,
                          interpolation=cv2.INTER_NEAREST)
        ox, oy = cx - half, cy - half
        for (bx0, by0, bx1, by1), col in boxes:
            cv2.rectangle(zoom, ((bx0 - ox) * ZOOM_FACTOR, (by0 - oy) * ZOOM_FACTOR),
                          ((bx1 - ox) * ZOOM_FACTOR - 1, (by1 - oy) * ZOOM_FACTOR - 1), col, 1)
        zs = min(zoom.shape[0], small.shape[0] // 2)
        small[:zs, -zs:] = cv2.resize(zoom, (zs, zs), interpolation=cv2.INTER_AREA)
        cv2.rectangle(small, (small.shape[1] - zs, 0), (small.shape[1] - 1, zs - 1), (255, 255, 255), 1)
    label = f"flight {truth.flight_id} frame {truth.frame_index}  vis {truth.visible_fraction:.2f}"
    cv2.putText(small, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
    return small


def make_sheet(seed: int, n: int, cols: int, weights: str | None = None, score_threshold: float = 0.5) -> np.ndarray:
    from .detector.infer import Detector

    scene = Scene(replace(SceneConfig.from_yaml(), seed=seed))
    renderer = Renderer(scene, noise_seed=seed)
    det = Detector(weights, score_threshold=score_threshold)
    tiles = []
    for k in pick_frames(scene, n):
        truth = scene.truth(k)
        rgb = renderer.render(truth)
        d, _ = det.detect(rgb, truth.stamp_ns)
        tiles.append(draw_tile(rgb, truth, d))
    while len(tiles) % cols:
        tiles.append(np.zeros_like(tiles[0]))
    rows = [np.hstack(tiles[i:i + cols]) for i in range(0, len(tiles), cols)]
    return np.vstack(rows)


def main(argv: list[str] | None = None) -> int:
    ap = cli.ArgumentParser(prog="ccisac-contact-sheet", description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=cli.output_file, required=True, help="PNG file to write")
    ap.add_argument("--seed", type=cli.number(0, integer=True), default=9000,
                    help="scene seed (default: the first evaluation seed)")
    ap.add_argument("--frames", type=cli.number(1, integer=True), default=12)
    ap.add_argument("--cols", type=cli.number(1, integer=True), default=3)
    ap.add_argument("--weights", type=cli.input_file, default=None, help="detector weights (default: the shipped ones)")
    args = ap.parse_args(argv)
    try:
        sheet = make_sheet(args.seed, args.frames, args.cols, args.weights)
    except (FileNotFoundError, ValueError) as exc:  # weights missing or not this detector's
        ap.error(f"--weights: {exc}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(args.out), cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR)):
        ap.error(f"--out {args.out}: could not write a PNG there (expected a .png path)")
    print(f"wrote {args.out} ({sheet.shape[1]}x{sheet.shape[0]})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
