"""The VSI posterior of posterior-ordered scanning, chosen on the validation flights (docs/models.md
"Posterior-ordered scanning"): ``python -m ccisac_bs.training.vsi_posterior --data T.npz [--ship | --out DIR]``.

Until V2EDA predicts its own uncertainty, the posterior of the truth around a VSI is one distribution of the
error ``truth - VSI`` measured on the validation flights (every frame with a VSI: the tail included), in one of
three forms (:data:`POSTERIOR_KINDS`): a Gaussian per axis with the RMSE as sigma, a Gaussian with the robust
sigma (1.4826 x the median absolute deviation: the core of the error, not its tail), or the measured errors
themselves (``vsi.VsiPosterior.empirical``). The form and, per level s, the mass bound of
``scanning.posterior_scan`` (:data:`BOUND_GRID`) are chosen by the mean beams scanned (geometric hit, the
simulation accounting) on the validation flights, two-fold by flight: a fold's frames are scanned with the
posterior of the other fold's errors, so no frame's own error is in its posterior. The shipped posterior is the
chosen form fitted on every validation error; ``weights/vsi_posterior.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ccisac_msgs_py import frames

from ..codebook import Beam, beam_index
from ..scanning import geometric_illuminator, hierarchical_search, scan
from ..vsi import VsiPosterior
from . import datasets

#: The name of the shipped file (``<weights dir>/vsi_posterior.json``).
POSTERIOR_NAME = "vsi_posterior"
#: The forms of the posterior (module docstring).
POSTERIOR_KINDS = ("gaussian_rmse", "gaussian_robust", "empirical")
#: The mass bounds tried per level (documented choice).
BOUND_GRID = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 0.98, 0.99, 1.0)
#: The codebook levels of the study (paper Table 2).
LEVELS = (2, 3, 4, 5, 6)
#: 1.4826 x MAD estimates the sigma of a Gaussian core.
MAD_TO_SIGMA = 1.4826


def vsi_errors(table: datasets.FrameTable, mask=None) -> tuple[np.ndarray, np.ndarray]:
    """``(rows, errors)``: the rows of ``table`` (within ``mask``) with a VSI and ``truth - VSI`` (N, 2) [rad]
    (azimuth wrapped)."""
    ok = table.vsi_valid if mask is None else table.vsi_valid & np.asarray(mask, bool)
    rows = np.flatnonzero(ok)
    e = table.truth[rows, :2] - table.vsi[rows]
    e[:, 0] = np.angle(np.exp(1j * e[:, 0]))
    return rows, e


def fit_posterior(errors: np.ndarray, kind: str) -> VsiPosterior:
    """The posterior of ``kind`` (:data:`POSTERIOR_KINDS`) from the errors (N, 2) [rad]."""
    e = np.asarray(errors, dtype=float)
    if len(e) < 2:
        raise ValueError(f"fit_posterior: expected at least 2 errors, got {len(e)}")
    if kind == "gaussian_rmse":
        return VsiPosterior.gaussian(*np.sqrt(np.mean(e**2, axis=0)), info={"kind": kind, "n": len(e)})
    if kind == "gaussian_robust":
        sig = MAD_TO_SIGMA * np.median(np.abs(e - np.median(e, axis=0)), axis=0)
        return VsiPosterior.gaussian(*np.maximum(sig, 1e-6), info={"kind": kind, "n": len(e)})
    if kind == "empirical":
        return VsiPosterior.empirical(e, info={"kind": kind, "n": len(e)})
    raise ValueError(f"posterior kind: expected one of {POSTERIOR_KINDS}, got {kind!r}")


def posterior_beams(cells: np.ndarray, mass: np.ndarray, truth_cell: tuple[int, int], hierarchical_beams: int,
                    bounds) -> np.ndarray:
    """Beams ``scanning.posterior_scan`` illuminates (geometric hit) for each of ``bounds``, without running it:
    the truth's rank ``r`` in ``cells`` hits with ``r + 1`` beams unless the scan stopped before it (the first
    ``k`` cells hold ``bound`` of the mass), which costs ``k + hierarchical_beams`` (the fallback to the truth)."""
    cum = np.cumsum(mass)
    stop = np.minimum(np.searchsorted(cum, np.asarray(bounds, float)) + 1, len(cells))  # beams tried
    hit = np.flatnonzero((cells[:, 0] == truth_cell[0]) & (cells[:, 1] == truth_cell[1]))
    r = int(hit[0]) if len(hit) else len(cells) + 1
    return np.where(r < stop, r + 1, stop + hierarchical_beams)


def _truth_cells(truth: np.ndarray, level: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) the truth's cell at ``level`` and (N,) the beams of the hierarchical search to it."""
    psi_h, psi_v = frames.spatial_frequencies(truth[:, 0], truth[:, 1])
    cells = np.stack([beam_index(psi_h, level)[0], beam_index(psi_v, level)[0]], -1)
    h = np.array([len(hierarchical_search(level, geometric_illuminator(float(a), float(b)))[1])
                  for a, b in zip(psi_h, psi_v)])
    return cells, h


