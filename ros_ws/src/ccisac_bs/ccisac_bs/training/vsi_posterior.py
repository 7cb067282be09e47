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

``--what sigma``: a posterior per VSI from the uncertainty head's predicted (calibrated) sigma
(``models.vsi_uncertainty``): the measured errors in units of a per-VSI scale from that sigma, or a Gaussian of it
(:data:`SIGMA_POSTERIOR_KINDS`), with per level the mass bound and a rejection threshold on the predicted sigma (a
rejected VSI costs the hierarchical search), chosen the same way; shipped (``weights/vsi_posterior_sigma.json``)
only if its validation beams (summed over the levels) beat the fixed posterior's. ``--what track``: the posterior
around each tracking method's predicted angle in the closed loop's posterior scan (``weights/vsi_posterior_track.json``,
:func:`choose_track_posteriors`). ``--split-flights N``: the split is over flights 0..N-1 (a table of some of them,
e.g. the validation flights only).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from ccisac_msgs_py import frames

from ..codebook import Beam, beam_index
from ..scanning import diffusive_sets, geometric_illuminator, hierarchical_search, scan
from ..vsi import ScanPosteriors, VsiPosterior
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


def posterior_then_diffusive_beams(cells: np.ndarray, mass: np.ndarray, truth_cell: tuple[int, int],
                                   hierarchical_beams: int, bounds, level: int) -> np.ndarray:
    """:func:`posterior_beams` of ``scanning.posterior_scan(..., then_diffusive=True)``: after the posterior's
    ``k`` beams, eq. (13)'s I1 -> I4 around the first cell, the ones not yet lit, before the hierarchical search."""
    cum = np.cumsum(mass)
    stops = np.minimum(np.searchsorted(cum, np.asarray(bounds, float)) + 1, len(cells))
    hit = np.flatnonzero((cells[:, 0] == truth_cell[0]) & (cells[:, 1] == truth_cell[1]))
    r = int(hit[0]) if len(hit) else len(cells) + 1
    seq = [(b.m_h, b.m_v) for cand in diffusive_sets(Beam(level, int(cells[0, 0]), int(cells[0, 1]))) for b in cand]
    truth_cell = (int(truth_cell[0]), int(truth_cell[1]))
    out = np.zeros(len(stops), dtype=int)
    for i, k in enumerate(stops):
        if r < k:
            out[i] = r + 1
            continue
        lit = {(int(h), int(v)) for h, v in cells[:k]}
        rest = [c for c in seq if c not in lit]
        out[i] = k + (rest.index(truth_cell) + 1 if truth_cell in rest else len(rest) + hierarchical_beams)
    return out


def _truth_cells(truth: np.ndarray, level: int) -> tuple[np.ndarray, np.ndarray]:
    """(N, 2) the truth's cell at ``level`` and (N,) the beams of the hierarchical search to it."""
    psi_h, psi_v = frames.spatial_frequencies(truth[:, 0], truth[:, 1])
    cells = np.stack([beam_index(psi_h, level)[0], beam_index(psi_v, level)[0]], -1)
    h = np.array([len(hierarchical_search(level, geometric_illuminator(float(a), float(b)))[1])
                  for a, b in zip(psi_h, psi_v)])
    return cells, h


def evaluate_posterior(post: VsiPosterior, vsi: np.ndarray, truth: np.ndarray, levels=LEVELS,
                       bounds=BOUND_GRID, then_diffusive: bool = False) -> dict:
    """``s<level>`` -> (len(bounds),) mean beams of the posterior scan over the frames (``vsi``, ``truth`` (N, 2)
    [rad]; ``then_diffusive``: ``scanning.posterior_scan``'s), and ``s<level>_diffusive``: the I1 -> I4 scan's mean
    on the same frames."""
    out = {}
    for s in levels:
        tcell, h = _truth_cells(truth, s)
        beams = np.zeros(len(bounds))
        for j in range(len(vsi)):
            cells, mass = post.cell_masses(float(vsi[j, 0]), float(vsi[j, 1]), s)
            if then_diffusive:
                beams += posterior_then_diffusive_beams(cells, mass, tuple(tcell[j]), int(h[j]), bounds, s)
            else:
                beams += posterior_beams(cells, mass, tuple(tcell[j]), int(h[j]), bounds)
        out[f"s{s}"] = beams / max(len(vsi), 1)
        psi = frames.spatial_frequencies(truth[:, 0], truth[:, 1])
        out[f"s{s}_diffusive"] = float(np.mean([scan(Beam.from_angles(a, b, s), geometric_illuminator(x, y))
                                                .beams_scanned for a, b, x, y in zip(vsi[:, 0], vsi[:, 1], *psi)]))
    return out


