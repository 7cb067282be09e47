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
