"""The two-stage detector's networks exported to ONNX and run by onnxruntime (camera_node ``runtime``; docs/camera.md,
"The detector in onnxruntime").

In torch eager, stage 2 (:class:`~.model.RefineNet`: backbone, score MLP, dense box head) on one (1, 3, 96, 96)
patch is ~40 operator calls on maps of at most 96 x 96, ~2 ms of CPU, of which the convolutions are most and the
per-call dispatch the rest; a full detection runs it on the :data:`~.model.TOP_K` candidates, on the winner and
on the re-centred patch's four flips, after stage 1 (:class:`~.model.CoarseNet`) on the downscaled frame.
Exported once to ONNX, each network runs as one onnxruntime call (one thread, as camera_node): stage 1, the
candidates' scores and the tracked pass cost less there, the 4-flip pass about the same (docs/camera.md,
docs/perf.md section 8). Three graphs, all from the batch-norm folded copy of stage 2
(:meth:`~.model.TwoStageDetector.fold_tracked_pass`) and stage 1 as it is:

* ``coarse``: the stage-1 input (1, 3, H', W') -> the logit map (1, 1, H' / 8, W' / 8) ((1, 3, 272, 480) for the
  camera's 960 x 540 frames);
* ``scores``: patches (B, 3, 96, 96) in [0, 1] -> score logits (B,) (backbone and MLP: the ranking of candidates);
* ``refine``: patches (B, 3, 96, 96) -> score logits (B,) and boxes (B, 4) [:data:`~.model.BOX_UNIT_PX`].

Outputs equal the torch passes to float rounding (``tests/camera/test_exported_detector.py``: scores within 1e-5,
boxes within 1e-3 px), as the folded pass equals the unfolded one; the offline figures keep the unfolded torch
detector bit for bit (camera_node.yaml's ``runtime: torch``). The export is made in memory when the detector is
built (no file to keep in step with the weights).

Written by hand because onnxruntime's session API is what runs the graphs and torch's exporter what makes them;
this module only joins the two with the shapes above.
"""

from __future__ import annotations

import io
import warnings

import numpy as np
import torch
from torch import nn

from .model import COARSE_INPUT_HW, PATCH_PX, CoarseNet, RefineNet

#: The runtimes of the detector's networks (``torch`` = eager, no export).
RUNTIMES = ("torch", "onnxruntime")
#: ONNX opset of the export (every operator of the two stages is in it).
EXPORT_OPSET = 17


class _Scores(nn.Module):
    def __init__(self, refine: RefineNet):
        super().__init__()
        self.refine = refine

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.refine.score_and_maps(x)[0]


class _Refine(nn.Module):
    def __init__(self, refine: RefineNet):
        super().__init__()
        self.refine = refine

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        score, maps = self.refine.score_and_maps(x)
        return score, self.refine.dense_box(maps)["box"]


def export_graph(module: nn.Module, example: torch.Tensor, outputs: list[str], dynamic: dict[int, str]) -> bytes:
    """The ONNX bytes of ``module`` (eval mode) on inputs shaped like ``example``; ``dynamic``: the axes of the
    input and of every output left free (axis -> name)."""
    buf = io.BytesIO()
    axes = {name: dict(dynamic) for name in ["x", *outputs]}
    with warnings.catch_warnings(), torch.inference_mode():
        warnings.simplefilter("ignore")  # the TorchScript exporter's tracer warns on max_over's Python loop bounds
        torch.onnx.export(module.eval(), (example,), buf, opset_version=EXPORT_OPSET, dynamo=False,
                          input_names=["x"], output_names=outputs, dynamic_axes=axes)
    return buf.getvalue()


class ExportedDetector:
    """Stage 1 (``coarse``) and the folded stage 2 (``refine``) in onnxruntime, one thread: :meth:`coarse`,
    :meth:`scores`, :meth:`refine` (module docstring for the shapes)."""

    runtime = "onnxruntime"

    def __init__(self, coarse: CoarseNet, refine: RefineNet):
        try:
            import onnxruntime as ort
        except ImportError as exc:  # pragma: no cover - pinned in requirements.lock
            raise ValueError(f"detector runtime 'onnxruntime': the package is not installed ({exc})") from None
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = 1
        opts.log_severity_level = 3  # errors only
        patch = torch.zeros(1, 3, PATCH_PX, PATCH_PX)
        graphs = {"coarse": export_graph(coarse, torch.zeros(1, 3, *COARSE_INPUT_HW), ["logits"],
                                         {2: "height", 3: "width"}),  # any frame size, as the torch stage 1
                  "scores": export_graph(_Scores(refine), patch, ["score"], {0: "batch"}),
                  "refine": export_graph(_Refine(refine), patch, ["score", "box"], {0: "batch"})}
        self._sessions = {k: ort.InferenceSession(g, opts, providers=["CPUExecutionProvider"])
                          for k, g in graphs.items()}

    def coarse(self, x: np.ndarray) -> np.ndarray:
        """Stage-1 input (1, 3, H', W') float32 (``TwoStageDetector.coarse_input``; (1, 3, 272, 480) for the camera's
        960 x 540) -> logits (1, 1, H' / 8, W' / 8)."""
        return self._sessions["coarse"].run(None, {"x": x})[0]

    def scores(self, x: np.ndarray) -> np.ndarray:
        """Patches (B, 3, 96, 96) float32 in [0, 1] -> score logits (B,)."""
        return self._sessions["scores"].run(None, {"x": x})[0]

    def refine(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Patches (B, 3, 96, 96) float32 in [0, 1] -> (score logits (B,), boxes (B, 4) [BOX_UNIT_PX])."""
        return tuple(self._sessions["refine"].run(None, {"x": x}))