def choose_posterior(table: datasets.FrameTable, fractions=datasets.SPLIT_FRACTIONS, split_seed: int = 0,
                     levels=LEVELS, bounds=BOUND_GRID, kinds=POSTERIOR_KINDS, flights=None) -> dict:
    """The posterior and the mass bound per level chosen on the validation flights (module docstring):
    ``{"posterior": VsiPosterior, "mass_bound": {"s<k>": bound}, "info": validation figures}``. ``flights``: every
    flight id of the split (default: the table's; pass them for a table of some flights only)."""
    rows, err, fold, vsi, truth = _validation_frames(table, fractions, split_seed, flights, "choose_posterior")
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
    info = {"kind": best, "validation_frames": int(len(rows)),
            "validation_flights": int(len(np.unique(table.flight_id[rows]))),
            "split_seed": int(split_seed), "fractions": list(map(float, fractions)), "bounds": list(bounds),
            "error_rmse_deg": np.degrees(np.sqrt(np.mean(err**2, axis=0))).tolist(),
            "validation_beams": {k: {key: [round(float(x), 4) for x in v] for key, v in scores[k]["beams"].items()}
                                 for k in kinds},
            "validation_diffusive_beams": {key: round(float(v), 4) for key, v in sc["diffusive"].items()},
            "validation_chosen_beams": {key: round(float(np.min(v)), 4) for key, v in sc["beams"].items()}}
    return {"posterior": fit_posterior(err, best), "mass_bound": mass_bound, "info": info}


# --- the predicted-sigma posterior (docs/models.md "Posterior-ordered scanning") -------------------------------

#: The shipped predicted-sigma posterior (``<weights dir>/vsi_posterior_sigma.json``).
SIGMA_POSTERIOR_NAME = "vsi_posterior_sigma"
#: Its forms, both in units of a per-VSI scale from the VSI's predicted (calibrated) sigma ``s``
#: (``models.vsi_uncertainty``; :func:`sigma_scale`), scaled per VSI by it (``VsiPosterior.scaled``):
#: ``gaussian_sigma``: a Gaussian per axis of the predicted sigma itself; ``empirical_sigma``: the measured errors
#: divided by their scale (the error's shape, heavy tail included), the scale ``s_ref (s / s_ref)^g`` with a power
#: ``g`` of :data:`SIGMA_POWERS` (``g = 1``: the predicted sigma; ``g -> 0`` would be the fixed posterior) and
#: ``s_ref`` the median predicted sigma per axis of the validation frames.
SIGMA_POSTERIOR_KINDS = ("gaussian_sigma", "empirical_sigma")
#: The powers ``g`` of the ``empirical_sigma`` form tried on the validation flights (documented choice).
SIGMA_POWERS = (0.25, 0.5, 0.75, 1.0)


def predicted_sigma_rad(unc, table: datasets.FrameTable, rows: np.ndarray,
                        window: frames.AngleWindow = frames.FOV_WINDOW) -> np.ndarray:
    """(N, 2) the calibrated predicted sigma [rad] (theta, phi) of the VSI of ``rows`` (``unc``: a
    ``models.vsi_uncertainty.VsiUncertainty``; its sigma is in normalised units, times the window's spans)."""
    from .vsi_calibration import table_features

    sig = unc.sigma(table_features(table, rows))
    return sig * np.array([window.theta_span_rad, window.phi_span_rad])


