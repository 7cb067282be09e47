"""The tracking baselines of paper Sec. VI-B: Echo-only, MMFE w/o Fuse, KF-based (Vision-only is V2EDA).

* **Echo-only** (:class:`EchoOnly`): "MMFE ablated to use historical ESI": the same temporal encoder
  (:class:`~ccisac_bs.models.mmfe.TemporalEncoder`) on the ESI tokens ``[a_e, b_e, v_e, d_e]`` alone,
  no current-VSI input; head ``MLP_{16-16-2}`` + sigmoid, scaled as eqs. (29)-(30), with the same
  relative form as MMFE (angles relative to the newest echo; see ``mmfe``).
* **MMFE w/o Fuse**: :func:`mmfe_nofuse` = MMFE with the simple fusion rule ``(v + e) / 2``.
* **KF-based** (:class:`ConstantVelocityKF`): per angle a constant-velocity Kalman filter on the
  history ESI: state ``[angle, rate]`` in normalised angle units per frame, ``dt = 1`` frame,
  ``x0 = [z_0, z_1 - z_0]``, ``P0 = I`` (not stated by the authors; filterpy's default); update with
  ``z_1 .. z_{P-1}``, then one prediction to frame ``t``. Hand-written in numpy, vectorised over the
  batch and both angles (a library filter runs one track at a time); the tests cross-check it against
  filterpy. Two settings (:class:`KFSettings`): the authors' (docs/reference.md section 2:
  ``Q = 1e-4 I``, ``R = 1e-2`` on both angles; reported as ``kf-authors``) and the **tuned** one of
  ``ccisac_bs.training.kf_tuning`` (reported as ``kf``: R per angle from the ESI noise measured on the
  validation flights, a diagonal Q per angle by a grid search on the validation windows; shipped as
  ``weights/kf.json``, docs/models.md "Fair baselines").
* **Vision-only**: the current VSI itself (V2EDA on the current frame), see ``robust.Predictor``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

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


#: Registry name of the tuned KF settings file (``<weights dir>/kf.json``), beside the models' weights.
KF_SETTINGS_NAME = "kf"
#: Format version of ``kf.json``.
KF_SETTINGS_VERSION = 1


@dataclass(frozen=True)
class KFSettings:
    """Noise settings of :class:`ConstantVelocityKF`, normalised angle units (``frames.normalise_angles``),
    ``dt = 1`` sample.

    ``process_noise``: ``((q_angle, q_rate) of a, (q_angle, q_rate) of b)``, the diagonal of Q per channel;
    ``measurement_noise``: ``(r_a, r_b)``; ``initial_covariance``: ``(p_a, p_b)``, P0 = p I. :meth:`authors` gives
    docs/reference.md section 2's ``Q = 1e-4 I``, ``R = 1e-2``. ``info``: what the tuning recorded (free form)."""

    process_noise: tuple[tuple[float, float], tuple[float, float]] = ((KF_PROCESS_NOISE,) * 2,) * 2
    measurement_noise: tuple[float, float] = (KF_MEASUREMENT_NOISE,) * 2
    initial_covariance: tuple[float, float] = (KF_INITIAL_COVARIANCE,) * 2
    info: dict | None = None

    def __post_init__(self) -> None:
        q = np.asarray(self.process_noise, dtype=float)
        r = np.asarray(self.measurement_noise, dtype=float)
        if q.shape != (2, 2) or r.shape != (2,):
            raise ValueError(f"KFSettings: expected process_noise (2, 2) and measurement_noise (2,), got "
                             f"{q.shape} and {r.shape}")
        object.__setattr__(self, "process_noise", tuple(tuple(float(x) for x in row) for row in q))
        object.__setattr__(self, "measurement_noise", tuple(float(x) for x in r))
        p0 = np.broadcast_to(np.asarray(self.initial_covariance, dtype=float), (2,))
        object.__setattr__(self, "initial_covariance", tuple(float(x) for x in p0))

    @classmethod
    def authors(cls) -> KFSettings:
        return cls()

    def filter(self) -> ConstantVelocityKF:
        return ConstantVelocityKF(self.process_noise, self.measurement_noise, self.initial_covariance)

    def to_dict(self) -> dict:
        return {"format_version": KF_SETTINGS_VERSION, "name": KF_SETTINGS_NAME,
                "process_noise": [list(r) for r in self.process_noise],
                "measurement_noise": list(self.measurement_noise),
                "initial_covariance": list(self.initial_covariance), "info": self.info or {}}

    @classmethod
    def from_dict(cls, d: dict) -> KFSettings:
        if d.get("name") != KF_SETTINGS_NAME:
            raise ValueError(f"KF settings: expected name {KF_SETTINGS_NAME!r}, got {d.get('name')!r}")
        return cls(tuple(map(tuple, d["process_noise"])), tuple(d["measurement_noise"]),
                   d.get("initial_covariance", KF_INITIAL_COVARIANCE), d.get("info") or None)

    def save(self, directory: str | Path) -> Path:
        path = Path(directory) / f"{KF_SETTINGS_NAME}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), indent=2, sort_keys=True) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> KFSettings:
        """``kf.json`` at ``path``; ``FileNotFoundError`` / ``ValueError`` naming the file."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"KF settings: no file {path}")
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"KF settings {path}: {exc}") from None


class ConstantVelocityKF:
    """Constant-velocity Kalman filter per angle, run over a window and predicted one step ahead.

    ``predict(z)``: ``z`` (B, P, K) measurements (normalised angles; ``K`` independent channels,
    e.g. K = 2 for (a, b)), ``P >= 2`` -> the one-step prediction (B, K). Also returns nothing
    else; the filter state lives only inside the call.

    ``process_noise``: a number (Q = q I on every channel), (K,) (Q = q_k I per channel) or (K, 2) (the
    diagonal ``(q_angle, q_rate)`` per channel); ``measurement_noise`` and ``initial_covariance`` (P0 = p I):
    a number or (K,). A setting with one value per channel needs ``K`` channels in ``z``.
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
            a = np.asarray(v, dtype=float)
            if a.size == 0 or not (np.all(np.isfinite(a)) and np.all(a > 0)):
                raise ValueError(f"ConstantVelocityKF.{name}: expected positive numbers, got {v}")
        q = np.asarray(process_noise, dtype=float)
        if q.ndim > 2 or (q.ndim == 2 and q.shape[1] != 2) or np.ndim(measurement_noise) > 1 or np.ndim(
                initial_covariance) > 1:
            raise ValueError(f"ConstantVelocityKF: expected process_noise scalar, (K,) or (K, 2), measurement_noise "
                             f"scalar or (K,), got {q.shape} and {np.shape(measurement_noise)}")
        #: (K or 1, 2): the diagonal (q_angle, q_rate) of Q per channel.
        self.q_diag = np.full((1, 2), float(q)) if q.ndim == 0 else np.stack([q, q], -1) if q.ndim == 1 else q.copy()
        self.r_k = np.atleast_1d(np.asarray(measurement_noise, dtype=float))  # (K or 1,)
        self.q = float(q.flat[0]) if q.size == 1 else None  # the scalar form's value (None when per channel)
        self.r = float(self.r_k[0]) if self.r_k.size == 1 else None
        self.p0_k = np.atleast_1d(np.asarray(initial_covariance, dtype=float))  # (K or 1,)
        self.p0 = float(self.p0_k[0]) if self.p0_k.size == 1 else None

    def predict(self, z) -> np.ndarray:
        z = np.asarray(z, dtype=float)
        if z.ndim != 3 or z.shape[1] < 2 or not np.all(np.isfinite(z)):
            raise ValueError(f"KF measurements: expected finite (B, P >= 2, K), got shape {z.shape}")
        b, p, k = z.shape
        for name, arr in (("process_noise", self.q_diag), ("measurement_noise", self.r_k),
                          ("initial_covariance", self.p0_k)):
            if len(arr) not in (1, k):
                raise ValueError(f"KF {name}: {len(arr)} channels for measurements of {k}")
        x = np.stack([z[:, 0], z[:, 1] - z[:, 0]], axis=-1)  # (B, K, 2): [angle, rate]
        cov = np.broadcast_to(self.p0_k[:, None, None] * np.eye(2), (b, k, 2, 2)).copy()
        q = np.zeros((len(self.q_diag), 2, 2))
        q[:, 0, 0], q[:, 1, 1] = self.q_diag[:, 0], self.q_diag[:, 1]  # (K or 1, 2, 2), broadcast over B
        for i in range(1, p):
            x = x @ self.F.T  # predict
            cov = self.F @ cov @ self.F.T + q
            s = cov[..., 0, 0] + self.r_k  # innovation variance (H P H^T + R), (B, K)
            gain = cov[..., :, 0] / s[..., None]  # (B, K, 2) = P H^T / S
            x = x + gain * (z[:, i] - x[..., 0])[..., None]
            cov = cov - gain[..., :, None] * cov[..., None, 0, :]  # (I - K H) P
        return (x @ self.F.T)[..., 0]
