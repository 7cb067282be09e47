"""The tracked pass's stage 2 as one ONNX graph, run by onnxruntime or OpenCV DNN (docs/camera.md, "The full
detection off the critical path").

A tracked frame runs stage 2 (:class:`~.model.RefineNet`: backbone, score MLP, dense box head) on one
(1, 3, 96, 96) patch: in torch eager ~40 operator calls on maps of at most 96 x 96, ~2 ms of CPU of which the
convolutions are most and the per-call dispatch the rest. Exported once to ONNX (the batch-norm folded copy of
:meth:`~.model.TwoStageDetector.fold_tracked_pass`, its outputs the score logit and the box in
:data:`~.model.BOX_UNIT_PX`), the same graph runs in one runtime call, whose kernels are also faster on these
small maps: 0.65x the folded torch pass in onnxruntime (docs/camera.md). Outputs equal the folded torch pass to
float rounding (the score within 1e-5, the box within 1e-3 px: ``tests/camera/test_tracked_runtime.py``), as the
folded pass equals the unfolded one: the offline figures keep the unfolded torch pass bit for bit.

Runtimes (:data:`RUNTIMES`): ``onnxruntime`` (the faster: ``bench/detector_bench.py`` prints the per-call CPU of
each side by side) and ``opencv`` (OpenCV DNN, no dependency beyond OpenCV). Both on one thread, as camera_node.
The export is made in memory when the detector is built (no file to keep in step with the weights).

Written by hand because the two runtimes' Python APIs differ and only this pass is worth exporting: the full
detection's stage 1 is no faster in either (docs/perf.md section 8).
"""

from __future__ import annotations

import io
import warnings

import numpy as np
import torch
from torch import nn

from .model import PATCH_PX, RefineNet

#: The runtimes a tracked pass can run in (``torch`` = eager, no export).
RUNTIMES = ("torch", "onnxruntime", "opencv")
#: ONNX opset of the export (every operator of RefineNet's tracked pass is in it).
TRACKED_OPSET = 17


class _TrackedGraph(nn.Module):
    """The graph exported: patch (1, 3, 96, 96) in [0, 1] -> (score logit (1,), box (1, 4) [BOX_UNIT_PX])."""

    def __init__(self, refine: RefineNet):
        super().__init__()
        self.refine = refine

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        score, maps = self.refine.score_and_maps(x)
        return score, self.refine.dense_box(maps)["box"]


def export_tracked_graph(refine: RefineNet) -> bytes:
    """The ONNX bytes of stage 2's tracked pass (``refine`` in eval mode; the folded copy in practice)."""
    graph = _TrackedGraph(refine).eval()
    buf = io.BytesIO()
    example = torch.zeros(1, 3, PATCH_PX, PATCH_PX)
    with warnings.catch_warnings(), torch.inference_mode():
        warnings.simplefilter("ignore")  # the TorchScript exporter's tracer warns on max_over's Python loop bounds
        torch.onnx.export(graph, (example,), buf, opset_version=TRACKED_OPSET, dynamo=False,
                          input_names=["patch"], output_names=["score", "box"])
    return buf.getvalue()


class TrackedRuntime:
    """Stage 2 of the tracked pass in ``runtime`` (one of :data:`RUNTIMES` but ``torch``):
    ``runner(patch) -> (score logit float, box (4,) float32 [BOX_UNIT_PX])`` for a patch tensor (1, 3, 96, 96).
    """

    def __init__(self, refine: RefineNet, runtime: str):
        if runtime not in RUNTIMES[1:]:
            raise ValueError(f"tracked runtime {runtime!r}: expected one of {RUNTIMES[1:]}")
        self.runtime = runtime
        model = export_tracked_graph(refine)
        if runtime == "onnxruntime":
            try:
                import onnxruntime as ort
            except ImportError as exc:  # pragma: no cover - pinned in requirements.lock
                raise ValueError(f"tracked runtime 'onnxruntime': the package is not installed ({exc})") from None
            opts = ort.SessionOptions()
            opts.intra_op_num_threads = opts.inter_op_num_threads = 1
            opts.log_severity_level = 3  # errors only
            self._session = ort.InferenceSession(model, opts, providers=["CPUExecutionProvider"])
            self._run = self._run_ort
        else:
            import cv2

            self._net = cv2.dnn.readNetFromONNX(np.frombuffer(model, np.uint8))
            self._names = self._net.getUnconnectedOutLayersNames()
            self._run = self._run_cv2

    def _run_ort(self, x: np.ndarray):
        return self._session.run(None, {"patch": x})

    def _run_cv2(self, x: np.ndarray):
        self._net.setInput(x)
        out = dict(zip(self._names, self._net.forward(self._names)))
        return out["score"], out["box"]

    def __call__(self, patch: torch.Tensor) -> tuple[float, np.ndarray]:
        score, box = self._run(np.ascontiguousarray(patch.numpy(), dtype=np.float32))
        return float(np.asarray(score).reshape(-1)[0]), np.asarray(box, np.float32).reshape(4)