def sigma_scale(sigma: np.ndarray, power: float, reference) -> np.ndarray:
    """(N, 2) the per-VSI scale [rad] ``reference (sigma / reference)^power`` of the predicted ``sigma`` (N, 2) [rad]
    (``reference`` (2,) [rad]; ``power`` 1: the predicted sigma itself)."""
    ref = np.asarray(reference, float)
    return ref * (np.maximum(np.asarray(sigma, float), 1e-9) / ref) ** float(power)


def fit_unit_posterior(errors: np.ndarray, scale: np.ndarray, kind: str, power: float = 1.0) -> VsiPosterior:
    """The posterior of ``kind`` (:data:`SIGMA_POSTERIOR_KINDS`) in units of the per-VSI scale, from the errors
    (N, 2) [rad] and their scale (N, 2) [rad] (:func:`sigma_scale`)."""
    if kind == "gaussian_sigma":
        return VsiPosterior.gaussian(1.0, 1.0, info={"kind": kind, "power": 1.0})
    if kind == "empirical_sigma":
        z = np.asarray(errors, float) / np.maximum(np.asarray(scale, float), 1e-9)
        if len(z) < 2:
            raise ValueError(f"fit_unit_posterior: expected at least 2 errors, got {len(z)}")
        return VsiPosterior(z, None, "empirical", {"kind": kind, "power": float(power), "n": len(z)})
    raise ValueError(f"sigma posterior kind: expected one of {SIGMA_POSTERIOR_KINDS}, got {kind!r}")


def sigma_posterior_beams(unit: VsiPosterior, vsi: np.ndarray, truth: np.ndarray, sigma: np.ndarray,
                          sigma_cells: dict, levels=LEVELS, bounds=BOUND_GRID, thresholds=None) -> dict:
    """``s<k>`` -> (len(thresholds), len(bounds)) mean beams (geometric hit) of the posterior scan with ``unit``
    scaled by each frame's ``sigma`` (N, 2) [rad] around its ``vsi`` (N, 2) [rad], a VSI whose
    ``sigma_cells["s<k>"]`` (N,) exceeds the threshold being rejected (it costs the hierarchical search), and
    ``s<k>_rejected`` (len(thresholds),) the rejected shares. ``thresholds``: ``vsi_calibration.RULE_GRID``."""
    from .vsi_calibration import RULE_GRID

    thresholds = RULE_GRID if thresholds is None else thresholds
    out = {}
    for s in levels:
        tcell, h = _truth_cells(truth, s)
        per = np.zeros((len(vsi), len(bounds)))
        for j in range(len(vsi)):
            cells, mass = unit.scaled(*sigma[j]).cell_masses(float(vsi[j, 0]), float(vsi[j, 1]), s)
            per[j] = posterior_beams(cells, mass, tuple(tcell[j]), int(h[j]), bounds)
        c = sigma_cells[f"s{s}"]
        out[f"s{s}"] = np.array([np.where((c > t)[:, None], h[:, None], per).mean(0) for t in thresholds])
        out[f"s{s}_rejected"] = np.array([np.mean(c > t) for t in thresholds])
    return out


def sigma_forms(kinds=SIGMA_POSTERIOR_KINDS, powers=SIGMA_POWERS) -> list[tuple[str, float]]:
    """The (kind, power) forms tried: ``gaussian_sigma`` at power 1, ``empirical_sigma`` at each power."""
    return [(k, 1.0) for k in kinds if k == "gaussian_sigma"] + [(k, float(g)) for k in kinds
                                                                   if k == "empirical_sigma" for g in powers]


