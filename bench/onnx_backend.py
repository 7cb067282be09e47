#!/usr/bin/env python3
"""Full detection per frame, torch vs the OpenCV-DNN backend on our exported model, side by side.

    python bench/onnx_backend.py [--frames N] [--rounds R]

Exports the shipped weights to a temporary ONNX file, renders N frames of held-out seed 9000 with the
UAV in view, and times ``Detector.detect_raw`` (torch) and ``OnnxDetector.detect_raw`` (OpenCV DNN)
alternately on the same frames, one thread each (as camera_node), after a warm-up. Prints the median
and p90 [ms] of each, their ratio, and the largest box difference [px] between the two.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    import cv2
    import torch

    from ccisac_camera.detector.infer import Detector
    from ccisac_camera.detector.onnx_backend import OnnxDetector, export_onnx
    from ccisac_camera.render import Renderer
    from ccisac_camera.scene import Scene, SceneConfig

    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    scene = Scene(SceneConfig(seed=9000))
    renderer = Renderer(scene, noise_seed=9000)
    ks = [k for k in range(0, 6000, 7) if scene.truth(k).in_view][: args.frames]
    frames = [renderer.render(scene.truth(k)) for k in ks]
    with tempfile.TemporaryDirectory() as tmp:
        ref = Detector()
        onnx = OnnxDetector(export_onnx(None, Path(tmp) / "detector.onnx"))
        for f in frames[:3]:  # warm-up
            ref.detect_raw(f), onnx.detect_raw(f)
        times: dict[str, list[float]] = {"torch": [], "opencv-dnn": []}
        diff = 0.0
        for _ in range(args.rounds):
            for f in frames:
                t0 = time.perf_counter()
                _, b_ref = ref.detect_raw(f)
                t1 = time.perf_counter()
                _, b_onnx = onnx.detect_raw(f)
                t2 = time.perf_counter()
                times["torch"].append((t1 - t0) * 1e3)
                times["opencv-dnn"].append((t2 - t1) * 1e3)
                if b_ref is not None and b_onnx is not None:
                    diff = max(diff, float(np.abs(np.subtract(b_ref, b_onnx)).max()))
    med = {k: float(np.median(v)) for k, v in times.items()}
    for k, v in times.items():
        print(f"{k:<11} median {med[k]:6.2f} ms  p90 {np.percentile(v, 90):6.2f} ms  ({len(v)} calls)")
    print(f"opencv-dnn / torch: {med['opencv-dnn'] / med['torch']:.2f}x; largest box difference {diff:.2e} px")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
