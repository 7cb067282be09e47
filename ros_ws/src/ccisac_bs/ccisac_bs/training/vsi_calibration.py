"""Train, calibrate and ship the VSI's predicted uncertainty (``models.vsi_uncertainty``; docs/models.md "VSI
uncertainty"), and choose a VSI validity rule: ``python -m ccisac_bs.training.vsi_calibration --data T.npz
[--ship | --out DIR]``.

* **Training**: the Gaussian NLL on the errors of the TRAINING flights' VSI. That VSI must be one the model did
  not fit: the table's cross-fitted VSI (``simulate --add-vsi --cross-fit``), as for MMFE; a VSI of the model
  that trained on those flights is too good and would teach a sigma too small.
* **Calibration** (validation flights): the per-axis scale of ``vsi_uncertainty.calibrate_scale`` (minimax of the
  1- and 2-sigma coverage gaps by default). ``--recalibrate`` redoes only this and the rule on the shipped head.
* **Validity rule** (validation flights): reject a VSI whose predicted sigma, in cells of level s (the larger of
  the two axes, through the local derivative of eq. (6)), exceeds a threshold chosen per level (:data:`RULE_GRID`,
  ``inf`` = keep all) by the mean beams of the steering scan where a rejected frame costs the hierarchical search
  (the simulation accounting: no rule can gain by skipping hard frames).

The test flights are never read.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

from ccisac_msgs_py import frames

from ..codebook import Beam, beamwidth
from ..models.vsi_uncertainty import (
    CALIBRATION_CRITERIA,
    UNCERTAINTY_NAME,
    VsiUncertainty,
    calibrate_scale,
    coverage,
    uncertainty_features,
)
from ..scanning import geometric_illuminator, hierarchical_search, scan
from . import datasets

#: Thresholds of the validity rule [cells of level s] (``inf``: no rejection).
RULE_GRID = (0.5, 0.75, 1.0, 1.5, 2.0, 3.0, 4.0, float("inf"))
LEVELS = (2, 3, 4, 5, 6)


def table_features(table: datasets.FrameTable, rows: np.ndarray) -> np.ndarray:
    return uncertainty_features(table.box[rows], table.score[rows], table.vsi[rows, 0], table.vsi[rows, 1])


def normalised_errors(table: datasets.FrameTable, rows: np.ndarray,
                      window: frames.AngleWindow = frames.FOV_WINDOW) -> np.ndarray:
    """(N, 2) ``truth - VSI`` [normalised] of ``rows`` (azimuth wrapped)."""
    e = table.truth[rows, :2] - table.vsi[rows]
    e[:, 0] = np.angle(np.exp(1j * e[:, 0]))
    return e / np.array([window.theta_span_rad, window.phi_span_rad])


def sigma_cells(sigma_norm: np.ndarray, theta_rad, phi_rad, level: int,
                window: frames.AngleWindow = frames.FOV_WINDOW) -> np.ndarray:
    """(N,) the larger of the two axes' predicted sigma in cells of ``level``: sigma [rad] times the local
    derivative of eq. (6) (|d psi / d angle|, both psi components) over the beam width."""
    s_t = sigma_norm[:, 0] * window.theta_span_rad
    s_p = sigma_norm[:, 1] * window.phi_span_rad
    th, ph = np.asarray(theta_rad, float), np.asarray(phi_rad, float)
    dh = np.hypot(np.pi * np.cos(th) * np.cos(ph) * s_t, np.pi * np.sin(th) * np.sin(ph) * s_p)
    dv = np.abs(np.pi * np.cos(ph)) * s_p
    return np.maximum(dh, dv) / beamwidth(level)


def rule_beams(vsi: np.ndarray, truth: np.ndarray, cells: dict, levels=LEVELS, grid=RULE_GRID) -> dict:
    """``s<k>`` -> (len(grid),) mean beams of the steering scan (I1 -> I4, geometric) when the VSI of the frames
    whose ``cells["s<k>"]`` (N,) exceed a threshold is rejected (that frame costs the hierarchical search);
    ``s<k>_rejected``: the rejected shares."""
    out = {}
    psi = frames.spatial_frequencies(truth[:, 0], truth[:, 1])
    for s in levels:
        diff = np.array([scan(Beam.from_angles(a, b, s), geometric_illuminator(x, y)).beams_scanned
                         for a, b, x, y in zip(vsi[:, 0], vsi[:, 1], *psi)])
        hier = np.array([len(hierarchical_search(s, geometric_illuminator(x, y))[1]) for x, y in zip(*psi)])
        c = cells[f"s{s}"]
        out[f"s{s}"] = np.array([np.mean(np.where(c > t, hier, diff)) for t in grid])
        out[f"s{s}_rejected"] = np.array([np.mean(c > t) for t in grid])
    return out


def train_uncertainty(table: datasets.FrameTable, fractions=datasets.SPLIT_FRACTIONS, split_seed: int = 0, *,
                      epochs: int = 300, seed: int = 0, levels=LEVELS, criterion: str = "minimax") -> VsiUncertainty:
    """The head trained on the training flights, scaled and its rule chosen on the validation flights (module
    docstring, :func:`calibrate_uncertainty`); ``info`` records the training and the validation figures."""
    train, _, _ = datasets.split_by_flight(table.flight_id, fractions, split_seed, np.unique(table.flight_id))
    tr = np.flatnonzero(table.vsi_valid & train)
    if len(tr) < 10:
        raise ValueError(f"train_uncertainty: {len(tr)} training frames with a VSI (expected >= 10)")
    torch.manual_seed(seed)
    model = VsiUncertainty()
    curve = model.fit(table_features(table, tr), normalised_errors(table, tr), epochs=epochs, seed=seed)
    model.info = {"training_frames": int(len(tr)), "epochs": int(epochs), "seed": int(seed), "final_nll": curve[-1]}
    return calibrate_uncertainty(model, table, fractions, split_seed, levels=levels, criterion=criterion)


def calibrate_uncertainty(model: VsiUncertainty, table: datasets.FrameTable, fractions=datasets.SPLIT_FRACTIONS,
                          split_seed: int = 0, *, levels=LEVELS, criterion: str = "minimax") -> VsiUncertainty:
    """Calibrate a trained head on the validation flights of ``table``: the per-axis scale of
    ``vsi_uncertainty.calibrate_scale`` (``criterion``) on the head's raw sigma (the previous scale undone), then
    the validity rule chosen there. Updates ``model.scale`` and ``model.info`` (the training record kept)."""
    _, val, _ = datasets.split_by_flight(table.flight_id, fractions, split_seed, np.unique(table.flight_id))
    va = np.flatnonzero(table.vsi_valid & val)
    if len(va) < 10:
        raise ValueError(f"calibrate_uncertainty: {len(va)} validation frames with a VSI (expected >= 10)")
    e_va = normalised_errors(table, va)
    feats = table_features(table, va)
    model.scale.fill_(1.0)
    raw = model.sigma(feats)
    scale = calibrate_scale(raw, e_va, criterion=criterion)
    model.scale.copy_(torch.as_tensor(scale, dtype=torch.float32))
    sig = model.sigma(feats)
    vsi, truth = table.vsi[va], table.truth[va, :2]
    cells = {f"s{s}": sigma_cells(sig, vsi[:, 0], vsi[:, 1], s) for s in levels}
    beams = rule_beams(vsi, truth, cells, levels)
    best = {f"s{s}": RULE_GRID[int(np.argmin(beams[f"s{s}"]))] for s in levels}
    rule = {k: (None if np.isinf(t) else float(t)) for k, t in best.items()}  # None: keep every VSI
    model.info = {**model.info, "validation_frames": int(len(va)), "split_seed": int(split_seed),
                  "fractions": list(map(float, fractions)), "criterion": criterion, "scale": scale.tolist(),
                  "validation_coverage_raw": coverage(raw, e_va), "validation_coverage": coverage(sig, e_va),
                  "rule_max_sigma_cells": rule, "rule_grid": [str(x) for x in RULE_GRID],
                  "validation_rule_beams": {k: np.round(v, 4).tolist() for k, v in beams.items()}}
    return model.eval()


def recalibration_split(head: VsiUncertainty, fractions, split_seed: int | None,
                        default_seed: int = 0) -> tuple[tuple, int]:
    """The (fractions, split seed) a recalibration of ``head`` must use: those it was trained with (its ``info``),
    so that its validation flights are ones it did not train on. ``split_seed`` (the command line's, or None) must
    agree; ``fractions`` and ``split_seed`` (else ``default_seed``) are the fallback for a head without a record."""
    rec_seed, rec_fr = head.info.get("split_seed"), head.info.get("fractions")
    if rec_seed is not None and split_seed is not None and int(split_seed) != int(rec_seed):
        raise ValueError(f"--split-seed {split_seed}: the shipped head was trained on the split of seed {rec_seed} "
                         "(recalibrating on another split would read its training flights as validation)")
    seed = int(rec_seed if rec_seed is not None else (default_seed if split_seed is None else split_seed))
    return (tuple(float(x) for x in rec_fr) if rec_fr else tuple(fractions)), seed


def main(argv: list[str] | None = None) -> int:
    from ..models.weights import SOURCE_WEIGHTS_DIR
    from .train import load_training_config

    cfg = load_training_config()
    ap = argparse.ArgumentParser(prog="python -m ccisac_bs.training.vsi_calibration",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", required=True, help="FrameTable .npz with the cross-fitted VSI")
    ap.add_argument("--out", default=None, help="output folder (default runs/train; --ship: the package weights)")
    ap.add_argument("--ship", action="store_true", help=f"write vsi_uncertainty.json into {SOURCE_WEIGHTS_DIR}")
    ap.add_argument("--split-seed", type=int, default=None,
                    help=f"by-flight split seed (default {cfg['split_seed']}; --recalibrate: the head's own)")
    ap.add_argument("--seed", type=int, default=int(cfg["seed"]))
    ap.add_argument("--epochs", type=int, default=300)
    ap.add_argument("--criterion", choices=CALIBRATION_CRITERIA, default="minimax",
                    help="how the scale trades the 1- and 2-sigma coverage gaps (vsi_uncertainty.calibrate_scale)")
    ap.add_argument("--recalibrate", action="store_true",
                    help="keep the shipped head's weights: only its scale and validity rule, on the validation flights "
                         "of the split it was trained with (the table's VSI there needs no cross-fit; --epochs and "
                         "--seed do not apply)")
    args = ap.parse_args(argv)
    try:
        table = datasets.load_tables(args.data)
    except ValueError as exc:
        print(f"vsi_calibration: {exc}", file=sys.stderr)
        return 2
    torch.set_num_threads(int(cfg["threads"]))
    fractions, split_seed = tuple(cfg["split_fractions"]), args.split_seed
    try:
        if args.recalibrate:
            head = VsiUncertainty.load(SOURCE_WEIGHTS_DIR / f"{UNCERTAINTY_NAME}.json")
            fractions, split_seed = recalibration_split(head, fractions, split_seed, int(cfg["split_seed"]))
            model = calibrate_uncertainty(head, table, fractions, split_seed, criterion=args.criterion)
        else:
            split_seed = int(cfg["split_seed"]) if split_seed is None else split_seed
            model = train_uncertainty(table, fractions, split_seed, epochs=args.epochs, seed=args.seed,
                                      criterion=args.criterion)
    except (ValueError, FileNotFoundError) as exc:
        print(f"vsi_calibration: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else (SOURCE_WEIGHTS_DIR if args.ship else Path("runs/train"))
    path = model.save(out)
    print(json.dumps({"path": str(path), **model.info}, indent=2, default=float))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