def choose_sigma_posterior(table: datasets.FrameTable, unc, fractions=datasets.SPLIT_FRACTIONS, split_seed: int = 0,
                           levels=LEVELS, bounds=BOUND_GRID, kinds=SIGMA_POSTERIOR_KINDS, powers=SIGMA_POWERS,
                           fixed: dict | None = None, flights=None) -> dict:
    """The predicted-sigma posterior (:data:`SIGMA_POSTERIOR_KINDS`, :data:`SIGMA_POWERS`), per level its mass bound
    and a rejection threshold on the predicted sigma in cells (``vsi_calibration.RULE_GRID``, ``inf`` = keep all),
    chosen by the mean beams on the validation flights, two-fold by flight as :func:`choose_posterior` (a fold's
    frames scanned with the unit posterior of the other fold's errors; the form is the one of the lowest sum over
    the levels). ``fixed``: :func:`choose_posterior`'s choice on the same table, whose validation beams are recorded
    beside (``better_than_fixed``: the sum over the levels is lower). ``flights``: every flight id of the split
    (default: the table's). Returns ``{"unit": VsiPosterior, "power", "reference_rad", "mass_bound": {"s<k>": b},
    "max_sigma_cells": {"s<k>": t | None}, "info": ...}``."""
    from .vsi_calibration import RULE_GRID, sigma_cells

    rows, err, fold, vsi, truth = _validation_frames(table, fractions, split_seed, flights, "choose_sigma_posterior")
    sig = predicted_sigma_rad(unc, table, rows)
    ref = np.median(sig, axis=0)
    sig_norm = sig / np.array([frames.FOV_WINDOW.theta_span_rad, frames.FOV_WINDOW.phi_span_rad])
    cells = {f"s{s}": sigma_cells(sig_norm, vsi[:, 0], vsi[:, 1], s) for s in levels}
    scores = {}
    for kind, power in sigma_forms(kinds, powers):
        scale = sigma_scale(sig, power, ref)
        tot = {f"s{s}": np.zeros((len(RULE_GRID), len(bounds))) for s in levels}
        for k in (0, 1):
            m = fold == k
            unit = fit_unit_posterior(err[~m], scale[~m], kind, power)
            ev = sigma_posterior_beams(unit, vsi[m], truth[m], scale[m], {key: c[m] for key, c in cells.items()},
                                       levels, bounds, RULE_GRID)
            for s in levels:
                tot[f"s{s}"] += (m.sum() / len(rows)) * ev[f"s{s}"]
        scores[f"{kind}^{power:g}"] = (kind, power, tot)
    best_key = min(scores, key=lambda k: sum(float(np.min(v)) for v in scores[k][2].values()))
    best, best_power, best_scores = scores[best_key]
    mass_bound, max_cells, chosen, rejected = {}, {}, {}, {}
    for key, v in best_scores.items():
        ti, bi = np.unravel_index(int(np.argmin(v)), v.shape)
        mass_bound[key] = float(bounds[bi])
        max_cells[key] = None if np.isinf(RULE_GRID[ti]) else float(RULE_GRID[ti])
        chosen[key] = round(float(v[ti, bi]), 4)
        rejected[key] = round(float(np.mean(cells[key] > RULE_GRID[ti])), 4)
    info = {"kind": best, "power": best_power, "reference_sigma_rad": ref.tolist(),
            "validation_frames": int(len(rows)), "validation_flights": int(len(np.unique(
                table.flight_id[rows]))), "split_seed": int(split_seed), "fractions": list(map(float, fractions)),
            "bounds": list(bounds), "rule_grid": [str(x) for x in RULE_GRID],
            "uncertainty_scale": unc.info.get("scale"),
            "validation_beams_best_per_form": {k: {key: round(float(np.min(v)), 4) for key, v in sc[2].items()}
                                               for k, sc in scores.items()},
            "validation_chosen_beams": chosen, "validation_rejected": rejected}
    if fixed is not None:
        fb = {key: round(float(np.min(v)), 4) for key, v in fixed["info"]["validation_beams"][fixed["info"]["kind"]]
              .items()}
        info["validation_fixed_beams"] = fb
        info["better_than_fixed"] = bool(sum(chosen.values()) < sum(fb[k] for k in chosen))
    return {"unit": fit_unit_posterior(err, sigma_scale(sig, best_power, ref), best, best_power),
            "power": float(best_power), "reference_rad": ref.tolist(), "mass_bound": mass_bound,
            "max_sigma_cells": max_cells, "info": info}


def save_sigma_posterior(choice: dict, directory: str | Path) -> Path:
    return _save_named(directory, SIGMA_POSTERIOR_NAME, {
        "unit_posterior": choice["unit"].to_dict(), "power": choice["power"], "reference_rad": choice["reference_rad"],
        "mass_bound": choice["mass_bound"], "max_sigma_cells": choice["max_sigma_cells"], "info": choice["info"]})


