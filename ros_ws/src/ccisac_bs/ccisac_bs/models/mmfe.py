"""MMFE: Multimodal Fusion-based Estimation (paper Sec. V, Alg. 2-3, eqs. (28)-(30)).

MMFE predicts the UAV's BS angles ``(theta~, phi~)`` [rad] at frame ``t`` from the last ``P = 6``
(VSI, ESI) pairs and the current VSI. All inputs are in model units (see :func:`esi_features`):
angles normalised over the FoV window (``frames.normalise_angles``), radial velocity divided by
:data:`SPEED_SCALE_MPS`, range divided by :data:`RANGE_SCALE_M`.

Architecture (batch ``B``, ``P = 6``, ``l_his = 16``, ``l_now = 4``)::

    VSI history (B, P, 2) [a_v, b_v]      ESI history (B, P, 4) [a_e, b_e, v_e, d_e]
      eq. (28), Alg. 2: a_f = GRIF_1(a_v, a_e), b_f = GRIF_2(b_v, b_e)            (B, P) each
      tokens S^(f) = [a_f, b_f, a_e, b_e, v_e, d_e]                               (B, P, 6)
    TransEnc: Linear(6, l_his) + learnable positional encoding (P, l_his)
              -> TransformerEncoderLayer(d = l_his, 2 heads, ff 32, pre-norm) -> mean over P -> f_his (B, l_his)
    f_now = S_t^(v) W_h^emb                                                       (B, 2) -> (B, l_now)
    (a, b) = Sigmoid(MLP_{20-16-2}([f_now, f_his]))                              (B, 2), in [0, 1]
    eqs. (29)-(30): theta~ = a (theta_max - theta_min) + theta_min, likewise phi~ [rad]

Relative form (``residual=True``, the default; ``residual=False`` is the paper's literal form above).
Our ESI is far more precise than the paper's (MUSIC at a high post-processing SNR: hundredths of a
degree, against their 0.5-0.8 deg), and a network that regresses absolute normalised angles at
lr 1e-3 stays near 0.5 deg RMSE, worse than holding the last echo (its output jitter alone is that
large). So all angle inputs are taken relative to the newest history echo ``s_last = (a_e, b_e)_{t-1}``
and scaled by :data:`RELATIVE_SCALE` (one unit = 0.01 of the window), and the head predicts the
step ``delta`` in those units::

    (a, b) = Sigmoid(logit(s_last) + delta / (RELATIVE_SCALE s_last (1 - s_last)))

i.e. ``s_last + delta / RELATIVE_SCALE`` to first order, still a sigmoid scaled to the FoV window as
eqs. (29)-(30) say. GRIF then fuses the relative VSI and ESI (its gate sees their disagreement).
The head's last layer starts at zero, so an untrained model holds the last echo. (With a missing
newest echo, the modality-aware imputation of ``robust`` puts the VSI azimuth there.)

GRIF (gated recurrent-information fusion after the paper's ref. [9341177]; the authors' form,
docs/reference.md section 2): per angle, a 1x1 convolution (here the equivalent ``Linear(2, 2)``) turns the
pair ``(v, e)`` into two gate weights ``w = Sigmoid(W [v, e] + c)``, and
``fused = (w_1 v + w_2 e) / (w_1 + w_2 + eps)``, ``eps = 1e-8``: a learned, input-dependent
convex combination that leans on the modality that predicts the truth better.

``fusion="mean"`` is the MMFE w/o Fuse baseline: the simple rule ``fused = (v + e) / 2`` in place of
GRIF (12 parameters fewer: the paper's Table 1 difference, 2.665 K vs 2.653 K).

Differences from the authors' code, all documented choices: one model predicts both angles (they
train one model per output); the token keeps the radial velocity ``v_e`` that the paper's Alg. 2
lists (their code drops it); the feed-forward width is 32 (their 64 alone exceeds the paper's
2.7 K parameter count).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from ccisac_msgs_py import frames

#: History window P (paper Table "Simulation Parameters").
HISTORY_P = 6
#: Latent widths l_his and l_now (paper Table "Simulation Parameters").
L_HIS = 16
L_NOW = 4
#: Attention heads and feed-forward width of the encoder layer (authors: 2 heads; ff: see docstring).
N_HEADS = 2
FF_WIDTH = 32
#: Hidden width of the output MLP (authors' head 20-16-1, here 20-16-2).
HEAD_HIDDEN = 16
#: GRIF's eps in the normalisation of the gate weights (authors' code).
GRIF_EPS = 1e-8
#: Scale of the radial velocity feature [m/s]: the top of the paper's 0..27 m/s UAV speeds.
SPEED_SCALE_MPS = 27.0
#: Scale of the range feature [m]: order of the ranges of the default scenario (a UAV up to
#: ~400 m over a camera 100 m from the BS, docs/reference.md sections 1 and 4).
RANGE_SCALE_M = 500.0
#: Clamp of the normalised angle before the logit of the relative output. The step enters the logit
#: divided by RELATIVE_SCALE ref (1 - ref), so the clamp bounds that gain: with 1e-4, a last echo on or
#: beyond the window's edge turned a step of one unit into a logit jump of ~100 and a 39 deg error on a
#: held-out flight; 0.02 (0.8 deg of azimuth inside the edge) keeps it below ~0.5 per unit.
LOGIT_CLAMP = 0.02
#: Scale of the relative angle inputs and of the predicted step: 100 units per window span (one unit
#: = 0.4 deg of azimuth, 0.7 deg of elevation), the order of one step of a fast UAV at 10 Hz.
RELATIVE_SCALE = 100.0
#: Features of one ESI in model units: [a_e, b_e, v_e, d_e].
ESI_FEATURES = 4
FUSIONS = ("grif", "mean")


def esi_features(theta_rad, phi_rad, radial_velocity_mps, range_m, window: frames.AngleWindow = frames.FOV_WINDOW):
    """ESI quantities (any common shape ``S``) -> model units, shape ``S + (4,)`` float32."""
    a, b = frames.normalise_angles(theta_rad, phi_rad, window)
    v = np.asarray(radial_velocity_mps, dtype=float) / SPEED_SCALE_MPS
    d = np.asarray(range_m, dtype=float) / RANGE_SCALE_M
    return np.stack(np.broadcast_arrays(a, b, v, d), axis=-1).astype(np.float32)


def vsi_features(theta_rad, phi_rad, window: frames.AngleWindow = frames.FOV_WINDOW):
    """VSI angles [rad] (shape ``S``) -> model units ``S + (2,)`` float32 (normalised over the window)."""
    a, b = frames.normalise_angles(theta_rad, phi_rad, window)
    return np.stack(np.broadcast_arrays(a, b), axis=-1).astype(np.float32)


@dataclass(frozen=True)
class MMFEConfig:
    """Hyper-parameters of :class:`MMFE` (stored beside the shipped weights)."""

    fusion: str = "grif"
    history: int = HISTORY_P
    l_his: int = L_HIS
    l_now: int = L_NOW
    n_heads: int = N_HEADS
    ff_width: int = FF_WIDTH
    residual: bool = True

    def __post_init__(self) -> None:
        if self.fusion not in FUSIONS:
            raise ValueError(f"MMFEConfig.fusion: expected one of {FUSIONS}, got {self.fusion!r}")
        if self.history < 1 or self.l_his % self.n_heads:
            raise ValueError(f"MMFEConfig: need history >= 1 and l_his divisible by n_heads, got {self}")

    def to_dict(self) -> dict:
        return asdict(self)


def residual_head(hidden: int) -> nn.Sequential:
    """MLP ``hidden -> 16 -> 2`` whose last layer starts at zero (the residual output form)."""
    head = nn.Sequential(nn.Linear(hidden, HEAD_HIDDEN), nn.ReLU(), nn.Linear(HEAD_HIDDEN, 2))
    nn.init.zeros_(head[2].weight)
    nn.init.zeros_(head[2].bias)
    return head


def angle_output(head_out: torch.Tensor, last: torch.Tensor | None) -> torch.Tensor:
    """``Sigmoid(head_out)``, or the relative form around the newest echo angles ``last`` (B, 2)."""
    if last is None:
        return torch.sigmoid(head_out)
    ref = last.clamp(LOGIT_CLAMP, 1.0 - LOGIT_CLAMP)
    return torch.sigmoid(torch.logit(ref) + head_out / (RELATIVE_SCALE * ref * (1.0 - ref)))


def relative_inputs(esi_hist: torch.Tensor, *angles: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Angles relative to the newest echo, scaled by :data:`RELATIVE_SCALE`.

    ``esi_hist`` (B, P, 4), ``angles`` each (B, P, 2) or (B, 2) -> ``(esi_rel, *angles_rel, ref)``
    with the reference ``ref = esi_hist[:, -1, :2]`` (B, 2) last; ``v_e``, ``d_e`` are unchanged."""
    ref = esi_hist[:, -1, :2]
    esi = torch.cat([(esi_hist[..., :2] - ref[:, None]) * RELATIVE_SCALE, esi_hist[..., 2:]], dim=-1)
    rel = tuple((a - (ref[:, None] if a.ndim == 3 else ref)) * RELATIVE_SCALE for a in angles)
    return (esi, *rel, ref)


