"""The learning modules of CC-ISAC (pure PyTorch, no rclpy): V2EDA, MMFE, their baselines and ablations.

* :mod:`.v2eda`: V2EDA (Sec. IV, Alg. 1) and its ablations (box only, concatenation, single-token CA).
* :mod:`.mmfe`: MMFE with GRIF fusion (Sec. V, Alg. 2-3).
* :mod:`.baselines`: Echo-only, MMFE w/o Fuse, the constant-velocity KF (Sec. VI-B; tuned ``kf.json`` or the
  authors' settings).
* :mod:`.vsi_uncertainty`: the predicted standard deviation of the VSI's error (beyond the paper).
* :mod:`.robust`: the :class:`~.robust.Predictor` the BS node and the offline tools call, with the
  inference robustness of Sec. V-B (echo imputation, Echo-only fallback).
* :mod:`.weights`: shipped weights (state dict + metadata JSON), loaded without network access.
* :mod:`.inference`: frozen TorchScript forms of the models for batch-1 latency.

This module is the registry: every trainable model by its CLI name (``ccisac-train NAME``).
"""

from __future__ import annotations

import torch

from ccisac_msgs_py.types import CROP_SIZE_PX

from ..model_names import ECHO_ONLY, MMFE_FUSIONS, MODEL_NAMES, V2EDA_VARIANTS
from ..model_names import V2EDA_NAMES as V2EDA_NAMES  # re-exported: the registry's names in one place
from .baselines import EchoOnly, EchoOnlyConfig
from .mmfe import ESI_FEATURES, MMFE, MMFEConfig
from .v2eda import V2EDA, V2EDAConfig

#: CLI name -> (model class, config class, fixed config fields); the names: ``ccisac_bs.model_names``.
MODELS = {
    **{name: (V2EDA, V2EDAConfig, {"variant": v}) for name, v in V2EDA_VARIANTS.items()},
    **{name: (MMFE, MMFEConfig, {"fusion": f}) for name, f in MMFE_FUSIONS.items()},
    ECHO_ONLY: (EchoOnly, EchoOnlyConfig, {}),
}


def _entry(name: str):
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"model name: expected one of {MODEL_NAMES}, got {name!r}") from None


def build_model(name: str, config: dict | None = None) -> torch.nn.Module:
    """A fresh model by CLI name; ``config`` overrides its config fields (the fixed ones win)."""
    cls, cfg_cls, fixed = _entry(name)
    return cls(cfg_cls(**{**(config or {}), **fixed}))


def example_inputs(name: str, batch: int = 1, seed: int = 0) -> tuple[torch.Tensor, ...]:
    """Random inputs of the right shapes for model ``name`` (tracing, FLOP counting, latency)."""
    cls, cfg_cls, fixed = _entry(name)
    g = torch.Generator().manual_seed(seed)
    if cls is V2EDA:
        box = torch.rand(batch, 4, generator=g) * 0.1 + torch.tensor([0.45, 0.45, 0.02, 0.02])
        if fixed["variant"] == "nocrop":
            return (box,)
        return box, torch.rand(batch, 3, CROP_SIZE_PX, CROP_SIZE_PX, generator=g)
    p = cfg_cls().history
    esi = torch.rand(batch, p, ESI_FEATURES, generator=g)
    if cls is EchoOnly:
        return (esi,)
    return torch.rand(batch, p, 2, generator=g), esi, torch.rand(batch, 2, generator=g)