def _save_named(directory: str | Path, name: str, body: dict) -> Path:
    """``directory/<name>.json``: ``body`` with its ``name`` and ``format_version`` 1 (the reader of
    :func:`_load_named`), keys sorted."""
    path = Path(directory) / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps({"name": name, "format_version": 1, **body}, sort_keys=True) + "\n")
    return path


def _load_named(path: str | Path, name: str, what: str, parse):
    """``parse(d)`` of the JSON file ``path`` whose ``name`` is ``name``; ``FileNotFoundError`` / ``ValueError``
    naming ``what`` and the file (a missing key, a wrong type or name)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what}: no file {path}")
    try:
        d = json.loads(path.read_text())
        if d.get("name") != name:
            raise ValueError(f"expected name {name!r}, got {d.get('name')!r}")
        return parse(d)
    except (KeyError, TypeError, ValueError) as exc:
        raise ValueError(f"{what} {path}: {exc}") from None


def load_sigma_posterior(path: str | Path) -> dict:
    """:func:`choose_sigma_posterior`'s dict from ``path`` (``FileNotFoundError`` / ``ValueError`` naming it)."""
    return _load_named(path, SIGMA_POSTERIOR_NAME, "VSI sigma posterior", lambda d: {
        "unit": VsiPosterior.from_dict(d["unit_posterior"]), "power": float(d["power"]),
        "reference_rad": [float(x) for x in d["reference_rad"]], "mass_bound": dict(d["mass_bound"]),
        "max_sigma_cells": dict(d["max_sigma_cells"]), "info": d.get("info", {})})


# --- the tracking posterior of the closed loop's posterior scan (docs/models.md "Posterior-ordered scanning") ---

#: The shipped tracking posteriors (``<weights dir>/vsi_posterior_track.json``).
TRACK_POSTERIOR_NAME = "vsi_posterior_track"
#: The tracking posterior's forms (:func:`fit_posterior`): a Gaussian per axis of the RMSE or of the robust sigma.
TRACK_POSTERIOR_KINDS = ("gaussian_rmse", "gaussian_robust")


def choose_track_posteriors(table: datasets.FrameTable, methods, fractions=datasets.SPLIT_FRACTIONS,
                            split_seed: int = 0, levels=LEVELS, bounds=BOUND_GRID, flights=None) -> dict:
    """Per tracking method (cli names, ``models.robust.Predictor.from_weights``), the posterior of the truth around
    its predicted angle in a TRACK / LOST slot: a Gaussian per axis whose sigma is the method's error measured on
    the validation flights' windows (``datasets.mmfe_windows(complete=False)``: every window with a valid current
    VSI and the truth in the FoV window, the Echo-only fallback included): the RMSE or the robust sigma
    (:data:`TRACK_POSTERIOR_KINDS`, the lower sum over the levels of the mean beams), and per level the mass bound
    of the lowest mean beams (geometric hit) on the same windows, of the tracker's scan
    (``scanning.posterior_scan(..., then_diffusive=vsi.ScanPosteriors.track_then_diffusive)``).
    ``{method: {"kind", "sigma_rad", "mass_bound", "windows", "rmse_deg", "validation_beams",
    "validation_diffusive_beams"}}``."""
    from ccisac_msgs_py.types import Method

    from ..models.robust import Predictor

    val = _validation_mask(table, fractions, split_seed, flights)
    win = datasets.mmfe_windows(table.select(val), complete=False)
    truth = win["truth"]
    out = {}
    for name in methods:
        p = Predictor.from_weights(Method.from_cli_name(name)).predict(win["window"])
        ok = np.asarray(p.valid, bool)
        pred = np.stack([p.theta_rad, p.phi_rad], -1)[ok]
        t = truth[ok]
        e = t - pred
        e[:, 0] = np.angle(np.exp(1j * e[:, 0]))
        fits = {kind: fit_posterior(e, kind) for kind in TRACK_POSTERIOR_KINDS}
        evs = {kind: (post, evaluate_posterior(post, pred, t, levels, bounds,
                                               then_diffusive=ScanPosteriors.track_then_diffusive))
               for kind, post in fits.items()}
        kind = min(evs, key=lambda k: sum(float(np.min(evs[k][1][f"s{s}"])) for s in levels))
        post, ev = evs[kind]
        sigma = post.info["sigma_rad"]
        out[name] = {"kind": kind, "sigma_rad": [float(x) for x in sigma], "windows": int(ok.sum()),
                     "rmse_deg": np.degrees(np.sqrt(np.mean(e**2, axis=0))).round(4).tolist(),
                     "validation_beams_per_kind": {k: {f"s{s}": round(float(np.min(v[1][f"s{s}"])), 4)
                                                       for s in levels} for k, v in evs.items()},
                     "mass_bound": {f"s{s}": float(bounds[int(np.argmin(ev[f"s{s}"]))]) for s in levels},
                     "validation_beams": {f"s{s}": round(float(np.min(ev[f"s{s}"])), 4) for s in levels},
                     "validation_diffusive_beams": {f"s{s}": round(float(ev[f"s{s}_diffusive"]), 4) for s in levels}}
    return out


