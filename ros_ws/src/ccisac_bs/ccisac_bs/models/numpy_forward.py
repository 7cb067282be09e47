"""Batch-1 numpy forward passes of the tracking predictors: MMFE, MMFE w/o Fuse, Echo-only.

Why: at batch 1 these models are a handful of (6 x 16)-sized products, and even the frozen TorchScript program
of :mod:`.inference` spends most of a call in dispatch (~0.1-0.6 ms per call on the 2-core VM, the predictor
stage of the offline closed loop: docs/perf.md section 7). The same arithmetic as numpy float32 operations on
the weights of the eager model costs a few tens of microseconds. Torch stays the training and the batch path.

What is computed (:mod:`.mmfe` and :mod:`.baselines` name the layers; shapes for one window, ``P`` steps):

* the relative inputs (``mmfe.relative_inputs``): angles minus the newest echo's, times ``RELATIVE_SCALE``;
* MMFE's fusion (``mmfe.GRIF`` or the mean rule) into the tokens ``[a_f, b_f, a_e, b_e, v_e, d_e]`` (P, 6);
* ``mmfe.TemporalEncoder``: embedding + positional encoding, one pre-norm ``nn.TransformerEncoderLayer``
  (LayerNorm, multi-head self-attention with the packed in-projection, out-projection, residual; LayerNorm,
  ReLU feed-forward, residual), the mean over the P tokens -> (l_his,);
* the head (Linear, ReLU, Linear) on ``[f_now, f_his]`` (MMFE) or ``f_his`` (Echo-only) and
  ``mmfe.angle_output`` (sigmoid, or the relative form around the clamped newest echo).

Equal to the TorchScript output to float32 rounding (the same operations in float32, summed in another order;
tests/models/test_numpy_forward.py: random and real inputs of every shipped predictor).
"""

from __future__ import annotations

import math

import numpy as np
import torch

from .baselines import EchoOnly
from .mmfe import GRIF_EPS, LOGIT_CLAMP, MMFE, RELATIVE_SCALE

_F32 = np.float32


def _arr(t: torch.Tensor) -> np.ndarray:
    """A read-only float32 copy of a parameter tensor."""
    a = t.detach().cpu().numpy().astype(_F32, copy=True)
    a.flags.writeable = False
    return a


#: Lower clamp of a sigmoid's argument: exp(80) stays below float32's maximum (3.4e38); sigmoid(-80) ~ 2e-35.
_SIGMOID_FLOOR = _F32(-80.0)


def _sigmoid(x: np.ndarray) -> np.ndarray:
    """``1 / (1 + exp(-x))`` (the argument clamped at -80: no overflow)."""
    return _F32(1.0) / (_F32(1.0) + np.exp(-np.maximum(x, _SIGMOID_FLOOR)))


def _mean_last(x: np.ndarray) -> np.ndarray:
    """``x.mean(axis=-1, keepdims=True)`` (the same sum and division, without np.mean's Python wrapper)."""
    return np.add.reduce(x, axis=-1, keepdims=True) / _F32(x.shape[-1])


