"""The V2EDA learning curve: test RMSE against the number of training flights (docs/models.md, "Learning curve").

Protocol (by flight, choices on the validation flights only):

* The validation and test flights are those of the by-flight split (``datasets.split_by_flight``: the
  recipe's ``split_fractions`` and ``split_seed``) of the flights of the ``--data`` tables, exactly as
  ``ccisac-train --data`` splits them. With the default flights 0..287 these are the 29 / 58 flights of
  the shipped models, so the point at 201 flights is the shipped recipe.
* The flights of the ``--extra-data`` tables (new flights of the same scenario) are training flights only.
* Training pools are nested (:func:`nested_training_flights`): the split's training flights in a seeded
  order, then the extra flights in a seeded order; the pool of size ``n`` is the first ``n`` of that order,
  so every smaller pool is a subset of every larger one and the sizes up to the split's own training
  flights use none of the new flights.
* Every size is trained with the same recipe (``config/models.yaml``: epochs, learning rate, batch, seed,
  augmentation) by :func:`ccisac_bs.training.train.train_model`, whose checkpoint is the best validation epoch.

Per size the RMSE [deg] of azimuth and elevation on the train / validation / test samples (the frames with a
detection whose truth lies in the FoV window, ``datasets.v2eda_samples``: the definition of the V2EDA table of
docs/models.md), the best validation loss (MSE on the normalised angles), the CPU seconds, and the test error
per bin of height above the BS (``d sin(phi)``) with the parallax lever of each bin (:func:`parallax_lever`).

CLI: ``python -m ccisac_bs.training.learning_curve --data T.npz --extra-data NEW.npz --sizes 50 100 201 402 --out DIR``
writes ``DIR/size_<n>.json`` per size (a size whose file exists with the same recipe and flights is not trained
again, so two processes with different ``--sizes`` can share ``DIR``), then ``DIR/learning_curve.json`` from every
size file of ``DIR`` (``--report-only``: only that). The figure is drawn by ``ccisac_bringup.figures.learning_curve``
(ccisac_bs has no matplotlib).
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path

import numpy as np
import torch

from ccisac_msgs_py import cli, frames

from . import datasets, train

MODEL = "v2eda"
#: Seed of the order in which training flights join the pools (a documented choice; any seed gives nested pools).
SUBSET_SEED = 0
#: Edges [m] of the height-above-the-BS bins of the error breakdown: the altitude envelope of the default scenario
#: (``scene_node.yaml``: min_altitude_m 20, max_altitude_m 90) in five equal bins; the outer bins are open.
HEIGHT_BIN_EDGES_M = (20.0, 34.0, 48.0, 62.0, 76.0, 90.0)
#: Seed spread of the shipped V2EDA recipe, az / el [deg] (three training seeds on one split: docs/models.md,
#: "V2EDA and its ablations"). A fall of the test RMSE smaller than this between the two largest pools is not
#: evidence that more flights help.
SEED_SPREAD_DEG = (0.1, 0.2)
#: Relative step of the camera range used for the numerical parallax lever (:func:`parallax_lever`).
LEVER_STEP = 1e-4


# --- pools -----------------------------------------------------------------------------------------

def split_flights(base_flights, fractions, seed: int) -> dict[str, np.ndarray]:
    """Train / val / test flight ids of the by-flight split of ``base_flights`` (``datasets.split_by_flight``)."""
    base = np.unique(np.asarray(base_flights))
    if len(base) < 3:
        raise ValueError(f"base flights: expected at least 3 flights to split, got {len(base)}")
    masks = datasets.split_by_flight(base, fractions, seed, base)
    return {k: base[m] for k, m in zip(("train", "val", "test"), masks)}


def nested_training_flights(base_train, extra, sizes, seed: int = SUBSET_SEED) -> dict[int, np.ndarray]:
    """Size -> sorted flight ids of its training pool: the first ``size`` flights of (``base_train`` in a seeded
    order, then ``extra`` in a seeded order). Pools are nested; a size up to ``len(base_train)`` uses no extra flight.

    ``ValueError`` for a size < 1 or larger than the flights available, a repeated size, or an extra flight
    that is also a base training flight."""
    base_train, extra = np.unique(np.asarray(base_train)), np.unique(np.asarray(extra))
    overlap = np.intersect1d(base_train, extra)
    if len(overlap):
        raise ValueError(f"extra flights: expected flights outside the split, got {overlap[:5].tolist()} in both")
    sizes = [int(s) for s in sizes]
    if len(set(sizes)) != len(sizes):
        raise ValueError(f"sizes: expected distinct sizes, got {sizes}")
    available = len(base_train) + len(extra)
    bad = [s for s in sizes if not 1 <= s <= available]
    if bad:
        raise ValueError(f"sizes: expected 1..{available} training flights ({len(base_train)} of the split + "
                         f"{len(extra)} extra), got {bad}")
    rng = np.random.default_rng(seed)
    order = np.concatenate([rng.permutation(base_train), rng.permutation(extra)])
    return {s: np.sort(order[:s]) for s in sorted(sizes)}


# --- geometry of the error -------------------------------------------------------------------------

def parallax_lever(theta_rad, phi_rad, range_m, camera_enu_m=frames.CAMERA_POSITION_ENU_M):
    """d(theta, phi)/d ln(r_cam) [deg per unit relative range], shape (N, 2): how much the BS angles move when
    the UAV slides along the camera's ray by a relative range error (a pixel-perfect monocular estimate whose
    only error is its range). Zero if the camera sat at the BS; grows as the UAV gets closer to the camera."""
    p = frames.bs_polar_to_enu(theta_rad, phi_rad, range_m)
    c = np.asarray(camera_enu_m, dtype=float)
    out = []
    for eps in (LEVER_STEP, -LEVER_STEP):
        th, ph, _ = frames.enu_to_bs_polar(c + (1.0 + eps) * (p - c))
        out.append(np.stack([th, ph], -1))
    return np.degrees((out[0] - out[1]) / (2 * LEVER_STEP))


def error_by_height(err_deg, truth, box, edges=HEIGHT_BIN_EDGES_M) -> list[dict]:
    """Per bin of height above the BS ``d sin(phi)`` [m]: n, az / el RMSE [deg], the RMS parallax lever
    (deg per unit relative camera range), the relative range error that lever needs to explain the elevation
    RMSE, the median camera range [m] and the median box width (fraction of the image width).

    ``err_deg`` (N, 2) prediction - truth [deg]; ``truth`` (N, 3) ``[theta, phi, d]`` [rad, rad, m]; ``box``
    (N, 4) normalised ``[x_c, y_c, w, h]``."""
    err_deg, truth, box = np.asarray(err_deg, float), np.asarray(truth, float), np.asarray(box, float)
    if not (err_deg.shape[1:] == (2,) and truth.shape == (len(err_deg), 3) and box.shape == (len(err_deg), 4)):
        raise ValueError(f"error_by_height: expected (N, 2), (N, 3), (N, 4), got {err_deg.shape}, {truth.shape}, "
                         f"{box.shape}")
    height = truth[:, 2] * np.sin(truth[:, 1])
    lever = parallax_lever(truth[:, 0], truth[:, 1], truth[:, 2])
    r_cam = np.linalg.norm(frames.bs_polar_to_enu(truth[:, 0], truth[:, 1], truth[:, 2])
                           - np.asarray(frames.CAMERA_POSITION_ENU_M), axis=-1)
    which = np.clip(np.digitize(height, edges) - 1, 0, len(edges) - 2)
    rows = []
    for k in range(len(edges) - 1):
        m = which == k
        row = {"height_m": [float(edges[k]), float(edges[k + 1])], "n": int(m.sum())}
        if m.any():
            rmse = np.sqrt(np.mean(err_deg[m] ** 2, axis=0))
            lev = np.sqrt(np.mean(lever[m] ** 2, axis=0))
            row.update(azimuth_rmse_deg=float(rmse[0]), elevation_rmse_deg=float(rmse[1]),
                       lever_el_deg=float(lev[1]), lever_az_deg=float(lev[0]),
                       implied_range_error=float(rmse[1] / lev[1]) if lev[1] > 0 else math.nan,
                       camera_range_m=float(np.median(r_cam[m])),
                       box_width=float(np.median(box[m, 2])))
        rows.append(row)
    return rows


# --- training one size -----------------------------------------------------------------------------

def recipe(cfg: dict, *, epochs=None, seed=None) -> dict:
    """The recipe that every size shares (``config/models.yaml``; ``epochs`` and the training ``seed`` override)."""
    return {"epochs": int(epochs or cfg["epochs"]), "learning_rate": float(cfg["learning_rate"]),
            "batch_size": int(cfg["batch_size"]), "seed": int(cfg["seed"] if seed is None else seed),
            "split_seed": int(cfg["split_seed"]),
            "split_fractions": [float(x) for x in cfg["split_fractions"]], "augment": bool(cfg["augment"])}


def train_size(data: dict, rows_truth: np.ndarray, split: dict, pool: np.ndarray, rec: dict,
               progress: bool = False) -> dict:
    """Train V2EDA on the samples of the ``pool`` flights, choose the epoch on ``split['val']``, evaluate.

    ``data``: :func:`ccisac_bs.training.train.prepare` of ``v2eda``; ``rows_truth`` (N, 3) the table truth of its
    samples."""
    fid = data["flight_id"]
    masks = (np.isin(fid, pool), np.isin(fid, split["val"]), np.isin(fid, split["test"]))
    t0, c0 = time.perf_counter(), time.process_time()
    model, m = train.train_model(MODEL, data, masks, epochs=rec["epochs"], lr=rec["learning_rate"],
                                 batch_size=rec["batch_size"], seed=rec["seed"], augment=rec["augment"],
                                 progress=progress)
    seconds = {"train_cpu_seconds": round(time.process_time() - c0, 1),
               "train_wall_seconds": round(time.perf_counter() - t0, 1)}
    test_idx = np.flatnonzero(masks[2])
    pred = train._predict(model, MODEL, data["inputs"], test_idx, 256)
    span = np.degrees([frames.FOV_WINDOW.theta_span_rad, frames.FOV_WINDOW.phi_span_rad])
    err = (pred - data["target"][test_idx]) * span
    return {"n_flights": int(len(pool)), "flights": [int(f) for f in pool], "n_samples": int(masks[0].sum()),
            "recipe": rec, **seconds, "best_epoch": m["best_epoch"], "best_val_loss": m["best_val_loss"],
            "train": m["train"], "val": m["val"], "test": m["test"],
            "test_by_height": error_by_height(err, rows_truth[test_idx], data["inputs"][0][test_idx])}


# --- report ----------------------------------------------------------------------------------------

def load_sizes(out: Path, rec: dict | None = None) -> list[dict]:
    """Every ``size_<n>.json`` of ``out`` (with ``rec``: only those trained with that recipe), by size."""
    res = []
    for p in sorted(Path(out).glob("size_*.json")):
        r = json.loads(p.read_text())
        if rec is None or r.get("recipe") == rec:
            res.append(r)
    return sorted(res, key=lambda r: r["n_flights"])


def summarise(results: list[dict], spread=SEED_SPREAD_DEG) -> dict:
    """The table of the curve and the verdict: data-limited when the test RMSE (az or el) falls between the
    two largest pools by more than the seed spread ``spread`` (az, el) [deg]."""
    if not results:
        raise ValueError("learning curve: expected at least one trained size, got none")
    recs = {json.dumps(r["recipe"], sort_keys=True) for r in results}
    if len(recs) != 1:
        raise ValueError(f"learning curve: the sizes were trained with different recipes: {sorted(recs)}")
    ns = [r["n_flights"] for r in results]
    if len(set(ns)) != len(ns):
        raise ValueError(f"learning curve: a size appears twice: {ns}")
    for small, big in zip(results, results[1:]):
        if not set(small["flights"]) <= set(big["flights"]):
            raise ValueError(f"learning curve: the {small['n_flights']}-flight pool is not inside the "
                             f"{big['n_flights']}-flight pool")
    table = [{"n_flights": r["n_flights"], "n_samples": r["n_samples"],
              "test_az_deg": r["test"]["azimuth_rmse_deg"], "test_el_deg": r["test"]["elevation_rmse_deg"],
              "val_az_deg": r["val"]["azimuth_rmse_deg"], "val_el_deg": r["val"]["elevation_rmse_deg"],
              "train_az_deg": r["train"]["azimuth_rmse_deg"], "train_el_deg": r["train"]["elevation_rmse_deg"],
              "best_val_loss": r["best_val_loss"], "best_epoch": r["best_epoch"],
              "train_cpu_seconds": r["train_cpu_seconds"]} for r in results]
    out = {"recipe": results[0]["recipe"], "seed_spread_deg": list(spread), "table": table,
           "test_by_height": {str(r["n_flights"]): r["test_by_height"] for r in results}}
    if len(results) >= 2:
        a, b = table[-2], table[-1]
        fall = (a["test_az_deg"] - b["test_az_deg"], a["test_el_deg"] - b["test_el_deg"])
        out["last_step"] = {"from_flights": a["n_flights"], "to_flights": b["n_flights"],
                            "fall_az_deg": fall[0], "fall_el_deg": fall[1]}
        out["data_limited"] = bool(fall[0] > spread[0] or fall[1] > spread[1])
    return out


def write_report(out: Path, rec: dict | None = None) -> dict:
    """``out/learning_curve.json`` from the size files of ``out``; returns the summary."""
    summary = summarise(load_sizes(out, rec))
    (Path(out) / "learning_curve.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def format_table(summary: dict) -> str:
    """The Markdown table of docs/models.md ("Learning curve")."""
    lines = ["| training flights | samples | test az / el [deg] | validation az / el | train az / el | "
             "best val loss | best epoch | CPU s |", "|---|---|---|---|---|---|---|---|"]
    for r in summary["table"]:
        lines.append(f"| {r['n_flights']} | {r['n_samples']} | {r['test_az_deg']:.3f} / {r['test_el_deg']:.3f} | "
                     f"{r['val_az_deg']:.3f} / {r['val_el_deg']:.3f} | {r['train_az_deg']:.3f} / "
                     f"{r['train_el_deg']:.3f} | {r['best_val_loss']:.2e} | {r['best_epoch']} | "
                     f"{r['train_cpu_seconds']:.0f} |")
    return "\n".join(lines)


# --- CLI -------------------------------------------------------------------------------------------

def main(argv: list[str] | None = None) -> int:
    cfg = train.load_training_config()
    ap = cli.ArgumentParser(prog="python -m ccisac_bs.training.learning_curve", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", nargs="+", type=cli.input_file,
                    help="FrameTable .npz files whose flights are split (train / validation / test)")
    ap.add_argument("--extra-data", nargs="+", type=cli.input_file, default=[],
                    help="FrameTable .npz files of new flights: training flights only")
    ap.add_argument("--sizes", nargs="+", type=cli.number(1, integer=True), default=[],
                    help="training pool sizes [flights]")
    ap.add_argument("--out", required=True, type=cli.output_dir, help="folder of size_<n>.json and the report")
    ap.add_argument("--epochs", type=cli.number(1, integer=True), default=None,
                    help=f"default: the recipe's ({cfg['epochs']})")
    ap.add_argument("--seed", type=cli.number(0, integer=True), default=None,
                    help=f"training seed (default: the recipe's, {cfg['seed']}); the split stays")
    ap.add_argument("--subset-seed", type=cli.number(0, integer=True), default=SUBSET_SEED)
    ap.add_argument("--report-only", action="store_true", help="rebuild the report from the size files of --out")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    args = ap.parse_args(argv)
    torch.set_num_threads(int(cfg["threads"]))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rec = recipe(cfg, epochs=args.epochs, seed=args.seed)
    if not args.report_only:
        if not args.data or not args.sizes:
            ap.error("--data and --sizes are needed unless --report-only")
        try:
            tables = [datasets.load_tables(args.data)]
            if args.extra_data:
                tables.append(datasets.load_tables(args.extra_data))
        except ValueError as exc:
            ap.error(str(exc))
        base = np.unique(tables[0].flight_id)
        extra = np.unique(tables[1].flight_id) if len(tables) > 1 else np.zeros(0, int)
        if np.intersect1d(base, extra).size:
            ap.error(f"--extra-data: expected new flights, got flights of --data too "
                     f"({np.intersect1d(base, extra)[:5].tolist()})")
        split = split_flights(base, rec["split_fractions"], rec["split_seed"])
        try:
            pools = nested_training_flights(split["train"], extra, args.sizes, args.subset_seed)
        except ValueError as exc:
            ap.error(str(exc))
        table = datasets.FrameTable.concatenate(tables)
        del tables
        data = train.prepare(MODEL, table, seed=rec["seed"])
        rows_truth = table.truth[data["row"]]
        del table
        for size, pool in pools.items():
            path = out / f"size_{size}.json"
            if path.is_file():
                done = json.loads(path.read_text())
                if done.get("recipe") == rec and done.get("flights") == [int(f) for f in pool]:
                    print(f"{size} flights: {path} exists with this recipe and pool, kept")
                    continue
            res = train_size(data, rows_truth, split, pool, rec, progress=not args.quiet)
            res["data"], res["extra_data"] = [str(p) for p in args.data], [str(p) for p in args.extra_data]
            path.write_text(json.dumps(res, indent=2) + "\n")
            t = res["test"]
            print(f"{size} flights: test az {t['azimuth_rmse_deg']:.3f} el {t['elevation_rmse_deg']:.3f} deg, "
                  f"best epoch {res['best_epoch']}, {res['train_cpu_seconds']:.0f} CPU s -> {path}", flush=True)
    summary = write_report(out, rec)
    print(format_table(summary))
    if "data_limited" in summary:
        s = summary["last_step"]
        print(f"{s['from_flights']} -> {s['to_flights']} flights: test RMSE falls {s['fall_az_deg']:.3f} / "
              f"{s['fall_el_deg']:.3f} deg (seed spread {SEED_SPREAD_DEG[0]} / {SEED_SPREAD_DEG[1]}): "
              f"{'data-limited' if summary['data_limited'] else 'not data-limited'}")
    print(f"-> {out / 'learning_curve.json'} (figure: python -m ccisac_bringup.figures.learning_curve)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