def save_track_posteriors(choice: dict, directory: str | Path, info: dict | None = None) -> Path:
    return _save_named(directory, TRACK_POSTERIOR_NAME, {"methods": choice, "info": info or {}})


def load_track_posteriors(path: str | Path) -> dict:
    """``{method: {"posterior": VsiPosterior (Gaussian), "mass_bound": {"s<k>": b}}}`` from ``path``
    (``FileNotFoundError`` / ``ValueError`` naming it)."""
    return _load_named(path, TRACK_POSTERIOR_NAME, "tracking posterior", lambda d: {
        m: {"posterior": VsiPosterior.gaussian(*v["sigma_rad"], info={"method": m}),
            "mass_bound": dict(v["mass_bound"])} for m, v in d["methods"].items()})


def _validation_frames(table: datasets.FrameTable, fractions, split_seed: int, flights, caller: str):
    """The validation frames with a VSI that a choice reads: ``(rows, errors (N, 2) [rad], fold (N,) in {0, 1},
    vsi (N, 2) [rad], truth (N, 2) [rad])`` (:func:`_validation_mask`, :func:`vsi_errors`, :func:`_folds`); fewer
    than 4 is an error naming ``caller``."""
    rows, err = vsi_errors(table, _validation_mask(table, fractions, split_seed, flights))
    if len(rows) < 4:
        raise ValueError(f"{caller}: {len(rows)} validation frames with a VSI (expected >= 4)")
    return rows, err, _folds(table.flight_id[rows], split_seed), table.vsi[rows], table.truth[rows, :2]


def _validation_mask(table: datasets.FrameTable, fractions, split_seed: int, flights=None) -> np.ndarray:
    """The rows of ``table`` on the validation flights of the by-flight split over ``flights`` (every flight id of
    the split; default: the table's)."""
    all_flights = np.unique(table.flight_id) if flights is None else np.asarray(flights)
    return datasets.split_by_flight(table.flight_id, fractions, split_seed, all_flights)[1]


def _folds(flight_id: np.ndarray, split_seed: int) -> np.ndarray:
    """Two folds by flight over the frames' ``flight_id`` (by frame when there is one flight)."""
    flights = np.unique(flight_id)
    fold_of = {int(f): i % 2 for i, f in enumerate(np.random.default_rng((split_seed, 2)).permutation(flights))}
    fold = np.array([fold_of[int(f)] for f in flight_id])
    return fold if len(np.unique(fold)) == 2 else np.arange(len(flight_id)) % 2


def save_posterior(choice: dict, directory: str | Path) -> Path:
    return _save_named(directory, POSTERIOR_NAME, {"posterior": choice["posterior"].to_dict(),
                                                   "mass_bound": choice["mass_bound"], "info": choice["info"]})