class _Encoder:
    """``mmfe.TemporalEncoder`` (pre-norm encoder layer, ReLU, no dropout at inference) on one (P, n_features)
    token array -> (l_his,) float32."""

    def __init__(self, enc: torch.nn.Module):
        layer = enc.layer
        if not getattr(layer, "norm_first", False):
            raise ValueError("numpy forward: expected a pre-norm (norm_first) encoder layer")
        if getattr(layer, "activation", None) is not torch.nn.functional.relu:
            raise ValueError(f"numpy forward: expected a ReLU feed-forward, got {layer.activation!r}")
        attn = layer.self_attn
        self.d = int(attn.embed_dim)
        self.heads = int(attn.num_heads)
        self.hd = self.d // self.heads
        self.w_emb_t = np.ascontiguousarray(_arr(enc.embedding.weight).T)
        self.b_emb = _arr(enc.embedding.bias)
        self.pos = _arr(enc.positional)[0]  # (P, d)
        self.w_in_t = np.ascontiguousarray(_arr(attn.in_proj_weight).T)  # (d, 3d)
        self.b_in = _arr(attn.in_proj_bias)
        self.w_out_t = np.ascontiguousarray(_arr(attn.out_proj.weight).T)
        self.b_out = _arr(attn.out_proj.bias)
        self.w1_t, self.b1 = np.ascontiguousarray(_arr(layer.linear1.weight).T), _arr(layer.linear1.bias)
        self.w2_t, self.b2 = np.ascontiguousarray(_arr(layer.linear2.weight).T), _arr(layer.linear2.bias)
        self.n1 = (_arr(layer.norm1.weight), _arr(layer.norm1.bias), _F32(layer.norm1.eps))
        self.n2 = (_arr(layer.norm2.weight), _arr(layer.norm2.bias), _F32(layer.norm2.eps))
        self.scale = _F32(1.0 / math.sqrt(self.hd))

    @staticmethod
    def _norm(x: np.ndarray, params) -> np.ndarray:
        w, b, eps = params
        c = x - _mean_last(x)
        return c / np.sqrt(_mean_last(c * c) + eps) * w + b

    def __call__(self, tokens: np.ndarray) -> np.ndarray:
        x = tokens @ self.w_emb_t + self.b_emb + self.pos  # (P, d)
        p, d, h, hd = x.shape[0], self.d, self.heads, self.hd
        qkv = self._norm(x, self.n1) @ self.w_in_t + self.b_in  # (P, 3d)
        q = (qkv[:, :d] * self.scale).reshape(p, h, hd).transpose(1, 0, 2)  # (h, P, hd)
        k = qkv[:, d:2 * d].reshape(p, h, hd).transpose(1, 2, 0)  # (h, hd, P)
        v = qkv[:, 2 * d:].reshape(p, h, hd).transpose(1, 0, 2)  # (h, P, hd)
        s = q @ k  # (h, P, P)
        s = np.exp(s - s.max(axis=-1, keepdims=True))
        att = (s / s.sum(axis=-1, keepdims=True)) @ v  # (h, P, hd)
        x = x + (att.transpose(1, 0, 2).reshape(p, d) @ self.w_out_t + self.b_out)
        ff = np.maximum(self._norm(x, self.n2) @ self.w1_t + self.b1, _F32(0.0)) @ self.w2_t + self.b2
        return np.add.reduce(x + ff, axis=0) / _F32(p)  # the mean over the P tokens


class _Head:
    """Linear, ReLU, Linear of the output MLP -> (2,)."""

    def __init__(self, head: torch.nn.Sequential):
        if not (len(head) == 3 and isinstance(head[1], torch.nn.ReLU)):
            raise ValueError(f"numpy forward: expected a Linear-ReLU-Linear head, got {head}")
        self.w1_t, self.b1 = np.ascontiguousarray(_arr(head[0].weight).T), _arr(head[0].bias)
        self.w2_t, self.b2 = np.ascontiguousarray(_arr(head[2].weight).T), _arr(head[2].bias)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return np.maximum(x @ self.w1_t + self.b1, _F32(0.0)) @ self.w2_t + self.b2


def _angle_output(out: np.ndarray, ref: np.ndarray | None) -> np.ndarray:
    """``mmfe.angle_output`` of one window: (2,) -> (2,) in [0, 1]."""
    if ref is None:
        return _sigmoid(out)
    r = np.minimum(np.maximum(ref, _F32(LOGIT_CLAMP)), _F32(1.0 - LOGIT_CLAMP))
    one_minus = _F32(1.0) - r
    return _sigmoid(np.log(r / one_minus) + out / (_F32(RELATIVE_SCALE) * r * one_minus))


