"""A VSI that knows when it is wrong: a heteroscedastic Gaussian head beside V2EDA (docs/models.md "VSI
uncertainty"; beyond the paper, whose V2EDA gives a point estimate only).

:class:`VsiUncertainty` maps what the VSI was computed from, per frame, to the standard deviation of its error per
angle, ``(sigma_a, sigma_b)`` in normalised angle units (``frames.normalise_angles``; multiply by the window's
spans for radians). Its inputs (:func:`uncertainty_features`, (B, 8)): the detection box ``[x_c, y_c, log w,
log h]`` (eq. (9)), the box's distance to the nearest image edge (a box the frame cuts), the detector score and
the VSI itself ``(a, b)`` (eqs. (26)-(27) inverted). An MLP ``8-32-32-2`` gives ``log sigma``; it is trained
with the Gaussian negative log-likelihood ``log sigma + e^2 / (2 sigma^2)`` (a proper scoring rule) on VSI
errors it did not produce (the cross-fitted VSI of the training flights), then a per-axis scale is calibrated
on the validation flights (:attr:`scale`). The point estimate is V2EDA's, unchanged: the paper-faithful path
stays as it was.

Stored as JSON (``weights/vsi_uncertainty.json``: the state dict as lists, the scale, the training record):
about 1.4 K parameters, no pickled code.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ccisac_msgs_py import frames

#: Inputs per frame (:func:`uncertainty_features`).
N_FEATURES = 8
#: Hidden width of the MLP (documented choice: ~1.4 K parameters, far fewer than the frames it trains on).
HIDDEN = 32
#: Bounds of log sigma [normalised units] (numerical guard: sigma from ~5e-5 to 1 of the window).
LOG_SIGMA_RANGE = (-10.0, 0.0)
#: The shipped file's name.
UNCERTAINTY_NAME = "vsi_uncertainty"


def uncertainty_features(box, score, vsi_theta_rad, vsi_phi_rad, window: frames.AngleWindow = frames.FOV_WINDOW):
    """(B, 8) float32: ``[x_c, y_c, log w, log h, edge distance, score, a, b]`` from the detection ``box`` (B, 4)
    normalised centre-size, ``score`` (B,) and the VSI [rad] (B,)."""
    b = np.asarray(box, dtype=float).reshape(-1, 4)
    w, h = np.maximum(b[:, 2], 1e-4), np.maximum(b[:, 3], 1e-4)
    edge = np.min(np.stack([b[:, 0] - w / 2, b[:, 1] - h / 2, 1 - b[:, 0] - w / 2, 1 - b[:, 1] - h / 2], -1), axis=1)
    a, bb = frames.normalise_angles(vsi_theta_rad, vsi_phi_rad, window)
    return np.stack([b[:, 0], b[:, 1], np.log(w), np.log(h), edge, np.asarray(score, float).reshape(-1),
                     np.asarray(a).reshape(-1), np.asarray(bb).reshape(-1)], -1).astype(np.float32)


class VsiUncertainty(nn.Module):
    """``forward(features (B, 8)) -> log sigma (B, 2)`` (uncalibrated); :meth:`sigma` -> calibrated sigma (B, 2)
    [normalised], numpy. ``mean``, ``std``: the feature standardisation (set by :meth:`fit`)."""

    def __init__(self):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(N_FEATURES, HIDDEN), nn.Tanh(), nn.Linear(HIDDEN, HIDDEN), nn.Tanh(),
                                 nn.Linear(HIDDEN, 2))
        self.register_buffer("mean", torch.zeros(N_FEATURES))
        self.register_buffer("std", torch.ones(N_FEATURES))
        self.register_buffer("scale", torch.ones(2))
        self.info: dict = {}

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if x.ndim != 2 or x.shape[1] != N_FEATURES:
            raise ValueError(f"VsiUncertainty features: expected (B, {N_FEATURES}), got {tuple(x.shape)}")
        return self.net((x - self.mean) / self.std).clamp(*LOG_SIGMA_RANGE)

    @torch.inference_mode()
    def sigma(self, features) -> np.ndarray:
        x = torch.as_tensor(np.asarray(features, dtype=np.float32))
        return (torch.exp(self(x)) * self.scale).numpy().astype(float)

    def fit(self, features, errors, *, epochs: int = 300, lr: float = 3e-3, weight_decay: float = 1e-4,
            seed: int = 0) -> list[float]:
        """Full-batch Adam on the Gaussian NLL of ``errors`` (N, 2) [normalised] given ``features`` (N, 8); seeded.
        Returns the loss curve (mean NLL per epoch)."""
        x = torch.as_tensor(np.asarray(features, dtype=np.float32))
        e = torch.as_tensor(np.asarray(errors, dtype=np.float32))
        if x.ndim != 2 or x.shape[1] != N_FEATURES or e.shape != (x.shape[0], 2) or len(x) < 2:
            raise ValueError(f"VsiUncertainty.fit: expected features (N >= 2, {N_FEATURES}) and errors (N, 2), got "
                             f"{tuple(x.shape)} and {tuple(e.shape)}")
        torch.manual_seed(seed)
        for m in self.net:
            if isinstance(m, nn.Linear):
                m.reset_parameters()
        self.mean.copy_(x.mean(0))
        self.std.copy_(x.std(0).clamp_min(1e-6))
        with torch.no_grad():  # start from the constant sigma of the data
            self.net[-1].weight.zero_()
            self.net[-1].bias.copy_(torch.log(e.pow(2).mean(0).sqrt().clamp_min(1e-4)))
        opt = torch.optim.Adam(self.net.parameters(), lr=lr, weight_decay=weight_decay)
        curve = []
        for _ in range(int(epochs)):
            log_s = self(x)
            loss = (log_s + 0.5 * (e / torch.exp(log_s)) ** 2).sum(1).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            curve.append(float(loss.detach()))
        self.scale.fill_(1.0)
        return curve

    def to_dict(self) -> dict:
        return {"name": UNCERTAINTY_NAME, "format_version": 1,
                "state": {k: v.detach().cpu().numpy().tolist() for k, v in self.state_dict().items()},
                "info": self.info}

    @classmethod
    def from_dict(cls, d: dict) -> VsiUncertainty:
        if d.get("name") != UNCERTAINTY_NAME:
            raise ValueError(f"expected name {UNCERTAINTY_NAME!r}, got {d.get('name')!r}")
        m = cls()
        m.load_state_dict({k: torch.tensor(v, dtype=torch.float32) for k, v in d["state"].items()})
        m.info = dict(d.get("info") or {})
        return m.eval()

    def save(self, directory: str | Path) -> Path:
        path = Path(directory) / f"{UNCERTAINTY_NAME}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(self.to_dict(), sort_keys=True) + "\n")
        return path

    @classmethod
    def load(cls, path: str | Path) -> VsiUncertainty:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"VSI uncertainty: no file {path}")
        try:
            return cls.from_dict(json.loads(path.read_text()))
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise ValueError(f"VSI uncertainty {path}: {exc}") from None


#: Nominal coverage of |e| <= k sigma of a Gaussian, k = 1 and 2 (per axis).
NOMINAL_COVERAGE = {1: 0.6827, 2: 0.9545}


def coverage(sigma: np.ndarray, errors: np.ndarray) -> dict:
    """Per axis, the share of frames with ``|e| <= sigma`` and ``<= 2 sigma`` (``cover_1sigma``, ``cover_2sigma``: the
    mean of the two axes; ``..._az`` / ``..._el`` per axis), and the joint share inside the 1- / 2-sigma ellipse
    (``joint_1sigma`` nominal 0.393, ``joint_2sigma`` 0.865). ``sigma``, ``errors`` (N, 2), one unit."""
    z = np.abs(np.asarray(errors, float)) / np.maximum(np.asarray(sigma, float), 1e-12)
    if not len(z):
        return {k: None for k in ("cover_1sigma", "cover_2sigma", "cover_1sigma_az", "cover_1sigma_el",
                                  "cover_2sigma_az", "cover_2sigma_el", "joint_1sigma", "joint_2sigma", "n")}
    r = np.sqrt((z**2).sum(1))
    out = {"n": int(len(z))}
    for k in (1, 2):
        per = (z <= k).mean(0)
        out[f"cover_{k}sigma"] = float(per.mean())
        out[f"cover_{k}sigma_az"], out[f"cover_{k}sigma_el"] = float(per[0]), float(per[1])
        out[f"joint_{k}sigma"] = float(np.mean(r <= k))
    return out


#: The log grid of :func:`calibrate_scale`'s factor: (lowest, highest, points).
SCALE_GRID = (0.25, 8.0, 161)
#: Criteria of :func:`calibrate_scale`: how the 1- and 2-sigma coverage gaps of one axis combine.
CALIBRATION_CRITERIA = ("minimax", "sum")


def calibrate_scale(sigma: np.ndarray, errors: np.ndarray, grid=None, criterion: str = "minimax") -> np.ndarray:
    """(2,) per-axis factor on ``sigma`` that brings the 1- and 2-sigma coverage of ``errors`` closest to nominal,
    searched on the log grid :data:`SCALE_GRID` by default. ``sigma``, ``errors``: (N, 2), one unit.

    ``criterion``: ``"minimax"`` (default) minimises the larger of the two absolute gaps, i.e. the target "each
    coverage within k points of nominal"; with a tail heavier than a Gaussian's no single factor meets both, and
    this splits the miss between them. ``"sum"`` minimises the sum of the two gaps, which puts the factor where
    the steeper of the two (the 1-sigma coverage) is exact and leaves the whole miss on the 2-sigma one (the
    shipped criterion before; docs/models.md "VSI uncertainty")."""
    if criterion not in CALIBRATION_CRITERIA:
        raise ValueError(f"calibrate_scale: criterion {criterion!r} (expected one of {CALIBRATION_CRITERIA})")
    sigma, errors = np.asarray(sigma, float), np.asarray(errors, float)
    if sigma.ndim != 2 or sigma.shape[1] != 2 or sigma.shape != errors.shape or not len(sigma):
        raise ValueError(f"calibrate_scale: sigma {sigma.shape} and errors {errors.shape} (expected the same (N, 2), "
                         "N >= 1)")
    lo, hi, n = SCALE_GRID
    grid = np.exp(np.linspace(np.log(lo), np.log(hi), n)) if grid is None else np.asarray(grid, float)
    z = np.abs(errors) / np.maximum(sigma, 1e-12)
    combine = max if criterion == "minimax" else (lambda a, b: a + b)
    out = np.ones(2)
    for k in range(2):
        gap = [combine(abs(np.mean(z[:, k] <= c) - NOMINAL_COVERAGE[1]),
                       abs(np.mean(z[:, k] <= 2 * c) - NOMINAL_COVERAGE[2])) for c in grid]
        out[k] = grid[int(np.argmin(gap))]
    return out
