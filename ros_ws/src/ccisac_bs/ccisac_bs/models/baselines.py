"""The tracking baselines of paper Sec. VI-B: Echo-only, MMFE w/o Fuse, KF-based (Vision-only is V2EDA).

* **Echo-only** (:class:`EchoOnly`): "MMFE ablated to use historical ESI": the same temporal encoder
  (:class:`~ccisac_bs.models.mmfe.TemporalEncoder`) on the ESI tokens ``[a_e, b_e, v_e, d_e]`` alone,
  no current-VSI input; head ``MLP_{16-16-2}`` + sigmoid, scaled as eqs. (29)-(30), with the same
  relative form as MMFE (angles relative to the newest echo; see ``mmfe``).
* **MMFE w/o Fuse**: :func:`mmfe_nofuse` = MMFE with the simple fusion rule ``(v + e) / 2``.
* **KF-based** (:class:`ConstantVelocityKF`): per angle a constant-velocity Kalman filter on the
  history ESI, the authors' settings (docs/reference.md section 2): state ``[angle, rate]`` in normalised
  angle units per frame, ``dt = 1`` frame, ``Q = 1e-4 I``, ``R = 1e-2``, ``x0 = [z_0, z_1 - z_0]``,
  ``P0 = I`` (not stated by the authors; filterpy's default); update with ``z_1 .. z_{P-1}``, then one
  prediction to frame ``t``. Hand-written in numpy, vectorised over the batch and both angles (a
  library filter runs one track at a time); the tests cross-check it against filterpy.
* **Vision-only**: the current VSI itself (V2EDA on the current frame), see ``robust.Predictor``.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
from torch import nn

from .mmfe import (
    ESI_FEATURES,
    FF_WIDTH,
    HEAD_HIDDEN,
    HISTORY_P,
    L_HIS,
    MMFE,
    N_HEADS,
    MMFEConfig,
    TemporalEncoder,
    _check,
    angle_output,
    relative_inputs,
    residual_head,
)

#: KF settings of the authors (docs/reference.md section 2), on normalised angles, dt = 1 frame.
KF_PROCESS_NOISE = 1e-4
KF_MEASUREMENT_NOISE = 1e-2
KF_INITIAL_COVARIANCE = 1.0


@dataclass(frozen=True)
class EchoOnlyConfig:
    """Hyper-parameters of :class:`EchoOnly`."""

    history: int = HISTORY_P
    l_his: int = L_HIS
    n_heads: int = N_HEADS
    ff_width: int = FF_WIDTH
    residual: bool = True

    def to_dict(self) -> dict:
        return asdict(self)


class EchoOnly(nn.Module):
    """Echo-only: ``forward(esi_hist)`` (B, P, 4) in model units -> normalised ``(a, b)`` (B, 2)."""

    def __init__(self, config: EchoOnlyConfig | None = None):
        super().__init__()
        self.config = config or EchoOnlyConfig()
        c = self.config
        self.encoder = TemporalEncoder(ESI_FEATURES, c.history, c.l_his, c.n_heads, c.ff_width)
        if c.residual:
            self.head = residual_head(c.l_his)
        else:
            self.head = nn.Sequential(nn.Linear(c.l_his, HEAD_HIDDEN), nn.ReLU(), nn.Linear(HEAD_HIDDEN, 2))

    def forward(self, esi_hist: torch.Tensor) -> torch.Tensor:
        _check("EchoOnly esi_hist", esi_hist, (None, self.config.history, ESI_FEATURES))
        ref = None
        if self.config.residual:
            esi_hist, ref = relative_inputs(esi_hist)
        return angle_output(self.head(self.encoder(esi_hist)), ref)


def mmfe_nofuse(history: int = HISTORY_P) -> MMFE:
    """MMFE w/o Fuse: MMFE with the fusion rule ``(v + e) / 2`` instead of GRIF."""
    return MMFE(MMFEConfig(fusion="mean", history=history))


class ConstantVelocityKF:
    """Constant-velocity Kalman filter per angle, run over a window and predicted one step ahead.

    ``predict(z)``: ``z`` (B, P, K) measurements (normalised angles; ``K`` independent channels,
    e.g. K = 2 for (a, b)), ``P >= 2`` -> the one-step prediction (B, K). Also returns nothing
    else; the filter state lives only inside the call.
    """

    F = np.array([[1.0, 1.0], [0.0, 1.0]])  # state transition, dt = 1 frame
    H = np.array([1.0, 0.0])  # we measure the angle

    def __init__(
        self,
        process_noise: float = KF_PROCESS_NOISE,
        measurement_noise: float = KF_MEASUREMENT_NOISE,
        initial_covariance: float = KF_INITIAL_COVARIANCE,
    ):
        for name, v in (("process_noise", process_noise), ("measurement_noise", measurement_noise),
                        ("initial_covariance", initial_covariance)):
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"ConstantVelocityKF.{name}: expected a positive number, got {v}")
        self.q = float(process_noise)
        self.r = float(measurement_noise)
        self.p0 = float(initial_covariance)

    def predict(self, z) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        if z.ndim != 3 or z.shape[1] < 2 or not np.all(np.isfinite(z)):
            raise ValueError(f"KF measurements: expected finite (B, P >= 2, K), got shape {z.shape}")
        b, p, k = z.shape
        x = np.stack([z[:, 0], z[:, 1] - z[:, 0]], axis=-1)  # (B, K, 2): [angle, rate]
        cov = np.broadcast_to(self.p0 * np.eye(2), (b, k, 2, 2)).copy()
        q = self.q * np.eye(2)
        for i in range(1, p):
            x = x @ self.F.T  # predict
            cov = self.F @ cov @ self.F.T + q
            s = cov[..., 0, 0] + self.r  # innovation variance (H P H^T + R)
            gain = cov[..., :, 0] / s[..., None]  # (B, K, 2) = P H^T / S
            x = x + gain * (z[:, i] - x[..., 0])[..., None]
            cov = cov - gain[..., :, None] * cov[..., None, 0, :]  # (I - K H) P
        return (x @ self.F.T)[..., 0]