def _relative_esi(eh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``mmfe.relative_inputs`` of one echo history (P, 4): the newest echo's angles ``ref`` (2,) and the history
    with its angles taken relative to them, times ``RELATIVE_SCALE``."""
    ref = eh[-1, :2]
    return ref, np.concatenate([(eh[:, :2] - ref) * _F32(RELATIVE_SCALE), eh[:, 2:]], axis=1)


class NumpyMMFE:
    """MMFE (or MMFE w/o Fuse) for one window: ``(vsi_hist, esi_hist, vsi_now)`` of shapes (1, P, 2), (1, P, 4),
    (1, 2) in model units (float32) -> normalised ``(a, b)`` (1, 2) float32, as ``MMFE.forward``."""

    def __init__(self, model: MMFE):
        c = model.config
        self.history, self.residual, self.fusion = c.history, c.residual, c.fusion
        if c.fusion == "grif":
            self.g_theta = (_arr(model.grif_theta.gate.weight), _arr(model.grif_theta.gate.bias))
            self.g_phi = (_arr(model.grif_phi.gate.weight), _arr(model.grif_phi.gate.bias))
        self.encoder = _Encoder(model.encoder)
        self.w_now_t = np.ascontiguousarray(_arr(model.now_embedding.weight).T)  # (2, l_now)
        self.head = _Head(model.head)

    @staticmethod
    def _grif(gate, v: np.ndarray, e: np.ndarray) -> np.ndarray:
        """``mmfe.GRIF.forward`` on (P,) arrays."""
        w, b = gate
        wt = _sigmoid(v[:, None] * w[:, 0] + e[:, None] * w[:, 1] + b)  # (P, 2): Linear(2, 2) on [v, e]
        return (wt[:, 0] * v + wt[:, 1] * e) / (wt[:, 0] + wt[:, 1] + _F32(GRIF_EPS))

    def __call__(self, vsi_hist: np.ndarray, esi_hist: np.ndarray, vsi_now: np.ndarray) -> np.ndarray:
        p = self.history
        vsi_hist, esi_hist = np.asarray(vsi_hist, _F32), np.asarray(esi_hist, _F32)
        vsi_now = np.asarray(vsi_now, _F32)
        if vsi_hist.shape != (1, p, 2) or esi_hist.shape != (1, p, 4) or vsi_now.shape != (1, 2):
            raise ValueError(f"NumpyMMFE: expected shapes (1, {p}, 2), (1, {p}, 4), (1, 2), got "
                             f"{vsi_hist.shape}, {esi_hist.shape}, {vsi_now.shape}")
        vh, eh, now = vsi_hist[0], esi_hist[0], vsi_now[0]
        ref = None
        if self.residual:
            ref, eh = _relative_esi(eh)
            vh = (vh - ref) * _F32(RELATIVE_SCALE)
            now = (now - ref) * _F32(RELATIVE_SCALE)
        if self.fusion == "grif":
            fused = np.stack([self._grif(self.g_theta, vh[:, 0], eh[:, 0]),
                              self._grif(self.g_phi, vh[:, 1], eh[:, 1])], axis=1)
        else:
            fused = _F32(0.5) * (vh + eh[:, :2])
        f_his = self.encoder(np.concatenate([fused, eh], axis=1))
        f_now = now @ self.w_now_t
        return _angle_output(self.head(np.concatenate([f_now, f_his])), ref)[None, :]


class NumpyEchoOnly:
    """Echo-only for one window: ``esi_hist`` (1, P, 4) in model units -> normalised ``(a, b)`` (1, 2) float32."""

    def __init__(self, model: EchoOnly):
        c = model.config
        self.history, self.residual = c.history, c.residual
        self.encoder = _Encoder(model.encoder)
        self.head = _Head(model.head)

    def __call__(self, esi_hist: np.ndarray) -> np.ndarray:
        esi_hist = np.asarray(esi_hist, _F32)
        if esi_hist.shape != (1, self.history, 4):
            raise ValueError(f"NumpyEchoOnly: expected shape (1, {self.history}, 4), got {esi_hist.shape}")
        eh = esi_hist[0]
        ref = None
        if self.residual:
            ref, eh = _relative_esi(eh)
        return _angle_output(self.head(self.encoder(eh)), ref)[None, :]


def numpy_forward(model: torch.nn.Module):
    """The batch-1 numpy form of a tracking predictor (:class:`NumpyMMFE` or :class:`NumpyEchoOnly`)."""
    if isinstance(model, MMFE):
        return NumpyMMFE(model)
    if isinstance(model, EchoOnly):
        return NumpyEchoOnly(model)
    raise TypeError(f"numpy_forward: expected an MMFE or EchoOnly model, got {type(model).__name__}")