def load_posterior(path: str | Path) -> dict:
    """``{"posterior": VsiPosterior, "mass_bound": {"s<k>": bound}, "info": ...}`` from ``path``
    (``FileNotFoundError`` / ``ValueError`` naming the file)."""
    return _load_named(path, POSTERIOR_NAME, "VSI posterior", lambda d: {
        "posterior": VsiPosterior.from_dict(d["posterior"]), "mass_bound": dict(d["mass_bound"]),
        "info": d.get("info", {})})


#: What the CLI chooses (``--what``).
WHATS = ("fixed", "sigma", "track")


def main(argv: list[str] | None = None) -> int:
    from ..models.weights import SOURCE_WEIGHTS_DIR
    from .train import load_training_config

    cfg = load_training_config()
    ap = argparse.ArgumentParser(prog="python -m ccisac_bs.training.vsi_posterior",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", required=True, help="FrameTable .npz files with the VSI (simulate --add-vsi)")
    ap.add_argument("--what", choices=WHATS, default="fixed",
                    help="fixed: one measured error distribution (vsi_posterior.json); sigma: the posterior of the "
                         "predicted sigma (vsi_posterior_sigma.json, shipped only if it beats the fixed one on "
                         "validation); track: the tracking posteriors of the closed loop (vsi_posterior_track.json)")
    ap.add_argument("--out", default=None, help="output folder (default runs/train; --ship: the package weights)")
    ap.add_argument("--ship", action="store_true", help=f"write the file into {SOURCE_WEIGHTS_DIR}")
    ap.add_argument("--split-seed", type=int, default=int(cfg["split_seed"]))
    ap.add_argument("--split-flights", type=int, default=None,
                    help="flights 0..N-1 of the by-flight split (default: the table's); for a table of the "
                         "validation flights only")
    args = ap.parse_args(argv)
    command = " ".join(["python -m ccisac_bs.training.vsi_posterior", *(sys.argv[1:] if argv is None else argv)])
    try:
        table = datasets.load_tables(args.data)
    except ValueError as exc:
        print(f"vsi_posterior: {exc}", file=sys.stderr)
        return 2
    fr = tuple(cfg["split_fractions"])
    flights = None if args.split_flights is None else np.arange(args.split_flights)
    out = Path(args.out) if args.out else (SOURCE_WEIGHTS_DIR if args.ship else Path("runs/train"))
    try:
        if args.what == "fixed":
            choice = choose_posterior(table, fr, args.split_seed, flights=flights)
            path = save_posterior(choice, out)
            print(json.dumps({"path": str(path), "mass_bound": choice["mass_bound"], **choice["info"]}, indent=2))
        elif args.what == "sigma":
            from ..models.vsi_uncertainty import UNCERTAINTY_NAME, VsiUncertainty
            from ..models.weights import default_weights_dir

            unc = VsiUncertainty.load(default_weights_dir(UNCERTAINTY_NAME) / f"{UNCERTAINTY_NAME}.json")
            fixed = choose_posterior(table, fr, args.split_seed, flights=flights)
            choice = choose_sigma_posterior(table, unc, fr, args.split_seed, fixed=fixed, flights=flights)
            choice["info"]["command"] = command
            report = {"mass_bound": choice["mass_bound"], "max_sigma_cells": choice["max_sigma_cells"],
                      **choice["info"]}
            if args.ship and not choice["info"]["better_than_fixed"]:
                print(json.dumps({"shipped": False, **report}, indent=2))
                print("vsi_posterior: the sigma posterior does not beat the fixed one on validation: not shipped",
                      file=sys.stderr)
                return 0
            path = save_sigma_posterior(choice, out)
            print(json.dumps({"path": str(path), **report}, indent=2))
        else:
            from ccisac_msgs_py.types import Method

            methods = [m.cli_name for m in Method]
            choice = choose_track_posteriors(table, methods, fr, args.split_seed, flights=flights)
            info = {"split_seed": int(args.split_seed), "fractions": list(map(float, fr)), "bounds": list(BOUND_GRID),
                    "windows": "datasets.mmfe_windows(complete=False) of the validation flights", "command": command}
            path = save_track_posteriors(choice, out, info)
            print(json.dumps({"path": str(path), **choice}, indent=2))
    except (ValueError, FileNotFoundError) as exc:
        print(f"vsi_posterior: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