class GRIF(nn.Module):
    """GRIF of Alg. 2 for one shared parameter: ``(v, e)`` (any shape ``S``) -> fused ``S``.

    :meth:`weights` gives the two gate weights ``(S + (2,))`` for inspection.
    """

    def __init__(self):
        super().__init__()
        self.gate = nn.Linear(2, 2)  # the authors' 1x1 conv, 2 -> 2 channels

    def weights(self, v: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(self.gate(torch.stack([v, e], dim=-1)))

    def forward(self, v: torch.Tensor, e: torch.Tensor) -> torch.Tensor:
        w = self.weights(v, e)
        return (w[..., 0] * v + w[..., 1] * e) / (w[..., 0] + w[..., 1] + GRIF_EPS)


class TemporalEncoder(nn.Module):
    """TransEnc of Sec. V-A: embedding, learnable positional encoding, encoder layer, mean pool.

    ``(B, P, n_features)`` -> ``f_his`` ``(B, l_his)``.
    """

    def __init__(self, n_features: int, history: int, l_his: int, n_heads: int, ff_width: int):
        super().__init__()
        self.embedding = nn.Linear(n_features, l_his)
        self.positional = nn.Parameter(torch.zeros(1, history, l_his))
        nn.init.normal_(self.positional, std=0.02)
        # pre-norm (norm_first): the residual stream keeps the scale of the (relative) trajectory, which a
        # post-norm layer would normalise away before the mean pool
        self.layer = nn.TransformerEncoderLayer(
            l_his, n_heads, dim_feedforward=ff_width, dropout=0.0, batch_first=True, norm_first=True
        )

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        return self.layer(self.embedding(tokens) + self.positional).mean(dim=1)


def _check(name: str, x: torch.Tensor, shape: tuple) -> None:
    """Raise ``ValueError`` unless ``x`` has ``shape`` (None = any); skipped while tracing (shapes are fixed)."""
    if torch.jit.is_tracing():
        return
    if x.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
        want = tuple("B" if s is None else s for s in shape)
        raise ValueError(f"{name}: expected shape {want}, got {tuple(x.shape)}")


class MMFE(nn.Module):
    """MMFE of Alg. 3 (shapes in the module docstring).

    ``forward(vsi_hist, esi_hist, vsi_now)``: (B, P, 2), (B, P, 4), (B, 2) in model units ->
    normalised ``(a, b)`` (B, 2) in ``[0, 1]``.
    """

    def __init__(self, config: MMFEConfig | None = None):
        super().__init__()
        self.config = config or MMFEConfig()
        c = self.config
        if c.fusion == "grif":
            self.grif_theta = GRIF()  # GRIF_1
            self.grif_phi = GRIF()  # GRIF_2
        self.encoder = TemporalEncoder(2 + ESI_FEATURES, c.history, c.l_his, c.n_heads, c.ff_width)
        self.now_embedding = nn.Linear(2, c.l_now, bias=False)  # W_h^emb
        if c.residual:
            self.head = residual_head(c.l_now + c.l_his)
        else:
            self.head = nn.Sequential(nn.Linear(c.l_now + c.l_his, HEAD_HIDDEN), nn.ReLU(), nn.Linear(HEAD_HIDDEN, 2))

    def fuse(self, vsi_hist: torch.Tensor, esi_hist: torch.Tensor) -> torch.Tensor:
        """Eq. (28) / Alg. 2: the fused tokens ``[a_f, b_f, a_e, b_e, v_e, d_e]``, (B, P, 6)."""
        if self.config.fusion == "grif":
            a_f = self.grif_theta(vsi_hist[..., 0], esi_hist[..., 0])
            b_f = self.grif_phi(vsi_hist[..., 1], esi_hist[..., 1])
            fused = torch.stack([a_f, b_f], dim=-1)
        else:
            fused = 0.5 * (vsi_hist + esi_hist[..., :2])
        return torch.cat([fused, esi_hist], dim=-1)

    def forward(self, vsi_hist: torch.Tensor, esi_hist: torch.Tensor, vsi_now: torch.Tensor) -> torch.Tensor:
        p = self.config.history
        _check("MMFE vsi_hist", vsi_hist, (None, p, 2))
        _check("MMFE esi_hist", esi_hist, (None, p, ESI_FEATURES))
        _check("MMFE vsi_now", vsi_now, (None, 2))
        ref = None
        if self.config.residual:
            esi_hist, vsi_hist, vsi_now, ref = relative_inputs(esi_hist, vsi_hist, vsi_now)
        f_his = self.encoder(self.fuse(vsi_hist, esi_hist))
        f_now = self.now_embedding(vsi_now)
        return angle_output(self.head(torch.cat([f_now, f_his], dim=-1)), ref)
