"""Batch-1 inference forms of the models: ``torch.jit.trace`` + ``torch.jit.freeze``.

Why: at batch 1 these models are tiny (about 10^4 parameters) and eager PyTorch spends most of a
call in Python dispatch (module calls, shape checks). Tracing records the tensor program once and
freezing inlines the weights and folds BatchNorm into the convolutions, which removes that overhead
(MMFE about 0.2 -> 0.09 ms here). The traced program is specialised to the input shapes of the example
(batch size included); the tests check that it matches the eager model. torch 2.13 marks
``torch.jit`` deprecated in favour of ``torch.compile``/``torch.export``, whose compiled batch-1 calls
are not faster here and need a compiler toolchain; the deprecation warning is silenced here.
"""

from __future__ import annotations

import warnings

import torch

from . import example_inputs


def freeze_for_inference(model: torch.nn.Module, name: str, batch: int = 1) -> torch.jit.ScriptModule:
    """The frozen TorchScript form of ``model`` (registry name ``name``) for inputs of ``batch``."""
    model = model.eval()
    with torch.inference_mode(False), torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        traced = torch.jit.trace(model, example_inputs(name, batch=batch), check_trace=False)
        return torch.jit.freeze(traced)


class FrozenV2EDA:
    """V2EDA for one detection at a time (the live v2eda_node): the frozen batch-1 program of
    :func:`freeze_for_inference` behind the same ``predict_angles`` as :meth:`V2EDA.predict_angles`.

    ``box`` (1, 4) normalised [x_c, y_c, w, h], ``crop`` (1, 64, 64, 3) uint8 (ignored by the box-only
    ablation) -> ``(theta, phi)`` [rad], arrays of shape (1,), eqs. (26)-(27).
    """

    def __init__(self, model: torch.nn.Module, name: str):
        from ccisac_msgs_py import frames

        self.uses_crop = model.config.variant != "nocrop"
        self.window = frames.FOV_WINDOW
        self._fn = freeze_for_inference(model, name, batch=1)

    def predict_angles(self, box, crop=None):
        from ccisac_msgs_py import frames

        from .v2eda import as_tensors

        b, c = as_tensors(box, crop if self.uses_crop else None)
        if b.shape[0] != 1:
            raise ValueError(f"FrozenV2EDA: expected one box (batch 1), got {b.shape[0]}")
        with torch.inference_mode():
            out = (self._fn(b, c) if self.uses_crop else self._fn(b)).numpy()
        return frames.denormalise_angles(out[:, 0], out[:, 1], self.window)
