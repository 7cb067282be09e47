"""The tuned KF baseline (Sec. VI-B's KF-based tracker, tuned as fairly as the learned ones; docs/models.md
"Fair baselines"): ``python -m ccisac_bs.training.kf_tuning --data T.npz [--ship | --out DIR]``.

The learned trackers choose their checkpoint on the validation flights; the KF gets the same chance:

* **R per angle** (:func:`measured_noise`): the mean square of ``ESI - truth`` (normalised angle units,
  ``frames.normalise_angles``) over the validation frames with a valid ESI and the truth in the FoV window:
  the measured ESI noise (its bias included: the filter cannot tell it from noise).
* **Q and P0 per angle** (:func:`search_process_noise`): the diagonal ``(q_angle, q_rate)`` of Q on a log grid
  (:data:`Q_GRID`) and P0 = p I (:data:`P0_GRID`), the triple with the lowest mean square one-step prediction
  error over the validation windows (:func:`esi_windows`: 6 history samples with a valid ESI, the current
  truth in the FoV window; the KF needs no vision, so no VSI is required), R fixed at the measured value.
  With R fixed, the prediction depends on Q / R and P0 / R only: the authors' R = 1e-2 is ~36x (az) and ~900x
  (el) the measured noise, but what matters is whether their Q / R and P0 / R suit the data.

The result is :class:`~ccisac_bs.models.baselines.KFSettings`, written as ``kf.json`` beside the models'
weights (``--ship``: the package's weights folder); ``Predictor.from_weights(Method.KF)`` runs it (``kf``), and
``KFSettings.authors()`` the authors' ``Q = 1e-4 I``, ``R = 1e-2`` (``kf-authors``). The split is
``ccisac_train``'s (models.yaml: ``split_fractions``, ``split_seed``), so the test flights stay unseen.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ccisac_msgs_py import frames

from ..models.baselines import ConstantVelocityKF, KFSettings
from ..models.mmfe import HISTORY_P
from . import datasets

#: The grid of each diagonal entry of Q (q_angle and q_rate, normalised units^2 per sample), half-decade steps
#: from 1e-10 to 1e-1 (documented choice: it brackets the authors' 1e-4 by six decades below, three above).
Q_GRID = tuple(float(x) for x in 10.0 ** np.arange(-10.0, -0.99, 0.5))
#: The grid of P0 (= p I, normalised units^2), searched with Q: with R fixed, the point prediction depends on
#: Q / R and P0 / R only, and P0 / R sets how much the first two samples (``x0 = [z0, z1 - z0]``) are trusted
#: (documented choice: 1e-6 .. 1, the authors' P0 = I at the top).
P0_GRID = tuple(float(x) for x in 10.0 ** np.arange(-6.0, 0.01, 0.5))


def _wrapped_norm_error(est: np.ndarray, truth: np.ndarray, window: frames.AngleWindow) -> np.ndarray:
    """(N, 2) ``est - truth`` [rad] (azimuth wrapped to (-pi, pi]) in normalised units."""
    d = np.asarray(est, dtype=float)[:, :2] - np.asarray(truth, dtype=float)[:, :2]
    d[:, 0] = np.angle(np.exp(1j * d[:, 0]))
    return d / np.array([window.theta_span_rad, window.phi_span_rad])


def measured_noise(esi: np.ndarray, truth: np.ndarray, window: frames.AngleWindow = frames.FOV_WINDOW) -> dict:
    """The ESI noise per angle from ``esi`` (N, >= 2) and ``truth`` (N, >= 2) [rad] (rows: valid ESI):
    ``r`` (2,) the mean square error [normalised^2], ``bias`` and ``std`` (2,) [normalised], ``rmse_deg`` (2,),
    ``n``. ValueError for no row."""
    if len(esi) == 0:
        raise ValueError("measured_noise: expected at least one valid ESI")
    e = _wrapped_norm_error(esi, truth, window)
    span_deg = np.degrees([window.theta_span_rad, window.phi_span_rad])
    r = np.mean(e**2, axis=0)
    return {"r": r, "bias": e.mean(axis=0), "std": e.std(axis=0), "rmse_deg": np.sqrt(r) * span_deg, "n": int(len(e))}


def esi_windows(table: datasets.FrameTable, history: int = HISTORY_P,
                window: frames.AngleWindow = frames.FOV_WINDOW) -> dict:
    """The KF's windows of ``table``: ``z`` (N, P, 2) the history ESI angles [normalised], ``target`` (N, 2) the
    current truth [normalised], ``rows`` (N, P + 1). A window needs every history ESI valid and the current
    truth in ``window``."""
    rows = datasets.window_rows(table, history)
    keep = table.esi_valid[rows[:, :-1]].all(axis=1) & window.contains(table.truth[rows[:, -1], 0],
                                                                        table.truth[rows[:, -1], 1])
    rows = rows[keep]
    a, b = frames.normalise_angles(table.esi[rows[:, :-1], 0], table.esi[rows[:, :-1], 1], window)
    ta, tb = frames.normalise_angles(table.truth[rows[:, -1], 0], table.truth[rows[:, -1], 1], window)
    return {"z": np.stack([a, b], -1), "target": np.stack([ta, tb], -1), "rows": rows}


def kf_mse(z: np.ndarray, target: np.ndarray, q_diag: np.ndarray, r: np.ndarray, p0=1.0) -> np.ndarray:
    """Mean square one-step error of the KF on ONE angle for G settings at once: ``z`` (N, P) measurements,
    ``target`` (N,), ``q_diag`` (G, 2), ``r`` (G,), ``p0`` a number or (G,) -> (G,) (the settings are the
    filter's channels)."""
    q_diag, r = np.asarray(q_diag, dtype=float), np.asarray(r, dtype=float)
    zz = np.broadcast_to(np.asarray(z, dtype=float)[..., None], z.shape + (len(q_diag),))
    pred = ConstantVelocityKF(q_diag, r, p0).predict(zz)  # (N, G)
    return np.mean((pred - np.asarray(target, dtype=float)[:, None]) ** 2, axis=0)


def search_process_noise(z: np.ndarray, target: np.ndarray, r, grid=Q_GRID, p0_grid=(1.0,)) -> dict:
    """Per angle k, the diagonal ``(q_angle, q_rate)`` of Q on ``grid`` x ``grid`` and P0 on ``p0_grid`` with the
    lowest mean square one-step error, R = ``r[k]``. ``z`` (N, P, K), ``target`` (N, K), ``r`` (K,) -> ``q``
    (K, 2), ``p0`` (K,), ``mse`` (K,) [normalised^2], ``surface`` (K, len(grid), len(grid)) at the chosen P0 (rows
    q_angle, columns q_rate)."""
    z, target = np.asarray(z, dtype=float), np.asarray(target, dtype=float)
    if z.ndim != 3 or target.shape != (z.shape[0], z.shape[2]) or z.shape[0] == 0:
        raise ValueError(f"search_process_noise: expected z (N >= 1, P, K) and target (N, K), got {z.shape} and "
                         f"{target.shape}")
    g = np.asarray(grid, dtype=float)
    qa, qr = np.meshgrid(g, g, indexing="ij")
    pairs = np.stack([qa.ravel(), qr.ravel()], -1)
    r = np.broadcast_to(np.asarray(r, dtype=float), (z.shape[2],))
    q, p0, mse, surface = [], [], [], []
    for k in range(z.shape[2]):
        m = np.stack([kf_mse(z[:, :, k], target[:, k], pairs, np.full(len(pairs), r[k]), p) for p in p0_grid])
        j, i = np.unravel_index(int(np.argmin(m)), m.shape)
        q.append(pairs[i])
        p0.append(float(p0_grid[j]))
        mse.append(m[j, i])
        surface.append(m[j].reshape(len(g), len(g)))
    return {"q": np.array(q), "p0": np.array(p0), "mse": np.array(mse), "surface": np.array(surface)}


def tune_kf(table: datasets.FrameTable, fractions=datasets.SPLIT_FRACTIONS, split_seed: int = 0,
            grid=Q_GRID, p0_grid=P0_GRID, window: frames.AngleWindow = frames.FOV_WINDOW) -> KFSettings:
    """:class:`KFSettings` tuned on the validation flights of ``table`` (``datasets.split_by_flight`` over all its
    flights with ``fractions`` and ``split_seed``; module docstring). ``info`` records the validation figures:
    the measured noise, the windows, the one-step RMSE [deg] tuned and with the authors' settings."""
    val = datasets.split_by_flight(table.flight_id, fractions, split_seed, np.unique(table.flight_id))[1]
    sub = table.select(val)
    ok = sub.esi_valid & window.contains(sub.truth[:, 0], sub.truth[:, 1])
    if not ok.any():
        raise ValueError("tune_kf: no validation frame with a valid ESI and the truth in the FoV window")
    noise = measured_noise(sub.esi[ok], sub.truth[ok], window)
    w = esi_windows(sub, window=window)
    if not len(w["rows"]):
        raise ValueError("tune_kf: no validation window of 6 valid ESI with the truth in the FoV window")
    found = search_process_noise(w["z"], w["target"], noise["r"], grid, p0_grid)
    tuned = KFSettings(tuple(map(tuple, found["q"])), tuple(noise["r"]), tuple(found["p0"]))
    span_deg = np.degrees([window.theta_span_rad, window.phi_span_rad])

    def rmse_deg(settings: KFSettings) -> list[float]:
        pred = settings.filter().predict(w["z"])
        return (np.sqrt(np.mean((pred - w["target"]) ** 2, axis=0)) * span_deg).tolist()

    info = {"fractions": list(map(float, fractions)), "split_seed": int(split_seed),
            "validation_flights": int(len(np.unique(sub.flight_id))), "windows": int(len(w["rows"])),
            "esi_frames": noise["n"], "esi_rmse_deg": noise["rmse_deg"].tolist(),
            "esi_bias_norm": noise["bias"].tolist(), "esi_std_norm": noise["std"].tolist(),
            "grid": [float(x) for x in grid], "p0_grid": [float(x) for x in p0_grid],
            "val_rmse_deg": {"tuned": rmse_deg(tuned), "authors": rmse_deg(KFSettings.authors())}}
    return KFSettings(tuned.process_noise, tuned.measurement_noise, tuned.initial_covariance, info)


def main(argv: list[str] | None = None) -> int:
    from ..models.weights import SOURCE_WEIGHTS_DIR
    from .train import load_training_config

    cfg = load_training_config()
    ap = argparse.ArgumentParser(prog="python -m ccisac_bs.training.kf_tuning", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", required=True, help="FrameTable .npz files or .mcap logs")
    ap.add_argument("--out", default=None, help="output folder (default runs/train; --ship: the package weights)")
    ap.add_argument("--ship", action="store_true", help=f"write kf.json into {SOURCE_WEIGHTS_DIR}")
    ap.add_argument("--split-seed", type=int, default=int(cfg["split_seed"]))
    args = ap.parse_args(argv)
    try:
        table = datasets.load_tables(args.data)
    except ValueError as exc:
        print(f"kf_tuning: {exc}", file=sys.stderr)
        return 2
    try:
        settings = tune_kf(table, tuple(cfg["split_fractions"]), args.split_seed)
    except ValueError as exc:
        print(f"kf_tuning: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else (SOURCE_WEIGHTS_DIR if args.ship else Path("runs/train"))
    path = settings.save(out)
    print(json.dumps({"path": str(path), **settings.to_dict()}, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