def evaluate_posterior(post: VsiPosterior, vsi: np.ndarray, truth: np.ndarray, levels=LEVELS,
                       bounds=BOUND_GRID) -> dict:
    """``s<level>`` -> (len(bounds),) mean beams of the posterior scan over the frames (``vsi``, ``truth`` (N, 2)
    [rad]), and ``s<level>_diffusive``: the I1 -> I4 scan's mean on the same frames."""
    out = {}
    for s in levels:
        tcell, h = _truth_cells(truth, s)
        beams = np.zeros(len(bounds))
        for j in range(len(vsi)):
            cells, mass = post.cell_masses(float(vsi[j, 0]), float(vsi[j, 1]), s)
            beams += posterior_beams(cells, mass, tuple(tcell[j]), int(h[j]), bounds)
        out[f"s{s}"] = beams / max(len(vsi), 1)
        psi = frames.spatial_frequencies(truth[:, 0], truth[:, 1])
        out[f"s{s}_diffusive"] = float(np.mean([scan(Beam.from_angles(a, b, s), geometric_illuminator(x, y))
                                                .beams_scanned for a, b, x, y in zip(vsi[:, 0], vsi[:, 1], *psi)]))
    return out


def choose_posterior(table: datasets.FrameTable, fractions=datasets.SPLIT_FRACTIONS, split_seed: int = 0,
                     levels=LEVELS, bounds=BOUND_GRID, kinds=POSTERIOR_KINDS) -> dict:
    """The posterior and the mass bound per level chosen on the validation flights (module docstring):
    ``{"posterior": VsiPosterior, "mass_bound": {"s<k>": bound}, "info": validation figures}``."""
    val = datasets.split_by_flight(table.flight_id, fractions, split_seed, np.unique(table.flight_id))[1]
    rows, err = vsi_errors(table, val)
    if len(rows) < 4:
        raise ValueError(f"choose_posterior: {len(rows)} validation frames with a VSI (expected >= 4)")
    flights = np.unique(table.flight_id[rows])
    fold_of = {int(f): i % 2 for i, f in enumerate(np.random.default_rng((split_seed, 2)).permutation(flights))}
    fold = np.array([fold_of[int(f)] for f in table.flight_id[rows]])
    if len(np.unique(fold)) < 2:
        fold = np.arange(len(rows)) % 2  # one validation flight: folds by frame
    vsi, truth = table.vsi[rows], table.truth[rows, :2]
    scores = {}
    for kind in kinds:
        tot = {f"s{s}": np.zeros(len(bounds)) for s in levels}
        diff = {f"s{s}": 0.0 for s in levels}
        for k in (0, 1):
            post = fit_posterior(err[fold != k], kind)
            ev = evaluate_posterior(post, vsi[fold == k], truth[fold == k], levels, bounds)
            w = np.sum(fold == k) / len(rows)
            for s in levels:
                tot[f"s{s}"] += w * ev[f"s{s}"]
                diff[f"s{s}"] += w * ev[f"s{s}_diffusive"]
        scores[kind] = {"beams": tot, "diffusive": diff}
    best = min(kinds, key=lambda k: sum(float(np.min(v)) for v in scores[k]["beams"].values()))
    sc = scores[best]
    mass_bound = {key: float(bounds[int(np.argmin(v))]) for key, v in sc["beams"].items()}
    info = {"kind": best, "validation_frames": int(len(rows)), "validation_flights": int(len(flights)),
            "split_seed": int(split_seed), "fractions": list(map(float, fractions)), "bounds": list(bounds),
            "error_rmse_deg": np.degrees(np.sqrt(np.mean(err**2, axis=0))).tolist(),
            "validation_beams": {k: {key: [round(float(x), 4) for x in v] for key, v in scores[k]["beams"].items()}
                                 for k in kinds},
            "validation_diffusive_beams": {key: round(float(v), 4) for key, v in sc["diffusive"].items()},
            "validation_chosen_beams": {key: round(float(np.min(v)), 4) for key, v in sc["beams"].items()}}
    return {"posterior": fit_posterior(err, best), "mass_bound": mass_bound, "info": info}


def save_posterior(choice: dict, directory: str | Path) -> Path:
    path = Path(directory) / f"{POSTERIOR_NAME}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    d = {"name": POSTERIOR_NAME, "format_version": 1, "posterior": choice["posterior"].to_dict(),
         "mass_bound": choice["mass_bound"], "info": choice["info"]}
    path.write_text(json.dumps(d, sort_keys=True) + "\n")
    return path


def load_posterior(path: str | Path) -> dict:
    """``{"posterior": VsiPosterior, "mass_bound": {"s<k>": bound}, "info": ...}`` from ``path``
    (``FileNotFoundError`` / ``ValueError`` naming the file)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"VSI posterior: no file {path}")
    try:
        d = json.loads(path.read_text())
        if d.get("name") != POSTERIOR_NAME:
            raise ValueError(f"expected name {POSTERIOR_NAME!r}, got {d.get('name')!r}")
        return {"posterior": VsiPosterior.from_dict(d["posterior"]), "mass_bound": dict(d["mass_bound"]),
                "info": d.get("info", {})}
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"VSI posterior {path}: {exc}") from None


def main(argv: list[str] | None = None) -> int:
    from ..models.weights import SOURCE_WEIGHTS_DIR
    from .train import load_training_config

    cfg = load_training_config()
    ap = argparse.ArgumentParser(prog="python -m ccisac_bs.training.vsi_posterior",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", required=True, help="FrameTable .npz files with the VSI (simulate --add-vsi)")
    ap.add_argument("--out", default=None, help="output folder (default runs/train; --ship: the package weights)")
    ap.add_argument("--ship", action="store_true", help=f"write vsi_posterior.json into {SOURCE_WEIGHTS_DIR}")
    ap.add_argument("--split-seed", type=int, default=int(cfg["split_seed"]))
    args = ap.parse_args(argv)
    try:
        table = datasets.load_tables(args.data)
    except ValueError as exc:
        print(f"vsi_posterior: {exc}", file=sys.stderr)
        return 2
    try:
        choice = choose_posterior(table, tuple(cfg["split_fractions"]), args.split_seed)
    except ValueError as exc:
        print(f"vsi_posterior: {exc}", file=sys.stderr)
        return 2
    out = Path(args.out) if args.out else (SOURCE_WEIGHTS_DIR if args.ship else Path("runs/train"))
    path = save_posterior(choice, out)
    print(json.dumps({"path": str(path), "mass_bound": choice["mass_bound"], **choice["info"]}, indent=2))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
